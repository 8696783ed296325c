"""`tandem table` (Table I from real `tandem eval --json` files) and `tandem plot`."""

from __future__ import annotations

import json

from common.cli import main as cli_main
from common.cli.tables import table_markdown

BAYES_COARSE = ["--bayes-yaws", "12", "--bayes-shifts", "1", "--bayes-yaw-subsamples", "1",
                "--bayes-shift-subsamples", "1"]


def _eval(tmp_path, name, *extra):
    path = tmp_path / f"{name}.json"
    code = cli_main(["eval", "--trials", "2", "--seed", "1", "--max-actions", "40", "--workers", "1",
                     "--envs-per-worker", "2", "--pictures-count", "0", "--json", str(path), *extra])
    assert code == 0
    return path


def test_table_puts_the_papers_figures_beside_ours(tmp_path, capsys):
    edge = _eval(tmp_path, "edge-icp", "--explorer", "edge", "--discriminator", "icp", "--noise", "0.001")
    bayes = _eval(tmp_path, "ig-bayes", "--explorer", "info-gain", "--discriminator", "bayes", "--noise", "0.005",
                  *BAYES_COARSE)
    random = _eval(tmp_path, "random-icp", "--explorer", "random", "--discriminator", "icp", "--noise", "0.005")
    assert json.loads(bayes.read_text())["discriminator_options"]["yaws"] == 12
    capsys.readouterr()
    assert cli_main(["table", str(edge), str(bayes), str(random)]) == 0
    out = capsys.readouterr().out
    lines = out.splitlines()
    assert lines[0].startswith("| method | noise | trials | #actions")
    edge_row = next(line for line in lines if "`edge` + `icp`" in line)
    assert edge_row.startswith("| Edge-ICP") and "| 0.1% | 2 |" in edge_row
    assert "136.1 ± 339.1 | 72.29 ± 16.78 | 0.94 |" in edge_row  # the paper's row, same noise
    assert "[" not in edge_row.split("|")[1]  # the same method as the paper's: no footnote
    bayes_row = next(line for line in lines if "`info-gain` + `bayes`" in line)
    assert bayes_row.endswith("— | — | — |") and "[1]" in bayes_row
    random_row = next(line for line in lines if "`random` + `icp`" in line)
    assert "1350 ± 667.4" in random_row and "[2]" in random_row  # beside the paper's CNN row, noted
    assert any(line.startswith("[1] not in the paper: the Bayes posterior") for line in lines)
    assert any(line.startswith("[2] the paper's Random-walk used discriminator 'cnn'") for line in lines)


def test_table_of_summaries_marks_stochastic_ppo():
    summary = {"explorer": "ppo", "discriminator": "cnn", "noise": 0.005, "trials": 10, "actions_mean": 50.0,
               "actions_std": 5.0, "explored_mean": 40.0, "explored_std": 4.0, "success_rate": 0.9,
               "ear_mean": 0.8, "stochastic": True}
    text = table_markdown([summary])
    assert "TANDEM (`ppo` + `cnn`) [1]" in text and "64.76 ± 109.3" in text and "--stochastic" in text


def test_table_reads_eval_files_with_and_without_poses(tmp_path, capsys):
    """Files written before records had poses (no `pose`, no pose errors in the summary) still
    make rows, beside files that have them."""
    old = {"explorer": "edge", "discriminator": "icp", "noise": 0.005, "trials": 2, "actions_mean": 80.0,
           "actions_std": 8.0, "explored_mean": 60.0, "explored_std": 6.0, "success_rate": 1.0, "ear_mean": 0.75,
           "records": [{"trial": 0, "object": 1, "prediction": 1, "success": True, "actions": 80, "explored": 60,
                        "confidence": 1.0, "yaw_deg": 10.0}]}
    new = {**old, "pose_trials": 1, "yaw_error_deg_mean": 0.5, "yaw_error_deg_median": 0.5,
           "shift_error_mm_mean": 0.4, "shift_error_mm_median": 0.4,
           "records": [{**old["records"][0], "pose": {"yaw_deg": 10.5, "shift_x_m": 0.0, "shift_y_m": 0.0004,
                                                      "yaw_error_deg": 0.5, "shift_error_m": 0.0004}}]}
    paths = []
    for name, summary in (("old", old), ("new", new)):
        paths.append(tmp_path / f"{name}.json")
        paths[-1].write_text(json.dumps(summary))
    assert cli_main(["table", *map(str, paths)]) == 0
    rows = [line for line in capsys.readouterr().out.splitlines() if "`edge` + `icp`" in line]
    assert len(rows) == 2 and rows[0] == rows[1]


def test_table_refuses_what_is_not_an_eval_file(tmp_path, capsys):
    assert cli_main(["table", str(tmp_path / "missing.json")]) == 2
    garbage = tmp_path / "garbage.json"
    garbage.write_text("{not json")
    assert cli_main(["table", str(garbage)]) == 2
    other = tmp_path / "other.json"
    other.write_text(json.dumps({"explorer": "edge"}))
    assert cli_main(["table", str(other)]) == 2
    assert "not a `tandem eval --json` file" in capsys.readouterr().err


# --------------------------------------------------------------------------------------------
# The paper's figures (issue 8 section 3): `tandem plot` (`tandem sweep noise`: test_evaluate.py)
def _summary_file(tmp_path, name, explorer, discriminator, noise, success, actions, threshold=0.98):
    path = tmp_path / f"{name}.json"
    path.write_text(json.dumps({
        "explorer": explorer, "discriminator": discriminator, "objects": "reference", "noise": noise, "seed": 0,
        "trials": 2, "threshold": threshold, "success_rate": success, "actions_mean": actions, "actions_std": 3.0,
        "explored_mean": actions - 2, "explored_std": 2.0, "ear_mean": 0.95,
        "records": [{"trial": 0, "actions": actions - 1, "explored": actions - 3, "success": True},
                    {"trial": 1, "actions": actions + 1, "explored": actions - 1, "success": success > 0.5}],
    }))
    return path


def test_plot_noise_sweep_writes_a_png_of_each_method(tmp_path, capsys):
    files = [_summary_file(tmp_path, f"{explorer}-{noise}", explorer, "cnn", noise, success, actions)
             for explorer, offset in (("ppo", 0), ("edge", 10))
             for noise, success, actions in ((0.006, 0.96, 50 + offset), (0.025, 0.9, 70 + offset))]
    out = tmp_path / "figs" / "noise.png"
    assert cli_main(["plot", "noise-sweep", *map(str, files), "--out", str(out)]) == 0
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert f"4 evaluations drawn to {out}" in capsys.readouterr().out
    # two files of one method at one noise: which one would the line show?
    assert cli_main(["plot", "noise-sweep", str(files[0]), str(files[0]), "--out", str(out)]) == 2
    assert "TANDEM (ppo + cnn): two evaluations at noise 0.006" in capsys.readouterr().err


def test_plot_threshold_writes_a_png_and_needs_the_threshold(tmp_path, capsys):
    files = [_summary_file(tmp_path, f"t{threshold}", "ppo", "cnn", 0.005, success, actions, threshold)
             for threshold, success, actions in ((0.9, 0.9, 40), (0.98, 0.95, 60))]
    out = tmp_path / "threshold.png"
    assert cli_main(["plot", "threshold", *map(str, files), "--out", str(out)]) == 0
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    old = json.loads(files[0].read_text())
    del old["threshold"]
    files[0].write_text(json.dumps(old))
    assert cli_main(["plot", "threshold", *map(str, files), "--out", str(out)]) == 2
    assert "no threshold" in capsys.readouterr().err
