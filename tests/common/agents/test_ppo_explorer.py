"""The learned explorer: the known-contact rule, leaving greedy cycles, sampling, checkpoints."""

import numpy as np
import pytest
import torch

from common.agents.explorers import make_explorer
from common.agents.ppo_explorer import PPOExplorer
from common.nets.checkpoint import CheckpointMeta, save_checkpoint
from common.nets.networks import build_explorer
from common.sim.grid import CONTACT, CURRENT, FREE, UNEXPLORED
from tests.common.agents.explorer_helpers import FixedPolicy, random_grids


def test_ppo_deterministic_skips_known_contact_and_walls():
    policy = FixedPolicy([3.0, 2.0, 1.0, 0.0])  # up > right > down > left
    explorer = PPOExplorer(4, module=policy, device="cpu", deterministic=True)
    free = np.full((1, 60, 60), UNEXPLORED, np.uint8)
    free[0, 30, 30] = CURRENT
    up_contact = free.copy()
    up_contact[0, 29, 30] = CONTACT
    both = up_contact.copy()
    both[0, 30, 31] = CONTACT
    top = np.full((1, 60, 60), UNEXPLORED, np.uint8)
    top[0, 0, 30] = CURRENT
    grids = np.stack([free, up_contact, both, top])
    positions = np.array([[30, 30], [30, 30], [30, 30], [0, 30]])
    assert explorer.act(grids, positions).tolist() == [0, 1, 2, 1]
    # walled in by contact everywhere: the most probable in-grid move
    closed = free.copy()
    for r, c in [(29, 30), (30, 31), (31, 30), (30, 29)]:
        closed[0, r, c] = CONTACT
    assert explorer.act(closed[None], np.array([[30, 30]]))[0] == 0
    np.testing.assert_allclose(explorer.policy(closed[None])[0].sum(axis=1), 1.0)


def test_ppo_greedy_draws_a_move_when_an_observation_comes_back():
    # The policy sees only the grid with its marker: a greedy policy that meets the same
    # observation again would repeat itself forever, so that move is drawn from its softmax.
    policy = FixedPolicy([1.0, 0.9, 0.8, 0.7])  # up is the most probable, not by much
    explorer = PPOExplorer(2, module=policy, device="cpu", deterministic=True, seed=3)
    grid = np.full((1, 1, 60, 60), UNEXPLORED, np.uint8)
    grid[0, 0, 30, 30] = CURRENT
    at = np.array([[30, 30]])
    moves = [int(explorer.act(grid, at, np.array([0]))[0]) for _ in range(60)]
    assert moves[0] == 0  # the first time: the most probable move
    assert set(moves[1:]) == {0, 1, 2, 3}  # after that, drawn
    assert explorer.loop_escapes.tolist() == [59, 0]
    # the other environment has not met this observation: its most probable move
    assert explorer.act(grid, at, np.array([1]))[0] == 0
    # a new observation in the same episode: the most probable move again
    other = grid.copy()
    other[0, 0, 31, 30] = FREE
    assert explorer.act(other, at, np.array([0]))[0] == 0
    # a new episode forgets what the last one met
    explorer.reset(0)
    assert explorer.loop_escapes[0] == 0 and explorer.act(grid, at, np.array([0]))[0] == 0
    # the plain greedy policy, for comparison, repeats itself
    plain = PPOExplorer(1, module=policy, device="cpu", deterministic=True, escape_loops=False)
    assert {int(plain.act(grid, at)[0]) for _ in range(20)} == {0}
    assert plain.loop_escapes.tolist() == [0]
    # sampling (training) draws every move anyway and keeps no memory
    sampled = PPOExplorer(1, module=policy, device="cpu", deterministic=False, seed=0)
    assert not sampled.escape_loops


def test_ppo_sampling():
    explorer = PPOExplorer(2, module=FixedPolicy([-20.0, -20.0, 5.0, 5.0]), device="cpu",
                           deterministic=False, seed=5)
    grids = np.full((2, 1, 60, 60), UNEXPLORED, np.uint8)
    grids[:, 0, 30, 30] = CURRENT
    positions = np.array([[30, 30], [30, 30]])
    draws = np.concatenate([explorer.act(grids, positions) for _ in range(100)])
    assert set(draws.tolist()) == {2, 3}
    again = PPOExplorer(2, module=FixedPolicy([-20.0, -20.0, 5.0, 5.0]), device="cpu",
                        deterministic=False, seed=5)
    assert np.array_equal(draws, np.concatenate([again.act(grids, positions) for _ in range(100)]))
    # sampling, unlike evaluation, does not skip a known contact
    grids[:, 0, 31, 30] = CONTACT
    towards_contact = PPOExplorer(2, module=FixedPolicy([-20.0, -20.0, 20.0, -20.0]), device="cpu",
                                  deterministic=False, seed=5)
    assert towards_contact.act(grids, positions).tolist() == [2, 2]


def test_ppo_from_checkpoint(tmp_path):
    torch.manual_seed(0)
    module = build_explorer("tiny")
    meta = CheckpointMeta(kind="explorer", arch="tiny", object_set="reference", object_fingerprint="fp",
                          num_classes=10, version=3, steps=0)
    path = save_checkpoint(tmp_path / "explorer.pt", module, meta)
    explorer = make_explorer("ppo", 2, checkpoint=str(path), device="cpu")
    assert isinstance(explorer, PPOExplorer) and explorer.meta.version == 3
    grids, positions = random_grids(2)
    moves = explorer.act(grids, positions)
    assert np.all((moves >= 0) & (moves < 4))
    with pytest.raises(ValueError, match="checkpoint"):
        make_explorer("ppo", 2)
