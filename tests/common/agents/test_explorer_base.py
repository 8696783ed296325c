"""What every explorer checks of its inputs, and the neighbour helpers the rules share."""

import numpy as np
import pytest

from common.agents.explorer_base import neighbour_values
from common.agents.explorers import make_explorer
from common.sim.grid import CONTACT, FREE, UNEXPLORED
from tests.common.agents.explorer_helpers import random_grids


def test_bad_inputs_are_refused():
    explorer = make_explorer("random", 2, seed=0)
    grids, positions = random_grids(3)
    with pytest.raises(ValueError):
        explorer.act(grids, positions)  # 3 rows for 2 envs without indices
    with pytest.raises(ValueError):
        explorer.act(grids[:2], positions[:2], indices=np.array([0, 2]))


def test_neighbour_values():
    grid = np.full((1, 1, 60, 60), UNEXPLORED, np.uint8)
    grid[0, 0, 0, 1] = CONTACT
    grid[0, 0, 1, 0] = FREE
    values = neighbour_values(grid, np.array([[0, 0]]))
    assert values.tolist() == [[-1, CONTACT, FREE, -1]]
