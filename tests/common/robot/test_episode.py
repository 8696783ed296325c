"""The runner's grid, kept from readings, is the env's grid: walk, moves, counts, view changes."""

from __future__ import annotations

import numpy as np
import pytest

from common.config.schema import WorldConfig
from common.robot.episode import WALK_MOVES, Bounds, InconsistentReply, RobotEpisode
from common.sim.env import FingerVecEnv, border_walk
from common.sim.grid import MOVE_DELTAS


def test_walk_moves_retrace_the_border_walk():
    cells = [(0, 0)]
    for move in WALK_MOVES:
        cells.append(tuple(int(a + d) for a, d in zip(cells[-1], MOVE_DELTAS[move])))
    assert cells == border_walk()


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_a_mirrored_episode_keeps_the_envs_grid_and_counts(seed):
    """A FingerVecEnv with its own walk against a walkless one read through RobotEpisode."""
    reference = FingerVecEnv(1, "reference", WorldConfig(sensor_noise=0.05))
    driven = FingerVecEnv(1, "reference", WorldConfig(sensor_noise=0.05, start_on_border=False))
    try:
        reference.reset(0, seed=seed)
        driven.reset(0, seed=seed)
        mine = RobotEpisode()
        mine.start((0, 0))
        episode = driven.episodes[0]
        for move in WALK_MOVES:  # the runner commands the walk; the driver's env reads each cell
            contact, _ = episode.step(move)
            mine.read(move, contact, (episode.row, episode.col), counted=False)
            if contact:
                break
        assert np.array_equal(mine.grid, reference.grids[0])
        assert (mine.actions, mine.explored) == (0, 0)
        rng = np.random.default_rng(seed)
        for _ in range(300):
            move = int(rng.integers(4))
            if mine.reachable(move):
                contact, _ = episode.step(move)
                mine.read(move, contact, (episode.row, episode.col))
            else:
                mine.blocked_move()
            reference.step(np.array([move]))
            assert np.array_equal(mine.grid, reference.grids[0])
            assert mine.view_changed == bool(reference.view_changed[0])
        assert (mine.actions, mine.explored) == (reference.episodes[0].actions, reference.episodes[0].explored)
        assert len(mine.grid_sequence()) == 300
    finally:
        reference.close()
        driven.close()


def test_a_reply_at_the_wrong_cell_is_inconsistent():
    episode = RobotEpisode()
    episode.start((0, 0))
    with pytest.raises(InconsistentReply, match="a stuck finger"):
        episode.read(2, False, (0, 0))  # free, but the finger did not move
    with pytest.raises(InconsistentReply):
        episode.read(2, True, (1, 0))  # contact, but the finger entered the cell


def test_bounds_keep_moves_inside_the_workspace():
    bounds = Bounds.parse("0,0,10,20")
    episode = RobotEpisode(bounds)
    episode.start((10, 20))
    assert not episode.reachable(2) and not episode.reachable(1) and episode.reachable(0)
    with pytest.raises(ValueError, match="four integers"):
        Bounds.parse("1,2,3")
    with pytest.raises(InconsistentReply, match="outside the workspace"):
        RobotEpisode(bounds).start((11, 0))
