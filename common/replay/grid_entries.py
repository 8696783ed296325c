"""How the grid store (`common.replay.grid_store`) writes a grid into its pool of entries and reads
it back.

A cell is one uint16 entry, ``cell_index * 4 + code`` with code 0 FREE, 1 CONTACT, 2 UNEXPLORED,
so a keyframe (every cell that is not UNEXPLORED) costs 2 bytes per revealed cell and a delta
(the cells that differ from the episode's previous grid) 2 bytes per changed cell.
`revealed_cells` and `changed_cells` find those cells eight bytes at a time.

Decoding a grid at position p of a chunk applies the keyframe and then deltas 1..p. A batch is
decoded layer by layer (all keyframes, then every first delta, ...) with one vectorised numpy
assignment per layer; within a layer no output cell is written twice, so the result is exact
(`decode_slots`).
"""

from __future__ import annotations

import numpy as np

from common.sim.grid import CONTACT, FREE, GRID_SIZE, UNEXPLORED

CELLS = GRID_SIZE * GRID_SIZE

# value -> code and code -> value for pool entries (entry = cell * 4 + code)
CODE_OF_VALUE = np.zeros(256, dtype=np.uint16)
CODE_OF_VALUE[FREE] = 0
CODE_OF_VALUE[CONTACT] = 1
CODE_OF_VALUE[UNEXPLORED] = 2
VALUE_OF_CODE = np.array([FREE, CONTACT, UNEXPLORED, UNEXPLORED], dtype=np.uint8)

_ALL_UNEXPLORED_WORD = np.frombuffer(bytes([UNEXPLORED]) * 8, dtype=np.uint64)[0]
_BYTE_IN_WORD = np.arange(8, dtype=np.int64)


def revealed_cells(flat: np.ndarray) -> np.ndarray:
    """Sorted indices of the bytes of `flat` (length a multiple of 8) that are not UNEXPLORED.

    Compares 8 bytes at a time and looks at single bytes only in words that hold a revealed cell.
    """
    words = np.flatnonzero(flat.view(np.uint64) != _ALL_UNEXPLORED_WORD)
    cells = (words[:, None] * 8 + _BYTE_IN_WORD).ravel()
    return cells[flat[cells] != UNEXPLORED]


def changed_cells(new: np.ndarray, old: np.ndarray) -> np.ndarray:
    """Sorted indices of the bytes where `new` and `old` (same length, a multiple of 8) differ."""
    words = np.flatnonzero(new.view(np.uint64) != old.view(np.uint64))
    cells = (words[:, None] * 8 + _BYTE_IN_WORD).ravel()
    return cells[new[cells] != old[cells]]


def decode_slots(pool: np.ndarray, pool_base: int, s_start: np.ndarray, s_len: np.ndarray, phys: np.ndarray,
                 positions: np.ndarray) -> np.ndarray:
    """Grids (B, 3600) of the slots [phys, positions]: keyframe, then deltas, layer by layer.

    `s_start` and `s_len` are the store's (chunks, K) slot arrays, the entries' absolute offsets
    into `pool` (whose first entry is at `pool_base`) and their counts.
    """
    B, K = len(phys), s_start.shape[1]
    out = np.full(B * CELLS, UNEXPLORED, dtype=np.uint8)
    if B == 0:
        return out.reshape(0, CELLS)
    layer_of, sample_of = np.nonzero(np.arange(K)[:, None] <= positions[None, :])  # layer-major
    slot_c = phys[sample_of]
    starts = s_start[slot_c, layer_of]
    lens = s_len[slot_c, layer_of].astype(np.int64)
    ends = np.cumsum(lens)
    total = int(ends[-1])
    index = np.repeat(starts - pool_base - (ends - lens), lens) + np.arange(total)
    entries = pool[index]
    flat = np.repeat(sample_of * CELLS, lens) + (entries >> 2)
    values = VALUE_OF_CODE[entries & 3]
    groups_per_layer = np.bincount(layer_of, minlength=K)
    group_ends = np.cumsum(groups_per_layer)
    begin = 0
    for layer in range(K):
        if groups_per_layer[layer] == 0:
            break
        end = int(ends[group_ends[layer] - 1])
        out[flat[begin:end]] = values[begin:end]  # no cell twice within one layer
        begin = end
    return out.reshape(B, CELLS)
