"""Object sets: the paper's polygons, the generator, exact convex collision geometry, the cache."""

from __future__ import annotations

import shutil
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np
import pybullet
import pytest
import trimesh
from shapely.geometry import Point, Polygon
from shapely.ops import unary_union

from common.config import default_reference_dir
from common.sim.objects import (
    DUPLICATE_IOU,
    MAX_SYMMETRY_ORDER,
    PYBULLET_MESH_MARGIN,
    ObjectSet,
    ObjectSetError,
    convex_decomposition,
    finger_urdf_path,
    generate_polygons,
    REFERENCE_MESHES,
    load_object_set,
    polygon_defects,
    render_object_set,
    rotational_iou,
    symmetry_centre,
    symmetry_order,
)

REFERENCE = default_reference_dir()
needs_reference = pytest.mark.skipif(
    not (REFERENCE / REFERENCE_MESHES / "0.obj").is_file(), reason="reference assets not present"
)


def signed_area(coords: np.ndarray) -> float:
    x, y = coords[:, 0], coords[:, 1]
    return 0.5 * float(np.dot(x, np.roll(y, -1)) - np.dot(np.roll(x, -1), y))


@pytest.fixture(scope="module")
def reference_set() -> ObjectSet:
    if not (REFERENCE / REFERENCE_MESHES / "0.obj").is_file():
        pytest.skip("reference assets not present")
    return load_object_set("reference")


@pytest.fixture
def bullet():
    client = pybullet.connect(pybullet.DIRECT)
    yield client
    pybullet.disconnect(client)


# ---------------------------------------------------------------- reference


def test_reference_set_has_ten_ccw_polygons_matching_the_meshes(reference_set: ObjectSet) -> None:
    assert reference_set.spec == "reference"
    assert reference_set.num_classes == 10
    assert reference_set.height == 0.05
    for index, polygon in enumerate(reference_set.polygons):
        assert polygon.dtype == np.float64 and polygon.ndim == 2 and polygon.shape[1] == 2
        assert len(polygon) == 8  # every one of the paper's polygons has 8 corners
        assert signed_area(polygon) > 0
        # Read independently of the loader: the mesh's volume over its height is the face area.
        mesh = trimesh.load(REFERENCE / REFERENCE_MESHES / f"{index}.obj", force="mesh")
        assert Polygon(polygon).area == pytest.approx(mesh.volume / 0.05, rel=1e-6)
        # The outline's corners are exactly the mesh's bottom corners.
        bottom = mesh.vertices[np.abs(mesh.vertices[:, 2]) < 1e-9][:, :2]
        # (The shifted meshes were written with float rounding: compare to a nanometre.)
        distance = np.linalg.norm(bottom[:, None, :] - polygon[None, :, :], axis=2)
        assert distance.min(axis=1).max() < 1e-9 and distance.min(axis=0).max() < 1e-9
        assert np.linalg.norm(polygon, axis=1).max() <= 0.10


# The authors' shift of each object's origin, in mm (../shared/reference/README.md); the other
# five objects are identical in both frames.
AUTHORS_ORIGIN_SHIFT_MM = {0: (8.18, -3.63), 4: (-3.38, 8.01), 5: (-9.00, 0.63), 6: (-9.22, -6.15), 8: (-6.92, 10.76)}


def test_reference_set_is_in_the_authors_shifted_frame(reference_set: ObjectSet) -> None:
    from common.sim.objects import _read_reference_polygon

    for index, polygon in enumerate(reference_set.polygons):
        unshifted = _read_reference_polygon(REFERENCE / "objects" / "meshes" / f"{index}.obj", 0.05)
        # The same corners, in the same order, moved by one translation.
        offset = polygon - unshifted
        assert np.allclose(offset, offset[0], atol=2e-6)  # the files hold micrometre rounding
        expected = np.array(AUTHORS_ORIGIN_SHIFT_MM.get(index, (0.0, 0.0))) / 1000.0
        assert np.allclose(offset[0], expected, atol=1e-5), (index, offset[0] * 1000)


def test_reference_fingerprint_is_stable_and_short(reference_set: ObjectSet) -> None:
    again = load_object_set("reference")
    assert again == reference_set
    assert hash(again) == hash(reference_set)
    fingerprint = reference_set.fingerprint()
    assert fingerprint == again.fingerprint()
    assert len(fingerprint) == 16 and int(fingerprint, 16) >= 0


def test_reference_polygons_pass_the_generator_thresholds(reference_set: ObjectSet) -> None:
    # The thresholds were chosen so that the paper's own shapes would have been accepted.
    for polygon in reference_set.polygons:
        assert polygon_defects(polygon) == []


def test_missing_reference_files_raise_clear_errors(tmp_path: Path) -> None:
    with pytest.raises(ObjectSetError, match="reference meshes not found"):
        load_object_set("reference", reference_dir=tmp_path)
    if not (REFERENCE / REFERENCE_MESHES).is_dir():
        pytest.skip("reference assets not present")
    meshes = tmp_path / REFERENCE_MESHES
    shutil.copytree(REFERENCE / REFERENCE_MESHES, meshes)
    (meshes / "7.obj").unlink()
    with pytest.raises(ObjectSetError, match=r"7\.obj is missing"):
        load_object_set("reference", reference_dir=tmp_path)
    (meshes / "7.obj").write_text("this is not a mesh\n")
    with pytest.raises(ObjectSetError, match="7.obj"):
        load_object_set("reference", reference_dir=tmp_path)


# ---------------------------------------------------------------- generator


@pytest.mark.parametrize("count", [2, 25])
def test_generated_polygons_meet_the_guarantees(count: int) -> None:
    object_set = load_object_set(f"generated:3:{count}")
    assert object_set.num_classes == count
    assert object_set.spec == f"generated:3:{count}"
    for polygon in object_set.polygons:
        shape = Polygon(polygon)
        assert shape.is_valid and shape.exterior.is_simple
        assert 3 <= len(polygon) <= 8
        assert np.linalg.norm(polygon, axis=1).max() <= 0.10
        assert signed_area(polygon) > 0
        assert polygon_defects(polygon) == []
    areas = [Polygon(p).area for p in object_set.polygons]
    for i in range(count):
        for j in range(i + 1, count):
            if min(areas[i], areas[j]) / max(areas[i], areas[j]) < DUPLICATE_IOU:
                continue  # the area ratio bounds the IoU: these two cannot be near-duplicates
            assert rotational_iou(object_set.polygons[i], object_set.polygons[j]) < DUPLICATE_IOU


def test_generator_is_deterministic_and_seed_dependent() -> None:
    first = generate_polygons(11, 5)
    second = generate_polygons(11, 5)
    assert all(np.array_equal(a, b) for a, b in zip(first, second, strict=True))
    other = generate_polygons(12, 5)
    assert not any(np.allclose(a, b) for a in first for b in other if a.shape == b.shape)
    # Drawn one after another from one stream: a longer set starts with the shorter one.
    longer = generate_polygons(11, 8)
    assert all(np.array_equal(a, b) for a, b in zip(first, longer[:5]))
    assert load_object_set("generated:11:5") == load_object_set(" generated:011:5 ")


def test_generator_respects_radius_and_sides() -> None:
    for polygon in generate_polygons(5, 4, max_radius=0.05, max_sides=5):
        assert len(polygon) <= 5
        assert np.linalg.norm(polygon, axis=1).max() <= 0.05
        assert polygon_defects(polygon, max_radius=0.05, max_sides=5) == []


@pytest.mark.parametrize(
    ("spec", "message"),
    [
        ("generated:x:3", "SEED must be a non-negative integer"),
        ("generated:-1:3", "SEED must be a non-negative integer"),
        ("generated:1:1", "N must be at least 2"),
        ("generated:1:two", "N must be an integer"),
        ("generated:1", "expected 'reference' or 'generated:SEED:N'"),
        ("generated:1:3:4", "expected 'reference' or 'generated:SEED:N'"),
        ("foo", "unknown object set 'foo'"),
        ("", "unknown object set"),
        (3, "must be a string"),
    ],
)
def test_bad_specs_raise_clear_errors(spec: object, message: str) -> None:
    with pytest.raises(ObjectSetError, match=message):
        load_object_set(spec)  # type: ignore[arg-type]


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"seed": -1, "count": 3}, "seed must be at least 0"),
        ({"seed": 1.5, "count": 3}, "seed must be an integer"),
        ({"seed": 1, "count": 0}, "count must be at least 1"),
        ({"seed": 1, "count": 3, "max_sides": 2}, "max_sides must be at least 3"),
        ({"seed": 1, "count": 3, "max_radius": 0.0}, "max_radius must be a positive"),
    ],
)
def test_generator_rejects_bad_arguments(kwargs: dict, message: str) -> None:
    with pytest.raises(ObjectSetError, match=message):
        generate_polygons(**kwargs)


def test_polygon_defects_names_each_problem() -> None:
    bowtie = np.array([[0, 0], [0.05, 0.05], [0.05, 0], [0, 0.05]], dtype=float)
    assert any("not simple" in d for d in polygon_defects(bowtie))
    tiny = np.array([[0, 0], [0.02, 0], [0.02, 0.02], [0, 0.02]], dtype=float)
    assert any("area" in d for d in polygon_defects(tiny))
    spike = np.array([[-0.06, -0.06], [0.0, -0.006], [0.095, 0.0], [0.0, 0.006], [-0.06, 0.06]])
    defects = polygon_defects(spike)
    assert len(defects) == 1 and "sharper" in defects[0]
    short_edge = np.array([[-0.05, -0.05], [0.05, -0.05], [0.05, 0.05], [0.047, 0.05], [-0.05, 0.05]])
    assert any("shorter" in d for d in polygon_defects(short_edge))
    far = np.array([[0, 0], [0.2, 0], [0.0, 0.08]], dtype=float)
    assert any("beyond" in d for d in polygon_defects(far))
    square = np.array([[-0.05, -0.05], [0.05, -0.05], [0.05, 0.05], [-0.05, 0.05]])
    assert polygon_defects(square) == []
    assert any("more than 3" in d for d in polygon_defects(square, max_sides=3))


def test_rotational_iou_sees_through_turns() -> None:
    polygon = generate_polygons(2, 1)[0]
    theta = np.radians(73.0)
    turn = np.array([[np.cos(theta), -np.sin(theta)], [np.sin(theta), np.cos(theta)]])
    turned = polygon @ turn.T + np.array([0.003, -0.002])
    assert rotational_iou(polygon, turned) > 0.99
    square = np.array([[-0.05, -0.05], [0.05, -0.05], [0.05, 0.05], [-0.05, 0.05]])
    thin = np.array([[-0.09, -0.01], [0.09, -0.01], [0.09, 0.01], [-0.09, 0.01]])
    assert rotational_iou(square, thin) < 0.5


# ---------------------------------------------------------------- convex decomposition


def assert_exact_convex_cover(polygon: np.ndarray, pieces: list[np.ndarray]) -> None:
    shape = Polygon(polygon)
    shapes = [Polygon(piece) for piece in pieces]
    assert sum(s.area for s in shapes) == pytest.approx(shape.area, rel=1e-9)
    assert unary_union(shapes).symmetric_difference(shape).area < 1e-9 * shape.area
    for piece, s in zip(pieces, shapes):
        assert signed_area(piece) > 0
        assert s.convex_hull.area == pytest.approx(s.area, rel=1e-9)
        # Every piece corner is a polygon corner: no new points, so nothing is approximated.
        assert all(np.any(np.all(np.isclose(polygon, corner, atol=0), axis=1)) for corner in piece)


def test_decomposition_is_exact_for_every_set_polygon(reference_set: ObjectSet) -> None:
    for polygon in list(reference_set.polygons) + generate_polygons(4, 10):
        pieces = convex_decomposition(polygon)
        assert 1 <= len(pieces) <= len(polygon) - 2
        assert_exact_convex_cover(polygon, pieces)


def test_decomposition_of_known_shapes() -> None:
    square = np.array([[0, 0], [0.1, 0], [0.1, 0.1], [0, 0.1]], dtype=float)
    assert len(convex_decomposition(square)) == 1
    ell = np.array([[0, 0], [0.1, 0], [0.1, 0.05], [0.05, 0.05], [0.05, 0.1], [0, 0.1]], dtype=float)
    pieces = convex_decomposition(ell[::-1])  # clockwise input is accepted and reoriented
    assert len(pieces) == 2
    assert_exact_convex_cover(ell, pieces)
    # A vertex on a straight edge (reference polygon 7 has one) must not leave a flat piece.
    straight = np.array([[0, 0], [0.05, 0], [0.1, 0], [0.1, 0.1], [0.05, 0.03], [0, 0.1]], dtype=float)
    pieces = convex_decomposition(straight)
    assert all(Polygon(piece).area > 1e-6 for piece in pieces)
    assert_exact_convex_cover(straight, pieces)
    with pytest.raises(ObjectSetError, match="not a simple polygon"):
        convex_decomposition(np.array([[0, 0], [0.05, 0.05], [0.05, 0], [0, 0.05]], dtype=float))


# ---------------------------------------------------------------- rotational symmetry


def regular_polygon(sides: int, radius: float = 0.05, centre=(0.0, 0.0), phase: float = 0.3) -> np.ndarray:
    angles = phase + 2 * np.pi * np.arange(sides) / sides
    return np.stack([radius * np.cos(angles), radius * np.sin(angles)], axis=1) + np.asarray(centre)


def test_symmetry_orders_of_known_shapes() -> None:
    """The largest k whose turn by 360/k about the centroid maps the outline onto itself, wherever
    the object frame's origin is (the centroid, not the origin, is the centre of symmetry)."""
    square = np.array([[0, 0], [0.05, 0], [0.05, 0.05], [0, 0.05]], dtype=float) + 0.02
    assert symmetry_order(square) == 4
    np.testing.assert_allclose(symmetry_centre(square), [0.045, 0.045])
    assert symmetry_order(np.array([[0, 0], [0.08, 0], [0.08, 0.04], [0, 0.04]], dtype=float)) == 2
    assert symmetry_order(regular_polygon(3, centre=(0.01, -0.02))) == 3
    assert symmetry_order(regular_polygon(6)) == 6
    assert symmetry_order(regular_polygon(5)) == 5
    ell = np.array([[0, 0], [0.1, 0], [0.1, 0.05], [0.05, 0.05], [0.05, 0.1], [0, 0.1]], dtype=float)
    assert symmetry_order(ell) == 1  # mirror-symmetric only: a reflection is no pose
    # A circle-like outline fits every turn, so its order stops at the cap.
    assert symmetry_order(regular_polygon(120)) == MAX_SYMMETRY_ORDER
    assert symmetry_order(regular_polygon(120), max_order=8) == 8


def test_symmetry_tolerance_is_in_metres() -> None:
    """A square with one corner pulled out by 0.5 mm is still a square within 1 mm, not within 0.1."""
    square = np.array([[0, 0], [0.05, 0], [0.05, 0.0505], [0, 0.05]], dtype=float)
    assert symmetry_order(square) == 4
    assert symmetry_order(square, tolerance=0.0001) == 1


def test_reference_polygons_have_no_rotational_symmetry(reference_set: ObjectSet) -> None:
    """The paper's polygons are all asymmetric (the nearest to a symmetry is 2 cm off), so their
    yaw errors are taken over the whole circle; computed once per set."""
    assert reference_set.symmetry_orders == (1,) * 10
    assert reference_set.symmetry_orders is reference_set.symmetry_orders
    assert len(reference_set.symmetry_centres) == 10


# ---------------------------------------------------------------- ObjectSet


def test_object_set_validates_and_normalises_its_polygons() -> None:
    square = np.array([[0, 0], [0.05, 0], [0.05, 0.05], [0, 0.05]], dtype=float)
    triangle_cw = np.array([[0, 0], [0, 0.05], [0.05, 0]], dtype=float)
    object_set = ObjectSet("custom", (square, triangle_cw))
    assert signed_area(object_set.polygons[1]) > 0
    assert not object_set.polygons[0].flags.writeable
    assert [p.area for p in object_set.shapely_polygons()] == pytest.approx([0.0025, 0.00125])
    with pytest.raises(ObjectSetError, match="at least 2 polygons"):
        ObjectSet("custom", (square,))
    with pytest.raises(ObjectSetError, match=r"expected shape \(V, 2\)"):
        ObjectSet("custom", (square, np.zeros((4, 3))))
    with pytest.raises(ObjectSetError, match="height must be a positive"):
        ObjectSet("custom", (square, triangle_cw), height=0.0)
    assert ObjectSet("custom", (square, triangle_cw)).fingerprint() != ObjectSet(
        "custom", (square, triangle_cw), height=0.06
    ).fingerprint()


# ---------------------------------------------------------------- URDFs in PyBullet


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
    for polygon, shape, path in zip(object_set.polygons, object_set.shapely_polygons(), paths):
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
    if not (REFERENCE / "finger" / "simplified_finger_mesh.stl").is_file():
        pytest.skip("reference assets not present")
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


# ---------------------------------------------------------------- pictures


def test_render_writes_a_png(tmp_path: Path) -> None:
    out = render_object_set(load_object_set("generated:1:5"), tmp_path / "pictures" / "set.png")
    data = out.read_bytes()
    assert data.startswith(b"\x89PNG\r\n\x1a\n") and len(data) > 1000
    with pytest.raises(ObjectSetError, match="needs an ObjectSet"):
        render_object_set("generated:1:5", tmp_path / "x.png")  # type: ignore[arg-type]
