"""PPO: the sparse reward, GAE against hand-computed values, and the learner on a bandit."""

from __future__ import annotations

import dataclasses
import io

import numpy as np
import pytest
import torch
import torch.nn as nn
import torch.nn.functional as F

from common.config.schema import PPOConfig
from common.transport.messages import Segment
from common.training.ppo import (
    MIN_LR_FRACTION,
    PolicyActor,
    PPOLearner,
    compute_gae,
    confidence_reward,
    explained_variance,
)


class TinyExplorer(nn.Module):
    """A few hundred parameters: the grid pooled to 6x6, one hidden layer, actor and critic heads."""

    def __init__(self):
        super().__init__()
        self.hidden = nn.Linear(36, 16)
        self.policy = nn.Linear(16, 4)
        self.value_head = nn.Linear(16, 1)
        self.batch_sizes: list[int] = []

    def forward(self, grids):
        self.batch_sizes.append(int(grids.shape[0]))
        x = F.adaptive_avg_pool2d(grids.float() / 255.0, 6).flatten(1)
        h = torch.tanh(self.hidden(x))
        return self.policy(h), self.value_head(h).squeeze(-1)


def random_grids(rng, *shape):
    return rng.choice(np.array([0, 63, 127, 255], dtype=np.uint8), size=(*shape, 1, 60, 60))


def bandit_segment(actor: PolicyActor, rng, num_steps=16, num_envs=4) -> Segment:
    """One-step episodes: action 2 earns 1, every other action 0."""
    obs = random_grids(rng, num_steps, num_envs)
    actions, logprobs, values = actor.act(obs.reshape(-1, 1, 60, 60))
    actions = actions.reshape(num_steps, num_envs)
    return Segment(
        obs=obs,
        actions=actions,
        logprobs=logprobs.reshape(num_steps, num_envs),
        values=values.reshape(num_steps, num_envs),
        rewards=(actions == 2).astype(np.float32),
        dones=np.ones((num_steps, num_envs), dtype=bool),
        bootstrap_values=np.zeros(num_envs, dtype=np.float32),
        bootstrap_dones=np.ones(num_envs, dtype=bool),
    )


def probability_of(actor: PolicyActor, grids, action: int) -> float:
    return float(actor.probabilities(grids)[:, action].mean())


@pytest.fixture(autouse=True)
def _seed():
    torch.manual_seed(0)


# --- reward ----------------------------------------------------------------------------------------


def test_confidence_reward_pays_confident_ends_and_with_correct_only_right_ones():
    confident = np.array([0.5, 0.98, 0.981, 1.0]) > 0.98  # as the actor decides
    rewards = confidence_reward(confident)
    assert rewards.dtype == np.float32
    np.testing.assert_array_equal(rewards, [0, 0, 1, 1])
    np.testing.assert_array_equal(confidence_reward(confident, np.array([True, True, False, True])), [0, 0, 0, 1])


# --- GAE -----------------------------------------------------------------------------------------


def test_gae_matches_hand_computed_two_env_example():
    # gamma = lambda = 0.5, so gamma * lambda = 0.25.
    # env 0: an episode ends at step 1 (reward 1), a new one runs steps 2.. and is bootstrapped
    #   t=2: delta = 0 + 0.5*4 - 3 = -1             adv = -1
    #   t=1: delta = 1 + 0 (done) - 2 = -1          adv = -1      (nothing flows back from t=2)
    #   t=0: delta = 0 + 0.5*2 - 1 = 0              adv = 0 + 0.25*(-1) = -0.25
    # env 1: the episode ends at the last step, so the bootstrap value 10 is ignored
    #   t=2: delta = 0 + 0 - 2 = -2                 adv = -2
    #   t=1: delta = 0 + 0.5*2 - 1 = 0              adv = 0 + 0.25*(-2) = -0.5
    #   t=0: delta = 1 + 0.5*1 - 0.5 = 1            adv = 1 + 0.25*(-0.5) = 0.875
    rewards = np.array([[0, 1], [1, 0], [0, 0]], dtype=np.float32)
    values = np.array([[1, 0.5], [2, 1], [3, 2]], dtype=np.float32)
    dones = np.array([[False, False], [True, False], [False, True]])
    advantages, returns = compute_gae(
        rewards, values, dones, np.array([4.0, 10.0]), gamma=0.5, gae_lambda=0.5,
        bootstrap_dones=np.array([False, True]),
    )
    assert advantages.dtype == np.float32 and returns.dtype == np.float32
    np.testing.assert_allclose(advantages, [[-0.25, 0.875], [-1, -0.5], [-1, -2]], atol=1e-6)
    np.testing.assert_allclose(returns, [[0.75, 1.375], [1, 0.5], [2, 0]], atol=1e-6)
    # The same without bootstrap_dones: dones[-1] alone already stops env 1's bootstrap.
    again, _ = compute_gae(rewards, values, dones, np.array([4.0, 10.0]), 0.5, 0.5)
    np.testing.assert_allclose(again, advantages)


def test_gae_with_lambda_one_is_discounted_monte_carlo_return():
    rewards = np.array([[1.0], [0.0], [2.0]])
    values = np.array([[0.3], [0.7], [-0.2]])
    _, returns = compute_gae(rewards, values, np.zeros((3, 1), bool), np.array([5.0]), 0.9, 1.0)
    expected = [1 + 0.9 * 0 + 0.81 * 2 + 0.729 * 5, 0 + 0.9 * 2 + 0.81 * 5, 2 + 0.9 * 5]
    np.testing.assert_allclose(returns[:, 0], expected, rtol=1e-6)
    # bootstrap_dones alone cuts the bootstrap of the last step.
    _, cut = compute_gae(rewards, values, np.zeros((3, 1), bool), np.array([5.0]), 0.9, 1.0, np.array([True]))
    np.testing.assert_allclose(cut[:, 0], [1 + 0.81 * 2, 0.9 * 2, 2], rtol=1e-6)


def test_explained_variance():
    targets = np.array([1.0, 2.0, 3.0])
    assert explained_variance(targets, targets) == pytest.approx(1.0)
    assert explained_variance(np.zeros(3), targets) == pytest.approx(1 - np.var(targets) / np.var(targets))
    assert np.isnan(explained_variance(np.zeros(3), np.ones(3)))


# --- actor -------------------------------------------------------------------------------------------


def test_policy_actor_shapes_logprobs_and_weights():
    rng = np.random.default_rng(0)
    grids = random_grids(rng, 5)
    actor = PolicyActor(TinyExplorer(), "cpu")
    actions, logprobs, values = actor.act(grids)
    assert actions.shape == (5,) and actions.dtype == np.int64
    assert logprobs.shape == (5,) and logprobs.dtype == np.float32
    assert values.shape == (5,) and values.dtype == np.float32
    probabilities = actor.probabilities(grids)
    np.testing.assert_allclose(np.log(probabilities[np.arange(5), actions]), logprobs, rtol=1e-5)
    np.testing.assert_allclose(actor.value(grids), values)
    greedy, _, _ = actor.act(grids, deterministic=True)
    np.testing.assert_array_equal(greedy, probabilities.argmax(axis=1))

    other = TinyExplorer()
    actor.set_weights({k: v.numpy() for k, v in other.state_dict().items()})  # numpy weights, as on the wire
    np.testing.assert_allclose(actor.value(grids), other(torch.from_numpy(grids))[1].detach().numpy(), rtol=1e-6)


# --- learner -----------------------------------------------------------------------------------------


def test_ppo_learns_the_bandit():
    rng = np.random.default_rng(0)
    module = TinyExplorer()
    actor = PolicyActor(module, "cpu")  # shares the module with the learner, as the in-process runner may
    learner = PPOLearner(module, PPOConfig(learning_rate=3e-3, ent_coef=0.0, anneal_lr=False))
    probe = random_grids(rng, 32)
    before = probability_of(actor, probe, 2)
    for _ in range(8):
        stats = learner.update(bandit_segment(actor, rng))
    after = probability_of(actor, probe, 2)
    assert before < 0.4
    assert after > 0.6, (before, after)
    assert learner.updates == 8 and learner.samples_trained == 8 * 64
    for key in ("policy_loss", "value_loss", "entropy", "approx_kl", "clipfrac",
                "explained_variance", "learning_rate", "num_samples"):
        assert key in stats and isinstance(stats[key], float)
    assert stats["num_samples"] == 64.0


def test_clipping_statistics_are_sane():
    rng = np.random.default_rng(1)
    module = TinyExplorer()
    actor = PolicyActor(module, "cpu")
    # One epoch of one minibatch: the policy is still the acting one, so the ratio is exactly 1.
    fresh = PPOLearner(module, PPOConfig(update_epochs=1, num_minibatches=1))
    stats = fresh.update(bandit_segment(actor, rng))
    assert stats["clipfrac"] == 0.0
    assert abs(stats["approx_kl"]) < 1e-6
    # A large step size and many passes move the policy past the clip range.
    eager = PPOLearner(module, PPOConfig(update_epochs=10, num_minibatches=4, learning_rate=5e-2, anneal_lr=False))
    stats = eager.update(bandit_segment(actor, rng))
    assert 0.0 < stats["clipfrac"] <= 1.0
    assert stats["approx_kl"] > 0.0
    assert stats["entropy"] <= np.log(4) + 1e-6
    # Stale log-probabilities (every ratio e > 1 + clip) are all clipped on the first minibatch.
    stale = bandit_segment(actor, rng)
    stale.logprobs = stale.logprobs - 1.0
    stats = PPOLearner(module, PPOConfig(update_epochs=1, num_minibatches=1)).update(stale)
    assert stats["clipfrac"] == 1.0


def test_update_on_segments_of_different_lengths_and_minibatch_sizes():
    rng = np.random.default_rng(2)
    module = TinyExplorer()
    actor = PolicyActor(module, "cpu")
    segments = [bandit_segment(actor, rng, num_steps=3, num_envs=2), bandit_segment(actor, rng, num_steps=2, num_envs=2)]
    learner = PPOLearner(module, PPOConfig(num_minibatches=4, update_epochs=2))

    # GAE runs per segment: the flattened advantages are each segment's own, joined.
    batch = learner._flatten(segments)
    expected = np.concatenate(
        [compute_gae(s.rewards, s.values, s.dones, s.bootstrap_values, 0.99, 0.95, s.bootstrap_dones)[0].reshape(-1)
         for s in segments]
    )
    np.testing.assert_allclose(batch["advantages"], expected)

    module.batch_sizes.clear()
    stats = learner.update(segments)
    assert stats["num_samples"] == 10.0
    assert module.batch_sizes == [3, 3, 2, 2] * 2  # 10 samples in 4 minibatches, 2 epochs


def test_an_update_stops_between_minibatches_when_asked():
    rng = np.random.default_rng(4)
    module = TinyExplorer()
    actor = PolicyActor(module, "cpu")
    segment = bandit_segment(actor, rng, num_steps=4, num_envs=4)
    learner = PPOLearner(module, PPOConfig(num_minibatches=4, update_epochs=3))
    before = [p.detach().clone() for p in module.parameters()]
    asked = []

    def stop_after_five() -> bool:
        asked.append(1)
        return len(asked) > 5

    module.batch_sizes.clear()
    stats = learner.update(segment, should_stop=stop_after_five)
    assert stats["interrupted"] == 1.0 and stats["minibatches"] == 5.0
    assert len(module.batch_sizes) == 5  # of the 12 minibatches, 5 ran
    assert any(not torch.equal(a, b) for a, b in zip(before, module.parameters()))  # and stay applied
    assert learner.update(segment)["interrupted"] == 0.0


def test_learning_rate_annealing():
    config = PPOConfig(learning_rate=1e-3, total_steps=1000, anneal_lr=True)
    learner = PPOLearner(TinyExplorer(), config)
    assert learner.learning_rate == pytest.approx(1e-3)
    learner.set_progress(250)
    assert learner.learning_rate == pytest.approx(0.75e-3)
    assert learner.env_steps == 250
    learner.set_progress(5000)
    assert learner.learning_rate == pytest.approx(MIN_LR_FRACTION * 1e-3)
    rng = np.random.default_rng(3)
    stats = learner.update(bandit_segment(PolicyActor(learner.module), rng, num_steps=2, num_envs=2))
    assert stats["learning_rate"] == pytest.approx(MIN_LR_FRACTION * 1e-3)

    constant = PPOLearner(TinyExplorer(), dataclasses.replace(config, anneal_lr=False))
    constant.set_progress(999)
    assert constant.learning_rate == pytest.approx(1e-3)


def test_state_dict_round_trip_resumes_counters_weights_and_optimizer():
    rng = np.random.default_rng(4)
    config = PPOConfig(total_steps=10_000)
    learner = PPOLearner(TinyExplorer(), config)
    learner.update(bandit_segment(PolicyActor(learner.module), rng, num_steps=4, num_envs=2))
    learner.update(bandit_segment(PolicyActor(learner.module), rng, num_steps=4, num_envs=2))
    learner.set_progress(4000)

    buffer = io.BytesIO()
    torch.save(learner.state_dict(), buffer)
    buffer.seek(0)
    resumed = PPOLearner(TinyExplorer(), config)
    resumed.load_state_dict(torch.load(buffer, weights_only=True))

    assert (resumed.updates, resumed.env_steps, resumed.samples_trained) == (2, 4000, 16)
    assert resumed.learning_rate == pytest.approx(learner.learning_rate)
    for name, tensor in learner.module.state_dict().items():
        torch.testing.assert_close(resumed.module.state_dict()[name], tensor)
    original_moments = [s["exp_avg"] for s in learner.optimizer.state_dict()["state"].values()]
    resumed_moments = [s["exp_avg"] for s in resumed.optimizer.state_dict()["state"].values()]
    assert len(original_moments) == len(resumed_moments) > 0
    for a, b in zip(original_moments, resumed_moments):
        torch.testing.assert_close(a, b)


def test_update_with_networks_tiny_explorer():
    networks = pytest.importorskip("common.nets.networks")
    rng = np.random.default_rng(5)
    module = networks.build_explorer("tiny")
    actor = PolicyActor(module, "cpu")
    learner = PPOLearner(module, PPOConfig(num_minibatches=2, update_epochs=1))
    stats = learner.update(bandit_segment(actor, rng, num_steps=4, num_envs=2))
    assert np.isfinite(stats["policy_loss"]) and np.isfinite(stats["value_loss"])


def test_kickstarting_pulls_the_policy_to_the_teachers_moves_and_reports_it():
    """With no reward at all, the teacher's cross-entropy alone makes its move the policy's."""
    rng = np.random.default_rng(3)
    module = TinyExplorer()
    actor = PolicyActor(module, "cpu")
    learner = PPOLearner(module, PPOConfig(learning_rate=3e-3, ent_coef=0.0, anneal_lr=False))
    probe = random_grids(rng, 32)
    before = probability_of(actor, probe, 1)
    for _ in range(8):
        rollout = bandit_segment(actor, rng)
        rollout.rewards[:] = 0.0
        rollout.teacher_actions = np.full(rollout.actions.shape, 1, dtype=np.int64)
        rollout.teacher_actions[0] = -1  # steps without a teacher move are left out of the loss
        stats = learner.update(rollout, teacher_weight=1.0)
    assert probability_of(actor, probe, 1) > max(0.6, before + 0.3)
    assert stats["teacher_weight"] == 1.0 and stats["teacher_agreement"] > 0.9
    assert 0.0 < stats["teacher_loss"] < 1.0


def test_without_teacher_weight_or_moves_the_update_is_plain_ppo():
    rng = np.random.default_rng(4)
    rollout = bandit_segment(PolicyActor(TinyExplorer(), "cpu"), rng)
    results = []
    for weight, teacher in ((0.0, np.ones(rollout.actions.shape, dtype=np.int64)), (1.0, None)):
        torch.manual_seed(0)
        module = TinyExplorer()
        learner = PPOLearner(module, PPOConfig(anneal_lr=False))
        stats = learner.update(dataclasses.replace(rollout, teacher_actions=teacher), teacher_weight=weight)
        assert stats["teacher_weight"] == 0.0 and "teacher_loss" not in stats
        results.append([p.detach().clone() for p in module.parameters()])
    torch.manual_seed(0)
    module = TinyExplorer()
    PPOLearner(module, PPOConfig(anneal_lr=False)).update(rollout)
    for params in results:
        assert all(torch.equal(a, b) for a, b in zip(params, module.parameters()))
