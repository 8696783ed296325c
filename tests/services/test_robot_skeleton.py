"""The driver skeleton for a real arm, run as a process with the simulated arm behind it."""

from __future__ import annotations

import json

from common.transport.driver_wire import MoveCommand, MoveReply, TrialReady, TrialStart
from common.transport.query import request
from tests.services.test_robot import MODELS, finish, robot_run, stop_driver
from tests.zenoh_fixtures import ChildProcess, run_keys, wait_until, zenoh_router, zenoh_session  # noqa: F401


def skeleton(endpoint: str, run: str, *extra: str) -> ChildProcess:
    return ChildProcess(["-m", "services.robot.skeleton", "--connect", endpoint, "--run", run, "--simulated-arm",
                         *extra], ready_text="driver skeleton finger ready", timeout=60)


def test_the_skeleton_with_a_simulated_arm_plays_the_operators_objects(zenoh_router, run_keys, tmp_path):
    driver = skeleton(zenoh_router.endpoint, run_keys.run)
    pair = ["--explorer", "edge", "--discriminator", "cnn", "--discriminator-checkpoint",
            str(MODELS / "discriminator.pt")]
    try:
        code, out = finish(robot_run(zenoh_router.endpoint, run_keys.run, tmp_path / "arm.json", "--trials", "3",
                                     "--objects-order", "3,1,4", "--noise", "0", pair=pair))
    finally:
        stop_driver(driver)
    assert code == 0, out
    assert "driver finger (hardware)" in out
    summary = json.loads((tmp_path / "arm.json").read_text())
    assert [r["object"] for r in summary["records"]] == [3, 1, 4]  # the ground truth is the order given
    assert summary["faults"] == 0 and all(r["end"] in ("confident", "truncated") for r in summary["records"])
    assert all(r["yaw_deg"] is None for r in summary["records"])  # a real driver does not say the pose
    assert summary["noise"] == 0.0


def test_the_dead_mans_switch_halts_a_trial_without_heartbeats(zenoh_router, zenoh_session, run_keys):
    driver = skeleton(zenoh_router.endpoint, run_keys.run, "--deadman", "3")
    try:
        key = run_keys.robot_command("finger")
        ready = request(zenoh_session, key, *TrialStart(trial=0, object=2).encode(), timeout=10)
        assert TrialReady.decode(ready[0].payload, ready[0].attachment).object == 2
        assert wait_until(lambda: "no heartbeat from the runner" in "".join(driver.output), timeout=15)
        replies = request(zenoh_session, key, *MoveCommand(trial=0, step=0, move=2).encode(), timeout=10)
        reply = MoveReply.decode(replies[0].payload, replies[0].attachment)
        assert reply.status == "fault" and "emergency stop engaged" in reply.message
        # the next trial start re-arms it
        request(zenoh_session, key, *TrialStart(trial=1).encode(), timeout=10)
        replies = request(zenoh_session, key, *MoveCommand(trial=1, step=0, move=2).encode(), timeout=10)
        assert MoveReply.decode(replies[0].payload, replies[0].attachment).status == "ok"
    finally:
        output = stop_driver(driver)
    assert "'deadman_halts': 1" in output
