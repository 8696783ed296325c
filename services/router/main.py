"""`tandem router`: a Zenoh session in router mode, so no external zenohd is needed.

Every other service connects to it as a client. It listens on one endpoint (default
tcp/127.0.0.1:7447; ``--listen tcp/0.0.0.0:7447`` to serve several hosts), holds the liveliness
token alive/router/<id>, publishes metrics/router/<id> (uptime, connected sessions, alive
services) and exits within about a second of SIGINT or SIGTERM. It runs alone in its process:
a router sharing a process with heavy work stalled large transfers. The transport section's
security fields switch on zenoh's TLS, user/password login and access control (deploy/README.md).

    python -m services.router.main --listen tcp/127.0.0.1:7447 --run default
"""

from __future__ import annotations

import argparse
import logging
import os
import signal
import sys
import threading
import time
from collections import Counter
from typing import Any

from common.config.build import build_config
from common.config.schema import TransportConfig
from common.transport.metrics_schema import ROUTER as ROUTER_METRICS
from services.base import add_config_flags, config_flag_overrides
from common.transport.membership import MembershipWatcher, declare_alive
from common.transport.pubsub import MetricsPublisher
from common.transport.security import insecure_listen_warning, security_settings
from common.transport.session import make_config, open_session, zenoh_message_limit
from common.transport.keys import Keys

log = logging.getLogger("tandem.router")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    defaults = TransportConfig()
    parser.add_argument("--listen", default=None, help=f"endpoint to listen on (default {defaults.listen}; tcp/0.0.0.0:PORT for several hosts)")
    parser.add_argument("--run", default=None, help=f"run name; keys live under tandem/<run>/ (default {defaults.run!r})")
    parser.add_argument("--id", default="router", help="this router's id in metrics and liveliness keys")
    add_config_flags(parser, ("--metrics-interval", "transport.router_metrics_interval"))
    parser.add_argument("--preset", default=None, help="config preset (transport.listen and transport.run are read)")
    parser.add_argument("--config", default=None, help="TOML config file")
    parser.add_argument("--set", action="append", default=[], help="section.field=value override")
    parser.add_argument("--log-level", default="INFO")


def _transport_counts(session: Any) -> dict[str, int]:
    counts: Counter[str] = Counter()
    try:
        for transport in session.info.transports():
            counts[str(transport.whatami).split(".")[-1].lower()] += 1
    except Exception:  # noqa: BLE001 - metrics are best effort
        pass
    return dict(counts)


def run_router(
    listen: str,
    stop_event: threading.Event,
    *,
    run: str = "default",
    router_id: str = "router",
    metrics_interval: float = 2.0,
    ready_event: threading.Event | None = None,
    transport: TransportConfig | None = None,
) -> None:
    """Route until `stop_event` is set; the session is always closed on the way out.

    `transport` brings the security fields (TLS certificate, user dictionary, access control);
    without it, or with them empty, the router is plain TCP with no login. The router warns
    once when it listens beyond loopback without TLS.
    """
    keys = Keys(run)
    transport = transport if transport is not None else TransportConfig()
    warning = insecure_listen_warning(transport, listen)
    if warning:
        log.warning("%s", warning)
    security = security_settings(transport, "router", endpoints=[listen])
    config = make_config("router", listen=[listen], extra=security, max_message_bytes=zenoh_message_limit(transport),
                         shared_memory=transport.shared_memory)
    started = time.monotonic()
    with open_session(config=config, wait=0.0) as session:
        token = declare_alive(session, keys, "router", router_id)
        metrics = MetricsPublisher(session, keys, "router", router_id)
        watcher = MembershipWatcher(session, keys, debounce=1.0)
        log.info("router %s listening on %s (run %r, zid %s; TLS %s, login %s, access control %s)", router_id,
                 listen, run, session.info.zid(), "on" if "transport/link/tls/listen_certificate" in security else "off",
                 "on" if "transport/auth/usrpwd/dictionary_file" in security else "off",
                 "on" if "access_control" in security else "off")
        print(f"tandem router ready: listening on {listen}", flush=True)
        if ready_event is not None:
            ready_event.set()
        try:
            while not stop_event.is_set():
                alive = Counter(service for service, _ in watcher.members())
                metrics.publish(ROUTER_METRICS.build(
                    uptime_s=round(time.monotonic() - started, 1),
                    pid=os.getpid(),
                    listen=listen,
                    transports=_transport_counts(session),
                    alive=dict(alive),
                ))
                stop_event.wait(metrics_interval)
        finally:
            watcher.close()
            metrics.close()
            token.undeclare()
    log.info("router %s stopped", router_id)


def run(args: argparse.Namespace) -> int:
    logging.basicConfig(level=getattr(logging, str(args.log_level).upper(), logging.INFO), format="%(asctime)s %(name)s %(levelname)s %(message)s")
    config = build_config(args.preset, args.config, list(args.set) + config_flag_overrides(args))
    listen = args.listen or config.transport.listen
    run_name = args.run or config.transport.run
    stop = threading.Event()

    def _stop(signum: int, _frame: Any) -> None:
        log.info("signal %d: stopping", signum)
        stop.set()

    previous = {sig: signal.signal(sig, _stop) for sig in (signal.SIGINT, signal.SIGTERM)}
    try:
        run_router(listen, stop, run=run_name, router_id=args.id, metrics_interval=config.transport.router_metrics_interval,
                   transport=config.transport)
    except Exception as error:  # noqa: BLE001 - e.g. the port is taken
        log.error("router failed: %s", error)
        return 1
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
    return 0


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="tandem router", description=__doc__.splitlines()[0])
    add_arguments(parser)
    return run(parser.parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
