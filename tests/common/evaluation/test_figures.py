"""The paper's figures from eval summaries: methods grouped and named, points in noise (or
threshold) order, the shaded bands of the noise figure, the threshold labels."""

from __future__ import annotations

import numpy as np
import pytest

from common.cli import row_name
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
