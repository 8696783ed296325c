"""Guest envs: fixed explorers beside the policy, publishing grids for the discriminator only."""

from __future__ import annotations

import numpy as np
import pytest

from common.config.build import build_config
from common.config.schema import ConfigError
from common.nets.networks import build_discriminator, build_explorer
from common.training.actor_core import ActorCore
from tests.common.training.test_actor_core import CollectingSink

GUESTS = ("random", "not-go-back", "edge")


def make_core(preset: str, **overrides):
    settings = {"world.max_actions": 30, "actor.num_envs": 2, "actor.guest_envs": 3,
                "actor.guest_explorers": ",".join(GUESTS), **overrides}
    config = build_config(preset, overrides=[f"{k}={v}" for k, v in settings.items()])
    sink = CollectingSink()
    return ActorCore(config, "test-actor", sink, seed=0, device="cpu"), sink, config


@pytest.mark.parametrize("preset", ["smoke", "kickstart"])  # a torch judge, and the incremental one
def test_guest_episodes_publish_labelled_grids_but_no_segments_or_episode_records(preset):
    core, sink, config = make_core(preset, **({"actor.segment_length": 8} if preset == "kickstart" else {}))
    core.set_explorer_weights(1, build_explorer(config.network.explorer_arch).state_dict())
    core.set_discriminator_weights(1, build_discriminator(config.network.discriminator_arch, 10).state_dict())
    for _ in range(200):
        core.step()
    core.flush_grids()
    guests = core.guests
    # Every guest explorer drove episodes in turn, and each ended by the shared end rule.
    assert (guests.episodes > 0).all() and guests.episodes.sum() >= 3 * (200 // 30)
    assert guests.names == GUESTS
    # Only the policy's episodes are episode records (their rates are the policy's), and segments
    # hold the policy's envs alone: the guests' moves were not the policy's.
    assert sink.episodes and all(e.actions <= 30 for e in sink.episodes)
    assert sink.segments and all(s.actions.shape[1] == config.actor.num_envs for s in sink.segments)
    # The guests' grids are in the published batches, labelled, with episode ids of their own.
    policy_ids = {e.episode_id for e in sink.episodes} | set(core.episode_id.tolist())
    ids = np.concatenate([b.episode_ids for b in sink.grid_batches])
    labels = np.concatenate([b.labels for b in sink.grid_batches])
    guest_rows = ~np.isin(ids, list(policy_ids))
    assert guest_rows.sum() > 0 and ((labels[guest_rows] >= 0) & (labels[guest_rows] < 10)).all()
    assert len(set(ids[guest_rows].tolist())) >= guests.episodes.sum()
    assert core.stats.guest_env_steps == 200 * 3


def test_guest_envs_are_checked_by_the_config():
    with pytest.raises(ConfigError, match="actor.guest_explorers"):
        build_config("smoke", overrides=["actor.guest_envs=2", "actor.guest_explorers=ppo"])
    with pytest.raises(ConfigError, match="actor.guest_envs"):
        build_config("ppo-icp", overrides=["actor.guest_envs=2"])  # nothing trains on their grids
    with pytest.raises(ConfigError, match="actor.guest_envs"):
        build_config("smoke", overrides=["actor.guest_envs=-1"])
