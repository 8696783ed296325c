"""The paper's All-in-one baseline in evaluation: one policy that both moves and names the object.

An all-in-one explorer is `common.nets.networks.Explorer` with `predictions` = the number of objects:
actions 0-3 are the moves, action 4 + k says "object k" (`tandem train --preset all-in-one`
trains one; common/training/actor_core.py has the training episode). Evaluated with

    tandem eval --explorer all-in-one --explorer-checkpoint runs/all-in-one/checkpoints/explorer.pt

it takes its most probable action, with the authors' rule for moves that `ppo` follows: a move
into a known contact cell or off the grid gives way to the next most probable action (which may
be a prediction). `--stochastic` samples from the policy instead, as in training. A prediction
ends the trial, a success when it names the object; a trial that reaches the action limit ends
without one (prediction -1, a failure). There is no discriminator: the summary names
`NO_DISCRIMINATOR`. Trials are paired with every other method's (same seeds, objects, poses and
noise), and #actions counts moves, as for every other method (the prediction is not a touch).
"""

from __future__ import annotations

import numpy as np

from common.config.schema import WorldConfig
from common.evaluation.records import TrialRecord, flip_entry, trial_seed
from common.sim.grid import CONTACT, NUM_MOVES
from common.threads import limit_compute_threads

ALL_IN_ONE = "all-in-one"  # the explorer's name in tandem eval and in eval summaries
NO_DISCRIMINATOR = "none"  # the discriminator's name beside it
NO_PREDICTION = -1  # a trial that reached the action limit without naming an object


class AllInOnePolicy:
    """Actions of an all-in-one explorer checkpoint for a batch of grids (with the marker)."""

    def __init__(self, checkpoint: str, num_classes: int, num_envs: int, seed: int | None = None,
                 device: str = "cpu", deterministic: bool = True):
        # torch, imported where a policy is built: `trials` imports this module for ALL_IN_ONE.
        from common.agents.ppo_explorer import PPOExplorer

        # PPOExplorer loads the checkpoint and gives the softmax over all of its actions.
        self.network = PPOExplorer(num_envs, checkpoint=checkpoint, device=device, seed=seed)
        predictions = self.network.meta.predictions
        if predictions == 0:
            raise ValueError(f"{checkpoint} is an explorer with moves only; an all-in-one explorer also names "
                             f"the object (train one with tandem train --preset all-in-one)")
        if predictions != num_classes:
            raise ValueError(f"{checkpoint} names {predictions} objects; this object set has {num_classes}")
        self.deterministic = deterministic
        self.rng = np.random.default_rng(seed)

    def act(self, grids: np.ndarray, positions: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(actions (B,) int64: a move 0-3 or 4 + object, the policy's probability of each (B,))."""
        from common.agents.explorer_base import OFF_GRID, neighbour_values

        probs, _ = self.network.policy(grids)
        rows = np.arange(len(probs))
        if not self.deterministic:
            cumulative = np.cumsum(probs, axis=1)
            draws = self.rng.random(len(probs)) * cumulative[:, -1]
            actions = np.minimum((draws[:, None] >= cumulative).sum(axis=1), probs.shape[1] - 1)
            return actions, probs[rows, actions]
        values = neighbour_values(grids, positions)
        ruled_out = np.zeros(probs.shape, dtype=bool)
        ruled_out[:, :NUM_MOVES] = (values == CONTACT) | (values == OFF_GRID)
        # The most probable action not ruled out; a prediction never is, so there always is one.
        actions = np.where(ruled_out, -1.0, probs).argmax(axis=1)
        return actions, probs[rows, actions]


def run_chunk(spec, trial_ids: list[int], keep_grids: set[int], stop=None) -> list[TrialRecord]:
    """`common.evaluation.trials._run_chunk` for the all-in-one explorer: some trials in this process,
    with a vectorised env; returns their `TrialRecord`s (those finished by then when `stop` is set)."""
    from common.sim.env import FingerVecEnv  # PyBullet: loaded by the workers that play trials

    limit_compute_threads(1)  # one worker per core
    world = WorldConfig(sensor_noise=spec.noise, max_actions=spec.max_actions, sensor=spec.sensor)
    num_envs = max(1, min(spec.envs_per_worker, len(trial_ids)))
    env = FingerVecEnv(num_envs, spec.objects, world)
    policy = AllInOnePolicy(
        spec.explorer_checkpoint, env.object_set.num_classes, num_envs,
        # Sampling gets a stream apart from every trial's episode seed, as evaluation's explorers do.
        seed=int(np.random.SeedSequence([spec.seed, trial_ids[0], 0xE7]).generate_state(1)[0]),
        device=spec.device, deterministic=not spec.stochastic,
    )
    pending = list(trial_ids)
    slot_trial = [-1] * num_envs
    records = []

    def start(slot: int) -> None:
        slot_trial[slot] = pending.pop(0)
        env.reset(slot, seed=trial_seed(spec.seed, slot_trial[slot]))

    for slot in range(num_envs):
        start(slot)
    while stop is None or not stop.is_set():
        active = np.array([s for s in range(num_envs) if slot_trial[s] >= 0], dtype=np.int64)
        if len(active) == 0:
            break
        actions, chosen = policy.act(env.grids[active], env.positions[active])
        predicting = actions >= NUM_MOVES
        if not predicting.all():
            env.step(actions[~predicting], active[~predicting])
        for row, slot in enumerate(active.tolist()):
            episode = env.episodes[slot]
            if not (predicting[row] or episode.truncated):
                continue
            prediction = int(actions[row]) - NUM_MOVES if predicting[row] else NO_PREDICTION
            trial = slot_trial[slot]
            records.append(TrialRecord(
                trial=trial, object=episode.pose.label, prediction=prediction,
                success=prediction == episode.pose.label, actions=episode.actions, explored=episode.explored,
                confidence=float(chosen[row]) if predicting[row] else 0.0, yaw_deg=episode.pose.yaw_deg,
                final_grid=episode.grid[0].tolist() if trial in keep_grids else None,
                **(flip_entry(episode) if trial in keep_grids else {}),
            ))
            slot_trial[slot] = -1
            if pending:
                start(slot)
    env.close()
    return records
