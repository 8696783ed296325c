"""Which cells a finger touches with a polygon at a pose: the exact geometry of contact.

The finger touches an extruded polygon exactly when its axis lies inside the polygon or within the
contact radius (`common.sim.world.contact_radius`) of its outline, so contact is a question about
a point and a grown polygon, asked in the object's frame. The finger's axis at grid cell (r, c) is
the world point (r * step, c * step); an object at origin o turned by yaw maps a world point p to
its frame by R(-yaw) (p - o), the env's convention (`common.sim.pose`).

The Bayes maps (`common.agents.bayes_maps`), the refinement on continuous poses
(`common.agents.bayes_refinement`), their measurements against PyBullet
(`common.agents.bayes_against_pybullet`) and the geometric start of the posemix templates
(`common.training.geometric_prior`) all compute contact with these functions.
"""

from __future__ import annotations

import math

import numpy as np

from common.config.schema import WorldConfig
from common.sim.grid import GRID_SIZE


def contact_within(points: np.ndarray, polygon: np.ndarray, radius: float) -> np.ndarray:
    """(...,) bool: which (..., 2) points lie inside `polygon` or within `radius` of its outline."""
    inside, nearest = inside_and_distance(points, polygon)
    return inside | (nearest <= radius * radius)


def contact_offset(points: np.ndarray, polygon: np.ndarray, radius: float) -> np.ndarray:
    """(...,) metres: how far each (..., 2) point lies beyond the polygon grown by `radius`
    (negative within it; -radius for every point inside the polygon itself)."""
    inside, nearest = inside_and_distance(points, polygon)
    return np.where(inside, 0.0, np.sqrt(nearest)) - radius


def inside_and_distance(points: np.ndarray, polygon: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(...,) bool and (...,) squared metres: whether each (..., 2) point lies inside `polygon`,
    and its squared distance to the polygon's outline."""
    a = polygon
    b = np.roll(polygon, -1, axis=0)
    x, y = points[..., 0], points[..., 1]
    inside = np.zeros(points.shape[:-1], dtype=bool)
    nearest = np.full(points.shape[:-1], np.inf)
    for (ax, ay), (bx, by) in zip(a, b):
        ex, ey = bx - ax, by - ay
        px, py = x - ax, y - ay
        t = np.clip((px * ex + py * ey) / (ex * ex + ey * ey), 0.0, 1.0)
        np.minimum(nearest, (px - t * ex) ** 2 + (py - t * ey) ** 2, out=nearest)
        # Even-odd rule: count crossings of the ray from the point towards +x.
        straddles = (ay > y) != (by > y)
        with np.errstate(divide="ignore", invalid="ignore"):
            crossing_x = ax + (y - ay) * ex / np.where(ey == 0, 1.0, ey)
        inside ^= straddles & (x < crossing_x)
    return inside, nearest


def contact_map(polygon: np.ndarray, x: float, y: float, yaw_deg: float, radius: float,
                world: WorldConfig) -> np.ndarray:
    """(60, 60) bool: the cells predicted in contact with `polygon` placed at (x, y, yaw)."""
    cells = cell_centres(world)
    local = to_object_frame(cells.reshape(-1, 2), np.array([x, y]), math.radians(yaw_deg))
    return contact_within(local, polygon, radius).reshape(GRID_SIZE, GRID_SIZE)


def cell_centres(world: WorldConfig) -> np.ndarray:
    """(60, 60, 2): the world (x, y) of the finger's axis at every cell; x along rows."""
    index = np.arange(GRID_SIZE) * world.step
    rows, cols = np.meshgrid(index, index, indexing="ij")
    return np.stack([rows, cols], axis=-1)


def to_object_frame(points: np.ndarray, origin: np.ndarray, yaw) -> np.ndarray:
    """World points -> the frame of an object at `origin` turned by `yaw` (radians).

    Scalars give (..., 2) for (..., 2) points; (N, 2) origins with (N,) yaws give (N, ..., 2),
    one frame per pose."""
    yaw = np.asarray(yaw, dtype=np.float64)
    origin = np.asarray(origin, dtype=np.float64)
    if yaw.ndim == 0:
        c, s = math.cos(float(yaw)), math.sin(float(yaw))
        d = points - origin
        return np.stack([c * d[..., 0] + s * d[..., 1], -s * d[..., 0] + c * d[..., 1]], axis=-1)
    extra = (1,) * (points.ndim - 1)
    c, s = np.cos(yaw).reshape(-1, *extra), np.sin(yaw).reshape(-1, *extra)
    dx = points[None, ..., 0] - origin[:, 0].reshape(-1, *extra)
    dy = points[None, ..., 1] - origin[:, 1].reshape(-1, *extra)
    return np.stack([c * dx + s * dy, -s * dx + c * dy], axis=-1)
