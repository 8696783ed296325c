"""`tandem metrics`: summarize() on hand-made metrics, and --once --json against a real router."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import threading
import time

import pytest

from common.transport import metrics_schema
from common.transport.membership import declare_alive
from common.transport.pubsub import MetricsPublisher
from common.transport.wire import Metrics
from services.metrics.main import ROLE_FIELDS, counters, flatten, fmt, render_text, role_of, summarize
from tests.zenoh_fixtures import REPO_ROOT, run_keys, zenoh_router, zenoh_session  # noqa: F401

NOW = 1_000_000.0


def entry(fields, sent=NOW, received=NOW):
    return {"fields": fields, "time": sent, "received": received}


def actor_fields(**extra):
    fields = {
        "envs": 4,
        "env_steps": 10_000,
        "steps_per_s": 300.0,
        "episodes": 50,
        "episodes_per_s": 1.5,
        "success_rate": 0.5,
        "episode_length": 40.0,
        "episode_window": 50,
        "explorer_version": 7,
        "discriminator_version": 9,
    }
    fields.update(extra)
    return fields


# --------------------------------------------------------------------------------------------
# Pure parts


def test_role_of_names_services():
    assert role_of("actor") == "actor"
    assert role_of("buffer") == "buffer"
    assert role_of("learner-discriminator") == "learner_discriminator"
    assert role_of("learner_explorer") == "learner_explorer"
    assert role_of("router") == "router"
    assert role_of("evaluator") == "evaluator"
    assert role_of("something-new") == "other"


def test_flatten_and_counters():
    flat = flatten({"a": 1, "b": {"c": 2, "d": {"e": "x"}}, "l": [1, 2]})
    assert flat == {"a": 1, "b.c": 2, "b.d.e": "x", "l": [1, 2]}
    found = counters(flatten({
        "rejected": {"grids": {"count": 3, "last_time": 123.0, "last_reason": "bad"}},
        "segments_rejected": 5,
        "segments_rejected_by_reason": {"stale": 4, "bad": 1},
        "weights_rejected": {"explorer": 0},
        "accepted": 10,
    }), ("reject",))
    assert found == {"rejected.grids.count": 3.0, "segments_rejected": 5.0, "weights_rejected.explorer": 0.0}


def test_summarize_sums_actors_and_weights_their_windows():
    latest = {
        ("actor", "a0"): entry(actor_fields()),
        ("actor", "a1"): entry(actor_fields(envs=8, steps_per_s=100.0, episodes_per_s=0.5, success_rate=1.0,
                                            episode_length=10.0, episode_window=100, explorer_version=6)),
    }
    summary = summarize(latest, alive=[("actor", "a0"), ("actor", "a1")], now=NOW)
    actors = summary["actors"]
    assert actors["alive"] == 2
    assert actors["envs"] == 12
    assert actors["steps_per_s"] == pytest.approx(400.0)
    assert actors["episodes_per_s"] == pytest.approx(2.0)
    assert actors["success_rate"] == pytest.approx((0.5 * 50 + 1.0 * 100) / 150)
    assert actors["episode_length"] == pytest.approx((40 * 50 + 10 * 100) / 150)
    assert summary["versions"]["explorer"]["actors_min"] == 6
    assert summary["versions"]["explorer"]["actors_max"] == 7
    assert json.loads(json.dumps(summary)) == summary  # JSON-able as it is


def test_summarize_uses_liveliness_and_freshness():
    latest = {
        ("actor", "alive"): entry(actor_fields()),
        ("actor", "gone"): entry(actor_fields(steps_per_s=999.0)),
    }
    summary = summarize(latest, alive=[("actor", "alive"), ("actor", "no-metrics-yet")], now=NOW)
    assert summary["actors"]["alive"] == 2  # tokens count, even without metrics
    assert summary["actors"]["reporting"] == 1
    assert summary["actors"]["steps_per_s"] == pytest.approx(300.0)  # the dead one is not summed
    rows = {r["id"]: r for r in summary["services"]}
    assert rows["gone"]["alive"] is False and rows["alive"]["alive"] is True
    # without liveliness information, old metrics are left out instead
    stale = {("actor", "old"): entry(actor_fields(), received=NOW - 100), ("actor", "new"): entry(actor_fields())}
    summary = summarize(stale, now=NOW)
    assert summary["actors"]["alive"] == 1
    assert summary["services"][0]["alive"] is None


def test_summarize_derives_null_rates_from_counters_and_fills_missing_with_none():
    latest = {
        ("actor", "a0"): entry({"envs": 2, "env_steps": 2_000, "episodes": 30, "steps_per_s": None}, sent=NOW),
        ("buffer", "0"): entry({"size": 250, "capacity": 1000, "inserted_total": 700, "limiter": {"samples": 3000}},
                               sent=NOW),
        ("learner-discriminator", "0"): entry({"version": 4, "updates": 120}, sent=NOW),
    }
    previous = {
        ("actor", "a0"): entry({"env_steps": 1_000, "episodes": 10}, sent=NOW - 10),
        ("buffer", "0"): entry({"inserted_total": 200, "limiter": {"samples": 1000}}, sent=NOW - 10),
        ("learner-discriminator", "0"): entry({"updates": 20}, sent=NOW - 10),
    }
    summary = summarize(latest, previous=previous, now=NOW)
    assert summary["actors"]["steps_per_s"] == pytest.approx(100.0)
    assert summary["actors"]["episodes_per_s"] == pytest.approx(2.0)
    assert summary["actors"]["success_rate"] is None  # not reported: shown as '-'
    assert summary["buffer"]["fill"] == pytest.approx(0.25)
    assert summary["buffer"]["inserts_per_s"] == pytest.approx(50.0)
    assert summary["buffer"]["samples_per_s"] == pytest.approx(200.0)
    learner = summary["learners"]["discriminator"]
    assert learner["updates_per_s"] == pytest.approx(10.0)
    assert learner["loss"] is None and learner["accuracy"] is None
    assert summary["learners"]["explorer"] is None
    # a counter that went down (the service restarted) gives no rate rather than a negative one
    previous[("actor", "a0")] = entry({"env_steps": 5_000, "episodes": 10}, sent=NOW - 10)
    assert summarize(latest, previous=previous, now=NOW)["actors"]["steps_per_s"] is None


@pytest.mark.parametrize("service", ["actor", "buffer", "learner-discriminator", "learner-explorer", "evaluator"])
def test_summarize_reads_each_value_by_its_declared_name(service):
    """A message built from the declaration, with a distinct value at every path the table reads."""
    record = metrics_schema.record_of(service)
    table, _ = ROLE_FIELDS[role_of(service)]
    fields: dict = {"uptime_s": 12.5}
    by_path = {}
    for index, path in enumerate(sorted(set(table.values()))):
        value = 10 + index if record.field(path).type is int else 0.01 * (index + 1)
        by_path[path] = value
        *parents, leaf = path.split(".")
        target = fields
        for parent in parents:
            target = target.setdefault(parent, {})
        target[leaf] = value
    fields = record.build(**fields)  # only declared names, of the declared types
    row = summarize({(service, "x"): entry(fields)}, now=NOW)["services"][0]
    assert row["role"] == role_of(service) and row["uptime_s"] == 12.5
    for name, path in table.items():
        assert row[name] == pytest.approx(by_path[path]), (name, path)


def test_summarize_learners_versions_and_policy_lag():
    latest = {
        ("learner-discriminator", "0"): entry({"version": 12, "loss": 0.7, "holdout_accuracy": 0.61,
                                               "train_accuracy": 0.7, "updates_per_s": 3.0}),
        ("learner-explorer", "0"): entry({"version": 5, "published_version": 5, "policy_loss": -0.01,
                                          "value_loss": 0.3, "entropy": 1.3, "updates_per_s": 0.2}),
        ("actor", "a0"): entry(actor_fields(explorer_version=3, discriminator_version=11)),
        ("actor", "a1"): entry(actor_fields(explorer_version=5, discriminator_version=12)),
    }
    summary = summarize(latest, versions={"explorer": 6}, now=NOW)
    disc, expl = summary["learners"]["discriminator"], summary["learners"]["explorer"]
    assert disc["accuracy"] == pytest.approx(0.61)  # held-out accuracy wins over train accuracy
    assert disc["loss"] == pytest.approx(0.7) and disc["updates_per_s"] == pytest.approx(3.0)
    assert expl["loss"] == pytest.approx(-0.01)  # the PPO policy loss when there is no 'loss'
    assert expl["value_loss"] == pytest.approx(0.3)
    versions = summary["versions"]
    assert versions["explorer"] == {"published": 6, "actors_min": 3, "actors_max": 5, "lag": 3}  # notice: v6
    assert versions["discriminator"] == {"published": 12, "actors_min": 11, "actors_max": 12, "lag": 1}


def test_summarize_collects_rejected_counters_and_tolerates_odd_input():
    latest = {
        "buffer/0": {"rejected": {"grids": {"count": 2, "last_time": 5.0}}, "grids_received": {"rejected": 1},
                     "size": "not a number", "capacity": True, "new_field": {"deep": [1, 2]}},
        ("actor", "a0"): entry({"weights_rejected": {"explorer": 0}, "publish_errors": 4, "nan": None}),
        ("newcomer", "x"): entry({"anything": 1}),
        ("actor", "broken"): "not a dict",
    }
    summary = summarize(latest, now=NOW)
    assert summary["rejected"]["buffer/0"] == {"rejected.grids.count": 2.0, "grids_received.rejected": 1.0}
    assert summary["rejected_total"] == 3.0
    assert summary["errors"]["actor/a0"] == {"publish_errors": 4.0}
    assert summary["buffer"]["size"] is None and summary["buffer"]["capacity"] is None
    assert {r["service"] for r in summary["services"]} == {"buffer", "actor", "newcomer"}
    text = render_text(summary)
    assert "newcomer" in text and "rejected.grids.count=2" in text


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
    summary = summarize(latest, alive=[("actor", "a0"), ("evaluator", "0")], now=NOW)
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


# --------------------------------------------------------------------------------------------
# Against a real router


def _unchecked(service: str, ident: str, fields: dict) -> tuple[bytes, bytes]:
    """A metrics message encoded without the schema's check on the sending side."""
    _, attachment = Metrics(service=service, id=ident).encode()
    body = {"service": service, "id": ident, "time": time.time(), "fields": fields}
    return json.dumps(body).encode(), attachment


def _publish_fake_services(session, keys, stop: threading.Event) -> None:
    publishers = {
        ("actor", "a0"): MetricsPublisher(session, keys, "actor", "a0"),
        ("actor", "a1"): MetricsPublisher(session, keys, "actor", "a1"),
        ("learner-discriminator", "0"): MetricsPublisher(session, keys, "learner-discriminator", "0"),
        ("learner-explorer", "0"): MetricsPublisher(session, keys, "learner-explorer", "0"),
    }
    started = time.monotonic()
    try:
        while not stop.is_set():
            t = time.monotonic() - started
            publishers[("actor", "a0")].publish(actor_fields(env_steps=int(1000 + 300 * t), explorer_version=4))
            publishers[("actor", "a1")].publish(actor_fields(envs=8, steps_per_s=500.0, success_rate=0.75,
                                                             episode_window=50, explorer_version=5))
            # as an older or foreign sender might: one field undeclared, one of the wrong type
            payload, attachment = _unchecked("buffer", "0", {
                "size": 640, "capacity": 1280, "insert_rate": 80.0, "sample_rate": 320.0,
                "rejected": {"grids": {"count": 2}}, "a_field_nobody_knows": {"x": 1}, "fill": "half"})
            session.put(keys.metrics("buffer", "0"), payload, attachment=attachment)
            publishers[("learner-discriminator", "0")].publish({"version": 9, "loss": 1.25, "holdout_accuracy": 0.4,
                                                                "updates_per_s": 4.0})
            publishers[("learner-explorer", "0")].publish({"version": 6, "policy_loss": 0.02, "value_loss": 0.5,
                                                           "updates_per_s": 0.25})
            session.put(keys.metrics("actor", "garbage"), b"not json", attachment=b"nor this")
            stop.wait(0.2)
    finally:
        for publisher in publishers.values():
            publisher.close()


def _metrics_cli(endpoint: str, run: str, *extra: str) -> subprocess.CompletedProcess:
    env = dict(os.environ)
    env["PYTHONPATH"] = str(REPO_ROOT) + os.pathsep + env.get("PYTHONPATH", "")
    return subprocess.run(
        [sys.executable, "-m", "common.cli", "metrics", "--connect", endpoint, "--run", run, "--once", *extra],
        cwd=REPO_ROOT, env=env, capture_output=True, text=True, timeout=60,
    )


def test_metrics_once_json_against_a_router(zenoh_router, zenoh_session, run_keys):  # noqa: F811
    tokens = [declare_alive(zenoh_session, run_keys, s, i)
              for s, i in (("actor", "a0"), ("actor", "a1"), ("buffer", "0"), ("learner-discriminator", "0"))]
    stop = threading.Event()
    thread = threading.Thread(target=_publish_fake_services, args=(zenoh_session, run_keys, stop), daemon=True)
    thread.start()
    try:
        result = _metrics_cli(zenoh_router.endpoint, run_keys.run, "--json", "--seconds", "2.5")
        text = _metrics_cli(zenoh_router.endpoint, run_keys.run, "--seconds", "1.5")
    finally:
        stop.set()
        thread.join(5)
        for token in tokens:
            token.undeclare()
    assert result.returncode == 0, result.stderr
    out = json.loads(result.stdout)
    summary = out["summary"]
    assert out["run"] == run_keys.run
    assert summary["actors"]["alive"] == 2
    assert summary["actors"]["envs"] == 12
    assert summary["actors"]["steps_per_s"] == pytest.approx(800.0)
    assert summary["actors"]["success_rate"] == pytest.approx(0.625)
    assert summary["buffer"]["fill"] == pytest.approx(0.5)  # size / capacity: the ill-typed 'fill' was left out
    assert summary["buffer"]["inserts_per_s"] == pytest.approx(80.0)
    assert summary["buffer"]["samples_per_s"] == pytest.approx(320.0)
    assert summary["learners"]["discriminator"]["accuracy"] == pytest.approx(0.4)
    assert summary["learners"]["discriminator"]["alive"] is True
    assert summary["learners"]["explorer"]["alive"] is False  # metrics, but no liveliness token
    assert summary["versions"]["explorer"] == {"published": 6, "actors_min": 4, "actors_max": 5, "lag": 2}
    assert summary["rejected"]["buffer/0"] == {"rejected.grids.count": 2}
    assert summary["watcher"]["rejected"] >= 1  # the garbage message was counted, not shown
    assert "actor/garbage" not in out["latest"]
    # the undeclared and the ill-typed field were left out and counted, the rest of the message used
    assert summary["watcher"]["invalid_fields"] >= 2
    assert "a_field_nobody_knows" in summary["watcher"]["last_invalid"]
    assert "a_field_nobody_knows" not in out["latest"]["buffer/0"]["fields"]
    assert "fill" not in out["latest"]["buffer/0"]["fields"]
    assert out["latest"]["buffer/0"]["fields"]["size"] == 640
    assert "learner-discriminator/0" in summary["alive"]

    assert text.returncode == 0, text.stderr
    assert "learners and weights" in text.stdout and "a1" in text.stdout
    assert "fields left out" in text.stdout


def test_metrics_once_fails_cleanly_without_router(run_keys):  # noqa: F811
    from tests.zenoh_fixtures import free_port

    started = time.monotonic()
    result = subprocess.run(
        [sys.executable, "-m", "common.cli", "metrics", "--connect", f"tcp/127.0.0.1:{free_port()}",
         "--run", run_keys.run, "--once", "--seconds", "0.1"],
        cwd=REPO_ROOT, capture_output=True, text=True, timeout=60,
    )
    assert result.returncode == 1
    assert "cannot reach the router" in result.stderr
    assert time.monotonic() - started < 40
