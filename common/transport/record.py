"""Messages declared by their fields (`common.transport.fields`), and the one encode and decode
that reads those declarations.

A message is a dataclass deriving from `Message` (or, without a sender and a seq, from
`WireRecord`) whose fields are declared with `wire(kind)`; nothing is written out per message.
`encode()` returns ``(payload, attachment)``: the header is the envelope (schema, version), then
the header fields in declaration order, then the message's WIRE_CONSTANTS, then the packing of
its arrays (`common.transport.codec`); the payload is its arrays, its JSON body or its blob.
`decode(payload, attachment)` reads the same and returns the message.

Both make every check the kinds declare. A rule over several fields is the message's
`validate_header` (header fields only, run before the payload is touched) or `validate`
(everything, told whether the message was `decoded`: grids and some values are checked only
where they arrive, the sender's own encode() trusts them). Decoding also refuses arrays the
message does not declare, and a payload where the message has none.
"""

from __future__ import annotations

import dataclasses
import functools
from dataclasses import dataclass
from typing import Any, ClassVar

import numpy as np

from common.transport.codec import (
    DEFAULT_MAX_BYTES,
    MAX_ID_LENGTH,
    MAX_VERSION,
    WireError,
    as_array,
    envelope,
    get_value,
    header_bytes,
    json_bytes,
    json_object,
    pack_arrays,
    parse_header,
    to_bytes,
    unpack_arrays,
)
from common.transport.fields import IN_BODY, WIRE, Array, Blob, Inline, Int, MessageList, Str, wire


@dataclass(frozen=True)
class _Layout:
    header: tuple[tuple[str, Any], ...]  # header kinds, Inline and MessageList, in wire order
    arrays: tuple[tuple[str, Array], ...]
    lists: tuple[tuple[str, MessageList], ...]
    body: tuple[tuple[str, Any], ...]
    blob: str | None

    @property
    def payload(self) -> str:
        """What the payload holds: "arrays", "body" (JSON), "blob" or "none"."""
        if self.arrays or self.lists:
            return "arrays"
        return "body" if self.body else "blob" if self.blob else "none"


@functools.cache
def layout_of(cls: type) -> _Layout:
    header, arrays, lists, body, blobs = [], [], [], [], []
    for f in dataclasses.fields(cls):
        if WIRE not in f.metadata:
            continue  # local to the process (Metrics.problems), never sent
        kind = f.metadata[WIRE]
        if isinstance(kind, Array):
            arrays.append((f.name, kind))
        elif isinstance(kind, Blob):
            blobs.append(f.name)
        elif f.metadata[IN_BODY]:
            body.append((f.name, kind))
        else:
            header.append((f.name, kind))
            if isinstance(kind, MessageList):
                lists.append((f.name, kind))
    layout = _Layout(tuple(header), tuple(arrays), tuple(lists), tuple(body), blobs[0] if blobs else None)
    kinds_of_payload = sum(map(bool, (arrays or lists, body, blobs)))
    if kinds_of_payload > 1 or len(blobs) > 1:
        raise TypeError(f"{cls.__name__}: a payload holds arrays, a JSON body or one blob, not several")
    return layout


class WireRecord:
    """A dataclass declared with `wire` fields, encoded and decoded from those declarations.

    A subclass sets SCHEMA and may set WIRE_CONSTANTS (header entries that travel with fixed
    values and no field), MAX_BODY_BYTES, and override `validate_header` and `validate`.
    """

    SCHEMA: ClassVar[str]
    WIRE_CONSTANTS: ClassVar[tuple[tuple[str, Any], ...]] = ()
    MAX_BODY_BYTES: ClassVar[int] = 1024 * 1024

    def replace(self, **changes: Any):
        """A copy with some fields changed (arrays are shared, not copied)."""
        return dataclasses.replace(self, **changes)

    @classmethod
    def validate_header(cls, values: dict[str, Any], schema: str) -> None:
        """Rules among header fields (a MessageList's value: its items' headers)."""

    @classmethod
    def validate(cls, values: dict[str, Any], schema: str, decoded: bool) -> None:
        """Rules among all fields, as sent or as received; on decode it may refine `values`."""

    def encode(self, max_bytes: int = DEFAULT_MAX_BYTES) -> tuple[bytes, bytes]:
        """(payload, attachment), after every check a sender makes."""
        cls, s = type(self), self.SCHEMA
        layout = layout_of(cls)
        entries, values = self._sent_header(s)
        header = {**envelope(s), **entries}
        if layout.payload == "arrays":
            payload, packing = pack_arrays(self._sent_arrays(s, values), max_bytes, s)
            header.update(packing)
        elif layout.payload == "body":
            body = {name: kind.to_wire(getattr(self, name), name, s) for name, kind in layout.body}
            values.update(body)
            cls.validate(values, s, decoded=False)
            payload = json_bytes(body)
            if len(payload) > cls.MAX_BODY_BYTES:
                raise WireError(f"{s}: {len(payload)} bytes of payload exceed {cls.MAX_BODY_BYTES}")
        elif layout.payload == "blob":
            payload = to_bytes(getattr(self, layout.blob), layout.blob)
            if len(payload) > max_bytes:
                raise WireError(f"{s}: {len(payload)} bytes of {layout.blob} exceed the limit of {max_bytes}")
            values[layout.blob] = payload
            cls.validate(values, s, decoded=False)
        else:
            payload = b""
            cls.validate(values, s, decoded=False)
        return payload, header_bytes(header)

    def _sent_header(self, schema: str) -> tuple[dict[str, Any], dict[str, Any]]:
        """The header entries of this message (no envelope) and its header values, checked:
        an Inline field's value is its message, a MessageList's its items' header values."""
        cls = type(self)
        entries: dict[str, Any] = {}
        values: dict[str, Any] = {}
        for name, kind in layout_of(cls).header:
            value = getattr(self, name)
            if isinstance(kind, Inline):
                if not isinstance(value, kind.message):
                    raise WireError(f"{schema}: {name} must be a {kind.message.__name__}")
                inline_entries, inline_values = value._sent_header(schema)
                type(value).validate(inline_values, schema, decoded=False)
                entries.update(inline_entries)
                values[name] = value
            elif isinstance(kind, MessageList):
                if not isinstance(value, (list, tuple)):
                    raise WireError(f"{schema}: {name} must be a list of {kind.message.__name__}")
                for index, item in enumerate(value):
                    if not isinstance(item, kind.message):
                        raise WireError(f"{schema}: {name}[{index}] is not a {kind.message.__name__}")
                parts = [item._sent_header(item.SCHEMA) for item in value]
                entries[name] = [item_entries for item_entries, _ in parts]
                values[name] = [item_values for _, item_values in parts]
            else:
                entries[name] = values[name] = kind.to_wire(value, name, schema)
        entries.update(cls.WIRE_CONSTANTS)
        cls.validate_header(values, schema)
        return entries, values

    def _sent_arrays(self, schema: str, values: dict[str, Any]) -> list[tuple[str, np.ndarray]]:
        """This message's arrays and its listed messages' (their names prefixed), cast to their
        dtypes and checked as a sender checks them, then `validate`; fills in `values`."""
        cls = type(self)
        layout = layout_of(cls)
        arrays: dict[str, np.ndarray] = {}
        bound: dict[str, int] = {}
        for name, spec in layout.arrays:
            value = getattr(self, name)
            if value is None and spec.fill is not None:
                arrays[name] = spec.filled(name, bound, schema)
            else:
                arrays[name] = as_array(value, spec.dtype, name, schema)
            spec.check_shape(arrays[name], name, bound, schema)
        for name, spec in layout.arrays:
            spec.check_values(arrays[name], name, schema, decoded=False)
        values.update(arrays)
        packed = list(arrays.items())
        for name, _ in layout.lists:
            items = getattr(self, name)
            for index, (item, item_values) in enumerate(zip(items, values[name])):
                item_arrays = item._sent_arrays(item.SCHEMA, item_values)
                packed.extend((f"{index}/{key}", array) for key, array in item_arrays)
            values[name] = list(items)
        cls.validate(values, schema, decoded=False)
        return packed

    @classmethod
    def decode(cls, payload: Any, attachment: Any, max_bytes: int = DEFAULT_MAX_BYTES):
        """The message in (payload, attachment), after every check a receiver makes."""
        s = cls.SCHEMA
        layout = layout_of(cls)
        header = parse_header(attachment, s)
        values = cls._header_values(header, s)
        arrays: dict[str, np.ndarray] = {}
        if layout.payload == "arrays":
            unpacked = unpack_arrays(payload, header, s, max_bytes)
            expected = {name for name, _ in layout.arrays}
            for name, kind in layout.lists:
                item_names = [key for key, _ in layout_of(kind.message).arrays]
                expected.update(f"{index}/{key}" for index in range(len(values[name])) for key in item_names)
            unexpected = sorted(set(unpacked) - expected)
            if unexpected:
                raise WireError(f"{s}: unexpected arrays {unexpected[:8]}")
            arrays = cls._received_arrays(unpacked, "", s)
            for name, kind in layout.lists:
                items = []
                for index, item_values in enumerate(values[name]):
                    where = f"{s} {name}[{index}]"  # errors name the item: "tandem.SegmentReply segments[2]"
                    item_arrays = kind.message._received_arrays(unpacked, f"{index}/", where)
                    items.append(kind.message._finish(item_values, item_arrays, where))
                values[name] = items
        elif layout.payload == "body":
            data = to_bytes(payload, "payload")
            if len(data) > cls.MAX_BODY_BYTES:
                raise WireError(f"{s}: payload of {len(data)} bytes exceeds {cls.MAX_BODY_BYTES}")
            body = json_object(data, "payload", s)
            values.update({name: kind.from_wire(body, name, s, "payload") for name, kind in layout.body})
        elif layout.payload == "blob":
            data = to_bytes(payload, "payload")
            if len(data) > max_bytes:
                raise WireError(f"{s}: payload of {len(data)} bytes exceeds the limit of {max_bytes}")
            values[layout.blob] = data
        elif to_bytes(payload, "payload"):
            raise WireError(f"{s}: a {cls.__name__} carries no payload")
        return cls._finish(values, arrays, s)

    @classmethod
    def _header_values(cls, header: dict[str, Any], schema: str) -> dict[str, Any]:
        """The header fields of `header` (lists: their items' header values), checked."""
        values: dict[str, Any] = {}
        for name, kind in layout_of(cls).header:
            if isinstance(kind, Inline):
                values[name] = kind.message._finish(kind.message._header_values(header, schema), {}, schema)
            elif isinstance(kind, MessageList):
                items = get_value(header, name, list, schema)
                for index, item in enumerate(items):
                    if not isinstance(item, dict):
                        raise WireError(f"{schema}: {name}[{index}] must be an object")
                values[name] = [kind.message._header_values(item, f"{schema} {name}[{index}]")
                                for index, item in enumerate(items)]
            else:
                values[name] = kind.from_wire(header, name, schema, "header")
        for name, value in cls.WIRE_CONSTANTS:
            if name not in header:
                raise WireError(f"{schema}: header field '{name}' is missing")
            if type(header[name]) is not type(value) or header[name] != value:
                raise WireError(f"{schema}: header field '{name}' must be {value!r}, got {header[name]!r}")
        cls.validate_header(values, schema)
        return values

    @classmethod
    def _received_arrays(cls, arrays: dict[str, np.ndarray], prefix: str, schema: str) -> dict[str, np.ndarray]:
        """This message's arrays out of the unpacked ones: present, of their dtypes, checked."""
        mine: dict[str, np.ndarray] = {}
        bound: dict[str, int] = {}
        for name, spec in layout_of(cls).arrays:
            key = prefix + name
            if key not in arrays:
                raise WireError(f"{schema}: array '{key}' is missing")
            if arrays[key].dtype != np.dtype(spec.dtype):
                raise WireError(f"{schema}: array '{key}' must be {np.dtype(spec.dtype)}, got {arrays[key].dtype}")
            mine[name] = arrays[key]
            spec.check_shape(mine[name], name, bound, schema)
        for name, spec in layout_of(cls).arrays:
            spec.check_values(mine[name], name, schema, decoded=True)
        return mine

    @classmethod
    def _finish(cls, values: dict[str, Any], arrays: dict[str, np.ndarray], schema: str):
        """The received message from its checked header values and arrays, after `validate`."""
        values = {**values, **arrays}
        cls.validate(values, schema, decoded=True)
        return cls(**values)


@dataclass(kw_only=True, eq=False)
class Message(WireRecord):
    """A record with its sender's id and its number in that sender's sequence, first in its
    header: the publisher stamps both (`common.transport.pubsub`), the receiver's
    `SequenceTracker` counts gaps by them."""

    sender: str = wire(Str(max_len=MAX_ID_LENGTH), default="")
    seq: int = wire(Int(0, MAX_VERSION), default=0)
