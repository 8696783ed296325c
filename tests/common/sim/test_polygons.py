"""`common.sim.polygons`: exact convex decomposition and rotational symmetry."""

from __future__ import annotations

import numpy as np
import pytest
from shapely.geometry import Polygon
from shapely.ops import unary_union

from common.sim.generated_objects import generate_polygons
from common.sim.objects import ObjectSet
from common.sim.polygons import (MAX_SYMMETRY_ORDER, ObjectSetError, convex_decomposition, symmetry_centre,
                                  symmetry_order)
from tests.common.sim.test_reference_objects import reference_set, signed_area  # noqa: F401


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
