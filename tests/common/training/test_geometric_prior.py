"""discriminator.start = "geometry": posemix templates that begin as the polygons' contact maps."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from common.agents.contact_geometry import contact_map
from common.config.build import build_config
from common.config.schema import ConfigError, WorldConfig
from common.nets.networks import build_discriminator
from common.sim.grid import CONTACT, FREE, GRID_SIZE, UNEXPLORED
from common.sim.objects import load_object_set
from common.sim.world import contact_radius
from common.training.geometric_prior import build_started_discriminator, geometric_contact_probability
from common.training.learners import DiscriminatorLearner


@pytest.fixture(scope="module")
def objects():
    return load_object_set("reference")


@pytest.fixture(scope="module")
def probability(objects):
    return geometric_contact_probability(objects)


def test_the_prior_is_contact_at_the_centre_and_free_far_out(objects, probability):
    assert probability.shape == (objects.num_classes, GRID_SIZE, GRID_SIZE)
    assert probability.min() >= 0.0 and probability.max() <= 1.0
    assert np.all(probability[:, GRID_SIZE // 2, GRID_SIZE // 2] == 1.0)  # every polygon covers its centre
    assert np.all(probability[:, 0, 0] == 0.0) and np.all(probability[:, -1, -1] == 0.0)
    # The shifts and the yaw bin blur the outline: some cells are touched under only some poses.
    blurred = (probability > 0.05) & (probability < 0.95)
    assert np.all(blurred.sum(axis=(1, 2)) > 20)


def _contour_grid(polygon, yaw_deg: float, world: WorldConfig) -> np.ndarray:
    """The cells within two of the outline of `polygon` at `yaw_deg`, read without noise, the
    rest unexplored: what a contour explorer would have read."""
    centre = (GRID_SIZE // 2) * world.step
    touched = contact_map(polygon, centre, centre, yaw_deg, contact_radius(world), world)
    near = np.zeros_like(touched)
    for di in range(-2, 3):
        for dj in range(-2, 3):
            near |= np.roll(np.roll(touched, di, axis=0), dj, axis=1) != touched
    grid = np.full((GRID_SIZE, GRID_SIZE), UNEXPLORED, dtype=np.uint8)
    grid[near & touched] = CONTACT
    grid[near & ~touched] = FREE
    return grid


@pytest.mark.parametrize("preset", ["posemix", "posemix-shifts"])
def test_a_learner_started_from_geometry_names_objects_it_has_never_trained_on(objects, preset):
    config = build_config(preset)
    learner = DiscriminatorLearner(config, objects, checkpoint_dir=None, device="cpu")
    world = config.world
    grids = np.stack([_contour_grid(polygon, yaw, world) for polygon, yaw in
                      zip(objects.polygons, np.linspace(17.0, 340.0, objects.num_classes))])
    with torch.no_grad():
        logits = learner.module.eval()(torch.from_numpy(grids[:, None]))
    named = logits.argmax(dim=1).numpy()
    assert np.sum(named == np.arange(objects.num_classes)) >= objects.num_classes - 1, named


def test_a_fresh_posemix_from_scratch_is_not_the_geometry(objects, probability):
    config = build_config("posemix", overrides=["discriminator.start=scratch"])
    learner = DiscriminatorLearner(config, objects, checkpoint_dir=None, device="cpu")
    templates = torch.sigmoid(learner.module.trunk.templates.detach())[:, 0].numpy()
    assert np.abs(templates - probability).max() > 0.5


def test_geometry_needs_templates():
    with pytest.raises(ConfigError, match="discriminator.start.*only the posemix or posemix-shifts"):
        build_config("transfer", overrides=["discriminator.start=geometry"])
    with pytest.raises(ConfigError, match="discriminator.start = 'shapes'"):
        build_config("posemix", overrides=["discriminator.start=shapes"])


def test_start_from_checks_its_shapes():
    trunk = build_discriminator("posemix", 10).trunk
    with pytest.raises(ValueError, match="templates are"):
        trunk.start_from(torch.zeros(3, GRID_SIZE, GRID_SIZE), floor=0.005)
    with pytest.raises(ValueError, match="floor"):
        trunk.start_from(torch.zeros(10, GRID_SIZE, GRID_SIZE), floor=0.7)



def test_the_learner_starts_from_build_started_discriminator(objects):
    config = build_config("posemix")
    learner = DiscriminatorLearner(config, objects, checkpoint_dir=None, device="cpu")
    started = build_started_discriminator(config, objects)
    for name, tensor in learner.module.state_dict().items():
        assert torch.equal(tensor, started.state_dict()[name]), name


def test_shifted_templates_stand_for_the_central_shift_bin_only(objects, probability):
    """posemix-shifts holds the shift in its hypotheses, so its templates blur only over the
    central third of the prior's shifts: sharper outlines than posemix's."""
    central = geometric_contact_probability(objects, hypothesised_shifts=3)
    assert central.shape == probability.shape
    blurred = lambda p: ((p > 0.05) & (p < 0.95)).sum()
    assert blurred(central) < 0.6 * blurred(probability)
    with pytest.raises(ValueError, match="translate_range"):
        geometric_contact_probability(objects, WorldConfig(translate_range=0.02), hypothesised_shifts=3)
