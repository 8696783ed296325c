"""Building a config: preset, TOML file and overrides, their errors, retired fields, TOML out."""

from __future__ import annotations

from pathlib import Path

import pytest

from common.config.build import build_config, to_toml
from common.config.schema import ConfigError


def test_toml_round_trip_and_overrides():
    config = build_config("fast", overrides=["actor.num_envs=7", "actor.incremental_inference=false"])
    assert config.actor.num_envs == 7 and config.actor.incremental_inference is False
    assert config.network.explorer_arch == "window"  # the preset underneath is kept
    assert "incremental_inference = false" in to_toml(config)


def test_a_list_of_any_length_round_trips():
    """eval.sweep_noises is a tuple[float, ...]: any number of items, from TOML or from --set."""
    config = build_config("smoke", overrides=["eval.sweep_noises=0.01,0.02,0.03"])
    assert config.eval.sweep_noises == (0.01, 0.02, 0.03)
    assert "sweep_noises = [" in to_toml(config)
    assert build_config(overrides=["eval.sweep_noises=[0.5]"]).eval.sweep_noises == (0.5,)


def test_bad_overrides_are_named():
    with pytest.raises(ConfigError, match="unknown config field 'actor.num_env'"):
        build_config(overrides=["actor.num_env=3"])
    with pytest.raises(ConfigError, match="section.field=value"):
        build_config(overrides=["actor.num_envs"])
    with pytest.raises(ConfigError, match="unknown preset"):
        build_config("gpu9")


def test_retired_fields_in_old_files_are_ignored_with_a_warning(tmp_path, caplog):
    """A run directory's config.toml from an earlier version still loads."""
    old = tmp_path / "config.toml"
    old.write_text("[discriminator]\nholdout_capacity = 20000\nbatch_size = 32\n")
    with caplog.at_level("WARNING", logger="tandem.config"):
        config = build_config(toml_path=old)
    assert config.discriminator.batch_size == 32
    assert "holdout_capacity" in caplog.text and "test_fraction" in caplog.text


def test_toml_that_is_not_utf8_is_a_config_error(tmp_path):
    path = tmp_path / "latin1.toml"
    path.write_bytes("[actor]\n# r\u00e9glages\nnum_envs = 3\n".encode("latin-1"))
    with pytest.raises(ConfigError, match="not UTF-8"):
        build_config(toml_path=path)


def test_config_knows_every_name_without_torch_or_pybullet():
    """The launcher and the router load the config and never need torch; the names it checks
    come from common/registry.py, which imports nothing."""
    import subprocess
    import sys

    code = ("import sys; from common.config.build import build_config; build_config('fixed-edge'); "
            "print(sorted({'torch', 'pybullet', 'common.agents', 'common.nets'} & set(sys.modules)))")
    run = subprocess.run([sys.executable, "-c", code], cwd=Path(__file__).resolve().parents[3], capture_output=True,
                         text=True, timeout=120)
    assert run.returncode == 0, run.stderr
    assert run.stdout.strip() == "[]"
