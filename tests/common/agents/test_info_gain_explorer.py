"""The info-gain explorer over grids: the entropy-maximising move in one discriminator call.

(Over the Bayes posterior: tests/common/agents/test_bayes.py.)"""

import numpy as np
import pytest

from common.agents.explorer_base import neighbour_values
from common.agents.explorers import make_explorer
from common.agents.info_gain_explorer import InfoGainExplorer, entropy
from common.sim.grid import CONTACT, CURRENT, FREE, UNEXPLORED, next_cell, strip_marker
from tests.common.agents.explorer_helpers import FakeDiscriminator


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
