import numpy as np
import pytest
import torch
from torch import nn

from common.nets.checkpoint import CheckpointMeta, save_checkpoint
from common.agents.explorers import (
    EdgeFollowerExplorer,
    InfoGainExplorer,
    PPOExplorer,
    entropy,
    make_explorer,
    neighbour_values,
)
from common.sim.grid import CONTACT, CURRENT, FREE, UNEXPLORED, next_cell, strip_marker
from common.nets.networks import build_explorer
from common.registry import EXPLORERS


# ----------------------------------------------------------------------------- a tiny world
class MaskWorld:
    """The grid update rules over a boolean object mask; `flip_once` cells give one false reading."""

    def __init__(self, mask, start=(0, 0), start_on_border=True, flip_once=()):
        self.mask = np.asarray(mask, dtype=bool)
        self.flip_once = set(flip_once)
        self.grid = np.full((1, 60, 60), UNEXPLORED, dtype=np.uint8)
        self.pos = start
        self.grid[0][start] = CURRENT
        self.readings = 0
        if start_on_border:
            move = 2
            while True:
                if not self.step(move):
                    break
                move = 1 if move == 2 else 2

    def touches(self, cell):
        self.readings += 1
        value = bool(self.mask[cell])
        if cell in self.flip_once:
            self.flip_once.discard(cell)
            value = not value
        return value

    def step(self, move):
        """True when the finger moved."""
        target = next_cell(*self.pos, move)
        if target == self.pos:
            return False
        if self.touches(target):
            self.grid[0][target] = CONTACT
            return False
        self.grid[0][self.pos] = FREE
        self.grid[0][target] = CURRENT
        self.pos = target
        return True


def square_mask(top=20, left=20, size=15):
    mask = np.zeros((60, 60), dtype=bool)
    mask[top:top + size, left:left + size] = True
    return mask


def outline(mask):
    padded = np.pad(mask, 1)
    interior = padded[:-2, 1:-1] & padded[2:, 1:-1] & padded[1:-1, :-2] & padded[1:-1, 2:]
    return mask & ~interior


def random_grids(n, seed=0):
    rng = np.random.default_rng(seed)
    grids = np.full((n, 1, 60, 60), UNEXPLORED, dtype=np.uint8)
    positions = rng.integers(0, 60, size=(n, 2))
    positions[0] = (0, 0)
    if n > 1:
        positions[1] = (59, 59)
    for g, (r, c) in zip(grids, positions):
        cells = rng.integers(0, 60, size=(300, 2))
        g[0, cells[:150, 0], cells[:150, 1]] = CONTACT
        g[0, cells[150:, 0], cells[150:, 1]] = FREE
        g[0, r, c] = CURRENT
    return grids, positions


class FakeDiscriminator:
    """A deterministic test double: logits are fixed per-cell weights summed over contact and over
    free cells, so that every pixel moves the distribution in its own way."""

    num_classes = 3

    def __init__(self):
        rng = np.random.default_rng(1234)
        self.w_contact = rng.normal(0.0, 0.8, size=(3, 60, 60))
        self.w_free = rng.normal(0.0, 0.8, size=(3, 60, 60))
        self.calls = 0
        self.rows = 0

    def predict_proba(self, grids):
        self.calls += 1
        self.rows += len(grids)
        assert not (grids == CURRENT).any(), "the discriminator must not see the marker"
        contact = (grids[:, 0] == CONTACT).astype(np.float64)
        free = (grids[:, 0] == FREE).astype(np.float64)
        logits = np.einsum("brc,krc->bk", contact, self.w_contact) + np.einsum("brc,krc->bk", free, self.w_free)
        e = np.exp(logits - logits.max(axis=1, keepdims=True))
        return e / e.sum(axis=1, keepdims=True)


class FixedPolicy(nn.Module):
    """An explorer module whose logits are a parameter (the same for every grid)."""

    def __init__(self, logits):
        super().__init__()
        self.logits = nn.Parameter(torch.tensor(logits, dtype=torch.float32))

    def forward(self, x):
        b = x.shape[0]
        return self.logits.expand(b, 4), torch.zeros(b)


# ----------------------------------------------------------------------------- all explorers
def _make(name, n, seed=0):
    kwargs = {}
    if name == "info-gain":
        kwargs["discriminator"] = FakeDiscriminator()
    if name == "ppo":
        kwargs["device"] = "cpu"
        return make_explorer(name, n, seed=seed, module=FixedPolicy([0.1, 0.2, 0.3, 0.4]), **kwargs)
    return make_explorer(name, n, seed=seed, **kwargs)


@pytest.mark.parametrize("name", EXPLORERS.names())
def test_valid_moves_for_a_varied_batch(name):
    grids, positions = random_grids(6)
    explorer = _make(name, 8)
    for index in range(8):
        explorer.reset(index)
    moves = explorer.act(grids, positions)
    assert moves.shape == (6,) and moves.dtype == np.int64
    assert np.all((moves >= 0) & (moves < 4))
    moves = explorer.act(grids[:3], positions[:3], indices=np.array([7, 2, 5]))
    assert moves.shape == (3,) and np.all((moves >= 0) & (moves < 4))
    assert explorer.act(grids[:0], positions[:0], np.zeros(0, np.int64)).shape == (0,)


def test_bad_inputs_are_refused():
    explorer = make_explorer("random", 2, seed=0)
    grids, positions = random_grids(3)
    with pytest.raises(ValueError):
        explorer.act(grids, positions)  # 3 rows for 2 envs without indices
    with pytest.raises(ValueError):
        explorer.act(grids[:2], positions[:2], indices=np.array([0, 2]))
    with pytest.raises(ValueError, match="unknown explorer"):
        make_explorer("greedy", 1)


def test_neighbour_values():
    grid = np.full((1, 1, 60, 60), UNEXPLORED, np.uint8)
    grid[0, 0, 0, 1] = CONTACT
    grid[0, 0, 1, 0] = FREE
    values = neighbour_values(grid, np.array([[0, 0]]))
    assert values.tolist() == [[-1, CONTACT, FREE, -1]]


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


# ----------------------------------------------------------------------------- info-gain
def _expected_gain(disc, grid, pos, move):
    base = strip_marker(grid[None])
    target = next_cell(*pos, move)
    w, b = base.copy(), base.copy()
    w[0, 0][target] = CONTACT
    b[0, 0][target] = FREE
    h = lambda p: float(-(p[p > 0] * np.log(p[p > 0])).sum())
    return h(disc.predict_proba(base)[0]) - 0.5 * (h(disc.predict_proba(w)[0]) + h(disc.predict_proba(b)[0]))


def test_info_gain_picks_the_entropy_maximising_move_in_one_call():
    # env 0: finger at (10, 29) beside the vertical midline; env 1: at the centre with some contact;
    # env 2: nothing unexplored around the finger.
    g0 = np.full((1, 60, 60), UNEXPLORED, np.uint8)
    g0[0, 10, 29] = CURRENT
    g0[0, 12, 29] = CONTACT
    g1 = np.full((1, 60, 60), UNEXPLORED, np.uint8)
    g1[0, 29, 30] = CURRENT
    g1[0, 30, 30] = CONTACT  # down is known contact: not a candidate
    g1[0, 5:8, 5] = CONTACT
    g1[0, 20:22, 0:3] = FREE
    g2 = np.full((1, 60, 60), FREE, np.uint8)
    g2[0, 30, 30] = CURRENT
    grids = np.stack([g0, g1, g2])
    positions = np.array([[10, 29], [29, 30], [30, 30]])

    disc = FakeDiscriminator()
    explorer = InfoGainExplorer(3, discriminator=disc, seed=0)
    moves = explorer.act(grids, positions)
    assert disc.calls == 1  # every hypothetical grid of every env in one call
    assert disc.rows == 3 + 2 * (4 + 3)

    gains = explorer.last_gains
    check = FakeDiscriminator()
    for row in range(2):
        expected = {m: _expected_gain(check, grids[row, ], tuple(positions[row]), m) for m in range(4)
                    if neighbour_values(grids[row:row + 1], positions[row:row + 1])[0, m] == UNEXPLORED}
        for m, value in expected.items():
            assert gains[row, m] == pytest.approx(value, abs=1e-9)
        best = max(expected, key=lambda m: expected[m])
        assert len({round(v, 9) for v in expected.values()}) > 1  # the test is not a tie
        assert moves[row] == best
    assert np.isnan(gains[1, 2])  # the known contact cell is no candidate
    assert np.isnan(gains[2]).all() and 0 <= moves[2] < 4


def test_info_gain_needs_a_discriminator():
    with pytest.raises(ValueError, match="discriminator"):
        make_explorer("info-gain", 2)


def test_entropy():
    p = np.array([[0.5, 0.5, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 0.0], [2.0, 2.0, 0.0]])
    h = entropy(p)
    assert h[0] == pytest.approx(np.log(2)) and h[1] == 0.0 and np.isnan(h[2])
    assert h[3] == pytest.approx(np.log(2))


# ----------------------------------------------------------------------------- edge follower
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


# ----------------------------------------------------------------------------- ppo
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
    np.testing.assert_allclose(explorer.last_probs.sum(axis=1), 1.0)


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


def test_ppo_set_weights_and_sampling():
    explorer = PPOExplorer(2, module=FixedPolicy([0.0, 0.0, 0.0, 0.0]), device="cpu",
                           deterministic=False, seed=5)
    explorer.set_weights({"logits": torch.tensor([-20.0, -20.0, 5.0, 5.0])})
    grids = np.full((2, 1, 60, 60), UNEXPLORED, np.uint8)
    grids[:, 0, 30, 30] = CURRENT
    positions = np.array([[30, 30], [30, 30]])
    draws = np.concatenate([explorer.act(grids, positions) for _ in range(100)])
    assert set(draws.tolist()) == {2, 3}
    again = PPOExplorer(2, module=FixedPolicy([-20.0, -20.0, 5.0, 5.0]), device="cpu",
                        deterministic=False, seed=5)
    assert np.array_equal(draws, np.concatenate([again.act(grids, positions) for _ in range(100)]))
    # sampling, unlike evaluation, does not skip a known contact unless asked
    grids[:, 0, 31, 30] = CONTACT
    explorer.set_weights({"logits": torch.tensor([-20.0, -20.0, 20.0, -20.0])})
    assert explorer.act(grids, positions).tolist() == [2, 2]
    skipping = PPOExplorer(2, module=FixedPolicy([-20.0, -20.0, 20.0, -10.0]), device="cpu",
                           deterministic=False, skip_blocked=True, seed=0)
    assert skipping.act(grids, positions).tolist() == [3, 3]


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
