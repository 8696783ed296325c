"""tandem's topology, declared once: every program `python -m common.cli NAME` runs, and for each
its module, its help, the role it logs in as and what that role may do on which key, how
`tandem train` runs it and the metrics record it publishes.

A new service is its module (`services/<name>/main.py`, with `add_arguments(parser)` and
`run(args) -> int`) plus one `Service(...)` in `TOPOLOGY` below; nothing else lists it. What
reads the declaration:

- `common.cli`: the commands it hands to a module (`tandem NAME`, imported only when invoked)
  and their line of `tandem --help`;
- `common.transport.security.access_control`: the router's access rules, one policy per role,
  from `EVERYONE`, `OWN` and each role's grants; `common.transport.certs` writes a password per
  role and `common.transport.session.open_client` logs in as `OBSERVER` when given no role;
- `deploy.plan.build_specs`: the children of `tandem train`, in start order, with their argv,
  instance ids and ready texts; `deploy.supervisor`: which of them it waits for, which are
  essential and in which tier each is stopped;
- tests/common/test_topology.py: that every module imports and has what the CLI calls, that
  every declared metrics record exists (`common.transport.metrics_schema.RECORDS`) and that every
  key of `common.transport.keys.Keys` a service uses is granted to a role.

Why a module of its own on the bottom floor: the CLI reads it before it knows what a command
needs, and the launcher and the router read it and never need torch or PyBullet; so, like
common/registry.py, the declarations are plain data that name modules by string and import
nothing.

Keys are written relative to ``tandem/<run>/``, in zenoh's key expression syntax ('*' one
chunk, '**' any number of them), as `common.transport.keys.Keys` spells them.
"""

from __future__ import annotations

from dataclasses import dataclass

# What a grant allows; access_control turns each into zenoh's ACL messages.
VERBS = (
    "put",  # put samples on the key
    "publish",  # put and delete: a publisher's whole say over its own key
    "subscribe",  # declare a subscriber
    "serve",  # declare a queryable and reply to its queries
    "query",  # send queries (get)
    "token",  # hold a liveliness token
    "watch",  # subscribe to liveliness and query it
)
# How many of a service `tandem train` starts: one, or one per actor slot (`--actors`), each
# with an id of its own that a restart renews.
INSTANCES = ("one", "per-actor")
# When `tandem train` starts it: always; unless --no-record; when the evaluator is enabled; when
# the config trains the weights kind the service trains (`Service.trains`).
WHEN = ("always", "record", "evaluator", "trained")
# The values a launch argv may name: the run's router endpoint and name, the TensorBoard folder,
# the launch's wall-clock time (repr) and the instance id.
ARGV_FIELDS = ("listen", "run", "tb_dir", "started", "id")

OBSERVER = "observer"  # the role of those that only read: tandem metrics, tandem record, the progress line
# The order the router's rules have listed the roles in since access control was written, kept so
# that the rules stay byte for byte those users' routers run (tests/common/transport/
# access_control_frozen.json). A role not named here follows them, in the order of TOPOLOGY.
_FIRST_ROLES = ("learner-explorer", "learner-discriminator", "buffer", "actor", "evaluator", OBSERVER)


@dataclass(frozen=True)
class Grant:
    """What a role may do (`verb`) on which keys (relative to ``tandem/<run>/``).

    A service's grant is named without its role: the router's rule is "<role>-<name>". The names
    of EVERYONE's and OWN's grants are their rules' ids.
    """

    name: str
    verb: str
    keys: tuple[str, ...]

    def __post_init__(self) -> None:
        if self.verb not in VERBS:
            raise ValueError(f"grant {self.name!r}: verb {self.verb!r} is not one of {VERBS}")


# What every logged-in role may do: read what is shared (metrics, weights notices, control), watch
# liveliness and ask the weights-version queryables (a version, confirmed by the session serving
# it, never weights: common.transport.versions).
EVERYONE = (
    Grant("read-shared", "subscribe", ("metrics/**", "weights/*/notice", "control/**")),
    Grant("watch-alive", "watch", ("alive/**",)),
    Grant("ask-versions", "query", ("weights/*/version",)),
)
# What every role may do under its own name, "{role}" in the name and keys: publish its metrics
# and hold its liveliness token (services.base.Service does both as metrics/<service>/<id> and
# alive/<service>/<id>, which is why a service that publishes logs in as a role of its own name).
OWN = (
    Grant("own-{role}", "publish", ("metrics/{role}/*",)),
    Grant("alive-{role}", "token", ("alive/{role}/*",)),
)


@dataclass(frozen=True)
class Launch:
    """How `tandem train` runs a service (deploy.plan.build_specs, deploy.supervisor.Launcher)."""

    start: int  # its place in the start order; later ones need the earlier ones up
    stop_share: float  # stopped by this share of the grace period; equal shares stop as one tier
    instances: str = "one"
    when: str = "always"
    # After `--config <run>/config.toml`; each "{field}" of ARGV_FIELDS is filled in.
    argv: tuple[str, ...] = ("--id", "{id}")
    instance_id: str = "0"  # for "one"; a per-actor instance gets a fresh one per start
    essential: bool = False  # restarted like the rest, but a crash loop stops the run
    # The start of the line that says it is up, "{service}" and "{id}" filled in; the default is
    # what services.base.Service prints once set up.
    ready: str = "tandem {service} {id} ready"
    ready_timeout_s: float | None = None  # the start of the rest waits for it this long; None: no wait
    early_sigterm: bool = False  # told to stop with the first tier, awaited in its own

    def __post_init__(self) -> None:
        if self.instances not in INSTANCES:
            raise ValueError(f"launch instances {self.instances!r} is not one of {INSTANCES}")
        if self.when not in WHEN:
            raise ValueError(f"launch when {self.when!r} is not one of {WHEN}")
        for arg in self.argv:
            try:
                arg.format(**{name: "" for name in ARGV_FIELDS})
            except (KeyError, IndexError) as error:
                raise ValueError(f"launch argv {arg!r} names {error}, not one of {ARGV_FIELDS}") from None


@dataclass(frozen=True)
class Service:
    """A program that `python -m common.cli NAME` runs: `module` has add_arguments(parser) and
    run(args) -> int."""

    name: str
    module: str
    help: str  # its line in `tandem --help` and its own --help's description
    role: str | None = None  # the user it logs in as under access control; None: it sends no login
    grants: tuple[Grant, ...] = ()  # what its role may do beyond EVERYONE and OWN
    trains: str | None = None  # the weights kind it trains (a learner), for Launch.when == "trained"
    launch: Launch | None = None  # None: `tandem train` does not start it
    metrics_record: str | None = None  # its record in common.transport.metrics_schema.RECORDS

    def __post_init__(self) -> None:
        if self.grants and self.role is None:
            raise ValueError(f"service {self.name!r} has grants but no role to hold them")
        if self.role not in (None, OBSERVER, self.name):
            raise ValueError(f"service {self.name!r} logs in as {self.role!r}: a service that publishes "
                             f"logs in as its own name (OWN), one that only reads as {OBSERVER!r}")
        if self.launch is not None and self.launch.when == "trained" and self.trains is None:
            raise ValueError(f"service {self.name!r} starts when its kind is trained but trains none")


@dataclass(frozen=True)
class Topology:
    """The services, in the order `tandem --help` lists them."""

    services: tuple[Service, ...]

    def __post_init__(self) -> None:
        names = [s.name for s in self.services]
        doubles = sorted({n for n in names if names.count(n) > 1})
        if doubles:
            raise ValueError(f"services declared twice: {doubles}")
        starts = [s.launch.start for s in self.launched()]
        if len(set(starts)) != len(starts):
            raise ValueError(f"two launched services share a start position: {sorted(starts)}")

    def service(self, name: str) -> Service:
        for entry in self.services:
            if entry.name == name:
                return entry
        raise KeyError(name)

    def names(self) -> tuple[str, ...]:
        return tuple(s.name for s in self.services)

    def roles(self) -> tuple[str, ...]:
        """The users access control knows, in the order of the router's rules."""
        declared = list(dict.fromkeys(s.role for s in self.services if s.role is not None))
        first = [role for role in _FIRST_ROLES if role in declared]
        return (*first, *(role for role in declared if role not in first))

    def grants(self, role: str) -> tuple[Grant, ...]:
        """The grants of `role` beyond EVERYONE and OWN, from every service that holds it."""
        return tuple(grant for s in self.services if s.role == role for grant in s.grants)

    def launched(self) -> tuple[Service, ...]:
        """The services `tandem train` may start, in start order."""
        return tuple(sorted((s for s in self.services if s.launch is not None), key=lambda s: s.launch.start))


def _learner_grants(kind: str, pulls: str, peer: str) -> tuple[Grant, ...]:
    """The two learners' grants differ only in their weights kind, the buffer queryable they pull
    and the other learner (`peer`, its weights kind) whose phase announcements they follow."""
    return (
        Grant("notice", "put", (f"weights/{kind}/notice", "control/**")),
        Grant("serve", "serve", (f"weights/{kind}/serve", f"weights/{kind}/version")),
        Grant("pull", "query", (f"buffer/{pulls}",)),
        # the token that names the live source of this kind's weights (common.transport.versions)
        Grant("source", "token", (f"alive/weights-{kind}/*",)),
        # The alternating schedule: a phase counts only as its announcer's own reply to a query
        # (common.transport.schedule, "Trust"), so each learner serves what it announces and asks
        # the other learner for what that one announces.
        Grant("announce", "serve", (f"control/phase/announcer/{kind}",)),
        Grant("follow", "query", (f"control/phase/announcer/{peer}",)),
    )


# Stop shares (deploy.supervisor.stop_all): actors and the evaluator go first and lose nothing that
# matters (the evaluator drops an unfinished evaluation); the learners get the most, they write
# their final checkpoints; the buffer saves its store; the recorder and the router go last.
TOPOLOGY = Topology((
    Service("router", "services.router.main", "a Zenoh router session (no external binary)",
            launch=Launch(start=0, stop_share=0.96, instance_id="router", essential=True,
                          argv=("--listen", "{listen}", "--run", "{run}", "--id", "{id}"),
                          ready="tandem router ready", ready_timeout_s=30.0),
            metrics_record="router"),
    Service("actor", "services.actor.main", "K PyBullet envs; publishes grids, PPO segments and metrics",
            role="actor",
            grants=(Grant("data", "put", ("data/grids", "data/segments")),
                    Grant("weights", "query", ("weights/*/serve",))),
            launch=Launch(start=5, stop_share=0.25, instances="per-actor"),
            metrics_record="actor"),
    Service("buffer", "services.buffer.main", "stores labelled grids and PPO segments, serves samples",
            role="buffer",
            grants=(Grant("ingest", "subscribe", ("data/grids", "data/segments")),
                    Grant("serve", "serve", ("buffer/sample", "buffer/segments"))),
            # awaited: the learners, started after it, query it, and before it is ready it loads
            # its last snapshot and replays the journal after it
            launch=Launch(start=2, stop_share=0.86, essential=True, ready_timeout_s=90.0),
            metrics_record="buffer"),
    Service("learner-explorer", "services.learner_explorer.main", "PPO learner; publishes explorer weights",
            role="learner-explorer", grants=_learner_grants("explorer", pulls="segments", peer="discriminator"),
            trains="explorer",
            launch=Launch(start=4, stop_share=0.75, when="trained", essential=True),
            metrics_record="learner-explorer"),
    Service("learner-discriminator", "services.learner_discriminator.main",
            "CNN learner; publishes discriminator weights",
            role="learner-discriminator", grants=_learner_grants("discriminator", pulls="sample", peer="explorer"),
            trains="discriminator",
            launch=Launch(start=3, stop_share=0.75, when="trained", essential=True),
            metrics_record="learner-discriminator"),
    Service("metrics", "services.metrics.main", "live table of every service's metrics", role=OBSERVER),
    Service("record", "services.metrics.record", "write the metrics stream to TensorBoard event files",
            role=OBSERVER,
            # Told to stop first: its exit is the slowest of the light services (it closes its
            # TensorBoard writer, then an interpreter that loaded torch), and what it would record
            # during the others' shutdown does not matter.
            launch=Launch(start=1, stop_share=0.91, when="record", argv=("--logdir", "{tb_dir}"),
                          instance_id="record", ready="tandem record ready", early_sigterm=True)),
    Service("evaluator", "services.evaluator.main", "greedy trials of the newest weights, every so often, as metrics",
            role="evaluator", grants=(Grant("weights", "query", ("weights/*/serve",)),),
            # its elapsed_s counts from the launch
            launch=Launch(start=6, stop_share=0.25, when="evaluator", argv=("--id", "{id}", "--started", "{started}")),
            metrics_record="evaluator"),
    Service("train", "deploy.launch", "start router, buffer, both learners and N actors on this machine"),
    Service("soak", "deploy.soak",
            "run a smoke deployment for N minutes, recording RSS, sequence gaps and restarts"),
    Service("load", "deploy.load",
            "synthetic actors at full speed into one real buffer: grids/s, drops, RSS, sample latency"),
    # No role: `tandem robot` sends no login, and no role is granted the driver keys
    # (robot/<driver>/...), so it needs a router without access control (docs/robot.md).
    Service("robot", "services.robot.main",
            "a trained pair on a finger through a driver over Zenoh (run), or the simulated finger (serve-sim)"),
))
