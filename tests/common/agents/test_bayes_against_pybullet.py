"""The measurements of the Bayes model against PyBullet: the contact curve the refinement assumes."""

from __future__ import annotations

import numpy as np
import pytest

from common.agents.bayes_against_pybullet import measure_contact_curve
from common.agents.bayes_refinement import contact_probability
from common.sim.objects import load_object_set


@pytest.fixture(scope="module")
def objects():
    return load_object_set("reference")


def test_pybullet_contact_near_the_outline_is_the_curve_the_refinement_assumes(objects):
    """`measure_contact_curve` on a few poses: well inside the radius PyBullet reports contact,
    beyond it never, and in between a share in the neighbourhood of `CONTACT_CURVE_P`."""
    measured = measure_contact_curve(objects, poses=40, seed=0)
    bins = [b for b in measured["bins"] if b["cells"] >= 20]
    assert len(bins) >= 7
    for measured_bin in bins:
        expected = contact_probability(np.array([(measured_bin["from_mm"] + measured_bin["to_mm"]) / 2000]), 0.0)[0]
        assert abs(measured_bin["p_contact"] - expected) < 0.25, measured_bin
    assert measured["bins"][-1]["p_contact"] == 0.0  # 0.05-0.1 mm beyond the radius: never
