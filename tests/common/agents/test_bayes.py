"""The Bayes discriminator: hand-worked updates, maps against PyBullet, the cache, and the
info-gain explorer over its posterior, on the real reference objects and the real env.

Coarse hypothesis grids keep the map builds to about a second; the defaults are measured by the
1000-trial evaluations in docs/results.md."""

from __future__ import annotations

import math

import numpy as np
import pytest

from common.agents.bayes import (CONTACT_CURVE_MM, CONTACT_CURVE_P, BayesDiscriminator, HypothesisGrid,
                                 PoseRefinement, _cell_centres, _compute_maps, _contact_offset, _edge_table,
                                 _lattice_spacing, _offsets_each, _to_object_frame, contact_map, contact_probability,
                                 flip_rate, load_maps, measure_contact_curve, unpack_counts)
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
    # The grid alone: the refinement on continuous poses is tested by its own tests below.
    return BayesDiscriminator(objects, WorldConfig(sensor_noise=0.01), mismatch=0.0, refine_above=1.0, **COARSE)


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


# ----------------------------------------------------------------------------- refinement on continuous poses
def test_contact_probability_follows_the_measured_curve_within_the_floor():
    f = 0.001
    far_inside, far_outside = contact_probability(np.array([-0.001, 0.001]), f)
    assert far_inside == pytest.approx(1 - f) and far_outside == pytest.approx(f)
    # At the curve's points it is the measured share; between two, their mean at the midpoint.
    assert contact_probability(np.array([CONTACT_CURVE_MM[6] / 1000]), f)[0] == pytest.approx(CONTACT_CURVE_P[6])
    middle = (CONTACT_CURVE_MM[6] + CONTACT_CURVE_MM[7]) / 2000
    assert contact_probability(np.array([middle]), f)[0] == pytest.approx((CONTACT_CURVE_P[6] + CONTACT_CURVE_P[7]) / 2)
    assert np.all(np.diff(CONTACT_CURVE_P) <= 0)  # farther out, never more contact


def test_batched_offsets_equal_each_polygons_offsets(objects):
    """`_offsets_each` (every pose against its own polygon, float32, polygons padded to one vertex
    count) gives `_contact_offset` of each polygon, a triangle among octagons included."""
    rng = np.random.default_rng(0)
    polygons = list(objects.polygons) + [np.array([[0.05, 0.0], [-0.03, 0.04], [-0.03, -0.04]])]
    labels = rng.integers(len(polygons), size=40)
    points = rng.uniform(-0.13, 0.13, size=(40, 25, 2))
    batched = _offsets_each(points, _edge_table(polygons)[labels], 0.02)
    for row, label in enumerate(labels):
        assert np.allclose(batched[row], _contact_offset(points[row], polygons[label], 0.02), atol=1e-6)


def _refinement_inputs(objects, label, yaw, cells_near=0.004):
    """Read cells near the outline of object `label` at (centre, yaw), read without flips."""
    world = WorldConfig()
    radius = contact_radius(world)
    centre = np.asarray(world.object_center)
    cells = _cell_centres(world).reshape(-1, 2)
    offsets = _contact_offset(_to_object_frame(cells, centre, math.radians(yaw)), objects.polygons[label], radius)
    read = np.flatnonzero(np.abs(offsets) < cells_near)
    p = 0.005
    contact = offsets[read] <= 0
    if_contact = np.where(contact, math.log1p(-p), math.log(p))
    if_free = np.where(contact, math.log(p), math.log1p(-p))
    return world, radius, cells[read], if_contact, if_free


def refine_evidence(polygons, world, labels, centres, widths, points, if_contact, if_free, floor, radius, rounds,
                    splits, rng, prune=True):
    """One `PoseRefinement` from scratch: the boxes (named by their index), the readings, `rounds` splits; its leaves."""
    refinement = PoseRefinement(polygons, world, radius, floor, rng, prune=prune)
    refinement.read(points, if_contact, if_free)
    refinement.add_boxes(np.asarray(labels), np.arange(len(labels)), centres, widths)
    refinement.split(rounds, splits)
    return refinement.leaves()


def test_pruned_refinement_equals_computing_every_cell_again(objects):
    """A leaf's child computes again only the cells whose offset can have crossed into the
    curve's range; the leaves are the same as when every cell is computed again."""
    world, radius, points, if_contact, if_free = _refinement_inputs(objects, 3, 40.0)
    centres = np.array([[37.5, 0.0, 0.0], [42.5, 0.0, 0.0], [122.5, 0.002, -0.002]])
    widths = np.array([[5.0, 0.002, 0.002]] * 3)
    runs = [refine_evidence(objects.polygons, world, np.array([3, 3, 5]), centres, widths, points, if_contact,
                            if_free, 0.0005, radius, rounds=6, splits=8, rng=np.random.default_rng(1), prune=prune)
            for prune in (True, False)]
    # Object 3's 8 best leaves are cut into 8 each round; object 5, far behind, is not cut
    # (CONTEND_NATS), and its leaves more than LEAF_CUT nats down are dropped.
    assert runs[0].shape == runs[1].shape and len(runs[0]) > 24 + 3 * 8 * 7
    assert np.allclose(runs[0], runs[1], atol=1e-6)


def test_refinement_volumes_add_up_to_the_cells_it_searched(objects):
    """With no readings every leaf's likelihood is 1, so an object's evidence is the volume of its
    cells (in cells): the leaves tile them exactly, whatever was cut."""
    world = WorldConfig()
    centres = np.array([[2.5, 0.0, 0.0], [7.5, 0.0, 0.0], [12.5, 0.0, 0.0], [2.5, 0.002, 0.0]])
    leaves = refine_evidence(objects.polygons, world, np.array([0, 0, 0, 1]), centres,
                             np.array([[5.0, 0.002, 0.002]] * 4), np.zeros((0, 2)), np.zeros(0), np.zeros(0),
                             0.0005, contact_radius(world), rounds=3, splits=2, rng=np.random.default_rng(0))
    for label, cells in ((0, 3), (1, 1)):
        mine = leaves[leaves[:, 0] == label]
        assert np.exp(mine[:, 4]).sum() == pytest.approx(cells)
        assert np.all(mine[:, 5] == 0.0)


def test_the_refined_posterior_matches_a_brute_force_integral(objects):
    """On 8 readings of object 6 (the posterior is split between objects 0 and 7, with a tail),
    the refinement's object posterior over every pose of the prior (24 cells of 15 degrees per
    object) agrees with a plain Monte Carlo integral of the same likelihood over 100,000 poses per
    object."""
    world, radius, points, if_contact, if_free = _refinement_inputs(objects, 6, 200.0)
    points, if_contact, if_free = points[::20], if_contact[::20], if_free[::20]
    grid = HypothesisGrid(24, 1)
    poses = grid.poses(world)
    labels = np.repeat(np.arange(10), len(poses))
    centres = np.tile(poses, (10, 1))
    widths = np.tile([[15.0, 0.01, 0.01]], (len(centres), 1))
    leaves = refine_evidence(objects.polygons, world, labels, centres, widths, points, if_contact, if_free,
                             0.0005, radius, rounds=10, splits=64, rng=np.random.default_rng(0))
    mass = leaves[:, 4] + leaves[:, 5]
    refined = np.array([np.logaddexp.reduce(mass[leaves[:, 0] == k]) for k in range(10)])
    rng = np.random.default_rng(1)
    brute = []
    for label in range(10):
        n = 100_000
        sample = np.column_stack([rng.uniform(0, 360, n), rng.uniform(-0.005, 0.005, (n, 2))])
        local = _to_object_frame(points, np.asarray(world.object_center) + sample[:, 1:], np.radians(sample[:, 0]))
        truth = contact_probability(_contact_offset(local, objects.polygons[label], radius), 0.0005)
        loglik = np.logaddexp(np.log(truth) + if_contact, np.log1p(-truth) + if_free).sum(axis=1)
        brute.append(np.logaddexp.reduce(loglik) - math.log(n) + math.log(len(poses)))
    as_proba = lambda log: np.exp(log - np.max(log)) / np.exp(log - np.max(log)).sum()  # noqa: E731
    brute = as_proba(np.array(brute))
    assert brute[[0, 7]].min() > 0.3  # a posterior worth comparing: two objects near even
    assert np.abs(as_proba(refined) - brute).max() < 0.03


def test_episode_proba_is_refined_above_the_trigger_only(objects):
    """Above `refine_above` the slot reports the refinement's posterior; with 1 it reports the
    grid's marginal, which the refinement never changes."""
    env = FingerVecEnv(1, objects, WorldConfig(sensor_noise=0.005))
    try:
        env.reset(0, seed=4)
        grids = {}
        for trigger in (0.0, 1.0):
            disc = BayesDiscriminator(objects, WorldConfig(sensor_noise=0.005), refine_above=trigger, **COARSE)
            disc.start_episode(0, strip_marker(env.grids[0]))
            kept, weights = disc.support(0)
            grids[trigger] = np.bincount(disc.labels[kept], weights, minlength=10)
            reported = disc.episode_proba([0])[0]
            expected = disc.refine(0).proba if trigger == 0.0 else grids[trigger]
            assert np.allclose(reported, expected)
            assert disc.refine(0) is disc.refine(0)  # cached until the next reading
            # The explorer weighs readings by the refined object posterior once there is one.
            kept, weights = disc.explorer_support(0)
            assert np.allclose(np.bincount(disc.labels[kept], weights, minlength=10), disc.refine(0).proba)
        assert np.allclose(grids[0.0], grids[1.0])
    finally:
        env.close()


def test_later_readings_extend_the_leaves_exactly(objects):
    """A refinement told of new cells and of a cell read again has the cells' truths and the
    log-likelihoods it would compute afresh for the same leaves. (A pruned child keeps its parent's
    offset where neither can reach the curve's range, so the truths agree, not every offset.)"""
    world, radius, points, if_contact, if_free = _refinement_inputs(objects, 2, 100.0)
    refinement = PoseRefinement(objects.polygons, world, radius, 0.0005, np.random.default_rng(0))
    refinement.read(points[:10], if_contact[:10], if_free[:10])
    refinement.add_boxes(np.array([2, 4]), np.array([7, 7]), np.array([[97.5, 0.0, 0.0], [97.5, 0.0, 0.0]]),
                         np.array([[5.0, 0.002, 0.002]] * 2))
    refinement.split(3, 4)
    again_contact, again_free = if_contact.copy(), if_free.copy()
    again_contact[3] += math.log(0.005)  # cell 3 read once more, the other way
    again_free[3] += math.log1p(-0.005)
    refinement.read(points, again_contact, again_free)
    local = _to_object_frame(points, np.asarray(world.object_center) + refinement.poses[:, 1:],
                             np.radians(refinement.poses[:, 0]))
    fresh = _offsets_each(local, _edge_table(objects.polygons)[refinement.labels], radius)
    assert refinement.offsets.shape == fresh.shape
    assert np.allclose(contact_probability(refinement.offsets, 0.0005), contact_probability(fresh, 0.0005), atol=1e-4)
    assert np.allclose(refinement.offsets[:, 10:], fresh[:, 10:], atol=1e-6)  # new cells: computed for every leaf
    assert np.allclose(refinement.loglik, refinement._loglik(refinement.offsets), atol=1e-9)
    # Boxes already there are not added twice.
    leaves = len(refinement.labels)
    refinement.add_boxes(np.array([2]), np.array([7]), np.array([[97.5, 0.0, 0.0]]), np.array([[5.0, 0.002, 0.002]]))
    assert len(refinement.labels) == leaves


def test_pybullet_contact_near_the_outline_is_the_curve_the_refinement_assumes(objects):
    """`measure_contact_curve` on a few poses: well inside the radius PyBullet reports contact,
    beyond it never, and in between a share in the neighbourhood of `CONTACT_CURVE_P`."""
    measured = measure_contact_curve(objects, poses=40, seed=0)
    bins = [b for b in measured["bins"] if b["cells"] >= 20]
    assert len(bins) >= 7
    for measured_bin in bins:
        expected = contact_probability(np.array([(measured_bin["from_mm"] + measured_bin["to_mm"]) / 2000]), 0.0)[0]
        assert abs(measured_bin["p_contact"] - expected) < 0.25, measured_bin
    assert measured["bins"][-1]["p_contact"] == 0.0  # 0.05-0.1 mm beyond the radius: never
