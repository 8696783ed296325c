"""Key expressions and message schemas of tandem's Zenoh traffic, in one place.

Every message is a dataclass with ``encode() -> (payload, attachment)`` and a classmethod
``decode(payload, attachment) -> message``. The attachment is a small JSON header (schema name,
``SCHEMA_VERSION``, sender id, sequence number, shapes, dtypes, versions, lengths); the payload
is the raw C-order bytes of the message's numpy arrays, one after the other in the order the
schema lists them, zstd-compressed where that pays (occupancy grids shrink about 6x or more).

Decoding validates everything before building a message and raises `WireError` naming what is
wrong: the schema, its version, the JSON, missing or mistyped fields, shapes, dtypes, lengths,
values outside the grid encoding, labels out of range, NaN where none is allowed, and sizes. The
payload's size is checked before decompressing, and decompression is capped at the size that the
declared shapes imply (a zstd bomb stops there). Sizes in the header are never trusted: the
decompressed length must equal what the shapes and dtypes imply. Grids are checked by the one
grid check, `common.sim.grid.as_grid_batch`, when decoded; encode() converts arrays to the schema's
dtypes (refusing lossy casts); a GridBatch's or a Segment's encode() trusts the sender's grids.

The robot driver protocol's messages live beside these in `common.transport.driver_wire` (with
the same header rules); their keys are here. Keys live under ``tandem/<run>/``; see `Keys`. What each service may say in its `Metrics` is
declared in `common.transport.metrics_schema`, one record per service.
"""

from __future__ import annotations

import dataclasses
import hashlib
import io
import json
import math
import time
from dataclasses import dataclass, field
from typing import Any, ClassVar

import numpy as np
import zstandard

from common.sim.grid import GRID_SHAPE, NUM_MOVES, GridFormatError, as_grid_batch
from common.transport import metrics_schema

SCHEMA_VERSION = 1

DEFAULT_MAX_BYTES = 64 * 1024 * 1024  # TransportConfig.max_message_bytes' default
MAX_HEADER_BYTES = 256 * 1024  # a JSON header is a few hundred bytes; metrics a few KB
MAX_ID_LENGTH = 128
WEIGHT_KINDS = ("explorer", "discriminator")
SPLITS = ("train", "holdout")
REPLY_STATUSES = ("ok", "not_ready", "empty", "error")

# Sane bounds of a PPO segment's numbers: the paper's reward is 0 or 1, so a value (a discounted
# return) stays within REWARD_BOUND / (1 - gamma); a sampled move of log-probability below
# LOGPROB_MIN (a chance of e**-100) is never drawn. Anything outside is corrupt or hostile: one
# reward of 3e38 turned a learner's weights to NaN.
REWARD_BOUND = 100.0
VALUE_BOUND = 1e4
LOGPROB_MIN = -100.0
MAX_VERSION = 2**53  # weight versions and sequence numbers stay exact in JSON and float64

_COMPRESS_MIN_BYTES = 2048  # below this zstd costs more than it saves
_COMPRESS_LEVEL = 1  # 3-4 ms per 0.9 MB of grids at level 1; higher levels gain ~1%
_FORBIDDEN_KEY_CHARS = set("/*$?#@ \t\r\n")


class WireError(ValueError):
    """A message failed validation on encode or decode."""


# --------------------------------------------------------------------------------------------
# Keys


def _check_chunk(value: str, what: str) -> str:
    if not isinstance(value, str) or not value:
        raise WireError(f"{what} must be a non-empty string, got {value!r}")
    if len(value) > MAX_ID_LENGTH:
        raise WireError(f"{what} is longer than {MAX_ID_LENGTH} characters: {value[:40]!r}...")
    bad = sorted(set(value) & _FORBIDDEN_KEY_CHARS)
    if bad:
        raise WireError(f"{what} {value!r} contains characters not allowed in a key chunk: {bad}")
    return value


class Keys:
    """Every key expression of one run, all under ``tandem/<run>/``.

    >>> keys = Keys("demo")
    >>> keys.grids, keys.weights_notice("explorer"), keys.alive("actor", "3")
    ('tandem/demo/data/grids', 'tandem/demo/weights/explorer/notice', 'tandem/demo/alive/actor/3')
    """

    def __init__(self, run: str = "default") -> None:
        self.run = _check_chunk(run, "run name")
        self.prefix = f"tandem/{run}"
        self.grids = f"{self.prefix}/data/grids"  # GridBatch, actor -> buffer
        self.segments = f"{self.prefix}/data/segments"  # Segment, actor -> buffer
        self.buffer_sample = f"{self.prefix}/buffer/sample"  # queryable: SampleRequest -> SampleReply
        self.buffer_segments = f"{self.prefix}/buffer/segments"  # queryable: SegmentRequest -> SegmentReply
        self.metrics_all = f"{self.prefix}/metrics/**"
        self.alive_all = f"{self.prefix}/alive/**"
        self.control_all = f"{self.prefix}/control/**"
        self.weights_all = f"{self.prefix}/weights/**"

    def weights_notice(self, kind: str) -> str:
        """Small WeightsNotice messages: the latest version of `kind`."""
        return f"{self.prefix}/weights/{_check_kind(kind)}/notice"

    def weights_serve(self, kind: str) -> str:
        """The queryable that answers with the latest Weights of `kind`."""
        return f"{self.prefix}/weights/{_check_kind(kind)}/serve"

    def weights_version(self, kind: str) -> str:
        """The queryable that answers with the latest WeightsNotice of `kind` alone: the version,
        confirmed by the session that serves it, for those that need no weights."""
        return f"{self.prefix}/weights/{_check_kind(kind)}/version"

    def metrics(self, service: str, id: str) -> str:
        return f"{self.prefix}/metrics/{_check_chunk(service, 'service')}/{_check_chunk(id, 'id')}"

    def alive(self, service: str, id: str) -> str:
        return f"{self.prefix}/alive/{_check_chunk(service, 'service')}/{_check_chunk(id, 'id')}"

    def alive_of(self, service: str) -> str:
        return f"{self.prefix}/alive/{_check_chunk(service, 'service')}/*"

    def control(self, what: str) -> str:
        return f"{self.prefix}/control/{_check_chunk(what, 'control name')}"

    # The robot driver protocol (messages in common.transport.driver_wire), one driver per name:
    # `tandem robot run` queries them, a driver (`tandem robot serve-sim`, a real arm's) serves them.
    def robot_command(self, driver: str) -> str:
        """Queryable: TrialStart -> TrialReady and MoveCommand -> MoveReply, served in order."""
        return f"{self.prefix}/robot/{_check_chunk(driver, 'driver name')}/command"

    def robot_heartbeat(self, driver: str) -> str:
        """Queryable: Heartbeat -> DriverStatus."""
        return f"{self.prefix}/robot/{_check_chunk(driver, 'driver name')}/heartbeat"

    def robot_stop(self, driver: str) -> str:
        """Queryable: EmergencyStop -> StopAck, apart from the commands so it never waits behind a move."""
        return f"{self.prefix}/robot/{_check_chunk(driver, 'driver name')}/stop"

    def _parse_two(self, key: str, section: str) -> tuple[str, str] | None:
        head = f"{self.prefix}/{section}/"
        key = str(key)
        if not key.startswith(head):
            return None
        rest = key[len(head) :].split("/")
        if len(rest) != 2 or not rest[0] or not rest[1]:
            return None
        return rest[0], rest[1]

    def parse_alive(self, key: str) -> tuple[str, str] | None:
        """(service, id) of an alive/<service>/<id> key, or None for any other key."""
        return self._parse_two(key, "alive")

    def __repr__(self) -> str:
        return f"Keys({self.run!r})"


def _check_kind(kind: str) -> str:
    if kind not in WEIGHT_KINDS:
        raise WireError(f"weights kind must be one of {WEIGHT_KINDS}, got {kind!r}")
    return kind


# --------------------------------------------------------------------------------------------
# Header helpers


def _to_bytes(data: Any, what: str) -> bytes:
    """bytes from bytes, bytearray, memoryview, ZBytes (anything with to_bytes) or None."""
    if data is None:
        return b""
    if isinstance(data, bytes):
        return data
    if isinstance(data, (bytearray, memoryview)):
        return bytes(data)
    to_bytes = None if isinstance(data, (int, str)) else getattr(data, "to_bytes", None)
    if callable(to_bytes):
        try:
            out = to_bytes()
        except (TypeError, ValueError, OverflowError):
            out = None
        if isinstance(out, bytes):
            return out
    raise WireError(f"{what} must be bytes, got {type(data).__name__}")


def _reject_constant(name: str) -> Any:
    raise WireError(f"header JSON contains {name}, which is not allowed")


def _json_object(raw: bytes, what: str, schema: str) -> dict[str, Any]:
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


def _parse_header(attachment: Any, schema: str) -> dict[str, Any]:
    raw = _to_bytes(attachment, "attachment")
    if not raw:
        raise WireError(f"{schema}: missing header (empty attachment)")
    if len(raw) > MAX_HEADER_BYTES:
        raise WireError(f"{schema}: header of {len(raw)} bytes exceeds {MAX_HEADER_BYTES}")
    header = _json_object(raw, "header", schema)
    got = header.get("schema")
    if got != schema:
        raise WireError(f"wrong schema: expected {schema!r}, got {got!r}")
    version = header.get("v")
    if "v" not in header:
        raise WireError(f"{schema}: header has no schema version 'v'")
    if type(version) is not int or version != SCHEMA_VERSION:  # 1.0 and true are not 1
        raise WireError(f"{schema}: schema version {version!r} is not ours ({SCHEMA_VERSION})")
    return header


def _header_bytes(header: dict[str, Any]) -> bytes:
    raw = json.dumps(header, separators=(",", ":"), allow_nan=False).encode("utf-8")
    if len(raw) > MAX_HEADER_BYTES:
        raise WireError(f"{header.get('schema')}: header of {len(raw)} bytes exceeds {MAX_HEADER_BYTES}")
    return raw


def _get(header: dict[str, Any], name: str, kind: type | tuple[type, ...], schema: str) -> Any:
    if name not in header:
        raise WireError(f"{schema}: header field '{name}' is missing")
    value = header[name]
    kinds = kind if isinstance(kind, tuple) else (kind,)
    if bool not in kinds and isinstance(value, bool):
        raise WireError(f"{schema}: header field '{name}' must be {_names(kinds)}, got a boolean")
    if float in kinds and isinstance(value, int) and not isinstance(value, bool):
        value = float(value)
    if not isinstance(value, kinds):
        raise WireError(f"{schema}: header field '{name}' must be {_names(kinds)}, got {type(value).__name__}")
    if isinstance(value, float) and not math.isfinite(value):
        raise WireError(f"{schema}: header field '{name}' is not finite")
    return value


def _names(kinds: tuple[type, ...]) -> str:
    return " or ".join("null" if k is type(None) else k.__name__ for k in kinds)


def _get_int(header: dict[str, Any], name: str, schema: str, lo: int | None = None, hi: int | None = None) -> int:
    value = _get(header, name, int, schema)
    if lo is not None and value < lo:
        raise WireError(f"{schema}: header field '{name}' = {value} is below {lo}")
    if hi is not None and value > hi:
        raise WireError(f"{schema}: header field '{name}' = {value} is above {hi}")
    return value


def _get_str(header: dict[str, Any], name: str, schema: str, max_len: int = 4096, allow_empty: bool = True) -> str:
    value = _get(header, name, str, schema)
    if len(value) > max_len:
        raise WireError(f"{schema}: header field '{name}' is longer than {max_len} characters")
    if not allow_empty and not value:
        raise WireError(f"{schema}: header field '{name}' is empty")
    return value


def _common_header(schema: str, sender: str, seq: int) -> dict[str, Any]:
    if not isinstance(sender, str) or len(sender) > MAX_ID_LENGTH:
        raise WireError(f"{schema}: sender must be a string of at most {MAX_ID_LENGTH} characters, got {sender!r}")
    if not isinstance(seq, (int, np.integer)) or isinstance(seq, bool) or seq < 0:
        raise WireError(f"{schema}: seq must be a non-negative integer, got {seq!r}")
    return {"schema": schema, "v": SCHEMA_VERSION, "sender": sender, "seq": int(seq)}


def _common_fields(header: dict[str, Any], schema: str) -> dict[str, Any]:
    return {
        "sender": _get_str(header, "sender", schema, max_len=MAX_ID_LENGTH),
        "seq": _get_int(header, "seq", schema, lo=0, hi=MAX_VERSION),
    }


# --------------------------------------------------------------------------------------------
# Array packing


@dataclass(frozen=True)
class _ArraySpec:
    name: str
    dtype: np.dtype
    shape: tuple[int, ...]

    @property
    def nbytes(self) -> int:
        count = 1
        for dim in self.shape:
            count *= dim
        return count * self.dtype.itemsize


def _as_array(value: Any, dtype: str, name: str, schema: str) -> np.ndarray:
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


def _pack(arrays: list[tuple[str, np.ndarray]], compress: bool, max_bytes: int, schema: str) -> tuple[bytes, dict]:
    specs = [{"name": n, "dtype": a.dtype.str, "shape": list(a.shape)} for n, a in arrays]
    raw_nbytes = sum(a.nbytes for _, a in arrays)
    if raw_nbytes > max_bytes:
        raise WireError(f"{schema}: {raw_nbytes} bytes of arrays exceed the limit of {max_bytes}")
    raw = b"".join(a.tobytes() for _, a in arrays) if len(arrays) != 1 else arrays[0][1].tobytes()
    codec = "raw"
    payload = raw
    if compress and raw_nbytes >= _COMPRESS_MIN_BYTES:
        packed = zstandard.ZstdCompressor(level=_COMPRESS_LEVEL, write_content_size=True).compress(raw)
        if len(packed) < 0.9 * raw_nbytes:
            payload, codec = packed, "zstd"
    return payload, {"codec": codec, "raw_nbytes": raw_nbytes, "arrays": specs}


def _declared_specs(header: dict[str, Any], schema: str) -> list[_ArraySpec]:
    items = _get(header, "arrays", list, schema)
    if len(items) > 100_000:
        raise WireError(f"{schema}: header declares {len(items)} arrays")
    specs = []
    for index, item in enumerate(items):
        if not isinstance(item, dict):
            raise WireError(f"{schema}: arrays[{index}] must be an object")
        name = item.get("name")
        dtype = item.get("dtype")
        shape = item.get("shape")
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
        specs.append(_ArraySpec(name, dt, tuple(shape)))
    return specs


def _unpack(payload: Any, header: dict[str, Any], schema: str, max_bytes: int) -> dict[str, np.ndarray]:
    """Arrays by name; checks sizes before and while decompressing. Arrays are writable."""
    data = _to_bytes(payload, "payload")
    if len(data) > max_bytes:
        raise WireError(f"{schema}: payload of {len(data)} bytes exceeds the limit of {max_bytes}")
    specs = _declared_specs(header, schema)
    expected = 0
    for spec in specs:
        expected += spec.nbytes
        if expected > max_bytes:
            raise WireError(f"{schema}: declared arrays exceed the limit of {max_bytes} bytes")
    declared = _get_int(header, "raw_nbytes", schema, lo=0)
    if declared != expected:
        raise WireError(f"{schema}: raw_nbytes {declared} disagrees with the declared arrays ({expected} bytes)")
    codec = _get(header, "codec", str, schema)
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
    for spec in specs:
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


def _expect(arrays: dict[str, np.ndarray], name: str, dtype: str, schema: str, prefix: str = "") -> np.ndarray:
    key = prefix + name
    if key not in arrays:
        raise WireError(f"{schema}: array '{key}' is missing")
    array = arrays[key]
    if array.dtype != np.dtype(dtype):
        raise WireError(f"{schema}: array '{key}' must be {np.dtype(dtype)}, got {array.dtype}")
    return array


def _check_shape(array: np.ndarray, shape: tuple[int, ...], name: str, schema: str) -> None:
    if tuple(array.shape) != tuple(shape):
        raise WireError(f"{schema}: '{name}' must have shape {tuple(shape)}, got {tuple(array.shape)}")


def _check_bool(array: np.ndarray, name: str, schema: str) -> np.ndarray:
    """Bool arrays from the wire may hold bytes other than 0/1; reject those."""
    if array.dtype == np.bool_ and array.size and array.view(np.uint8).max() > 1:
        raise WireError(f"{schema}: '{name}' holds bytes other than 0 and 1")
    return array


def _check_finite(array: np.ndarray, name: str, schema: str) -> None:
    if array.size and not np.isfinite(array).all():
        raise WireError(f"{schema}: '{name}' contains NaN or infinity")


def _check_grids(grids: np.ndarray, allow_marker: bool, name: str, schema: str) -> None:
    """The grid check of `common.sim.grid.as_grid_batch`, on grids just decoded (the trust
    boundary; encode() trusts the sender's own grids), its error as a WireError."""
    try:
        as_grid_batch(grids, allow_marker=allow_marker, batch_only=True)
    except GridFormatError as error:
        raise WireError(f"{schema}: '{name}': {error}") from None


def _check_extra_names(arrays: dict[str, np.ndarray], names: set[str], schema: str) -> None:
    extra = sorted(set(arrays) - names)
    if extra:
        raise WireError(f"{schema}: unexpected arrays {extra[:8]}")


# --------------------------------------------------------------------------------------------
# Messages


class _Message:
    SCHEMA: ClassVar[str]

    def replace(self, **changes: Any):
        """A copy with some fields changed (arrays are shared, not copied)."""
        return dataclasses.replace(self, **changes)


@dataclass(kw_only=True, eq=False)
class GridBatch(_Message):
    """Labelled grids for the discriminator, actor -> buffer.

    grids (N, 1, 60, 60) uint8 in the discriminator's view (no marker: values 0, 127, 255);
    labels (N,) int16 in [0, num_classes); episode_ids (N,) int64, globally unique (see
    `episode_id`); step_indices (N,) int32 >= 0; episode_end (N,) bool, True on the last grid of
    an episode. explorer_version and discriminator_version are the weights that produced them.
    """

    SCHEMA: ClassVar[str] = "tandem.GridBatch"
    grids: np.ndarray
    labels: np.ndarray
    episode_ids: np.ndarray
    step_indices: np.ndarray
    episode_end: np.ndarray
    num_classes: int
    object_set: str = "reference"
    explorer_version: int = 0
    discriminator_version: int = 0
    sender: str = ""
    seq: int = 0

    def __len__(self) -> int:
        return int(np.shape(self.grids)[0])

    def encode(self, max_bytes: int = DEFAULT_MAX_BYTES) -> tuple[bytes, bytes]:
        s = self.SCHEMA
        grids = _as_array(self.grids, "uint8", "grids", s)  # the receiver's decode() checks them
        n = grids.shape[0]
        labels = _as_array(self.labels, "int16", "labels", s)
        episode_ids = _as_array(self.episode_ids, "int64", "episode_ids", s)
        step_indices = _as_array(self.step_indices, "int32", "step_indices", s)
        episode_end = _as_array(self.episode_end, "bool", "episode_end", s)
        for name, array in (("labels", labels), ("episode_ids", episode_ids), ("step_indices", step_indices), ("episode_end", episode_end)):
            _check_shape(array, (n,), name, s)
        header = _common_header(s, self.sender, self.seq)
        header.update(_grid_fields_header(self.num_classes, self.object_set, self.explorer_version, self.discriminator_version, s))
        _validate_labels(labels, step_indices, self.num_classes, s)
        payload, packing = _pack(
            [("grids", grids), ("labels", labels), ("episode_ids", episode_ids), ("step_indices", step_indices), ("episode_end", episode_end)],
            compress=True,
            max_bytes=max_bytes,
            schema=s,
        )
        header.update(packing)
        return payload, _header_bytes(header)

    @classmethod
    def decode(cls, payload: Any, attachment: Any, max_bytes: int = DEFAULT_MAX_BYTES) -> GridBatch:
        s = cls.SCHEMA
        header = _parse_header(attachment, s)
        fields = _common_fields(header, s)
        fields.update(_grid_fields_decode(header, s))
        arrays = _unpack(payload, header, s, max_bytes)
        _check_extra_names(arrays, {"grids", "labels", "episode_ids", "step_indices", "episode_end"}, s)
        grids = _expect(arrays, "grids", "uint8", s)
        _check_grids(grids, False, "grids", s)
        n = grids.shape[0]
        labels = _expect(arrays, "labels", "int16", s)
        episode_ids = _expect(arrays, "episode_ids", "int64", s)
        step_indices = _expect(arrays, "step_indices", "int32", s)
        episode_end = _check_bool(_expect(arrays, "episode_end", "bool", s), "episode_end", s)
        for name, array in (("labels", labels), ("episode_ids", episode_ids), ("step_indices", step_indices), ("episode_end", episode_end)):
            _check_shape(array, (n,), name, s)
        _validate_labels(labels, step_indices, fields["num_classes"], s)
        return cls(grids=grids, labels=labels, episode_ids=episode_ids, step_indices=step_indices, episode_end=episode_end, **fields)


def _grid_fields_header(num_classes: int, object_set: str, explorer_version: int, discriminator_version: int, s: str) -> dict[str, Any]:
    if not isinstance(num_classes, (int, np.integer)) or isinstance(num_classes, bool) or not 1 <= num_classes <= 32767:
        raise WireError(f"{s}: num_classes must be an integer in [1, 32767], got {num_classes!r}")
    if not isinstance(object_set, str):
        raise WireError(f"{s}: object_set must be a string")
    for name, value in (("explorer_version", explorer_version), ("discriminator_version", discriminator_version)):
        if not isinstance(value, (int, np.integer)) or isinstance(value, bool) or value < 0:
            raise WireError(f"{s}: {name} must be a non-negative integer, got {value!r}")
    return {
        "num_classes": int(num_classes),
        "object_set": object_set,
        "explorer_version": int(explorer_version),
        "discriminator_version": int(discriminator_version),
    }


def _grid_fields_decode(header: dict[str, Any], s: str) -> dict[str, Any]:
    return {
        "num_classes": _get_int(header, "num_classes", s, lo=1, hi=32767),
        "object_set": _get_str(header, "object_set", s, max_len=1024),
        "explorer_version": _get_int(header, "explorer_version", s, lo=0, hi=MAX_VERSION),
        "discriminator_version": _get_int(header, "discriminator_version", s, lo=0, hi=MAX_VERSION),
    }


def _validate_labels(labels: np.ndarray, step_indices: np.ndarray, num_classes: int, s: str) -> None:
    if labels.size and (labels.min() < 0 or labels.max() >= num_classes):
        raise WireError(f"{s}: labels must be in [0, {num_classes}); found [{labels.min()}, {labels.max()}]")
    if step_indices.size and step_indices.min() < 0:
        raise WireError(f"{s}: step_indices must be non-negative")


def episode_id(actor_id: str, counter: int) -> int:
    """A globally unique int64 episode id: 32 bits of a hash of `actor_id`, 31 bits of counter.

    Unique as long as actor ids do not collide in their hash (1 in ~4e9 per pair) and one actor
    runs fewer than 2**31 episodes.
    """
    digest = hashlib.blake2b(actor_id.encode("utf-8"), digest_size=4).digest()
    high = int.from_bytes(digest, "big") & 0x7FFFFFFF
    return (high << 31) | (int(counter) & 0x7FFFFFFF)


NO_TEACHER = -1  # Segment.teacher_actions where no teacher move was asked


_SEGMENT_ARRAYS: tuple[tuple[str, str], ...] = (
    ("obs", "uint8"),
    ("actions", "int8"),
    ("logprobs", "float32"),
    ("values", "float32"),
    ("rewards", "float32"),
    ("dones", "bool"),
    ("bootstrap_values", "float32"),
    ("bootstrap_dones", "bool"),
    ("teacher_actions", "int8"),
)


@dataclass(kw_only=True, eq=False)
class Segment(_Message):
    """A PPO rollout segment of E envs x T steps, actor -> buffer -> explorer learner: the one
    record of it from the actor's loop (common.training.actor_core) to the PPO update
    (common.training.ppo, whose docstring gives the time-major conventions), in process too.

    obs (T, E, 1, 60, 60) uint8 in the explorer's view (with the marker); actions (T, E) int8 in
    [0, 4) (moves), or [0, 4 + N) for an all-in-one explorer of N objects; logprobs, values, rewards (T, E) float32, finite (logprobs <= 0); dones (T, E) bool,
    True where the step ended an episode; bootstrap_values (E,) float32 is the value of the obs
    after the last step and bootstrap_dones (E,) bool whether that obs starts a new episode.
    teacher_actions (T, E) int8 is the kickstarting teacher's move in each obs (ppo.teacher), -1
    where none was asked (NO_TEACHER); None means none throughout.
    """

    SCHEMA: ClassVar[str] = "tandem.Segment"
    obs: np.ndarray
    actions: np.ndarray
    logprobs: np.ndarray
    values: np.ndarray
    rewards: np.ndarray
    dones: np.ndarray
    bootstrap_values: np.ndarray
    bootstrap_dones: np.ndarray
    teacher_actions: np.ndarray | None = None
    explorer_version: int = 0
    discriminator_version: int = 0
    sender: str = ""
    seq: int = 0

    @property
    def num_steps(self) -> int:
        return int(np.shape(self.obs)[0])

    @property
    def num_envs(self) -> int:
        return int(np.shape(self.obs)[1])

    @property
    def num_samples(self) -> int:
        """Env steps it holds, T x E: what a PPO update and the segment queues count."""
        return self.num_steps * self.num_envs

    def _arrays(self) -> list[tuple[str, np.ndarray]]:
        s = self.SCHEMA
        values = {name: getattr(self, name) for name, _ in _SEGMENT_ARRAYS}
        if values["teacher_actions"] is None:
            values["teacher_actions"] = np.full(np.shape(self.actions), NO_TEACHER, dtype=np.int8)
        arrays = [(name, _as_array(values[name], dtype, name, s)) for name, dtype in _SEGMENT_ARRAYS]
        _validate_segment(dict(arrays), s, decoded=False)
        return arrays

    def _meta(self) -> dict[str, Any]:
        s = self.SCHEMA
        for name in ("explorer_version", "discriminator_version"):
            value = getattr(self, name)
            if not isinstance(value, (int, np.integer)) or isinstance(value, bool) or value < 0:
                raise WireError(f"{s}: {name} must be a non-negative integer, got {value!r}")
        return {"explorer_version": int(self.explorer_version), "discriminator_version": int(self.discriminator_version)}

    def encode(self, max_bytes: int = DEFAULT_MAX_BYTES) -> tuple[bytes, bytes]:
        header = _common_header(self.SCHEMA, self.sender, self.seq)
        header.update(self._meta())
        payload, packing = _pack(self._arrays(), compress=True, max_bytes=max_bytes, schema=self.SCHEMA)
        header.update(packing)
        return payload, _header_bytes(header)

    @classmethod
    def _from_parts(cls, arrays: dict[str, np.ndarray], meta: dict[str, Any], prefix: str, s: str) -> Segment:
        got = {name: _expect(arrays, name, dtype, s, prefix) for name, dtype in _SEGMENT_ARRAYS}
        _validate_segment(got, s, decoded=True)
        return cls(**got, **meta)

    @staticmethod
    def _decode_meta(header: dict[str, Any], s: str) -> dict[str, Any]:
        meta = _common_fields(header, s)
        meta["explorer_version"] = _get_int(header, "explorer_version", s, lo=0, hi=MAX_VERSION)
        meta["discriminator_version"] = _get_int(header, "discriminator_version", s, lo=0, hi=MAX_VERSION)
        return meta

    @classmethod
    def decode(cls, payload: Any, attachment: Any, max_bytes: int = DEFAULT_MAX_BYTES) -> Segment:
        s = cls.SCHEMA
        header = _parse_header(attachment, s)
        meta = cls._decode_meta(header, s)
        arrays = _unpack(payload, header, s, max_bytes)
        _check_extra_names(arrays, {name for name, _ in _SEGMENT_ARRAYS}, s)
        return cls._from_parts(arrays, meta, "", s)


def _validate_segment(a: dict[str, np.ndarray], s: str, decoded: bool) -> None:
    """The segment's arrays agree in shape and hold sane values; its grids (obs) are checked only
    when `decoded` from the wire: the sender's encode() trusts its own."""
    obs = a["obs"]
    if obs.ndim != 5 or obs.shape[0] < 1 or obs.shape[1] < 1:
        raise WireError(f"{s}: 'obs' must have shape (T, E, 1, 60, 60) with T, E >= 1, got {obs.shape}")
    t, e = obs.shape[:2]
    if decoded:
        _check_grids(obs.reshape(t * e, *obs.shape[2:]), True, "obs", s)
    for name in ("actions", "logprobs", "values", "rewards", "dones", "teacher_actions"):
        _check_shape(a[name], (t, e), name, s)
    for name in ("bootstrap_values", "bootstrap_dones"):
        _check_shape(a[name], (e,), name, s)
    _check_bool(a["dones"], "dones", s)
    _check_bool(a["bootstrap_dones"], "bootstrap_dones", s)
    actions = a["actions"]
    # Moves are 0-3; an all-in-one explorer's predictions follow them (4 + object), up to int8's
    # limit. The explorer learner refuses actions its own network does not have.
    if actions.min() < 0:
        raise WireError(f"{s}: actions must be non-negative; found {actions.min()}")
    teacher = a["teacher_actions"]
    if teacher.min() < -1 or teacher.max() >= NUM_MOVES:
        raise WireError(f"{s}: teacher_actions must be moves in [0, {NUM_MOVES}) or -1 for none; "
                        f"found [{teacher.min()}, {teacher.max()}]")
    for name in ("logprobs", "values", "rewards", "bootstrap_values"):
        _check_finite(a[name], name, s)
    if a["logprobs"].max() > 1e-4 or a["logprobs"].min() < LOGPROB_MIN:
        raise WireError(f"{s}: logprobs must be in [{LOGPROB_MIN}, 0]; found [{a['logprobs'].min()}, {a['logprobs'].max()}]")
    for name, bound in (("rewards", REWARD_BOUND), ("values", VALUE_BOUND), ("bootstrap_values", VALUE_BOUND)):
        worst = float(np.abs(a[name]).max())
        if worst > bound:
            raise WireError(f"{s}: |{name}| must be at most {bound:g}; found {worst:g}")


@dataclass(kw_only=True, eq=True)
class WeightsNotice(_Message):
    """The latest weights of one kind: small, published on every update and periodically."""

    SCHEMA: ClassVar[str] = "tandem.WeightsNotice"
    kind: str
    version: int
    arch: str
    object_set: str
    num_classes: int
    nbytes: int
    sha256: str
    published_at: float = 0.0  # wall-clock time.time() of publication (WeightsServer stamps it)
    sender: str = ""
    seq: int = 0

    @classmethod
    def for_bytes(cls, weights: bytes, **fields: Any) -> WeightsNotice:
        """A notice describing `weights` (nbytes and sha256 computed here)."""
        return cls(nbytes=len(weights), sha256=hashlib.sha256(weights).hexdigest(), **fields)

    def _header(self, schema: str) -> dict[str, Any]:
        header = _common_header(schema, self.sender, self.seq)
        _check_kind(self.kind)
        for name in ("version", "nbytes", "num_classes"):
            value = getattr(self, name)
            if not isinstance(value, (int, np.integer)) or isinstance(value, bool) or value < 0:
                raise WireError(f"{schema}: {name} must be a non-negative integer, got {value!r}")
        if not isinstance(self.arch, str) or not isinstance(self.object_set, str):
            raise WireError(f"{schema}: arch and object_set must be strings")
        _check_sha(self.sha256, schema)
        published_at = self.published_at
        if (not isinstance(published_at, (int, float, np.integer, np.floating)) or isinstance(published_at, bool)
                or not math.isfinite(published_at) or published_at < 0):
            raise WireError(f"{schema}: published_at must be a finite non-negative number, got {published_at!r}")
        header.update(
            kind=self.kind,
            version=int(self.version),
            arch=self.arch,
            object_set=self.object_set,
            num_classes=int(self.num_classes),
            nbytes=int(self.nbytes),
            sha256=self.sha256,
            published_at=float(published_at),
        )
        return header

    @classmethod
    def _fields(cls, header: dict[str, Any], schema: str) -> dict[str, Any]:
        fields = _common_fields(header, schema)
        kind = _get_str(header, "kind", schema, max_len=64)
        if kind not in WEIGHT_KINDS:
            raise WireError(f"{schema}: kind must be one of {WEIGHT_KINDS}, got {kind!r}")
        fields.update(
            kind=kind,
            version=_get_int(header, "version", schema, lo=0, hi=MAX_VERSION),
            arch=_get_str(header, "arch", schema, max_len=256),
            object_set=_get_str(header, "object_set", schema, max_len=1024),
            num_classes=_get_int(header, "num_classes", schema, lo=0),
            nbytes=_get_int(header, "nbytes", schema, lo=0),
            sha256=_check_sha(_get_str(header, "sha256", schema, max_len=64), schema),
            published_at=_get(header, "published_at", float, schema),
        )
        if fields["published_at"] < 0:
            raise WireError(f"{schema}: published_at {fields['published_at']} is negative")
        return fields

    def encode(self) -> tuple[bytes, bytes]:
        return b"", _header_bytes(self._header(self.SCHEMA))

    @classmethod
    def decode(cls, payload: Any, attachment: Any) -> WeightsNotice:
        s = cls.SCHEMA
        header = _parse_header(attachment, s)
        if _to_bytes(payload, "payload"):
            raise WireError(f"{s}: a notice carries no payload")
        return cls(**cls._fields(header, s))


def _check_sha(value: Any, schema: str) -> str:
    if not isinstance(value, str) or len(value) != 64 or any(c not in "0123456789abcdef" for c in value):
        raise WireError(f"{schema}: sha256 must be 64 lowercase hex digits, got {str(value)[:70]!r}")
    return value


@dataclass(kw_only=True, eq=False)
class Weights(_Message):
    """Weight bytes (opaque here: checkpoint.state_dict_to_bytes) with their notice.

    Decoding verifies that the payload has `notice.nbytes` bytes and the notice's sha256.
    """

    SCHEMA: ClassVar[str] = "tandem.Weights"
    notice: WeightsNotice
    data: bytes

    @classmethod
    def build(cls, data: bytes, **notice_fields: Any) -> Weights:
        data = bytes(data)
        return cls(notice=WeightsNotice.for_bytes(data, **notice_fields), data=data)

    def encode(self, max_bytes: int = DEFAULT_MAX_BYTES) -> tuple[bytes, bytes]:
        data = _to_bytes(self.data, "weights")
        if len(data) > max_bytes:
            raise WireError(f"{self.SCHEMA}: {len(data)} bytes of weights exceed the limit of {max_bytes}")
        if len(data) != self.notice.nbytes:
            raise WireError(f"{self.SCHEMA}: notice says {self.notice.nbytes} bytes, data has {len(data)}")
        if hashlib.sha256(data).hexdigest() != self.notice.sha256:
            raise WireError(f"{self.SCHEMA}: data does not match the notice's sha256")
        return data, _header_bytes(self.notice._header(self.SCHEMA))

    @classmethod
    def decode(cls, payload: Any, attachment: Any, max_bytes: int = DEFAULT_MAX_BYTES) -> Weights:
        s = cls.SCHEMA
        header = _parse_header(attachment, s)
        notice = WeightsNotice(**WeightsNotice._fields(header, s))
        data = _to_bytes(payload, "payload")
        if len(data) > max_bytes:
            raise WireError(f"{s}: payload of {len(data)} bytes exceeds the limit of {max_bytes}")
        if len(data) != notice.nbytes:
            raise WireError(f"{s}: payload has {len(data)} bytes, the notice says {notice.nbytes}")
        if hashlib.sha256(data).hexdigest() != notice.sha256:
            raise WireError(f"{s}: payload does not match its sha256 {notice.sha256[:12]}...")
        return cls(notice=notice, data=data)


@dataclass(kw_only=True)
class SampleRequest(_Message):
    """Discriminator learner -> buffer: `batch_size` grids from `split`, drawn with `seed`."""

    SCHEMA: ClassVar[str] = "tandem.SampleRequest"
    MAX_BATCH: ClassVar[int] = 1 << 16
    batch_size: int
    split: str = "train"
    seed: int | None = None
    sender: str = ""
    seq: int = 0

    def encode(self) -> tuple[bytes, bytes]:
        s = self.SCHEMA
        header = _common_header(s, self.sender, self.seq)
        if not isinstance(self.batch_size, (int, np.integer)) or isinstance(self.batch_size, bool) or not 1 <= self.batch_size <= self.MAX_BATCH:
            raise WireError(f"{s}: batch_size must be an integer in [1, {self.MAX_BATCH}], got {self.batch_size!r}")
        if self.split not in SPLITS:
            raise WireError(f"{s}: split must be one of {SPLITS}, got {self.split!r}")
        if self.seed is not None and (not isinstance(self.seed, (int, np.integer)) or isinstance(self.seed, bool) or self.seed < 0):
            raise WireError(f"{s}: seed must be a non-negative integer or None, got {self.seed!r}")
        header.update(batch_size=int(self.batch_size), split=self.split, seed=None if self.seed is None else int(self.seed))
        return b"", _header_bytes(header)

    @classmethod
    def decode(cls, payload: Any, attachment: Any) -> SampleRequest:
        s = cls.SCHEMA
        header = _parse_header(attachment, s)
        fields = _common_fields(header, s)
        split = _get_str(header, "split", s, max_len=32)
        if split not in SPLITS:
            raise WireError(f"{s}: split must be one of {SPLITS}, got {split!r}")
        seed = _get(header, "seed", (int, type(None)), s)
        if seed is not None and seed < 0:
            raise WireError(f"{s}: seed must be non-negative")
        return cls(batch_size=_get_int(header, "batch_size", s, lo=1, hi=cls.MAX_BATCH), split=split, seed=seed, **fields)


def _status_header(status: str, message: str, s: str) -> dict[str, Any]:
    if status not in REPLY_STATUSES:
        raise WireError(f"{s}: status must be one of {REPLY_STATUSES}, got {status!r}")
    if not isinstance(message, str):
        raise WireError(f"{s}: message must be a string")
    return {"status": status, "message": message[:2000]}


def _status_decode(header: dict[str, Any], s: str) -> dict[str, Any]:
    status = _get_str(header, "status", s, max_len=32)
    if status not in REPLY_STATUSES:
        raise WireError(f"{s}: status must be one of {REPLY_STATUSES}, got {status!r}")
    return {"status": status, "message": _get_str(header, "message", s, max_len=2000)}


@dataclass(kw_only=True, eq=False)
class SampleReply(_Message):
    """Buffer -> discriminator learner: grids (N, 1, 60, 60) uint8 and labels (N,) int16.

    The one record of a sampled batch: `GridStore.sample` returns it, the buffer sends it, the
    learners (service and in-process) train on it as it is.

    status 'ok' carries N >= 1 grids; 'not_ready' (buffer below min_size_to_sample or the
    sample/insert ratio says wait), 'empty' and 'error' carry none and say why in `message`.
    buffer_size and holdout_size are the buffer's counts when it replied.
    """

    SCHEMA: ClassVar[str] = "tandem.SampleReply"
    grids: np.ndarray
    labels: np.ndarray
    num_classes: int
    split: str = "train"
    status: str = "ok"
    message: str = ""
    buffer_size: int = 0
    holdout_size: int = 0
    inserted_total: int = 0
    object_set: str = "reference"
    sender: str = ""
    seq: int = 0

    @classmethod
    def refusal(cls, status: str, message: str, num_classes: int = 1, **fields: Any) -> SampleReply:
        """A reply with no grids: not_ready, empty or error."""
        return cls(
            grids=np.zeros((0, *GRID_SHAPE), np.uint8),
            labels=np.zeros(0, np.int16),
            num_classes=num_classes,
            status=status,
            message=message,
            **fields,
        )

    def __len__(self) -> int:
        return int(np.shape(self.grids)[0])

    def encode(self, max_bytes: int = DEFAULT_MAX_BYTES) -> tuple[bytes, bytes]:
        s = self.SCHEMA
        header = _common_header(s, self.sender, self.seq)
        header.update(_status_header(self.status, self.message, s))
        if self.split not in SPLITS:
            raise WireError(f"{s}: split must be one of {SPLITS}, got {self.split!r}")
        for name in ("buffer_size", "holdout_size", "inserted_total"):
            value = getattr(self, name)
            if not isinstance(value, (int, np.integer)) or isinstance(value, bool) or value < 0:
                raise WireError(f"{s}: {name} must be a non-negative integer, got {value!r}")
            header[name] = int(value)
        header["split"] = self.split
        header.update(_grid_fields_header(self.num_classes, self.object_set, 0, 0, s))
        grids = _as_array(self.grids, "uint8", "grids", s)
        labels = _as_array(self.labels, "int16", "labels", s)
        # The grids and labels come from the grid store, which validated them on insert; their
        # values are checked again where they cross the next trust boundary, in decode.
        _check_sample_reply(grids, labels, self.status, self.num_classes, s, values=False)
        payload, packing = _pack([("grids", grids), ("labels", labels)], compress=True, max_bytes=max_bytes, schema=s)
        header.update(packing)
        return payload, _header_bytes(header)

    @classmethod
    def decode(cls, payload: Any, attachment: Any, max_bytes: int = DEFAULT_MAX_BYTES) -> SampleReply:
        s = cls.SCHEMA
        header = _parse_header(attachment, s)
        fields = _common_fields(header, s)
        fields.update(_status_decode(header, s))
        grid_fields = _grid_fields_decode(header, s)
        split = _get_str(header, "split", s, max_len=32)
        if split not in SPLITS:
            raise WireError(f"{s}: split must be one of {SPLITS}, got {split!r}")
        arrays = _unpack(payload, header, s, max_bytes)
        _check_extra_names(arrays, {"grids", "labels"}, s)
        grids = _expect(arrays, "grids", "uint8", s)
        labels = _expect(arrays, "labels", "int16", s)
        _check_sample_reply(grids, labels, fields["status"], grid_fields["num_classes"], s)
        return cls(
            grids=grids,
            labels=labels,
            num_classes=grid_fields["num_classes"],
            object_set=grid_fields["object_set"],
            split=split,
            buffer_size=_get_int(header, "buffer_size", s, lo=0),
            holdout_size=_get_int(header, "holdout_size", s, lo=0),
            inserted_total=_get_int(header, "inserted_total", s, lo=0),
            **fields,
        )


def _check_sample_reply(grids: np.ndarray, labels: np.ndarray, status: str, num_classes: int, s: str,
                        values: bool = True) -> None:
    """Shapes and status always; grid values and label range too unless `values` is False."""
    if grids.ndim != 4 or grids.shape[1:] != GRID_SHAPE:
        raise WireError(f"{s}: 'grids' must have shape (N, 1, 60, 60), got {grids.shape}")
    _check_shape(labels, (grids.shape[0],), "labels", s)
    if status == "ok" and grids.shape[0] == 0:
        raise WireError(f"{s}: status 'ok' needs at least one grid")
    if status != "ok" and grids.shape[0] != 0:
        raise WireError(f"{s}: status {status!r} carries no grids")
    if values:
        _check_grids(grids, False, "grids", s)
        _validate_labels(labels, np.zeros(0, np.int32), num_classes, s)


@dataclass(kw_only=True)
class SegmentRequest(_Message):
    """Explorer learner -> buffer: up to `max_segments` segments no older than min_explorer_version."""

    SCHEMA: ClassVar[str] = "tandem.SegmentRequest"
    max_segments: int = 1
    min_explorer_version: int = 0
    sender: str = ""
    seq: int = 0

    def encode(self) -> tuple[bytes, bytes]:
        s = self.SCHEMA
        header = _common_header(s, self.sender, self.seq)
        if not isinstance(self.max_segments, (int, np.integer)) or isinstance(self.max_segments, bool) or not 1 <= self.max_segments <= 4096:
            raise WireError(f"{s}: max_segments must be an integer in [1, 4096], got {self.max_segments!r}")
        if not isinstance(self.min_explorer_version, (int, np.integer)) or self.min_explorer_version < 0:
            raise WireError(f"{s}: min_explorer_version must be a non-negative integer")
        header.update(max_segments=int(self.max_segments), min_explorer_version=int(self.min_explorer_version))
        return b"", _header_bytes(header)

    @classmethod
    def decode(cls, payload: Any, attachment: Any) -> SegmentRequest:
        s = cls.SCHEMA
        header = _parse_header(attachment, s)
        fields = _common_fields(header, s)
        return cls(
            max_segments=_get_int(header, "max_segments", s, lo=1, hi=4096),
            min_explorer_version=_get_int(header, "min_explorer_version", s, lo=0),
            **fields,
        )


@dataclass(kw_only=True, eq=False)
class SegmentReply(_Message):
    """Buffer -> explorer learner: zero or more Segments (each keeps its sender, seq, versions).

    status 'ok' carries at least one segment; 'not_ready'/'empty'/'error' none.
    dropped_stale counts segments the buffer dropped for policy lag since its last reply.
    """

    SCHEMA: ClassVar[str] = "tandem.SegmentReply"
    segments: list[Segment] = field(default_factory=list)
    status: str = "ok"
    message: str = ""
    queued: int = 0
    dropped_stale: int = 0
    sender: str = ""
    seq: int = 0

    def encode(self, max_bytes: int = DEFAULT_MAX_BYTES) -> tuple[bytes, bytes]:
        s = self.SCHEMA
        header = _common_header(s, self.sender, self.seq)
        header.update(_status_header(self.status, self.message, s))
        if self.status == "ok" and not self.segments:
            raise WireError(f"{s}: status 'ok' needs at least one segment")
        if self.status != "ok" and self.segments:
            raise WireError(f"{s}: status {self.status!r} carries no segments")
        for name in ("queued", "dropped_stale"):
            value = getattr(self, name)
            if not isinstance(value, (int, np.integer)) or isinstance(value, bool) or value < 0:
                raise WireError(f"{s}: {name} must be a non-negative integer, got {value!r}")
            header[name] = int(value)
        arrays: list[tuple[str, np.ndarray]] = []
        items = []
        for index, segment in enumerate(self.segments):
            if not isinstance(segment, Segment):
                raise WireError(f"{s}: segments[{index}] is not a Segment")
            meta = _common_header(Segment.SCHEMA, segment.sender, segment.seq)
            meta.update(segment._meta())
            del meta["schema"], meta["v"]
            items.append(meta)
            arrays.extend((f"{index}/{name}", array) for name, array in segment._arrays())
        header["segments"] = items
        payload, packing = _pack(arrays, compress=True, max_bytes=max_bytes, schema=s)
        header.update(packing)
        return payload, _header_bytes(header)

    @classmethod
    def decode(cls, payload: Any, attachment: Any, max_bytes: int = DEFAULT_MAX_BYTES) -> SegmentReply:
        s = cls.SCHEMA
        header = _parse_header(attachment, s)
        fields = _common_fields(header, s)
        fields.update(_status_decode(header, s))
        items = _get(header, "segments", list, s)
        if fields["status"] == "ok" and not items:
            raise WireError(f"{s}: status 'ok' needs at least one segment")
        if fields["status"] != "ok" and items:
            raise WireError(f"{s}: status {fields['status']!r} carries no segments")
        arrays = _unpack(payload, header, s, max_bytes)
        expected_names = {f"{i}/{name}" for i in range(len(items)) for name, _ in _SEGMENT_ARRAYS}
        _check_extra_names(arrays, expected_names, s)
        segments = []
        for index, item in enumerate(items):
            if not isinstance(item, dict):
                raise WireError(f"{s}: segments[{index}] must be an object")
            meta = Segment._decode_meta(item, f"{s} segments[{index}]")
            segments.append(Segment._from_parts(arrays, meta, f"{index}/", f"{s} segments[{index}]"))
        return cls(
            segments=segments,
            queued=_get_int(header, "queued", s, lo=0),
            dropped_stale=_get_int(header, "dropped_stale", s, lo=0),
            **fields,
        )


def _json_safe(value: Any, depth: int = 0) -> Any:
    """Metrics values as plain JSON: numpy scalars to Python, NaN and infinity to None."""
    if depth > 16:
        raise WireError("metrics nest too deeply")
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
        return {str(k): _json_safe(v, depth + 1) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_json_safe(v, depth + 1) for v in value]
    if isinstance(value, np.ndarray) and value.size <= 4096:
        return _json_safe(value.tolist(), depth + 1)
    raise WireError(f"metrics value of type {type(value).__name__} is not JSON")


@dataclass(kw_only=True)
class Metrics(_Message):
    """One service's metrics: a JSON dict of the fields its record in `metrics_schema` declares.

    NaN and infinity are sent as null. The payload is the JSON (service, id, time, fields);
    the attachment is the usual small header. Encoding refuses a field the service's record does
    not declare, or one of the wrong type (and a service without a record beyond the common
    fields). Decoding keeps the fields that follow the record and leaves out the others, each
    named in `problems` (not on the wire), for the reader to log and count: one odd field does
    not cost the whole message.
    """

    SCHEMA: ClassVar[str] = "tandem.Metrics"
    MAX_BYTES: ClassVar[int] = 1024 * 1024
    service: str
    id: str
    fields: dict[str, Any] = field(default_factory=dict)
    time: float = field(default_factory=time.time)
    sender: str = ""
    seq: int = 0
    problems: tuple[str, ...] = ()  # what decoding left out, and why

    def encode(self) -> tuple[bytes, bytes]:
        s = self.SCHEMA
        sender = self.sender or f"{self.service}/{self.id}"
        header = _common_header(s, sender, self.seq)
        if not isinstance(self.fields, dict):
            raise WireError(f"{s}: fields must be a dict")
        for name in ("service", "id"):
            if not isinstance(getattr(self, name), str) or not getattr(self, name):
                raise WireError(f"{s}: {name} must be a non-empty string")
        fields = _json_safe(self.fields)
        _, problems = metrics_schema.record_of(self.service).check(fields)
        if problems:
            raise WireError(f"{s}: {self.service} metrics: " + "; ".join(problems))
        body = {"service": self.service, "id": self.id, "time": _json_safe(self.time), "fields": fields}
        payload = json.dumps(body, separators=(",", ":"), allow_nan=False).encode("utf-8")
        if len(payload) > self.MAX_BYTES:
            raise WireError(f"{s}: {len(payload)} bytes of metrics exceed {self.MAX_BYTES}")
        return payload, _header_bytes(header)

    @classmethod
    def decode(cls, payload: Any, attachment: Any) -> Metrics:
        s = cls.SCHEMA
        header = _parse_header(attachment, s)
        meta = _common_fields(header, s)
        data = _to_bytes(payload, "payload")
        if len(data) > cls.MAX_BYTES:
            raise WireError(f"{s}: payload of {len(data)} bytes exceeds {cls.MAX_BYTES}")
        body = _json_object(data, "payload", s)
        service = _get_str(body, "service", s, max_len=MAX_ID_LENGTH, allow_empty=False)
        fields, problems = metrics_schema.record_of(service).check(_get(body, "fields", dict, s))
        if service not in metrics_schema.RECORDS:
            problems.insert(0, f"service {service!r} has no declared metrics record (only the common fields count)")
        return cls(
            service=service,
            id=_get_str(body, "id", s, max_len=MAX_ID_LENGTH, allow_empty=False),
            time=_get(body, "time", float, s),
            fields=fields,
            problems=tuple(problems),
            **meta,
        )


@dataclass(kw_only=True)
class Control(_Message):
    """A control message on control/<what>, e.g. the schedule phase: a small JSON dict."""

    SCHEMA: ClassVar[str] = "tandem.Control"
    what: str
    data: dict[str, Any] = field(default_factory=dict)
    time: float = field(default_factory=time.time)
    sender: str = ""
    seq: int = 0

    def encode(self) -> tuple[bytes, bytes]:
        s = self.SCHEMA
        header = _common_header(s, self.sender, self.seq)
        _check_chunk(self.what, "control name")
        if not isinstance(self.data, dict):
            raise WireError(f"{s}: data must be a dict")
        header.update(what=self.what, time=_json_safe(self.time), data=_json_safe(self.data))
        return b"", _header_bytes(header)

    @classmethod
    def decode(cls, payload: Any, attachment: Any) -> Control:
        s = cls.SCHEMA
        header = _parse_header(attachment, s)
        meta = _common_fields(header, s)
        return cls(
            what=_get_str(header, "what", s, max_len=MAX_ID_LENGTH, allow_empty=False),
            data=_get(header, "data", dict, s),
            time=_get(header, "time", float, s),
            **meta,
        )


# --------------------------------------------------------------------------------------------
# Sequence numbers


@dataclass
class _SenderState:
    next_seq: int
    missing: set[int]
    received: int = 0


class SequenceTracker:
    """Per-sender sequence numbers: counts gaps, duplicates, reordering and restarts.

    `observe(sender, seq)` returns one of 'first', 'ok', 'gap', 'late' (a missing one arrived:
    reordered), 'duplicate' or 'restart' (seq 0 again after higher ones: the sender restarted).
    `lost` is how many sequence numbers are missing right now; losses are never silent.
    Missing numbers are remembered up to `max_missing` per sender; beyond that they are still
    counted as lost, and one that turns up late then counts as a duplicate.
    """

    def __init__(self, max_missing: int = 100_000) -> None:
        self.max_missing = max_missing
        self._senders: dict[str, _SenderState] = {}
        self.received = 0
        self.gaps = 0  # gap events
        self.lost = 0  # sequence numbers currently missing
        self.late = 0  # arrived after a later one (reordered)
        self.duplicates = 0
        self.restarts = 0

    def observe(self, sender: str, seq: int) -> str:
        self.received += 1
        state = self._senders.get(sender)
        if state is None:
            self._senders[sender] = _SenderState(next_seq=seq + 1, missing=set(), received=1)
            return "first"
        state.received += 1
        if seq == state.next_seq:
            state.next_seq += 1
            return "ok"
        if seq > state.next_seq:
            gap = seq - state.next_seq
            self.gaps += 1
            self.lost += gap
            room = self.max_missing - len(state.missing)
            if room > 0:
                state.missing.update(range(max(state.next_seq, seq - room), seq))
            state.next_seq = seq + 1
            return "gap"
        if seq in state.missing:
            state.missing.discard(seq)
            self.lost -= 1
            self.late += 1
            return "late"
        if seq == 0:
            self.restarts += 1
            self.lost -= len(state.missing)  # a restarted sender will not send those
            self._senders[sender] = _SenderState(next_seq=1, missing=set(), received=1)
            return "restart"
        self.duplicates += 1
        return "duplicate"

    def stats(self) -> dict[str, int]:
        return {
            "received": self.received,
            "gaps": self.gaps,
            "lost": self.lost,
            "late": self.late,
            "duplicates": self.duplicates,
            "restarts": self.restarts,
            "senders": len(self._senders),
        }
