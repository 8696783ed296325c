"""common/registry.py: one declaration per explorer, discriminator and architecture, and what
builds each registered against it."""

from __future__ import annotations

import numpy as np
import pytest

from common import registry
from common.config.presets import PRESETS  # built on first import, from the declarations: before any test adds to them
from common.registry import (
    ARCHITECTURES,
    DISCRIMINATORS,
    EXPLORERS,
    ArchitectureEntry,
    Declarations,
    DiscriminatorEntry,
    ExplorerEntry,
    canonical_explorer_name,
)


@pytest.fixture
def scratch_explorers(monkeypatch):
    """EXPLORERS as declared, with whatever a test declares or registers undone after it."""
    monkeypatch.setattr(EXPLORERS, "_entries", dict(EXPLORERS._entries))
    monkeypatch.setattr(EXPLORERS, "_builders", dict(EXPLORERS._builders))
    return EXPLORERS


@pytest.fixture
def scratch_architectures(monkeypatch):
    """ARCHITECTURES as declared, with whatever a test declares or registers undone after it."""
    monkeypatch.setattr(ARCHITECTURES, "_entries", dict(ARCHITECTURES._entries))
    monkeypatch.setattr(ARCHITECTURES, "_builders", dict(ARCHITECTURES._builders))
    return ARCHITECTURES


@pytest.fixture
def scratch_discriminators(monkeypatch):
    """DISCRIMINATORS as declared, with whatever a test declares or registers undone after it."""
    monkeypatch.setattr(DISCRIMINATORS, "_entries", dict(DISCRIMINATORS._entries))
    monkeypatch.setattr(DISCRIMINATORS, "_builders", dict(DISCRIMINATORS._builders))
    return DISCRIMINATORS


def test_the_declared_names_are_what_users_have_always_typed():
    assert EXPLORERS.names() == ("random", "not-go-back", "info-gain", "edge", "ppo")
    assert registry.fixed_explorers() == ("random", "not-go-back", "info-gain", "edge")
    assert registry.learned_explorers() == ("ppo",)
    assert registry.teachers() == ("edge",)
    assert DISCRIMINATORS.names() == ("cnn", "icp", "bayes")
    assert DISCRIMINATORS.names(lambda entry: entry.needs_checkpoint) == ("cnn",)
    assert registry.training_episode_judges() == ("icp",)


@pytest.mark.parametrize("alias, name", [
    ("random", "random"), ("random-walk", "random"), ("Random_Walk", "random"), (" not-go-back ", "not-go-back"),
    ("info", "info-gain"), ("info-gain", "info-gain"), ("edge-follower", "edge"), ("tandem", "ppo"), ("PPO", "ppo"),
])
def test_aliases_name_their_explorer(alias, name):
    assert canonical_explorer_name(alias) == name


def test_an_unknown_explorer_lists_the_declared_ones():
    with pytest.raises(ValueError, match="unknown explorer 'greedy'; choose one of random, not-go-back, info-gain, "
                                         "edge, ppo$"):
        canonical_explorer_name("greedy")


def test_a_name_or_alias_is_declared_once():
    table = Declarations("explorer")
    table.declare(ExplorerEntry("edge", aliases=("edge-follower",)))
    for clash in (ExplorerEntry("edge"), ExplorerEntry("wall", aliases=("edge-follower",)),
                  ExplorerEntry("edge-follower")):
        with pytest.raises(ValueError, match="declared twice"):
            table.declare(clash)
    with pytest.raises(ValueError, match="lower case"):
        table.declare(ExplorerEntry("Wall_Follower"))


def test_only_a_declared_name_registers_and_once():
    table = Declarations("explorer")
    table.declare(ExplorerEntry("edge"))
    with pytest.raises(ValueError, match="'spiral' is not declared in common/registry.py"):
        table.register("spiral", object)
    assert table.unbuilt() == ("edge",)
    with pytest.raises(LookupError, match="nothing that builds it has registered"):
        table.builder("edge")
    table.register("edge", int)
    table.register("edge", int)  # the same builder again (a module imported twice) is no clash
    with pytest.raises(ValueError, match="already has a builder"):
        table.register("edge", float)
    assert table.builder("edge") is int and table.unbuilt() == ()


def test_every_declared_explorer_is_a_registered_class_of_that_name():
    from common.agents import explorers
    from common.agents.explorer_base import Explorer

    assert EXPLORERS.unbuilt() == ()
    for name in EXPLORERS.names():
        explorer_class = EXPLORERS.builder(name)
        assert issubclass(explorer_class, Explorer) and explorer_class.name == name
    assert explorers.EXPLORER_CLASSES == tuple(EXPLORERS.builder(name) for name in EXPLORERS.names())


def test_a_new_explorer_is_its_class_and_one_declaration(scratch_explorers):
    from common.agents.explorer_base import Explorer, registered
    from common.agents.explorers import make_explorer

    scratch_explorers.declare(ExplorerEntry("always-right", aliases=("right",)))

    @registered
    class AlwaysRight(Explorer):
        name = "always-right"

        def _act(self, grids, positions, indices):
            return np.ones(len(grids), dtype=np.int64)

    explorer = make_explorer("right", 2, seed=0)
    assert isinstance(explorer, AlwaysRight)
    grids = np.full((2, 1, 60, 60), 127, dtype=np.uint8)
    assert explorer.act(grids, np.array([[5, 5], [9, 9]])).tolist() == [1, 1]
    assert registry.fixed_explorers()[-1] == "always-right"


def _eval_help(capsys) -> str:
    from common.cli import main as cli_main

    with pytest.raises(SystemExit):
        cli_main(["eval", "--help"])
    return " ".join(capsys.readouterr().out.split())


def test_a_new_explorer_is_a_tandem_eval_choice(scratch_explorers, monkeypatch, capsys, tmp_path):
    import json

    from common.agents.explorer_base import Explorer, registered
    from common.cli import main as cli_main

    monkeypatch.setenv("COLUMNS", "1000")
    scratch_explorers.declare(ExplorerEntry("always-right"))

    @registered
    class AlwaysRight(Explorer):
        name = "always-right"

        def _act(self, grids, positions, indices):
            return np.ones(len(grids), dtype=np.int64)

    assert ("--explorer EXPLORER random, not-go-back, info-gain, edge, ppo, always-right or all-in-one (a policy"
            in _eval_help(capsys))
    path = tmp_path / "always-right.json"
    assert cli_main(["eval", "--explorer", "always-right", "--discriminator", "icp", "--trials", "1", "--workers",
                     "1", "--max-actions", "20", "--pictures-count", "0", "--json", str(path)]) == 0
    assert json.loads(path.read_text())["explorer"] == "always-right"
    capsys.readouterr()
    assert cli_main(["eval", "--explorer", "spiral"]) == 2
    assert ("unknown explorer 'spiral'; known: random, not-go-back, info-gain, edge, ppo, always-right, all-in-one"
            in capsys.readouterr().err)


def test_a_new_learned_explorer_needs_a_checkpoint_in_tandem_eval(scratch_explorers, monkeypatch, capsys):
    from common.cli import main as cli_main

    monkeypatch.setenv("COLUMNS", "1000")
    scratch_explorers.declare(ExplorerEntry("dqn", learned=True))
    assert "--explorer-checkpoint EXPLORER_CHECKPOINT explorer.pt for --explorer ppo, dqn or all-in-one" in _eval_help(
        capsys)
    assert cli_main(["eval", "--explorer", "dqn"]) == 2
    assert "--explorer dqn needs --explorer-checkpoint" in capsys.readouterr().err
    assert cli_main(["eval", "--explorer", "edge", "--stochastic"]) == 2
    assert "--stochastic applies to --explorer ppo, dqn or all-in-one" in capsys.readouterr().err


def test_a_new_discriminator_is_a_tandem_eval_choice(scratch_discriminators, monkeypatch, capsys):
    from common.cli import main as cli_main

    monkeypatch.setenv("COLUMNS", "1000")
    scratch_discriminators.declare(DiscriminatorEntry("oracle", needs_checkpoint=True))
    text = _eval_help(capsys)
    assert "--discriminator DISCRIMINATOR cnn, icp, bayes or oracle (default: icp)" in text
    assert "discriminator.pt for --discriminator cnn or oracle" in text
    assert cli_main(["eval", "--discriminator", "oracle"]) == 2
    assert "--discriminator oracle needs --discriminator-checkpoint" in capsys.readouterr().err


def test_a_new_fixed_explorer_is_a_config_value(scratch_explorers):
    from common.config.build import build_config
    from common.config.schema import ConfigError

    with pytest.raises(ConfigError, match="actor.explorer = 'always-right': must be one of"):
        build_config("fixed-edge", overrides=["actor.explorer=always-right"])
    scratch_explorers.declare(ExplorerEntry("always-right"))
    config = build_config("fixed-edge", overrides=["actor.explorer=always-right", "actor.guest_envs=2",
                                                   "actor.guest_explorers=edge,always-right"])
    assert config.actor.explorer == "always-right" and config.actor.guest_explorers == ("edge", "always-right")
    with pytest.raises(ConfigError, match="ppo.teacher = 'always-right': must be '' or one of 'edge'"):
        build_config("kickstart", overrides=["ppo.teacher=always-right"])


def test_every_fixed_explorer_has_its_preset():
    from common.config.build import build_config

    for name in registry.fixed_explorers():
        assert build_config(f"fixed-{name}").actor.explorer == name
    assert [preset for preset in PRESETS if preset.startswith("fixed-")] == [
        f"fixed-{name}" for name in registry.fixed_explorers()]


def test_a_discriminator_that_judges_training_episodes_is_an_episode_discriminator(scratch_discriminators):
    from common.config.build import build_config
    from common.config.modes import episode_judge
    from common.config.schema import ConfigError

    assert episode_judge(build_config("ppo-icp")) == "icp" and episode_judge(build_config("fast")) is None
    with pytest.raises(ConfigError, match="episode.discriminator = 'uniform': must be one of 'learned', 'icp', "
                                          "'all-in-one'"):
        build_config("ppo-icp", overrides=["episode.discriminator=uniform"])
    scratch_discriminators.declare(DiscriminatorEntry("uniform", ends_training_episodes=True))
    assert episode_judge(build_config("ppo-icp", overrides=["episode.discriminator=uniform"])) == "uniform"


def test_a_class_whose_name_is_not_declared_is_refused():
    from common.agents.explorer_base import Explorer, registered

    with pytest.raises(ValueError, match="explorer 'spiral' is not declared"):
        @registered
        class Spiral(Explorer):
            name = "spiral"

            def _act(self, grids, positions, indices):
                return np.zeros(len(grids), dtype=np.int64)


def test_every_declared_discriminator_has_a_registered_builder():
    import common.agents.discriminators  # noqa: F401  (its builders register on import)

    assert DISCRIMINATORS.unbuilt() == ()
    assert all(callable(DISCRIMINATORS.builder(name)) for name in DISCRIMINATORS.names())


class ConstantDiscriminator:
    """Always the same distribution over `num_classes` objects."""

    def __init__(self, num_classes):
        self.num_classes = num_classes

    def predict_proba(self, grids):
        return np.full((len(grids), self.num_classes), 1.0 / self.num_classes)


def test_a_new_discriminator_is_its_builder_and_one_declaration(scratch_discriminators):
    from common.agents.discriminators import builds_discriminator, make_discriminator

    scratch_discriminators.declare(DiscriminatorEntry("uniform"))

    @builds_discriminator("uniform")
    def _uniform(object_set, **_others):
        return ConstantDiscriminator(3)

    made = make_discriminator("Uniform", "reference")
    assert isinstance(made, ConstantDiscriminator)
    assert made.predict_proba(np.zeros((2, 1, 60, 60), np.uint8)).shape == (2, 3)
    with pytest.raises(ValueError, match="unknown discriminator 'oracle'; choose one of cnn, icp, bayes, uniform"):
        make_discriminator("oracle", "reference")


def test_a_new_architecture_is_its_builder_and_one_declaration(scratch_architectures):
    import torch
    from torch import nn

    from common.config.build import build_config
    from common.config.schema import ConfigError
    from common.nets.networks import Body, GridEncoder, build_discriminator, build_explorer, builds

    with pytest.raises(ConfigError, match="network.explorer_arch = 'linear': unknown explorer architecture"):
        build_config(overrides=["network.explorer_arch=linear"])
    scratch_architectures.declare(ArchitectureEntry("linear", kinds=("explorer",)))

    @builds("linear")
    def _linear_body(kind, num_classes):
        encoder = GridEncoder("onehot", strip_marker=False)
        return Body(encoder, nn.Sequential(nn.Flatten(), nn.Linear(4 * 60 * 60, 8)), 8)

    assert build_config(overrides=["network.explorer_arch=linear"]).network.explorer_arch == "linear"
    logits, value = build_explorer("linear")(torch.full((2, 1, 60, 60), 127, dtype=torch.uint8))
    assert logits.shape == (2, 4) and value.shape == (2,)
    with pytest.raises(ValueError, match="'linear' is an explorer architecture; discriminators: paper"):
        build_discriminator("linear", 3)
    with pytest.raises(ConfigError, match="network.discriminator_arch = 'linear': unknown discriminator"):
        build_config(overrides=["network.discriminator_arch=linear"])


def test_names_are_listed_as_a_help_text_lists_them():
    assert registry.spoken_list(("cnn", "icp", "bayes")) == "cnn, icp or bayes"
    assert registry.spoken_list(["ppo", "all-in-one"]) == "ppo or all-in-one"
    assert registry.spoken_list(["cnn"]) == "cnn"
