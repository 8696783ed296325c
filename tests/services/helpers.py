"""Helpers for service tests: real service subprocesses, a metrics watcher, labelled test grids.

A service is started as ``python -m common.cli <service> --connect <router> --run <run>
--preset smoke ...`` and counts as started once it prints its ready line; `ServiceProcess.stop`
sends SIGTERM and asserts that it exits within 10 s with status 0.
"""

from __future__ import annotations

import signal
import threading
import time
from collections.abc import Callable
from typing import Any

import numpy as np

from common.sim.grid import GRID_SHAPE
from common.transport.pubsub import QueueSubscriber
from common.transport.keys import Keys
from common.transport.messages import GridBatch, Metrics, episode_id
from tests.zenoh_fixtures import ChildProcess

STOP_TIMEOUT_S = 10.0


class ServiceProcess(ChildProcess):
    """`tandem <service>` as a child process, ready once it prints "tandem <service> ... ready"."""

    def __init__(self, service: str, endpoint: str, run: str, *extra: str, preset: str = "smoke",
                 ready_timeout: float = 90.0) -> None:
        self.service = service
        args = ["-m", "common.cli", service, "--connect", endpoint, "--run", run]
        if preset:
            args += ["--preset", preset]
        # Service.main prints "tandem <name> <id> ready (router <endpoint>)" once set up.
        super().__init__([*args, *extra], ready_text=" ready (router ", timeout=ready_timeout)

    def text(self) -> str:
        return "".join(self.output)

    def stop(self, timeout: float = STOP_TIMEOUT_S) -> int | None:  # type: ignore[override]
        """SIGTERM; asserts a clean exit (status 0) within `timeout` seconds."""
        if self.process.poll() is not None:
            return self.process.returncode
        started = time.monotonic()
        self.signal(signal.SIGTERM)
        code = self.wait(timeout)
        took = time.monotonic() - started
        if code is None:
            self.kill()
            raise AssertionError(f"{self.service} did not exit within {timeout} s of SIGTERM:\n{self.text()[-4000:]}")
        assert code == 0, f"{self.service} exited with {code} after SIGTERM:\n{self.text()[-4000:]}"
        self.stop_seconds = took
        return code

    def kill_quietly(self) -> None:
        if self.process.poll() is None:
            self.kill()


class MetricsWatcher:
    """The latest metrics of every instance of one service."""

    def __init__(self, session, keys: Keys, service: str) -> None:
        self._cond = threading.Condition()
        self.latest: dict[str, dict[str, Any]] = {}
        self.count = 0
        self.service = service
        # Every service's metrics, as `tandem metrics` subscribes to them; this one's are kept.
        self._sub = QueueSubscriber(session, keys.metrics_all, Metrics.decode, self._on, capacity=64, ring=True)

    def _on(self, message: Metrics) -> None:
        if message.service != self.service:
            return
        with self._cond:
            self.latest[message.id] = message.fields
            self.count += 1
            self._cond.notify_all()

    def fields(self) -> dict[str, Any] | None:
        """The fields of the most recent message of any instance (tests run one)."""
        with self._cond:
            return next(reversed(self.latest.values()), None) if self.latest else None

    def wait_for(self, predicate: Callable[[dict[str, Any]], bool], timeout: float) -> dict[str, Any]:
        """The first metrics fields for which predicate holds; AssertionError with the last ones on timeout."""
        deadline = time.monotonic() + timeout
        with self._cond:
            while True:
                for fields in self.latest.values():
                    try:
                        if predicate(fields):
                            return fields
                    except (KeyError, TypeError, IndexError):
                        pass
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    raise AssertionError(f"metrics never matched; last: {self.latest}")
                self._cond.wait(remaining)

    def close(self) -> None:
        self._sub.close()

    def __enter__(self) -> MetricsWatcher:
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()


NUM_CLASSES = 10  # the reference set


def labelled_grids(labels: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Grids whose label can be read back: a contact bar in row 5 * label, columns 10-49, plus
    random free cells elsewhere. `grid_label` inverts it."""
    n = len(labels)
    grids = np.full((n, *GRID_SHAPE), 127, np.uint8)
    for i, label in enumerate(labels):
        free = rng.integers(0, 60, size=(30, 2))
        grids[i, 0, free[:, 0], free[:, 1]] = 0
        grids[i, 0, 5 * int(label), 10:50] = 255
    return grids


def grid_label(grid: np.ndarray) -> int:
    rows = np.flatnonzero((grid.reshape(60, 60)[:, 10:50] == 255).all(axis=1))
    assert len(rows) == 1, f"expected one contact bar, found rows {rows}"
    assert rows[0] % 5 == 0
    return int(rows[0] // 5)


class GridSource:
    """Labelled GridBatches of episodes of `episode_length` grids, as an actor would send them."""

    def __init__(self, actor: str = "test-actor", episode_length: int = 8, seed: int = 0,
                 num_classes: int = NUM_CLASSES, object_set: str = "reference",
                 classes: list[int] | None = None) -> None:
        self.actor = actor
        self.classes = np.asarray(classes if classes is not None else range(num_classes), np.int16)
        self.episode_length = episode_length
        self.rng = np.random.default_rng(seed)
        self.num_classes = num_classes
        self.object_set = object_set
        self.grids_made = 0

    def batch(self, n: int, **overrides: Any) -> GridBatch:
        index = self.grids_made + np.arange(n)
        self.grids_made += n
        episodes = index // self.episode_length
        labels = self.classes[episodes % len(self.classes)]  # one object per episode
        fields = dict(
            grids=labelled_grids(labels, self.rng),
            labels=labels,
            episode_ids=np.array([episode_id(self.actor, int(e)) for e in episodes], np.int64),
            step_indices=(index % self.episode_length).astype(np.int32),
            episode_end=(index % self.episode_length) == self.episode_length - 1,
            num_classes=self.num_classes,
            object_set=self.object_set,
            explorer_version=0,
            discriminator_version=0,
        )
        fields.update(overrides)
        return GridBatch(**fields)


class Feeder:
    """Publishes `per_batch` grids every `interval` seconds on a thread until stopped."""

    def __init__(self, publisher, source: GridSource, per_batch: int = 128, interval: float = 0.25) -> None:
        self.publisher = publisher
        self.source = source
        self.per_batch = per_batch
        self.interval = interval
        self.sent = 0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            self.publisher.publish(self.source.batch(self.per_batch))
            self.sent += self.per_batch
            self._stop.wait(self.interval)

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(5)

    def __enter__(self) -> Feeder:
        return self

    def __exit__(self, *exc: Any) -> None:
        self.stop()
