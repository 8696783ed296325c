"""What the ICP tests share: the reference objects at random poses, and the outline a finger can
feel of one, drawn with shapely (the test PyBullet's geometry reduces to for an extruded polygon)."""

from __future__ import annotations

import math

import numpy as np
import shapely
from shapely.geometry import Polygon

from common.config.schema import WorldConfig
from common.sim.grid import CONTACT, FREE, GRID_SIZE
from common.sim.world import contact_radius

WORLD = WorldConfig()
STEP = WORLD.step


def posed_polygon(polygon: np.ndarray, yaw: float, shift: np.ndarray) -> Polygon:
    """World placement: p_world = R(yaw) p + (0.15 + dx, 0.15 + dy)."""
    c, s = math.cos(yaw), math.sin(yaw)
    rotation = np.array([[c, -s], [s, c]])
    return Polygon(polygon @ rotation.T + np.asarray(WORLD.object_center) + shift)


def outline_grid(placed: Polygon) -> np.ndarray:
    """(1, 60, 60) grid: contact cells a finger can feel (contact with a free 4-neighbour) = 255,
    every other cell free. A cell is contact when its centre is within the contact radius of the
    placed polygon, the test PyBullet's geometry reduces to for an extruded polygon."""
    rows, cols = np.meshgrid(np.arange(GRID_SIZE), np.arange(GRID_SIZE), indexing="ij")
    centres = shapely.points(rows.ravel() * STEP, cols.ravel() * STEP)
    touching = (shapely.distance(placed, centres) <= contact_radius(WORLD)).reshape(GRID_SIZE, GRID_SIZE)
    free = np.pad(~touching, 1, constant_values=True)
    felt = touching & (free[:-2, 1:-1] | free[2:, 1:-1] | free[1:-1, :-2] | free[1:-1, 2:])
    grid = np.full((1, GRID_SIZE, GRID_SIZE), FREE, dtype=np.uint8)
    grid[0][felt] = CONTACT
    return grid


def random_pose(rng: np.random.Generator) -> tuple[float, np.ndarray]:
    return float(rng.uniform(0.0, 2.0 * math.pi)), rng.uniform(-0.005, 0.005, size=2)
