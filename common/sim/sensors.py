"""Sensor-error models: how a real finger's readings differ from the simulator's nominal contact.

On grids recorded on a real robot, at the pose that best explains them, the readings disagree with
the noise-free simulated contact in about 4% of the free cells and 9% of the contact cells, nearly
all next to the object's boundary: contact comes a little early or late, the finger is a millimetre
or two off where it is told to be, and the object gives way when it is pushed. Independent flips at
0.5% describe none of that. Each model below is one such error, drawn once per episode from the
episode's own generator (after the pose and the flip uniforms, so that the nominal sensor draws
nothing extra and its trials stay exactly as they were):

- ``nominal``: the simulator's contact test and `world.sensor_noise` flips, the authors' sensor;
- ``contact-offset``: contact is reported when the finger comes within d of the object, d uniform
  in +-1.5 mm per episode (positive: early, the sensor fires before touching; negative: late, it
  fires only once the finger presses 1.5 mm in);
- ``position-bias``: the finger stands 1-2 mm (uniform, in a uniform direction per episode) from
  where the grid says it is, as a calibration error of the arm would put it;
- ``object-shift``: the object slides 1 mm away from the finger when it is first touched, and again
  with probability 0.1 at each later touch (a real object settles after the first push); cells
  read before a shift keep what was read;
- ``flips-2pct``: the nominal contact with 2% flipped readings instead of `world.sensor_noise`;
- ``combined``: all four at once, the harshest;
- ``mixed`` (for training): each episode draws one of the models above, the nominal one included,
  so that a discriminator sees every kind of error.

The grid the explorer and the discriminator see is built from the readings exactly as before:
only what is read changes. `SensorErrors` is what one episode drew; `FingerEpisode` applies it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from common.config.schema import SENSOR_MODELS

MIXED = "mixed"
CONTACT_OFFSET_MAX = 0.0015  # m: contact distance error, uniform in +-this
POSITION_BIAS_RANGE = (0.001, 0.002)  # m: length of the finger's position error
SHIFT_DISTANCE = 0.001  # m: how far a touch pushes the object
SHIFT_LATER_PROBABILITY = 0.1  # chance that a touch after the first pushes the object again
FLIPS_2PCT = 0.02

# The models each named sensor combines; "mixed" draws one name per episode.
_PARTS = {
    "nominal": (),
    "contact-offset": ("contact-offset",),
    "position-bias": ("position-bias",),
    "object-shift": ("object-shift",),
    "flips-2pct": ("flips",),
    "combined": ("contact-offset", "position-bias", "object-shift", "flips"),
}
assert tuple(_PARTS) + (MIXED,) == SENSOR_MODELS, "common.config.SENSOR_MODELS names these models"


@dataclass(frozen=True)
class SensorErrors:
    """What one episode's sensor does differently from the nominal one."""

    model: str = "nominal"
    contact_offset: float = 0.0  # m; > 0: contact reported before touching, < 0: only when pressed in
    position_bias: tuple[float, float] = (0.0, 0.0)  # m, (x, y): where the finger really is, minus where it is told
    shift_distance: float = 0.0  # m a touch pushes the object (0: it never moves)
    shift_later_probability: float = 0.0
    flip_probability: float | None = None  # replaces world.sensor_noise when set

    @property
    def nominal_contact(self) -> bool:
        """The contact test is the simulator's own (only flips may differ)."""
        return self.contact_offset == 0.0 and self.position_bias == (0.0, 0.0) and self.shift_distance == 0.0


NOMINAL = SensorErrors()


def draw_sensor_errors(model: str, rng: np.random.Generator) -> SensorErrors:
    """One episode's errors under `model`, drawn from the episode's generator. The nominal model
    draws nothing, so that its episodes are exactly those of a world without sensor models."""
    if model == "nominal":
        return NOMINAL
    if model == MIXED:
        names = tuple(_PARTS)
        model = names[int(rng.integers(len(names)))]
        if model == "nominal":
            return NOMINAL
    if model not in _PARTS:
        raise ValueError(f"unknown sensor model {model!r}; known: {', '.join(SENSOR_MODELS)}")
    parts = _PARTS[model]
    offset = float(rng.uniform(-CONTACT_OFFSET_MAX, CONTACT_OFFSET_MAX)) if "contact-offset" in parts else 0.0
    bias = (0.0, 0.0)
    if "position-bias" in parts:
        length = float(rng.uniform(*POSITION_BIAS_RANGE))
        angle = float(rng.uniform(0.0, 2.0 * math.pi))
        bias = (length * math.cos(angle), length * math.sin(angle))
    shifts = "object-shift" in parts
    return SensorErrors(
        model=model,
        contact_offset=offset,
        position_bias=bias,
        shift_distance=SHIFT_DISTANCE if shifts else 0.0,
        shift_later_probability=SHIFT_LATER_PROBABILITY if shifts else 0.0,
        flip_probability=FLIPS_2PCT if "flips" in parts else None,
    )


def push_direction(finger_xy: tuple[float, float], object_xy: tuple[float, float]) -> tuple[float, float]:
    """The unit vector a touch pushes the object along: from the finger towards the object's origin
    (any direction when the two coincide, which a touch from outside never gives)."""
    dx, dy = object_xy[0] - finger_xy[0], object_xy[1] - finger_xy[1]
    norm = math.hypot(dx, dy)
    if norm < 1e-9:
        return (1.0, 0.0)
    return (dx / norm, dy / norm)
