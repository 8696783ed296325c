"""`common.sim.objects`: ObjectSet (validation, fingerprint, symmetry once per set), the specs
`load_object_set` takes, and the pictures."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from shapely.geometry import Polygon

from common.sim.objects import ObjectSet, load_object_set, render_object_set
from common.sim.polygons import ObjectSetError
from tests.common.sim.test_reference_objects import reference_set, signed_area  # noqa: F401


def test_reference_fingerprint_is_stable_and_short(reference_set: ObjectSet) -> None:
    again = load_object_set("reference")
    assert again == reference_set
    assert hash(again) == hash(reference_set)
    fingerprint = reference_set.fingerprint()
    assert fingerprint == again.fingerprint()
    assert len(fingerprint) == 16 and int(fingerprint, 16) >= 0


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
    assert [Polygon(p).area for p in object_set.polygons] == pytest.approx([0.0025, 0.00125])
    with pytest.raises(ObjectSetError, match="at least 2 polygons"):
        ObjectSet("custom", (square,))
    with pytest.raises(ObjectSetError, match=r"expected shape \(V, 2\)"):
        ObjectSet("custom", (square, np.zeros((4, 3))))
    with pytest.raises(ObjectSetError, match="height must be a positive"):
        ObjectSet("custom", (square, triangle_cw), height=0.0)
    assert ObjectSet("custom", (square, triangle_cw)).fingerprint() != ObjectSet(
        "custom", (square, triangle_cw), height=0.06
    ).fingerprint()

# ---------------------------------------------------------------- pictures


def test_render_writes_a_png(tmp_path: Path) -> None:
    out = render_object_set(load_object_set("generated:1:5"), tmp_path / "pictures" / "set.png")
    data = out.read_bytes()
    assert data.startswith(b"\x89PNG\r\n\x1a\n") and len(data) > 1000
    with pytest.raises(ObjectSetError, match="needs an ObjectSet"):
        render_object_set("generated:1:5", tmp_path / "x.png")  # type: ignore[arg-type]
