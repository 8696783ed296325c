"""What a config's mode makes of a run, beyond its fields: which learners train, what ends an
episode, the teacher's weight at an explorer version.

The modes are the paper's co-training and its baselines: a fixed explorer that trains only the
discriminator (actor.explorer), PPO-ICP and All-in-one that train only the explorer
(episode.discriminator), and kickstarting (ppo.teacher). Services, the evaluator and `validate`
ask these questions here, so that each is answered once.
"""

from __future__ import annotations

from common.config.schema import PPOConfig, TandemConfig
from common.registry import fixed_explorers, learned_explorers, training_episode_judges


def actor_explorers() -> tuple[str, ...]:
    """The values of actor.explorer: the policy the explorer learner trains, or a fixed explorer
    (common/registry.py declares both), whose grids train the discriminator alone."""
    return (*learned_explorers(), *fixed_explorers())


def episode_discriminators() -> tuple[str, ...]:
    """The values of episode.discriminator: the co-trained network, a declared discriminator that
    can judge training episodes without weights (ICP), or the explorer's own predictions."""
    return ("learned", *training_episode_judges(), "all-in-one")


# An all-in-one explorer's actions travel as int8 (common.transport.messages.Segment): 4 moves + one per object.
MAX_ALL_IN_ONE_OBJECTS = 127 - 4


def teacher_weight(config: PPOConfig, explorer_version: int) -> float:
    """The weight of the teacher's cross-entropy for the update that makes `explorer_version` + 1
    (and whether the actors acting with `explorer_version` ask the teacher at all: only while it
    is above 0). Linear from ppo.teacher_coef at version 0 to 0 at ppo.teacher_updates."""
    if not config.teacher or config.teacher_updates <= 0:
        return 0.0
    return config.teacher_coef * max(0.0, 1.0 - explorer_version / config.teacher_updates)


def trains_explorer(config: TandemConfig) -> bool:
    """Whether this config trains a PPO explorer (the explorer learner runs, actors send segments)."""
    return config.actor.explorer in learned_explorers()


def trains_discriminator(config: TandemConfig) -> bool:
    """Whether this config trains a discriminator (its learner runs, actors send labelled grids)."""
    return config.episode.discriminator == "learned"


def trained_kinds(config: TandemConfig) -> tuple[str, ...]:
    """The weight kinds a run with this config trains, hence publishes: what actors and the
    evaluator fetch, and which learners `tandem train` starts."""
    return tuple(kind for kind, trained in (("explorer", trains_explorer(config)),
                                            ("discriminator", trains_discriminator(config))) if trained)


def episode_judge(config: TandemConfig) -> str | None:
    """The discriminator that ends training episodes in place of the learned one (PPO-ICP's
    'icp'), as `make_discriminator` names it; None when the learned one or all-in-one does."""
    name = config.episode.discriminator
    return name if name in training_episode_judges() else None


def all_in_one(config: TandemConfig) -> bool:
    """Whether the explorer predicts the object itself (the paper's All-in-one baseline)."""
    return config.episode.discriminator == "all-in-one"

