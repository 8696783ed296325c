"""Exploration policies: where the finger moves next.

One explorer object drives B environments at once. `act(grids, positions, indices)` takes the
explorer's view of each environment (the (1, 60, 60) uint8 grid *with* the current-position marker),
the finger's (row, col), and which environment each row is, and returns one move per row
(0 up = r-1, 1 right = c+1, 2 down = r+1, 3 left = c-1; see `common.sim.grid`). Explorers that keep
per-environment memory are told about a new episode through `reset(index)`.

The policies are the paper's (Sec. IV-C) and its authors':

* ``random``: Random-walk, a uniform random move.
* ``not-go-back``: a random move to an unexplored in-grid neighbour; with none, a uniform random
  move among all four (the authors' fallback).
* ``info-gain``: the move to an unexplored neighbour that maximises
  H(p) - (H(p_w) + H(p_b)) / 2 under the discriminator; with no unexplored neighbour, or when all
  candidates gain the same, a random one (as the authors do). Over the ``bayes`` discriminator,
  the move whose reading has the largest expected reduction of the object entropy under the
  posterior, else a step towards the nearest cell whose reading would be informative.
* ``edge``: contour following, a left-hand wall follower in the manner of the authors' bug-like
  EdgeFollowExplorer, with additions that keep it from circling a false contact forever.
* ``ppo``: a learned policy network; in evaluation its most probable move, skipping moves into
  known contact cells and off the grid (the authors' rule), and drawn from the policy where an
  observation comes back (a greedy cycle).

Each name is declared once, with its aliases, in `common.registry`; each class registers under its
`name` (`@registered`), and `make_explorer` builds whichever a name or alias picks.
"""

from __future__ import annotations

import hashlib
from abc import ABC, abstractmethod
from typing import Any, Mapping

import numpy as np
import torch

from common.registry import EXPLORERS, canonical_explorer_name
from common.sim.grid import (
    CONTACT,
    CURRENT,
    FREE,
    GRID_SHAPE,
    GRID_SIZE,
    MOVE_DELTAS,
    NUM_MOVES,
    UNEXPLORED,
    strip_marker,
)

OFF_GRID = -1  # value reported for a neighbour beyond the border
CENTRE = (GRID_SIZE // 2, GRID_SIZE // 2)  # the object's nominal position, (0.15 m, 0.15 m)


# ----------------------------------------------------------------------------- helpers
def neighbour_cells(positions: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Target cells (B, 4, 2) of the four moves from each position, and (B, 4) in-grid flags.

    Off-grid targets are clipped into the grid in the returned cells; use the flags to tell.
    """
    positions = np.asarray(positions, dtype=np.int64).reshape(-1, 2)
    targets = positions[:, None, :] + MOVE_DELTAS[None, :, :]
    inside = np.all((targets >= 0) & (targets < GRID_SIZE), axis=-1)
    return np.clip(targets, 0, GRID_SIZE - 1), inside


def neighbour_values(grids: np.ndarray, positions: np.ndarray) -> np.ndarray:
    """(B, 4) int16: the grid value each move leads into, OFF_GRID (-1) for moves off the grid."""
    grids = np.asarray(grids)
    targets, inside = neighbour_cells(positions)
    batch = np.arange(len(targets))[:, None]
    values = grids[batch, 0, targets[..., 0], targets[..., 1]].astype(np.int16)
    values[~inside] = OFF_GRID
    return values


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


def _check_inputs(grids: np.ndarray, positions: np.ndarray, indices: np.ndarray | None,
                  num_envs: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    grids = np.asarray(grids).reshape(-1, *GRID_SHAPE)  # trusted: checked where they entered
    b = grids.shape[0]
    positions = np.asarray(positions).astype(np.int64, copy=False).reshape(-1, 2)
    if positions.shape != (b, 2):
        raise ValueError(f"positions must have shape ({b}, 2), got {positions.shape}")
    if ((positions < 0) | (positions >= GRID_SIZE)).any():
        raise ValueError("positions must lie inside the 60 x 60 grid")
    if indices is None:
        if b > num_envs:
            raise ValueError(f"{b} grids given to an explorer of {num_envs} environments; pass indices")
        indices = np.arange(b, dtype=np.int64)
    else:
        indices = np.asarray(indices, dtype=np.int64).reshape(-1)
        if indices.shape != (b,):
            raise ValueError(f"indices must have shape ({b},), got {indices.shape}")
        if ((indices < 0) | (indices >= num_envs)).any():
            raise ValueError(f"indices must lie in [0, {num_envs})")
    return grids, positions, indices


# ----------------------------------------------------------------------------- base
def registered(explorer_class: type[Explorer]) -> type[Explorer]:
    """Class decorator: `explorer_class` builds the explorer that common/registry.py declares as
    its `name`, so that make_explorer finds it by that name and its aliases."""
    return EXPLORERS.register(explorer_class.name, explorer_class)


class Explorer(ABC):
    """Base class: batched act over B environments, per-environment reset."""

    name = "explorer"

    def __init__(self, num_envs: int, seed: int | None = None):
        if int(num_envs) < 1:
            raise ValueError(f"num_envs must be at least 1, got {num_envs}")
        self.num_envs = int(num_envs)
        self.seed = seed
        self.rng = np.random.default_rng(seed)

    @classmethod
    def from_options(cls, num_envs: int, seed: int | None, **_options: Any) -> Explorer:
        """What make_explorer builds. It passes all its options (discriminator, checkpoint,
        device, deterministic, module, escape_loops) as keywords, so that one call builds any
        explorer; each class takes those it needs, and a rule that needs none ignores them."""
        return cls(num_envs, seed=seed)

    def reset(self, index: int) -> None:
        """Environment `index` started a new episode."""
        if not 0 <= int(index) < self.num_envs:
            raise ValueError(f"index {index} outside [0, {self.num_envs})")

    def act(self, grids: np.ndarray, positions: np.ndarray, indices: np.ndarray | None = None) -> np.ndarray:
        grids, positions, indices = _check_inputs(grids, positions, indices, self.num_envs)
        if len(grids) == 0:
            return np.zeros(0, dtype=np.int64)
        return np.asarray(self._act(grids, positions, indices), dtype=np.int64)

    @abstractmethod
    def _act(self, grids: np.ndarray, positions: np.ndarray, indices: np.ndarray) -> np.ndarray:
        """Moves for validated inputs; each explorer's own rule."""

    def observe(self, moves: np.ndarray, indices: np.ndarray | None = None) -> None:
        """The moves actually made after the last `act`, when another explorer drove (a teacher
        asked for its move in the states a learning policy visits). Stateless rules ignore it."""

    def _random_among(self, allowed: np.ndarray) -> np.ndarray:
        """One uniformly random True column per row of (B, 4) `allowed`; rows with none: any move."""
        keys = self.rng.random(allowed.shape)
        keys[~allowed] = -1.0
        moves = keys.argmax(axis=1)
        none = ~allowed.any(axis=1)
        if none.any():
            moves[none] = self.rng.integers(0, NUM_MOVES, size=int(none.sum()))
        return moves

    def __repr__(self) -> str:
        return f"{type(self).__name__}(num_envs={self.num_envs})"


@registered
class RandomExplorer(Explorer):
    """Random-walk: a uniform random move, off-grid moves included (they leave the finger in place)."""

    name = "random"

    def _act(self, grids, positions, indices):
        return self.rng.integers(0, NUM_MOVES, size=len(grids))


@registered
class NotGoBackExplorer(Explorer):
    """A random move to an unexplored (127) in-grid neighbour.

    With no unexplored neighbour, a uniform random move among all four, as the authors' code does.
    """

    name = "not-go-back"

    def _act(self, grids, positions, indices):
        values = neighbour_values(grids, positions)
        return self._random_among(values == UNEXPLORED)


@registered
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
                moves[i] = ties[self.rng.integers(len(ties))] if len(ties) > 1 else ties[0]
                continue
            cells, cell_gains = model.informative_cells(slot, self.POSTERIOR_MIN_GAIN)
            move = _first_move_to_best(grids[i, 0], (int(positions[i, 0]), int(positions[i, 1])), cells, cell_gains)
            if move is None:
                values = neighbour_values(grids[i:i + 1], positions[i:i + 1])
                move = int(self._random_among(values == UNEXPLORED)[0])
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
            if len(options) == 0:
                moves[i] = self.rng.integers(0, NUM_MOVES)
                continue
            g = gains[i, options]
            finite = np.isfinite(g)
            if len(options) == 1:
                moves[i] = options[0]
            elif (finite.all() and np.ptp(g) <= 1e-12) or not finite.any():
                moves[i] = options[self.rng.integers(0, len(options))]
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


# ----------------------------------------------------------------------------- edge follower
class _EdgeState:
    __slots__ = ("heading", "last_pos", "unexplored", "stale", "plan", "goal")

    def __init__(self) -> None:
        self.heading = -1  # the move made last step; -1 at the start of an episode
        self.last_pos: tuple[int, int] | None = None
        self.unexplored = -1  # unexplored cells on the grid at the last call
        self.stale = 0  # consecutive steps that revealed no new cell
        self.plan: list[tuple[int, tuple[int, int]]] = []  # (move, position it is made from)
        self.goal: tuple[int, int] | None = None


@registered
class EdgeFollowerExplorer(Explorer):
    """Contour following: keep the object on the finger's left and walk along its outline.

    The core rule is the authors' (a bug-like wall follower). Let h be the last move. If it was
    blocked (the finger did not move: it touched, or hit the wall), start from h turned clockwise;
    if the finger moved, start from h turned anticlockwise, towards where the object should be. From
    there, turn clockwise until a move leads to an in-grid cell that is not known contact. Moving
    along a straight edge this alternates a probe into the object with a step along it; at a
    convex corner the probe finds free space and the finger turns round it; at a concave one the
    step is blocked and it turns away. At the start of an episode (the start-on-border walk leaves
    the finger beside the contact it found) it acts as if it had just bumped into that contact.

    Our additions, so that it keeps making progress where the authors' would circle forever:

    * When no known contact is in the finger's 3 x 3 neighbourhood (before the first contact, or
      after an escape), it seeks: along the shortest path over known-free cells to the nearest
      unexplored cell beside known contact (the outline's unknown part); with none, straight
      towards the grid centre (where the object sits) while that cell is unexplored; otherwise to
      the nearest unexplored cell, the one nearest the centre among equals.
    * When `patience` steps in a row reveal no new cell (it circles a pixel that a noisy reading
      marked as contact, or went once round the whole outline), it escapes the same way, to the
      nearest unexplored cell on the outline, else to the nearest unexplored cell, and resumes
      following once that step reveals something.

    Everything is deterministic given the grid history. The finger being blocked is read from its
    position (same cell as before the move); a grid whose unexplored count grew is taken as a new
    episode even without `reset`.
    """

    name = "edge"

    def __init__(self, num_envs: int, seed: int | None = None, patience: int = 8):
        super().__init__(num_envs, seed)
        if patience < 1:
            raise ValueError("patience must be at least 1")
        self.patience = int(patience)
        self._states = [_EdgeState() for _ in range(self.num_envs)]

    def reset(self, index: int) -> None:
        super().reset(index)
        self._states[int(index)] = _EdgeState()

    def observe(self, moves: np.ndarray, indices: np.ndarray | None = None) -> None:
        """Take the move made as the heading: the left-hand rule continues from where the finger
        went, not from where it would have gone. A plan it no longer stands on is dropped by
        `_planned_move` (each planned move is tied to the position it is made from). A detour
        can turn it round: the rule reads the way back to the outline as the other direction of
        travel, and it re-treads known contact until its patience sends it to the unexplored part
        (tests/common/agents/test_explorers.py)."""
        moves = np.asarray(moves, dtype=np.int64).reshape(-1)
        indices = np.arange(self.num_envs) if indices is None else np.asarray(indices, dtype=np.int64).reshape(-1)
        if len(moves) != len(indices):
            raise ValueError(f"{len(moves)} moves for {len(indices)} environments")
        for env, move in zip(indices.tolist(), moves.tolist()):
            self._states[env].heading = int(move)

    def _act(self, grids, positions, indices):
        values = neighbour_values(grids, positions)
        unexplored = np.count_nonzero(grids == UNEXPLORED, axis=(1, 2, 3))
        moves = np.empty(len(grids), dtype=np.int64)
        for i in range(len(grids)):
            moves[i] = self._act_one(int(indices[i]), grids[i, 0], (int(positions[i, 0]), int(positions[i, 1])),
                                     values[i], int(unexplored[i]))
        return moves

    # -- one environment
    def _act_one(self, env: int, grid: np.ndarray, pos: tuple[int, int], values: np.ndarray, unexplored: int) -> int:
        st = self._states[env]
        if st.unexplored >= 0 and unexplored > st.unexplored:  # a new episode nobody told us about
            st = self._states[env] = _EdgeState()
        if st.last_pos is not None and abs(pos[0] - st.last_pos[0]) + abs(pos[1] - st.last_pos[1]) > 1:
            st = self._states[env] = _EdgeState()  # the finger jumped: forget the heading
        progress = st.unexplored < 0 or unexplored < st.unexplored
        st.stale = 0 if progress else st.stale + 1
        st.unexplored = unexplored

        bumped = st.heading >= 0 and st.last_pos == pos
        allowed = (values == FREE) | (values == UNEXPLORED)
        r, c = pos
        window = grid[max(r - 1, 0):r + 2, max(c - 1, 0):c + 2]
        near_contact = bool((window == CONTACT).any())

        move = None
        if st.stale >= self.patience:
            move = self._planned_move(st, grid, pos, escaping=True)
        if move is None and (near_contact or bumped):
            st.plan, st.goal = [], None
            move = self._follow_move(st.heading, bumped, values, allowed)
        if move is None:
            move = self._planned_move(st, grid, pos, escaping=False)
        if move is None:
            move = self._follow_move(st.heading, bumped, values, allowed)
        st.heading = int(move)
        st.last_pos = pos
        return int(move)

    @staticmethod
    def _follow_move(heading: int, bumped: bool, values: np.ndarray, allowed: np.ndarray) -> int:
        """The left-hand rule; always returns a move."""
        if heading < 0:
            contacts = np.flatnonzero(values == CONTACT)
            if len(contacts):  # as if we had just bumped into it
                heading, bumped = int(contacts[0]), True
            else:
                heading, bumped = 1, False  # nothing to follow: first probe goes up
        start = (heading + 1) % NUM_MOVES if bumped else (heading + NUM_MOVES - 1) % NUM_MOVES
        for k in range(NUM_MOVES):
            move = (start + k) % NUM_MOVES
            if allowed[move]:
                return move
        # Walled in by contact: probe a contact cell again (a reading may have been flipped).
        for k in range(NUM_MOVES):
            move = (start + k) % NUM_MOVES
            if values[move] != OFF_GRID:
                return move
        return start

    def _planned_move(self, st: _EdgeState, grid: np.ndarray, pos: tuple[int, int], escaping: bool) -> int | None:
        """Next move towards a target chosen by `_plan`, reusing the plan while it is still valid."""
        if st.plan and st.plan[0][1] == pos and st.goal is not None and grid[st.goal] == UNEXPLORED:
            return st.plan.pop(0)[0]
        st.plan, st.goal = [], None
        has_contact = bool((grid == CONTACT).any())
        frontier_plan, nearest_plan = _search(grid, pos, want_frontier=has_contact)
        if frontier_plan is not None:
            plan = frontier_plan
        elif not escaping and grid[CENTRE] == UNEXPLORED:
            return _towards(grid, pos, CENTRE)
        elif nearest_plan is not None:
            plan = nearest_plan
        else:
            return None
        moves, goal = plan
        st.goal = goal
        st.plan = list(moves[1:])
        return moves[0][0]


def _towards(grid: np.ndarray, pos: tuple[int, int], target: tuple[int, int]) -> int | None:
    """A move that brings `pos` closer to `target` along the axis with the larger gap, avoiding contact."""
    dr, dc = target[0] - pos[0], target[1] - pos[1]
    options = []
    vertical = (2 if dr > 0 else 0, abs(dr))
    horizontal = (1 if dc > 0 else 3, abs(dc))
    for move, gap in sorted([vertical, horizontal], key=lambda m: -m[1]):
        if gap > 0:
            options.append(move)
    for move in options:
        nr, nc = pos[0] + int(MOVE_DELTAS[move][0]), pos[1] + int(MOVE_DELTAS[move][1])
        if grid[nr, nc] != CONTACT:
            return move
    return None


def _search(grid: np.ndarray, start: tuple[int, int], want_frontier: bool):
    """Breadth-first search over known-free cells from `start`.

    Returns (frontier_plan, nearest_plan); each is None or (moves, goal) where moves is a list of
    (move, position it is made from) and the last move enters the goal, an unexplored cell. The
    frontier goal is the nearest unexplored cell with known contact in its 3 x 3 neighbourhood
    (only searched for when `want_frontier`); the nearest goal is the nearest unexplored cell,
    the one closest to the grid centre among those at the same distance.
    """
    size = grid.shape[0]
    contact = grid == CONTACT
    if want_frontier:
        padded = np.pad(contact, 1)
        near = np.zeros_like(contact)
        for dr in (0, 1, 2):
            for dc in (0, 1, 2):
                near |= padded[dr:dr + size, dc:dc + size]
        frontier = near & (grid == UNEXPLORED)
        if not frontier.any():
            want_frontier = False
    parent: dict[tuple[int, int], tuple[tuple[int, int], int] | None] = {start: None}
    layer = [start]
    nearest_goal: tuple[tuple[int, int], tuple[int, int], int] | None = None  # goal, from, move
    while layer:
        frontier_hits = []
        generic_hits = []
        next_layer = []
        for cell in layer:
            r, c = cell
            for move in range(NUM_MOVES):
                nr, nc = r + int(MOVE_DELTAS[move][0]), c + int(MOVE_DELTAS[move][1])
                if not (0 <= nr < size and 0 <= nc < size):
                    continue
                nxt = (nr, nc)
                value = grid[nr, nc]
                if value == UNEXPLORED:
                    if want_frontier and frontier[nr, nc]:
                        frontier_hits.append((nxt, cell, move))
                    if nearest_goal is None:
                        generic_hits.append((nxt, cell, move))
                elif (value == FREE or value == CURRENT) and nxt not in parent:
                    parent[nxt] = (cell, move)
                    next_layer.append(nxt)
        if generic_hits and nearest_goal is None:
            nearest_goal = min(generic_hits, key=lambda h: (abs(h[0][0] - CENTRE[0]) + abs(h[0][1] - CENTRE[1]),
                                                              h[0], h[2]))
            if not want_frontier:
                break
        if frontier_hits:
            best = min(frontier_hits, key=lambda h: (h[0], h[2]))
            return _unwind(parent, best), (_unwind(parent, nearest_goal) if nearest_goal else None)
        layer = next_layer
    return None, (_unwind(parent, nearest_goal) if nearest_goal else None)


def _unwind(parent, hit):
    goal, cell, move = hit
    moves = [(move, cell)]
    while parent[cell] is not None:
        prev, prev_move = parent[cell]
        moves.append((prev_move, prev))
        cell = prev
    moves.reverse()
    return moves, goal


# ----------------------------------------------------------------------------- PPO
@registered
class PPOExplorer(Explorer):
    """A learned policy: an explorer network, forward(grids with marker) -> (logits (B, 4), value (B,)).

    `deterministic=True` (evaluation) takes the most probable move; when that move leads into a
    cell already known to be contact, or off the grid, it takes the next most probable one
    instead (the authors' rule for contact; off-grid moves waste an action the same way). When all
    four are ruled out it takes the most probable in-grid move, which asks the sensor again.
    `deterministic=False` samples from the softmax as is (training); pass `skip_blocked=True` to
    apply the same replacement rule to a sampled move.

    `escape_loops` (on by default when deterministic): the policy sees only the grid with its
    marker, so a greedy policy that meets an observation it has already met in this episode is
    certain to repeat what followed, a cycle that only the action cap ends. Such an episode
    draws its move from the policy's softmax instead (what training does at every step), and
    goes back to the most probable move as soon as the observation is new.
    """

    name = "ppo"

    def __init__(self, num_envs: int, seed: int | None = None, module: torch.nn.Module | None = None,
                 checkpoint: str | None = None, device: Any = "auto", deterministic: bool = True,
                 skip_blocked: bool | None = None, escape_loops: bool | None = None):
        super().__init__(num_envs, seed)
        # The networks (common.nets), imported by the PPO explorer alone: the fixed ones never need them.
        from common.nets.networks import resolve_device

        self.meta = None
        if module is None:
            if not checkpoint:
                raise ValueError("explorer 'ppo' needs a policy: pass checkpoint=PATH to an explorer checkpoint "
                                 "or a module")
            from common.nets.checkpoint import load_checkpoint

            module, self.meta, _extra = load_checkpoint(checkpoint, kind="explorer", map_location="cpu")
        self.device = device if isinstance(device, torch.device) else resolve_device(device or "auto")
        self.module = module.to(self.device)
        self.module.eval()
        self.deterministic = bool(deterministic)
        self.skip_blocked = self.deterministic if skip_blocked is None else bool(skip_blocked)
        self.escape_loops = self.deterministic if escape_loops is None else bool(escape_loops)
        # Digests of the observations each environment met in its episode (escape_loops only).
        self._seen: list[set[bytes]] = [set() for _ in range(self.num_envs)]
        # Per environment, the moves of this episode drawn because an observation came back.
        self.loop_escapes = np.zeros(self.num_envs, dtype=np.int64)
        self.last_probs: np.ndarray | None = None
        self.last_values: np.ndarray | None = None

    @classmethod
    def from_options(cls, num_envs: int, seed: int | None, *, module: torch.nn.Module | None = None,
                     checkpoint: str | None = None, device: Any = "auto", deterministic: bool = True,
                     escape_loops: bool | None = None, **_others: Any) -> PPOExplorer:
        return cls(num_envs, seed=seed, module=module, checkpoint=checkpoint, device=device,
                   deterministic=deterministic, escape_loops=escape_loops)

    def set_weights(self, state_dict: Mapping[str, Any]) -> None:
        """Load new policy weights (e.g. from the learner); stays in eval mode."""
        self.module.load_state_dict(state_dict)
        self.module.eval()

    def load_state_dict(self, state_dict: Mapping[str, Any]) -> None:
        self.set_weights(state_dict)

    def reset(self, index: int) -> None:
        super().reset(index)
        self._seen[int(index)].clear()
        self.loop_escapes[int(index)] = 0

    def _repeated(self, grids: np.ndarray, indices: np.ndarray) -> np.ndarray:
        """(B,) bool: which rows show an observation their environment already met this episode
        (and remember the new ones). A 16-byte digest stands for the 3,600-byte grid."""
        repeated = np.zeros(len(grids), dtype=bool)
        for row, index in enumerate(indices):
            digest = hashlib.blake2b(grids[row].tobytes(), digest_size=16).digest()
            seen = self._seen[int(index)]
            repeated[row] = digest in seen
            seen.add(digest)
        return repeated

    def policy(self, grids: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(move probabilities (B, 4) float64, values (B,) float64) for a batch of grids with marker."""
        from common.nets.networks import to_tensor  # see __init__

        with torch.no_grad():
            logits, value = self.module(to_tensor(np.ascontiguousarray(grids), self.device))
            probs = torch.softmax(logits.double(), dim=-1).cpu().numpy()
            values = value.double().reshape(-1).cpu().numpy()
        return probs, values

    def _act(self, grids, positions, indices):
        probs, values = self.policy(grids)
        self.last_probs, self.last_values = probs, values
        b = len(grids)
        sample = np.full(b, not self.deterministic)
        if self.deterministic and self.escape_loops:
            sample = self._repeated(grids, indices)
            np.add.at(self.loop_escapes, indices[sample], 1)
        moves = probs.argmax(axis=1)
        if sample.any():
            cdf = np.cumsum(probs[sample], axis=1)
            u = self.rng.random(len(cdf)) * cdf[:, -1]
            moves[sample] = np.minimum((u[:, None] >= cdf).sum(axis=1), NUM_MOVES - 1)
        if not self.skip_blocked:
            return moves
        vals = neighbour_values(grids, positions)
        blocked = (vals == CONTACT) | (vals == OFF_GRID)
        for i in np.flatnonzero(blocked[np.arange(b), moves]):
            order = np.argsort(-probs[i], kind="stable")
            choice = next((int(m) for m in order if not blocked[i, m]), None)
            if choice is None:
                choice = next((int(m) for m in order if vals[i, m] != OFF_GRID), int(order[0]))
            moves[i] = choice
        return moves


# ----------------------------------------------------------------------------- factory
def make_explorer(name: str, num_envs: int, seed: int | None = None, discriminator: Any = None,
                  checkpoint: str | None = None, device: Any = "auto", deterministic: bool = True,
                  module: torch.nn.Module | None = None, escape_loops: bool | None = None) -> Explorer:
    """Build an explorer by its name or an alias (common/registry.py declares both: 'random-walk',
    'info', 'edge-follower' and 'tandem' also work).

    'info-gain' needs `discriminator`; 'ppo' needs `checkpoint` (an explorer checkpoint) or `module`
    (`escape_loops`: see PPOExplorer).
    """
    explorer_class = EXPLORERS.builder(canonical_explorer_name(name))
    return explorer_class.from_options(num_envs, seed, discriminator=discriminator, checkpoint=checkpoint,
                                       device=device, deterministic=deterministic, module=module,
                                       escape_loops=escape_loops)
