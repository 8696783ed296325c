"""The Bayes limit: an exact posterior over (object, yaw, x shift, y shift) from the readings.

The simulator's model is known: the polygons, the contact radius PyBullet realises
(`common.sim.world.contact_radius`), the pose prior (`WorldConfig`: yaw uniform in `yaw_range_deg`,
shift uniform within +-`translate_range`/2 of `object_center`) and the flip probability p. So the
posterior over the object given the readings is computable, and no discriminator can do better on
the same readings. This module computes it on a grid of hypotheses, each with its predicted
contact map (`common.agents.bayes_maps`: the hypotheses, their maps and the maps' cache):

* **Update.** A hypothesis gives cell k the probability t = s (1 - f) + (1 - s) f of being truly in
  contact: its share s, with a model-mismatch floor f for what the grid does not know (the true
  pose lies between grid points; PyBullet's finger is a tessellated sphere). The cell's truth is
  fixed within an episode and each reading of it flips with the sensor's probability p, so
  c contact and n free readings of the cell have likelihood t (1-p)^c p^n + (1-t) p^c (1-p)^n
  under the hypothesis; a first reading disagrees with a binary map with probability
  q = p (1 - f) + f (1 - p). A reading adds to each hypothesis the change of that cell's
  log-likelihood, by its count there: one vector add per reading (for binary maps one masked
  add), kept per env slot.
* **Output.** The object posterior is the marginal over poses (hypotheses more than `LOG_CUT` =
  40 nats below the best left out: together at most about 1e-12 of it); `predict_proba` returns
  it, so the 0.98 stop rule of the evaluation applies unchanged.
* **Refinement on continuous poses.** A followed slot whose grid posterior exceeds
  `refine_above` reports instead the posterior `refine` computes on continuous poses
  (`common.agents.bayes_refinement`), which the stop rule and the explorer then use.
* **Pose.** `estimate_pose` gives the pose of one object under the posterior (the paper's future
  work), as a `common.sim.pose.PoseEstimate`: from the refinement's leaves where there is one.

Every in-grid move reads the sensor (a move into a known cell too), so the readings are more than
the grid shows: an env slot followed through `start_episode` and `observe_readings` (what
`common.evaluation.trials` does for a discriminator that has them) gets every reading; `predict_proba`
on bare grids counts each revealed cell as one reading of what it shows. With ``readings="grid"`` a
followed slot counts its grid in that way too (a reading replaces its cell's, as the grid's encoder
does), which is the posterior of what a grid-reading discriminator is given.
"""

from __future__ import annotations

import math
import zlib
from pathlib import Path

import numpy as np

from common.agents.bayes_maps import hypothesis_grid, load_maps, unpack_counts
from common.agents.bayes_refinement import PoseRefinement, Refinement
from common.agents.contact_geometry import cell_centres
from common.config.schema import BAYES_READINGS, BayesConfig, WorldConfig
from common.sim.grid import CONTACT, CURRENT, FREE, GRID_SIZE, grid_batch_view
from common.sim.pose import PoseEstimate


def _object_entropy(mass: np.ndarray) -> np.ndarray:
    """Entropy (nats) over the last axis of unnormalised non-negative masses."""
    total = mass.sum(axis=-1, keepdims=True)
    with np.errstate(divide="ignore", invalid="ignore"):
        p = np.where(total > 0, mass / total, 0.0)
        terms = np.where(p > 0, -p * np.log(np.where(p > 0, p, 1.0)), 0.0)
    return terms.sum(axis=-1)


class BayesDiscriminator:
    """The exact posterior on a grid of hypotheses; see the module docstring.

    Two ways in: `predict_proba(grids)` (the `Discriminator` protocol; each revealed cell is one
    reading of what it shows), and per env slot `start_episode(slot, grid)` then
    `observe_readings(slots, cells, readings)` after every step, with `episode_proba(slots)` the
    object posterior of each followed slot. The explorer `info-gain` asks `reading_information`
    and `informative_cells` of a followed slot.
    """

    follows_readings = True

    # Hypotheses more than this many nats below the most probable one weigh nothing in the
    # posterior a slot reports (together at most hypotheses x e^-40, about 1e-12 of it); their
    # log-likelihoods are still updated, so one that comes back is counted again.
    LOG_CUT = 40.0
    # Objects whose best hypothesis lies more than this many nats below the most probable are left
    # out of a refinement: the grid's log-likelihoods err by a few nats, not by e^20.
    REFINE_CUT = 20.0

    def __init__(self, object_set, world: WorldConfig | None = None, yaws: int | None = None,
                 shifts: int | None = None, yaw_subsamples: int | None = None, shift_subsamples: int | None = None,
                 mismatch: float | None = None, sensor_noise: float | None = None, cache_dir: Path | None = None,
                 refine_above: float | None = None, refine_cells: int | None = None, refine_rounds: int | None = None,
                 refine_splits: int | None = None, refine_mismatch: float | None = None,
                 refine_update_rounds: int | None = None, refine_max_leaves: int | None = None,
                 readings: str | None = None):
        from common.sim.world import contact_radius  # PyBullet: see common.agents.bayes_maps.load_maps

        self.world = world or WorldConfig()
        self.grid = hypothesis_grid(yaws, shifts, yaw_subsamples, shift_subsamples)
        self.mismatch = float(BayesConfig().mismatch if mismatch is None else mismatch)
        if not 0.0 <= self.mismatch < 0.5:
            raise ValueError(f"mismatch must be in [0, 0.5), got {self.mismatch}")
        self.object_set = object_set
        self.num_classes = int(object_set.num_classes)
        # The flip probability it assumes: the world's unless told otherwise (to measure what a
        # wrong sensor model costs).
        self.sensor_noise = float(self.world.sensor_noise if sensor_noise is None else sensor_noise)
        if not 0.0 < self.sensor_noise < 0.5:
            raise ValueError(f"the sensor noise it assumes must lie in (0, 0.5), got {self.sensor_noise}")
        # The always-contact cells the maps also hold tell no hypothesis apart: only the
        # informative cells are read.
        cells, planes, _always = load_maps(object_set, self.world, self.grid, cache_dir)
        self.cells = cells  # flat indices of the informative cells
        self.planes = planes  # (bit planes, cells, hypotheses / 8): one reading's row is contiguous
        self.poses_per_object = self.grid.poses_per_object
        self.num_hypotheses = self.num_classes * self.poses_per_object
        self.labels = np.repeat(np.arange(self.num_classes), self.poses_per_object)
        # Flat cell -> row of the planes, -1 for cells that say the same under every hypothesis.
        self.cell_row = np.full(GRID_SIZE * GRID_SIZE, -1, dtype=np.int64)
        self.cell_row[cells] = np.arange(len(cells))
        levels = self.grid.levels
        # P(the cell is truly in contact) for a hypothesis whose share s of subsampled poses
        # touches it: s, with the mismatch floor f on either side.
        truth = np.arange(levels + 1) / levels * (1.0 - 2.0 * self.mismatch) + self.mismatch
        with np.errstate(divide="ignore"):
            self._log_truth, self._log_not = np.log(truth), np.log1p(-truth)
        p = self.sensor_noise
        self._log_agree, self._log_flip = math.log1p(-p), math.log(p)
        self._tables: dict[tuple[int, int], tuple[np.ndarray, np.ndarray]] = {}
        self._log = np.zeros((0, self.num_hypotheses))  # per followed slot: log-likelihood up to a constant
        self._reads = np.zeros((0, len(cells), 2), dtype=np.int32)  # per slot and cell: contact, free readings
        self._posterior: dict[int, tuple[np.ndarray, np.ndarray]] = {}  # per followed slot, until its next reading
        config = BayesConfig()
        # "grid": a followed slot counts the grid as it stands, as a grid-reading discriminator
        # sees it: a reading replaces what its cell showed instead of adding to it.
        self.readings = config.readings if readings is None else str(readings)
        if self.readings not in BAYES_READINGS:
            raise ValueError(f"readings must be one of {list(BAYES_READINGS)}, got {self.readings!r}")
        self.refine_above = float(config.refine_above if refine_above is None else refine_above)
        pick = lambda value, default: type(default)(default if value is None else value)  # noqa: E731
        self.refine_cells = pick(refine_cells, config.refine_cells)
        self.refine_rounds = pick(refine_rounds, config.refine_rounds)
        self.refine_splits = pick(refine_splits, config.refine_splits)
        self.refine_update_rounds = pick(refine_update_rounds, config.refine_update_rounds)
        self.refine_max_leaves = pick(refine_max_leaves, config.refine_max_leaves)
        self.refine_mismatch = pick(refine_mismatch, config.refine_mismatch)
        if min(self.refine_cells, self.refine_splits) < 1 or min(self.refine_rounds, self.refine_update_rounds) < 0:
            raise ValueError("refinement needs at least 1 cell and 1 split per round, and rounds >= 0")
        if not 0.0 < self.refine_mismatch < 0.5:
            raise ValueError(f"refine_mismatch must be in (0, 0.5), got {self.refine_mismatch}")
        self._radius = contact_radius(self.world)
        self._poses = self.grid.poses(self.world)  # (poses_per_object, 3), hypothesis order
        self._cell_points = cell_centres(self.world).reshape(-1, 2)  # finger axis of every flat cell
        self._refined: dict[int, Refinement] = {}  # per followed slot, until its next reading
        self._refiners: dict[int, PoseRefinement] = {}  # per followed slot, for its episode

    # ------------------------------------------------------------------ the maps
    def cell_counts(self, row: int, hypotheses: np.ndarray | None = None) -> np.ndarray:
        """uint8 counts at informative cell `row`: of every hypothesis, or of `hypotheses` (indices)."""
        if hypotheses is None:
            return unpack_counts(self.planes, int(row), self.num_hypotheses)
        hypotheses = np.asarray(hypotheses, dtype=np.int64)
        byte, bit = hypotheses >> 3, (hypotheses & 7).astype(np.uint8)
        counts = (self.planes[0, int(row), byte] >> bit) & 1
        for b in range(1, len(self.planes)):
            counts |= ((self.planes[b, int(row), byte] >> bit) & 1) << b
        return counts

    def hypothesis_counts(self, hypotheses: np.ndarray) -> np.ndarray:
        """(len(hypotheses), cells) uint8: the whole maps of some hypotheses."""
        hypotheses = np.asarray(hypotheses, dtype=np.int64)
        byte, bit = hypotheses >> 3, (hypotheses & 7).astype(np.uint8)
        counts = (self.planes[0][:, byte] >> bit) & 1
        for b in range(1, len(self.planes)):
            counts |= ((self.planes[b][:, byte] >> bit) & 1) << b
        return np.ascontiguousarray(counts.T)

    def _cell_tables(self, contact_reads: int, free_reads: int) -> tuple[np.ndarray, np.ndarray]:
        """(log-likelihood, P(truly contact)) of a cell's readings so far, by a hypothesis's count there.

        A hypothesis that gives the cell probability t of being truly in contact (its share of
        touching subsampled poses, floored by the mismatch) explains c contact and f free readings
        by t (1-p)^c p^f + (1-t) p^c (1-p)^f: the cell's truth is fixed within an episode, so its
        readings are independent only given that truth, and reading one cell again counts as
        evidence about the sensor, not again about the pose."""
        key = (contact_reads, free_reads)
        tables = self._tables.get(key)
        if tables is None:
            if_contact = self._log_truth + contact_reads * self._log_agree + free_reads * self._log_flip
            if_free = self._log_not + contact_reads * self._log_flip + free_reads * self._log_agree
            log_likelihood = np.logaddexp(if_contact, if_free)
            tables = self._tables[key] = (log_likelihood, np.exp(if_contact - log_likelihood))
        return tables

    def _add_change(self, log: np.ndarray, row: int, change: np.ndarray) -> None:
        """log += change[count of each hypothesis at `row`], up to a constant common to all."""
        if len(self.planes) == 1:  # binary maps: one masked add of the difference
            bits = np.unpackbits(self.planes[0, row], count=self.num_hypotheses, bitorder="little")
            np.add(log, change[1] - change[0], out=log, where=bits.view(bool))
        else:
            log += change[self.cell_counts(row)]

    # ------------------------------------------------------------------ grids as evidence
    def _grid_log_likelihood(self, grid: np.ndarray) -> np.ndarray:
        return self._grid_evidence(grid)[0]

    def _grid_evidence(self, grid: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(log-likelihood, rows read contact, rows read free) of a grid, each revealed cell one reading."""
        flat = np.asarray(grid).reshape(-1)
        rows = self.cell_row
        contact = rows[(flat == CONTACT) & (rows >= 0)]
        free = rows[((flat == FREE) | (flat == CURRENT)) & (rows >= 0)]
        log = np.zeros(self.num_hypotheses)
        if_contact, if_free = self._cell_tables(1, 0)[0], self._cell_tables(0, 1)[0]
        for row in contact.tolist():
            self._add_change(log, row, if_contact)
        for row in free.tolist():
            self._add_change(log, row, if_free)
        return log, contact, free

    def predict_proba(self, grids: np.ndarray) -> np.ndarray:
        batch = grid_batch_view(grids)
        out = np.empty((len(batch), self.num_classes))
        for i, grid in enumerate(batch):
            out[i] = self._marginal(self._grid_log_likelihood(grid))
        return out

    # ------------------------------------------------------------------ followed slots
    def _ensure(self, slot: int) -> None:
        if slot >= len(self._log):
            grown = np.zeros((slot + 1, self.num_hypotheses))
            grown[:len(self._log)] = self._log
            self._log = grown
            reads = np.zeros((slot + 1, *self._reads.shape[1:]), dtype=self._reads.dtype)
            reads[:len(self._reads)] = self._reads
            self._reads = reads

    def start_episode(self, slot: int, grid: np.ndarray) -> None:
        """Slot `slot` began an episode whose grid (after the start-on-border walk) is `grid`.

        Every revealed cell of that walk was read exactly once (its cells are distinct; the
        start cell, never read, is free under every hypothesis), so the grid is its readings."""
        slot = int(slot)
        self._ensure(slot)
        self._log[slot], contact, free = self._grid_evidence(grid)
        self._reads[slot] = 0
        self._reads[slot, contact, 0] = 1
        self._reads[slot, free, 1] = 1
        self._posterior.pop(slot, None)
        self._refined.pop(slot, None)
        self._refiners.pop(slot, None)

    def observe_readings(self, slots: np.ndarray, cells: np.ndarray, readings: np.ndarray) -> None:
        """One reading per row: slot `slots[i]` read cell `cells[i]` (flat) as `readings[i]` (contact).

        One vector add per reading: the change of the cell's log-likelihood, looked up by each
        hypothesis's count there (for binary maps, one masked add)."""
        rows = self.cell_row[np.asarray(cells, dtype=np.int64)]
        for slot, row, contact in zip(np.asarray(slots).tolist(), rows.tolist(), np.asarray(readings).tolist()):
            if row < 0:
                continue  # the same under every hypothesis
            self._ensure(slot)
            reads = self._reads[slot, row]
            before = self._cell_tables(int(reads[0]), int(reads[1]))[0]
            if self.readings == "grid":  # the cell now shows this reading alone, as the grid does
                shown = (1, 0) if contact else (0, 1)
                if tuple(reads) == shown:
                    continue  # it showed this already: the grid is as it was
                reads[:] = shown
            else:
                reads[0 if contact else 1] += 1
            after = self._cell_tables(int(reads[0]), int(reads[1]))[0]
            self._add_change(self._log[slot], row, after - before)
            self._posterior.pop(slot, None)
            self._refined.pop(slot, None)

    def support(self, slot: int) -> tuple[np.ndarray, np.ndarray]:
        """(hypotheses, normalised weights) of a followed slot: those within `LOG_CUT` nats of the
        most probable, which hold all of its posterior but about 1e-12."""
        slot = int(slot)
        cached = self._posterior.get(slot)
        if cached is None:
            log = self._log[slot]
            top = log.max()
            kept = np.flatnonzero(log >= top - self.LOG_CUT)
            weights = np.exp(log[kept] - top)
            cached = self._posterior[slot] = (kept, weights / weights.sum())
        return cached

    def _marginal(self, log: np.ndarray) -> np.ndarray:
        top = log.max()
        kept = np.flatnonzero(log >= top - self.LOG_CUT)
        mass = np.bincount(self.labels[kept], np.exp(log[kept] - top), minlength=self.num_classes)
        return mass / mass.sum()

    def episode_proba(self, slots: np.ndarray) -> np.ndarray:
        """(len(slots), num_classes) object posterior of each followed slot: on the grid, or, where
        that exceeds `refine_above`, refined on continuous poses (`refine`)."""
        out = []
        for slot in np.asarray(slots).reshape(-1).tolist():
            kept, weights = self.support(slot)
            proba = np.bincount(self.labels[kept], weights, minlength=self.num_classes)
            if proba.max() > self.refine_above:
                proba = self.refine(slot).proba
            out.append(proba)
        return np.stack(out)

    def refine(self, slot: int) -> Refinement:
        """The object posterior of a followed slot on continuous poses, near the grid's survivors.

        The grid's share maps cannot tell a region of consistent poses far smaller than a
        hypothesis's cell from none, and their cells' independence counts one outline several
        times: the grid's posterior is over-confident (docs/results.md). Here each object within
        `REFINE_CUT` nats of the best keeps the cells of its `refine_cells` most probable
        hypotheses, and its evidence is the integral over them of the exact likelihood of the
        slot's readings, each read cell's truth given by PyBullet's measured contact curve
        (`contact_probability`, floored by `refine_mismatch`), estimated by the slot's
        `PoseRefinement`: built with `refine_rounds` rounds at the episode's first refinement, then
        told each later reading and cut `refine_update_rounds` rounds more, and built again past
        `refine_max_leaves` leaves. The prior is uniform and every cell has the same volume, so the
        posterior is the evidences normalised. Cached until the slot's next reading."""
        slot = int(slot)
        cached = self._refined.get(slot)
        if cached is not None:
            return cached
        reads = self._reads[slot]
        refinement = self._refiners.get(slot)
        fresh = refinement is None
        rounds = self.refine_update_rounds
        if fresh:
            # Seeded by the readings when it begins, so that one slot's history always gives the
            # same refinement.
            read_now = np.flatnonzero(reads.sum(axis=1))
            rng = np.random.default_rng(zlib.crc32(read_now.tobytes() + reads[read_now].tobytes()))
            refinement = self._refiners[slot] = PoseRefinement(self.object_set.polygons, self.world, self._radius,
                                                               self.refine_mismatch, rng)
            rounds = self.refine_rounds
        # The read cells in the order first read: those the refinement knows, then the new ones.
        read_now = reads.sum(axis=1) > 0
        known = np.zeros(len(reads), dtype=bool)
        known[refinement.rows] = True
        rows = np.concatenate([refinement.rows, np.flatnonzero(read_now & ~known)])
        refinement.rows = rows
        contact, free = reads[rows, 0].astype(np.float64), reads[rows, 1].astype(np.float64)
        # Log-likelihood of each read cell's readings if it truly is in contact, or free.
        refinement.read(self._cell_points[self.cells[rows]],
                        contact * self._log_agree + free * self._log_flip,
                        contact * self._log_flip + free * self._log_agree)
        log = self._log[slot]
        top = log.max()
        low, high = self.world.yaw_range_deg
        widths = np.array([(high - low) / self.grid.yaws, *(2 * [self.world.translate_range / self.grid.shifts])])
        poses = self._poses
        labels, chosen = [], []
        for label in range(self.num_classes):
            block = log[label * self.poses_per_object:(label + 1) * self.poses_per_object]
            if block.max() < top - self.REFINE_CUT:
                continue
            take = min(self.refine_cells, len(block))
            chosen.append(np.argpartition(-block, take - 1)[:take])
            labels.append(np.full(take, label))
        chosen, labels = np.concatenate(chosen), np.concatenate(labels)
        refinement.add_boxes(labels, chosen, poses[chosen], np.repeat(widths[None], len(chosen), axis=0))
        refinement.split(rounds, self.refine_splits)
        if len(refinement.labels) > self.refine_max_leaves and not fresh:
            # A long episode whose posterior stays broad (a random walk) grows leaves each reading,
            # and every reading costs time in proportion: start again from the grid's cells.
            del self._refiners[slot]
            return self.refine(slot)
        evidence = refinement.evidence()
        proba = np.exp(evidence - evidence.max())
        result = self._refined[slot] = Refinement(proba / proba.sum(), refinement.leaves())
        return result

    # ------------------------------------------------------------------ pose
    # The pose estimate is the posterior mean over the hypotheses whose yaw lies within this of
    # the most probable hypothesis's (yaw differences taken the short way round): finer than the
    # grid's steps where the posterior spreads over neighbouring hypotheses, and not pulled
    # between the modes of a posterior that is still unsure of the yaw.
    POSE_WINDOW_DEG = 15.0

    def estimate_pose(self, judged, label: int | None = None) -> PoseEstimate:
        """The pose of object `label` (default: the most probable object), in the env's convention.

        `judged` is a followed slot (an int: its posterior) or one grid without the marker (each
        revealed cell one reading, as `predict_proba`). Conditioned on the object, the estimate is
        the posterior mean of the yaw (as an offset from the most probable hypothesis's yaw, wrapped
        to [-180, 180) when the prior covers the whole circle) and of the shift, over the hypotheses
        within `POSE_WINDOW_DEG` of that yaw. Hypotheses are already in the env's convention: the
        object frame turned by yaw and put at object_center + shift (`common.agents.contact_geometry`).

        For a followed slot the mean is taken over the refinement's leaves (`refine`), when it
        kept the object: their poses are drawn where the readings are explained, far finer than
        the hypotheses."""
        if isinstance(judged, (int, np.integer)):
            if self.refine_above < 1.0:
                found = self._refined_pose(int(judged), label)
                if found is not None:
                    return found
            log = self._log[int(judged)]
        else:
            log = self._grid_log_likelihood(judged)
        shape = (self.num_classes, self.grid.yaws, self.grid.shifts, self.grid.shifts)
        if label is None:
            label = int(np.argmax(self._marginal(log)))
        label = int(label)
        if not 0 <= label < self.num_classes:
            raise ValueError(f"label {label} outside 0..{self.num_classes - 1}")
        return self._local_mean_pose(self._poses, log.reshape(shape)[label].ravel())

    def _local_mean_pose(self, poses: np.ndarray, log_mass: np.ndarray) -> PoseEstimate:
        """The mean of (n, 3) `poses` (yaw degrees, x and y shift) weighed by exp(`log_mass`), over
        those whose yaw lies within `POSE_WINDOW_DEG` of the heaviest one's (the short way round
        when the prior covers the whole circle); the yaw as an offset from the heaviest's."""
        weights = np.exp(log_mass - log_mass.max())
        best_yaw = poses[int(np.argmax(log_mass)), 0]
        offsets = poses[:, 0] - best_yaw
        low, high = self.world.yaw_range_deg
        if high - low >= 360.0 - 1e-9:
            offsets = (offsets + 180.0) % 360.0 - 180.0
        weights = weights * (np.abs(offsets) <= self.POSE_WINDOW_DEG + 1e-9)
        total = weights.sum()
        return PoseEstimate(float(best_yaw + (weights * offsets).sum() / total),
                            float((weights * poses[:, 1]).sum() / total), float((weights * poses[:, 2]).sum() / total))

    def _refined_pose(self, slot: int, label: int | None) -> PoseEstimate | None:
        """The posterior mean pose of object `label` over the slot's refinement's leaves, or None
        when the refinement left the object out."""
        refinement = self.refine(slot)
        if label is None:
            label = int(np.argmax(refinement.proba))
        leaves = refinement.leaves[refinement.leaves[:, 0] == int(label)]
        if len(leaves) == 0:
            return None
        return self._local_mean_pose(leaves[:, 1:4], leaves[:, 4] + leaves[:, 5])

    # ------------------------------------------------------------------ for the explorer
    def explorer_support(self, slot: int) -> tuple[np.ndarray, np.ndarray]:
        """The support the explorer weighs readings by: `support`, with each object's hypotheses
        scaled so that the object marginal is the refinement's, where the slot has one for its
        current readings. Otherwise, when the grid is sure and the refinement is not, the
        explorer would see nothing left to learn and wander (episodes of 800 to 2,000 moves)."""
        kept, weights = self.support(slot)
        refinement = self._refined.get(int(slot))
        if refinement is None:
            return kept, weights
        labels = self.labels[kept]
        grid = np.bincount(labels, weights, minlength=self.num_classes)
        with np.errstate(divide="ignore", invalid="ignore"):
            scale = np.where(grid > 0, refinement.proba / grid, 0.0)
        scaled = weights * scale[labels]
        return kept, scaled / scaled.sum()

    def reading_information(self, slot: int, cells: np.ndarray) -> np.ndarray:
        """Expected reduction of the object entropy (nats) from one reading at each flat cell.

        The mutual information between the object and the reading, under the slot's posterior and
        the sensor model; 0 for cells that say the same under every hypothesis."""
        cells = np.asarray(cells, dtype=np.int64).reshape(-1)
        rows = self.cell_row[cells]
        gains = np.zeros(len(cells))
        known = rows >= 0
        if not known.any():
            return gains
        kept, weights = self.explorer_support(slot)
        labels = self.labels[kept]
        object_mass = np.bincount(labels, weights, minlength=self.num_classes)
        touching = np.empty((int(known.sum()), self.num_classes))
        for i, row in enumerate(rows[known].tolist()):
            reads = self._reads[int(slot), row] if int(slot) < len(self._reads) else (0, 0)
            truly_contact = self._cell_tables(int(reads[0]), int(reads[1]))[1]
            share = truly_contact[self.cell_counts(row, kept)]
            touching[i] = np.bincount(labels, share * weights, minlength=self.num_classes)
        gains[known] = self._information(object_mass, touching)
        return gains

    def _information(self, object_mass: np.ndarray, touching: np.ndarray) -> np.ndarray:
        """I(object; reading) per cell, from each object's mass and its mass-weighted probability
        that the cell is truly in contact, (objects,) and (cells, objects)."""
        p = self.sensor_noise
        p_contact = p * object_mass + (1.0 - 2.0 * p) * touching  # joint P(reading contact, object)
        p_free = object_mass - p_contact
        expected = (p_contact.sum(axis=1) * _object_entropy(p_contact)
                    + p_free.sum(axis=1) * _object_entropy(p_free))
        return _object_entropy(object_mass[None, :])[0] - expected

    def informative_cells(self, slot: int, min_gain: float, max_hypotheses: int = 256) -> tuple[np.ndarray, np.ndarray]:
        """(flat cells, gains) of every cell not yet read whose reading is worth more than `min_gain` nats.

        Computed over the most probable hypotheses only (at most `max_hypotheses`, fewer when
        fewer hold all but 1e-6 of the mass), in float32: the explorer uses it to choose where to
        head, not to judge, and it must stay within a step's few milliseconds."""
        support, weights = self.explorer_support(slot)
        if max_hypotheses < len(weights):
            candidates = np.argpartition(-weights, max_hypotheses)[:max_hypotheses]
        else:
            candidates = np.arange(len(weights))
        order = candidates[np.argsort(-weights[candidates])]
        held = int(np.searchsorted(np.cumsum(weights[order]), 1.0 - 1e-6)) + 1
        kept = np.sort(order[:held])  # positions in the support, so hypotheses in increasing order
        labels = self.labels[support[kept]]
        # Kept is sorted, so each object's hypotheses are one run: sum the runs. (No BLAS: its
        # threads fight the evaluation's processes for the cores and make this 30 times slower.)
        present, starts = np.unique(labels, return_index=True)
        kept_weights = weights[kept].astype(np.float32)
        truth = self._cell_tables(0, 0)[1].astype(np.float32)  # P(truly contact) of an unread cell, by count
        weighted = truth[self.hypothesis_counts(support[kept])] * kept_weights[:, None]
        touching = np.zeros((len(self.cells), self.num_classes))
        touching[:, present] = np.add.reduceat(weighted, starts, axis=0).T  # (cells, objects)
        object_mass = np.zeros(self.num_classes)
        object_mass[present] = np.add.reduceat(kept_weights.astype(np.float64), starts)
        gains = self._information(object_mass, touching)
        unread = self._reads[int(slot)].sum(axis=1) == 0
        chosen = np.flatnonzero((gains > min_gain) & unread)
        return self.cells[chosen], gains[chosen]
