"""`tandem robot run`: episodes of a trained pair against a driver, by `tandem eval`'s rule.

The loop is `tandem eval`'s (`common.evaluation.trials._run_chunk`) for one episode at a time:
the same explorer and discriminator (`make_explorer`, `make_discriminator`, seeded as an
evaluation of one worker and one env seeds them), the same judging and end rule
(`EpisodeJudge`: judge where the view changed, end after the move once the confidence exceeded
the threshold, or at `max_actions`). Only the env is replaced: each trial starts with a
`TrialStart` to the driver, the runner commands the start-on-border walk move by move (the env's
walk, read through the driver), and then every move of the explorer; the grid is the runner's
own, kept from the replies by the env's encoding rule (`common.robot.episode`). Against
`tandem robot serve-sim` every trial is `tandem eval --workers 1 --envs-per-worker 1`'s trial.

A trial that the driver cannot finish (no reply in time, an error or inconsistent reply, status
blocked or fault, an emergency stop) ends as a fault: its record says so and the run goes on with
the next trial. Records are written after every trial (`RobotRecords`), so that a run killed or
faulted midway keeps every finished trial.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass

import numpy as np

from common.agents.judging import EpisodeJudge
from common.evaluation.records import TrialRecord, explorer_trial_seed, pose_entry, trial_seed
from common.evaluation.trials import EvalSpec
from common.robot.client import DriverClient, DriverFault, DriverGone
from common.robot.episode import WALK_MOVES, WALK_START, Bounds, InconsistentReply, RobotEpisode
from common.sim.env import Pose, sample_pose
from common.sim.grid import GRID_SIZE, strip_marker

log = logging.getLogger("tandem.robot.runner")

MOVE_NAMES = ("up", "right", "down", "left")
SLOT = np.zeros(1, dtype=np.int64)  # the one episode slot of explorer and judge


class TrialFault(RuntimeError):
    """A trial ended by the driver, not by the episode rule."""


@dataclass
class TrialOutcome:
    record: TrialRecord
    end: str  # confident, truncated or fault
    fault: str | None
    commands: int  # moves commanded, the walk's included
    seconds: float
    grids: np.ndarray  # the grid sequence


class RobotRunner:
    def __init__(self, spec: EvalSpec, client: DriverClient, *, world, bounds: Bounds | None = None,
                 start_timeout: float = 600.0, on_step=None, stop_requested=None) -> None:
        # torch and the object meshes (trimesh), imported when a runner is made: `tandem robot run`
        # checks its options and finds its driver first.
        import torch

        from common.agents.discriminators import PoseEstimator, make_discriminator
        from common.agents.explorers import make_explorer
        from common.sim.objects import load_object_set

        torch.set_num_threads(1)
        self.spec = spec
        self.client = client
        self.world = world
        self.bounds = bounds or Bounds()
        self.start_timeout = start_timeout
        self.on_step = on_step
        # Asked before every command; True stops the run as Ctrl-C does (tandem robot run's
        # signal handler sets it).
        self.stop_requested = stop_requested or (lambda: False)
        self.object_set = load_object_set(spec.objects)
        self.discriminator = make_discriminator(spec.discriminator, self.object_set,
                                                checkpoint=spec.discriminator_checkpoint, world=world,
                                                device=spec.device, options=spec.discriminator_options)
        self.follows = bool(getattr(self.discriminator, "follows_readings", False))
        self.gives_pose = isinstance(self.discriminator, PoseEstimator)
        # The explorer's stream, as `tandem eval` seeds it for a chunk that starts at trial 0.
        self.explorer = make_explorer(
            spec.explorer, 1, seed=int(np.random.SeedSequence([spec.seed, 0, 0xE7]).generate_state(1)[0]),
            discriminator=self.discriminator, checkpoint=spec.explorer_checkpoint, device=spec.device,
            deterministic=not spec.stochastic, escape_loops=spec.escape_loops if spec.explorer == "ppo" else None)
        self.judge = EpisodeJudge(1, self.object_set.num_classes, spec.threshold)
        self.episode = RobotEpisode(self.bounds)

    def eval_object(self, trial: int) -> tuple[int, float]:
        """The object and yaw that `tandem eval` draws for `trial` (what an operator places by default)."""
        pose = sample_pose(np.random.default_rng(trial_seed(self.spec.seed, trial)), self.object_set.num_classes,
                           self.world)
        return pose.label, pose.yaw_deg

    # -- one trial ---------------------------------------------------------------------------
    def run_trial(self, trial: int, placed: int | None, ground_truth: int | None) -> TrialOutcome:
        """Play trial `trial`; `placed` is the object asked of the driver (None: its choice),
        `ground_truth` the operator's label where there is one (else the driver's)."""
        started = time.monotonic()
        episode = self.episode
        episode.start(WALK_START)
        self.commands = 0
        self.exploring = False
        label, yaw, true_pose = ground_truth, None, None
        confidence, prediction, end, fault = 1.0 / self.object_set.num_classes, -1, "fault", None
        self.last = None
        try:
            ready = self.client.start_trial(trial, placed, WALK_START, self.start_timeout)
        except DriverGone:
            raise  # no driver at all: the run ends (the caller says so), no trial was played
        except DriverFault as error:
            ready, fault = None, str(error)
        try:
            if ready is None:
                raise TrialFault(fault)
            episode.start(tuple(ready.cell))
            if ready.pose is not None:
                yaw = ready.pose["yaw_deg"]
            if label is None:
                label = ready.object
            elif ready.object is not None and ready.object != label:
                raise TrialFault(f"the driver placed object {ready.object}, the operator says {label}")
            if label is None:
                raise TrialFault("no ground truth: the driver does not say which object it placed; give "
                                 "--objects-order or --prompt")
            if ready.pose is not None:
                true_pose = Pose(label, ready.pose["x"], ready.pose["y"], ready.pose["yaw_deg"])
            if self.world.start_on_border:
                self._walk(trial)
            episode.snapshot()
            confidence, prediction, end = self._explore(trial)
        except (DriverFault, InconsistentReply, TrialFault) as error:
            fault = str(error)
            log.info("trial %d ended by a fault: %s", trial, fault)  # the trial line says it too
        except KeyboardInterrupt:
            fault = "stopped by the operator (Ctrl-C); emergency stop sent"
            raise
        finally:
            if fault is not None and self.exploring:  # the last judgement made before the fault
                confidence, prediction = float(self.judge.confidence[0]), int(self.judge.prediction[0])
            self.last = self._outcome(trial, label, yaw, true_pose, confidence, prediction, end, fault, started)
        return self.last

    def _command(self, trial: int, move: int):
        if self.stop_requested():
            raise KeyboardInterrupt
        reply = self.client.move(trial, self.commands, move)
        self.commands += 1
        if reply.status in ("blocked", "fault"):
            raise TrialFault(f"the driver says {reply.status} at step {self.commands - 1}: {reply.message or '-'}")
        if reply.status == "ok" and reply.reading is None:
            raise InconsistentReply(f"the driver says ok to move {MOVE_NAMES[move]} but reads nothing")
        return reply

    def _walk(self, trial: int) -> None:
        """The env's start-on-border walk, commanded: stop at the first contact."""
        episode = self.episode
        for move in WALK_MOVES:
            if not episode.reachable(move):
                break  # a workspace smaller than the plane ends the walk at its edge
            reply = self._command(trial, move)
            if reply.status == "out_of_bounds":
                break
            contact = reply.reading == "contact"
            episode.read(move, contact, reply.cell, counted=False)
            if contact:
                break

    def _explore(self, trial: int) -> tuple[float, int, str]:
        episode, judge, discriminator = self.episode, self.judge, self.discriminator
        self.explorer.reset(0, seed=explorer_trial_seed(self.spec.seed, trial))
        self.exploring = True
        if self.follows:
            discriminator.start_episode(0, strip_marker(episode.grid[None])[0])
        judge.restart(SLOT)

        def judged(slots: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
            probs = (discriminator.episode_proba(slots) if self.follows
                     else discriminator.predict_proba(strip_marker(episode.grid[None])))
            return probs.argmax(axis=1), probs.max(axis=1)

        while True:
            judge.judge(judged, SLOT)
            confidence = judge.confidence[SLOT]
            prediction = int(judge.prediction[0])
            move = int(self.explorer.act(episode.grid[None], episode.position[None], SLOT)[0])
            read = None
            if not episode.reachable(move):
                episode.blocked_move()
            else:
                reply = self._command(trial, move)
                if reply.status == "out_of_bounds":
                    episode.blocked_move()
                else:
                    read = reply.reading == "contact"
                    target = episode.target(move)
                    episode.read(move, read, reply.cell)
            if self.follows and read is not None:
                discriminator.observe_readings(SLOT, np.array([target[0] * GRID_SIZE + target[1]]), np.array([read]))
                judge.restart(SLOT)
            judge.moved(np.array([episode.view_changed]), SLOT)
            confident = judge.confident(confidence)
            truncated = np.array([episode.actions >= self.spec.max_actions])
            if self.on_step is not None:
                self.on_step(trial, episode, move, read, float(confidence[0]), prediction)
            if judge.ended(confident, truncated)[0]:
                return float(confidence[0]), prediction, "confident" if confident[0] else "truncated"

    def _outcome(self, trial, label, yaw, true_pose, confidence, prediction, end, fault, started) -> TrialOutcome:
        episode = self.episode
        pose = None
        if self.gives_pose and prediction >= 0 and fault is None:
            view = 0 if self.follows else strip_marker(episode.grid[None])[0]
            estimate = self.discriminator.estimate_pose(view, prediction)
            if true_pose is not None:
                pose = pose_entry(estimate, true_pose, prediction, self.object_set, self.world)
            elif estimate is not None:
                pose = {"yaw_deg": estimate.yaw_deg, "shift_x_m": estimate.shift_x_m,
                        "shift_y_m": estimate.shift_y_m, "yaw_error_deg": None, "shift_error_m": None}
        record = TrialRecord(
            trial=trial, object=-1 if label is None else int(label), prediction=int(prediction),
            success=bool(fault is None and label is not None and prediction == label), actions=episode.actions,
            explored=episode.explored, confidence=float(confidence), yaw_deg=yaw,
            final_grid=episode.grid[0].tolist(), truncated=end == "truncated",
            loop_escapes=int(getattr(self.explorer, "loop_escapes", [0])[0]), pose=pose)
        return TrialOutcome(record, end if fault is None else "fault", fault, self.commands,
                            time.monotonic() - started, episode.grid_sequence())
