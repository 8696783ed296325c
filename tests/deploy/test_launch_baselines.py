"""`tandem train` for the paper's baselines (issue 8): the services each mode starts, and one short
real deployment per mode, with the router, buffer, the one learner it trains, an actor and the
evaluator, stopped with Ctrl-C."""

from __future__ import annotations

import uuid

import pytest

from common.training.actor_core import NO_WEIGHTS
from deploy.plan import LEARNER_OF_KIND, build_specs, resolve
from tests.deploy.test_launch import LauncherRun, _survivors, _wait
from tests.deploy.test_plan import parse
from tests.zenoh_fixtures import free_port

# Tiny settings: short episodes, small batches, frequent publications and evaluations. The
# evaluator runs at the actors' priority: at its default nice 10 beside a busy actor and learner,
# fixed-edge's 4 trials took 28 s of the test's 44. These tests check which services each mode
# runs; the evaluator's low priority is tests/deploy/test_launch.py's.
TINY = ["actor.num_envs=8", "world.max_actions=150", "actor.metrics_interval=1", "actor.publish_grids_every=64",
        "learner.publish_interval=2", "learner.checkpoint_interval=15", "buffer.min_size_to_sample=200",
        "buffer.capacity=50000", "discriminator.batch_size=64", "ppo.num_envs=8", "ppo.steps_per_env=16",
        "actor.segment_length=16", "evaluator.interval=5", "evaluator.trials=4", "evaluator.envs=4",
        "evaluator.nice=0"]

# preset -> (the learner it runs, the kind of weights it trains, what the evaluator plays)
MODES = {
    "fixed-edge": ("learner-discriminator", "discriminator", "edge + cnn"),
    "ppo-icp": ("learner-explorer", "explorer", "ppo + icp"),
    "all-in-one": ("learner-explorer", "explorer", "all-in-one + none"),
}


@pytest.mark.parametrize("preset", ["fixed-random", "fixed-not-go-back", "fixed-info-gain", "fixed-edge",
                                    "ppo-icp", "all-in-one", "fast"])
def test_each_mode_starts_only_the_learners_it_trains(preset, tmp_path):
    plan = resolve(parse("--preset", preset, "--actors", "1", "--logdir", str(tmp_path)))
    services = [spec.service for spec in build_specs(plan)]
    learners = [s for s in services if s.startswith("learner-")]
    if preset == "fast":
        assert learners == ["learner-discriminator", "learner-explorer"]  # the paper's co-training
    else:
        assert learners == [MODES.get(preset, ("learner-discriminator",))[0]]
    assert services.count("actor") == 1 and "evaluator" in services and "buffer" in services


@pytest.mark.timeout(240)
@pytest.mark.parametrize("preset", sorted(MODES))
def test_train_a_baseline_end_to_end(preset, tmp_path):
    from common.transport.session import open_session
    from common.transport.keys import Keys
    from services.metrics.watcher import MetricsWatcher

    learner, kind, method = MODES[preset]
    other = "explorer" if kind == "discriminator" else "discriminator"
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    run_name = f"{preset}-{uuid.uuid4().hex[:8]}"
    logdir = (tmp_path / "run").resolve()
    argv = ["--preset", preset, "--actors", "1", "--no-record", "--run", run_name, "--listen", endpoint,
            "--logdir", str(logdir), *[arg for setting in TINY for arg in ("--set", setting)]]
    run = LauncherRun(argv, tmp_path / "launcher.out")
    try:
        _wait(lambda: "services started" in run.text(), 120, "all services started", run, logdir)
        assert [p.cmdline()[3] for p in run.services(learner)] == [learner]
        assert not run.services(LEARNER_OF_KIND[other])
        with open_session("client", connect=[endpoint], wait=30.0) as session, \
                MetricsWatcher(session, Keys(run_name)) as watch:
            def trained():
                summary = watch.summary()
                used = summary["versions"][kind]["actors_min"]
                evaluator = summary["evaluator"] or {}
                return summary if used is not None and used >= 2 and (evaluator.get("evaluations") or 0) >= 1 \
                    else None

            summary = _wait(trained, 150, f"actors on {kind} v2+ and a greedy evaluation", run, logdir)
            assert summary["versions"][other]["actors_min"] in (None, NO_WEIGHTS)  # nothing publishes that kind
            buffer = next(r for r in summary["services"] if r["role"] == "buffer")
            if kind == "discriminator":  # a fixed explorer: labelled grids, no PPO segments
                assert (buffer.get("inserted") or 0) > 0 and not summary["actors"]["segments"]
            else:  # the explorer alone: segments, no grids (nothing would train on them)
                assert not buffer.get("inserted") and summary["actors"]["segments"]
            assert 0.0 <= summary["evaluator"]["greedy_success"] <= 1.0
            code, elapsed = run.interrupt(timeout=20)
        assert code == 0, run.text()[-3000:]
        assert not _survivors(run, logdir), _survivors(run, logdir)
        assert (logdir / "checkpoints" / f"{kind}.pt").is_file()
        assert not (logdir / "checkpoints" / f"{other}.pt").exists()
        assert f"{method}, 4 trials" in (logdir / "logs" / "evaluator.log").read_text()
    finally:
        run.kill()
