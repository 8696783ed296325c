"""The refinement on continuous poses: the contact curve, batched offsets, pruning that is exact,
leaves that tile the searched cells, agreement with a brute-force integral, and readings added
to existing leaves."""

from __future__ import annotations

import math

import numpy as np
import pytest

from common.agents.bayes_maps import HypothesisGrid
from common.agents.bayes_refinement import (CONTACT_CURVE_MM, CONTACT_CURVE_P, PoseRefinement, _edge_table,
                                            _offsets_each, contact_probability)
from common.agents.contact_geometry import cell_centres, contact_offset, to_object_frame
from common.config.schema import WorldConfig
from common.sim.objects import load_object_set
from common.sim.world import contact_radius


@pytest.fixture(scope="module")
def objects():
    return load_object_set("reference")


def test_contact_probability_follows_the_measured_curve_within_the_floor():
    f = 0.001
    far_inside, far_outside = contact_probability(np.array([-0.001, 0.001]), f)
    assert far_inside == pytest.approx(1 - f) and far_outside == pytest.approx(f)
    # At the curve's points it is the measured share; between two, their mean at the midpoint.
    assert contact_probability(np.array([CONTACT_CURVE_MM[6] / 1000]), f)[0] == pytest.approx(CONTACT_CURVE_P[6])
    middle = (CONTACT_CURVE_MM[6] + CONTACT_CURVE_MM[7]) / 2000
    assert contact_probability(np.array([middle]), f)[0] == pytest.approx((CONTACT_CURVE_P[6] + CONTACT_CURVE_P[7]) / 2)
    assert np.all(np.diff(CONTACT_CURVE_P) <= 0)  # farther out, never more contact


def test_batched_offsets_equal_each_polygons_offsets(objects):
    """`_offsets_each` (every pose against its own polygon, float32, polygons padded to one vertex
    count) gives `contact_offset` of each polygon, a triangle among octagons included."""
    rng = np.random.default_rng(0)
    polygons = list(objects.polygons) + [np.array([[0.05, 0.0], [-0.03, 0.04], [-0.03, -0.04]])]
    labels = rng.integers(len(polygons), size=40)
    points = rng.uniform(-0.13, 0.13, size=(40, 25, 2))
    batched = _offsets_each(points, _edge_table(polygons)[labels], 0.02)
    for row, label in enumerate(labels):
        assert np.allclose(batched[row], contact_offset(points[row], polygons[label], 0.02), atol=1e-6)


def _refinement_inputs(objects, label, yaw, cells_near=0.004):
    """Read cells near the outline of object `label` at (centre, yaw), read without flips."""
    world = WorldConfig()
    radius = contact_radius(world)
    centre = np.asarray(world.object_center)
    cells = cell_centres(world).reshape(-1, 2)
    offsets = contact_offset(to_object_frame(cells, centre, math.radians(yaw)), objects.polygons[label], radius)
    read = np.flatnonzero(np.abs(offsets) < cells_near)
    p = 0.005
    contact = offsets[read] <= 0
    if_contact = np.where(contact, math.log1p(-p), math.log(p))
    if_free = np.where(contact, math.log(p), math.log1p(-p))
    return world, radius, cells[read], if_contact, if_free


def refine_evidence(polygons, world, labels, centres, widths, points, if_contact, if_free, floor, radius, rounds,
                    splits, rng, prune=True):
    """One `PoseRefinement` from scratch: the boxes (named by their index), the readings, `rounds` splits; its leaves."""
    refinement = PoseRefinement(polygons, world, radius, floor, rng, prune=prune)
    refinement.read(points, if_contact, if_free)
    refinement.add_boxes(np.asarray(labels), np.arange(len(labels)), centres, widths)
    refinement.split(rounds, splits)
    return refinement.leaves()


def test_pruned_refinement_equals_computing_every_cell_again(objects):
    """A leaf's child computes again only the cells whose offset can have crossed into the
    curve's range; the leaves are the same as when every cell is computed again."""
    world, radius, points, if_contact, if_free = _refinement_inputs(objects, 3, 40.0)
    centres = np.array([[37.5, 0.0, 0.0], [42.5, 0.0, 0.0], [122.5, 0.002, -0.002]])
    widths = np.array([[5.0, 0.002, 0.002]] * 3)
    runs = [refine_evidence(objects.polygons, world, np.array([3, 3, 5]), centres, widths, points, if_contact,
                            if_free, 0.0005, radius, rounds=6, splits=8, rng=np.random.default_rng(1), prune=prune)
            for prune in (True, False)]
    # Object 3's 8 best leaves are cut into 8 each round; object 5, far behind, is not cut
    # (CONTEND_NATS), and its leaves more than LEAF_CUT nats down are dropped.
    assert runs[0].shape == runs[1].shape and len(runs[0]) > 24 + 3 * 8 * 7
    assert np.allclose(runs[0], runs[1], atol=1e-6)


def test_refinement_volumes_add_up_to_the_cells_it_searched(objects):
    """With no readings every leaf's likelihood is 1, so an object's evidence is the volume of its
    cells (in cells): the leaves tile them exactly, whatever was cut."""
    world = WorldConfig()
    centres = np.array([[2.5, 0.0, 0.0], [7.5, 0.0, 0.0], [12.5, 0.0, 0.0], [2.5, 0.002, 0.0]])
    leaves = refine_evidence(objects.polygons, world, np.array([0, 0, 0, 1]), centres,
                             np.array([[5.0, 0.002, 0.002]] * 4), np.zeros((0, 2)), np.zeros(0), np.zeros(0),
                             0.0005, contact_radius(world), rounds=3, splits=2, rng=np.random.default_rng(0))
    for label, cells in ((0, 3), (1, 1)):
        mine = leaves[leaves[:, 0] == label]
        assert np.exp(mine[:, 4]).sum() == pytest.approx(cells)
        assert np.all(mine[:, 5] == 0.0)


def test_the_refined_posterior_matches_a_brute_force_integral(objects):
    """On 8 readings of object 6 (the posterior is split between objects 0 and 7, with a tail),
    the refinement's object posterior over every pose of the prior (24 cells of 15 degrees per
    object) agrees with a plain Monte Carlo integral of the same likelihood over 100,000 poses per
    object."""
    world, radius, points, if_contact, if_free = _refinement_inputs(objects, 6, 200.0)
    points, if_contact, if_free = points[::20], if_contact[::20], if_free[::20]
    grid = HypothesisGrid(24, 1)
    poses = grid.poses(world)
    labels = np.repeat(np.arange(10), len(poses))
    centres = np.tile(poses, (10, 1))
    widths = np.tile([[15.0, 0.01, 0.01]], (len(centres), 1))
    leaves = refine_evidence(objects.polygons, world, labels, centres, widths, points, if_contact, if_free,
                             0.0005, radius, rounds=10, splits=64, rng=np.random.default_rng(0))
    mass = leaves[:, 4] + leaves[:, 5]
    refined = np.array([np.logaddexp.reduce(mass[leaves[:, 0] == k]) for k in range(10)])
    rng = np.random.default_rng(1)
    brute = []
    for label in range(10):
        n = 100_000
        sample = np.column_stack([rng.uniform(0, 360, n), rng.uniform(-0.005, 0.005, (n, 2))])
        local = to_object_frame(points, np.asarray(world.object_center) + sample[:, 1:], np.radians(sample[:, 0]))
        truth = contact_probability(contact_offset(local, objects.polygons[label], radius), 0.0005)
        loglik = np.logaddexp(np.log(truth) + if_contact, np.log1p(-truth) + if_free).sum(axis=1)
        brute.append(np.logaddexp.reduce(loglik) - math.log(n) + math.log(len(poses)))
    as_proba = lambda log: np.exp(log - np.max(log)) / np.exp(log - np.max(log)).sum()  # noqa: E731
    brute = as_proba(np.array(brute))
    assert brute[[0, 7]].min() > 0.3  # a posterior worth comparing: two objects near even
    assert np.abs(as_proba(refined) - brute).max() < 0.03


def test_later_readings_extend_the_leaves_exactly(objects):
    """A refinement told of new cells and of a cell read again has the cells' truths and the
    log-likelihoods it would compute afresh for the same leaves. (A pruned child keeps its parent's
    offset where neither can reach the curve's range, so the truths agree, not every offset.)"""
    world, radius, points, if_contact, if_free = _refinement_inputs(objects, 2, 100.0)
    refinement = PoseRefinement(objects.polygons, world, radius, 0.0005, np.random.default_rng(0))
    refinement.read(points[:10], if_contact[:10], if_free[:10])
    refinement.add_boxes(np.array([2, 4]), np.array([7, 7]), np.array([[97.5, 0.0, 0.0], [97.5, 0.0, 0.0]]),
                         np.array([[5.0, 0.002, 0.002]] * 2))
    refinement.split(3, 4)
    again_contact, again_free = if_contact.copy(), if_free.copy()
    again_contact[3] += math.log(0.005)  # cell 3 read once more, the other way
    again_free[3] += math.log1p(-0.005)
    refinement.read(points, again_contact, again_free)
    local = to_object_frame(points, np.asarray(world.object_center) + refinement.poses[:, 1:],
                             np.radians(refinement.poses[:, 0]))
    fresh = _offsets_each(local, _edge_table(objects.polygons)[refinement.labels], radius)
    assert refinement.offsets.shape == fresh.shape
    assert np.allclose(contact_probability(refinement.offsets, 0.0005), contact_probability(fresh, 0.0005), atol=1e-4)
    assert np.allclose(refinement.offsets[:, 10:], fresh[:, 10:], atol=1e-6)  # new cells: computed for every leaf
    assert np.allclose(refinement.loglik, refinement._loglik(refinement.offsets), atol=1e-9)
    # Boxes already there are not added twice.
    leaves = len(refinement.labels)
    refinement.add_boxes(np.array([2]), np.array([7]), np.array([[97.5, 0.0, 0.0]]), np.array([[5.0, 0.002, 0.002]]))
    assert len(refinement.labels) == leaves
