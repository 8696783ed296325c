"""common/registry.py: one declaration per explorer, discriminator and architecture, each naming
what builds it by entry point ("module:attribute"), imported when first built."""

from __future__ import annotations

import sys
import textwrap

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

# Never imported: the declarations that only the CLI and the config read still name a builder.
NOWHERE = "tandem_nowhere:build"


def _scratch(monkeypatch, table: Declarations) -> Declarations:
    """`table` as declared, with whatever a test declares, or builds, undone after it."""
    monkeypatch.setattr(table, "_entries", dict(table._entries))
    monkeypatch.setattr(table, "_built", dict(table._built))
    return table


@pytest.fixture
def scratch_explorers(monkeypatch):
    return _scratch(monkeypatch, EXPLORERS)


@pytest.fixture
def scratch_architectures(monkeypatch):
    return _scratch(monkeypatch, ARCHITECTURES)


@pytest.fixture
def scratch_discriminators(monkeypatch):
    return _scratch(monkeypatch, DISCRIMINATORS)


@pytest.fixture
def new_module(tmp_path, monkeypatch):
    """write(name, source): a module file of that name in tmp_path, importable, and forgotten
    (by sys.modules too) after the test; the way a new room's module would be."""
    written: list[str] = []

    def write(name: str, source: str) -> str:
        (tmp_path / f"{name}.py").write_text(textwrap.dedent(source))
        monkeypatch.syspath_prepend(str(tmp_path))
        written.append(name)
        return name

    yield write
    for name in written:
        sys.modules.pop(name, None)


ALWAYS_RIGHT = """
    import numpy as np

    from common.agents.explorer_base import Explorer


    class AlwaysRightExplorer(Explorer):
        name = "always-right"

        def _act(self, grids, positions, indices):
            return np.ones(len(grids), dtype=np.int64)
"""


@pytest.fixture
def always_right(scratch_explorers, new_module):
    """A new explorer as a user adds one: its class in a module of its own, plus one declaration."""
    module = new_module("always_right_explorers", ALWAYS_RIGHT)
    assert module not in sys.modules
    scratch_explorers.declare(ExplorerEntry("always-right", aliases=("right",),
                                            builds=f"{module}:AlwaysRightExplorer"))
    assert module not in sys.modules  # declared, not yet built
    return module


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
    table.declare(ExplorerEntry("edge", aliases=("edge-follower",), builds=NOWHERE))
    for clash in (ExplorerEntry("edge", builds=NOWHERE), ExplorerEntry("wall", aliases=("edge-follower",),
                                                                      builds=NOWHERE),
                  ExplorerEntry("edge-follower", builds=NOWHERE)):
        with pytest.raises(ValueError, match="declared twice"):
            table.declare(clash)
    with pytest.raises(ValueError, match="lower case"):
        table.declare(ExplorerEntry("Wall_Follower", builds=NOWHERE))


def test_a_declaration_names_what_builds_it_as_module_colon_attribute():
    with pytest.raises(TypeError, match="builds"):
        ExplorerEntry("spiral")  # type: ignore[call-arg]
    table = Declarations("explorer")
    for bad in ("", "spiral", "common.agents.scripted_explorers.SpiralExplorer", ":SpiralExplorer",
                "common.agents.scripted_explorers:", "a:b:c", "common.agents.scripted explorers:Spiral"):
        with pytest.raises(ValueError, match=rf"explorer 'spiral': builds={bad!r} must name what builds it as "
                                             r"'module:attribute'"):
            table.declare(ExplorerEntry("spiral", builds=bad))
    assert table.names() == ()
    table.declare(ExplorerEntry("spiral", builds="common.agents.scripted_explorers:SpiralExplorer.build"))
    assert table.names() == ("spiral",)


def test_an_entry_point_is_imported_when_first_built_and_kept(new_module):
    module = new_module("tandem_counted_builders", """
        IMPORTS = 1

        class Holder:
            @staticmethod
            def build():
                return "built"
    """)
    table = Declarations("discriminator")
    table.declare(DiscriminatorEntry("counted", builds=f"{module}:Holder.build"))
    assert module not in sys.modules
    build = table.builder("counted")
    assert build() == "built" and sys.modules[module].IMPORTS == 1
    del sys.modules[module]
    assert table.builder("counted") is build and module not in sys.modules  # kept: not imported again
    with pytest.raises(ValueError, match="unknown discriminator 'oracle'; choose one of counted$"):
        table.builder("oracle")


def test_an_entry_point_that_does_not_resolve_names_itself(new_module):
    table = Declarations("explorer")
    table.declare(ExplorerEntry("ghost", builds="tandem_no_such_module:GhostExplorer"))
    table.declare(ExplorerEntry("spiral", builds="common.agents.scripted_explorers:SpiralExplorer"))
    table.declare(ExplorerEntry("broken", builds=new_module("tandem_broken_explorers",
                                                            "import tandem_missing_dependency\n") + ":Broken"))
    with pytest.raises(ImportError, match=r"explorer 'ghost' is built by 'tandem_no_such_module:GhostExplorer' "
                                          r"\(common/registry.py\), but importing tandem_no_such_module failed: "
                                          r"No module named 'tandem_no_such_module'"):
        table.builder("ghost")
    with pytest.raises(ImportError, match=r"explorer 'spiral' is built by "
                                          r"'common.agents.scripted_explorers:SpiralExplorer' \(common/registry.py\), "
                                          r"but common.agents.scripted_explorers has no 'SpiralExplorer'"):
        table.builder("spiral")
    with pytest.raises(ImportError, match=r"explorer 'broken' .* but importing tandem_broken_explorers failed: "
                                          r"No module named 'tandem_missing_dependency'"):
        table.builder("broken")
    with pytest.raises(ImportError, match="has no 'SpiralExplorer'"):
        table.builder("spiral")  # a failure is not kept: the next call tries again


@pytest.mark.parametrize("entry", list(EXPLORERS), ids=lambda entry: entry.name)
def test_every_declared_explorer_is_an_explorer_class_of_that_name(entry):
    from common.agents.explorer_base import Explorer

    explorer_class = EXPLORERS.builder(entry.name)
    assert isinstance(explorer_class, type) and issubclass(explorer_class, Explorer)
    assert explorer_class.name == entry.name
    assert entry.builds == f"{explorer_class.__module__}:{explorer_class.__qualname__}"


@pytest.mark.parametrize("table, entry", [(table, entry) for table in (DISCRIMINATORS, ARCHITECTURES)
                                          for entry in table], ids=lambda value: getattr(value, "name", ""))
def test_every_declared_discriminator_and_architecture_has_its_builder(table, entry):
    build = table.builder(entry.name)
    assert callable(build) and entry.builds == f"{build.__module__}:{build.__qualname__}"


def test_a_new_explorer_is_its_class_and_one_declaration(always_right):
    from common.agents.explorers import make_explorer

    explorer = make_explorer("right", 2, seed=0)
    assert type(explorer).__name__ == "AlwaysRightExplorer" and type(explorer).__module__ == always_right
    grids = np.full((2, 1, 60, 60), 127, dtype=np.uint8)
    assert explorer.act(grids, np.array([[5, 5], [9, 9]])).tolist() == [1, 1]
    assert registry.fixed_explorers()[-1] == "always-right"


def test_a_new_explorer_is_a_config_value(always_right):
    from common.config.build import build_config

    config = build_config("fixed-edge", overrides=["actor.explorer=always-right", "actor.guest_envs=2",
                                                   "actor.guest_explorers=edge,always-right"])
    assert config.actor.explorer == "always-right" and config.actor.guest_explorers == ("edge", "always-right")


def _eval_help(capsys) -> str:
    from common.cli import main as cli_main

    with pytest.raises(SystemExit):
        cli_main(["eval", "--help"])
    return " ".join(capsys.readouterr().out.split())


def test_a_new_explorer_is_a_tandem_eval_choice(always_right, monkeypatch, capsys, tmp_path):
    import json

    from common.cli import main as cli_main

    monkeypatch.setenv("COLUMNS", "1000")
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


def test_an_explorer_declared_under_another_name_is_refused(scratch_explorers, new_module):
    from common.agents.explorers import make_explorer

    module = new_module("tandem_misnamed_explorers", ALWAYS_RIGHT)
    scratch_explorers.declare(ExplorerEntry("spiral", builds=f"{module}:AlwaysRightExplorer"))
    scratch_explorers.declare(ExplorerEntry("counter", builds="collections:Counter"))
    with pytest.raises(TypeError, match=rf"explorer 'spiral' is declared to be built by "
                                        rf"'{module}:AlwaysRightExplorer', which must be an Explorer subclass with "
                                        r"name = 'spiral'; .* with name = 'always-right'"):
        make_explorer("spiral", 1)
    with pytest.raises(TypeError, match="which must be an Explorer subclass"):
        make_explorer("counter", 1)


def test_a_new_learned_explorer_needs_a_checkpoint_in_tandem_eval(scratch_explorers, monkeypatch, capsys):
    from common.cli import main as cli_main

    monkeypatch.setenv("COLUMNS", "1000")
    scratch_explorers.declare(ExplorerEntry("dqn", learned=True, builds=NOWHERE))
    assert "--explorer-checkpoint EXPLORER_CHECKPOINT explorer.pt for --explorer ppo, dqn or all-in-one" in _eval_help(
        capsys)
    assert cli_main(["eval", "--explorer", "dqn"]) == 2
    assert "--explorer dqn needs --explorer-checkpoint" in capsys.readouterr().err
    assert cli_main(["eval", "--explorer", "edge", "--stochastic"]) == 2
    assert "--stochastic applies to --explorer ppo, dqn or all-in-one" in capsys.readouterr().err


def test_a_new_discriminator_is_a_tandem_eval_choice(scratch_discriminators, monkeypatch, capsys):
    from common.cli import main as cli_main

    monkeypatch.setenv("COLUMNS", "1000")
    scratch_discriminators.declare(DiscriminatorEntry("oracle", needs_checkpoint=True, builds=NOWHERE))
    text = _eval_help(capsys)
    assert "--discriminator DISCRIMINATOR cnn, icp, bayes or oracle (default: icp)" in text
    assert "discriminator.pt for --discriminator cnn or oracle" in text
    assert cli_main(["eval", "--discriminator", "oracle"]) == 2
    assert "--discriminator oracle needs --discriminator-checkpoint" in capsys.readouterr().err


def test_a_new_fixed_explorer_is_a_config_value_and_no_teacher(scratch_explorers):
    from common.config.build import build_config
    from common.config.schema import ConfigError

    with pytest.raises(ConfigError, match="actor.explorer = 'always-right': must be one of"):
        build_config("fixed-edge", overrides=["actor.explorer=always-right"])
    scratch_explorers.declare(ExplorerEntry("always-right", builds=NOWHERE))
    assert build_config("fixed-edge", overrides=["actor.explorer=always-right"]).actor.explorer == "always-right"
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
    scratch_discriminators.declare(DiscriminatorEntry("uniform", ends_training_episodes=True, builds=NOWHERE))
    assert episode_judge(build_config("ppo-icp", overrides=["episode.discriminator=uniform"])) == "uniform"


def test_a_new_discriminator_is_its_builder_and_one_declaration(scratch_discriminators, new_module):
    from common.agents.discriminators import make_discriminator

    module = new_module("tandem_uniform_discriminators", """
        import numpy as np


        class ConstantDiscriminator:
            num_classes = 3

            def predict_proba(self, grids):
                return np.full((len(grids), self.num_classes), 1.0 / self.num_classes)


        def build_uniform(object_set, **_others):
            return ConstantDiscriminator()
    """)
    scratch_discriminators.declare(DiscriminatorEntry("uniform", builds=f"{module}:build_uniform"))
    made = make_discriminator("Uniform", "reference")
    assert type(made).__name__ == "ConstantDiscriminator"
    assert made.predict_proba(np.zeros((2, 1, 60, 60), np.uint8)).shape == (2, 3)
    with pytest.raises(ValueError, match="unknown discriminator 'oracle'; choose one of cnn, icp, bayes, uniform"):
        make_discriminator("oracle", "reference")


def test_a_new_architecture_is_its_builder_and_one_declaration(scratch_architectures, new_module):
    import torch

    from common.config.build import build_config
    from common.config.schema import ConfigError
    from common.nets.networks import build_discriminator, build_explorer

    with pytest.raises(ConfigError, match="network.explorer_arch = 'linear': unknown explorer architecture"):
        build_config(overrides=["network.explorer_arch=linear"])
    module = new_module("tandem_linear_networks", """
        from torch import nn

        from common.nets.networks import Body, GridEncoder


        def linear_body(kind, num_classes):
            encoder = GridEncoder("onehot", strip_marker=False)
            return Body(encoder, nn.Sequential(nn.Flatten(), nn.Linear(4 * 60 * 60, 8)), 8)
    """)
    scratch_architectures.declare(ArchitectureEntry("linear", kinds=("explorer",), builds=f"{module}:linear_body"))

    assert build_config(overrides=["network.explorer_arch=linear"]).network.explorer_arch == "linear"
    logits, value = build_explorer("linear")(torch.full((2, 1, 60, 60), 127, dtype=torch.uint8))
    assert logits.shape == (2, 4) and value.shape == (2,)
    with pytest.raises(ValueError, match="'linear' is an explorer architecture; discriminators: paper"):
        build_discriminator("linear", 3)
    with pytest.raises(ConfigError, match="network.discriminator_arch = 'linear': unknown discriminator"):
        build_config(overrides=["network.discriminator_arch=linear"])


def test_the_registry_imports_what_builds_a_name_only_when_it_is_built():
    """common.config and the launcher import the registry and must not pay for torch; a spawned
    process (an evaluation worker) imports a builder the first time it asks for it."""
    import subprocess
    from pathlib import Path

    code = ("import sys; import common.registry as r; before = {'torch', 'common.agents', 'common.nets'} & "
            "set(sys.modules); from common.agents.explorers import make_explorer; make_explorer('edge', 1); "
            "print(sorted(before), 'common.agents.scripted_explorers' in sys.modules, "
            "'common.agents.ppo_explorer' in sys.modules)")
    run = subprocess.run([sys.executable, "-c", code], cwd=Path(__file__).resolve().parents[2], capture_output=True,
                         text=True, timeout=120)
    assert run.returncode == 0, run.stderr
    assert run.stdout.split() == ["[]", "True", "False"]


def test_names_are_listed_as_a_help_text_lists_them():
    assert registry.spoken_list(("cnn", "icp", "bayes")) == "cnn, icp or bayes"
    assert registry.spoken_list(["ppo", "all-in-one"]) == "ppo or all-in-one"
    assert registry.spoken_list(["cnn"]) == "cnn"
