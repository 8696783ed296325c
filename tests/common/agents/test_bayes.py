"""The Bayes discriminator: hand-worked updates, maps against PyBullet, the cache, and the
info-gain explorer over its posterior, on the real reference objects and the real env.

Coarse hypothesis grids keep the map builds to about a second; the defaults are measured by the
1000-trial evaluations in docs/results.md."""

from __future__ import annotations

import math

import numpy as np
import pytest

from common.agents.bayes import (BayesDiscriminator, HypothesisGrid, _compute_maps, _lattice_spacing, contact_map,
                                 flip_rate, load_maps, unpack_counts)
from common.config import WorldConfig
from common.agents.discriminators import make_discriminator
from common.sim.env import FingerVecEnv
from common.evaluation.trials import EvalSpec, _run_chunk
from common.agents.explorers import InfoGainExplorer, make_explorer
from common.sim.grid import GRID_SHAPE, UNEXPLORED, strip_marker
from common.sim.objects import load_object_set
from common.sim.world import contact_radius

# One pose per yaw, no shifts, no subsampling: a binary map per hypothesis.
COARSE = {"yaws": 12, "shifts": 1, "yaw_subsamples": 1, "shift_subsamples": 1}


@pytest.fixture(scope="module")
def objects():
    return load_object_set("reference")


@pytest.fixture(scope="module")
def coarse(objects):
    return BayesDiscriminator(objects, WorldConfig(sensor_noise=0.01), mismatch=0.0, **COARSE)


def test_one_reading_and_its_contradiction_by_hand(coarse):
    """A contact reading weighs each hypothesis by 1 - q where its map says contact and by q
    where it says free; reading the same cell free then cancels it exactly (the cell's truth is
    one fixed value, so one of the two readings was a flip whichever it is)."""
    q = flip_rate(0.01, 0.0)
    assert q == pytest.approx(0.01)
    coarse.start_episode(0, np.full(GRID_SHAPE, UNEXPLORED, dtype=np.uint8))
    assert np.allclose(coarse.episode_proba([0]), 0.1)  # uniform prior over the 10 objects
    row = int(np.argmax([np.ptp(coarse.cell_counts(r)) for r in range(len(coarse.cells))]))  # a cell they split on
    cell = int(coarse.cells[row])
    touches = coarse.cell_counts(row).astype(bool)  # binary maps: levels == 1
    coarse.observe_readings([0], [cell], [True])
    expected = np.where(touches, 1 - q, q).reshape(10, -1).sum(axis=1)
    assert np.allclose(coarse.episode_proba([0])[0], expected / expected.sum())
    coarse.observe_readings([0], [cell], [False])
    assert np.allclose(coarse.episode_proba([0]), 0.1)


def test_the_mismatch_floor_is_on_the_cells_truth_not_on_each_reading(objects):
    """With a floor f a binary map gives its cell probability 1 - f of the truth it predicts;
    two contact readings of one cell then weigh a hypothesis predicting contact by
    (1-f)(1-p)^2 + f p^2 and one predicting free by f (1-p)^2 + (1-f) p^2: the second reading
    is evidence about the sensor, so a hypothesis that mispredicts the cell pays the floor once."""
    p, f = 0.01, 0.05
    disc = BayesDiscriminator(objects, WorldConfig(sensor_noise=p), mismatch=f, **COARSE)
    disc.start_episode(0, np.full(GRID_SHAPE, UNEXPLORED, dtype=np.uint8))
    row = int(np.argmax([np.ptp(disc.cell_counts(r)) for r in range(len(disc.cells))]))
    touches = disc.cell_counts(row).astype(bool)
    disc.observe_readings([0, 0], [int(disc.cells[row])] * 2, [True, True])
    agree, disagree = (1 - f) * (1 - p) ** 2 + f * p ** 2, f * (1 - p) ** 2 + (1 - f) * p ** 2
    expected = np.where(touches, agree, disagree).reshape(10, -1).sum(axis=1)
    assert np.allclose(disc.episode_proba([0])[0], expected / expected.sum())
    # One reading alone is the old per-reading rule: 1 - q against q.
    disc.start_episode(0, np.full(GRID_SHAPE, UNEXPLORED, dtype=np.uint8))
    disc.observe_readings([0], [int(disc.cells[row])], [True])
    expected = np.where(touches, 1 - disc.q, disc.q).reshape(10, -1).sum(axis=1)
    assert np.allclose(disc.episode_proba([0])[0], expected / expected.sum())


def test_the_reported_posterior_is_the_exact_marginal(objects, coarse):
    """The support drops hypotheses 40 nats below the best; what it reports still equals the
    marginal of the whole posterior, and `posterior` is that posterior."""
    env = FingerVecEnv(1, objects, WorldConfig(sensor_noise=0.01))
    try:
        env.reset(0, seed=5)
        coarse.start_episode(2, strip_marker(env.grids[0]))
        cells = coarse.cells[::37]
        coarse.observe_readings(np.full(len(cells), 2), cells, np.arange(len(cells)) % 3 == 0)
        log = coarse._log[2]
        full = np.exp(log - log.max())
        full /= full.sum()
        assert np.allclose(coarse.posterior(2), full, atol=1e-12)
        assert np.allclose(coarse.episode_proba([2])[0], full.reshape(10, -1).sum(axis=1), atol=1e-12)
        kept, _ = coarse.support(2)
        assert len(kept) < coarse.num_hypotheses  # the contradictory readings rule most out
    finally:
        env.close()


def test_rows_and_columns_of_the_bit_planes_agree(objects, tmp_path):
    """A cell's row of counts, the counts of chosen hypotheses there, and whole maps of chosen
    hypotheses read the same bits (here counts 0..4, three planes)."""
    disc = BayesDiscriminator(objects, WorldConfig(), yaws=6, shifts=1, yaw_subsamples=4, shift_subsamples=1,
                              cache_dir=tmp_path)
    assert len(disc.planes) == 3
    chosen = np.array([0, 5, 7, 8, 33, 59])
    maps = disc.hypothesis_counts(chosen)
    for row in (0, len(disc.cells) // 2, len(disc.cells) - 1):
        whole = disc.cell_counts(row)
        assert whole.max() <= 4
        assert np.array_equal(whole[chosen], disc.cell_counts(row, chosen))
        assert np.array_equal(maps[:, row], whole[chosen])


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


def test_a_cell_no_hypothesis_tells_apart_changes_nothing(coarse):
    coarse.start_episode(1, np.full(GRID_SHAPE, UNEXPLORED, dtype=np.uint8))
    coarse.observe_readings([1, 1], [0, 59], [True, False])  # corners of the grid: free under all
    assert np.allclose(coarse.episode_proba([1]), 0.1)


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


def test_geometric_map_agrees_with_pybullet_contact(objects):
    """The map at the exact pose against the env's own contact test, every cell of 3 episodes."""
    world = WorldConfig()
    env = FingerVecEnv(1, objects, world)
    try:
        for seed in range(3):
            env.reset(0, seed=seed)
            episode = env.episodes[0]
            pose = episode.pose
            truth = np.array([[episode.true_contact(r, c) for c in range(60)] for r in range(60)])
            predicted = contact_map(objects.polygons[pose.label], pose.x, pose.y, pose.yaw_deg,
                                    contact_radius(world), world)
            assert truth.sum() > 100
            # Cells whose centre lies within a fraction of a millimetre of the reach may differ
            # (PyBullet's finger is a tessellated sphere); we measured about 1 per pose.
            assert (predicted != truth).sum() <= 4
    finally:
        env.close()


def test_bare_grids_and_followed_slots_agree_after_the_border_walk(objects, coarse):
    env = FingerVecEnv(2, objects, WorldConfig(sensor_noise=0.01))
    try:
        for slot in range(2):
            env.reset(slot, seed=10 + slot)
            coarse.start_episode(slot, strip_marker(env.grids[slot]))
        assert np.allclose(coarse.predict_proba(strip_marker(env.grids)), coarse.episode_proba([0, 1]))
    finally:
        env.close()


def test_make_discriminator_builds_bayes(objects):
    disc = make_discriminator("bayes", "reference", world=WorldConfig(sensor_noise=0.001), options=COARSE)
    assert isinstance(disc, BayesDiscriminator) and disc.num_classes == 10
    assert disc.q == pytest.approx(flip_rate(0.001, disc.mismatch))
    assumed = make_discriminator("bayes", objects, world=WorldConfig(sensor_noise=0.02),
                                 options={**COARSE, "sensor_noise": 0.005})
    assert assumed.sensor_noise == 0.005  # a wrong sensor model, on purpose
    with pytest.raises(ValueError, match="mismatch"):
        BayesDiscriminator(objects, mismatch=0.7, **COARSE)


def test_info_gain_over_the_posterior_takes_the_most_informative_move(objects, coarse):
    env = FingerVecEnv(1, objects, WorldConfig(sensor_noise=0.01))
    try:
        env.reset(0, seed=3)
        coarse.start_episode(0, strip_marker(env.grids[0]))
        explorer = make_explorer("info-gain", 1, seed=0, discriminator=coarse)
        assert isinstance(explorer, InfoGainExplorer) and explorer.uses_posterior
        move = int(explorer.act(env.grids, env.positions, np.array([0]))[0])
        gains = explorer.last_gains[0]
        assert gains[move] == np.nanmax(gains) and gains[move] > 0
        # The gain is the mutual information of object and reading, at most the object entropy.
        assert np.nanmax(gains) <= -np.sum(coarse.episode_proba([0]) * np.log(coarse.episode_proba([0]))) + 1e-9
    finally:
        env.close()


def test_far_from_anything_informative_it_heads_for_the_nearest_uncertain_cell(objects, coarse):
    """From a corner, where no neighbour's reading can tell objects apart, the first moves go
    towards the object (down or right), not off the grid."""
    coarse.start_episode(0, np.full(GRID_SHAPE, UNEXPLORED, dtype=np.uint8))
    explorer = InfoGainExplorer(1, seed=0, discriminator=coarse)
    grid = np.full((1, *GRID_SHAPE), UNEXPLORED, dtype=np.uint8)
    grid[0, 0, 0, 0] = 63
    move = int(explorer.act(grid, np.array([[0, 0]]), np.array([0]))[0])
    assert np.nanmax(explorer.last_gains[0]) <= InfoGainExplorer.POSTERIOR_MIN_GAIN
    assert move in (1, 2)


@pytest.mark.parametrize("explorer", ["info-gain", "random"])
def test_full_episodes_with_bayes(explorer):
    spec = EvalSpec(explorer, "bayes", noise=0.005, trials=3, seed=2, max_actions=120, envs_per_worker=2,
                    discriminator_options=COARSE)
    records = _run_chunk(spec, [0, 1, 2], keep_grids=set())
    assert sorted(r.trial for r in records) == [0, 1, 2]
    for record in records:
        assert 1 <= record.actions <= 120
        assert record.confidence > 0.98 or record.actions == 120
    if explorer == "info-gain":  # even 12 yaws name most objects within a few dozen moves
        assert sum(r.actions < 120 for r in records) >= 2
        assert math.isfinite(np.mean([r.actions for r in records]))
