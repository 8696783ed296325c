"""The Bayes posterior refined on continuous poses: leaves of poses where the readings are explained.

A followed slot whose object posterior on the grid of hypotheses exceeds `refine_above` reports
instead the posterior `BayesDiscriminator.refine` computes with a `PoseRefinement`: the exact
likelihood of its readings integrated over the surviving objects' best cells of the pose prior
(stratified Monte Carlo leaves that zoom in where the readings are explained), with each read
cell's truth given by PyBullet's measured contact curve near the grown outline
(`CONTACT_CURVE_P`). The grid's shares cannot resolve the tiny regions of poses the readings
allow, and were over-confident; the refinement is what the stop rule and the explorer then use,
and its leaves give the pose estimate (`BayesDiscriminator.estimate_pose`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from common.agents.contact_geometry import to_object_frame
from common.config.schema import WorldConfig


@dataclass
class Refinement:
    """One env's object posterior refined on continuous poses, and the leaves it was computed on.

    `leaves` is (n, 6): object, yaw (degrees), x shift, y shift (metres) of each leaf's sampled pose,
    the leaf's log prior volume (relative to one hypothesis's cell) and the log-likelihood of the
    readings at that pose."""

    proba: np.ndarray
    leaves: np.ndarray


def _leaf_children(centres: np.ndarray, widths: np.ndarray, parts: int) -> tuple[np.ndarray, np.ndarray]:
    """Each (yaw, x, y) box cut into parts^3 equal boxes: (n parts^3, 3) centres and widths."""
    steps = (np.arange(parts) + 0.5) / parts - 0.5
    a, b, c = np.meshgrid(steps, steps, steps, indexing="ij")
    unit = np.stack([a.ravel(), b.ravel(), c.ravel()], axis=1)  # (parts^3, 3) in box widths
    children = centres[:, None, :] + unit[None] * widths[:, None, :]
    return children.reshape(-1, 3), np.repeat(widths / parts, parts ** 3, axis=0)


# PyBullet's contact near the grown outline, measured
# (`python -m common.agents.bayes_against_pybullet --curve`): P(the env reports contact) for a
# finger axis at each offset (mm) beyond the polygon grown by the contact radius, interpolated
# between. The finger is a tessellated half-sphere whose facets lie
# inside the sphere, so contact ends within 0.05 mm beyond the radius and may already be missing
# 0.3 mm inside it, depending on the direction.
CONTACT_CURVE_MM = (-0.325, -0.275, -0.225, -0.175, -0.125, -0.075, -0.025, 0.025, 0.075)
CONTACT_CURVE_P = (1.0, 0.994, 0.964, 0.932, 0.896, 0.798, 0.756, 0.391, 0.0)


def contact_probability(offset: np.ndarray, floor: float) -> np.ndarray:
    """P(truly in contact) of cells at `offset` metres beyond the grown outline (`CONTACT_CURVE_MM`),
    kept within [floor, 1 - floor]."""
    curve = np.interp(np.asarray(offset) * 1000.0, CONTACT_CURVE_MM, CONTACT_CURVE_P)
    return np.clip(curve, floor, 1.0 - floor)


def _edge_table(polygons) -> np.ndarray:
    """(objects, vertices, 6) float32 per edge: start x, y, direction x, y, 1 / length^2, x run per
    unit of y (0 for horizontal edges), polygons padded to the most vertices by repeating the last
    (a zero-length edge, which never straddles and whose nearest point is its vertex)."""
    most = max(len(p) for p in polygons)
    table = np.zeros((len(polygons), most, 6), dtype=np.float32)
    for k, polygon in enumerate(polygons):
        a = np.asarray(polygon, dtype=np.float64)
        b = np.roll(a, -1, axis=0)
        e = b - a
        a = np.concatenate([a, np.repeat(a[-1:], most - len(a), axis=0)])
        e = np.concatenate([e, np.zeros((most - len(e), 2))])
        length2 = (e ** 2).sum(axis=1)
        table[k, :, 0:2], table[k, :, 2:4] = a, e
        table[k, :, 4] = np.where(length2 > 0, 1.0 / np.where(length2 > 0, length2, 1.0), 0.0)
        table[k, :, 5] = np.where(e[:, 1] != 0, e[:, 0] / np.where(e[:, 1] != 0, e[:, 1], 1.0), 0.0)
    return table


def _offsets_each(local: np.ndarray, edges: np.ndarray, radius: float) -> np.ndarray:
    """(poses, cells) metres beyond the grown outline, like `contact_geometry.contact_offset`, for
    (poses, cells, 2) points each against its own pose's polygon, given as its `_edge_table` rows
    (poses, vertices, 6): one float32 batch for every object."""
    local = local.astype(np.float32)
    edges = edges[:, None, :, :]  # (poses, 1, vertices, 6)
    x, y = local[..., 0:1], local[..., 1:2]  # (poses, cells, 1)
    ax, ay, ex, ey = edges[..., 0], edges[..., 1], edges[..., 2], edges[..., 3]
    px, py = x - ax, y - ay
    t = np.clip((px * ex + py * ey) * edges[..., 4], 0.0, 1.0)
    dx, dy = px - t * ex, py - t * ey
    nearest = (dx * dx + dy * dy).min(axis=-1)
    # Even-odd rule along +x; a straddling edge is never horizontal, so its x run per y is defined.
    straddles = (ay > y) != (ay + ey > y)
    crossings = straddles & (px < py * edges[..., 5])
    inside = (crossings.sum(axis=-1, dtype=np.int8) & 1).astype(bool)
    return np.where(inside, 0.0, np.sqrt(nearest)) - radius


# An object this many nats below the best is no longer refined, and a leaf this many nats below
# the most probable is dropped (`PoseRefinement.split`).
CONTEND_NATS = 12.0
LEAF_CUT = 40.0


class PoseRefinement:
    """Leaves of continuous poses where one episode's readings are explained, kept up to date.

    Each box added (object, centre and widths in degrees and metres: a hypothesis's cell of the
    pose prior) is cut into 8 leaves, and every leaf is represented by one pose drawn uniformly in
    it. Each read cell's truth at a leaf's pose is `contact_probability` of its offset beyond the
    grown outline, which gives the log-likelihood of its readings. `split` cuts each contending
    object's most likely leaves into 8 and draws again: the search zooms in where the readings are
    explained, down to regions far smaller than any grid (the readings can pin the pose to about
    1e-5 of the prior). An object's evidence is the sum over its leaves of volume x likelihood, a
    stratified Monte Carlo estimate of the likelihood's integral over its boxes (volumes relative to
    one box). New readings and new boxes extend the leaves instead of starting again: a leaf's
    pose stays a uniform draw in it whatever is read later. `prune=False` computes every cell of
    every leaf again, for the tests: pruning is exact.
    """

    def __init__(self, polygons, world: WorldConfig, radius: float, floor: float, rng: np.random.Generator,
                 prune: bool = True):
        self.world, self.radius, self.floor, self.rng, self.prune = world, radius, floor, rng, prune
        self.edges = _edge_table(polygons)
        self.centre = np.asarray(world.object_center, dtype=np.float64)
        self.points = np.zeros((0, 2))  # the read cells' finger axes, in the order first read
        self.if_contact = self.if_free = np.zeros(0)  # their readings' log-likelihood if truly contact / free
        self.labels = np.zeros(0, dtype=np.int64)
        self.boxes = self.widths = self.poses = np.zeros((0, 3))
        self.volume = self.loglik = np.zeros(0)
        self.offsets = np.zeros((0, 0), dtype=np.float32)  # (leaves, read cells)
        self.cells = np.zeros(0, dtype=np.int64)  # per leaf, the hypothesis whose cell holds it
        self.rows = np.zeros(0, dtype=np.int64)  # the caller's names of the read cells, in the order read

    # --------------------------------------------------------------- readings and boxes
    def read(self, points: np.ndarray, if_contact: np.ndarray, if_free: np.ndarray) -> None:
        """The read cells so far: the first len(self.points) as before (their readings may have
        grown), the rest new."""
        before = len(self.points)
        new = points[before:]
        if len(new) and len(self.labels):
            added = _offsets_each(self._local(self.poses, new), self.edges[self.labels], self.radius)
            self.offsets = np.concatenate([self.offsets, added], axis=1)
        elif len(new):
            self.offsets = np.zeros((0, len(points)), dtype=np.float32)
        # Only the cells read since change the leaves' log-likelihoods: add the difference.
        old_contact = np.concatenate([self.if_contact, np.zeros(len(new))])
        old_free = np.concatenate([self.if_free, np.zeros(len(new))])
        changed = np.flatnonzero((old_contact != if_contact) | (old_free != if_free))
        changed_old = changed[changed < before]
        self.points = np.asarray(points, dtype=np.float64)
        if len(self.labels) and len(changed):
            self.loglik = (self.loglik
                           + self._loglik(self.offsets[:, changed], if_contact[changed], if_free[changed])
                           - self._loglik(self.offsets[:, changed_old], old_contact[changed_old], old_free[changed_old]))
        self.if_contact, self.if_free = np.asarray(if_contact, dtype=np.float64), np.asarray(if_free, dtype=np.float64)

    def add_boxes(self, labels: np.ndarray, hypotheses: np.ndarray, centres: np.ndarray, widths: np.ndarray) -> None:
        """Cells of `labels`' hypotheses that hold no leaf yet, each cut into 8 leaves and drawn."""
        held = set(zip(self.labels.tolist(), self.cells.tolist()))
        fresh = [k for k, key in enumerate(zip(labels.tolist(), hypotheses.tolist())) if key not in held]
        if fresh:
            self._add(*self._cut(np.asarray(labels)[fresh], np.asarray(hypotheses)[fresh], centres[fresh],
                                 widths[fresh], np.zeros(len(fresh))))

    # --------------------------------------------------------------- the search
    def split(self, rounds: int, splits: int) -> None:
        """Cut each contending object's `splits` most likely leaves into 8, `rounds` times. An
        object whose evidence lies more than CONTEND_NATS below the best one's is left as it is:
        whatever its leaves still hold cannot move the posterior by more than e^-CONTEND_NATS of its
        share. Leaves more than LEAF_CUT nats below the most probable are dropped (together at
        most leaves x e^-LEAF_CUT of the evidence), which keeps a long episode's leaves few; a cell
        left with none is boxed afresh if the grid still ranks it."""
        for _ in range(rounds):
            if not len(self.labels):
                return
            evidence = self.evidence()
            contending = evidence[self.labels] >= evidence.max() - CONTEND_NATS
            # Sort by object, then by likelihood, and take the first of each object's run.
            order = np.lexsort((-self.loglik, self.labels))
            sorted_labels = self.labels[order]
            first = np.searchsorted(sorted_labels, sorted_labels, side="left")
            chosen = order[(np.arange(len(order)) - first < splits) & contending[order]]
            children = self._cut(self.labels[chosen], self.cells[chosen], self.boxes[chosen], self.widths[chosen],
                                 self.volume[chosen])
            drawn = self._draw(*children, parent_offsets=np.repeat(self.offsets[chosen], 8, axis=0))
            # One copy of the leaves a round: the cut ones and the negligible ones out, the children in.
            mass = self.volume + self.loglik
            child_mass = drawn["volume"] + drawn["loglik"]
            floor = max(float(mass.max()), float(child_mass.max())) - LEAF_CUT
            keep = mass >= floor
            keep[chosen] = False
            self._join(keep, drawn, child_mass >= floor)

    def evidence(self) -> np.ndarray:
        """(objects,) log evidence of each object (-inf where it has no leaves)."""
        out = np.full(len(self.edges), -np.inf)
        np.logaddexp.at(out, self.labels, self.volume + self.loglik)
        return out

    def leaves(self) -> np.ndarray:
        """(n, 6): object, yaw, x shift, y shift of each leaf's pose, its log volume, its log-likelihood."""
        return np.column_stack([self.labels, self.poses, self.volume, self.loglik])

    # --------------------------------------------------------------- internals
    def _local(self, poses: np.ndarray, points: np.ndarray) -> np.ndarray:
        return to_object_frame(points, self.centre + poses[:, 1:], np.radians(poses[:, 0]))  # (poses, cells, 2)

    def _loglik(self, offsets: np.ndarray, if_contact: np.ndarray | None = None,
                if_free: np.ndarray | None = None) -> np.ndarray:
        """(leaves,) log-likelihood of the readings of the cells in `offsets`' columns (all read cells'
        readings unless given)."""
        if_contact = self.if_contact if if_contact is None else if_contact
        if_free = self.if_free if if_free is None else if_free
        truth = contact_probability(offsets, self.floor)
        return np.logaddexp(np.log(truth) + if_contact, np.log1p(-truth) + if_free).sum(axis=1)

    @staticmethod
    def _cut(labels, cells, boxes, widths, volume):
        children, child_widths = _leaf_children(boxes, widths, 2)
        return np.repeat(labels, 8), np.repeat(cells, 8), children, child_widths, np.repeat(volume - math.log(8.0), 8)

    _FIELDS = ("labels", "cells", "boxes", "widths", "poses", "volume", "loglik", "offsets")

    def _join(self, keep: np.ndarray, drawn: dict, take: np.ndarray) -> None:
        """The leaves `keep` of these and `take` of `drawn`, in one copy of each array."""
        for name in self._FIELDS:
            setattr(self, name, np.concatenate([getattr(self, name)[keep], drawn[name][take]]))

    def _add(self, labels, cells, boxes, widths, volume) -> None:
        drawn = self._draw(labels, cells, boxes, widths, volume)
        self._join(np.ones(len(self.labels), dtype=bool), drawn, np.ones(len(labels), dtype=bool))

    def _draw(self, labels, cells, boxes, widths, volume, parent_offsets=None) -> dict:
        """Leaves drawn in `boxes`; with their parents' offsets, only the cells whose offset can
        have crossed into the curve's range are computed again: a cell moves by at most its
        distance from the object's origin times the yaw change plus the shift change, and the
        parent's box holds both poses (`prune=False` computes every cell, for the tests)."""
        poses = boxes + (self.rng.random(boxes.shape) - 0.5) * widths
        if parent_offsets is None or not self.prune:
            offsets = _offsets_each(self._local(poses, self.points), self.edges[labels], self.radius)
        else:
            reach = np.linalg.norm(self.points - self.centre, axis=1) + self.world.translate_range / math.sqrt(2.0)
            move = reach[None, :] * np.radians(2 * widths[:, :1]) + 2 * np.hypot(widths[:, 1:2], widths[:, 2:3])
            low, high = CONTACT_CURVE_MM[0] / 1000.0, CONTACT_CURVE_MM[-1] / 1000.0
            again = (parent_offsets + move >= low) & (parent_offsets - move <= high)
            offsets = parent_offsets.copy()
            rows, columns = np.nonzero(again)
            if len(rows):
                d = self.points[columns] - (self.centre + poses[rows, 1:])
                yaw = np.radians(poses[rows, 0])
                c, si = np.cos(yaw), np.sin(yaw)
                local = np.stack([c * d[:, 0] + si * d[:, 1], -si * d[:, 0] + c * d[:, 1]], axis=-1)
                offsets[rows, columns] = _offsets_each(local[:, None, :], self.edges[labels[rows]], self.radius)[:, 0]
        return {"labels": labels, "cells": cells, "boxes": boxes, "widths": widths, "poses": poses, "volume": volume,
                "offsets": offsets.astype(np.float32), "loglik": self._loglik(offsets)}
