"""One trial's record, as `tandem eval` (`common.evaluation.trials`), the all-in-one baseline
(`common.evaluation.all_in_one`) and `tandem robot run` (`common.robot`) make and write it: its
fields, the episode seed of a trial (what pairs the trials of every method), the pose entry, a
pictured trial's flipped readings and the record's JSON form.

Both evaluation loops build records, so they live here, below both of them.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field

import numpy as np

from common.config.schema import WorldConfig
from common.sim.grid import grid_to_text
from common.sim.pose import shift_error_m, yaw_error_deg


@dataclass
class TrialRecord:
    trial: int
    object: int
    prediction: int
    success: bool
    actions: int
    explored: int
    confidence: float
    yaw_deg: float
    final_grid: list | None = field(default=None, repr=False)
    # (judgements, classes) probabilities, one row per judged grid, when the spec keeps them.
    judgements: np.ndarray | None = field(default=None, repr=False)
    truncated: bool = False  # ended by the action cap, not by a confident judgement
    loop_escapes: int = 0  # ppo moves drawn because an observation came back (EvalSpec.escape_loops)
    # The discriminator's pose estimate at termination (`pose_entry`); None when it gives none.
    pose: dict | None = None
    # Pictured trials only (those with a final_grid): every flipped sensor reading, in order, as
    # [reading index, row, col, read contact (1) or free (0)], and how many readings the start
    # walk made (readings before that index are the walk's, the same for every method).
    flips: list | None = None
    start_readings: int | None = None


def pose_entry(estimate, true_pose, prediction: int, object_set, world: WorldConfig) -> dict | None:
    """A record's `pose`: the estimate of the predicted object's pose (yaw in degrees, shift from
    the nominal centre in metres, `common.sim.pose.PoseEstimate`) and, when the prediction names
    the true object, its errors: the yaw error modulo the polygon's rotational symmetry (degrees)
    and the distance between the shifts (metres). Errors are None for a wrong prediction (the
    estimate is of another object); the entry is None without an estimate."""
    if estimate is None:
        return None
    entry = {"yaw_deg": estimate.yaw_deg, "shift_x_m": estimate.shift_x_m, "shift_y_m": estimate.shift_y_m,
             "yaw_error_deg": None, "shift_error_m": None}
    if int(prediction) == int(true_pose.label):
        order = object_set.symmetry_orders[true_pose.label]
        centre = object_set.symmetry_centres[true_pose.label]
        true_shift = (true_pose.x - world.object_center[0], true_pose.y - world.object_center[1])
        entry["yaw_error_deg"] = yaw_error_deg(true_pose.yaw_deg, estimate.yaw_deg, order)
        entry["shift_error_m"] = shift_error_m(true_pose.yaw_deg, true_shift, estimate, order, tuple(centre))
    return entry


def flip_entry(episode) -> dict:
    """A pictured trial's `flips` and `start_readings`, from its episode (`FingerEpisode.flipped`)."""
    return {"flips": [[int(k), int(row), int(col), int(contact)] for k, row, col, contact in episode.flipped],
            "start_readings": int(episode.start_readings)}


def json_record(record: TrialRecord) -> dict:
    """A record as `tandem eval --json` writes it: without the judgements; a pictured trial's
    final grid as text (`grid_to_text`) with its flipped readings, the other trials without them."""
    entry = {k: v for k, v in asdict(record).items()
             if k not in ("final_grid", "judgements", "flips", "start_readings")}
    if record.final_grid is not None:
        entry["final_grid"] = grid_to_text(record.final_grid)
        entry["flips"] = record.flips
        entry["start_readings"] = record.start_readings
    return entry


def trial_seed(seed: int, trial: int) -> int:
    """The episode seed of trial `trial`: independent of the method, the worker and the order."""
    return int(np.random.SeedSequence([seed, trial]).generate_state(1)[0])


def explorer_trial_seed(seed: int, trial: int) -> int:
    """The seed of trial `trial`'s random moves (`Explorer.reset(slot, seed=...)`), a stream apart
    from its episode seed: like it, independent of the method, the worker and the order, so that
    the same trial under two discriminators is the same walk."""
    return int(np.random.SeedSequence([seed, trial, 0xE7]).generate_state(1)[0])
