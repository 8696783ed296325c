"""The model ICP aligns a contact cloud to: each object's outline curve and its table of tangent lines.

* The model. The authors' model of an object is the cloud of outline pixels of the object
  rasterised once at yaw 0, so the observed cloud (on a lattice turned by the unknown yaw) is
  matched to a differently sampled lattice and the error floor is set by two quantisations. Here
  the model is a curve: where the centres of outline contact cells lie. The finger touches the
  extruded polygon P exactly when its axis is within r = `contact_radius(world)` of P, so a
  contact cell's centre lies in D = P dilated by r (holes of D are out of the finger's reach and
  dropped). A contact cell the finger can feel has a free 4-neighbour, 5 mm away along a grid
  axis, outside D. Along an edge of D whose normal makes an angle phi with a grid axis, that
  holds exactly for the cells at depth d < s * m below the edge (s the cell size,
  m = max(|cos phi|, |sin phi|) in [0.71, 1]), and on a lattice in general position the depths of
  those cells are spread evenly over [0, s * m). Weighting by how many such cells an edge has per
  unit length (proportional to m), the mean depth over all edge directions is
  (s / 2) E[m^2] / E[m] = 0.45 s (2.27 mm for 5 mm cells). The model curve is therefore the
  boundary of D eroded by `inset` = 0.45 s, that is the boundary D would have were the finger's
  reach 2.27 mm shorter, with its concave corners rounded as erosion rounds them. A complete
  outline of the true object, perfectly aligned, then has a mean error of about s * m / 4, near
  1.1 mm, well under the 2.5 mm threshold; matching the boundary of D itself would give about
  2.3 mm, at the threshold.
* Nearest points come from a lookup table: each object's plane around its model is rasterised
  once (1 mm cells by default) and every cell stores the tangent line of the curve at the curve
  point nearest to the cell's centre (unit normal n and offset n . f). A point's distance is
  |n . x - offset| with the line of its cell. Within a cell the foot point moves mostly along the
  tangent, which does not change the line, so the error of the lookup is curvature times the
  squared offset, under 0.1 mm where the curve is most curved. Points beyond the table use the
  line of the nearest border cell, which still grows with their distance.

`common.agents.icp` aligns clouds to these tables and decides from the errors.
"""

from __future__ import annotations

import math

import numpy as np
from scipy.ndimage import distance_transform_edt
from scipy.spatial import cKDTree
from shapely.geometry import MultiPolygon, Polygon

# Mean depth of the outline cells' centres below the boundary of the finger-reach region, in
# cells: (1/2) E[m^2] / E[m] with m = max(|cos phi|, |sin phi|) and phi uniform; see the module
# docstring. E[m^2] = 1/2 + 1/pi, E[m] = 2 sqrt(2) / pi.
OUTLINE_DEPTH_CELLS = 0.5 * (0.5 + 1.0 / math.pi) / (2.0 * math.sqrt(2.0) / math.pi)


def _exterior_rings(geometry) -> list[np.ndarray]:
    """The exterior rings of a (Multi)Polygon, as (V, 2) arrays with the first vertex repeated."""
    if geometry.is_empty:
        return []
    parts = geometry.geoms if isinstance(geometry, MultiPolygon) else [geometry]
    return [np.asarray(part.exterior.coords, dtype=np.float64) for part in parts if not part.is_empty]


def model_curve(polygon: np.ndarray, reach: float, inset: float, quad_segs: int = 32) -> list[np.ndarray]:
    """The rings on which outline contact-cell centres lie, in the object frame.

    `polygon` (V, 2) object-frame vertices; `reach` the contact radius; `inset` how far inside the
    boundary of the reach region the curve sits (see the module docstring).
    """
    reach_region = Polygon(polygon).buffer(reach, quad_segs=quad_segs)
    # Holes of the reach region are pockets the finger cannot enter from outside: drop them.
    outer = [Polygon(ring) for ring in _exterior_rings(reach_region)]
    region = outer[0] if len(outer) == 1 else MultiPolygon(outer)
    if inset > 0:
        eroded = region.buffer(-inset, quad_segs=quad_segs)
        if not eroded.is_empty:
            region = eroded
    return _exterior_rings(region)


# Line tables are pure functions of (polygon, reach, inset, resolution, margin); building one takes
# tens of milliseconds, so they are kept for the life of the process.
_TABLE_CACHE: dict[tuple, tuple[np.ndarray, np.ndarray, tuple[int, int]]] = {}


def line_table(polygon: np.ndarray, reach: float, inset: float, resolution: float, margin: float):
    """The tangent lines around `polygon`'s model curve (`_rasterise`), built once per process."""
    key = (polygon.tobytes(), polygon.shape, reach, inset, resolution, margin)
    entry = _TABLE_CACHE.get(key)
    if entry is None:
        entry = _rasterise(model_curve(polygon, reach, inset), resolution, margin)
        _TABLE_CACHE[key] = entry
    return entry


def _rasterise(rings: list[np.ndarray], resolution: float, margin: float, band: float = 6.0):
    """A raster of tangent lines around the curve `rings`: (cells, 3) float32 rows
    (n_x, n_y, n . f), the centre of cell (0, 0), and the raster's shape (cells along x, y).

    f is the curve point nearest to the cell's centre and n the curve's normal there. Within
    `band` cells of the curve the nearest point is exact to a tenth of a cell (a k-d tree over
    dense samples of the curve); further out it comes from a Euclidean distance transform, good to
    about a cell, which there only tilts the line by a few degrees.
    """
    samples, normals = [], []
    for ring in rings:
        starts, ends = ring[:-1], ring[1:]
        vectors = ends - starts
        lengths = np.hypot(vectors[:, 0], vectors[:, 1])
        keep = lengths > 1e-12
        starts, vectors, lengths = starts[keep], vectors[keep], lengths[keep]
        counts = np.maximum(1, np.ceil(lengths / (resolution / 10.0)).astype(np.int64))
        seg = np.repeat(np.arange(len(starts)), counts)
        within = (np.arange(len(seg)) - np.repeat(np.cumsum(counts) - counts, counts)) / np.repeat(counts, counts)
        samples.append(starts[seg] + vectors[seg] * within[:, None])
        unit = vectors / lengths[:, None]
        normals.append(np.stack([unit[seg, 1], -unit[seg, 0]], axis=1))
    samples_all = np.concatenate(samples)
    normals_all = np.concatenate(normals)
    low = samples_all.min(axis=0) - margin
    high = samples_all.max(axis=0) + margin
    shape = (np.ceil((high - low) / resolution).astype(np.int64) + 1).tolist()
    # Cells holding a sample, and one sample of each.
    cell = np.rint((samples_all - low) / resolution).astype(np.int64)
    owner = np.full(shape, -1, dtype=np.int64)
    owner[cell[:, 0], cell[:, 1]] = np.arange(len(samples_all))
    cell_distance, (near_i, near_j) = distance_transform_edt(owner < 0, return_indices=True)
    nearest = owner[near_i, near_j].ravel()
    xs = low[0] + resolution * np.arange(shape[0])
    ys = low[1] + resolution * np.arange(shape[1])
    centres = np.stack(np.meshgrid(xs, ys, indexing="ij"), axis=-1).reshape(-1, 2)
    close = np.flatnonzero(cell_distance.ravel() <= band)
    nearest[close] = cKDTree(samples_all).query(centres[close])[1]
    foot = samples_all[nearest]
    away = centres - foot
    distance = np.hypot(away[:, 0], away[:, 1])
    # The normal of the tangent line at the foot point: along (centre - foot) off the curve, the
    # segment's normal on it.
    normal = np.where(
        (distance > resolution * 1e-3)[:, None],
        away / np.maximum(distance, 1e-300)[:, None],
        normals_all[nearest],
    )
    table = np.empty((len(centres), 3), dtype=np.float32)
    table[:, :2] = normal
    table[:, 2] = np.einsum("ij,ij->i", normal, foot)
    return table, low, (int(shape[0]), int(shape[1]))
