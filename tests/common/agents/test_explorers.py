"""Every declared explorer, built by name: valid moves for any batch, and unknown names refused."""

import numpy as np
import pytest

from common.agents.explorers import make_explorer
from common.registry import EXPLORERS
from tests.common.agents.explorer_helpers import FakeDiscriminator, FixedPolicy, random_grids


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


def test_unknown_names_are_refused():
    with pytest.raises(ValueError, match="unknown explorer"):
        make_explorer("greedy", 1)
