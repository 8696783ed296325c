"""The ``reference`` object set's polygons: the paper's 10, recovered from the authors' extruded
meshes (the z=0 face's boundary loop of each), in the authors' object frame.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import trimesh
from shapely.geometry import Polygon

from common.sim.polygons import ObjectSetError, as_polygon_array

REFERENCE_COUNT = 10
# The authors' object frame. Their simulation (VHACD shapes), ICP templates and robot trials put
# the origin of objects 0, 4, 5, 6 and 8 4-13 mm away from where `objects/meshes` has it; placed
# at the same pose, those meshes lie about 1 cm from where the authors' objects lie, more than
# the +-5 mm pose shift (../shared/reference/README.md). Results are comparable only in this frame.
REFERENCE_MESHES = Path("objects") / "origin_shifted_meshes"


def read_reference_polygon(path: Path, height: float) -> np.ndarray:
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
    polygon = as_polygon_array(xy[loop], f"reference mesh {path}")
    expected = abs(float(mesh.volume)) / height
    if not math.isclose(Polygon(polygon).area, expected, rel_tol=1e-6):
        raise ObjectSetError(
            f"reference mesh {path}: outline area {Polygon(polygon).area:.6f} m^2 does not match "
            f"volume / height = {expected:.6f} m^2"
        )
    return polygon


def reference_polygons(root: Path, height: float) -> list[np.ndarray]:
    """The 10 polygons from the meshes under `root` (the reference directory), extruded `height` high."""
    meshes = root / REFERENCE_MESHES
    if not meshes.is_dir():
        raise ObjectSetError(
            f"reference meshes not found at {meshes}; set objects.reference_dir or $TANDEM_REFERENCE"
        )
    return [read_reference_polygon(meshes / f"{i}.obj", height) for i in range(REFERENCE_COUNT)]
