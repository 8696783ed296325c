"""The names of tandem's explorers, discriminators and network architectures, each declared once.

A new explorer, discriminator or architecture is what builds it plus one declaration below. Every
place that takes such a name from a user reads it here: `tandem eval --explorer/--discriminator`
(their help and their checks), config validation (`actor.explorer`, `actor.guest_explorers`,
`ppo.teacher`, `episode.discriminator`, `network.*_arch`) and the `fixed-<explorer>` presets.

Why a module of its own on the bottom floor: common.config must know these names and must stay cheap
to import (the launcher and the router load it, and never need torch or PyBullet), so the
declarations are plain data that import nothing. What builds them needs torch and stays in its
room, which registers it here against its declaration: the explorer classes
(`common.agents.explorers` imports each), the discriminator builders (`common.agents.discriminators`) and the
network bodies (`common.nets.networks`). Registering a name that is not declared is an error, and
tests/common/test_registry.py checks that every declared name has what builds it.

A new explorer, for example, is its class (a scripted rule: in common/agents/scripted_explorers.py),
decorated `@registered` with `name = "spiral"` and listed in `common.agents.explorers`'
`EXPLORER_CLASSES`, plus `EXPLORERS.declare(ExplorerEntry("spiral"))` here. Being fixed (not
`learned`), it also gets a `fixed-spiral` preset, whose file deploy/configs/fixed-spiral.toml
tests/common/config/test_presets.py then asks for (`tandem config --preset fixed-spiral` prints it).

The declarations are made when this module is imported, so every process, spawned evaluation
workers included, sees the same ones; presets are built from them when common.config.presets is imported.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Callable, Generic, Iterator, TypeVar


@dataclass(frozen=True)
class ExplorerEntry:
    """An explorer, by the name `tandem eval --explorer` and `actor.explorer` take."""

    name: str
    # Other names make_explorer takes for it (the paper's: 'random-walk', 'edge-follower', ...);
    # the CLI and the config take the name itself only.
    aliases: tuple[str, ...] = ()
    # A policy network loaded from a checkpoint and trained by the explorer learner. The others
    # are fixed rules: they drive actor episodes (`fixed-<name>` presets) and guest envs with no
    # learner.
    learned: bool = False
    # Can kickstart a policy (`ppo.teacher`): deterministic (one move to imitate, not a sample of
    # a distribution), cheap, and able to follow moves that someone else made.
    teaches: bool = False


@dataclass(frozen=True)
class DiscriminatorEntry:
    """A discriminator, by the name `tandem eval --discriminator` takes."""

    name: str
    # Its weights come from a checkpoint (`--discriminator-checkpoint`): the discriminator
    # learner's network, which `episode.discriminator = "learned"` trains.
    needs_checkpoint: bool = False
    # May end the actors' training episodes in place of the learned one
    # (`episode.discriminator = NAME`, the paper's PPO-ICP): it needs no weights and judges a grid
    # in milliseconds.
    ends_training_episodes: bool = False


@dataclass(frozen=True)
class ArchitectureEntry:
    """A network architecture, by the name `network.explorer_arch` and `.discriminator_arch` take;
    common/nets/networks.py describes each."""

    name: str
    kinds: tuple[str, ...] = ("discriminator", "explorer")  # the networks it can be
    # Holds one contact template per object, which discriminator.start = "geometry" can start
    # from the known polygons (common.training.geometric_prior).
    object_templates: bool = False


Entry = TypeVar("Entry", ExplorerEntry, DiscriminatorEntry, ArchitectureEntry)


class Declarations(Generic[Entry]):
    """Declared entries of one kind, in the order declared (the order users see them in), and
    what builds each, registered by the room that holds it."""

    def __init__(self, kind: str):
        self.kind = kind
        self._entries: dict[str, Entry] = {}
        self._builders: dict[str, Any] = {}

    def declare(self, entry: Entry) -> Entry:
        taken = {name for known in self._entries.values() for name in (known.name, *getattr(known, "aliases", ()))}
        for name in (entry.name, *getattr(entry, "aliases", ())):
            if name in taken:
                raise ValueError(f"{self.kind} name {name!r} is declared twice")
            if name != _normalised(name):
                raise ValueError(f"{self.kind} name {name!r} must be lower case with '-' between words")
        self._entries[entry.name] = entry
        return entry

    def names(self, where: Callable[[Entry], bool] | None = None) -> tuple[str, ...]:
        """The declared names, in order; only those whose entry `where` holds for, when given."""
        return tuple(name for name, entry in self._entries.items() if where is None or where(entry))

    def __contains__(self, name: object) -> bool:
        return name in self._entries

    def __iter__(self) -> Iterator[Entry]:
        return iter(tuple(self._entries.values()))

    def entry(self, name: str) -> Entry:
        """The declaration of `name`; a ValueError that lists the declared names for any other."""
        if name not in self._entries:
            raise ValueError(f"unknown {self.kind} {name!r}; choose one of {', '.join(self._entries)}")
        return self._entries[name]

    def register(self, name: str, builder: Any) -> Any:
        """`builder` builds the declared `name`; returned, so that this serves as a decorator."""
        if name not in self._entries:
            raise ValueError(f"{self.kind} {name!r} is not declared in common/registry.py; declared: "
                             f"{', '.join(self._entries)}")
        if self._builders.get(name, builder) is not builder:
            raise ValueError(f"{self.kind} {name!r} already has a builder: {self._builders[name]!r}")
        self._builders[name] = builder
        return builder

    def builder(self, name: str) -> Any:
        """What builds the declared `name` (ValueError for an unknown name)."""
        self.entry(name)
        if name not in self._builders:
            raise LookupError(f"{self.kind} {name!r} is declared in common/registry.py, but nothing that "
                              "builds it has registered (is its module imported?)")
        return self._builders[name]

    def unbuilt(self) -> tuple[str, ...]:
        """Declared names that nothing has registered to build (none, once their rooms are imported)."""
        return tuple(name for name in self._entries if name not in self._builders)


def _normalised(name: str) -> str:
    return str(name).strip().lower().replace("_", "-")


EXPLORERS: Declarations[ExplorerEntry] = Declarations("explorer")
EXPLORERS.declare(ExplorerEntry("random", aliases=("random-walk",)))
EXPLORERS.declare(ExplorerEntry("not-go-back"))
EXPLORERS.declare(ExplorerEntry("info-gain", aliases=("info",)))
EXPLORERS.declare(ExplorerEntry("edge", aliases=("edge-follower",), teaches=True))
EXPLORERS.declare(ExplorerEntry("ppo", aliases=("tandem",), learned=True))

DISCRIMINATORS: Declarations[DiscriminatorEntry] = Declarations("discriminator")
DISCRIMINATORS.declare(DiscriminatorEntry("cnn", needs_checkpoint=True))
DISCRIMINATORS.declare(DiscriminatorEntry("icp", ends_training_episodes=True))
DISCRIMINATORS.declare(DiscriminatorEntry("bayes"))

ARCHITECTURES: Declarations[ArchitectureEntry] = Declarations("network architecture")
ARCHITECTURES.declare(ArchitectureEntry("paper"))
ARCHITECTURES.declare(ArchitectureEntry("small"))
ARCHITECTURES.declare(ArchitectureEntry("tiny"))
ARCHITECTURES.declare(ArchitectureEntry("ego", kinds=("explorer",)))
ARCHITECTURES.declare(ArchitectureEntry("window", kinds=("explorer",)))
ARCHITECTURES.declare(ArchitectureEntry("sparse", kinds=("discriminator",)))
ARCHITECTURES.declare(ArchitectureEntry("posemix", kinds=("discriminator",), object_templates=True))
ARCHITECTURES.declare(ArchitectureEntry("posemix-shifts", kinds=("discriminator",), object_templates=True))


def canonical_explorer_name(name: str) -> str:
    """The declared explorer that `name` or one of its aliases names, any case, '_' for '-'."""
    key = _normalised(name)
    for entry in EXPLORERS:
        if key == entry.name or key in entry.aliases:
            return entry.name
    raise ValueError(f"unknown explorer {name!r}; choose one of {', '.join(EXPLORERS.names())}")


def fixed_explorers() -> tuple[str, ...]:
    """The explorers that need no learner: `actor.explorer` and `actor.guest_explorers` values."""
    return EXPLORERS.names(lambda entry: not entry.learned)


def learned_explorers() -> tuple[str, ...]:
    """The explorers that are a trained policy (ppo): they need a checkpoint to be evaluated."""
    return EXPLORERS.names(lambda entry: entry.learned)


def teachers() -> tuple[str, ...]:
    """The `ppo.teacher` values (besides '', no teacher)."""
    return EXPLORERS.names(lambda entry: entry.teaches)


def training_episode_judges() -> tuple[str, ...]:
    """Discriminators that may end training episodes instead of the learned one (`episode.discriminator`)."""
    return DISCRIMINATORS.names(lambda entry: entry.ends_training_episodes)


def architectures_of(kind: str) -> tuple[str, ...]:
    """The architectures a network of `kind` ('explorer' or 'discriminator') can have, in order."""
    return ARCHITECTURES.names(lambda entry: kind in entry.kinds)


def template_architectures() -> tuple[str, ...]:
    """The discriminator architectures whose templates can start from geometry."""
    return ARCHITECTURES.names(lambda entry: entry.object_templates)


def spoken_list(names: tuple[str, ...] | list[str]) -> str:
    """('cnn', 'icp', 'bayes') -> 'cnn, icp or bayes': names as a help text lists them."""
    names = list(names)
    return names[0] if len(names) == 1 else f"{', '.join(names[:-1])} or {names[-1]}"
