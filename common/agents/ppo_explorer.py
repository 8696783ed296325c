"""The learned explorer: a PPO policy network's moves, with the authors' known-contact rule.

The network comes from an explorer checkpoint (or is given as a module); in evaluation its most
probable move, skipping moves into known contact cells and off the grid (the authors' rule), and
drawn from the policy where an observation comes back (a greedy cycle). Training's actors do not
use this class: they sample from the learner's policy through `common.training.ppo`.
"""

from __future__ import annotations

import hashlib
from typing import Any

import numpy as np
import torch

from common.agents.explorer_base import OFF_GRID, Explorer, neighbour_values
from common.sim.grid import CONTACT, NUM_MOVES


class PPOExplorer(Explorer):
    """A learned policy: an explorer network, forward(grids with marker) -> (logits (B, 4), value (B,)).

    `deterministic=True` (evaluation) takes the most probable move; when that move leads into a
    cell already known to be contact, or off the grid, it takes the next most probable one
    instead (the authors' rule for contact; off-grid moves waste an action the same way). When all
    four are ruled out it takes the most probable in-grid move, which asks the sensor again.
    `deterministic=False` (`tandem eval --stochastic`) samples from the softmax as is, as training does.

    `escape_loops` (on by default when deterministic): the policy sees only the grid with its
    marker, so a greedy policy that meets an observation it has already met in this episode is
    certain to repeat what followed, a cycle that only the action cap ends. Such an episode
    draws its move from the policy's softmax instead (what training does at every step), and
    goes back to the most probable move as soon as the observation is new.
    """

    name = "ppo"

    def __init__(self, num_envs: int, seed: int | None = None, module: torch.nn.Module | None = None,
                 checkpoint: str | None = None, device: Any = "auto", deterministic: bool = True,
                 escape_loops: bool | None = None):
        super().__init__(num_envs, seed)
        # The networks (common.nets), imported by the PPO explorer alone: the fixed ones never need them.
        from common.nets.networks import resolve_device

        self.meta = None
        if module is None:
            if not checkpoint:
                raise ValueError("explorer 'ppo' needs a policy: pass checkpoint=PATH to an explorer checkpoint "
                                 "or a module")
            from common.nets.checkpoint import load_checkpoint

            module, self.meta, _extra = load_checkpoint(checkpoint, kind="explorer", map_location="cpu")
        self.device = device if isinstance(device, torch.device) else resolve_device(device or "auto")
        self.module = module.to(self.device)
        self.module.eval()
        self.deterministic = bool(deterministic)
        self.escape_loops = self.deterministic if escape_loops is None else bool(escape_loops)
        # Digests of the observations each environment met in its episode (escape_loops only).
        self._seen: list[set[bytes]] = [set() for _ in range(self.num_envs)]
        # Per environment, the moves of this episode drawn because an observation came back.
        self.loop_escapes = np.zeros(self.num_envs, dtype=np.int64)

    @classmethod
    def from_options(cls, num_envs: int, seed: int | None, *, module: torch.nn.Module | None = None,
                     checkpoint: str | None = None, device: Any = "auto", deterministic: bool = True,
                     escape_loops: bool | None = None, **_others: Any) -> PPOExplorer:
        return cls(num_envs, seed=seed, module=module, checkpoint=checkpoint, device=device,
                   deterministic=deterministic, escape_loops=escape_loops)

    def reset(self, index: int, seed: int | None = None) -> None:
        super().reset(index, seed)
        self._seen[int(index)].clear()
        self.loop_escapes[int(index)] = 0

    def _repeated(self, grids: np.ndarray, indices: np.ndarray) -> np.ndarray:
        """(B,) bool: which rows show an observation their environment already met this episode
        (and remember the new ones). A 16-byte digest stands for the 3,600-byte grid."""
        repeated = np.zeros(len(grids), dtype=bool)
        for row, index in enumerate(indices):
            digest = hashlib.blake2b(grids[row].tobytes(), digest_size=16).digest()
            seen = self._seen[int(index)]
            repeated[row] = digest in seen
            seen.add(digest)
        return repeated

    def policy(self, grids: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(move probabilities (B, 4) float64, values (B,) float64) for a batch of grids with marker."""
        from common.nets.networks import to_tensor  # see __init__

        with torch.no_grad():
            logits, value = self.module(to_tensor(np.ascontiguousarray(grids), self.device))
            probs = torch.softmax(logits.double(), dim=-1).cpu().numpy()
            values = value.double().reshape(-1).cpu().numpy()
        return probs, values

    def _act(self, grids, positions, indices):
        probs, _values = self.policy(grids)
        b = len(grids)
        sample = np.full(b, not self.deterministic)
        if self.deterministic and self.escape_loops:
            sample = self._repeated(grids, indices)
            np.add.at(self.loop_escapes, indices[sample], 1)
        moves = probs.argmax(axis=1)
        if sample.any():
            cdf = np.cumsum(probs[sample], axis=1)
            u = self._uniform(indices[sample], 1)[:, 0] * cdf[:, -1]
            moves[sample] = np.minimum((u[:, None] >= cdf).sum(axis=1), NUM_MOVES - 1)
        if not self.deterministic:  # a sampled move stands as drawn, as in training
            return moves
        vals = neighbour_values(grids, positions)
        blocked = (vals == CONTACT) | (vals == OFF_GRID)
        for i in np.flatnonzero(blocked[np.arange(b), moves]):
            order = np.argsort(-probs[i], kind="stable")
            choice = next((int(m) for m in order if not blocked[i, m]), None)
            if choice is None:
                choice = next((int(m) for m in order if vals[i, m] != OFF_GRID), int(order[0]))
            moves[i] = choice
        return moves
