"""`tandem robot run`'s command: options checked, the driver found, trials played and recorded.

Ctrl-C (or SIGTERM) sends the emergency stop before anything else, records the trial it cut
short as a fault, writes the records and exits with status 130. A driver that is gone (nobody
serves its key for --start-timeout seconds) ends the run with status 1, its finished trials kept.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import signal
import socket
import threading
from pathlib import Path

# This module is imported to run `tandem robot run` (services.robot.main imports it then), so it
# imports everything the run needs here: zenoh, and torch and PyBullet when the runner is made.
from common.config.schema import WorldConfig
from common.evaluation.all_in_one import ALL_IN_ONE
from common.evaluation.options import UsageError, check_names, eval_spec
from common.evaluation.trials import save_pictures
from common.robot.client import DriverClient, DriverGone
from common.robot.episode import Bounds
from common.robot.records import RobotRecords
from common.robot.runner import MOVE_NAMES, RobotRunner
from common.sim.objects import load_object_set
from common.transport.session import open_session
from common.transport.keys import Keys

FALLBACK_NOISE = WorldConfig().sensor_noise


def _labels(text: str | None, trials: int, num_classes: int) -> list[int] | None:
    if text is None:
        return None
    try:
        labels = [int(item) for item in text.split(",") if item.strip()]
    except ValueError:
        raise UsageError(f"--objects-order is comma-separated labels, not {text!r}") from None
    if len(labels) < trials:
        raise UsageError(f"--objects-order names {len(labels)} objects for {trials} trials")
    bad = [label for label in labels if not 0 <= label < num_classes]
    if bad:
        raise UsageError(f"--objects-order: labels {bad} are not in the set (0..{num_classes - 1})")
    return labels


def _ask_operator(trial: int, label: int, yaw: float | None, num_classes: int) -> int:
    """The prompt: which object to place next; the label the operator confirms."""
    hint = f" at about {yaw:.0f} deg" if yaw is not None else ""
    while True:
        answer = input(f"trial {trial}: place object {label}{hint} and bring the finger to the start; "
                       f"Enter when done (or type the label you placed): ").strip()
        if not answer:
            return label
        if answer.isdigit() and int(answer) < num_classes:
            return int(answer)
        print(f"  a label is an integer in 0..{num_classes - 1}")


def _step_line(trial, episode, move, read, confidence, prediction) -> None:
    reading = "wall" if read is None else ("contact" if read else "free")
    print(f"  trial {trial} move {episode.actions}: {MOVE_NAMES[move]} -> {reading} at {episode.row, episode.col}; "
          f"object {prediction} at {confidence:.3f}", flush=True)


def _trial_line(outcome) -> str:
    record = outcome.record
    mark = "ok" if record.success else ("fault" if outcome.fault else "WRONG")
    line = (f"trial {record.trial}: object {record.object} -> {record.prediction} ({mark}), confidence "
            f"{record.confidence:.3f}, {record.actions} moves ({outcome.commands} commanded), {outcome.end}, "
            f"{outcome.seconds:.1f} s")
    return line + (f": {outcome.fault}" if outcome.fault else "")


def run_robot(args: argparse.Namespace) -> int:
    if args.explorer == ALL_IN_ONE:
        raise UsageError("tandem robot run plays an explorer with a discriminator; all-in-one is not supported")
    if args.trials < 1:
        raise UsageError("--trials must be at least 1")
    if args.noise is not None and not 0.0 <= args.noise <= 1.0:
        raise UsageError("--noise is a probability in [0, 1]")
    if args.reply_timeout <= 0 or args.start_timeout <= 0:
        raise UsageError("--reply-timeout and --start-timeout are seconds > 0")
    try:
        bounds = Bounds.parse(args.bounds) if args.bounds else Bounds()
    except ValueError as error:
        raise UsageError(str(error)) from error
    spec = eval_spec(args, args.noise if args.noise is not None else FALLBACK_NOISE)
    check_names(spec)
    object_set = load_object_set(spec.objects)
    order = _labels(args.objects_order, spec.trials, object_set.num_classes)
    json_path = Path(args.json) if args.json else Path("runs/robot") / f"{spec.explorer}-{spec.discriminator}.json"
    stop_requested = threading.Event()

    def interrupt(*_):
        # Ctrl-C and SIGTERM alike: the emergency stop goes out either way. The flag besides the
        # exception: the runner checks it before every command, so that a KeyboardInterrupt lost
        # in library code (one Ctrl-C was, once, in a loaded test run; where is not established)
        # still stops the finger at its next move.
        stop_requested.set()
        raise KeyboardInterrupt

    signal.signal(signal.SIGINT, interrupt)
    signal.signal(signal.SIGTERM, interrupt)
    with open_session("client", connect=[args.connect]) as session:
        client = DriverClient(session, Keys(args.run), args.driver, sender=f"runner/{socket.gethostname()}-{os.getpid()}",
                              reply_timeout=args.reply_timeout)
        try:
            status = client.wait_for_driver(args.start_timeout)
        except DriverGone as error:
            print(f"tandem robot run: error: {error}", flush=True)
            return 1
        if status.num_classes != object_set.num_classes or (status.objects and status.objects != spec.objects):
            raise UsageError(f"the driver serves objects {status.objects or '?'} ({status.num_classes} classes), "
                             f"not --objects {spec.objects} ({object_set.num_classes})")
        if args.noise is None and status.noise is not None:
            spec = eval_spec(args, status.noise)
        if status.seed is not None and status.seed != spec.seed:  # else the records would name the wrong seed
            raise UsageError(f"the driver draws its trials for seed {status.seed}, --seed is {spec.seed}: give "
                             "tandem robot run and serve-sim the same seed")
        print(f"driver {status.driver} ({status.kind}) at {args.connect}, run {args.run}: objects "
              f"{status.objects or spec.objects}, noise {status.noise if status.noise is not None else 'unknown'}, "
              f"seed {status.seed if status.seed is not None else '-'}, latency {status.latency_s} s", flush=True)
        world = dataclasses.replace(WorldConfig(), sensor_noise=spec.noise, max_actions=spec.max_actions)
        runner = RobotRunner(spec, client, world=world, bounds=bounds, start_timeout=args.start_timeout,
                             on_step=_step_line if args.show_steps else None, stop_requested=stop_requested.is_set)
        meta = {"explorer": spec.explorer, "discriminator": spec.discriminator, "objects": spec.objects,
                "noise": spec.noise, "seed": spec.seed, "threshold": spec.threshold, "max_actions": spec.max_actions,
                "stochastic": spec.stochastic, "escape_loops": spec.escape_loops,
                "explorer_checkpoint": spec.explorer_checkpoint,
                "discriminator_checkpoint": spec.discriminator_checkpoint,
                "discriminator_options": spec.discriminator_options, "robot": True,
                "driver": dataclasses.asdict(status) | {"connect": args.connect, "run": args.run},
                "bounds": str(bounds)}
        records = RobotRecords(json_path, meta)
        code = 0
        client.start_heartbeat()
        try:
            for trial in range(spec.trials):
                if stop_requested.is_set():
                    raise KeyboardInterrupt
                truth = placed = order[trial] if order else None
                if args.prompt:
                    label, yaw = (order[trial], None) if order else runner.eval_object(trial)
                    truth = placed = _ask_operator(trial, label, yaw, object_set.num_classes)
                try:
                    outcome = runner.run_trial(trial, placed, truth)
                except DriverGone as error:
                    print(f"tandem robot run: the driver is gone ({error}); the run ends after "
                          f"{len(records.outcomes)} trials", flush=True)
                    code = 1
                    break
                records.add(outcome)
                print(_trial_line(outcome), flush=True)
        except KeyboardInterrupt:
            ack = client.emergency_stop("the operator stopped tandem robot run")
            print("emergency stop " + ("acknowledged by the driver" if ack else "NOT acknowledged: stop the arm by hand"),
                  flush=True)
            records.stopped = True
            cut = getattr(runner, "last", None)
            if cut is not None and (not records.outcomes or records.outcomes[-1] is not cut):
                records.add(cut)
                print(_trial_line(cut), flush=True)
            code = 130
        finally:
            client.close()
            records.write()
    summary = records.summary()
    print(f"{summary['trials']} trials ended by the episode rule: success {summary['success_rate']:.3f}, "
          f"{summary['actions_mean']:.1f} moves on average; {summary['faults']} faults"
          + (f" (trials {summary['fault_trials']})" if summary["faults"] else "") + f"; records in {json_path}, "
          f"grid sequences and pictures in {records.trials_dir}", flush=True)
    pictures = Path(args.pictures) if args.pictures else json_path.with_suffix(".png")
    if records.outcomes and save_pictures(records.montage_summary(args.pictures_count), pictures):
        print(f"final grids of the first {min(args.pictures_count, len(records.outcomes))} trials drawn to {pictures}")
    return code
