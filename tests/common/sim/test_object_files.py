"""`common.sim.object_files`: the URDFs collide like the polygons, the finger's URDF, the build cache."""

from __future__ import annotations

from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np
import pybullet
import pytest
from shapely.geometry import Point, Polygon

from common.config.schema import default_reference_dir
from common.sim.generated_objects import generate_polygons
from common.sim.object_files import PYBULLET_MESH_MARGIN, finger_urdf_path
from common.sim.objects import ObjectSet, load_object_set
from common.sim.polygons import ObjectSetError, convex_decomposition
from tests.common.sim.test_reference_objects import REFERENCE, reference_set  # noqa: F401


@pytest.fixture
def bullet():
    client = pybullet.connect(pybullet.DIRECT)
    yield client
    pybullet.disconnect(client)


def test_urdfs_collide_exactly_like_the_polygons(reference_set: ObjectSet, tmp_path: Path, bullet: int) -> None:
    radius = 0.002
    sphere = pybullet.createMultiBody(
        0, pybullet.createCollisionShape(pybullet.GEOM_SPHERE, radius=radius, physicsClientId=bullet),
        physicsClientId=bullet,
    )
    rng = np.random.default_rng(0)
    object_set = ObjectSet("mixed", reference_set.polygons[:4] + tuple(generate_polygons(9, 2)))
    paths = object_set.urdf_paths(cache_dir=tmp_path)
    assert len(paths) == object_set.num_classes
    for polygon, path in zip(object_set.polygons, paths):
        shape = Polygon(polygon)
        body = pybullet.loadURDF(str(path), useFixedBase=True, physicsClientId=bullet)
        shapes = pybullet.getCollisionShapeData(body, -1, physicsClientId=bullet)
        assert len(shapes) == len(convex_decomposition(polygon))
        checked_inside = checked_outside = 0
        for x, y in rng.uniform(-0.11, 0.11, size=(80, 2)):
            point = Point(x, y)
            gap = shape.exterior.distance(point)
            pybullet.resetBasePositionAndOrientation(sphere, [x, y, 0.025], [0, 0, 0, 1], physicsClientId=bullet)
            touching = bool(pybullet.getClosestPoints(sphere, body, distance=0, physicsClientId=bullet))
            if shape.contains(point):
                assert touching, (path.name, x, y)
                checked_inside += 1
            elif gap > radius + PYBULLET_MESH_MARGIN + 0.0005:
                assert not touching, (path.name, x, y, gap)
                # PyBullet's distance is the exact one less the sphere and the 1 mm mesh margin.
                near = pybullet.getClosestPoints(sphere, body, distance=0.2, physicsClientId=bullet)
                distance = min(c[8] for c in near)
                assert distance == pytest.approx(gap - radius - PYBULLET_MESH_MARGIN, abs=5e-5)
                checked_outside += 1
        assert checked_inside > 0 and checked_outside > 0


def test_finger_urdf_is_the_reference_mesh(tmp_path: Path, bullet: int) -> None:
    path = finger_urdf_path(cache_dir=tmp_path)
    assert tmp_path in path.parents
    copied = path.parent / "simplified_finger_mesh.stl"
    assert copied.read_bytes() == (REFERENCE / "finger" / "simplified_finger_mesh.stl").read_bytes()
    assert finger_urdf_path(cache_dir=tmp_path) == path
    body = pybullet.loadURDF(str(path), useFixedBase=True, physicsClientId=bullet)
    radius = 0.002
    probe = pybullet.createMultiBody(
        0, pybullet.createCollisionShape(pybullet.GEOM_SPHERE, radius=radius, physicsClientId=bullet),
        physicsClientId=bullet,
    )
    # The world moves the finger with resetBasePositionAndOrientation, which places the inertial
    # frame: the mesh must follow the given position exactly.
    offset = np.array([0.1, 0.2, 0.3])
    pybullet.resetBasePositionAndOrientation(body, offset, [0, 0, 0, 1], physicsClientId=bullet)
    # Beside the cylinder, above the tip and beside the half-sphere at 45 degrees: the distances
    # PyBullet reports are those to the reference shape, less the probe and the mesh margin.
    tip_centre = 0.06875 - 0.01875
    for position, gap in [
        ([0.01875 + 0.01, 0.0, 0.025], 0.01),
        ([0.0, 0.0, 0.06875 + 0.01], 0.01),
        ([0.02 * np.sqrt(0.5) * 1.5, 0.0, tip_centre + 0.02 * np.sqrt(0.5) * 1.5], 0.03 - 0.01875),
    ]:
        pybullet.resetBasePositionAndOrientation(probe, offset + position, [0, 0, 0, 1], physicsClientId=bullet)
        near = pybullet.getClosestPoints(probe, body, distance=0.1, physicsClientId=bullet)
        distance = min(c[8] for c in near)
        assert distance == pytest.approx(gap - radius - PYBULLET_MESH_MARGIN, abs=3e-4), position
    with pytest.raises(ObjectSetError, match="finger mesh .* is missing"):
        finger_urdf_path(cache_dir=tmp_path, reference_dir=tmp_path / "nowhere")


# ---------------------------------------------------------------- cache


def test_cache_is_keyed_by_set_and_reused(tmp_path: Path) -> None:
    object_set = load_object_set("generated:2:3")
    paths = object_set.urdf_paths(cache_dir=tmp_path)
    root = paths[0].parent
    assert root.parent == tmp_path / "objects"
    assert root.name.startswith("generated_2_3-")
    stamps = {p: p.stat().st_mtime_ns for p in root.iterdir()}
    assert object_set.urdf_paths(cache_dir=tmp_path) == paths
    assert {p: p.stat().st_mtime_ns for p in root.iterdir()} == stamps
    # The same spec with other geometry (a changed generator) must not reuse those files.
    changed = ObjectSet(object_set.spec, object_set.polygons[::-1])
    assert changed.urdf_paths(cache_dir=tmp_path)[0].parent != root
    assert load_object_set("generated:2:4").urdf_paths(cache_dir=tmp_path)[0].parent != root


def test_concurrent_builds_of_one_set_agree(tmp_path: Path) -> None:
    object_set = load_object_set("generated:6:4")
    with ThreadPoolExecutor(max_workers=4) as pool:
        results = list(pool.map(lambda _: object_set.urdf_paths(cache_dir=tmp_path), range(4)))
    assert all(result == results[0] for result in results)
    assert all(path.is_file() for path in results[0])
    # Losers of the race removed their temporary copies.
    assert [p.name for p in (tmp_path / "objects").iterdir()] == [results[0][0].parent.name]


def test_cache_refuses_the_read_only_reference_tree() -> None:
    object_set = load_object_set("generated:2:2")
    with pytest.raises(ObjectSetError, match="must stay read-only"):
        object_set.urdf_paths(cache_dir=default_reference_dir() / "cache")
