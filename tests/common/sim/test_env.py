"""The finger world and env against hand-worked cases of the authors' conventions."""

from __future__ import annotations

import gymnasium
import numpy as np
import pytest
import shapely
from gymnasium.utils.env_checker import check_env

import common
from common.config.schema import WorldConfig
from common.sim.env import FingerVecEnv, FloatingFingerEnv, Pose, border_walk
from common.sim.grid import CONTACT, CURRENT, DOWN, FREE, LEFT, RIGHT, UNEXPLORED, UP, next_cell
from common.sim.objects import ObjectSet
from common.sim.world import contact_radius

SQUARE_SIDE = 0.04
CENTRE = 0.15


@pytest.fixture(scope="module")
def square_set():
    half = SQUARE_SIDE / 2
    square = np.array([[-half, -half], [half, -half], [half, half], [-half, half]])
    triangle = np.array([[-0.03, -0.02], [0.03, -0.02], [0.0, 0.03]])  # a set needs two objects
    return ObjectSet(spec="test-square", polygons=(square, triangle))


@pytest.fixture(scope="module")
def cache(tmp_path_factory):
    return tmp_path_factory.mktemp("cache")


def expected_contact(row: int, col: int, world: WorldConfig) -> float:
    """Signed margin: distance from the cell's finger axis to the square minus the contact radius."""
    half = SQUARE_SIDE / 2
    square = shapely.box(CENTRE - half, CENTRE - half, CENTRE + half, CENTRE + half)
    point = shapely.Point(row * world.step, col * world.step)
    return square.distance(point) - contact_radius(world)


def make_env(square_set, cache, **world):
    config = WorldConfig(**{"sensor_noise": 0.0, **world})
    env = FloatingFingerEnv(square_set, config, cache_dir=cache)
    env.reset(seed=0, options={"label": 0, "x": CENTRE, "y": CENTRE, "yaw_deg": 0.0})
    return env


def test_moves_follow_the_reference_table():
    assert next_cell(10, 10, UP) == (9, 10)
    assert next_cell(10, 10, RIGHT) == (10, 11)
    assert next_cell(10, 10, DOWN) == (11, 10)
    assert next_cell(10, 10, LEFT) == (10, 9)
    # Off the grid the finger stays.
    assert next_cell(0, 5, UP) == (0, 5)
    assert next_cell(59, 5, DOWN) == (59, 5)
    assert next_cell(5, 0, LEFT) == (5, 0)
    assert next_cell(5, 59, RIGHT) == (5, 59)


def test_border_walk_is_the_diagonal_staircase():
    walk = border_walk()
    assert walk[:6] == [(0, 0), (1, 0), (1, 1), (2, 1), (2, 2), (3, 2)]
    assert (59, 59) in walk
    assert all(abs(a[0] - b[0]) + abs(a[1] - b[1]) <= 1 for a, b in zip(walk, walk[1:]))


def test_contact_with_a_hand_placed_square(square_set, cache):
    env = make_env(square_set, cache)
    episode = env.episode
    truth = env.world.contact_map(episode._body)
    for row in range(60):
        for col in range(60):
            margin = expected_contact(row, col, env.config)
            if abs(margin) < 2e-4:  # within 0.2 mm of the contact circle: numerically either way
                continue
            assert truth[row, col] == (margin < 0), (row, col, margin)
    # Worked by hand: the 40 mm square at x = 0.15, dilated by ~20.2 mm, spans x in
    # [0.1098, 0.1902], which holds the finger cells 22..38 of column 30: 17 cells.
    assert truth[:, 30].sum() == 17 and truth[22, 30] and truth[38, 30] and not truth[21, 30]
    env.close()


def test_start_on_border_walk_stops_before_first_contact(square_set, cache):
    env = make_env(square_set, cache)
    grid = env.episode.grid[0]
    walk = border_walk()
    first_contact = next(i for i, cell in enumerate(walk) if expected_contact(*cell, env.config) < 0)
    for cell in walk[: first_contact - 1]:
        assert grid[cell] == FREE
    assert grid[walk[first_contact - 1]] == CURRENT
    assert grid[walk[first_contact]] == CONTACT
    assert (grid == CURRENT).sum() == 1
    assert (grid != UNEXPLORED).sum() == first_contact + 1
    assert env.episode.explored == 0  # the walk's cells are not the policy's
    assert (env.episode.row, env.episode.col) == walk[first_contact - 1]
    env.close()


def test_step_encoding_free_contact_and_wall(square_set, cache):
    env = make_env(square_set, cache)
    episode = env.episode
    row, col = episode.row, episode.col
    # From the cell before the first contact (a diagonal step), the contact lies down or right.
    _, _, _, _, info = env.step(DOWN if env.episode.grid[0, row + 1, col] == CONTACT else RIGHT)
    assert info["contact"] and (episode.row, episode.col) == (row, col)
    assert info["explored"] == 0  # that cell was already revealed by the walk
    # Step away from the object (up or left, whichever is unexplored): a free step.
    away = UP if episode.grid[0, row - 1, col] == UNEXPLORED else LEFT
    target = next_cell(row, col, away)
    _, _, _, _, info = env.step(away)
    assert not info["contact"] and info["revealed"]
    assert episode.grid[0, row, col] == FREE and episode.grid[0][target] == CURRENT
    assert info["explored"] == 1 and info["actions"] == 2
    # Into the wall: the finger stays, the action counts, no reading is taken.
    while episode.row > 0:
        env.step(UP)
    readings = episode._readings
    actions = episode.actions
    _, _, _, _, info = env.step(UP)
    assert episode.actions == actions + 1 and episode._readings == readings
    assert info["position"] == (0, episode.col)
    env.close()


def test_contact_marks_target_and_finger_stays(square_set, cache):
    env = make_env(square_set, cache)
    episode = env.episode
    # Put the finger left of the square's middle row and walk right until the first touch.
    episode.grid[0][episode.grid[0] == CURRENT] = FREE
    episode.row, episode.col = 30, 0
    episode.grid[0, 30, 0] = CURRENT
    contact = False
    while not contact:
        before = (episode.row, episode.col)
        _, _, _, _, info = env.step(RIGHT)
        contact = info["contact"]
    assert (episode.row, episode.col) == before
    assert episode.grid[0, before[0], before[1] + 1] == CONTACT
    assert expected_contact(before[0], before[1] + 1, env.config) < 0 <= expected_contact(*before, env.config)
    env.close()


def test_truncates_at_max_actions(square_set, cache):
    env = make_env(square_set, cache, max_actions=25)
    truncated = False
    for step in range(25):
        _, reward, terminated, truncated, _ = env.step(step % 4)
        assert reward == 0.0 and not terminated
    assert truncated
    env.close()


def test_noise_flips_each_reading_with_probability_p(square_set, cache):
    noise = 0.2
    env = make_env(square_set, cache, sensor_noise=noise)
    episode = env.episode
    flips = 0
    start = episode._readings
    count = episode.noise_readings - start
    for _ in range(count):
        flips += episode.read(0, 0)  # (0, 0) is free: every contact reading is a flip
    rate = flips / count
    sigma = np.sqrt(noise * (1 - noise) / count)
    assert abs(rate - noise) < 5 * sigma
    # The k-th reading is flipped exactly where the episode's k-th draw says so.
    assert flips == int(episode._flips[start:].sum())
    env.close()


def test_noise_sequence_is_fixed_per_seed(square_set, cache):
    env = make_env(square_set, cache, sensor_noise=0.05)
    env.reset(seed=123)
    first = env.episode._flips.copy(), env.episode.pose
    env.reset(seed=123)
    assert np.array_equal(first[0], env.episode._flips) and first[1] == env.episode.pose
    env.reset(seed=124)
    assert not np.array_equal(first[0], env.episode._flips)
    env.close()


def test_pose_sampling_ranges(square_set, cache):
    env = make_env(square_set, cache)
    yaws, xs, ys = [], [], []
    for seed in range(200):
        _, info = env.reset(seed=seed)
        x, y, yaw = info["pose"]
        xs.append(x), ys.append(y), yaws.append(yaw)
    assert 0 <= min(yaws) and max(yaws) < 360 and max(yaws) - min(yaws) > 300
    for values in (xs, ys):
        assert CENTRE - 0.005 <= min(values) and max(values) <= CENTRE + 0.005
    env.close()


def test_info_carries_label_contact_explored_and_pose(square_set, cache):
    env = make_env(square_set, cache)
    _, _, _, _, info = env.step(UP)
    assert set(info) >= {"label", "contact", "explored", "pose", "position"}
    assert info["label"] == 0
    env.close()


def test_registered_env_passes_check_env():
    assert common.ENV_ID in gymnasium.registry
    env = gymnasium.make(common.ENV_ID, sensor_noise=0.005)
    check_env(env.unwrapped, skip_render_check=True)
    obs, info = env.reset(seed=0)
    assert obs.shape == (1, 60, 60) and obs.dtype == np.uint8
    assert env.action_space.n == 4
    assert 0 <= info["label"] < 10
    env.close()


def test_vec_env_matches_single_env_for_equal_seeds(square_set, cache):
    config = WorldConfig(sensor_noise=0.01)
    vec = FingerVecEnv(3, square_set, config, seed=1, cache_dir=cache)
    single = FloatingFingerEnv(square_set, config, cache_dir=cache)
    rng = np.random.default_rng(0)
    for index in range(3):
        vec.reset(index, seed=10 + index)
    single.reset(seed=11)
    for _ in range(300):
        moves = rng.integers(0, 4, size=3)
        vec.step(moves)
        obs, *_ = single.step(moves[1])
        assert np.array_equal(vec.grids[1], obs)
    # Stepping a subset leaves the others alone.
    before = vec.grids[0].copy()
    vec.step(np.array([0]), np.array([2]))
    assert np.array_equal(vec.grids[0], before)
    vec.close()
    single.close()


def test_vec_env_rejects_bad_moves(square_set, cache):
    vec = FingerVecEnv(2, square_set, WorldConfig(), seed=0, cache_dir=cache)
    vec.reset_all()
    with pytest.raises(ValueError):
        vec.step(np.array([0, 7]))
    vec.close()


def test_reference_objects_are_felt_by_the_border_walk():
    env = FingerVecEnv(1, "reference", WorldConfig(sensor_noise=0.0), seed=0)
    for label in range(10):
        env.reset(0, pose=Pose(label, CENTRE, CENTRE, 0.0))
        grid = env.grids[0, 0]
        assert (grid == CONTACT).sum() == 1 and (grid == CURRENT).sum() == 1
    env.close()


def test_view_changed_tracks_the_discriminators_view(square_set, cache):
    from common.sim.grid import strip_marker

    env = make_env(square_set, cache, sensor_noise=0.05)
    rng = np.random.default_rng(0)
    for _ in range(500):
        before = strip_marker(env.episode.grid)
        env.step(int(rng.integers(4)))
        after = strip_marker(env.episode.grid)
        assert env.episode.view_changed == (not np.array_equal(before, after))
        # The one changed cell, and its value before, are named (incremental nets rely on it).
        changed = np.flatnonzero(before.reshape(-1) != after.reshape(-1))
        assert len(changed) <= 1
        if len(changed):
            assert env.episode.changed_cell == changed[0]
            assert env.episode.changed_from == before.reshape(-1)[changed[0]]
        else:
            assert env.episode.changed_cell == -1
    env.close()


def test_vec_env_arrays_stay_in_step_with_its_episodes(square_set, cache):
    """changed_cells / changed_from, finger_cells, positions, actions and labels are kept as
    arrays for speed; they must say what the episodes say, through steps, walls and resets."""
    from common.sim.grid import strip_marker

    vec = FingerVecEnv(3, square_set, WorldConfig(sensor_noise=0.05, max_actions=60), seed=1, cache_dir=cache)
    vec.reset_all()
    rng = np.random.default_rng(1)
    for _ in range(300):
        before = strip_marker(vec.grids).reshape(3, -1)
        vec.step(rng.integers(0, 4, 3))
        after = strip_marker(vec.grids).reshape(3, -1)
        for index, episode in enumerate(vec.episodes):
            assert vec.changed_cells[index] == episode.changed_cell
            if episode.changed_cell >= 0:
                assert vec.changed_from[index] == before[index, episode.changed_cell]
                assert after[index, episode.changed_cell] != before[index, episode.changed_cell]
            assert vec.finger_cells[index] == episode.row * 60 + episode.col
        assert np.array_equal(vec.view_changed, (before != after).any(axis=1))
        assert vec.positions.tolist() == [[e.row, e.col] for e in vec.episodes]
        assert vec.actions.tolist() == [e.actions for e in vec.episodes]
        assert vec.labels.tolist() == [e.pose.label for e in vec.episodes]
        for index in np.flatnonzero(vec.truncated).tolist():
            vec.reset(index)
            assert vec.changed_cells[index] == -1 and vec.actions[index] == 0
    # Stepping some slots only: the others report no change (not their last step's).
    while vec.changed_cells[0] < 0:
        vec.step(rng.integers(0, 4, 3))
    actions_before = vec.actions
    vec.step(np.array([1]), indices=np.array([2]))
    assert vec.changed_cells[0] == -1 and vec.changed_cells[1] == -1
    assert (vec.actions - actions_before).tolist() == [0, 0, 1]
    vec.close()


def test_flipped_readings_are_listed_with_their_reading_and_cell(square_set, cache):
    """At noise 1 every reading flips: the walk's first reading, (1, 0), free, reads contact and
    ends the walk; the next move's reading is the episode's second and is listed with its cell."""
    env = make_env(square_set, cache, sensor_noise=1.0)
    episode = env.episode
    assert episode.start_readings == 1
    assert episode.flipped == [(0, 1, 0, True)]
    assert episode.grid[0, 1, 0] == CONTACT and (episode.row, episode.col) == (0, 0)
    env.step(RIGHT)  # (0, 1) is free too: a flipped contact, the finger stays
    env.step(UP)  # into the wall: no reading, nothing listed
    assert episode.flipped == [(0, 1, 0, True), (1, 0, 1, True)]
    env.reset(seed=0, options={"label": 0, "x": CENTRE, "y": CENTRE, "yaw_deg": 0.0})
    assert episode.flipped == [(0, 1, 0, True)]  # a reset starts the list again
    env.close()


def test_flipped_readings_are_exactly_the_readings_unlike_the_truth(square_set, cache):
    """At noise 0.2 on the square, reading every cell of a column: a reading is listed as flipped
    exactly when it differs from the cell's true contact, with what it read."""
    env = make_env(square_set, cache, sensor_noise=0.2)
    episode = env.episode
    listed_before = len(episode.flipped)
    readings = []
    for row in range(60):
        k = episode._readings
        readings.append((k, row, 30, episode.read(row, 30)))
    wrong = [(k, row, col, read) for k, row, col, read in readings if read != episode.true_contact(row, col)]
    assert wrong and episode.flipped[listed_before:] == wrong
    assert any(read for *_, read in wrong) and any(not read for *_, read in wrong)  # both kinds occur
    env.close()
