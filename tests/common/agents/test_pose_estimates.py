"""Pose estimates of the discriminators that give one (`estimate_pose`), against the env.

An object is placed with the env at a known pose, off every hypothesis's centre, every cell of
the grid is read without noise the way a complete exploration would see it (free cells free,
contact cells beside a free cell contact, the inside unexplored), and each discriminator must
name the object and recover the pose in the env's convention: a sign error in the yaw or a swap
of the shift axes would be off by tens of degrees or several millimetres."""

from __future__ import annotations

import numpy as np
import pytest

from common.agents.bayes import BayesDiscriminator
from common.agents.discriminators import PoseEstimator, make_discriminator
from common.agents.icp import ICPDiscriminator
from common.config.schema import WorldConfig
from common.sim.env import FingerVecEnv, Pose
from common.sim.grid import CONTACT, FREE, GRID_SIZE, UNEXPLORED, strip_marker
from common.sim.objects import ObjectSet, load_object_set
from common.sim.pose import PoseEstimate, yaw_error_deg

WORLD = WorldConfig()
# (label, yaw degrees, x shift, y shift in metres): yaws between hypotheses, shifts unequal and
# of both signs so that a swap or a sign error shows.
POSES = [(3, 137.0, 0.003, -0.002), (7, 251.0, -0.004, 0.0015), (0, 12.0, 0.001, 0.0045)]


@pytest.fixture(scope="module")
def objects():
    return load_object_set("reference")


@pytest.fixture(scope="module")
def explored(objects):
    """label, true pose, and the completely explored grid of each of POSES."""
    env = FingerVecEnv(1, objects, WORLD)
    out = []
    try:
        for label, yaw, dx, dy in POSES:
            pose = Pose(label, WORLD.object_center[0] + dx, WORLD.object_center[1] + dy, yaw)
            env.reset(0, pose=pose)
            episode = env.episodes[0]
            truth = np.array([[episode.true_contact(r, c) for c in range(GRID_SIZE)] for r in range(GRID_SIZE)])
            free = np.pad(~truth, 1, constant_values=True)
            felt = truth & (free[:-2, 1:-1] | free[2:, 1:-1] | free[1:-1, :-2] | free[1:-1, 2:])
            grid = np.full((GRID_SIZE, GRID_SIZE), UNEXPLORED, dtype=np.uint8)
            grid[~truth] = FREE
            grid[felt] = CONTACT
            out.append((label, pose, grid))
    finally:
        env.close()
    return out


def errors(pose: Pose, estimate: PoseEstimate) -> tuple[float, float]:
    shift = np.hypot(estimate.shift_x_m - (pose.x - WORLD.object_center[0]),
                     estimate.shift_y_m - (pose.y - WORLD.object_center[1]))
    return yaw_error_deg(pose.yaw_deg, estimate.yaw_deg), float(shift)


def test_icp_recovers_the_pose_of_a_completely_explored_object(objects, explored):
    icp = ICPDiscriminator(objects, WORLD)
    assert isinstance(icp, PoseEstimator)
    for label, pose, grid in explored:
        assert int(icp.predict_proba(grid).argmax()) == label
        estimate = icp.estimate_pose(grid)  # the predicted object's
        assert estimate == icp.estimate_pose(grid, label)
        yaw_error, shift_error = errors(pose, estimate)
        # The outline pins the alignment to a fraction of a cell.
        assert yaw_error < 2.0 and shift_error < 0.0015, (label, pose, estimate)


def test_icp_gives_no_pose_from_too_few_contacts(objects):
    icp = ICPDiscriminator(objects, WORLD)
    grid = np.full((GRID_SIZE, GRID_SIZE), FREE, dtype=np.uint8)
    grid[30, 30:33] = CONTACT
    assert icp.estimate_pose(grid) is None
    with pytest.raises(ValueError, match="outside"):
        grid[31, 30:33] = CONTACT
        icp.estimate_pose(grid, 10)


@pytest.fixture(scope="module")
def bayes(objects, explored, tmp_path_factory):
    """Two of the objects, 72 yaws x 5 x 5 shifts, one pose per map: two CPU seconds of maps."""
    pair = ObjectSet("pair", (objects.polygons[3], objects.polygons[7]))
    return BayesDiscriminator(pair, WORLD, yaws=72, shifts=5, yaw_subsamples=1, shift_subsamples=1,
                              cache_dir=tmp_path_factory.mktemp("cache"))


def test_bayes_recovers_the_pose_of_a_completely_explored_object(bayes, explored):
    """Within about a hypothesis cell: its maps are one pose each (no subsamples), so the
    nearest hypothesis may trade a little yaw for a little shift."""
    assert isinstance(bayes, PoseEstimator)
    for label, pose, grid in explored[:2]:
        pair_label = {3: 0, 7: 1}[label]
        assert int(bayes.predict_proba(grid).argmax()) == pair_label
        estimate = bayes.estimate_pose(grid)
        assert estimate == bayes.estimate_pose(grid, pair_label)
        yaw_error, shift_error = errors(pose, estimate)
        assert yaw_error <= 5.0 and shift_error <= 0.0025, (label, pose, estimate)


def test_bayes_pose_of_a_followed_slot_is_that_of_its_readings(bayes, explored, monkeypatch):
    """A followed slot's pose comes from its own posterior: after reading every revealed cell of
    a grid once, its grid posterior gives the pose judged from the grid itself, and its refinement
    on continuous poses (the default) a pose at least as close to the truth."""
    _, pose, grid = explored[1]
    bayes.start_episode(0, np.full((1, GRID_SIZE, GRID_SIZE), UNEXPLORED, dtype=np.uint8))
    cells = np.flatnonzero(grid != UNEXPLORED)
    bayes.observe_readings(np.zeros(len(cells), dtype=np.int64), cells, grid.reshape(-1)[cells] == CONTACT)
    refined = bayes.estimate_pose(0)
    monkeypatch.setattr(bayes, "refine_above", 1.0)  # the grid's posterior only
    followed, judged = bayes.estimate_pose(0), bayes.estimate_pose(grid)
    assert followed.yaw_deg == pytest.approx(judged.yaw_deg, abs=1e-6)
    assert followed.shift_x_m == pytest.approx(judged.shift_x_m, abs=1e-9)
    assert followed.shift_y_m == pytest.approx(judged.shift_y_m, abs=1e-9)
    refined_errors, grid_errors = errors(pose, refined), errors(pose, followed)
    assert refined_errors[0] <= max(grid_errors[0], 0.5) and refined_errors[1] <= max(grid_errors[1], 0.0005), (
        refined_errors, grid_errors)


def test_bayes_pose_is_the_local_posterior_mean_by_hand(bayes, monkeypatch):
    """Mass on the yaws either side of 0 degrees (the circle's seam) averages the short way round,
    and on two shifts gives their weighted mean; a hypothesis beyond the window does not pull.
    (The grid's posterior, set by hand: no refinement.)"""
    monkeypatch.setattr(bayes, "refine_above", 1.0)
    shifts = bayes.grid.shifts
    yaws = bayes.grid.yaw_values_deg(WORLD)  # 2.5, 7.5, ..., 357.5
    values = bayes.grid.shift_values(WORLD)  # -4, -2, 0, 2, 4 mm

    def index(yaw, sx, sy):  # hypothesis order: object, yaw, x shift, y shift
        return (yaw * shifts + sx) * shifts + sy

    log = np.full(bayes.num_hypotheses, -1e3)
    centre = shifts // 2
    log[index(0, centre, centre)] = np.log(3.0)                 # yaw 2.5, shift (0, 0)
    log[index(len(yaws) - 1, centre + 1, centre)] = np.log(1.0)  # yaw 357.5, shift (2 mm, 0)
    log[index(len(yaws) // 2, 0, 0)] = np.log(2.0)              # yaw 182.5: outside the window
    bayes.start_episode(1, np.full((1, GRID_SIZE, GRID_SIZE), UNEXPLORED, dtype=np.uint8))
    bayes._log[1] = log
    estimate = bayes.estimate_pose(1, 0)
    assert estimate.yaw_deg == pytest.approx((3 * 2.5 + 1 * -2.5) / 4)
    assert estimate.shift_x_m == pytest.approx(values[centre + 1] / 4)
    assert estimate.shift_y_m == pytest.approx(0.0, abs=1e-12)
    # All the mass beyond the window of the most probable hypothesis: that one alone.
    log[index(len(yaws) // 2, 0, 0)] = np.log(5.0)
    bayes._log[1] = log
    estimate = bayes.estimate_pose(1, 0)
    assert estimate.yaw_deg == pytest.approx(yaws[len(yaws) // 2])
    assert (estimate.shift_x_m, estimate.shift_y_m) == pytest.approx((values[0], values[0]))


def test_make_discriminator_gives_pose_estimators_where_there_are_poses(objects):
    icp = make_discriminator("icp", objects, world=WORLD)
    assert isinstance(icp, PoseEstimator)
