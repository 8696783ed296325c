"""The names of tandem's explorers, discriminators and network architectures, and what builds each.

A new explorer, discriminator or architecture is what builds it plus one declaration below, which
names it by entry point, "module:attribute", as gymnasium's `register(id=..., entry_point=...)`
names an env. Every place that takes such a name from a user reads it here: `tandem eval
--explorer/--discriminator` (their help and their checks), config validation (`actor.explorer`,
`actor.guest_explorers`, `ppo.teacher`, `episode.discriminator`, `network.*_arch`) and the
`fixed-<explorer>` presets.

Why a module of its own on the bottom floor: common.config must know these names and must stay cheap
to import (the launcher and the router load it, and never need torch or PyBullet), so the
declarations are plain data that import nothing. What builds them needs torch and stays in its
room: an explorer is an `Explorer` subclass, a discriminator a builder function in
`common.agents.discriminators`, an architecture a body builder in `common.nets.networks`.
`Declarations.builder` imports it the first time it is asked for, in whichever process asks, and
keeps it. tests/common/test_registry.py checks that every declared entry point resolves.

A new explorer, for example, is its class (a scripted rule: in common/agents/scripted_explorers.py,
an `Explorer` subclass with `name = "spiral"`: the actors tell explorers apart by it, and
make_explorer checks it), plus
`EXPLORERS.declare(ExplorerEntry("spiral", builds="common.agents.scripted_explorers:SpiralExplorer"))`
here; nothing else lists it. Being fixed (not `learned`), it also gets a `fixed-spiral` preset, and
tests/common/config/test_presets.py then asks for that preset's file, deploy/configs/fixed-spiral.toml,
which `tandem config --write-presets deploy/configs` writes (it is generated, not written by hand).

The declarations are made when this module is imported, so every process, spawned evaluation
workers included, sees the same ones; presets are built from them when common.config.presets is imported.
"""

from __future__ import annotations

import importlib
import re
from dataclasses import dataclass, field
from typing import Any, Callable, Generic, Iterator, TypeVar

# "module:attribute", the attribute dotted when it lies inside a class
_ENTRY_POINT = re.compile(r"[A-Za-z_]\w*(\.[A-Za-z_]\w*)*:[A-Za-z_]\w*(\.[A-Za-z_]\w*)*")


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
    # "module:Class": the Explorer subclass, whose `name` is this one (make_explorer checks).
    builds: str = field(kw_only=True)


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
    # "module:function": object_set and, as keywords, checkpoint, world, device and options ->
    # the discriminator (make_discriminator calls it so; each takes those it needs).
    builds: str = field(kw_only=True)


@dataclass(frozen=True)
class ArchitectureEntry:
    """A network architecture, by the name `network.explorer_arch` and `.discriminator_arch` take;
    common/nets/networks.py describes each."""

    name: str
    kinds: tuple[str, ...] = ("discriminator", "explorer")  # the networks it can be
    # Holds one contact template per object, which discriminator.start = "geometry" can start
    # from the known polygons (common.training.geometric_prior).
    object_templates: bool = False
    # "module:function": (kind, num_classes; None for an explorer) -> common.nets.networks.Body,
    # for each of `kinds`.
    builds: str = field(kw_only=True)


Entry = TypeVar("Entry", ExplorerEntry, DiscriminatorEntry, ArchitectureEntry)


class Declarations(Generic[Entry]):
    """Declared entries of one kind, in the order declared (the order users see them in), and
    what builds each, once it has been imported."""

    def __init__(self, kind: str):
        self.kind = kind
        self._entries: dict[str, Entry] = {}
        self._built: dict[str, Any] = {}

    def declare(self, entry: Entry) -> Entry:
        taken = {name for known in self._entries.values() for name in (known.name, *getattr(known, "aliases", ()))}
        for name in (entry.name, *getattr(entry, "aliases", ())):
            if name in taken:
                raise ValueError(f"{self.kind} name {name!r} is declared twice")
            if name != _normalised(name):
                raise ValueError(f"{self.kind} name {name!r} must be lower case with '-' between words")
        # The form is checked at import, so that a malformed one stops every process at once;
        # whether it resolves shows when it is first built (tests/common/test_registry.py builds each).
        if not isinstance(entry.builds, str) or not _ENTRY_POINT.fullmatch(entry.builds):
            raise ValueError(f"{self.kind} {entry.name!r}: builds={entry.builds!r} must name what builds it "
                             "as 'module:attribute', e.g. 'common.agents.scripted_explorers:RandomExplorer'")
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

    def builder(self, name: str) -> Any:
        """What builds the declared `name`: its entry point, imported on the first call and kept.
        ValueError for an unknown name; ImportError, naming the entry point, for one that does not
        resolve."""
        entry = self.entry(name)
        if name not in self._built:
            self._built[name] = _resolve(entry.builds, f"{self.kind} {name!r}")
        return self._built[name]


def _resolve(entry_point: str, what: str) -> Any:
    module_name, _, attribute = entry_point.partition(":")
    where = f"{what} is built by {entry_point!r} (common/registry.py), but"
    try:
        target = importlib.import_module(module_name)
    except ImportError as error:
        raise ImportError(f"{where} importing {module_name} failed: {error}", name=module_name) from error
    for part in attribute.split("."):
        try:
            target = getattr(target, part)
        except AttributeError:
            raise ImportError(f"{where} {module_name} has no {attribute!r}", name=module_name) from None
    return target


def _normalised(name: str) -> str:
    return str(name).strip().lower().replace("_", "-")


EXPLORERS: Declarations[ExplorerEntry] = Declarations("explorer")
EXPLORERS.declare(ExplorerEntry("random", aliases=("random-walk",),
                                builds="common.agents.scripted_explorers:RandomExplorer"))
EXPLORERS.declare(ExplorerEntry("not-go-back", builds="common.agents.scripted_explorers:NotGoBackExplorer"))
EXPLORERS.declare(ExplorerEntry("info-gain", aliases=("info",),
                                builds="common.agents.info_gain_explorer:InfoGainExplorer"))
EXPLORERS.declare(ExplorerEntry("edge", aliases=("edge-follower",), teaches=True,
                                builds="common.agents.scripted_explorers:EdgeFollowerExplorer"))
EXPLORERS.declare(ExplorerEntry("ppo", aliases=("tandem",), learned=True,
                                builds="common.agents.ppo_explorer:PPOExplorer"))

DISCRIMINATORS: Declarations[DiscriminatorEntry] = Declarations("discriminator")
DISCRIMINATORS.declare(DiscriminatorEntry("cnn", needs_checkpoint=True,
                                          builds="common.agents.discriminators:build_cnn"))
DISCRIMINATORS.declare(DiscriminatorEntry("icp", ends_training_episodes=True,
                                          builds="common.agents.discriminators:build_icp"))
DISCRIMINATORS.declare(DiscriminatorEntry("bayes", builds="common.agents.discriminators:build_bayes"))

ARCHITECTURES: Declarations[ArchitectureEntry] = Declarations("network architecture")
ARCHITECTURES.declare(ArchitectureEntry("paper", builds="common.nets.networks:paper_body"))
ARCHITECTURES.declare(ArchitectureEntry("small", builds="common.nets.networks:small_body"))
ARCHITECTURES.declare(ArchitectureEntry("tiny", builds="common.nets.networks:tiny_body"))
ARCHITECTURES.declare(ArchitectureEntry("ego", kinds=("explorer",), builds="common.nets.networks:ego_body"))
ARCHITECTURES.declare(ArchitectureEntry("window", kinds=("explorer",), builds="common.nets.networks:window_body"))
ARCHITECTURES.declare(ArchitectureEntry("sparse", kinds=("discriminator",), builds="common.nets.networks:sparse_body"))
ARCHITECTURES.declare(ArchitectureEntry("posemix", kinds=("discriminator",), object_templates=True,
                                        builds="common.nets.networks:posemix_body"))
ARCHITECTURES.declare(ArchitectureEntry("posemix-shifts", kinds=("discriminator",), object_templates=True,
                                        builds="common.nets.networks:posemix_shifts_body"))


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
