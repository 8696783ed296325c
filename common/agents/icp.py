"""The paper's ICP discriminator (the Edge-ICP and PPO-ICP baselines), vectorised.

What the paper specifies (Sec. V, "Edge-ICP"): the occupancy grid becomes a point cloud of the
centres of its contact pixels; for every object, ICP aligns that cloud to the object from 36
initial orientations evenly spaced in [0, 360); the smallest mean error over the orientations is
the object's match quality, and an object matches when it is at most 2.5 mm (the paper prints
"0.0025cm", the authors' code uses 0.0025 m). The output gives equal probability to the matched
objects and none to the others. The authors' code adds: fewer than 5 contact points, or no match,
gives the uniform distribution (so an episode goes on), and each ICP starts with the cloud turned
about the nominal object centre (0.15, 0.15) with the model there. This module keeps all of that
and makes each number a constructor parameter.

What it does differently, and why:

* The model is a curve, where the centres of the outline contact cells lie, and the nearest
  point of it comes from a lookup table of its tangent lines (`common.agents.icp_model`, which
  says why), not the authors' cloud of outline pixels rasterised at yaw 0.
* The error is the distance from each point to the model curve (point-to-curve), not to the
  nearest of a set of model points, and ICP minimises the sum of squared point-to-curve distances
  with Gauss-Newton steps on the tangent lines of the curve (point-to-line ICP), which converges
  in a few iterations where point-to-point ICP needs tens to hundreds. The reported error is the
  mean (not squared) point-to-curve distance, like the authors' mean nearest-neighbour distance.
* All objects and all initial orientations are aligned at once, as one batch of hypotheses, with
  few numpy calls per iteration (a call costs about what its arithmetic does at these sizes).
  Every hypothesis first takes a few screening steps on a subset of the cloud; those still far
  from any fit are dropped, the rest go on with the whole cloud. A hypothesis stops once it
  converges or stops improving, and an object stops once one of its hypotheses is under the
  threshold (its error is then the best found, already a match). Against aligning every
  hypothesis to convergence (60 iterations), on 240 partial and complete outlines of the
  reference objects this changed 6 of 2400 per-object match decisions, each a wrong object that
  an outline of 8-30 points fits only after a long slide, and never missed the true object.
* The initial translation puts the model's frame at the nominal object centre, as the authors
  do: the object is at most 5 mm (7 mm diagonally) away from it. The centroid of a partial cloud
  says little about where the object's frame is: starting with the cloud's centroid on the
  model's instead missed the true object on 29 of those 240 outlines (all partial), this start
  on none.
* Pose (the paper's future work): `estimate_pose` aligns one object from every start to
  convergence and converts its best alignment into the env's pose convention
  (`common.sim.pose`): on complete outlines it is within half a degree and half a millimetre.
"""

from __future__ import annotations

import math
from collections import OrderedDict

import numpy as np

from common.agents.icp_model import OUTLINE_DEPTH_CELLS, line_table
from common.config.schema import WorldConfig
from common.sim.grid import CONTACT, GRID_SHAPE
from common.sim.pose import PoseEstimate
from common.sim.world import contact_radius


def grid_to_points(grid: np.ndarray, step: float = 0.005) -> np.ndarray:
    """(K, 2) world coordinates, metres, of the centres of the contact cells of one grid.

    Cell (r, c) is the finger at world (r * step, c * step). Accepts (60, 60) or (1, 60, 60).
    """
    grid = np.asarray(grid)
    if grid.ndim == 3:
        grid = grid[0]
    cells = np.argwhere(grid == CONTACT)
    return cells.astype(np.float64) * step



class ICPDiscriminator:
    """Names the object whose model the contact cloud fits within `error_threshold`.

    `predict_proba` takes grids with the marker removed and returns, per grid, equal probability
    over the matched objects; uniform when there are fewer than `min_points` contact cells or no
    object matches. Results are memoised on the contact mask, so calling it on every step of an
    episode costs a dictionary look-up whenever the step found no new contact.
    """

    def __init__(
        self,
        object_set,
        world: WorldConfig | None = None,
        num_orientations: int = 36,
        error_threshold: float = 0.0025,
        min_points: int = 5,
        max_iterations: int = 50,
        tolerance: float = 2e-5,
        patience: int = 1,
        min_gain: float = 0.01,
        stop_at_match: bool = True,
        screen_iterations: int = 5,
        screen_points: int = 32,
        abandon_error: float | None = None,
        inset: float | None = None,
        resolution: float = 0.001,
        margin: float = 0.03,
        cache_size: int = 65536,
    ):
        """
        object_set: an ObjectSet (its `polygons`, object-frame (V, 2) metres).
        world: the world the grids come from (cell size, nominal object centre, contact radius).
        num_orientations: initial yaws per object, evenly spaced in [0, 360) (paper: 36).
        error_threshold: an object matches when its mean point-to-model error is at most this (m).
        min_points: fewer contact cells than this give the uniform distribution (authors: 5).
        max_iterations: ICP iterations at most per alignment (most hypotheses stop far sooner).
        tolerance: a hypothesis has converged once an iteration moves its points by less (m).
        patience, min_gain: a hypothesis also stops after `patience` iterations in a row that
            did not lower its error by `min_gain` of it plus 1 micrometre (the lowest error it
            met stands): point-to-line steps converge in a few iterations, so one that has
            stopped improving is circling (points hopping between two branches of the curve)
            or sliding along a curve that fits no better.
        stop_at_match: stop aligning an object once one of its hypotheses is within
            error_threshold; its error is then the best found so far rather than the minimum.
        screen_iterations, screen_points, abandon_error: every (object, yaw) hypothesis first
            takes `screen_iterations` steps with at most `screen_points` points of the cloud;
            then only those within `abandon_error` (m; None means 3 * error_threshold), and the
            best of each object, go on with the whole cloud. ICP started within 5 degrees and
            7 mm of a fit reaches it in 2-4 steps; a hypothesis still this far off after
            screening is sliding towards a fit that a neighbouring start reaches sooner, if at
            all. 0 screen_iterations aligns every hypothesis with the whole cloud throughout.
        inset: how far inside the reach boundary the model curve lies (m); None means
            0.45 cells, the mean depth of outline cells (common.agents.icp_model).
        resolution, margin: cell size and extent beyond the curve of the line lookup table (m).
        cache_size: grids whose result is memoised (least recently used go first).
        """
        self.world = world if world is not None else WorldConfig()
        self.object_set = object_set
        self.num_orientations = int(num_orientations)
        self.error_threshold = float(error_threshold)
        self.min_points = int(min_points)
        self.max_iterations = int(max_iterations)
        self.tolerance = float(tolerance)
        self.patience = int(patience)
        self.min_gain = float(min_gain)
        self.stop_at_match = bool(stop_at_match)
        self.screen_iterations = int(screen_iterations)
        self.screen_points = int(screen_points)
        self.abandon_error = float(3.0 * self.error_threshold if abandon_error is None else abandon_error)
        self.step = float(self.world.step)
        self.center = np.asarray(self.world.object_center, dtype=np.float64)
        self.reach = float(contact_radius(self.world))
        self.inset = float(OUTLINE_DEPTH_CELLS * self.step if inset is None else inset)
        self.resolution = float(resolution)
        polygons = [np.ascontiguousarray(p, dtype=np.float64) for p in object_set.polygons]
        self.num_classes = len(polygons)
        tables, origins, shapes, offsets, total = [], [], [], [], 0
        for polygon in polygons:
            table, origin, shape = line_table(polygon, self.reach, self.inset, self.resolution, float(margin))
            tables.append(table)
            origins.append(origin)
            shapes.append(shape)
            offsets.append(total)
            total += shape[0] * shape[1]
        # All objects' lines in one flat table. The alignment works in cell units of each object's table: u = x / resolution + b
        # with b = 0.5 - origin / resolution, so that cell (floor(u), floor(v)) is the one whose
        # centre is nearest, and row offset + floor(u) * stride + floor(v) holds its line. A line
        # n . x = n . f becomes n . u = n . f / resolution + n . b in those units.
        inv = 1.0 / self.resolution
        bias = 0.5 - np.asarray(origins, dtype=np.float64) * inv  # (N, 2)
        table = np.concatenate(tables, axis=0).astype(np.float64)
        owner = np.repeat(np.arange(self.num_classes), [s[0] * s[1] for s in shapes])
        # Rows (n_u, n_v, c, 0) as float32, viewed as one complex128 each so that a single
        # 1-D take fetches a point's whole line (three separate takes cost three times as much).
        lines = np.zeros((len(table), 4), dtype=np.float32)
        lines[:, 0:2] = table[:, 0:2]
        lines[:, 2] = table[:, 2] * inv + table[:, 0] * bias[owner, 0] + table[:, 1] * bias[owner, 1]
        self._lines = lines.view(np.complex128).ravel()
        self._bias = bias
        self._high = np.asarray(shapes, dtype=np.int32) - 1  # (N, 2) largest cell index
        self._stride = np.asarray([s[1] for s in shapes], dtype=np.int32)  # (N,)
        self._offset = np.asarray(offsets, dtype=np.int32)  # (N,)
        if total >= 2**31:
            raise ValueError("line tables too large; use a coarser resolution")
        self._yaws = np.deg2rad(np.arange(self.num_orientations) * (360.0 / self.num_orientations))
        self._cache: OrderedDict[bytes, np.ndarray] = OrderedDict()
        self._cache_size = int(cache_size)

    # -- the alignment -------------------------------------------------------------------------

    def match_errors(self, points: np.ndarray) -> np.ndarray:
        """(N,) the smallest mean point-to-model error (m) over initial orientations, per object.

        `points` (K, 2) world metres. An empty cloud gives inf for every object. With
        stop_at_match, a matching object's error is the first found under the threshold.
        """
        return self._align(np.asarray(points, dtype=np.float64).reshape(-1, 2))[0]

    def _align(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Per object the smallest mean error (m) and the initial yaw (radians) that reached it."""
        n, num_yaws = self.num_classes, len(self._yaws)
        if len(points) == 0 or n == 0:
            return np.full(n, np.inf), np.zeros(n)
        _, error, _ = self._align_hypotheses(points, np.arange(n), self.stop_at_match)
        per_object = error.reshape(n, num_yaws) * self.resolution
        best = per_object.argmin(axis=1)
        return per_object[np.arange(n), best], self._yaws[best]

    def _align_hypotheses(self, points: np.ndarray, labels: np.ndarray,
                          stop_at_match: bool) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Align the cloud to objects `labels`, each from every initial yaw: the hypotheses' final
        (4, H) poses (cos, sin, T_u, T_v), their (H,) errors in cells (object by object, yaws in
        order), and the cloud's centroid (m), for `estimate_pose`.

        Hypothesis h = (object k, initial yaw) maps the cloud into k's table by
        u = R(theta_h) p'' + T_h, where p'' = (p - pbar) / resolution is the centred cloud in
        cell units; T_h is where the centroid lands.
        """
        num_yaws = len(self._yaws)
        n = len(labels)
        inv = 1.0 / self.resolution
        pbar = points.mean(axis=0)
        centred = (points - pbar) * inv

        # Initial hypotheses: the model's frame at the nominal centre c, turned by each yaw psi:
        # x = R(-psi) (p - c) = R(-psi) (p - pbar) + R(-psi) (pbar - c).
        obj = np.repeat(np.asarray(labels, dtype=np.int64), num_yaws)
        theta = np.tile(-self._yaws, n)
        cos, sin = np.cos(theta), np.sin(theta)
        d = (pbar - self.center) * inv
        pose = np.stack(
            [cos, sin, cos * d[0] - sin * d[1] + self._bias[obj, 0], sin * d[0] + cos * d[1] + self._bias[obj, 1]]
        ).astype(np.float32)  # (4, H): cos, sin, T_u, T_v
        error = np.full(len(obj), np.inf)

        alive = np.arange(len(obj))
        budget = self.max_iterations
        if self.screen_iterations > 0:
            screen = centred
            if len(centred) > self.screen_points:
                # Every k-th contact cell in grid order: a spread-out subset.
                screen = centred[np.linspace(0, len(centred) - 1, self.screen_points).round().astype(np.int64)]
            self._iterate(screen, obj, pose, alive, error, self.screen_iterations, converge=False,
                          stop_at_match=stop_at_match)
            per_object = error.reshape(n, num_yaws)
            close = per_object <= self.abandon_error / self.resolution
            close[np.arange(n), per_object.argmin(axis=1)] = True
            alive = np.flatnonzero(close.ravel())
            # The abandoned keep their screening error, which is above abandon_error.
            error[alive] = np.inf
            budget = max(self.max_iterations - self.screen_iterations, 1)
        self._iterate(centred, obj, pose, alive, error, budget, converge=True, stop_at_match=stop_at_match)
        return pose, error, pbar

    def _iterate(self, centred, obj, pose, alive, error, iterations, converge, stop_at_match):
        """Point-to-line ICP iterations for hypotheses `alive`, updating `pose` and `error` there.

        Each iteration looks up every point's tangent line and takes one Gauss-Newton step on the
        sum of squared point-to-line distances over (turn about T, T), solved in closed form.
        Error is the mean |point-to-line distance|, in cells. With `converge`, a hypothesis keeps
        the lowest error it met and leaves once a step moves its points by less than `tolerance`,
        or once `patience` iterations in a row have not lowered its error by `min_gain` of it
        plus a micrometre (its points hop between the lines of two branches of the curve); an
        evaluation follows the last step. Without, `iterations` steps are taken and `error`
        holds the error before the last one. `stop_at_match` as the constructor's.

        Written for few numpy calls per iteration: at the sizes met here each call costs about
        as much as the arithmetic it does.
        """
        num_points = len(centred)
        px = np.ascontiguousarray(centred[:, 0], dtype=np.float32)
        py = np.ascontiguousarray(centred[:, 1], dtype=np.float32)
        ones = np.ones(num_points, dtype=np.float32)
        inv_k = 1.0 / num_points
        # Turns are solved for as arcs at the cloud's RMS radius (cells), so that the three
        # unknowns share a scale and one small damping suits them all.
        radius = max(float(np.sqrt((centred**2).sum(axis=1).mean())), 1.0)
        damping = np.zeros((9, 1))
        damping[_DIAGONAL] = 1e-4 * num_points
        # Scales of the sums (turn row and column in arcs) and a trust region per step: a tenth
        # of a radian, 1 cm.
        sum_scale = np.array([1 / radius**2, 1 / radius, 1 / radius, 1 / radius, 1, 1, 1, 1, 1])[:, None]
        limit = np.array([0.1 * radius, 0.01 / self.resolution, 0.01 / self.resolution])[:, None]
        lower = -limit
        tolerance = self.tolerance / self.resolution
        improvement = 1e-6 / self.resolution
        threshold = self.error_threshold / self.resolution
        settle = np.zeros(self.num_classes, dtype=bool) if converge and stop_at_match else None
        keep_fraction = 1.0 - self.min_gain
        # (4, H) float32: cos, sin, T_u, T_v. C order matters: fancy indexing returns Fortran
        # order here, and numpy 2.4 ufuncs writing through out= to a strided view from such an
        # input have been seen to write wrong values.
        state = np.ascontiguousarray(pose[:, alive])
        best = error[alive]
        stall = np.zeros(len(alive), dtype=np.int32)
        cloud = np.stack([px, py, np.ones_like(px)])  # (3, K)
        changed = True
        for iteration in range(iterations + (1 if converge else 0)):
            if changed:
                hyp = obj[alive]
                high = self._high[hyp].T[:, :, None]  # (2, H, 1)
                stride = self._stride[hyp][:, None]
                offset = self._offset[hyp][:, None]
                count = len(alive)
                work = np.empty((4, count, num_points), dtype=np.float32)
                products = np.empty((9, count, num_points), dtype=np.float32)
                transform = np.empty((2, count, 3), dtype=np.float32)
                changed = False
            # Each hypothesis' transform as rows (cos, -sin, T_u) and (sin, cos, T_v); the cloud
            # placed (uv) and only turned (turned) in each hypothesis' table, (2, H, K).
            transform[0, :, 0] = state[0]
            transform[0, :, 1] = -state[1]
            transform[1, :, 0] = state[1]
            transform[1, :, 1] = state[0]
            transform[:, :, 2] = state[2:4]
            flat = transform.reshape(2 * count, 3)
            uv = (flat @ cloud).reshape(2, count, num_points)
            turned = (flat[:, :2] @ cloud[:2]).reshape(2, count, num_points)
            # The cell of each point, clamped to its table, and the cell's line n . u = c.
            cell = uv.astype(np.int32)
            np.maximum(cell, 0, out=cell)
            np.minimum(cell, high, out=cell)
            row = cell[0] * stride
            row += cell[1]
            row += offset
            line = np.take(self._lines, row).view(np.float32).reshape(count, num_points, 4)
            # Rows of `work`: d(residual)/d(turn), n_u, n_v, residual.
            np.copyto(work[1:4], line[:, :, :3].transpose(2, 0, 1))
            nu, nv = work[1], work[2]
            dot = nu * uv[0]
            dot += nv * uv[1]
            residual = np.subtract(dot, work[3], out=work[3])
            if converge:
                mean_error = (np.abs(residual) @ ones) * inv_k
                stalled = mean_error >= best * keep_fraction - improvement
                np.minimum(best, mean_error, out=best)
                stall += 1
                stall *= stalled
            elif iteration == iterations - 1:
                # Without `converge` only the error before the last step is wanted.
                best = (np.abs(residual) @ ones) * inv_k
            if iteration == iterations:
                break  # the evaluation after the last step
            # Turning by dtheta about T moves a point by dtheta * (-turned_v, turned_u).
            jturn = np.multiply(turned[0], nv, out=work[0])
            jturn -= turned[1] * nu
            # Normal equations: sums over points of the products of the rows of `work`
            # (numbered as in _solve_normal); their solution is the step.
            np.multiply(work[0:1], work, out=products[0:4])
            np.multiply(work[1:2], work[1:], out=products[4:7])
            np.multiply(work[2:3], work[2:], out=products[7:9])
            sums = (products.reshape(9 * count, num_points) @ ones).reshape(9, count) * sum_scale
            sums += damping
            delta = _solve_normal(sums)
            np.minimum(np.maximum(delta, lower, out=delta), limit, out=delta)
            dtheta = delta[0] * (1.0 / radius)
            dc, ds = np.cos(dtheta), np.sin(dtheta)
            cos = dc * state[0] - ds * state[1]
            state[1] = ds * state[0] + dc * state[1]
            state[0] = cos
            state[2:4] += delta[1:3]
            if converge:
                keep = np.abs(delta).sum(axis=0) >= tolerance
                keep &= stall < self.patience
                if settle is not None:
                    # An object one of whose hypotheses is within the threshold matches, and
                    # its other hypotheses can only lower an error already under it.
                    settle[hyp[best <= threshold]] = True
                    keep &= ~settle[hyp]
                if np.count_nonzero(keep) < count:
                    pose[:, alive] = state
                    error[alive] = best
                    alive, best, stall = alive[keep], best[keep], stall[keep]
                    state = np.ascontiguousarray(state[:, keep])
                    changed = True
                    if len(alive) == 0:
                        break
        pose[:, alive] = state
        error[alive] = best

    # -- decisions -----------------------------------------------------------------------------

    def _probabilities(self, points: np.ndarray) -> np.ndarray:
        n = self.num_classes
        if len(points) < self.min_points:
            return np.full(n, 1.0 / n)
        matched = self.match_errors(points) <= self.error_threshold
        count = int(matched.sum())
        if count == 0:
            return np.full(n, 1.0 / n)
        return matched.astype(np.float64) / count

    def predict_proba(self, grids: np.ndarray) -> np.ndarray:
        """(B, N) probabilities for grids (B, 1, 60, 60) (or one (1, 60, 60) / (60, 60) grid).

        The grids are the discriminator's view (marker removed); only their contact cells (255)
        are read, so a marker left in changes nothing. Not checked: grids were checked where they
        entered (`common.sim.grid.as_grid_batch`).
        """
        grids = np.asarray(grids).reshape(-1, *GRID_SHAPE)
        size = grids.shape[-1]
        masks = grids.reshape(len(grids), size * size) == CONTACT  # explicit: a batch may be empty
        out = np.empty((len(grids), self.num_classes), dtype=np.float64)
        for b, mask in enumerate(masks):
            key = np.packbits(mask).tobytes()
            probs = self._cache.get(key)
            if probs is None:
                cells = np.flatnonzero(mask)
                points = np.stack([cells // size, cells % size], axis=1).astype(np.float64) * self.step
                probs = self._probabilities(points)
                probs.setflags(write=False)
                self._cache[key] = probs
                if len(self._cache) > self._cache_size:
                    self._cache.popitem(last=False)
            else:
                self._cache.move_to_end(key)
            out[b] = probs
        return out

    def estimate_pose(self, judged: np.ndarray, label: int | None = None) -> PoseEstimate | None:
        """The pose of object `label` (default: the prediction) in the env's convention, from its
        best alignment to the contact cells of one grid `judged`; None under `min_points` cells.

        The object is aligned from every initial yaw to convergence (no stop at the first match:
        the pose, not the decision, is wanted), and the hypothesis of smallest error gives the pose.
        That hypothesis maps a world point p to the object frame by
        x = R(theta) (p - pbar) + resolution (T - b), with b the table's bias; the env places the
        object frame at origin o turned by yaw, x = R(-yaw) (p - o), so yaw = -theta and
        o = pbar - R(yaw) resolution (T - b). The shift is o less the nominal object centre."""
        grid = np.asarray(judged).reshape(GRID_SHAPE[1:])
        cells = np.argwhere(grid == CONTACT)
        if len(cells) < self.min_points:
            return None
        if label is None:
            label = int(self.predict_proba(grid).argmax())
        label = int(label)
        if not 0 <= label < self.num_classes:
            raise ValueError(f"label {label} outside 0..{self.num_classes - 1}")
        points = cells.astype(np.float64) * self.step
        pose, error, pbar = self._align_hypotheses(points, np.array([label]), stop_at_match=False)
        best = int(np.argmin(error))
        cos, sin, t_u, t_v = (float(v) for v in pose[:, best])
        yaw = -math.atan2(sin, cos)
        offset = self.resolution * (np.array([t_u, t_v]) - self._bias[label])
        c, s = math.cos(yaw), math.sin(yaw)
        origin = pbar - np.array([c * offset[0] - s * offset[1], s * offset[0] + c * offset[1]])
        shift = origin - self.center
        return PoseEstimate(math.degrees(yaw), float(shift[0]), float(shift[1]))


# Sums of products over points, numbered: 0 j j, 1 j n_u, 2 j n_v, 3 j r, 4 n_u n_u, 5 n_u n_v,
# 6 n_u r, 7 n_v n_v, 8 n_v r (j the turn column, r the residual): A's upper triangle and g.
_DIAGONAL = np.array([0, 4, 7])
# The cofactors c00 c01 c02 c11 c12 c22 of the symmetric A = [[0 1 2] [1 4 5] [2 5 7]] are
# c = A[p] A[q] - A[r] A[s]; one gather of the rows p, q, r, s (in this order) serves them all.
_COFACTOR_ROWS = np.array(
    [4, 2, 1, 0, 1, 0] + [7, 5, 5, 7, 2, 4] + [5, 1, 2, 2, 0, 1] + [5, 7, 4, 2, 5, 1]
)
# The adjugate of A (symmetric) from the cofactors, row by row, and the g each entry multiplies.
_ADJUGATE = np.array([0, 1, 2, 1, 3, 4, 2, 4, 5])
_GRADIENT = np.array([3, 6, 8] * 3)


def _solve_normal(sums: np.ndarray) -> np.ndarray:
    """delta (3, H) solving A delta = -g for each column of `sums` (9, H), by cofactors."""
    count = sums.shape[1]
    rows = sums[_COFACTOR_ROWS]
    cofactors = rows[0:6] * rows[6:12]
    cofactors -= rows[12:18] * rows[18:24]
    determinant = (sums[:3] * cofactors[:3]).sum(axis=0)  # a00 c00 + a01 c01 + a02 c02
    step = (cofactors[_ADJUGATE] * sums[_GRADIENT]).reshape(3, 3, count).sum(axis=1)
    step *= -1.0 / determinant
    return step
