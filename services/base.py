"""What every tandem service shares: config, session, liveliness, heartbeat metrics, shutdown,
and for the two learners (`LearnerService`) weight publication, checkpoints and undoing
non-finite training.

A service is a small class with one job. It subclasses `Service` and implements
- `setup(session)`: declare subscribers, queryables, publishers;
- either `tick()`: one turn of its main loop (return quickly; the loop also publishes metrics),
  or `run()`: the whole main loop, top to bottom, until `stopped` (the learners, whose work
  reads as one loop, as CleanRL's PPO does); it calls `beat()` as it goes and waits with
  `pause()`, which both keep the heartbeat going;
- `metrics()`: the fields of its metrics message;
- `teardown()`: final work (checkpoints) before the session closes; `self.failed` holds the
  exception that ended the loop, if one did (learners then keep their last checkpoint).

`Service.main()` opens a client session to the router, holds a liveliness token
`alive/<service>/<id>` for as long as it runs, publishes `metrics/<service>/<id>` every
`metrics_interval` seconds (the heartbeat, as a mixin in Sample Factory: `beat()`), and stops
cleanly on SIGINT or SIGTERM: the loop ends, `teardown()` runs, the zenoh objects are undeclared
before the session closes (a declared callback at exit would hang Python).
"""

from __future__ import annotations

import argparse
import logging
from abc import ABC, abstractmethod
import os
import signal
import socket
import threading
import time
from pathlib import Path
from typing import Any

from common.threads import limit_compute_threads
from common.config.build import build_config, display_floats
from common.config.presets import preset_help
from common.config.schema import ConfigError, TandemConfig, field_help
from common.files import read_json_state
from common.transport.metrics_schema import COMMON as COMMON_METRICS
from common.transport.schedule import MODES
from common.transport.membership import declare_alive
from common.transport.pubsub import MetricsPublisher
from common.transport.session import open_client
from common.transport.versions import weights_source_pin
from common.transport.weights_server import WeightsServer
from common.transport.keys import Keys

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
    or a (flag, field) pair), its help and default the field's own (common/config/schema.py). A value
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
    """Torch's intra-op threads and numpy's BLAS threads: `threads` of them, or the libraries' own
    defaults for 0. Services run beside each other, one process per core: one thread each avoids
    oversubscription (`common.threads`)."""
    limit_compute_threads(threads)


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
        self._next_metrics = 0.0  # the first beat publishes at once
        self.failed: BaseException | None = None  # the exception that ended the loop, if one did

    # -- for subclasses ------------------------------------------------------------------------------
    def session_id(self) -> str | None:
        """The zenoh id this service's session opens with; None: one zenoh draws at random."""
        return None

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

    def run(self) -> None:
        """The main loop: `tick()` until stopped, beating between ticks. A service whose work
        reads better as one loop from top to bottom overrides this instead (the learners)."""
        while not self.stopped:
            busy = self.tick()
            self.beat()
            if not busy and self.tick_sleep:
                self.stop_event.wait(self.tick_sleep)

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

    @property
    def stopped(self) -> bool:
        """A stop was requested (SIGINT, SIGTERM, `request_stop`): finish the step and return."""
        return self.stop_event.is_set()

    # -- the heartbeat ---------------------------------------------------------------------------
    def beat(self) -> None:
        """Publish the metrics message when `metrics_interval` has passed since the last one. Cheap:
        a loop calls it after every step, however short."""
        now = time.monotonic()
        if now >= self._next_metrics:
            self.publish_metrics()
            self._next_metrics = now + self.metrics_interval

    def pause(self, seconds: float) -> bool:
        """Wait `seconds`, or until a stop request, beating meanwhile; True unless stopped."""
        deadline = time.monotonic() + seconds
        while not self.stopped:
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                break
            self.stop_event.wait(min(0.1, remaining))
            self.beat()
        return not self.stopped

    def install_signal_handlers(self) -> None:
        if threading.current_thread() is threading.main_thread():
            signal.signal(signal.SIGINT, self.request_stop)
            signal.signal(signal.SIGTERM, self.request_stop)

    def main(self) -> int:
        self.install_signal_handlers()
        log.info("%s %s connecting to %s (run %r)", self.name, self.id, self.config.transport.router,
                 self.config.transport.run)
        session_id = self.session_id()
        with open_client(self.config.transport, role=self.name, wait=30.0,
                         extra={"id": session_id} if session_id else None) as session:
            if session_id and str(session.info.zid()) != session_id:
                raise RuntimeError(f"zenoh opened session {session.info.zid()} where {session_id} was configured")
            self.session = session
            token = declare_alive(session, self.keys, self.name, self.id)
            self._metrics = MetricsPublisher(session, self.keys, self.name, self.id)
            try:
                self.setup(session)
                print(f"tandem {self.name} {self.id} ready (router {self.config.transport.router})", flush=True)
                self.run()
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


def run_service(service_class, args: argparse.Namespace, refuse: tuple[type[BaseException], ...] = ()) -> int:
    """Build the service from the command line's config and run it. A bad config, or one of the
    `refuse` errors while building the service (a learner's checkpoint of another object set),
    stops it before it connects: one line in the log, exit status 2."""
    configure_logging(args.log_level)
    try:
        config = config_from_args(args)
    except ConfigError as error:
        log.error("cannot start: %s", error)
        return 2
    try:
        service = service_class(config, args.id)
    except refuse as error:
        log.error("cannot start: %s", error)
        return 2
    return service.main()


class LearnerService(Service, ABC):
    """What the two learners share, around a `common.training.learners` learner (`build_learner`).

    Start: check ``schedule.mode``, load the object set, build the learner and resume it from
    ``<learner.checkpoint_dir>/<kind>.pt`` when that exists, or from the newest readable older
    generation (``<kind>.1.pt``, ``<kind>.2.pt``) when it cannot be read; a checkpoint of another
    architecture or object set raises `CheckpointError`, before anything is written. An
    unreadable state file (a checkpoint, the published version, the schedule) is renamed
    ``<name>.unreadable-<time>-<pid>`` with an error line, and the learner goes on without it. Each
    publication records its version in ``<kind>_published.json``: after a crash (SIGKILL) between
    a publication and the next checkpoint, the checkpoint's weights go out as the version above
    the highest ever published, so that a version never names two sets of weights and never goes
    back. `setup` declares the `WeightsServer` (a small versioned notice, re-sent every second,
    and a queryable serving ``state_dict_to_bytes`` of the network) and publishes a resumed
    learner's weights at once, so that new actors get them.

    - `publish(bump)`: weights out as the learner's version (a new one first when `bump`);
      weights holding NaN or infinity are never published but undone.
    - `undo(what)`: back to the last published weights, with a fresh optimiser state.
    - `checkpoint()` (``schedule_state()`` is kept beside it in ``schedule_file``) and
      `checkpoint_if_due()`, every ``learner.checkpoint_interval`` seconds, publishing first what
      trained since, so that a checkpoint's version names the weights it holds.
    - `teardown`: what trained since the last publication is published, then the checkpoint is
      written; neither when the loop ended on an error (the last good checkpoint stays).
    """

    kind = "learner"  # the weights' kind: "discriminator" or "explorer"
    schedule_file = "schedule.json"
    publish_log_level = logging.INFO

    def __init__(self, config: TandemConfig, instance_id: str | None = None) -> None:
        super().__init__(config, instance_id)
        # torch (common.nets) and the object meshes (trimesh), imported by the learners that are
        # made: the other services import this module without them.
        from common.nets.checkpoint import published_version_of, state_dict_to_bytes
        from common.sim.objects import load_object_set

        if config.schedule.mode not in MODES:
            raise ValueError(f"schedule.mode must be one of {MODES}, got {config.schedule.mode!r}")
        self.mode = config.schedule.mode
        self.alternating = self.mode == "alternating"
        self.metrics_interval = config.learner.metrics_interval
        self.object_set = load_object_set(config.objects.set, config.objects.resolved_reference_dir())
        self.learner = self.build_learner(config, self.object_set)
        self.resumed = self.learner.resume()  # a CheckpointError stops the service here, before any save
        self.files_kept_aside: list[str] = list(self.learner.kept_aside)  # and read_state's, below
        self.checkpoint_version = self.learner.version  # the weights this process started from
        directory = Path(config.learner.checkpoint_dir)
        self.schedule_path = directory / self.schedule_file
        self.version_path = directory / f"{self.kind}_published.json"
        published = self.read_state(self.version_path, published_version_of,
                                    "versions continue from the checkpoint's") or 0
        if published > self.learner.version:
            log.warning("%s v%d was published after the checkpoint (v%d) was written: its weights will be "
                        "published as v%d", self.kind, published, self.learner.version, published + 1)
            self.learner.version = published + 1
        self.resumed_version = self.learner.version
        if self.resumed:
            log.info("resumed %s at version %d (%d steps)", self.learner.resumed_from, self.checkpoint_version,
                     self.learner.trained_steps)
        self._good_weights = state_dict_to_bytes(self.learner.module)  # what undo() returns to
        self.weights: Any = None  # the WeightsServer, from setup
        self.trained_since_publish = False
        self.published = 0
        self.published_version: int | None = None
        self.last_publish_time: float | None = None
        self.publish_seconds = 0.0
        self.checkpoints = 0
        self.last_checkpoint_time: float | None = None
        self._next_checkpoint = time.monotonic() + config.learner.checkpoint_interval
        self.nonfinite_undone = 0  # times NaN/inf losses or weights were undone instead of published
        self.last_nonfinite: str | None = None

    def read_state(self, path: Path, parse, instead: str):
        """`parse` of the JSON state file `path` (None when missing); an unreadable one is set aside
        as ``<name>.unreadable-<time>-<pid>`` with an error line saying what happens `instead`
        (`common.files.read_json_state`), so that a damaged file never stops a restart."""
        return read_json_state(path, parse, logger=log, instead=instead, kept_aside=self.files_kept_aside)

    # -- for subclasses ------------------------------------------------------------------------------
    @abstractmethod
    def build_learner(self, config: TandemConfig, object_set):
        """The `common.training.learners` learner this service runs."""

    def schedule_state(self) -> dict | None:
        """What to keep in ``schedule_file`` beside each checkpoint (None: nothing)."""
        return None

    def on_published(self, version: int) -> None:
        """Called after each publication."""

    # -- setup / teardown ----------------------------------------------------------------------------
    def session_id(self) -> str | None:
        """The run's pinned id for this kind's weights source (`transport.pin_sources`): the one
        session every service follows weights from (common.transport.versions)."""
        return weights_source_pin(self.config.transport, self.kind)

    def setup(self, session) -> None:
        self.weights = self.closing(WeightsServer(session, self.keys, self.kind, self.id,
                                                  max_bytes=int(self.config.transport.max_message_bytes)))
        if self.learner.version >= 1:
            self.publish()  # resumed (or moved past a crashed run's versions): usable at once

    def teardown(self) -> None:
        if self.failed is not None:
            log.error("neither publishing nor checkpointing: the learner stopped on %s; %s keeps the last "
                      "good checkpoint", type(self.failed).__name__, self.learner.path)
            return
        if self.trained_since_publish and self.weights is not None:
            try:
                self.publish(bump=True)
            except Exception as error:  # noqa: BLE001 - the checkpoint matters more
                log.warning("final publication failed: %s", error)
        self.checkpoint()

    # -- weights -------------------------------------------------------------------------------------
    def publish(self, bump: bool = False) -> int:
        """Publish the weights as the learner's version, bumped first when `bump`; returns the
        version out. Non-finite weights are undone instead (and the last good ones published
        if none were yet)."""
        from common.nets.checkpoint import state_dict_to_bytes, write_json_atomically  # torch: see __init__

        bad = self.learner.nonfinite()
        if bad:
            self.undo("weights " + ", ".join(bad[:5]))
            if self.learner.version < 1 or self.weights.latest() is not None:
                return self.learner.version  # the good weights are out already (or none ever were)
        started = time.perf_counter()
        if bump:
            self.learner.bump_version()
        version = self.learner.version
        data = state_dict_to_bytes(self.learner.module)
        # Recorded before it goes out: a SIGKILL between the two then costs a version number that
        # no weights had, never a number that two sets of weights share. (Recorded after, a kill
        # in between let the next run publish other weights under a version actors had seen.)
        try:
            write_json_atomically(self.version_path, {"version": version, "time": time.time()})
        except OSError as error:
            log.warning("cannot record the published version in %s: %s", self.version_path, error)
        self.weights.publish(data, version=version, arch=self.learner.arch, object_set=self.object_set.spec,
                             num_classes=self.object_set.num_classes)
        self._good_weights = data
        self.trained_since_publish = False
        self.published += 1
        self.published_version = version
        self.last_publish_time = time.time()
        self.on_published(version)
        self.publish_seconds += time.perf_counter() - started
        log.log(self.publish_log_level, "published %s v%d", self.kind, version)
        return version

    def undo(self, what: str) -> None:
        """Training went non-finite: back to the last good weights (the last published), fresh
        optimiser state (the step that broke the weights poisoned its moments too)."""
        self.nonfinite_undone += 1
        self.last_nonfinite = f"after v{self.published_version or 0}: {what}"[:300]
        log.error("%s training went non-finite (%s): weights of v%d restored, nothing published", self.kind,
                  what, self.published_version or 0)
        self.learner.restore(self._good_weights)
        self.trained_since_publish = False

    # -- checkpoints ---------------------------------------------------------------------------------
    def checkpoint(self) -> None:
        """Save the learner (and `schedule_state()`); nothing when nothing was learned or published.
        A failure is logged and training goes on: the next one may succeed."""
        from common.nets.checkpoint import write_json_atomically  # torch: see __init__

        self._next_checkpoint = time.monotonic() + self.config.learner.checkpoint_interval
        if self.learner.version == 0 and self.learner.trained_steps == 0:
            return  # nothing to keep
        started = time.perf_counter()
        try:
            self.learner.save()
            state = self.schedule_state()
            if state is not None:
                write_json_atomically(self.schedule_path, state)
        except Exception as error:  # noqa: BLE001 - keep training
            log.error("checkpoint to %s failed: %s", self.learner.path, error)
            return
        self.checkpoints += 1
        self.last_checkpoint_time = time.time()
        log.info("checkpoint v%d written to %s in %.2f s", self.learner.version, self.learner.path,
                 time.perf_counter() - started)

    def checkpoint_if_due(self) -> None:
        """Every ``learner.checkpoint_interval`` seconds: publish what trained since, then checkpoint."""
        if time.monotonic() >= self._next_checkpoint:
            if self.trained_since_publish:
                self.publish(bump=True)
            self.checkpoint()
