"""`tandem robot run` and `tandem robot serve-sim`: a trained pair on a finger, over Zenoh.

    tandem robot serve-sim --connect tcp/HOST:7447 --objects reference --noise 0.005 --seed 0 [--latency 1.0]
    tandem robot run --connect tcp/HOST:7447 --explorer ppo --explorer-checkpoint models/kickstart-turns/explorer.pt \\
        --discriminator cnn --discriminator-checkpoint models/kickstart-turns/discriminator.pt --trials 30 --json robot.json

`run` plays `tandem eval`'s episodes against whichever driver serves the name `--driver` in run
`--run` (the protocol: `common.transport.driver_wire`; a real arm's driver: docs/robot.md).
`serve-sim` is the PyBullet finger behind that protocol (`common.robot.sim_driver`).
"""

from __future__ import annotations

import argparse
import dataclasses
import logging
import os
import signal
import sys
import threading

from common.config.build import build_config
from common.config.schema import SENSOR_MODELS, ConfigError, TransportConfig, WorldConfig
from common.evaluation.options import UsageError, add_trial_arguments
from common.transport.keys import Keys

log = logging.getLogger("tandem.robot")
DEFAULT_DRIVER = "finger"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    transport = TransportConfig()
    commands = parser.add_subparsers(dest="robot_command", required=True, metavar="COMMAND")
    run = commands.add_parser("run", help="play episodes of a trained pair against a driver")
    sim = commands.add_parser("serve-sim", help="serve the simulated PyBullet finger over the driver protocol")
    for sub in (run, sim):
        sub.add_argument("--connect", default=transport.router, help="router endpoint, e.g. tcp/HOST:7447")
        sub.add_argument("--run", default=transport.run, help="run name: keys are tandem/<run>/robot/<driver>/...")
        sub.add_argument("--driver", default=DEFAULT_DRIVER, help="the driver's name (one run may hold several)")
        sub.add_argument("--log-level", default=os.environ.get("TANDEM_LOG_LEVEL", "WARNING"))
    add_trial_arguments(run)
    for action in run._actions:  # one finger plays one trial at a time: these do not apply
        if action.dest in ("workers", "envs_per_worker"):
            action.help = argparse.SUPPRESS
    run.add_argument("--json", help="records (a tandem eval --json file; default runs/robot/EXPLORER-DISCRIMINATOR.json)")
    run.add_argument("--pictures", help="PNG montage of the first --pictures-count final grids (default beside --json)")
    run.add_argument("--noise", type=float, help="the sensor noise to record and to tell a bayes discriminator "
                                                 "(default: what a simulated driver says, else 0.005)")
    run.add_argument("--objects-order", help="comma-separated labels, one per trial: the object to place in each "
                                             "(the driver is asked for it; the ground truth recorded)")
    run.add_argument("--prompt", action="store_true", help="before each trial ask the operator to place the next "
                                                           "object (the one tandem eval would draw, or --objects-order's) "
                                                           "and record the label they confirm")
    run.add_argument("--bounds", help="workspace ROW0,COL0,ROW1,COL1 (inclusive cells): moves leaving it are never "
                                      "sent and count as moves into a wall (default the whole 60 x 60 plane)")
    run.add_argument("--reply-timeout", type=float, default=10.0, help="seconds to wait for a move's reply before "
                                                                       "the trial ends as a fault")
    run.add_argument("--start-timeout", type=float, default=600.0,
                     help="seconds to wait for the driver at the start and for each trial to be set up")
    run.add_argument("--show-steps", action="store_true", help="print a line per move, not only per trial")
    sim.add_argument("--objects", default="reference", help="'reference' or 'generated:SEED:N'")
    sim.add_argument("--noise", type=float, default=WorldConfig().sensor_noise, help="sensor flip probability")
    sim.add_argument("--seed", type=int, default=0, help="trial i's object, pose and noise: tandem eval's for this seed")
    sim.add_argument("--sensor", default=WorldConfig().sensor, choices=SENSOR_MODELS,
                     help="the sensor-error model of the simulated finger, as tandem eval --sensor (common.sim.sensors)")
    sim.add_argument("--max-actions", type=int, default=WorldConfig().max_actions,
                     help="tandem robot run's --max-actions: the length of each trial's noise sequence follows it, "
                          "as in tandem eval")
    sim.add_argument("--set", action="append", default=[], metavar="world.FIELD=VALUE",
                     help="any other setting of the simulated world (tandem config --fields lists them), as the "
                          "same --set gives it to tandem eval's world")
    sim.add_argument("--latency", type=float, default=0.0, help="seconds each move takes (a UR5: about 1)")
    sim.add_argument("--fault", action="append", default=[], metavar="KIND:TRIAL:STEP",
                     help="inject a fault (drop, late or stuck) at a trial's command STEP (from 0, walk included)")
    sim.add_argument("--late-s", type=float, default=5.0, help="how late a 'late' fault's reply comes, seconds")
    sim.add_argument("--deadman", type=float, default=10.0,
                     help="halt when no heartbeat came for this many seconds during a trial")


def run(args: argparse.Namespace) -> int:
    logging.basicConfig(level=getattr(logging, str(args.log_level).upper(), logging.WARNING),
                        format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    # torch, the object meshes (trimesh), PyBullet and zenoh, imported by the subcommand that runs:
    # `tandem robot --help` and the CLI's parser load none of them.
    from common.nets.checkpoint import CheckpointError
    from common.sim.polygons import ObjectSetError
    from common.transport.session import RouterUnreachable

    # Caught here, not left to common.cli.main, so that the message names the subcommand.
    try:
        if args.robot_command == "serve-sim":
            return serve_sim(args)
        from services.robot.run import run_robot  # zenoh, trimesh: see above

        return run_robot(args)
    except (UsageError, ConfigError, ObjectSetError, CheckpointError) as error:
        print(f"tandem robot {args.robot_command}: error: {error}", file=sys.stderr, flush=True)
        return 2
    except RouterUnreachable as error:
        print(f"tandem robot {args.robot_command}: error: {error}", file=sys.stderr, flush=True)
        return 1


def serve_sim(args: argparse.Namespace) -> int:
    from common.robot.driver import DriverServer  # zenoh, PyBullet, trimesh: see run
    from common.robot.sim_driver import Fault, SimDriver
    from common.sim.polygons import ObjectSetError
    from common.transport.session import open_session

    if not 0.0 <= args.noise <= 1.0:
        raise UsageError("--noise is a probability in [0, 1]")
    if args.latency < 0 or args.late_s < 0 or args.deadman <= 0:
        raise UsageError("--latency and --late-s are seconds >= 0, --deadman seconds > 0")
    try:
        faults = tuple(Fault.parse(text) for text in args.fault)
    except ValueError as error:
        raise UsageError(str(error)) from error
    if args.max_actions < 1:
        raise UsageError("--max-actions must be at least 1")
    others = [item for item in args.set if not item.strip().startswith("world.")]
    if others:
        raise UsageError(f"serve-sim takes world settings only (world.FIELD=VALUE), not {', '.join(others)}")
    world = dataclasses.replace(build_config(overrides=args.set).world, sensor_noise=args.noise,
                                max_actions=args.max_actions, sensor=args.sensor)
    try:
        driver = SimDriver(args.objects, world, args.seed, name=args.driver, latency_s=args.latency,
                           faults=faults, late_s=args.late_s)
    except ObjectSetError as error:
        raise UsageError(str(error)) from error
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    keys = Keys(args.run)
    try:
        with open_session("client", connect=[args.connect]) as session:
            with DriverServer(session, keys, args.driver, driver, deadman_s=args.deadman) as server:
                print(f"tandem robot serve-sim {args.driver} ready (router {args.connect}): objects {args.objects}, "
                      f"noise {args.noise}, seed {args.seed}, latency {args.latency} s"
                      + (f", faults {', '.join(args.fault)}" if faults else ""), flush=True)
                while not stop.wait(0.5):
                    pass
                stats = server.stats()
    finally:
        driver.close()
    injected = ", ".join(f"{kind} {count}" for kind, count in driver.injected.items())
    print(f"tandem robot serve-sim {args.driver} stopped: {stats['commands']} commands, {stats['malformed']} "
          f"malformed, {stats['stops']} emergency stops, {stats['deadman_halts']} dead-man halts; faults injected: "
          f"{injected}", flush=True)
    return 0


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="tandem robot", description=__doc__.splitlines()[0])
    add_arguments(parser)
    return run(parser.parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
