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

    tandem train --preset smoke --actors 2 --run demo        # logs in runs/demo/
    tandem metrics --run demo                                # in another terminal
    tensorboard --logdir runs/demo/tb
"""

from __future__ import annotations

import argparse
import contextlib
import ctypes
import ctypes.util
import logging
import os
import secrets
import signal
import socket
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TextIO

from common.config import (PRESETS, ConfigError, TandemConfig, TransportConfig, build_config, missing_fields,
                           preset_help, to_toml, trained_kinds)
from common.files import write_atomically

log = logging.getLogger("tandem.train")

REPO_ROOT = Path(__file__).resolve().parent.parent
CONFIG_NAME = "config.toml"

ROUTER, RECORD, BUFFER = "router", "record", "buffer"
LEARNER_DISCRIMINATOR, LEARNER_EXPLORER, ACTOR = "learner-discriminator", "learner-explorer", "actor"
EVALUATOR = "evaluator"
# Restarted like actors, but a crash loop is fatal: the run cannot train without them.
ESSENTIAL_SERVICES = (ROUTER, BUFFER, LEARNER_DISCRIMINATOR, LEARNER_EXPLORER)
ESSENTIAL_CRASH_LIMIT = 5
ESSENTIAL_CRASH_WINDOW_S = 600.0
# Stop order, by tier: actors first, router last. A tier gets SIGTERM as soon as the one before
# it has exited or reached its deadline, a share of the grace period counted from the first
# SIGTERM. The learners get the most: they write their final checkpoints. The buffer saves its
# store too; actors, the evaluator (it drops an unfinished evaluation) and the recorder lose
# nothing that matters.
STOP_TIERS: list[tuple[tuple[str, ...], float]] = [
    ((ACTOR, EVALUATOR), 0.25),
    ((LEARNER_EXPLORER, LEARNER_DISCRIMINATOR), 0.75),
    ((BUFFER,), 0.86),
    ((RECORD,), 0.91),
    ((ROUTER,), 0.96),
]
# Told to stop with the first tier, awaited in its own: the recorder's exit is the slowest of
# the light services (it closes its TensorBoard writer, then an interpreter that loaded torch),
# and on a busy machine its own share of the grace period was too short for it, while what it
# would record during the others' shutdown does not matter.
EARLY_SIGTERM = (RECORD,)
READY_TIMEOUT_S = {ROUTER: 30.0, BUFFER: 90.0}
RESTART_BACKOFF_S = (1.0, 30.0)  # first delay, cap; doubles per crash within RESTART_WINDOW_S
# Everything waits while the router is down (zenoh drops what is put meanwhile), so it comes back
# at once: its endpoint's port is free again as soon as the dead process's socket is closed.
ROUTER_RESTART_BACKOFF_S = (0.05, 5.0)
RESTART_WINDOW_S = 60.0

PR_SET_PDEATHSIG = 1
PR_SET_CHILD_SUBREAPER = 36


# --------------------------------------------------------------------------------------------
# Linux process hygiene


def _libc() -> Any:
    if not sys.platform.startswith("linux"):
        return None
    try:
        return ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6", use_errno=True)
    except OSError:
        return None


_LIBC = _libc()


def make_child_setup(parent_pid: int, death_signal: int = signal.SIGKILL):
    """A preexec_fn: die with `death_signal` when the parent dies; exit at once if it already has.

    PR_SET_PDEATHSIG follows the parent *thread* that forked, so children must be started from
    a thread that lives as long as the launcher (the main thread here).
    """

    def setup() -> None:
        if _LIBC is not None:
            _LIBC.prctl(PR_SET_PDEATHSIG, int(death_signal), 0, 0, 0)
        if os.getppid() != parent_pid:  # the launcher died between fork and prctl
            os._exit(1)

    return setup


def become_subreaper() -> bool:
    """Orphaned grandchildren get reparented to this process (so they can be found and killed)."""
    if _LIBC is None:
        return False
    return _LIBC.prctl(PR_SET_CHILD_SUBREAPER, 1, 0, 0, 0) == 0


# --------------------------------------------------------------------------------------------
# Config resolution


def available_cpus() -> int:
    try:
        return len(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        return os.cpu_count() or 1


def default_actor_count(cpus: int | None = None) -> int:
    """Actors that suit the cores, leaving room for the learners, the buffer and the router.

    An actor is one busy process (K envs stepped in a loop, inference batched); the two
    learners are busy too, but rate-limited by what actors produce (samples per insert, one PPO
    update per batch of segments), and router, buffer and recorder are light. So reserve one
    core for all of them on small machines and a few on big ones:
    2 cores -> 1 actor, 4 -> 3, 8 -> 6, 16 -> 13.
    """
    cpus = available_cpus() if cpus is None else max(1, int(cpus))
    reserved = 1 if cpus <= 4 else 2 if cpus <= 8 else 3
    return max(1, cpus - reserved)


def connect_endpoint(listen: str) -> str:
    """Where local services connect for a router listening on `listen` (0.0.0.0 -> 127.0.0.1)."""
    proto, sep, rest = listen.partition("/")
    if not sep:
        return listen
    host, colon, port = rest.rpartition(":")
    if not colon:
        return listen
    if host in ("0.0.0.0", ""):
        host = "127.0.0.1"
    elif host in ("[::]", "::"):
        host = "[::1]"
    return f"{proto}/{host}:{port}"


@dataclass
class Plan:
    """Everything resolved before any process starts."""

    config: TandemConfig
    logdir: Path
    config_path: Path
    log_dir: Path
    tb_dir: Path
    checkpoint_dir: Path
    actors: int
    record: bool
    duration: float | None
    grace: float
    source: str  # what the config came from, for the banner
    resumed_config: bool = False
    started: float = field(default_factory=time.time)  # wall clock; the evaluator's elapsed_s counts from it

    @property
    def evaluator(self) -> bool:
        return self.config.evaluator.enabled

    @property
    def run(self) -> str:
        return self.config.transport.run

    @property
    def listen(self) -> str:
        return self.config.transport.listen

    @property
    def endpoint(self) -> str:
        return self.config.transport.router


def resolve(args: argparse.Namespace, cpus: int | None = None) -> Plan:
    """The Plan for parsed `tandem train` arguments; raises ConfigError on bad input."""
    logdir: Path | None = Path(args.logdir) if args.logdir else (Path("runs") / args.run if args.run else None)
    toml_path = args.config
    source = " + ".join(filter(None, [f"preset {args.preset}" if args.preset else "", args.config or ""]))
    resumed_config = False
    if toml_path is None and args.preset is None and logdir is not None and (logdir / CONFIG_NAME).is_file():
        toml_path = str(logdir / CONFIG_NAME)
        source = f"{toml_path} (saved by an earlier run)"
        resumed_config = True
    config = build_config(args.preset, toml_path, list(args.set or []))
    if resumed_config:
        _check_saved_config(Path(toml_path))
    if args.set:
        source = (source + " + " if source else "") + " ".join(f"--set {s}" for s in args.set)
    run_name = args.run or config.transport.run
    if logdir is None:
        logdir = Path("runs") / run_name
    logdir = logdir.resolve()
    listen = args.listen or config.transport.listen
    overrides = [
        f"transport.run={run_name}",
        f"transport.listen={listen}",
        f"transport.router={connect_endpoint(listen)}",
        f"learner.checkpoint_dir={logdir / 'checkpoints'}",
    ]
    if args.envs is not None:
        if args.envs < 1:
            raise ConfigError("--envs must be at least 1")
        overrides.append(f"actor.num_envs={args.envs}")
    config = _override(config, overrides)
    actors = default_actor_count(cpus) if args.actors is None else args.actors
    if actors < 0:
        raise ConfigError("--actors must be 0 or more")
    if args.duration is not None and args.duration <= 0:
        raise ConfigError("--duration must be positive")
    return Plan(
        config=config,
        logdir=logdir,
        config_path=logdir / CONFIG_NAME,
        log_dir=logdir / "logs",
        tb_dir=logdir / "tb",
        checkpoint_dir=logdir / "checkpoints",
        actors=actors,
        record=not args.no_record,
        duration=args.duration,
        grace=min(9.5, max(1.0, args.grace)),
        source=source or "defaults",
        resumed_config=resumed_config,
    )


def _override(config: TandemConfig, overrides: list[str]) -> TandemConfig:
    """Apply `section.field=value` overrides on top of an existing config (via its TOML)."""
    import tempfile

    with tempfile.NamedTemporaryFile("w", suffix=".toml", delete=False) as handle:
        handle.write(to_toml(config))
        path = handle.name
    try:
        return build_config(None, path, overrides)
    finally:
        os.unlink(path)


def _check_saved_config(path: Path) -> None:
    """A saved config.toml holds every field (`write_config`); one that lacks some was cut short,
    and read as it is would run with defaults where the run had its own values. It holds the
    run's settings, not its state: refused with a clear error, never guessed at; the checkpoints
    are untouched, and the same command with the run's --preset or --config rewrites the file."""
    import tomllib

    with open(path, "rb") as handle:
        missing = missing_fields(tomllib.load(handle))
    if missing:
        more = f" and {len(missing) - 5} more" if len(missing) > 5 else ""
        raise ConfigError(f"{path} lacks {', '.join(missing[:5])}{more}: it is damaged (cut short?). Run again with "
                          f"the run's --preset or --config (and --set) to rewrite it; its checkpoints are kept")


def write_config(plan: Plan) -> Path:
    plan.logdir.mkdir(parents=True, exist_ok=True)
    for directory in (plan.log_dir, plan.checkpoint_dir):
        directory.mkdir(parents=True, exist_ok=True)
    return write_atomically(plan.config_path, to_toml(plan.config))


# --------------------------------------------------------------------------------------------
# Command lines


@dataclass
class ChildSpec:
    """One service to run: `name` is its log file's stem and its label in messages."""

    name: str
    service: str
    argv: list[str]
    instance_id: str
    slot: int = 0
    ready_text: str | None = None

    @property
    def essential(self) -> bool:
        """Restarted when it dies, but the run stops when it keeps dying."""
        return self.service in ESSENTIAL_SERVICES


def actor_id(slot: int) -> str:
    """A fresh id per actor process: episode ids and sequence numbers derive from it."""
    return f"a{slot}-{secrets.token_hex(2)}"


def service_argv(service: str, config_path: Path, *extra: str) -> list[str]:
    return [sys.executable, "-m", "common.cli", service, "--config", str(config_path), *extra]


def router_spec(plan: Plan) -> ChildSpec:
    argv = service_argv(ROUTER, plan.config_path, "--listen", plan.listen, "--run", plan.run, "--id", "router")
    return ChildSpec(ROUTER, ROUTER, argv, "router", ready_text="tandem router ready")


def record_spec(plan: Plan) -> ChildSpec:
    argv = service_argv(RECORD, plan.config_path, "--logdir", str(plan.tb_dir))
    return ChildSpec(RECORD, RECORD, argv, "record", ready_text="tandem record ready")


def buffer_spec(plan: Plan) -> ChildSpec:
    argv = service_argv(BUFFER, plan.config_path, "--id", "0")
    return ChildSpec(BUFFER, BUFFER, argv, "0", ready_text="tandem buffer 0 ready")


def learner_spec(plan: Plan, service: str) -> ChildSpec:
    argv = service_argv(service, plan.config_path, "--id", "0")
    return ChildSpec(service, service, argv, "0", ready_text=f"tandem {service} 0 ready")


def actor_spec(plan: Plan, slot: int, instance_id: str | None = None) -> ChildSpec:
    instance_id = instance_id or actor_id(slot)
    argv = service_argv(ACTOR, plan.config_path, "--id", instance_id)
    return ChildSpec(f"actor-{slot}", ACTOR, argv, instance_id, slot=slot, ready_text=f"tandem actor {instance_id} ready")


def evaluator_spec(plan: Plan) -> ChildSpec:
    argv = service_argv(EVALUATOR, plan.config_path, "--id", "0", "--started", repr(plan.started))
    return ChildSpec(EVALUATOR, EVALUATOR, argv, "0", ready_text="tandem evaluator 0 ready")


LEARNER_OF_KIND = {"discriminator": LEARNER_DISCRIMINATOR, "explorer": LEARNER_EXPLORER}


def learner_services(config: TandemConfig) -> list[str]:
    """The learners this config trains with: both for co-training; the discriminator's alone
    with a fixed explorer (actor.explorer); the explorer's alone for PPO-ICP and All-in-one."""
    return [LEARNER_OF_KIND[kind] for kind in ("discriminator", "explorer") if kind in trained_kinds(config)]


def build_specs(plan: Plan) -> list[ChildSpec]:
    """Every child in start order: router, recorder, buffer, learners, actors, evaluator."""
    specs = [router_spec(plan)]
    if plan.record:
        specs.append(record_spec(plan))
    specs.append(buffer_spec(plan))
    specs.extend(learner_spec(plan, service) for service in learner_services(plan.config))
    specs.extend(actor_spec(plan, slot) for slot in range(plan.actors))
    if plan.evaluator:
        specs.append(evaluator_spec(plan))
    return specs


def child_env() -> dict[str, str]:
    env = dict(os.environ)
    env["PYTHONUNBUFFERED"] = "1"
    env["PYTHONPATH"] = str(REPO_ROOT) + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
    return env


# --------------------------------------------------------------------------------------------
# Running children


@dataclass
class Child:
    spec: ChildSpec
    process: subprocess.Popen
    log_path: Path
    log_file: TextIO
    log_offset: int = 0
    started: float = field(default_factory=time.monotonic)
    stopping: bool = False

    @property
    def pid(self) -> int:
        return self.process.pid

    def poll(self) -> int | None:
        return self.process.poll()

    def signal_group(self, sig: int) -> None:
        """Signal the child's whole process group (its session); fall back to the child alone."""
        if self.process.poll() is not None:
            with contextlib.suppress(ProcessLookupError, PermissionError):
                os.killpg(self.process.pid, sig)  # leftovers in its group
            return
        try:
            os.killpg(self.process.pid, sig)
        except (ProcessLookupError, PermissionError):
            with contextlib.suppress(ProcessLookupError):
                self.process.send_signal(sig)

    def close_log(self) -> None:
        with contextlib.suppress(Exception):
            self.log_file.close()


def tail(path: Path, lines: int = 20) -> str:
    try:
        with open(path, "rb") as handle:
            handle.seek(0, os.SEEK_END)
            size = handle.tell()
            handle.seek(max(0, size - 16384))
            text = handle.read().decode("utf-8", "replace")
    except OSError:
        return ""
    return "\n".join(text.splitlines()[-lines:])


class Launcher:
    """Starts, watches and stops the children of one `tandem train`."""

    def __init__(self, plan: Plan, out: TextIO | None = None) -> None:
        self.plan = plan
        self.out = out or sys.stdout
        self.children: list[Child] = []
        self.stop_requested = threading.Event()
        self.kill_now = threading.Event()
        self.stop_reason = ""
        self.exit_code = 0
        self.restarts: dict[str, list[float]] = {}
        self.deaths: dict[str, list[float]] = {}  # monotonic times each child name died unexpectedly
        self._pending_restarts: list[tuple[float, ChildSpec]] = []
        self._signals = 0
        self.pid = os.getpid()
        self.subreaper = False
        self.progress: Any = None  # deploy.progress.Progress while the services run

    # -- messages --------------------------------------------------------------------------------
    def say(self, message: str) -> None:
        text = f"tandem train: {message}"
        if self.progress is None or not self.progress.print_above(text):
            print(text, file=self.out, flush=True)
        log.info(message)

    def shout(self, message: str) -> None:
        banner = "!" * 78
        text = f"{banner}\ntandem train: {message}\n{banner}"
        # Above the live line when there is one: the terminal shows stdout and stderr alike.
        if self.progress is None or not self.progress.print_above(text):
            print(text, file=sys.stderr, flush=True)
        log.error(message)

    def start_progress(self) -> None:
        """The live progress line (deploy.progress); the run goes on without it if it fails."""
        from deploy.progress import Progress

        progress = Progress(self.plan.config.transport, self.out, self.plan.duration)
        try:
            progress.open()
        except Exception as error:  # noqa: BLE001 - a missing progress line must not stop training
            self.say(f"no progress line ({error}); `tandem metrics` shows the same figures")
            return
        self.progress = progress

    def stop_progress(self) -> None:
        if self.progress is not None:
            progress, self.progress = self.progress, None
            progress.close()

    # -- signals ---------------------------------------------------------------------------------
    def install_signal_handlers(self) -> dict[int, Any]:
        def handler(signum: int, _frame: Any) -> None:
            self._signals += 1
            if self._signals == 1:
                self.stop_reason = f"signal {signal.Signals(signum).name}"
                self.stop_requested.set()
            else:
                self.kill_now.set()

        previous = {}
        for sig in (signal.SIGINT, signal.SIGTERM, signal.SIGHUP):
            with contextlib.suppress(ValueError, OSError):
                previous[sig] = signal.signal(sig, handler)
        return previous

    # -- starting --------------------------------------------------------------------------------
    def spawn(self, spec: ChildSpec) -> Child:
        self.plan.log_dir.mkdir(parents=True, exist_ok=True)
        log_path = self.plan.log_dir / f"{spec.name}.log"
        log_file = open(log_path, "a", buffering=1, encoding="utf-8")
        log_file.write(f"\n===== {time.strftime('%Y-%m-%d %H:%M:%S')} tandem train starts {spec.service} "
                       f"{spec.instance_id}: {' '.join(spec.argv)}\n")
        log_file.flush()
        log_offset = log_file.tell()
        process = subprocess.Popen(
            spec.argv,
            stdin=subprocess.DEVNULL,
            stdout=log_file,
            stderr=subprocess.STDOUT,
            cwd=str(Path.cwd()),
            env=child_env(),
            start_new_session=True,
            preexec_fn=make_child_setup(self.pid),
        )
        child = Child(spec, process, log_path, log_file, log_offset=log_offset)
        self.children.append(child)
        log.info("started %s (%s %s) pid %d, log %s", spec.name, spec.service, spec.instance_id, process.pid, log_path)
        return child

    def wait_ready(self, child: Child, timeout: float) -> bool:
        """Wait for the child's ready line in its log; False if it exits or the time runs out."""
        if child.spec.ready_text is None:
            return True
        deadline = time.monotonic() + timeout
        offset = child.log_offset  # where this child's own output begins
        seen = ""
        while time.monotonic() < deadline and not self.stop_requested.is_set():
            try:
                with open(child.log_path, "r", encoding="utf-8", errors="replace") as handle:
                    handle.seek(offset)
                    seen += handle.read()
                    offset = handle.tell()
            except OSError:
                pass
            if child.spec.ready_text in seen:
                return True
            if child.poll() is not None:
                return False
            time.sleep(0.1)
        return False

    def start_all(self) -> bool:
        """Start every child in order; False when a fatal one failed to come up."""
        specs = build_specs(self.plan)
        for spec in specs:
            if self.stop_requested.is_set():
                return False
            child = self.spawn(spec)
            timeout = READY_TIMEOUT_S.get(spec.service)
            if timeout is None:
                continue
            if not self.wait_ready(child, timeout):
                if self.stop_requested.is_set():
                    return False
                code = child.poll()
                what = f"exited with status {code}" if code is not None else f"not ready after {timeout:.0f} s"
                if spec.service == ROUTER or code is not None:
                    self.shout(f"{spec.name} {what}; see {child.log_path}\n{tail(child.log_path)}")
                    self.exit_code = 1
                    return False
                self.say(f"warning: {spec.name} {what}; starting the rest anyway")
            elif spec.service == ROUTER:
                self.say(f"router ready on {self.plan.listen}")
        return True

    # -- watching --------------------------------------------------------------------------------
    def _restart_delay(self, spec: ChildSpec) -> float:
        now = time.monotonic()
        recent = [t for t in self.restarts.get(spec.name, []) if now - t < RESTART_WINDOW_S]
        recent.append(now)
        self.restarts[spec.name] = recent
        first, cap = ROUTER_RESTART_BACKOFF_S if spec.service == ROUTER else RESTART_BACKOFF_S
        return min(cap, first * 2 ** (len(recent) - 1))

    def check_children(self) -> None:
        for child in list(self.children):
            code = child.poll()
            if code is None or child.stopping:
                continue
            self.children.remove(child)
            child.signal_group(signal.SIGKILL)  # whatever it left in its group
            child.close_log()
            uptime = time.monotonic() - child.started
            message = (f"{child.spec.name} ({child.spec.service} {child.spec.instance_id}, pid {child.pid}) died "
                       f"unexpectedly with status {code} after {uptime:.0f} s; last lines of {child.log_path}:\n"
                       f"{tail(child.log_path)}")
            now = time.monotonic()
            deaths = [t for t in self.deaths.get(child.spec.name, []) if now - t < ESSENTIAL_CRASH_WINDOW_S] + [now]
            self.deaths[child.spec.name] = deaths
            if child.spec.essential and len(deaths) >= ESSENTIAL_CRASH_LIMIT:
                self.shout(message + f"\nit died {len(deaths)} times in {ESSENTIAL_CRASH_WINDOW_S:.0f} s: "
                           "stopping everything")
                self.exit_code = 1
                self.stop_reason = f"{child.spec.name} died"
                self.stop_requested.set()
                return
            delay = self._restart_delay(child.spec)
            self.shout(message + f"\nrestarting {child.spec.name} in {delay:.{0 if delay >= 1 else 2}f} s")
            if child.spec.service == ACTOR:
                spec = actor_spec(self.plan, child.spec.slot)
            else:
                spec = child.spec
            self._pending_restarts.append((time.monotonic() + delay, spec))

    def start_pending(self) -> None:
        now = time.monotonic()
        due = [item for item in self._pending_restarts if item[0] <= now]
        for item in due:
            self._pending_restarts.remove(item)
            child = self.spawn(item[1])
            self.say(f"restarted {item[1].name} as {item[1].service} {item[1].instance_id} (pid {child.pid})")

    def reap_adopted(self) -> None:
        """Wait for grandchildren reparented to us (as a subreaper); never touches our own children."""
        if not self.subreaper:
            return
        import psutil

        ours = {child.pid for child in self.children}
        try:
            adopted = [p for p in psutil.Process(self.pid).children() if p.pid not in ours]
        except psutil.Error:
            return
        for process in adopted:
            with contextlib.suppress(ChildProcessError, OSError):
                if process.status() == psutil.STATUS_ZOMBIE:
                    os.waitpid(process.pid, os.WNOHANG)

    def watch(self) -> None:
        started = self.progress.started if self.progress is not None else time.monotonic()  # one clock for both
        last_reap = 0.0
        while not self.stop_requested.is_set():
            if self.progress is not None:
                self.progress.update()
            if self.plan.duration is not None and time.monotonic() - started >= self.plan.duration:
                self.stop_reason = f"--duration {self.plan.duration:g} s reached"
                self.stop_requested.set()
                break
            self.check_children()
            if self.stop_requested.is_set():
                break
            self.start_pending()
            if time.monotonic() - last_reap > 2.0:
                self.reap_adopted()
                last_reap = time.monotonic()
            self.stop_requested.wait(0.2)

    # -- stopping --------------------------------------------------------------------------------
    def stop_all(self) -> None:
        """SIGTERM in reverse start order by tier, SIGKILL survivors; within `plan.grace` s."""
        began = time.monotonic()
        grace = self.plan.grace
        self._pending_restarts.clear()
        for child in self.children:
            child.stopping = True
        tiers = [(services, began + share * grace) for services, share in STOP_TIERS]
        for child in self.children:
            if child.spec.service in EARLY_SIGTERM and child.poll() is None:
                child.signal_group(signal.SIGTERM)
        for services, deadline in tiers:
            members = [c for c in self.children if c.spec.service in services]
            if not members:
                continue
            for child in members:
                if child.poll() is None and child.spec.service not in EARLY_SIGTERM:
                    child.signal_group(signal.SIGTERM)
            tier_began = time.monotonic()
            while time.monotonic() < deadline and not self.kill_now.is_set():
                if all(c.poll() is not None for c in members):
                    break
                time.sleep(0.05)
            left = [c.spec.name for c in members if c.poll() is None]
            log.info("stop: %s %s in %.1f s%s", "/".join(services), "exited" if not left else "signalled",
                     time.monotonic() - tier_began, f"; still running: {', '.join(left)}" if left else "")
            if self.kill_now.is_set():
                break
        survivors = [c for c in self.children if c.poll() is None]
        for child in self.children:
            child.signal_group(signal.SIGKILL)  # survivors and anything left in their groups
        hard_deadline = began + grace + 0.4
        for child in self.children:
            with contextlib.suppress(subprocess.TimeoutExpired):
                child.process.wait(max(0.05, hard_deadline - time.monotonic()))
        for child in survivors:
            code = child.poll()
            if code == 0:  # it finished its exit between the last look and the SIGKILL: a clean stop
                continue
            message = f"{child.spec.name} (pid {child.pid}) did not stop within the grace period: killed"
            if child.spec.essential:
                self.shout(message)
            else:  # an actor, the evaluator or the recorder loses nothing that matters
                self.say(message)
        self.kill_adopted()
        for child in self.children:
            child.close_log()
        codes = {c.spec.name: c.poll() for c in self.children}
        self.say(f"stopped in {time.monotonic() - began:.1f} s; exit statuses: "
                 + ", ".join(f"{name}={code}" for name, code in codes.items()))
        self.children.clear()

    def kill_adopted(self) -> None:
        """SIGKILL and reap any descendant still around (grandchildren reparented to us)."""
        try:
            import psutil
        except ImportError:
            return
        try:
            leftovers = psutil.Process(self.pid).children(recursive=True)
        except psutil.Error:
            return
        ours = {child.pid for child in self.children}
        for process in leftovers:
            with contextlib.suppress(psutil.Error):
                if process.pid not in ours:
                    log.warning("killing leftover process %d (%s)", process.pid, " ".join(process.cmdline()[:4]))
                process.kill()
        psutil.wait_procs(leftovers, timeout=1.0)
        for process in leftovers:
            if process.pid not in ours:
                with contextlib.suppress(ChildProcessError, OSError):
                    os.waitpid(process.pid, os.WNOHANG)

    # -- all together ----------------------------------------------------------------------------
    def banner(self) -> None:
        plan = self.plan
        config = plan.config
        named = [s.name for s in build_specs(plan) if s.service != ACTOR]
        logs = ", ".join(f"{name}.log" for name in named) + (", actor-<i>.log" if plan.actors else "")
        learners = learner_services(config)
        lines = [
            f"run {plan.run!r}: router on {plan.listen}, buffer, {' and '.join(learners)}, {plan.actors} actor(s) x "
            f"{config.actor.num_envs} envs (explorer {config.actor.explorer}, episodes ended by "
            f"{config.episode.discriminator}){', evaluator' if plan.evaluator else ''} (config: {plan.source})",
            f"  config       {plan.config_path}",
            f"  logs         {plan.log_dir}/ ({logs})",
            f"  checkpoints  {plan.checkpoint_dir}",
        ]
        if plan.record:
            lines.append(f"  tensorboard  tensorboard --logdir {plan.tb_dir}")
        lines.append(f"  metrics      tandem metrics --connect {plan.endpoint} --run {plan.run}")
        lines.append(f"  more actors  tandem actor --connect {plan.endpoint} --config {plan.config_path} --envs K"
                     + ("" if not plan.listen.startswith("tcp/127.") else "  (listen on tcp/0.0.0.0 for other hosts)"))
        lines.append(f"  stop         Ctrl-C, or kill -TERM {self.pid}"
                     + (f"; stops by itself after {plan.duration:g} s" if plan.duration else ""))
        for line in lines:
            self.say(line)

    def run(self) -> int:
        previous = self.install_signal_handlers()
        self.subreaper = become_subreaper()
        try:
            write_config(self.plan)
            self.banner()
            if self.start_all():
                self.say(f"all {len(self.children)} services started")
                self.start_progress()
                self.watch()
            if self.stop_reason:
                self.say(f"stopping ({self.stop_reason})")
        except Exception as error:  # noqa: BLE001 - never leave children behind
            self.shout(f"launcher failed: {type(error).__name__}: {error}")
            self.exit_code = 1
        finally:
            self.stop_progress()  # its session closes while the router still answers
            self.stop_all()
            for sig, handler in previous.items():
                with contextlib.suppress(ValueError, OSError):
                    signal.signal(sig, handler)
        return self.exit_code


# --------------------------------------------------------------------------------------------
# Command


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
        return Launcher(plan).run()
    finally:
        root.removeHandler(handler)
        handler.close()


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="tandem train", description=__doc__.splitlines()[0])
    add_arguments(parser)
    return run(parser.parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
