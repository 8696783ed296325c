"""The Bayes discriminator's hypotheses and their predicted contact maps, built once and cached.

* **Hypotheses.** `yaws` yaws x `shifts` x `shifts` shifts x every object, each the centre of its
  cell of the pose prior (yaws at the centres of `yaws` equal arcs, shifts at the centres of
  `shifts` equal bins per axis), all equally likely a priori: the prior is uniform. Without
  subsamples each hypothesis is one pose with its own weight (288 yaws x 10 x 10 shifts: 288,000
  hypotheses 1.25 degrees and 1 mm apart), with them a cell of poses (the default, 72 x 5 x 5).
* **Predicted contact maps.** For a pose, cell (r, c) is in contact when the finger's axis there,
  the world point (r * step, c * step), lies within the polygon grown by the contact radius
  (inside it, or within the radius of its outline; `common.agents.contact_geometry`). A
  hypothesis's map is binary, or, with `yaw_subsamples` x `shift_subsamples`^2 subsampled poses
  spread in its cell, the count of them touching each cell (its share s of them). Cells whose
  count is the same under every hypothesis tell hypotheses nothing and are dropped; the others
  ("informative cells") are kept as bit planes of the counts packed along the hypotheses (one bit
  per hypothesis and cell for binary maps; 22 MB for the default's counts 0..16, 69 MB for 288,000
  binary maps). Maps are computed once per object set, world geometry and resolution and cached
  under ``<cache_dir>/bayes/``, built atomically like the meshes.

`common.agents.bayes` turns the maps and the readings into the posterior.
"""

from __future__ import annotations

import hashlib
import json
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from common.agents.contact_geometry import cell_centres, contact_within, to_object_frame
from common.config.schema import BayesConfig, WorldConfig
from common.sim.grid import GRID_SIZE

_MAPS_VERSION = "bayes-maps-v2"  # bump when what the cache holds, or how it is computed, changes
_MAPS_FILE = "maps.npz"


@dataclass(frozen=True)
class HypothesisGrid:
    """The poses every object is tried at: `yaws` yaws times `shifts` x `shifts` shifts.

    Each hypothesis stands for its cell of the pose prior; its map is averaged over
    `yaw_subsamples` x `shift_subsamples` x `shift_subsamples` poses spread evenly in that cell.
    """

    yaws: int
    shifts: int
    yaw_subsamples: int = 1
    shift_subsamples: int = 1

    def __post_init__(self) -> None:
        if min(self.yaws, self.shifts, self.yaw_subsamples, self.shift_subsamples) < 1:
            raise ValueError(f"a hypothesis grid needs at least 1 of everything, got {self}")
        if self.levels > 255:
            raise ValueError(f"at most 255 subsamples per hypothesis (counts are uint8), got {self.levels}")

    @property
    def poses_per_object(self) -> int:
        return self.yaws * self.shifts * self.shifts

    @property
    def levels(self) -> int:
        """Subsampled poses per hypothesis: its map counts how many of them touch each cell."""
        return self.yaw_subsamples * self.shift_subsamples * self.shift_subsamples

    def yaw_values_deg(self, world: WorldConfig) -> np.ndarray:
        low, high = world.yaw_range_deg
        return low + (np.arange(self.yaws) + 0.5) * (high - low) / self.yaws

    def shift_values(self, world: WorldConfig) -> np.ndarray:
        half = world.translate_range / 2
        return -half + (np.arange(self.shifts) + 0.5) * (2 * half / self.shifts)

    def poses(self, world: WorldConfig) -> np.ndarray:
        """(poses_per_object, 3): yaw in degrees, x shift, y shift in metres, in hypothesis order."""
        yaw, dx, dy = np.meshgrid(self.yaw_values_deg(world), self.shift_values(world),
                                  self.shift_values(world), indexing="ij")
        return np.stack([yaw.ravel(), dx.ravel(), dy.ravel()], axis=1)

    def subsample_offsets(self, world: WorldConfig) -> np.ndarray:
        """(levels, 3): offsets (degrees, metres, metres) from a hypothesis to its subsampled poses."""
        low, high = world.yaw_range_deg
        yaw_width = (high - low) / self.yaws
        shift_width = world.translate_range / self.shifts
        yaw = ((np.arange(self.yaw_subsamples) + 0.5) / self.yaw_subsamples - 0.5) * yaw_width
        shift = ((np.arange(self.shift_subsamples) + 0.5) / self.shift_subsamples - 0.5) * shift_width
        a, b, c = np.meshgrid(yaw, shift, shift, indexing="ij")
        return np.stack([a.ravel(), b.ravel(), c.ravel()], axis=1)

    def finest(self) -> "HypothesisGrid":
        """The binary grid whose poses are this grid's subsampled poses."""
        return HypothesisGrid(self.yaws * self.yaw_subsamples, self.shifts * self.shift_subsamples)

    def key(self) -> str:
        return f"{self.yaws}x{self.shifts}x{self.shifts}-sub{self.yaw_subsamples}x{self.shift_subsamples}"


def hypothesis_grid(yaws: int | None = None, shifts: int | None = None, yaw_subsamples: int | None = None,
                    shift_subsamples: int | None = None) -> HypothesisGrid:
    """A grid from the given sizes, `BayesConfig`'s defaults for the rest."""
    defaults = BayesConfig()
    pick = lambda value, default: int(default if value is None else value)  # noqa: E731
    return HypothesisGrid(pick(yaws, defaults.yaws), pick(shifts, defaults.shifts),
                          pick(yaw_subsamples, defaults.yaw_subsamples),
                          pick(shift_subsamples, defaults.shift_subsamples))


def planes_for(levels: int) -> int:
    """Bit planes that hold a count 0..levels."""
    return max(1, int(levels).bit_length())


def unpack_counts(planes: np.ndarray, row: int, num_hypotheses: int) -> np.ndarray:
    """(hypotheses,) uint8: every hypothesis's count at informative cell `row` of the bit planes."""
    counts = np.unpackbits(planes[0, row], count=num_hypotheses, bitorder="little")
    for bit in range(1, len(planes)):
        counts |= np.unpackbits(planes[bit, row], count=num_hypotheses, bitorder="little") << bit
    return counts


# Hypotheses whose contact test runs in one numpy batch while the maps are built (times their
# subsamples, times the cells near the object: about 600,000 points).
_BUILD_BATCH_POSES = 256


def _lattice_spacing(world: WorldConfig, grid: HypothesisGrid) -> int | None:
    """The grid step in units of the spacing between subsampled shifts, when it is a whole number.

    Then every (cell - object centre - shift) of every cell and subsampled shift lies on one
    lattice of that spacing, and a yaw's contact is computed once on the lattice instead of once
    per shift."""
    spacing = world.translate_range / (grid.shifts * grid.shift_subsamples)
    ratio = world.step / spacing
    return int(round(ratio)) if abs(ratio - round(ratio)) < 1e-9 and round(ratio) >= 1 else None


def _object_counts_on_lattice(polygon: np.ndarray, world: WorldConfig, grid: HypothesisGrid, radius: float,
                              window: np.ndarray, per_cell: int) -> np.ndarray:
    """(poses_per_object, window cells) uint8 counts of one object, each yaw tested once on the lattice.

    Along each axis, cell index r and subsampled shift index i (of shifts x shift_subsamples)
    give the offset r step - centre - v_i = spacing (r per_cell - i) + c0, with
    v_i = -translate_range/2 + (i + 1/2) spacing."""
    n = grid.shifts * grid.shift_subsamples
    spacing = world.translate_range / n
    c0 = np.array([-centre + world.translate_range / 2 - spacing / 2 for centre in world.object_center])
    rows, cols = window // GRID_SIZE, window % GRID_SIZE
    zr, zc = rows * per_cell, cols * per_cell  # lattice index of each cell at subsampled shift 0
    low_r, low_c = int(zr.min()) - (n - 1), int(zc.min()) - (n - 1)
    axis_r = np.arange(low_r, int(zr.max()) + 1)
    axis_c = np.arange(low_c, int(zc.max()) + 1)
    lattice = np.stack(np.meshgrid(axis_r * spacing + c0[0], axis_c * spacing + c0[1], indexing="ij"), axis=-1)
    shift_index = np.arange(n)
    gather_r = (zr - low_r)[None, None, :] - shift_index[:, None, None]  # (x shift, 1, cells)
    gather_c = (zc - low_c)[None, None, :] - shift_index[None, :, None]  # (1, y shift, cells)
    yaw_offsets = np.unique(grid.subsample_offsets(world)[:, 0])
    ss, s = grid.shift_subsamples, grid.shifts
    counts = np.empty((grid.yaws, s, s, len(window)), dtype=np.uint8)
    for h, yaw in enumerate(grid.yaw_values_deg(world)):
        total = np.zeros((n, n, len(window)), dtype=np.uint8)
        for offset in yaw_offsets:
            c, si = math.cos(math.radians(yaw + offset)), math.sin(math.radians(yaw + offset))
            local = np.stack([c * lattice[..., 0] + si * lattice[..., 1],
                              -si * lattice[..., 0] + c * lattice[..., 1]], axis=-1)
            touch = contact_within(local, polygon, radius)
            total += touch[gather_r, gather_c]
        # Subsampled shifts a ss + i of hypothesis shift a: sum them.
        counts[h] = total.reshape(s, ss, s, ss, -1).sum(axis=(1, 3))
    return counts.reshape(grid.poses_per_object, len(window))


def _object_counts_direct(polygon: np.ndarray, world: WorldConfig, grid: HypothesisGrid, radius: float,
                          window: np.ndarray) -> np.ndarray:
    """(poses_per_object, window cells) uint8 counts of one object, every subsampled pose tested
    at every cell (in batches of poses)."""
    poses = grid.poses(world)
    offsets = grid.subsample_offsets(world)
    centre = np.asarray(world.object_center, dtype=np.float64)
    points = cell_centres(world).reshape(-1, 2)[window]
    counts = np.empty((len(poses), len(window)), dtype=np.uint8)
    batch = max(1, _BUILD_BATCH_POSES // grid.levels)
    for start in range(0, len(poses), batch):
        chunk = poses[start:start + batch]
        full = (chunk[:, None, :] + offsets[None, :, :]).reshape(-1, 3)  # every subsampled pose
        local = to_object_frame(points, centre + full[:, 1:], np.radians(full[:, 0]))
        touch = contact_within(local, polygon, radius)
        counts[start:start + len(chunk)] = touch.reshape(len(chunk), grid.levels, -1).sum(axis=1)
    return counts


def _compute_maps(object_set, world: WorldConfig, grid: HypothesisGrid, radius: float, lattice: bool = True):
    """(informative cells, bit planes, always-contact cells).

    A hypothesis's count at a cell is how many of its `grid.levels` subsampled poses put the cell
    in contact; cells where every hypothesis counts 0, or every one counts all, are not informative.
    The counts are kept as `planes_for(levels)` bit planes, each (informative cells, hypotheses / 8)
    packed along the hypotheses (little-endian bits), so one reading's row is contiguous and a
    binary map costs one bit: 288,000 hypotheses x 1,900 cells in 69 MB. Where the grid step is a
    whole number of subsampled shifts apart (the defaults), each yaw is tested once on a lattice
    (`lattice=False` tests every pose at every cell, for the tests).
    """
    centre = np.asarray(world.object_center, dtype=np.float64)
    # Only cells some hypothesis can reach are computed; the rest are free under all of them.
    reach = max(float(np.linalg.norm(p, axis=1).max()) for p in object_set.polygons)
    reach += radius + math.hypot(world.translate_range / 2, world.translate_range / 2) + world.step
    cells = cell_centres(world).reshape(-1, 2)
    window = np.flatnonzero(np.linalg.norm(cells - centre, axis=1) <= reach)
    per_object = grid.poses_per_object
    total = object_set.num_classes * per_object
    num_planes = planes_for(grid.levels)
    packed = np.zeros((num_planes, len(window), (total + 7) // 8), dtype=np.uint8)
    lowest = np.full(len(window), grid.levels, dtype=np.uint8)
    highest = np.zeros(len(window), dtype=np.uint8)
    per_cell = _lattice_spacing(world, grid) if lattice else None
    carry = np.zeros((0, len(window)), dtype=np.uint8)  # hypotheses not yet packed (fewer than a byte's 8)
    done = 0  # hypotheses packed so far, a multiple of 8 until the last
    for label, polygon in enumerate(object_set.polygons):
        if per_cell is None:
            counts = _object_counts_direct(polygon, world, grid, radius, window)
        else:
            counts = _object_counts_on_lattice(polygon, world, grid, radius, window, per_cell)
        np.minimum(lowest, counts.min(axis=0), out=lowest)
        np.maximum(highest, counts.max(axis=0), out=highest)
        counts = np.concatenate([carry, counts]) if len(carry) else counts
        last = label == object_set.num_classes - 1
        ready = len(counts) if last else len(counts) // 8 * 8
        for bit in range(num_planes):
            plane = np.packbits(((counts[:ready] >> bit) & 1).astype(bool).T, axis=1, bitorder="little")
            packed[bit, :, done // 8:done // 8 + plane.shape[1]] = plane
        carry, done = counts[ready:], done + ready
    varies = (highest > 0) & (lowest < grid.levels)
    always = window[lowest == grid.levels]
    return window[varies], np.ascontiguousarray(packed[:, varies]), always


# A subsampled grid sums the maps of its finest binary grid only when that grid is at most this
# big (its maps then take at most about 70 MB); beyond, the lattice counts the subsamples directly.
_SUM_FROM_FINEST_MAX_HYPOTHESES = 300_000


def _sum_maps(grid: HypothesisGrid, fine: HypothesisGrid, cells: np.ndarray, fine_planes: np.ndarray,
              always: np.ndarray, num_classes: int):
    """The maps of `grid` from those of `fine` = grid.finest(): a hypothesis's count at a cell is the
    number of its subsampled poses, the fine grid's poses in its cell, that touch it."""
    fine_total = num_classes * fine.poses_per_object
    total = num_classes * grid.poses_per_object
    num_planes = planes_for(grid.levels)
    out = np.zeros((num_planes, len(cells), (total + 7) // 8), dtype=np.uint8)
    varies = np.zeros(len(cells), dtype=bool)
    shape = (num_classes, grid.yaws, grid.yaw_subsamples, grid.shifts, grid.shift_subsamples,
             grid.shifts, grid.shift_subsamples)
    for row in range(len(cells)):
        bits = np.unpackbits(fine_planes[0, row], count=fine_total, bitorder="little")
        counts = bits.reshape(shape).sum(axis=(2, 4, 6), dtype=np.uint8).reshape(-1)
        varies[row] = counts.min() < grid.levels and counts.max() > 0
        for bit in range(num_planes):
            out[bit, row] = np.packbits(((counts >> bit) & 1).astype(bool), bitorder="little")
    # A cell the fine poses split on may still be the same under every coarse hypothesis.
    return cells[varies], np.ascontiguousarray(out[:, varies]), always


def _maps_key(object_set, world: WorldConfig, grid: HypothesisGrid, radius: float) -> str:
    """Cache directory name: the object set's key plus a hash of everything the maps depend on."""
    parts = [
        _MAPS_VERSION, object_set.fingerprint(), grid.key(), f"r={radius:.7f}",
        f"step={world.step:.6f}", f"c={world.object_center[0]:.6f},{world.object_center[1]:.6f}",
        f"t={world.translate_range:.6f}", f"yaw={world.yaw_range_deg[0]:.4f},{world.yaw_range_deg[1]:.4f}",
    ]
    digest = hashlib.sha256("|".join(parts).encode()).hexdigest()[:16]
    return f"{object_set.cache_dir_name()}-{grid.key()}-{digest}"


def load_maps(object_set, world: WorldConfig | None = None, grid: HypothesisGrid | None = None,
              cache_dir: Path | None = None):
    """(informative cells, bit planes of the counts, always-contact cells), from the cache.

    The planes are (planes_for(levels), informative cells, ceil(hypotheses / 8)) uint8, packed
    along the hypotheses; `unpack_counts` reads one cell's row. Built on first use (a minute or two
    for the default grid) in a temporary directory renamed into place, with the meshes' helper, so
    concurrent evaluation workers never read a half-written file.
    """
    # PyBullet (common.sim.world) and trimesh (common.sim.objects), imported where they are used:
    # importing this module (common.agents.discriminators does, through common.agents.bayes) loads neither.
    from common.sim.object_files import (COMPLETE_MARKER as _COMPLETE_MARKER, build_atomically as _build_atomically,
                                         checked_cache_dir as _checked_cache_dir)
    from common.sim.world import contact_radius

    world = world or WorldConfig()
    grid = grid or hypothesis_grid()
    radius = contact_radius(world)
    final = _checked_cache_dir(cache_dir) / "bayes" / _maps_key(object_set, world, grid, radius)

    def write(directory: Path) -> None:
        fine = grid.finest()
        if (fine != grid and _lattice_spacing(world, grid) is not None
                and object_set.num_classes * fine.poses_per_object <= _SUM_FROM_FINEST_MAX_HYPOTHESES):
            # The subsampled poses are the poses of the finer binary grid: sum its maps (built
            # and cached first), which costs seconds where testing the poses again costs minutes.
            cells, planes, always = _sum_maps(grid, fine, *load_maps(object_set, world, fine, cache_dir),
                                              object_set.num_classes)
        else:
            cells, planes, always = _compute_maps(object_set, world, grid, radius)
        np.savez_compressed(directory / _MAPS_FILE, cells=cells, always=always, planes=planes)
        manifest = {"version": _MAPS_VERSION, "spec": object_set.spec, "fingerprint": object_set.fingerprint(),
                    "grid": grid.key(), "contact_radius": radius,
                    "hypotheses": object_set.num_classes * grid.poses_per_object,
                    "informative_cells": int(planes.shape[1]), "bit_planes": int(planes.shape[0])}
        # Written last: _build_atomically takes its presence to mean the build is complete.
        (directory / _COMPLETE_MARKER).write_text(json.dumps(manifest, indent=1))

    _build_atomically(final, write)
    with np.load(final / _MAPS_FILE) as data:
        return data["cells"].astype(np.int64), data["planes"], data["always"].astype(np.int64)
