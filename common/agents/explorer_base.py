"""What every explorer is: the `Explorer` base class and the neighbour helpers.

One explorer object drives B environments at once. `act(grids, positions, indices)` takes the
explorer's view of each environment (the (1, 60, 60) uint8 grid *with* the current-position marker),
the finger's (row, col), and which environment each row is, and returns one move per row
(0 up = r-1, 1 right = c+1, 2 down = r+1, 3 left = c-1; see `common.sim.grid`). Explorers that keep
per-environment memory are told about a new episode through `reset(index)`.

An explorer is a subclass of `Explorer` whose `name` is the one it is declared under in
`common.registry`, where its declaration names the class ("module:Class"); nothing else lists it.
`common.agents.explorers.make_explorer` imports the class the first time its name is asked for.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from typing import Any

import numpy as np

from common.sim.grid import GRID_SHAPE, GRID_SIZE, MOVE_DELTAS, NUM_MOVES

OFF_GRID = -1  # value reported for a neighbour beyond the border


def neighbour_cells(positions: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Target cells (B, 4, 2) of the four moves from each position, and (B, 4) in-grid flags.

    Off-grid targets are clipped into the grid in the returned cells; use the flags to tell.
    """
    positions = np.asarray(positions, dtype=np.int64).reshape(-1, 2)
    targets = positions[:, None, :] + MOVE_DELTAS[None, :, :]
    inside = np.all((targets >= 0) & (targets < GRID_SIZE), axis=-1)
    return np.clip(targets, 0, GRID_SIZE - 1), inside


def neighbour_values(grids: np.ndarray, positions: np.ndarray) -> np.ndarray:
    """(B, 4) int16: the grid value each move leads into, OFF_GRID (-1) for moves off the grid."""
    grids = np.asarray(grids)
    targets, inside = neighbour_cells(positions)
    batch = np.arange(len(targets))[:, None]
    values = grids[batch, 0, targets[..., 0], targets[..., 1]].astype(np.int16)
    values[~inside] = OFF_GRID
    return values


def _check_inputs(grids: np.ndarray, positions: np.ndarray, indices: np.ndarray | None,
                  num_envs: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    grids = np.asarray(grids).reshape(-1, *GRID_SHAPE)  # trusted: checked where they entered
    b = grids.shape[0]
    positions = np.asarray(positions).astype(np.int64, copy=False).reshape(-1, 2)
    if positions.shape != (b, 2):
        raise ValueError(f"positions must have shape ({b}, 2), got {positions.shape}")
    if ((positions < 0) | (positions >= GRID_SIZE)).any():
        raise ValueError("positions must lie inside the 60 x 60 grid")
    if indices is None:
        if b > num_envs:
            raise ValueError(f"{b} grids given to an explorer of {num_envs} environments; pass indices")
        indices = np.arange(b, dtype=np.int64)
    else:
        indices = np.asarray(indices, dtype=np.int64).reshape(-1)
        if indices.shape != (b,):
            raise ValueError(f"indices must have shape ({b},), got {indices.shape}")
        if ((indices < 0) | (indices >= num_envs)).any():
            raise ValueError(f"indices must lie in [0, {num_envs})")
    return grids, positions, indices


# ----------------------------------------------------------------------------- base
class Explorer(ABC):
    """Base class: batched act over B environments, per-environment reset."""

    # The declared name (common/registry.py); the actors and guests tell explorers apart by it.
    name = "explorer"

    def __init__(self, num_envs: int, seed: int | None = None):
        if int(num_envs) < 1:
            raise ValueError(f"num_envs must be at least 1, got {num_envs}")
        self.num_envs = int(num_envs)
        self.seed = seed
        self.rng = np.random.default_rng(seed)
        # Episodes given a stream of their own at reset (`reset(index, seed=...)`), by env index.
        self._episode_rngs: dict[int, np.random.Generator] = {}

    @classmethod
    def from_options(cls, num_envs: int, seed: int | None, **_options: Any) -> Explorer:
        """What make_explorer builds. It passes all its options (discriminator, checkpoint,
        device, deterministic, module, escape_loops) as keywords, so that one call builds any
        explorer; each class takes those it needs, and a rule that needs none ignores them."""
        return cls(num_envs, seed=seed)

    def reset(self, index: int, seed: int | None = None) -> None:
        """Environment `index` started a new episode. With `seed`, the episode draws its random
        moves from a stream of its own: `tandem eval` gives one per trial, so that a trial's random
        walk is the same whichever discriminator ends the other trials batched beside it, and
        whenever. Two discriminators driven by `random` or `not-go-back` then meet the same walks
        (on one shared stream they met the same objects and poses, but other walks). Without
        `seed`, the explorer's shared stream (the actors' envs, which no one pairs)."""
        if not 0 <= int(index) < self.num_envs:
            raise ValueError(f"index {index} outside [0, {self.num_envs})")
        if seed is None:
            self._episode_rngs.pop(int(index), None)
        else:
            self._episode_rngs[int(index)] = np.random.default_rng(seed)

    def rng_for(self, index: int) -> np.random.Generator:
        """The random stream of env `index`'s episode: its own when reset with a seed."""
        return self._episode_rngs.get(int(index), self.rng)

    def _uniform(self, indices: np.ndarray, width: int) -> np.ndarray:
        """(B, width) uniform draws in [0, 1), row b from env indices[b]'s stream."""
        if not self._episode_rngs:
            return self.rng.random((len(indices), width))
        return np.stack([self.rng_for(index).random(width) for index in indices]).reshape(len(indices), width)

    def _integers(self, indices: np.ndarray, high: int) -> np.ndarray:
        """(B,) uniform integers in [0, high), entry b from env indices[b]'s stream."""
        if not self._episode_rngs:
            return self.rng.integers(0, high, size=len(indices))
        return np.array([self.rng_for(index).integers(0, high) for index in indices], dtype=np.int64)

    def act(self, grids: np.ndarray, positions: np.ndarray, indices: np.ndarray | None = None) -> np.ndarray:
        grids, positions, indices = _check_inputs(grids, positions, indices, self.num_envs)
        if len(grids) == 0:
            return np.zeros(0, dtype=np.int64)
        return np.asarray(self._act(grids, positions, indices), dtype=np.int64)

    @abstractmethod
    def _act(self, grids: np.ndarray, positions: np.ndarray, indices: np.ndarray) -> np.ndarray:
        """Moves for validated inputs; each explorer's own rule."""

    def observe(self, moves: np.ndarray, indices: np.ndarray | None = None) -> None:
        """The moves actually made after the last `act`, when another explorer drove (a teacher
        asked for its move in the states a learning policy visits). Stateless rules ignore it."""

    def _random_among(self, allowed: np.ndarray, indices: np.ndarray) -> np.ndarray:
        """One uniformly random True column per row of (B, 4) `allowed`, row b for env
        indices[b]; rows with none: any move."""
        keys = self._uniform(indices, allowed.shape[1])
        keys[~allowed] = -1.0
        moves = keys.argmax(axis=1)
        none = ~allowed.any(axis=1)
        if none.any():
            moves[none] = self._integers(indices[none], NUM_MOVES)
        return moves

    def __repr__(self) -> str:
        return f"{type(self).__name__}(num_envs={self.num_envs})"
