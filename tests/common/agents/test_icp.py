"""The ICP discriminator (Edge-ICP / PPO-ICP baselines): clouds, decisions, memoisation, speed."""

from __future__ import annotations

import time

import numpy as np
import pytest

from common.agents.icp import ICPDiscriminator, grid_to_points
from common.sim.grid import CONTACT, CURRENT, FREE, GRID_SIZE, UNEXPLORED
from common.sim.objects import load_object_set
from tests.common.agents.icp_helpers import STEP, WORLD, outline_grid, posed_polygon, random_pose


@pytest.fixture(scope="module")
def objects():
    return load_object_set("reference")


@pytest.fixture(scope="module")
def icp(objects):
    return ICPDiscriminator(objects, WORLD)


def test_grid_to_points_uses_cell_centres_in_world_metres():
    grid = np.full((1, GRID_SIZE, GRID_SIZE), UNEXPLORED, dtype=np.uint8)
    grid[0, 3, 7] = CONTACT
    grid[0, 59, 0] = CONTACT
    grid[0, 10, 10] = FREE
    points = grid_to_points(grid)
    assert points.shape == (2, 2)
    np.testing.assert_allclose(sorted(map(tuple, points)), [(0.015, 0.035), (0.295, 0.0)])
    assert grid_to_points(grid[0], step=0.01).tolist() == [[0.03, 0.07], [0.59, 0.0]]
    assert grid_to_points(np.zeros((GRID_SIZE, GRID_SIZE), dtype=np.uint8)).shape == (0, 2)


def test_names_the_true_object_from_a_complete_outline(objects, icp):
    rng = np.random.default_rng(0)
    times = []
    for trial in range(10):
        label = trial % len(objects.polygons)
        yaw, shift = random_pose(rng)
        grid = outline_grid(posed_polygon(objects.polygons[label], yaw, shift))
        points = grid_to_points(grid)
        assert len(points) >= 40
        start = time.process_time()
        errors = icp.match_errors(points)
        times.append(time.process_time() - start)
        probs = icp.predict_proba(grid[None])[0]
        assert errors.shape == (objects.num_classes,)
        assert errors.argmin() == label
        # A complete outline fits its own model to about a quarter cell, and no other within
        # the threshold.
        assert errors[label] < 0.0016
        assert probs[label] == probs.max() == 1.0, (label, np.round(errors * 1e3, 2))
    print(f"\nICP on complete outlines: {1e3 * np.mean(times):.2f} ms CPU per decision")


def test_partial_outline_keeps_the_true_object_among_the_matches(objects, icp):
    # A run of 30 outline cells, what an edge follower has after about 30 contacts: the true
    # object must be among the matches (others may match too).
    rng = np.random.default_rng(1)
    for trial in range(4):
        label = (3 * trial + 1) % len(objects.polygons)
        placed = posed_polygon(objects.polygons[label], *random_pose(rng))
        points = grid_to_points(outline_grid(placed))
        centre = points.mean(axis=0)
        order = np.argsort(np.arctan2(*(points - centre).T[::-1]))
        run = np.roll(points[order], -int(rng.integers(len(points))), axis=0)[:30]
        errors = icp.match_errors(run)
        assert errors[label] <= icp.error_threshold
        grid = np.full((1, 1, GRID_SIZE, GRID_SIZE), UNEXPLORED, dtype=np.uint8)
        cells = np.rint(run / STEP).astype(int)
        grid[0, 0, cells[:, 0], cells[:, 1]] = CONTACT
        probs = icp.predict_proba(grid)[0]
        assert probs[label] == probs.max() > 1.0 / objects.num_classes


def test_too_few_points_or_no_match_give_the_uniform_distribution(objects, icp):
    n = objects.num_classes
    empty = np.full((1, GRID_SIZE, GRID_SIZE), UNEXPLORED, dtype=np.uint8)
    four = empty.copy()
    four[0, [20, 20, 21, 21], [30, 31, 31, 32]] = CONTACT
    # Contact cells scattered over the whole workspace lie on no object's outline.
    scattered = empty.copy()
    rng = np.random.default_rng(2)
    scattered[0, rng.integers(0, GRID_SIZE, 40), rng.integers(0, GRID_SIZE, 40)] = CONTACT
    assert icp.match_errors(grid_to_points(scattered)).min() > icp.error_threshold
    probs = icp.predict_proba(np.stack([empty, four, scattered]))
    np.testing.assert_allclose(probs, np.full((3, n), 1.0 / n))
    # min_points is a parameter: with it at 4 the four cells are aligned (short runs fit many
    # objects, but the result is a proper distribution either way).
    loose = ICPDiscriminator(objects, WORLD, min_points=4)
    row = loose.predict_proba(four[None])[0]
    assert row.sum() == pytest.approx(1.0)
    assert np.count_nonzero(row) >= 1


def test_rows_are_distributions_over_matched_objects(objects, icp):
    rng = np.random.default_rng(4)
    grids = []
    for label in (2, 5, 7):
        grids.append(outline_grid(posed_polygon(objects.polygons[label], *random_pose(rng))))
    short = np.full((1, GRID_SIZE, GRID_SIZE), UNEXPLORED, dtype=np.uint8)
    short[0, 10, 20:33] = CONTACT  # a 6 cm straight run: many objects have such an edge
    grids.append(short)
    probs = icp.predict_proba(np.stack(grids))
    assert probs.shape == (4, objects.num_classes) and probs.dtype == np.float64
    np.testing.assert_allclose(probs.sum(axis=1), 1.0)
    for row in probs:
        nonzero = row[row > 0]
        np.testing.assert_allclose(nonzero, 1.0 / len(nonzero))  # equal among matches
    assert probs[:3].argmax(axis=1).tolist() == [2, 5, 7]


def test_results_are_memoised_on_the_contact_mask(objects):
    icp = ICPDiscriminator(objects, WORLD)
    rng = np.random.default_rng(5)
    grid = outline_grid(posed_polygon(objects.polygons[4], *random_pose(rng)))
    first = icp.predict_proba(grid[None])
    assert len(icp._cache) == 1
    # Free, unexplored and marker cells do not change the contact mask, so nothing is recomputed.
    later = grid.copy()
    later[0, :5, :5] = UNEXPLORED
    later[0, 0, 0] = CURRENT
    start = time.perf_counter()
    again = icp.predict_proba(np.stack([later, grid]))
    elapsed = time.perf_counter() - start
    assert len(icp._cache) == 1
    np.testing.assert_array_equal(again, np.concatenate([first, first]))
    assert elapsed < 0.005
    # A new contact cell is a new decision.
    more = grid.copy()
    more[0, 0, 59] = CONTACT
    icp.predict_proba(more[None])
    assert len(icp._cache) == 2
    # Returned rows are copies: changing them does not touch the cache.
    again[0, :] = 0.0
    np.testing.assert_array_equal(icp.predict_proba(grid[None]), first)
    # One grid may come without the batch axis.
    np.testing.assert_array_equal(icp.predict_proba(grid), first)
    np.testing.assert_array_equal(icp.predict_proba(grid[0]), first)


def test_thresholds_and_orientations_are_parameters(objects):
    rng = np.random.default_rng(6)
    grid = outline_grid(posed_polygon(objects.polygons[8], *random_pose(rng)))
    points = grid_to_points(grid)
    strict = ICPDiscriminator(objects, WORLD, error_threshold=1e-4)
    n = objects.num_classes
    np.testing.assert_allclose(strict.predict_proba(grid[None]), np.full((1, n), 1.0 / n))
    coarse = ICPDiscriminator(objects, WORLD, num_orientations=12)
    assert coarse.num_classes == n
    assert coarse.match_errors(points).argmin() == 8
    # Aligning every hypothesis to convergence finds the same best fit as the screened default.
    exhaustive = ICPDiscriminator(objects, WORLD, screen_iterations=0, stop_at_match=False, max_iterations=30)
    default = ICPDiscriminator(objects, WORLD)
    assert default.match_errors(points)[8] == pytest.approx(exhaustive.match_errors(points)[8], abs=1e-4)


def test_a_decision_is_fast(objects, icp):
    # Target: under 5 ms per decision on one core for clouds of 10-150 points. The bound asserted
    # is loose so that a loaded CI machine does not flake; the mean is printed.
    rng = np.random.default_rng(7)
    clouds = []
    for trial in range(6):
        placed = posed_polygon(objects.polygons[trial], *random_pose(rng))
        points = grid_to_points(outline_grid(placed))
        for size in (10, 40, len(points)):
            clouds.append(points[rng.permutation(len(points))[:size]])
    icp.match_errors(clouds[0])
    start = time.process_time()
    for cloud in clouds:
        icp.match_errors(cloud)
    mean_ms = 1e3 * (time.process_time() - start) / len(clouds)
    print(f"\nICP decision: {mean_ms:.2f} ms CPU on average over {len(clouds)} clouds of 10-{max(map(len, clouds))} points")
    assert mean_ms < 50.0


def test_an_empty_batch_gives_no_rows(icp):
    # The actor asks only for the envs whose view changed, which may be none.
    out = icp.predict_proba(np.zeros((0, 1, 60, 60), dtype=np.uint8))
    assert out.shape == (0, icp.num_classes)
