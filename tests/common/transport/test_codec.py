"""The bytes of common.transport.codec: headers, array packing and compression, and every refusal
of a malformed header or payload (shown through a GridBatch, as a receiver meets them)."""

from __future__ import annotations

import json

import numpy as np
import pytest
import zstandard

from common.transport.codec import (
    SCHEMA_VERSION,
    WireError,
    json_safe,
    pack_arrays,
    parse_header,
    to_bytes,
    unpack_arrays,
)
from common.transport.messages import GridBatch, Segment
from tests.common.transport.samples import DELETE, array_specs, make_grid_batch, tamper


@pytest.mark.parametrize(
    "attachment, match",
    [
        (b"", "missing header"),
        (None, "missing header"),
        (b"\xff\xfe\x00garbage", "not valid JSON"),
        (b"{not json", "not valid JSON"),
        (b"[1, 2, 3]", "JSON object"),
        (b'{"schema": "tandem.GridBatch", "v": NaN}', "NaN"),
        (b"x" * 300_000, "exceeds"),
        (b"[" * 100_000 + b"]" * 100_000, "JSON"),
    ],
)
def test_garbage_headers(attachment, match):
    with pytest.raises(WireError, match=match):
        GridBatch.decode(b"payload", attachment)


def test_wrong_schema_and_version():
    payload, attachment = make_grid_batch(4).encode()
    with pytest.raises(WireError, match="wrong schema"):
        Segment.decode(payload, attachment)
    with pytest.raises(WireError, match="wrong schema"):
        GridBatch.decode(payload, tamper(attachment, schema="tandem.Other"))
    with pytest.raises(WireError, match="no schema version"):
        GridBatch.decode(payload, tamper(attachment, v=DELETE))
    with pytest.raises(WireError, match="version 2 is not ours"):
        GridBatch.decode(payload, tamper(attachment, v=SCHEMA_VERSION + 1))
    with pytest.raises(WireError, match="not ours"):
        GridBatch.decode(payload, tamper(attachment, v="1"))


def test_schema_version_must_be_the_integer_itself():
    """Issue 10, finding 7: a header with "v": 1.0 (or true) was accepted as version 1."""
    payload, attachment = make_grid_batch(4).encode()
    for version in (1.0, True):
        with pytest.raises(WireError, match="not ours"):
            GridBatch.decode(payload, tamper(attachment, v=version))
    assert len(GridBatch.decode(payload, tamper(attachment, v=1))) == 4


@pytest.mark.parametrize("field", ["sender", "seq", "num_classes", "object_set", "explorer_version", "codec", "raw_nbytes", "arrays"])
def test_missing_header_fields(field):
    payload, attachment = make_grid_batch(4).encode()
    with pytest.raises(WireError, match=field):
        GridBatch.decode(payload, tamper(attachment, **{field: DELETE}))


@pytest.mark.parametrize(
    "changes, match",
    [
        ({"seq": -1}, "below 0"),
        ({"seq": "3"}, "must be int"),
        ({"seq": True}, "boolean"),
        ({"num_classes": 0}, "below 1"),
        ({"codec": "lz4"}, "unknown codec"),
        ({"raw_nbytes": 12}, "disagrees"),
        ({"sender": "x" * 500}, "longer"),
    ],
)
def test_bad_header_values(changes, match):
    payload, attachment = make_grid_batch(4).encode()
    with pytest.raises(WireError, match=match):
        GridBatch.decode(payload, tamper(attachment, **changes))


def test_oversized_payloads_and_zstd_bombs():
    batch = make_grid_batch(64)
    payload, attachment = batch.encode()
    with pytest.raises(WireError, match="exceeds the limit"):
        GridBatch.decode(payload, attachment, max_bytes=len(payload) - 1)
    # compressed payload fits, but what it declares to decompress to does not
    with pytest.raises(WireError, match="exceed the limit"):
        GridBatch.decode(payload, attachment, max_bytes=len(payload) + 10)
    with pytest.raises(WireError, match="exceed the limit"):
        batch.encode(max_bytes=1000)

    # Bomb 1: a tiny frame that inflates to 200 MB, behind a header declaring 4 grids.
    small = make_grid_batch(4)
    _, small_header = small.encode()
    bomb = zstandard.ZstdCompressor(level=1).compress(bytes(200_000_000))
    assert len(bomb) < 100_000
    with pytest.raises(WireError, match="zstd frame holds 200000000 bytes"):
        GridBatch.decode(bomb, small_header)
    # Bomb 2: the same without a content size in the frame: decompression stops at the cap.
    streamed = zstandard.ZstdCompressor(level=1, write_content_size=False).compress(bytes(200_000_000))
    with pytest.raises(WireError, match="more than the"):
        GridBatch.decode(streamed, small_header)
    # Bomb 3: the header itself declares a huge shape.
    huge = array_specs(small_header)
    huge[0]["shape"] = [2_000_000, 1, 60, 60]
    with pytest.raises(WireError, match="exceed the limit"):
        GridBatch.decode(bomb, tamper(small_header, arrays=huge))


def test_truncated_corrupt_and_padded_payloads():
    payload, attachment = make_grid_batch(8).encode()
    with pytest.raises(WireError, match="corrupt zstd|not a zstd|decompresses"):
        GridBatch.decode(payload[: len(payload) // 2], attachment)
    with pytest.raises(WireError, match="not a zstd frame|corrupt"):
        GridBatch.decode(b"\x00" * 64, attachment)
    with pytest.raises(WireError, match="more than"):
        GridBatch.decode(payload + zstandard.ZstdCompressor().compress(b"extra"), attachment)
    raw_header = tamper(attachment, codec="raw")
    raw = zstandard.ZstdDecompressor().decompress(payload)
    with pytest.raises(WireError, match="payload has"):
        GridBatch.decode(raw[:-1], raw_header)
    with pytest.raises(WireError, match="payload has"):
        GridBatch.decode(raw + b"\x00", raw_header)
    with pytest.raises(WireError, match="must be bytes"):
        GridBatch.decode(12345, attachment)


# ------------------------------------------------------------------------------------------
# The helpers themselves


def test_to_bytes_takes_what_zenoh_hands_over():
    class FakeZBytes:
        def to_bytes(self) -> bytes:
            return b"zb"

    assert to_bytes(None, "x") == b"" and to_bytes(bytearray(b"ab"), "x") == b"ab"
    assert to_bytes(memoryview(b"cd"), "x") == b"cd" and to_bytes(FakeZBytes(), "x") == b"zb"
    for bad in (3, "text", object()):
        with pytest.raises(WireError, match="x must be bytes"):
            to_bytes(bad, "x")


def test_arrays_pack_in_order_and_compress_only_where_it_pays():
    small = [("a", np.arange(10, dtype=np.int16)), ("b", np.ones((2, 3), bool))]
    payload, packing = pack_arrays(small, 1 << 20, "test.Pack")
    assert packing == {"codec": "raw", "raw_nbytes": 26, "arrays": [{"name": "a", "dtype": "<i2", "shape": [10]},
                                                                     {"name": "b", "dtype": "|b1", "shape": [2, 3]}]}
    assert payload == small[0][1].tobytes() + small[1][1].tobytes()  # under 2 KB: never compressed
    zeros = [("z", np.zeros(4096, np.uint8))]
    payload, packing = pack_arrays(zeros, 1 << 20, "test.Pack")
    assert packing["codec"] == "zstd" and len(payload) < 100
    noise = [("n", np.random.default_rng(0).integers(0, 256, 4096, dtype=np.uint8))]
    payload, packing = pack_arrays(noise, 1 << 20, "test.Pack")
    assert packing["codec"] == "raw" and payload == noise[0][1].tobytes()  # zstd would not save 10%
    for arrays in (small, zeros, noise):
        payload, packing = pack_arrays(arrays, 1 << 20, "test.Pack")
        back = unpack_arrays(payload, packing, "test.Pack", 1 << 20)
        assert list(back) == [name for name, _ in arrays]
        for name, array in arrays:
            np.testing.assert_array_equal(back[name], array)
            assert back[name].dtype == array.dtype and back[name].flags.writeable
    with pytest.raises(WireError, match="4096 bytes of arrays exceed the limit of 100"):
        pack_arrays(zeros, 100, "test.Pack")


def test_declared_arrays_are_checked_before_any_byte_is_read():
    payload, packing = pack_arrays([("a", np.arange(4, dtype=np.int32))], 1 << 20, "test.Pack")
    spec = packing["arrays"][0]
    cases = [
        ([spec, spec], "declared twice", 32),
        ([{**spec, "dtype": "not a dtype"}], "unknown dtype", 16),
        ([{**spec, "dtype": "<c8"}], "not allowed", 16),
        ([{**spec, "shape": [True, 4]}], "invalid shape", 16),
        ([{**spec, "shape": [1] * 9}], "invalid shape", 16),
        (["a"], r"arrays\[0\] must be an object", 16),
        ([{"name": "a", "shape": [4]}], "needs a name, a dtype string and a shape list", 16),
        ([spec] * 100_001, "declares 100001 arrays", 16),
    ]
    for arrays, match, raw_nbytes in cases:
        with pytest.raises(WireError, match=match):
            unpack_arrays(payload + payload if raw_nbytes == 32 else payload,
                          {**packing, "arrays": arrays, "raw_nbytes": raw_nbytes}, "test.Pack", 1 << 30)


def test_json_safe_makes_plain_json():
    assert json_safe({"a": np.float32(0.5), 1: [np.int64(2), np.bool_(True), float("inf")], "c": np.arange(3)}) == \
        {"a": 0.5, "1": [2, True, None], "c": [0, 1, 2]}
    nested: list = []
    deep = nested
    for _ in range(20):
        deep.append([])
        deep = deep[0]
    with pytest.raises(WireError, match="nests more than 16 deep"):
        json_safe(nested)
    with pytest.raises(WireError, match="of type set is not JSON"):
        json_safe({1, 2})


def test_parse_header_returns_the_whole_header():
    _, attachment = make_grid_batch(2).encode()
    header = parse_header(bytearray(attachment), "tandem.GridBatch")
    assert header["schema"] == "tandem.GridBatch" and header["v"] == SCHEMA_VERSION and header["seq"] == 7
    with pytest.raises(WireError, match="wrong schema: expected 'tandem.Segment'"):
        parse_header(attachment, Segment.SCHEMA)
