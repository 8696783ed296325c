"""Guest envs: episodes an actor runs beside the policy's, driven by fixed explorers.

A discriminator trained only on its own explorer's grids trusts itself only there: driven by
`info-gain`, `not-go-back` or `random`, most of its confident verdicts were wrong (issue 17). The
guest envs show it other paths. Each actor steps `actor.guest_envs` more envs, each episode of
which is driven by the next of `actor.guest_explorers` in turn; their grids are labelled and
published with the policy's (the same record, the same buffer), and they end by the same rule as
every episode, the discriminator's confidence or the action cap, so that what the discriminator
learns from is what those explorers show it in evaluation. They make no PPO segments: the policy
did not choose their moves.

The lane keeps its own env, judge and (for the "sparse" discriminator) incremental evaluator,
because its envs are not the policy's; the discriminator's weights are the actor's.
"""

from __future__ import annotations

import numpy as np

from common.agents.discriminators import CNNDiscriminator
from common.agents.explorers import make_explorer
from common.agents.judging import EpisodeJudge
from common.config.schema import TandemConfig
from common.nets.incremental import CellChanges, IncrementalDiscriminator
from common.sim.env import FingerVecEnv
from common.sim.grid import strip_marker


class GuestLane:
    """`num_envs` envs whose episodes fixed explorers drive in turn; see the module docstring."""

    def __init__(self, config: TandemConfig, num_envs: int, discriminator: CNNDiscriminator,
                 incremental: bool, seed: int | None = None):
        self.names = tuple(config.actor.guest_explorers)
        self.num_envs = num_envs
        self.env = FingerVecEnv(
            num_envs, config.objects.set, config.world, seed=seed,
            cache_dir=config.objects.resolved_cache_dir(), reference_dir=config.objects.resolved_reference_dir(),
        )
        self.discriminator = discriminator
        self.fast = IncrementalDiscriminator(num_envs, discriminator.module) if incremental else None
        seeds = np.random.SeedSequence(seed).spawn(len(self.names))
        # One instance of each explorer over all the lane's slots: each keeps per-slot state.
        # Info-gain asks the incremental evaluator, which follows these very slots, when there is one.
        judge_for_explorers = self.fast if self.fast is not None else discriminator
        self.explorers = [make_explorer(name, num_envs, seed=int(s.generate_state(1)[0]),
                                        discriminator=judge_for_explorers)
                          for name, s in zip(self.names, seeds)]
        self.driver = np.zeros(num_envs, dtype=np.int64)  # which explorer drives each slot's episode
        self._next_driver = 0
        self.judge = EpisodeJudge(num_envs, self.env.object_set.num_classes, config.episode.confidence_threshold)
        self.has_weights = False
        self.episodes = np.zeros(len(self.names), dtype=np.int64)  # finished episodes per explorer
        self.successes = np.zeros(len(self.names), dtype=np.int64)  # ... that named the object right
        # The last step's (ended slots, predictions), which `finish` counts and restarts.
        self._outcomes = (np.zeros(num_envs, dtype=bool), np.zeros(num_envs, dtype=np.int64))
        for slot in range(num_envs):
            self.start(slot)

    def start(self, slot: int) -> None:
        self.env.reset(slot)
        self.driver[slot] = self._next_driver
        self._next_driver = (self._next_driver + 1) % len(self.names)
        self.explorers[self.driver[slot]].reset(slot)
        self.judge.restart(slot)
        if self.fast is not None and self.has_weights:
            self.fast.rebuild((slot,), self.env.grids)

    def weights_changed(self) -> None:
        """The actor loaded new discriminator weights into the shared module."""
        self.has_weights = True
        if self.fast is not None:
            self.fast.load(self.discriminator.module)
            self.fast.rebuild_all(self.env.grids)
        self.judge.restart()

    def _judge(self, slots: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        if self.fast is not None:
            return self.fast.judge(slots)
        probs = self.discriminator.predict_proba(strip_marker(self.env.grids[slots]))
        return probs.argmax(axis=1), probs.max(axis=1)

    def step(self) -> tuple[np.ndarray, np.ndarray]:
        """One move in every guest env. Returns (slots that revealed a pixel, which slots ended),
        for the caller to publish the grids of, before `finish` starts the ended slots again."""
        env = self.env
        if self.has_weights:
            self.judge.judge(self._judge)
            confidence, prediction = self.judge.confidence, self.judge.prediction
        else:  # before any weights, as the actor's own envs: no judgement, episodes run to the cap
            confidence = np.zeros(self.num_envs)
            prediction = np.zeros(self.num_envs, dtype=np.int64)
        confident = self.judge.confident(confidence) if self.has_weights else np.zeros(self.num_envs, dtype=bool)
        moves = np.zeros(self.num_envs, dtype=np.int64)
        grids, positions = env.grids, env.positions
        for index, explorer in enumerate(self.explorers):
            slots = np.flatnonzero(self.driver == index)
            if len(slots):
                if explorer.name == "info-gain" and not self.has_weights:
                    moves[slots] = explorer.rng.integers(4, size=len(slots))
                else:
                    moves[slots] = explorer.act(grids[slots], positions[slots], slots)
        env.step(moves)
        if self.fast is not None and self.has_weights:
            self.fast.follow(CellChanges.of_step(env.changed_cells, env.changed_from, env.grids))
        self.judge.moved(env.view_changed)
        ended = self.judge.ended(confident, env.truncated)
        self._outcomes = (ended, prediction.copy())
        return env.revealed.nonzero()[0], ended

    def finish(self) -> int:
        """Count and restart the episodes the last step ended; returns how many ended."""
        ended, prediction = self._outcomes
        slots = np.flatnonzero(ended)
        labels = self.env.labels
        for slot in slots.tolist():
            driver = self.driver[slot]
            self.episodes[driver] += 1
            self.successes[driver] += int(prediction[slot] == labels[slot])
            self.start(slot)
        return len(slots)

    def close(self) -> None:
        self.env.close()
