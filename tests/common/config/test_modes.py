"""What a config's mode implies: which learners train, the teacher's weight."""

from __future__ import annotations

from common.config.build import build_config
from common.config.modes import teacher_weight


def test_baseline_modes_say_what_trains():
    from common.config.modes import trained_kinds

    assert trained_kinds(build_config("fast")) == ("explorer", "discriminator")  # the paper's co-training
    assert trained_kinds(build_config("fixed-edge")) == ("discriminator",)
    assert trained_kinds(build_config("ppo-icp")) == ("explorer",)
    assert trained_kinds(build_config("all-in-one")) == ("explorer",)
    config = build_config(overrides=["actor.explorer=info-gain"])
    assert config.actor.explorer == "info-gain" and config.episode.discriminator == "learned"
    defaults = build_config()
    assert (defaults.actor.explorer, defaults.episode.discriminator) == ("ppo", "learned")


def test_the_teachers_weight_fades_linearly_to_nothing():
    config = build_config("kickstart").ppo
    assert (config.teacher, config.teacher_coef, config.teacher_updates) == ("edge", 1.0, 600)
    assert [teacher_weight(config, v) for v in (0, 150, 300, 600, 5000)] == [1.0, 0.75, 0.5, 0.0, 0.0]
    assert teacher_weight(build_config("quality").ppo, 0) == 0.0  # no teacher: plain PPO
