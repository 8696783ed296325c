"""What `tandem train` runs, decided before any process starts: the resolved config and its paths
(`Plan`, from the command's arguments), and every service's command line in start order
(`ChildSpec`, `build_specs`, from the launch of each service in common/topology.py). Nothing here
starts, watches or stops a process: that is `deploy.supervisor`'s.
"""

from __future__ import annotations

import argparse
import os
import secrets
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

from common.config.build import FIELDS_ADDED_LATER, build_config, missing_fields, to_toml
from common.config.modes import trained_kinds
from common.config.schema import ConfigError, TandemConfig
from common.files import write_atomically
from common.topology import TOPOLOGY, Service, Topology

CONFIG_NAME = "config.toml"

# The services the supervisor treats apart: without the router nothing else can run, and the
# banner names the actors' logs by pattern.
ROUTER, ACTOR = "router", "actor"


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
        newer = _check_saved_config(Path(toml_path))
        if newer:
            source += f"; {', '.join(newer)} at the default{'s' if len(newer) > 1 else ''}: added to tandem since"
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


def _check_saved_config(path: Path) -> list[str]:
    """A saved config.toml holds every field (`write_config`); one that lacks some was cut short,
    and read as it is would run with defaults where the run had its own values. It holds the
    run's settings, not its state: refused with a clear error, never guessed at; the checkpoints
    are untouched, and the same command with the run's --preset or --config rewrites the file.
    Fields added to tandem since the file was written (`FIELDS_ADDED_LATER`) are not damage:
    they take their defaults, and are returned so that the caller can say so."""
    import tomllib

    with open(path, "rb") as handle:
        missing = missing_fields(tomllib.load(handle))
    newer = [name for name in missing if name in FIELDS_ADDED_LATER]
    damaged = [name for name in missing if name not in FIELDS_ADDED_LATER]
    if damaged:
        more = f" and {len(damaged) - 5} more" if len(damaged) > 5 else ""
        raise ConfigError(f"{path} lacks {', '.join(damaged[:5])}{more}: it is damaged (cut short?). Run again with "
                          f"the run's --preset or --config (and --set) to rewrite it; its checkpoints are kept")
    return newer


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
    # Restarted when it dies, but the run stops when it keeps dying: it cannot train without it.
    essential: bool = False


def actor_id(slot: int) -> str:
    """A fresh id per actor process: episode ids and sequence numbers derive from it."""
    return f"a{slot}-{secrets.token_hex(2)}"


def service_argv(service: str, config_path: Path, *extra: str) -> list[str]:
    return [sys.executable, "-m", "common.cli", service, "--config", str(config_path), *extra]


def child_spec(plan: Plan, service: Service, slot: int = 0) -> ChildSpec:
    """The ChildSpec of `service`'s launch; a per-actor one is slot `slot`, under a fresh id."""
    launch = service.launch
    per_actor = launch.instances == "per-actor"
    instance_id = actor_id(slot) if per_actor else launch.instance_id
    values = {"listen": plan.listen, "run": plan.run, "tb_dir": str(plan.tb_dir), "started": repr(plan.started),
              "id": instance_id}
    argv = service_argv(service.name, plan.config_path, *(arg.format(**values) for arg in launch.argv))
    return ChildSpec(f"{service.name}-{slot}" if per_actor else service.name, service.name, argv, instance_id,
                     slot=slot if per_actor else 0, essential=launch.essential,
                     ready_text=launch.ready.format(service=service.name, id=instance_id))


def restart_spec(plan: Plan, spec: ChildSpec, topology: Topology = TOPOLOGY) -> ChildSpec:
    """What a dead child restarts as: itself, but a per-actor instance under a fresh id."""
    service = topology.service(spec.service)
    return child_spec(plan, service, spec.slot) if service.launch.instances == "per-actor" else spec


def learner_services(config: TandemConfig, topology: Topology = TOPOLOGY) -> list[str]:
    """The learners this config trains with: both for co-training; the discriminator's alone
    with a fixed explorer (actor.explorer); the explorer's alone for PPO-ICP and All-in-one."""
    kinds = trained_kinds(config)
    return [s.name for s in topology.launched() if s.launch.when == "trained" and s.trains in kinds]


LEARNER_OF_KIND = {s.trains: s.name for s in TOPOLOGY.launched() if s.launch.when == "trained"}


# Whether a run starts a service, for each Launch.when of common.topology.WHEN.
STARTS = {
    "always": lambda plan, service: True,
    "record": lambda plan, service: plan.record,
    "evaluator": lambda plan, service: plan.evaluator,
    "trained": lambda plan, service: service.trains in trained_kinds(plan.config),
}


def build_specs(plan: Plan, topology: Topology = TOPOLOGY) -> list[ChildSpec]:
    """Every child in start order (router, recorder, buffer, learners, actors, evaluator)."""
    specs = []
    for service in topology.launched():
        if not STARTS[service.launch.when](plan, service):
            continue
        if service.launch.instances == "per-actor":
            specs.extend(child_spec(plan, service, slot) for slot in range(plan.actors))
        else:
            specs.append(child_spec(plan, service))
    return specs
