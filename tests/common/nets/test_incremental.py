"""The numpy evaluators of common.nets.incremental agree with the torch modules they mirror."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from common.config.schema import WorldConfig
from common.sim.env import FingerVecEnv
from common.sim.grid import UNEXPLORED
from common.nets.incremental import (
    CellChanges,
    CellSums,
    IncrementalDiscriminator,
    IncrementalWindowExplorer,
)
from common.nets.networks import build_discriminator, build_explorer

NUM_ENVS = 6


def _scrambled(module: torch.nn.Module, std: float, seed: int) -> torch.nn.Module:
    """Random weights large enough that every part of the net moves the outputs (a fresh
    explorer's policy head is nearly flat by design, which would hide mistakes)."""
    generator = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for parameter in module.parameters():
            parameter.copy_(torch.randn(parameter.shape, generator=generator) * std)
    return module.eval()


@pytest.fixture
def env():
    # High noise, so that readings flip and cells change from contact back to free and back;
    # short episodes, so that resets happen within the test.
    env = FingerVecEnv(NUM_ENVS, "reference", WorldConfig(sensor_noise=0.05, max_actions=150), seed=3)
    env.reset_all()
    yield env
    env.close()


def _torch_outputs(explorer, discriminator, grids):
    with torch.no_grad():
        x = torch.from_numpy(grids.copy())
        logits, values = explorer(x)
        return logits.numpy(), values.numpy(), torch.softmax(discriminator(x).double(), dim=1).numpy()


@pytest.mark.parametrize("predictions, discriminator_arch",
                         [(0, "sparse"), (10, "sparse"), (0, "posemix"), (0, "posemix-shifts")])
def test_evaluators_follow_real_episodes_exactly(env, predictions, discriminator_arch):
    """Along episodes with walls, noise flips and resets, the running sums give the torch
    modules' outputs, to float32 rounding; for an all-in-one explorer (10 prediction actions
    beside the moves) and for the "posemix" discriminators too."""
    explorer = _scrambled(build_explorer("window", predictions), 0.2, seed=0)
    discriminator = _scrambled(build_discriminator(discriminator_arch, 10), 0.2, seed=1)
    fast_explorer = IncrementalWindowExplorer(NUM_ENVS, explorer)
    fast_discriminator = IncrementalDiscriminator(NUM_ENVS, discriminator)
    fast_explorer.rebuild_all(env.grids)
    fast_discriminator.rebuild_all(env.grids)
    rng = np.random.default_rng(0)
    resets = 0
    for step in range(400):
        if step % 7 == 0:
            logits, values, probs = _torch_outputs(explorer, discriminator, env.grids)
            fast_logits, fast_values = fast_explorer.forward(env.positions)
            assert fast_logits.shape == (NUM_ENVS, 4 + predictions)
            np.testing.assert_allclose(fast_logits, logits, atol=2e-4, rtol=1e-4)
            np.testing.assert_allclose(fast_values, values, atol=2e-4, rtol=1e-4)
            np.testing.assert_allclose(fast_discriminator.predict_proba(np.arange(NUM_ENVS)), probs, atol=1e-5)
            prediction, confidence = fast_discriminator.judge(np.arange(NUM_ENVS))
            np.testing.assert_array_equal(prediction, probs.argmax(axis=1))
            np.testing.assert_allclose(confidence, probs.max(axis=1), atol=1e-5)
        env.step(rng.integers(0, 4, NUM_ENVS))
        changes = CellChanges.of_step(env.changed_cells, env.changed_from, env.grids)
        fast_explorer.follow(changes)
        fast_discriminator.follow(changes)
        ended = np.flatnonzero(env.truncated)
        for index in ended.tolist():
            env.reset(index)
        if len(ended):
            resets += len(ended)
            fast_explorer.rebuild(ended, env.grids)
            fast_discriminator.rebuild(ended, env.grids)
    assert resets >= NUM_ENVS  # every slot went through at least one reset


@pytest.mark.parametrize("predictions", [0, 10])
def test_sampled_moves_follow_the_policy(env, predictions):
    explorer = _scrambled(build_explorer("window", predictions), 0.3, seed=2)
    fast = IncrementalWindowExplorer(NUM_ENVS, explorer)
    fast.rebuild_all(env.grids)
    positions = env.positions
    logits, _ = fast.forward(positions)
    log_probs = logits - np.log(np.exp(logits - logits.max(1, keepdims=True)).sum(1, keepdims=True)) \
        - logits.max(1, keepdims=True)
    rng = np.random.default_rng(1)
    draws = 4000
    counts = np.zeros((NUM_ENVS, 4 + predictions))
    for _ in range(draws):
        moves, chosen, values = fast.act(positions, rng)
        counts[np.arange(NUM_ENVS), moves] += 1
        np.testing.assert_allclose(chosen, log_probs[np.arange(NUM_ENVS), moves], atol=1e-5)
    assert moves.dtype == np.int64 and chosen.dtype == values.dtype == np.float32
    # Each frequency within 4.5 standard errors of its probability.
    probs = np.exp(log_probs)
    tolerance = 4.5 * np.sqrt(probs * (1 - probs) / draws) + 1e-3
    assert np.all(np.abs(counts / draws - probs) <= tolerance)


@pytest.mark.parametrize("first_arch, second_arch", [("sparse", "sparse"), ("sparse", "posemix"), ("posemix", "sparse"),
                                                     ("posemix", "posemix-shifts")])
def test_new_weights_are_taken_on_load(env, first_arch, second_arch):
    first = _scrambled(build_discriminator(first_arch, 10), 0.2, seed=4)
    second = _scrambled(build_discriminator(second_arch, 10), 0.2, seed=5)
    fast = IncrementalDiscriminator(NUM_ENVS, first)
    fast.rebuild_all(env.grids)
    fast.load(second)
    fast.rebuild_all(env.grids)
    with torch.no_grad():
        expected = torch.softmax(second(torch.from_numpy(env.grids.copy())).double(), dim=1).numpy()
    np.testing.assert_allclose(fast.predict_proba(np.arange(NUM_ENVS)), expected, atol=1e-5)


def test_evaluators_refuse_other_architectures():
    with pytest.raises(ValueError, match="'sparse'"):
        IncrementalDiscriminator(2, build_discriminator("tiny", 10))
    with pytest.raises(ValueError, match="'window'"):
        IncrementalWindowExplorer(2, build_explorer("ego"))


def test_cell_table_must_ignore_unexplored_cells():
    table = np.zeros((3, 3600, 4))
    table[1, 5, 0] = 1.0
    with pytest.raises(ValueError, match="unexplored"):
        CellSums(2, table)


def test_changes_of_a_step_name_the_cells_that_changed(env):
    rng = np.random.default_rng(2)
    before = env.grids.copy()
    env.step(rng.integers(0, 4, NUM_ENVS))
    changes = CellChanges.of_step(env.changed_cells, env.changed_from, env.grids)
    assert set(changes.envs.tolist()) == set(np.flatnonzero(env.changed_cells >= 0).tolist())
    for env_index, old_row, new_row in zip(changes.envs, changes.old_rows, changes.new_rows):
        cell = env.changed_cells[env_index]
        assert old_row % 3600 == new_row % 3600 == cell
        assert old_row != new_row  # a change is from one state to another
        if before.reshape(NUM_ENVS, -1)[env_index, cell] == UNEXPLORED:
            assert old_row // 3600 == 1


def test_rebuilding_many_envs_at_once_equals_one_by_one():
    """New weights rebuild every env with one dense product; a reset rebuilds one env from its
    revealed cells. Both must give the same sums."""
    env = FingerVecEnv(12, "reference", WorldConfig(sensor_noise=0.05), seed=5)
    env.reset_all()
    rng = np.random.default_rng(3)
    for _ in range(60):
        env.step(rng.integers(0, 4, 12))
    for module, evaluator in ((build_discriminator("sparse", 10), IncrementalDiscriminator),
                              (build_explorer("window"), IncrementalWindowExplorer)):
        together, one_by_one = evaluator(12, module), evaluator(12, module)
        together.rebuild_all(env.grids)
        for index in range(12):
            one_by_one.rebuild([index], env.grids)
        np.testing.assert_allclose(together.sums.sums, one_by_one.sums.sums, atol=1e-5)
    env.close()


def test_info_gain_over_the_incremental_discriminator_equals_info_gain_over_the_module(env):
    """The guest envs' info-gain explorer weighs each hypothesis as one cell added to its slot's
    sums; along real episodes its gains are those of hypothetical grids through the torch module."""
    from common.agents.discriminators import CNNDiscriminator
    from common.agents.info_gain_explorer import InfoGainExplorer

    module = _scrambled(build_discriminator("sparse", 10), std=0.05, seed=5)
    fast = IncrementalDiscriminator(NUM_ENVS, module)
    fast.rebuild_all(env.grids)
    over_grids = InfoGainExplorer(NUM_ENVS, discriminator=CNNDiscriminator(module, torch.device("cpu")))
    over_slots = InfoGainExplorer(NUM_ENVS, discriminator=fast)
    rng = np.random.default_rng(0)
    slots = np.arange(NUM_ENVS)
    compared = 0
    for _ in range(60):
        expected = over_grids.info_gains(env.grids, env.positions)
        got = over_slots.info_gains(env.grids, env.positions, slots)
        np.testing.assert_array_equal(np.isnan(got), np.isnan(expected))
        known = ~np.isnan(expected)
        np.testing.assert_allclose(got[known], expected[known], rtol=1e-4, atol=1e-5)
        compared += int(known.sum())
        env.step(rng.integers(4, size=NUM_ENVS))
        fast.follow(CellChanges.of_step(env.changed_cells, env.changed_from, env.grids))
    assert compared > 50
    with pytest.raises(ValueError, match="slots"):
        over_slots.info_gains(env.grids, env.positions)
