"""`tandem learner-discriminator`: trains the CNN discriminator on grids pulled from the buffer.

State: a `DiscriminatorLearner` (network, Adam trainer, weight version). It resumes from
``<learner.checkpoint_dir>/discriminator.pt`` when that file exists, so versions continue across
restarts and never start at 0 again; a checkpoint of another architecture or object set stops the
service with an error rather than being overwritten. Weights go out through a `WeightsServer`
(kind "discriminator"): a small versioned notice, re-sent every second, and a queryable serving
``state_dict_to_bytes`` of the network. Versions strictly increase and the first one published
is >= 1; a resumed learner publishes its resumed version at once so new actors get it. Each
publication also records its version in ``<learner.checkpoint_dir>/discriminator_published.json``:
after a crash (SIGKILL) between a publication and the next checkpoint, the checkpoint's weights
are published as a version above every one published before, never as an old number again.

Data: `SampleRequest` -> ``buffer/sample`` with `request_async`, the next request in flight
while the current batch trains, so the learner sets the pace; a ``not_ready`` reply (the buffer
is too small or the sample/insert ratio says wait) or no reply backs off briefly.

Schedules (``schedule.mode``):
- ``async`` (default): train a batch whenever the buffer grants one; every
  ``learner.publish_interval`` seconds, if it trained since, bump the version and publish; every
  ``learner.holdout_interval`` seconds measure accuracy on ``learner.holdout_samples`` held-out grids
  (``split="holdout"``, never rate limited); checkpoint every ``learner.checkpoint_interval``
  seconds (publishing first when the weights changed, so a version always names one set of
  weights) and on exit.
- ``alternating`` (paper Alg. 1): the phase protocol of `common.transport.schedule` (read its docstring;
  that is the one description of it). In short: announce ``("discriminator", i, v)``; wait until
  the buffer holds ``schedule.initial_random_grids`` grids; then, as
  `common.training.inprocess.InProcessTrainer._train_discriminator_epochs`, a fresh Adam on the previous
  weights, ``discriminator.epochs_per_iteration`` epochs of (train-split size // batch size)
  sampled batches each, measuring held-out accuracy after every epoch and keeping the best epoch;
  bump and publish the weights; announce ``("explorer", i, v')`` (re-sent every second); wait for
  the explorer learner's ``("discriminator", j)`` with j > i; run iteration j. The held-out
  grids of an iteration are fetched once when it starts, so that its epochs are compared on the
  same grids. A checkpoint is written after every iteration and on exit; the phase last
  announced is kept in ``<learner.checkpoint_dir>/discriminator_schedule.json`` so a restart
  picks up where it stopped (or where the phase messages it hears say the run is).

SIGINT/SIGTERM: the current step ends, weights trained since the last publication are published
as a new version, the checkpoint is written, and the process exits (well within 10 s).

Metrics (``metrics/learner-discriminator/<id>``): loss and train accuracy (running means over
the last 100 steps), held-out accuracy, updates/s and samples/s over the last interval,
samples_seen, version, last publication time, buffer size seen, not-ready replies, request
latency, device, and in alternating mode the phase, iteration, epoch and best epoch accuracy.

    tandem learner-discriminator --connect tcp/127.0.0.1:7447 --run default --preset smoke
"""

from __future__ import annotations

import argparse
import json
import logging
import time
from collections import deque
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np

from common.nets.checkpoint import read_published_version, write_json_atomically
from common.transport.metrics_schema import LEARNER_DISCRIMINATOR as LEARNER_DISCRIMINATOR_METRICS
from common.transport.schedule import (
    DISCRIMINATOR,
    LISTEN_ON_START,
    MODES,
    Phase,
    PhaseBroadcaster,
    PhaseWatcher,
    discriminator_phase,
    explorer_phase,
    phase_from_dict,
)
from common.transport.zenoh_io import RateLimitedLog, RequestError, WeightsServer, request_async
from common.transport.wire import SampleReply, SampleRequest, WireError
from services.base import (
    Service,
    add_common_arguments,
    add_config_flags,
    add_torch_threads_argument,
    configure_logging,
    config_from_args,
    set_torch_threads,
)

log = logging.getLogger("tandem.learner_discriminator")

SCHEDULE_FILE = "discriminator_schedule.json"
VERSION_FILE = "discriminator_published.json"  # the highest version ever published, written at each publication
BACKOFF_S = 0.1  # after a not_ready reply
NO_BUFFER_BACKOFF_S = 0.5  # after no reply at all


class SampleFetcher:
    """Pulls batches from the buffer's queryable, with at most one request in flight.

    `fetch(n, split, prefetch=m)` returns the reply to a request of n grids (sending it first
    unless one of that size and split is already in flight) and, when that reply is good and m
    is given, sends the next request of m grids at once, so that it travels while the caller
    trains. Returns a `SampleReply` (status ok or a refusal) or a string saying why there is none.
    """

    def __init__(self, session, key: str, sender: str, *, max_bytes: int, timeout: float,
                 num_classes: int, object_set: str) -> None:
        self.session = session
        self.key = key
        self.sender = sender
        self.max_bytes = max_bytes
        self.timeout = timeout
        self.num_classes = num_classes
        self.object_set = object_set
        self.seq = 0
        self.sent = 0
        self.ok = 0
        self.refused = 0
        self.failed = 0
        self.last_error: str | None = None
        self.latency = deque(maxlen=100)
        self._pending: tuple[Any, int, str, float] | None = None

    def _send(self, n: int, split: str, seed: int | None = None) -> None:
        request = SampleRequest(batch_size=int(n), split=split, seed=seed, sender=self.sender, seq=self.seq)
        self.seq += 1
        payload, attachment = request.encode()
        pending = request_async(self.session, self.key, payload, attachment, timeout=self.timeout)
        self._pending = (pending, int(n), split, time.monotonic())
        self.sent += 1

    def fetch(self, n: int, split: str = "train", *, prefetch: int | None = None,
              seed: int | None = None) -> SampleReply | str:
        if self._pending is None or self._pending[1:3] != (int(n), split) or seed is not None:
            self._send(n, split, seed)
        pending, _, _, started = self._pending
        self._pending = None
        try:
            raw = pending.one()
            reply = SampleReply.decode(raw.payload, raw.attachment, self.max_bytes)
            if reply.num_classes != self.num_classes or reply.object_set != self.object_set:
                raise WireError(f"the buffer holds object set {reply.object_set!r} ({reply.num_classes} classes), "
                                f"this learner {self.object_set!r} ({self.num_classes})")
        except (RequestError, WireError) as error:
            self.failed += 1
            self.last_error = str(error)[:500]
            return self.last_error
        except Exception as error:  # noqa: BLE001 - e.g. the session is closing
            self.failed += 1
            self.last_error = f"{type(error).__name__}: {error}"[:500]
            return self.last_error
        self.latency.append(time.monotonic() - started)
        if reply.status == "ok":
            self.ok += 1
            if prefetch:
                try:
                    self._send(prefetch, split)
                except Exception as error:  # noqa: BLE001 - the next fetch sends again
                    self.last_error = f"prefetch failed: {error}"
        else:
            self.refused += 1
            self.last_error = f"{reply.status}: {reply.message}"
        return reply

    def stats(self) -> dict[str, Any]:
        lat = sorted(self.latency)
        return {
            "sent": self.sent, "ok": self.ok, "refused": self.refused, "failed": self.failed,
            "last_error": self.last_error,
            "latency_ms_p50": 1000 * lat[len(lat) // 2] if lat else None,
            "latency_ms_max": 1000 * lat[-1] if lat else None,
        }


class DiscriminatorLearnerService(Service):
    name = "learner-discriminator"

    def __init__(self, config, instance_id: str | None = None) -> None:
        super().__init__(config, instance_id)
        from common.training.learners import DiscriminatorLearner
        from common.sim.objects import load_object_set

        if config.schedule.mode not in MODES:
            raise ValueError(f"schedule.mode must be one of {MODES}, got {config.schedule.mode!r}")
        settings = config.learner
        self.metrics_interval = settings.metrics_interval
        self.eval_interval = settings.holdout_interval
        self.eval_samples = int(settings.holdout_samples)
        self.request_timeout = settings.request_timeout
        self.fetch_grids = int(settings.fetch_grids)
        self.mode = config.schedule.mode
        self.batch_size = int(config.discriminator.batch_size)
        self.object_set = load_object_set(config.objects.set, config.objects.resolved_reference_dir())
        self.learner = DiscriminatorLearner(config, self.object_set)
        self.resumed = self.learner.resume()  # a CheckpointError stops the service here, before any save
        directory = Path(config.learner.checkpoint_dir)
        self.schedule_path = directory / SCHEDULE_FILE
        self.version_path = directory / VERSION_FILE
        # A crash between a publication and the next checkpoint leaves a checkpoint older than the
        # newest published version: its weights then go out as a new version above that one, so
        # that a version never names two sets of weights and never goes back.
        published = read_published_version(self.version_path)
        self._skip_ahead = published > self.learner.version
        if self._skip_ahead:
            log.warning("version %d was published after the checkpoint (v%d) was written: its weights "
                        "will be published as v%d", published, self.learner.version, published + 1)
            self.learner.version = published
        self.resumed_version = self.learner.version
        from common.nets.checkpoint import state_dict_to_bytes

        self._good_weights = state_dict_to_bytes(self.learner.module)  # what non-finite training returns to
        self.nonfinite_undone = 0  # times a NaN/inf loss or weights were undone instead of published
        self.last_nonfinite: str | None = None
        if self.resumed:
            log.info("resumed %s at version %d (%d samples seen)", self.learner.path, self.learner.version,
                     self.learner.trainer.samples_seen)
        self.weights: WeightsServer | None = None
        self.broadcaster: PhaseBroadcaster | None = None
        self.watcher: PhaseWatcher | None = None
        self._work: Iterator[None] | None = None
        self._trained_since_publish = False
        self.published = 0
        self.last_publish_time: float | None = None
        self.last_checkpoint_time: float | None = None
        self.checkpoints = 0
        self.holdout_accuracy: float | None = None
        self.holdout_loss: float | None = None
        self.holdout_size_evaluated = 0
        self.buffer_size = 0
        self.holdout_size = 0
        self.inserted_total = 0
        self.not_ready = 0
        self.no_reply = 0
        self.waiting_s = 0.0
        self._warn = RateLimitedLog(log, 10.0)  # backing off repeats the same problem
        self._losses: deque = deque(maxlen=100)
        self._accuracies: deque = deque(maxlen=100)
        self._rate_mark = (time.monotonic(), self.learner.trainer.updates, self.learner.trainer.samples_seen)
        # alternating-mode state
        self.phase: Phase | None = None
        self.epoch: int | None = None
        self.epoch_accuracies: list[float] = []
        self.iterations_done = 0

    # -- setup / teardown ------------------------------------------------------------------------
    def setup(self, session) -> None:
        limit = int(self.config.transport.max_message_bytes)
        self.weights = self.closing(WeightsServer(session, self.keys, "discriminator", self.id, max_bytes=limit))
        common = dict(max_bytes=limit, timeout=self.request_timeout, num_classes=self.learner.num_classes,
                      object_set=self.object_set.spec)
        self.train_fetcher = SampleFetcher(session, self.keys.buffer_sample, self.id, **common)
        self.holdout_fetcher = SampleFetcher(session, self.keys.buffer_sample, self.id, **common)
        if self.learner.version >= 1:
            self._publish(bump=self._skip_ahead)  # new actors get the resumed weights at once
        if self.mode == "alternating":
            self.watcher = self.closing(PhaseWatcher(session, self.keys))
            self.broadcaster = self.closing(PhaseBroadcaster(session, self.keys, self.id))
            self._work = self._alternating()
        else:
            self._work = self._async()
        log.info("discriminator learner: %s schedule, %s net on %s, version %d",
                 self.mode, self.learner.arch, self.learner.device, self.learner.version)

    def teardown(self) -> None:
        if self.failed is not None:
            log.error("neither publishing nor checkpointing: the learner stopped on %s; %s keeps the last "
                      "good checkpoint", type(self.failed).__name__, self.learner.path)
            return
        if self._trained_since_publish and self.weights is not None:
            try:
                self._publish(bump=True)
            except Exception as error:  # noqa: BLE001 - the checkpoint matters more
                log.warning("final publication failed: %s", error)
        self._checkpoint()

    # -- the loop ----------------------------------------------------------------------------------
    def tick(self) -> bool:
        try:
            next(self._work)
        except StopIteration:
            self.stop_event.set()
        return True

    def _pause(self, seconds: float) -> Iterator[None]:
        """Wait `seconds` (or until stopped), yielding to the service loop every 0.1 s."""
        started = time.monotonic()
        deadline = started + seconds
        while not self.stop_event.is_set():
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                break
            self.stop_event.wait(min(0.1, remaining))
            yield
        self.waiting_s += time.monotonic() - started

    def _note_reply(self, reply: SampleReply | str) -> bool:
        """Record what a reply says about the buffer; True when it carries grids."""
        if isinstance(reply, str):
            self.no_reply += 1
            self._warn(logging.WARNING, "no batch from the buffer: %s", reply)
            return False
        self.buffer_size, self.holdout_size, self.inserted_total = reply.buffer_size, reply.holdout_size, reply.inserted_total
        if reply.status != "ok":
            self.not_ready += 1
            if reply.status != "not_ready":  # not_ready is the limiter doing its job
                self._warn(logging.WARNING, "the buffer refused a batch (%s): %s", reply.status, reply.message)
            return False
        return True

    def _train_on(self, reply: SampleReply) -> Iterator[None]:
        """Train on a reply of one or more batches, one step per batch_size grids."""
        grids, labels = reply.grids, reply.labels
        for start in range(0, len(labels), self.batch_size):
            stats = self.learner.train_step(grids[start:start + self.batch_size], labels[start:start + self.batch_size])
            if not np.isfinite(stats["loss"]):
                self._undo(f"loss {stats['loss']}")
                return
            self._losses.append(stats["loss"])
            self._accuracies.append(stats["accuracy"])
            self._trained_since_publish = True
            yield

    # -- publication, evaluation, checkpoints --------------------------------------------------------
    def _undo(self, what: str) -> None:
        """Training went non-finite: back to the last good weights (the last published), fresh Adam."""
        self.nonfinite_undone += 1
        self.last_nonfinite = f"after v{self.learner.version}: {what}"[:300]
        log.error("discriminator training went non-finite (%s): weights of v%d restored, nothing published",
                  what, self.learner.version)
        self.learner.restore(self._good_weights)
        self._trained_since_publish = False

    def _publish(self, bump: bool = True) -> int:
        from common.nets.checkpoint import state_dict_to_bytes

        bad = self.learner.nonfinite()
        if bad:
            self._undo("weights " + ", ".join(bad[:5]))
            if self.learner.version < 1 or self.weights.latest() is not None:
                return self.learner.version  # the good weights are out already (or none ever were)
        if bump:
            self.learner.bump_version()
        data = state_dict_to_bytes(self.learner.module)
        self.weights.publish(
            data, version=self.learner.version, arch=self.learner.arch,
            object_set=self.object_set.spec, num_classes=self.learner.num_classes,
        )
        self._good_weights = data
        self._trained_since_publish = False
        self.published += 1
        self.last_publish_time = time.time()
        self._write_json(self.version_path, {"version": self.learner.version, "time": self.last_publish_time})
        log.info("published discriminator v%d", self.learner.version)
        return self.learner.version

    @staticmethod
    def _write_json(path: Path, data: dict) -> None:
        try:
            write_json_atomically(path, data)
        except OSError as error:
            log.warning("cannot write %s: %s", path, error)

    def _checkpoint(self) -> None:
        if self.learner.version == 0 and self.learner.trainer.samples_seen == 0:
            return  # nothing learned, nothing published: nothing to keep
        try:
            self.learner.save()
            if self.phase is not None:
                self._write_json(self.schedule_path, self.phase.data())
            self.checkpoints += 1
            self.last_checkpoint_time = time.time()
            log.info("checkpoint v%d written to %s", self.learner.version, self.learner.path)
        except Exception as error:  # noqa: BLE001 - keep training; the next one may succeed
            log.error("checkpoint to %s failed: %s", self.learner.path, error)

    def _fetch_holdout(self, seed: int | None = None) -> SampleReply | None:
        if self.holdout_size == 0 and self.buffer_size:
            return None
        reply = self.holdout_fetcher.fetch(self.eval_samples, "holdout", seed=seed)
        if isinstance(reply, SampleReply) and reply.status == "ok":
            self.buffer_size, self.holdout_size = reply.buffer_size, reply.holdout_size
            return reply
        return None

    def _evaluate(self, holdout: SampleReply) -> float:
        result = self.learner.evaluate(holdout)
        self.holdout_accuracy, self.holdout_loss = result["accuracy"], result["loss"]
        self.holdout_size_evaluated = len(holdout.labels)
        return result["accuracy"]

    # -- async schedule ------------------------------------------------------------------------------
    def _async(self) -> Iterator[None]:
        learner = self.config.learner
        next_publish = next_eval = None
        next_checkpoint = time.monotonic() + learner.checkpoint_interval
        while not self.stop_event.is_set():
            reply = self.train_fetcher.fetch(self.batch_size, "train", prefetch=self.batch_size)
            if self._note_reply(reply):
                yield from self._train_on(reply)
                if next_publish is None:  # timers start with the first training
                    next_publish = next_eval = time.monotonic() + learner.publish_interval
            else:
                yield from self._pause(NO_BUFFER_BACKOFF_S if isinstance(reply, str) else BACKOFF_S)
            now = time.monotonic()
            if next_publish is not None and now >= next_publish:
                if self._trained_since_publish:
                    self._publish()
                next_publish = now + learner.publish_interval
            if next_eval is not None and now >= next_eval:
                holdout = self._fetch_holdout()
                if holdout is not None:
                    self._evaluate(holdout)
                next_eval = time.monotonic() + self.eval_interval
            if now >= next_checkpoint:
                if self._trained_since_publish:
                    self._publish()
                self._checkpoint()
                next_checkpoint = time.monotonic() + learner.checkpoint_interval

    # -- alternating schedule ------------------------------------------------------------------------
    def _read_own_phase(self) -> Phase | None:
        try:
            return phase_from_dict(json.loads(self.schedule_path.read_text()))
        except (OSError, ValueError):
            return None

    def _announce(self, phase: Phase) -> None:
        self.phase = phase
        self.broadcaster.announce(phase)
        log.info("phase %s", phase)

    def _alternating(self) -> Iterator[None]:
        yield from self._pause(LISTEN_ON_START)  # hear where the run is before acting
        heard, own = self.watcher.latest(), self._read_own_phase()
        state = heard if heard is not None and heard.is_after(own) else own
        if state is None:
            iteration = 0
        elif state.phase == DISCRIMINATOR:
            iteration = state.iteration
        else:  # the explorer is training on iteration state.iteration: keep saying so
            if state.discriminator_version != self.learner.version:
                log.warning("phase %s names discriminator v%d; this learner resumed v%d", state,
                            state.discriminator_version, self.learner.version)
            self._announce(state)
            iteration = yield from self._wait_for_discriminator(state.iteration)
        while iteration is not None and not self.stop_event.is_set():
            yield from self._iteration(iteration)
            if self.stop_event.is_set():
                return
            iteration = yield from self._wait_for_discriminator(iteration)

    def _wait_for_discriminator(self, after: int) -> Iterator[None]:
        """Wait for ("discriminator", j) with j > after; returns j (None when stopped)."""
        while not self.stop_event.is_set():
            latest = self.watcher.latest()
            if latest is not None and latest.phase == DISCRIMINATOR and latest.iteration > after:
                return latest.iteration
            yield from self._pause(0.1)
        return None

    def _iteration(self, iteration: int) -> Iterator[None]:
        schedule, disc = self.config.schedule, self.config.discriminator
        self._announce(discriminator_phase(iteration, self.learner.version))
        self.epoch, self.epoch_accuracies = None, []
        # 1. the buffer must hold the initial random grids (and some to train on)
        while not self.stop_event.is_set():
            reply = self.train_fetcher.fetch(1, "train")
            self._note_reply(reply)
            if (isinstance(reply, SampleReply) and reply.buffer_size >= schedule.initial_random_grids
                    and reply.buffer_size - reply.holdout_size > 0):
                break
            yield from self._pause(0.5)
        if self.stop_event.is_set():
            return
        train_size = self.buffer_size - self.holdout_size
        # 2. the authors' iteration: fresh Adam, previous weights, keep the best held-out epoch
        trainer = self.learner.trainer
        trainer.reset_optimizer()
        trainer.clear_best()
        holdout = self._fetch_holdout(seed=iteration)
        steps_per_epoch = max(1, train_size // self.batch_size)
        per_request = max(1, min(steps_per_epoch, self.fetch_grids // self.batch_size))
        plan: list[tuple[int, int]] = []  # (epoch, batches in one request)
        for epoch in range(disc.epochs_per_iteration):
            full, rest = divmod(steps_per_epoch, per_request)
            plan += [(epoch, per_request)] * full + ([(epoch, rest)] if rest else [])
        log.info("iteration %d: %d epochs of %d batches on %d train grids, %d held out", iteration,
                 disc.epochs_per_iteration, steps_per_epoch, train_size, 0 if holdout is None else len(holdout.labels))
        index = 0
        while index < len(plan) and not self.stop_event.is_set():
            epoch, batches = plan[index]
            self.epoch = epoch
            following = plan[index + 1][1] * self.batch_size if index + 1 < len(plan) else None
            reply = self.train_fetcher.fetch(batches * self.batch_size, "train", prefetch=following)
            if not self._note_reply(reply):
                yield from self._pause(NO_BUFFER_BACKOFF_S if isinstance(reply, str) else BACKOFF_S)
                continue  # the same request again
            yield from self._train_on(reply)
            index += 1
            if index == len(plan) or plan[index][0] != epoch:  # the epoch ends
                if holdout is not None:
                    accuracy = self._evaluate(holdout)
                    trainer.snapshot_best(accuracy)
                    self.epoch_accuracies.append(accuracy)
                yield
        if self.stop_event.is_set():
            return  # teardown publishes and checkpoints; a restart runs this iteration again
        trainer.restore_best()
        if trainer.best_accuracy is not None:
            self.holdout_accuracy = trainer.best_accuracy
        version = self._publish()
        self.iterations_done += 1
        self._announce(explorer_phase(iteration, version))
        self._checkpoint()
        log.info("iteration %d done: v%d, best held-out accuracy %s", iteration, version, trainer.best_accuracy)

    # -- metrics -------------------------------------------------------------------------------------
    def metrics(self) -> dict[str, Any]:
        trainer = self.learner.trainer
        now = time.monotonic()
        then, updates_before, samples_before = self._rate_mark
        elapsed = max(1e-6, now - then)
        self._rate_mark = (now, trainer.updates, trainer.samples_seen)
        fields: dict[str, Any] = {
            "mode": self.mode,
            "version": self.learner.version,
            "resumed": self.resumed,
            "resumed_version": self.resumed_version,
            "published": self.published,
            "last_publish_time": self.last_publish_time,
            "last_publish_age_s": None if self.last_publish_time is None else time.time() - self.last_publish_time,
            "loss": float(np.mean(self._losses)) if self._losses else None,
            "train_accuracy": float(np.mean(self._accuracies)) if self._accuracies else None,
            "holdout_accuracy": self.holdout_accuracy,
            "holdout_loss": self.holdout_loss,
            "holdout_evaluated": self.holdout_size_evaluated,
            "updates": trainer.updates,
            "samples_seen": trainer.samples_seen,
            "updates_per_s": (trainer.updates - updates_before) / elapsed,
            "samples_per_s": (trainer.samples_seen - samples_before) / elapsed,
            "buffer_size": self.buffer_size,
            "buffer_holdout_size": self.holdout_size,
            "buffer_inserted_total": self.inserted_total,
            "not_ready": self.not_ready,
            "no_reply": self.no_reply,
            "waiting_s": round(self.waiting_s, 2),
            "requests": self.train_fetcher.stats() if self._work is not None else {},
            "checkpoints": self.checkpoints,
            "nonfinite_undone": self.nonfinite_undone,
            "last_nonfinite": self.last_nonfinite,
            "last_checkpoint_time": self.last_checkpoint_time,
            "device": str(self.learner.device),
            "weights": self.weights.stats() if self.weights is not None else {},
        }
        if self.mode == "alternating":
            fields.update(
                phase=None if self.phase is None else self.phase.phase,
                iteration=None if self.phase is None else self.phase.iteration,
                epoch=self.epoch,
                epoch_accuracies=list(self.epoch_accuracies),
                best_epoch_accuracy=trainer.best_accuracy,
                iterations_done=self.iterations_done,
                phase_heard=self.watcher.stats() if self.watcher is not None else None,
            )
        return LEARNER_DISCRIMINATOR_METRICS.build(**fields)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_common_arguments(parser)
    add_config_flags(parser, "learner.metrics_interval", "learner.holdout_interval", "learner.holdout_samples",
                     "learner.request_timeout", "learner.fetch_grids")
    add_torch_threads_argument(parser, "actors need the other cores, and oversubscribed threads made a training "
                                       "step 6x slower")


def run(args: argparse.Namespace) -> int:
    from common.nets.checkpoint import CheckpointError

    configure_logging(args.log_level)
    try:
        config = config_from_args(args)
    except ValueError as error:  # a ConfigError: named, one line per bad value
        log.error("cannot start: %s", error)
        return 2
    set_torch_threads(args.torch_threads)
    try:
        service = DiscriminatorLearnerService(config, args.id)
    except (CheckpointError, ValueError) as error:
        log.error("cannot start: %s", error)
        return 2
    return service.main()
