"""The paper's figures from eval summaries: methods grouped and named, points in noise (or
threshold) order, the shaded bands of the noise figure, the threshold labels."""

from __future__ import annotations

import numpy as np
import pytest

from common.cli.tables import row_name
from common.evaluation.figures import (
    FigureError,
    ear_std,
    group_runs,
    noise_sweep_figure,
    NOISE_SWEEP_FIELDS,
    save_figure,
    threshold_figure,
    THRESHOLD_FIELDS,
)


def summary(explorer, discriminator, noise, success, actions, *, threshold=0.98, discriminator_checkpoint=None,
            records=True):
    """An eval summary as `tandem eval --json` writes it, with four trial records."""
    trials = [(actions - 10, actions - 12), (actions - 5, actions - 6), (actions + 5, actions), (actions + 10, actions)]
    data = {
        "explorer": explorer, "discriminator": discriminator, "objects": "reference", "noise": noise, "seed": 0,
        "trials": 4, "threshold": threshold, "max_actions": 2000, "stochastic": False, "escape_loops": True,
        "explorer_checkpoint": "models/quality/explorer.pt" if explorer == "ppo" else None,
        "discriminator_checkpoint": discriminator_checkpoint, "discriminator_options": None,
        "success_rate": success, "actions_mean": float(actions), "actions_std": 7.9, "explored_mean": actions - 4.5,
        "explored_std": 5.0, "ear_mean": 0.9,
    }
    if records:
        data["records"] = [{"trial": i, "actions": a, "explored": e, "success": True} for i, (a, e) in enumerate(trials)]
    return data


def name(run):
    return row_name(run["explorer"], run["discriminator"], markdown=False)


def test_noise_sweep_groups_by_method_in_order_of_first_appearance():
    runs = [summary("edge", "cnn", 0.01, 0.9, 50), summary("ppo", "cnn", 0.02, 0.95, 60),
            summary("ppo", "cnn", 0.01, 0.96, 55), summary("edge", "cnn", 0.02, 0.8, 70),
            summary("info-gain", "bayes", 0.01, 0.99, 35)]
    groups = group_runs(runs, NOISE_SWEEP_FIELDS, name)
    assert list(groups) == ["Edge-follower (edge + cnn)", "TANDEM (ppo + cnn)", "info-gain + bayes"]
    assert [run["noise"] for run in groups["TANDEM (ppo + cnn)"]] == [0.02, 0.01]


def test_methods_of_one_name_are_told_apart_by_what_differs():
    runs = [summary("ppo", "cnn", 0.01, 0.9, 50, discriminator_checkpoint="a/discriminator.pt"),
            summary("ppo", "cnn", 0.01, 0.8, 50, discriminator_checkpoint="b/discriminator.pt")]
    groups = group_runs(runs, NOISE_SWEEP_FIELDS, name)
    assert list(groups) == ["TANDEM (ppo + cnn), discriminator a", "TANDEM (ppo + cnn), discriminator b"]
    # On the threshold figure checkpoints differ within a method: one group
    assert len(group_runs(runs, THRESHOLD_FIELDS, name)) == 1


def test_noise_sweep_figure_draws_each_method_against_noise_with_its_bands(tmp_path):
    runs = [summary("ppo", "cnn", 0.02, 0.95, 60), summary("ppo", "cnn", 0.006, 0.97, 50),
            summary("edge", "cnn", 0.006, 0.9, 52, records=False), summary("edge", "cnn", 0.02, 0.7, 80, records=False)]
    figure = noise_sweep_figure(runs, name)
    success_axis, actions_axis, ear_axis = figure.axes
    tandem, edge = success_axis.get_lines()
    assert list(tandem.get_xdata()) == pytest.approx([0.6, 2.0])  # percent, in noise order
    assert list(tandem.get_ydata()) == [0.97, 0.95]
    assert [text.get_text() for text in figure.legends[0].get_texts()] == ["TANDEM (ppo + cnn)",
                                                                           "Edge-follower (edge + cnn)"]
    assert len(actions_axis.collections) == 2  # both methods' ±0.1 std bands
    assert len(ear_axis.collections) == 1  # edge's files keep neither records nor ear_std: no band
    band = actions_axis.collections[0].get_paths()[0].vertices[:, 1]
    assert band.min() == pytest.approx(50 - 0.1 * 7.9) and band.max() == pytest.approx(60 + 0.1 * 7.9)
    ear_band = ear_axis.collections[0].get_paths()[0].vertices[:, 1]
    assert ear_band.max() - 0.9 == pytest.approx(0.2 * max(ear_std(runs[0]), ear_std(runs[1])))
    assert "models/quality/explorer.pt" in figure.get_suptitle()  # which weights were drawn
    out = save_figure(figure, tmp_path / "sweep.png")
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_ear_std_comes_from_the_trial_records_else_the_summary():
    run = summary("ppo", "cnn", 0.01, 0.9, 50)
    ears = [e / a for a, e in ((r["actions"], r["explored"]) for r in run["records"])]
    assert ear_std(run) == pytest.approx(np.std(ears))
    assert ear_std({**summary("ppo", "cnn", 0.01, 0.9, 50, records=False), "ear_std": 0.05}) == 0.05
    assert np.isnan(ear_std(summary("ppo", "cnn", 0.01, 0.9, 50, records=False)))


def test_two_files_for_one_point_are_refused():
    runs = [summary("edge", "cnn", 0.01, 0.9, 50), summary("edge", "cnn", 0.01, 0.8, 52)]
    with pytest.raises(FigureError, match="two evaluations at noise 0.01"):
        noise_sweep_figure(runs, name)


def test_threshold_figure_labels_each_point_with_its_threshold():
    runs = [summary("ppo", "cnn", 0.005, 0.95, 65, threshold=0.98, discriminator_checkpoint="t98/d.pt"),
            summary("ppo", "cnn", 0.005, 0.90, 40, threshold=0.9, discriminator_checkpoint="t90/d.pt"),
            summary("ppo", "cnn", 0.005, 0.96, 90, threshold=0.99, discriminator_checkpoint="t99/d.pt")]
    figure = threshold_figure(runs, name)
    (axis,) = figure.axes
    (line,) = axis.get_lines()
    assert list(line.get_xdata()) == [40, 65, 90]  # joined in threshold order
    assert [text.get_text() for text in axis.texts] == ["0.9", "0.98", "0.99"]
    assert list(figure.groups) == ["TANDEM (ppo + cnn)"]


# ---------------------------------------------------------------- terminations

def grid_record(trial, obj, cells, flips, start_readings=10, success=True):
    """A pictured trial's JSON record: an unexplored grid but for `cells` {(row, col): value}."""
    from common.sim.grid import grid_to_text

    grid = np.full((60, 60), 127, dtype=np.uint8)
    for (row, col), value in cells.items():
        grid[row, col] = value
    return {"trial": trial, "object": obj, "prediction": obj if success else obj + 1, "success": success,
            "actions": 30, "explored": 20, "final_grid": grid_to_text(grid), "flips": flips,
            "start_readings": start_readings}


def test_a_flip_stands_while_its_cell_shows_what_it_read():
    from common.evaluation.figures import shared_flips, standing_flips

    # (5, 5) read contact by a flip and still contact; (6, 6) read contact by a flip, then free
    # again; (7, 7) read free by a flip (inside the object) and still free.
    record = grid_record(0, 1, {(5, 5): 255, (6, 6): 0, (7, 7): 0}, [[3, 5, 5, 1], [4, 6, 6, 1], [12, 7, 7, 0]])
    assert standing_flips(record) == [(3, 5, 5, 1), (12, 7, 7, 0)]
    other = grid_record(0, 1, {(5, 5): 255, (7, 7): 255}, [[3, 5, 5, 1], [12, 7, 7, 0]])
    assert shared_flips(record, other) == [(3, 5, 5, 1)]  # (7, 7) was read right again in `other`
    moved = grid_record(0, 1, {(5, 6): 255}, [[3, 5, 6, 1]])
    assert shared_flips(record, moved) == []  # the same draw read at another cell is no shared flip


@pytest.fixture(scope="module")
def paired_evals(tmp_path_factory):
    """Two real short evaluations at 5% noise, the same paired trials: the edge explorer and
    not-go-back, each with its committed discriminator, every trial pictured."""
    from common.evaluation.trials import EvalSpec, evaluate, write_json

    folder = tmp_path_factory.mktemp("terminations")
    paths = []
    for explorer, model in (("edge", "fixed-edge"), ("not-go-back", "fixed-not-go-back")):
        spec = EvalSpec(explorer=explorer, discriminator="cnn", discriminator_checkpoint=f"models/{model}/discriminator.pt",
                        noise=0.05, trials=8, seed=4, max_actions=60, workers=1, envs_per_worker=8, sample_pictures=8)
        path = folder / f"{explorer}.json"
        write_json(evaluate(spec), path)
        paths.append(path)
    return paths


def test_terminations_figure_draws_one_panel_per_object_and_method_and_circles_the_shared_flip(paired_evals):
    import json

    from common.evaluation.figures import shared_flips, terminations_figure

    summaries = [json.loads(path.read_text()) for path in paired_evals]
    figure = terminations_figure(summaries, name)
    objects = sorted({r["object"] for r in summaries[0]["records"]})
    assert [obj for obj, _ in figure.rows] == objects
    assert len(figure.axes) == len(objects) * 2 and len([a for a in figure.axes if a.images]) == len(objects) * 2
    assert figure.methods == ["Edge-follower (edge + cnn)", "Not-go-back (not-go-back + cnn)"]
    by_trial = [{r["trial"]: r for r in s["records"]} for s in summaries]
    for obj, trial in figure.rows:  # the same trial in both columns, of that object
        assert by_trial[0][trial]["object"] == by_trial[1][trial]["object"] == obj
    assert len(figure.flips) == 1  # the first trial with a shared flip
    ((trial, flip),) = figure.flips
    assert trial in dict((t, o) for o, t in figure.rows)
    assert flip in shared_flips(by_trial[0][trial], by_trial[1][trial])
    # The shared flip is circled in red in both pictures of its row, and nowhere else.
    red = [axis for axis in figure.axes for patch in axis.patches if patch.get_edgecolor()[:3] == (0.9, 0.0, 0.0)]
    row = [o for o, t in figure.rows].index(by_trial[0][trial]["object"])
    assert red == [figure.axes[2 * row], figure.axes[2 * row + 1]]
    centre = next(p for p in red[0].patches if p.get_edgecolor()[:3] == (0.9, 0.0, 0.0)).center
    assert centre == (flip[2], flip[1])  # (col, row) on the image
    assert f"trial {trial}" in figure.get_suptitle()


def test_plot_terminations_writes_the_png_and_refuses_unpaired_files(paired_evals, tmp_path, capsys):
    import json

    from common.cli import main as cli_main

    out = tmp_path / "terminations.png"
    assert cli_main(["plot", "terminations", *map(str, paired_evals), "--out", str(out), "--flip-pair", "2,1"]) == 0
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    printed = capsys.readouterr().out
    assert "by 2 methods drawn to" in printed and "circled: trial" in printed
    from common.evaluation.figures import pictured_trials, shared_flips

    first, second = (pictured_trials(json.loads(path.read_text())) for path in paired_evals)
    plain = next(t for t in first if not shared_flips(first[t], second[t]))
    assert cli_main(["plot", "terminations", *map(str, paired_evals), "--flip-trial", str(plain)]) == 2
    err = capsys.readouterr().err
    assert f"in trial {plain}" in err and "share no flipped reading" in err
    assert cli_main(["plot", "terminations", *map(str, paired_evals), "--flip-pair", "1,3"]) == 2
    assert "two different places among the 2 files" in capsys.readouterr().err
    other = json.loads(paired_evals[1].read_text())
    other["seed"] = 5
    unpaired = tmp_path / "seed5.json"
    unpaired.write_text(json.dumps(other))
    assert cli_main(["plot", "terminations", str(paired_evals[0]), str(unpaired)]) == 2
    assert "not paired" in capsys.readouterr().err
