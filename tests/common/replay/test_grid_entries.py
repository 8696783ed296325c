"""`common.replay.grid_entries`: the store's vectorised decoder gives back every stored grid exactly."""

from __future__ import annotations

import numpy as np
import pytest

from common.replay.grid_entries import decode_slots
from common.replay.grid_snapshot import take_snapshot
from common.replay.grid_store import GridStore
from tests.common.replay.test_grid_store import batches, export, fill  # noqa: F401


@pytest.mark.parametrize("keyframe_interval", [1, 3, 16, 64])
def test_decode_slots_gives_every_stored_grid(batches, keyframe_interval):
    """Every slot of the snapshot decoded at once, in one shuffled batch, equals the grids decoded
    one entry list at a time (`export`)."""
    store = GridStore(capacity=5_000, num_classes=10, seed=0, keyframe_interval=keyframe_interval)
    fill(store, batches)
    arrays = take_snapshot(store)
    counts = arrays["c_count"].astype(np.int64)
    chunks = np.repeat(np.arange(len(counts)), counts)
    positions = np.arange(int(counts.sum())) - np.repeat(np.cumsum(counts) - counts, counts)
    order = np.random.default_rng(0).permutation(len(chunks))
    grids = decode_slots(arrays["pool"], 0, arrays["s_start"], arrays["s_len"], chunks[order], positions[order])
    expected = [row[0] for row in export(store)]
    assert len(grids) == len(store) == len(expected)
    assert [grids[i].tobytes() for i in np.argsort(order)] == expected
