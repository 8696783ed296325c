"""Validation: every bad value named in one error, before any service starts."""

from __future__ import annotations

from pathlib import Path

import pytest

from common.config.build import build_config
from common.config.schema import ConfigError
from common.nets.networks import DISCRIMINATOR_ARCHITECTURES, EXPLORER_ARCHITECTURES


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


def test_config_takes_the_architectures_the_networks_build():
    from common.registry import architectures_of

    assert architectures_of("explorer") == EXPLORER_ARCHITECTURES
    assert architectures_of("discriminator") == DISCRIMINATOR_ARCHITECTURES


def test_bad_config_stops_train_before_the_router_and_services_without_a_traceback(tmp_path):
    import subprocess
    import sys

    root = Path(__file__).resolve().parents[3]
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
