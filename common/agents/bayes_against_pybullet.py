"""The Bayes model measured against PyBullet: how its contact maps agree, and its contact curve.

Two diagnostics of what `common.agents.bayes` assumes about the simulator, run as
`python -m common.agents.bayes_against_pybullet` (docs/results.md quotes both):

* `measure_agreement`: the geometric map at random poses of the prior, at the exact pose and at
  the nearest hypothesis, cell by cell against PyBullet's own contact (`--poses 30 --seed 1`);
* `measure_contact_curve` (`--curve`): PyBullet's share of contact by a cell's offset beyond the
  grown outline, the curve the refinement on continuous poses assumes (`CONTACT_CURVE_P` of
  `common.agents.bayes_refinement` was measured by `--curve --poses 300 --seed 1`).
"""

from __future__ import annotations

import json
import math

import numpy as np

from common.agents.bayes_maps import hypothesis_grid
from common.agents.bayes_refinement import CONTACT_CURVE_MM
from common.agents.contact_geometry import (cell_centres, contact_map, contact_offset, inside_and_distance,
                                            to_object_frame)
from common.config.schema import WorldConfig
from common.sim.grid import GRID_SIZE


def measure_agreement(objects="reference", poses: int = 20, seed: int = 0, yaws: int | None = None,
                      shifts: int | None = None) -> dict:
    """How the geometric maps agree with PyBullet's true contact, on random poses of the prior.

    For each pose: the map at the exact pose, and the map of the nearest hypothesis on the grid,
    both against `FingerWorld.contact_map` (every cell's PyBullet query). Returns cell counts:
    disagreements over all cells and over cells in contact in either map (the object's cells).
    """
    # PyBullet and the object meshes, imported where they are used: importing this module loads neither.
    from common.sim.env import sample_pose
    from common.sim.objects import load_object_set
    from common.sim.world import FingerWorld, contact_radius

    world = WorldConfig()
    object_set = load_object_set(objects) if isinstance(objects, str) else objects
    radius = contact_radius(world)
    grid = hypothesis_grid(yaws, shifts)
    yaw_values, shift_values = grid.yaw_values_deg(world), grid.shift_values(world)
    finger_world = FingerWorld(object_set, world)
    rng = np.random.default_rng(seed)
    totals = {"poses": poses, "cells": 0, "exact_wrong": 0, "nearest_wrong": 0, "contact_cells": 0,
              "exact_wrong_contact": 0, "nearest_wrong_contact": 0}
    try:
        for _ in range(poses):
            pose = sample_pose(rng, object_set.num_classes, world)
            body = finger_world.body(0, pose.label)
            finger_world.place(body, pose.x, pose.y, pose.yaw_deg)
            truth = finger_world.contact_map(body)
            finger_world.park(body)
            polygon = object_set.polygons[pose.label]
            exact = contact_map(polygon, pose.x, pose.y, pose.yaw_deg, radius, world)
            yaw_step = (world.yaw_range_deg[1] - world.yaw_range_deg[0]) / grid.yaws
            near_yaw = yaw_values[int((pose.yaw_deg - world.yaw_range_deg[0]) // yaw_step) % grid.yaws]
            near_x = shift_values[np.argmin(np.abs(shift_values - (pose.x - world.object_center[0])))]
            near_y = shift_values[np.argmin(np.abs(shift_values - (pose.y - world.object_center[1])))]
            nearest = contact_map(polygon, world.object_center[0] + near_x, world.object_center[1] + near_y,
                                  near_yaw, radius, world)
            either = truth | exact | nearest
            totals["cells"] += truth.size
            totals["contact_cells"] += int(either.sum())
            totals["exact_wrong"] += int((exact != truth).sum())
            totals["nearest_wrong"] += int((nearest != truth).sum())
            totals["exact_wrong_contact"] += int((exact != truth)[either].sum())
            totals["nearest_wrong_contact"] += int((nearest != truth)[either].sum())
    finally:
        finger_world.close()
    return totals


def measure_contact_curve(objects="reference", poses: int = 300, seed: int = 1,
                          edges_mm: tuple[float, ...] | None = None) -> dict:
    """PyBullet's contact near the grown outline: P(contact) by a cell's offset beyond it.

    For random poses of the prior, every cell whose finger axis lies outside the polygon, at an
    offset beyond the polygon grown by the contact radius within the bins, is asked of PyBullet
    (`FingerWorld.touches`);
    returns, per offset bin (mm, `edges_mm`: by default 0.05 mm bins centred on
    `CONTACT_CURVE_MM`), the cells in it and the share of them in contact. `CONTACT_CURVE_P` was
    measured by this (300 poses, seed 1)."""
    # PyBullet and the object meshes, imported where they are used: importing this module loads neither.
    from common.sim.env import sample_pose
    from common.sim.objects import load_object_set
    from common.sim.world import FingerWorld, contact_radius

    world = WorldConfig()
    object_set = load_object_set(objects) if isinstance(objects, str) else objects
    radius = contact_radius(world)
    if edges_mm is None:
        edges_mm = tuple(np.append(np.array(CONTACT_CURVE_MM) - 0.025, CONTACT_CURVE_MM[-1] + 0.025))
    edges = np.asarray(edges_mm) / 1000.0
    cells = cell_centres(world).reshape(-1, 2)
    finger_world = FingerWorld(object_set, world)
    rng = np.random.default_rng(seed)
    offsets, touched = [], []
    try:
        for _ in range(poses):
            pose = sample_pose(rng, object_set.num_classes, world)
            local = to_object_frame(cells, np.array([pose.x, pose.y]), math.radians(pose.yaw_deg))
            polygon = object_set.polygons[pose.label]
            inside, _ = inside_and_distance(local, polygon)
            offset = contact_offset(local, polygon, radius)
            near = np.flatnonzero(~inside & (offset >= edges[0]) & (offset < edges[-1]))
            body = finger_world.body(0, pose.label)
            finger_world.place(body, pose.x, pose.y, pose.yaw_deg)
            for cell in near.tolist():
                offsets.append(offset[cell])
                touched.append(finger_world.touches(body, *divmod(cell, GRID_SIZE)))
            finger_world.park(body)
    finally:
        finger_world.close()
    offsets, touched = np.asarray(offsets), np.asarray(touched, dtype=bool)
    which = np.digitize(offsets, edges) - 1
    bins = []
    for k in range(len(edges) - 1):
        mask = which == k
        bins.append({"from_mm": round(float(edges[k] * 1000), 4), "to_mm": round(float(edges[k + 1] * 1000), 4),
                     "cells": int(mask.sum()),
                     "p_contact": round(float(touched[mask].mean()), 3) if mask.any() else None})
    return {"poses": poses, "seed": seed, "contact_radius": radius, "bins": bins}


if __name__ == "__main__":
    import argparse

    parser = argparse.ArgumentParser(description="agreement of the Bayes contact maps with PyBullet")
    parser.add_argument("--poses", type=int, default=20)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--yaws", type=int)
    parser.add_argument("--shifts", type=int)
    parser.add_argument("--curve", action="store_true",
                        help="measure PyBullet's contact by offset beyond the grown outline instead "
                             "(CONTACT_CURVE_P; --poses 300 --seed 1 gave it)")
    options = parser.parse_args()
    if options.curve:
        print(json.dumps(measure_contact_curve(poses=options.poses, seed=options.seed), indent=1))
    else:
        print(json.dumps(measure_agreement(poses=options.poses, seed=options.seed, yaws=options.yaws,
                                           shifts=options.shifts), indent=1))
