"""The scripted explorers: random and not-go-back, and the edge follower on mask worlds."""

import numpy as np
import pytest

from common.agents.explorers import make_explorer
from common.agents.scripted_explorers import EdgeFollowerExplorer
from common.sim.grid import CONTACT, CURRENT, FREE, UNEXPLORED
from tests.common.agents.explorer_helpers import MaskWorld, outline, random_grids, square_mask


@pytest.mark.parametrize("name", ["random", "not-go-back"])
def test_seeds_make_random_explorers_reproducible(name):
    grids, positions = random_grids(5, seed=3)
    runs = []
    for _ in range(2):
        explorer = make_explorer(name, 5, seed=42)
        runs.append(np.concatenate([explorer.act(grids, positions) for _ in range(20)]))
    assert np.array_equal(runs[0], runs[1])
    other = make_explorer(name, 5, seed=43)
    assert not np.array_equal(runs[0], np.concatenate([other.act(grids, positions) for _ in range(20)]))


def test_random_covers_all_moves():
    explorer = make_explorer("random", 1, seed=0)
    grids, positions = random_grids(1)
    seen = {int(explorer.act(grids, positions)[0]) for _ in range(200)}
    assert seen == {0, 1, 2, 3}


def test_not_go_back_only_picks_unexplored_neighbours():
    grid = np.full((1, 60, 60), FREE, np.uint8)
    grid[0, 10, 10] = CURRENT
    grid[0, 9, 10] = UNEXPLORED  # up
    grid[0, 10, 9] = UNEXPLORED  # left
    grid[0, 11, 10] = CONTACT  # down
    corner = np.full((1, 60, 60), UNEXPLORED, np.uint8)
    corner[0, 0, 0] = CURRENT
    corner[0, 1, 0] = FREE  # only right is unexplored and in the grid
    none_left = np.full((1, 60, 60), FREE, np.uint8)
    none_left[0, 30, 30] = CURRENT
    grids = np.stack([grid, corner, none_left])
    positions = np.array([[10, 10], [0, 0], [30, 30]])
    explorer = make_explorer("not-go-back", 3, seed=1)
    picks = np.stack([explorer.act(grids, positions) for _ in range(200)])
    assert set(picks[:, 0].tolist()) == {0, 3}
    assert set(picks[:, 1].tolist()) == {1}
    assert set(picks[:, 2].tolist()) == {0, 1, 2, 3}  # nothing unexplored: any move


def _run_edge(world, steps, explorer=None, index=0):
    explorer = explorer or EdgeFollowerExplorer(1)
    explorer.reset(index)
    for _ in range(steps):
        move = explorer.act(world.grid[None], np.array([world.pos]), np.array([index]))[0]
        world.step(int(move))
    return explorer


def _revealed(world, mask):
    edge = outline(mask)
    return np.count_nonzero((world.grid[0] == CONTACT) & edge) / edge.sum()


def test_edge_follower_walks_around_a_square_from_the_border():
    mask = square_mask()
    world = MaskWorld(mask)
    assert world.grid[0][world.pos] == CURRENT
    assert (world.grid[0] == CONTACT).sum() == 1  # the border walk found the square
    _run_edge(world, 140)
    assert _revealed(world, mask) >= 0.9
    assert (world.grid[0][~mask] != CONTACT).all()  # no false contact without noise


def test_edge_follower_starts_without_border_walk_and_seeks_the_object():
    mask = square_mask(top=25, left=22, size=12)
    world = MaskWorld(mask, start=(3, 50), start_on_border=False)
    _run_edge(world, 200)
    assert _revealed(world, mask) >= 0.9


def test_edge_follower_as_a_teacher_follows_the_moves_someone_else_made():
    """Kickstarting asks the follower for its move in states a learning policy chose: told the
    move actually made (`observe`), it takes it as its heading and goes on from there. A detour
    can turn it round (the left-hand rule reads the way back as the other direction of travel);
    it then re-treads known contact until its patience sends it on to the unexplored outline."""
    mask = square_mask()
    world = MaskWorld(mask)
    explorer = EdgeFollowerExplorer(1)
    detour = {30: 2, 70: 1, 71: 1}  # the "policy" pulls the finger away twice
    revealed = []
    for step in range(600):
        suggested = int(explorer.act(world.grid[None], np.array([world.pos]), np.array([0]))[0])
        made = detour.get(step, suggested)
        world.step(made)
        explorer.observe(np.array([made]), np.array([0]))
        assert explorer._states[0].heading == made
        revealed.append(_revealed(world, mask))
    assert revealed[100] < revealed[300] and revealed[-1] >= 0.9
    assert (world.grid[0][~mask] != CONTACT).all()
    with pytest.raises(ValueError, match="2 moves for 1 environments"):
        explorer.observe(np.array([0, 1]), np.array([0]))


def test_edge_follower_escapes_a_false_contact():
    # The border walk meets a flipped reading at (10, 10), far from the square; the authors'
    # follower would circle that pixel forever.
    mask = square_mask()
    world = MaskWorld(mask, flip_once={(10, 10)})
    assert world.grid[0, 10, 10] == CONTACT
    _run_edge(world, 300)
    assert _revealed(world, mask) >= 0.8


def test_edge_follower_follows_a_concave_shape():
    mask = square_mask(top=18, left=18, size=24)
    mask[26:34, 18:30] = False  # a notch from the left side
    world = MaskWorld(mask)
    _run_edge(world, 400)
    assert _revealed(world, mask) >= 0.85


def test_edge_follower_is_deterministic_and_per_env():
    mask = square_mask()
    worlds = [MaskWorld(mask), MaskWorld(mask)]
    explorer = EdgeFollowerExplorer(2)
    for _ in range(60):
        grids = np.stack([w.grid for w in worlds])
        positions = np.array([w.pos for w in worlds])
        moves = explorer.act(grids, positions)
        assert moves[0] == moves[1]
        for w, m in zip(worlds, moves):
            w.step(int(m))
    solo = MaskWorld(mask)
    _run_edge(solo, 60)
    assert np.array_equal(solo.grid, worlds[0].grid)
