"""The occupancy-grid encoding shared by the world, the networks and the wire.

Conventions follow the authors' simulation (``../shared/reference/README.md``): the grid is
(1, 60, 60) uint8; cell (r, c) is the finger at world (r * step, c * step), so the first axis is
world x and the second world y.
"""

from __future__ import annotations

import numpy as np

GRID_SIZE = 60
GRID_SHAPE = (1, GRID_SIZE, GRID_SIZE)
CELLS_PER_GRID = GRID_SIZE * GRID_SIZE

# Pixel values of the encoding.
UNEXPLORED = 127
FREE = 0
CONTACT = 255
CURRENT = 63  # the finger's cell; the explorer sees it, the discriminator sees FREE instead
ENCODING_VALUES = (FREE, CURRENT, UNEXPLORED, CONTACT)
VALUE_NAMES = {FREE: "free", CURRENT: "finger", UNEXPLORED: "unexplored", CONTACT: "contact"}

# Moves, as (d_row, d_col): 0 up = r-1, 1 right = c+1, 2 down = r+1, 3 left = c-1.
UP, RIGHT, DOWN, LEFT = 0, 1, 2, 3
NUM_MOVES = 4
MOVE_DELTAS = np.array([(-1, 0), (0, 1), (1, 0), (0, -1)], dtype=np.int64)


def next_cell(row: int, col: int, move: int, size: int = GRID_SIZE) -> tuple[int, int]:
    """The cell a move leads to; a move off the grid leaves the finger where it is."""
    d_row, d_col = MOVE_DELTAS[move]
    new_row, new_col = row + int(d_row), col + int(d_col)
    if 0 <= new_row < size and 0 <= new_col < size:
        return new_row, new_col
    return row, col


def strip_marker(grids: np.ndarray) -> np.ndarray:
    """The discriminator's view: a copy with the current-position marker replaced by FREE."""
    out = np.array(grids, dtype=np.uint8, copy=True)
    out[out == CURRENT] = FREE
    return out


class GridFormatError(ValueError):
    """An array is not a grid, or a batch of grids, in our encoding."""


_VALUES_WITH_MARKER = ENCODING_VALUES
_VALUES_WITHOUT_MARKER = (FREE, UNEXPLORED, CONTACT)


def as_grid_batch(array: np.ndarray, allow_marker: bool = True, batch_only: bool = False) -> np.ndarray:
    """Validate `array` and return it as an (N, 1, 60, 60) uint8 batch: the one grid check.

    It runs where grids enter from outside: decoding from the wire or the buffer's journal
    (`common.transport.fields`), the grid store's insert of raw arrays
    (`common.replay.grid_checks.check_insert`; a decoded GridBatch is not scanned again) and user
    input (`tandem classify`). Code past those boundaries trusts its grids and checks nothing again.

    Accepts (60, 60), (N, 60, 60) and (N, 1, 60, 60) (so (1, 60, 60) is one grid either way),
    or with `batch_only` (N, 1, 60, 60) alone, as the wire carries them; of any integer dtype
    whose values are those of the encoding: an int64 array written by code that never thought
    of uint8 holds the same grids. `allow_marker=False` refuses the finger's marker (63): the
    discriminator's view. Raises GridFormatError naming what is wrong: the shape, the dtype, or
    values outside the encoding (and where the first one is).
    """
    array = np.asarray(array)
    if not np.issubdtype(array.dtype, np.integer):
        raise GridFormatError(f"grids must hold integers (uint8 or another integer type), got {array.dtype}")
    if array.ndim == 4 and array.shape[1:] == GRID_SHAPE:
        batch = array
    elif batch_only:
        raise GridFormatError(f"grids must have shape (N, 1, 60, 60), got {array.shape}")
    elif array.shape == (GRID_SIZE, GRID_SIZE):
        batch = array.reshape(1, *GRID_SHAPE)
    elif array.ndim == 3 and array.shape[1:] == (GRID_SIZE, GRID_SIZE):
        batch = array.reshape(len(array), *GRID_SHAPE)
    else:
        raise GridFormatError(
            f"grids must have shape (60, 60), (N, 60, 60) or (N, 1, 60, 60); got {array.shape}"
        )
    allowed = _VALUES_WITH_MARKER if allow_marker else _VALUES_WITHOUT_MARKER
    if batch.size:
        # Chained comparisons in the array's own dtype (256 or -1 must not wrap to a valid
        # value): about 0.2 ms per 0.9 MB of uint8, several times faster than np.isin or a lookup.
        bad = batch != allowed[0]
        for value in allowed[1:]:
            bad &= batch != value
        if bad.any():
            values = [int(v) for v in np.unique(batch[bad])]
            shown = ", ".join(map(str, values[:8])) + (f" and {len(values) - 8} more" if len(values) > 8 else "")
            grid, _, row, col = (int(i) for i in np.argwhere(bad)[0])
            raise GridFormatError(
                f"grid values must be {', '.join(f'{v} ({VALUE_NAMES[v]})' for v in sorted(allowed))}; "
                f"found {shown} ({int(bad.sum())} cells, the first in grid {grid} at row {row}, column {col})"
            )
    return batch.astype(np.uint8, copy=False)


def grid_batch_view(grids: np.ndarray) -> np.ndarray:
    """(B, 1, 60, 60) view of `grids` (one grid may come without the batch axis). Not checked:
    code past the boundaries trusts grids that `as_grid_batch` checked where they entered."""
    return np.asarray(grids).reshape(-1, *GRID_SHAPE)


# The object's nominal centre, world (0.15, 0.15), is cell (30, 30): off the middle of the
# 60-cell grid (29.5) by half a cell, so a plain quarter turn of the grid would move every object
# half a cell and widen the pose shift beyond what the env samples.
OBJECT_CENTRE_CELL = 30


def quarter_turns(grids, turns: int):
    """Grids (B, 1, 60, 60), torch uint8, turned `turns` x 90 degrees about the object's nominal
    centre cell: another sample of the same objects, because object yaw is uniform over the
    circle and the +-5 mm shift square is symmetric under quarter turns.

    Exact for every cell the object can touch; only the border row and column turned in from
    outside read UNEXPLORED, and the start walk's diagonal now leaves from another corner (its
    cells lie far from any object and say nothing about which one it is).
    """
    import torch
    import torch.nn.functional as F

    turns %= 4
    if turns == 0:
        return grids
    side = 2 * OBJECT_CENTRE_CELL + 1  # 61: odd, so cell 30 is its middle and stays put
    padded = F.pad(grids, (0, side - GRID_SIZE, 0, side - GRID_SIZE), value=UNEXPLORED)
    return torch.rot90(padded, turns, dims=(2, 3))[:, :, :GRID_SIZE, :GRID_SIZE]


# A grid as text, as `tandem eval --json` keeps the grids at termination of its pictured trials:
# one string per row, each a run-length code of its cells, a character per value with its run's
# length before it when longer than 1: "27-.#.#29-" is 27 unexplored, free, contact, free,
# contact, 29 unexplored.
GRID_CHARS = {UNEXPLORED: "-", FREE: ".", CONTACT: "#", CURRENT: "@"}
_CHAR_VALUES = {char: value for value, char in GRID_CHARS.items()}


def grid_to_text(grid) -> list[str]:
    """One (60, 60) or (1, 60, 60) grid of our encoding as 60 run-length coded rows."""
    cells = np.asarray(grid, dtype=np.uint8).reshape(GRID_SIZE, GRID_SIZE)
    rows = []
    for row in cells.tolist():
        runs, start = [], 0
        for index in range(1, GRID_SIZE + 1):
            if index == GRID_SIZE or row[index] != row[start]:
                length = index - start
                runs.append(f"{length if length > 1 else ''}{GRID_CHARS[row[start]]}")
                start = index
        rows.append("".join(runs))
    return rows


def grid_from_text(rows: list[str]) -> np.ndarray:
    """The (60, 60) uint8 grid that `grid_to_text` wrote; a GridFormatError for anything else."""
    if not isinstance(rows, list) or len(rows) != GRID_SIZE:
        raise GridFormatError(f"a grid as text is a list of {GRID_SIZE} rows")
    grid = np.empty((GRID_SIZE, GRID_SIZE), dtype=np.uint8)
    for index, text in enumerate(rows):
        cells, count = [], ""
        for char in str(text):
            if char.isdigit():
                count += char
                continue
            if char not in _CHAR_VALUES:
                raise GridFormatError(f"row {index} of a grid as text has {char!r}, not one of "
                                      f"{''.join(_CHAR_VALUES)} or a run length")
            cells.extend([_CHAR_VALUES[char]] * int(count or 1))
            count = ""
        if count or len(cells) != GRID_SIZE:
            raise GridFormatError(f"row {index} of a grid as text codes {len(cells)} cells, not {GRID_SIZE}")
        grid[index] = cells
    return grid
