"""Actor-side evaluators of the "sparse" discriminator and the "window" explorer, in numpy.

Why: an env step costs about 7 µs here. A torch forward pass costs tens of microseconds per call
before it does any arithmetic, and even the tiny CNNs cost tens of microseconds per grid, so with
torch the networks, not the env, would set an actor's pace. These two nets were designed so that
an actor can evaluate them for a few microseconds per env step (docs/benchmarks.md):

- Their big first layers are linear in per-cell states (free, unexplored, contact), with
  unexplored contributing nothing. A step changes at most one cell of an episode's
  discriminator view (`FingerEpisode.changed_cell`), so the actor keeps, per env, the first
  layer's sum over its cells and adds one row difference when a cell changes, instead of
  recomputing it over the grid (the "efficiently updatable" first layer of NNUE evaluators).
  After a reset, or new weights, the sum is rebuilt from the grid's revealed cells.
- The rest is a few small matrix products over the batch of envs.

The torch modules in `common.nets.networks` remain the definition: learners train them, evaluators
and checkpoints use them, and the tests check that these evaluators agree with them along real
episodes. Everything is float32, as in torch; a running sum is rebuilt at every reset, so its
rounding drift (about 1e-6 after 2,000 steps) cannot build up further. ReLU is np.maximum against
a preallocated zero array, and biases are pre-tiled to the batch: numpy takes a path several
times slower for a scalar or a broadcast row.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from common.sim.grid import CONTACT, CURRENT, FREE, GRID_SIZE, UNEXPLORED
from common.nets.networks import OVERVIEW_BLOCK, OVERVIEW_BLOCKS, WINDOW
from common.nets.posemix import PoseMixtureTrunk, posemix_logits_of_sums

CELLS = GRID_SIZE * GRID_SIZE
INCREMENTAL_DISCRIMINATORS = frozenset({"sparse", "posemix", "posemix-shifts"})
INCREMENTAL_EXPLORERS = frozenset({"window"})

# The row of a per-cell table that a grid value selects: free (the marker is free), unexplored
# (always zero), contact. Any other value is not in the encoding; it selects the unexplored row
# here, and the env never writes one.
_STATE_ROW = np.ones(256, dtype=np.int64)
_STATE_ROW[FREE] = 0
_STATE_ROW[CURRENT] = 0
_STATE_ROW[CONTACT] = 2


def _numpy(tensor: torch.Tensor) -> np.ndarray:
    return tensor.detach().to("cpu", torch.float64).numpy()


def _rows(num_envs: int, bias: torch.Tensor) -> np.ndarray:
    """A bias repeated for every env, float32: adding an array of the same shape is several
    times faster in numpy than broadcasting one row."""
    return np.tile(_numpy(bias).astype(np.float32), (num_envs, 1))


@dataclass(frozen=True)
class CellChanges:
    """The cells one step changed, as rows of a (3 * 3600, H) cell table: env k's cell went from
    table row `old_rows[i]` to `new_rows[i]`, for k = `envs[i]`."""

    envs: np.ndarray
    old_rows: np.ndarray
    new_rows: np.ndarray

    @staticmethod
    def of_step(changed_cells: np.ndarray, changed_from: np.ndarray, grids: np.ndarray) -> "CellChanges":
        """From a vectorised env after a step: `changed_cells[k]` (-1: none) went from
        `changed_from[k]` to its value in `grids` now (`FingerVecEnv.changed_cells` etc.)."""
        envs = (changed_cells >= 0).nonzero()[0]
        cells = changed_cells[envs]
        now = np.take(grids, envs * CELLS + cells)
        return CellChanges(envs, np.take(_STATE_ROW, changed_from[envs]) * CELLS + cells,
                           np.take(_STATE_ROW, now) * CELLS + cells)


class CellSums:
    """Per env, the sum over its cells of `table[state(cell), cell]`, kept up to date.

    `table` is (3, 3600, H): the contribution of a cell in each state (free, unexplored,
    contact); the unexplored row must be zero, so that a sum covers revealed cells only.
    """

    def __init__(self, num_envs: int, table: np.ndarray):
        if table.shape[:2] != (3, CELLS) or np.any(table[1]):
            raise ValueError("a cell table is (3, 3600, H) with a zero 'unexplored' row")
        self.table = np.asarray(table.reshape(3 * CELLS, table.shape[2]), dtype=np.float32)  # no copy if it is
        self.sums = np.zeros((num_envs, table.shape[2]), dtype=np.float32)

    def rebuild(self, envs: np.ndarray, grids: np.ndarray) -> None:
        """Recompute the sums of `envs` from their grids (K, 1, 60, 60): after a reset (one env,
        its revealed cells' rows summed) or new weights (all envs, one dense product)."""
        envs = np.asarray(envs, dtype=np.int64)
        flat = grids.reshape(len(grids), CELLS)
        if len(envs) > 8:
            states = _STATE_ROW[flat[envs]]
            # Two products on views of the table, not one on a copy of its free and contact rows.
            free = (states == 0).astype(np.float32)
            contact = (states == 2).astype(np.float32)
            self.sums[envs] = free @ self.table[:CELLS] + contact @ self.table[2 * CELLS:]
            return
        for env in envs.tolist():
            cells = np.flatnonzero(flat[env] != UNEXPLORED)
            rows = self.table[_STATE_ROW[flat[env, cells]] * CELLS + cells]
            self.sums[env] = rows.sum(axis=0, dtype=np.float64)

    def follow(self, changes: CellChanges) -> None:
        if len(changes.envs) == 0:
            return
        added = np.take(self.table, changes.new_rows, axis=0)
        added -= np.take(self.table, changes.old_rows, axis=0)
        self.sums[changes.envs] += added


class IncrementalEvaluator:
    """Common lifecycle: load weights, rebuild envs after resets, follow every step."""

    arch: str

    def __init__(self, num_envs: int):
        self.num_envs = num_envs
        self.sums: CellSums | None = None

    def rebuild(self, envs, grids: np.ndarray) -> None:
        self.sums.rebuild(np.asarray(envs), grids)

    def rebuild_all(self, grids: np.ndarray) -> None:
        self.rebuild(np.arange(self.num_envs), grids)

    def follow(self, changes: CellChanges) -> None:
        self.sums.follow(changes)

    def _check_arch(self, module: torch.nn.Module) -> None:
        if getattr(module, "arch", None) != self.arch:
            raise ValueError(f"{type(self).__name__} evaluates '{self.arch}' networks, got "
                             f"'{getattr(module, 'arch', None)}'")


class IncrementalDiscriminator(IncrementalEvaluator):
    """A "sparse" or "posemix"(-shifts) discriminator for K envs: probabilities from running
    first-layer sums. Both are linear in the cells first; above that, "sparse" has two small
    layers and "posemix" mixes its hypotheses' scores over poses."""

    arch = "sparse"

    def __init__(self, num_envs: int, module: torch.nn.Module):
        super().__init__(num_envs)
        self.load(module)

    def _check_arch(self, module: torch.nn.Module) -> None:
        if getattr(module, "arch", None) not in INCREMENTAL_DISCRIMINATORS:
            raise ValueError(f"{type(self).__name__} evaluates {' and '.join(repr(a) for a in sorted(INCREMENTAL_DISCRIMINATORS))} "
                             f"networks, got '{getattr(module, 'arch', None)}'")

    def load(self, module: torch.nn.Module) -> None:
        """Take the module's current weights (the caller rebuilds every env afterwards)."""
        self._check_arch(module)
        self.arch = module.arch
        self.mixes_poses = isinstance(module.trunk, PoseMixtureTrunk)
        if self.mixes_poses:
            self._load_posemix(module)
            return
        trunk = module.trunk
        weight = _numpy(trunk.effective_cell_weight())  # (2 * 3600, H): free cells, then contact cells
        hidden = weight.shape[1]
        table = np.zeros((3, CELLS, hidden))
        table[0] = weight[:CELLS]
        table[2] = weight[CELLS:]
        self.sums = CellSums(self.num_envs, table)
        self._zeros = np.zeros((self.num_envs, hidden), dtype=np.float32)
        self.first_bias = _rows(self.num_envs, trunk.bias)
        self.hidden_weight = _numpy(trunk.hidden_layer.weight).T.astype(np.float32)
        self.hidden_bias = _rows(self.num_envs, trunk.hidden_layer.bias)
        self.head_weight = _numpy(module.head.weight).T.astype(np.float32)
        self.head_bias = _rows(self.num_envs, module.head.bias)

    def logits(self, envs: np.ndarray) -> np.ndarray:
        """(n, N) float32 logits of `envs`."""
        return self._logits_of_sums(np.take(self.sums.sums, envs, axis=0))

    def predict_proba_with_cell(self, envs: np.ndarray, cells: np.ndarray, value: int) -> np.ndarray:
        """(n, N) probabilities of `envs` had their unexplored cell `cells[i]` (flat) read `value`
        (FREE or CONTACT): one table row added to each sum, so an info-gain explorer weighs its
        hypotheses for a few microseconds each instead of a forward pass over a whole grid."""
        envs = np.asarray(envs, dtype=np.int64)
        rows = _STATE_ROW[value] * CELLS + np.asarray(cells, dtype=np.int64)
        sums = np.take(self.sums.sums, envs, axis=0)
        sums += np.take(self.sums.table, rows, axis=0)
        return _softmax(self._logits_of_sums(sums))

    def _load_posemix(self, module: torch.nn.Module) -> None:
        with torch.no_grad():
            weight = _numpy(module.trunk.effective_cell_weight())  # (2 * 3600, K * P)
        # float32 from the start: posemix-shifts has 6,480 hypotheses, a 280 MB table.
        table = np.zeros((3, CELLS, weight.shape[1]), dtype=np.float32)
        table[0] = weight[:CELLS]
        table[2] = weight[CELLS:]
        self.sums = CellSums(self.num_envs, table)
        self.beta = float(torch.exp(module.head.log_beta).item())
        self.class_bias = _numpy(module.head.bias)
        self.num_classes = int(module.num_classes)

    def _logits_of_sums(self, h: np.ndarray) -> np.ndarray:
        """The layers above the first, from first-layer sums (n, H), which this consumes."""
        if self.mixes_poses:
            return posemix_logits_of_sums(h, self.beta, self.class_bias, self.num_classes)
        n = len(h)
        while n > len(self._zeros):  # more hypotheses than envs: grow the preallocated rows
            self._grow()
        h += self.first_bias[:n]
        zeros = self._zeros[:n]
        np.maximum(h, zeros, out=h)
        h = h @ self.hidden_weight
        h += self.hidden_bias[:n]
        np.maximum(h, zeros, out=h)  # dropout is off in eval
        h = h @ self.head_weight
        h += self.head_bias[:n]
        return h

    def judge(self, envs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(most probable object (n,), its probability (n,)) for `envs`, without the other
        probabilities: the largest softmax output is 1 / sum(exp(logits - max))."""
        logits = self.logits(envs)
        prediction = logits.argmax(axis=1)
        logits -= logits.max(axis=1, keepdims=True)
        return prediction, 1.0 / np.exp(logits).sum(axis=1, dtype=np.float64)

    def predict_proba(self, envs: np.ndarray) -> np.ndarray:
        return _softmax(self.logits(envs))

    def _grow(self) -> None:
        rows = 2 * len(self._zeros)
        self._zeros = np.zeros((rows, self._zeros.shape[1]), dtype=np.float32)
        self.first_bias, self.hidden_bias, self.head_bias = (
            np.tile(bias[:1], (rows, 1)) for bias in (self.first_bias, self.hidden_bias, self.head_bias))


def _softmax(logits: np.ndarray) -> np.ndarray:
    logits = logits.astype(np.float64)
    logits -= logits.max(axis=1, keepdims=True)
    probs = np.exp(logits)
    probs /= probs.sum(axis=1, keepdims=True)
    return probs


_PAD = WINDOW // 2
_PADDED = GRID_SIZE + 2 * _PAD  # side of a grid with a border of off-grid cells around it


def _window_offsets() -> np.ndarray:
    """Flat offsets, in a padded grid, of a window's cells from its top-left cell, in the
    trunk's row-major order. A finger at (r, c) has its window's top-left cell at padded
    (r, c): the border is exactly half a window wide."""
    return (np.arange(WINDOW)[:, None] * _PADDED + np.arange(WINDOW)[None, :]).reshape(-1)


def _window_index() -> np.ndarray:
    """For each finger cell: the flat indices, in a padded grid, of its window's cells.
    (3600, WINDOW * WINDOW)."""
    rows, cols = np.divmod(np.arange(CELLS), GRID_SIZE)
    return (rows * _PADDED + cols)[:, None] + _window_offsets()[None, :]


def _padded_cell(cells: np.ndarray) -> np.ndarray:
    rows, cols = np.divmod(cells, GRID_SIZE)
    return (rows + _PAD) * _PADDED + cols + _PAD


# (free, contact) indicators of a state row (free, unexplored, contact). The trunk's third
# indicator, unexplored, is folded into a per-finger-cell table (see load).
_TWO_HOT = np.array([[1, 0], [0, 0], [0, 1]], dtype=np.float32)


class IncrementalWindowExplorer(IncrementalEvaluator):
    """The "window" explorer for K envs. The overview's first-layer sums are kept up to date;
    the window is gathered afresh every step (it moves with the finger) from a (free, contact)
    copy of each grid, kept up to date the same way and padded with off-grid cells (zeros), so
    that a gather needs no bounds checks."""

    arch = "window"

    def __init__(self, num_envs: int, module: torch.nn.Module):
        super().__init__(num_envs)
        self._window_index = _window_index()
        self._window_offsets = _window_offsets()[None, :]
        rows, cols = np.divmod(np.arange(CELLS), GRID_SIZE)
        self._window_corner = rows * _PADDED + cols  # per finger cell, its window's top-left
        self._env_offsets = np.arange(num_envs) * _PADDED * _PADDED
        # Each cell's (free, contact) pair of float32s; gathered as one 8-byte item per cell,
        # which np.take does much faster than rows of two.
        self._two_hot = np.zeros((num_envs, _PADDED * _PADDED, 2), dtype=np.float32)
        self._two_hot_items = self._two_hot.view(np.uint64).reshape(-1)
        self._interior = _padded_cell(np.arange(CELLS))
        self.load(module)

    def rebuild(self, envs, grids: np.ndarray) -> None:
        envs = np.asarray(envs, dtype=np.int64)
        super().rebuild(envs, grids)
        flat = grids.reshape(len(grids), CELLS)
        self._two_hot[envs[:, None], self._interior[None, :]] = _TWO_HOT[_STATE_ROW[flat[envs]]]

    def follow(self, changes: CellChanges) -> None:
        super().follow(changes)
        if len(changes.envs):
            state, cell = np.divmod(changes.new_rows, CELLS)
            self._two_hot[changes.envs, _padded_cell(cell)] = _TWO_HOT[state]

    def load(self, module: torch.nn.Module) -> None:
        self._check_arch(module)
        trunk = module.trunk
        if trunk.window != WINDOW:
            raise ValueError(f"window explorer of size {trunk.window}; this evaluator handles {WINDOW}")
        overview = _numpy(trunk.overview_layer.weight)  # (H, 2 * blocks): free blocks, contact blocks
        hidden = overview.shape[0]
        rows, cols = np.divmod(np.arange(CELLS), GRID_SIZE)
        block_of_cell = (rows // OVERVIEW_BLOCK) * OVERVIEW_BLOCKS + cols // OVERVIEW_BLOCK
        blocks = OVERVIEW_BLOCKS * OVERVIEW_BLOCKS
        area = OVERVIEW_BLOCK * OVERVIEW_BLOCK
        table = np.zeros((3, CELLS, hidden))
        table[0] = overview[:, block_of_cell].T / area
        table[2] = overview[:, blocks + block_of_cell].T / area
        self.sums = CellSums(self.num_envs, table)

        def f32(tensor: torch.Tensor) -> np.ndarray:
            return _numpy(tensor).astype(np.float32)

        # The window weights are (H, 3 * cells) in the trunk's (cell, state) order. On the grid a
        # cell is in exactly one state, so unexplored = on-grid - free - contact, and
        #   W_f.free + W_u.unexplored + W_c.contact = (W_f - W_u).free + (W_c - W_u).contact + W_u.on_grid.
        # The last term, like the position input and the biases, depends only on the finger's
        # cell: a (3600, H) table of it leaves a (free, contact) product over the window.
        window = _numpy(trunk.window_layer.weight).reshape(hidden, WINDOW * WINDOW, 3)
        unexplored = window[:, :, 1]
        self.window_weight = np.stack((window[:, :, 0] - unexplored, window[:, :, 2] - unexplored),
                                      axis=2).reshape(hidden, -1).T.astype(np.float32)
        positions = np.stack(np.divmod(np.arange(CELLS), GRID_SIZE), axis=1) / (GRID_SIZE - 1)
        on_grid = np.zeros(_PADDED * _PADDED)
        on_grid[self._interior] = 1.0
        per_cell = on_grid[self._window_index] @ unexplored.T + positions @ _numpy(trunk.position_layer.weight).T
        per_cell += _numpy(trunk.window_layer.bias + trunk.overview_layer.bias + trunk.position_layer.bias)
        self.per_finger_cell = per_cell.astype(np.float32)
        self._zeros = np.zeros((self.num_envs, hidden), dtype=np.float32)
        self.hidden_weight = f32(trunk.hidden_layer.weight).T.copy()
        self.hidden_bias = _rows(self.num_envs, trunk.hidden_layer.bias)
        # Actor and critic heads as one (H, A + 1) product: logits in columns 0 to A-1 (A = 4
        # moves, plus an all-in-one explorer's predictions), the value in column A.
        self.num_actions = int(module.actor.weight.shape[0])
        self.head_weight = np.vstack((f32(module.actor.weight), f32(module.critic.weight))).T.copy()
        self.head_bias = _rows(self.num_envs, torch.cat((module.actor.bias, module.critic.bias)))

    def _window_features(self, positions: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        # np.take rather than fancy indexing: several times faster at these sizes.
        batch = len(positions)
        cells = positions[:, 0] * GRID_SIZE + positions[:, 1]
        corners = np.take(self._window_corner, cells) + self._env_offsets[:batch]
        items = np.take(self._two_hot_items, corners[:, None] + self._window_offsets)
        return items.view(np.float32), cells

    def forward(self, positions: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(action logits (K, A), values (K,)) for all K envs, whose fingers are at `positions`
        (K, 2); their grids are the ones followed since the last rebuild."""
        features, cells = self._window_features(positions)
        h = features @ self.window_weight
        h += np.take(self.per_finger_cell, cells, axis=0)
        h += self.sums.sums
        zeros = self._zeros[:len(h)]
        np.maximum(h, zeros, out=h)
        h = h @ self.hidden_weight
        h += self.hidden_bias[:len(h)]
        np.maximum(h, zeros, out=h)
        out = h @ self.head_weight
        out += self.head_bias[:len(h)]
        return np.ascontiguousarray(out[:, :self.num_actions]), out[:, self.num_actions]

    def act(self, positions: np.ndarray, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Sampled actions (K,) int64 (moves 0-3, then an all-in-one explorer's predictions), their
        log-probabilities (K,) float32 and values (K,) float32."""
        logits, values = self.forward(positions)
        # Inverse-CDF sampling, one uniform per env: fewer numpy calls than Gumbel-max.
        logits -= logits.max(axis=1, keepdims=True)
        cumulative = np.exp(logits).cumsum(axis=1)
        total = cumulative[:, -1]
        draws = rng.random(len(logits), dtype=np.float32) * total
        moves = np.minimum((cumulative < draws[:, None]).sum(axis=1), self.num_actions - 1)
        chosen = np.take(logits, np.arange(0, logits.size, self.num_actions) + moves) - np.log(total)
        return moves, chosen.astype(np.float32), values.astype(np.float32)
