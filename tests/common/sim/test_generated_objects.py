"""`common.sim.generated_objects`: the generator's guarantees, its determinism and its acceptance tests."""

from __future__ import annotations

import numpy as np
import pytest
from shapely.geometry import Polygon

from common.sim.generated_objects import DUPLICATE_IOU, generate_polygons, polygon_defects, rotational_iou
from common.sim.objects import ObjectSet, load_object_set
from common.sim.polygons import ObjectSetError
from tests.common.sim.test_reference_objects import reference_set, signed_area  # noqa: F401


def test_reference_polygons_pass_the_generator_thresholds(reference_set: ObjectSet) -> None:
    # The thresholds were chosen so that the paper's own shapes would have been accepted.
    for polygon in reference_set.polygons:
        assert polygon_defects(polygon) == []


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
