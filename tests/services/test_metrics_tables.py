"""`services.metrics.tables`: the summary as text, values and dashes, the greedy evaluation."""

from __future__ import annotations

from services.metrics.summary import summarize
from services.metrics.tables import fmt, render_text
from tests.services.test_metrics_summary import NOW, actor_fields, entry


def test_render_text_shows_values_and_dashes():
    latest = {
        ("actor", "a0"): entry(actor_fields()),
        ("buffer", "0"): entry({"size": 500, "capacity": 1000, "insert_rate": 12.5, "sample_rate": 50.0}),
    }
    text = render_text(summarize(latest, alive=[("actor", "a0"), ("buffer", "0")], now=NOW), run="demo")
    assert "run 'demo'" in text
    assert "300.0" in text and "50.0%" in text and "500 / 1,000" in text
    assert "-" in text  # the learners are missing
    assert fmt(None) == "-" and fmt(0.5, "pct") == "50.0%" and fmt(1234.0, "int") == "1,234"


def evaluator_fields(**extra):
    fields = {"state": "waiting", "evaluations": 3, "trials": 100, "seed": 0, "greedy_success": 0.84,
              "greedy_actions": 61.5, "greedy_actions_std": 20.25, "greedy_explored": 55.0, "explorer_version": 40,
              "discriminator_version": 42, "elapsed_s": 1500.0, "eval_seconds": 70.0, "evaluating_for_s": None,
              "weights_rejected": {"explorer": 1, "discriminator": 0}}
    fields.update(extra)
    return fields


def test_summarize_and_render_show_the_greedy_evaluation():
    latest = {("actor", "a0"): entry(actor_fields()), ("evaluator", "0"): entry(evaluator_fields())}
    summary = summarize(latest, alive=[("actor", "a0"), ("evaluator", "0")],
                        versions={"explorer": 40, "discriminator": 42}, now=NOW)
    evaluator = summary["evaluator"]
    assert evaluator["greedy_success"] == 0.84 and evaluator["greedy_actions"] == 61.5
    assert evaluator["explorer_version"] == 40 and evaluator["discriminator_version"] == 42
    assert evaluator["elapsed_s"] == 1500.0 and evaluator["state"] == "waiting" and evaluator["alive"] is True
    # the evaluated versions are not mistaken for what the actors use
    assert summary["versions"]["explorer"]["actors_min"] == 7
    assert summary["actors"]["alive"] == 1
    assert summary["rejected"]["evaluator/0"] == {"weights_rejected.explorer": 1, "weights_rejected.discriminator": 0}
    text = render_text(summary, run="demo")
    assert "greedy evaluation" in text
    assert "84.0%" in text and "61.5 ± 20.2" in text and "25.0" in text  # minute 25
    # before the first evaluation: the state, and dashes
    waiting = summarize({("evaluator", "0"): entry({"state": "evaluating", "evaluations": 0,
                                                    "evaluating_for_s": 12.0})}, now=NOW)
    assert waiting["evaluator"]["greedy_success"] is None
    assert "evaluating (12 s)" in render_text(waiting)
    assert summarize({("actor", "a0"): entry(actor_fields())}, now=NOW)["evaluator"] is None
    assert "greedy evaluation" not in render_text(summarize({("actor", "a0"): entry(actor_fields())}, now=NOW))
