"""What `tandem robot run` writes, after every trial, so that nothing finished is ever lost.

* ``RUN.json``: a `tandem eval --json` file (`tandem table` and `tandem plot` read it): the
  summary of the trials that ended by the episode rule, and every trial's record in
  `json_record`'s form with the grid at termination, plus the robot's fields: ``end``
  (confident, truncated or fault), ``fault`` (what ended a faulted trial, else null),
  ``commands`` (moves sent to the driver, the walk's included), ``seconds`` and ``grids`` (the
  file of its grid sequence). Faulted trials are counted (``faults``) but left out of the Table I
  figures: they say nothing about the pair. The file is replaced whole after each trial.
* ``RUN-trials/trial-NNNN.npy``: the trial's grid sequence, (N, 1, 60, 60) uint8 with the
  finger's marker, the grid after the walk and after each move: `tandem classify` reads it.
* ``RUN-trials/trial-NNNN.png``: a picture of the trial's final grid, in `tandem eval`'s colours.
"""

from __future__ import annotations

import io
import json
import time
from pathlib import Path

import numpy as np

from common.evaluation.records import json_record
from common.evaluation.trials import PICTURE_COLOURS, summarize
from common.files import write_atomically

_COLOURS = np.zeros((256, 3), dtype=np.float64)
for _value, (_, _colour) in PICTURE_COLOURS.items():
    _COLOURS[_value] = _colour
PICTURE_SCALE = 6  # pixels per cell


class RobotRecords:
    def __init__(self, json_path: Path, meta: dict) -> None:
        self.json_path = Path(json_path)
        self.trials_dir = self.json_path.with_name(self.json_path.stem + "-trials")
        self.meta = dict(meta)
        self.outcomes: list = []
        self.entries: list[dict] = []
        self.stopped = False
        _pyplot()  # loaded now, at start-up, not inside the first trial's time
        self.started = time.monotonic()

    def add(self, outcome) -> None:
        """Write the trial's grid sequence and picture, then the JSON with it."""
        name = f"trial-{outcome.record.trial:04d}"
        grids_path = self.trials_dir / f"{name}.npy"
        write_atomically(grids_path, lambda handle: np.save(handle, outcome.grids, allow_pickle=False))
        write_picture(outcome.record.final_grid, self.trials_dir / f"{name}.png")
        entry = json_record(outcome.record)
        entry.update(end=outcome.end, fault=outcome.fault, commands=outcome.commands,
                     seconds=round(outcome.seconds, 3), grids=str(grids_path.relative_to(self.json_path.parent)))
        entry.pop("flips", None)  # readings are the driver's: which were flipped is not known here
        entry.pop("start_readings", None)
        self.outcomes.append(outcome)
        self.entries.append(entry)
        self.write()

    def summary(self) -> dict:
        finished = [o.record for o in self.outcomes if o.fault is None]
        summary = summarize(finished)
        summary.update(self.meta)
        summary.update(
            trials_attempted=len(self.outcomes),
            faults=sum(o.fault is not None for o in self.outcomes),
            fault_trials=[o.record.trial for o in self.outcomes if o.fault is not None],
            stopped=self.stopped,
            seconds=time.monotonic() - self.started,
            records=self.entries,
        )
        return summary

    def write(self) -> None:
        public = {k: v for k, v in self.summary().items() if not k.startswith("_")}
        write_atomically(self.json_path, json.dumps(public, indent=2, default=_plain))

    def montage_summary(self, count: int) -> dict:
        """The summary with `tandem eval`'s sampled final grids (the first `count` finished trials),
        for `common.evaluation.trials.save_pictures`."""
        summary = self.summary()
        summary["_final_grids"] = {o.record.trial: o.record for o in self.outcomes[:count]}
        return summary


def _plain(value):
    if isinstance(value, (np.integer,)):
        return int(value)
    if isinstance(value, (np.floating,)):
        return float(value)
    raise TypeError(f"{type(value).__name__} is not JSON")


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def write_picture(grid, path: Path) -> Path:
    """The grid as a PNG, one square of PICTURE_SCALE pixels per cell (fast: no figure)."""
    plt = _pyplot()
    cells = np.asarray(grid, dtype=np.uint8)
    image = np.repeat(np.repeat(_COLOURS[cells], PICTURE_SCALE, axis=0), PICTURE_SCALE, axis=1)
    buffer = io.BytesIO()
    plt.imsave(buffer, image, format="png")
    return write_atomically(path, buffer.getvalue(), fsync=False)
