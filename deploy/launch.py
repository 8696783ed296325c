"""`tandem train`: router, buffer, both learners and N actors on this machine, one command.

Every service runs as its own subprocess, ``python -m common.cli <service> --config
<logdir>/config.toml``, so all of them share one typed, fully resolved config. The launcher

1. resolves the config (preset, then ``--config`` TOML, then ``--set`` overrides, then its own
   flags) and writes it to ``<logdir>/config.toml``, with checkpoints under
   ``<logdir>/checkpoints``; a later ``tandem train --logdir <same>`` without ``--preset`` or
   ``--config`` reuses that file, and the learners resume from their checkpoints;
2. starts the router and waits for its ready line, then ``tandem record`` (TensorBoard events
   in ``<logdir>/tb``), the buffer (waiting for it too, so no early grid is lost), the learners
   (both, or the one the config trains: `learner_services`),
   the actors and (unless ``evaluator.enabled`` is false) ``tandem evaluator``, each writing one
   log file under ``<logdir>/logs/``;
3. watches them: any service that dies is logged loudly and replaced, with a backoff if it
   keeps crashing: an actor, the recorder or the evaluator, and also the buffer (it reloads its
   snapshot and replays its journal), a learner (it resumes from its checkpoint and continues
   its version numbers) and the router (on the same endpoint, at once: every other session
   reconnects to it by itself and declares again what it serves); training pauses meanwhile,
   since the others wait for the buffer's replies and keep the last weights. The router, the
   buffer or a learner dying `ESSENTIAL_CRASH_LIMIT` times within `ESSENTIAL_CRASH_WINDOW_S` is
   fatal: everything stops and the exit status is 1;
4. meanwhile shows a progress line (``deploy.progress``: elapsed and remaining time, env steps/s,
   weight versions, recent success and episode length, buffer fill), redrawn on a terminal and
   printed every minute into a log;
5. on Ctrl-C, SIGTERM, SIGHUP or at ``--duration`` sends SIGTERM in reverse start order (actors
   first, router last; the learners write their final checkpoints then; the recorder is told
   with the actors, as it is slow to exit) and SIGKILLs whatever is left after the grace period,
   all within 10 s. A second Ctrl-C kills at once.

No orphans: each child gets its own session (process group, signalled as a group), is told by
``prctl(PR_SET_PDEATHSIG, SIGKILL)`` to die with the launcher even if the launcher is SIGKILLed,
and the launcher is a child subreaper, so grandchildren a dying service leaves behind come back
to it and are killed too.

This module is the command: its arguments, its log file and its exit status. What it runs is
`deploy.plan`'s; starting, watching, restarting and stopping the services `deploy.supervisor`'s,
and how each child is started and signalled `deploy.children`'s.

    tandem train --preset smoke --actors 2 --run demo        # logs in runs/demo/
    tandem train --preset smoke --in-process --duration 60  # the same co-training in one process
    tandem metrics --run demo                                # in another terminal
    tensorboard --logdir runs/demo/tb
"""

from __future__ import annotations

import argparse
import logging
import os
import signal
import socket
import sys
import threading

from common.config.presets import PRESETS, preset_help
from common.config.schema import ConfigError, TransportConfig
from deploy.plan import Plan, default_actor_count, resolve, write_config
from deploy.supervisor import Launcher

log = logging.getLogger("tandem.train")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--preset", choices=sorted(PRESETS), metavar="PRESET", help=preset_help())
    parser.add_argument("--config", help="TOML config file (e.g. deploy/configs/cpu2.toml)")
    parser.add_argument("--set", action="append", default=[], metavar="SECTION.FIELD=VALUE",
                        help="override one config field (repeatable)")
    parser.add_argument("--actors", type=int, default=None,
                        help=f"actor processes (default: as many as suit the cores; here {default_actor_count()})")
    parser.add_argument("--envs", type=int, default=None, help="environments per actor (actor.num_envs)")
    parser.add_argument("--run", default=None, help=f"run name (default: transport.run, {TransportConfig().run!r})")
    parser.add_argument("--listen", default=None,
                        help="router endpoint (default transport.listen; tcp/0.0.0.0:7447 to let other hosts in)")
    parser.add_argument("--logdir", default=None, help="config, logs, checkpoints and TensorBoard (default runs/<run>)")
    parser.add_argument("--duration", type=float, default=None,
                        help="stop after this many seconds (counted once every service is started)")
    parser.add_argument("--no-record", action="store_true", help="do not start `tandem record`")
    parser.add_argument("--grace", type=float, default=9.0,
                        help="seconds from the first SIGTERM to SIGKILL of any survivor (at most 9.5)")
    parser.add_argument("--log-level", default=os.environ.get("TANDEM_LOG_LEVEL", "INFO"))
    parser.add_argument("--in-process", action="store_true",
                        help="run the same co-training in this one process, without Zenoh or services "
                             "(a laptop, a debugger): same config, learners and checkpoints; no evaluator")


def run(args: argparse.Namespace) -> int:
    try:
        plan = resolve(args)
    except ConfigError as error:
        print(f"tandem train: error: {error}", file=sys.stderr)
        return 2
    plan.log_dir.mkdir(parents=True, exist_ok=True)
    handler = logging.FileHandler(plan.log_dir / "launcher.log")
    handler.setFormatter(logging.Formatter("%(asctime)s %(levelname)s %(message)s"))
    root = logging.getLogger()
    root.addHandler(handler)
    root.setLevel(getattr(logging, str(args.log_level).upper(), logging.INFO))
    log.info("tandem train on %s, pid %d: %s", socket.gethostname(), os.getpid(), " ".join(sys.argv))
    try:
        return _run_in_process(plan) if args.in_process else Launcher(plan).run()
    finally:
        root.removeHandler(handler)
        handler.close()


def _run_in_process(plan: Plan) -> int:
    """`tandem train --in-process`: `common.training.inprocess.train_for` on the resolved config,
    its checkpoints where the learner services would write them. SIGTERM stops it as Ctrl-C
    does: after the step in progress, with the checkpoints written."""
    from common.training.inprocess import train_for  # torch and PyBullet, only for this mode

    write_config(plan)
    stopping = threading.Event()
    previous = signal.signal(signal.SIGTERM, lambda *_: stopping.set())
    print(f"tandem train: in one process, {plan.source or 'defaults'}; config {plan.config_path}; "
          f"checkpoints in {plan.checkpoint_dir}; stop with Ctrl-C"
          + (f" or after {plan.duration:,.0f} s" if plan.duration else ""), flush=True)

    def out(line: str) -> None:
        print(f"tandem train: {line}", flush=True)
        log.info("%s", line)

    try:
        train_for(plan.config, plan.checkpoint_dir, plan.duration or float("inf"), out=out, stop=stopping.is_set)
    except KeyboardInterrupt:
        pass  # train_for has written the checkpoints
    finally:
        signal.signal(signal.SIGTERM, previous)
    return 0


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="tandem train", description=__doc__.splitlines()[0])
    add_arguments(parser)
    return run(parser.parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
