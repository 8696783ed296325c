"""A compact, lossless FIFO store of labelled occupancy grids for the discriminator's buffer.

Why it is compact
-----------------
A raw grid is 3600 bytes, so the paper's 1e6-grid buffer would take 3.6 GB. But the grids of one
episode differ from one another in a few pixels: each step reveals about one cell, and sensor
noise now and then flips a cell between FREE and CONTACT. The store therefore keeps, per episode,
*chunks*: a keyframe (the sparse list of every cell that is not UNEXPLORED) followed by at most
``keyframe_interval - 1`` deltas (the cells that differ from the previous grid of the same
episode). A cell is one uint16 entry, ``cell_index * 4 + code`` with code 0 FREE, 1 CONTACT,
2 UNEXPLORED, so a keyframe costs 2 bytes per revealed cell and a typical delta 2-4 bytes.

Layout
------
* ``pool``: one uint16 array of entries, appended in arrival order, addressed by absolute offsets
  (``offset - pool_base`` is the index in the array). Dead space left by evicted chunks is
  reclaimed by compaction when the array would otherwise grow.
* chunk arrays, a ring addressed by absolute chunk id (``id % chunk_capacity``): per chunk the
  number of grids, the episode id and the holdout flag; per grid slot (``[chunk, position]``) the
  entry offset and count, the label and the two versions. Chunks are created in arrival order of
  their first grid, so the live chunks are always the id range ``[chunk_tail, chunk_head)``.
* open episodes: for each episode still being written, the last stored grid (3600 bytes), its
  chunk id and step index, so the next grid can be delta-encoded without decoding anything.

Decoding a grid at position p of a chunk applies the keyframe and then deltas 1..p. A batch is
decoded layer by layer (all keyframes, then every first delta, ...) with one vectorised numpy
assignment per layer; within a layer no output cell is written twice, so the result is exact.

Rules
-----
* A grid is a delta against the episode's previous stored grid when that grid is known (stored
  earlier in this batch or kept as open state), its chunk is still alive and not full, its step
  index is larger, and the delta is smaller than a keyframe. Otherwise it starts a new chunk.
  Step indices need not be consecutive (actors push only grids that revealed something), and a
  missing or evicted predecessor only costs a keyframe: encoding is always exact.
* ``episode_end`` closes an episode's open state. Episodes that never send it are closed when no
  grid of theirs arrived while ``stale_after`` grids were inserted, and the least recently seen
  are closed when more than ``max_open_episodes`` are open; a later grid of a closed episode
  simply starts a new keyframe.
* Eviction is FIFO in whole chunks: when room is needed, the chunk holding the oldest grid goes
  first (with all its grids), so ``len(store) <= capacity`` always and may dip below it by fewer
  than ``keyframe_interval`` grids. A batch larger than the capacity keeps its newest grids.
* Holdout: each *episode* is assigned to train or holdout by hashing its id (splitmix64 with a
  fixed salt; ``episode_in_holdout``), so the near-identical grids of one episode never straddle
  the split and the assignment is the same in every process and after a restart.
  ``split_holdout(fraction)`` sets the fraction; ``sample(..., split="train"|"holdout"|"all")``
  chooses (the default is "train", which is every grid while the fraction is 0).

The store is not thread-safe; the buffer service serialises calls.
"""

from __future__ import annotations

import io
from pathlib import Path
from typing import Iterator

import numpy as np

from common.files import write_atomically
from common.sim.grid import CONTACT, FREE, GRID_SHAPE, GRID_SIZE, UNEXPLORED, as_grid_batch
from common.transport.wire import SampleReply

CELLS = GRID_SIZE * GRID_SIZE
FORMAT_VERSION = 1

# value -> code and code -> value for pool entries (entry = cell * 4 + code)
_CODE_OF_VALUE = np.zeros(256, dtype=np.uint16)
_CODE_OF_VALUE[FREE] = 0
_CODE_OF_VALUE[CONTACT] = 1
_CODE_OF_VALUE[UNEXPLORED] = 2
_VALUE_OF_CODE = np.array([FREE, CONTACT, UNEXPLORED, UNEXPLORED], dtype=np.uint8)

_INT32_MIN, _INT32_MAX = -(2**31), 2**31 - 1
_LABEL_MAX = 2**15 - 1
_HOLDOUT_SALT = np.uint64(0x7A4E_D3B1_C0FF_EE17)
SPLITS = ("train", "holdout", "all")


def episode_in_holdout(episode_ids: np.ndarray, fraction: float) -> np.ndarray:
    """Whether each episode id belongs to the holdout split at `fraction` (deterministic).

    splitmix64(id ^ salt) mapped to [0, 1); an episode is held out when that is below `fraction`.
    Raising the fraction only ever moves episodes from train to holdout.
    """
    ids = np.asarray(episode_ids, dtype=np.int64).astype(np.uint64)
    with np.errstate(over="ignore"):
        z = (ids ^ _HOLDOUT_SALT) + np.uint64(0x9E3779B97F4A7C15)
        z = (z ^ (z >> np.uint64(30))) * np.uint64(0xBF58476D1CE4E5B9)
        z = (z ^ (z >> np.uint64(27))) * np.uint64(0x94D049BB133111EB)
        z = z ^ (z >> np.uint64(31))
    unit = (z >> np.uint64(11)).astype(np.float64) * (1.0 / 2**53)
    return unit < float(fraction)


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


_ALL_UNEXPLORED_WORD = np.frombuffer(bytes([UNEXPLORED]) * 8, dtype=np.uint64)[0]
_BYTE_IN_WORD = np.arange(8, dtype=np.int64)


def _revealed_cells(flat: np.ndarray) -> np.ndarray:
    """Sorted indices of the bytes of `flat` (length a multiple of 8) that are not UNEXPLORED.

    Compares 8 bytes at a time and looks at single bytes only in words that hold a revealed cell.
    """
    words = np.flatnonzero(flat.view(np.uint64) != _ALL_UNEXPLORED_WORD)
    cells = (words[:, None] * 8 + _BYTE_IN_WORD).ravel()
    return cells[flat[cells] != UNEXPLORED]


def _changed_cells(new: np.ndarray, old: np.ndarray) -> np.ndarray:
    """Sorted indices of the bytes where `new` and `old` (same length, a multiple of 8) differ."""
    words = np.flatnonzero(new.view(np.uint64) != old.view(np.uint64))
    cells = (words[:, None] * 8 + _BYTE_IN_WORD).ravel()
    return cells[new[cells] != old[cells]]


def write_snapshot(arrays: dict[str, np.ndarray], path: str | Path) -> None:
    """Write a `GridStore.snapshot` to one .npz, atomically (`common.files.write_atomically`)."""
    write_atomically(path, lambda handle: np.savez(handle, **arrays))


class GridStore:
    """Compact FIFO store of labelled 60x60 grids with uniform sampling; see the module doc."""

    def __init__(
        self,
        capacity: int = 1_000_000,
        num_classes: int | None = None,
        seed: int | None = None,
        keyframe_interval: int = 16,
        holdout_fraction: float = 0.0,
        max_open_episodes: int = 1024,
        stale_after: int = 100_000,
    ) -> None:
        if int(capacity) < 1:
            raise ValueError(f"capacity must be >= 1, got {capacity}")
        if num_classes is not None and not 1 <= int(num_classes) <= _LABEL_MAX + 1:
            raise ValueError(f"num_classes must be in [1, {_LABEL_MAX + 1}], got {num_classes}")
        if not 1 <= int(keyframe_interval) <= 1024:
            raise ValueError(f"keyframe_interval must be in [1, 1024], got {keyframe_interval}")
        if int(max_open_episodes) < 1 or int(stale_after) < 1:
            raise ValueError("max_open_episodes and stale_after must be >= 1")
        self.capacity = int(capacity)
        self.num_classes = None if num_classes is None else int(num_classes)
        self.keyframe_interval = int(keyframe_interval)
        self.max_open_episodes = int(max_open_episodes)
        self.stale_after = int(stale_after)
        self._check_fraction(holdout_fraction)
        self.holdout_fraction = float(holdout_fraction)
        self._rng = np.random.default_rng(seed)
        K = self.keyframe_interval

        # chunk ring, addressed by absolute chunk id % capacity of the arrays
        self._ccap = 0
        self._c_count = np.zeros(0, dtype=np.int16)
        self._c_episode = np.zeros(0, dtype=np.int64)
        self._c_holdout = np.zeros(0, dtype=bool)
        self._s_start = np.zeros((0, K), dtype=np.int64)
        self._s_len = np.zeros((0, K), dtype=np.uint16)
        self._s_label = np.zeros((0, K), dtype=np.int16)
        self._s_ev = np.zeros((0, K), dtype=np.int32)
        self._s_dv = np.zeros((0, K), dtype=np.int32)
        self._ctail = 0
        self._chead = 0

        # entry pool, addressed by absolute offset - pool_base
        self._pool = np.zeros(0, dtype=np.uint16)
        self._pool_base = 0
        self._pool_head = 0

        # open episodes: id -> [slot, chunk id, last step index, inserted_total when last seen]
        self._open: dict[int, list[int]] = {}
        self._open_grids = np.zeros((0, CELLS), dtype=np.uint8)
        self._free_slots: list[int] = []
        self._next_sweep = self.stale_after

        self._size = 0
        self._size_holdout = 0
        self._inserted_total = 0
        self._evicted_total = 0

    # ------------------------------------------------------------------ validation

    @staticmethod
    def _check_fraction(fraction: float) -> None:
        if isinstance(fraction, bool) or not 0.0 <= float(fraction) < 1.0:
            raise ValueError(f"holdout fraction must be in [0, 1), got {fraction!r}")

    def _validate(self, grids, labels, episode_ids, step_indices, episode_end, ev, dv):
        # The store's insert is a trust boundary: the one grid check (GridFormatError is a ValueError).
        batch = as_grid_batch(grids, allow_marker=False)
        flat = np.ascontiguousarray(batch.reshape(len(batch), CELLS))
        n = len(flat)
        revealed = _revealed_cells(flat.reshape(-1))
        labels = _as_int_array("labels", labels, n)
        if n:
            top = _LABEL_MAX if self.num_classes is None else self.num_classes - 1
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
        return flat, revealed, labels, episode_ids, step_indices, ends, ev, dv

    # ------------------------------------------------------------------ storage helpers

    def _phys(self, chunk_ids):
        return chunk_ids % self._ccap

    def _ensure_chunks(self, extra: int) -> None:
        live = self._chead - self._ctail
        if live + extra <= self._ccap:
            return
        new_cap = max(64, int((live + extra) * 1.5))
        ids = np.arange(self._ctail, self._chead, dtype=np.int64)
        old_phys = ids % self._ccap if self._ccap else ids
        new_phys = ids % new_cap

        def grow(old: np.ndarray) -> np.ndarray:
            new = np.zeros((new_cap,) + old.shape[1:], dtype=old.dtype)
            if live:
                new[new_phys] = old[old_phys]
            return new

        self._c_count = grow(self._c_count)
        self._c_episode = grow(self._c_episode)
        self._c_holdout = grow(self._c_holdout)
        self._s_start = grow(self._s_start)
        self._s_len = grow(self._s_len)
        self._s_label = grow(self._s_label)
        self._s_ev = grow(self._s_ev)
        self._s_dv = grow(self._s_dv)
        self._ccap = new_cap

    def _live_pool_start(self) -> int:
        if self._chead > self._ctail:
            return int(self._s_start[self._ctail % self._ccap, 0])
        return self._pool_head

    def _ensure_pool(self, extra: int) -> None:
        if self._pool_head - self._pool_base + extra <= len(self._pool):
            return
        start = self._live_pool_start()
        live = self._pool_head - start
        a, b = start - self._pool_base, self._pool_head - self._pool_base
        if live + extra <= 0.8 * len(self._pool):
            self._pool[:live] = self._pool[a:b]  # numpy handles the overlap
        else:
            new = np.zeros(int((live + extra) * 1.25) + 4096, dtype=np.uint16)
            new[:live] = self._pool[a:b]
            self._pool = new
        self._pool_base = start

    def _evict_for(self, incoming: int) -> None:
        need = self._size + incoming - self.capacity
        if need <= 0:
            return
        live = self._chead - self._ctail
        window = min(live, need)  # every live chunk holds at least one grid
        ids = np.arange(self._ctail, self._ctail + window, dtype=np.int64)
        phys = self._phys(ids)
        counts = self._c_count[phys].astype(np.int64)
        cumulative = np.cumsum(counts)
        k = int(np.searchsorted(cumulative, need)) + 1
        evicted = int(cumulative[k - 1])
        self._size -= evicted
        self._size_holdout -= int(counts[:k][self._c_holdout[phys[:k]]].sum())
        self._evicted_total += evicted
        self._ctail += k

    def _close_open(self, episode: int) -> None:
        state = self._open.pop(episode, None)
        if state is not None:
            self._free_slots.append(state[0])

    def _open_slot(self) -> int:
        if self._free_slots:
            return self._free_slots.pop()
        used = len(self._open_grids)
        new = np.zeros((max(16, used * 2), CELLS), dtype=np.uint8)
        new[:used] = self._open_grids
        self._open_grids = new
        self._free_slots.extend(range(len(new) - 1, used, -1))
        return used

    def _sweep_open(self) -> None:
        horizon = self._inserted_total - self.stale_after
        if self._inserted_total >= self._next_sweep:
            for episode in [e for e, s in self._open.items() if s[3] < horizon]:
                self._close_open(episode)
            self._next_sweep = self._inserted_total + max(1, self.stale_after // 4)
        if len(self._open) > self.max_open_episodes:
            by_age = sorted(self._open.items(), key=lambda item: item[1][3])
            for episode, _ in by_age[: len(self._open) - self.max_open_episodes]:
                self._close_open(episode)

    # ------------------------------------------------------------------ public API

    def add_batch(self, batch) -> int:
        """Store a `common.transport.wire.GridBatch` (the one record of labelled grids, from the
        actor's loop to here, in process too; any object with its fields will do); returns how
        many grids were stored, as `add`."""
        return self.add(batch.grids, batch.labels, batch.episode_ids, batch.step_indices, batch.episode_end,
                        batch.explorer_version, batch.discriminator_version)

    def add(
        self,
        grids: np.ndarray,
        labels: np.ndarray,
        episode_ids: np.ndarray,
        step_indices: np.ndarray,
        episode_end: np.ndarray | None = None,
        explorer_version: int = 0,
        discriminator_version: int = 0,
    ) -> int:
        """Store a batch of grids (any mix of episodes, in arrival order); returns how many were stored.

        Grids are checked by `common.sim.grid.as_grid_batch` (any of its shapes, any integer
        dtype, no marker). Everything is validated before anything changes: a ValueError leaves
        the store as it was.
        """
        g, revealed, labels, eps, steps, ends, ev, dv = self._validate(
            grids, labels, episode_ids, step_indices, episode_end, explorer_version, discriminator_version
        )
        total = len(g)
        if total == 0:
            return 0
        K = self.keyframe_interval
        drop = max(0, total - self.capacity)
        if drop:  # the earliest of an oversized batch would be evicted at once
            for episode in np.unique(eps[:drop][ends[:drop]]).tolist():
                self._close_open(episode)
            g, labels, eps, steps, ends = g[drop:], labels[drop:], eps[drop:], steps[drop:], ends[drop:]
            revealed = revealed[np.searchsorted(revealed, drop * CELLS) :] - drop * CELLS
            self._evicted_total += drop
        n = len(g)
        self._inserted_total += total
        self._evict_for(n)

        # 1. predecessor of each grid: -1 none, i < n an earlier grid of this batch, n + slot open state
        eps_l, steps_l, ends_l = eps.tolist(), steps.tolist(), ends.tolist()
        pred = [-1] * n
        pred_chunk = [0] * n  # the open state's chunk, for predecessors from open state
        last_in_batch: dict[int, int] = {}
        open_states = self._open
        ctail = self._ctail
        for i in range(n):
            episode = eps_l[i]
            j = last_in_batch.get(episode)
            if j is not None:
                if not ends_l[j] and steps_l[i] > steps_l[j]:
                    pred[i] = j
            else:
                state = open_states.get(episode)
                if state is not None and state[1] >= ctail and steps_l[i] > state[2]:
                    pred[i] = n + state[0]
                    pred_chunk[i] = state[1]
            last_in_batch[episode] = i

        # 2. delta and keyframe sizes (flat nonzero indices are sorted, so rows are contiguous)
        g_flat = g.reshape(-1)
        row_bounds = np.arange(n + 1, dtype=np.int64) * CELLS
        kf_count = np.diff(np.searchsorted(revealed, row_bounds))
        pred_a = np.asarray(pred, dtype=np.int64)
        has_idx = np.flatnonzero(pred_a >= 0)
        delta_ok = np.zeros(n, dtype=bool)
        if len(has_idx):
            p = pred_a[has_idx]
            in_batch = p < n
            before = np.empty((len(has_idx), CELLS), dtype=np.uint8)
            before[in_batch] = g[p[in_batch]]
            before[~in_batch] = self._open_grids[p[~in_batch] - n]
            changed = _changed_cells(g[has_idx].reshape(-1), before.reshape(-1))
            d_count = np.diff(np.searchsorted(changed, row_bounds[: len(has_idx) + 1]))
            delta_ok[has_idx] = d_count < kf_count[has_idx]
        else:
            changed = np.zeros(0, dtype=np.int64)
            d_count = np.zeros(0, dtype=np.int64)

        # 3. chunk and position of each grid
        chunk_of = [0] * n
        pos_of = [0] * n
        next_chunk = self._chead
        delta_l = delta_ok.tolist()
        count_of_chunk = self._c_count
        ccap = self._ccap
        for i in range(n):
            if delta_l[i]:
                p = pred[i]
                if p < n:
                    c, q = chunk_of[p], pos_of[p] + 1
                else:
                    c = pred_chunk[i]
                    q = int(count_of_chunk[c % ccap])
                if q < K:
                    chunk_of[i], pos_of[i] = c, q
                    continue
                delta_l[i] = False
            chunk_of[i] = next_chunk
            pos_of[i] = 0
            next_chunk += 1
        is_delta = np.asarray(delta_l, dtype=bool)
        chunks = np.asarray(chunk_of, dtype=np.int64)
        positions = np.asarray(pos_of, dtype=np.int64)

        # 4. entries: keyframes first (so keyframe offsets grow with chunk id), then deltas
        kf_idx = np.flatnonzero(~is_delta)
        dl_idx = np.flatnonzero(is_delta)
        flat_k = revealed[~is_delta[revealed // CELLS]]
        row_d = changed // CELLS
        keep_d = is_delta[has_idx][row_d]
        cells_d = changed[keep_d] - row_d[keep_d] * CELLS
        flat_d = has_idx[row_d[keep_d]] * CELLS + cells_d
        lens_k = kf_count[kf_idx]
        lens_d = d_count[np.searchsorted(has_idx, dl_idx)] if len(dl_idx) else np.zeros(0, dtype=np.int64)
        n_k = len(flat_k)
        n_entries = n_k + len(flat_d)
        self._ensure_pool(n_entries)
        self._ensure_chunks(next_chunk - self._chead)
        ccap = self._ccap
        at = self._pool_head - self._pool_base
        entries = self._pool[at : at + n_entries]
        entries[:n_k] = (flat_k % CELLS) * 4 + _CODE_OF_VALUE[g_flat[flat_k]]
        entries[n_k:] = cells_d * 4 + _CODE_OF_VALUE[g_flat[flat_d]]
        starts = np.empty(n, dtype=np.int64)
        starts[kf_idx] = self._pool_head + np.cumsum(lens_k) - lens_k
        starts[dl_idx] = self._pool_head + n_k + np.cumsum(lens_d) - lens_d
        lens = np.empty(n, dtype=np.int64)
        lens[kf_idx] = lens_k
        lens[dl_idx] = lens_d
        self._pool_head += n_entries

        # 5. slots and chunks
        new_ids = np.arange(self._chead, next_chunk, dtype=np.int64)
        new_phys = new_ids % ccap
        self._c_count[new_phys] = 0
        new_episodes = eps[kf_idx]
        self._c_episode[new_phys] = new_episodes
        self._c_holdout[new_phys] = episode_in_holdout(new_episodes, self.holdout_fraction)
        self._chead = next_chunk
        phys = chunks % ccap
        self._s_start[phys, positions] = starts
        self._s_len[phys, positions] = lens
        self._s_label[phys, positions] = labels
        self._s_ev[phys, positions] = ev
        self._s_dv[phys, positions] = dv
        np.maximum.at(self._c_count, phys, (positions + 1).astype(np.int16))
        self._size += n
        self._size_holdout += int(np.count_nonzero(self._c_holdout[phys]))

        # 6. open state: the last grid of every episode in the batch
        keep_slots, keep_rows = [], []
        seen = self._inserted_total
        for episode, i in last_in_batch.items():
            if ends_l[i]:
                self._close_open(episode)
                continue
            state = open_states.get(episode)
            if state is None:
                state = [self._open_slot(), 0, 0, 0]
                open_states[episode] = state
            state[1], state[2], state[3] = chunk_of[i], steps_l[i], seen
            keep_slots.append(state[0])
            keep_rows.append(i)
        if keep_slots:
            self._open_grids[keep_slots] = g[keep_rows]
        self._sweep_open()
        return n

    def __len__(self) -> int:
        return self._size

    def split_size(self, split: str = "train") -> int:
        if split == "all":
            return self._size
        if split == "holdout":
            return self._size_holdout
        if split == "train":
            return self._size - self._size_holdout
        raise ValueError(f"split must be one of {SPLITS}, got {split!r}")

    def split_holdout(self, fraction: float) -> dict[str, int]:
        """Hold out `fraction` of the episodes (by hashed episode id) for every grid stored and to come.

        Returns the grids now in each split.
        """
        self._check_fraction(fraction)
        self.holdout_fraction = float(fraction)
        if self._ccap:
            ids = np.arange(self._ctail, self._chead, dtype=np.int64)
            phys = ids % self._ccap
            flags = episode_in_holdout(self._c_episode[phys], self.holdout_fraction)
            self._c_holdout[phys] = flags
            self._size_holdout = int(self._c_count[phys][flags].astype(np.int64).sum())
        return {"train": self.split_size("train"), "holdout": self.split_size("holdout")}

    def _draw(self, batch_size: int, rng: np.random.Generator, split: str) -> tuple[np.ndarray, np.ndarray]:
        available = self.split_size(split)
        if available == 0:
            raise ValueError(f"cannot sample: the {split!r} split of the store is empty")
        K = self.keyframe_interval
        live = self._chead - self._ctail
        accept = available / (live * K)
        if accept < 0.05:  # a sparse split: enumerate its slots rather than reject nearly every draw
            ids = np.arange(self._ctail, self._chead, dtype=np.int64)
            phys = ids % self._ccap
            if split != "all":
                phys = phys[self._c_holdout[phys] == (split == "holdout")]
            counts = self._c_count[phys].astype(np.int64)
            pick = rng.integers(0, available, batch_size)
            owner = np.searchsorted(np.cumsum(counts), pick, side="right")
            return phys[owner], pick - (np.cumsum(counts) - counts)[owner]
        chosen_c, chosen_p, need = [], [], batch_size
        while need > 0:
            m = int(need / accept * 1.1) + 16
            c = rng.integers(0, live, m) + self._ctail
            p = rng.integers(0, K, m)
            phys = c % self._ccap
            ok = p < self._c_count[phys]
            if split == "train":
                ok &= ~self._c_holdout[phys]
            elif split == "holdout":
                ok &= self._c_holdout[phys]
            phys, p = phys[ok][:need], p[ok][:need]
            chosen_c.append(phys)
            chosen_p.append(p)
            need -= len(phys)
        return np.concatenate(chosen_c), np.concatenate(chosen_p)

    def _decode(self, phys: np.ndarray, positions: np.ndarray) -> np.ndarray:
        """Grids (B, 3600) of the slots [phys, positions]: keyframe, then deltas, layer by layer."""
        B, K = len(phys), self.keyframe_interval
        out = np.full(B * CELLS, UNEXPLORED, dtype=np.uint8)
        if B == 0:
            return out.reshape(0, CELLS)
        layer_of, sample_of = np.nonzero(np.arange(K)[:, None] <= positions[None, :])  # layer-major
        slot_c = phys[sample_of]
        starts = self._s_start[slot_c, layer_of]
        lens = self._s_len[slot_c, layer_of].astype(np.int64)
        ends = np.cumsum(lens)
        total = int(ends[-1])
        index = np.repeat(starts - self._pool_base - (ends - lens), lens) + np.arange(total)
        entries = self._pool[index]
        flat = np.repeat(sample_of * CELLS, lens) + (entries >> 2)
        values = _VALUE_OF_CODE[entries & 3]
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

    def _gather(self, phys: np.ndarray, positions: np.ndarray) -> dict[str, np.ndarray]:
        return {
            "grids": self._decode(phys, positions).reshape((len(phys),) + GRID_SHAPE),
            "labels": self._s_label[phys, positions].astype(np.int64),
            "explorer_version": self._s_ev[phys, positions].astype(np.int64),
            "discriminator_version": self._s_dv[phys, positions].astype(np.int64),
            "episode_ids": self._c_episode[phys].copy(),
        }

    def sample(
        self, batch_size: int, rng: np.random.Generator | None = None, split: str = "train"
    ) -> SampleReply:
        """A batch drawn uniformly with replacement from the grids of `split`, as the record the
        buffer sends (`common.transport.wire.SampleReply`, status "ok" for a batch of one or more).

        Its grids are (B, 1, 60, 60) uint8 and its labels (B,) int16, both validated when they were
        inserted; num_classes is the store's (0 while it knows none), buffer_size, holdout_size and
        inserted_total its counts now. The sender and object set are the service's to fill in.
        `iter_batches` gives the versions and episode ids too. Raises ValueError when the split is
        empty (and `batch_size` > 0).
        """
        if split not in SPLITS:
            raise ValueError(f"split must be one of {SPLITS}, got {split!r}")
        batch_size = int(batch_size)
        if batch_size < 0:
            raise ValueError(f"batch_size must be >= 0, got {batch_size}")
        if batch_size == 0:
            grids, labels = np.zeros((0,) + GRID_SHAPE, dtype=np.uint8), np.zeros(0, dtype=np.int16)
        else:
            phys, positions = self._draw(batch_size, self._rng if rng is None else rng, split)
            grids = self._decode(phys, positions).reshape((batch_size,) + GRID_SHAPE)
            labels = self._s_label[phys, positions].copy()
        return SampleReply(
            grids=grids, labels=labels, num_classes=self.num_classes or 0, split=split,
            buffer_size=self._size, holdout_size=self._size_holdout, inserted_total=self._inserted_total,
        )

    def iter_batches(self, batch_size: int = 4096, split: str = "all") -> Iterator[dict[str, np.ndarray]]:
        """Every stored grid of `split` once, oldest chunk first, with what was stored beside it:
        dicts of "grids" (B, 1, 60, 60) uint8, "labels" (B,) int64, "explorer_version" and
        "discriminator_version" (B,) int64 (the versions add() was given) and "episode_ids" (B,) int64."""
        if split not in SPLITS:
            raise ValueError(f"split must be one of {SPLITS}, got {split!r}")
        if self._chead == self._ctail:
            return
        ids = np.arange(self._ctail, self._chead, dtype=np.int64)
        phys = ids % self._ccap
        if split != "all":
            phys = phys[self._c_holdout[phys] == (split == "holdout")]
        counts = self._c_count[phys].astype(np.int64)
        slot_c = np.repeat(phys, counts)
        slot_p = np.arange(int(counts.sum())) - np.repeat(np.cumsum(counts) - counts, counts)
        for begin in range(0, len(slot_c), batch_size):
            yield self._gather(slot_c[begin : begin + batch_size], slot_p[begin : begin + batch_size])

    def stats(self) -> dict:
        arrays = (
            self._c_count, self._c_episode, self._c_holdout, self._s_start, self._s_len,
            self._s_label, self._s_ev, self._s_dv, self._pool, self._open_grids,
        )
        bytes_used = int(sum(a.nbytes for a in arrays))
        live_chunks = self._chead - self._ctail
        per_chunk = sum(a.nbytes for a in arrays[:8]) // max(1, self._ccap)
        bytes_live = (
            live_chunks * per_chunk
            + 2 * (self._pool_head - self._live_pool_start())
            + CELLS * len(self._open)
        )
        size = self._size
        return {
            "size": size,
            "capacity": self.capacity,
            "inserted_total": self._inserted_total,
            "evicted_total": self._evicted_total,
            "bytes_used": bytes_used,
            "bytes_per_grid": bytes_used / size if size else 0.0,
            "bytes_live": int(bytes_live),
            "bytes_live_per_grid": bytes_live / size if size else 0.0,
            "train_size": self.split_size("train"),
            "holdout_size": self.split_size("holdout"),
            "holdout_fraction": self.holdout_fraction,
            "chunks": live_chunks,
            "open_episodes": len(self._open),
            "keyframe_interval": self.keyframe_interval,
        }

    # ------------------------------------------------------------------ persistence

    def save(self, path: str | Path) -> None:
        """Write the whole store (grids, metadata, open episodes, counters) to one .npz, atomically."""
        write_snapshot(self.snapshot(), path)

    def snapshot(self) -> dict[str, np.ndarray]:
        """Copies of everything `save` writes: take it under the caller's lock (tens of ms for 1e6
        grids), then `write_snapshot` it outside, while inserts and samples go on."""
        ids = np.arange(self._ctail, self._chead, dtype=np.int64)
        phys = ids % self._ccap if self._ccap else ids
        pool_start = self._live_pool_start()
        pool = self._pool[pool_start - self._pool_base : self._pool_head - self._pool_base]
        open_items = list(self._open.items())
        open_ep = np.array([e for e, _ in open_items], dtype=np.int64)
        open_state = np.array([s[1:] for _, s in open_items], dtype=np.int64).reshape(-1, 3)
        open_state[:, 0] -= self._ctail  # chunk ids relative to the oldest live chunk
        open_grids = self._open_grids[[s[0] for _, s in open_items]]
        meta = np.array(
            [
                FORMAT_VERSION, self.capacity, -1 if self.num_classes is None else self.num_classes,
                self.keyframe_interval, self.max_open_episodes, self.stale_after,
                self._inserted_total, self._evicted_total, self._next_sweep,
            ],
            dtype=np.int64,
        )
        arrays = {
            "meta": meta,
            "holdout_fraction": np.array(self.holdout_fraction),
            "c_count": self._c_count[phys],
            "c_episode": self._c_episode[phys],
            "s_start": self._s_start[phys] - pool_start,
            "s_len": self._s_len[phys],
            "s_label": self._s_label[phys],
            "s_ev": self._s_ev[phys],
            "s_dv": self._s_dv[phys],
            "pool": pool.copy(),  # a slice of the live pool: copied, unlike the gathers above
            "open_episode": open_ep,
            "open_state": open_state,
            "open_grids": open_grids,
        }
        return arrays

    @classmethod
    def load(cls, path: str | Path, seed: int | None = None) -> "GridStore":
        """A store restored from save(); sampling continues with a fresh generator from `seed`."""
        with open(path, "rb") as handle:
            data = np.load(io.BytesIO(handle.read()), allow_pickle=False)
            arrays = {key: data[key] for key in data.files}
        meta = arrays["meta"].tolist()
        if meta[0] != FORMAT_VERSION:
            raise ValueError(f"{path}: unknown grid store format {meta[0]}")
        _, capacity, num_classes, K, max_open, stale_after, inserted, evicted, next_sweep = meta
        store = cls(
            capacity=capacity,
            num_classes=None if num_classes < 0 else num_classes,
            seed=seed,
            keyframe_interval=K,
            holdout_fraction=float(arrays["holdout_fraction"]),
            max_open_episodes=max_open,
            stale_after=stale_after,
        )
        live = len(arrays["c_count"])
        store._ensure_chunks(live)
        store._c_count[:live] = arrays["c_count"]
        store._c_episode[:live] = arrays["c_episode"]
        store._c_holdout[:live] = episode_in_holdout(arrays["c_episode"], store.holdout_fraction)
        store._s_start[:live] = arrays["s_start"]
        store._s_len[:live] = arrays["s_len"]
        store._s_label[:live] = arrays["s_label"]
        store._s_ev[:live] = arrays["s_ev"]
        store._s_dv[:live] = arrays["s_dv"]
        store._chead = live
        store._pool = arrays["pool"].astype(np.uint16, copy=True)
        store._pool_head = len(store._pool)
        counts = store._c_count[:live].astype(np.int64)
        store._size = int(counts.sum())
        store._size_holdout = int(counts[store._c_holdout[:live]].sum())
        store._inserted_total, store._evicted_total = inserted, evicted
        for episode, (chunk, step, seen), grid in zip(
            arrays["open_episode"].tolist(), arrays["open_state"].tolist(), arrays["open_grids"]
        ):
            slot = store._open_slot()
            store._open[episode] = [slot, chunk if chunk >= 0 else -1, step, seen]
            store._open_grids[slot] = grid
        store._next_sweep = next_sweep
        return store
