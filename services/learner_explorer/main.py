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

Data: `SegmentRequest` queries to the buffer's ``buffer/segments`` queryable (its segment table)
through the replay client (`common.transport.replay_client.SegmentClient`; the discriminator
learner's `SampleClient` is the same `ReplayClient`: one request in flight, prefetch, back-off),
one request in flight, asking for what the PPO batch being assembled still lacks
and only for segments with ``explorer_version >= version - buffer.max_policy_lag``. The learner
keeps no queue of its own, only that batch, until it holds ``ppo.num_envs * ppo.steps_per_env``
env steps; then one PPO update on it (lr annealed by the env steps consumed, kept in the
checkpoint), a new version, published at once. The next request is sent before the update
starts, so the buffer's reply travels while the update runs; what it brings was asked for at the
version before, so the lag rule is applied again as segments join the batch and when an update
starts: no segment older than the allowed lag at update time is trained on (``stale``).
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
  restarted learner neither repeats an iteration nor loses the hand-over. Anyone may publish a
  phase message (issue 20), so one heard is only a hint: the learner follows ``("explorer", i,
  v)`` only as the discriminator learner's own reply to a query of what it announces (its
  pinned session, `PhaseWatcher(announcer="discriminator")`), and only once its discriminator
  `WeightsClient` holds v from the live source's own session, asking that client to confirm it.
  A phase it does not follow never moves ``discriminator_version_seen`` nor the iteration, and
  is counted in ``phases_rejected_by_reason``: ``not_announcer`` (a reply from another session),
  ``not_announced`` (heard, but not what the discriminator learner announces: a forgery, also
  one naming the genuine version and another iteration), ``unanswered`` (heard while the
  discriminator learner gave no reply), and, for an announced one, ``unconfirmed`` (a version
  above what the source serves when asked) or ``older`` (below it).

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
from common.transport.phase_watcher import REFUSALS, PhaseWatcher
from common.transport.schedule import (
    EXPLORER,
    LISTEN_ON_START,
    Phase,
    PhaseBroadcaster,
    discriminator_phase,
    phase_from_dict,
)
from common.replay.segment_queue import oldest_fresh_version
from common.transport.replay_client import NoReply, SegmentClient
from common.transport.session import RateLimitedLog
from common.transport.weights_client import WeightsClient
from common.transport.messages import Segment, WeightsNotice
from services.base import (LearnerService, add_common_arguments, add_config_flags, add_torch_threads_argument,
                           run_service, set_torch_threads)

log = logging.getLogger("tandem.learner_explorer")

SCHEDULE_FILE = "explorer_schedule.json"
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
        # The PPO batch being assembled, no queue: the buffer's segment table keeps what waits.
        self.batch: list[Segment] = []
        self.stale_dropped = 0  # segments the lag rule refused here, as the version moved on
        self.discriminator_version = 0  # the newest its live weights server confirmed (never a phase's claim)
        self.disc_versions: WeightsClient | None = None
        self._disc_event = threading.Event()
        self.segment_client: SegmentClient | None = None  # from setup: requests, their failures, empty replies
        self._segment_steps_guess = max(1, config.actor.segment_length * config.actor.num_envs)
        self._log = RateLimitedLog(log, 10.0)
        # counters
        self.segments_received = 0
        self.segments_used = 0
        # segments refused here (and those stale by the lag rule, in stale_dropped)
        self.rejected = {"buffer_stale": 0, "wrong_discriminator": 0, "foreign_version": 0, "bad_reply": 0,
                         "bad_actions": 0}
        # explorer phases the discriminator learner announced but not followed, because they named
        # a discriminator version below the one its live source serves already (those naming one
        # above it are the discriminator WeightsClient's "phase" claims refused as unconfirmed)
        self.phases_naming_older = 0
        self._phase_log = RateLimitedLog(log, 10.0)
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
        self.segment_client = SegmentClient(session, self.keys, self.id,
                                            max_bytes=int(self.config.transport.max_message_bytes))
        # Only versions the live discriminator weights server's own session serves count
        # (common.transport.versions); a notice alone never does.
        self.disc_versions = self.closing(WeightsClient(
            session, self.keys, "discriminator", notices_only=True, on_update=self._on_discriminator_version,
            pinned=self.config.transport.pin_sources))
        if self.alternating:
            # Its hand-overs, served to the discriminator learner's queries from this session,
            # whose id (pinned) is what that learner trusts.
            self.broadcaster = self.closing(PhaseBroadcaster(session, self.keys, self.id, kind=self.kind))
            # Anyone may publish a phase (pub/sub has no trustworthy sender): an explorer phase
            # counts only as the discriminator learner's session's own reply (the iteration is
            # bound to it), and only once its discriminator version is the one the live source
            # serves.
            self.watcher = self.closing(PhaseWatcher(session, self.keys, announcer="discriminator",
                                                     pinned=self.config.transport.pin_sources, only=EXPLORER,
                                                     confirmed=self._phase_confirmed,
                                                     on_unconfirmed=self._on_unconfirmed_phase))

    # -- the loop ----------------------------------------------------------------------------------
    def run(self) -> None:
        if self.alternating:
            # Learn the current phase first: the watcher asks the discriminator learner at once.
            self.pause(LISTEN_ON_START)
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
            if self._steps_assembled() >= self.batch_steps:
                self._update()
            else:
                self._receive()
            self.beat()

    # -- inputs ------------------------------------------------------------------------------------
    def _on_discriminator_version(self, notice: WeightsNotice) -> None:
        if notice.version > self.discriminator_version:
            self.discriminator_version = notice.version
            self._disc_event.set()
        if self.watcher is not None:
            self.watcher.recheck()  # an explorer phase held for this version may count now

    def _phase_confirmed(self, phase: Phase) -> bool:
        """An explorer phase counts once the live discriminator source serves the version it names
        (frozen through the phase: the discriminator publishes only when its own phase ends)."""
        return self.disc_versions is not None and self.disc_versions.version == phase.discriminator_version

    def _on_unconfirmed_phase(self, phase: Phase) -> None:
        # On the phase watcher's thread: keep it short. A version above the one served may
        # be genuine and just ahead of the client's fetch: the client asks the source, which
        # confirms it (the phase is then followed) or not (counted as an unconfirmed claim).
        served = self.disc_versions.version if self.disc_versions is not None else None
        if served is not None and phase.discriminator_version < served:
            self.phases_naming_older += 1
            self._phase_log(logging.WARNING, "phase %s not followed: the live discriminator source serves v%d",
                            phase, served)
        elif self.disc_versions is not None:
            self.disc_versions.claim(phase.discriminator_version, "phase")

    # -- weights -----------------------------------------------------------------------------------
    def on_published(self, version: int) -> None:
        if self._published_ranges and self._published_ranges[-1][1] == version - 1:
            self._published_ranges[-1][1] = version
        else:
            self._published_ranges.append([version, version])
        self._drop_stale()  # the version moved on: the lag rule may refuse what the batch holds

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
        # What the batch holds was collected against another discriminator.
        self.rejected["wrong_discriminator"] += self._discard_batch()
        log.info("explorer phase %s: training %d env steps on segments of discriminator v%d", latest,
                 self.config.schedule.explorer_steps_per_iteration, latest.discriminator_version)

    # -- segments: the batch being assembled -----------------------------------------------------
    def _steps_assembled(self) -> int:
        return sum(segment.num_samples for segment in self.batch)

    def _lag_floor(self) -> int:
        """The oldest explorer version the lag rule allows at this learner's version now."""
        return oldest_fresh_version(self.learner.version, self.max_lag)

    def _drop_stale(self) -> None:
        """Keep in the batch only what the lag rule allows now: the version moves on with every
        update, and what was fresh before it may not be after."""
        floor = self._lag_floor()
        fresh = [segment for segment in self.batch if segment.explorer_version >= floor]
        self.stale_dropped += len(self.batch) - len(fresh)
        self.batch = fresh

    def _discard_batch(self) -> int:
        """Empty the batch; returns how many segments it held."""
        dropped, self.batch = len(self.batch), []
        return dropped

    def _request(self) -> None:
        """Ask the buffer's segment table for what the batch still lacks, none older than the lag
        rule allows at this version, unless a request is in flight (its reply is used as it is)."""
        needed = self.batch_steps - self._steps_assembled()
        count = min(MAX_SEGMENTS_PER_REQUEST, max(1, math.ceil(needed / self._segment_steps_guess)))
        self.segment_client.request(count, self._lag_floor())

    def _receive(self) -> None:
        """Wait for the request in flight (sending one if none) and add what it brought to the batch."""
        self._request()
        reply = self.segment_client.receive()
        if isinstance(reply, NoReply):
            if reply.bad_reply:
                self.rejected["bad_reply"] += 1
                self._log(logging.WARNING, "bad segment reply: %s", reply)
            else:
                self._log(logging.INFO, "no segments from the buffer: %s", reply)
            self.pause(self.segment_client.backoff_s(reply))
            return
        self.rejected["buffer_stale"] += reply.dropped_stale
        if reply.status != "ok":
            self.pause(self.segment_client.backoff_s(reply))  # no fresh segments yet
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
        if version < self._lag_floor():  # asked for before an update moved the version on
            self.stale_dropped += 1
            return
        self.batch.append(segment)

    def _take_batch(self) -> list[Segment]:
        """The oldest segments of the batch up to batch_steps env steps (one larger than that comes
        alone); the rest starts the next batch."""
        count = steps = 0
        for segment in self.batch:
            if count and steps + segment.num_samples > self.batch_steps:
                break
            count += 1
            steps += segment.num_samples
            if steps >= self.batch_steps:
                break
        taken, self.batch = self.batch[:count], self.batch[count:]
        return taken

    def _update(self) -> None:
        self._drop_stale()  # the lag rule at the version this update trains from
        if self._steps_assembled() < self.batch_steps:
            return  # what is left waits for more
        taken = self._take_batch()
        version = self.learner.version
        lags = [version - item.explorer_version for item in taken]
        steps = sum(item.num_samples for item in taken)
        # Ask for the next batch now: the reply travels while this update runs.
        self._request()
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
        self.rejected["wrong_discriminator"] += self._discard_batch()  # the next phase has another
        self.checkpoint()  # the hand-over survives a restart
        self.broadcaster.announce(handover)

    # -- metrics -----------------------------------------------------------------------------------
    def _phases_rejected(self) -> dict[str, Any]:
        # Who said it (the watcher's refusals, common.transport.phase_watcher.REFUSALS), then, for what
        # the discriminator learner itself announced, the version it names.
        by_reason = self.watcher.refused_by_reason() if self.watcher is not None else dict.fromkeys(REFUSALS, 0)
        claims = self.disc_versions.unconfirmed_by_origin() if self.disc_versions is not None else {}
        by_reason.update(unconfirmed=claims.get("phase", 0), older=self.phases_naming_older)
        return {"phases_rejected": sum(by_reason.values()), "phases_rejected_by_reason": by_reason}

    def metrics(self) -> dict[str, Any]:
        now = time.monotonic()
        then, updates_then = self._rate_mark
        self._rate_mark = (now, self.updates)
        elapsed = now - then
        stats = self.last_stats
        # No queue here to overflow ("queue_full" stays 0): requests ask for what the batch lacks.
        rejected = {**self.rejected, "stale": self.stale_dropped, "queue_full": 0}
        client = self.segment_client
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
            "segments_queued": len(self.batch),
            "steps_queued": self._steps_assembled(),
            "requests": client.sent if client is not None else 0,
            "request_failures": client.no_reply if client is not None else 0,
            "empty_replies": client.refused if client is not None else 0,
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
                **self._phases_rejected(),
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
