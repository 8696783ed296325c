"""`tandem metrics`: a live table of every service's metrics, from any machine that reaches the router.

It subscribes to ``tandem/<run>/metrics/**`` (a ring channel: only the newest messages matter),
watches the liveliness tokens ``tandem/<run>/alive/**`` and the weight versions the live weights
servers confirm (a notice alone is never shown), and shows:

* actors and envs alive, env steps/s and episodes/s summed over actors, success rate and
  episode length over the actors' last 100 episodes;
* the buffer's fill and its sample and insert rates;
* each learner's loss, accuracy and updates/s;
* weight versions: what each learner published, as its live weights source's own session
  confirmed it (a learner's metrics never raise it), what the actors use, and the policy lag;
* the evaluator's last greedy evaluation: success, actions, explored cells, the weight versions
  it evaluated and the run's minutes when it began;
* every rejected-message counter any service reports.

Values are read by the names that each service's record in `common.transport.metrics_schema`
declares, one name per value; what a service has not sent yet reads '-'. A received field that
its record does not declare, or one of the wrong type, is left out and counted.

    tandem metrics --connect tcp/HOST:7447 --run NAME              # live table, Ctrl-C to quit
    tandem metrics --run NAME --once --seconds 5 --json             # one snapshot for scripts

This module is the program: its arguments, the session, the live view and ``--once``. The
watching is `services.metrics.watcher`'s, the summary (a pure function) `services.metrics.summary`'s
and the tables `services.metrics.tables`'.
"""

from __future__ import annotations

import argparse
import json
import signal
import sys
import threading
import time
from typing import Any

from common.transport.session import open_client
from common.transport.keys import Keys
from services.base import add_common_arguments, config_from_args, configure_logging
from services.metrics.tables import build_tables, render_text
from services.metrics.watcher import MetricsWatcher


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_common_arguments(parser, default_id=None)
    parser.add_argument("--once", action="store_true", help="collect for --seconds, print one snapshot, exit")
    parser.add_argument("--json", action="store_true", help="with --once: print the snapshot as JSON")
    parser.add_argument("--seconds", type=float, default=5.0,
                        help="with --once: how long to collect (default 5; actors report every 1-2 s)")
    parser.add_argument("--refresh", type=float, default=1.0, help="seconds between redraws of the live table")
    parser.add_argument("--width", type=int, default=160, help="with --once: text width")
    parser.add_argument("--wait", type=float, default=10.0,
                        help="seconds to keep trying to reach the router before giving up (default 10; a script "
                             "that starts the run and its watcher together may want more)")


def run(args: argparse.Namespace) -> int:
    configure_logging(args.log_level if not args.once else "WARNING")
    config = config_from_args(args)
    keys = Keys(config.transport.run)
    endpoint = config.transport.router
    stop = threading.Event()

    def _stop(*_: Any) -> None:
        stop.set()

    previous = {sig: signal.signal(sig, _stop) for sig in (signal.SIGINT, signal.SIGTERM)}
    try:
        try:
            session_context = open_client(config.transport, wait=max(0.0, args.wait))
            session = session_context.__enter__()
        except Exception as error:  # noqa: BLE001 - no router answers (RouterUnreachable says what to do)
            print(f"tandem metrics: error: {error}", file=sys.stderr)
            return 1
        try:
            with MetricsWatcher(session, keys, pin_sources=config.transport.pin_sources) as watcher:
                if args.once:
                    stop.wait(max(0.0, args.seconds))
                    summary = watcher.summary()
                    if args.json:
                        out = {"run": keys.run, "endpoint": endpoint, "time": time.time(), "summary": summary,
                               "latest": watcher.latest_json()}
                        print(json.dumps(out, default=str))
                    else:
                        print(render_text(summary, keys.run, endpoint, args.width), end="")
                    return 0
                return _live(watcher, keys.run, endpoint, stop, args.refresh)
        finally:
            session_context.__exit__(None, None, None)
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)


def _live(watcher: MetricsWatcher, run_name: str, endpoint: str, stop: threading.Event, refresh: float) -> int:
    from rich.live import Live

    with Live(build_tables(watcher.summary(), run_name, endpoint), refresh_per_second=4, screen=False) as live:
        while not stop.wait(max(0.1, refresh)):
            live.update(build_tables(watcher.summary(), run_name, endpoint))
    return 0


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="tandem metrics", description=__doc__.splitlines()[0])
    add_arguments(parser)
    return run(parser.parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
