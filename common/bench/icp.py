"""ICP's cost per decision: `tandem bench icp` (or `python -m common.bench.icp`).

Prints and returns the mean milliseconds one decision of `common.agents.icp.ICPDiscriminator`
takes (all objects, all initial orientations, no memo) by the size of the contact cloud, wall
clock and process CPU time, and what a memoised grid costs. Asserts nothing; docs/benchmarks.md
keeps the figures. `outline_grid` draws the complete outline a finger can feel, which the
clouds are cut from (the tests use it too).
"""

from __future__ import annotations

import math
import time
from typing import Callable

import numpy as np
import shapely
from shapely.geometry import Polygon

from common.agents.icp import ICPDiscriminator, grid_to_points
from common.config.schema import WorldConfig
from common.sim.grid import CONTACT
from common.sim.objects import load_object_set
from common.sim.world import contact_radius


def outline_grid(polygon: np.ndarray, yaw: float, shift, world: WorldConfig | None = None) -> np.ndarray:
    """(60, 60) uint8 grid whose contact cells are the complete outline a finger can feel.

    The object-frame `polygon` is turned by `yaw` (radians) and placed at the nominal centre plus
    `shift`; a cell is contact when its centre is within the contact radius of the polygon, and
    is kept when one of its 4-neighbours is free. Other cells are FREE.
    """
    world = world if world is not None else WorldConfig()
    size = int(round(world.workspace / world.step))
    c, s = math.cos(yaw), math.sin(yaw)
    placed = polygon @ np.array([[c, s], [-s, c]]) + np.asarray(world.object_center) + np.asarray(shift)
    rows, cols = np.meshgrid(np.arange(size), np.arange(size), indexing="ij")
    centres = shapely.points(rows.ravel() * world.step, cols.ravel() * world.step)
    inside = (shapely.distance(Polygon(placed), centres) <= contact_radius(world)).reshape(size, size)
    padded = np.pad(inside, 1, constant_values=False)
    free_neighbour = ~padded[:-2, 1:-1] | ~padded[2:, 1:-1] | ~padded[1:-1, :-2] | ~padded[1:-1, 2:]
    grid = np.zeros((size, size), dtype=np.uint8)
    grid[inside & free_neighbour] = CONTACT
    return grid


def _contact_run(grid: np.ndarray, size: int, start: int, step: float) -> np.ndarray:
    """`size` contact points of an outline grid, as an edge follower meets them from `start`.

    Outline cells are ordered by angle about their centroid and a run of `size` is taken; past
    the whole outline, cells of the contact region just inside it are added (what a flipped
    reading that let the finger in would reveal), so that larger clouds can be timed too.
    """
    points = grid_to_points(grid, step)
    centre = points.mean(axis=0)
    order = np.argsort(np.arctan2(points[:, 1] - centre[1], points[:, 0] - centre[0]))
    points = np.roll(points[order], -(start % len(points)), axis=0)
    if size <= len(points):
        return points[:size]
    contact = grid == CONTACT
    padded = np.pad(contact, 1)
    beside = padded[:-2, 1:-1] | padded[2:, 1:-1] | padded[1:-1, :-2] | padded[1:-1, 2:]
    # Cells next to the outline on its inner side: not outline, but 4-adjacent to it and nearer
    # the centroid than the outline cell's ring.
    cells = np.argwhere(beside & ~contact).astype(np.float64) * step
    inner = cells[np.hypot(*(cells - centre).T) < np.hypot(*(points - centre).T).mean()]
    return np.concatenate([points, inner[: size - len(points)]])


def run(out: Callable[[str], None] = print, repeats: int = 20, seed: int = 0) -> dict[int, float]:
    """Print and return mean milliseconds per decision (all objects, no cache) by cloud size.

    Clouds are runs of the complete outline of a random reference object at a random pose, the
    kind of cloud an edge follower collects. Both wall-clock and process CPU time are printed:
    on a shared machine the second is the fairer measure of one core's work.
    """
    objects = load_object_set("reference")
    world = WorldConfig()
    t0 = time.perf_counter()
    icp = ICPDiscriminator(objects, world)
    out(
        f"ICP discriminator: built in {1e3 * (time.perf_counter() - t0):.0f} ms; {objects.num_classes} objects x "
        f"{icp.num_orientations} orientations, threshold {1e3 * icp.error_threshold:.1f} mm"
    )
    rng = np.random.default_rng(seed)
    grids = []
    for _ in range(repeats):
        label = int(rng.integers(objects.num_classes))
        yaw = rng.uniform(0.0, 2.0 * math.pi)
        grids.append(outline_grid(objects.polygons[label], yaw, rng.uniform(-0.005, 0.005, 2), world))
    results: dict[int, float] = {}
    for size in (10, 25, 50, 100, 150):
        clouds = [_contact_run(g, size, int(rng.integers(1 << 30)), world.step) for g in grids]
        icp.match_errors(clouds[0])  # warm up
        wall, cpu = time.perf_counter(), time.process_time()
        for cloud in clouds:
            icp.match_errors(cloud)
        wall = 1e3 * (time.perf_counter() - wall) / len(clouds)
        cpu = 1e3 * (time.process_time() - cpu) / len(clouds)
        results[size] = wall
        out(f"{size:4d} points: {wall:6.2f} ms per decision (CPU {cpu:5.2f} ms)")
    grid = grids[0][None]
    icp.predict_proba(grid)
    t0 = time.perf_counter()
    for _ in range(1000):
        icp.predict_proba(grid)
    out(f"memoised grid: {1e3 * (time.perf_counter() - t0):.1f} us per predict_proba call")
    return results


if __name__ == "__main__":
    run()
