"""2D polygon geometry for the objects: outlines checked and made counter-clockwise, signed areas,
rotational symmetry, and the exact convex decomposition that PyBullet's collision shapes need.

PyBullet collides against the convex hull of every mesh it loads, so a concave mesh would make
the finger touch air inside the hull. The authors used an approximate VHACD decomposition; an
exact one (`convex_decomposition`) keeps the contact test and the 2D geometry (ICP models, tests)
in agreement.
"""

from __future__ import annotations

import math

import mapbox_earcut
import numpy as np
import shapely
from shapely.geometry import Polygon


class ObjectSetError(ValueError):
    """A bad object-set spec, unreadable reference files, or geometry that cannot be used."""


def signed_area(coords: np.ndarray) -> float:
    """The outline's area, positive when it runs counter-clockwise (m^2 for metres)."""
    x, y = coords[:, 0], coords[:, 1]
    return 0.5 * float(np.dot(x, np.roll(y, -1)) - np.dot(np.roll(x, -1), y))


def as_polygon_array(coords: object, what: str) -> np.ndarray:
    """Validate one outline and return it as a read-only CCW (V, 2) float64 array."""
    try:
        array = np.array(coords, dtype=np.float64)
    except (TypeError, ValueError) as error:
        raise ObjectSetError(f"{what}: not an array of 2D points ({error})") from error
    if array.ndim != 2 or array.shape[1] != 2:
        raise ObjectSetError(f"{what}: expected shape (V, 2), got {array.shape}")
    if len(array) > 1 and np.array_equal(array[0], array[-1]):
        array = array[:-1]  # a closed ring repeats its first point; the outline does not
    if len(array) < 3:
        raise ObjectSetError(f"{what}: a polygon needs at least 3 vertices, got {len(array)}")
    if not np.all(np.isfinite(array)):
        raise ObjectSetError(f"{what}: coordinates must be finite")
    polygon = Polygon(array)
    if not polygon.is_valid or not polygon.exterior.is_simple or polygon.area <= 0:
        raise ObjectSetError(f"{what}: not a simple polygon ({shapely.is_valid_reason(polygon)})")
    if signed_area(array) < 0:
        array = array[::-1].copy()
    array.setflags(write=False)
    return array


# A polygon has rotational symmetry of order k when turning it by 360/k degrees about its centroid
# maps its outline onto itself to within SYMMETRY_TOLERANCE (Hausdorff distance between the
# outlines): a fifth of a 5 mm cell, far below what the grid can tell. A circle-like outline fits
# every turn; orders stop at MAX_SYMMETRY_ORDER (10 degrees), beyond which a yaw means little.
SYMMETRY_TOLERANCE = 0.001
MAX_SYMMETRY_ORDER = 36


def symmetry_order(coords: np.ndarray, tolerance: float = SYMMETRY_TOLERANCE,
                   max_order: int = MAX_SYMMETRY_ORDER) -> int:
    """The largest k <= `max_order` such that turning the outline by 360/k degrees about its
    centroid maps it onto itself within `tolerance` metres; 1 for an asymmetric polygon.

    The smallest such turn is the polygon's symmetry angle; yaws that differ by a multiple of it
    place the object identically (`common.sim.pose`). Only a rotation about the centroid can map
    a polygon onto itself, so no other centre needs trying. Orders are tried largest first, so a
    square gives 4 (not 2) and a regular hexagon 6."""
    polygon = Polygon(np.asarray(coords, dtype=np.float64))
    centre = np.asarray(polygon.centroid.coords[0])
    ring = np.asarray(polygon.exterior.coords) - centre
    outline = shapely.linearrings(ring)
    for k in range(int(max_order), 1, -1):
        a = 2.0 * math.pi / k
        turned = ring @ np.array([[math.cos(a), math.sin(a)], [-math.sin(a), math.cos(a)]])
        # Densified: the farthest point of one outline from the other may lie inside an edge.
        if shapely.hausdorff_distance(outline, shapely.linearrings(turned), densify=0.05) <= tolerance:
            return k
    return 1


def symmetry_centre(coords: np.ndarray) -> np.ndarray:
    """(2,) the centroid of the polygon, in its object frame: the centre of any rotational symmetry."""
    return np.asarray(Polygon(np.asarray(coords, dtype=np.float64)).centroid.coords[0], dtype=np.float64)


def convex_decomposition(coords: np.ndarray) -> list[np.ndarray]:
    """Split a simple polygon into convex CCW pieces whose union is exactly the polygon.

    Ear-clipping (mapbox_earcut) triangulates it, then Hertel-Mehlhorn merging drops every
    diagonal whose removal leaves a convex piece: the pieces tile the polygon exactly, and
    fewer of them means fewer collision shapes for PyBullet to test against.
    """
    coords = as_polygon_array(coords, "polygon")
    flat = mapbox_earcut.triangulate_float64(
        np.array(coords, order="C"),  # a writable copy: the binding refuses read-only arrays
        np.array([len(coords)], dtype=np.uint32),
    )
    triangles = np.asarray(flat, dtype=np.int64).reshape(-1, 3)
    if len(triangles) != len(coords) - 2:
        raise ObjectSetError(f"triangulation gave {len(triangles)} triangles for {len(coords)} vertices")
    scale = float(np.ptp(coords, axis=0).max()) ** 2
    # A piece may keep a vertex on a straight line (cross product ~ 0): it is still convex.
    tolerance = 1e-12 * scale
    pieces: list[list[int]] = []
    for tri in triangles:
        tri = [int(i) for i in tri]
        area = signed_area(coords[tri])
        if abs(area) <= tolerance:
            continue  # a flat ear at a straight-through vertex covers nothing and cannot be extruded
        pieces.append(tri if area > 0 else tri[::-1])
    total = sum(signed_area(coords[p]) for p in pieces)
    if not math.isclose(total, signed_area(coords), rel_tol=1e-9):
        raise ObjectSetError("triangulation does not cover the polygon exactly")

    def is_convex(loop: list[int]) -> bool:
        p = coords[loop]
        d1 = np.roll(p, -1, axis=0) - p
        d2 = np.roll(p, -2, axis=0) - np.roll(p, -1, axis=0)
        return bool(np.all(d1[:, 0] * d2[:, 1] - d1[:, 1] * d2[:, 0] >= -tolerance))

    merged = True
    while merged:
        merged = False
        for i in range(len(pieces)):
            edges_i = {(pieces[i][k], pieces[i][(k + 1) % len(pieces[i])]) for k in range(len(pieces[i]))}
            for j in range(i + 1, len(pieces)):
                q = pieces[j]
                shared = [(q[(k + 1) % len(q)], q[k]) for k in range(len(q)) if (q[(k + 1) % len(q)], q[k]) in edges_i]
                if not shared:
                    continue
                a, b = shared[0]  # edge a->b in piece i, b->a in piece j
                p = pieces[i]
                pi = p.index(b)
                p_rot = p[pi:] + p[:pi]  # b ... a
                qi = q.index(a)
                q_rot = q[qi:] + q[:qi]  # a ... b
                candidate = p_rot + q_rot[1:-1]
                if is_convex(candidate):
                    pieces[i] = candidate
                    del pieces[j]
                    merged = True
                    break
            if merged:
                break
    return [coords[p].copy() for p in pieces]
