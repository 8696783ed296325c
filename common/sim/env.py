"""The tactile exploration task as a gymnasium environment, single and vectorised.

`FingerEpisode` is the whole task for one episode slot: pose sampling, the start-on-border walk,
the noisy contact reading and the grid encoder. `FloatingFingerEnv` wraps one slot in the
gymnasium API; `FingerVecEnv` steps many slots of one PyBullet world with numpy batches, which is
what actors and the evaluator use.

The environment never ends an episode by confidence: the discriminator does that, outside the
env, and the env's own reward is always 0. It truncates at `max_actions`.

Speed: the true contact of a cell cannot change within an episode (the object is fixed), so each
cell's PyBullet query is made once per episode and cached; sensor noise is applied to the cached
truth afterwards, reading by reading, which keeps the authors' noise semantics exactly.

Sensor-error models (`world.sensor`, common/sim/sensors.py) change what is read, not how the grid
is built from the readings: a contact distance off the geometry, a finger position bias, an object
that gives way when touched, more flips. Their errors are drawn per episode after the pose and the
flip uniforms, and the nominal sensor draws nothing, so nominal trials are what they always were.
An object that moves makes the cached truth out of date: the cache is cleared at each shift.

Noise is drawn per reading, not per cell: the k-th reading of an episode flips when the k-th of
its uniforms says so, whichever cell it reads. Equal seeds give equal uniforms, so two methods
share each flip at the same reading index; they share its cell when they read the same cell at
that index, which every method does in the start walk (the env's, before any explorer moves).
`FingerEpisode.flipped` lists the episode's flipped readings and `start_readings` the walk's.
"""

from __future__ import annotations

from dataclasses import dataclass

import gymnasium
import numpy as np

from common.config.schema import WorldConfig
from common.sim.grid import CONTACT, CURRENT, FREE, GRID_SHAPE, GRID_SIZE, MOVE_DELTAS, NUM_MOVES, UNEXPLORED
from common.sim.sensors import NOMINAL, SensorErrors, draw_sensor_errors, push_direction

# Length of the per-episode noise sequence. Readings are indexed from 0 across the border walk and
# the policy's moves; the authors drew 3000 uniforms. We draw enough for the longest border walk
# plus max_actions, and never fewer than the authors' 3000 so that equal seeds give equal noise.
_MIN_NOISE_READINGS = 3000


def border_walk(size: int = GRID_SIZE) -> list[tuple[int, int]]:
    """The authors' start trajectory: from (0, 0) down, right, down, right... along the diagonal,
    then up the last column, then down-left back across. The walk stops at the first contact."""
    cells = [(0, 0)]
    row, col = 0, 0
    while (row, col) != (size - 1, size - 1):
        row = min(row + 1, size - 1)
        cells.append((row, col))
        col = min(col + 1, size - 1)
        cells.append((row, col))
    while (row, col) != (0, size - 1):
        row -= 1
        cells.append((row, col))
    while (row, col) != (size - 1, 0):
        row = min(row + 1, size - 1)
        cells.append((row, col))
        col = max(col - 1, 0)
        cells.append((row, col))
    return cells


def encode_reading(cells: np.ndarray, row: int, col: int, new_row: int, new_col: int,
                   contact: bool) -> tuple[bool, int]:
    """The grid encoder's rule for one reading of the in-grid cell (new_row, new_col), read by a
    finger at (row, col), applied to `cells` (60, 60) in place: a contact marks the cell CONTACT
    and the finger stays; a free reading frees the finger's cell and moves the marker there.

    Returns (whether the discriminator's view changed, the cell's value before). The view is the
    grid without the marker, so moving onto a known free cell leaves it as it was. The env's step
    and the robot runner's grid (`common.robot.episode`) both encode through this one rule."""
    previous = int(cells[new_row, new_col])
    if contact:
        cells[new_row, new_col] = CONTACT
        return previous != CONTACT, previous
    # The old cell was the marker (free to the discriminator) and stays free; the new cell reads
    # free to the discriminator unless it was unexplored or contact.
    cells[row, col] = FREE
    cells[new_row, new_col] = CURRENT
    return previous == UNEXPLORED or previous == CONTACT, previous


@dataclass(frozen=True)
class Pose:
    label: int
    x: float
    y: float
    yaw_deg: float


def sample_pose(rng: np.random.Generator, num_classes: int, config: WorldConfig) -> Pose:
    """Object, yaw uniform in the yaw range, shift uniform within +-translate_range/2."""
    label = int(rng.integers(num_classes))
    yaw = float(rng.uniform(*config.yaw_range_deg))
    half = config.translate_range / 2
    dx, dy = rng.uniform(-half, half, size=2)
    return Pose(label, config.object_center[0] + float(dx), config.object_center[1] + float(dy), yaw)


class FingerEpisode:
    """One episode slot: the grid, the finger, and the object it explores, in a shared world."""

    def __init__(self, world, slot: int, grid: np.ndarray | None = None, finger: np.ndarray | None = None):
        self.world = world
        self.slot = slot
        self.config: WorldConfig = world.config
        # A vectorised env passes a view into its batch so that no step copies grids around, and
        # a one-element view where this episode keeps its finger's flat cell for the batch.
        self.grid = grid if grid is not None else np.full(GRID_SHAPE, UNEXPLORED, dtype=np.uint8)
        self._finger = finger if finger is not None else np.zeros(1, dtype=np.int64)
        self._cells = self.grid[0]
        self._truth = np.full((GRID_SIZE, GRID_SIZE), -1, dtype=np.int8)  # -1: not yet queried
        self._body: int | None = None
        self.pose: Pose | None = None
        self.row = self.col = 0
        self.actions = 0
        self.explored = 0
        self._readings = 0
        self._flips = np.zeros(0, dtype=bool)
        # Every flipped reading of the episode, in order: (reading index, row, col, what was read:
        # True contact, False free). Readings 0 .. start_readings - 1 are the start walk's, the
        # same for every explorer; the explorer's moves read from start_readings on.
        self.flipped: list[tuple[int, int, int, bool]] = []
        self.start_readings = 0
        self.noise_readings = max(_MIN_NOISE_READINGS, self.config.max_actions + 4 * GRID_SIZE * 2)
        self.sensor: SensorErrors = NOMINAL  # this episode's sensor errors (common.sim.sensors)
        self._object_xy = (0.0, 0.0)  # where the object is now: the pose's, unless a touch pushed it
        self._touches = 0
        self._shift_rng: np.random.Generator | None = None
        self.shifts = 0  # how often a touch pushed the object this episode
        self.view_changed = True
        # The one cell (flat index) whose discriminator-view value the last step changed, and
        # that value before the step; -1 when nothing changed. Incrementally updated networks
        # (common.nets.incremental) follow an episode through these instead of re-reading its grid.
        self.changed_cell = -1
        self.changed_from = UNEXPLORED

    # -- episode lifecycle ---------------------------------------------------------------------
    def reset(self, rng: np.random.Generator, pose: Pose | None = None) -> None:
        """Start an episode. Draw order (pose, then noise) is fixed so equal seeds pair trials."""
        sampled = sample_pose(rng, self.world.object_set.num_classes, self.config)
        pose = pose or sampled
        if not 0 <= pose.label < self.world.object_set.num_classes:
            raise ValueError(f"label {pose.label} outside 0..{self.world.object_set.num_classes - 1}")
        uniforms = rng.random(self.noise_readings)
        # Drawn after the uniforms, so that the k-th flip uniform is the same whatever the sensor.
        self.sensor = draw_sensor_errors(self.config.sensor, rng)
        flip_probability = (self.sensor.flip_probability if self.sensor.flip_probability is not None
                            else self.config.sensor_noise)
        # The authors flip when u >= 1 - p; for u uniform this is the same event rate as u < p,
        # and using their form keeps our k-th flip at their k-th reading for the same uniforms.
        self._flips = uniforms >= 1.0 - flip_probability
        self._shift_rng = (np.random.default_rng(rng.integers(1 << 63)) if self.sensor.shift_distance > 0 else None)
        self._touches = 0
        self.shifts = 0
        self._readings = 0
        self.flipped = []
        if self._body is not None:
            self.world.park(self._body)
        self._body = self.world.body(self.slot, pose.label)
        self.world.place(self._body, pose.x, pose.y, pose.yaw_deg)
        self._object_xy = (pose.x, pose.y)
        self.pose = pose
        self._truth.fill(-1)
        self.grid.fill(UNEXPLORED)
        self.actions = 0
        self.explored = 0
        self.row = self.col = 0
        self.view_changed = True
        self.changed_cell = -1  # a reset changes many cells: followers must re-read the grid
        if self.config.start_on_border:
            self._walk_to_border()
        else:
            self._cells[0, 0] = CURRENT
        self.start_readings = self._readings
        self._finger[0] = self.row * GRID_SIZE + self.col

    def _walk_to_border(self) -> None:
        cells = self._cells
        trajectory = _BORDER_WALK
        previous = trajectory[0]
        for cell in trajectory[1:]:
            cells[previous] = FREE
            if self.read(*cell):
                cells[cell] = CONTACT
                break
            previous = cell
        # Without any contact along the whole walk (an object out of reach) the finger stays at
        # the walk's last cell; with contact it stands on the cell before the first contact.
        self.row, self.col = previous
        cells[previous] = CURRENT

    # -- sensing -------------------------------------------------------------------------------
    def true_contact(self, row: int, col: int) -> bool:
        """What the sensor reports without flips: the simulator's contact test, moved by this
        episode's contact offset and position bias; cached until the object moves."""
        cached = self._truth[row, col]
        if cached < 0:
            sensor = self.sensor
            touched = (self.world.touches(self._body, row, col) if sensor.nominal_contact
                       else self.world.touches(self._body, row, col, bias=sensor.position_bias,
                                               contact_offset=sensor.contact_offset))
            cached = 1 if touched else 0
            self._truth[row, col] = cached
        return bool(cached)

    def _maybe_push(self, row: int, col: int) -> None:
        """A touch under the object-shift model: the first always pushes the object, later ones
        with the model's probability. The truth cache is then out of date."""
        sensor = self.sensor
        self._touches += 1
        if self._touches > 1 and self._shift_rng.random() >= sensor.shift_later_probability:
            return
        step, bias = self.config.step, sensor.position_bias
        finger = (row * step + bias[0], col * step + bias[1])
        ux, uy = push_direction(finger, self._object_xy)
        self._object_xy = (self._object_xy[0] + ux * sensor.shift_distance,
                           self._object_xy[1] + uy * sensor.shift_distance)
        self.world.place(self._body, *self._object_xy, self.pose.yaw_deg)
        self._truth.fill(-1)
        self.shifts += 1

    def read(self, row: int, col: int) -> bool:
        """One sensor reading at a cell: the truth, flipped by the episode's k-th noise draw."""
        truth = self.true_contact(row, col)
        if truth and self._shift_rng is not None:
            self._maybe_push(row, col)
        k = self._readings
        self._readings = k + 1
        flip = bool(self._flips[k]) if k < len(self._flips) else False
        if flip:
            self.flipped.append((k, row, col, not truth))
        return truth != flip

    # -- acting --------------------------------------------------------------------------------
    def step(self, move: int) -> tuple[bool, bool]:
        """Apply one move; returns (contact reading, revealed a new pixel).

        Also sets `view_changed`: whether the discriminator's view (the grid without the marker)
        changed, so that callers may reuse its last judgement when it did not (most steps
        walk over known free cells). At most one cell of that view changes per step: the cell
        moved into or touched. `changed_cell` and `changed_from` name it and its old value."""
        d_row, d_col = _DELTAS[move]
        row, col = self.row, self.col
        new_row, new_col = row + d_row, col + d_col
        self.actions += 1
        if not (0 <= new_row < GRID_SIZE and 0 <= new_col < GRID_SIZE):
            self.view_changed = False
            self.changed_cell = -1
            return False, False  # a move into a wall: no reading, the finger stays, it still counts
        contact = self.read(new_row, new_col)
        changed, previous = encode_reading(self._cells, row, col, new_row, new_col, contact)
        revealed = previous == UNEXPLORED
        if not contact:
            self.row, self.col = new_row, new_col
            self._finger[0] = new_row * GRID_SIZE + new_col
        self.view_changed = changed
        if changed:
            self.changed_cell = new_row * GRID_SIZE + new_col
            self.changed_from = previous
        else:
            self.changed_cell = -1
        if revealed:
            self.explored += 1
        return contact, bool(revealed)

    @property
    def truncated(self) -> bool:
        return self.actions >= self.config.max_actions

    def info(self, contact: bool = False, revealed: bool = False) -> dict:
        pose = self.pose
        return {
            "label": pose.label,
            "contact": contact,
            "revealed": revealed,
            "explored": self.explored,
            "actions": self.actions,
            "position": (self.row, self.col),
            "pose": (pose.x, pose.y, pose.yaw_deg),
        }


_DELTAS = [tuple(int(v) for v in delta) for delta in MOVE_DELTAS]
_BORDER_WALK = border_walk()


def _load_objects(objects, reference_dir=None):
    # The object meshes (trimesh) and PyBullet (common.sim.world) are imported by the envs that
    # are made: the rest of this module (poses, the start walk, readings) is used without them.
    from common.sim.objects import ObjectSet, load_object_set

    if isinstance(objects, ObjectSet):
        return objects
    return load_object_set(objects, reference_dir=reference_dir)


def _world_config(config: WorldConfig | None, **overrides) -> WorldConfig:
    import dataclasses

    config = config or WorldConfig()
    given = {k: v for k, v in overrides.items() if v is not None}
    return dataclasses.replace(config, **given) if given else config


class FloatingFingerEnv(gymnasium.Env):
    """`tandem/FloatingFinger-v0`: explore an unknown polygon by touch.

    Observation: the (1, 60, 60) uint8 grid with the finger's marker. Action: Discrete(4).
    Reward: always 0 (the explorer's reward comes from the discriminator, outside the env).
    Never terminates; truncates after `max_actions`. `info` carries the label, the contact
    reading, the explored-pixel count, the pose and the finger's cell.

    `reset(options={"label": L, "yaw_deg": Y, "x": X, "y": Y})` places a chosen pose (any subset;
    the rest is sampled), for tests and demonstrations.
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 30}

    def __init__(
        self,
        objects="reference",
        config: WorldConfig | None = None,
        sensor_noise: float | None = None,
        max_actions: int | None = None,
        cache_dir=None,
        reference_dir=None,
        render_mode: str | None = None,
    ):
        from common.sim.world import FingerWorld  # PyBullet: see _load_objects

        self.config = _world_config(config, sensor_noise=sensor_noise, max_actions=max_actions)
        self.object_set = _load_objects(objects, reference_dir)
        self.world = FingerWorld(self.object_set, self.config, cache_dir, reference_dir)
        self.episode = FingerEpisode(self.world, slot=0)
        self.observation_space = gymnasium.spaces.Box(0, 255, GRID_SHAPE, dtype=np.uint8)
        self.action_space = gymnasium.spaces.Discrete(NUM_MOVES)
        self.render_mode = render_mode

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        pose = None
        if options:
            sampled = sample_pose(self.np_random, self.object_set.num_classes, self.config)
            pose = Pose(
                int(options.get("label", sampled.label)),
                float(options.get("x", sampled.x)),
                float(options.get("y", sampled.y)),
                float(options.get("yaw_deg", sampled.yaw_deg)),
            )
        self.episode.reset(self.np_random, pose)
        return self.episode.grid.copy(), self.episode.info()

    def step(self, action):
        move = int(action)
        if not 0 <= move < NUM_MOVES:
            raise ValueError(f"action must be in 0..{NUM_MOVES - 1}, got {action!r}")
        contact, revealed = self.episode.step(move)
        return self.episode.grid.copy(), 0.0, False, self.episode.truncated, self.episode.info(contact, revealed)

    def render(self):
        if self.render_mode != "rgb_array":
            return None
        grid = self.episode.grid[0]
        return np.repeat(np.repeat(np.stack([grid] * 3, axis=-1), 4, axis=0), 4, axis=1)

    def close(self):
        self.world.close()


class FingerVecEnv:
    """K episode slots in one process and one PyBullet world, stepped with numpy batches.

    Unlike gymnasium's vector envs it does not auto-reset: the caller (actor or evaluator) decides
    when an episode ends, from the discriminator's confidence, and calls `reset(i)`.
    Each slot has its own numpy Generator, seeded from `seed` and the slot index.
    """

    def __init__(
        self,
        num_envs: int,
        objects="reference",
        config: WorldConfig | None = None,
        seed: int | None = None,
        cache_dir=None,
        reference_dir=None,
    ):
        from common.sim.world import FingerWorld  # PyBullet: see _load_objects

        if num_envs < 1:
            raise ValueError("num_envs must be at least 1")
        self.num_envs = num_envs
        self.config = config or WorldConfig()
        self.object_set = _load_objects(objects, reference_dir)
        self.world = FingerWorld(self.object_set, self.config, cache_dir, reference_dir)
        self.grids = np.full((num_envs, *GRID_SHAPE), UNEXPLORED, dtype=np.uint8)
        self.finger_cells = np.zeros(num_envs, dtype=np.int64)  # each finger's flat cell
        self.episodes = [FingerEpisode(self.world, slot, self.grids[slot], self.finger_cells[slot:slot + 1])
                         for slot in range(num_envs)]
        seeds = np.random.SeedSequence(seed).spawn(num_envs)
        self.rngs = [np.random.default_rng(s) for s in seeds]
        self.contacts = np.zeros(num_envs, dtype=bool)
        self.revealed = np.zeros(num_envs, dtype=bool)
        # Per slot, after each step: the discriminator-view cell the step changed (-1: none) and
        # its value before, as FingerEpisode.changed_cell / changed_from.
        self.changed_cells = np.full(num_envs, -1, dtype=np.int64)
        self.changed_from = np.full(num_envs, UNEXPLORED, dtype=np.uint8)
        # Copies of per-episode counters as arrays, kept in step with the episodes, because
        # callers read them for every slot on every step.
        self._labels = np.zeros(num_envs, dtype=np.int64)
        self._actions = np.zeros(num_envs, dtype=np.int64)

    def reset(self, index: int, seed: int | None = None, pose: Pose | None = None) -> np.ndarray:
        """Start a new episode in slot `index`; a seed makes that episode reproducible."""
        if seed is not None:
            self.rngs[index] = np.random.default_rng(seed)
        episode = self.episodes[index]
        episode.reset(self.rngs[index], pose)
        self._labels[index] = episode.pose.label
        self._actions[index] = episode.actions
        self.changed_cells[index] = -1
        return self.grids[index]

    def reset_all(self) -> np.ndarray:
        for index in range(self.num_envs):
            self.reset(index)
        return self.grids

    def step(self, moves: np.ndarray, indices: np.ndarray | None = None) -> np.ndarray:
        """Apply one move per slot (or per slot in `indices`, moves aligned with it). Returns the
        (K, 1, 60, 60) grids, updated in place: copy what you keep. `contacts` and `revealed`
        hold the readings of the slots just stepped; `changed_cells` is -1 for every slot not
        stepped, so that followers of cell changes never apply one twice."""
        contacts, revealed, episodes = self.contacts, self.revealed, self.episodes
        changed_cells, changed_from = self.changed_cells, self.changed_from
        moves = np.asarray(moves).tolist()
        if any(not 0 <= m < NUM_MOVES for m in moves):
            raise ValueError(f"moves must be in 0..{NUM_MOVES - 1}")
        if indices is None:
            slots = range(self.num_envs)
        else:
            slots = np.asarray(indices).tolist()
            changed_cells.fill(-1)
        for index, move in zip(slots, moves):
            episode = episodes[index]
            contacts[index], revealed[index] = episode.step(move)
            cell = episode.changed_cell
            changed_cells[index] = cell
            if cell >= 0:
                changed_from[index] = episode.changed_from
        if indices is None:
            self._actions += 1
        else:
            self._actions[np.asarray(indices)] += 1
        return self.grids

    @property
    def positions(self) -> np.ndarray:
        """(K, 2) int64: each finger's (row, col)."""
        return np.stack(np.divmod(self.finger_cells, GRID_SIZE), axis=1)

    @property
    def actions(self) -> np.ndarray:
        return self._actions.copy()

    @property
    def explored(self) -> np.ndarray:
        return np.array([e.explored for e in self.episodes], dtype=np.int64)

    @property
    def labels(self) -> np.ndarray:
        return self._labels.copy()

    @property
    def view_changed(self) -> np.ndarray:
        """(K,) bool: the last step changed that slot's discriminator view."""
        return self.changed_cells >= 0

    @property
    def truncated(self) -> np.ndarray:
        return self._actions >= self.config.max_actions

    def close(self) -> None:
        self.world.close()
