"""Co-training wired in one process: the same components and decisions as the services."""

from __future__ import annotations

import numpy as np

from common.config.build import build_config
from common.training.inprocess import InProcessTrainer
from common.training.learners import DiscriminatorLearner, ExplorerLearner
from common.sim.objects import load_object_set


def test_async_schedule_trains_both_modules_and_explorer_waits_for_discriminator(tmp_path):
    config = build_config("smoke", overrides=["world.max_actions=100", "ppo.num_envs=2", "ppo.steps_per_env=32"])
    trainer = InProcessTrainer(config, seed=0, checkpoint_dir=tmp_path, device="cpu")
    history = trainer.run(3_000, log=None, publish_every=10)
    trainer.close()
    assert len(trainer.grids) > 500
    assert trainer.discriminator.version >= 2
    assert trainer.explorer.version >= 2
    # The explorer's first weights came only after the discriminator's first version.
    for row in history:
        if row["explorer_version"] > 0:
            assert row["discriminator_version"] > 0
    # The actor uses the learners' latest weights.
    assert trainer.actor.explorer_version == trainer.explorer.version
    assert trainer.actor.discriminator_version == trainer.discriminator.version


def test_the_cheap_pair_co_trains_with_incremental_inference(tmp_path):
    """The fast preset's networks through the whole loop: learners train the torch modules, the
    actor evaluates them incrementally and keeps up with each new version."""
    config = build_config("smoke", overrides=[
        "network.explorer_arch=window", "network.discriminator_arch=sparse",
        "world.max_actions=100", "ppo.num_envs=4", "ppo.steps_per_env=32",
    ])
    trainer = InProcessTrainer(config, seed=2, checkpoint_dir=tmp_path, device="cpu")
    assert trainer.actor.fast_explorer is not None and trainer.actor.fast_discriminator is not None
    trainer.run(3_000, log=None, publish_every=10)
    trainer.close()
    assert trainer.discriminator.version >= 2 and trainer.explorer.version >= 2
    assert trainer.actor.explorer_version == trainer.explorer.version
    assert trainer.actor.discriminator_version == trainer.discriminator.version


def test_alternating_schedule_follows_algorithm_one(tmp_path):
    config = build_config("smoke", overrides=[
        "schedule.mode=alternating", "schedule.initial_random_grids=200",
        "schedule.explorer_steps_per_iteration=600", "discriminator.epochs_per_iteration=1",
        "world.max_actions=100", "ppo.num_envs=2", "ppo.steps_per_env=32",
    ])
    trainer = InProcessTrainer(config, seed=1, checkpoint_dir=tmp_path, device="cpu")
    history = trainer.run(2_000, log=None)
    trainer.close()
    # One discriminator version per iteration, each followed by explorer updates on its data.
    versions = [row["discriminator_version"] for row in history]
    assert versions == sorted(versions) and versions[-1] == len(history)
    assert trainer.explorer.version >= 2


def test_learners_checkpoint_and_resume_continue_versions(tmp_path):
    config = build_config("smoke")
    objects = load_object_set("reference")
    learner = DiscriminatorLearner(config, objects, tmp_path, "cpu")
    grids = np.full((16, 1, 60, 60), 127, dtype=np.uint8)
    grids[:, 0, :5, :5] = 255
    learner.train_step(grids, np.arange(16) % 10)
    for _ in range(3):
        learner.bump_version()
    learner.save()
    resumed = DiscriminatorLearner(config, objects, tmp_path, "cpu")
    assert resumed.resume() and resumed.version == 3 and resumed.trainer.updates == 1
    for a, b in zip(learner.module.state_dict().values(), resumed.module.state_dict().values()):
        assert np.array_equal(a.numpy(), b.numpy())

    explorer = ExplorerLearner(config, objects, tmp_path, "cpu")
    explorer.bump_version()
    explorer.save()
    again = ExplorerLearner(config, objects, tmp_path, "cpu")
    assert again.resume() and again.version == 1
    assert not ExplorerLearner(config, objects, tmp_path / "empty", "cpu").resume()


def test_run_for_keeps_the_services_cadence_on_the_clock(tmp_path):
    """`tandem train --in-process`'s loop: it stops when the clock says the duration is over and
    hands the discriminator's weights to the actor every learner.publish_interval seconds, however
    many steps that is, as the learner service does."""
    config = build_config("smoke", overrides=["world.max_actions=100", "ppo.num_envs=2", "ppo.steps_per_env=32",
                                              "learner.publish_interval=2.0"])
    trainer = InProcessTrainer(config, seed=3, checkpoint_dir=tmp_path, device="cpu")
    ticks = iter(range(10**9))
    clock = lambda: next(ticks) * 0.01  # noqa: E731 - every reading moves the clock on 10 ms
    trainer.run_for(20.0, clock=clock, report_every_s=5.0)
    trainer.close()
    assert clock() >= 20.0
    # 20 s of this clock at one publication per 2 s: a handful of versions, far fewer than the
    # discriminator's steps, which a step-counted cadence would have published every 50 of.
    assert 2 <= trainer.discriminator.version <= 11, trainer.discriminator.version
    assert trainer.actor.discriminator_version == trainer.discriminator.version
    assert len(trainer.history) >= 4  # a report every 5 s of the clock, and the last one


def test_resume_and_save_round_trip_both_learners(tmp_path):
    config = build_config("smoke", overrides=["world.max_actions=100", "ppo.num_envs=2", "ppo.steps_per_env=32"])
    trainer = InProcessTrainer(config, seed=4, checkpoint_dir=tmp_path, device="cpu")
    trainer.run(1_500, publish_every=10)
    saved = {"discriminator": trainer.discriminator.version, "explorer": trainer.explorer.version}
    trainer.save()
    trainer.close()
    again = InProcessTrainer(config, seed=4, checkpoint_dir=tmp_path, device="cpu")
    resumed = again.resume()
    assert len(resumed) == 2, resumed
    assert again.discriminator.version == saved["discriminator"] and again.explorer.version == saved["explorer"]
    # The actor acts with the resumed weights at once, as after a learner service's restart.
    assert again.actor.discriminator_version == saved["discriminator"]
    assert again.actor.explorer_version == saved["explorer"]
    again.close()
