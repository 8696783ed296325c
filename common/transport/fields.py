"""The kinds of field a message declares, and the checks each kind makes on its values.

A message (`common.transport.record`) is a dataclass whose fields say what they are on the wire:
``num_classes: int = wire(Int(1, 32767))``. The kinds:

* header fields, entries of the JSON header: `Int`, `Float`, `Str` (with choices, a length
  limit, a check of its own), `JsonDict`; `wire(kind, body=True)` puts one in a JSON payload
  instead (metrics, which may be larger than a header may be);
* `Array`, one of the payload's numpy arrays: a dtype, a shape rule whose named dimensions
  (``"N"``, ``Dim("T", at_least=1)``) must agree across the message's arrays, and the value
  rules (finite, bounds, grid values) that every array of it must pass;
* `MessageList`, a list of other messages (a reply's segments): their headers as a list under
  the field's name, their arrays in the payload, each name prefixed with its index (``"0/obs"``);
* `Inline`, one other header-only message whose header entries are written into ours;
* `Blob`, the whole payload as opaque bytes (weights).

Each kind refuses a bad value with a `WireError` naming the schema, the field and what is wrong:
`to_wire` as a sender converts and checks a value, `from_wire` as a receiver reads one.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Any, Callable

import numpy as np

from common.sim.grid import GridFormatError, as_grid_batch
from common.transport.codec import WireError, check_bounds, get_int, get_str, get_value, json_safe

EXPLORER_VIEW = "explorer"  # grids with the finger's marker (63)
DISCRIMINATOR_VIEW = "discriminator"  # grids without it: 0, 127 and 255 only

WIRE = "wire"  # the dataclass metadata key that holds a field's kind
IN_BODY = "body"  # the metadata key that says a header kind travels in a JSON payload


def wire(kind: Any, *, body: bool = False, **field_options: Any) -> Any:
    """A dataclass field that travels as `kind` (`default=` and `default_factory=` pass through)."""
    return dataclasses.field(metadata={WIRE: kind, IN_BODY: body}, **field_options)


def _is_int(value: Any) -> bool:
    return isinstance(value, (int, np.integer)) and not isinstance(value, bool)


def _describe_range(lo: float | None, hi: float | None) -> str:
    if lo is not None and hi is not None:
        return f"in [{lo}, {hi}]"
    if lo == 0:
        return "non-negative"
    return f"at least {lo}" if lo is not None else f"at most {hi}"


# --------------------------------------------------------------------------------------------
# Header kinds: to_wire(value, name, schema) -> JSON value; from_wire(source, name, schema, where)


@dataclass(frozen=True)
class Int:
    """An integer in [lo, hi] (hi None: no upper bound); `optional` lets None through."""

    lo: int = 0
    hi: int | None = None
    optional: bool = False

    def to_wire(self, value: Any, name: str, schema: str) -> int | None:
        if value is None and self.optional:
            return None
        if not _is_int(value) or value < self.lo or (self.hi is not None and value > self.hi):
            text = "a non-negative integer" if (self.lo, self.hi) == (0, None) else \
                f"an integer {_describe_range(self.lo, self.hi)}"
            raise WireError(f"{schema}: {name} must be {text}{' or None' if self.optional else ''}, got {value!r}")
        return int(value)

    def from_wire(self, source: dict[str, Any], name: str, schema: str, where: str) -> int | None:
        if not self.optional:
            return get_int(source, name, schema, self.lo, self.hi, where)
        value = get_value(source, name, (int, type(None)), schema, where)
        if value is not None:
            check_bounds(value, name, schema, self.lo, self.hi, where)
        return value


@dataclass(frozen=True)
class Float:
    """A finite number, at least `lo` where given."""

    lo: float | None = None

    def to_wire(self, value: Any, name: str, schema: str) -> float:
        number = isinstance(value, (int, float, np.integer, np.floating)) and not isinstance(value, (bool, np.bool_))
        if not number or not math.isfinite(value) or (self.lo is not None and value < self.lo):
            at_least = "" if self.lo is None else f" >= {self.lo}"
            raise WireError(f"{schema}: {name} must be a finite number{at_least}, got {value!r}")
        return float(value)

    def from_wire(self, source: dict[str, Any], name: str, schema: str, where: str) -> float:
        value = get_value(source, name, float, schema, where)
        check_bounds(value, name, schema, self.lo, None, where)
        return value


@dataclass(frozen=True)
class Str:
    """A string of at most `max_len` characters (cut to it on encode where `truncate`), one of
    `choices` where given, and passing `check(value, name, schema)` where given."""

    max_len: int = 4096
    allow_empty: bool = True
    choices: tuple[str, ...] | None = None
    truncate: bool = False
    check: Callable[[str, str, str], None] | None = None

    def to_wire(self, value: Any, name: str, schema: str) -> str:
        if not isinstance(value, str):
            raise WireError(f"{schema}: {name} must be a string, got {type(value).__name__}")
        if len(value) > self.max_len:
            if not self.truncate:
                raise WireError(f"{schema}: {name} is longer than {self.max_len} characters")
            value = value[: self.max_len]
        return self._checked(value, name, schema)

    def from_wire(self, source: dict[str, Any], name: str, schema: str, where: str) -> str:
        return self._checked(get_str(source, name, schema, self.max_len, True, where), name, schema)

    def _checked(self, value: str, name: str, schema: str) -> str:
        if not self.allow_empty and not value:
            raise WireError(f"{schema}: {name} must be a non-empty string")
        if self.choices is not None and value not in self.choices:
            raise WireError(f"{schema}: {name} must be one of {self.choices}, got {value!r}")
        if self.check is not None:
            self.check(value, name, schema)
        return value


@dataclass(frozen=True)
class JsonDict:
    """A JSON object; on encode numpy scalars become plain numbers and NaN or infinity null."""

    def to_wire(self, value: Any, name: str, schema: str) -> dict[str, Any]:
        if not isinstance(value, dict):
            raise WireError(f"{schema}: {name} must be a dict")
        return json_safe(value)

    def from_wire(self, source: dict[str, Any], name: str, schema: str, where: str) -> dict[str, Any]:
        return get_value(source, name, dict, schema, where)


@dataclass(frozen=True)
class Inline:
    """Another header-only message, its header entries written into ours."""

    message: type


@dataclass(frozen=True)
class MessageList:
    """A list of other messages: their headers as a list under our field, their arrays in ours."""

    message: type


@dataclass(frozen=True)
class Blob:
    """The whole payload, as opaque bytes."""


# --------------------------------------------------------------------------------------------
# Arrays


@dataclass(frozen=True)
class Dim:
    """A named dimension of an array's shape: the same size in every array that names it."""

    name: str
    at_least: int = 0


@dataclass(frozen=True)
class Array:
    """A numpy array of `dtype` and `shape` (ints are fixed sizes, names or `Dim`s shared ones).

    finite: no NaN or infinity. lo, hi: every value in [lo, hi] (`range_text` says so in the
    error). magnitude: every |value| at most this. grids: the trailing three axes are grids in
    EXPLORER_VIEW (the finger's marker allowed) or DISCRIMINATOR_VIEW, checked on decode only.
    fill: None is sent as an array of this value, in the shape the named dimensions give. A bool
    array must hold bytes 0 and 1 only.
    """

    dtype: str
    shape: tuple[int | str | Dim, ...]
    finite: bool = False
    lo: float | None = None
    hi: float | None = None
    range_text: str | None = None
    magnitude: float | None = None
    grids: str | None = None
    fill: int | None = None

    def dims(self) -> tuple[int | Dim, ...]:
        return tuple(Dim(d) if isinstance(d, str) else d for d in self.shape)

    def shape_text(self, bound: dict[str, int]) -> str:
        """The shape rule as a person reads it, with the named sizes already known."""
        dims = self.dims()
        names = [d.name if isinstance(d, Dim) else str(d) for d in dims]
        text = f"({', '.join(names)}{',' if len(names) == 1 else ''})"
        minima = [f"{d.name} >= {d.at_least}" for d in dims if isinstance(d, Dim) and d.at_least]
        known = [f"{d.name} = {bound[d.name]}" for d in dims if isinstance(d, Dim) and d.name in bound]
        rules = minima + known
        return text + (f" with {', '.join(rules)}" if rules else "")

    def check_shape(self, array: np.ndarray, name: str, bound: dict[str, int], schema: str) -> None:
        """`array`'s shape follows the rule; binds the named sizes it is the first to give."""
        dims = self.dims()
        fits = array.ndim == len(dims)
        for dim, size in zip(dims, array.shape) if fits else ():
            if isinstance(dim, Dim):
                fits = fits and size >= dim.at_least and bound.get(dim.name, size) == size
            else:
                fits = fits and size == dim
        if not fits:
            raise WireError(f"{schema}: '{name}' must have shape {self.shape_text(bound)}, got {tuple(array.shape)}")
        for dim, size in zip(dims, array.shape):
            if isinstance(dim, Dim):
                bound.setdefault(dim.name, size)

    def filled(self, name: str, bound: dict[str, int], schema: str) -> np.ndarray:
        """What None is sent as: `fill` throughout, in the shape the named sizes give."""
        dims = self.dims()
        unknown = [d.name for d in dims if isinstance(d, Dim) and d.name not in bound]
        if self.fill is None or unknown:
            raise WireError(f"{schema}: '{name}' must be an array, got None")
        shape = tuple(bound[d.name] if isinstance(d, Dim) else d for d in dims)
        return np.full(shape, self.fill, dtype=self.dtype)

    def check_values(self, array: np.ndarray, name: str, schema: str, decoded: bool) -> None:
        """The value rules; grids only when `decoded` (the sender trusts its own)."""
        if array.dtype == np.bool_ and array.size and array.view(np.uint8).max() > 1:
            raise WireError(f"{schema}: '{name}' holds bytes other than 0 and 1")
        if self.finite and array.size and not np.isfinite(array).all():
            raise WireError(f"{schema}: '{name}' contains NaN or infinity")
        if (self.lo is not None or self.hi is not None) and array.size:
            low, high = array.min(), array.max()
            if (self.lo is not None and low < self.lo) or (self.hi is not None and high > self.hi):
                text = self.range_text or _describe_range(self.lo, self.hi)
                raise WireError(f"{schema}: {name} must be {text}; found [{low}, {high}]")
        if self.magnitude is not None and array.size:
            worst = float(np.abs(array).max())
            if worst > self.magnitude:
                raise WireError(f"{schema}: |{name}| must be at most {self.magnitude:g}; found {worst:g}")
        if self.grids is not None and decoded:
            # The one grid check (common.sim.grid), on the grids along the trailing three axes.
            grids = array.reshape(-1, *array.shape[array.ndim - 3:])
            try:
                as_grid_batch(grids, allow_marker=self.grids == EXPLORER_VIEW, batch_only=True)
            except GridFormatError as error:
                raise WireError(f"{schema}: '{name}': {error}") from None
