"""`tandem table`: Table I in Markdown from real `tandem eval --json` files, and its bad input."""

from __future__ import annotations

import json

from common.cli import main as cli_main
from common.cli import table_markdown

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


def test_table_refuses_what_is_not_an_eval_file(tmp_path, capsys):
    assert cli_main(["table", str(tmp_path / "missing.json")]) == 2
    garbage = tmp_path / "garbage.json"
    garbage.write_text("{not json")
    assert cli_main(["table", str(garbage)]) == 2
    other = tmp_path / "other.json"
    other.write_text(json.dumps({"explorer": "edge"}))
    assert cli_main(["table", str(other)]) == 2
    assert "not a `tandem eval --json` file" in capsys.readouterr().err
