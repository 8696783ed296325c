"""`tandem eval` and `tandem classify`: full episodes of every explorer, the JSON schema, bad input."""

from __future__ import annotations

import json
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from common.nets.checkpoint import CheckpointMeta, save_checkpoint
from common.cli import main as cli_main
from common.evaluation.records import explorer_trial_seed
from common.evaluation.trials import EvalSpec, _run_chunk, evaluate, summarize, trial_seed
from common.nets.networks import build_discriminator, build_explorer
from common.sim.objects import load_object_set

RECORD_KEYS = {"object", "prediction", "success", "actions", "explored"}
SUMMARY_KEYS = {
    "trials", "success_rate", "actions_mean", "actions_std", "explored_mean", "explored_std", "ear_mean", "ear_std",
    "records",
}


@pytest.fixture(scope="module")
def checkpoints(tmp_path_factory):
    """Untrained but real checkpoints of the tiny architecture for the reference set."""
    directory = tmp_path_factory.mktemp("ckpt")
    objects = load_object_set("reference")
    paths = {}
    for kind, module in (("discriminator", build_discriminator("tiny", 10)), ("explorer", build_explorer("tiny"))):
        meta = CheckpointMeta(kind=kind, arch="tiny", object_set="reference",
                              object_fingerprint=objects.fingerprint(), num_classes=10, version=1, steps=0)
        paths[kind] = save_checkpoint(directory / f"{kind}.pt", module, meta)
    return paths


def test_eval_defaults_are_the_config_s():
    """EvalSpec, `tandem eval` and `tandem sweep noise` take their defaults from common/config/schema.py,
    where each is defined once: a spec built in code and one from the command line agree."""
    import dataclasses

    from common.cli.parser import build_parser
    from common.evaluation.options import eval_spec
    from common.config.schema import EpisodeConfig, EvalConfig, ObjectsConfig, WorldConfig

    world, episode, evaluation = WorldConfig(), EpisodeConfig(), EvalConfig()
    spec = EvalSpec("edge", "icp")
    assert spec.objects == ObjectsConfig().set
    assert (spec.noise, spec.max_actions) == (world.sensor_noise, world.max_actions)
    assert spec.threshold == episode.confidence_threshold
    for name in ("trials", "seed", "workers", "envs_per_worker", "sample_pictures", "device"):
        assert getattr(spec, name) == getattr(evaluation, name), name
    args = build_parser().parse_args(["eval"])
    assert (args.explorer, args.discriminator) == ("edge", "icp")
    assert eval_spec(args, args.noise) == spec
    sweep = build_parser().parse_args(["sweep", "noise"])
    assert eval_spec(sweep, 0.02) == dataclasses.replace(spec, noise=0.02)
    assert sweep.noises == ",".join(f"{noise:g}" for noise in evaluation.sweep_noises)


@pytest.mark.parametrize("explorer", ["random", "not-go-back", "info-gain", "edge", "ppo"])
def test_a_full_episode_for_each_explorer(explorer, checkpoints):
    spec = EvalSpec(
        explorer=explorer, discriminator="icp", trials=2, seed=3, max_actions=150, envs_per_worker=2,
        explorer_checkpoint=str(checkpoints["explorer"]) if explorer == "ppo" else None,
    )
    records = _run_chunk(spec, [0, 1], keep_grids=set())
    assert sorted(r.trial for r in records) == [0, 1]
    for record in records:
        assert 1 <= record.actions <= 150
        assert 0 <= record.explored <= record.actions
        assert 0 <= record.prediction < 10 and 0 <= record.object < 10
        # An episode ends by confidence or at the action limit, never otherwise.
        assert record.confidence > 0.98 or record.actions == 150
        assert record.truncated == (record.confidence <= 0.98)
        if explorer != "ppo":
            assert record.loop_escapes == 0


def test_greedy_ppo_escapes_its_cycles_and_says_so(checkpoints):
    """An untrained greedy policy cycles; with the escape it draws moves there, and the records
    and summary say how often each happened."""
    common = dict(explorer="ppo", discriminator="icp", trials=2, seed=3, max_actions=150, envs_per_worker=2,
                  explorer_checkpoint=str(checkpoints["explorer"]))
    plain = _run_chunk(EvalSpec(**common, escape_loops=False), [0, 1], keep_grids=set())
    escaping = _run_chunk(EvalSpec(**common), [0, 1], keep_grids=set())
    assert all(r.loop_escapes == 0 for r in plain)
    assert sum(r.loop_escapes for r in escaping) > 0
    assert max(r.explored for r in escaping) > max(r.explored for r in plain)
    summary = summarize(escaping)
    assert summary["trials_with_loop_escapes"] == sum(r.loop_escapes > 0 for r in escaping)
    assert summary["truncated"] == sum(r.truncated for r in escaping)
    assert summary["actions_median"] == float(np.median([r.actions for r in escaping]))


def test_trials_are_paired_across_methods():
    """Equal seeds give every method the same objects and poses."""
    a = _run_chunk(EvalSpec("random", "icp", trials=3, seed=5, max_actions=20), [0, 1, 2], set())
    b = _run_chunk(EvalSpec("edge", "icp", trials=3, seed=5, max_actions=20), [0, 1, 2], set())
    assert [(r.object, r.yaw_deg) for r in sorted(a, key=lambda r: r.trial)] == [
        (r.object, r.yaw_deg) for r in sorted(b, key=lambda r: r.trial)
    ]
    assert trial_seed(5, 0) != trial_seed(5, 1) and trial_seed(5, 0) != trial_seed(6, 0)


@pytest.mark.parametrize("explorer", ["random", "not-go-back"])
def test_a_trials_random_walk_is_its_own_whatever_runs_beside_it(explorer):
    """Each trial draws its random moves from a stream of its own (explorer_trial_seed): the same
    walk alone or batched beside others, so that two discriminators driven by a random explorer
    meet the same walks. On one shared stream they did not: a trial got whatever draws the
    trials beside it left, and those depend on when each ends, which is the discriminator's doing."""
    trials = list(range(6))
    spec = dict(explorer=explorer, discriminator="icp", trials=len(trials), seed=11, max_actions=60)
    batched = {r.trial: r for r in _run_chunk(EvalSpec(**spec, envs_per_worker=3), trials, set(trials))}
    for trial in trials:
        [alone] = _run_chunk(EvalSpec(**spec, envs_per_worker=1), [trial], {trial})
        mine = batched[trial]
        assert (alone.actions, alone.explored, alone.prediction) == (mine.actions, mine.explored, mine.prediction)
        assert np.array_equal(np.asarray(alone.final_grid), np.asarray(mine.final_grid)), trial
    assert explorer_trial_seed(11, 0) not in (trial_seed(11, 0), explorer_trial_seed(11, 1), explorer_trial_seed(12, 0))


def test_a_sensor_model_changes_the_readings_and_nothing_else_of_a_trial():
    """--sensor pairs trials as every method does (the same objects and poses), and a noisier
    sensor flips the walk's readings wherever the nominal one does and more."""
    nominal = _run_chunk(EvalSpec("edge", "icp", trials=4, seed=5, max_actions=20), [0, 1, 2, 3], {0, 1, 2, 3})
    noisy = _run_chunk(EvalSpec("edge", "icp", trials=4, seed=5, max_actions=20, sensor="flips-2pct"),
                       [0, 1, 2, 3], {0, 1, 2, 3})
    for a, b in zip(sorted(nominal, key=lambda r: r.trial), sorted(noisy, key=lambda r: r.trial)):
        assert (a.object, a.yaw_deg) == (b.object, b.yaw_deg)
        walk_a = {tuple(f[:3]) for f in a.flips if f[0] < a.start_readings}
        walk_b = {tuple(f[:3]) for f in b.flips if f[0] < b.start_readings}
        if a.start_readings == b.start_readings:  # the same walk (a flip may end one walk early)
            assert walk_a <= walk_b
    assert sum(len(r.flips) for r in noisy) >= sum(len(r.flips) for r in nominal)
    summary = evaluate(EvalSpec("edge", "icp", trials=2, seed=5, max_actions=20, workers=1, sensor="combined"))
    assert summary["sensor"] == "combined"


def test_eval_refuses_an_unknown_sensor(capsys):
    with pytest.raises(SystemExit):
        cli_main(["eval", "--sensor", "sticky"])
    assert "invalid choice: 'sticky'" in capsys.readouterr().err


def test_eval_json_schema(tmp_path, capsys):
    out = tmp_path / "eval.json"
    code = cli_main([
        "eval", "--explorer", "edge", "--discriminator", "icp", "--objects", "reference", "--noise", "0.001",
        "--trials", "4", "--seed", "1", "--json", str(out), "--workers", "2", "--max-actions", "300",
    ])
    assert code == 0
    printed = capsys.readouterr().out
    assert "| edge + icp |" in printed and "±" in printed
    data = json.loads(out.read_text())
    assert SUMMARY_KEYS <= set(data)
    assert data["trials"] == 4 and len(data["records"]) == 4
    for record in data["records"]:
        assert RECORD_KEYS <= set(record)
        assert isinstance(record["success"], bool)
        assert isinstance(record["actions"], int) and isinstance(record["explored"], int)
    assert data["success_rate"] == pytest.approx(np.mean([r["success"] for r in data["records"]]))
    assert data["actions_mean"] == pytest.approx(np.mean([r["actions"] for r in data["records"]]))
    assert data["ear_mean"] == pytest.approx(np.mean([r["explored"] / r["actions"] for r in data["records"]]))
    # ICP gives a pose: every record says it, and the summary sums up the successful ones.
    assert all("pose" in r for r in data["records"])
    posed = [r for r in data["records"] if r["success"] and r["pose"] is not None]
    assert ("pose_trials" in data) == bool(posed)
    if posed:
        assert data["pose_trials"] == len(posed)
        assert data["yaw_error_deg_mean"] == pytest.approx(np.mean([r["pose"]["yaw_error_deg"] for r in posed]))
        assert data["shift_error_mm_median"] == pytest.approx(
            1e3 * np.median([r["pose"]["shift_error_m"] for r in posed]))
        assert "pose at termination" in printed
    assert data["ear_std"] == pytest.approx(np.std([r["explored"] / r["actions"] for r in data["records"]]))
    assert out.with_suffix(".png").stat().st_size > 1000  # pictures of grids at termination


def test_eval_rejects_unknown_names_and_missing_checkpoints(capsys):
    assert cli_main(["eval", "--explorer", "teleport", "--trials", "1"]) == 2
    assert "unknown explorer" in capsys.readouterr().err
    assert cli_main(["eval", "--explorer", "ppo", "--trials", "1"]) == 2
    assert "--explorer-checkpoint" in capsys.readouterr().err
    assert cli_main(["eval", "--discriminator", "cnn", "--trials", "1"]) == 2
    assert cli_main(["eval", "--explorer", "edge", "--stochastic", "--trials", "1"]) == 2
    assert "--stochastic applies to --explorer ppo" in capsys.readouterr().err


def test_stochastic_evaluation_samples_the_policy(checkpoints):
    """--stochastic: paired trials of the same policy, sampled instead of greedy. An untrained
    policy is near uniform, so sampled trials wander (explore more) where greedy ones follow the
    same preferred move into the known-contact rule."""
    common = dict(explorer="ppo", discriminator="icp", trials=4, seed=5, max_actions=120, envs_per_worker=4,
                  explorer_checkpoint=str(checkpoints["explorer"]))
    greedy = _run_chunk(EvalSpec(**common), [0, 1, 2, 3], keep_grids=set())
    sampled = _run_chunk(EvalSpec(**common, stochastic=True), [0, 1, 2, 3], keep_grids=set())
    assert sorted(r.object for r in greedy) == sorted(r.object for r in sampled)  # the same trials
    assert [r.explored for r in greedy] != [r.explored for r in sampled]


def _classify(*args):
    return subprocess.run([sys.executable, "-m", "common.cli", "classify", *map(str, args)],
                          capture_output=True, text=True, timeout=120)


def _classify_here(capsys, *args) -> tuple[int, str, str]:
    """`tandem classify` in this process: (exit status, stdout, stderr) of the same `main` the
    command runs (`python -m common.cli` exits with what it returns), without the 2-3 s a new
    interpreter spends importing torch. The first test below runs the command as a process."""
    from common.cli import main

    capsys.readouterr()
    try:
        code = main(["classify", *map(str, args)])
    except SystemExit as exit_:  # argparse's own errors
        code = exit_.code if isinstance(exit_.code, int) else 1
    out, err = capsys.readouterr()
    return code, out, err


def test_classify_prints_one_line_per_grid_and_json(tmp_path, checkpoints, capsys):
    grids = np.full((3, 1, 60, 60), 127, dtype=np.uint8)
    grids[:, 0, 10, 10] = 63  # the marker is accepted and removed
    grids[1, 0, 20:25, 30] = 255
    path = tmp_path / "grids.npy"
    np.save(path, grids)
    result = _classify("--checkpoint", checkpoints["discriminator"], path)
    assert result.returncode == 0, result.stderr
    lines = result.stdout.strip().splitlines()
    assert len(lines) == 3 and all("class" in line and "confidence" in line for line in lines)
    result = _classify("--checkpoint", checkpoints["discriminator"], path, "--json")
    data = json.loads(result.stdout)
    assert len(data["predictions"]) == 3 and len(data["confidences"]) == 3
    assert all(0 <= c <= 1 for c in data["confidences"])
    # (60, 60) is one grid, (N, 60, 60) a batch without the channel axis, of any integer type
    # holding the encoding's values.
    for array, count in ((np.full((60, 60), 127, dtype=np.uint8), 1), (np.full((1, 60, 60), 127, dtype=np.uint8), 1),
                         (np.full((3, 60, 60), 127, dtype=np.int64), 3), (grids.astype(np.int32), 3)):
        np.save(path, array)
        code, out, err = _classify_here(capsys, "--checkpoint", checkpoints["discriminator"], path, "--json")
        assert code == 0, err
        assert len(json.loads(out)["predictions"]) == count


@pytest.mark.parametrize(
    "array, message",
    [
        (np.full((60, 61), 127, dtype=np.uint8), "shape (60, 60), (N, 60, 60) or (N, 1, 60, 60); got (60, 61)"),
        (np.full((2, 2, 60, 60), 127, dtype=np.uint8), "got (2, 2, 60, 60)"),
        (np.full((60, 60), 127, dtype=np.float32), "integers (uint8 or another integer type), got float32"),
        (np.full((60, 60), 5, dtype=np.uint8), "found 5 (3600 cells, the first in grid 0 at row 0, column 0)"),
        # Out of range for uint8: refused as it is, not wrapped around to a valid value.
        (np.pad(np.full((1, 60, 59), 127, dtype=np.int64), ((0, 0), (0, 0), (0, 1)), constant_values=383),
         "found 383 (60 cells, the first in grid 0 at row 0, column 59)"),
        (np.full((60, 60), -129, dtype=np.int16), "found -129"),
    ],
)
def test_classify_rejects_bad_arrays(tmp_path, checkpoints, capsys, array, message):
    path = tmp_path / "bad.npy"
    np.save(path, array)
    code, _, err = _classify_here(capsys, "--checkpoint", checkpoints["discriminator"], path)
    assert code != 0
    assert message in err and "Traceback" not in err


def test_classify_rejects_non_npy_missing_file_and_wrong_checkpoint(tmp_path, checkpoints, capsys):
    text = tmp_path / "grids.npy"
    text.write_text("not an array")
    code, _, err = _classify_here(capsys, "--checkpoint", checkpoints["discriminator"], text)
    # np.load itself would call it pickled data: say what it is and what is read instead.
    assert code == 2 and "is a text file, not a .npy array" in err
    assert "numpy.save" in err and "pickle" not in err
    archive = tmp_path / "grids.npz"
    np.savez(archive, a=np.full((60, 60), 127, dtype=np.uint8))
    code, _, err = _classify_here(capsys, "--checkpoint", checkpoints["discriminator"], archive)
    assert code == 2 and "is a zip archive (an .npz" in err
    code, _, err = _classify_here(capsys, "--checkpoint", checkpoints["discriminator"], tmp_path / "missing.npy")
    assert code != 0 and "no such file" in err
    np.save(text, np.full((60, 60), 127, dtype=np.uint8))
    # an explorer is no discriminator; as a process too, so that its exit status is seen
    result = _classify("--checkpoint", checkpoints["explorer"], text)
    assert result.returncode != 0 and "kind" in result.stderr and "Traceback" not in result.stderr


def test_evaluate_summary_is_consistent():
    summary = evaluate(EvalSpec("not-go-back", "icp", trials=3, seed=2, max_actions=50, workers=1))
    assert summary["trials"] == 3
    assert all(r["actions"] == 50 or r["success"] in (True, False) for r in summary["records"])


def test_export_copies_weights_and_metadata_without_optimiser_state(tmp_path, checkpoints):
    from common.nets.checkpoint import load_checkpoint

    source = checkpoints["explorer"].parent
    assert cli_main(["export", str(source), str(tmp_path / "model")]) == 0
    for kind in ("explorer", "discriminator"):
        _, meta, extras = load_checkpoint(tmp_path / "model" / f"{kind}.pt")
        assert meta.kind == kind and meta.object_set == "reference"
        assert "optimizer" not in extras
        assert json.loads((tmp_path / "model" / f"{kind}.json").read_text())["kind"] == kind
    assert cli_main(["export", str(tmp_path / "nothing"), str(tmp_path / "m2")]) == 2


def test_the_pictures_say_what_was_evaluated_and_what_the_colours_mean(tmp_path):
    from common.evaluation.trials import TrialRecord, pictures_figure, save_pictures
    from common.sim.grid import CONTACT, CURRENT, FREE, UNEXPLORED

    grid = np.full((60, 60), UNEXPLORED, dtype=np.uint8)
    grid[:20, :20] = FREE
    grid[20, 10:30] = CONTACT
    grid[19, 15] = CURRENT
    records = {t: TrialRecord(trial=t, object=t, prediction=t, success=True, actions=40, explored=30,
                              confidence=0.99, yaw_deg=0.0, final_grid=grid.tolist()) for t in range(6)}
    summary = {"explorer": "ppo", "discriminator": "cnn", "objects": "reference", "noise": 0.005, "seed": 0,
               "explorer_checkpoint": "models/quality/explorer.pt",
               "discriminator_checkpoint": "models/quality/discriminator.pt", "_final_grids": records}
    figure = pictures_figure(summary)
    figure.canvas.draw()
    title = figure.get_suptitle()
    assert "models/quality/explorer.pt" in title and "models/quality/discriminator.pt" in title
    assert [text.get_text() for text in figure.legends[0].get_texts()] == ["unexplored", "free", "contact", "finger"]
    renderer = figure.canvas.get_renderer()
    title_box = figure._suptitle.get_window_extent(renderer)
    first_row = [axis.title.get_window_extent(renderer) for axis in figure.axes[:4]]
    assert all(title_box.y0 >= box.y1 for box in first_row)  # the title sits above the panels' titles
    legend_box = figure.legends[0].get_window_extent(renderer)
    assert all(legend_box.y1 <= axis.get_window_extent(renderer).y0 for axis in figure.axes)  # and the legend below
    assert save_pictures(summary, tmp_path / "eval.png").stat().st_size > 1000


# ---------------------------------------------------------------- pose at termination


def test_records_carry_the_pose_of_a_discriminator_that_gives_one():
    """Edge + ICP: each record has ICP's estimate of its prediction's pose, with errors against
    the true pose where the prediction is right; a match within 2.5 mm pins the pose closely."""
    # Fewer envs than trials: a slot ends a trial and starts the next one.
    spec = EvalSpec("edge", "icp", noise=0.001, trials=3, seed=1, max_actions=300, envs_per_worker=2)
    records = _run_chunk(spec, [0, 1, 2], keep_grids=set())
    assert all(r.pose is not None for r in records)
    for record in records:
        pose = record.pose
        assert 0.0 <= pose["yaw_deg"] < 360.0 and abs(pose["shift_x_m"]) < 0.03 and abs(pose["shift_y_m"]) < 0.03
        if record.success:
            assert 0.0 <= pose["yaw_error_deg"] <= 180.0 and pose["shift_error_m"] >= 0.0
        else:
            assert pose["yaw_error_deg"] is None and pose["shift_error_m"] is None
    successes = [r for r in records if r.success]
    assert successes, "edge + icp at 0.1% noise names these objects"
    assert min(r.pose["yaw_error_deg"] for r in successes) < 5.0
    assert min(r.pose["shift_error_m"] for r in successes) < 0.003
    summary = summarize(records)
    assert summary["pose_trials"] == len(successes)


def test_pose_entry_by_hand():
    """A square (symmetry order 4) estimated a quarter turn off and 3 mm away in x: yaw error 0,
    shift error 3 mm; the same estimate for a wrong prediction has no errors."""
    from common.config.schema import WorldConfig
    from common.evaluation.trials import pose_entry
    from common.sim.env import Pose
    from common.sim.objects import ObjectSet
    from common.sim.pose import PoseEstimate

    world = WorldConfig()
    square = np.array([[-0.03, -0.03], [0.03, -0.03], [0.03, 0.03], [-0.03, 0.03]])  # centroid at the origin
    triangle = np.array([[0.0, 0.0], [0.05, 0.0], [0.0, 0.04]])
    objects = ObjectSet("hand", (square, triangle))
    assert objects.symmetry_orders == (4, 1)
    true = Pose(0, world.object_center[0] + 0.001, world.object_center[1] - 0.002, 20.0)
    estimate = PoseEstimate(110.0, 0.004, -0.002)
    entry = pose_entry(estimate, true, 0, objects, world)
    assert entry["yaw_deg"] == 110.0 and entry["shift_x_m"] == 0.004 and entry["shift_y_m"] == -0.002
    assert entry["yaw_error_deg"] == pytest.approx(0.0) and entry["shift_error_m"] == pytest.approx(0.003)
    wrong = pose_entry(estimate, true, 1, objects, world)
    assert wrong["yaw_error_deg"] is None and wrong["shift_error_m"] is None and wrong["yaw_deg"] == 110.0
    assert pose_entry(None, true, 0, objects, world) is None
    triangle_true = Pose(1, world.object_center[0], world.object_center[1], 350.0)
    assert pose_entry(PoseEstimate(15.0, 0.0, 0.0), triangle_true, 1, objects, world)["yaw_error_deg"] == pytest.approx(25.0)


def test_pose_summary_by_hand():
    """Means and medians over the successful trials with errors only; none without poses."""
    from common.evaluation.trials import TrialRecord, pose_line

    def record(trial, success, yaw_error=None, shift_error=None, posed=True):
        pose = {"yaw_deg": 0.0, "shift_x_m": 0.0, "shift_y_m": 0.0, "yaw_error_deg": yaw_error,
                "shift_error_m": shift_error} if posed else None
        return TrialRecord(trial=trial, object=0, prediction=0 if success else 1, success=success, actions=10,
                           explored=5, confidence=0.99, yaw_deg=0.0, pose=pose)

    records = [record(0, True, 1.0, 0.001), record(1, True, 3.0, 0.002), record(2, True, 8.0, 0.006),
               record(3, False), record(4, True, posed=False)]
    summary = summarize(records)
    assert summary["pose_trials"] == 3
    assert summary["yaw_error_deg_mean"] == pytest.approx(4.0) and summary["yaw_error_deg_median"] == 3.0
    assert summary["shift_error_mm_mean"] == pytest.approx(3.0) and summary["shift_error_mm_median"] == pytest.approx(2.0)
    assert "3 successful trials" in pose_line(summary) and "4.00 deg mean" in pose_line(summary)
    plain = summarize([record(0, True, posed=False), record(1, False, posed=False)])
    assert not any(key.startswith(("pose", "yaw_error", "shift_error")) for key in plain)
    assert pose_line(plain) is None


def test_pictured_trials_keep_their_grid_and_flipped_readings_in_the_json(tmp_path):
    """A real short eval at 5% noise: each pictured trial's JSON record has its grid at termination
    as text and its flipped readings; every listed flip read the opposite of the cell's truth (the
    same trial replayed by seed), and its cell still shows the reading unless a later reading
    there was right. Trials past --pictures-count carry neither."""
    from common.config.schema import WorldConfig
    from common.sim.env import FingerVecEnv
    from common.sim.grid import CONTACT, grid_from_text

    out = tmp_path / "eval.json"
    assert cli_main(["eval", "--explorer", "edge", "--discriminator", "cnn", "--discriminator-checkpoint",
                     "models/fixed-edge/discriminator.pt", "--noise", "0.05", "--trials", "8", "--seed", "2",
                     "--max-actions", "80", "--workers", "1", "--pictures-count", "6", "--json", str(out)]) == 0
    records = json.loads(out.read_text())["records"]
    pictured = [r for r in records if "final_grid" in r]
    assert [r["trial"] for r in pictured] == list(range(6))
    assert all("flips" not in r for r in records if r["trial"] >= 6)
    assert sum(len(r["flips"]) for r in pictured) > 0
    env = FingerVecEnv(1, "reference", WorldConfig(sensor_noise=0.05, max_actions=80))
    for record in pictured:
        env.reset(0, seed=trial_seed(2, record["trial"]))
        episode = env.episodes[0]
        assert episode.pose.label == record["object"]
        grid = grid_from_text(record["final_grid"])
        assert (grid != 127).sum() >= record["explored"]  # the walk's cells and the explored ones
        readings = [flip[0] for flip in record["flips"]]
        assert readings == sorted(set(readings))
        for reading, row, col, contact in record["flips"]:
            assert episode.true_contact(row, col) != bool(contact)
        # The start walk is the env's: its flips are the ones this replay reads, before any move.
        assert [f for f in record["flips"] if f[0] < record["start_readings"]] == [
            [k, r, c, int(v)] for k, r, c, v in episode.flipped]
        assert episode.start_readings == record["start_readings"]
        # A cell whose grid value is wrong was last read by a flip.
        for row, col in np.argwhere(grid != 127):
            if (grid[row, col] == CONTACT) != episode.true_contact(int(row), int(col)):
                assert any((r, c) == (row, col) for _, r, c, _ in record["flips"])
    env.close()


def test_grids_as_text_round_trip_and_are_short():
    from common.sim.grid import CONTACT, CURRENT, FREE, GridFormatError, grid_from_text, grid_to_text

    grid = np.full((60, 60), 127, dtype=np.uint8)
    grid[10, 3:7] = FREE
    grid[10, 7] = CONTACT
    grid[11, 5] = CURRENT
    text = grid_to_text(grid[None])
    assert text[10] == "3-4.#52-" and text[11] == "5-@54-" and text[0] == "60-"
    assert np.array_equal(grid_from_text(text), grid)
    with pytest.raises(GridFormatError, match="codes 59 cells"):
        grid_from_text(["59-"] + text[1:])
    with pytest.raises(GridFormatError, match="'x'"):
        grid_from_text(["60x"] + text[1:])


def _children(pid: int) -> list[int]:
    """Live processes whose parent is `pid` (from /proc)."""
    found = []
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            try:
                stat = (entry / "stat").read_text()
            except OSError:
                continue
            if int(stat.rsplit(")", 1)[1].split()[1]) == pid:
                found.append(int(entry.name))
    return found


def _alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except OSError:
        return False
    return state != "Z"


def test_workers_end_when_a_killed_eval_leaves_them_orphaned():
    """A killed `tandem eval` cannot shut its pool down: its workers must notice and stop,
    not go on taking the cores (they did, for minutes, before they watched their parent)."""
    parent = subprocess.Popen(
        [sys.executable, "-m", "common.cli", "eval", "--explorer", "random", "--discriminator", "bayes",
         "--trials", "400", "--workers", "2", "--seed", "4"],
        stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
    )
    try:
        deadline = time.monotonic() + 120
        workers: list[int] = []
        while len(workers) < 2 and time.monotonic() < deadline:
            time.sleep(0.5)
            workers = [pid for pid in _children(parent.pid)
                       if "multiprocessing-fork" in Path(f"/proc/{pid}/cmdline").read_bytes().decode(errors="replace")]
        assert len(workers) >= 2, "the evaluation never started its workers"
        time.sleep(2.0)  # into their trials
    finally:
        parent.kill()
        parent.wait()
    deadline = time.monotonic() + 20
    while any(_alive(pid) for pid in workers) and time.monotonic() < deadline:
        time.sleep(0.5)
    assert not any(_alive(pid) for pid in workers), "orphaned workers are still running"
