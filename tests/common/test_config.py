"""The typed config: presets, the committed preset TOML files, overrides and their errors."""

from __future__ import annotations

from pathlib import Path

import pytest

from common.config import PRESETS, ConfigError, build_config, field_help, preset_file_text, teacher_weight, to_toml
from common.nets.networks import DISCRIMINATOR_ARCHITECTURES, EXPLORER_ARCHITECTURES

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
    assert path.is_file(), f"missing {path}: write it with tandem config --write-presets deploy/configs"
    assert build_config(toml_path=path) == build_config(preset)
    # generated, every field written out: a new field shows in the files too
    assert path.read_text() == preset_file_text(preset), "regenerate: tandem config --write-presets deploy/configs"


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


# Issue 10, finding 7: bad configuration was caught late (after the router started), crashed
# with tracebacks, or was accepted silently. One validation pass in build_config now names it.
BAD_VALUES = {
    "buffer.capacity=-1": "buffer.capacity = -1: must be at least 1",
    "actor.num_envs=0": "actor.num_envs = 0: must be at least 1",
    "discriminator.batch_size=0": "discriminator.batch_size = 0: must be at least 1",
    "network.explorer_arch=bogus": "network.explorer_arch = 'bogus': unknown explorer architecture",
    "network.discriminator_arch=window": "network.discriminator_arch = 'window': unknown discriminator",
    "transport.max_message_bytes=10": "transport.max_message_bytes = 10: must be at least 1048576",
    "learner.publish_interval=-1": "learner.publish_interval = -1.0: must be above 0",
    "ppo.gamma=nan": "ppo.gamma = nan: must be finite",
    "objects.set=generated:1:1": "objects.set = 'generated:1:1': N in 'generated:SEED:N'",
    "schedule.mode=sometimes": "schedule.mode = 'sometimes': must be 'async' or 'alternating'",
    "transport.router=localhost": "transport.router = 'localhost': must look like PROTOCOL/ADDRESS",
    "buffer.min_size_to_sample=60000": "exceeds buffer.capacity (50000)",
    "episode.confidence_threshold=0": "episode.confidence_threshold = 0.0: must be above 0",
    "eval.sweep_noises=0.01,1.5": "eval.sweep_noises = (0.01, 1.5): must be distinct flip probabilities",
    "eval.sweep_noises=0.01,0.01": "eval.sweep_noises = (0.01, 0.01): must be distinct",
}


@pytest.mark.parametrize("override", sorted(BAD_VALUES))
def test_bad_values_are_caught_with_a_one_line_error(override):
    with pytest.raises(ConfigError) as caught:
        build_config("smoke", overrides=[override])
    message = str(caught.value)
    assert BAD_VALUES[override] in message
    assert message.count("\n") == 0, message


def test_every_bad_value_gets_its_own_line():
    with pytest.raises(ConfigError) as caught:
        build_config("smoke", overrides=["buffer.capacity=-1", "actor.num_envs=0", "learner.publish_interval=-1"])
    lines = str(caught.value).splitlines()
    assert lines[0] == "invalid config:" and len(lines) == 4


def test_messages_the_config_implies_must_fit_its_limit():
    with pytest.raises(ConfigError, match="one PPO segment"):
        build_config("fast", overrides=["transport.max_message_bytes=4000000"])


def test_toml_that_is_not_utf8_is_a_config_error(tmp_path):
    path = tmp_path / "latin1.toml"
    path.write_bytes("[actor]\n# r\u00e9glages\nnum_envs = 3\n".encode("latin-1"))
    with pytest.raises(ConfigError, match="not UTF-8"):
        build_config(toml_path=path)


def test_config_takes_the_architectures_the_networks_build():
    from common.registry import architectures_of

    assert architectures_of("explorer") == EXPLORER_ARCHITECTURES
    assert architectures_of("discriminator") == DISCRIMINATOR_ARCHITECTURES


def test_config_knows_every_name_without_torch_or_pybullet():
    """The launcher and the router load the config and never need torch; the names it checks
    come from common/registry.py, which imports nothing."""
    import subprocess
    import sys

    code = ("import sys; from common.config import build_config; build_config('fixed-edge'); "
            "print(sorted({'torch', 'pybullet', 'common.agents', 'common.nets'} & set(sys.modules)))")
    run = subprocess.run([sys.executable, "-c", code], cwd=Path(__file__).resolve().parents[2], capture_output=True,
                         text=True, timeout=120)
    assert run.returncode == 0, run.stderr
    assert run.stdout.strip() == "[]"


def test_bad_config_stops_train_before_the_router_and_services_without_a_traceback(tmp_path):
    import subprocess
    import sys

    root = Path(__file__).resolve().parents[2]
    logdir = tmp_path / "run"
    train = subprocess.run(
        [sys.executable, "-m", "common.cli", "train", "--preset", "smoke", "--logdir", str(logdir),
         "--set", "buffer.capacity=-1"],
        cwd=root, capture_output=True, text=True, timeout=60,
    )
    assert train.returncode == 2, train.stderr
    assert "buffer.capacity = -1: must be at least 1" in train.stderr
    assert "Traceback" not in train.stderr
    assert not (logdir / "logs" / "router.log").exists()  # nothing was started
    for service in ("buffer", "actor", "learner-explorer", "learner-discriminator"):
        run = subprocess.run(
            [sys.executable, "-m", "common.cli", service, "--preset", "smoke", "--connect", "tcp/127.0.0.1:1",
             "--set", "actor.num_envs=0"],
            cwd=root, capture_output=True, text=True, timeout=60,
        )
        assert run.returncode == 2, (service, run.stderr)
        assert "actor.num_envs = 0: must be at least 1" in run.stderr, (service, run.stderr)
        assert "Traceback" not in run.stderr, (service, run.stderr)


def test_baseline_modes_say_what_trains():
    from common.config import trained_kinds

    assert trained_kinds(build_config("fast")) == ("explorer", "discriminator")  # the paper's co-training
    assert trained_kinds(build_config("fixed-edge")) == ("discriminator",)
    assert trained_kinds(build_config("ppo-icp")) == ("explorer",)
    assert trained_kinds(build_config("all-in-one")) == ("explorer",)
    config = build_config(overrides=["actor.explorer=info-gain"])
    assert config.actor.explorer == "info-gain" and config.episode.discriminator == "learned"
    defaults = build_config()
    assert (defaults.actor.explorer, defaults.episode.discriminator) == ("ppo", "learned")


@pytest.mark.parametrize("overrides, message", [
    (["actor.explorer=walk"], "actor.explorer = 'walk': must be one of 'ppo', 'random'"),
    (["episode.discriminator=cnn"], "episode.discriminator = 'cnn': must be one of 'learned', 'icp', 'all-in-one'"),
    (["actor.explorer=edge", "episode.discriminator=icp"], "nothing would train"),
    (["actor.explorer=random", "episode.discriminator=all-in-one"], "nothing would train"),
    (["episode.discriminator=all-in-one", "objects.set=generated:1:200"], "predicts at most 123 objects"),
    (["actor.explorer=edge", "schedule.mode=alternating"], "only one trains: use 'async'"),
    (["ppo.teacher=info-gain"], "ppo.teacher = 'info-gain': must be '' or one of 'edge'"),
    (["ppo.teacher=edge", "episode.discriminator=all-in-one"], "an all-in-one explorer also predicts"),
    (["ppo.teacher_updates=-1"], "ppo.teacher_updates = -1: must be at least 0"),
    (["ppo.true_class_gain=-0.5"], "ppo.true_class_gain = -0.5: must be at least 0 and at most 10"),
    (["ppo.true_class_gain=0.5", "episode.discriminator=all-in-one"], "no discriminator whose probabilities"),
])
def test_baseline_modes_refuse_what_cannot_train(overrides, message):
    with pytest.raises(ConfigError, match=message.replace("(", r"\(").replace(")", r"\)")):
        build_config(overrides=overrides)


def test_the_teachers_weight_fades_linearly_to_nothing():
    config = build_config("kickstart").ppo
    assert (config.teacher, config.teacher_coef, config.teacher_updates) == ("edge", 1.0, 600)
    assert [teacher_weight(config, v) for v in (0, 150, 300, 600, 5000)] == [1.0, 0.75, 0.5, 0.0, 0.0]
    assert teacher_weight(build_config("quality").ppo, 0) == 0.0  # no teacher: plain PPO
