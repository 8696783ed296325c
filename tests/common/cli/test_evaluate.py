"""`tandem sweep noise` and `tandem eval`: their shared options, one file per noise, and a wrong
checkpoint's one-line error."""

from __future__ import annotations

import json

import pytest

from common.cli import main as cli_main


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
    from common.cli.parser import build_parser
    from common.config.schema import EpisodeConfig, EvalConfig, WorldConfig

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
            from common.cli.evaluate import _parse_noises
            _parse_noises(bad)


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
