"""`tandem eval`: paired trials of an explorer and a discriminator, reported like the paper's Table I.

A trial follows the authors' loop exactly: the discriminator judges the grid before each move;
the move is still made (and counted); the episode ends after that move when the confidence
exceeded the threshold, or once `max_actions` moves were made. The prediction is the
discriminator's argmax on the last judged grid. The judging (only where a view changed) and the
end rule are the actor's own (`common.agents.judging.EpisodeJudge`).

Trials are paired: trial t of seed S always starts from the episode seed derived from (S, t), so
every method meets the same objects, poses and noise sequence. Trials are spread over processes
(spawned, as zenoh and torch want) and, within one, over a vectorised env so the discriminator
and explorer run batched.

Pose at termination: when the discriminator is a `PoseEstimator` (ICP, Bayes), each trial's
record has a `pose` entry, the discriminator's estimate of its predicted object's pose from
everything read by the end of the trial (the last move's reading included), with its errors
against the true pose when the prediction is right (`pose_entry`); the summary reports the mean
and median errors over the successful trials. Records of other discriminators have pose None.

Pictured trials (the first `sample_pictures`): their records in the JSON also keep the grid at
termination as text (`common.sim.grid.grid_to_text`) and every flipped sensor reading (`flips`,
`start_readings`), so that `tandem plot terminations` draws them from the files alone.
"""

from __future__ import annotations

import json
import math
import os
import threading
import time
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from multiprocessing import get_context
from pathlib import Path

import numpy as np

from common.config.schema import EpisodeConfig, EvalConfig, ObjectsConfig, WorldConfig
from common.evaluation.all_in_one import ALL_IN_ONE, run_chunk as _run_all_in_one_chunk
from common.evaluation.records import TrialRecord, explorer_trial_seed, flip_entry, json_record, pose_entry, trial_seed
from common.sim.grid import CONTACT, CURRENT, FREE, GRID_SIZE, MOVE_DELTAS, UNEXPLORED, strip_marker
from common.threads import limit_compute_threads


_WORLD, _EPISODE, _EVAL, _OBJECTS = WorldConfig(), EpisodeConfig(), EvalConfig(), ObjectsConfig()


@dataclass
class EvalSpec:
    """One evaluation. Its defaults are common/config/schema.py's, defined there once: `tandem eval`'s
    options and a spec built without them agree (the evaluator and tests build specs directly)."""

    explorer: str
    discriminator: str
    objects: str = _OBJECTS.set
    noise: float = _WORLD.sensor_noise
    # The sensor-error model of the trials (common.sim.sensors); the discriminator is not told it.
    sensor: str = _WORLD.sensor
    trials: int = _EVAL.trials
    seed: int = _EVAL.seed
    explorer_checkpoint: str | None = None
    discriminator_checkpoint: str | None = None
    threshold: float = _EPISODE.confidence_threshold
    max_actions: int = _WORLD.max_actions
    workers: int = _EVAL.workers
    envs_per_worker: int = _EVAL.envs_per_worker
    sample_pictures: int = _EVAL.sample_pictures
    device: str = _EVAL.device
    # ppo only: sample moves from the policy, as in training, instead of its most probable move
    # with the known-contact rule. A young policy's greedy moves often cycle; sampled ones do not.
    stochastic: bool = False
    # ppo, greedy only: where an observation comes back within an episode (a certain cycle for a
    # policy that sees only the grid), draw that move from the policy instead (PPOExplorer).
    escape_loops: bool = True
    # Settings of the discriminator's constructor (bayes: yaws, shifts, mismatch, sensor_noise).
    discriminator_options: dict | None = None
    # Keep the discriminator's probabilities at every judgement of every trial (common.evaluation.calibration).
    keep_judgements: bool = False


def _run_chunk(spec: EvalSpec, trial_ids: list[int], keep_grids: set[int], stop=None) -> list[TrialRecord]:
    """Run some trials in this process with a vectorised env; returns their records.

    `stop` (a threading.Event, optional) ends the loop early: the trials finished by then are returned.
    """
    if spec.explorer == ALL_IN_ONE:  # a loop of its own: no discriminator, a prediction ends the trial
        return _run_all_in_one_chunk(spec, trial_ids, keep_grids, stop)
    limit_compute_threads(1)  # one worker per core
    # torch and PyBullet, imported by the processes that play trials only: the CLI and the
    # evaluator import this module for EvalSpec and the summaries.
    from common.agents.discriminators import PoseEstimator, make_discriminator
    from common.agents.judging import EpisodeJudge
    from common.sim.env import FingerVecEnv
    from common.agents.explorers import make_explorer

    world = WorldConfig(sensor_noise=spec.noise, max_actions=spec.max_actions, sensor=spec.sensor)
    num_envs = max(1, min(spec.envs_per_worker, len(trial_ids)))
    env = FingerVecEnv(num_envs, spec.objects, world)
    discriminator = make_discriminator(
        spec.discriminator, env.object_set, checkpoint=spec.discriminator_checkpoint, world=world, device=spec.device,
        options=spec.discriminator_options,
    )
    # A discriminator that follows readings (bayes) is told of every sensor reading, including the
    # re-readings of known cells that leave the grid as it was, instead of judging grids.
    follows = bool(getattr(discriminator, "follows_readings", False))
    gives_pose = isinstance(discriminator, PoseEstimator)
    explorer = make_explorer(
        spec.explorer,
        num_envs,
        # Each trial's random moves get a stream of their own at its reset (explorer_trial_seed),
        # apart from its episode seed; this shared one is what they replace.
        seed=explorer_trial_seed(spec.seed, trial_ids[0]),
        discriminator=discriminator,
        checkpoint=spec.explorer_checkpoint,
        device=spec.device,
        deterministic=not spec.stochastic,
        escape_loops=spec.escape_loops if spec.explorer == "ppo" else None,
    )
    loop_escapes = getattr(explorer, "loop_escapes", None)
    pending = list(trial_ids)
    slot_trial = [-1] * num_envs
    # Each slot's last judgement, reused until its view changes (a pixel does), exactly as the
    # actor does: most moves cross known free cells. It also holds the end rule.
    judgements = EpisodeJudge(num_envs, env.object_set.num_classes, spec.threshold)
    records: list[TrialRecord] = []
    judged: list[list[np.ndarray]] = [[] for _ in range(num_envs)]

    def start(slot: int) -> None:
        trial = pending.pop(0)
        slot_trial[slot] = trial
        env.reset(slot, seed=trial_seed(spec.seed, trial))
        explorer.reset(slot, seed=explorer_trial_seed(spec.seed, trial))
        judged[slot] = []
        if follows:
            discriminator.start_episode(slot, strip_marker(env.grids[slot]))
        judgements.restart(slot)

    def judge(slots: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        probs = (discriminator.episode_proba(slots) if follows
                 else discriminator.predict_proba(strip_marker(env.grids[slots])))
        if spec.keep_judgements:
            for row, slot in enumerate(slots.tolist()):
                judged[slot].append(probs[row].astype(np.float32))
        return probs.argmax(axis=1), probs.max(axis=1)

    for slot in range(num_envs):
        start(slot)
    while stop is None or not stop.is_set():
        active = np.array([s for s in range(num_envs) if slot_trial[s] >= 0], dtype=np.int64)
        if len(active) == 0:
            break
        grids = env.grids[active]
        judgements.judge(judge, active)
        confidence = judgements.confidence[active]
        prediction = judgements.prediction[active]
        positions = env.positions[active]
        moves = explorer.act(grids, positions, active)
        env.step(moves, active)
        if follows:  # every in-grid move reads its target cell; env.contacts holds the readings
            targets = positions + MOVE_DELTAS[moves]
            read = np.all((targets >= 0) & (targets < GRID_SIZE), axis=1)
            discriminator.observe_readings(active[read], targets[read, 0] * GRID_SIZE + targets[read, 1],
                                           env.contacts[active[read]])
            judgements.restart(active[read])  # a reading changes its belief, even where the grid stays
        judgements.moved(env.view_changed, active)
        confident = judgements.confident(confidence)
        ended = judgements.ended(confident, env.truncated[active])
        for row, slot in enumerate(active.tolist()):
            episode = env.episodes[slot]
            if ended[row]:
                trial = slot_trial[slot]
                pose = None
                if gives_pose:
                    view = slot if follows else strip_marker(env.grids[slot])
                    estimate = discriminator.estimate_pose(view, int(prediction[row]))
                    pose = pose_entry(estimate, episode.pose, int(prediction[row]), env.object_set, world)
                records.append(
                    TrialRecord(
                        trial=trial,
                        object=episode.pose.label,
                        prediction=int(prediction[row]),
                        success=bool(prediction[row] == episode.pose.label),
                        actions=episode.actions,
                        explored=episode.explored,
                        confidence=float(confidence[row]),
                        yaw_deg=episode.pose.yaw_deg,
                        final_grid=episode.grid[0].tolist() if trial in keep_grids else None,
                        judgements=np.stack(judged[slot]) if spec.keep_judgements else None,
                        truncated=bool(not confident[row]),
                        loop_escapes=int(loop_escapes[slot]) if loop_escapes is not None else 0,
                        pose=pose,
                        **(flip_entry(episode) if trial in keep_grids else {}),
                    )
                )
                slot_trial[slot] = -1
                if pending:
                    start(slot)
    env.close()
    return records


def pose_summary(records: list[TrialRecord]) -> dict:
    """Mean and median pose errors at termination over the successful trials that have them:
    `pose_trials`, `yaw_error_deg_mean` / `_median` (modulo each polygon's symmetry) and
    `shift_error_mm_mean` / `_median`. Empty when no trial has one (the discriminator gives no
    pose, or no trial succeeded), so summaries without poses keep their old keys only."""
    errors = [(r.pose["yaw_error_deg"], r.pose["shift_error_m"]) for r in records
              if r.success and r.pose is not None and r.pose.get("yaw_error_deg") is not None]
    if not errors:
        return {}
    yaw = np.array([e[0] for e in errors], dtype=np.float64)
    shift = 1e3 * np.array([e[1] for e in errors], dtype=np.float64)
    return {
        "pose_trials": len(errors),
        "yaw_error_deg_mean": float(yaw.mean()),
        "yaw_error_deg_median": float(np.median(yaw)),
        "shift_error_mm_mean": float(shift.mean()),
        "shift_error_mm_median": float(np.median(shift)),
    }


def pose_line(summary: dict) -> str | None:
    """The report's line on the pose errors, None when the summary has none."""
    if "pose_trials" not in summary:
        return None
    return (f"pose at termination, {summary['pose_trials']} successful trials: yaw error "
            f"{summary['yaw_error_deg_mean']:.2f} deg mean, {summary['yaw_error_deg_median']:.2f} median "
            f"(modulo each polygon's symmetry); shift error {summary['shift_error_mm_mean']:.2f} mm mean, "
            f"{summary['shift_error_mm_median']:.2f} median")


def trial_ears(actions, explored) -> np.ndarray:
    """The effective action rate of each trial, the paper's #explored pixels / #actions per
    episode (a trial that made no move counts as one action)."""
    actions = np.asarray(actions, dtype=np.float64)
    return np.asarray(explored, dtype=np.float64) / np.maximum(actions, 1)


def summarize(records: list[TrialRecord]) -> dict:
    actions = np.array([r.actions for r in records], dtype=np.float64)
    explored = np.array([r.explored for r in records], dtype=np.float64)
    success = np.array([r.success for r in records], dtype=np.float64)
    ear = trial_ears(actions, explored)
    return {
        "trials": len(records),
        "success_rate": float(success.mean()) if len(records) else math.nan,
        "actions_mean": float(actions.mean()) if len(records) else math.nan,
        "actions_std": float(actions.std()) if len(records) else math.nan,
        "explored_mean": float(explored.mean()) if len(records) else math.nan,
        "explored_std": float(explored.std()) if len(records) else math.nan,
        "ear_mean": float(ear.mean()) if len(records) else math.nan,
        "ear_std": float(ear.std()) if len(records) else math.nan,
        "actions_median": float(np.median(actions)) if len(records) else math.nan,
        "truncated": int(sum(r.truncated for r in records)),
        "trials_with_loop_escapes": int(sum(r.loop_escapes > 0 for r in records)),
        **pose_summary(records),
    }


def _exit_with_parent(parent: int, period: float = 1.0) -> None:
    """Worker initializer: end this worker once the process that started it is gone.

    A parent killed by a signal (a SIGTERM from `pkill`, an operator's SIGKILL) cannot shut its
    pool down, and the spawned workers would go on running their trials, orphaned, taking the
    cores from whatever runs next. A daemon thread watches the parent's pid instead."""
    def watch() -> None:
        while os.getppid() == parent:
            time.sleep(period)
        os._exit(1)

    threading.Thread(target=watch, name="exit-with-parent", daemon=True).start()


def evaluate(spec: EvalSpec, progress=None, stop=None) -> dict:
    """Run `spec.trials` paired trials on all cores and return the summary with every record.

    `stop` (a threading.Event) ends a one-worker evaluation early, with the trials finished by then.
    """
    if spec.trials < 1:
        raise ValueError("trials must be at least 1")
    workers = spec.workers or os.cpu_count() or 1
    workers = max(1, min(workers, spec.trials))
    trial_ids = list(range(spec.trials))
    # Interleaved chunks balance long and short trials across workers.
    chunks = [trial_ids[w::workers] for w in range(workers)]
    keep = set(range(min(spec.sample_pictures, spec.trials)))
    started = time.monotonic()
    records: list[TrialRecord] = []
    if workers == 1:
        records = _run_chunk(spec, chunks[0], keep, stop)
    else:
        with ProcessPoolExecutor(max_workers=workers, mp_context=get_context("spawn"),
                                 initializer=_exit_with_parent, initargs=(os.getpid(),)) as pool:
            futures = [pool.submit(_run_chunk, spec, chunk, keep) for chunk in chunks]
            for future in futures:
                records.extend(future.result())
    records.sort(key=lambda r: r.trial)
    summary = summarize(records)
    summary.update(
        {
            "explorer": spec.explorer,
            "discriminator": spec.discriminator,
            "objects": spec.objects,
            "noise": spec.noise,
            "sensor": spec.sensor,
            "seed": spec.seed,
            "threshold": spec.threshold,
            "max_actions": spec.max_actions,
            "stochastic": spec.stochastic,
            "escape_loops": spec.escape_loops,
            "explorer_checkpoint": spec.explorer_checkpoint,
            "discriminator_checkpoint": spec.discriminator_checkpoint,
            "discriminator_options": spec.discriminator_options,
            "seconds": time.monotonic() - started,
            "records": [json_record(r) for r in records],
        }
    )
    summary["_final_grids"] = {r.trial: r for r in records if r.final_grid is not None}
    if spec.keep_judgements:
        summary["_judgements"] = [(r.object, r.judgements) for r in records]
    return summary


def table_row(summary: dict) -> str:
    name = f"{summary['explorer']} + {summary['discriminator']}"
    return (
        f"| {name} | {summary['actions_mean']:.1f} ± {summary['actions_std']:.1f} "
        f"| {summary['explored_mean']:.1f} ± {summary['explored_std']:.1f} "
        f"| {summary['success_rate']:.3f} | {summary['ear_mean']:.3f} |"
    )


TABLE_HEADER = "| method | #actions | #explored pixels | success rate | EAR |\n|---|---|---|---|---|"


# How the pictures show each cell: the finger's marker must stand out from free space and
# contact, which a grey ramp over the encoded values (63 next to 0) did not do.
PICTURE_COLOURS = {UNEXPLORED: ("unexplored", (0.62, 0.62, 0.62)), FREE: ("free", (1.0, 1.0, 1.0)),
                   CONTACT: ("contact", (0.0, 0.0, 0.0)), CURRENT: ("finger", (0.85, 0.1, 0.1))}


def picture_title(summary: dict) -> str:
    """What was evaluated: the pair, its checkpoints (the pair alone does not say which weights), the
    object set, noise and seed."""
    lines = [f"{summary['explorer']} + {summary['discriminator']}: objects {summary.get('objects', '?')}, "
             f"noise {summary['noise']}, seed {summary.get('seed', '?')}"]
    for kind in ("explorer", "discriminator"):
        checkpoint = summary.get(f"{kind}_checkpoint")
        if checkpoint:
            lines.append(f"{kind} checkpoint {checkpoint}")
    return "\n".join(lines)


def pictures_figure(summary: dict):
    """The montage of `save_pictures` as a matplotlib figure; None without sampled grids."""
    grids = summary.get("_final_grids") or {}
    if not grids:
        return None
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import Patch

    colours = np.zeros((256, 3))
    for value, (_, colour) in PICTURE_COLOURS.items():
        colours[value] = colour
    records = [grids[t] for t in sorted(grids)]
    columns = min(4, len(records))
    rows = math.ceil(len(records) / columns)
    # Constrained layout keeps the title, the panel titles and the legend apart.
    figure, axes = plt.subplots(rows, columns, figsize=(3 * columns, 3.2 * rows + 1.2), squeeze=False,
                                layout="constrained")
    for axis in axes.flat[len(records):]:
        axis.axis("off")
    for axis, record in zip(axes.flat, records):
        axis.imshow(colours[np.array(record.final_grid, dtype=np.uint8)], interpolation="nearest")
        axis.set_xticks([])  # a frame without ticks: free cells are white, like the page
        axis.set_yticks([])
        mark = "ok" if record.success else "WRONG"
        axis.set_title(
            f"#{record.trial} obj {record.object} -> {record.prediction} ({mark})\n"
            f"{record.actions} actions, conf {record.confidence:.2f}",
            fontsize=8,
        )
    figure.suptitle(picture_title(summary), fontsize=9)
    figure.legend(handles=[Patch(facecolor=colour, edgecolor="0.3", label=name)
                           for name, colour in PICTURE_COLOURS.values()],
                  loc="outside lower center", ncol=len(PICTURE_COLOURS), fontsize=8, frameon=False)
    return figure


def save_pictures(summary: dict, path: Path) -> Path | None:
    """A montage of the grids at termination for the sampled trials."""
    figure = pictures_figure(summary)
    if figure is None:
        return None
    import matplotlib.pyplot as plt

    path.parent.mkdir(parents=True, exist_ok=True)
    figure.savefig(path, dpi=80)
    plt.close(figure)
    return path


def write_json(summary: dict, path: Path) -> None:
    public = {k: v for k, v in summary.items() if not k.startswith("_")}
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(public, indent=2))
