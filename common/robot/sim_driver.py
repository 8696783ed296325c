"""The simulated finger behind the driver protocol (`tandem robot serve-sim`).

`SimDriver` serves the PyBullet finger of `tandem eval`: trial i's object, pose and noise
sequence come from the episode seed `trial_seed(seed, i)`, drawn in the env's order
(`FingerEpisode.reset`), and every move reads through the env's own `FingerEpisode.step`, so a
runner that plays the same explorer and discriminator meets exactly what `tandem eval` meets.
The start-on-border walk is the runner's (it commands the walk's moves, which read the same
noise draws as the env's walk): the driver's episode starts with the finger at the start cell.

The world is built from a `WorldConfig` (its sensor noise and whatever else it sets), so a
setting of the world flows into the simulated finger as it does into `tandem eval`.

What a real arm adds is simulated too: a latency per move (a UR5 needs about a second), and
faults injected at a chosen (trial, step): a dropped reply (the move is made, its reply never
comes), a late reply (it comes `late_s` seconds late) and a stuck finger (from that step on, the
finger stays where it is and says it moved).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np

from common.config.schema import WorldConfig
from common.evaluation.records import trial_seed
from common.robot.driver import WITHHOLD_REPLY, Driver
from common.sim.env import FingerEpisode, sample_pose
from common.sim.grid import CURRENT, FREE, GRID_SIZE, MOVE_DELTAS
from common.transport.driver_wire import DriverStatus, MoveCommand, MoveReply, TrialReady, TrialStart

FAULT_KINDS = ("drop", "late", "stuck")


@dataclass(frozen=True)
class Fault:
    """An injected fault: `kind` at command `step` (counted from 0 within the trial, walk
    included) of trial `trial`."""

    kind: str
    trial: int
    step: int

    @classmethod
    def parse(cls, text: str) -> Fault:
        """'KIND:TRIAL:STEP', e.g. 'drop:2:10'."""
        parts = text.split(":")
        if len(parts) != 3 or parts[0] not in FAULT_KINDS:
            raise ValueError(f"a fault is KIND:TRIAL:STEP with KIND one of {', '.join(FAULT_KINDS)}, got {text!r}")
        try:
            trial, step = int(parts[1]), int(parts[2])
        except ValueError:
            raise ValueError(f"a fault's TRIAL and STEP are integers, got {text!r}") from None
        if trial < 0 or step < 0:
            raise ValueError(f"a fault's TRIAL and STEP are >= 0, got {text!r}")
        return cls(parts[0], trial, step)


class SimDriver(Driver):
    def __init__(self, objects: str, world: WorldConfig, seed: int, *, name: str = "finger",
                 latency_s: float = 0.0, faults: tuple[Fault, ...] = (), late_s: float = 5.0) -> None:
        # PyBullet and the object meshes (trimesh), imported when a simulated finger is made.
        from common.sim.objects import load_object_set
        from common.sim.world import FingerWorld

        super().__init__()
        if latency_s < 0 or late_s < 0:
            raise ValueError("latency and lateness are seconds >= 0")
        self.name = name
        self.objects = objects
        self.seed = seed
        self.latency_s = latency_s
        self.late_s = late_s
        self.faults = {(f.trial, f.step): f.kind for f in faults}
        # The walk is the runner's to command. The driver never truncates a trial (the runner's
        # move limit does); `max_actions` sizes the noise sequence exactly as in `tandem eval`.
        self.world_config = dataclasses.replace(world, start_on_border=False)
        self.object_set = load_object_set(objects)
        self.world = FingerWorld(self.object_set, self.world_config)
        self.episode = FingerEpisode(self.world, slot=0)
        self.stuck = False
        self.injected: dict[str, int] = {kind: 0 for kind in FAULT_KINDS}
        self.halts = 0

    @property
    def cell(self) -> tuple[int, int]:
        return (self.episode.row, self.episode.col)

    def status(self) -> DriverStatus:
        return DriverStatus(driver=self.name, kind="sim", state=self.state(), num_classes=self.object_set.num_classes,
                            trial=self.trial, objects=self.objects, noise=self.world_config.sensor_noise,
                            seed=self.seed, latency_s=self.latency_s)

    def start_trial(self, command: TrialStart) -> TrialReady:
        self.stuck = False
        num_classes = self.object_set.num_classes
        if command.object is not None and command.object >= num_classes:
            return TrialReady(trial=command.trial, status="fault", cell=self.cell,
                              message=f"object {command.object} is not in set {self.objects} (0..{num_classes - 1})")
        seed = trial_seed(self.seed, command.trial)
        pose = None
        if command.object is not None:  # the object asked for, at the pose and noise this seed draws
            sampled = sample_pose(np.random.default_rng(seed), num_classes, self.world_config)
            pose = dataclasses.replace(sampled, label=command.object)
        self.episode.reset(np.random.default_rng(seed), pose)
        self._place(command.start)
        pose = self.episode.pose
        return TrialReady(trial=command.trial, cell=self.cell, object=pose.label,
                          pose={"x": pose.x, "y": pose.y, "yaw_deg": pose.yaw_deg})

    def _place(self, cell: tuple[int, int]) -> None:
        """The finger to `cell`, lifted: the marker moves, nothing is read."""
        episode = self.episode
        grid = episode.grid[0]
        if grid[episode.row, episode.col] == CURRENT:
            grid[episode.row, episode.col] = FREE
        episode.row, episode.col = cell
        grid[cell] = CURRENT

    def execute(self, command: MoveCommand) -> MoveReply | object:
        fault = self.faults.get((command.trial, command.step))
        if fault is not None:
            self.injected[fault] += 1
        if fault == "stuck":
            self.stuck = True
        if self.latency_s and self.stop_event.wait(self.latency_s):
            return self._reply(command, "fault", None, "emergency stop during the move")
        if self.stuck:  # the finger stays where it is and reports a free reading: a lying sensor
            reply = self._reply(command, "ok", "free" if command.move is not None else None)
        elif command.target is not None:
            self._place(command.target)
            reply = self._reply(command, "ok", None)
        else:
            row, col = self.cell
            d_row, d_col = (int(v) for v in MOVE_DELTAS[command.move])
            if not (0 <= row + d_row < GRID_SIZE and 0 <= col + d_col < GRID_SIZE):
                return self._reply(command, "out_of_bounds", None, f"cell {(row + d_row, col + d_col)} is off the plane")
            contact, _ = self.episode.step(command.move)
            reply = self._reply(command, "ok", "contact" if contact else "free")
        if fault == "drop":
            return WITHHOLD_REPLY
        if fault == "late" and self.stop_event.wait(self.late_s):
            return self._reply(command, "fault", None, "emergency stop")
        return reply

    def _reply(self, command: MoveCommand, status: str, reading: str | None, message: str = "") -> MoveReply:
        return MoveReply(trial=command.trial, step=command.step, status=status, reading=reading, cell=self.cell,
                         message=message)

    def halt(self, reason: str) -> None:
        self.halts += 1  # a simulated finger stops where it is; `stop_event` cuts the move short

    def close(self) -> None:
        self.world.close()
