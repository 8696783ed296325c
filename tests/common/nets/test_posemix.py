"""The "posemix" discriminator: its scores are log-likelihoods, its outputs turn with the object."""

from __future__ import annotations

import math

import numpy as np
import torch

from common.nets.networks import build_discriminator, count_parameters
from common.nets.posemix import CENTRE_CELL, POSEMIX_YAWS, posemix_logits_of_sums
from common.sim.grid import CONTACT, CURRENT, FREE, GRID_SIZE, UNEXPLORED


def _grid(seed: int, radius: int = 25) -> np.ndarray:
    """A grid of a few free and contact cells, all within `radius` cells of the centre, and the
    finger's marker on one of the free ones."""
    rng = np.random.default_rng(seed)
    grid = np.full((GRID_SIZE, GRID_SIZE), UNEXPLORED, dtype=np.uint8)
    offsets = rng.integers(-radius, radius + 1, size=(150, 2))
    offsets = offsets[np.hypot(offsets[:, 0], offsets[:, 1]) <= radius]
    cells = offsets + CENTRE_CELL
    grid[cells[:, 0], cells[:, 1]] = np.where(np.hypot(offsets[:, 0], offsets[:, 1]) < 10, CONTACT, FREE)
    free = np.argwhere(grid == FREE)
    grid[tuple(free[0])] = CURRENT
    return grid[None]


def _trained_looking(seed: int) -> torch.nn.Module:
    """Templates that differ from object to object and from direction to direction."""
    module = build_discriminator("posemix", 10)
    generator = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        module.trunk.templates.copy_(3 * torch.randn(module.trunk.templates.shape, generator=generator))
        module.head.log_beta.fill_(math.log(0.7))
        module.head.bias.copy_(torch.randn(10, generator=generator))
    return module.eval()


def test_scores_are_the_log_likelihood_of_the_revealed_cells():
    module = _trained_looking(0)
    grid = _grid(1)
    with torch.no_grad():
        scores = module.trunk(torch.from_numpy(grid[None])).numpy()[0]
        p = module.trunk.contact_probability().numpy()  # (R, K, 60, 60)
    contact = grid[0] == CONTACT
    free = (grid[0] == FREE) | (grid[0] == CURRENT)  # the marker reads as free
    expected = (np.log(p) * contact).sum(axis=(2, 3)) + (np.log1p(-p) * free).sum(axis=(2, 3))  # (R, K)
    np.testing.assert_allclose(scores.reshape(10, POSEMIX_YAWS), expected.T, rtol=1e-4, atol=1e-3)
    # An unexplored grid says nothing: every hypothesis scores 0 and the classes follow the bias.
    empty = torch.full((1, 1, GRID_SIZE, GRID_SIZE), UNEXPLORED, dtype=torch.uint8)
    with torch.no_grad():
        assert torch.count_nonzero(module.trunk(empty)) == 0
        np.testing.assert_allclose(torch.softmax(module(empty), 1).numpy(),
                                   torch.softmax(module.head.bias, 0).numpy()[None], atol=1e-6)


def test_outputs_do_not_change_when_the_grid_turns_a_quarter_about_the_centre():
    """72 yaws include the quarter turns, and a quarter turn maps cells onto cells, so the mixture
    over yaws is the same for a grid and for it turned about the centre cell."""
    module = _trained_looking(2)
    grid = _grid(3)[0]
    rows, cols = np.nonzero(grid != UNEXPLORED)
    turned = np.full_like(grid, UNEXPLORED)
    # (di, dj) -> (-dj, di): a quarter turn of the offsets from the centre cell.
    turned[CENTRE_CELL - (cols - CENTRE_CELL), CENTRE_CELL + (rows - CENTRE_CELL)] = grid[rows, cols]
    with torch.no_grad():
        logits = module(torch.from_numpy(np.stack((grid, turned))[:, None]))
    np.testing.assert_allclose(logits[0].numpy(), logits[1].numpy(), atol=1e-3)
    # ...and the grid does matter: a different grid gives different outputs.
    with torch.no_grad():
        other = module(torch.from_numpy(_grid(4)[None]))
    assert np.abs(other[0].numpy() - logits[0].numpy()).max() > 0.1


def test_numpy_head_matches_the_torch_head():
    module = _trained_looking(5)
    scores = torch.randn(7, 10 * POSEMIX_YAWS) * 20
    with torch.no_grad():
        expected = module.head(scores).numpy()
    got = posemix_logits_of_sums(scores.numpy(), float(module.head.log_beta.detach().exp()), module.head.bias.detach().numpy(), 10)
    np.testing.assert_allclose(got, expected, rtol=1e-5, atol=1e-4)


def test_it_learns_and_stays_small():
    """A few Adam steps on two objects' synthetic grids separate them: the templates learn."""
    module = build_discriminator("posemix", 2)
    assert count_parameters(module) < 80_000  # two templates of 60 x 60, a floor, beta and biases
    small, large = _grid(6, radius=25), _grid(7, radius=25)
    # Object 0: contact within 6 cells of the centre; object 1: within 14.
    for grid, reach in ((small, 6), (large, 14)):
        offsets = np.argwhere(grid[0] != UNEXPLORED) - CENTRE_CELL
        inside = np.hypot(offsets[:, 0], offsets[:, 1]) < reach
        cells = offsets + CENTRE_CELL
        grid[0, cells[:, 0], cells[:, 1]] = np.where(inside, CONTACT, FREE)
    grids = torch.from_numpy(np.stack((small, large)))
    labels = torch.tensor([0, 1])
    optimizer = torch.optim.Adam(module.parameters(), lr=0.05)
    for _ in range(60):
        loss = torch.nn.functional.cross_entropy(module(grids), labels)
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
    module.eval()
    with torch.no_grad():
        assert module(grids).argmax(1).tolist() == [0, 1]
