"""The "posemix" discriminator: its scores are log-likelihoods, its outputs turn with the object."""

from __future__ import annotations

import math

import numpy as np
import torch

from common.nets.networks import build_discriminator, count_parameters
from common.nets.posemix import (CENTRE_CELL, POSEMIX_SHIFTS, POSEMIX_YAWS, posemix_logits_of_sums, shift_blend,
                                 shift_offsets)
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


def _quarter_turned(grid: np.ndarray) -> np.ndarray:
    """`grid` (60, 60) turned a quarter about the centre cell: offsets (di, dj) -> (-dj, di)."""
    rows, cols = np.nonzero(grid != UNEXPLORED)
    turned = np.full_like(grid, UNEXPLORED)
    turned[CENTRE_CELL - (cols - CENTRE_CELL), CENTRE_CELL + (rows - CENTRE_CELL)] = grid[rows, cols]
    return turned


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
    turned = _quarter_turned(grid)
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


def test_shift_blend_moves_by_the_bins_centres():
    whole, blend = shift_blend(1)
    assert whole.tolist() == [0] and blend.tolist() == [[1.0]]  # posemix: no shift at all
    np.testing.assert_allclose(shift_offsets(POSEMIX_SHIFTS), [-2 / 3, 0.0, 2 / 3])
    whole, blend = shift_blend(POSEMIX_SHIFTS)
    assert whole.tolist() == [-1, 0, 1] and blend.shape == (9, 9)
    np.testing.assert_allclose(blend.sum(axis=1), 1.0)
    # Each hypothesised shift is the blend's mean whole-cell shift.
    shifts = np.array([(di, dj) for di in whole for dj in whole], dtype=float)
    expected = np.array([(si, sj) for si in shift_offsets(3) for sj in shift_offsets(3)])
    np.testing.assert_allclose(blend @ shifts, expected, atol=1e-12)


def test_shifted_maps_are_the_unshifted_map_moved_by_a_fraction_of_a_cell():
    module = build_discriminator("posemix-shifts", 10)
    trunk = module.trunk
    with torch.no_grad():
        trunk.templates.copy_(3 * torch.randn(trunk.templates.shape, generator=torch.Generator().manual_seed(9)))
        base = trunk.contact_probability().permute(2, 3, 1, 0).numpy()  # (60, 60, K, R)
        shifted = trunk.shifted_contact_probability().numpy()  # (60, 60, K, R * 9)
    assert shifted.shape == (GRID_SIZE, GRID_SIZE, 10, POSEMIX_YAWS * 9)
    shifted = shifted.reshape(GRID_SIZE, GRID_SIZE, 10, POSEMIX_YAWS, 3, 3)
    np.testing.assert_allclose(shifted[..., 1, 1], base, rtol=1e-6)  # the middle shift is none
    # Shift (+2/3, 0) of a cell: cell i reads 1/3 of the map at i and 2/3 of it at i - 1.
    inner = slice(1, GRID_SIZE - 1)
    np.testing.assert_allclose(shifted[inner, :, :, :, 2, 1],
                               base[inner] / 3 + 2 * base[0:GRID_SIZE - 2] / 3, rtol=1e-5)
    # ...and (0, -2/3): cell j reads 1/3 at j and 2/3 at j + 1.
    np.testing.assert_allclose(shifted[:, inner, :, :, 1, 0],
                               base[:, inner] / 3 + 2 * base[:, 2:] / 3, rtol=1e-5)


def test_shifted_scores_are_the_log_likelihood_of_the_revealed_cells():
    module = build_discriminator("posemix-shifts", 10)
    with torch.no_grad():
        module.trunk.templates.copy_(3 * torch.randn(module.trunk.templates.shape,
                                                     generator=torch.Generator().manual_seed(10)))
        grid = _grid(11)
        scores = module.trunk(torch.from_numpy(grid[None])).numpy()[0]
        p = module.trunk.shifted_contact_probability().numpy()  # (60, 60, K, P)
    contact = (grid[0] == CONTACT)[:, :, None, None]
    free = ((grid[0] == FREE) | (grid[0] == CURRENT))[:, :, None, None]
    expected = (np.log(p) * contact).sum(axis=(0, 1)) + (np.log1p(-p) * free).sum(axis=(0, 1))  # (K, P)
    np.testing.assert_allclose(scores, expected.ravel(), rtol=1e-4, atol=1e-2)


def test_shifts_keep_the_quarter_turn_symmetry():
    """The 3 x 3 shifts turn onto each other under a quarter turn, as the 72 yaws do."""
    module = build_discriminator("posemix-shifts", 10)
    with torch.no_grad():
        module.trunk.templates.copy_(3 * torch.randn(module.trunk.templates.shape,
                                                     generator=torch.Generator().manual_seed(12)))
    module.eval()
    grid = _grid(13)[0]
    turned = _quarter_turned(grid)
    with torch.no_grad():
        logits = module(torch.from_numpy(np.stack((grid, turned))[:, None]))
    np.testing.assert_allclose(logits[0].numpy(), logits[1].numpy(), atol=1e-3)
