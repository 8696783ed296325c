"""What `tandem train` runs, decided before any process starts: the resolved config and its paths
(`Plan`, from the command's arguments), and every service's command line in start order
(`ChildSpec`, `build_specs`). Nothing here starts, watches or stops a process: that is
`deploy.supervisor`'s.
"""

from __future__ import annotations

import argparse
import os
import secrets
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

from common.config.build import build_config, missing_fields, to_toml
from common.config.modes import trained_kinds
from common.config.schema import ConfigError, TandemConfig
from common.files import write_atomically

CONFIG_NAME = "config.toml"

ROUTER, RECORD, BUFFER = "router", "record", "buffer"
LEARNER_DISCRIMINATOR, LEARNER_EXPLORER, ACTOR = "learner-discriminator", "learner-explorer", "actor"
EVALUATOR = "evaluator"
# Restarted like actors, but a crash loop is fatal: the run cannot train without them.
ESSENTIAL_SERVICES = (ROUTER, BUFFER, LEARNER_DISCRIMINATOR, LEARNER_EXPLORER)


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
