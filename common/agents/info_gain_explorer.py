"""The info-gain explorer: the move whose reading is expected to say most about the object.

The paper's Info-gain (Sec. IV-C): the move to an unexplored neighbour that maximises
H(p) - (H(p_w) + H(p_b)) / 2 under the discriminator; with no unexplored neighbour, or when all
candidates gain the same, a random one (as the authors do). Over the ``bayes`` discriminator, the
move whose reading has the largest expected reduction of the object entropy under the posterior,
else a step towards the nearest cell whose reading would be informative.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from common.agents.explorer_base import Explorer, neighbour_cells, neighbour_values
from common.sim.grid import CONTACT, FREE, GRID_SHAPE, GRID_SIZE, NUM_MOVES, UNEXPLORED, strip_marker


def entropy(probs: np.ndarray) -> np.ndarray:
    """Shannon entropy (nats) of each row; rows are normalised first, 0 log 0 = 0.

    A row that sums to 0 (ICP: no object matches) has entropy NaN.
    """
    probs = np.asarray(probs, dtype=np.float64)
    total = probs.sum(axis=-1, keepdims=True)
    with np.errstate(invalid="ignore", divide="ignore"):
        p = probs / total
        terms = np.where(p > 0, -p * np.log(np.where(p > 0, p, 1.0)), 0.0)
    h = terms.sum(axis=-1)
    h[(total[..., 0] <= 0) | ~np.isfinite(total[..., 0])] = np.nan
    return h


class InfoGainExplorer(Explorer):
    """The paper's Info-gain: argmax_a H(p) - (H(p_w) + H(p_b)) / 2 over moves to unexplored cells.

    Over a discriminator that keeps a posterior per env slot (``bayes``, which offers
    `reading_information`) it uses that posterior instead of hypothetical grids; see `_act_posterior`.

    p is the discriminator's distribution on the current grid (marker stripped), p_w the one if the
    new pixel turns out contact (255; the finger stays) and p_b if free (0; the finger moves there,
    which the discriminator, blind to the marker, sees as the same cell turned 0). All hypothetical
    grids of all rows go to the discriminator in one predict_proba call.

    Following the authors: an outcome whose distribution is all zeros (ICP: no object matches) is
    left out of the average; with no unexplored neighbour, or when every candidate gains the same,
    the move is random (among the candidates when there are some).
    """

    name = "info-gain"

    # Over a posterior: a reading worth less than this (nats of object entropy) is not worth a move.
    POSTERIOR_MIN_GAIN = 1e-3

    def __init__(self, num_envs: int, seed: int | None = None, discriminator: Any = None):
        super().__init__(num_envs, seed)
        if discriminator is None or not hasattr(discriminator, "predict_proba"):
            raise ValueError("explorer 'info-gain' needs a discriminator (an object with predict_proba)")
        self.discriminator = discriminator
        self.uses_posterior = callable(getattr(discriminator, "reading_information", None))
        # An incremental discriminator (common.nets.incremental) follows each env slot's grid, so
        # a hypothesis is one cell added to the slot's sums, not a whole grid to evaluate.
        self.uses_slots = callable(getattr(discriminator, "predict_proba_with_cell", None))
        self.last_gains: np.ndarray | None = None

    @classmethod
    def from_options(cls, num_envs: int, seed: int | None, *, discriminator: Any = None,
                     **_others: Any) -> InfoGainExplorer:
        return cls(num_envs, seed=seed, discriminator=discriminator)

    def _outcome_probs(self, grids: np.ndarray, indices: np.ndarray | None, rows: np.ndarray,
                       tr: np.ndarray, tc: np.ndarray) -> np.ndarray:
        """(B + 2k, N) probabilities: each grid now, then each candidate (row, target) read as
        contact, then read as free."""
        b, k = len(grids), len(rows)
        if self.uses_slots:
            if indices is None:
                raise ValueError("an info-gain explorer over an incremental discriminator needs the env slots")
            slots, cells = indices[rows], tr * GRID_SIZE + tc
            return np.concatenate((self.discriminator.predict_proba(indices),
                                   self.discriminator.predict_proba_with_cell(slots, cells, CONTACT),
                                   self.discriminator.predict_proba_with_cell(slots, cells, FREE)))
        base = strip_marker(grids)
        hypothetical = np.empty((b + 2 * k, *GRID_SHAPE), dtype=np.uint8)
        hypothetical[:b] = base
        hypothetical[b:b + k] = base[rows]
        hypothetical[b + k:] = base[rows]
        hypothetical[b + np.arange(k), 0, tr, tc] = CONTACT  # white: the new pixel is contact
        hypothetical[b + k + np.arange(k), 0, tr, tc] = FREE  # black: it is free
        return self.discriminator.predict_proba(hypothetical)

    def info_gains(self, grids: np.ndarray, positions: np.ndarray, indices: np.ndarray | None = None) -> np.ndarray:
        """(B, 4) expected information gain of each move; NaN for moves not to an unexplored cell.

        A candidate for which neither outcome has a distribution (all zeros) gains -inf.
        `indices` are the grids' env slots, which an incremental discriminator needs.
        """
        grids = np.asarray(grids)
        positions = np.asarray(positions, dtype=np.int64).reshape(-1, 2)
        b = len(grids)
        values = neighbour_values(grids, positions)
        candidate = values == UNEXPLORED
        gains = np.full((b, NUM_MOVES), np.nan)
        rows, moves = np.nonzero(candidate)
        k = len(rows)
        if k == 0:
            return gains
        targets, _ = neighbour_cells(positions)
        tr = targets[rows, moves, 0]
        tc = targets[rows, moves, 1]
        probs = np.asarray(self._outcome_probs(grids, indices, rows, tr, tc), dtype=np.float64)
        if probs.shape[0] != b + 2 * k:
            raise ValueError(f"discriminator returned {probs.shape[0]} rows for {b + 2 * k} grids")
        h = entropy(probs)
        h_now = np.nan_to_num(h[:b], nan=0.0)  # the same for every move of a row
        h_w, h_b = h[b:b + k], h[b + k:]
        valid_w, valid_b = np.isfinite(h_w), np.isfinite(h_b)
        weight = valid_w.astype(np.float64) + valid_b.astype(np.float64)
        with np.errstate(invalid="ignore", divide="ignore"):
            avg = (np.where(valid_w, h_w, 0.0) + np.where(valid_b, h_b, 0.0)) / weight
        gain = h_now[rows] - avg
        gain[weight == 0] = -np.inf
        gains[rows, moves] = gain
        return gains

    def _act_posterior(self, grids, positions, indices):
        """Moves over a posterior kept per env slot by the discriminator (index = slot).

        Every in-grid move reads its target cell, known or not, so all four are candidates; the
        best is the one whose reading has the largest mutual information with the object (its
        expected reduction of the object entropy). When none is worth `POSTERIOR_MIN_GAIN`, the
        finger walks, by a shortest path that avoids known contact, to the nearest cell that is
        (the most informative among the nearest); with no such cell anywhere, a not-go-back move.
        """
        model = self.discriminator
        targets, inside = neighbour_cells(positions)
        gains = np.full((len(grids), NUM_MOVES), np.nan)
        moves = np.empty(len(grids), dtype=np.int64)
        for i in range(len(grids)):
            slot = int(indices[i])
            flat = targets[i, :, 0] * GRID_SIZE + targets[i, :, 1]
            row = np.where(inside[i], model.reading_information(slot, flat), -np.inf)
            gains[i] = np.where(inside[i], row, np.nan)
            best = float(row.max())
            if best > self.POSTERIOR_MIN_GAIN:
                ties = np.flatnonzero(row >= best - 1e-12)
                moves[i] = ties[self.rng_for(slot).integers(len(ties))] if len(ties) > 1 else ties[0]
                continue
            cells, cell_gains = model.informative_cells(slot, self.POSTERIOR_MIN_GAIN)
            move = _first_move_to_best(grids[i, 0], (int(positions[i, 0]), int(positions[i, 1])), cells, cell_gains)
            if move is None:
                values = neighbour_values(grids[i:i + 1], positions[i:i + 1])
                move = int(self._random_among(values == UNEXPLORED, indices[i:i + 1])[0])
            moves[i] = move
        self.last_gains = gains
        return moves

    def _act(self, grids, positions, indices):
        if self.uses_posterior:
            return self._act_posterior(grids, positions, indices)
        gains = self.info_gains(grids, positions, indices)
        self.last_gains = gains
        candidate = ~np.isnan(gains)
        moves = np.empty(len(grids), dtype=np.int64)
        for i in range(len(grids)):
            options = np.flatnonzero(candidate[i])
            rng = self.rng_for(indices[i])
            if len(options) == 0:
                moves[i] = rng.integers(0, NUM_MOVES)
                continue
            g = gains[i, options]
            finite = np.isfinite(g)
            if len(options) == 1:
                moves[i] = options[0]
            elif (finite.all() and np.ptp(g) <= 1e-12) or not finite.any():
                moves[i] = options[rng.integers(0, len(options))]
            else:
                moves[i] = options[int(np.argmax(np.where(finite, g, -np.inf)))]
        return moves


def _first_move_to_best(grid: np.ndarray, start: tuple[int, int], cells: np.ndarray,
                        cell_gains: np.ndarray) -> int | None:
    """First move of a shortest path from `start` to a move that reads one of `cells` (flat).

    Paths avoid cells known to be contact (a path through unexplored cells may be cut short by a
    contact; the explorer plans again from there). The distance to the nearest target is grown
    outwards from all targets at once, one numpy dilation per step of distance, until it reaches a
    neighbour of `start`; of the neighbours reached first, the one with the most informative
    target among its own neighbours wins. None when no target can be reached.
    """
    if len(cells) == 0:
        return None
    size = grid.shape[0]
    passable = grid != CONTACT
    reached = np.zeros((size, size), dtype=bool)
    reached.flat[np.asarray(cells, dtype=np.int64)] = True  # a target is read by moving into it
    gain_map = np.zeros((size, size))
    gain_map.flat[np.asarray(cells, dtype=np.int64)] = cell_gains
    targets, inside = neighbour_cells(np.array([start]))
    targets, inside = targets[0], inside[0]
    frontier = reached.copy()
    while frontier.any():
        hits = [m for m in range(NUM_MOVES) if inside[m] and reached[targets[m, 0], targets[m, 1]]]
        if hits:
            def value(move: int) -> float:
                r, c = targets[move]
                return float(gain_map[r, c]) if gain_map[r, c] > 0 else float(
                    gain_map[max(r - 1, 0):r + 2, max(c - 1, 0):c + 2].max())
            return int(max(hits, key=value))
        grown = np.zeros_like(frontier)
        grown[1:] |= frontier[:-1]
        grown[:-1] |= frontier[1:]
        grown[:, 1:] |= frontier[:, :-1]
        grown[:, :-1] |= frontier[:, 1:]
        frontier = grown & passable & ~reached
        reached |= frontier
    return None
