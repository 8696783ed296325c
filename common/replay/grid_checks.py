"""The grid store's trust boundary: an insert's arrays checked and converted before anything changes,
so that a ValueError leaves the store as it was (`check_insert`), and the holdout fraction checked.
"""

from __future__ import annotations

import numpy as np

from common.replay.grid_entries import CELLS
from common.sim.grid import GRID_SHAPE, as_grid_batch

_INT32_MIN, _INT32_MAX = -(2**31), 2**31 - 1
LABEL_MAX = 2**15 - 1  # labels are stored as int16


def _as_int_array(name: str, value: np.ndarray, n: int) -> np.ndarray:
    array = np.asarray(value)
    if array.dtype == np.bool_ or not np.issubdtype(array.dtype, np.integer):
        raise ValueError(f"{name} must be an integer array, got dtype {array.dtype}")
    if array.shape != (n,):
        raise ValueError(f"{name} must have shape ({n},) to match the grids, got {array.shape}")
    if array.dtype == np.uint64 and n and int(array.max()) > np.iinfo(np.int64).max:
        raise ValueError(f"{name} must fit int64")
    return array.astype(np.int64, copy=False)


def _as_version(name: str, value: int) -> int:
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, (int, np.integer)):
        raise ValueError(f"{name} must be an integer, got {value!r}")
    value = int(value)
    if not _INT32_MIN <= value <= _INT32_MAX:
        raise ValueError(f"{name} must fit int32, got {value}")
    return value


def check_fraction(fraction: float) -> None:
    if isinstance(fraction, bool) or not 0.0 <= float(fraction) < 1.0:
        raise ValueError(f"holdout fraction must be in [0, 1), got {fraction!r}")


def check_insert(grids, labels, episode_ids, step_indices, episode_end, ev, dv, num_classes: int | None, *,
                 grids_checked: bool = False):
    """(grids as (N, 3600) uint8, labels, episode ids and step indices as int64, episode ends as
    bool, the two versions as int) for `GridStore.add`; raises ValueError on anything else.

    `grids_checked`: the grids' values passed `as_grid_batch` where they entered (a decoded
    GridBatch), so only their shape and dtype are checked: the buffer's ingest scans each grid once."""
    if grids_checked:
        batch = np.asarray(grids)
        if batch.dtype != np.uint8 or batch.ndim != 4 or batch.shape[1:] != GRID_SHAPE:
            raise ValueError(f"checked grids must be an (N, 1, 60, 60) uint8 batch, got {batch.dtype} {batch.shape}")
    else:
        # A trust boundary for raw arrays: the one grid check (GridFormatError is a ValueError).
        batch = as_grid_batch(grids, allow_marker=False)
    flat = np.ascontiguousarray(batch.reshape(len(batch), CELLS))
    n = len(flat)
    labels = _as_int_array("labels", labels, n)
    if n:
        top = LABEL_MAX if num_classes is None else num_classes - 1
        low, high = int(labels.min()), int(labels.max())
        if low < 0 or high > top:
            raise ValueError(f"labels must be in [0, {top}], got values in [{low}, {high}]")
    episode_ids = _as_int_array("episode_ids", episode_ids, n)
    step_indices = _as_int_array("step_indices", step_indices, n)
    if episode_end is None:
        ends = np.zeros(n, dtype=bool)
    else:
        ends = np.asarray(episode_end)
        if ends.shape != (n,):
            raise ValueError(f"episode_end must have shape ({n},) to match the grids, got {ends.shape}")
        if ends.dtype != np.bool_:
            if not np.issubdtype(ends.dtype, np.integer) or (n and not np.isin(ends, (0, 1)).all()):
                raise ValueError(f"episode_end must be booleans, got dtype {ends.dtype}")
            ends = ends.astype(bool)
    ev = _as_version("explorer_version", ev)
    dv = _as_version("discriminator_version", dv)
    return flat, labels, episode_ids, step_indices, ends, ev, dv
