"""A compact, lossless FIFO store of labelled occupancy grids for the discriminator's buffer.

Why it is compact
-----------------
A raw grid is 3600 bytes, so the paper's 1e6-grid buffer would take 3.6 GB. But the grids of one
episode differ from one another in a few pixels: each step reveals about one cell, and sensor
noise now and then flips a cell between FREE and CONTACT. The store therefore keeps, per episode,
*chunks*: a keyframe (the sparse list of every cell that is not UNEXPLORED) followed by at most
``keyframe_interval - 1`` deltas (the cells that differ from the previous grid of the same
episode). A cell is one uint16 entry (`common.replay.grid_entries`), so a keyframe costs 2 bytes
per revealed cell and a typical delta 2-4 bytes.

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

A grid is decoded from its chunk's keyframe and deltas (`common.replay.grid_entries.decode_slots`).
An insert is checked whole before anything changes (`common.replay.grid_checks`); snapshots and
restarts are `common.replay.grid_snapshot`'s.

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

The store is not thread-safe; its grid table (`common.replay.grid_table`) serialises calls.
"""

from __future__ import annotations

import numpy as np

from common.replay.grid_checks import LABEL_MAX, check_fraction, check_insert
from common.replay.grid_entries import CELLS, CODE_OF_VALUE, changed_cells, decode_slots, revealed_cells
from common.sim.grid import GRID_SHAPE
from common.transport.messages import SampleReply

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
        if num_classes is not None and not 1 <= int(num_classes) <= LABEL_MAX + 1:
            raise ValueError(f"num_classes must be in [1, {LABEL_MAX + 1}], got {num_classes}")
        if not 1 <= int(keyframe_interval) <= 1024:
            raise ValueError(f"keyframe_interval must be in [1, 1024], got {keyframe_interval}")
        if int(max_open_episodes) < 1 or int(stale_after) < 1:
            raise ValueError("max_open_episodes and stale_after must be >= 1")
        self.capacity = int(capacity)
        self.num_classes = None if num_classes is None else int(num_classes)
        self.keyframe_interval = int(keyframe_interval)
        self.max_open_episodes = int(max_open_episodes)
        self.stale_after = int(stale_after)
        check_fraction(holdout_fraction)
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
        """Store a `common.transport.messages.GridBatch` (the one record of labelled grids, from the
        actor's loop to here, in process too); returns how many grids were stored, as `add`.

        Its grids' values are not scanned again: a GridBatch's grids were checked by
        `as_grid_batch` where they entered (its decode, from the wire or the journal) or written by
        the env's own encoder (in process). Everything else is checked as by `add`."""
        return self.add(batch.grids, batch.labels, batch.episode_ids, batch.step_indices, batch.episode_end,
                        batch.explorer_version, batch.discriminator_version, grids_checked=True)

    def add(
        self,
        grids: np.ndarray,
        labels: np.ndarray,
        episode_ids: np.ndarray,
        step_indices: np.ndarray,
        episode_end: np.ndarray | None = None,
        explorer_version: int = 0,
        discriminator_version: int = 0,
        *,
        grids_checked: bool = False,
    ) -> int:
        """Store a batch of grids (any mix of episodes, in arrival order); returns how many were stored.

        Grids are checked by `common.sim.grid.as_grid_batch` (any of its shapes, any integer
        dtype, no marker), unless `grids_checked` says that already happened (then they must be
        an (N, 1, 60, 60) uint8 batch). Everything is validated before anything changes: a
        ValueError leaves the store as it was.
        """
        g, labels, eps, steps, ends, ev, dv = check_insert(
            grids, labels, episode_ids, step_indices, episode_end, explorer_version, discriminator_version,
            self.num_classes, grids_checked=grids_checked,
        )
        revealed = revealed_cells(g.reshape(-1))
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
            changed = changed_cells(g[has_idx].reshape(-1), before.reshape(-1))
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
        entries[:n_k] = (flat_k % CELLS) * 4 + CODE_OF_VALUE[g_flat[flat_k]]
        entries[n_k:] = cells_d * 4 + CODE_OF_VALUE[g_flat[flat_d]]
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
        check_fraction(fraction)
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

    def sample(
        self, batch_size: int, rng: np.random.Generator | None = None, split: str = "train"
    ) -> SampleReply:
        """A batch drawn uniformly with replacement from the grids of `split`, as the record the
        buffer sends (`common.transport.messages.SampleReply`, status "ok" for a batch of one or
        more).

        Its grids are (B, 1, 60, 60) uint8 and its labels (B,) int16, both validated when they were
        inserted; num_classes is the store's (0 while it knows none), buffer_size, holdout_size and
        inserted_total its counts now. The sender and object set are the service's to fill in.
        Raises ValueError when the split is empty (and `batch_size` > 0).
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
            grids = decode_slots(self._pool, self._pool_base, self._s_start, self._s_len, phys, positions)
            grids = grids.reshape((batch_size,) + GRID_SHAPE)
            labels = self._s_label[phys, positions].copy()
        return SampleReply(
            grids=grids, labels=labels, num_classes=self.num_classes or 0, split=split,
            buffer_size=self._size, holdout_size=self._size_holdout, inserted_total=self._inserted_total,
        )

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
