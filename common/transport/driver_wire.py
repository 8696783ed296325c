"""The robot driver protocol: what `tandem robot run` and a finger's driver say to each other.

The messages sit beside the training messages of `common.transport.messages` and follow their
rules, with their headers written by hand: a message is a dataclass with ``encode() -> (payload,
attachment)`` and ``decode(payload, attachment)``; the attachment is a small JSON header (schema
name, `SCHEMA_VERSION`, sender, seq) and these messages carry every field in it, with an empty
payload. Their keys are `common.transport.keys.Keys.robot_command`, `robot_heartbeat` and
`robot_stop`, under ``tandem/<run>/robot/<driver>/``.

Three request/reply exchanges (zenoh queries to the driver's queryables):

* command (served in order, one at a time):
  - `TrialStart` {trial, object, start} -> `TrialReady` {trial, status, cell, object, pose, message}.
    The runner says which trial begins, which object it wants placed (a label, or null where the
    driver or an operator decides) and the start cell. The driver answers once the object is in
    place and the finger stands at the start: a simulated driver places trial `trial`'s object as
    `tandem eval` would; on hardware, an operator does. `object` in the reply is the label placed
    where the driver knows it (null where it does not), `pose` the true pose where known (sim).
    A trial start also ends whatever trial was on and releases a latched emergency stop.
  - `MoveCommand` {trial, step, move, target} -> `MoveReply` {trial, step, status, reading, cell,
    message}. Exactly one of `move` (0 up, 1 right, 2 down, 3 left: the finger steps one cell and
    reads the cell it steps into) and `target` ([row, col]: the finger travels lifted to that cell
    and reads nothing). `step` counts the trial's commands from 0; a driver refuses any other step
    (a stale or repeated command) with status fault. The reply's `status`:
    ok (the move was made; `reading` is contact or free, null for a target), blocked (the arm
    could not make it for a reason other than a sensed contact: nothing was read), out_of_bounds
    (the target cell lies outside the driver's workspace: nothing was read) or fault (anything
    else, said in `message`). `cell` is where the finger stands after the command. After a contact
    reading the finger stands where it was (it touched the cell, it did not enter it); after a
    free one, on the cell it read.
* heartbeat: `Heartbeat` {sent_at} -> `DriverStatus` {driver, kind, state, trial, objects,
  num_classes, noise, seed, latency_s}: the runner asks every second; a driver that hears none for
  its dead-man time while a trial is on halts the finger as on an emergency stop.
* stop: `EmergencyStop` {reason} -> `StopAck` {stopped, message}, on its own queryable so that it
  never waits behind a move: the driver halts at once (a move in progress is cut short and answered
  with status fault) and refuses moves until the next trial start.

A field that is missing, of the wrong type or out of range makes `decode` raise a `WireError`
naming it; nothing is guessed. A driver answers a command it cannot decode with an error reply
carrying that text (and logs it, counts it and goes on serving); the runner ends the trial as a
fault on an error reply, a malformed reply, a reply of another trial or step, or none in time.
"""

from __future__ import annotations

import dataclasses
import math
from abc import ABC, abstractmethod
from dataclasses import dataclass
from typing import Any, ClassVar

import numpy as np

from common.sim.grid import GRID_SIZE, NUM_MOVES
from common.transport.codec import (
    MAX_HEADER_BYTES,
    MAX_ID_LENGTH,
    MAX_VERSION,
    WireError,
    common_fields,
    common_header,
    get_int,
    get_str,
    get_value,
    header_bytes,
    json_object,
    parse_header,
    to_bytes,
)

MOVE_STATUSES = ("ok", "blocked", "out_of_bounds", "fault")
READY_STATUSES = ("ok", "fault")
READINGS = ("contact", "free")
DRIVER_KINDS = ("sim", "hardware")
DRIVER_STATES = ("idle", "ready", "moving", "stopped")
MAX_MESSAGE_TEXT = 2000
MAX_CLASSES = 1 << 16


def _int(value: Any, name: str, s: str, lo: int, hi: int) -> int:
    if not isinstance(value, (int, np.integer)) or isinstance(value, bool) or not lo <= value <= hi:
        raise WireError(f"{s}: {name} must be an integer in [{lo}, {hi}], got {value!r}")
    return int(value)


def _optional_int(header: dict, name: str, s: str, lo: int, hi: int) -> int | None:
    value = get_value(header, name, (int, type(None)), s)
    return None if value is None else _int(value, name, s, lo, hi)


def _cell(value: Any, name: str, s: str) -> tuple[int, int]:
    """A grid cell: [row, col], both in [0, 60)."""
    if not isinstance(value, (list, tuple)) or len(value) != 2:
        raise WireError(f"{s}: {name} must be a cell [row, col], got {value!r}")
    return (_int(value[0], f"{name}[0] (row)", s, 0, GRID_SIZE - 1),
            _int(value[1], f"{name}[1] (col)", s, 0, GRID_SIZE - 1))


def _optional_cell(header: dict, name: str, s: str) -> tuple[int, int] | None:
    value = get_value(header, name, (list, type(None)), s)
    return None if value is None else _cell(value, name, s)


def _choice(value: Any, name: str, choices: tuple[str, ...], s: str) -> str:
    if value not in choices:
        raise WireError(f"{s}: {name} must be one of {choices}, got {value!r}")
    return value


def _text(value: Any, name: str, s: str) -> str:
    if not isinstance(value, str):
        raise WireError(f"{s}: {name} must be a string, got {type(value).__name__}")
    return value[:MAX_MESSAGE_TEXT]


def _finite(value: Any, name: str, s: str, lo: float = -math.inf) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)) \
            or not math.isfinite(value) or value < lo:
        raise WireError(f"{s}: {name} must be a finite number >= {lo}, got {value!r}")
    return float(value)


def _header_only(cls, payload: Any, attachment: Any) -> tuple[dict, str]:
    s = cls.SCHEMA
    header = parse_header(attachment, s)
    if to_bytes(payload, "payload"):
        raise WireError(f"{s}: carries no payload")
    return header, s


class _DriverMessage(ABC):
    SCHEMA: ClassVar[str]

    def replace(self, **changes: Any):
        """A copy with some fields changed."""
        return dataclasses.replace(self, **changes)

    @abstractmethod
    def _fields(self) -> dict[str, Any]:
        """The message's own header fields, beside the common ones (schema, sender, seq)."""

    def encode(self) -> tuple[bytes, bytes]:
        header = common_header(self.SCHEMA, self.sender, self.seq)
        header.update(self._fields())
        return b"", header_bytes(header)


@dataclass(kw_only=True)
class TrialStart(_DriverMessage):
    SCHEMA: ClassVar[str] = "tandem.robot.TrialStart"
    trial: int
    object: int | None = None  # the label to place; None: the driver (or its operator) decides
    start: tuple[int, int] = (0, 0)
    sender: str = ""
    seq: int = 0

    def _fields(self) -> dict[str, Any]:
        s = self.SCHEMA
        return {"trial": _int(self.trial, "trial", s, 0, MAX_VERSION),
                "object": None if self.object is None else _int(self.object, "object", s, 0, MAX_CLASSES),
                "start": list(_cell(self.start, "start", s))}

    @classmethod
    def decode(cls, payload: Any, attachment: Any) -> TrialStart:
        header, s = _header_only(cls, payload, attachment)
        return cls(trial=get_int(header, "trial", s, lo=0, hi=MAX_VERSION),
                   object=_optional_int(header, "object", s, 0, MAX_CLASSES),
                   start=_cell(get_value(header, "start", list, s), "start", s), **common_fields(header, s))


@dataclass(kw_only=True)
class TrialReady(_DriverMessage):
    SCHEMA: ClassVar[str] = "tandem.robot.TrialReady"
    trial: int
    status: str = "ok"
    cell: tuple[int, int] = (0, 0)
    object: int | None = None  # the label placed, where the driver knows it
    pose: dict[str, float] | None = None  # {x, y, yaw_deg}: the true pose, where known (sim)
    message: str = ""
    sender: str = ""
    seq: int = 0

    def _fields(self) -> dict[str, Any]:
        s = self.SCHEMA
        return {"trial": _int(self.trial, "trial", s, 0, MAX_VERSION),
                "status": _choice(self.status, "status", READY_STATUSES, s),
                "cell": list(_cell(self.cell, "cell", s)),
                "object": None if self.object is None else _int(self.object, "object", s, 0, MAX_CLASSES),
                "pose": _pose(self.pose, s), "message": _text(self.message, "message", s)}

    @classmethod
    def decode(cls, payload: Any, attachment: Any) -> TrialReady:
        header, s = _header_only(cls, payload, attachment)
        return cls(trial=get_int(header, "trial", s, lo=0, hi=MAX_VERSION),
                   status=_choice(get_value(header, "status", str, s), "status", READY_STATUSES, s),
                   cell=_cell(get_value(header, "cell", list, s), "cell", s),
                   object=_optional_int(header, "object", s, 0, MAX_CLASSES),
                   pose=_pose(get_value(header, "pose", (dict, type(None)), s), s),
                   message=_text(get_value(header, "message", str, s), "message", s), **common_fields(header, s))


def _pose(value: Any, s: str) -> dict[str, float] | None:
    if value is None:
        return None
    if not isinstance(value, dict) or set(value) != {"x", "y", "yaw_deg"}:
        raise WireError(f"{s}: pose must be null or {{x, y, yaw_deg}}, got {value!r}")
    return {name: _finite(value[name], f"pose.{name}", s) for name in ("x", "y", "yaw_deg")}


@dataclass(kw_only=True)
class MoveCommand(_DriverMessage):
    SCHEMA: ClassVar[str] = "tandem.robot.MoveCommand"
    trial: int
    step: int
    move: int | None = None
    target: tuple[int, int] | None = None
    sender: str = ""
    seq: int = 0

    def _fields(self) -> dict[str, Any]:
        s = self.SCHEMA
        if (self.move is None) == (self.target is None):
            raise WireError(f"{s}: exactly one of move and target must be given")
        return {"trial": _int(self.trial, "trial", s, 0, MAX_VERSION), "step": _int(self.step, "step", s, 0, MAX_VERSION),
                "move": None if self.move is None else _int(self.move, "move", s, 0, NUM_MOVES - 1),
                "target": None if self.target is None else list(_cell(self.target, "target", s))}

    @classmethod
    def decode(cls, payload: Any, attachment: Any) -> MoveCommand:
        header, s = _header_only(cls, payload, attachment)
        move = _optional_int(header, "move", s, 0, NUM_MOVES - 1)
        target = _optional_cell(header, "target", s)
        if (move is None) == (target is None):
            raise WireError(f"{s}: exactly one of move and target must be given (got move {move!r}, target {target!r})")
        return cls(trial=get_int(header, "trial", s, lo=0, hi=MAX_VERSION),
                   step=get_int(header, "step", s, lo=0, hi=MAX_VERSION), move=move, target=target,
                   **common_fields(header, s))


@dataclass(kw_only=True)
class MoveReply(_DriverMessage):
    SCHEMA: ClassVar[str] = "tandem.robot.MoveReply"
    trial: int
    step: int
    status: str
    cell: tuple[int, int]
    reading: str | None = None
    message: str = ""
    sender: str = ""
    seq: int = 0

    def _fields(self) -> dict[str, Any]:
        s = self.SCHEMA
        status = _choice(self.status, "status", MOVE_STATUSES, s)
        reading = None if self.reading is None else _choice(self.reading, "reading", READINGS, s)
        if reading is not None and status != "ok":
            raise WireError(f"{s}: only status ok carries a reading (status {status}, reading {reading})")
        return {"trial": _int(self.trial, "trial", s, 0, MAX_VERSION), "step": _int(self.step, "step", s, 0, MAX_VERSION),
                "status": status, "reading": reading, "cell": list(_cell(self.cell, "cell", s)),
                "message": _text(self.message, "message", s)}

    @classmethod
    def decode(cls, payload: Any, attachment: Any) -> MoveReply:
        header, s = _header_only(cls, payload, attachment)
        status = _choice(get_value(header, "status", str, s), "status", MOVE_STATUSES, s)
        reading = get_value(header, "reading", (str, type(None)), s)
        if reading is not None:
            _choice(reading, "reading", READINGS, s)
            if status != "ok":
                raise WireError(f"{s}: only status ok carries a reading (status {status}, reading {reading})")
        return cls(trial=get_int(header, "trial", s, lo=0, hi=MAX_VERSION),
                   step=get_int(header, "step", s, lo=0, hi=MAX_VERSION), status=status, reading=reading,
                   cell=_cell(get_value(header, "cell", list, s), "cell", s),
                   message=_text(get_value(header, "message", str, s), "message", s), **common_fields(header, s))


@dataclass(kw_only=True)
class Heartbeat(_DriverMessage):
    SCHEMA: ClassVar[str] = "tandem.robot.Heartbeat"
    sent_at: float = 0.0  # the runner's time.time()
    sender: str = ""
    seq: int = 0

    def _fields(self) -> dict[str, Any]:
        return {"sent_at": _finite(self.sent_at, "sent_at", self.SCHEMA, 0.0)}

    @classmethod
    def decode(cls, payload: Any, attachment: Any) -> Heartbeat:
        header, s = _header_only(cls, payload, attachment)
        return cls(sent_at=_finite(get_value(header, "sent_at", float, s), "sent_at", s, 0.0), **common_fields(header, s))


@dataclass(kw_only=True)
class DriverStatus(_DriverMessage):
    """The heartbeat's answer: who the driver is and what it is doing. A simulated driver also
    says its object set, noise and seed (null on hardware, where the world says them)."""

    SCHEMA: ClassVar[str] = "tandem.robot.DriverStatus"
    driver: str
    kind: str
    state: str
    num_classes: int
    trial: int | None = None
    objects: str | None = None
    noise: float | None = None
    seed: int | None = None
    latency_s: float = 0.0
    sender: str = ""
    seq: int = 0

    def _fields(self) -> dict[str, Any]:
        s = self.SCHEMA
        if not isinstance(self.driver, str) or not 0 < len(self.driver) <= MAX_ID_LENGTH:
            raise WireError(f"{s}: driver must be a name of 1 to {MAX_ID_LENGTH} characters")
        return {"driver": self.driver, "kind": _choice(self.kind, "kind", DRIVER_KINDS, s),
                "state": _choice(self.state, "state", DRIVER_STATES, s),
                "num_classes": _int(self.num_classes, "num_classes", s, 1, MAX_CLASSES),
                "trial": None if self.trial is None else _int(self.trial, "trial", s, 0, MAX_VERSION),
                "objects": None if self.objects is None else _text(self.objects, "objects", s),
                "noise": None if self.noise is None else _finite(self.noise, "noise", s, 0.0),
                "seed": None if self.seed is None else _int(self.seed, "seed", s, 0, MAX_VERSION),
                "latency_s": _finite(self.latency_s, "latency_s", s, 0.0)}

    @classmethod
    def decode(cls, payload: Any, attachment: Any) -> DriverStatus:
        header, s = _header_only(cls, payload, attachment)
        noise = get_value(header, "noise", (float, type(None)), s)
        objects = get_value(header, "objects", (str, type(None)), s)
        return cls(driver=get_str(header, "driver", s, max_len=MAX_ID_LENGTH, allow_empty=False),
                   kind=_choice(get_value(header, "kind", str, s), "kind", DRIVER_KINDS, s),
                   state=_choice(get_value(header, "state", str, s), "state", DRIVER_STATES, s),
                   num_classes=get_int(header, "num_classes", s, lo=1, hi=MAX_CLASSES),
                   trial=_optional_int(header, "trial", s, 0, MAX_VERSION),
                   objects=None if objects is None else _text(objects, "objects", s),
                   noise=None if noise is None else _finite(noise, "noise", s, 0.0),
                   seed=_optional_int(header, "seed", s, 0, MAX_VERSION),
                   latency_s=_finite(get_value(header, "latency_s", float, s), "latency_s", s, 0.0),
                   **common_fields(header, s))


@dataclass(kw_only=True)
class EmergencyStop(_DriverMessage):
    SCHEMA: ClassVar[str] = "tandem.robot.EmergencyStop"
    reason: str = ""
    sender: str = ""
    seq: int = 0

    def _fields(self) -> dict[str, Any]:
        return {"reason": _text(self.reason, "reason", self.SCHEMA)}

    @classmethod
    def decode(cls, payload: Any, attachment: Any) -> EmergencyStop:
        header, s = _header_only(cls, payload, attachment)
        return cls(reason=_text(get_value(header, "reason", str, s), "reason", s), **common_fields(header, s))


@dataclass(kw_only=True)
class StopAck(_DriverMessage):
    SCHEMA: ClassVar[str] = "tandem.robot.StopAck"
    stopped: bool = True
    message: str = ""
    sender: str = ""
    seq: int = 0

    def _fields(self) -> dict[str, Any]:
        if not isinstance(self.stopped, bool):
            raise WireError(f"{self.SCHEMA}: stopped must be a boolean")
        return {"stopped": self.stopped, "message": _text(self.message, "message", self.SCHEMA)}

    @classmethod
    def decode(cls, payload: Any, attachment: Any) -> StopAck:
        header, s = _header_only(cls, payload, attachment)
        return cls(stopped=get_value(header, "stopped", bool, s), message=_text(get_value(header, "message", str, s), "message", s),
                   **common_fields(header, s))


COMMANDS: dict[str, type] = {TrialStart.SCHEMA: TrialStart, MoveCommand.SCHEMA: MoveCommand}


def decode_command(payload: Any, attachment: Any) -> TrialStart | MoveCommand:
    """A command on the command key, whichever it is (by its header's schema)."""
    header = _parse_header_any(attachment)
    kind = COMMANDS.get(header.get("schema"))
    if kind is None:
        raise WireError(f"a command must be one of {sorted(COMMANDS)}, got schema {header.get('schema')!r}")
    return kind.decode(payload, attachment)


def _parse_header_any(attachment: Any) -> dict:
    raw = to_bytes(attachment, "attachment")
    if not raw:
        raise WireError("robot command: missing header (empty attachment)")
    if len(raw) > MAX_HEADER_BYTES:
        raise WireError(f"robot command: header of {len(raw)} bytes exceeds {MAX_HEADER_BYTES}")
    return json_object(raw, "header", "robot command")


__all__ = ["MOVE_STATUSES", "READY_STATUSES", "READINGS", "DRIVER_KINDS", "DRIVER_STATES", "TrialStart",
           "TrialReady", "MoveCommand", "MoveReply", "Heartbeat", "DriverStatus", "EmergencyStop", "StopAck",
           "decode_command"]
