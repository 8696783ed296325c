"""`tandem table` (Table I from real `tandem eval --json` files), and what every command does with bad
input, pipes and --help."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from common.cli import main as cli_main
from common.cli import table_markdown
from tests.zenoh_fixtures import REPO_ROOT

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
# The paper's figures (issue 8 section 3): `tandem plot` and `tandem sweep noise`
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


def test_sweep_noise_writes_one_eval_file_per_noise(tmp_path, capsys):
    out_dir = tmp_path / "sweep"
    assert cli_main(["sweep", "noise", "--explorer", "edge", "--discriminator", "icp", "--noises", "0.01,0.02",
                     "--trials", "4", "--seed", "1", "--max-actions", "60", "--workers", "1",
                     "--envs-per-worker", "4", "--pictures-count", "0", "--out-dir", str(out_dir)]) == 0
    files = sorted(out_dir.glob("*.json"))
    assert [path.name for path in files] == ["edge-icp-noise0.01.json", "edge-icp-noise0.02.json"]
    for path, noise in zip(files, (0.01, 0.02)):
        data = json.loads(path.read_text())
        assert data["noise"] == noise and data["trials"] == 4 and len(data["records"]) == 4
        assert (data["explorer"], data["discriminator"], data["seed"], data["max_actions"]) == ("edge", "icp", 1, 60)
    printed = capsys.readouterr().out
    assert "| Edge-ICP (`edge` + `icp`) | 1% | 4 |" in printed and "| 2% | 4 |" in printed
    assert f"tandem plot noise-sweep {out_dir}/*.json" in printed
    assert cli_main(["plot", "noise-sweep", *map(str, files), "--out", str(tmp_path / "sweep.png")]) == 0


def test_sweep_and_eval_share_their_options_and_defaults():
    from common.cli import build_parser
    from common.config import EpisodeConfig, EvalConfig, WorldConfig

    parser = build_parser()
    sweep = parser.parse_args(["sweep", "noise"])
    evaluation = parser.parse_args(["eval"])
    assert sweep.noises == ",".join(f"{noise:g}" for noise in EvalConfig().sweep_noises) == "0.006,0.01,0.013,0.016,0.02,0.025"
    assert evaluation.noise == WorldConfig().sensor_noise
    shared = set(vars(evaluation)) - {"noise", "json", "pictures", "handler", "command"}
    assert shared <= set(vars(sweep)) and {name: getattr(sweep, name) for name in shared} == {
        name: getattr(evaluation, name) for name in shared}
    assert (evaluation.trials, evaluation.threshold, evaluation.max_actions) == (
        EvalConfig().trials, EpisodeConfig().confidence_threshold, WorldConfig().max_actions)
    for bad, message in (("0.01,abc", "comma-separated list"), ("0.01,0.01", "twice"), ("0.01,2", "[0, 1]")):
        with pytest.raises(Exception, match=message.replace("[", r"\[").replace("]", r"\]")):
            from common.cli import _parse_noises
            _parse_noises(bad)


# --------------------------------------------------------------------------------------------
# What a new user meets (issue 9): one-line errors, pipes, help texts, short floats, imports


@pytest.mark.parametrize("args, message", [
    (["--preset", "nope"], "unknown preset 'nope'"),
    (["--set", "world.bad=1"], "unknown config field 'world.bad'"),
    (["--set", "world.step=abc"], "world.step: expected a number, got 'abc'"),
    (["--config", "/nonexistent/tandem.toml"], "cannot read config /nonexistent/tandem.toml"),
])
def test_config_errors_are_one_line_and_status_2(args, message, capsys):
    assert cli_main(["config", *args]) == 2
    captured = capsys.readouterr()
    assert captured.out == ""
    assert captured.err.startswith(f"tandem config: error: {message}") and captured.err.count("\n") == 1


def test_service_config_errors_are_one_line_too(capsys):
    assert cli_main(["metrics", "--preset", "nope", "--once", "--seconds", "0"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("tandem metrics: error: unknown preset 'nope'") and err.count("\n") == 1


def test_a_reader_that_stops_early_is_no_error():
    """`tandem config | head`: the reader closes the pipe before tandem writes; no BrokenPipeError."""
    process = subprocess.Popen([sys.executable, "-m", "common.cli", "config", "--preset", "smoke"], cwd=REPO_ROOT,
                               stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    process.stdout.close()  # long before the interpreter has started and written anything
    err = process.stderr.read()
    assert process.wait(120) == 1  # the status Python's own recipe gives a broken pipe
    assert err == ""


def test_no_router_says_what_to_do(capsys, caplog):
    from tests.zenoh_fixtures import free_port

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    assert cli_main(["metrics", "--connect", endpoint, "--once", "--seconds", "0"]) == 1
    err = capsys.readouterr().err
    assert f"tandem metrics: error: cannot reach the router at {endpoint}" in err
    assert "`tandem router`" in err and "--connect" in err
    assert ".rs:" not in err and ".rs:" not in caplog.text  # zenoh's Rust source location, nor in the warning
    assert "retrying" in caplog.text


@pytest.fixture(scope="module")
def discriminator_checkpoint(tmp_path_factory):
    """An untrained but real discriminator checkpoint of the tiny architecture."""
    from common.nets.checkpoint import CheckpointMeta, save_checkpoint
    from common.nets.networks import build_discriminator
    from common.sim.objects import load_object_set

    objects = load_object_set("reference")
    meta = CheckpointMeta(kind="discriminator", arch="tiny", object_set="reference",
                          object_fingerprint=objects.fingerprint(), num_classes=10, version=1, steps=0)
    return save_checkpoint(tmp_path_factory.mktemp("ckpt") / "discriminator.pt", build_discriminator("tiny", 10), meta)


def test_eval_with_the_wrong_kind_of_checkpoint_says_so_in_one_line(discriminator_checkpoint, capsys):
    """Two workers: the error is raised in a worker process and comes back through concurrent.futures."""
    code = cli_main(["eval", "--explorer", "ppo", "--explorer-checkpoint", str(discriminator_checkpoint),
                     "--trials", "2", "--workers", "2", "--pictures-count", "0"])
    assert code == 2
    err = capsys.readouterr().err
    assert err == (f"tandem eval: error: {discriminator_checkpoint}: kind mismatch: expected 'explorer', "
                   f"found 'discriminator'\n")


def _help(*argv: str) -> str:
    import contextlib
    import io

    out = io.StringIO()
    with contextlib.redirect_stdout(out), pytest.raises(SystemExit):
        cli_main([*argv, "--help"])
    return " ".join(out.getvalue().split())


def test_help_lists_every_preset_and_the_defaults(monkeypatch):
    from common.config import PRESETS

    monkeypatch.setenv("COLUMNS", "1000")  # argparse would wrap 'fixed-not-go-back' at its hyphens

    for command in ("config", "train", "actor", "metrics"):
        text = _help(command)
        assert all(name in text for name in PRESETS), (command, text)
    evaluation = _help("eval")
    assert "(default: 1000)" in evaluation and "(default: edge)" in evaluation and "(default: 0.005)" in evaluation
    assert "(default: None)" not in evaluation and "(default: False)" not in evaluation
    classify = _help("classify")
    assert "--device DEVICE torch device" in classify and "(default: cpu)" in classify


def test_eval_help_lists_the_explorers_and_discriminators_in_their_order(monkeypatch):
    """The choices come from common/registry.py; users see them as they always have."""
    monkeypatch.setenv("COLUMNS", "1000")
    for command in (["eval"], ["sweep", "noise"], ["robot", "run"]):
        text = _help(*command)
        assert ("--explorer EXPLORER random, not-go-back, info-gain, edge, ppo or all-in-one (a policy that also "
                "names the object: no --discriminator)") in text, command
        assert "--explorer-checkpoint EXPLORER_CHECKPOINT explorer.pt for --explorer ppo or all-in-one" in text
        assert "--discriminator DISCRIMINATOR cnn, icp or bayes" in text
        assert "--discriminator-checkpoint DISCRIMINATOR_CHECKPOINT discriminator.pt for --discriminator cnn" in text
    assert "(default: edge)" in _help("eval") and "cnn, icp or bayes (default: icp)" in _help("eval")


def test_config_prints_floats_short_and_keeps_them_exact(capsys):
    from common.config import TandemConfig, to_toml

    height = TandemConfig().world.finger_height
    assert repr(height) == "0.10462500000000001"  # 0.05 + 0.05 + 0.0185 * 0.25: what is stored, unchanged
    assert cli_main(["config"]) == 0
    out = capsys.readouterr().out
    assert "finger_height = 0.104625\n" in out and "0.10462500000000001" not in out
    assert "finger_height = 0.10462500000000001" in to_toml(TandemConfig())  # files keep every bit
    assert cli_main(["config", "--fields"]) == 0
    assert "world.finger_height = 0.104625\n" in capsys.readouterr().out


def test_commands_are_dispatched_by_import_statements():
    """Every service and benchmark module is named in an import statement of common/cli.py, so that
    tools that follow imports see the whole program, and each resolves to what the CLI calls."""
    import ast

    import common.cli as cli

    tree = ast.parse(Path(cli.__file__).read_text())
    imported = {f"{node.module}.{alias.name}" for node in ast.walk(tree) if isinstance(node, ast.ImportFrom)
                for alias in node.names}
    assert "importlib" not in {alias.name for node in ast.walk(tree) if isinstance(node, ast.Import)
                               for alias in node.names}
    for command in cli.SERVICES:
        module = cli._service_module(command)
        assert module.__name__ in imported and callable(module.add_arguments) and callable(module.run)
    for target in cli.BENCHMARKS:
        assert callable(cli._benchmark(target))
