"""Co-training in one process, without Zenoh: the same components as the services, wired directly.

For debugging and unit tests, as Acme keeps its single-process runner next to its distributed
one. Data flow and decisions mirror the services exactly:

    ActorCore --grids--> GridTable --samples (its rate limiter)--> DiscriminatorLearner
              --segments--> SegmentTable (its lag rule) ----------> ExplorerLearner
    learners --versioned weights--> ActorCore

The two tables are the buffer service's own (`common.replay.grid_table`,
`common.replay.segment_table`), so they insert, sample, evict and refuse alike.

Schedules:
- async: after every actor step, the discriminator learner takes as many steps as the
  sample-to-insert limiter allows, and the explorer learner updates whenever a full PPO batch
  of fresh segments is queued.
- alternating (the paper's Alg. 1): once the initial random buffer is full, the discriminator
  runs a `DiscriminatorIteration` (`epochs_per_iteration` epochs, keeping its best held-out
  epoch) while the explorer waits; then the explorer trains `explorer_steps_per_iteration` env
  steps against the frozen discriminator, pushing grids to the buffer; repeat.

The explorer's first weights are published only after the discriminator's first, so that until
then actors random-walk and fill the buffer, as in the paper.

`tandem train --in-process` runs `train_for`: the same co-training for a wall-clock duration, with
the services' cadence (weights to the actor every ``learner.publish_interval`` seconds, checkpoints
every ``learner.checkpoint_interval`` seconds and at the end, in the learners' own checkpoint
files, so `tandem eval` and a later distributed `tandem train` read them). It resumes both
learners from those files; the grid table keeps no files here (the buffer service's snapshot
and journal are the distributed mode's).
"""

from __future__ import annotations

import time
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np

from common.training.actor_core import ActorCore, EpisodeRecord
from common.config.schema import TandemConfig
from common.replay.grid_table import GridTable
from common.replay.segment_table import SegmentTable
from common.training.discriminator import DiscriminatorIteration
from common.training.learners import DiscriminatorLearner, ExplorerLearner
from common.transport.messages import GridBatch, SampleReply, Segment


@dataclass
class LocalSink:
    """The actor's output, straight into the tables, as the buffer's subscribers take it."""

    segment_table: SegmentTable
    grid_table: GridTable | None = None  # made once the actor has loaded the object set it checks against
    episodes: deque = field(default_factory=lambda: deque(maxlen=100))

    def grids(self, batch: GridBatch) -> None:
        self.grid_table.insert(batch)

    def segment(self, segment: Segment) -> None:
        self.segment_table.insert(segment)

    def episode(self, record: EpisodeRecord) -> None:
        self.episodes.append(record)


def summarize_episodes(episodes) -> dict:
    if not episodes:
        return {"episodes": 0}
    return {
        "episodes": len(episodes),
        "success_rate": float(np.mean([e.success for e in episodes])),
        "episode_length": float(np.mean([e.actions for e in episodes])),
        "confident_rate": float(np.mean([e.confident for e in episodes])),
    }


class InProcessTrainer:
    def __init__(self, config: TandemConfig, seed: int = 0, checkpoint_dir=None, device: str | None = None):
        self.config = config
        self.segments = SegmentTable.from_config(config.buffer)
        self.sink = LocalSink(self.segments)
        self.actor = ActorCore(config, f"inprocess-{seed}", self.sink, seed=seed, device=device)
        object_set = self.actor.env.object_set
        # Rate limited in the async schedule only, as the buffer samples (schedule.mode).
        self.grids = GridTable(config, object_set, seed=seed)
        self.sink.grid_table = self.grids
        self.discriminator = DiscriminatorLearner(config, object_set, checkpoint_dir, device)
        self.explorer = ExplorerLearner(config, object_set, checkpoint_dir, device)
        self.ppo_batch = config.ppo.num_envs * config.ppo.steps_per_env
        self.history: list[dict] = []
        self._disc_steps_since_publish = 0

    # -- publication: what the services do over Zenoh ------------------------------------------------
    def publish_discriminator(self) -> None:
        self.discriminator.bump_version()
        self.actor.set_discriminator_weights(self.discriminator.version, self.discriminator.weights())
        if self.explorer.version == 0:
            # First discriminator weights: now the explorer's rewards mean something.
            self.publish_explorer(bump=True)

    def publish_explorer(self, bump: bool = False) -> None:
        if bump:
            self.explorer.bump_version()
        self.segments.set_current_version(self.explorer.version)
        self.actor.set_explorer_weights(self.explorer.version, self.explorer.weights())

    # -- learner steps ---------------------------------------------------------------------------------
    def discriminator_step(self) -> int | None:
        """One batch, when the grid table grants it (its sample-to-insert limiter); the steps taken
        (None: not granted)."""
        reply = self.grids.sample(self.config.discriminator.batch_size, "train")
        if reply.status != "ok":
            return None
        return self.discriminator.train_on(reply)

    def explorer_update(self, required_discriminator: int | None = None) -> dict | None:
        if self.explorer.version == 0 or self.segments.steps_held() < self.ppo_batch:
            return None
        taken = self.segments.take(max_steps=self.ppo_batch)
        segments = [s for s in taken
                    if required_discriminator is None or s.discriminator_version == required_discriminator]
        if not segments:
            return None
        stats = self.explorer.update(segments)
        self.publish_explorer()
        return stats

    def _holdout_sample(self, count: int = 2048) -> SampleReply | None:
        reply = self.grids.sample(count, "holdout")
        return reply if reply.status == "ok" else None  # else the held-out split is empty

    def holdout_accuracy(self, count: int = 2048) -> float | None:
        holdout = self._holdout_sample(count)
        return None if holdout is None else self.discriminator.evaluate(holdout)["accuracy"]

    # -- schedules -------------------------------------------------------------------------------------
    def run(self, env_steps: int, log=None, publish_every: int = 50) -> list[dict]:
        """Co-train for `env_steps` actor env steps; the async schedule publishes the
        discriminator every `publish_every` of its steps."""
        def done() -> bool:
            return self.actor.stats.env_steps >= env_steps

        if self.config.schedule.mode == "alternating":
            return self._run_alternating(done, log)
        report_every = max(1000, env_steps // 20)
        next_report = [0]

        def report_due() -> bool:
            if self.actor.stats.env_steps < next_report[0]:
                return False
            next_report[0] += report_every
            return True

        return self._run_async(done, log, lambda steps_since: steps_since >= publish_every, report_due)

    def run_for(self, seconds: float, log=None, stop: Callable[[], bool] = lambda: False,
                report_every_s: float = 60.0, clock: Callable[[], float] = time.monotonic) -> list[dict]:
        """Co-train for `seconds` of wall clock or until `stop()` says so, as the services do:
        the discriminator's weights reach the actor every learner.publish_interval seconds."""
        end = clock() + seconds
        interval = self.config.learner.publish_interval
        last_publish = [clock()]
        next_report = [clock()]

        def done() -> bool:
            return clock() >= end or stop()

        def publish_due(_steps_since: int) -> bool:
            if clock() - last_publish[0] < interval:
                return False
            last_publish[0] = clock()
            return True

        def report_due() -> bool:
            if clock() < next_report[0]:
                return False
            next_report[0] = clock() + report_every_s
            return True

        if self.config.schedule.mode == "alternating":
            return self._run_alternating(done, log)
        return self._run_async(done, log, publish_due, report_due)

    def _report(self, log, **extra) -> None:
        row = {
            "env_steps": self.actor.stats.env_steps,
            "buffer": len(self.grids),
            "explorer_version": self.explorer.version,
            "discriminator_version": self.discriminator.version,
            **summarize_episodes(self.sink.episodes),
            **extra,
        }
        self.history.append(row)
        if log:
            log(row)

    def _run_async(self, done: Callable[[], bool], log, publish_due: Callable[[int], bool],
                   report_due: Callable[[], bool]) -> list[dict]:
        while not done():
            self.actor.step()
            while self.discriminator_step() is not None:
                self._disc_steps_since_publish += 1
                if publish_due(self._disc_steps_since_publish):
                    self._disc_steps_since_publish = 0
                    self.publish_discriminator()
            self.explorer_update()
            if report_due():
                self._report(log, holdout_accuracy=self.holdout_accuracy())
        self.actor.flush_grids()
        self._report(log, holdout_accuracy=self.holdout_accuracy())
        return self.history

    def _run_alternating(self, done: Callable[[], bool], log) -> list[dict]:
        schedule = self.config.schedule
        # The initial buffer, collected by the random explorer with episodes up to max_actions.
        while len(self.grids) < schedule.initial_random_grids and not done():
            self.actor.step()
        self.actor.flush_grids()
        while not done():
            self._train_discriminator_iteration()
            self.publish_discriminator()
            frozen = self.discriminator.version
            target = self.actor.stats.env_steps + schedule.explorer_steps_per_iteration
            while self.actor.stats.env_steps < target and not done():
                self.actor.step()
                self.explorer_update(required_discriminator=frozen)
            self.actor.flush_grids()
            self._report(log, holdout_accuracy=self.holdout_accuracy())
        return self.history

    def _train_discriminator_iteration(self) -> None:
        """The authors' iteration (`DiscriminatorIteration`, as the service runs it): fresh Adam,
        the previous weights, keep the best epoch on held-out grids drawn once for all its epochs."""
        holdout = self._holdout_sample()
        iteration = DiscriminatorIteration(self.discriminator.trainer, self.config.discriminator,
                                           train_size=self.grids.split_size("train"))
        iteration.run(
            draw=lambda grids, _following: self.grids.sample(grids, "train"),  # unlimited: alternating
            evaluate=lambda: None if holdout is None else self.discriminator.evaluate(holdout)["accuracy"],
        )

    # -- checkpoints: the learners' own files, as the learner services write them ----------------------
    def resume(self) -> list[str]:
        """Load each learner's newest readable checkpoint and hand its weights to the actor, as a
        restarted learner service would publish them; returns what was resumed, for the log."""
        resumed = []
        if self.discriminator.resume():
            resumed.append(f"discriminator v{self.discriminator.version} from {self.discriminator.resumed_from}")
            self.actor.set_discriminator_weights(self.discriminator.version, self.discriminator.weights())
        if self.explorer.resume():
            resumed.append(f"explorer v{self.explorer.version} from {self.explorer.resumed_from}")
            if self.discriminator.version > 0:  # else the first discriminator publication sends it
                self.publish_explorer()
        return resumed

    def save(self) -> list[Path]:
        """Both learners' checkpoints (each keeps its last good generations)."""
        return [self.discriminator.save(), self.explorer.save()]

    def close(self) -> None:
        self.actor.close()


def progress_line(row: dict, elapsed: float, seconds: float) -> str:
    """One line of `tandem train --in-process` progress, shaped like the launcher's."""
    rate = row["env_steps"] / elapsed if elapsed > 0 else 0.0
    success = f"{row['success_rate']:.1%}" if row.get("episodes") else "-"
    length = f"{row['episode_length']:,.1f}" if row.get("episodes") else "-"
    accuracy = row.get("holdout_accuracy")
    return (f"{time.strftime('%H:%M:%S', time.gmtime(elapsed))} elapsed of {seconds:,.0f} s | "
            f"{rate:,.0f} env steps/s | explorer v{row['explorer_version']}, "
            f"discriminator v{row['discriminator_version']} | success {success}, episode length {length} "
            f"(last {row.get('episodes', 0)}) | {row['buffer']:,} grids held"
            + (f" | holdout accuracy {accuracy:.3f}" if accuracy is not None else ""))


def train_for(config: TandemConfig, checkpoint_dir: Path, seconds: float, out: Callable[[str], None] = print,
              stop: Callable[[], bool] = lambda: False, seed: int = 0, report_every_s: float = 60.0) -> dict:
    """`tandem train --in-process`: resume from `checkpoint_dir`, co-train for `seconds` (or until
    `stop()`), writing checkpoints every learner.checkpoint_interval seconds and at the end, even
    when interrupted. Returns the last progress row."""
    trainer = InProcessTrainer(config, seed=seed, checkpoint_dir=checkpoint_dir)
    started = time.monotonic()
    try:
        for line in trainer.resume():
            out(f"resumed {line}")
        while True:
            slice_s = min(seconds - (time.monotonic() - started), config.learner.checkpoint_interval)
            trainer.run_for(slice_s, stop=stop, report_every_s=report_every_s,
                            log=lambda row: out(progress_line(row, time.monotonic() - started, seconds)))
            if stop() or time.monotonic() - started >= seconds:
                break
            trainer.save()  # the periodic checkpoint; the last one is written below
    finally:
        # Interrupted too (Ctrl-C arrives as KeyboardInterrupt): the weights learned so far are kept.
        saved = trainer.save()
        trainer.close()
    out(f"checkpoints: {', '.join(str(path) for path in saved)}")
    return trainer.history[-1] if trainer.history else {}
