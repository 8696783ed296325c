"""The presets, and the committed preset TOML files that `tandem config --write-presets` writes."""

from __future__ import annotations

from pathlib import Path

import pytest

from common.config.build import build_config, preset_file_text
from common.config.presets import PRESETS
from common.nets.networks import DISCRIMINATOR_ARCHITECTURES, EXPLORER_ARCHITECTURES

CONFIGS = Path(__file__).resolve().parents[3] / "deploy" / "configs"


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
    assert path.is_file(), f"missing {path}: write it with tandem config --write-presets deploy/configs"
    assert build_config(toml_path=path) == build_config(preset)
    # generated, every field written out: a new field shows in the files too
    assert path.read_text() == preset_file_text(preset), "regenerate: tandem config --write-presets deploy/configs"


def test_fast_preset_segments_fit_a_message():
    """A segment's grids (segment_length x num_envs x 3600 bytes, before compression) must stay
    well inside the transport's message limit."""
    config = build_config("fast")
    raw = config.actor.segment_length * config.actor.num_envs * 3600
    assert raw < config.transport.max_message_bytes / 2
