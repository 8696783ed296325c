"""The files PyBullet loads for the objects and the finger, built once into the cache.

For PyBullet each polygon is extruded and split into convex prisms whose union is exactly the
extrusion (`common.sim.polygons.convex_decomposition`). Built meshes and URDFs are cached under
``<cache_dir>/objects/`` and ``<cache_dir>/finger/``, in directories named by a hash of their
content, built in a temporary directory and renamed into place so that concurrent builders
never see half-written files (`build_atomically`, which other caches use too).

PyBullet's URDF importer gives every mesh collision shape a fixed margin of 1 mm
(`PYBULLET_MESH_MARGIN`, not settable from a URDF), and queries treat each shape as grown by it:
`getClosestPoints` against these objects reports the distance to the exact prisms less 1 mm. The
files here keep the exact geometry (as the authors' did); code that must agree with PyBullet's
contact test adds the margin of each mesh body involved (object and finger alike).
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import tempfile
from collections.abc import Callable
from pathlib import Path

import numpy as np
import trimesh
from shapely.geometry import Polygon

from common.config.schema import default_cache_dir, default_reference_dir
from common.sim.polygons import ObjectSetError, convex_decomposition

PYBULLET_MESH_MARGIN = 0.001  # gUrdfDefaultCollisionMargin in Bullet's URDF importer, metres

# Part of every cache key: bump when the files written for a set change in form, so that a new
# build never reuses files written by older code.
BUILD_VERSION = "objects-v2"  # bump whenever what is written changes (v2: finger inertial origin at link origin)
COMPLETE_MARKER = "manifest.json"


def checked_cache_dir(cache_dir: Path | None) -> Path:
    """The cache root (`cache_dir`, else the configured default), refused inside the read-only
    reference tree."""
    root = Path(cache_dir) if cache_dir is not None else default_cache_dir()
    resolved = root.expanduser().resolve()
    reference = default_reference_dir().resolve()
    # ../shared is read-only and shared by every checkout: never build into it.
    forbidden = [reference, reference.parent] if reference.parent.name == "shared" else [reference]
    for place in forbidden:
        if resolved == place or place in resolved.parents:
            raise ObjectSetError(f"cache dir {resolved} lies inside {place}, which must stay read-only")
    return resolved


def build_atomically(final: Path, write: Callable[[Path], None]) -> None:
    """Make ``final`` by writing a temporary sibling and renaming it into place.

    The rename is atomic, so ``final`` either does not exist or is complete; when several
    processes build at once, the first rename wins and the others discard their copies.
    """
    if (final / COMPLETE_MARKER).is_file():
        return
    final.parent.mkdir(parents=True, exist_ok=True)
    temporary = Path(tempfile.mkdtemp(prefix=f".{final.name}.", dir=final.parent))
    try:
        os.chmod(temporary, 0o755)  # mkdtemp makes it private; the cache is meant to be readable
        write(temporary)
        if not (temporary / COMPLETE_MARKER).is_file():
            raise ObjectSetError(f"internal error: build of {final.name} wrote no {COMPLETE_MARKER}")
        try:
            os.rename(temporary, final)
        except OSError as error:
            if not (final / COMPLETE_MARKER).is_file():
                raise ObjectSetError(
                    f"cannot move the build into {final} ({error}); if it is a stale partial build, delete it"
                ) from error
    finally:
        if temporary.exists():
            shutil.rmtree(temporary, ignore_errors=True)


def write_object_files(directory: Path, spec: str, fingerprint: str, height: float,
                       polygons: tuple[np.ndarray, ...]) -> None:
    """Each polygon's visual mesh, convex prisms and URDF (``<index>.urdf``, in class order) in
    `directory`, then the manifest that marks the build complete."""
    manifest = {
        "spec": spec,
        "fingerprint": fingerprint,
        "height": height,
        "build_version": BUILD_VERSION,
        "objects": [],
    }
    for index, coords in enumerate(polygons):
        visual = trimesh.creation.extrude_polygon(Polygon(coords), height)
        visual_name = f"{index}_visual.obj"
        visual.export(directory / visual_name, file_type="obj")
        part_names = []
        for k, piece in enumerate(convex_decomposition(coords)):
            prism = trimesh.creation.extrude_polygon(Polygon(piece), height)
            name = f"{index}_part{k}.obj"
            prism.export(directory / name, file_type="obj")
            part_names.append(name)
        (directory / f"{index}.urdf").write_text(_object_urdf(f"object_{index}", visual_name, part_names))
        manifest["objects"].append({"urdf": f"{index}.urdf", "parts": part_names, "polygon": coords.tolist()})
    # Written last: `build_atomically` takes its presence to mean the build is complete.
    (directory / COMPLETE_MARKER).write_text(json.dumps(manifest, indent=1))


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
    digest = hashlib.sha256(BUILD_VERSION.encode() + data).hexdigest()[:16]
    final = checked_cache_dir(cache_dir) / "finger" / f"finger-{digest}"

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
        (directory / COMPLETE_MARKER).write_text(json.dumps({"source": str(source), "sha256": digest}))

    build_atomically(final, write)
    return final / "finger.urdf"
