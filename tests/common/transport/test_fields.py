"""The field kinds of common.transport.fields, one by one: what each sends, what each reads, what
each refuses (the messages built of them are tested in test_record and test_messages)."""

from __future__ import annotations

import numpy as np
import pytest

from common.sim.grid import CURRENT, GRID_SHAPE
from common.transport.codec import WireError
from common.transport.fields import DISCRIMINATOR_VIEW, EXPLORER_VIEW, Array, Dim, Float, Int, JsonDict, Str

S = "test.Kinds"


def test_int_sends_plain_ints_within_its_bounds():
    kind = Int(1, 10)
    assert kind.to_wire(np.int64(3), "n", S) == 3 and type(kind.to_wire(np.int64(3), "n", S)) is int
    assert kind.from_wire({"n": 10}, "n", S, "header") == 10
    for bad in (0, 11, True, 2.0, "3", None):
        with pytest.raises(WireError, match=r"test.Kinds: n must be an integer in \[1, 10\]"):
            kind.to_wire(bad, "n", S)
    with pytest.raises(WireError, match="'n' = 11 is above 10"):
        kind.from_wire({"n": 11}, "n", S, "header")
    with pytest.raises(WireError, match="'n' must be int, got a boolean"):
        kind.from_wire({"n": True}, "n", S, "header")
    with pytest.raises(WireError, match="header field 'n' is missing"):
        kind.from_wire({}, "n", S, "header")
    with pytest.raises(WireError, match="must be a non-negative integer, got -1"):
        Int().to_wire(-1, "n", S)


def test_optional_int_lets_none_through_and_nothing_else():
    kind = Int(0, optional=True)
    assert kind.to_wire(None, "seed", S) is None and kind.from_wire({"seed": None}, "seed", S, "header") is None
    assert kind.from_wire({"seed": 7}, "seed", S, "header") == 7
    with pytest.raises(WireError, match="or None, got -2"):
        kind.to_wire(-2, "seed", S)
    with pytest.raises(WireError, match="is below 0"):
        kind.from_wire({"seed": -2}, "seed", S, "header")
    with pytest.raises(WireError, match="must be int or null, got str"):
        kind.from_wire({"seed": "7"}, "seed", S, "header")


def test_float_is_finite_and_at_least_its_bound():
    kind = Float(lo=0.0)
    assert kind.to_wire(3, "t", S) == 3.0 and type(kind.to_wire(np.float32(0.5), "t", S)) is float
    assert kind.from_wire({"t": 2}, "t", S, "header") == 2.0
    for bad in (-0.5, float("nan"), float("inf"), True, "1"):
        with pytest.raises(WireError, match=r"t must be a finite number >= 0.0"):
            kind.to_wire(bad, "t", S)
    with pytest.raises(WireError, match="is below 0.0"):
        kind.from_wire({"t": -1.0}, "t", S, "header")


def test_str_length_choices_emptiness_and_its_own_check():
    seen = []
    kind = Str(max_len=4, allow_empty=False, choices=("ab", "abcd"), check=lambda v, n, s: seen.append((v, n, s)))
    assert kind.to_wire("ab", "mode", S) == "ab" and kind.from_wire({"mode": "abcd"}, "mode", S, "header") == "abcd"
    assert seen == [("ab", "mode", S), ("abcd", "mode", S)]
    with pytest.raises(WireError, match="mode is longer than 4 characters"):
        kind.to_wire("abcde", "mode", S)
    with pytest.raises(WireError, match="'mode' is longer than 4"):
        kind.from_wire({"mode": "abcde"}, "mode", S, "header")
    with pytest.raises(WireError, match="mode must be a non-empty string"):
        kind.to_wire("", "mode", S)
    with pytest.raises(WireError, match=r"mode must be one of \('ab', 'abcd'\), got 'abc'"):
        kind.from_wire({"mode": "abc"}, "mode", S, "header")
    with pytest.raises(WireError, match="mode must be a string, got int"):
        kind.to_wire(3, "mode", S)
    assert Str(max_len=3, truncate=True).to_wire("abcdef", "why", S) == "abc"  # cut, not refused
    with pytest.raises(WireError, match="'why' is longer than 3"):  # a receiver refuses what a sender cuts
        Str(max_len=3, truncate=True).from_wire({"why": "abcdef"}, "why", S, "header")


def test_json_dict_sends_plain_json():
    kind = JsonDict()
    sent = kind.to_wire({"a": np.float32(1.5), "b": float("nan"), "c": (np.int8(1), True)}, "data", S)
    assert sent == {"a": 1.5, "b": None, "c": [1, True]}
    with pytest.raises(WireError, match="data must be a dict"):
        kind.to_wire([1], "data", S)
    with pytest.raises(WireError, match="not JSON"):
        kind.to_wire({"x": object()}, "data", S)
    with pytest.raises(WireError, match="payload field 'data' must be dict"):
        kind.from_wire({"data": [1]}, "data", S, "payload")


def test_array_shape_rules_bind_named_sizes_across_arrays():
    first = Array("int8", (Dim("T", at_least=1), "E", 2))
    second = Array("int8", ("E",))
    bound: dict[str, int] = {}
    first.check_shape(np.zeros((3, 4, 2), np.int8), "a", bound, S)
    assert bound == {"T": 3, "E": 4}
    second.check_shape(np.zeros(4, np.int8), "b", bound, S)
    with pytest.raises(WireError, match=r"'b' must have shape \(E,\) with E = 4, got \(5,\)"):
        second.check_shape(np.zeros(5, np.int8), "b", bound, S)
    with pytest.raises(WireError, match=r"'a' must have shape \(T, E, 2\) with T >= 1, got \(0, 4, 2\)"):
        first.check_shape(np.zeros((0, 4, 2), np.int8), "a", {}, S)
    with pytest.raises(WireError, match=r"got \(3, 4, 3\)"):
        first.check_shape(np.zeros((3, 4, 3), np.int8), "a", {}, S)
    with pytest.raises(WireError, match=r"got \(3, 4\)"):
        first.check_shape(np.zeros((3, 4), np.int8), "a", {}, S)


def test_array_fill_needs_its_sizes_known():
    spec = Array("int8", ("T", "E"), fill=-1)
    filled = spec.filled("hints", {"T": 2, "E": 3}, S)
    assert filled.dtype == np.int8 and filled.shape == (2, 3) and (filled == -1).all()
    with pytest.raises(WireError, match="'hints' must be an array, got None"):
        spec.filled("hints", {"T": 2}, S)
    with pytest.raises(WireError, match="'plain' must be an array, got None"):
        Array("int8", ("T",)).filled("plain", {"T": 2}, S)


def test_array_value_rules():
    with pytest.raises(WireError, match="'x' contains NaN or infinity"):
        Array("float32", ("N",), finite=True).check_values(np.array([1, np.inf], np.float32), "x", S, False)
    with pytest.raises(WireError, match=r"x must be in \[0, 3\]; found \[0, 4\]"):
        Array("int8", ("N",), lo=0, hi=3).check_values(np.array([0, 4], np.int8), "x", S, False)
    with pytest.raises(WireError, match=r"x must be non-negative; found \[-1, 0\]"):
        Array("int8", ("N",), lo=0).check_values(np.array([-1, 0], np.int8), "x", S, False)
    with pytest.raises(WireError, match=r"x must be odd ones; found"):
        Array("int8", ("N",), hi=1, range_text="odd ones").check_values(np.array([3], np.int8), "x", S, False)
    with pytest.raises(WireError, match=r"\|x\| must be at most 2; found 3"):
        Array("float32", ("N",), magnitude=2.0).check_values(np.array([1, -3], np.float32), "x", S, False)
    with pytest.raises(WireError, match="'x' holds bytes other than 0 and 1"):
        Array("bool", ("N",)).check_values(np.array([0, 2], np.uint8).view(np.bool_), "x", S, False)
    for spec in (Array("int8", ("N",), lo=0, magnitude=1.0), Array("float32", ("N",), finite=True)):
        spec.check_values(np.zeros(0, np.dtype(spec.dtype)), "empty", S, True)  # nothing to refuse


def test_grids_are_checked_on_decode_only_in_their_view():
    grids = np.full((2, 3, *GRID_SHAPE), 127, np.uint8)
    grids[1, 2, 0, 4, 5] = CURRENT
    explorer = Array("uint8", ("T", "E", *GRID_SHAPE), grids=EXPLORER_VIEW)
    discriminator = Array("uint8", ("T", "E", *GRID_SHAPE), grids=DISCRIMINATOR_VIEW)
    explorer.check_values(grids, "obs", S, decoded=True)
    discriminator.check_values(grids, "obs", S, decoded=False)  # the sender trusts its own grids
    with pytest.raises(WireError, match=r"'obs': grid values must be .*found 63 \(1 cells, the first in grid 5 at row 4"):
        discriminator.check_values(grids, "obs", S, decoded=True)
    grids[0, 0, 0, 0, 0] = 1
    with pytest.raises(WireError, match="found 1 "):
        explorer.check_values(grids, "obs", S, decoded=True)
