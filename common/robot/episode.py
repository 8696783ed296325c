"""The runner's own copy of an episode, kept from the driver's replies.

`RobotEpisode` holds what `FingerEpisode` holds for the explorer and the discriminator (the grid
with the finger's marker, the finger's cell, the action and explored-pixel counts, whether the
discriminator's view changed), but its readings come from a driver. It encodes each reading with
the env's own rule (`common.sim.env.encode_reading`), counts as the env counts (the start walk's
moves not at all; a move off the workspace as one action without a reading), and checks every
reply against what the move must give: a free reading ends on the cell read, a contact on the
cell the finger stood on. A reply that says otherwise is a fault (`InconsistentReply`).

It also keeps the grid after the walk and after every move: the trial's grid sequence, as
`tandem classify` reads it.
"""

from __future__ import annotations

import numpy as np

from common.sim.env import border_walk, encode_reading
from common.sim.grid import CURRENT, GRID_SHAPE, GRID_SIZE, MOVE_DELTAS, UNEXPLORED


class InconsistentReply(RuntimeError):
    """A driver's reply that the move it answers cannot give (a stuck finger, a lost step)."""


def walk_moves() -> list[int]:
    """The start-on-border walk (`common.sim.env.border_walk`) as moves, one per walk cell after
    (0, 0): the env reads each cell in turn and stops at the first contact; so does the runner."""
    cells = np.array(border_walk(), dtype=np.int64)
    deltas = np.diff(cells, axis=0)
    lookup = {tuple(int(v) for v in delta): move for move, delta in enumerate(MOVE_DELTAS)}
    return [lookup[tuple(int(v) for v in delta)] for delta in deltas]


WALK_MOVES = walk_moves()
WALK_START = (0, 0)


class Bounds:
    """The workspace, inclusive cell bounds: moves that would leave it are never sent to the arm."""

    def __init__(self, rows: tuple[int, int] = (0, GRID_SIZE - 1), cols: tuple[int, int] = (0, GRID_SIZE - 1)):
        for lo, hi in (rows, cols):
            if not 0 <= lo <= hi < GRID_SIZE:
                raise ValueError(f"bounds must lie within 0..{GRID_SIZE - 1} with low <= high, got {rows}, {cols}")
        self.rows, self.cols = rows, cols

    @classmethod
    def parse(cls, text: str) -> Bounds:
        """'ROW0,COL0,ROW1,COL1' (inclusive)."""
        try:
            r0, c0, r1, c1 = (int(v) for v in text.split(","))
        except ValueError:
            raise ValueError(f"bounds are ROW0,COL0,ROW1,COL1 (four integers), got {text!r}") from None
        return cls((r0, r1), (c0, c1))

    def contains(self, row: int, col: int) -> bool:
        return self.rows[0] <= row <= self.rows[1] and self.cols[0] <= col <= self.cols[1]

    def __str__(self) -> str:
        return f"rows {self.rows[0]}..{self.rows[1]}, cols {self.cols[0]}..{self.cols[1]}"


class RobotEpisode:
    def __init__(self, bounds: Bounds | None = None):
        self.bounds = bounds or Bounds()
        self.grid = np.full(GRID_SHAPE, UNEXPLORED, dtype=np.uint8)
        self.row = self.col = 0
        self.actions = 0
        self.explored = 0
        self.view_changed = True
        self.sequence: list[np.ndarray] = []

    def start(self, cell: tuple[int, int]) -> None:
        if not self.bounds.contains(*cell):
            raise InconsistentReply(f"the driver's start cell {cell} lies outside the workspace ({self.bounds})")
        self.grid.fill(UNEXPLORED)
        self.row, self.col = cell
        self.grid[0][cell] = CURRENT
        self.actions = self.explored = 0
        self.view_changed = True
        self.sequence = []

    @property
    def position(self) -> np.ndarray:
        return np.array([self.row, self.col], dtype=np.int64)

    def target(self, move: int) -> tuple[int, int]:
        d_row, d_col = (int(v) for v in MOVE_DELTAS[move])
        return self.row + d_row, self.col + d_col

    def reachable(self, move: int) -> bool:
        """Whether `move` stays on the plane and in the workspace (else it is never sent)."""
        row, col = self.target(move)
        return 0 <= row < GRID_SIZE and 0 <= col < GRID_SIZE and self.bounds.contains(row, col)

    def blocked_move(self) -> None:
        """A move off the workspace: counted, nothing read, the finger stays (the env's wall move)."""
        self.actions += 1
        self.view_changed = False
        self.snapshot()

    def read(self, move: int, contact: bool, cell: tuple[int, int], counted: bool = True) -> bool:
        """Apply the reading of `move` that the driver reported, with it the cell it reports the
        finger at; returns whether a new pixel was revealed. `counted` False for the walk."""
        new_row, new_col = self.target(move)
        expected = (self.row, self.col) if contact else (new_row, new_col)
        if tuple(cell) != expected:
            raise InconsistentReply(
                f"the driver read {'contact' if contact else 'free'} moving {self.row, self.col} -> "
                f"{new_row, new_col} but reports the finger at {tuple(cell)}, not {expected} (a stuck finger?)")
        changed, previous = encode_reading(self.grid[0], self.row, self.col, new_row, new_col, contact)
        if not contact:
            self.row, self.col = new_row, new_col
        revealed = previous == UNEXPLORED
        if counted:
            self.actions += 1
            self.explored += int(revealed)
            self.snapshot()
        self.view_changed = changed
        return revealed

    def snapshot(self) -> None:
        self.sequence.append(self.grid.copy())

    def grid_sequence(self) -> np.ndarray:
        """(N, 1, 60, 60) uint8: the grid after the walk, then after every move made."""
        return np.stack(self.sequence) if self.sequence else self.grid[None].copy()
