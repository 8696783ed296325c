"""`tandem learner-explorer`: the PPO learner; pulls segments from the buffer, publishes weights.

A `services.base.LearnerService` around `common.training.learners.ExplorerLearner` (network,
PPO trainer, a version that only grows, checkpoint/resume), the same object the in-process runner
drives. On start it resumes from ``<learner.checkpoint_dir>/explorer.pt`` when there is one:
versions continue, never restart at 0 (nor reuse one published after the last checkpoint,
``explorer_published.json``). Weights go out through a `WeightsServer` (kind "explorer"): a small
notice, re-sent every second, and the bytes from a queryable.

First weights: the fresh network (version 0) is never published. The learner listens to the
discriminator's weight notices and publishes version 1 only once the discriminator has published
a version, as `common.training.inprocess` does: until then actors random-walk and fill the buffer, the
paper's initial random buffer. A resumed learner publishes its resumed version at once, and so
does a fresh one when no discriminator is trained (`episode.discriminator` icp or all-in-one).

Data: `SegmentRequest` queries to the buffer's ``buffer/segments`` queryable, asking only for
segments with ``explorer_version >= version - buffer.max_policy_lag``. Segments wait in a local
`SegmentQueue` (the same lag rule, applied again as the version moves on) until it holds
``ppo.num_envs * ppo.steps_per_env`` env steps; then one PPO update on that batch (lr annealed by
the env steps consumed, kept in the checkpoint), a new version, published at once. The next
request is sent before the update starts, so the buffer's reply travels while the update runs.
Segments that cannot be used are counted in ``segments_rejected`` by reason: stale (policy lag),
wrong discriminator version (alternating schedule), or of a version this learner never published
(``foreign_version``: actors still running a crashed run's weights, or a segment that lies). Data
never moves this learner's version (issue 20: one segment claiming a version far ahead made it
jump there): its versions are its own. Actors leave a crashed run's weights by themselves, since
a restarted learner is a new zenoh session and so a new source (`common.transport.versions`).

`run` is the main loop, top to bottom: wait for the first discriminator version, then receive
segments and update whenever a batch is ready. Schedules (``schedule.mode``):
- async: update whenever a batch is ready.
- alternating: the phase protocol of `common.transport.schedule` (read its docstring). On
  ``("explorer", i, v)`` the learner trains on segments with ``discriminator_version == v``
  until ``schedule.explorer_steps_per_iteration`` env steps were consumed, then announces
  ``("discriminator", i + 1, v)`` (re-published every second by a `PhaseBroadcaster`) and idles.
  The last finished iteration is kept in ``explorer_schedule.json`` beside the checkpoint, so a
  restarted learner neither repeats an iteration nor loses the hand-over.

Checkpoints every ``learner.checkpoint_interval`` seconds and on exit (SIGINT/SIGTERM: the
current request or update finishes, then the final checkpoint is written).

    tandem learner-explorer --connect tcp/HOST:7447 [--preset smoke] [--set section.field=value]
"""

from __future__ import annotations

import argparse
import logging
import math
import sys
import threading
import time
from typing import Any

from common.transport.metrics_schema import LEARNER_EXPLORER as LEARNER_EXPLORER_METRICS
from common.config.modes import trains_discriminator
from common.training.learners import ExplorerLearner, nonfinite_stats
from common.transport.schedule import (
    EXPLORER,
    LISTEN_ON_START,
    Phase,
    PhaseBroadcaster,
    PhaseWatcher,
    discriminator_phase,
    phase_from_dict,
)
from common.replay.segment_queue import SegmentQueue, oldest_fresh_version
from common.transport.query import RequestError, request_async
from common.transport.session import RateLimitedLog
from common.transport.weights_client import WeightsClient
from common.transport.codec import WireError
from common.transport.messages import Segment, SegmentReply, SegmentRequest, WeightsNotice
from services.base import (LearnerService, add_common_arguments, add_config_flags, add_torch_threads_argument,
                           run_service, set_torch_threads)

log = logging.getLogger("tandem.learner_explorer")

SCHEDULE_FILE = "explorer_schedule.json"
REQUEST_TIMEOUT = 5.0  # seconds a segment request may take (the buffer answers at once)
EMPTY_BACKOFF = 0.05  # seconds to wait after an empty reply
NO_BUFFER_BACKOFF = 0.5  # seconds to wait when no buffer answered
MAX_SEGMENTS_PER_REQUEST = 64


class ExplorerLearnerService(LearnerService):
    name = "learner-explorer"
    kind = "explorer"
    schedule_file = SCHEDULE_FILE
    publish_log_level = logging.DEBUG  # after every update

    def __init__(self, config, instance_id: str | None = None) -> None:
        super().__init__(config, instance_id)
        # Moves, plus an all-in-one explorer's predictions: a segment with other actions is refused.
        self.num_actions = self.learner.module.num_actions
        self.waits_for_discriminator = trains_discriminator(config)
        self.batch_steps = config.ppo.num_envs * config.ppo.steps_per_env
        self.max_lag = config.buffer.max_policy_lag
        self.queue = SegmentQueue(max(config.buffer.segment_queue, 1), self.max_lag, self.learner.version)
        self.discriminator_version = 0  # the newest its live weights server confirmed (or a phase named)
        self.disc_versions: WeightsClient | None = None
        self._disc_event = threading.Event()
        self._pending = None  # a PendingRequest in flight
        self._request_seq = 0
        self._segment_steps_guess = max(1, config.actor.segment_length * config.actor.num_envs)
        self._log = RateLimitedLog(log, 10.0)
        # counters
        self.requests = 0
        self.request_failures = 0
        self.empty_replies = 0
        self.segments_received = 0
        self.segments_used = 0
        # segments refused here (the local queue counts its own stale and overflow drops)
        self.rejected = {"buffer_stale": 0, "wrong_discriminator": 0, "foreign_version": 0, "bad_reply": 0,
                         "bad_actions": 0}
        # Versions whose weights this learner knows: up to the checkpoint's, and those it published
        # (not those a crashed run published after that checkpoint).
        self._known_up_to = self.checkpoint_version
        self._published_ranges: list[list[int]] = []
        self.updates = 0
        self.last_stats: dict[str, float] = {}
        self.last_lag: dict[str, Any] = {"mean": None, "max": None}
        self.lag_total = 0
        self.lag_count = 0
        self.update_seconds = 0.0
        self._rate_mark = (time.monotonic(), 0)
        # alternating schedule
        self.broadcaster: PhaseBroadcaster | None = None
        self.watcher: PhaseWatcher | None = None
        self.completed_iteration = -1  # the last explorer iteration finished
        self.phase: Phase | None = None  # what this learner is doing now
        self.iteration_steps = 0  # env steps consumed in the current explorer iteration
        self._load_schedule()

    def build_learner(self, config, object_set):
        return ExplorerLearner(config, object_set)

    # -- setup -------------------------------------------------------------------------------------
    def setup(self, session) -> None:
        super().setup(session)  # the weights server; a resumed learner's weights are usable at once
        # Only versions the live discriminator weights server's own session serves count
        # (common.transport.versions); a notice alone never does.
        self.disc_versions = self.closing(WeightsClient(session, self.keys, "discriminator", notices_only=True,
                                                        on_update=self._on_discriminator_version))
        if self.alternating:
            self.broadcaster = self.closing(PhaseBroadcaster(session, self.keys, self.id))
            self.watcher = self.closing(PhaseWatcher(session, self.keys, on_change=self._on_phase))

    # -- the loop ----------------------------------------------------------------------------------
    def run(self) -> None:
        if self.alternating:
            self.pause(LISTEN_ON_START)  # hear the current phase (re-published every second) first
            self._follow_phase()
        while not self.stopped and not self._ensure_published():
            self._disc_event.wait(0.2)  # until the discriminator has a version
            self._disc_event.clear()
            self.checkpoint_if_due()
            self.beat()
        while not self.stopped:
            self.checkpoint_if_due()
            if self.alternating:
                self._follow_phase()
                if self.phase is None or self.phase.phase != EXPLORER:
                    self.pause(0.1)  # the discriminator's phase
                    continue
            if self.queue.steps_held() >= self.batch_steps:
                self._update()
            else:
                self._receive()
            self.beat()

    # -- inputs ------------------------------------------------------------------------------------
    def _on_discriminator_version(self, notice: WeightsNotice) -> None:
        if notice.version > self.discriminator_version:
            self.discriminator_version = notice.version
            self._disc_event.set()

    def _on_phase(self, phase: Phase) -> None:
        if phase.discriminator_version > self.discriminator_version:
            self.discriminator_version = phase.discriminator_version
            self._disc_event.set()

    # -- weights -----------------------------------------------------------------------------------
    def on_published(self, version: int) -> None:
        if self._published_ranges and self._published_ranges[-1][1] == version - 1:
            self._published_ranges[-1][1] = version
        else:
            self._published_ranges.append([version, version])
        self.queue.set_current_version(version)

    def _ensure_published(self) -> bool:
        """Publish version 1 once the discriminator has a version (at once when no discriminator
        is trained: PPO-ICP, All-in-one); True once weights are out."""
        if self.published_version is not None:
            return True
        if self.waits_for_discriminator and self.discriminator_version < 1:
            return False
        log.info("%s: publishing explorer v%d", f"discriminator v{self.discriminator_version} exists"
                 if self.waits_for_discriminator else f"episodes ended by {self.config.episode.discriminator}",
                 max(1, self.learner.version))
        self.publish(bump=self.learner.version == 0)
        return True

    # -- the schedule file, kept beside each checkpoint ---------------------------------------------
    def _load_schedule(self) -> None:
        def parse(data: dict) -> tuple[int, Phase | None, int]:
            return (int(data.get("completed_iteration", -1)), phase_from_dict(data.get("phase")),
                    int(data.get("iteration_steps", 0)))

        state = self.read_state(self.schedule_path, parse, "starting the schedule afresh")
        if state is None:
            return
        self.completed_iteration, current, iteration_steps = state
        if current is not None and current.phase == EXPLORER and current.iteration > self.completed_iteration:
            self.phase = current
            self.iteration_steps = iteration_steps

    def schedule_state(self) -> dict | None:
        return {"completed_iteration": self.completed_iteration, "iteration_steps": self.iteration_steps,
                "phase": None if self.phase is None else self.phase.data(), "version": self.learner.version,
                "saved_at": time.time()}

    # -- alternating schedule ----------------------------------------------------------------------

    def _follow_phase(self) -> None:
        """Pick up the latest phase: start an explorer iteration, or re-announce a finished one."""
        latest = self.watcher.latest()
        if latest is None or latest.phase != EXPLORER:
            return
        if latest.iteration <= self.completed_iteration:
            # Finished before (e.g. before a restart): make sure the hand-over was heard.
            handover = discriminator_phase(self.completed_iteration + 1, latest.discriminator_version)
            current = self.broadcaster.current
            if current is None or handover.is_after(current):
                self.broadcaster.announce(handover)
            return
        if self.phase is not None and self.phase.order == latest.order \
                and self.phase.discriminator_version == latest.discriminator_version:
            return
        if self.phase is None or latest.order != self.phase.order:
            self.iteration_steps = 0
        self.phase = latest
        # What was queued was collected against another discriminator.
        self.rejected["wrong_discriminator"] += len(self.queue.take())
        log.info("explorer phase %s: training %d env steps on segments of discriminator v%d", latest,
                 self.config.schedule.explorer_steps_per_iteration, latest.discriminator_version)

    def _request(self, needed_steps: int) -> None:
        """Send the next SegmentRequest unless one is in flight."""
        if self._pending is not None:
            return
        count = min(MAX_SEGMENTS_PER_REQUEST, max(1, math.ceil(needed_steps / self._segment_steps_guess)))
        request = SegmentRequest(max_segments=count,
                                 min_explorer_version=oldest_fresh_version(self.learner.version, self.max_lag),
                                 sender=self.id, seq=self._request_seq)
        self._request_seq += 1
        payload, attachment = request.encode()
        self.requests += 1
        try:
            self._pending = request_async(self.session, self.keys.buffer_segments, payload, attachment,
                                          timeout=REQUEST_TIMEOUT)
        except Exception as error:  # noqa: BLE001 - e.g. the session is closing
            self.request_failures += 1
            self._log(logging.WARNING, "segment request not sent: %s", error)

    def _receive(self) -> None:
        """Wait for the request in flight (sending one if none) and queue what it brought."""
        self._request(self.batch_steps - self.queue.steps_held())
        pending, self._pending = self._pending, None
        if pending is None:
            self.pause(NO_BUFFER_BACKOFF)
            return
        try:
            reply_bytes = pending.one()
            reply = SegmentReply.decode(reply_bytes.payload, reply_bytes.attachment,
                                        self.config.transport.max_message_bytes)
        except RequestError as error:
            self.request_failures += 1
            self._log(logging.INFO, "no segments from the buffer: %s", error)
            self.pause(NO_BUFFER_BACKOFF)
            return
        except WireError as error:
            self.rejected["bad_reply"] += 1
            self._log(logging.WARNING, "bad segment reply: %s", error)
            self.pause(NO_BUFFER_BACKOFF)
            return
        self.rejected["buffer_stale"] += reply.dropped_stale
        if reply.status != "ok":
            self.empty_replies += 1
            self.pause(EMPTY_BACKOFF)
            return
        for segment in reply.segments:
            self._accept(segment)

    def _known(self, version: int) -> bool:
        return version <= self._known_up_to or any(lo <= version <= hi for lo, hi in self._published_ranges)

    def _accept(self, segment: Segment) -> None:
        self.segments_received += 1
        if int(segment.actions.max()) >= self.num_actions:
            # From actors of another config (all-in-one predictions for a 4-move explorer, or
            # another object count): PPO cannot score actions its policy does not have.
            self.rejected["bad_actions"] += 1
            self._log(logging.WARNING, "a segment from %r has action %d; this explorer has %d actions: refused",
                      segment.sender, int(segment.actions.max()), self.num_actions)
            return
        self._segment_steps_guess = max(1, segment.num_samples)
        version = segment.explorer_version
        if not self._known(version):
            # Weights this learner never had (a crashed run's, or a claim): off-policy for it, and
            # never a reason to move its own version.
            self.rejected["foreign_version"] += 1
            self._log(logging.WARNING, "a segment from %r is of explorer v%d, which this learner (v%d) never "
                      "published: refused", segment.sender, version, self.learner.version)
            return
        if self.alternating and (self.phase is None or segment.discriminator_version != self.phase.discriminator_version):
            self.rejected["wrong_discriminator"] += 1
            return
        self.queue.put(segment)

    def _update(self) -> None:
        taken = self.queue.take(self.batch_steps)
        if not taken:
            return
        version = self.learner.version
        lags = [version - item.explorer_version for item in taken]
        steps = sum(item.num_samples for item in taken)
        # Ask for the next batch now: the reply travels while this update runs.
        self._request(self.batch_steps - self.queue.steps_held())
        started = time.perf_counter()
        # A stop request ends the update between minibatches, leaving the launcher's grace period
        # for the final checkpoint rather than spending it on the rest of a slow update.
        stats = self.learner.update(taken, should_stop=lambda: self.stopped)
        self.update_seconds += time.perf_counter() - started
        bad = nonfinite_stats(stats) + self.learner.nonfinite()
        if bad:  # never published or checkpointed: back to the last good weights, fresh optimiser
            self.undo("PPO update: " + ", ".join(bad[:5]))
            return
        self.publish()
        self.updates += 1
        self.segments_used += len(taken)
        self.last_stats = stats
        self.last_lag = {"mean": sum(lags) / len(lags), "max": max(lags)}
        self.lag_total += sum(lags)
        self.lag_count += len(lags)
        if self.alternating and self.phase is not None:
            self.iteration_steps += steps
            if self.iteration_steps >= self.config.schedule.explorer_steps_per_iteration:
                self._finish_iteration()

    def _finish_iteration(self) -> None:
        phase = self.phase
        self.completed_iteration = phase.iteration
        handover = discriminator_phase(phase.iteration + 1, phase.discriminator_version,
                                       explorer_version=self.learner.version)
        log.info("explorer iteration %d done (%d env steps, v%d): announcing %s", phase.iteration,
                 self.iteration_steps, self.learner.version, handover)
        self.phase = None
        self.iteration_steps = 0
        self.rejected["wrong_discriminator"] += len(self.queue.take())  # the next phase has another
        self.checkpoint()  # the hand-over survives a restart
        self.broadcaster.announce(handover)

    # -- metrics -----------------------------------------------------------------------------------
    def metrics(self) -> dict[str, Any]:
        now = time.monotonic()
        then, updates_then = self._rate_mark
        self._rate_mark = (now, self.updates)
        elapsed = now - then
        stats = self.last_stats
        queue = self.queue.stats()
        rejected = {**self.rejected, "stale": queue["dropped_stale"], "queue_full": queue["dropped_full"]}
        fields: dict[str, Any] = {
            "version": self.learner.version,
            "published_version": self.published_version,
            "waiting_for_discriminator": self.published_version is None,
            "discriminator_version_seen": self.discriminator_version,
            "discriminator_version_gate": self.disc_versions.gate.stats() if self.disc_versions is not None else {},
            "resumed": self.resumed,
            "files_kept_aside": list(self.files_kept_aside),
            "updates": self.updates,
            "updates_total": self.learner.ppo.updates,
            "updates_per_s": (self.updates - updates_then) / elapsed if elapsed > 0 else None,
            "env_steps": self.learner.ppo.env_steps,
            "env_steps_consumed": self.learner.ppo.env_steps,
            "batch_steps": self.batch_steps,
            "policy_lag_mean": self.last_lag["mean"],
            "policy_lag_max": self.last_lag["max"],
            "policy_lag_mean_total": self.lag_total / self.lag_count if self.lag_count else None,
            "segments_received": self.segments_received,
            "segments_used": self.segments_used,
            "segments_rejected": sum(rejected.values()),
            "segments_rejected_by_reason": rejected,
            "segments_queued": len(self.queue),
            "steps_queued": self.queue.steps_held(),
            "requests": self.requests,
            "request_failures": self.request_failures,
            "empty_replies": self.empty_replies,
            "update_seconds": round(self.update_seconds, 3),
            "publish_seconds": round(self.publish_seconds, 3),
            "checkpoints": self.checkpoints,
            "nonfinite_updates": self.nonfinite_undone,
            "last_nonfinite": self.last_nonfinite,
            "schedule": self.config.schedule.mode,
            "weights_server": self.weights.stats() if self.weights is not None else None,
        }
        for name in ("policy_loss", "value_loss", "entropy", "approx_kl", "clipfrac", "explained_variance",
                     "teacher_weight", "teacher_loss", "teacher_agreement"):
            fields[name] = stats.get(name)
        fields["learning_rate"] = self.learner.ppo.learning_rate
        if self.alternating:
            latest = self.watcher.latest() if self.watcher is not None else None
            fields.update({
                "phase": self.phase.phase if self.phase is not None else "idle",
                "iteration": self.phase.iteration if self.phase is not None else self.completed_iteration + 1,
                "iteration_steps": self.iteration_steps,
                "completed_iteration": self.completed_iteration,
                "phase_heard": None if latest is None else latest.data(),
            })
        return LEARNER_EXPLORER_METRICS.build(**fields)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_common_arguments(parser)
    add_config_flags(parser, "learner.metrics_interval")
    add_torch_threads_argument(parser, "on a small CPU box the actors need the other cores, and oversubscribed "
                                       "torch threads made a smoke update 10x slower")


def run(args: argparse.Namespace) -> int:
    set_torch_threads(args.torch_threads)
    # A CheckpointError (another architecture or object set) or a bad schedule mode: exit 2.
    return run_service(ExplorerLearnerService, args, refuse=(ValueError,))


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="tandem learner-explorer", description=__doc__.splitlines()[0])
    add_arguments(parser)
    return run(parser.parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
