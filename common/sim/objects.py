"""The objects to recognise: 2D polygons, extruded, with exact convex collision geometry.

An object set is either ``reference`` (the paper's 10 polygons, recovered from the authors'
meshes) or ``generated:SEED:N`` (N polygons from the paper's procedure, seeded). Both become an
`ObjectSet`: polygons as (V, 2) float64 arrays, counter-clockwise, in metres, in the object frame
(the frame whose origin is where the object's base sits; the world places that frame).

For PyBullet each polygon is extruded and split into convex prisms whose union is exactly the
extrusion: PyBullet collides against the convex hull of every mesh it loads, so a concave mesh
would make the finger touch air inside the hull. The authors used an approximate VHACD
decomposition; an exact one keeps the contact test and the 2D geometry (ICP models, tests) in
agreement. Built meshes and URDFs are cached under ``<cache_dir>/objects/`` and
``<cache_dir>/finger/``, in directories named by a hash of their content, built in a temporary
directory and renamed into place so that concurrent builders never see half-written files.

PyBullet's URDF importer gives every mesh collision shape a fixed margin of 1 mm
(`PYBULLET_MESH_MARGIN`, not settable from a URDF), and queries treat each shape as grown by it:
`getClosestPoints` against these objects reports the distance to the exact prisms less 1 mm. The
files here keep the exact geometry (as the authors' did); code that must agree with PyBullet's
contact test adds the margin of each mesh body involved (object and finger alike).
"""

from __future__ import annotations

import functools
import hashlib
import json
import math
import os
import re
import shutil
import tempfile
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import mapbox_earcut
import numpy as np
import shapely
import trimesh
from shapely.geometry import Polygon

from common.config import default_cache_dir, default_reference_dir

DEFAULT_HEIGHT = 0.05
PYBULLET_MESH_MARGIN = 0.001  # gUrdfDefaultCollisionMargin in Bullet's URDF importer, metres
REFERENCE_COUNT = 10
# The authors' object frame. Their simulation (VHACD shapes), ICP templates and robot trials put
# the origin of objects 0, 4, 5, 6 and 8 4-13 mm away from where `objects/meshes` has it; placed
# at the same pose, those meshes lie about 1 cm from where the authors' objects lie, more than
# the +-5 mm pose shift (../shared/reference/README.md). Results are comparable only in this frame.
REFERENCE_MESHES = Path("objects") / "origin_shifted_meshes"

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

# Part of every cache key: bump when the files written for a set change in form, so that a new
# build never reuses files written by older code.
_BUILD_VERSION = "objects-v2"  # bump whenever what is written changes (v2: finger inertial origin at link origin)
_COMPLETE_MARKER = "manifest.json"

_GENERATED_SPEC = re.compile(r"^generated:(?P<seed>[^:]*):(?P<count>[^:]*)$")


class ObjectSetError(ValueError):
    """A bad object-set spec, unreadable reference files, or geometry that cannot be used."""


# --------------------------------------------------------------------------------------------
# Polygon geometry


def _signed_area(coords: np.ndarray) -> float:
    x, y = coords[:, 0], coords[:, 1]
    return 0.5 * float(np.dot(x, np.roll(y, -1)) - np.dot(np.roll(x, -1), y))


def _as_polygon_array(coords: object, what: str) -> np.ndarray:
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
    if _signed_area(array) < 0:
        array = array[::-1].copy()
    array.setflags(write=False)
    return array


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
    ccw = coords if _signed_area(coords) > 0 else coords[::-1]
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
        if _signed_area(coords) < 0:
            coords = coords[::-1].copy()
        accepted.append(coords)
    return accepted


def convex_decomposition(coords: np.ndarray) -> list[np.ndarray]:
    """Split a simple polygon into convex CCW pieces whose union is exactly the polygon.

    Ear-clipping (mapbox_earcut) triangulates it, then Hertel-Mehlhorn merging drops every
    diagonal whose removal leaves a convex piece: the pieces tile the polygon exactly, and
    fewer of them means fewer collision shapes for PyBullet to test against.
    """
    coords = _as_polygon_array(coords, "polygon")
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
        area = _signed_area(coords[tri])
        if abs(area) <= tolerance:
            continue  # a flat ear at a straight-through vertex covers nothing and cannot be extruded
        pieces.append(tri if area > 0 else tri[::-1])
    total = sum(_signed_area(coords[p]) for p in pieces)
    if not math.isclose(total, _signed_area(coords), rel_tol=1e-9):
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


# --------------------------------------------------------------------------------------------
# The set


@dataclass(frozen=True)
class ObjectSet:
    """The polygons of one object set; the class index of an object is its index here."""

    spec: str
    polygons: tuple[np.ndarray, ...]
    height: float = DEFAULT_HEIGHT

    def __post_init__(self) -> None:
        if not isinstance(self.spec, str) or not self.spec:
            raise ObjectSetError(f"spec must be a non-empty string, got {self.spec!r}")
        if not (isinstance(self.height, (int, float)) and math.isfinite(self.height) and self.height > 0):
            raise ObjectSetError(f"height must be a positive number of metres, got {self.height!r}")
        polygons = tuple(_as_polygon_array(p, f"{self.spec} polygon {i}") for i, p in enumerate(self.polygons))
        if len(polygons) < 2:
            raise ObjectSetError(f"{self.spec}: an object set needs at least 2 polygons, got {len(polygons)}")
        object.__setattr__(self, "polygons", polygons)
        object.__setattr__(self, "height", float(self.height))

    # Arrays have no single truth value, so equality and hashing go through the geometry.
    def __eq__(self, other: object) -> bool:
        if not isinstance(other, ObjectSet):
            return NotImplemented
        return (
            self.spec == other.spec
            and self.height == other.height
            and len(self.polygons) == len(other.polygons)
            and all(np.array_equal(a, b) for a, b in zip(self.polygons, other.polygons))
        )

    def __hash__(self) -> int:
        return hash((self.spec, self.height, self.fingerprint()))

    @property
    def num_classes(self) -> int:
        return len(self.polygons)

    def fingerprint(self) -> str:
        """16 hex digits of sha256 over the height and coordinates rounded to a micrometre.

        Rounding makes the fingerprint survive a round trip through text files; adding 0.0 turns
        -0.0 into 0.0 so that both print alike.
        """
        digest = hashlib.sha256(f"h={self.height:.6f}".encode())
        for polygon in self.polygons:
            rounded = np.round(polygon, 6) + 0.0
            digest.update(b"|" + ";".join(f"{x:.6f},{y:.6f}" for x, y in rounded).encode())
        return digest.hexdigest()[:16]

    @functools.cached_property
    def symmetry_orders(self) -> tuple[int, ...]:
        """Each polygon's rotational symmetry order (`symmetry_order`), computed once per set."""
        return tuple(symmetry_order(p) for p in self.polygons)

    @functools.cached_property
    def symmetry_centres(self) -> tuple[np.ndarray, ...]:
        """Each polygon's centroid in its object frame, about which its symmetry turns it."""
        return tuple(symmetry_centre(p) for p in self.polygons)

    def shapely_polygons(self) -> list[Polygon]:
        return [Polygon(p) for p in self.polygons]

    def cache_dir_name(self) -> str:
        """The set's directory under ``<cache_dir>/objects/``: readable key plus content hash."""
        key = re.sub(r"[^A-Za-z0-9._-]+", "_", self.spec).strip("_") or "set"
        digest = hashlib.sha256(f"{_BUILD_VERSION}|{self.fingerprint()}".encode()).hexdigest()[:16]
        return f"{key}-{digest}"

    def urdf_paths(self, cache_dir: Path | None = None) -> list[Path]:
        """One URDF per object, in class order; builds the set's files if they are missing."""
        root = _checked_cache_dir(cache_dir) / "objects" / self.cache_dir_name()
        _build_atomically(root, self._write_files)
        paths = [root / f"{i}.urdf" for i in range(self.num_classes)]
        missing = [p for p in paths if not p.is_file()]
        if missing:
            raise ObjectSetError(f"cache directory {root} is incomplete ({missing[0].name} missing); delete it to rebuild")
        return paths

    def _write_files(self, directory: Path) -> None:
        manifest = {
            "spec": self.spec,
            "fingerprint": self.fingerprint(),
            "height": self.height,
            "build_version": _BUILD_VERSION,
            "objects": [],
        }
        for index, coords in enumerate(self.polygons):
            visual = trimesh.creation.extrude_polygon(Polygon(coords), self.height)
            visual_name = f"{index}_visual.obj"
            visual.export(directory / visual_name, file_type="obj")
            part_names = []
            for k, piece in enumerate(convex_decomposition(coords)):
                prism = trimesh.creation.extrude_polygon(Polygon(piece), self.height)
                name = f"{index}_part{k}.obj"
                prism.export(directory / name, file_type="obj")
                part_names.append(name)
            (directory / f"{index}.urdf").write_text(_object_urdf(f"object_{index}", visual_name, part_names))
            manifest["objects"].append({"urdf": f"{index}.urdf", "parts": part_names, "polygon": coords.tolist()})
        # Written last: _build_atomically takes its presence to mean the build is complete.
        (directory / _COMPLETE_MARKER).write_text(json.dumps(manifest, indent=1))


def _object_urdf(name: str, visual: str, parts: list[str]) -> str:
    # Mass 0 makes the body static; the world also loads it with useFixedBase. Mesh paths are
    # relative so the directory can be renamed into place after it is written.
    collisions = "\n".join(
        f'    <collision>\n      <origin xyz="0 0 0" rpy="0 0 0"/>\n'
        f'      <geometry><mesh filename="{part}" scale="1 1 1"/></geometry>\n    </collision>'
        for part in parts
    )
    return f"""<?xml version="1.0"?>
<robot name="{name}">
  <link name="base">
    <inertial>
      <origin xyz="0 0 0" rpy="0 0 0"/>
      <mass value="0"/>
      <inertia ixx="0" ixy="0" ixz="0" iyy="0" iyz="0" izz="0"/>
    </inertial>
    <visual>
      <origin xyz="0 0 0" rpy="0 0 0"/>
      <geometry><mesh filename="{visual}" scale="1 1 1"/></geometry>
      <material name="grey"><color rgba="0.6 0.6 0.6 1"/></material>
    </visual>
{collisions}
  </link>
</robot>
"""


# --------------------------------------------------------------------------------------------
# Loading


def _read_reference_polygon(path: Path, height: float) -> np.ndarray:
    """The z=0 face's boundary loop of one of the authors' extruded meshes, CCW."""
    if not path.is_file():
        raise ObjectSetError(f"reference mesh {path} is missing; set objects.reference_dir or $TANDEM_REFERENCE")
    try:
        mesh = trimesh.load(path, force="mesh", process=False)
    except Exception as error:  # trimesh raises many types for unreadable files
        raise ObjectSetError(f"cannot read reference mesh {path}: {error}") from error
    vertices = np.asarray(mesh.vertices, dtype=np.float64)
    faces = np.asarray(mesh.faces, dtype=np.int64)
    if len(vertices) == 0 or len(faces) == 0:
        raise ObjectSetError(f"reference mesh {path} is empty")
    z = vertices[:, 2]
    tol = 1e-6
    on_bottom = np.abs(z) < tol
    if not np.all(on_bottom | (np.abs(z - height) < tol)):
        raise ObjectSetError(f"reference mesh {path} is not a polygon extruded from z=0 to z={height}")
    # The same corner may be written more than once; key vertices by rounded position.
    _, ids = np.unique(np.round(vertices[:, :2], 9), axis=0, return_inverse=True)
    ids = ids.reshape(-1)
    bottom = faces[np.all(on_bottom[faces], axis=1)]
    counts: dict[tuple[int, int], int] = {}
    for tri in ids[bottom]:
        for a, b in ((tri[0], tri[1]), (tri[1], tri[2]), (tri[2], tri[0])):
            key = (min(a, b), max(a, b))
            counts[key] = counts.get(key, 0) + 1
    boundary = [edge for edge, n in counts.items() if n == 1]
    neighbours: dict[int, list[int]] = {}
    for a, b in boundary:
        neighbours.setdefault(int(a), []).append(int(b))
        neighbours.setdefault(int(b), []).append(int(a))
    if not boundary or any(len(n) != 2 for n in neighbours.values()):
        raise ObjectSetError(f"reference mesh {path}: the z=0 face has no single boundary loop")
    loop = [int(boundary[0][0])]
    previous = None
    while True:
        current = loop[-1]
        following = [n for n in neighbours[current] if n != previous][0] if previous is not None else neighbours[current][0]
        if following == loop[0]:
            break
        previous = current
        loop.append(following)
    if len(loop) != len(boundary):
        raise ObjectSetError(f"reference mesh {path}: the z=0 face has holes or several pieces")
    xy = np.zeros((ids.max() + 1, 2))
    xy[ids] = vertices[:, :2]
    polygon = _as_polygon_array(xy[loop], f"reference mesh {path}")
    expected = abs(float(mesh.volume)) / height
    if not math.isclose(Polygon(polygon).area, expected, rel_tol=1e-6):
        raise ObjectSetError(
            f"reference mesh {path}: outline area {Polygon(polygon).area:.6f} m^2 does not match "
            f"volume / height = {expected:.6f} m^2"
        )
    return polygon


def load_object_set(spec: str, reference_dir: Path | None = None) -> ObjectSet:
    """``reference`` (the paper's 10 polygons) or ``generated:SEED:N`` (N >= 2, SEED >= 0)."""
    if not isinstance(spec, str):
        raise ObjectSetError(f"object set spec must be a string, got {spec!r}")
    text = spec.strip()
    if text == "reference":
        root = Path(reference_dir) if reference_dir is not None else default_reference_dir()
        meshes = root / REFERENCE_MESHES
        if not meshes.is_dir():
            raise ObjectSetError(
                f"reference meshes not found at {meshes}; set objects.reference_dir or $TANDEM_REFERENCE"
            )
        polygons = [_read_reference_polygon(meshes / f"{i}.obj", DEFAULT_HEIGHT) for i in range(REFERENCE_COUNT)]
        return ObjectSet("reference", tuple(polygons), DEFAULT_HEIGHT)
    match = _GENERATED_SPEC.match(text)
    if match is None:
        raise ObjectSetError(f"unknown object set {spec!r}; expected 'reference' or 'generated:SEED:N'")
    seed_text, count_text = match["seed"].strip(), match["count"].strip()
    if not seed_text.isdigit():
        raise ObjectSetError(f"object set {spec!r}: SEED must be a non-negative integer, got {seed_text!r}")
    if not count_text.isdigit():
        raise ObjectSetError(f"object set {spec!r}: N must be an integer, got {count_text!r}")
    seed, count = int(seed_text), int(count_text)
    if count < 2:
        raise ObjectSetError(f"object set {spec!r}: N must be at least 2 (recognition needs two classes), got {count}")
    # The canonical spec ("generated:7:3" for "generated:007:3") keys caches and checkpoints.
    return ObjectSet(f"generated:{seed}:{count}", tuple(generate_polygons(seed, count)), DEFAULT_HEIGHT)


# --------------------------------------------------------------------------------------------
# Cache


def _checked_cache_dir(cache_dir: Path | None) -> Path:
    root = Path(cache_dir) if cache_dir is not None else default_cache_dir()
    resolved = root.expanduser().resolve()
    reference = default_reference_dir().resolve()
    # ../shared is read-only and shared by every checkout: never build into it.
    forbidden = [reference, reference.parent] if reference.parent.name == "shared" else [reference]
    for place in forbidden:
        if resolved == place or place in resolved.parents:
            raise ObjectSetError(f"cache dir {resolved} lies inside {place}, which must stay read-only")
    return resolved


def _build_atomically(final: Path, write: Callable[[Path], None]) -> None:
    """Make ``final`` by writing a temporary sibling and renaming it into place.

    The rename is atomic, so ``final`` either does not exist or is complete; when several
    processes build at once, the first rename wins and the others discard their copies.
    """
    if (final / _COMPLETE_MARKER).is_file():
        return
    final.parent.mkdir(parents=True, exist_ok=True)
    temporary = Path(tempfile.mkdtemp(prefix=f".{final.name}.", dir=final.parent))
    try:
        os.chmod(temporary, 0o755)  # mkdtemp makes it private; the cache is meant to be readable
        write(temporary)
        if not (temporary / _COMPLETE_MARKER).is_file():
            raise ObjectSetError(f"internal error: build of {final.name} wrote no {_COMPLETE_MARKER}")
        try:
            os.rename(temporary, final)
        except OSError as error:
            if not (final / _COMPLETE_MARKER).is_file():
                raise ObjectSetError(
                    f"cannot move the build into {final} ({error}); if it is a stale partial build, delete it"
                ) from error
    finally:
        if temporary.exists():
            shutil.rmtree(temporary, ignore_errors=True)


def finger_urdf_path(cache_dir: Path | None = None, reference_dir: Path | None = None) -> Path:
    """The finger's URDF, its collision and visual mesh the reference STL copied into the cache.

    The mesh spans z 0..0.06875 with the half-sphere tip (radius 0.01875) at the top; the world
    loads it upside down. It is convex, so PyBullet's convex hull of it is the mesh itself.
    """
    root = Path(reference_dir) if reference_dir is not None else default_reference_dir()
    source = root / "finger" / "simplified_finger_mesh.stl"
    if not source.is_file():
        raise ObjectSetError(f"finger mesh {source} is missing; set objects.reference_dir or $TANDEM_REFERENCE")
    data = source.read_bytes()
    digest = hashlib.sha256(_BUILD_VERSION.encode() + data).hexdigest()[:16]
    final = _checked_cache_dir(cache_dir) / "finger" / f"finger-{digest}"

    def write(directory: Path) -> None:
        (directory / source.name).write_bytes(data)
        try:
            mesh = trimesh.load(directory / source.name, force="mesh")
        except Exception as error:  # trimesh raises many types for unreadable files
            raise ObjectSetError(f"cannot read finger mesh {source}: {error}") from error
        # A nominal 50 g with the solid's inertia, so the URDF is also usable as a free body.
        mass = 0.05
        inertia = mesh.moment_inertia * (mass / mesh.mass) if mesh.is_volume else np.eye(3) * 1e-5
        (directory / "finger.urdf").write_text(
            # The inertial origin stays at the link origin: PyBullet places a base by its inertial
            # frame, so an offset centre of mass would shift the finger away from basePosition.
            f"""<?xml version="1.0"?>
<robot name="finger">
  <link name="base">
    <inertial>
      <origin xyz="0 0 0" rpy="0 0 0"/>
      <mass value="{mass}"/>
      <inertia ixx="{inertia[0, 0]:.9g}" ixy="{inertia[0, 1]:.9g}" ixz="{inertia[0, 2]:.9g}"
               iyy="{inertia[1, 1]:.9g}" iyz="{inertia[1, 2]:.9g}" izz="{inertia[2, 2]:.9g}"/>
    </inertial>
    <visual>
      <origin xyz="0 0 0" rpy="0 0 0"/>
      <geometry><mesh filename="{source.name}" scale="1 1 1"/></geometry>
      <material name="blue"><color rgba="0.2 0.4 0.8 1"/></material>
    </visual>
    <collision>
      <origin xyz="0 0 0" rpy="0 0 0"/>
      <geometry><mesh filename="{source.name}" scale="1 1 1"/></geometry>
    </collision>
  </link>
</robot>
"""
        )
        (directory / _COMPLETE_MARKER).write_text(json.dumps({"source": str(source), "sha256": digest}))

    _build_atomically(final, write)
    return final / "finger.urdf"


# --------------------------------------------------------------------------------------------
# Pictures


def render_object_set(object_set: ObjectSet, path: Path) -> Path:
    """Draw every polygon of the set in a grid of subplots, titled by class index, to a PNG."""
    # The Agg canvas directly, not pyplot: no global backend switch, safe in worker processes.
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure
    from matplotlib.patches import Polygon as PolygonPatch

    if not isinstance(object_set, ObjectSet):
        raise ObjectSetError(f"render_object_set needs an ObjectSet, got {type(object_set).__name__}")
    path = Path(path)
    count = object_set.num_classes
    columns = math.ceil(math.sqrt(count))
    rows = math.ceil(count / columns)
    figure = Figure(figsize=(2.2 * columns, 2.2 * rows + 0.5))
    FigureCanvasAgg(figure)
    # One scale for every panel so that sizes compare at a glance.
    reach = max(float(np.abs(p).max()) for p in object_set.polygons) * 1.1
    for index, coords in enumerate(object_set.polygons):
        axes = figure.add_subplot(rows, columns, index + 1)
        axes.add_patch(PolygonPatch(coords, closed=True, facecolor="0.6", edgecolor="black"))
        axes.plot([0], [0], "r+")  # the object frame's origin, where the world places the object
        axes.set_xlim(-reach, reach)
        axes.set_ylim(-reach, reach)
        axes.set_aspect("equal")
        axes.set_xticks([])
        axes.set_yticks([])
        axes.set_title(str(index))
    figure.suptitle(f"{object_set.spec}  ({object_set.fingerprint()})")
    figure.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    figure.savefig(path, format="png", dpi=100)
    return path
