"""The typed config: presets, the committed preset TOML files, overrides and their errors."""

from __future__ import annotations

from pathlib import Path

import pytest

from common.config import PRESETS, ConfigError, build_config, field_help, to_toml
from common.networks import DISCRIMINATOR_ARCHITECTURES, EXPLORER_ARCHITECTURES

CONFIGS = Path(__file__).resolve().parents[2] / "deploy" / "configs"


@pytest.mark.parametrize("preset", sorted(PRESETS))
def test_every_preset_builds_with_known_networks(preset):
    config = build_config(preset)
    assert config.network.explorer_arch in EXPLORER_ARCHITECTURES
    assert config.network.discriminator_arch in DISCRIMINATOR_ARCHITECTURES


@pytest.mark.parametrize("preset", sorted(PRESETS))
def test_committed_toml_is_the_resolved_preset(preset):
    """deploy/configs/<preset>.toml is what `tandem config --preset <preset>` prints; a preset
    changed without regenerating its file would make `--config` and `--preset` disagree."""
    path = CONFIGS / f"{preset}.toml"
    assert path.is_file(), f"missing {path}: write it with tandem config --preset {preset}"
    assert build_config(toml_path=path) == build_config(preset)


def test_toml_round_trip_and_overrides():
    config = build_config("fast", overrides=["actor.num_envs=7", "actor.incremental_inference=false"])
    assert config.actor.num_envs == 7 and config.actor.incremental_inference is False
    assert config.network.explorer_arch == "window"  # the preset underneath is kept
    assert "incremental_inference = false" in to_toml(config)


def test_bad_overrides_are_named():
    with pytest.raises(ConfigError, match="unknown config field 'actor.num_env'"):
        build_config(overrides=["actor.num_env=3"])
    with pytest.raises(ConfigError, match="section.field=value"):
        build_config(overrides=["actor.num_envs"])
    with pytest.raises(ConfigError, match="unknown preset"):
        build_config("gpu9")


def test_fast_preset_segments_fit_a_message():
    """A segment's grids (segment_length x num_envs x 3600 bytes, before compression) must stay
    well inside the transport's message limit."""
    config = build_config("fast")
    raw = config.actor.segment_length * config.actor.num_envs * 3600
    assert raw < config.transport.max_message_bytes / 2


def test_every_field_has_help():
    rows = field_help()
    assert rows and all(help_text for _, _, help_text in rows)


def test_retired_fields_in_old_files_are_ignored_with_a_warning(tmp_path, caplog):
    """A run directory's config.toml from an earlier version still loads."""
    old = tmp_path / "config.toml"
    old.write_text("[discriminator]\nholdout_capacity = 20000\nbatch_size = 32\n")
    with caplog.at_level("WARNING", logger="tandem.config"):
        config = build_config(toml_path=old)
    assert config.discriminator.batch_size == 32
    assert "holdout_capacity" in caplog.text and "test_fraction" in caplog.text
