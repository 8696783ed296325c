"""The bytes of tandem's Zenoh messages: the JSON header, the packed arrays, and `WireError`.

A message travels as ``(payload, attachment)``. The attachment is a small JSON header that
starts with the schema name and ``SCHEMA_VERSION`` (``{"schema": ..., "v": 1, ...}``); the
payload is the raw C-order bytes of the message's numpy arrays, one after the other in the order
the header's ``arrays`` lists them, zstd-compressed where that pays (occupancy grids shrink about
6x or more). This module knows bytes, JSON and arrays, and nothing of any one message: the
messages declare their fields (`common.transport.fields`), and the one generic encode and decode
(`common.transport.record`) call these helpers.

Decoding trusts nothing in a header: the payload's size is checked before decompressing, and
decompression is capped at the size that the declared shapes imply (a zstd bomb stops there);
the decompressed length must equal what the shapes and dtypes imply.
"""

from __future__ import annotations

import io
import json
import math
from dataclasses import dataclass
from typing import Any

import numpy as np
import zstandard

SCHEMA_VERSION = 1

DEFAULT_MAX_BYTES = 64 * 1024 * 1024  # TransportConfig.max_message_bytes' default
MAX_HEADER_BYTES = 256 * 1024  # a JSON header is a few hundred bytes; metrics a few KB
MAX_ID_LENGTH = 128
MAX_VERSION = 2**53  # weight versions and sequence numbers stay exact in JSON and float64
MAX_DECLARED_ARRAYS = 100_000

COMPRESS_MIN_BYTES = 2048  # below this zstd costs more than it saves
_COMPRESS_LEVEL = 1  # 3-4 ms per 0.9 MB of grids at level 1; higher levels gain ~1%
_COMPRESS_MUST_SAVE = 0.9  # keep the zstd frame only if it is under 90% of the raw bytes


class WireError(ValueError):
    """A message failed validation on encode or decode."""


# --------------------------------------------------------------------------------------------
# Bytes and JSON


def to_bytes(data: Any, what: str) -> bytes:
    """bytes from bytes, bytearray, memoryview, ZBytes (anything with to_bytes) or None."""
    if data is None:
        return b""
    if isinstance(data, bytes):
        return data
    if isinstance(data, (bytearray, memoryview)):
        return bytes(data)
    convert = None if isinstance(data, (int, str)) else getattr(data, "to_bytes", None)
    if callable(convert):
        try:
            out = convert()
        except (TypeError, ValueError, OverflowError):
            out = None
        if isinstance(out, bytes):
            return out
    raise WireError(f"{what} must be bytes, got {type(data).__name__}")


def _reject_constant(name: str) -> Any:
    raise WireError(f"header JSON contains {name}, which is not allowed")


def json_object(raw: bytes, what: str, schema: str) -> dict[str, Any]:
    """`raw` as a JSON object (UTF-8, no NaN or infinity), or a WireError naming `what`."""
    try:
        value = json.loads(raw.decode("utf-8"), parse_constant=_reject_constant)
    except WireError:
        raise
    except (UnicodeDecodeError, json.JSONDecodeError, RecursionError) as error:
        raise WireError(f"{schema}: {what} is not valid JSON: {error}") from None
    if not isinstance(value, dict):
        raise WireError(f"{schema}: {what} must be a JSON object, got {type(value).__name__}")
    return value


def json_bytes(value: dict[str, Any]) -> bytes:
    """The compact JSON every header and JSON payload is written as (no NaN or infinity)."""
    return json.dumps(value, separators=(",", ":"), allow_nan=False).encode("utf-8")


def json_safe(value: Any, depth: int = 0) -> Any:
    """`value` as plain JSON: numpy scalars to Python, NaN and infinity to None."""
    if depth > 16:
        raise WireError("a JSON value nests more than 16 deep")
    if isinstance(value, (bool, np.bool_)):
        return bool(value)
    if isinstance(value, (int, np.integer)):
        return int(value)
    if isinstance(value, (float, np.floating)):
        value = float(value)
        return value if math.isfinite(value) else None
    if value is None or isinstance(value, str):
        return value
    if isinstance(value, dict):
        return {str(k): json_safe(v, depth + 1) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [json_safe(v, depth + 1) for v in value]
    if isinstance(value, np.ndarray) and value.size <= 4096:
        return json_safe(value.tolist(), depth + 1)
    raise WireError(f"a value of type {type(value).__name__} is not JSON")


# --------------------------------------------------------------------------------------------
# The header


def envelope(schema: str) -> dict[str, Any]:
    """The first two entries of every header: which schema, which version of it."""
    return {"schema": schema, "v": SCHEMA_VERSION}


def parse_header(attachment: Any, schema: str) -> dict[str, Any]:
    """The header of a message of `schema`: bounded, valid JSON, of that schema and our version."""
    raw = to_bytes(attachment, "attachment")
    if not raw:
        raise WireError(f"{schema}: missing header (empty attachment)")
    if len(raw) > MAX_HEADER_BYTES:
        raise WireError(f"{schema}: header of {len(raw)} bytes exceeds {MAX_HEADER_BYTES}")
    header = json_object(raw, "header", schema)
    got = header.get("schema")
    if got != schema:
        raise WireError(f"wrong schema: expected {schema!r}, got {got!r}")
    version = header.get("v")
    if "v" not in header:
        raise WireError(f"{schema}: header has no schema version 'v'")
    if type(version) is not int or version != SCHEMA_VERSION:  # 1.0 and true are not 1
        raise WireError(f"{schema}: schema version {version!r} is not ours ({SCHEMA_VERSION})")
    return header


def header_bytes(header: dict[str, Any]) -> bytes:
    raw = json_bytes(header)
    if len(raw) > MAX_HEADER_BYTES:
        raise WireError(f"{header.get('schema')}: header of {len(raw)} bytes exceeds {MAX_HEADER_BYTES}")
    return raw


def get_value(source: dict[str, Any], name: str, kind: type | tuple[type, ...], schema: str,
              where: str = "header") -> Any:
    """`source[name]` if it is of `kind` (an int passes as a float; a boolean only as a bool;
    a float must be finite), else a WireError naming the `where` field."""
    if name not in source:
        raise WireError(f"{schema}: {where} field '{name}' is missing")
    value = source[name]
    kinds = kind if isinstance(kind, tuple) else (kind,)
    if bool not in kinds and isinstance(value, bool):
        raise WireError(f"{schema}: {where} field '{name}' must be {_names(kinds)}, got a boolean")
    if float in kinds and isinstance(value, int) and not isinstance(value, bool):
        value = float(value)
    if not isinstance(value, kinds):
        raise WireError(f"{schema}: {where} field '{name}' must be {_names(kinds)}, got {type(value).__name__}")
    if isinstance(value, float) and not math.isfinite(value):
        raise WireError(f"{schema}: {where} field '{name}' is not finite")
    return value


def _names(kinds: tuple[type, ...]) -> str:
    return " or ".join("null" if k is type(None) else k.__name__ for k in kinds)


def check_bounds(value: int | float, name: str, schema: str, lo: float | None, hi: float | None,
                 where: str = "header") -> None:
    if lo is not None and value < lo:
        raise WireError(f"{schema}: {where} field '{name}' = {value} is below {lo}")
    if hi is not None and value > hi:
        raise WireError(f"{schema}: {where} field '{name}' = {value} is above {hi}")


def get_int(source: dict[str, Any], name: str, schema: str, lo: int | None = None, hi: int | None = None,
            where: str = "header") -> int:
    value = get_value(source, name, int, schema, where)
    check_bounds(value, name, schema, lo, hi, where)
    return value


def get_str(source: dict[str, Any], name: str, schema: str, max_len: int = 4096, allow_empty: bool = True,
            where: str = "header") -> str:
    value = get_value(source, name, str, schema, where)
    if len(value) > max_len:
        raise WireError(f"{schema}: {where} field '{name}' is longer than {max_len} characters")
    if not allow_empty and not value:
        raise WireError(f"{schema}: {where} field '{name}' is empty")
    return value


def common_header(schema: str, sender: str, seq: int) -> dict[str, Any]:
    """The envelope with a sender and its seq, for messages that write their header by hand
    (the robot driver protocol's); declared messages get theirs from their fields."""
    if not isinstance(sender, str) or len(sender) > MAX_ID_LENGTH:
        raise WireError(f"{schema}: sender must be a string of at most {MAX_ID_LENGTH} characters, got {sender!r}")
    if not isinstance(seq, (int, np.integer)) or isinstance(seq, bool) or seq < 0:
        raise WireError(f"{schema}: seq must be a non-negative integer, got {seq!r}")
    return {**envelope(schema), "sender": sender, "seq": int(seq)}


def common_fields(header: dict[str, Any], schema: str) -> dict[str, Any]:
    """sender and seq of a header written by `common_header`."""
    return {
        "sender": get_str(header, "sender", schema, max_len=MAX_ID_LENGTH),
        "seq": get_int(header, "seq", schema, lo=0, hi=MAX_VERSION),
    }


# --------------------------------------------------------------------------------------------
# Arrays


@dataclass(frozen=True)
class _DeclaredArray:
    name: str
    dtype: np.dtype
    shape: tuple[int, ...]

    @property
    def nbytes(self) -> int:
        return math.prod(self.shape) * self.dtype.itemsize


def as_array(value: Any, dtype: str, name: str, schema: str) -> np.ndarray:
    """A C-contiguous array of exactly `dtype`; integer and float casts only when lossless."""
    array = np.asarray(value)
    want = np.dtype(dtype)
    if array.dtype != want:
        kinds_ok = array.dtype.kind in "biu" or (array.dtype.kind == "f" and want.kind == "f")
        if array.size and not kinds_ok:
            raise WireError(f"{schema}: '{name}' must be {want}, got {array.dtype}")
        with np.errstate(all="ignore"):
            cast = array.astype(want)
        if array.size and not np.array_equal(cast, array, equal_nan=want.kind == "f"):
            raise WireError(f"{schema}: '{name}' does not fit in {want} without loss (got {array.dtype})")
        array = cast
    return np.ascontiguousarray(array)


def pack_arrays(arrays: list[tuple[str, np.ndarray]], max_bytes: int, schema: str) -> tuple[bytes, dict[str, Any]]:
    """The payload of `arrays` and the header entries that describe it (codec, raw_nbytes, arrays)."""
    specs = [{"name": n, "dtype": a.dtype.str, "shape": list(a.shape)} for n, a in arrays]
    raw_nbytes = sum(a.nbytes for _, a in arrays)
    if raw_nbytes > max_bytes:
        raise WireError(f"{schema}: {raw_nbytes} bytes of arrays exceed the limit of {max_bytes}")
    raw = b"".join(a.tobytes() for _, a in arrays)
    codec, payload = "raw", raw
    if raw_nbytes >= COMPRESS_MIN_BYTES:
        packed = zstandard.ZstdCompressor(level=_COMPRESS_LEVEL, write_content_size=True).compress(raw)
        if len(packed) < _COMPRESS_MUST_SAVE * raw_nbytes:
            payload, codec = packed, "zstd"
    return payload, {"codec": codec, "raw_nbytes": raw_nbytes, "arrays": specs}


def _declared_arrays(header: dict[str, Any], schema: str) -> list[_DeclaredArray]:
    items = get_value(header, "arrays", list, schema)
    if len(items) > MAX_DECLARED_ARRAYS:
        raise WireError(f"{schema}: header declares {len(items)} arrays")
    declared = []
    for index, item in enumerate(items):
        if not isinstance(item, dict):
            raise WireError(f"{schema}: arrays[{index}] must be an object")
        name, dtype, shape = item.get("name"), item.get("dtype"), item.get("shape")
        if not isinstance(name, str) or not isinstance(dtype, str) or not isinstance(shape, list):
            raise WireError(f"{schema}: arrays[{index}] needs a name, a dtype string and a shape list")
        if len(shape) > 8 or not all(isinstance(d, int) and not isinstance(d, bool) and 0 <= d <= 2**31 for d in shape):
            raise WireError(f"{schema}: array '{name}' has an invalid shape {shape!r}")
        try:
            dt = np.dtype(dtype)
        except TypeError:
            raise WireError(f"{schema}: array '{name}' has an unknown dtype {dtype!r}") from None
        if dt.hasobject or dt.kind not in "biuf" or dt.fields is not None or dt.subdtype is not None:
            raise WireError(f"{schema}: array '{name}' has a dtype {dtype!r} that is not allowed")
        declared.append(_DeclaredArray(name, dt, tuple(shape)))
    return declared


def unpack_arrays(payload: Any, header: dict[str, Any], schema: str, max_bytes: int) -> dict[str, np.ndarray]:
    """Arrays by name; checks sizes before and while decompressing. Arrays are writable."""
    data = to_bytes(payload, "payload")
    if len(data) > max_bytes:
        raise WireError(f"{schema}: payload of {len(data)} bytes exceeds the limit of {max_bytes}")
    declared = _declared_arrays(header, schema)
    expected = 0
    for spec in declared:
        expected += spec.nbytes
        if expected > max_bytes:
            raise WireError(f"{schema}: declared arrays exceed the limit of {max_bytes} bytes")
    raw_nbytes = get_int(header, "raw_nbytes", schema, lo=0)
    if raw_nbytes != expected:
        raise WireError(f"{schema}: raw_nbytes {raw_nbytes} disagrees with the declared arrays ({expected} bytes)")
    codec = get_value(header, "codec", str, schema)
    if codec == "raw":
        if len(data) != expected:
            raise WireError(f"{schema}: payload has {len(data)} bytes, the header implies {expected}")
        buffer = bytearray(data)
    elif codec == "zstd":
        buffer = _decompress_exact(data, expected, schema)
    else:
        raise WireError(f"{schema}: unknown codec {codec!r}")
    out: dict[str, np.ndarray] = {}
    offset = 0
    for spec in declared:
        if spec.name in out:
            raise WireError(f"{schema}: array '{spec.name}' is declared twice")
        count = spec.nbytes // spec.dtype.itemsize
        out[spec.name] = np.frombuffer(buffer, dtype=spec.dtype, count=count, offset=offset).reshape(spec.shape)
        offset += spec.nbytes
    return out


def _decompress_exact(data: bytes, expected: int, schema: str) -> bytearray:
    try:
        content_size = zstandard.frame_content_size(data)
    except zstandard.ZstdError as error:
        raise WireError(f"{schema}: payload is not a zstd frame: {error}") from None
    if content_size >= 0 and content_size != expected:
        raise WireError(f"{schema}: zstd frame holds {content_size} bytes, the header implies {expected}")
    buffer = bytearray(expected)
    try:
        reader = zstandard.ZstdDecompressor().stream_reader(io.BytesIO(data), read_across_frames=False)
        view = memoryview(buffer)
        filled = 0
        while filled < expected:
            got = reader.readinto(view[filled:])
            if not got:
                break
            filled += got
        extra = reader.read(1)
    except zstandard.ZstdError as error:
        raise WireError(f"{schema}: corrupt zstd payload: {error}") from None
    if filled != expected or extra:
        more = "more than" if extra else f"only {filled} of"
        raise WireError(f"{schema}: payload decompresses to {more} the {expected} bytes the header implies")
    return buffer
