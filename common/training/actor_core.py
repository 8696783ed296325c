"""The actor's algorithm, without any transport: K envs, batched explorer and discriminator.

One `step()` advances every env by one move, following the authors' loop: the discriminator
judges the grid before the move (marker removed); the explorer picks the move from the grid
with the marker; the move is made; when the confidence exceeded the threshold, or the episode
reached its action limit, the episode ends after that move, with reward 1 for a confident end
(the paper's sparse reward, blind to correctness; with `ppo.reward = "correct"`, only for a
confident end whose prediction is right) and 0 otherwise. With `ppo.true_class_gain` above 0 each
move also pays that weight times the rise, across the move, of the discriminator's probability
of the true object: the grid after the move is judged right away (the judgement the next step
would have made anyway), so the dense reward costs no extra discriminator passes.

What comes out goes to an `ActorSink`:
- labelled grids: the discriminator's input after each move that revealed a new pixel, with the
  true label (the authors pushed only those), batched as the wire's `GridBatch`, the one record
  of them up to the buffer's store (in process too);
- PPO segments of `segment_length` steps of all K envs, with the bootstrap value, as the
  wire's `Segment` (the one record of a segment, in process too);
- one record per finished episode.

Inference: a "window" explorer and a "sparse" discriminator are evaluated by the numpy
evaluators of `common.nets.incremental`, which follow each episode's cell changes (same outputs as the
torch modules, for a few microseconds per env step); any other architecture runs its torch module
on the batch. The discriminator runs only for envs whose view changed since its last judgement
(`common.agents.judging.EpisodeJudge`, which also holds the end rule, shared with `tandem eval`).

Weights arrive through `set_explorer_weights` / `set_discriminator_weights` with a version.
Until explorer weights exist the actor moves at random and publishes no PPO segments (there
is no policy whose log-probabilities they would carry); until discriminator weights exist no
episode ends early, so the first episodes are the paper's random, up-to-2,000-action ones that
fill the initial buffer.

Modes (common/config/modes.py), besides the paper's co-training:
- a fixed explorer (`actor.explorer` = random, not-go-back, info-gain, edge) drives the episodes
  instead of the policy: grids are published as usual, no segments (nothing trains a policy).
  Info-gain asks the current discriminator, so until its weights exist the moves are random;
- `episode.discriminator = "icp"` (PPO-ICP): ICP judges the grids instead of a learned
  discriminator, with the same threshold; no grids are published (nothing trains on them);
- `ppo.teacher` (kickstarting): while the explorer version is below `ppo.teacher_updates`, the
  teacher (a fixed explorer, told the moves the policy actually made) names its move in every
  state the policy visits; segments carry it in `teacher_actions` for the learner's imitation loss;
- `actor.guest_envs` (common.training.guests): more envs beside the policy's, driven by fixed
  explorers in turn, whose grids train the discriminator on other paths; no segments;
- `episode.discriminator = "all-in-one"`: the explorer has a prediction action per object
  beside its moves. A prediction ends the episode without a move, with reward 1 only when it
  names the object; no grids are published. An episode that reaches the action limit ends
  without a prediction (recorded as -1, a failure).

The actor service (services/actor) and the in-process runner both drive this class.
"""

from __future__ import annotations

import itertools
import time
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np
import torch

from common.config.modes import all_in_one, episode_judge, teacher_weight, trains_discriminator, trains_explorer
from common.config.schema import TandemConfig
from common.agents.discriminators import CNNDiscriminator, make_discriminator
from common.agents.judging import EpisodeJudge
from common.sim.env import FingerVecEnv
from common.agents.explorers import make_explorer
from common.sim.grid import CELLS_PER_GRID, FREE, NUM_MOVES, strip_marker
from common.nets.incremental import (
    INCREMENTAL_DISCRIMINATORS,
    INCREMENTAL_EXPLORERS,
    CellChanges,
    IncrementalDiscriminator,
    IncrementalWindowExplorer,
)
from common.nets.networks import build_discriminator, build_explorer, resolve_device
from common.training.guests import GuestLane
from common.training.ppo import PolicyActor, confidence_reward
from common.transport.messages import NO_TEACHER, GridBatch, Segment, episode_id

NO_WEIGHTS = 0  # version of a module that has not received weights yet: the wire's, learners never publish 0
NO_PREDICTION = -1  # an all-in-one episode that reached the action limit without naming an object


@dataclass
class EpisodeRecord:
    episode_id: int
    label: int
    prediction: int
    confidence: float
    success: bool
    actions: int
    explored: int
    confident: bool  # ended by the discriminator (else by the action limit)
    explorer_version: int
    discriminator_version: int


class ActorSink(Protocol):
    def grids(self, batch: GridBatch) -> None: ...
    def segment(self, segment: Segment) -> None: ...
    def episode(self, record: EpisodeRecord) -> None: ...


@dataclass
class ActorStats:
    env_steps: int = 0
    guest_env_steps: int = 0
    episodes: int = 0
    grids: int = 0
    segments: int = 0
    started: float = field(default_factory=time.monotonic)


class ActorCore:
    def __init__(self, config: TandemConfig, actor_id: str, sink: ActorSink, seed: int | None = None,
                 device: str | None = None):
        self.config = config
        self.actor_id = actor_id
        self.sink = sink
        self.num_envs = config.actor.num_envs
        self.threshold = config.episode.confidence_threshold
        self.reward_correct_only = config.ppo.reward == "correct"
        self.true_class_gain = float(config.ppo.true_class_gain)
        self.segment_length = config.actor.segment_length
        self.grid_batch = config.actor.publish_grids_every
        self.device = resolve_device(device or config.network.device)
        self.env = FingerVecEnv(
            self.num_envs, config.objects.set, config.world, seed=seed,
            cache_dir=config.objects.resolved_cache_dir(), reference_dir=config.objects.resolved_reference_dir(),
        )
        self.num_classes = self.env.object_set.num_classes
        self.rng = np.random.default_rng(seed)
        self.learns_explorer = trains_explorer(config)
        self.publishes_grids = trains_discriminator(config)  # only a discriminator learner needs them
        self.predictions = self.num_classes if all_in_one(config) else 0
        self.policy = PolicyActor(build_explorer(config.network.explorer_arch, self.predictions).to(self.device),
                                  self.device)
        self.discriminator = CNNDiscriminator(
            build_discriminator(config.network.discriminator_arch, self.num_classes).to(self.device), self.device
        )
        # PPO-ICP: a discriminator that needs no weights (ICP) ends the episodes in place of the
        # learned one, so it judges from the first step.
        judge = episode_judge(config)
        self.fixed_discriminator = (None if judge is None
                                    else make_discriminator(judge, self.env.object_set, world=config.world))
        # A fixed explorer of its own, seeded apart from the envs and the random moves.
        self.fixed_explorer = None
        if not self.learns_explorer:
            self.fixed_explorer = make_explorer(
                config.actor.explorer, self.num_envs,
                seed=None if seed is None else int(np.random.SeedSequence([seed, 0xF1]).generate_state(1)[0]),
                discriminator=self.discriminator,
            )
        # Kickstarting: a fixed explorer of its own names its move in the policy's states.
        self.teacher = None
        if self.learns_explorer and config.ppo.teacher:
            self.teacher = make_explorer(
                config.ppo.teacher, self.num_envs,
                seed=None if seed is None else int(np.random.SeedSequence([seed, 0x7E]).generate_state(1)[0]),
            )
        incremental = config.actor.incremental_inference
        self.fast_explorer = (IncrementalWindowExplorer(self.num_envs, self.policy.module)
                              if incremental and config.network.explorer_arch in INCREMENTAL_EXPLORERS else None)
        self.fast_discriminator = (IncrementalDiscriminator(self.num_envs, self.discriminator.module)
                                   if incremental and self.publishes_grids
                                   and config.network.discriminator_arch in INCREMENTAL_DISCRIMINATORS
                                   else None)
        self.explorer_version = NO_WEIGHTS
        self.discriminator_version = NO_WEIGHTS
        self.stats = ActorStats()
        self._episode_counter = itertools.count()
        self.guests = None
        if config.actor.guest_envs and self.publishes_grids:
            self.guests = GuestLane(
                config, config.actor.guest_envs, self.discriminator,
                incremental=self.fast_discriminator is not None,
                seed=None if seed is None else int(np.random.SeedSequence([seed, 0x6E]).generate_state(1)[0]),
            )
            self.guest_episode_id = np.array([self._new_episode_id() for _ in range(self.guests.num_envs)],
                                             dtype=np.int64)
        self.episode_id = np.zeros(self.num_envs, dtype=np.int64)
        # The discriminator's last judgement of each env and the end rule, shared with the
        # evaluation's loop (common.agents.judging).
        self.judgements = EpisodeJudge(self.num_envs, self.num_classes, self.threshold)
        # With the dense reward: the discriminator's probability of the true object in each env's
        # last judgement (0 until a discriminator judges).
        self.true_probability = np.zeros(self.num_envs)
        for index in range(self.num_envs):
            self._start_episode(index)
        self._reset_segment()
        self._pending: list[tuple] = []  # grids waiting to be batched
        self._pending_count = 0

    # -- weights ---------------------------------------------------------------------------------
    def set_explorer_weights(self, version: int, state_dict: Mapping) -> None:
        self.policy.set_weights(state_dict)
        if self.fast_explorer is not None:
            self.fast_explorer.load(self.policy.module)
            self.fast_explorer.rebuild_all(self.env.grids)
        changed = int(version) != self.explorer_version
        self.explorer_version = int(version)
        if changed:
            # Steps already in the segment were made by the previous policy: start a fresh one so
            # that a segment's version says exactly which weights produced every step in it.
            self._reset_segment()

    def set_discriminator_weights(self, version: int, state_dict: Mapping) -> None:
        self.discriminator.set_weights(state_dict)
        if self.fast_discriminator is not None:
            self.fast_discriminator.load(self.discriminator.module)
            self.fast_discriminator.rebuild_all(self.env.grids)
        self.discriminator_version = int(version)
        self.judgements.restart()  # new weights: every cached judgement is out of date
        if self.guests is not None:
            self.guests.weights_changed()

    # -- the loop --------------------------------------------------------------------------------
    def _start_episode(self, index: int) -> None:
        self.env.reset(index)
        self.judgements.restart(index)
        if self.fixed_explorer is not None:
            self.fixed_explorer.reset(index)
        if self.teacher is not None:
            self.teacher.reset(index)
        # A reset rewrites the whole grid: incremental sums start again from it.
        if self.fast_explorer is not None and self.explorer_version != NO_WEIGHTS:
            self.fast_explorer.rebuild((index,), self.env.grids)
        if self.fast_discriminator is not None and self.discriminator_version != NO_WEIGHTS:
            self.fast_discriminator.rebuild((index,), self.env.grids)
        self.episode_id[index] = self._new_episode_id()

    def _new_episode_id(self) -> int:
        # Unique across actors: the wire's id mixes a hash of the actor id with a counter.
        return episode_id(self.actor_id, next(self._episode_counter))

    def _reset_segment(self) -> None:
        T, K = self.segment_length, self.num_envs
        self._seg_obs = np.zeros((T, K, 1, 60, 60), dtype=np.uint8)
        self._seg_actions = np.zeros((T, K), dtype=np.int64)
        self._seg_logprobs = np.zeros((T, K), dtype=np.float32)
        self._seg_values = np.zeros((T, K), dtype=np.float32)
        self._seg_rewards = np.zeros((T, K), dtype=np.float32)
        self._seg_dones = np.zeros((T, K), dtype=bool)
        self._seg_teacher = np.full((T, K), NO_TEACHER, dtype=np.int64)
        self._seg_t = 0
        # A segment carries the versions in force at its first step. The explorer version never
        # changes within a segment (see set_explorer_weights); the discriminator's may in the
        # async schedule, and the alternating schedule discards segments begun before its switch.
        self._seg_versions = (self.explorer_version, self.discriminator_version)

    def step(self) -> None:
        env, K = self.env, self.num_envs
        grids = env.grids  # (K, 1, 60, 60), the explorer's view
        if self.fixed_discriminator is not None:
            judging = True
        else:
            judging = self.publishes_grids and self.discriminator_version != NO_WEIGHTS
        learning = self.learns_explorer and self.explorer_version != NO_WEIGHTS
        # The discriminator judges the grid before the move. Its view changes only when a pixel
        # does, so it runs only for those envs and the others reuse their last judgement (exact).
        judgements = self.judgements
        if judging:
            judgements.judge(self._judge)
            confidence, prediction = judgements.confidence, judgements.prediction
            if self.true_class_gain:
                # The judgements move on to the grids after the move before the episodes that
                # end are recorded with these: keep copies.
                confidence, prediction = confidence.copy(), prediction.copy()
        else:
            confidence = np.full(K, 1.0 / self.num_classes)
            prediction = self.rng.integers(self.num_classes, size=K)
        confident = judgements.confident(confidence)
        predicting = None  # all-in-one: the envs whose action names an object instead of moving
        if learning:
            if self.fast_explorer is not None:
                moves, logprobs, values = self.fast_explorer.act(env.positions, self.rng)
            else:
                moves, logprobs, values = self.policy.act(grids)
            t = self._seg_t
            probability_before = self.true_probability.copy() if self.true_class_gain else None
            if self.teacher is not None and teacher_weight(self.config.ppo, self.explorer_version) > 0:
                self._seg_teacher[t] = self.teacher.act(grids, env.positions)
                self.teacher.observe(moves)  # it follows where the policy went, not where it would have
            self._seg_obs[t] = grids
            self._seg_actions[t] = moves
            self._seg_logprobs[t] = logprobs
            self._seg_values[t] = values
            if self.predictions:
                predicting = moves >= NUM_MOVES
                prediction = np.where(predicting, moves - NUM_MOVES, NO_PREDICTION)
                confidence = np.where(predicting, np.exp(logprobs), 0.0)  # the policy's belief in it
                confident = predicting
        elif self.fixed_explorer is not None and (self.fixed_explorer.name != "info-gain"
                                                  or self.discriminator_version != NO_WEIGHTS):
            moves = self.fixed_explorer.act(grids, env.positions)
        else:
            moves = self.rng.integers(NUM_MOVES, size=K)
        if predicting is not None and predicting.any():
            # A prediction is no move: only the others step (the env then reports no change for
            # the predicting envs, which end below).
            movers = np.flatnonzero(~predicting)
            env.step(moves[movers], movers)
        else:
            env.step(moves)
        follow_discriminator = judging and self.fast_discriminator is not None
        follow_explorer = learning and self.fast_explorer is not None
        if follow_discriminator or follow_explorer:
            changes = CellChanges.of_step(env.changed_cells, env.changed_from, grids)
            if follow_discriminator:
                self.fast_discriminator.follow(changes)
            if follow_explorer:
                self.fast_explorer.follow(changes)
        judgements.moved(env.view_changed)
        ended = judgements.ended(confident, env.truncated)
        if learning:
            # An all-in-one guess pays only when right.
            correct = prediction == env.labels if self.reward_correct_only or self.predictions else None
            self._seg_rewards[t] = confidence_reward(confident, correct)
            if probability_before is not None and judging:
                # Judge the grids after the move now (only the envs whose view changed; the next
                # step reuses these judgements), before any reset replaces an ended episode's.
                judgements.judge(self._judge)
                self._seg_rewards[t] += self.true_class_gain * (self.true_probability - probability_before)
            self._seg_dones[t] = ended
        # Grids that revealed a new pixel, before any reset overwrites them.
        if self.publishes_grids:
            revealed = env.revealed.nonzero()[0]
            if len(revealed):
                self._queue_grids(env, self.episode_id, revealed, ended)
        if self.guests is not None:
            self._step_guests()
        if ended.any():
            for index in np.flatnonzero(ended).tolist():
                self._end_episode(index, bool(confident[index]), float(confidence[index]), int(prediction[index]))
        self.stats.env_steps += K
        if learning:
            self._seg_t += 1
            if self._seg_t == self.segment_length:
                self._emit_segment()
        if self._pending_count >= self.grid_batch:
            self.flush_grids()

    def _judge(self, stale: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The most probable object of each env in `stale`, and its probability."""
        if self.fast_discriminator is not None and not self.true_class_gain:
            return self.fast_discriminator.judge(stale)
        if self.fast_discriminator is not None:
            probs = self.fast_discriminator.predict_proba(stale)
        else:
            judge = self.fixed_discriminator if self.fixed_discriminator is not None else self.discriminator
            probs = judge.predict_proba(strip_marker(self.env.grids[stale]))
        if self.true_class_gain:
            self.true_probability[stale] = probs[np.arange(len(stale)), self.env.labels[stale]]
        return probs.argmax(axis=1), probs.max(axis=1)

    def _end_episode(self, index: int, confident: bool, confidence: float, prediction: int) -> None:
        episode = self.env.episodes[index]
        self.sink.episode(EpisodeRecord(
            episode_id=int(self.episode_id[index]), label=episode.pose.label,
            prediction=prediction, confidence=confidence, success=prediction == episode.pose.label,
            actions=episode.actions, explored=episode.explored, confident=confident,
            explorer_version=self.explorer_version, discriminator_version=self.discriminator_version,
        ))
        self.stats.episodes += 1
        self._start_episode(index)

    def _step_guests(self) -> None:
        guests = self.guests
        revealed, ended = guests.step()
        if len(revealed):
            self._queue_grids(guests.env, self.guest_episode_id, revealed, ended)
        for slot in np.flatnonzero(ended).tolist():
            self.guest_episode_id[slot] = self._new_episode_id()
        guests.finish()
        self.stats.guest_env_steps += guests.num_envs

    def _queue_grids(self, env: FingerVecEnv, episode_ids: np.ndarray, rows: np.ndarray, ended: np.ndarray) -> None:
        grids = np.take(env.grids, rows, axis=0)  # a copy; np.take is the fast way to gather rows
        # The discriminator's view: the marker, at the finger's cell, reads free.
        np.put(grids, np.arange(len(rows)) * CELLS_PER_GRID + np.take(env.finger_cells, rows), FREE)
        self._pending.append((
            grids,
            np.take(env.labels, rows).astype(np.int16),
            np.take(episode_ids, rows),
            np.take(env.actions, rows).astype(np.int32),
            np.take(ended, rows),
        ))
        self._pending_count += len(rows)

    def flush_grids(self) -> None:
        if not self._pending:
            return
        parts = list(zip(*self._pending))
        batch = GridBatch(
            grids=np.concatenate(parts[0]), labels=np.concatenate(parts[1]),
            episode_ids=np.concatenate(parts[2]), step_indices=np.concatenate(parts[3]),
            episode_end=np.concatenate(parts[4]), num_classes=self.num_classes,
            object_set=self.env.object_set.spec,
            explorer_version=self.explorer_version, discriminator_version=self.discriminator_version,
        )
        self._pending.clear()
        self._pending_count = 0
        self.stats.grids += len(batch)
        self.sink.grids(batch)

    def _emit_segment(self) -> None:
        if self.fast_explorer is not None:
            bootstrap_values = self.fast_explorer.forward(self.env.positions)[1].astype(np.float32)
        else:
            bootstrap_values = self.policy.value(self.env.grids).astype(np.float32)
        explorer_version, discriminator_version = self._seg_versions
        segment = Segment(
            obs=self._seg_obs, actions=self._seg_actions, logprobs=self._seg_logprobs,
            values=self._seg_values, rewards=self._seg_rewards, dones=self._seg_dones,
            bootstrap_values=bootstrap_values, bootstrap_dones=self._seg_dones[-1].copy(),
            teacher_actions=self._seg_teacher if self.teacher is not None else None,
            explorer_version=explorer_version, discriminator_version=discriminator_version,
        )
        self._reset_segment()
        self.stats.segments += 1
        self.sink.segment(segment)

    def close(self) -> None:
        self.flush_grids()
        self.env.close()
        if self.guests is not None:
            self.guests.close()
