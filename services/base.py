"""What every tandem service shares: config, session, liveliness, heartbeat metrics, shutdown.

A service is a small class with one job. It subclasses `Service` and implements
- `setup(session)`: declare subscribers, queryables, publishers;
- `tick()`: one turn of its main loop (return quickly; the loop also publishes metrics);
- `metrics()`: the fields of its metrics message;
- `teardown()`: final work (checkpoints) before the session closes; `self.failed` holds the
  exception that ended the loop, if one did (learners then keep their last checkpoint).

`Service.main()` opens a client session to the router, holds a liveliness token
`alive/<service>/<id>` for as long as it runs, publishes `metrics/<service>/<id>` every
`metrics_interval` seconds (the heartbeat, as a mixin in Sample Factory), and stops cleanly on
SIGINT or SIGTERM: the loop ends, `teardown()` runs, the zenoh objects are undeclared before the
session closes (a declared callback at exit would hang Python).
"""

from __future__ import annotations

import argparse
import logging
import os
import signal
import socket
import threading
import time
from typing import Any

from common.config import ConfigError, TandemConfig, build_config, display_floats, field_help, preset_help
from common.transport.metrics_schema import COMMON as COMMON_METRICS
from common.transport.zenoh_io import MetricsPublisher, declare_alive, open_client
from common.transport.wire import Keys

log = logging.getLogger("tandem.service")


def add_common_arguments(parser: argparse.ArgumentParser, default_id: str | None = None) -> None:
    parser.add_argument("--preset", help=preset_help())
    parser.add_argument("--config", help="TOML config file (every parameter; see `tandem config --fields`)")
    parser.add_argument("--set", action="append", default=[], metavar="SECTION.FIELD=VALUE",
                        help="override one config field (repeatable)")
    parser.add_argument("--connect", help="router endpoint, e.g. tcp/HOST:7447 (overrides transport.router)")
    parser.add_argument("--run", help="run name (overrides transport.run)")
    parser.add_argument("--id", default=default_id, help="this instance's id (default: host-pid)")
    parser.add_argument("--log-level", default=os.environ.get("TANDEM_LOG_LEVEL", "INFO"))


def add_config_flags(parser: argparse.ArgumentParser, *fields: str | tuple[str, str]) -> None:
    """A flag per config field, named after it ('learner.metrics_interval' -> --metrics-interval,
    or a (flag, field) pair), its help and default the field's own (common/config.py). A value
    given overrides the field as `--set learner.metrics_interval=...` would (`config_from_args`):
    the config is where every setting lives, and the flag is only a shorter way to reach it."""
    rows = {name: (default, text) for name, default, text in field_help()}
    for item in fields:
        flag, dotted = item if isinstance(item, tuple) else ("--" + item.split(".")[-1].replace("_", "-"), item)
        default, text = rows[dotted]
        parser.add_argument(flag, dest=f"{_CONFIG_FLAG}{dotted}", type=type(default), default=None, metavar="VALUE",
                            help=f"{text} (sets {dotted}; default {display_floats(default)})")


_CONFIG_FLAG = "config_flag:"  # dest prefix of add_config_flags' flags


def config_flag_overrides(args: argparse.Namespace) -> list[str]:
    """`--set`-style overrides of the add_config_flags flags that were given."""
    return [f"{dest[len(_CONFIG_FLAG):]}={value}" for dest, value in vars(args).items()
            if dest.startswith(_CONFIG_FLAG) and value is not None]


def add_torch_threads_argument(parser: argparse.ArgumentParser, why: str) -> None:
    """``--torch-threads N``, default 1 (`why` says why); 0 keeps torch's default, one thread per
    core; anything else is refused by argparse (exit 2, with the reason)."""
    def threads(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            value = -1
        if value < 0:
            raise argparse.ArgumentTypeError(f"must be a whole number >= 0 (0: torch's default), got {text!r}")
        return value

    parser.add_argument("--torch-threads", type=threads, default=1, metavar="N",
                        help=f"torch intra-op threads on CPU (default 1: {why}; 0: torch's default, one per core)")


def set_torch_threads(threads: int = 1) -> None:
    """Torch's intra-op threads: `threads` of them, or torch's own default for 0. Services run
    beside each other, one process per core: one thread each avoids oversubscription."""
    if isinstance(threads, bool) or int(threads) != threads or threads < 0:
        raise ValueError(f"torch threads must be a whole number >= 0 (0: torch's default), got {threads!r}")
    if threads > 0:
        import torch

        torch.set_num_threads(int(threads))


def config_from_args(args: argparse.Namespace) -> TandemConfig:
    overrides = list(args.set or []) + config_flag_overrides(args)
    if getattr(args, "connect", None):
        overrides.append(f"transport.router={args.connect}")
    if getattr(args, "run", None):
        overrides.append(f"transport.run={args.run}")
    return build_config(args.preset, args.config, overrides)


def default_instance_id() -> str:
    return f"{socket.gethostname()}-{os.getpid()}"


def configure_logging(level: str) -> None:
    logging.basicConfig(
        level=getattr(logging, str(level).upper(), logging.INFO),
        format="%(asctime)s %(levelname)s %(name)s: %(message)s",
    )


class Service:
    name = "service"
    metrics_interval = 2.0
    tick_sleep = 0.0  # seconds to sleep after a tick that did nothing (tick returns False)

    def __init__(self, config: TandemConfig, instance_id: str | None = None):
        self.config = config
        self.id = instance_id or default_instance_id()
        self.keys = Keys(config.transport.run)
        self.stop_event = threading.Event()
        self.started = time.monotonic()
        self.session = None
        self._metrics: MetricsPublisher | None = None
        self._closables: list[Any] = []
        self.failed: BaseException | None = None  # the exception that ended the loop, if one did

    # -- for subclasses ------------------------------------------------------------------------------
    def setup(self, session) -> None:
        pass

    def tick(self) -> bool:
        """One turn of the loop; return False when there was nothing to do (the loop then sleeps)."""
        self.stop_event.wait(0.1)
        return True

    def metrics(self) -> dict[str, Any]:
        """This service's fields, built with its record in `common.transport.metrics_schema`
        (``RECORD.build(...)``): a field that is not declared there is refused."""
        return {}

    def teardown(self) -> None:
        pass

    def closing(self, thing):
        """Register a zenoh helper (subscriber, server...) to close before the session."""
        self._closables.append(thing)
        return thing

    # -- the loop --------------------------------------------------------------------------------
    def collect_metrics(self) -> dict[str, Any]:
        """What one metrics message carries: the common fields and `metrics()`."""
        fields = COMMON_METRICS.build(uptime_s=round(time.monotonic() - self.started, 1), pid=os.getpid())
        try:
            fields.update(self.metrics())
        except Exception as error:  # a metrics bug must not take the service down
            log.exception("%s/%s: metrics failed: %s", self.name, self.id, error)
        return fields

    def publish_metrics(self) -> None:
        if self._metrics is None:
            return
        self._metrics.publish(self.collect_metrics())

    def request_stop(self, *_: Any) -> None:
        self.stop_event.set()

    def install_signal_handlers(self) -> None:
        if threading.current_thread() is threading.main_thread():
            signal.signal(signal.SIGINT, self.request_stop)
            signal.signal(signal.SIGTERM, self.request_stop)

    def main(self) -> int:
        self.install_signal_handlers()
        log.info("%s %s connecting to %s (run %r)", self.name, self.id, self.config.transport.router,
                 self.config.transport.run)
        with open_client(self.config.transport, role=self.name, wait=30.0) as session:
            self.session = session
            token = declare_alive(session, self.keys, self.name, self.id)
            self._metrics = MetricsPublisher(session, self.keys, self.name, self.id)
            try:
                self.setup(session)
                print(f"tandem {self.name} {self.id} ready (router {self.config.transport.router})", flush=True)
                next_metrics = time.monotonic()
                while not self.stop_event.is_set():
                    busy = self.tick()
                    now = time.monotonic()
                    if now >= next_metrics:
                        self.publish_metrics()
                        next_metrics = now + self.metrics_interval
                    if not busy and self.tick_sleep:
                        self.stop_event.wait(self.tick_sleep)
            except Exception as error:
                # teardown() sees it: a learner must not checkpoint the state that just failed
                self.failed = error
                log.error("%s %s stopping on an error: %s: %s", self.name, self.id, type(error).__name__, error)
                raise
            finally:
                log.info("%s %s stopping", self.name, self.id)
                try:
                    self.teardown()
                finally:
                    self.publish_metrics()
                    for thing in reversed(self._closables):
                        try:
                            thing.close()
                        except Exception as error:  # keep closing the rest
                            log.warning("closing %r: %s", thing, error)
                    self._metrics.close()
                    token.undeclare()
        return 0


def run_service(service_class, args: argparse.Namespace) -> int:
    configure_logging(args.log_level)
    try:
        config = config_from_args(args)
    except ConfigError as error:
        log.error("cannot start: %s", error)
        return 2
    service = service_class(config, args.id)
    return service.main()
