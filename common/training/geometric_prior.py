"""What the known polygons say a contact template should be, before any grid is seen.

The "posemix" discriminator (common.nets.posemix) holds, per object, the probability of contact
at each cell of the object's own frame. The objects are known: a polygon and the finger's reach
fix that probability up to the sensor's errors and the pose prior's small shift. Starting the
templates there, rather than from blobs, gives the learner a discriminator that is already close
to the exact posterior on every kind of path (docs/results.md, issue 17), and leaves it to
learn only what the geometry does not know: how the real contact curve, the finger's offsets and
the flips bend each template. A template learned from scratch sees a cell only where the
explorers went, and on a contour explorer's grids that is a thin band.
"""

from __future__ import annotations

import numpy as np
import torch

from common.agents.contact_geometry import contact_map
from common.config.schema import TandemConfig, WorldConfig
from common.nets.networks import build_discriminator
from common.nets.posemix import POSEMIX_YAWS, SHIFT_SPAN_CELLS
from common.sim.grid import GRID_SIZE
from common.sim.world import contact_radius

# The pose prior's shift is averaged over a SHIFTS x SHIFTS lattice (as `bayes` does, 5 x 5), and
# each template also over YAW_SUBSAMPLES yaws spread across one of posemix's 5-degree yaw bins, so
# that a template stands for its bin, not its bin's centre. For "posemix-shifts", whose hypotheses
# hold the shift themselves, the lattice spans only the central one of their shift bins.
SHIFTS = 5
YAW_SUBSAMPLES = 4
YAW_BIN_DEG = 360.0 / POSEMIX_YAWS
# The templates' starting floor eps: a reading disagrees with the geometry with about this
# probability (the nominal 0.5% flips, and a little for the contact curve's soft edge).
GEOMETRY_FLOOR = 0.005


def geometric_contact_probability(object_set, world: WorldConfig | None = None,
                                  hypothesised_shifts: int = 1) -> np.ndarray:
    """(K, 60, 60) float64: for each object at yaw 0, the share of the poses one template stands
    for (the pose prior's shifts, or the central 1 / `hypothesised_shifts` of them per axis; one
    yaw bin) under which the finger at each world cell touches it. The object's centre is the
    grid's centre cell, as posemix's templates are turned about it."""
    world = world or WorldConfig()
    radius = contact_radius(world)
    centre = (GRID_SIZE // 2) * world.step
    if not np.allclose(world.object_center, (centre, centre)):
        raise ValueError(f"posemix turns its templates about the grid's centre cell ({centre} m), but the "
                         f"world puts the objects at {world.object_center}")
    if hypothesised_shifts > 1 and not np.isclose(world.translate_range, SHIFT_SPAN_CELLS * world.step):
        raise ValueError(f"posemix-shifts hypothesises shifts across {SHIFT_SPAN_CELLS:g} cells "
                         f"({SHIFT_SPAN_CELLS * world.step} m), but world.translate_range is {world.translate_range} m")
    span = world.translate_range / hypothesised_shifts
    shifts = -span / 2 + (np.arange(SHIFTS) + 0.5) * (span / SHIFTS)
    yaws = ((np.arange(YAW_SUBSAMPLES) + 0.5) / YAW_SUBSAMPLES - 0.5) * YAW_BIN_DEG
    maps = np.zeros((object_set.num_classes, GRID_SIZE, GRID_SIZE))
    for k, polygon in enumerate(object_set.polygons):
        for dx in shifts:
            for dy in shifts:
                for yaw in yaws:
                    maps[k] += contact_map(polygon, centre + dx, centre + dy, float(yaw), radius, world)
    return maps / (SHIFTS * SHIFTS * YAW_SUBSAMPLES)


def build_started_discriminator(config: TandemConfig, object_set) -> torch.nn.Module:
    """The discriminator a fresh learner starts from, before any checkpoint: the architecture's
    own initialisation, or with discriminator.start = "geometry" the polygons' templates. (Actors
    judge nothing until the learner's first weights arrive, so they need no start of their own.)"""
    module = build_discriminator(config.network.discriminator_arch, object_set.num_classes)
    if config.discriminator.start == "geometry":
        probability = geometric_contact_probability(object_set, config.world, module.trunk.shifts)
        module.trunk.start_from(torch.from_numpy(probability), floor=GEOMETRY_FLOOR)
    return module
