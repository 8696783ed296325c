"""The robot loop's own cost: how much `tandem robot run` adds to the time the moves take.

Run: `tandem bench robot` (or `python -m common.bench.robot --trials 10 --latency 0.2`). Prints
figures; asserts nothing. It starts a router, `tandem robot serve-sim --latency L` and
`tandem robot run` (the committed `models/kickstart-turns` pair, seed 0), each its own process on
this machine, as an operator would, and reads the run's records: the wall time from the first
trial's start request to the last trial's record (trial starts, every move of the walk and of the
explorer, the judging, and writing each trial's grids, picture and JSON) against the time the
moves take by themselves, L seconds for each command sent to the driver. The loop's share is the difference;
the goal is at most 5% at 0.2 s a move. Start-up (loading the networks, finding the driver) is
not a trial's and is left out.
"""

from __future__ import annotations

import argparse
import json
import os
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO_ROOT = Path(__file__).resolve().parents[2]
MODELS = REPO_ROOT / "models" / "kickstart-turns"


def _free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


def _start(args: list[str], ready: str, log: Path) -> subprocess.Popen:
    env = dict(os.environ, PYTHONPATH=str(REPO_ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""),
               PYTHONUNBUFFERED="1")
    handle = log.open("w")
    process = subprocess.Popen([sys.executable, *args], cwd=REPO_ROOT, env=env, stdout=handle,
                               stderr=subprocess.STDOUT)
    deadline = time.monotonic() + 120
    while ready not in log.read_text():
        if process.poll() is not None or time.monotonic() > deadline:
            process.kill()
            raise RuntimeError(f"{args[:4]} did not start:\n{log.read_text()[-2000:]}")
        time.sleep(0.1)
    return process


def measure(trials: int = 10, latency: float = 0.2) -> dict:
    """Play `trials` trials at `latency` s a move; the per-trial figures and their sums."""
    endpoint = f"tcp/127.0.0.1:{_free_port()}"
    run_name = f"bench-{os.getpid()}"
    with tempfile.TemporaryDirectory() as folder:
        folder = Path(folder)
        processes = []
        try:
            processes.append(_start(["-m", "services.router.main", "--listen", endpoint], "tandem router ready",
                                    folder / "router.log"))
            processes.append(_start(["-m", "common.cli", "robot", "serve-sim", "--connect", endpoint, "--run",
                                     run_name, "--seed", "0", "--latency", str(latency)], "serve-sim finger ready",
                                    folder / "sim.log"))
            subprocess.run([sys.executable, "-m", "common.cli", "robot", "run", "--connect", endpoint, "--run",
                            run_name, "--explorer", "ppo", "--explorer-checkpoint", str(MODELS / "explorer.pt"),
                            "--discriminator", "cnn", "--discriminator-checkpoint", str(MODELS / "discriminator.pt"),
                            "--trials", str(trials), "--seed", "0", "--json", str(folder / "bench.json")],
                           cwd=REPO_ROOT, env=dict(os.environ, PYTHONPATH=str(REPO_ROOT)), check=True,
                           stdout=subprocess.DEVNULL)
            summary = json.loads((folder / "bench.json").read_text())
            records = summary["records"]
        finally:
            for process in reversed(processes):
                process.terminate()
                process.wait(15)
    commands = sum(r["commands"] for r in records)
    # From the first trial's start to the last record written: every trial, its records included.
    seconds = summary["seconds"]
    moves_s = commands * latency
    return {"trials": len(records), "commands": commands, "actions": sum(r["actions"] for r in records),
            "faults": sum(r["fault"] is not None for r in records), "seconds": seconds, "moves_s": moves_s,
            "overhead": (seconds - moves_s) / moves_s, "latency": latency}


def run(trials: int = 10, latency: float = 0.2) -> None:
    figures = measure(trials, latency)
    commands = figures["commands"]
    print(f"tandem robot run against serve-sim at {latency} s a move, {figures['trials']} trials "
          f"(models/kickstart-turns, seed 0), {figures['faults']} faults:")
    print("| measure | figure |")
    print("|---|---|")
    print(f"| moves commanded (walk included) / explorer moves | {commands} / {figures['actions']} |")
    print(f"| time the moves take ({latency} s each) | {figures['moves_s']:.2f} s |")
    print(f"| the trials' wall time, records written | {figures['seconds']:.2f} s |")
    print(f"| the loop's own time, per move | {(figures['seconds'] - figures['moves_s']) / commands * 1000:.2f} ms |")
    print(f"| added to the moves' time | {100 * figures['overhead']:.2f}% (goal: at most 5%) |")


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--trials", type=int, default=10)
    parser.add_argument("--latency", type=float, default=0.2)
    options = parser.parse_args()
    run(options.trials, options.latency)
