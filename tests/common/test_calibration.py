"""`tandem calibration`: ECE and accuracy above the threshold, by hand and on real episodes."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from common.calibration import calibration_summary
from common.checkpoint import CheckpointMeta, save_checkpoint
from common.cli import main as cli_main
from common.evaluation import EvalSpec, evaluate
from common.networks import build_discriminator, build_explorer
from common.objects import load_object_set


def test_summary_by_hand():
    # Two bins of two grids each (bins=2): [0, 0.5) and [0.5, 1].
    probabilities = np.array([[0.3, 0.3, 0.4], [0.2, 0.45, 0.35], [0.99, 0.01, 0.0], [0.02, 0.9, 0.08]])
    labels = np.array([2, 0, 0, 0])
    summary = calibration_summary(probabilities, labels, threshold=0.98, bins=2)
    assert summary["grids"] == 4
    assert summary["accuracy"] == pytest.approx(0.5)
    # Low bin: confidences 0.4, 0.45, one right; high bin: 0.99, 0.9, one right.
    expected_ece = (abs(1 - (0.4 + 0.45)) + abs(1 - (0.99 + 0.9))) / 4
    assert summary["ece"] == pytest.approx(expected_ece)
    assert summary["bins"]["counts"] == [2, 2]
    assert summary["bins"]["accuracy"] == [0.5, 0.5]
    assert summary["confident_grids"] == 1 and summary["confident_accuracy"] == 1.0
    assert summary["confident_share"] == pytest.approx(0.25)


def test_a_perfectly_calibrated_set_has_no_error():
    rng = np.random.default_rng(0)
    confidence = rng.uniform(0.5, 1.0, size=200_000)
    right = rng.uniform(size=confidence.size) < confidence  # right exactly as often as it says
    probabilities = np.stack([confidence, 1 - confidence], axis=1)
    labels = np.where(right, 0, 1)
    assert calibration_summary(probabilities, labels)["ece"] < 0.01


def test_summary_rejects_mismatched_input():
    with pytest.raises(ValueError, match="probabilities"):
        calibration_summary(np.zeros((3, 2)), np.zeros(2))


@pytest.fixture(scope="module")
def checkpoints(tmp_path_factory):
    directory = tmp_path_factory.mktemp("ckpt")
    objects = load_object_set("reference")
    torch.manual_seed(0)
    paths = {}
    for kind, module in (("discriminator", build_discriminator("sparse", 10)), ("explorer", build_explorer("window"))):
        meta = CheckpointMeta(kind=kind, arch=module.arch, object_set="reference",
                              object_fingerprint=objects.fingerprint(), num_classes=10, version=1, steps=0)
        paths[kind] = save_checkpoint(directory / f"{kind}.pt", module, meta)
    return paths


def test_judgements_are_the_probabilities_each_trial_saw(checkpoints):
    spec = EvalSpec(explorer="edge", discriminator="cnn", discriminator_checkpoint=str(checkpoints["discriminator"]),
                    trials=3, max_actions=40, workers=1, sample_pictures=0, keep_judgements=True)
    summary = evaluate(spec)
    kept = summary["_judgements"]
    assert [label for label, _ in kept] == [r["object"] for r in summary["records"]]
    for (_, judgements), record in zip(kept, summary["records"]):
        assert judgements.ndim == 2 and judgements.shape[1] == 10 and len(judgements) >= 1
        np.testing.assert_allclose(judgements.sum(axis=1), 1.0, atol=1e-5)
        # The last judgement is the one the trial ended on.
        assert judgements[-1].max() == pytest.approx(record["confidence"], abs=1e-6)
    # Without the flag nothing is kept.
    assert "_judgements" not in evaluate(EvalSpec(**{**spec.__dict__, "keep_judgements": False}))


def test_calibration_command_writes_report_and_diagram(checkpoints, tmp_path, capsys):
    out_json, out_png = tmp_path / "cal.json", tmp_path / "cal.png"
    code = cli_main(["calibration", "--discriminator-checkpoint", str(checkpoints["discriminator"]),
                     "--explorer-checkpoint", str(checkpoints["explorer"]), "--explorers", "ppo,random",
                     "--trials", "2", "--max-actions", "30", "--workers", "1",
                     "--json", str(out_json), "--png", str(out_png)])
    assert code == 0
    printed = capsys.readouterr().out
    assert "| `ppo` |" in printed and "| `random` |" in printed
    report = json.loads(out_json.read_text())
    assert set(report["explorers"]) == {"ppo", "random"}
    for row in report["explorers"].values():
        assert row["episodes"]["trials"] == 2
        assert sum(row["bins"]["counts"]) == row["grids"] > 0
        assert 0.0 <= row["ece"] <= 1.0
    assert out_png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_calibration_command_refuses_ppo_without_a_checkpoint(checkpoints, capsys):
    code = cli_main(["calibration", "--discriminator-checkpoint", str(checkpoints["discriminator"]),
                     "--explorers", "ppo", "--trials", "1"])
    assert code == 2
    assert "--explorer ppo needs --explorer-checkpoint" in capsys.readouterr().err
