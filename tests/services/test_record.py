"""`tandem record`: metrics to TensorBoard event files that EventAccumulator reads back, and plots."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time

import pytest

from common.transport.membership import declare_alive
from common.transport.pubsub import MetricsPublisher
from common.transport.weights_server import WeightsServer
from services.metrics.record import (
    START_FILE,
    EnvStepCounter,
    Recorder,
    aggregate_scalars,
    greedy_points,
    greedy_table,
    minutes_to_reach,
    plot_curves,
    plot_greedy,
    read_scalars,
    scalars_of,
)
from services.metrics.summary import summarize
from tests.zenoh_fixtures import (REPO_ROOT, ChildProcess, learner_session, run_keys, wait_for_subscribers,  # noqa: F401
                                  zenoh_router, zenoh_session)


def values(scalars, tag):
    return [value for _, _, value in scalars[tag]]


def test_scalars_of_names_every_numeric_field():
    scalars = scalars_of("actor", "a0", {
        "env_steps": 100, "pid": 1234, "ready": True, "name": "x", "nothing": None,
        "versions": {"explorer": 3, "discriminator": 4}, "list": [1, 2], "odd key/with*chars": 1.5,
    })
    assert scalars == {
        "actor/a0/env_steps": 100.0,
        "actor/a0/ready": 1.0,
        "actor/a0/versions/explorer": 3.0,
        "actor/a0/versions/discriminator": 4.0,
        "actor/a0/odd_key_with_chars": 1.5,
    }


def test_env_step_counter_survives_restarts():
    counter = EnvStepCounter()
    counter.observe("actor", "a", {"env_steps": 100})
    counter.observe("actor", "a", {"env_steps": 250})
    counter.observe("actor", "b", {"env_steps": 50})
    counter.observe("buffer", "0", {"env_steps": 10_000})  # not an actor
    counter.observe("actor", "a", {"env_steps": 30})  # restarted from zero
    assert counter.total == 250 + 50 + 30


def test_a_learners_report_of_its_own_version_gets_no_curve():
    """Issue 20, goal 4: any session may send metrics under a learner's name, so the fields where a
    learner reports its own version are claims; its version's curve is the confirmed aggregate."""
    scalars = scalars_of("learner-explorer", "0", {
        "version": 10**9, "published_version": 10**9, "weights_server": {"version": 10**9, "served": 3},
        "discriminator_version_seen": 4, "policy_loss": 0.5})
    assert scalars == {"learner-explorer/0/weights_server/served": 3.0,
                       "learner-explorer/0/discriminator_version_seen": 4.0, "learner-explorer/0/policy_loss": 0.5}
    scalars = scalars_of("learner-discriminator", "0", {"version": 10**9, "resumed_version": 10**9,
                                                        "weights": {"version": 10**9}, "loss": 0.25})
    assert scalars == {"learner-discriminator/0/loss": 0.25}


def test_the_versions_an_actor_or_the_evaluator_reports_holding_are_capped_or_left_out(tmp_path):
    """Issue 20, goal 1 on an open deployment: any session may publish metrics as an actor or the
    evaluator, so the versions they report holding get no per-service curve, and an evaluation's
    versions are written only up to the confirmed ones (none for a kind nothing confirmed)."""
    assert scalars_of("actor", "a0", {"explorer_version": 10**9, "discriminator_version": 10**9, "env_steps": 5}) \
        == {"actor/a0/env_steps": 5.0}
    assert "evaluator/0/explorer_version" not in scalars_of("evaluator", "0", {"explorer_version": 10**9})
    recorder = Recorder(tmp_path)
    forged = {"state": "waiting", "evaluations": 1, "greedy_success": 0.5, "explorer_version": 10**9,
              "discriminator_version": 10**9}
    recorder.record_message("evaluator", "0", forged, wall_time=recorder.start + 1, confirmed={"explorer": 7})
    recorder.close()
    scalars = read_scalars(tmp_path)
    assert values(scalars, "evaluator/explorer_version") == [7.0]
    assert "evaluator/discriminator_version" not in scalars
    assert values(scalars, "evaluator/greedy_success") == [0.5]


def test_recorder_writes_events_that_read_back(tmp_path):
    recorder = Recorder(tmp_path, flush_secs=1)
    start = recorder.start
    recorder.record_message("actor", "a0", {"env_steps": 1000, "success_rate": 0.25, "versions": {"explorer": 2}},
                            wall_time=start + 1.2)
    recorder.record_message("actor", "a0", {"env_steps": 2000, "success_rate": 0.5, "versions": {"explorer": 3}},
                            wall_time=start + 3.7)
    latest = {("actor", "a0"): {"fields": {"envs": 4, "steps_per_s": 250.0, "success_rate": 0.5,
                                           "episode_length": 33.0}, "time": start + 3.7, "received": start + 3.7},
              ("learner-discriminator", "0"): {"fields": {"version": 5, "loss": 0.9, "holdout_accuracy": 0.55},
                                               "time": start + 3.7, "received": start + 3.7}}
    summary = summarize(latest, versions={"discriminator": 5}, now=start + 4)
    assert aggregate_scalars(summary)["actors/success_rate"] == 0.5
    recorder.record_summary(summary, wall_time=start + 4.0)
    recorder.close()

    scalars = read_scalars(tmp_path)
    assert values(scalars, "actor/a0/env_steps") == [1000.0, 2000.0]
    assert [step for _, step, _ in scalars["actor/a0/env_steps"]] == [1, 3]  # seconds since start
    assert values(scalars, "actor/a0/versions/explorer") == [2.0, 3.0]
    assert values(scalars, "actors/success_rate") == [0.5]
    assert values(scalars, "actors/steps_per_s") == [250.0]
    assert values(scalars, "actors/envs") == [4.0]
    assert values(scalars, "learners/discriminator/accuracy") == [pytest.approx(0.55)]
    assert values(scalars, "learners/discriminator/loss") == [pytest.approx(0.9)]
    assert values(scalars, "versions/discriminator/published") == [5.0]
    assert values(scalars, "actors/env_steps_total") == [2000.0]

    # a restarted recorder continues the same clock and adds a second event file
    again = Recorder(tmp_path)
    assert again.start == pytest.approx(start)
    again.record_message("actor", "a0", {"env_steps": 3000}, wall_time=start + 10)
    again.close()
    assert values(read_scalars(tmp_path), "actor/a0/env_steps") == [1000.0, 2000.0, 3000.0]
    assert (tmp_path / START_FILE).is_file()


def test_an_unreadable_start_file_is_set_aside_and_the_recorder_starts(tmp_path):
    (tmp_path / START_FILE).write_bytes(b'{"start": 17')  # cut short
    recorder = Recorder(tmp_path, flush_secs=1)
    recorder.close()
    kept = list(tmp_path.glob(f"{START_FILE}.unreadable-*"))
    assert len(kept) == 1 and kept[0].read_bytes() == b'{"start": 17'
    again = Recorder(tmp_path)
    again.close()
    assert again.start == pytest.approx(recorder.start)  # a fresh file, read back


def test_env_steps_mode_uses_total_steps(tmp_path):
    recorder = Recorder(tmp_path, step_mode="env_steps")
    recorder.record_message("actor", "a", {"env_steps": 500})
    recorder.record_message("actor", "b", {"env_steps": 700})
    recorder.close()
    steps = [step for _, step, _ in read_scalars(tmp_path)["actor/b/env_steps"]]
    assert steps == [1200]
    with pytest.raises(ValueError):
        Recorder(tmp_path, step_mode="minutes")


def test_plot_curves_draws_a_png(tmp_path):
    recorder = Recorder(tmp_path / "tb")
    start = recorder.start
    for second in range(0, 600, 30):
        fields = {"success_rate": second / 1200, "episode_length": 300 - second / 4, "envs": 4}
        latest = {("actor", "a"): {"fields": fields, "received": start + second},
                  ("learner-discriminator", "0"): {"fields": {"loss": 2 - second / 600, "holdout_accuracy": second / 700},
                                                   "received": start + second},
                  ("learner-explorer", "0"): {"fields": {"policy_loss": 0.1, "value_loss": 1 / (1 + second)},
                                              "received": start + second}}
        recorder.record_summary(summarize(latest, now=start + second), wall_time=start + second)
    recorder.close()
    png = tmp_path / "docs" / "curves.png"
    drawn = plot_curves(tmp_path / "tb", png)
    assert png.is_file() and png.stat().st_size > 10_000
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    for tag in ("actors/success_rate", "actors/episode_length", "learners/discriminator/accuracy",
                "learners/discriminator/loss", "learners/explorer/loss", "learners/explorer/value_loss"):
        assert drawn[tag] == 20
    # an empty log directory still gives a picture (panels say "no data")
    empty = plot_curves(tmp_path / "nothing", tmp_path / "empty.png")
    assert empty == {} and (tmp_path / "empty.png").is_file()


def test_evaluations_are_written_once_and_plotted_against_minutes(tmp_path):
    recorder = Recorder(tmp_path / "tb")
    start = recorder.start

    def heartbeat(second, evaluations, success=None, elapsed=None, versions=(0, 0)):
        fields = {"state": "waiting", "evaluations": evaluations, "trials": 100}
        if success is not None:
            fields.update(greedy_success=success, greedy_actions=200 - 100 * success, greedy_explored=50.0,
                          explorer_version=versions[0], discriminator_version=versions[1], elapsed_s=elapsed,
                          eval_seconds=30.0)
        recorder.record_message("evaluator", "0", fields, wall_time=start + second,
                                confirmed={"explorer": 100, "discriminator": 100})

    heartbeat(5, 0)  # no evaluation yet: nothing under evaluator/
    heartbeat(130, 1, 0.5, 120.0, (3, 4))
    heartbeat(135, 1, 0.5, 120.0, (3, 4))  # the same evaluation again: not written twice
    heartbeat(250, 2, 0.85, 240.0, (6, 8))
    heartbeat(370, 3, 0.8, 360.0, (9, 12))
    # the run resumes: a new evaluator whose clock starts again; minutes go on from 6
    heartbeat(900, 1, 0.92, 60.0, (12, 15))
    heartbeat(1020, 2, 0.95, 180.0, (15, 18))  # exactly 0.95 (float32 in TensorBoard) reaches 0.95
    recorder.close()

    scalars = read_scalars(tmp_path / "tb")
    assert values(scalars, "evaluator/greedy_success") == pytest.approx([0.5, 0.85, 0.8, 0.92, 0.95])
    assert values(scalars, "evaluator/explorer_version") == [3.0, 6.0, 9.0, 12.0, 15.0]
    assert len(scalars["evaluator/0/evaluations"]) == 7  # every heartbeat, as for any service
    points = greedy_points(scalars)
    assert [p["minutes"] for p in points] == pytest.approx([2.0, 4.0, 6.0, 7.0, 9.0])
    assert [p["explorer_version"] for p in points] == [3.0, 6.0, 9.0, 12.0, 15.0]
    reached = minutes_to_reach(points)
    assert reached[0.8]["minutes"] == pytest.approx(4.0)
    assert reached[0.9]["minutes"] == pytest.approx(7.0)
    assert reached[0.95]["minutes"] == pytest.approx(9.0)
    assert reached[0.98] is None  # issue 18 asks for the minutes to 0.98 too; never reached here
    table = greedy_table(points)
    assert "| >= 0.8 | 4.0 | 6 | 8 | 115.0 |" in table and "| >= 0.95 | 9.0 | 15 | 18 |" in table
    assert "not reached (best 0.850)" in greedy_table(points[:3], (0.9,))

    png = tmp_path / "docs" / "greedy.png"
    assert plot_greedy(tmp_path / "tb", png) == points
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert plot_greedy(tmp_path / "nothing", tmp_path / "empty.png") == [] and (tmp_path / "empty.png").is_file()

    # the command: the picture and the table
    result = subprocess.run([sys.executable, "-m", "common.cli", "record", "--logdir", str(tmp_path / "tb"),
                             "--greedy", str(tmp_path / "cli.png")], cwd=REPO_ROOT, capture_output=True, text=True,
                            timeout=120, env={**os.environ, "PYTHONPATH": str(REPO_ROOT)})
    assert result.returncode == 0, result.stderr
    assert "greedy success of 5 evaluations" in result.stdout and "| >= 0.9 | 7.0 |" in result.stdout
    assert (tmp_path / "cli.png").is_file()


def test_record_service_against_a_router(tmp_path, zenoh_router, zenoh_session, run_keys, learner_session):  # noqa: F811
    logdir = tmp_path / "tb"
    recorder = ChildProcess(
        ["-m", "common.cli", "record", "--logdir", str(logdir), "--connect", zenoh_router.endpoint,
         "--run", run_keys.run, "--interval", "0.3", "--flush-secs", "1"],
        ready_text="tandem record ready", timeout=60,
    )
    token = declare_alive(zenoh_session, run_keys, "actor", "a7")
    actor = MetricsPublisher(zenoh_session, run_keys, "actor", "a7")
    learner = MetricsPublisher(zenoh_session, run_keys, "learner-explorer", "0")
    # The live explorer source serves v5; the learner's metrics go on to claim up to v11.
    source = WeightsServer(learner_session("explorer"), run_keys, "explorer", "0")
    source.publish(b"e", version=5, arch="tiny", object_set="reference", num_classes=10)
    try:
        # Pub/sub keeps no history: publish once the recorder's subscription has reached us.
        assert wait_for_subscribers(actor, 10) and wait_for_subscribers(learner, 10)
        published = []
        for index in range(12):
            steps = 100 * (index + 1)
            published.append(steps)
            actor.publish({"envs": 3, "env_steps": steps, "steps_per_s": 50.0 + index, "success_rate": 0.1 * index,
                           "weights_applied": {"explorer": index}})
            learner.publish({"version": index, "policy_loss": 0.5, "value_loss": 2.0})
            time.sleep(0.15)  # paced, so that the recorder's 0.3 s summaries fall between messages
        # Deliberately waited out: the recorder reports nothing until it exits, so the last messages
        # and one more summary after them (actors/env_steps_total reaching 1200) are given time.
        time.sleep(0.5)
        recorder.signal(signal.SIGINT)  # flushes and exits
        assert recorder.wait(20) == 0, "".join(recorder.output)
    finally:
        recorder.kill()
        actor.close()
        learner.close()
        source.close()
        token.undeclare()
    assert any("tandem record:" in line for line in recorder.output)
    scalars = read_scalars(logdir)
    assert values(scalars, "actor/a7/env_steps") == [float(s) for s in published]
    assert values(scalars, "actor/a7/weights_applied/explorer") == [float(i) for i in range(12)]
    assert values(scalars, "learner-explorer/0/value_loss") == [2.0] * 12
    assert max(values(scalars, "actors/steps_per_s")) == pytest.approx(61.0)
    assert values(scalars, "actors/alive")[-1] == 1.0
    assert max(values(scalars, "actors/env_steps_total")) == 1200.0
    # Issue 20, goal 4: only confirmed versions are written; a learner's own claim gets no curve.
    assert max(values(scalars, "learners/explorer/version")) == 5.0
    assert set(values(scalars, "versions/explorer/published")) == {5.0}
    assert "learner-explorer/0/version" not in scalars


def test_record_plot_command(tmp_path):
    import subprocess
    import sys

    from tests.zenoh_fixtures import REPO_ROOT

    recorder = Recorder(tmp_path)
    recorder.record_summary({"actors": {"success_rate": 0.3}}, wall_time=recorder.start + 5)
    recorder.close()
    result = subprocess.run([sys.executable, "-m", "common.cli", "record", "--logdir", str(tmp_path),
                             "--plot", str(tmp_path / "c.png")], cwd=REPO_ROOT, capture_output=True, text=True,
                            timeout=120)
    assert result.returncode == 0, result.stderr
    assert "actors/success_rate (1)" in result.stdout
    assert (tmp_path / "c.png").is_file()
