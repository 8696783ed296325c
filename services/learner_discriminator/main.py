"""`tandem learner-discriminator`: trains the CNN discriminator on grids pulled from the buffer.

A `services.base.LearnerService` around a `DiscriminatorLearner` (network, Adam trainer, weight
version): it resumes from ``<learner.checkpoint_dir>/discriminator.pt`` when that file exists, so
versions continue across restarts and never start at 0 again; a checkpoint of another
architecture or object set stops the service with an error rather than being overwritten.
Weights go out through a `WeightsServer` (kind "discriminator"); versions strictly increase and
the first one published is >= 1; a resumed learner publishes its resumed version at once, and
after a crash (SIGKILL) between a publication and the next checkpoint the checkpoint's weights go
out as a version above every one published before (``discriminator_published.json``).

Data: `SampleRequest` -> ``buffer/sample`` through the replay client
(`common.transport.replay_client.SampleClient`; the explorer learner's `SegmentClient` is the
same `ReplayClient`: one request in flight, prefetch, back-off), the next request in
flight while the current batch trains, so the learner sets the pace; a ``not_ready`` reply (the
buffer is too small or the sample/insert ratio says wait) or no reply backs off briefly. The
`SampleReply` is trained on as it is (`DiscriminatorTrainer.train_on`).

`run` is the main loop, top to bottom, one per schedule (``schedule.mode``):
- ``async`` (default): train a batch whenever the buffer grants one; every
  ``learner.publish_interval`` seconds, if it trained since, bump the version and publish; every
  ``learner.holdout_interval`` seconds measure accuracy on ``learner.holdout_samples`` held-out grids
  (``split="holdout"``, never rate limited); checkpoint every ``learner.checkpoint_interval``
  seconds (publishing first when the weights changed, so a version always names one set of
  weights) and on exit.
- ``alternating`` (paper Alg. 1): the phase protocol of `common.transport.schedule` (read its docstring;
  that is the one description of it). In short: announce ``("discriminator", i, v)``; wait until
  the buffer holds ``schedule.initial_random_grids`` grids; then run a
  `common.training.discriminator.DiscriminatorIteration` (the one definition of an epoch, which
  the in-process runner runs too): a fresh Adam on the previous weights,
  ``discriminator.epochs_per_iteration`` epochs of (train-split size // batch size) sampled
  batches each, fetched up to ``learner.fetch_grids`` grids per request, measuring held-out
  accuracy after every epoch and keeping the best epoch; bump and publish the weights; announce
  ``("explorer", i, v')`` (re-sent every second); wait for the explorer learner's
  ``("discriminator", j)`` with j > i; run iteration j. The held-out grids of an iteration are
  fetched once when it starts, so that its epochs are compared on the same grids. A checkpoint
  is written after every iteration and on exit; the phase last announced is kept in
  ``<learner.checkpoint_dir>/discriminator_schedule.json`` so a restart picks up where it stopped
  (or where the explorer learner's announcements say the run is). Anyone may publish a phase
  message (issue 20), so one heard is only a hint: it follows only the explorer learner's
  hand-overs as that learner's pinned session itself answers a query of what it announces
  (`PhaseWatcher(announcer="explorer")`, common.transport.schedule's "Trust"), and only those
  naming a version it published. What it does not follow is counted in ``phases_rejected``, by
  reason in ``phase_heard.rejected_by_reason``: ``not_announcer``, ``not_announced`` (a forgery,
  also one naming a version it published and another iteration), ``unanswered`` and
  ``unpublished_version``.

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
import logging
import time
from collections import deque
from typing import TYPE_CHECKING, Any

import numpy as np

from common.transport.metrics_schema import LEARNER_DISCRIMINATOR as LEARNER_DISCRIMINATOR_METRICS
from common.transport.phase_watcher import REFUSALS, PhaseWatcher
from common.transport.replay_client import NoReply, SampleClient
from common.transport.schedule import (
    DISCRIMINATOR,
    LISTEN_ON_START,
    Phase,
    PhaseBroadcaster,
    discriminator_phase,
    explorer_phase,
    phase_from_dict,
)
from common.transport.session import RateLimitedLog
from common.transport.messages import SampleReply
from services.base import (LearnerService, add_common_arguments, add_config_flags, add_torch_threads_argument,
                           run_service, set_torch_threads)

if TYPE_CHECKING:
    from common.training.discriminator import DiscriminatorIteration

log = logging.getLogger("tandem.learner_discriminator")

SCHEDULE_FILE = "discriminator_schedule.json"


class DiscriminatorLearnerService(LearnerService):
    name = "learner-discriminator"
    kind = "discriminator"
    schedule_file = SCHEDULE_FILE

    def __init__(self, config, instance_id: str | None = None) -> None:
        super().__init__(config, instance_id)
        settings = config.learner
        self.eval_interval = settings.holdout_interval
        self.eval_samples = int(settings.holdout_samples)
        self.request_timeout = settings.request_timeout
        self.fetch_grids = int(settings.fetch_grids)
        self.batch_size = int(config.discriminator.batch_size)
        self.broadcaster: PhaseBroadcaster | None = None
        self.watcher: PhaseWatcher | None = None
        # Two clients, so that a held-out request never takes the place of the train batch in flight.
        self.train_client: SampleClient | None = None
        self.holdout_client: SampleClient | None = None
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
        # alternating schedule
        self.phase: Phase | None = None
        self.iteration: DiscriminatorIteration | None = None  # the one running, for metrics
        self.iterations_done = 0
        # hand-overs the explorer learner announced naming a version this learner never reached
        self.phases_naming_unpublished = 0
        self._phase_log = RateLimitedLog(log, 10.0)

    def build_learner(self, config, object_set):
        # torch, imported when the learner is built: this module is imported without it.
        from common.training.learners import DiscriminatorLearner

        return DiscriminatorLearner(config, object_set)

    def schedule_state(self) -> dict | None:
        return None if self.phase is None else self.phase.data()

    def setup(self, session) -> None:
        super().setup(session)
        common = dict(max_bytes=int(self.config.transport.max_message_bytes), timeout=self.request_timeout,
                      num_classes=self.learner.num_classes, object_set=self.object_set.spec)
        self.train_client = SampleClient(session, self.keys, self.id, **common)
        self.holdout_client = SampleClient(session, self.keys, self.id, **common)
        if self.alternating:
            # What it announces, served to the explorer learner's queries from this session,
            # whose id (pinned) is what that learner trusts.
            self.broadcaster = self.closing(PhaseBroadcaster(session, self.keys, self.id, kind=self.kind))
            # Anyone may publish a phase (pub/sub has no trustworthy sender, issue 20). Explorer
            # phases are this learner's own announcements, so it follows only the explorer's
            # hand-overs, as the explorer learner's session itself answers them (the iteration is
            # bound to it), and only those naming a version it published: a forged explorer phase
            # of the next iteration would otherwise hide the genuine hand-over for good. Its own
            # discriminator phases, heard too, are its own (`own`).
            self.watcher = self.closing(PhaseWatcher(
                session, self.keys, announcer="explorer", pinned=self.config.transport.pin_sources,
                only=DISCRIMINATOR, own=self.broadcaster,
                confirmed=lambda phase: phase.discriminator_version <= self.learner.version,
                on_unconfirmed=self._on_unconfirmed_phase))
        log.info("discriminator learner: %s schedule, %s net on %s, version %d",
                 self.mode, self.learner.arch, self.learner.device, self.learner.version)

    def run(self) -> None:
        if self.alternating:
            self._run_alternating()
        else:
            self._run_async()

    # -- async schedule ------------------------------------------------------------------------------
    def _run_async(self) -> None:
        learner = self.config.learner
        next_publish = next_eval = None
        while not self.stopped:
            reply = self.train_client.fetch_samples(self.batch_size, "train", prefetch=self.batch_size)
            if self._note_reply(reply):
                self._train_on(reply)
                if next_publish is None:  # timers start with the first training
                    next_publish = next_eval = time.monotonic() + learner.publish_interval
            else:
                self._back_off(reply)
            now = time.monotonic()
            if next_publish is not None and now >= next_publish:
                if self.trained_since_publish:
                    self.publish(bump=True)
                next_publish = now + learner.publish_interval
            if next_eval is not None and now >= next_eval:
                holdout = self._fetch_holdout()
                if holdout is not None:
                    self._evaluate(holdout)
                next_eval = time.monotonic() + self.eval_interval
            self.checkpoint_if_due()
            self.beat()

    # -- alternating schedule ------------------------------------------------------------------------
    def _run_alternating(self) -> None:
        # Learn where the run is before acting: the watcher asks the explorer learner at once.
        self.pause(LISTEN_ON_START)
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
            iteration = self._wait_for_discriminator(state.iteration)
        while iteration is not None and not self.stopped:
            if not self._iteration(iteration):
                return  # stopped: teardown publishes and checkpoints; a restart runs this iteration again
            iteration = self._wait_for_discriminator(iteration)

    def _on_unconfirmed_phase(self, phase: Phase) -> None:
        if phase.discriminator_version > self.learner.version:  # not a re-publication naming an older one
            self.phases_naming_unpublished += 1
            self._phase_log(logging.WARNING, "phase %s not followed: this learner is at v%d", phase,
                            self.learner.version)

    def _read_own_phase(self) -> Phase | None:
        return self.read_state(self.schedule_path, phase_from_dict, "the phase comes from the explorer learner's "
                               "announcements alone")

    def _announce(self, phase: Phase) -> None:
        self.phase = phase
        self.broadcaster.announce(phase)
        log.info("phase %s", phase)

    def _wait_for_discriminator(self, after: int) -> int | None:
        """Wait for ("discriminator", j) with j > after; returns j (None when stopped)."""
        while not self.stopped:
            latest = self.watcher.latest()
            if latest is not None and latest.phase == DISCRIMINATOR and latest.iteration > after:
                return latest.iteration
            self._wait(0.1)
        return None

    def _iteration(self, iteration: int) -> bool:
        """Iteration `iteration` of Alg. 1 on the discriminator's side; False when stopped."""
        self._announce(discriminator_phase(iteration, self.learner.version))
        self.iteration = None
        # 1. the buffer must hold the initial random grids (and some to train on)
        initial = self.config.schedule.initial_random_grids
        while not self.stopped:
            reply = self.train_client.fetch_samples(1, "train")
            self._note_reply(reply)
            if (isinstance(reply, SampleReply) and reply.buffer_size >= initial
                    and reply.buffer_size - reply.holdout_size > 0):
                break
            self._wait(0.5)
        if self.stopped:
            return False
        # 2. the authors' iteration (one definition of an epoch: DiscriminatorIteration), its
        # epochs compared on the same held-out grids
        from common.training.discriminator import DiscriminatorIteration  # torch: see build_learner

        train_size = self.buffer_size - self.holdout_size
        holdout = self._fetch_holdout(seed=iteration)
        self.iteration = run = DiscriminatorIteration(self.learner.trainer, self.config.discriminator, train_size,
                                                      grids_per_draw=self.fetch_grids)
        log.info("iteration %d: %d epochs of %d batches on %d train grids, %d held out", iteration, run.epochs,
                 run.steps_per_epoch, train_size, 0 if holdout is None else len(holdout.labels))
        finished = run.run(draw=self._draw_train, train=self._train_on, should_stop=lambda: self.stopped,
                           evaluate=lambda: None if holdout is None else self._evaluate(holdout))
        if not finished:
            return False
        trainer = self.learner.trainer
        if trainer.best_accuracy is not None:
            self.holdout_accuracy = trainer.best_accuracy
        version = self.publish(bump=True)
        self.iterations_done += 1
        self._announce(explorer_phase(iteration, version))
        self.checkpoint()
        log.info("iteration %d done: v%d, best held-out accuracy %s", iteration, version, trainer.best_accuracy)
        return True

    def _draw_train(self, grids: int, following: int | None) -> SampleReply | None:
        """`grids` train grids from the buffer, asking again after a refusal; None when stopped.
        The next draw's request (`following` grids) is sent as this one's reply arrives."""
        while not self.stopped:
            reply = self.train_client.fetch_samples(grids, "train", prefetch=following)
            if self._note_reply(reply):
                return reply
            self._back_off(reply)
        return None

    # -- training, evaluation ------------------------------------------------------------------------
    def _train_on(self, reply: SampleReply) -> None:
        """Train on a reply of one or more batches, one step per batch_size grids."""
        self.learner.train_on(reply, on_step=self._after_step)

    def _after_step(self, stats: dict[str, float]) -> bool:
        """After each step: undo a non-finite loss; keep the running means; beat; go on unless stopped."""
        if not np.isfinite(stats["loss"]):
            self.undo(f"loss {stats['loss']}")
            return False
        self._losses.append(stats["loss"])
        self._accuracies.append(stats["accuracy"])
        self.trained_since_publish = True
        self.beat()
        return not self.stopped

    def _fetch_holdout(self, seed: int | None = None) -> SampleReply | None:
        if self.holdout_size == 0 and self.buffer_size:
            return None
        reply = self.holdout_client.fetch_samples(self.eval_samples, "holdout", seed=seed)
        if isinstance(reply, SampleReply) and reply.status == "ok":
            self.buffer_size, self.holdout_size = reply.buffer_size, reply.holdout_size
            return reply
        return None

    def _evaluate(self, holdout: SampleReply) -> float:
        result = self.learner.evaluate(holdout)
        self.holdout_accuracy, self.holdout_loss = result["accuracy"], result["loss"]
        self.holdout_size_evaluated = len(holdout.labels)
        return result["accuracy"]

    # -- the buffer's replies ------------------------------------------------------------------------
    def _note_reply(self, reply: SampleReply | NoReply) -> bool:
        """Record what a reply says about the buffer; True when it carries grids."""
        if isinstance(reply, NoReply):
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

    def _back_off(self, reply: SampleReply | NoReply) -> None:
        """Wait after a refusal (briefly: the limiter) or after no reply at all (longer), as the
        replay client says."""
        self._wait(self.train_client.backoff_s(reply))

    def _wait(self, seconds: float) -> None:
        started = time.monotonic()
        self.pause(seconds)
        self.waiting_s += time.monotonic() - started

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
            "files_kept_aside": list(self.files_kept_aside),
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
            "requests": self.train_client.stats() if self.train_client is not None else {},
            "checkpoints": self.checkpoints,
            "nonfinite_undone": self.nonfinite_undone,
            "last_nonfinite": self.last_nonfinite,
            "last_checkpoint_time": self.last_checkpoint_time,
            "device": str(self.learner.device),
            "weights": self.weights.stats() if self.weights is not None else {},
        }
        if self.alternating:
            # Who said it (the watcher's refusals, common.transport.phase_watcher.REFUSALS), then, for
            # the explorer learner's own hand-overs, the version they name.
            rejected_by_reason = (self.watcher.refused_by_reason() if self.watcher is not None
                                  else dict.fromkeys(REFUSALS, 0))
            rejected_by_reason["unpublished_version"] = self.phases_naming_unpublished
            fields.update(
                phase=None if self.phase is None else self.phase.phase,
                iteration=None if self.phase is None else self.phase.iteration,
                epoch=None if self.iteration is None else self.iteration.epoch,
                epoch_accuracies=[] if self.iteration is None else list(self.iteration.accuracies),
                best_epoch_accuracy=trainer.best_accuracy,
                iterations_done=self.iterations_done,
                phase_heard=None if self.watcher is None else {**self.watcher.stats(),
                                                               "rejected_by_reason": rejected_by_reason},
                phases_rejected=sum(rejected_by_reason.values()),
            )
        return LEARNER_DISCRIMINATOR_METRICS.build(**fields)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_common_arguments(parser)
    add_config_flags(parser, "learner.metrics_interval", "learner.holdout_interval", "learner.holdout_samples",
                     "learner.request_timeout", "learner.fetch_grids")
    add_torch_threads_argument(parser, "actors need the other cores, and oversubscribed threads made a training "
                                       "step 6x slower")


def run(args: argparse.Namespace) -> int:
    set_torch_threads(args.torch_threads)
    # A CheckpointError (another architecture or object set) or a bad schedule mode: exit 2.
    return run_service(DiscriminatorLearnerService, args, refuse=(ValueError,))
