"""The generic codec of common.transport.record, on messages declared here for the purpose: a
message declared with fields round-trips, travels in declaration order, and every declared check
refuses bad input on the side that makes it."""

from __future__ import annotations

import json
from dataclasses import dataclass
from typing import Any, ClassVar

import numpy as np
import pytest
import zstandard

from common.sim.grid import CURRENT, GRID_SHAPE
from common.transport.codec import WireError
from common.transport.fields import (
    EXPLORER_VIEW,
    Array,
    Blob,
    Dim,
    Float,
    Inline,
    Int,
    JsonDict,
    MessageList,
    Str,
    wire,
)
from common.transport.record import Message, WireRecord, layout_of
from tests.common.transport.samples import DELETE, array_specs, realistic_grids, tamper

VALIDATED: list[tuple[str, bool]] = []  # (schema, decoded) of every validate() call


@dataclass(kw_only=True, eq=False)
class Probe(Message):
    SCHEMA: ClassVar[str] = "test.Probe"
    count: int = wire(Int(1, 10))
    mode: str = wire(Str(max_len=8, choices=("a", "b")), default="a")
    note: str = wire(Str(max_len=5, truncate=True), default="")
    ratio: float = wire(Float(lo=0.0), default=0.5)
    extra: dict = wire(JsonDict(), default_factory=dict)
    grids: np.ndarray = wire(Array("uint8", ("N", *GRID_SHAPE), grids=EXPLORER_VIEW))
    scores: np.ndarray = wire(Array("float32", ("N",), finite=True, magnitude=10.0))
    flags: np.ndarray = wire(Array("bool", ("N",)))
    steps: np.ndarray = wire(Array("int16", ("N", Dim("K", at_least=2)), lo=0, hi=9))
    hints: np.ndarray | None = wire(Array("int8", ("N", "K"), fill=-1), default=None)
    local_only: str = "not sent"  # no wire(): stays in the process

    @classmethod
    def validate(cls, values: dict[str, Any], schema: str, decoded: bool) -> None:
        VALIDATED.append((schema, decoded))
        if values["count"] > len(values["scores"]):
            raise WireError(f"{schema}: count {values['count']} exceeds the {len(values['scores'])} scores")


def make_probe(n: int = 3, **changes: Any) -> Probe:
    probe = Probe(count=2, mode="b", note="hi", ratio=0.25, extra={"k": np.int64(1)}, grids=realistic_grids(n, marker=True),
                  scores=np.linspace(-1, 1, n, dtype=np.float32), flags=np.arange(n) % 2 == 0,
                  steps=np.arange(2 * n, dtype=np.int16).reshape(n, 2) % 10, sender="probe-1", seq=4)
    return probe.replace(**changes)


@dataclass(kw_only=True)
class Tag(Message):
    SCHEMA: ClassVar[str] = "test.Tag"
    label: str = wire(Str(max_len=8))


@dataclass(kw_only=True, eq=False)
class Tagged(WireRecord):
    SCHEMA: ClassVar[str] = "test.Tagged"
    tag: Tag = wire(Inline(Tag))
    blob: bytes = wire(Blob())


@dataclass(kw_only=True)
class Note(Message):
    SCHEMA: ClassVar[str] = "test.Note"
    MAX_BODY_BYTES: ClassVar[int] = 64
    text: str = wire(Str(), body=True)
    weight: float = wire(Float(), body=True, default=1.0)


@dataclass(kw_only=True, eq=False)
class Bundle(Message):
    SCHEMA: ClassVar[str] = "test.Bundle"
    WIRE_CONSTANTS: ClassVar[tuple[tuple[str, Any], ...]] = (("legacy", 0),)
    status: str = wire(Str(choices=("ok", "empty")), default="ok")
    probes: list[Probe] = wire(MessageList(Probe), default_factory=list)

    @classmethod
    def validate_header(cls, values: dict[str, Any], schema: str) -> None:
        if (values["status"] == "ok") != bool(values["probes"]):
            raise WireError(f"{schema}: status {values['status']!r} with {len(values['probes'])} probes")


def test_a_declared_message_round_trips_in_declaration_order():
    VALIDATED.clear()
    probe = make_probe(note="longer than five")
    payload, attachment = probe.encode()
    header = json.loads(attachment)
    assert list(header) == ["schema", "v", "sender", "seq", "count", "mode", "note", "ratio", "extra",
                            "codec", "raw_nbytes", "arrays"]
    assert [a["name"] for a in header["arrays"]] == ["grids", "scores", "flags", "steps", "hints"]
    assert header["note"] == "longe" and header["extra"] == {"k": 1}
    back = Probe.decode(payload, attachment)
    assert (back.sender, back.seq, back.count, back.mode, back.note, back.ratio) == ("probe-1", 4, 2, "b", "longe", 0.25)
    for name in ("grids", "scores", "flags", "steps"):
        np.testing.assert_array_equal(getattr(back, name), getattr(probe, name))
        assert getattr(back, name).dtype == np.dtype(dict(layout_of(Probe).arrays)[name].dtype)
    assert back.hints.shape == (3, 2) and (back.hints == -1).all()  # None went as its fill
    assert back.local_only == "not sent"
    assert VALIDATED == [("test.Probe", False), ("test.Probe", True)]


@pytest.mark.parametrize("changes, match", [
    ({"count": 0}, r"count must be an integer in \[1, 10\]"),
    ({"count": True}, "count must be an integer"),
    ({"mode": "c"}, "mode must be one of"),
    ({"ratio": -1.0}, "ratio must be a finite number >= 0.0"),
    ({"ratio": float("nan")}, "ratio must be a finite number"),
    ({"extra": ["x"]}, "extra must be a dict"),
    ({"sender": "x" * 200}, "sender is longer than 128"),
    ({"seq": -1}, "seq must be an integer"),
    ({"grids": np.zeros((3, 1, 60, 60), np.float32)}, "'grids' must be uint8"),
    ({"scores": np.zeros(4, np.float32)}, r"'scores' must have shape \(N,\) with N = 3, got \(4,\)"),
    ({"scores": np.array([0, np.nan, 0], np.float32)}, "'scores' contains NaN"),
    ({"scores": np.array([0, 11, 0], np.float32)}, r"\|scores\| must be at most 10"),
    ({"scores": np.array([1, 2, 0.1], np.float64)}, "does not fit in float32 without loss"),
    ({"flags": np.array([0, 2, 1], np.uint8).view(np.bool_)}, "'flags' holds bytes other than 0 and 1"),
    ({"steps": np.zeros((3, 1), np.int16)}, r"'steps' must have shape \(N, K\) with K >= 2, N = 3"),
    ({"steps": np.full((3, 2), 10, np.int16)}, r"steps must be in \[0, 9\]"),
    ({"hints": np.zeros((3, 3), np.int8)}, r"'hints' must have shape \(N, K\) with N = 3, K = 2"),
    ({"count": 5}, "count 5 exceeds the 3 scores"),  # the message's own rule
])
def test_every_declared_check_refuses_on_encode(changes, match):
    with pytest.raises(WireError, match=match):
        make_probe(**changes).encode()


def test_grids_are_left_to_the_receiver():
    grids = realistic_grids(3, marker=True)
    grids[2, 0, 7, 7] = 1
    payload, attachment = make_probe(grids=grids).encode()  # the sender trusts its own grids
    with pytest.raises(WireError, match=r"test.Probe: 'grids': grid values must be .*found 1 \(1 cells, the first in grid 2"):
        Probe.decode(payload, attachment)


@pytest.mark.parametrize("changes, match", [
    ({"count": 11}, "header field 'count' = 11 is above 10"),
    ({"count": DELETE}, "header field 'count' is missing"),
    ({"mode": "c"}, "mode must be one of"),
    ({"ratio": "0.5"}, "header field 'ratio' must be float, got str"),
    ({"note": "x" * 6}, "'note' is longer than 5"),
    ({"extra": 3}, "header field 'extra' must be dict"),
    ({"seq": 2**60}, "'seq' = .* is above"),
])
def test_every_declared_check_refuses_on_decode(changes, match):
    payload, attachment = make_probe().encode()
    with pytest.raises(WireError, match=match):
        Probe.decode(payload, tamper(attachment, **changes))


def test_decode_refuses_arrays_missing_mistyped_or_undeclared():
    payload, attachment = make_probe().encode()
    header = json.loads(attachment)
    raw = zstandard.ZstdDecompressor().decompress(payload) if header["codec"] == "zstd" else payload
    raw_header = tamper(attachment, codec="raw")
    specs = array_specs(attachment)
    assert len(Probe.decode(raw, raw_header).scores) == 3

    renamed = [dict(s) for s in specs]
    renamed[1]["name"] = "points"
    with pytest.raises(WireError, match=r"unexpected arrays \['points'\]"):
        Probe.decode(raw, tamper(raw_header, arrays=renamed))
    hints_bytes = 3 * 2  # the last array, int8 (N, K)
    with pytest.raises(WireError, match="array 'hints' is missing"):
        Probe.decode(raw[:-hints_bytes], tamper(raw_header, arrays=specs[:-1], raw_nbytes=len(raw) - hints_bytes))
    mistyped = [dict(s) for s in specs]
    mistyped[3]["dtype"] = "<u2"  # steps as uint16: same size, wrong type
    with pytest.raises(WireError, match="array 'steps' must be int16, got uint16"):
        Probe.decode(raw, tamper(raw_header, arrays=mistyped))


def test_inline_message_and_blob_payload():
    tagged = Tagged(tag=Tag(label="red", sender="t", seq=3), blob=b"\x00\x01" * 10)
    payload, attachment = tagged.encode()
    assert payload == tagged.blob  # the blob goes as it is
    assert json.loads(attachment) == {"schema": "test.Tagged", "v": 1, "sender": "t", "seq": 3, "label": "red"}
    back = Tagged.decode(payload, attachment)
    assert back.tag == tagged.tag and back.blob == tagged.blob
    with pytest.raises(WireError, match="exceeds the limit of 10"):
        Tagged.decode(payload, attachment, max_bytes=10)
    with pytest.raises(WireError, match="20 bytes of blob exceed the limit of 10"):
        tagged.encode(max_bytes=10)
    with pytest.raises(WireError, match="tag must be a Tag"):
        Tagged(tag="red", blob=b"").encode()
    with pytest.raises(WireError, match="test.Tagged: label is longer than 8"):
        Tagged(tag=Tag(label="x" * 9), blob=b"").encode()
    with pytest.raises(WireError, match="blob must be bytes"):
        Tagged(tag=Tag(label="red"), blob=12).encode()


def test_a_header_only_message_carries_no_payload():
    payload, attachment = Tag(label="red").encode()
    assert payload == b"" and Tag.decode(None, attachment) == Tag(label="red")
    with pytest.raises(WireError, match="a Tag carries no payload"):
        Tag.decode(b"x", attachment)
    with pytest.raises(WireError, match="wrong schema"):
        Tagged.decode(b"", attachment)


def test_body_fields_travel_as_a_json_payload():
    note = Note(text="hello", weight=2.5, sender="n")
    payload, attachment = note.encode()
    assert json.loads(payload) == {"text": "hello", "weight": 2.5}
    assert list(json.loads(attachment)) == ["schema", "v", "sender", "seq"]
    assert Note.decode(payload, attachment) == note
    with pytest.raises(WireError, match="bytes of payload exceed 64"):
        Note(text="x" * 100).encode()
    with pytest.raises(WireError, match="payload of 65 bytes exceeds 64"):
        Note.decode(b" " * 65, attachment)
    with pytest.raises(WireError, match="payload field 'text' is missing"):
        Note.decode(b'{"weight": 1}', attachment)
    with pytest.raises(WireError, match="payload is not valid JSON"):
        Note.decode(b"{oops", attachment)


def test_a_message_list_carries_each_message_with_its_own_checks():
    VALIDATED.clear()
    bundle = Bundle(probes=[make_probe(3), make_probe(2, count=1, sender="probe-2", seq=9)], sender="b")
    payload, attachment = bundle.encode()
    header = json.loads(attachment)
    assert list(header) == ["schema", "v", "sender", "seq", "status", "probes", "legacy", "codec", "raw_nbytes", "arrays"]
    assert header["probes"][1] == {"sender": "probe-2", "seq": 9, "count": 1, "mode": "b", "note": "hi", "ratio": 0.25,
                                   "extra": {"k": 1}}
    assert [a["name"] for a in header["arrays"]][:2] == ["0/grids", "0/scores"]
    back = Bundle.decode(payload, attachment)
    assert [(p.sender, p.seq, len(p.scores)) for p in back.probes] == [("probe-1", 4, 3), ("probe-2", 9, 2)]
    np.testing.assert_array_equal(back.probes[1].grids, bundle.probes[1].grids)
    assert ("test.Bundle probes[1]", True) in VALIDATED and ("test.Probe", False) in VALIDATED
    assert Bundle.decode(*Bundle(status="empty").encode()).probes == []

    with pytest.raises(WireError, match="probes\\[0\\] is not a Probe"):
        Bundle(probes=[Tag(label="x")]).encode()
    with pytest.raises(WireError, match="status 'ok' with 0 probes"):  # validate_header, before any array
        Bundle.decode(payload, tamper(attachment, probes=[]))
    with pytest.raises(WireError, match=r"probes\[1\] must be an object"):
        Bundle.decode(payload, tamper(attachment, probes=[header["probes"][0], 3]))
    items = [dict(item) for item in header["probes"]]
    items[1]["count"] = 0
    with pytest.raises(WireError, match=r"test.Bundle probes\[1\]: header field 'count' = 0 is below 1"):
        Bundle.decode(payload, tamper(attachment, probes=items))
    items[1]["count"] = 3  # more than its 2 scores: the listed message's own rule
    with pytest.raises(WireError, match=r"test.Bundle probes\[1\]: count 3 exceeds the 2 scores"):
        Bundle.decode(payload, tamper(attachment, probes=items))
    with pytest.raises(WireError, match=r"unexpected arrays \['1/flags'"):
        Bundle.decode(payload, tamper(attachment, probes=header["probes"][:1]))


def test_wire_constants_travel_and_are_required():
    payload, attachment = Bundle(status="empty").encode()
    assert json.loads(attachment)["legacy"] == 0
    for wrong, match in ((DELETE, "'legacy' is missing"), (1, "'legacy' must be 0, got 1"), (False, "must be 0, got False")):
        with pytest.raises(WireError, match=match):
            Bundle.decode(payload, tamper(attachment, legacy=wrong))


def test_a_payload_holds_one_kind_of_thing():
    @dataclass(kw_only=True)
    class Muddled(WireRecord):
        SCHEMA: ClassVar[str] = "test.Muddled"
        blob: bytes = wire(Blob())
        values: np.ndarray = wire(Array("int8", ("N",)))

    with pytest.raises(TypeError, match="arrays, a JSON body or one blob"):
        Muddled(blob=b"", values=np.zeros(1, np.int8)).encode()


def test_grids_with_the_marker_pass_in_the_explorers_view():
    grids = realistic_grids(2)
    grids[0, 0, 0, 0] = CURRENT
    assert Probe.decode(*make_probe(2, grids=grids, count=1).encode()).grids[0, 0, 0, 0] == CURRENT
