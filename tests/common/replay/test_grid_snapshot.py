"""`common.replay.grid_snapshot`: a store written and loaded back is the same store and goes on alike."""

from __future__ import annotations

import numpy as np

from common.replay.grid_snapshot import load_snapshot, take_snapshot, write_snapshot
from common.replay.grid_store import GridStore
from tests.common.replay.test_grid_store import batches, export  # noqa: F401


def test_save_and_load_resume(tmp_path, batches):
    store = GridStore(capacity=4_000, num_classes=10, seed=0, holdout_fraction=0.2)
    control = GridStore(capacity=4_000, num_classes=10, seed=0, holdout_fraction=0.2)
    for batch in batches[:20]:
        store.add(**batch, explorer_version=4)
        control.add(**batch, explorer_version=4)
    path = tmp_path / "buffer.npz"
    write_snapshot(take_snapshot(store), path)
    loaded = load_snapshot(path, seed=1)
    assert export(loaded) == export(store)
    # the loaded store's own decoder: the same draws give the same grids as the store it was saved from
    np.testing.assert_array_equal(loaded.sample(512, rng=np.random.default_rng(3), split="all").grids,
                                  store.sample(512, rng=np.random.default_rng(3), split="all").grids)
    for key in ("size", "capacity", "inserted_total", "evicted_total", "train_size", "holdout_size", "open_episodes"):
        assert loaded.stats()[key] == store.stats()[key]
    for batch in batches[20:30]:  # open episodes continue as deltas after the restart
        loaded.add(**batch, explorer_version=5)
        control.add(**batch, explorer_version=5)
    assert export(loaded) == export(control)
    assert loaded.stats()["chunks"] == control.stats()["chunks"]
    empty = GridStore(capacity=10)
    write_snapshot(take_snapshot(empty), tmp_path / "empty.npz")
    assert len(load_snapshot(tmp_path / "empty.npz")) == 0
