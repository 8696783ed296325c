"""The one grid check (`as_grid_batch`), and the grid's quarter turns as an exact symmetry of the
world, checked against PyBullet."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from common.config.schema import WorldConfig
from common.sim.grid import (
    CONTACT,
    CURRENT,
    FREE,
    GRID_SIZE,
    OBJECT_CENTRE_CELL,
    UNEXPLORED,
    GridFormatError,
    as_grid_batch,
    quarter_turns,
)
from common.sim.objects import load_object_set
from common.sim.world import FingerWorld


def as_grid(contact: np.ndarray) -> torch.Tensor:
    grid = np.where(contact, CONTACT, FREE).astype(np.uint8)
    return torch.from_numpy(grid[None, None])


def test_as_grid_batch_accepts_grids_and_names_what_is_wrong():
    grid = np.full((GRID_SIZE, GRID_SIZE), UNEXPLORED, np.uint8)
    grid[4, 5] = CURRENT
    for array in (grid, grid[None], grid[None, None], np.stack([grid, grid]), grid.astype(np.int64)):
        batch = as_grid_batch(array)
        assert batch.dtype == np.uint8 and batch.shape == (len(array) if array.ndim == 3 else 1, 1, 60, 60)
    uint8_batch = grid[None, None]
    assert as_grid_batch(uint8_batch) is uint8_batch  # no copy when it already is one
    with pytest.raises(GridFormatError, match=r"found 63 \(1 cells, the first in grid 0 at row 4, column 5\)"):
        as_grid_batch(grid, allow_marker=False)  # the discriminator's view has no marker
    with pytest.raises(GridFormatError, match=r"must have shape \(N, 1, 60, 60\), got \(60, 60\)"):
        as_grid_batch(grid, batch_only=True)  # as the wire carries them
    with pytest.raises(GridFormatError, match=r"got \(2, 60, 61\)"):
        as_grid_batch(np.zeros((2, 60, 61), np.uint8))
    with pytest.raises(GridFormatError, match="integers .* got float32"):
        as_grid_batch(grid.astype(np.float32))
    with pytest.raises(GridFormatError, match="found 383"):  # not wrapped around to 127
        as_grid_batch(np.where(grid == CURRENT, 383, UNEXPLORED))
    assert as_grid_batch(np.zeros((0, 1, 60, 60), np.uint8)).shape == (0, 1, 60, 60)


def test_object_centre_cell_is_the_world_config_centre():
    world = WorldConfig()
    assert world.object_center[0] / world.step == pytest.approx(OBJECT_CENTRE_CELL)
    assert world.object_center[1] / world.step == pytest.approx(OBJECT_CENTRE_CELL)


def test_quarter_turns_keep_the_centre_and_compose():
    rng = np.random.default_rng(0)
    grids = torch.from_numpy(rng.choice(np.array([FREE, UNEXPLORED, CONTACT], dtype=np.uint8), size=(3, 1, 60, 60)))
    assert torch.equal(quarter_turns(grids, 0), grids)
    assert torch.equal(quarter_turns(grids, 1)[:, :, OBJECT_CENTRE_CELL, OBJECT_CENTRE_CELL],
                       grids[:, :, OBJECT_CENTRE_CELL, OBJECT_CENTRE_CELL])
    # Turning twice by one is turning once by two, on every cell not turned in from outside.
    inner = slice(1, GRID_SIZE)
    assert torch.equal(quarter_turns(quarter_turns(grids, 1), 1)[:, :, inner, inner],
                       quarter_turns(grids, 2)[:, :, inner, inner])
    assert quarter_turns(grids, 1).dtype == torch.uint8


@pytest.mark.parametrize("label", [0, 3, 8])
def test_a_quarter_turn_of_a_contact_map_is_the_map_of_the_object_turned(label):
    """Turning the grid by 90 degrees about the centre cell gives the contact map PyBullet
    computes for the object turned by 90 degrees (and its shift turned with it). The finger's
    tessellated mesh is not exactly round, so a few boundary cells may differ (0-2 of about 600
    contact cells, measured)."""
    config = WorldConfig()
    world = FingerWorld(load_object_set("reference"), config)
    try:
        body = world.body(0, label)
        cx, cy = config.object_center
        dx, dy, yaw = 0.003, -0.002, 37.0
        world.place(body, cx + dx, cy + dy, yaw)
        before = world.contact_map(body)
        # A turn of the grid by +90 degrees maps (x - cx, y - cy) to (-(y - cy), x - cx).
        world.place(body, cx - dy, cy + dx, yaw + 90.0)
        after = world.contact_map(body)
    finally:
        world.close()
    turned = quarter_turns(as_grid(before), 1)[0, 0].numpy() == CONTACT
    differ = turned != after
    assert after.sum() > 50
    assert differ.sum() <= 0.01 * after.sum(), f"{differ.sum()} of {after.sum()} contact cells differ"
