"""The Bayes discriminator's contact maps: the lattice against pose-by-pose tests, subsampled
maps summed from the finer binary ones, counts of touching poses, and the atomic cache."""

from __future__ import annotations

import numpy as np
import pytest

from common.agents.bayes_maps import HypothesisGrid, _compute_maps, _lattice_spacing, load_maps, unpack_counts
from common.config.schema import WorldConfig
from common.sim.objects import load_object_set
from common.sim.world import contact_radius


@pytest.fixture(scope="module")
def objects():
    return load_object_set("reference")


@pytest.mark.parametrize("grid", [HypothesisGrid(2, 2, 1, 2), HypothesisGrid(3, 1, 2, 2)])
def test_maps_on_the_lattice_equal_maps_pose_by_pose(objects, grid):
    """Each yaw tested once on the lattice of (cell - centre - shift) gives the very maps that
    testing every subsampled pose at every cell gives."""
    world = WorldConfig()
    assert _lattice_spacing(world, grid) is not None
    fast = _compute_maps(objects, world, grid, contact_radius(world))
    slow = _compute_maps(objects, world, grid, contact_radius(world), lattice=False)
    for a, b in zip(fast, slow):
        assert np.array_equal(a, b)
    assert _lattice_spacing(world, HypothesisGrid(5, 3)) is None  # 10 mm / 3 does not divide 5 mm


def test_subsampled_maps_are_sums_of_the_finer_binary_maps(objects, tmp_path):
    """A subsampled grid on the lattice is built from its finest binary grid (cached on the way)
    and gives the very counts of testing each subsampled pose."""
    world = WorldConfig()
    grid = HypothesisGrid(3, 1, 2, 2)
    assert grid.finest() == HypothesisGrid(6, 2)
    summed = load_maps(objects, world, grid, cache_dir=tmp_path)
    assert len(list((tmp_path / "bayes").iterdir())) == 2  # the fine grid's maps and these
    direct = _compute_maps(objects, world, grid, contact_radius(world), lattice=False)
    for a, b in zip(summed, direct):
        assert np.array_equal(a, b)


def test_subsampled_maps_count_touching_poses(objects, tmp_path):
    """With subsamples a hypothesis's count at a cell is how many of its poses touch it, so the
    counts lie in [0, levels] and cells near the outline take intermediate values."""
    grid = HypothesisGrid(yaws=6, shifts=1, yaw_subsamples=3, shift_subsamples=1)
    cells, planes, always = load_maps(objects, WorldConfig(), grid, cache_dir=tmp_path)
    assert planes.dtype == np.uint8 and len(planes) == 2  # counts 0..3 in two bit planes
    counts = np.stack([unpack_counts(planes, row, 10 * grid.poses_per_object) for row in range(len(cells))])
    assert counts.max() == grid.levels == 3
    assert ((counts > 0) & (counts < 3)).any()
    assert len(np.intersect1d(cells, always)) == 0


def test_maps_are_cached_atomically(objects, tmp_path):
    grid = HypothesisGrid(yaws=4, shifts=1)
    first = load_maps(objects, WorldConfig(), grid, cache_dir=tmp_path)
    builds = list((tmp_path / "bayes").iterdir())
    assert len(builds) == 1 and (builds[0] / "manifest.json").is_file()  # no temporary left behind
    second = load_maps(objects, WorldConfig(), grid, cache_dir=tmp_path)
    assert all(np.array_equal(a, b) for a, b in zip(first, second))
    load_maps(objects, WorldConfig(), HypothesisGrid(yaws=5, shifts=1), cache_dir=tmp_path)
    assert len(list((tmp_path / "bayes").iterdir())) == 2  # another resolution, another entry
