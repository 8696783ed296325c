"""The contact geometry against PyBullet: the map of a polygon at the env's own pose is the env's contact."""

from __future__ import annotations

import numpy as np
import pytest

from common.agents.contact_geometry import contact_map
from common.config.schema import WorldConfig
from common.sim.env import FingerVecEnv
from common.sim.objects import load_object_set
from common.sim.world import contact_radius


@pytest.fixture(scope="module")
def objects():
    return load_object_set("reference")


def test_geometric_map_agrees_with_pybullet_contact(objects):
    """The map at the exact pose against the env's own contact test, every cell of 3 episodes."""
    world = WorldConfig()
    env = FingerVecEnv(1, objects, world)
    try:
        for seed in range(3):
            env.reset(0, seed=seed)
            episode = env.episodes[0]
            pose = episode.pose
            truth = np.array([[episode.true_contact(r, c) for c in range(60)] for r in range(60)])
            predicted = contact_map(objects.polygons[pose.label], pose.x, pose.y, pose.yaw_deg,
                                    contact_radius(world), world)
            assert truth.sum() > 100
            # Cells whose centre lies within a fraction of a millimetre of the reach may differ
            # (PyBullet's finger is a tessellated sphere); we measured about 1 per pose.
            assert (predicted != truth).sum() <= 4
    finally:
        env.close()
