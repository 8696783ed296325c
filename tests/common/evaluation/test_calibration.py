"""`tandem calibration`: ECE and accuracy above the threshold, by hand and on real episodes."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from common.evaluation.calibration import calibration_summary, fit_temperature, rescaled
from common.nets.checkpoint import CheckpointError, CheckpointMeta, load_checkpoint, save_checkpoint
from common.cli import main as cli_main
from common.agents.discriminators import CNNDiscriminator
from common.evaluation.trials import EvalSpec, evaluate
from common.nets.networks import build_discriminator, build_explorer
from common.sim.objects import load_object_set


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


def test_temperature_scaling_recovers_the_temperature_that_made_the_data():
    # Labels drawn from softmax(z / 3): probabilities read at T = 1 (softmax z) are over-confident,
    # and the fit must find T = 3, which also makes them calibrated.
    rng = np.random.default_rng(1)
    logits = rng.normal(scale=6.0, size=(40_000, 5))
    true = rescaled(logits_to_p(logits), 3.0)
    labels = (rng.uniform(size=(len(true), 1)) > np.cumsum(true, axis=1)).sum(axis=1)
    raw = logits_to_p(logits)
    temperature = fit_temperature(raw, labels)
    assert temperature == pytest.approx(3.0, rel=0.05)
    before, after = calibration_summary(raw, labels), calibration_summary(rescaled(raw, temperature), labels)
    assert after["ece"] < 0.02 < before["ece"]
    # The predictions stay as they were; only the confidence moves.
    assert np.array_equal(rescaled(raw, temperature).argmax(axis=1), raw.argmax(axis=1))
    with pytest.raises(ValueError, match="probabilities"):
        fit_temperature(raw[:3], labels[:2])


def logits_to_p(logits):
    z = np.exp(logits - logits.max(axis=1, keepdims=True))
    return z / z.sum(axis=1, keepdims=True)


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
    assert report["sensor"] == "nominal"


def test_calibration_runs_under_a_sensor_model_and_says_which(checkpoints, tmp_path):
    out_json = tmp_path / "cal.json"
    assert cli_main(["calibration", "--discriminator-checkpoint", str(checkpoints["discriminator"]),
                     "--explorers", "edge", "--trials", "2", "--max-actions", "30", "--workers", "1",
                     "--sensor", "object-shift", "--json", str(out_json)]) == 0
    assert json.loads(out_json.read_text())["sensor"] == "object-shift"


def test_calibration_command_refuses_ppo_without_a_checkpoint(checkpoints, capsys):
    code = cli_main(["calibration", "--discriminator-checkpoint", str(checkpoints["discriminator"]),
                     "--explorers", "ppo", "--trials", "1"])
    assert code == 2
    assert "--explorer ppo needs --explorer-checkpoint" in capsys.readouterr().err


def test_fit_temperature_writes_a_discriminator_that_reads_at_it(checkpoints, tmp_path, capsys):
    out = tmp_path / "tempered" / "discriminator.pt"
    code = cli_main(["calibration", "--discriminator-checkpoint", str(checkpoints["discriminator"]),
                     "--explorers", "edge", "--trials", "2", "--max-actions", "30", "--workers", "1",
                     "--fit-temperature", str(out)])
    assert code == 0
    assert "temperature 1 ->" in capsys.readouterr().out
    _module, meta, _ = load_checkpoint(out, kind="discriminator")
    assert meta.temperature > 0 and meta.extra["temperature_fitted_on"]["explorer"] == "edge"
    assert json.loads(out.with_suffix(".json").read_text())["temperature"] == meta.temperature
    # The loaded discriminator reads its probabilities at that temperature: softmax(logits / T).
    plain = CNNDiscriminator.from_checkpoint(str(checkpoints["discriminator"]), device="cpu")
    tempered = CNNDiscriminator.from_checkpoint(str(out), device="cpu")
    assert plain.temperature == 1.0 and tempered.temperature == meta.temperature
    grid = np.full((2, 1, 60, 60), 127, np.uint8)
    grid[1, 0, 20:30, 20:30] = 255
    np.testing.assert_allclose(tempered.predict_proba(grid), rescaled(plain.predict_proba(grid), meta.temperature),
                               rtol=1e-6, atol=1e-9)
    # --fit-on must name an explorer that was run.
    assert cli_main(["calibration", "--discriminator-checkpoint", str(checkpoints["discriminator"]),
                     "--explorers", "edge", "--trials", "1", "--fit-on", "random",
                     "--fit-temperature", str(out)]) == 2


def test_a_checkpoint_with_a_bad_temperature_is_refused(checkpoints, tmp_path):
    module, meta, _ = load_checkpoint(checkpoints["discriminator"], kind="discriminator")
    meta.temperature = -1.0
    with pytest.raises(CheckpointError, match="temperature must be a positive finite number"):
        save_checkpoint(tmp_path / "bad.pt", module, meta)
    stored = {**meta.to_dict(), "temperature": float("nan")}
    with pytest.raises(CheckpointError, match="temperature must be a positive finite number"):
        CheckpointMeta.from_dict(stored)
    # A checkpoint written before the field existed reads at temperature 1.
    del stored["temperature"]
    assert CheckpointMeta.from_dict(stored).temperature == 1.0
