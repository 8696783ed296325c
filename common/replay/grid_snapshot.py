"""The grid store's persistence: a snapshot of its live arrays, open episodes and counters
(`take_snapshot`, under the caller's lock), written to one .npz atomically (`write_snapshot`,
outside it), and a store restored from one (`load_snapshot`).

A snapshot is the store's own layout (`common.replay.grid_store`), live chunks only, with offsets
made relative to the oldest live chunk; so these functions read and set the store's arrays
directly.
"""

from __future__ import annotations

import io
from pathlib import Path

import numpy as np

from common.files import write_atomically
from common.replay.grid_store import GridStore, episode_in_holdout

FORMAT_VERSION = 1


def take_snapshot(store: GridStore) -> dict[str, np.ndarray]:
    """Copies of the store's live arrays, its open episodes and counters: take it under the caller's
    lock (tens of ms for 1e6 grids), then `write_snapshot` it outside, while inserts and samples go on."""
    ids = np.arange(store._ctail, store._chead, dtype=np.int64)
    phys = ids % store._ccap if store._ccap else ids
    pool_start = store._live_pool_start()
    pool = store._pool[pool_start - store._pool_base : store._pool_head - store._pool_base]
    open_items = list(store._open.items())
    open_ep = np.array([e for e, _ in open_items], dtype=np.int64)
    open_state = np.array([s[1:] for _, s in open_items], dtype=np.int64).reshape(-1, 3)
    open_state[:, 0] -= store._ctail  # chunk ids relative to the oldest live chunk
    open_grids = store._open_grids[[s[0] for _, s in open_items]]
    meta = np.array(
        [
            FORMAT_VERSION, store.capacity, -1 if store.num_classes is None else store.num_classes,
            store.keyframe_interval, store.max_open_episodes, store.stale_after,
            store._inserted_total, store._evicted_total, store._next_sweep,
        ],
        dtype=np.int64,
    )
    arrays = {
        "meta": meta,
        "holdout_fraction": np.array(store.holdout_fraction),
        "c_count": store._c_count[phys],
        "c_episode": store._c_episode[phys],
        "s_start": store._s_start[phys] - pool_start,
        "s_len": store._s_len[phys],
        "s_label": store._s_label[phys],
        "s_ev": store._s_ev[phys],
        "s_dv": store._s_dv[phys],
        "pool": pool.copy(),  # a slice of the live pool: copied, unlike the gathers above
        "open_episode": open_ep,
        "open_state": open_state,
        "open_grids": open_grids,
    }
    return arrays


def write_snapshot(arrays: dict[str, np.ndarray], path: str | Path) -> None:
    """Write a `take_snapshot` to one .npz, atomically (`common.files.write_atomically`)."""
    write_atomically(path, lambda handle: np.savez(handle, **arrays))


def load_snapshot(path: str | Path, seed: int | None = None) -> GridStore:
    """A store restored from a written snapshot; sampling continues with a fresh generator from `seed`."""
    with open(path, "rb") as handle:
        data = np.load(io.BytesIO(handle.read()), allow_pickle=False)
        arrays = {key: data[key] for key in data.files}
    meta = arrays["meta"].tolist()
    if meta[0] != FORMAT_VERSION:
        raise ValueError(f"{path}: unknown grid store format {meta[0]}")
    _, capacity, num_classes, K, max_open, stale_after, inserted, evicted, next_sweep = meta
    store = GridStore(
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
