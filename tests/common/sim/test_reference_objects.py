"""`common.sim.reference_objects`: the paper's polygons, read from the authors' meshes, in their frame."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest
import trimesh
from shapely.geometry import Polygon

from common.config.schema import default_reference_dir
from common.sim.objects import ObjectSet, load_object_set
from common.sim.polygons import ObjectSetError
from common.sim.reference_objects import REFERENCE_MESHES, read_reference_polygon

REFERENCE = default_reference_dir()


def signed_area(coords: np.ndarray) -> float:
    x, y = coords[:, 0], coords[:, 1]
    return 0.5 * float(np.dot(x, np.roll(y, -1)) - np.dot(np.roll(x, -1), y))


@pytest.fixture(scope="module")
def reference_set() -> ObjectSet:
    return load_object_set("reference")  # fails, naming where it looked, without the assets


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
    for index, polygon in enumerate(reference_set.polygons):
        unshifted = read_reference_polygon(REFERENCE / "objects" / "meshes" / f"{index}.obj", 0.05)
        # The same corners, in the same order, moved by one translation.
        offset = polygon - unshifted
        assert np.allclose(offset, offset[0], atol=2e-6)  # the files hold micrometre rounding
        expected = np.array(AUTHORS_ORIGIN_SHIFT_MM.get(index, (0.0, 0.0))) / 1000.0
        assert np.allclose(offset[0], expected, atol=1e-5), (index, offset[0] * 1000)


def test_missing_reference_files_raise_clear_errors(tmp_path: Path) -> None:
    with pytest.raises(ObjectSetError, match="reference meshes not found"):
        load_object_set("reference", reference_dir=tmp_path)
    meshes = tmp_path / REFERENCE_MESHES
    shutil.copytree(REFERENCE / REFERENCE_MESHES, meshes)
    (meshes / "7.obj").unlink()
    with pytest.raises(ObjectSetError, match=r"7\.obj is missing"):
        load_object_set("reference", reference_dir=tmp_path)
    (meshes / "7.obj").write_text("this is not a mesh\n")
    with pytest.raises(ObjectSetError, match="7.obj"):
        load_object_set("reference", reference_dir=tmp_path)
