"""Pose estimates at termination and their errors against the env's true pose.

The env's pose convention (`common.sim.env.Pose`, `common.sim.world.FingerWorld.place`): an
object's frame (the frame its polygon's vertices are given in, `common.sim.objects`) is turned
by `yaw_deg` about the vertical axis, counter-clockwise seen from above, and its origin put at
world (x, y), so that an object-frame point p lands at R(yaw) p + (x, y). World x runs along the
grid's rows and y along its columns (`common.sim.grid`). The shift of a pose is (x, y) less the
world's nominal object centre (`WorldConfig.object_center`); the env draws it uniformly within
+-translate_range/2 on each axis.

`PoseEstimate` is what a discriminator that can give a pose says about the object it was asked
about, in exactly that convention: a yaw in degrees, in [0, 360), and a shift in metres.

A polygon that maps onto itself when turned by 360/k degrees about its centroid (symmetry order k,
`common.sim.polygons.symmetry_order`) has k poses that place it identically: yaw + j 360/k with
the origin moved so that the centroid stays put. The yaw error is therefore taken modulo 360/k,
in [0, 180/k], and the shift error against the one of those k true poses whose yaw is nearest
the estimate.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class PoseEstimate:
    """An estimated pose of one object: yaw (degrees, [0, 360)) and shift from the nominal centre (m)."""

    yaw_deg: float
    shift_x_m: float
    shift_y_m: float

    def __post_init__(self) -> None:
        values = (self.yaw_deg, self.shift_x_m, self.shift_y_m)
        if not all(math.isfinite(float(v)) for v in values):
            raise ValueError(f"a pose estimate needs finite numbers, got {values}")
        object.__setattr__(self, "yaw_deg", float(self.yaw_deg) % 360.0)
        object.__setattr__(self, "shift_x_m", float(self.shift_x_m))
        object.__setattr__(self, "shift_y_m", float(self.shift_y_m))


def yaw_error_deg(true_deg: float, estimated_deg: float, symmetry_order: int = 1) -> float:
    """|estimated - true| in degrees modulo the polygon's symmetry angle 360/k: in [0, 180/k].

    A square (k = 4) estimated at 100 degrees when it lies at 10 has error 0; an asymmetric
    polygon (k = 1) at 350 against 10 has error 20."""
    k = int(symmetry_order)
    if k < 1:
        raise ValueError(f"a symmetry order is at least 1, got {symmetry_order}")
    period = 360.0 / k
    difference = (float(estimated_deg) - float(true_deg)) % period
    return float(min(difference, period - difference))


def shift_error_m(true_yaw_deg: float, true_shift: tuple[float, float], estimate: PoseEstimate,
                  symmetry_order: int = 1, centre: tuple[float, float] = (0.0, 0.0)) -> float:
    """Distance (m) between the estimated shift and the true one, for a symmetric polygon the true
    one of its equivalent poses nearest the estimate in yaw (module docstring).

    `centre`: the polygon's centre of symmetry (its centroid) in the object frame; it matters only
    when `symmetry_order` > 1. Turning the object by a = j 360/k about its origin and moving the
    origin by R(yaw) (I - R(a)) centre places it exactly as before."""
    k = int(symmetry_order)
    if k < 1:
        raise ValueError(f"a symmetry order is at least 1, got {symmetry_order}")
    true = np.asarray(true_shift, dtype=np.float64)
    if k > 1:
        period = 360.0 / k
        j = round((estimate.yaw_deg - float(true_yaw_deg)) / period) % k
        true = true + _turn(true_yaw_deg) @ (np.eye(2) - _turn(j * period)) @ np.asarray(centre, dtype=np.float64)
    return float(math.hypot(estimate.shift_x_m - true[0], estimate.shift_y_m - true[1]))


def _turn(degrees: float) -> np.ndarray:
    a = math.radians(degrees)
    return np.array([[math.cos(a), -math.sin(a)], [math.sin(a), math.cos(a)]])
