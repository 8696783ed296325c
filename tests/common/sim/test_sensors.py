"""The sensor-error models against the simulator's own contact: what each changes, and what not."""

from __future__ import annotations

import numpy as np
import pytest

from common.config.schema import SENSOR_MODELS, WorldConfig
from common.sim.env import FingerVecEnv, Pose
from common.sim.sensors import (
    CONTACT_OFFSET_MAX,
    FLIPS_2PCT,
    MIXED,
    NOMINAL,
    POSITION_BIAS_RANGE,
    SHIFT_DISTANCE,
    SensorErrors,
    draw_sensor_errors,
)

POSE = Pose(label=3, x=0.151, y=0.149, yaw_deg=20.0)


@pytest.fixture(scope="module")
def env():
    env = FingerVecEnv(1, "reference", WorldConfig(sensor_noise=0.0), seed=0)
    yield env
    env.close()


def contact_map(env, **touch) -> np.ndarray:
    episode = env.episodes[0]
    world = env.world
    return np.array([[world.touches(episode._body, r, c, **touch) for c in range(60)] for r in range(60)])


def test_nominal_draws_nothing_so_nominal_trials_stay_as_they_were():
    rng = np.random.default_rng(7)
    before = rng.bit_generator.state
    assert draw_sensor_errors("nominal", rng) is NOMINAL
    assert rng.bit_generator.state == before


def test_every_model_draws_errors_in_its_stated_ranges():
    rng = np.random.default_rng(1)
    for _ in range(200):
        offset = draw_sensor_errors("contact-offset", rng)
        assert abs(offset.contact_offset) <= CONTACT_OFFSET_MAX and offset.position_bias == (0.0, 0.0)
        bias = draw_sensor_errors("position-bias", rng)
        assert POSITION_BIAS_RANGE[0] <= np.hypot(*bias.position_bias) <= POSITION_BIAS_RANGE[1]
        assert draw_sensor_errors("object-shift", rng).shift_distance == SHIFT_DISTANCE
        assert draw_sensor_errors("flips-2pct", rng).flip_probability == FLIPS_2PCT
        combined = draw_sensor_errors("combined", rng)
        assert combined.contact_offset and combined.shift_distance and combined.flip_probability
    drawn = {draw_sensor_errors(MIXED, rng).model for _ in range(300)}
    assert drawn == set(SENSOR_MODELS) - {MIXED}
    with pytest.raises(ValueError, match="unknown sensor model"):
        draw_sensor_errors("sticky", rng)


def test_contact_offset_grows_or_shrinks_the_contact_region_at_its_boundary(env):
    env.reset(0, pose=POSE)
    nominal = contact_map(env)
    early = contact_map(env, contact_offset=CONTACT_OFFSET_MAX)
    late = contact_map(env, contact_offset=-CONTACT_OFFSET_MAX)
    assert (early >= nominal).all() and (late <= nominal).all()  # supersets and subsets of the nominal map
    # A 1.5 mm change of the contact distance moves a share of the ~100 boundary cells, not the interior.
    assert 5 < early.sum() - nominal.sum() < 150 and 5 < nominal.sum() - late.sum() < 150


def test_a_position_bias_of_one_step_reads_the_next_cell(env):
    env.reset(0, pose=POSE)
    nominal = contact_map(env)
    step = env.config.step
    shifted = contact_map(env, bias=(step, 0.0))
    np.testing.assert_array_equal(shifted[:-1], nominal[1:])


def test_object_shift_moves_the_object_away_at_the_first_touch_and_keeps_what_was_read():
    env = FingerVecEnv(1, "reference", WorldConfig(sensor_noise=0.0, sensor="object-shift"), seed=0)
    try:
        env.reset(0, pose=POSE)
        episode = env.episodes[0]
        # The start walk stops at its first contact: that touch pushed the object once.
        assert episode.shifts == 1 and episode.sensor.model == "object-shift"
        moved = np.hypot(episode._object_xy[0] - POSE.x, episode._object_xy[1] - POSE.y)
        assert moved == pytest.approx(SHIFT_DISTANCE)
        # Away from the finger: the object is now further from the cell that touched it.
        touched = np.argwhere(episode.grid[0] == 255)[0] * env.config.step
        assert (np.hypot(*(np.array(episode._object_xy) - touched))
                > np.hypot(POSE.x - touched[0], POSE.y - touched[1]))
        assert (episode.grid[0] == 255).sum() == 1  # the reading stays in the grid
    finally:
        env.close()


def test_flips_2pct_flip_at_the_nominal_flips_and_more_with_the_same_seed():
    readings = {}
    for sensor in ("nominal", "flips-2pct"):
        env = FingerVecEnv(1, "reference", WorldConfig(sensor_noise=0.005, sensor=sensor), seed=0)
        env.reset(0, seed=11)
        readings[sensor] = (env.episodes[0].pose, env.episodes[0]._flips.copy())
        env.close()
    (pose_nominal, flips_nominal), (pose_2pct, flips_2pct) = readings["nominal"], readings["flips-2pct"]
    assert pose_nominal == pose_2pct  # paired: the sensor never changes the pose drawn
    assert (flips_2pct >= flips_nominal).all()  # the same uniforms, a higher threshold
    assert 0.01 < flips_2pct.mean() < 0.03


def test_an_unknown_sensor_is_refused_by_the_config():
    from common.config.build import build_config
    from common.config.schema import ConfigError

    with pytest.raises(ConfigError, match="world.sensor"):
        build_config("smoke", overrides=["world.sensor=sticky"])


def test_sensor_errors_default_to_the_nominal_contact():
    assert SensorErrors().nominal_contact and not SensorErrors(contact_offset=0.001).nominal_contact
