"""The actor's algorithm driven in process: what it emits before and after it has weights."""

from __future__ import annotations

import numpy as np
import torch

from common.training.actor_core import NO_WEIGHTS, ActorCore
from common.config.build import build_config
from common.sim.grid import CURRENT, MOVE_DELTAS, UNEXPLORED, strip_marker
from common.agents.icp import ICPDiscriminator
from common.bench.icp import outline_grid as icp_outline_grid
from common.nets.networks import build_discriminator, build_explorer
from common.transport.messages import GridBatch, Segment


class CollectingSink:
    def __init__(self):
        self.grid_batches, self.segments, self.episodes = [], [], []

    def grids(self, batch):
        self.grid_batches.append(batch)

    def segment(self, segment):
        self.segments.append(segment)

    def episode(self, record):
        self.episodes.append(record)


def make_core(**overrides):
    config = build_config("smoke", overrides=[f"{k}={v}" for k, v in overrides.items()])
    sink = CollectingSink()
    return ActorCore(config, "test-actor", sink, seed=0, device="cpu"), sink, config


def test_without_weights_moves_at_random_and_publishes_grids_but_no_segments():
    core, sink, config = make_core(**{"world.max_actions": 50, "actor.num_envs": 2})
    for _ in range(120):
        core.step()
    core.flush_grids()
    assert core.explorer_version == NO_WEIGHTS and not sink.segments
    # No discriminator weights: every episode runs to the action limit.
    assert sink.episodes and all(e.actions == 50 and not e.confident for e in sink.episodes)
    # What the actor makes is what the wire accepts, unchanged.
    back = GridBatch.decode(*sink.grid_batches[0].encode())
    np.testing.assert_array_equal(back.grids, sink.grid_batches[0].grids)
    assert (back.object_set, back.num_classes) == ("reference", 10)
    grids = np.concatenate([b.grids for b in sink.grid_batches])
    assert grids.dtype == np.uint8 and grids.shape[1:] == (1, 60, 60)
    assert not (grids == CURRENT).any()  # the discriminator's view
    labels = np.concatenate([b.labels for b in sink.grid_batches])
    assert ((labels >= 0) & (labels < 10)).all()
    # Only grids that revealed a pixel are published: within an episode, each has more
    # explored pixels than the one before.
    ids = np.concatenate([b.episode_ids for b in sink.grid_batches])
    first = ids == ids[0]
    explored = (grids[first] != UNEXPLORED).reshape(first.sum(), -1).sum(axis=1)
    assert (np.diff(explored) > 0).all()


def test_with_weights_publishes_versioned_segments_with_bootstrap():
    core, sink, config = make_core(**{"actor.num_envs": 3, "actor.segment_length": 16})
    explorer = build_explorer(config.network.explorer_arch)
    core.set_explorer_weights(4, explorer.state_dict())
    for _ in range(40):
        core.step()
    assert len(sink.segments) == 2
    segment = sink.segments[0]
    segment = Segment.decode(*segment.encode())  # what the actor makes is what the wire accepts
    assert segment.explorer_version == 4
    assert segment.obs.shape == (16, 3, 1, 60, 60) and segment.bootstrap_values.shape == (3,)
    assert (segment.obs == CURRENT).reshape(16 * 3, -1).sum(axis=1).min() == 1  # explorer's view
    assert np.allclose(np.exp(segment.logprobs) <= 1.0, True)


def test_a_confident_discriminator_ends_episodes_with_reward_one():
    core, sink, config = make_core(**{"actor.num_envs": 2, "actor.segment_length": 8})
    discriminator = build_discriminator(config.network.discriminator_arch, 10)
    # Make the discriminator certain of class 3 whatever it sees: zero weights, a large bias.
    state = {k: v * 0 for k, v in discriminator.state_dict().items()}
    last_bias = [k for k in state if k.endswith("bias")][-1]
    state[last_bias][3] = 50.0
    core.set_discriminator_weights(1, state)
    core.set_explorer_weights(1, build_explorer(config.network.explorer_arch).state_dict())
    for _ in range(8):
        core.step()
    # Every step is judged confident: each episode is one action long, rewarded 1.
    assert all(e.actions == 1 and e.confident and e.prediction == 3 for e in sink.episodes)
    segment = sink.segments[0]
    assert segment.rewards.min() == 1.0 and segment.dones.all()
    assert all(s.discriminator_version == 1 for s in sink.segments)


def test_the_correct_reward_pays_only_confident_ends_that_are_right():
    core, sink, config = make_core(**{"actor.num_envs": 8, "actor.segment_length": 8, "ppo.reward": "correct"})
    discriminator = build_discriminator(config.network.discriminator_arch, 10)
    state = {k: v * 0 for k, v in discriminator.state_dict().items()}
    last_bias = [k for k in state if k.endswith("bias")][-1]
    state[last_bias][3] = 50.0  # always certain of object 3: right only where object 3 lies
    core.set_discriminator_weights(1, state)
    core.set_explorer_weights(1, build_explorer(config.network.explorer_arch).state_dict())
    labels = []
    for _ in range(8):
        labels.append(core.env.labels)
        core.step()
    segment = sink.segments[0]
    # Every step ends its episode confidently; it pays 1 exactly where the object is 3.
    assert segment.dones.all()
    np.testing.assert_array_equal(segment.rewards, (np.array(labels) == 3).astype(np.float32))
    assert 0 < segment.rewards.sum() < segment.rewards.size
    assert sum(e.success for e in sink.episodes) == segment.rewards.sum()


def test_cached_judgements_equal_judging_every_step():
    """The discriminator runs only where its view changed; the result must be what judging every
    env on every step would give."""
    from common.sim.grid import strip_marker

    core, sink, config = make_core(**{"actor.num_envs": 4, "world.max_actions": 400})
    discriminator = build_discriminator(config.network.discriminator_arch, 10)
    core.set_discriminator_weights(1, discriminator.state_dict())
    core.set_explorer_weights(1, build_explorer(config.network.explorer_arch).state_dict())
    reused = 0
    for _ in range(200):
        before = core.judgements.stale.copy()
        core.step()
        reused += int((~before).sum())
        fresh = core.discriminator.predict_proba(strip_marker(core.env.grids))
        stale = core.judgements.stale
        assert np.allclose(core.judgements.confidence[~stale], fresh.max(axis=1)[~stale], atol=1e-6)
        assert np.array_equal(core.judgements.prediction[~stale], fresh.argmax(axis=1)[~stale])
    assert reused > 100  # the cache was actually used


def test_the_dense_reward_pays_each_moves_rise_in_the_true_objects_probability():
    """With ppo.true_class_gain, a move that does not end its episode pays the weight times the
    rise, from the grid before it to the grid after it, of the discriminator's probability of the
    true object, as the torch module computes it; the end still pays the sparse reward. The
    incremental discriminator and the torch one give the same."""
    for arch in ("sparse", "small"):
        core, sink, config = make_core(**{
            "actor.num_envs": 4, "actor.segment_length": 40, "world.max_actions": 500,
            "world.sensor_noise": 0.02, "ppo.true_class_gain": 0.5, "network.discriminator_arch": arch,
        })
        assert (core.fast_discriminator is not None) == (arch == "sparse")
        discriminator = build_discriminator(arch, 10)
        core.set_discriminator_weights(1, _scrambled_state(discriminator, 1))
        core.set_explorer_weights(1, build_explorer(config.network.explorer_arch).state_dict())
        rows = np.arange(core.num_envs)

        def true_probability():
            probs = core.discriminator.predict_proba(strip_marker(core.env.grids))
            return probs[rows, core.env.labels]

        expected, ended = [], []
        for _ in range(40):
            before = true_probability()
            episodes = len(sink.episodes)
            core.step()
            after = true_probability()
            expected.append(0.5 * (after - before))
            ended.append(len(sink.episodes) > episodes)
        segment = sink.segments[0]
        going = ~segment.dones
        assert going.sum() > 100 and np.abs(np.array(expected)[going]).max() > 1e-3  # it moved
        np.testing.assert_allclose(segment.rewards[going], np.array(expected)[going], atol=1e-5)
        # An episode that ended confidently still gets its 1 (plus the last move's rise).
        assert all(r > 0.5 for r in segment.rewards[segment.dones & (segment.rewards != 0)])


def test_the_dense_reward_leaves_the_episode_records_and_the_sparse_reward_alone():
    """The judgements move on to the grids after the move before ended episodes are recorded;
    what is recorded must still be the judgement that ended them, as without the dense reward."""
    records = []
    for gain in (0.0, 1.0):
        core, sink, config = make_core(**{"actor.num_envs": 4, "actor.segment_length": 8,
                                          "ppo.true_class_gain": gain})
        discriminator = build_discriminator(config.network.discriminator_arch, 10)
        state = {k: v * 0 for k, v in discriminator.state_dict().items()}
        last_bias = [k for k in state if k.endswith("bias")][-1]
        state[last_bias][3] = 50.0  # certain of object 3 whatever it sees
        core.set_discriminator_weights(1, state)
        core.set_explorer_weights(1, build_explorer(config.network.explorer_arch).state_dict())
        for _ in range(8):
            core.step()
        records.append([(e.prediction, round(e.confidence, 6), e.actions) for e in sink.episodes])
        # Every move ends its episode; its view did not get more certain, so only the end pays.
        np.testing.assert_allclose(sink.segments[0].rewards, 1.0, atol=1e-6)
    assert records[0] == records[1]


def _scrambled_state(module, seed):
    """Weights big enough that the policy and the judgements are far from uniform."""
    generator = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for parameter in module.parameters():
            parameter.copy_(torch.randn(parameter.shape, generator=generator) * 0.2)
    return module.state_dict()


def test_incremental_inference_gives_what_the_torch_modules_give():
    """With the cheap pair the actor runs common.nets.incremental, not torch. Its judgements must be
    the discriminator module's, and the log-probabilities and values in its segments the explorer
    module's on the very grids the segment carries (PPO's first ratio is then 1)."""
    from common.sim.grid import strip_marker

    core, sink, config = make_core(**{
        "actor.num_envs": 5, "world.max_actions": 120, "actor.segment_length": 24, "world.sensor_noise": 0.02,
        "network.explorer_arch": "window", "network.discriminator_arch": "sparse",
    })
    assert core.fast_explorer is not None and core.fast_discriminator is not None
    explorer = build_explorer("window")
    discriminator = build_discriminator("sparse", 10)
    core.set_explorer_weights(1, _scrambled_state(explorer, 0))
    core.set_discriminator_weights(1, _scrambled_state(discriminator, 1))
    for _ in range(150):
        core.step()
        fresh = core.discriminator.predict_proba(strip_marker(core.env.grids))
        judged = ~core.judgements.stale
        assert np.allclose(core.judgements.confidence[judged], fresh.max(axis=1)[judged], atol=1e-5)
    assert len(sink.segments) >= 5 and sink.episodes  # episodes ended, envs were reset
    explorer.eval()
    for segment in sink.segments:
        obs = segment.obs.reshape(-1, 1, 60, 60)
        with torch.no_grad():
            logits, values = explorer(torch.from_numpy(obs))
            log_probs = torch.log_softmax(logits, dim=1).numpy()
        taken = log_probs[np.arange(len(obs)), segment.actions.reshape(-1)]
        np.testing.assert_allclose(segment.logprobs.reshape(-1), taken, atol=1e-4)
        np.testing.assert_allclose(segment.values.reshape(-1), values.numpy(), atol=1e-4)


def test_incremental_inference_can_be_turned_off():
    core, _, _ = make_core(**{"network.explorer_arch": "window", "network.discriminator_arch": "sparse",
                              "actor.incremental_inference": "false"})
    assert core.fast_explorer is None and core.fast_discriminator is None
    core.set_explorer_weights(1, build_explorer("window").state_dict())
    core.set_discriminator_weights(1, build_discriminator("sparse", 10).state_dict())
    for _ in range(20):
        core.step()  # the torch path runs the same architectures


# -- the paper's baselines (issue 8): fixed explorers, PPO-ICP, All-in-one ------------------------


def test_a_fixed_explorer_drives_episodes_publishes_grids_and_no_segments():
    """The edge follower moves the fingers (its moves, not random ones: it never walks into a
    known contact while a free way exists), grids go out for the discriminator, no segments."""
    core, sink, config = make_core(**{"actor.explorer": "edge", "world.max_actions": 60, "actor.num_envs": 3})
    assert core.fixed_explorer is not None and core.fixed_explorer.name == "edge"
    # Even weights arriving for the explorer (there is no learner, but a stray source) are not used.
    core.set_explorer_weights(2, build_explorer(config.network.explorer_arch).state_dict())
    twin = ActorCore(config, "test-actor", CollectingSink(), seed=0, device="cpu").fixed_explorer
    checked = 0
    for _ in range(130):
        grids, positions, episodes = core.env.grids.copy(), core.env.positions, core.episode_id.copy()
        target = positions + MOVE_DELTAS[twin.act(grids, positions)]
        core.step()
        restarted = core.episode_id != episodes
        for k in np.flatnonzero(~restarted):
            # The finger made the edge follower's move: it is there, or it stayed (blocked).
            now = tuple(core.env.positions[k])
            assert now == tuple(target[k]) or now == tuple(positions[k])
            checked += now == tuple(target[k])
        for k in np.flatnonzero(restarted):  # a new episode: the twin forgets its heading too
            twin.reset(int(k))
    assert checked > 100
    core.flush_grids()
    assert not sink.segments
    assert sink.grid_batches and sum(len(b.labels) for b in sink.grid_batches) > 0
    assert sink.episodes and all(e.actions == 60 for e in sink.episodes)  # no discriminator weights yet


def test_info_gain_waits_for_discriminator_weights_then_asks_it():
    core, sink, config = make_core(**{"actor.explorer": "info-gain", "actor.num_envs": 2})
    for _ in range(5):
        core.step()  # random moves: no discriminator to ask yet
    assert core.fixed_explorer.last_gains is None
    core.set_discriminator_weights(1, build_discriminator(config.network.discriminator_arch, 10).state_dict())
    for _ in range(5):
        core.step()
    assert core.fixed_explorer.last_gains is not None and core.fixed_explorer.last_gains.shape == (2, 4)


def test_ppo_icp_judges_with_icp_and_publishes_segments_but_no_grids():
    core, sink, config = make_core(**{"episode.discriminator": "icp", "actor.num_envs": 4,
                                      "actor.segment_length": 8, "world.max_actions": 300})
    assert core.fixed_discriminator is not None
    core.set_explorer_weights(1, build_explorer(config.network.explorer_arch).state_dict())
    for _ in range(40):
        core.step()
    # Every judgement the actor holds is ICP's, on the grid as it is now.
    fresh = ~core.judgements.stale
    probs = ICPDiscriminator(core.env.object_set).predict_proba(strip_marker(core.env.grids[fresh]))
    np.testing.assert_allclose(core.judgements.confidence[fresh], probs.max(axis=1))
    # Show env 0 the complete outline of its object: ICP is then sure, and the episode ends
    # after that step, paid 1.
    episode = core.env.episodes[0]
    pose = episode.pose
    shift = (pose.x - config.world.object_center[0], pose.y - config.world.object_center[1])
    outline = icp_outline_grid(core.env.object_set.polygons[pose.label], np.radians(pose.yaw_deg), shift)
    outline[np.unravel_index(core.env.finger_cells[0], outline.shape)] = CURRENT
    core.env.grids[0, 0] = outline
    core.judgements.restart(0)
    finished = len(sink.episodes)
    t = core._seg_t
    core.step()
    ended = sink.episodes[finished:]
    assert [e.confident for e in ended if e.label == pose.label and e.confidence == 1.0] == [True]
    assert core._seg_rewards[t, 0] == 1.0 and core._seg_dones[t, 0]
    for _ in range(40):
        core.step()
    core.flush_grids()
    assert not sink.grid_batches  # no discriminator learner: nothing trains on grids
    assert sink.segments and all(s.discriminator_version == NO_WEIGHTS for s in sink.segments)


def _all_in_one_weights(explorer, predict: int | None, label_bias: float = 30.0):
    """Weights that always take one action: `predict` (an object) or, with None, move right."""
    state = {k: v.clone() for k, v in explorer.state_dict().items()}
    state["actor.weight"].zero_()
    state["actor.bias"].fill_(-label_bias)
    state["actor.bias"][1 if predict is None else 4 + predict] = label_bias
    return state


def test_all_in_one_prediction_ends_the_episode_with_reward_only_when_right():
    core, sink, config = make_core(**{"episode.discriminator": "all-in-one", "actor.num_envs": 6,
                                      "actor.segment_length": 4})
    assert core.predictions == 10 and core.policy.module.num_actions == 14
    assert core.fast_discriminator is None
    explorer = build_explorer(config.network.explorer_arch, 10)
    core.set_explorer_weights(1, _all_in_one_weights(explorer, predict=3))
    labels = core.env.labels
    actions_before = core.env.actions
    for _ in range(4):
        core.step()
    core.flush_grids()
    assert not sink.grid_batches
    # Every step of every env was a prediction of object 3: an episode of no moves each time.
    assert len(sink.episodes) == 4 * 6 and all(e.actions == 0 and e.prediction == 3 for e in sink.episodes)
    assert (actions_before == 0).all()
    segment = sink.segments[0]
    assert (segment.actions == 4 + 3).all() and segment.dones.all()
    assert (segment.rewards[0] == (labels == 3)).all()  # reward 1 exactly where the guess was right
    for episode in sink.episodes:
        assert episode.success == (episode.label == 3) and episode.confident


def test_all_in_one_moves_until_the_action_limit_without_a_prediction():
    core, sink, config = make_core(**{"episode.discriminator": "all-in-one", "actor.num_envs": 2,
                                      "actor.segment_length": 10, "world.max_actions": 20})
    explorer = build_explorer(config.network.explorer_arch, 10)
    core.set_explorer_weights(1, _all_in_one_weights(explorer, predict=None))
    for _ in range(20):
        core.step()
    assert len(sink.episodes) == 2
    assert all(e.actions == 20 and e.prediction == -1 and not e.success and not e.confident for e in sink.episodes)
    made = [s for s in sink.segments]
    assert all((r.actions == 1).all() and not r.rewards.any() for r in made)
    assert made[-1].dones[-1].all() and not made[0].dones.any()


def test_all_in_one_window_explorer_runs_incrementally_like_torch():
    """The fast preset's window explorer with 14 actions: the actor's numpy evaluator samples the
    same actions the torch module would (a scrambled net, so every action is likely)."""
    core, sink, config = make_core(**{"episode.discriminator": "all-in-one", "network.explorer_arch": "window",
                                      "network.discriminator_arch": "sparse", "actor.num_envs": 4,
                                      "actor.segment_length": 8})
    assert core.fast_explorer is not None
    explorer = build_explorer("window", 10)
    generator = torch.Generator().manual_seed(0)
    with torch.no_grad():
        for parameter in explorer.parameters():
            parameter.copy_(torch.randn(parameter.shape, generator=generator) * 0.3)
    core.set_explorer_weights(1, explorer.state_dict())
    for _ in range(16):
        core.step()
    segment = sink.segments[0]
    with torch.no_grad():
        logits, values = explorer(torch.from_numpy(segment.obs.reshape(-1, 1, 60, 60).copy()))
        logprobs = torch.log_softmax(logits, dim=1).numpy()
    actions = segment.actions.reshape(-1)
    np.testing.assert_allclose(segment.logprobs.reshape(-1), logprobs[np.arange(len(actions)), actions], atol=1e-4)
    np.testing.assert_allclose(segment.values.reshape(-1), values.numpy(), atol=1e-4)
    assert actions.max() < 14 and (actions >= 4).any()


def test_a_teacher_names_its_move_in_the_policys_states_until_its_weight_fades():
    core, sink, config = make_core(**{"actor.num_envs": 3, "actor.segment_length": 16, "ppo.teacher": "edge",
                                      "ppo.teacher_updates": 5})
    explorer = build_explorer(config.network.explorer_arch)
    core.set_explorer_weights(4, explorer.state_dict())
    for _ in range(32):
        core.step()
    taught = Segment.decode(*sink.segments[-1].encode())
    assert taught.teacher_actions.shape == (16, 3)
    assert ((taught.teacher_actions >= 0) & (taught.teacher_actions < 4)).all()
    # The policy acts (its moves are sampled, not the teacher's): they differ somewhere.
    assert (taught.teacher_actions != taught.actions).any()
    core.set_explorer_weights(5, explorer.state_dict())  # version 5 of 5: the teacher's weight is 0
    for _ in range(16):
        core.step()
    assert (sink.segments[-1].teacher_actions == -1).all()


def test_without_a_teacher_segments_carry_no_teacher_moves():
    core, sink, config = make_core(**{"actor.num_envs": 2, "actor.segment_length": 8})
    core.set_explorer_weights(1, build_explorer(config.network.explorer_arch).state_dict())
    for _ in range(8):
        core.step()
    assert sink.segments[0].teacher_actions is None
