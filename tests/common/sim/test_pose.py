"""Pose errors at termination: the yaw error modulo each polygon's symmetry and the shift error,
on hand-worked cases."""

from __future__ import annotations

import math

import numpy as np
import pytest

from common.sim.pose import PoseEstimate, shift_error_m, yaw_error_deg


@pytest.mark.parametrize("true, estimated, order, expected", [
    (10.0, 10.0, 1, 0.0),
    (10.0, 350.0, 1, 20.0),      # across 0: the short way round
    (350.0, 10.0, 1, 20.0),
    (0.0, 180.0, 1, 180.0),      # the largest error of an asymmetric polygon
    (10.0, 100.0, 4, 0.0),       # a square turned by a quarter is the same square
    (10.0, 145.0, 4, 45.0),      # the largest error of a square
    (10.0, 150.0, 4, 40.0),
    (30.0, 200.0, 2, 10.0),      # a rectangle: 170 = 180 - 10
    (5.0, -715.0, 1, 0.0),       # any number of whole turns
    (0.0, 1.0, 36, 1.0),
])
def test_yaw_error_by_hand(true, estimated, order, expected):
    error = yaw_error_deg(true, estimated, order)
    assert error == pytest.approx(expected, abs=1e-9)
    assert 0.0 <= error <= 180.0 / order + 1e-12


def test_yaw_error_needs_an_order_of_at_least_one():
    with pytest.raises(ValueError, match="at least 1"):
        yaw_error_deg(0.0, 1.0, 0)


def test_pose_estimate_normalises_its_yaw_and_refuses_nan():
    assert PoseEstimate(-90.0, 0.001, -0.002).yaw_deg == 270.0
    assert PoseEstimate(720.5, 0.0, 0.0).yaw_deg == pytest.approx(0.5)
    with pytest.raises(ValueError, match="finite"):
        PoseEstimate(math.nan, 0.0, 0.0)


def test_shift_error_by_hand():
    """An asymmetric polygon: the distance between the shifts. A square whose centroid is 2 cm
    from its frame's origin, estimated a quarter turn off: the equivalent true pose has its origin
    moved so that the centroid stays put, and an estimate there has no error."""
    estimate = PoseEstimate(10.0, 0.003, -0.001)
    assert shift_error_m(10.0, (0.0, 0.003), estimate) == pytest.approx(0.005)
    centre = (0.02, 0.0)
    # True yaw 0, shift 0: the centroid is at world (0.02, 0) from the nominal centre. Turned by
    # 90 degrees about its origin, the centroid would be at (0, 0.02); moving the origin to
    # (0.02, -0.02) puts it back.
    same_place = PoseEstimate(90.0, 0.02, -0.02)
    assert yaw_error_deg(0.0, same_place.yaw_deg, 4) == 0.0
    assert shift_error_m(0.0, (0.0, 0.0), same_place, symmetry_order=4, centre=centre) == pytest.approx(0.0, abs=1e-12)
    # The same numbers for an asymmetric polygon are a 2.8 cm error.
    assert shift_error_m(0.0, (0.0, 0.0), same_place) == pytest.approx(0.02 * math.sqrt(2))
    # Half a turn for a rectangle: the origin moves by twice the centroid's offset, turned by the yaw.
    half = PoseEstimate(180.0 + 90.0, 0.0, 0.04)  # true yaw 90: the centroid is at (0, 0.02)
    assert shift_error_m(90.0, (0.0, 0.0), half, symmetry_order=2, centre=centre) == pytest.approx(0.0, abs=1e-12)


def test_symmetric_equivalents_place_the_polygon_identically():
    """The equivalent pose the shift error compares with places every vertex of a square where the
    true pose does (up to relabelling of the vertices)."""
    square = np.array([[0, 0], [0.05, 0], [0.05, 0.05], [0, 0.05]], dtype=float) + 0.01
    centre = square.mean(axis=0)

    def placed(yaw_deg, shift):
        a = math.radians(yaw_deg)
        turn = np.array([[math.cos(a), -math.sin(a)], [math.sin(a), math.cos(a)]])
        return {tuple(np.round(v, 9)) for v in square @ turn.T + np.asarray(shift)}

    true_yaw, true_shift = 25.0, (0.002, -0.004)
    for j in range(4):
        yaw = true_yaw + 90.0 * j
        a, b = math.radians(true_yaw), math.radians(90.0 * j)
        turn_true = np.array([[math.cos(a), -math.sin(a)], [math.sin(a), math.cos(a)]])
        turn_j = np.array([[math.cos(b), -math.sin(b)], [math.sin(b), math.cos(b)]])
        shift = np.asarray(true_shift) + turn_true @ (np.eye(2) - turn_j) @ centre
        assert placed(yaw, shift) == placed(true_yaw, true_shift)
        estimate = PoseEstimate(yaw, *shift)
        assert shift_error_m(true_yaw, true_shift, estimate, 4, tuple(centre)) == pytest.approx(0.0, abs=1e-12)
