"""`services.metrics.summary`: summarize() on hand-made metrics, no network."""

from __future__ import annotations

import json

import pytest

from common.transport import metrics_schema
from services.metrics.summary import ROLE_FIELDS, counters, flatten, role_of, summarize
from services.metrics.tables import render_text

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
    summary = summarize(latest, alive=[("actor", "a0"), ("actor", "a1")], versions={"explorer": 7}, now=NOW)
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
    # A learner's version is shown up to what its live source confirmed: here, far above.
    confirmed = {"explorer": 10**9, "discriminator": 10**9}
    row = summarize({(service, "x"): entry(fields)}, versions=confirmed, now=NOW)["services"][0]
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
    summary = summarize(latest, versions={"explorer": 6, "discriminator": 12}, now=NOW)
    disc, expl = summary["learners"]["discriminator"], summary["learners"]["explorer"]
    assert disc["accuracy"] == pytest.approx(0.61)  # held-out accuracy wins over train accuracy
    assert disc["loss"] == pytest.approx(0.7) and disc["updates_per_s"] == pytest.approx(3.0)
    assert expl["loss"] == pytest.approx(-0.01)  # the PPO policy loss when there is no 'loss'
    assert expl["value_loss"] == pytest.approx(0.3)
    versions = summary["versions"]
    assert versions["explorer"] == {"published": 6, "actors_min": 3, "actors_max": 5, "lag": 3}  # notice: v6
    assert versions["discriminator"] == {"published": 12, "actors_min": 11, "actors_max": 12, "lag": 1}


def test_a_version_only_a_learners_metrics_claim_is_never_shown():
    """Issue 20, goal 4: a learner's metrics message is a claim (any session may send one under its
    name), so the versions shown are those the live weights sources confirmed: a learner's own
    `version` above it shows as the confirmed one, and nothing confirmed shows as nothing."""
    latest = {
        ("learner-discriminator", "0"): entry({"version": 10**9, "loss": 0.7}),
        ("learner-explorer", "0"): entry({"version": 10**9 + 5, "published_version": 10**9 + 5}),
        ("learner-explorer", "old"): entry({"version": 3}, received=NOW - 60),  # an older learner's last message
        ("actor", "a0"): entry(actor_fields(explorer_version=4, discriminator_version=11)),
    }
    summary = summarize(latest, versions={"explorer": 7, "discriminator": 12}, now=NOW)
    assert summary["versions"]["explorer"] == {"published": 7, "actors_min": 4, "actors_max": 4, "lag": 3}
    assert summary["versions"]["discriminator"] == {"published": 12, "actors_min": 11, "actors_max": 11, "lag": 1}
    assert summary["learners"]["explorer"]["version"] == 7
    assert summary["learners"]["discriminator"]["version"] == 12
    rows = {(r["service"], r["id"]): r for r in summary["services"]}
    assert rows[("learner-explorer", "0")]["version"] == 7
    assert rows[("learner-explorer", "old")]["version"] == 3  # below the confirmed one: as reported
    assert "1,000,000" not in render_text(summary)

    unconfirmed = summarize(latest, now=NOW)  # no live source has confirmed anything yet
    assert unconfirmed["versions"]["explorer"]["published"] is None
    assert unconfirmed["versions"]["discriminator"]["published"] is None
    assert unconfirmed["learners"]["explorer"]["version"] is None
    assert "1,000,000" not in render_text(unconfirmed)


def test_a_held_version_an_actors_or_the_evaluators_metrics_claim_is_never_shown():
    """Issue 20, goal 1 on an open deployment: any session may publish metrics under an actor's or
    the evaluator's name, so a version one of them reports holding is shown only up to the
    confirmed version of its kind, and not at all while nothing of that kind is confirmed."""
    evaluator_fields = {"greedy_success": 0.9, "evaluations": 3, "explorer_version": 10**9,
                        "discriminator_version": 5}
    latest = {
        ("actor", "genuine"): entry(actor_fields(explorer_version=6, discriminator_version=11)),
        ("actor", "forged"): entry(actor_fields(explorer_version=10**9, discriminator_version=10**9 + 1)),
        ("evaluator", "0"): entry(evaluator_fields),
    }
    summary = summarize(latest, versions={"explorer": 7, "discriminator": 12}, now=NOW)
    assert summary["versions"]["explorer"] == {"published": 7, "actors_min": 6, "actors_max": 7, "lag": 1}
    assert summary["versions"]["discriminator"] == {"published": 12, "actors_min": 11, "actors_max": 12, "lag": 1}
    rows = {(r["service"], r["id"]): r for r in summary["services"]}
    assert rows[("actor", "forged")]["explorer_version"] == 7
    assert rows[("actor", "genuine")]["explorer_version"] == 6  # below the confirmed one: as reported
    assert summary["evaluator"]["explorer_version"] == 7 and summary["evaluator"]["discriminator_version"] == 5
    assert "1,000,000" not in render_text(summary)

    unconfirmed = summarize(latest, versions={"explorer": 7}, now=NOW)  # no discriminator source yet
    assert unconfirmed["versions"]["discriminator"]["actors_min"] is None
    assert unconfirmed["versions"]["discriminator"]["actors_max"] is None
    assert unconfirmed["evaluator"]["discriminator_version"] is None
    assert "1,000,000" not in render_text(unconfirmed)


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
