"""Helpers for the actor and explorer-learner service tests: real service processes, real Zenoh.

Every service runs as its own child process (`tandem <service>`, i.e. `python -m common.cli`) against the test
module's router, with the smoke preset and a run name unique to the test. The test side watches
what they publish with ordinary subscribers.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from typing import Any

from common.transport.pubsub import QueueSubscriber
from common.transport.keys import Keys
from common.transport.messages import Metrics
from tests.zenoh_fixtures import ChildProcess

STARTUP_TIMEOUT = 60.0  # torch + pybullet imports on a loaded 2-core machine


def start_service(command: str, endpoint: str, keys: Keys, ident: str, *extra: str,
                  service_name: str | None = None, timeout: float = STARTUP_TIMEOUT) -> ChildProcess:
    """`tandem <command>` (as `python -m common.cli`) with the smoke preset; returns once it is ready."""
    args = ["-m", "common.cli", command, "--connect", endpoint, "--run", keys.run, "--id", ident,
            "--preset", "smoke", *extra]
    return ChildProcess(args, ready_text=f"tandem {service_name or command} {ident} ready", timeout=timeout)


def start_actor(endpoint: str, keys: Keys, ident: str, *extra: str) -> ChildProcess:
    return start_service("actor", endpoint, keys, ident, "--set", "actor.metrics_interval=0.25", *extra)


def start_explorer_learner(endpoint: str, keys: Keys, ident: str, checkpoint_dir: str, *extra: str) -> ChildProcess:
    return start_service("learner-explorer", endpoint, keys, ident, "--metrics-interval", "0.25",
                         "--set", f"learner.checkpoint_dir={checkpoint_dir}", *extra)


def start_buffer(endpoint: str, keys: Keys, ident: str, checkpoint_dir: str, *extra: str) -> ChildProcess:
    return start_service("buffer", endpoint, keys, ident, "--metrics-interval", "0.25", "--no-persist",
                         "--set", f"learner.checkpoint_dir={checkpoint_dir}", *extra)


class Collector:
    """Every decoded message on one key, kept in arrival order (thread-safe)."""

    def __init__(self, session: Any, key: str, decoder: Callable[[bytes, bytes], Any], capacity: int = 256) -> None:
        self._lock = threading.Lock()
        self._items: list[Any] = []
        self._subscriber = QueueSubscriber(session, key, decoder, self._add, capacity=capacity)

    def _add(self, message: Any) -> None:
        with self._lock:
            self._items.append(message)

    @property
    def items(self) -> list[Any]:
        with self._lock:
            return list(self._items)

    def wait_for(self, predicate: Callable[[list[Any]], bool], timeout: float) -> bool:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if predicate(self.items):
                return True
            time.sleep(0.02)
        return predicate(self.items)

    @property
    def rejected(self) -> int:
        return self._subscriber.rejected

    def close(self) -> None:
        self._subscriber.close()


class MetricsWatch:
    """The latest metrics fields of every instance of one service, with the time they arrived."""

    def __init__(self, session: Any, keys: Keys, service: str) -> None:
        self._lock = threading.Lock()
        self._latest: dict[str, tuple[float, dict]] = {}
        self.history: list[tuple[float, str, dict]] = []
        self.service = service
        # Every service's metrics, as `tandem metrics` subscribes to them; this one's are kept.
        self._subscriber = QueueSubscriber(session, keys.metrics_all, Metrics.decode, self._add,
                                           capacity=64, ring=True)

    def _add(self, message: Metrics) -> None:
        if message.service != self.service:
            return
        now = time.monotonic()
        with self._lock:
            self._latest[message.id] = (now, message.fields)
            self.history.append((now, message.id, message.fields))

    def latest(self, ident: str) -> dict | None:
        with self._lock:
            entry = self._latest.get(ident)
        return None if entry is None else entry[1]

    def wait_for(self, ident: str, predicate: Callable[[dict], bool], timeout: float) -> dict | None:
        """The first metrics of `ident` (arriving from now on, or the latest) that satisfy predicate."""
        deadline = time.monotonic() + timeout
        while True:
            fields = self.latest(ident)
            if fields is not None and predicate(fields):
                return fields
            if time.monotonic() >= deadline:
                return None
            time.sleep(0.02)

    def close(self) -> None:
        self._subscriber.close()


def start_together(*starters: Callable[[], ChildProcess]) -> list[ChildProcess]:
    """Start several services at once (each starter blocks until its service is ready).

    Their imports and setup overlap instead of adding up. If any fails, the others are stopped
    and the first error is raised.
    """
    results: list[ChildProcess | None] = [None] * len(starters)
    errors: list[BaseException] = []

    def start(index: int, starter: Callable[[], ChildProcess]) -> None:
        try:
            results[index] = starter()
        except BaseException as error:  # noqa: BLE001 - re-raised below
            errors.append(error)

    threads = [threading.Thread(target=start, args=(i, s), daemon=True) for i, s in enumerate(starters)]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join()
    if errors:
        stop_all(*results)
        raise errors[0]
    return [r for r in results if r is not None]


def stop_all(*processes: ChildProcess | None) -> None:
    for process in processes:
        if process is not None:
            process.stop(timeout=10.0)
