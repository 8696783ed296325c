"""The Bayes discriminator: hand-worked updates, the posterior it reports, bare grids against
followed slots, the refined posterior it reports, and the info-gain explorer over its posterior,
on the real reference objects and the real env.

Coarse hypothesis grids keep the map builds to about a second; the defaults are measured by the
1000-trial evaluations in docs/results.md."""

from __future__ import annotations

import math

import numpy as np
import pytest

from common.agents.bayes import BayesDiscriminator
from common.agents.discriminators import make_discriminator
from common.agents.explorers import make_explorer
from common.agents.info_gain_explorer import InfoGainExplorer
from common.config.schema import WorldConfig
from common.evaluation.trials import EvalSpec, _run_chunk
from common.sim.env import FingerVecEnv
from common.sim.grid import GRID_SHAPE, GRID_SIZE, MOVE_DELTAS, UNEXPLORED, strip_marker
from common.sim.objects import load_object_set

# One pose per yaw, no shifts, no subsampling: a binary map per hypothesis.
COARSE = {"yaws": 12, "shifts": 1, "yaw_subsamples": 1, "shift_subsamples": 1}


def first_reading_flip(sensor_noise: float, mismatch: float) -> float:
    """q: a first reading disagrees with a binary map when exactly one of a sensor flip and a
    model mismatch happens (the module docstring's rule, worked by hand)."""
    p, f = sensor_noise, mismatch
    return p * (1.0 - f) + f * (1.0 - p)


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
    q = first_reading_flip(0.01, 0.0)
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
    q = first_reading_flip(p, f)
    expected = np.where(touches, 1 - q, q).reshape(10, -1).sum(axis=1)
    assert np.allclose(disc.episode_proba([0])[0], expected / expected.sum())


def test_the_reported_posterior_is_the_exact_marginal(objects, coarse):
    """The support drops hypotheses 40 nats below the best; what it reports still equals the
    marginal of the whole posterior, and the support's weights are that posterior."""
    env = FingerVecEnv(1, objects, WorldConfig(sensor_noise=0.01))
    try:
        env.reset(0, seed=5)
        coarse.start_episode(2, strip_marker(env.grids[0]))
        cells = coarse.cells[::37]
        coarse.observe_readings(np.full(len(cells), 2), cells, np.arange(len(cells)) % 3 == 0)
        log = coarse._log[2]
        full = np.exp(log - log.max())
        full /= full.sum()
        kept, weights = coarse.support(2)
        posterior = np.zeros(coarse.num_hypotheses)
        posterior[kept] = weights
        assert np.allclose(posterior, full, atol=1e-12)
        assert np.allclose(coarse.episode_proba([2])[0], full.reshape(10, -1).sum(axis=1), atol=1e-12)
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


def test_a_cell_no_hypothesis_tells_apart_changes_nothing(coarse):
    coarse.start_episode(1, np.full(GRID_SHAPE, UNEXPLORED, dtype=np.uint8))
    coarse.observe_readings([1, 1], [0, 59], [True, False])  # corners of the grid: free under all
    assert np.allclose(coarse.episode_proba([1]), 0.1)


def test_bare_grids_and_followed_slots_agree_after_the_border_walk(objects, coarse):
    env = FingerVecEnv(2, objects, WorldConfig(sensor_noise=0.01))
    try:
        for slot in range(2):
            env.reset(slot, seed=10 + slot)
            coarse.start_episode(slot, strip_marker(env.grids[slot]))
        assert np.allclose(coarse.predict_proba(strip_marker(env.grids)), coarse.episode_proba([0, 1]))
    finally:
        env.close()


def test_on_grids_alone_a_followed_slot_is_judged_as_its_grid_stands(objects):
    """readings="grid" counts what the grid shows, the last reading of each revealed cell: along a
    real random walk, re-readings and flips included, a followed slot's posterior equals the bare
    grid's at every step. Counting every reading ("all") it differs once a cell was read again."""
    world = WorldConfig(sensor_noise=0.05)  # flips often enough that re-readings disagree
    on_grid = BayesDiscriminator(objects, world, mismatch=0.0, refine_above=1.0, readings="grid", **COARSE)
    every = BayesDiscriminator(objects, world, mismatch=0.0, refine_above=1.0, **COARSE)
    env = FingerVecEnv(1, objects, world)
    rng = np.random.default_rng(3)
    try:
        env.reset(0, seed=21)
        for disc in (on_grid, every):
            disc.start_episode(0, strip_marker(env.grids[0]))
        differed = False
        for _ in range(300):
            position = env.positions[0].copy()
            move = int(rng.integers(len(MOVE_DELTAS)))
            env.step(np.array([move]), np.array([0]))
            target = position + MOVE_DELTAS[move]
            if np.all((target >= 0) & (target < GRID_SIZE)):
                for disc in (on_grid, every):
                    disc.observe_readings([0], [int(target[0] * GRID_SIZE + target[1])], env.contacts[[0]])
            bare = on_grid.predict_proba(strip_marker(env.grids[[0]]))
            assert np.allclose(on_grid.episode_proba([0]), bare, atol=1e-9)
            differed |= not np.allclose(every.episode_proba([0]), bare, atol=1e-6)
        assert differed
    finally:
        env.close()


def test_an_unknown_kind_of_readings_is_refused(objects):
    with pytest.raises(ValueError, match="readings must be one of"):
        BayesDiscriminator(objects, WorldConfig(), readings="some", **COARSE)


def test_make_discriminator_builds_bayes(objects):
    disc = make_discriminator("bayes", "reference", world=WorldConfig(sensor_noise=0.001), options=COARSE)
    assert isinstance(disc, BayesDiscriminator) and disc.num_classes == 10
    assert disc.sensor_noise == 0.001  # the world's flip probability, unless told another
    assumed = make_discriminator("bayes", objects, world=WorldConfig(sensor_noise=0.02),
                                 options={**COARSE, "sensor_noise": 0.005})
    assert assumed.sensor_noise == 0.005  # a wrong sensor model, on purpose
    with pytest.raises(ValueError, match="mismatch"):
        BayesDiscriminator(objects, mismatch=0.7, **COARSE)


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
