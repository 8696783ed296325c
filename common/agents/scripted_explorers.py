"""The scripted explorers, fixed rules that consult neither a discriminator nor a network.

* ``random``: Random-walk, a uniform random move.
* ``not-go-back``: a random move to an unexplored in-grid neighbour; with none, a uniform random
  move among all four (the authors' fallback).
* ``edge``: contour following, a left-hand wall follower in the manner of the authors' bug-like
  EdgeFollowExplorer, with additions that keep it from circling a false contact forever.
"""

from __future__ import annotations

import numpy as np

from common.agents.explorer_base import OFF_GRID, Explorer, neighbour_values
from common.sim.grid import CONTACT, CURRENT, FREE, GRID_SIZE, MOVE_DELTAS, NUM_MOVES, UNEXPLORED

CENTRE = (GRID_SIZE // 2, GRID_SIZE // 2)  # the object's nominal position, (0.15 m, 0.15 m)


class RandomExplorer(Explorer):
    """Random-walk: a uniform random move, off-grid moves included (they leave the finger in place)."""

    name = "random"

    def _act(self, grids, positions, indices):
        return self._integers(indices, NUM_MOVES)


class NotGoBackExplorer(Explorer):
    """A random move to an unexplored (127) in-grid neighbour.

    With no unexplored neighbour, a uniform random move among all four, as the authors' code does.
    """

    name = "not-go-back"

    def _act(self, grids, positions, indices):
        values = neighbour_values(grids, positions)
        return self._random_among(values == UNEXPLORED, indices)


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

    def reset(self, index: int, seed: int | None = None) -> None:
        super().reset(index, seed)
        self._states[int(index)] = _EdgeState()

    def observe(self, moves: np.ndarray, indices: np.ndarray | None = None) -> None:
        """Take the move made as the heading: the left-hand rule continues from where the finger
        went, not from where it would have gone. A plan it no longer stands on is dropped by
        `_planned_move` (each planned move is tied to the position it is made from). A detour
        can turn it round: the rule reads the way back to the outline as the other direction of
        travel, and it re-treads known contact until its patience sends it to the unexplored part
        (tests/common/agents/test_scripted_explorers.py)."""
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
