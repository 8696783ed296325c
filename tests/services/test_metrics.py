"""`tandem metrics` (`services.metrics.main`): --once, as JSON and as text, against a real router."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import threading
import time

import pytest

from common.transport.membership import declare_alive
from common.transport.pubsub import MetricsPublisher
from common.transport.messages import Metrics
from common.transport.weights_server import WeightsServer
from tests.services.test_metrics_summary import actor_fields
from tests.zenoh_fixtures import REPO_ROOT, learner_session, run_keys, zenoh_router, zenoh_session  # noqa: F401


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


def test_metrics_once_json_against_a_router(zenoh_router, zenoh_session, run_keys, learner_session):  # noqa: F811
    tokens = [declare_alive(zenoh_session, run_keys, s, i)
              for s, i in (("actor", "a0"), ("actor", "a1"), ("buffer", "0"), ("learner-discriminator", "0"))]
    # The explorer version shown is the one its live weights source serves (v6, as its learner says).
    explorer_source = WeightsServer(learner_session("explorer"), run_keys, "explorer", "0")
    explorer_source.publish(b"e", version=6, arch="tiny", object_set="reference", num_classes=10)
    stop = threading.Event()
    thread = threading.Thread(target=_publish_fake_services, args=(zenoh_session, run_keys, stop), daemon=True)
    thread.start()
    try:
        result = _metrics_cli(zenoh_router.endpoint, run_keys.run, "--json", "--seconds", "2.5")
        text = _metrics_cli(zenoh_router.endpoint, run_keys.run, "--seconds", "1.5")
    finally:
        stop.set()
        thread.join(5)
        explorer_source.close()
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
    # The discriminator learner claims v9 in its metrics, but no live source confirmed any version.
    assert summary["versions"]["discriminator"]["published"] is None
    assert summary["learners"]["discriminator"]["version"] is None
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
         "--run", run_keys.run, "--once", "--seconds", "0.1", "--wait", "1"],
        cwd=REPO_ROOT, capture_output=True, text=True, timeout=60,
    )
    assert result.returncode == 1
    assert "cannot reach the router" in result.stderr
    assert time.monotonic() - started < 40
