"""What the explorer tests share: a tiny mask world with the grid's update rules, grids,
a deterministic discriminator and a policy of fixed logits."""

import numpy as np
import torch
from torch import nn

from common.sim.grid import CONTACT, CURRENT, FREE, UNEXPLORED, next_cell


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
