"""`tandem eval --explorer all-in-one`: the policy's own prediction ends each trial."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from common.evaluation.all_in_one import NO_DISCRIMINATOR, NO_PREDICTION
from common.nets.checkpoint import CheckpointError, CheckpointMeta, load_checkpoint, save_checkpoint
from common.cli import main as cli_main
from common.evaluation.trials import EvalSpec, evaluate, trial_seed
from common.sim.env import FingerVecEnv
from common.nets.networks import build_explorer
from common.sim.objects import load_object_set

REFERENCE = load_object_set("reference")


def _checkpoint(path, biases: dict[int, float], predictions: int = 10, arch: str = "window"):
    """An explorer whose action probabilities do not depend on the grid: its head's weights are
    zero and `biases` sets some actions' logits (the others 0)."""
    module = build_explorer(arch, predictions)
    with torch.no_grad():
        module.actor.weight.zero_()
        module.actor.bias.zero_()
        for action, bias in biases.items():
            module.actor.bias[action] = bias
    meta = CheckpointMeta(kind="explorer", arch=arch, object_set="reference",
                          object_fingerprint=REFERENCE.fingerprint(), num_classes=10, version=1, steps=0,
                          predictions=predictions)
    return str(save_checkpoint(path, module, meta))


def _spec(checkpoint, **overrides):
    settings = dict(explorer="all-in-one", discriminator=NO_DISCRIMINATOR, trials=12, seed=3, workers=1,
                    envs_per_worker=4, sample_pictures=0, explorer_checkpoint=checkpoint, max_actions=40)
    settings.update(overrides)
    return EvalSpec(**settings)


def test_a_prediction_ends_each_trial_and_succeeds_only_when_right(tmp_path):
    checkpoint = _checkpoint(tmp_path / "explorer.pt", {4 + 6: 20.0})  # always "object 6"
    summary = evaluate(_spec(checkpoint))
    records = summary["records"]
    assert len(records) == 12 and [r["trial"] for r in records] == list(range(12))
    assert all(r["prediction"] == 6 and r["actions"] == 0 for r in records)
    assert [r["success"] for r in records] == [r["object"] == 6 for r in records]
    assert summary["discriminator"] == NO_DISCRIMINATOR
    # Paired with every other method: trial t meets the object its seed gives it.
    env = FingerVecEnv(1, "reference")
    for record in records[:3]:
        env.reset(0, seed=trial_seed(3, record["trial"]))
        assert env.episodes[0].pose.label == record["object"]
    env.close()


def test_greedy_moves_give_way_to_the_next_action_when_blocked(tmp_path):
    """Most probable: move up (0); then object 2. The start-on-border walk leaves the finger
    where up is sometimes blocked; wherever it is, the trial ends by naming object 2 once the
    move up is ruled out (off the grid at the top row, or into a known contact)."""
    checkpoint = _checkpoint(tmp_path / "explorer.pt", {0: 20.0, 4 + 2: 10.0})
    records = evaluate(_spec(checkpoint, max_actions=200))["records"]
    assert all(r["prediction"] == 2 and 0 < r["actions"] < 200 for r in records)


def test_a_trial_without_a_prediction_fails_at_the_action_limit(tmp_path):
    checkpoint = _checkpoint(tmp_path / "explorer.pt", {1: 20.0, 3: 20.0})  # right or left, never a guess
    summary = evaluate(_spec(checkpoint, stochastic=True, trials=4))
    assert all(r["prediction"] == NO_PREDICTION and r["actions"] == 40 and not r["success"]
               for r in summary["records"])
    assert summary["success_rate"] == 0.0


def test_checkpoints_carry_the_prediction_actions(tmp_path):
    checkpoint = _checkpoint(tmp_path / "explorer.pt", {}, arch="tiny")
    module, meta, _ = load_checkpoint(checkpoint, kind="explorer")
    assert meta.predictions == 10 and module.num_actions == 14 and module.actor.out_features == 14
    with pytest.raises(CheckpointError, match="predictions mismatch"):
        load_checkpoint(checkpoint, kind="explorer", predictions=0)
    moves_only = _checkpoint(tmp_path / "moves.pt", {}, predictions=0)
    with pytest.raises(ValueError, match="moves only"):
        evaluate(_spec(moves_only, trials=1))


def test_tandem_eval_runs_an_all_in_one_checkpoint(tmp_path, capsys):
    checkpoint = _checkpoint(tmp_path / "explorer.pt", {4 + 1: 20.0})
    out = tmp_path / "aio.json"
    assert cli_main(["eval", "--explorer", "all-in-one", "--explorer-checkpoint", checkpoint, "--trials", "6",
                     "--workers", "1", "--json", str(out), "--pictures-count", "0"]) == 0
    assert "| all-in-one + none |" in capsys.readouterr().out
    summary = json.loads(out.read_text())
    assert summary["explorer"] == "all-in-one" and summary["discriminator"] == "none"
    assert summary["success_rate"] == np.mean([r["object"] == 1 for r in summary["records"]])
    assert cli_main(["eval", "--explorer", "all-in-one", "--trials", "1"]) == 2  # needs its checkpoint


def test_export_of_a_run_that_trains_only_the_explorer(tmp_path, capsys):
    source = tmp_path / "checkpoints"
    _checkpoint(source / "explorer.pt", {4: 1.0})
    assert cli_main(["export", str(source), str(tmp_path / "model")]) == 0
    _module, meta, _ = load_checkpoint(tmp_path / "model" / "explorer.pt", kind="explorer")
    assert meta.predictions == 10 and not (tmp_path / "model" / "discriminator.pt").exists()


def test_pictured_trials_keep_their_grid_and_flips_as_the_other_explorers_do(tmp_path):
    """At noise 1 every reading flips: the start walk's first reading, free, reads contact and
    ends the walk, so each pictured trial lists that one flip and no trial past them lists any."""
    checkpoint = _checkpoint(tmp_path / "explorer.pt", {4 + 6: 20.0})  # names object 6 at once
    records = evaluate(_spec(checkpoint, noise=1.0, trials=4, sample_pictures=2))["records"]
    assert [r["flips"] for r in records[:2]] == [[[0, 1, 0, 1]]] * 2
    assert [r["start_readings"] for r in records[:2]] == [1, 1]
    assert records[0]["final_grid"][1].startswith("#")  # (1, 0): the flipped contact
    assert all("flips" not in r and "final_grid" not in r for r in records[2:])
