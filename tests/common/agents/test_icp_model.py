"""The model ICP aligns to: the curve sits the mean outline depth inside the finger's reach."""

from __future__ import annotations

import numpy as np
import pytest
import shapely
from shapely.geometry import Polygon

from common.agents.icp import grid_to_points
from common.agents.icp_model import OUTLINE_DEPTH_CELLS, model_curve
from common.sim.objects import load_object_set
from common.sim.world import contact_radius
from tests.common.agents.icp_helpers import STEP, WORLD, outline_grid, posed_polygon, random_pose


@pytest.fixture(scope="module")
def objects():
    return load_object_set("reference")


def test_model_curve_sits_inside_the_reach_of_the_finger(objects):
    # The model is where outline cell centres lie: the boundary of the reach region (the polygon
    # dilated by the contact radius) eroded by the mean outline depth. Every point of it is that
    # depth inside the reach boundary, and within the reach of the polygon; along straight parts
    # exactly reach - inset from it.
    reach = contact_radius(WORLD)
    inset = OUTLINE_DEPTH_CELLS * STEP
    assert 0.44 * STEP < inset < 0.46 * STEP
    for polygon in objects.polygons[:3]:
        rings = model_curve(polygon, reach, inset)
        assert len(rings) == 1
        points = shapely.points(rings[0])
        reach_boundary = Polygon(polygon).buffer(reach, quad_segs=64).exterior
        np.testing.assert_allclose(shapely.distance(reach_boundary, points), inset, atol=2e-5)
        distance = shapely.distance(Polygon(polygon), points)
        assert distance.max() <= reach + 1e-6
        assert np.median(distance) == pytest.approx(reach - inset, abs=1e-4)


def test_outline_cells_lie_at_the_predicted_depth(objects):
    # The inset is the mean depth of outline cells below the reach boundary, (s/2) E[m^2]/E[m].
    rng = np.random.default_rng(3)
    depths = []
    for label in range(len(objects.polygons)):
        placed = posed_polygon(objects.polygons[label], *random_pose(rng))
        points = grid_to_points(outline_grid(placed))
        reach_boundary = placed.buffer(contact_radius(WORLD), quad_segs=32).exterior
        depths.append(shapely.distance(reach_boundary, shapely.points(points)))
    depths = np.concatenate(depths)
    assert depths.max() <= STEP + 1e-9
    assert depths.mean() == pytest.approx(OUTLINE_DEPTH_CELLS * STEP, abs=0.15e-3)
