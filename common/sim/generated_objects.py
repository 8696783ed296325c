"""Generated object sets (``generated:SEED:N``): N random polygons by the paper's procedure, seeded,
each accepted only without `polygon_defects` and when no turn makes it a near-duplicate of one
already accepted (`rotational_iou`).
"""

from __future__ import annotations

import math

import numpy as np
import shapely
from shapely.geometry import Polygon

from common.sim.polygons import ObjectSetError, signed_area

# Acceptance thresholds for generated polygons, stated for the paper's 10 cm radius and scaled by
# max_radius / 0.10 so that other radii keep the same proportions. The paper's own 10 polygons
# pass all of them with room to spare (smallest area 0.0036 m^2, shortest edge 6.4 mm, smallest
# clearance 6.2 mm, sharpest angle 14 degrees, deepest notch 325 degrees).
MIN_AREA = 0.002  # m^2: a 4.5 cm square; smaller shapes cover too few 5 mm cells to tell apart
MIN_EDGE = 0.005  # m: one grid step; a shorter side cannot show up in the occupancy grid
MIN_CLEARANCE = 0.005  # m: shapely minimum_clearance; rejects necks and near-touching edges
MIN_ANGLE_DEG = 10.0  # sharper spikes are slivers narrower than a cell for most of their length
MAX_ANGLE_DEG = 350.0  # the same for notches, seen from outside
# Two polygons are near-duplicates when, centroids aligned, some rotation makes their
# intersection-over-union at least this. The world turns objects by any yaw and shifts them by up
# to 5 mm, so a shape that matches another after a turn is the same class to the finger.
DUPLICATE_IOU = 0.90
_MAX_ATTEMPTS_PER_POLYGON = 2000


def _interior_angles_deg(coords: np.ndarray) -> np.ndarray:
    """Interior angle at each vertex of a CCW polygon, in [0, 360) degrees."""
    to_prev = np.roll(coords, 1, axis=0) - coords
    to_next = np.roll(coords, -1, axis=0) - coords
    cross = to_next[:, 0] * to_prev[:, 1] - to_next[:, 1] * to_prev[:, 0]
    dot = np.sum(to_prev * to_next, axis=1)
    return np.degrees(np.arctan2(cross, dot)) % 360.0


def polygon_defects(coords: np.ndarray, max_radius: float = 0.10, max_sides: int = 8) -> list[str]:
    """Why a generated outline would be rejected; an empty list means it is acceptable.

    The thresholds are the module constants scaled by ``max_radius / 0.10``. The outline may be
    in either orientation.
    """
    coords = np.asarray(coords, dtype=np.float64)
    if coords.ndim != 2 or coords.shape[1] != 2 or len(coords) < 3:
        return [f"expected at least 3 points of shape (V, 2), got {coords.shape}"]
    if not np.all(np.isfinite(coords)):
        return ["coordinates must be finite"]
    scale = max_radius / 0.10
    defects: list[str] = []
    if len(coords) > max_sides:
        defects.append(f"{len(coords)} sides, more than {max_sides}")
    radius = float(np.max(np.linalg.norm(coords, axis=1)))
    if radius > max_radius * (1 + 1e-12):
        defects.append(f"a vertex lies {radius:.4f} m from the origin, beyond {max_radius} m")
    polygon = Polygon(coords)
    if not polygon.is_valid or not polygon.exterior.is_simple:
        defects.append(f"not simple: {shapely.is_valid_reason(polygon)}")
        return defects  # the measures below are meaningless on a self-intersecting outline
    if polygon.area < MIN_AREA * scale**2:
        defects.append(f"area {polygon.area:.5f} m^2 below {MIN_AREA * scale**2:.5f}")
    edges = np.linalg.norm(np.roll(coords, -1, axis=0) - coords, axis=1)
    if edges.min() < MIN_EDGE * scale:
        defects.append(f"edge of {edges.min() * 1000:.2f} mm, shorter than {MIN_EDGE * scale * 1000:.2f} mm")
    if polygon.minimum_clearance < MIN_CLEARANCE * scale:
        defects.append(
            f"clearance {polygon.minimum_clearance * 1000:.2f} mm below {MIN_CLEARANCE * scale * 1000:.2f} mm"
        )
    ccw = coords if signed_area(coords) > 0 else coords[::-1]
    angles = _interior_angles_deg(ccw)
    if angles.min() < MIN_ANGLE_DEG:
        defects.append(f"interior angle {angles.min():.1f} deg, sharper than {MIN_ANGLE_DEG}")
    if angles.max() > MAX_ANGLE_DEG:
        defects.append(f"interior angle {angles.max():.1f} deg, a notch deeper than {MAX_ANGLE_DEG}")
    return defects


def _centred(polygon: Polygon) -> np.ndarray:
    coords = np.asarray(polygon.exterior.coords)[:-1]
    return coords - np.asarray(polygon.centroid.coords[0])


def rotational_iou(a: np.ndarray, b: np.ndarray) -> float:
    """The best intersection-over-union of two outlines over rotations, centroids aligned.

    A 10 degree sweep finds the neighbourhood of the best turn and a 1 degree sweep around the
    two best coarse turns refines it: close enough to the true maximum to tell near-duplicates,
    and about a hundred times cheaper than a fine sweep over the whole circle.
    """
    pa, pb = Polygon(a), Polygon(b)
    union_bound = min(pa.area, pb.area) / max(pa.area, pb.area)  # IoU can never exceed this
    ca, cb = _centred(pa), _centred(pb)
    target = Polygon(cb)

    def iou_at(degrees: np.ndarray) -> np.ndarray:
        theta = np.radians(degrees)
        cos, sin = np.cos(theta)[:, None], np.sin(theta)[:, None]
        rotated = np.stack([cos * ca[:, 0] - sin * ca[:, 1], sin * ca[:, 0] + cos * ca[:, 1]], axis=-1)
        shapes = shapely.polygons(rotated)
        inter = shapely.area(shapely.intersection(shapes, target))
        return inter / (pa.area + pb.area - inter)

    coarse_angles = np.arange(0.0, 360.0, 10.0)
    coarse = iou_at(coarse_angles)
    best = float(coarse.max())
    if best < DUPLICATE_IOU - 0.2 or union_bound < DUPLICATE_IOU - 0.2:
        return best  # too far from a duplicate for refinement to matter
    for start in coarse_angles[np.argsort(coarse)[-2:]]:
        best = max(best, float(iou_at(start + np.arange(-5.0, 5.5, 1.0)).max()))
    return best


def _is_near_duplicate(candidate: np.ndarray, accepted: list[np.ndarray]) -> bool:
    area = Polygon(candidate).area
    for other in accepted:
        other_area = Polygon(other).area
        if min(area, other_area) / max(area, other_area) < DUPLICATE_IOU:
            continue  # the area ratio bounds the IoU from above, so no turn can make them alike
        if rotational_iou(candidate, other) >= DUPLICATE_IOU:
            return True
    return False


def _check_int(value: object, name: str, minimum: int) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
        raise ObjectSetError(f"{name} must be an integer, got {value!r}")
    if value < minimum:
        raise ObjectSetError(f"{name} must be at least {minimum}, got {value}")
    return int(value)


def generate_polygons(seed: int, count: int, max_radius: float = 0.10, max_sides: int = 8) -> list[np.ndarray]:
    """``count`` distinct random polygons by the paper's procedure, the same for the same seed.

    Walk once around the circle from a random start in random angular steps (exponential draws
    scaled to close the circle, which spreads the vertices like uniform points on the circle),
    putting one vertex at each step at a radius uniform in [0, max_radius). Each polygon has
    ``max_sides`` vertices, like every one of the paper's 10 (so at most ``max_sides`` sides).
    Outlines with `polygon_defects` or that are near-duplicates of one already accepted are
    redrawn. Polygons are drawn one after another from one stream, so the first k polygons of
    a seed do not depend on ``count``.
    """
    seed = _check_int(seed, "seed", 0)
    count = _check_int(count, "count", 1)
    max_sides = _check_int(max_sides, "max_sides", 3)
    if not (isinstance(max_radius, (int, float)) and math.isfinite(max_radius) and max_radius > 0):
        raise ObjectSetError(f"max_radius must be a positive number of metres, got {max_radius!r}")
    rng = np.random.default_rng(seed)
    accepted: list[np.ndarray] = []
    attempts = 0
    while len(accepted) < count:
        attempts += 1
        if attempts > _MAX_ATTEMPTS_PER_POLYGON * count:
            raise ObjectSetError(
                f"could only generate {len(accepted)} of {count} distinct polygons in {attempts - 1} "
                f"draws (max_radius={max_radius}, max_sides={max_sides}); ask for fewer"
            )
        steps = rng.exponential(size=max_sides)
        steps *= 2 * math.pi / steps.sum()
        angles = rng.uniform(0.0, 2 * math.pi) + np.concatenate([[0.0], np.cumsum(steps[:-1])])
        radii = rng.uniform(0.0, max_radius, size=max_sides)
        coords = np.stack([radii * np.cos(angles), radii * np.sin(angles)], axis=1)
        if polygon_defects(coords, max_radius, max_sides):
            continue
        if _is_near_duplicate(coords, accepted):
            continue
        if signed_area(coords) < 0:
            coords = coords[::-1].copy()
        accepted.append(coords)
    return accepted
