"""A driver skeleton for a real arm and contact sensor: copy it, fill in the parts marked `ARM:`.

    python -m services.robot.skeleton --connect tcp/HOST:7447 --run lab --driver ur5            # your arm
    python -m services.robot.skeleton --connect tcp/HOST:7447 --run lab --simulated-arm          # the test's

`SkeletonDriver` speaks the protocol (`common.transport.driver_wire`, served by
`common.robot.driver.DriverServer`: in-order commands, heartbeat, emergency stop, dead man's
switch) and keeps the protocol's bookkeeping: the finger's cell, the workspace check, what each
status means. Everything physical goes through an `Arm`: `UR5Arm` is the one to fill in (docs/robot.md
maps each method to the paper's UR5 and finger), `SimulatedArm` the PyBullet stand-in that the
test runs the skeleton with (noise-free contact, so it is not `serve-sim`'s noisy finger).
"""

from __future__ import annotations

import argparse
import signal
import sys
import threading
from abc import ABC, abstractmethod

import numpy as np

from common.config.schema import TransportConfig
from common.robot.driver import Driver, DriverServer
from common.sim.grid import GRID_SIZE, MOVE_DELTAS
from common.transport.driver_wire import DriverStatus, MoveCommand, MoveReply, TrialReady, TrialStart
from common.transport.session import open_session
from common.transport.keys import Keys


class Arm(ABC):
    """What the driver needs of an arm and its contact sensor, in grid cells (5 mm on a side)."""

    @abstractmethod
    def place_object(self, trial: int, label: int | None) -> int | None:
        """Have trial `trial`'s object put on the plane (`label`, or your choice when None);
        return the label placed where you know it (None: the runner's operator records it)."""

    @abstractmethod
    def travel(self, cell: tuple[int, int]) -> None:
        """Lift the finger, go above `cell`, lower it to the plane without touching anything."""

    @abstractmethod
    def step(self, move: int) -> bool:
        """Move the fingertip one cell in direction `move` (0 -r, 1 +c, 2 +r, 3 -c), slowly enough to
        stop on contact; True when the sensor felt contact (the finger then goes back to where it
        was: it touched the cell, it does not stand on it)."""

    @abstractmethod
    def halt(self) -> None:
        """Stop at once (a protective stop). Called from another thread, also during `step`."""


class UR5Arm(Arm):
    """The parts a real arm fills in: the paper's UR5 with the contact-sensing finger (docs/robot.md)."""

    def __init__(self, origin_xyz: tuple[float, float, float], cell_m: float = 0.005) -> None:
        self.origin_xyz = origin_xyz  # the plane's (0, 0) cell in the arm's base frame, metres
        self.cell_m = cell_m

    def place_object(self, trial: int, label: int | None) -> int | None:
        # ARM: an operator places the object. Prompt on this console, or leave it to the runner's --prompt.
        answer = input(f"trial {trial}: place object {label if label is not None else '(any)'} and press Enter "
                       "(or type the label placed): ").strip()
        return int(answer) if answer.isdigit() else label

    def travel(self, cell: tuple[int, int]) -> None:
        # ARM: moveL to (origin + cell * cell_m) at a safe height, then down to the touch height.
        raise NotImplementedError("ARM: travel lifted to a cell (e.g. URScript movel over RTDE)")

    def step(self, move: int) -> bool:
        # ARM: a 5 mm moveL at low speed with the sensor's contact as a stop condition; read the sensor
        # (threshold its signal into contact / free); on contact return to the start pose of the step.
        raise NotImplementedError("ARM: one guarded 5 mm move and the contact reading")

    def halt(self) -> None:
        # ARM: stopl / a protective stop over the dashboard server; must not block for long.
        raise NotImplementedError("ARM: stop the arm now")


class SimulatedArm(Arm):
    """A PyBullet stand-in: the object at the pose `tandem eval` draws for the trial, exact contact."""

    def __init__(self, objects: str = "reference", seed: int = 0) -> None:
        # PyBullet and the object meshes: the simulated arm's alone, a real arm's driver needs neither.
        from common.config.schema import WorldConfig
        from common.sim.objects import load_object_set
        from common.sim.world import FingerWorld

        self.config = WorldConfig()
        self.object_set = load_object_set(objects)
        self.world = FingerWorld(self.object_set, self.config)
        self.seed = seed
        self.body: int | None = None
        self.cell = (0, 0)
        self.halted = threading.Event()

    def place_object(self, trial: int, label: int | None) -> int | None:
        from common.evaluation.records import trial_seed  # with the simulated arm's: see __init__
        from common.sim.env import sample_pose

        pose = sample_pose(np.random.default_rng(trial_seed(self.seed, trial)), self.object_set.num_classes, self.config)
        label = pose.label if label is None else label
        if self.body is not None:
            self.world.park(self.body)
        self.body = self.world.body(0, label)
        self.world.place(self.body, pose.x, pose.y, pose.yaw_deg)
        return label

    def travel(self, cell: tuple[int, int]) -> None:
        self.cell = cell

    def step(self, move: int) -> bool:
        row, col = (a + int(d) for a, d in zip(self.cell, MOVE_DELTAS[move]))
        contact = self.world.touches(self.body, row, col)
        if not contact:
            self.cell = (row, col)
        return contact

    def halt(self) -> None:
        self.halted.set()

    def close(self) -> None:
        self.world.close()


class SkeletonDriver(Driver):
    def __init__(self, arm: Arm, name: str, num_classes: int, workspace: tuple[int, int, int, int] | None = None):
        super().__init__()
        self.arm = arm
        self.name = name
        self.num_classes = num_classes
        # ARM: the cells the finger may reach (row0, col0, row1, col1), e.g. less than the plane near a fixture.
        self.workspace = workspace or (0, 0, GRID_SIZE - 1, GRID_SIZE - 1)
        self.cell = (0, 0)

    def status(self) -> DriverStatus:
        return DriverStatus(driver=self.name, kind="hardware", state=self.state(), num_classes=self.num_classes,
                            trial=self.trial)

    def inside(self, cell: tuple[int, int]) -> bool:
        r0, c0, r1, c1 = self.workspace
        return r0 <= cell[0] <= r1 and c0 <= cell[1] <= c1

    def start_trial(self, command: TrialStart) -> TrialReady:
        if not self.inside(command.start):
            return TrialReady(trial=command.trial, status="fault", cell=self.cell,
                              message=f"start {command.start} is outside the workspace {self.workspace}")
        placed = self.arm.place_object(command.trial, command.object)
        self.arm.travel(command.start)
        self.cell = command.start
        return TrialReady(trial=command.trial, cell=self.cell, object=placed)

    def execute(self, command: MoveCommand) -> MoveReply:
        def reply(status: str, reading: str | None = None, message: str = "") -> MoveReply:
            return MoveReply(trial=command.trial, step=command.step, status=status, reading=reading, cell=self.cell,
                             message=message)

        if command.target is not None:
            target = command.target
        else:
            target = tuple(a + int(d) for a, d in zip(self.cell, MOVE_DELTAS[command.move]))
        if not self.inside(target):
            return reply("out_of_bounds", message=f"{target} is outside the workspace {self.workspace}")
        try:
            if command.target is not None:
                self.arm.travel(target)
                self.cell = target
                return reply("ok")
            contact = self.arm.step(command.move)
        except Exception as error:  # noqa: BLE001 - whatever the arm raises ends the trial, said in words
            self.arm.halt()
            return reply("fault", message=f"arm: {type(error).__name__}: {error}")
        if self.stop_event.is_set():
            return reply("fault", message="emergency stop during the move")
        if not contact:
            self.cell = target
        return reply("ok", "contact" if contact else "free")

    def halt(self, reason: str) -> None:
        self.arm.halt()


def main(argv: list[str] | None = None) -> int:
    from common.sim.objects import load_object_set  # trimesh (seconds): the classes above are imported without it

    parser = argparse.ArgumentParser(prog="python -m services.robot.skeleton", description=__doc__.splitlines()[0])
    parser.add_argument("--connect", default=TransportConfig().router)
    parser.add_argument("--run", default=TransportConfig().run)
    parser.add_argument("--driver", default="finger")
    parser.add_argument("--objects", default="reference", help="the set the objects on the table belong to")
    parser.add_argument("--deadman", type=float, default=10.0, help="halt after this many seconds without a heartbeat")
    parser.add_argument("--simulated-arm", action="store_true", help="PyBullet behind the skeleton, for tests")
    parser.add_argument("--seed", type=int, default=0, help="--simulated-arm: the poses tandem eval draws for this seed")
    args = parser.parse_args(argv)
    num_classes = load_object_set(args.objects).num_classes
    arm = SimulatedArm(args.objects, args.seed) if args.simulated_arm else UR5Arm(origin_xyz=(0.0, 0.0, 0.0))
    driver = SkeletonDriver(arm, args.driver, num_classes)
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    with open_session("client", connect=[args.connect]) as session:
        with DriverServer(session, Keys(args.run), args.driver, driver, deadman_s=args.deadman) as server:
            print(f"driver skeleton {args.driver} ready (router {args.connect})", flush=True)
            while not stop.wait(0.5):
                pass
            stats = server.stats()
    print(f"driver skeleton {args.driver} stopped: {stats}", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
