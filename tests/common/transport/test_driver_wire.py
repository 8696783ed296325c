"""The robot driver protocol's messages: what round-trips, and what is refused, with which words."""

from __future__ import annotations

import json

import pytest

from common.transport.driver_wire import (
    DriverStatus,
    EmergencyStop,
    Heartbeat,
    MoveCommand,
    MoveReply,
    StopAck,
    TrialReady,
    TrialStart,
    decode_command,
)
from common.transport.codec import WireError
from common.transport.keys import Keys

GOOD = [
    TrialStart(trial=3, object=4, start=(0, 0)),
    TrialStart(trial=0),
    TrialReady(trial=3, cell=(0, 0), object=4, pose={"x": 0.15, "y": 0.14, "yaw_deg": 12.5}),
    TrialReady(trial=3, status="fault", cell=(5, 6), message="no object"),
    MoveCommand(trial=3, step=0, move=2),
    MoveCommand(trial=3, step=9, target=(59, 0)),
    MoveReply(trial=3, step=0, status="ok", reading="contact", cell=(1, 0)),
    MoveReply(trial=3, step=1, status="out_of_bounds", cell=(0, 0), message="off the plane"),
    Heartbeat(sent_at=1.5),
    DriverStatus(driver="finger", kind="hardware", state="ready", num_classes=10, trial=2, latency_s=1.0),
    EmergencyStop(reason="operator"),
    StopAck(stopped=True, message="halted"),
]


@pytest.mark.parametrize("message", GOOD, ids=lambda m: type(m).__name__)
def test_messages_round_trip(message):
    payload, attachment = message.encode()
    assert payload == b""
    assert type(message).decode(payload, attachment) == message


def test_decode_command_dispatches_on_the_schema():
    assert decode_command(*MoveCommand(trial=1, step=2, move=0).encode()) == MoveCommand(trial=1, step=2, move=0)
    assert isinstance(decode_command(*TrialStart(trial=1).encode()), TrialStart)
    with pytest.raises(WireError, match="a command must be one of"):
        decode_command(*Heartbeat().encode())
    with pytest.raises(WireError, match="missing header"):
        decode_command(b"", b"")


def _edited(message, **changes):
    """`message`'s header with fields changed (a field given as ... removed)."""
    header = json.loads(message.encode()[1])
    for name, value in changes.items():
        if value is ...:
            header.pop(name)
        else:
            header[name] = value
    return b"", json.dumps(header).encode()


@pytest.mark.parametrize("message, changes, words", [
    (MoveCommand(trial=1, step=0, move=1), {"move": 4}, "move must be an integer in [0, 3]"),
    (MoveCommand(trial=1, step=0, move=1), {"move": ...}, "'move' is missing"),
    (MoveCommand(trial=1, step=0, move=1), {"target": [3, 4]}, "exactly one of move and target"),
    (MoveCommand(trial=1, step=0, move=1), {"move": None}, "exactly one of move and target"),
    (MoveCommand(trial=1, step=0, move=1), {"step": -1}, "'step' = -1 is below 0"),
    (MoveCommand(trial=1, step=0, move=1), {"trial": "1"}, "'trial' must be int"),
    (MoveCommand(trial=1, step=0, target=(1, 1)), {"target": [60, 0]}, "target[0] (row) must be an integer in [0, 59]"),
    (MoveReply(trial=1, step=0, status="ok", reading="free", cell=(1, 1)), {"reading": "maybe"},
     "reading must be one of ('contact', 'free')"),
    (MoveReply(trial=1, step=0, status="ok", reading="free", cell=(1, 1)), {"status": "blocked"},
     "only status ok carries a reading"),
    (MoveReply(trial=1, step=0, status="ok", reading="free", cell=(1, 1)), {"status": "stuck"}, "status must be one of"),
    (MoveReply(trial=1, step=0, status="ok", reading="free", cell=(1, 1)), {"cell": [1]}, "cell must be a cell [row, col]"),
    (MoveReply(trial=1, step=0, status="ok", reading="free", cell=(1, 1)), {"cell": ...}, "'cell' is missing"),
    (TrialReady(trial=0, cell=(0, 0)), {"pose": {"x": 1.0}}, "pose must be null or"),
    (TrialStart(trial=0), {"start": [0, -1]}, "start[1] (col) must be an integer in [0, 59]"),
    (TrialStart(trial=0), {"v": 2}, "schema version 2 is not ours"),
    (DriverStatus(driver="f", kind="sim", state="idle", num_classes=10), {"kind": "robot"}, "kind must be one of"),
    (StopAck(), {"stopped": "yes"}, "'stopped' must be bool"),
])
def test_a_wrong_or_missing_field_is_refused_by_name(message, changes, words):
    with pytest.raises(WireError) as caught:
        type(message).decode(*_edited(message, **changes))
    assert words in str(caught.value)


def test_encode_refuses_what_decode_would():
    with pytest.raises(WireError, match="exactly one of move and target"):
        MoveCommand(trial=0, step=0).encode()
    with pytest.raises(WireError, match="only status ok carries a reading"):
        MoveReply(trial=0, step=0, status="fault", reading="free", cell=(0, 0)).encode()
    with pytest.raises(WireError, match="carries no payload"):
        MoveCommand.decode(b"x", MoveCommand(trial=0, step=0, move=0).encode()[1])


def test_robot_keys_live_under_the_run():
    keys = Keys("demo")
    assert keys.robot_command("ur5") == "tandem/demo/robot/ur5/command"
    assert keys.robot_heartbeat("ur5") == "tandem/demo/robot/ur5/heartbeat"
    assert keys.robot_stop("ur5") == "tandem/demo/robot/ur5/stop"
    with pytest.raises(WireError, match="driver name"):
        keys.robot_command("a/b")
