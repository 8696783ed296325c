"""`tandem robot run` against `tandem robot serve-sim`, each its own process, through a real router.

What is checked is behaviour: the robot's trials are `tandem eval`'s trials (success, actions,
explored pixels, prediction, confidence, trial by trial), every injected fault ends its trial as a
fault and the run goes on, a driver killed mid-run loses no finished trial, Ctrl-C sends the
emergency stop, and a malformed command is answered, counted and survived. No test measures time.
"""

from __future__ import annotations

import dataclasses
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from common.cli import main as cli_main
from common.config.schema import WorldConfig
from common.evaluation.trials import EvalSpec, evaluate
from common.robot.client import DriverClient
from common.robot.runner import RobotRunner
from common.transport.driver_wire import DriverStatus, Heartbeat
from common.transport.query import request
from tests.zenoh_fixtures import REPO_ROOT, ChildProcess, run_keys, wait_until, zenoh_router, zenoh_session  # noqa: F401

MODELS = REPO_ROOT / "models" / "kickstart-turns"
PAIR = ["--explorer", "ppo", "--explorer-checkpoint", str(MODELS / "explorer.pt"),
        "--discriminator", "cnn", "--discriminator-checkpoint", str(MODELS / "discriminator.pt")]
COMPARED = ("trial", "object", "prediction", "success", "actions", "explored", "truncated")


def serve_sim(endpoint: str, run: str, *extra: str) -> ChildProcess:
    return ChildProcess(["-m", "common.cli", "robot", "serve-sim", "--connect", endpoint, "--run", run, *extra],
                        ready_text="serve-sim finger ready", timeout=60)


def robot_run(endpoint: str, run: str, json_path: Path, *extra: str, pair=PAIR, stdin=None) -> subprocess.Popen:
    env = dict(os.environ, PYTHONPATH=str(REPO_ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""),
               PYTHONUNBUFFERED="1")
    return subprocess.Popen([sys.executable, "-m", "common.cli", "robot", "run", "--connect", endpoint, "--run", run,
                             *pair, "--json", str(json_path), *extra],
                            cwd=REPO_ROOT, env=env, stdin=stdin, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                            text=True)


def stop_driver(driver: ChildProcess) -> str:
    """SIGTERM, and the driver's whole output once it has exited (its last line has its counts)."""
    driver.stop(timeout=10)
    driver._reader.join(5)
    return "".join(driver.output)


def finish(process: subprocess.Popen, timeout: float = 240) -> tuple[int, str]:
    try:
        out, _ = process.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        process.kill()
        out, _ = process.communicate()
        raise AssertionError(f"tandem robot run did not finish:\n{out[-4000:]}")
    return process.returncode, out


def eval_records(trials: int, explorer: str = "ppo", **spec) -> list[dict]:
    """`tandem eval`'s records for the same pair, one worker and one env (the robot plays one at a time)."""
    checkpoint = str(MODELS / "explorer.pt") if explorer == "ppo" else None
    summary = evaluate(EvalSpec(explorer=explorer, discriminator="cnn", explorer_checkpoint=checkpoint,
                                discriminator_checkpoint=str(MODELS / "discriminator.pt"), trials=trials, seed=0,
                                workers=1, envs_per_worker=1, sample_pictures=0, **spec))
    return summary["records"]


def assert_same_trials(robot: list[dict], evaluated: list[dict]) -> None:
    for mine, theirs in zip(robot, evaluated):
        assert {k: mine[k] for k in COMPARED} == {k: theirs[k] for k in COMPARED}
        assert mine["confidence"] == pytest.approx(theirs["confidence"], abs=1e-6)
        assert mine["yaw_deg"] == pytest.approx(theirs["yaw_deg"])


def test_robot_run_against_serve_sim_matches_tandem_eval(zenoh_router, run_keys, tmp_path, capsys):
    trials = 4
    driver = serve_sim(zenoh_router.endpoint, run_keys.run, "--seed", "0")
    try:
        code, out = finish(robot_run(zenoh_router.endpoint, run_keys.run, tmp_path / "robot.json",
                                     "--trials", str(trials), "--seed", "0"))
        assert code == 0, out
        # a random walk checks that the explorer's own stream is eval's too, across trials
        random_pair = ["--explorer", "random", "--discriminator", "cnn", "--discriminator-checkpoint",
                       str(MODELS / "discriminator.pt")]
        code, out_random = finish(robot_run(zenoh_router.endpoint, run_keys.run, tmp_path / "random.json",
                                            "--trials", "3", "--seed", "0", "--max-actions", "120",
                                            pair=random_pair))
        assert code == 0, out_random
    finally:
        driver.stop()
    summary = json.loads((tmp_path / "robot.json").read_text())
    assert summary["trials"] == trials and summary["faults"] == 0 and summary["robot"] is True
    assert_same_trials(summary["records"], eval_records(trials))
    assert all(r["end"] == "confident" and r["fault"] is None for r in summary["records"])
    assert f"trial {trials - 1}: object" in out  # the operator's line per trial
    random_records = json.loads((tmp_path / "random.json").read_text())["records"]
    assert_same_trials(random_records, eval_records(3, explorer="random", max_actions=120))

    # The grid sequence of a trial: (moves + 1) grids, the last the final grid, read by tandem classify.
    first = summary["records"][0]
    grids = np.load(tmp_path / first["grids"])
    assert grids.shape == (first["actions"] + 1, 1, 60, 60)
    assert (tmp_path / "robot-trials" / "trial-0000.png").is_file() and (tmp_path / "robot.png").is_file()
    # read back by tandem classify and tandem table (their main() here: the commands' own code)
    capsys.readouterr()
    assert cli_main(["classify", "--checkpoint", str(MODELS / "discriminator.pt"), str(tmp_path / first["grids"]),
                     "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["predictions"][-1] == first["prediction"]
    assert cli_main(["table", str(tmp_path / "robot.json")]) == 0
    table = capsys.readouterr().out
    assert "| TANDEM" in table and f"| {trials} |" in table


def test_a_sensor_model_of_serve_sim_plays_as_tandem_eval_plays_it(zenoh_router, run_keys, tmp_path):
    """serve-sim --sensor draws each trial's sensor errors as tandem eval --sensor does."""
    trials = 3
    driver = serve_sim(zenoh_router.endpoint, run_keys.run, "--seed", "0", "--sensor", "combined")
    try:
        code, out = finish(robot_run(zenoh_router.endpoint, run_keys.run, tmp_path / "robot.json",
                                     "--trials", str(trials), "--seed", "0"))
        assert code == 0, out
    finally:
        driver.stop()
    records = json.loads((tmp_path / "robot.json").read_text())["records"]
    assert_same_trials(records, eval_records(trials, sensor="combined"))


def test_every_injected_fault_ends_its_trial_and_the_run_goes_on(zenoh_router, run_keys, tmp_path):
    trials = 4
    driver = serve_sim(zenoh_router.endpoint, run_keys.run, "--seed", "0", "--fault", "drop:0:20",
                       "--fault", "late:1:70", "--late-s", "3", "--fault", "stuck:2:30")
    try:
        code, out = finish(robot_run(zenoh_router.endpoint, run_keys.run, tmp_path / "faults.json",
                                     "--trials", str(trials), "--seed", "0", "--reply-timeout", "1"))
    finally:
        driver_output = stop_driver(driver)
    assert code == 0, out
    summary = json.loads((tmp_path / "faults.json").read_text())
    records = summary["records"]
    assert summary["faults"] == 3 and summary["fault_trials"] == [0, 1, 2] and summary["trials"] == 1
    assert [r["end"] for r in records] == ["fault", "fault", "fault", "confident"]
    assert "did not answer" in records[0]["fault"] and "did not answer" in records[1]["fault"]
    assert "stuck finger" in records[2]["fault"]
    assert all(not r["success"] for r in records[:3])
    assert records[0]["commands"] == 20 and records[1]["commands"] == 70  # the unanswered step is not counted
    assert_same_trials(records[3:], eval_records(trials)[3:])  # the next trial is eval's trial again
    assert all((tmp_path / r["grids"]).is_file() for r in records)  # faulted trials keep their grids
    assert "faults injected: drop 1, late 1, stuck 1" in driver_output


def test_killing_the_driver_mid_run_loses_no_finished_trial(zenoh_router, run_keys, tmp_path):
    json_path = tmp_path / "killed.json"
    driver = serve_sim(zenoh_router.endpoint, run_keys.run, "--seed", "0", "--latency", "0.02")
    runner = robot_run(zenoh_router.endpoint, run_keys.run, json_path, "--trials", "20", "--seed", "0",
                       "--start-timeout", "3", "--reply-timeout", "2")
    try:
        def finished() -> int:
            try:
                return len(json.loads(json_path.read_text())["records"])
            except (OSError, ValueError, KeyError):
                return 0

        assert wait_until(lambda: finished() >= 2, timeout=180, interval=0.05)
        driver.process.kill()
        driver.wait(10)
        code, out = finish(runner)
    finally:
        driver.kill()
        if runner.poll() is None:
            runner.kill()
    assert code == 1, out
    assert "the driver is gone" in out
    records = json.loads(json_path.read_text())["records"]
    done = [r for r in records if r["fault"] is None]
    assert len(done) >= 2 and len(records) < 20
    assert [r["trial"] for r in records] == list(range(len(records)))
    assert_same_trials(done, eval_records(len(done)))
    assert all(r["fault"] for r in records[len(done):])  # the trial the kill cut short, if any


def test_ctrl_c_sends_the_emergency_stop_and_keeps_the_records(zenoh_router, run_keys, tmp_path):
    json_path = tmp_path / "stopped.json"
    driver = serve_sim(zenoh_router.endpoint, run_keys.run, "--seed", "0", "--latency", "0.05")
    runner = robot_run(zenoh_router.endpoint, run_keys.run, json_path, "--trials", "20", "--seed", "0",
                       "--show-steps")
    try:
        lines = []
        for line in runner.stdout:  # wait until the explorer moves the finger
            lines.append(line)
            if "trial 0 move 3:" in line:
                break
        runner.send_signal(signal.SIGINT)
        code, out = finish(runner, timeout=60)
        out = "".join(lines) + out
        assert wait_until(lambda: "emergency stop from" in "".join(driver.output), timeout=10)
    finally:
        driver_output = stop_driver(driver)
        if runner.poll() is None:
            runner.kill()
    assert code == 130, out
    assert "emergency stop acknowledged by the driver" in out
    summary = json.loads(json_path.read_text())
    assert summary["stopped"] is True
    assert summary["records"][-1]["end"] == "fault" and "Ctrl-C" in summary["records"][-1]["fault"]
    assert "1 emergency stops" in driver_output


def test_a_stop_request_is_asked_before_every_command(zenoh_router, zenoh_session, run_keys):
    """tandem robot run's signal handler also sets a flag that the runner asks before each
    command, so that a Ctrl-C whose KeyboardInterrupt were lost still stops the finger at its
    next move: here the flag alone, raised after five commands, ends the trial there."""
    driver = serve_sim(zenoh_router.endpoint, run_keys.run, "--seed", "0")
    client = DriverClient(zenoh_session, run_keys, "finger", sender="test-stop", reply_timeout=10.0)
    try:
        client.wait_for_driver(30.0)
        spec = EvalSpec(explorer="ppo", discriminator="cnn", explorer_checkpoint=str(MODELS / "explorer.pt"),
                        discriminator_checkpoint=str(MODELS / "discriminator.pt"), trials=1, seed=0,
                        workers=1, envs_per_worker=1, sample_pictures=0)
        world = dataclasses.replace(WorldConfig(), sensor_noise=spec.noise, max_actions=spec.max_actions)
        runner = RobotRunner(spec, client, world=world, stop_requested=lambda: runner.commands >= 5)
        with pytest.raises(KeyboardInterrupt):
            runner.run_trial(0, None, None)
        assert runner.commands == 5
        assert runner.last is not None and "Ctrl-C" in runner.last.fault
    finally:
        client.close()
        stop_driver(driver)


def test_a_malformed_command_is_answered_counted_and_survived(zenoh_router, zenoh_session, run_keys):
    driver = serve_sim(zenoh_router.endpoint, run_keys.run)
    try:
        key = run_keys.robot_command("finger")
        # "ready" is printed once the driver has declared its queryables, but the router may not
        # route to them yet: a query that no queryable received has no reply (and is not counted),
        # so the first is asked again until the driver answers.
        deadline = time.monotonic() + 30
        while not (replies := request(zenoh_session, key, b"", b"", timeout=5)) and time.monotonic() < deadline:
            time.sleep(0.2)
        assert len(replies) == 1 and not replies[0].ok
        for attachment in (b"not json", b'{"schema":"tandem.robot.MoveCommand","v":1,"sender":"t","seq":0,'
                                        b'"trial":0,"step":0,"move":7,"target":null}'):
            replies = request(zenoh_session, key, b"", attachment, timeout=5)
            assert len(replies) == 1 and not replies[0].ok
        assert "move must be an integer in [0, 3]" in replies[0].error
        payload, attachment = Heartbeat(sent_at=time.time()).encode()
        status = DriverStatus.decode(*_one(request(zenoh_session, run_keys.robot_heartbeat("finger"), payload,
                                                   attachment, timeout=5)))
        assert status.kind == "sim" and status.state == "idle" and status.num_classes == 10
    finally:
        driver_output = stop_driver(driver)
    assert "3 malformed" in driver_output


def _one(replies):
    assert len(replies) == 1 and replies[0].ok, replies
    return replies[0].payload, replies[0].attachment


def test_a_run_refuses_a_driver_of_another_seed_or_object_set(zenoh_router, run_keys, tmp_path):
    driver = serve_sim(zenoh_router.endpoint, run_keys.run, "--seed", "0")
    try:
        code, out = finish(robot_run(zenoh_router.endpoint, run_keys.run, tmp_path / "x.json", "--seed", "1"))
        assert code == 2 and "the driver draws its trials for seed 0, --seed is 1" in out, out
        code, out = finish(robot_run(zenoh_router.endpoint, run_keys.run, tmp_path / "x.json", "--seed", "0",
                                     "--objects", "generated:3:4", pair=["--explorer", "edge", "--discriminator", "icp"]))
        assert code == 2 and "the driver serves objects reference (10 classes)" in out, out
    finally:
        stop_driver(driver)
    assert not (tmp_path / "x.json").exists()


@pytest.mark.parametrize("args, words", [
    (["serve-sim", "--fault", "melt:0:1"], "a fault is KIND:TRIAL:STEP"),
    (["serve-sim", "--set", "learner.lr=1"], "serve-sim takes world settings only"),
    (["serve-sim", "--noise", "2"], "--noise is a probability"),
    (["serve-sim", "--sensor", "sticky"], "invalid choice: 'sticky'"),
    (["run", "--objects-order", "1,2", "--trials", "3"], "--objects-order names 2 objects for 3 trials"),
    (["run", "--objects-order", "1,x"], "--objects-order is comma-separated labels"),
    (["run", "--explorer", "all-in-one", "--explorer-checkpoint", "x.pt"], "all-in-one is not supported"),
    (["run", "--bounds", "0,0,70,10"], "bounds must lie within 0..59"),
    (["run", "--discriminator", "cnn"], "--discriminator cnn needs --discriminator-checkpoint"),
])
def test_bad_options_get_a_clear_error_before_anything_starts(args, words, capsys):
    # `tandem robot`'s main() in this process: the same code, exit status and message as the
    # command, without an interpreter and torch to start for each case (one case below does).
    try:
        code = cli_main(["robot", *args, "--connect", "tcp/127.0.0.1:1"])
    except SystemExit as exit_:  # argparse's own refusals
        code = exit_.code
    err = capsys.readouterr().err
    assert code == 2 and words in err, err
    assert "Traceback" not in err


def test_a_bad_option_of_the_command_itself_exits_2_with_one_line():
    done = subprocess.run([sys.executable, "-m", "common.cli", "robot", "run", "--bounds", "0,0,70,10", "--connect",
                           "tcp/127.0.0.1:1"], cwd=REPO_ROOT, capture_output=True, text=True, timeout=120)
    assert done.returncode == 2 and "bounds must lie within 0..59" in done.stderr, done.stderr + done.stdout
    assert "Traceback" not in done.stderr



def test_the_prompt_says_which_object_to_place_and_records_what_the_operator_placed(zenoh_router, run_keys, tmp_path):
    driver = serve_sim(zenoh_router.endpoint, run_keys.run, "--seed", "0")
    try:
        runner = robot_run(zenoh_router.endpoint, run_keys.run, tmp_path / "prompt.json", "--trials", "2",
                           "--seed", "0", "--prompt", stdin=subprocess.PIPE)
        out, _ = runner.communicate("\n5\n", timeout=240)  # trial 0: as proposed; trial 1: object 5 placed
    finally:
        stop_driver(driver)
    assert runner.returncode == 0, out
    proposed = eval_records(1)[0]["object"]
    assert f"trial 0: place object {proposed} at about" in out
    records = json.loads((tmp_path / "prompt.json").read_text())["records"]
    assert [r["object"] for r in records] == [proposed, 5] and all(r["fault"] is None for r in records)
