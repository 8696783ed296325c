"""The evaluator service against a real router: it evaluates the newest weights as `tandem eval`
would, publishes the results as metrics, survives bad weights and stops cleanly.

The evaluator runs as a real process (`tandem evaluator`, smoke preset); the test stands in for
the learners with real `WeightsServer`s and reads the evaluator's metrics with a subscriber.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import threading
import time

import psutil
import pytest
import torch

from common.nets.checkpoint import CheckpointMeta, save_checkpoint, state_dict_to_bytes
from common.evaluation.trials import EvalSpec, evaluate
from common.nets.networks import build_discriminator, build_explorer
from common.sim.objects import load_object_set
from common.config.build import build_config
from common.transport.pubsub import notice_publisher
from common.transport.weights_server import WeightsServer
from services.metrics.record import greedy_points, read_scalars, record
from tests.services.helpers import MetricsWatcher, ServiceProcess
from tests.zenoh_fixtures import REPO_ROOT, learner_session, run_keys, zenoh_router, zenoh_session  # noqa: F401

NUM_CLASSES = 10  # the reference object set
TRIALS = 6


def networks(seed: int):
    torch.manual_seed(seed)
    return build_explorer("tiny"), build_discriminator("tiny", NUM_CLASSES)


def publish(server: WeightsServer, module, version: int, arch: str = "tiny") -> None:
    server.publish(state_dict_to_bytes(module), version=version, arch=arch, object_set="reference",
                   num_classes=NUM_CLASSES)


@pytest.fixture
def served(zenoh_session, run_keys, learner_session):
    """(explorer, discriminator) weights servers, each from its learner's pinned session, and a
    watch on the evaluator's metrics: the learners an evaluator meets in a run."""
    explorer_server = WeightsServer(learner_session("explorer"), run_keys, "explorer", "test-learner")
    discriminator_server = WeightsServer(learner_session("discriminator"), run_keys, "discriminator", "test-learner")
    watcher = MetricsWatcher(zenoh_session, run_keys, "evaluator")
    try:
        yield explorer_server, discriminator_server, watcher
    finally:
        watcher.close()
        explorer_server.close()
        discriminator_server.close()


def start_evaluator(endpoint: str, run: str, *extra: str) -> ServiceProcess:
    return ServiceProcess("evaluator", endpoint, run, "--id", "e1",
                          "--set", f"evaluator.trials={TRIALS}", "--set", "evaluator.interval=0",
                          "--set", "evaluator.envs=3", "--set", "evaluator.metrics_interval=0.25", *extra)


def eval_here(tmp_path, explorer, discriminator) -> dict:
    """What `tandem eval` reports for these networks with the evaluator's settings (smoke world)."""
    object_set = load_object_set("reference")
    paths = {}
    for kind, module in (("explorer", explorer), ("discriminator", discriminator)):
        meta = CheckpointMeta(kind=kind, arch="tiny", object_set="reference",
                              object_fingerprint=object_set.fingerprint(), num_classes=NUM_CLASSES, version=1, steps=0)
        paths[kind] = str(save_checkpoint(tmp_path / f"{kind}.pt", module, meta))
    config = build_config("smoke")
    spec = EvalSpec(explorer="ppo", discriminator="cnn", objects="reference", noise=config.world.sensor_noise,
                    trials=TRIALS, seed=config.evaluator.seed, explorer_checkpoint=paths["explorer"],
                    discriminator_checkpoint=paths["discriminator"],
                    threshold=config.episode.confidence_threshold, max_actions=config.world.max_actions,
                    workers=1, envs_per_worker=3, sample_pictures=0, device="cpu")
    return evaluate(spec)


def test_evaluator_evaluates_newest_weights_like_tandem_eval(tmp_path, zenoh_router, zenoh_session, run_keys, served):
    explorer_server, discriminator_server, watcher = served
    started = time.time() - 600.0  # the run began ten minutes ago
    # `tandem record` into a log directory, as `tandem train` runs it
    record_config = build_config("smoke", overrides=[f"transport.router={zenoh_router.endpoint}",
                                                     f"transport.run={run_keys.run}"])
    stop_record, record_ready = threading.Event(), threading.Event()
    recorder = threading.Thread(target=record, args=(record_config, tmp_path / "tb", stop_record),
                                kwargs={"interval": 0.5, "flush_secs": 1.0, "ready": record_ready}, daemon=True)
    recorder.start()
    assert record_ready.wait(30)
    evaluator = None
    try:
        evaluator = start_evaluator(zenoh_router.endpoint, run_keys.run, "--started", repr(started))
        fields = watcher.wait_for(lambda f: f["state"] == "waiting for weights", 30)
        assert fields["evaluations"] == 0 and "greedy_success" not in fields
        # Its priority is lowered by evaluator.nice (capped at 19, the lowest).
        assert psutil.Process(evaluator.pid).nice() == min(19, os.nice(0) + build_config("smoke").evaluator.nice)

        explorer, discriminator = networks(1)
        publish(explorer_server, explorer, 1)
        publish(discriminator_server, discriminator, 1)
        fields = watcher.wait_for(lambda f: f["evaluations"] >= 1, 120)
        expected = eval_here(tmp_path / "v1", explorer, discriminator)
        assert fields["explorer_version"] == 1 and fields["discriminator_version"] == 1
        assert fields["greedy_success"] == round(expected["success_rate"], 4)
        assert fields["greedy_actions"] == round(expected["actions_mean"], 2)
        assert fields["greedy_explored"] == round(expected["explored_mean"], 2)
        assert fields["trials"] == TRIALS and fields["seed"] == 0
        assert fields["elapsed_s"] >= 600.0
        assert fields["weights_rejected"] == {"explorer": 0, "discriminator": 0}

        # A newer explorer: evaluated with the same discriminator.
        explorer2, _ = networks(2)
        publish(explorer_server, explorer2, 2)
        fields = watcher.wait_for(lambda f: f["evaluations"] >= 2, 120)
        assert fields["explorer_version"] == 2 and fields["discriminator_version"] == 1
        expected = eval_here(tmp_path / "v2", explorer2, discriminator)
        assert fields["greedy_actions"] == round(expected["actions_mean"], 2)

        # `tandem metrics` shows it
        result = subprocess.run(
            [sys.executable, "-m", "common.cli", "metrics", "--connect", zenoh_router.endpoint, "--run",
             run_keys.run, "--once", "--json", "--seconds", "2"],
            cwd=REPO_ROOT, capture_output=True, text=True, timeout=60,
            env={**os.environ, "PYTHONPATH": str(REPO_ROOT)})
        assert result.returncode == 0, result.stderr
        shown = json.loads(result.stdout)["summary"]["evaluator"]
        assert shown["alive"] is True and shown["id"] == "e1"
        assert shown["explorer_version"] == 2 and shown["discriminator_version"] == 1
        assert shown["greedy_success"] == fields["greedy_success"] and shown["trials"] == TRIALS

        # Weights of another architecture, undecodable weights and garbage notices are counted,
        # and it carries on with the next good ones.
        explorer_server.publish(state_dict_to_bytes(build_explorer("tiny")), version=3, arch="paper",
                                object_set="reference", num_classes=NUM_CLASSES)
        discriminator_server.publish(b"not weights", version=2, arch="tiny", object_set="reference",
                                     num_classes=NUM_CLASSES)
        noise = notice_publisher(zenoh_session, run_keys.weights_notice("discriminator"))  # a notice's QoS
        noise.put(b"\x00garbage", attachment=b"{not json")
        noise.undeclare()
        fields = watcher.wait_for(lambda f: f["weights_rejected"] == {"explorer": 1, "discriminator": 1}
                                  and f["weights_clients"]["discriminator"]["notices_rejected"] >= 1, 30)
        assert fields["explorer_version"] == 2 and fields["evaluations"] == 2
        explorer4, discriminator4 = networks(4)
        publish(explorer_server, explorer4, 4)
        publish(discriminator_server, discriminator4, 3)
        fields = watcher.wait_for(lambda f: f["explorer_version"] == 4 and f["discriminator_version"] == 3, 120)
        assert fields["greedy_actions"] == round(eval_here(tmp_path / "v4", explorer4, discriminator4)["actions_mean"], 2)
        assert fields["evaluation_errors"] == 0
        assert evaluator.stop() == 0
        assert "Traceback" not in evaluator.text()

        # `tandem record` wrote each evaluation once (the last one may still have been in flight)
        stop_record.set()
        recorder.join(30)
        points = greedy_points(read_scalars(tmp_path / "tb"))
        versions = [(p["explorer_version"], p["discriminator_version"]) for p in points]
        # explorer v4 and discriminator v3 were published one after the other: either may come first
        assert versions[:2] == [(1, 1), (2, 1)] and set(versions[2:]) <= {(2, 3), (4, 1), (4, 3)}, versions
        assert versions == sorted(set(versions)), versions  # each pair once, in order
        assert all(p["minutes"] >= 10.0 for p in points)
    finally:
        stop_record.set()
        if evaluator is not None:
            evaluator.kill_quietly()


def test_evaluator_stops_cleanly_in_the_middle_of_an_evaluation(zenoh_router, run_keys, served):
    explorer_server, discriminator_server, watcher = served
    evaluator = None
    try:
        # Many long trials: an untrained pair rarely stops before the action limit.
        evaluator = start_evaluator(zenoh_router.endpoint, run_keys.run, "--set", "evaluator.trials=5000",
                                    "--set", "world.max_actions=2000")
        explorer, discriminator = networks(3)
        publish(explorer_server, explorer, 1)
        publish(discriminator_server, discriminator, 1)
        fields = watcher.wait_for(lambda f: f["state"] == "evaluating", 60)
        assert fields["evaluations"] == 0
        assert evaluator.stop() == 0  # within ServiceProcess's 10 s
        assert "Traceback" not in evaluator.text()
    finally:
        if evaluator is not None:
            evaluator.kill_quietly()


def sure_of_one_object(seed: int):
    """A discriminator confident of object 0 on any grid: every episode ends at its first judgement."""
    _, discriminator = networks(seed)
    last = [module for module in discriminator.modules() if isinstance(module, torch.nn.Linear)][-1]
    with torch.no_grad():
        last.weight.zero_()
        last.bias.fill_(-20.0)
        last.bias[0] = 20.0
    return discriminator


def test_a_long_evaluation_is_given_up_for_newer_weights_but_never_two_in_a_row(zenoh_router, run_keys, served):
    explorer_server, discriminator_server, watcher = served
    evaluator = None

    def evaluating_newest(discriminator_version: int) -> dict:
        return watcher.wait_for(lambda f: f["newest_discriminator_version"] == discriminator_version
                                and f["state"] == "evaluating" and (f["evaluating_for_s"] or 0) > 0, 60)

    try:
        # An untrained pair rarely stops before the action limit: each of its evaluations is long.
        evaluator = start_evaluator(zenoh_router.endpoint, run_keys.run, "--set", "evaluator.trials=60",
                                    "--set", "world.max_actions=2000", "--set", "evaluator.give_up_after=1")
        explorer, _ = networks(5)
        publish(explorer_server, explorer, 1)
        publish(discriminator_server, networks(6)[1], 1)
        evaluating_newest(1)
        # Newer weights: the long evaluation is given up, and the newest pair (quick) evaluated.
        publish(discriminator_server, sure_of_one_object(7), 2)
        fields = watcher.wait_for(lambda f: f["evaluations"] >= 1, 120)
        assert fields["evaluations_given_up"] == 1
        assert (fields["explorer_version"], fields["discriminator_version"]) == (1, 2)
        assert fields["greedy_actions"] == 1.0  # every trial ended at its first judgement
        # A finished evaluation lets the next long one be given up again ...
        publish(discriminator_server, networks(8)[1], 3)
        evaluating_newest(3)
        publish(discriminator_server, networks(9)[1], 4)
        fields = watcher.wait_for(lambda f: f["evaluations_given_up"] >= 2, 60)
        assert fields["evaluations"] == 1
        evaluating_newest(4)
        # ... but not two in a row: v4's evaluation runs on although v5 waits.
        publish(discriminator_server, sure_of_one_object(10), 5)
        watcher.wait_for(lambda f: f["newest_discriminator_version"] == 5, 30)
        time.sleep(3.0)  # three times evaluator.give_up_after
        fields = watcher.wait_for(lambda f: f["newest_discriminator_version"] == 5, 30)
        assert fields["evaluations_given_up"] == 2 and fields["evaluations"] == 1 and fields["state"] == "evaluating"
        assert evaluator.stop() == 0
        text = evaluator.text()
        assert text.count("giving up the evaluation of explorer v1 + discriminator v") == 2, text[-3000:]
        assert "Traceback" not in text
    finally:
        if evaluator is not None:
            evaluator.kill_quietly()


def test_the_evaluator_judges_with_what_ends_the_actors_episodes():
    from services.evaluator.main import evaluated_methods

    assert evaluated_methods(build_config("fast")) == ("ppo", "cnn")
    assert evaluated_methods(build_config("ppo-icp")) == ("ppo", "icp")
    assert evaluated_methods(build_config("fixed-edge")) == ("edge", "cnn")
    assert evaluated_methods(build_config("all-in-one")) == ("all-in-one", "none")
