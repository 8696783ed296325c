"""The Bayes limit: an exact posterior over (object, yaw, x shift, y shift) from the readings.

The simulator's model is known: the polygons, the contact radius PyBullet realises
(`common.sim.world.contact_radius`), the pose prior (`WorldConfig`: yaw uniform in `yaw_range_deg`,
shift uniform within +-`translate_range`/2 of `object_center`) and the flip probability p. So the
posterior over the object given the readings is computable, and no discriminator can do better on
the same readings. This module computes it on a grid of hypotheses:

* **Hypotheses.** `yaws` yaws x `shifts` x `shifts` shifts x every object, each the centre of its
  cell of the pose prior (yaws at the centres of `yaws` equal arcs, shifts at the centres of
  `shifts` equal bins per axis), all equally likely a priori: the prior is uniform. Without
  subsamples each hypothesis is one pose with its own weight (288 yaws x 10 x 10 shifts: 288,000
  hypotheses 1.25 degrees and 1 mm apart), with them a cell of poses (the default, 72 x 5 x 5).
* **Predicted contact maps.** For a pose, cell (r, c) is in contact when the finger's axis there,
  the world point (r * step, c * step), lies within the polygon grown by the contact radius
  (inside it, or within the radius of its outline). A hypothesis's map is binary, or, with
  `yaw_subsamples` x `shift_subsamples`^2 subsampled poses spread in its cell, the count of them
  touching each cell (its share s of them). Cells whose count is the same under every hypothesis
  tell hypotheses nothing and are dropped; the others ("informative cells") are kept as bit
  planes of the counts packed along the hypotheses (one bit per hypothesis and cell for binary
  maps; 22 MB for the default's counts 0..16, 69 MB for 288,000 binary maps). Maps are computed
  once per object set, world geometry and resolution and cached under ``<cache_dir>/bayes/``,
  built atomically like the meshes.
* **Update.** A hypothesis gives cell k the probability t = s (1 - f) + (1 - s) f of being truly in
  contact: its share s, with a model-mismatch floor f for what the grid does not know (the true
  pose lies between grid points; PyBullet's finger is a tessellated sphere). The cell's truth is
  fixed within an episode and each reading of it flips with the sensor's probability p, so
  c contact and n free readings of the cell have likelihood t (1-p)^c p^n + (1-t) p^c (1-p)^n
  under the hypothesis; a first reading disagrees with a binary map with probability
  q = p (1 - f) + f (1 - p). A reading adds to each hypothesis the change of that cell's
  log-likelihood, by its count there: one vector add per reading (for binary maps one masked
  add), kept per env slot.
* **Output.** The object posterior is the marginal over poses (hypotheses more than `LOG_CUT` =
  40 nats below the best left out: together at most about 1e-12 of it); `predict_proba` returns
  it, so the 0.98 stop rule of the evaluation applies unchanged.
* **Refinement on continuous poses.** A followed slot whose grid posterior exceeds
  `refine_above` reports instead the posterior `refine` computes: the exact likelihood of its
  readings integrated over the surviving objects' best cells by `PoseRefinement` (stratified
  Monte Carlo leaves that zoom in where the readings are explained), with each read cell's truth
  given by PyBullet's measured contact curve near the grown outline (`CONTACT_CURVE_P`). The
  grid's shares cannot resolve the tiny regions of poses the readings allow, and were
  over-confident; the refinement is what the stop rule and the explorer then use.
* **Pose.** `estimate_pose` gives the pose of one object under the posterior (the paper's future
  work), as a `common.sim.pose.PoseEstimate`: from the refinement's leaves where there is one.

Every in-grid move reads the sensor (a move into a known cell too), so the readings are more than
the grid shows: an env slot followed through `start_episode` and `observe_readings` (what
`common.evaluation.trials` does for a discriminator that has them) gets every reading; `predict_proba`
on bare grids counts each revealed cell as one reading of what it shows.
"""

from __future__ import annotations

import hashlib
import json
import math
import zlib
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from common.config import BayesConfig, WorldConfig
from common.sim.grid import CONTACT, CURRENT, FREE, GRID_SIZE, grid_batch_view
from common.sim.pose import PoseEstimate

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


# ----------------------------------------------------------------------------- geometry
def _contact_within(points: np.ndarray, polygon: np.ndarray, radius: float) -> np.ndarray:
    """(...,) bool: which (..., 2) points lie inside `polygon` or within `radius` of its outline."""
    inside, nearest = _inside_and_distance(points, polygon)
    return inside | (nearest <= radius * radius)


def _contact_offset(points: np.ndarray, polygon: np.ndarray, radius: float) -> np.ndarray:
    """(...,) metres: how far each (..., 2) point lies beyond the polygon grown by `radius`
    (negative within it; -radius for every point inside the polygon itself)."""
    inside, nearest = _inside_and_distance(points, polygon)
    return np.where(inside, 0.0, np.sqrt(nearest)) - radius


def _inside_and_distance(points: np.ndarray, polygon: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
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
    cells = _cell_centres(world)
    local = _to_object_frame(cells.reshape(-1, 2), np.array([x, y]), math.radians(yaw_deg))
    return _contact_within(local, polygon, radius).reshape(GRID_SIZE, GRID_SIZE)


def _cell_centres(world: WorldConfig) -> np.ndarray:
    """(60, 60, 2): the world (x, y) of the finger's axis at every cell; x along rows."""
    index = np.arange(GRID_SIZE) * world.step
    rows, cols = np.meshgrid(index, index, indexing="ij")
    return np.stack([rows, cols], axis=-1)


def _to_object_frame(points: np.ndarray, origin: np.ndarray, yaw) -> np.ndarray:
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
            touch = _contact_within(local, polygon, radius)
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
    points = _cell_centres(world).reshape(-1, 2)[window]
    counts = np.empty((len(poses), len(window)), dtype=np.uint8)
    batch = max(1, _BUILD_BATCH_POSES // grid.levels)
    for start in range(0, len(poses), batch):
        chunk = poses[start:start + batch]
        full = (chunk[:, None, :] + offsets[None, :, :]).reshape(-1, 3)  # every subsampled pose
        local = _to_object_frame(points, centre + full[:, 1:], np.radians(full[:, 0]))
        touch = _contact_within(local, polygon, radius)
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
    cells = _cell_centres(world).reshape(-1, 2)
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
    # importing this module (common.agents.discriminators does) loads neither.
    from common.sim.objects import _COMPLETE_MARKER, _build_atomically, _checked_cache_dir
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


# ----------------------------------------------------------------------------- refinement on continuous poses
@dataclass
class Refinement:
    """One env's object posterior refined on continuous poses, and the leaves it was computed on.

    `leaves` is (n, 6): object, yaw (degrees), x shift, y shift (metres) of each leaf's sampled pose,
    the leaf's log prior volume (relative to one hypothesis's cell) and the log-likelihood of the
    readings at that pose."""

    proba: np.ndarray
    leaves: np.ndarray


def _leaf_children(centres: np.ndarray, widths: np.ndarray, parts: int) -> tuple[np.ndarray, np.ndarray]:
    """Each (yaw, x, y) box cut into parts^3 equal boxes: (n parts^3, 3) centres and widths."""
    steps = (np.arange(parts) + 0.5) / parts - 0.5
    a, b, c = np.meshgrid(steps, steps, steps, indexing="ij")
    unit = np.stack([a.ravel(), b.ravel(), c.ravel()], axis=1)  # (parts^3, 3) in box widths
    children = centres[:, None, :] + unit[None] * widths[:, None, :]
    return children.reshape(-1, 3), np.repeat(widths / parts, parts ** 3, axis=0)


# PyBullet's contact near the grown outline, measured (`python -m common.agents.bayes --curve`):
# P(the env reports contact) for a finger axis at each offset (mm) beyond the polygon grown by the
# contact radius, interpolated between. The finger is a tessellated half-sphere whose facets lie
# inside the sphere, so contact ends within 0.05 mm beyond the radius and may already be missing
# 0.3 mm inside it, depending on the direction.
CONTACT_CURVE_MM = (-0.325, -0.275, -0.225, -0.175, -0.125, -0.075, -0.025, 0.025, 0.075)
CONTACT_CURVE_P = (1.0, 0.994, 0.964, 0.932, 0.896, 0.798, 0.756, 0.391, 0.0)


def contact_probability(offset: np.ndarray, floor: float) -> np.ndarray:
    """P(truly in contact) of cells at `offset` metres beyond the grown outline (`CONTACT_CURVE_MM`),
    kept within [floor, 1 - floor]."""
    curve = np.interp(np.asarray(offset) * 1000.0, CONTACT_CURVE_MM, CONTACT_CURVE_P)
    return np.clip(curve, floor, 1.0 - floor)


def _edge_table(polygons) -> np.ndarray:
    """(objects, vertices, 6) float32 per edge: start x, y, direction x, y, 1 / length^2, x run per
    unit of y (0 for horizontal edges), polygons padded to the most vertices by repeating the last
    (a zero-length edge, which never straddles and whose nearest point is its vertex)."""
    most = max(len(p) for p in polygons)
    table = np.zeros((len(polygons), most, 6), dtype=np.float32)
    for k, polygon in enumerate(polygons):
        a = np.asarray(polygon, dtype=np.float64)
        b = np.roll(a, -1, axis=0)
        e = b - a
        a = np.concatenate([a, np.repeat(a[-1:], most - len(a), axis=0)])
        e = np.concatenate([e, np.zeros((most - len(e), 2))])
        length2 = (e ** 2).sum(axis=1)
        table[k, :, 0:2], table[k, :, 2:4] = a, e
        table[k, :, 4] = np.where(length2 > 0, 1.0 / np.where(length2 > 0, length2, 1.0), 0.0)
        table[k, :, 5] = np.where(e[:, 1] != 0, e[:, 0] / np.where(e[:, 1] != 0, e[:, 1], 1.0), 0.0)
    return table


def _offsets_each(local: np.ndarray, edges: np.ndarray, radius: float) -> np.ndarray:
    """(poses, cells) metres beyond the grown outline, like `_contact_offset`, for (poses, cells, 2)
    points each against its own pose's polygon, given as its `_edge_table` rows (poses, vertices, 6):
    one float32 batch for every object."""
    local = local.astype(np.float32)
    edges = edges[:, None, :, :]  # (poses, 1, vertices, 6)
    x, y = local[..., 0:1], local[..., 1:2]  # (poses, cells, 1)
    ax, ay, ex, ey = edges[..., 0], edges[..., 1], edges[..., 2], edges[..., 3]
    px, py = x - ax, y - ay
    t = np.clip((px * ex + py * ey) * edges[..., 4], 0.0, 1.0)
    dx, dy = px - t * ex, py - t * ey
    nearest = (dx * dx + dy * dy).min(axis=-1)
    # Even-odd rule along +x; a straddling edge is never horizontal, so its x run per y is defined.
    straddles = (ay > y) != (ay + ey > y)
    crossings = straddles & (px < py * edges[..., 5])
    inside = (crossings.sum(axis=-1, dtype=np.int8) & 1).astype(bool)
    return np.where(inside, 0.0, np.sqrt(nearest)) - radius


# An object this many nats below the best is no longer refined, and a leaf this many nats below
# the most probable is dropped (`PoseRefinement.split`).
CONTEND_NATS = 12.0
LEAF_CUT = 40.0


class PoseRefinement:
    """Leaves of continuous poses where one episode's readings are explained, kept up to date.

    Each box added (object, centre and widths in degrees and metres: a hypothesis's cell of the
    pose prior) is cut into 8 leaves, and every leaf is represented by one pose drawn uniformly in
    it. Each read cell's truth at a leaf's pose is `contact_probability` of its offset beyond the
    grown outline, which gives the log-likelihood of its readings. `split` cuts each contending
    object's most likely leaves into 8 and draws again: the search zooms in where the readings are
    explained, down to regions far smaller than any grid (the readings can pin the pose to about
    1e-5 of the prior). An object's evidence is the sum over its leaves of volume x likelihood, a
    stratified Monte Carlo estimate of the likelihood's integral over its boxes (volumes relative to
    one box). New readings and new boxes extend the leaves instead of starting again: a leaf's
    pose stays a uniform draw in it whatever is read later. `prune=False` computes every cell of
    every leaf again, for the tests: pruning is exact.
    """

    def __init__(self, polygons, world: WorldConfig, radius: float, floor: float, rng: np.random.Generator,
                 prune: bool = True):
        self.world, self.radius, self.floor, self.rng, self.prune = world, radius, floor, rng, prune
        self.edges = _edge_table(polygons)
        self.centre = np.asarray(world.object_center, dtype=np.float64)
        self.points = np.zeros((0, 2))  # the read cells' finger axes, in the order first read
        self.if_contact = self.if_free = np.zeros(0)  # their readings' log-likelihood if truly contact / free
        self.labels = np.zeros(0, dtype=np.int64)
        self.boxes = self.widths = self.poses = np.zeros((0, 3))
        self.volume = self.loglik = np.zeros(0)
        self.offsets = np.zeros((0, 0), dtype=np.float32)  # (leaves, read cells)
        self.cells = np.zeros(0, dtype=np.int64)  # per leaf, the hypothesis whose cell holds it
        self.rows = np.zeros(0, dtype=np.int64)  # the caller's names of the read cells, in the order read

    # --------------------------------------------------------------- readings and boxes
    def read(self, points: np.ndarray, if_contact: np.ndarray, if_free: np.ndarray) -> None:
        """The read cells so far: the first len(self.points) as before (their readings may have
        grown), the rest new."""
        before = len(self.points)
        new = points[before:]
        if len(new) and len(self.labels):
            added = _offsets_each(self._local(self.poses, new), self.edges[self.labels], self.radius)
            self.offsets = np.concatenate([self.offsets, added], axis=1)
        elif len(new):
            self.offsets = np.zeros((0, len(points)), dtype=np.float32)
        # Only the cells read since change the leaves' log-likelihoods: add the difference.
        old_contact = np.concatenate([self.if_contact, np.zeros(len(new))])
        old_free = np.concatenate([self.if_free, np.zeros(len(new))])
        changed = np.flatnonzero((old_contact != if_contact) | (old_free != if_free))
        changed_old = changed[changed < before]
        self.points = np.asarray(points, dtype=np.float64)
        if len(self.labels) and len(changed):
            self.loglik = (self.loglik
                           + self._loglik(self.offsets[:, changed], if_contact[changed], if_free[changed])
                           - self._loglik(self.offsets[:, changed_old], old_contact[changed_old], old_free[changed_old]))
        self.if_contact, self.if_free = np.asarray(if_contact, dtype=np.float64), np.asarray(if_free, dtype=np.float64)

    def add_boxes(self, labels: np.ndarray, hypotheses: np.ndarray, centres: np.ndarray, widths: np.ndarray) -> None:
        """Cells of `labels`' hypotheses that hold no leaf yet, each cut into 8 leaves and drawn."""
        held = set(zip(self.labels.tolist(), self.cells.tolist()))
        fresh = [k for k, key in enumerate(zip(labels.tolist(), hypotheses.tolist())) if key not in held]
        if fresh:
            self._add(*self._cut(np.asarray(labels)[fresh], np.asarray(hypotheses)[fresh], centres[fresh],
                                 widths[fresh], np.zeros(len(fresh))))

    # --------------------------------------------------------------- the search
    def split(self, rounds: int, splits: int) -> None:
        """Cut each contending object's `splits` most likely leaves into 8, `rounds` times. An
        object whose evidence lies more than CONTEND_NATS below the best one's is left as it is:
        whatever its leaves still hold cannot move the posterior by more than e^-CONTEND_NATS of its
        share. Leaves more than LEAF_CUT nats below the most probable are dropped (together at
        most leaves x e^-LEAF_CUT of the evidence), which keeps a long episode's leaves few; a cell
        left with none is boxed afresh if the grid still ranks it."""
        for _ in range(rounds):
            if not len(self.labels):
                return
            evidence = self.evidence()
            contending = evidence[self.labels] >= evidence.max() - CONTEND_NATS
            # Sort by object, then by likelihood, and take the first of each object's run.
            order = np.lexsort((-self.loglik, self.labels))
            sorted_labels = self.labels[order]
            first = np.searchsorted(sorted_labels, sorted_labels, side="left")
            chosen = order[(np.arange(len(order)) - first < splits) & contending[order]]
            children = self._cut(self.labels[chosen], self.cells[chosen], self.boxes[chosen], self.widths[chosen],
                                 self.volume[chosen])
            drawn = self._draw(*children, parent_offsets=np.repeat(self.offsets[chosen], 8, axis=0))
            # One copy of the leaves a round: the cut ones and the negligible ones out, the children in.
            mass = self.volume + self.loglik
            child_mass = drawn["volume"] + drawn["loglik"]
            floor = max(float(mass.max()), float(child_mass.max())) - LEAF_CUT
            keep = mass >= floor
            keep[chosen] = False
            self._join(keep, drawn, child_mass >= floor)

    def evidence(self) -> np.ndarray:
        """(objects,) log evidence of each object (-inf where it has no leaves)."""
        out = np.full(len(self.edges), -np.inf)
        np.logaddexp.at(out, self.labels, self.volume + self.loglik)
        return out

    def leaves(self) -> np.ndarray:
        """(n, 6): object, yaw, x shift, y shift of each leaf's pose, its log volume, its log-likelihood."""
        return np.column_stack([self.labels, self.poses, self.volume, self.loglik])

    # --------------------------------------------------------------- internals
    def _local(self, poses: np.ndarray, points: np.ndarray) -> np.ndarray:
        return _to_object_frame(points, self.centre + poses[:, 1:], np.radians(poses[:, 0]))  # (poses, cells, 2)

    def _loglik(self, offsets: np.ndarray, if_contact: np.ndarray | None = None,
                if_free: np.ndarray | None = None) -> np.ndarray:
        """(leaves,) log-likelihood of the readings of the cells in `offsets`' columns (all read cells'
        readings unless given)."""
        if_contact = self.if_contact if if_contact is None else if_contact
        if_free = self.if_free if if_free is None else if_free
        truth = contact_probability(offsets, self.floor)
        return np.logaddexp(np.log(truth) + if_contact, np.log1p(-truth) + if_free).sum(axis=1)

    @staticmethod
    def _cut(labels, cells, boxes, widths, volume):
        children, child_widths = _leaf_children(boxes, widths, 2)
        return np.repeat(labels, 8), np.repeat(cells, 8), children, child_widths, np.repeat(volume - math.log(8.0), 8)

    _FIELDS = ("labels", "cells", "boxes", "widths", "poses", "volume", "loglik", "offsets")

    def _join(self, keep: np.ndarray, drawn: dict, take: np.ndarray) -> None:
        """The leaves `keep` of these and `take` of `drawn`, in one copy of each array."""
        for name in self._FIELDS:
            setattr(self, name, np.concatenate([getattr(self, name)[keep], drawn[name][take]]))

    def _add(self, labels, cells, boxes, widths, volume) -> None:
        drawn = self._draw(labels, cells, boxes, widths, volume)
        self._join(np.ones(len(self.labels), dtype=bool), drawn, np.ones(len(labels), dtype=bool))

    def _draw(self, labels, cells, boxes, widths, volume, parent_offsets=None) -> dict:
        """Leaves drawn in `boxes`; with their parents' offsets, only the cells whose offset can
        have crossed into the curve's range are computed again: a cell moves by at most its
        distance from the object's origin times the yaw change plus the shift change, and the
        parent's box holds both poses (`prune=False` computes every cell, for the tests)."""
        poses = boxes + (self.rng.random(boxes.shape) - 0.5) * widths
        if parent_offsets is None or not self.prune:
            offsets = _offsets_each(self._local(poses, self.points), self.edges[labels], self.radius)
        else:
            reach = np.linalg.norm(self.points - self.centre, axis=1) + self.world.translate_range / math.sqrt(2.0)
            move = reach[None, :] * np.radians(2 * widths[:, :1]) + 2 * np.hypot(widths[:, 1:2], widths[:, 2:3])
            low, high = CONTACT_CURVE_MM[0] / 1000.0, CONTACT_CURVE_MM[-1] / 1000.0
            again = (parent_offsets + move >= low) & (parent_offsets - move <= high)
            offsets = parent_offsets.copy()
            rows, columns = np.nonzero(again)
            if len(rows):
                d = self.points[columns] - (self.centre + poses[rows, 1:])
                yaw = np.radians(poses[rows, 0])
                c, si = np.cos(yaw), np.sin(yaw)
                local = np.stack([c * d[:, 0] + si * d[:, 1], -si * d[:, 0] + c * d[:, 1]], axis=-1)
                offsets[rows, columns] = _offsets_each(local[:, None, :], self.edges[labels[rows]], self.radius)[:, 0]
        return {"labels": labels, "cells": cells, "boxes": boxes, "widths": widths, "poses": poses, "volume": volume,
                "offsets": offsets.astype(np.float32), "loglik": self._loglik(offsets)}


# ----------------------------------------------------------------------------- the discriminator
def flip_rate(sensor_noise: float, mismatch: float) -> float:
    """q: a reading disagrees with the model when exactly one of a sensor flip and a model
    mismatch happens."""
    p, f = float(sensor_noise), float(mismatch)
    return p * (1.0 - f) + f * (1.0 - p)


def _object_entropy(mass: np.ndarray) -> np.ndarray:
    """Entropy (nats) over the last axis of unnormalised non-negative masses."""
    total = mass.sum(axis=-1, keepdims=True)
    with np.errstate(divide="ignore", invalid="ignore"):
        p = np.where(total > 0, mass / total, 0.0)
        terms = np.where(p > 0, -p * np.log(np.where(p > 0, p, 1.0)), 0.0)
    return terms.sum(axis=-1)


class BayesDiscriminator:
    """The exact posterior on a grid of hypotheses; see the module docstring.

    Two ways in: `predict_proba(grids)` (the `Discriminator` protocol; each revealed cell is one
    reading of what it shows), and per env slot `start_episode(slot, grid)` then
    `observe_readings(slots, cells, readings)` after every step, with `episode_proba(slots)` the
    object posterior of each followed slot. The explorer `info-gain` asks `reading_information`
    and `informative_cells` of a followed slot.
    """

    follows_readings = True

    # Hypotheses more than this many nats below the most probable one weigh nothing in the
    # posterior a slot reports (together at most hypotheses x e^-40, about 1e-12 of it); their
    # log-likelihoods are still updated, so one that comes back is counted again.
    LOG_CUT = 40.0
    # Objects whose best hypothesis lies more than this many nats below the most probable are left
    # out of a refinement: the grid's log-likelihoods err by a few nats, not by e^20.
    REFINE_CUT = 20.0

    def __init__(self, object_set, world: WorldConfig | None = None, yaws: int | None = None,
                 shifts: int | None = None, yaw_subsamples: int | None = None, shift_subsamples: int | None = None,
                 mismatch: float | None = None, sensor_noise: float | None = None, cache_dir: Path | None = None,
                 refine_above: float | None = None, refine_cells: int | None = None, refine_rounds: int | None = None,
                 refine_splits: int | None = None, refine_mismatch: float | None = None,
                 refine_update_rounds: int | None = None, refine_max_leaves: int | None = None):
        from common.sim.world import contact_radius  # PyBullet: see load_maps

        self.world = world or WorldConfig()
        self.grid = hypothesis_grid(yaws, shifts, yaw_subsamples, shift_subsamples)
        self.mismatch = float(BayesConfig().mismatch if mismatch is None else mismatch)
        if not 0.0 <= self.mismatch < 0.5:
            raise ValueError(f"mismatch must be in [0, 0.5), got {self.mismatch}")
        self.object_set = object_set
        self.num_classes = int(object_set.num_classes)
        # The flip probability it assumes: the world's unless told otherwise (to measure what a
        # wrong sensor model costs).
        self.sensor_noise = float(self.world.sensor_noise if sensor_noise is None else sensor_noise)
        if not 0.0 < self.sensor_noise < 0.5:
            raise ValueError(f"the sensor noise it assumes must lie in (0, 0.5), got {self.sensor_noise}")
        self.q = flip_rate(self.sensor_noise, self.mismatch)  # a first reading's chance to disagree with a map
        cells, planes, always = load_maps(object_set, self.world, self.grid, cache_dir)
        self.cells = cells  # flat indices of the informative cells
        self.always_contact = always
        self.planes = planes  # (bit planes, cells, hypotheses / 8): one reading's row is contiguous
        self.poses_per_object = self.grid.poses_per_object
        self.num_hypotheses = self.num_classes * self.poses_per_object
        self.labels = np.repeat(np.arange(self.num_classes), self.poses_per_object)
        # Flat cell -> row of the planes, -1 for cells that say the same under every hypothesis.
        self.cell_row = np.full(GRID_SIZE * GRID_SIZE, -1, dtype=np.int64)
        self.cell_row[cells] = np.arange(len(cells))
        levels = self.grid.levels
        # P(the cell is truly in contact) for a hypothesis whose share s of subsampled poses
        # touches it: s, with the mismatch floor f on either side.
        truth = np.arange(levels + 1) / levels * (1.0 - 2.0 * self.mismatch) + self.mismatch
        with np.errstate(divide="ignore"):
            self._log_truth, self._log_not = np.log(truth), np.log1p(-truth)
        p = self.sensor_noise
        self._log_agree, self._log_flip = math.log1p(-p), math.log(p)
        self._tables: dict[tuple[int, int], tuple[np.ndarray, np.ndarray]] = {}
        self._log = np.zeros((0, self.num_hypotheses))  # per followed slot: log-likelihood up to a constant
        self._reads = np.zeros((0, len(cells), 2), dtype=np.int32)  # per slot and cell: contact, free readings
        self._posterior: dict[int, tuple[np.ndarray, np.ndarray]] = {}  # per followed slot, until its next reading
        config = BayesConfig()
        self.refine_above = float(config.refine_above if refine_above is None else refine_above)
        pick = lambda value, default: type(default)(default if value is None else value)  # noqa: E731
        self.refine_cells = pick(refine_cells, config.refine_cells)
        self.refine_rounds = pick(refine_rounds, config.refine_rounds)
        self.refine_splits = pick(refine_splits, config.refine_splits)
        self.refine_update_rounds = pick(refine_update_rounds, config.refine_update_rounds)
        self.refine_max_leaves = pick(refine_max_leaves, config.refine_max_leaves)
        self.refine_mismatch = pick(refine_mismatch, config.refine_mismatch)
        if min(self.refine_cells, self.refine_splits) < 1 or min(self.refine_rounds, self.refine_update_rounds) < 0:
            raise ValueError("refinement needs at least 1 cell and 1 split per round, and rounds >= 0")
        if not 0.0 < self.refine_mismatch < 0.5:
            raise ValueError(f"refine_mismatch must be in (0, 0.5), got {self.refine_mismatch}")
        self._radius = contact_radius(self.world)
        self._poses = self.grid.poses(self.world)  # (poses_per_object, 3), hypothesis order
        self._cell_points = _cell_centres(self.world).reshape(-1, 2)  # finger axis of every flat cell
        self._refined: dict[int, Refinement] = {}  # per followed slot, until its next reading
        self._refiners: dict[int, PoseRefinement] = {}  # per followed slot, for its episode

    # ------------------------------------------------------------------ the maps
    def cell_counts(self, row: int, hypotheses: np.ndarray | None = None) -> np.ndarray:
        """uint8 counts at informative cell `row`: of every hypothesis, or of `hypotheses` (indices)."""
        if hypotheses is None:
            return unpack_counts(self.planes, int(row), self.num_hypotheses)
        hypotheses = np.asarray(hypotheses, dtype=np.int64)
        byte, bit = hypotheses >> 3, (hypotheses & 7).astype(np.uint8)
        counts = (self.planes[0, int(row), byte] >> bit) & 1
        for b in range(1, len(self.planes)):
            counts |= ((self.planes[b, int(row), byte] >> bit) & 1) << b
        return counts

    def hypothesis_counts(self, hypotheses: np.ndarray) -> np.ndarray:
        """(len(hypotheses), cells) uint8: the whole maps of some hypotheses."""
        hypotheses = np.asarray(hypotheses, dtype=np.int64)
        byte, bit = hypotheses >> 3, (hypotheses & 7).astype(np.uint8)
        counts = (self.planes[0][:, byte] >> bit) & 1
        for b in range(1, len(self.planes)):
            counts |= ((self.planes[b][:, byte] >> bit) & 1) << b
        return np.ascontiguousarray(counts.T)

    def _cell_tables(self, contact_reads: int, free_reads: int) -> tuple[np.ndarray, np.ndarray]:
        """(log-likelihood, P(truly contact)) of a cell's readings so far, by a hypothesis's count there.

        A hypothesis that gives the cell probability t of being truly in contact (its share of
        touching subsampled poses, floored by the mismatch) explains c contact and f free readings
        by t (1-p)^c p^f + (1-t) p^c (1-p)^f: the cell's truth is fixed within an episode, so its
        readings are independent only given that truth, and reading one cell again counts as
        evidence about the sensor, not again about the pose."""
        key = (contact_reads, free_reads)
        tables = self._tables.get(key)
        if tables is None:
            if_contact = self._log_truth + contact_reads * self._log_agree + free_reads * self._log_flip
            if_free = self._log_not + contact_reads * self._log_flip + free_reads * self._log_agree
            log_likelihood = np.logaddexp(if_contact, if_free)
            tables = self._tables[key] = (log_likelihood, np.exp(if_contact - log_likelihood))
        return tables

    def _add_change(self, log: np.ndarray, row: int, change: np.ndarray) -> None:
        """log += change[count of each hypothesis at `row`], up to a constant common to all."""
        if len(self.planes) == 1:  # binary maps: one masked add of the difference
            bits = np.unpackbits(self.planes[0, row], count=self.num_hypotheses, bitorder="little")
            np.add(log, change[1] - change[0], out=log, where=bits.view(bool))
        else:
            log += change[self.cell_counts(row)]

    # ------------------------------------------------------------------ grids as evidence
    def _grid_log_likelihood(self, grid: np.ndarray) -> np.ndarray:
        return self._grid_evidence(grid)[0]

    def _grid_evidence(self, grid: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(log-likelihood, rows read contact, rows read free) of a grid, each revealed cell one reading."""
        flat = np.asarray(grid).reshape(-1)
        rows = self.cell_row
        contact = rows[(flat == CONTACT) & (rows >= 0)]
        free = rows[((flat == FREE) | (flat == CURRENT)) & (rows >= 0)]
        log = np.zeros(self.num_hypotheses)
        if_contact, if_free = self._cell_tables(1, 0)[0], self._cell_tables(0, 1)[0]
        for row in contact.tolist():
            self._add_change(log, row, if_contact)
        for row in free.tolist():
            self._add_change(log, row, if_free)
        return log, contact, free

    def predict_proba(self, grids: np.ndarray) -> np.ndarray:
        batch = grid_batch_view(grids)
        out = np.empty((len(batch), self.num_classes))
        for i, grid in enumerate(batch):
            out[i] = self._marginal(self._grid_log_likelihood(grid))
        return out

    # ------------------------------------------------------------------ followed slots
    def _ensure(self, slot: int) -> None:
        if slot >= len(self._log):
            grown = np.zeros((slot + 1, self.num_hypotheses))
            grown[:len(self._log)] = self._log
            self._log = grown
            reads = np.zeros((slot + 1, *self._reads.shape[1:]), dtype=self._reads.dtype)
            reads[:len(self._reads)] = self._reads
            self._reads = reads

    def start_episode(self, slot: int, grid: np.ndarray) -> None:
        """Slot `slot` began an episode whose grid (after the start-on-border walk) is `grid`.

        Every revealed cell of that walk was read exactly once (its cells are distinct; the
        start cell, never read, is free under every hypothesis), so the grid is its readings."""
        slot = int(slot)
        self._ensure(slot)
        self._log[slot], contact, free = self._grid_evidence(grid)
        self._reads[slot] = 0
        self._reads[slot, contact, 0] = 1
        self._reads[slot, free, 1] = 1
        self._posterior.pop(slot, None)
        self._refined.pop(slot, None)
        self._refiners.pop(slot, None)

    def observe_readings(self, slots: np.ndarray, cells: np.ndarray, readings: np.ndarray) -> None:
        """One reading per row: slot `slots[i]` read cell `cells[i]` (flat) as `readings[i]` (contact).

        One vector add per reading: the change of the cell's log-likelihood, looked up by each
        hypothesis's count there (for binary maps, one masked add)."""
        rows = self.cell_row[np.asarray(cells, dtype=np.int64)]
        for slot, row, contact in zip(np.asarray(slots).tolist(), rows.tolist(), np.asarray(readings).tolist()):
            if row < 0:
                continue  # the same under every hypothesis
            self._ensure(slot)
            reads = self._reads[slot, row]
            before = self._cell_tables(int(reads[0]), int(reads[1]))[0]
            reads[0 if contact else 1] += 1
            after = self._cell_tables(int(reads[0]), int(reads[1]))[0]
            self._add_change(self._log[slot], row, after - before)
            self._posterior.pop(slot, None)
            self._refined.pop(slot, None)

    def support(self, slot: int) -> tuple[np.ndarray, np.ndarray]:
        """(hypotheses, normalised weights) of a followed slot: those within `LOG_CUT` nats of the
        most probable, which hold all of its posterior but about 1e-12."""
        slot = int(slot)
        cached = self._posterior.get(slot)
        if cached is None:
            log = self._log[slot]
            top = log.max()
            kept = np.flatnonzero(log >= top - self.LOG_CUT)
            weights = np.exp(log[kept] - top)
            cached = self._posterior[slot] = (kept, weights / weights.sum())
        return cached

    def posterior(self, slot: int) -> np.ndarray:
        """(hypotheses,) normalised posterior of a followed slot."""
        kept, weights = self.support(slot)
        out = np.zeros(self.num_hypotheses)
        out[kept] = weights
        return out

    def _marginal(self, log: np.ndarray) -> np.ndarray:
        top = log.max()
        kept = np.flatnonzero(log >= top - self.LOG_CUT)
        mass = np.bincount(self.labels[kept], np.exp(log[kept] - top), minlength=self.num_classes)
        return mass / mass.sum()

    def episode_proba(self, slots: np.ndarray) -> np.ndarray:
        """(len(slots), num_classes) object posterior of each followed slot: on the grid, or, where
        that exceeds `refine_above`, refined on continuous poses (`refine`)."""
        out = []
        for slot in np.asarray(slots).reshape(-1).tolist():
            kept, weights = self.support(slot)
            proba = np.bincount(self.labels[kept], weights, minlength=self.num_classes)
            if proba.max() > self.refine_above:
                proba = self.refine(slot).proba
            out.append(proba)
        return np.stack(out)

    def refine(self, slot: int) -> Refinement:
        """The object posterior of a followed slot on continuous poses, near the grid's survivors.

        The grid's share maps cannot tell a region of consistent poses far smaller than a
        hypothesis's cell from none, and their cells' independence counts one outline several
        times: the grid's posterior is over-confident (docs/results.md). Here each object within
        `REFINE_CUT` nats of the best keeps the cells of its `refine_cells` most probable
        hypotheses, and its evidence is the integral over them of the exact likelihood of the
        slot's readings, each read cell's truth given by PyBullet's measured contact curve
        (`contact_probability`, floored by `refine_mismatch`), estimated by the slot's
        `PoseRefinement`: built with `refine_rounds` rounds at the episode's first refinement, then
        told each later reading and cut `refine_update_rounds` rounds more, and built again past
        `refine_max_leaves` leaves. The prior is uniform and every cell has the same volume, so the
        posterior is the evidences normalised. Cached until the slot's next reading."""
        slot = int(slot)
        cached = self._refined.get(slot)
        if cached is not None:
            return cached
        reads = self._reads[slot]
        refinement = self._refiners.get(slot)
        fresh = refinement is None
        rounds = self.refine_update_rounds
        if fresh:
            # Seeded by the readings when it begins, so that one slot's history always gives the
            # same refinement.
            read_now = np.flatnonzero(reads.sum(axis=1))
            rng = np.random.default_rng(zlib.crc32(read_now.tobytes() + reads[read_now].tobytes()))
            refinement = self._refiners[slot] = PoseRefinement(self.object_set.polygons, self.world, self._radius,
                                                               self.refine_mismatch, rng)
            rounds = self.refine_rounds
        # The read cells in the order first read: those the refinement knows, then the new ones.
        read_now = reads.sum(axis=1) > 0
        known = np.zeros(len(reads), dtype=bool)
        known[refinement.rows] = True
        rows = np.concatenate([refinement.rows, np.flatnonzero(read_now & ~known)])
        refinement.rows = rows
        contact, free = reads[rows, 0].astype(np.float64), reads[rows, 1].astype(np.float64)
        # Log-likelihood of each read cell's readings if it truly is in contact, or free.
        refinement.read(self._cell_points[self.cells[rows]],
                        contact * self._log_agree + free * self._log_flip,
                        contact * self._log_flip + free * self._log_agree)
        log = self._log[slot]
        top = log.max()
        low, high = self.world.yaw_range_deg
        widths = np.array([(high - low) / self.grid.yaws, *(2 * [self.world.translate_range / self.grid.shifts])])
        poses = self._poses
        labels, chosen = [], []
        for label in range(self.num_classes):
            block = log[label * self.poses_per_object:(label + 1) * self.poses_per_object]
            if block.max() < top - self.REFINE_CUT:
                continue
            take = min(self.refine_cells, len(block))
            chosen.append(np.argpartition(-block, take - 1)[:take])
            labels.append(np.full(take, label))
        chosen, labels = np.concatenate(chosen), np.concatenate(labels)
        refinement.add_boxes(labels, chosen, poses[chosen], np.repeat(widths[None], len(chosen), axis=0))
        refinement.split(rounds, self.refine_splits)
        if len(refinement.labels) > self.refine_max_leaves and not fresh:
            # A long episode whose posterior stays broad (a random walk) grows leaves each reading,
            # and every reading costs time in proportion: start again from the grid's cells.
            del self._refiners[slot]
            return self.refine(slot)
        evidence = refinement.evidence()
        proba = np.exp(evidence - evidence.max())
        result = self._refined[slot] = Refinement(proba / proba.sum(), refinement.leaves())
        return result

    # ------------------------------------------------------------------ pose
    # The pose estimate is the posterior mean over the hypotheses whose yaw lies within this of
    # the most probable hypothesis's (yaw differences taken the short way round): finer than the
    # grid's steps where the posterior spreads over neighbouring hypotheses, and not pulled
    # between the modes of a posterior that is still unsure of the yaw.
    POSE_WINDOW_DEG = 15.0

    def estimate_pose(self, judged, label: int | None = None) -> PoseEstimate:
        """The pose of object `label` (default: the most probable object), in the env's convention.

        `judged` is a followed slot (an int: its posterior) or one grid without the marker (each
        revealed cell one reading, as `predict_proba`). Conditioned on the object, the estimate is
        the posterior mean of the yaw (as an offset from the most probable hypothesis's yaw, wrapped
        to [-180, 180) when the prior covers the whole circle) and of the shift, over the hypotheses
        within `POSE_WINDOW_DEG` of that yaw. Hypotheses are already in the env's convention: the
        object frame turned by yaw and put at object_center + shift (see `contact_map`).

        For a followed slot the mean is taken over the refinement's leaves (`refine`), when it
        kept the object: their poses are drawn where the readings are explained, far finer than
        the hypotheses."""
        if isinstance(judged, (int, np.integer)):
            if self.refine_above < 1.0:
                found = self._refined_pose(int(judged), label)
                if found is not None:
                    return found
            log = self._log[int(judged)]
        else:
            log = self._grid_log_likelihood(judged)
        shape = (self.num_classes, self.grid.yaws, self.grid.shifts, self.grid.shifts)
        if label is None:
            label = int(np.argmax(self._marginal(log)))
        label = int(label)
        if not 0 <= label < self.num_classes:
            raise ValueError(f"label {label} outside 0..{self.num_classes - 1}")
        return self._local_mean_pose(self._poses, log.reshape(shape)[label].ravel())

    def _local_mean_pose(self, poses: np.ndarray, log_mass: np.ndarray) -> PoseEstimate:
        """The mean of (n, 3) `poses` (yaw degrees, x and y shift) weighed by exp(`log_mass`), over
        those whose yaw lies within `POSE_WINDOW_DEG` of the heaviest one's (the short way round
        when the prior covers the whole circle); the yaw as an offset from the heaviest's."""
        weights = np.exp(log_mass - log_mass.max())
        best_yaw = poses[int(np.argmax(log_mass)), 0]
        offsets = poses[:, 0] - best_yaw
        low, high = self.world.yaw_range_deg
        if high - low >= 360.0 - 1e-9:
            offsets = (offsets + 180.0) % 360.0 - 180.0
        weights = weights * (np.abs(offsets) <= self.POSE_WINDOW_DEG + 1e-9)
        total = weights.sum()
        return PoseEstimate(float(best_yaw + (weights * offsets).sum() / total),
                            float((weights * poses[:, 1]).sum() / total), float((weights * poses[:, 2]).sum() / total))

    def _refined_pose(self, slot: int, label: int | None) -> PoseEstimate | None:
        """The posterior mean pose of object `label` over the slot's refinement's leaves, or None
        when the refinement left the object out."""
        refinement = self.refine(slot)
        if label is None:
            label = int(np.argmax(refinement.proba))
        leaves = refinement.leaves[refinement.leaves[:, 0] == int(label)]
        if len(leaves) == 0:
            return None
        return self._local_mean_pose(leaves[:, 1:4], leaves[:, 4] + leaves[:, 5])

    # ------------------------------------------------------------------ for the explorer
    def explorer_support(self, slot: int) -> tuple[np.ndarray, np.ndarray]:
        """The support the explorer weighs readings by: `support`, with each object's hypotheses
        scaled so that the object marginal is the refinement's, where the slot has one for its
        current readings. Otherwise, when the grid is sure and the refinement is not, the
        explorer would see nothing left to learn and wander (episodes of 800 to 2,000 moves)."""
        kept, weights = self.support(slot)
        refinement = self._refined.get(int(slot))
        if refinement is None:
            return kept, weights
        labels = self.labels[kept]
        grid = np.bincount(labels, weights, minlength=self.num_classes)
        with np.errstate(divide="ignore", invalid="ignore"):
            scale = np.where(grid > 0, refinement.proba / grid, 0.0)
        scaled = weights * scale[labels]
        return kept, scaled / scaled.sum()

    def reading_information(self, slot: int, cells: np.ndarray) -> np.ndarray:
        """Expected reduction of the object entropy (nats) from one reading at each flat cell.

        The mutual information between the object and the reading, under the slot's posterior and
        the sensor model; 0 for cells that say the same under every hypothesis."""
        cells = np.asarray(cells, dtype=np.int64).reshape(-1)
        rows = self.cell_row[cells]
        gains = np.zeros(len(cells))
        known = rows >= 0
        if not known.any():
            return gains
        kept, weights = self.explorer_support(slot)
        labels = self.labels[kept]
        object_mass = np.bincount(labels, weights, minlength=self.num_classes)
        touching = np.empty((int(known.sum()), self.num_classes))
        for i, row in enumerate(rows[known].tolist()):
            reads = self._reads[int(slot), row] if int(slot) < len(self._reads) else (0, 0)
            truly_contact = self._cell_tables(int(reads[0]), int(reads[1]))[1]
            share = truly_contact[self.cell_counts(row, kept)]
            touching[i] = np.bincount(labels, share * weights, minlength=self.num_classes)
        gains[known] = self._information(object_mass, touching)
        return gains

    def _information(self, object_mass: np.ndarray, touching: np.ndarray) -> np.ndarray:
        """I(object; reading) per cell, from each object's mass and its mass-weighted probability
        that the cell is truly in contact, (objects,) and (cells, objects)."""
        p = self.sensor_noise
        p_contact = p * object_mass + (1.0 - 2.0 * p) * touching  # joint P(reading contact, object)
        p_free = object_mass - p_contact
        expected = (p_contact.sum(axis=1) * _object_entropy(p_contact)
                    + p_free.sum(axis=1) * _object_entropy(p_free))
        return _object_entropy(object_mass[None, :])[0] - expected

    def informative_cells(self, slot: int, min_gain: float, max_hypotheses: int = 256) -> tuple[np.ndarray, np.ndarray]:
        """(flat cells, gains) of every cell not yet read whose reading is worth more than `min_gain` nats.

        Computed over the most probable hypotheses only (at most `max_hypotheses`, fewer when
        fewer hold all but 1e-6 of the mass), in float32: the explorer uses it to choose where to
        head, not to judge, and it must stay within a step's few milliseconds."""
        support, weights = self.explorer_support(slot)
        if max_hypotheses < len(weights):
            candidates = np.argpartition(-weights, max_hypotheses)[:max_hypotheses]
        else:
            candidates = np.arange(len(weights))
        order = candidates[np.argsort(-weights[candidates])]
        held = int(np.searchsorted(np.cumsum(weights[order]), 1.0 - 1e-6)) + 1
        kept = np.sort(order[:held])  # positions in the support, so hypotheses in increasing order
        labels = self.labels[support[kept]]
        # Kept is sorted, so each object's hypotheses are one run: sum the runs. (No BLAS: its
        # threads fight the evaluation's processes for the cores and make this 30 times slower.)
        present, starts = np.unique(labels, return_index=True)
        kept_weights = weights[kept].astype(np.float32)
        truth = self._cell_tables(0, 0)[1].astype(np.float32)  # P(truly contact) of an unread cell, by count
        weighted = truth[self.hypothesis_counts(support[kept])] * kept_weights[:, None]
        touching = np.zeros((len(self.cells), self.num_classes))
        touching[:, present] = np.add.reduceat(weighted, starts, axis=0).T  # (cells, objects)
        object_mass = np.zeros(self.num_classes)
        object_mass[present] = np.add.reduceat(kept_weights.astype(np.float64), starts)
        gains = self._information(object_mass, touching)
        unread = self._reads[int(slot)].sum(axis=1) == 0
        chosen = np.flatnonzero((gains > min_gain) & unread)
        return self.cells[chosen], gains[chosen]


# ----------------------------------------------------------------------------- agreement with PyBullet
def measure_agreement(objects="reference", poses: int = 20, seed: int = 0, yaws: int | None = None,
                      shifts: int | None = None) -> dict:
    """How the geometric maps agree with PyBullet's true contact, on random poses of the prior.

    For each pose: the map at the exact pose, and the map of the nearest hypothesis on the grid,
    both against `FingerWorld.contact_map` (every cell's PyBullet query). Returns cell counts:
    disagreements over all cells and over cells in contact in either map (the object's cells).
    """
    # PyBullet and the object meshes: this diagnostic's alone (see load_maps).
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
    # PyBullet and the object meshes: this diagnostic's alone (see load_maps).
    from common.sim.env import sample_pose
    from common.sim.objects import load_object_set
    from common.sim.world import FingerWorld, contact_radius

    world = WorldConfig()
    object_set = load_object_set(objects) if isinstance(objects, str) else objects
    radius = contact_radius(world)
    if edges_mm is None:
        edges_mm = tuple(np.append(np.array(CONTACT_CURVE_MM) - 0.025, CONTACT_CURVE_MM[-1] + 0.025))
    edges = np.asarray(edges_mm) / 1000.0
    cells = _cell_centres(world).reshape(-1, 2)
    finger_world = FingerWorld(object_set, world)
    rng = np.random.default_rng(seed)
    offsets, touched = [], []
    try:
        for _ in range(poses):
            pose = sample_pose(rng, object_set.num_classes, world)
            local = _to_object_frame(cells, np.array([pose.x, pose.y]), math.radians(pose.yaw_deg))
            polygon = object_set.polygons[pose.label]
            inside, _ = _inside_and_distance(local, polygon)
            offset = _contact_offset(local, polygon, radius)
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
