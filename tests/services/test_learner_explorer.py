"""The explorer learner service end to end: a real actor feeds a real buffer, the learner pulls.

Router, buffer, actor and learner are real processes (smoke preset). The test stands in for the
discriminator learner with a real `WeightsServer` (and, for the alternating schedule, the phase
messages of `common.transport.schedule`), and watches weights notices and metrics.
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import pytest

from common.nets.checkpoint import load_checkpoint, state_dict_to_bytes
from common.sim.grid import CURRENT, GRID_SHAPE, UNEXPLORED
from common.nets.networks import build_discriminator
from common.transport.phase_watcher import PhaseWatcher
from common.transport.schedule import (
    DISCRIMINATOR,
    Phase,
    PhaseBroadcaster,
    discriminator_phase,
    explorer_phase,
    parse_phase,
    phase_key,
)
from common.transport.pubsub import MessagePublisher
from common.transport.session import open_session
from common.transport.weights_server import WeightsServer
from common.transport.messages import Control, Segment, SegmentReply, WeightsNotice
from tests.services.actor_helpers import (
    Collector,
    MetricsWatch,
    start_actor,
    start_buffer,
    start_explorer_learner,
    start_together,
    stop_all,
)
from tests.zenoh_fixtures import learner_session, run_keys, zenoh_router, zenoh_session  # noqa: F401

NUM_CLASSES = 10
SERVICE = "learner-explorer"


def decode_with_sender(payload: bytes, attachment: bytes) -> tuple[str, Phase]:
    """A phase message as (the sender it names, the phase): only the test knows who sent what."""
    control = Control.decode(payload, attachment)
    return control.sender, parse_phase(control)


def publish_discriminator(server: WeightsServer, version: int) -> None:
    server.publish(state_dict_to_bytes(build_discriminator("tiny", NUM_CLASSES)), version=version, arch="tiny",
                   object_set="reference", num_classes=NUM_CLASSES)


def test_learner_trains_on_actor_segments_checkpoints_on_sigterm_and_resumes(
        zenoh_router, zenoh_session, run_keys, tmp_path: Path, learner_session):
    endpoint, checkpoints = zenoh_router.endpoint, str(tmp_path / "checkpoints")
    notices = Collector(zenoh_session, run_keys.weights_notice("explorer"), WeightsNotice.decode)
    metrics = MetricsWatch(zenoh_session, run_keys, SERVICE)
    discriminator = WeightsServer(learner_session("discriminator"), run_keys, "discriminator", "test-discriminator")
    buffer = actor = learner = None
    try:
        buffer, learner, actor = start_together(
            lambda: start_buffer(endpoint, run_keys, "buf", checkpoints),
            lambda: start_explorer_learner(endpoint, run_keys, "ppo", checkpoints,
                                           "--set", "learner.checkpoint_interval=2"),
            lambda: start_actor(endpoint, run_keys, "act", "--envs", "4"),  # 4 envs x 32 steps: one PPO batch
        )

        # No discriminator version yet: no explorer weights either (actors random-walk).
        fields = metrics.wait_for("ppo", lambda f: f.get("uptime_s", 0) > 1.0, 10)
        assert fields is not None and fields["waiting_for_discriminator"] and fields["version"] == 0
        assert not notices.items

        publish_discriminator(discriminator, 1)
        assert notices.wait_for(lambda items: any(n.version == 1 for n in items), 10), "no explorer v1"
        # Segments flow actor -> buffer -> learner; every update is a new, larger version.
        fields = metrics.wait_for("ppo", lambda f: f["version"] >= 5, 40)
        assert fields is not None, metrics.latest("ppo")
        versions = [n.version for n in notices.items]
        assert versions == sorted(versions) and versions[-1] >= 4
        assert fields["updates"] >= 4 and fields["env_steps"] >= 4 * 128
        assert fields["policy_lag_max"] is not None and 0 <= fields["policy_lag_max"] <= 2
        for name in ("policy_loss", "value_loss", "entropy", "approx_kl", "clipfrac", "explained_variance"):
            assert isinstance(fields[name], float), name
        assert 0 < fields["learning_rate"] <= 1e-3
        assert fields["published_version"] == fields["version"]

        # Periodic checkpoints (every 2 s here) ...
        assert metrics.wait_for("ppo", lambda f: f["checkpoints"] >= 1, 5)
        assert (Path(checkpoints) / "explorer.pt").is_file()
        # ... and on SIGTERM a final one within 10 s, with the version reached.
        started = time.monotonic()
        assert learner.stop(timeout=10) == 0
        assert time.monotonic() - started < 10
        path = Path(checkpoints) / "explorer.pt"
        assert path.is_file()
        _, saved, _ = load_checkpoint(path)
        last_published = max(n.version for n in notices.items)
        assert saved.version == last_published and saved.steps >= 4 * 128
        learner = None

        # A restart resumes: the saved version is published at once, and training continues above it.
        count_before = len(notices.items)
        learner = start_explorer_learner(endpoint, run_keys, "ppo", checkpoints)
        assert notices.wait_for(lambda items: any(n.version == saved.version for n in items[count_before:]), 5)
        fields = metrics.wait_for("ppo", lambda f: f.get("resumed") and f["version"] >= saved.version + 1, 30)
        assert fields is not None, metrics.latest("ppo")
        assert fields["env_steps"] > saved.steps  # lr annealing continues from the checkpoint's steps
        assert min(n.version for n in notices.items[count_before:]) >= saved.version
    finally:
        stop_all(learner, actor, buffer)
        for thing in (notices, metrics, discriminator):
            thing.close()


def synthetic_segment(explorer_version: int, steps: int = 32, envs: int = 4) -> Segment:
    """A valid segment as an actor would send it (blank grids with the finger in a corner)."""
    obs = np.full((steps, envs, *GRID_SHAPE), UNEXPLORED, np.uint8)
    obs[:, :, 0, 0, 0] = CURRENT
    shape = (steps, envs)
    return Segment(obs=obs, actions=np.zeros(shape, np.int8), logprobs=np.full(shape, -1.386, np.float32),
                   values=np.zeros(shape, np.float32), rewards=np.zeros(shape, np.float32),
                   dones=np.zeros(shape, bool), bootstrap_values=np.zeros(envs, np.float32),
                   bootstrap_dones=np.zeros(envs, bool), explorer_version=explorer_version, discriminator_version=1)


def test_segments_never_move_the_learners_version(zenoh_router, zenoh_session, run_keys, tmp_path: Path,
                                                  learner_session):
    """Issue 20, attack 2: a segment claiming a version ahead (a crashed run's actors, or a lie)
    used to make the learner adopt that version and publish (one took it from v1,022 to
    v101,020). Data never moves a learner's version: such segments are refused and counted."""
    endpoint, checkpoints = zenoh_router.endpoint, str(tmp_path / "checkpoints")
    notices = Collector(zenoh_session, run_keys.weights_notice("explorer"), WeightsNotice.decode)
    metrics = MetricsWatch(zenoh_session, run_keys, SERVICE)
    discriminator = WeightsServer(learner_session("discriminator"), run_keys, "discriminator", "test-discriminator")
    segments = MessagePublisher(zenoh_session, run_keys.segments, "old-actor")
    buffer = learner = None
    try:
        buffer, learner = start_together(
            lambda: start_buffer(endpoint, run_keys, "buf", checkpoints),
            lambda: start_explorer_learner(endpoint, run_keys, "ppo", checkpoints),
        )
        publish_discriminator(discriminator, 1)
        assert notices.wait_for(lambda items: any(n.version == 1 for n in items), 10)
        for claimed in (9, 1 + 99_999):
            segments.publish(synthetic_segment(claimed))
        fields = metrics.wait_for("ppo", lambda f: f["segments_rejected_by_reason"]["foreign_version"] >= 2, 20)
        assert fields is not None, metrics.latest("ppo")
        assert fields["updates"] == 0 and fields["version"] == 1 and fields["published_version"] == 1
        assert max(n.version for n in notices.items) == 1
        # Segments of its own version train as usual, and the version moves by updates only.
        for _ in range(2):
            segments.publish(synthetic_segment(1))
        fields = metrics.wait_for("ppo", lambda f: f["updates"] >= 1, 20)
        assert fields is not None and fields["version"] == 1 + fields["updates"] and fields["policy_lag_max"] <= 1
    finally:
        stop_all(learner, buffer)
        for thing in (segments, notices, metrics, discriminator):
            thing.close()


def test_alternating_schedule_trains_one_iteration_per_explorer_phase(
        zenoh_router, zenoh_session, run_keys, tmp_path: Path, learner_session):
    endpoint, checkpoints = zenoh_router.endpoint, str(tmp_path / "checkpoints")
    schedule = ["--set", "schedule.mode=alternating", "--set", "schedule.explorer_steps_per_iteration=512"]
    metrics = MetricsWatch(zenoh_session, run_keys, SERVICE)
    phases = PhaseWatcher(zenoh_session, run_keys, announcer="explorer")  # the learner's hand-overs
    # The test plays the discriminator learner, from its pinned session: the explorer learner
    # follows phases only as that session answers them.
    broadcaster = PhaseBroadcaster(learner_session("discriminator"), run_keys, "test-discriminator",
                                   kind="discriminator")
    discriminator = WeightsServer(learner_session("discriminator"), run_keys, "discriminator", "test-discriminator")
    buffer = actor = learner = None
    try:
        buffer, learner, actor = start_together(
            lambda: start_buffer(endpoint, run_keys, "buf", checkpoints, *schedule),
            lambda: start_explorer_learner(endpoint, run_keys, "ppo", checkpoints, *schedule),
            lambda: start_actor(endpoint, run_keys, "act", "--envs", "4", *schedule),
        )

        # Iteration 0: the discriminator is done with v1; the explorer trains 512 env steps on it.
        publish_discriminator(discriminator, 1)
        broadcaster.announce(explorer_phase(0, 1))
        handover = phases.wait_for(lambda p: p.phase == DISCRIMINATOR and p.iteration == 1, timeout=40)
        assert handover is not None, (phases.latest(), metrics.latest("ppo"))
        assert handover.discriminator_version == 1
        fields = metrics.wait_for("ppo", lambda f: f.get("completed_iteration") == 0, 5)
        assert fields is not None and fields["phase"] == "idle" and fields["updates"] >= 4
        version_after_0 = fields["version"]

        # Discriminator phase: the explorer waits (no updates) however many segments arrive.
        time.sleep(2.0)
        fields = metrics.latest("ppo")
        assert fields["version"] == version_after_0 and fields["iteration"] == 1

        # Iteration 1 against discriminator v2: only segments of actors running v2 count.
        publish_discriminator(discriminator, 2)
        broadcaster.announce(explorer_phase(1, 2))
        handover = phases.wait_for(lambda p: p.phase == DISCRIMINATOR and p.iteration == 2, timeout=40)
        assert handover is not None, (phases.latest(), metrics.latest("ppo"))
        fields = metrics.wait_for("ppo", lambda f: f.get("completed_iteration") == 1, 5)
        assert fields is not None and fields["version"] >= version_after_0 + 4
        # Segments of discriminator v1, queued in the buffer while the explorer idled, were refused.
        assert fields["segments_rejected_by_reason"]["wrong_discriminator"] >= 1
    finally:
        stop_all(learner, actor, buffer)
        for thing in (metrics, phases, broadcaster, discriminator):
            thing.close()


def test_a_forged_phase_moves_no_discriminator_version_and_the_schedule_goes_on(
        zenoh_router, zenoh_session, run_keys, tmp_path: Path, learner_session):
    """Issue 20, goal 1: phase messages are pub/sub, so any session may announce a phase. A forged
    ("explorer", i, v + 10^6) used to become the learner's discriminator version and the phase it
    trained in: no segment was of that version, the iteration never ended, and the genuine phase
    of the same order was ignored for good. Once the version was bound to the live source, a
    forgery naming the genuine current version and another iteration was still followed (the
    learner trained it as that iteration: the schedule skipped iterations). Now a phase counts
    only as the discriminator learner's pinned session answers it: the forgeries, from an
    attacker's own session (which also answers on the announcer's key) before and throughout the
    genuine phases, move nothing, are counted, and the learner trains the genuine iterations, in
    order."""
    endpoint, checkpoints = zenoh_router.endpoint, str(tmp_path / "checkpoints")
    schedule = ["--set", "schedule.mode=alternating", "--set", "schedule.explorer_steps_per_iteration=512"]
    ahead = 1_000_000
    metrics = MetricsWatch(zenoh_session, run_keys, SERVICE)
    # Every phase message, forged or not, with the sender it names (the learner's id is "ppo";
    # the test and the attacker both name "test-discriminator").
    announced = Collector(zenoh_session, phase_key(run_keys), decode_with_sender)
    # The test plays the discriminator learner, from its pinned session.
    broadcaster = PhaseBroadcaster(learner_session("discriminator"), run_keys, "test-discriminator",
                                   kind="discriminator")
    discriminator = WeightsServer(learner_session("discriminator"), run_keys, "discriminator", "test-discriminator")
    buffer = actor = learner = None

    def hand_overs() -> list[int]:
        """The iterations the learner handed over, each once, in the order first heard."""
        return list(dict.fromkeys(p.iteration for sender, p in announced.items
                                  if sender == "ppo" and p.phase == DISCRIMINATOR))

    def handed_over(iteration: int) -> bool:
        return announced.wait_for(lambda items: iteration in hand_overs(), 60)

    def refused(fields, reason: str) -> int:
        return (fields.get("phases_rejected_by_reason") or {}).get(reason, 0)

    with open_session("client", connect=[endpoint]) as rogue:
        forgeries = [PhaseBroadcaster(rogue, run_keys, "test-discriminator", kind="discriminator", interval=0.5)
                     for _ in range(3)]
        try:
            buffer, learner, actor = start_together(
                lambda: start_buffer(endpoint, run_keys, "buf", checkpoints, *schedule),
                lambda: start_explorer_learner(endpoint, run_keys, "ppo", checkpoints, *schedule),
                lambda: start_actor(endpoint, run_keys, "act", "--envs", "4", *schedule),
            )
            publish_discriminator(discriminator, 1)
            forgeries[0].announce(explorer_phase(0, 1 + ahead))
            forgeries[1].announce(explorer_phase(1, 2 + ahead))
            # The attack a version check alone let through: the genuine current version (v1, as
            # its source serves it), another iteration.
            forgeries[2].announce(explorer_phase(3, 1))
            fields = metrics.wait_for("ppo", lambda f: f.get("published_version") == 1, 30)
            assert fields is not None, metrics.latest("ppo")
            # Nothing announced by the discriminator learner yet: every forgery is unanswered, and
            # the rogue's replies on the announcer's key are not the learner's.
            fields = metrics.wait_for("ppo", lambda f: refused(f, "unanswered") >= 3
                                      and refused(f, "not_announcer") >= 1, 30)
            assert fields is not None, metrics.latest("ppo")
            assert fields["discriminator_version_seen"] == 1 and fields["phase"] == "idle", fields
            assert fields["completed_iteration"] == -1 and fields["iteration"] == 0, fields

            # Iteration 0, against discriminator v1 as its source serves it; the forgeries now
            # contradict what the discriminator learner announces.
            broadcaster.announce(explorer_phase(0, 1))
            assert handed_over(1), (announced.items[-5:], metrics.latest("ppo"))
            fields = metrics.wait_for("ppo", lambda f: f.get("completed_iteration") == 0
                                      and refused(f, "not_announced") >= 2, 10)
            assert fields is not None and fields["updates"] >= 4, metrics.latest("ppo")
            assert fields["discriminator_version_seen"] == 1
            version_after_0 = fields["version"]

            # Iteration 1: the genuine phase is followed although forgeries of its order and
            # above, one naming the genuine version v2, came first.
            forgeries[2].announce(explorer_phase(2, 2))
            publish_discriminator(discriminator, 2)
            broadcaster.announce(discriminator_phase(1, 1))  # the discriminator learner's own phase
            broadcaster.announce(explorer_phase(1, 2))
            assert handed_over(2), (announced.items[-5:], metrics.latest("ppo"))
            fields = metrics.wait_for("ppo", lambda f: f.get("completed_iteration") == 1, 10)
            assert fields is not None and fields["version"] >= version_after_0 + 4, fields
            # The forgery of the next iteration naming v2 goes on, and is refused again and again
            # after the hand-over (counted with the other forgery's refusals: a few more than two
            # of each): the learner idles, waiting for iteration 2.
            refused_then = refused(fields, "not_announced")
            fields = metrics.wait_for("ppo", lambda f: refused(f, "not_announced") >= refused_then + 6, 20)
            assert fields is not None, metrics.latest("ppo")
            assert fields["phase"] == "idle" and fields["completed_iteration"] == 1 and fields["iteration"] == 2
            assert hand_overs() == [1, 2], announced.items[-10:]
            assert fields["discriminator_version_seen"] == 2
            assert fields["phase_heard"]["discriminator_version"] == 2 and fields["phase_heard"]["iteration"] == 1
            # Refused for who said them, before their versions were even looked at: no forged
            # version reached the discriminator version gate as a claim.
            by_reason = fields["phases_rejected_by_reason"]
            assert by_reason["not_announced"] >= 2 and by_reason["not_announcer"] >= 1, by_reason
            assert fields["phases_rejected"] == sum(by_reason.values())
            assert fields["discriminator_version_gate"]["refused"]["unconfirmed"] == 0
            assert fields["discriminator_version_gate"]["version"] == 2
            # The genuine iterations ran in order, none skipped, none repeated, and the learner's
            # own hand-overs name only the genuine versions.
            assert hand_overs() == [1, 2], announced.items[-10:]
            assert {p.discriminator_version for sender, p in announced.items if sender == "ppo"} == {1, 2}
        finally:
            stop_all(learner, actor, buffer)
            for thing in (*forgeries, metrics, announced, broadcaster, discriminator):
                thing.close()


class _SegmentReplies:
    """Stands in for the service's SegmentClient: one request in flight, answered by the replies
    given in turn; records each request sent."""

    def __init__(self, *replies: SegmentReply) -> None:
        self.replies, self.asked, self.in_flight = list(replies), [], False
        self.sent = self.no_reply = self.refused = 0  # what the service's metrics read

    def request(self, max_segments: int, min_explorer_version: int) -> bool:
        if not self.in_flight:
            self.asked.append((max_segments, min_explorer_version))
            self.in_flight = True
            self.sent += 1
        return True

    def receive(self) -> SegmentReply:
        self.in_flight = False
        return self.replies.pop(0) if self.replies else SegmentReply(status="empty")

    def backoff_s(self, reply) -> float:
        return 0.0


class _Weights:
    """Stands in for the service's WeightsServer."""

    def publish(self, data, version, **notice) -> None:
        pass

    def latest(self):
        return None

    def stats(self) -> dict:
        return {}


def test_no_segment_behind_the_lag_allowed_at_update_time_is_trained_on(tmp_path: Path):
    """Without a session: the learner keeps only the PPO batch it is assembling (the buffer's
    segment table keeps the rest). Segments fresh when they came but stale once updates moved the
    version on, and segments of a reply asked for before an update, are refused: every update
    trains only on segments at most buffer.max_policy_lag behind the version it starts from."""
    from common.config.build import build_config
    from services.learner_explorer.main import ExplorerLearnerService

    config = build_config("smoke", overrides=[f"learner.checkpoint_dir={tmp_path}", "ppo.num_envs=4",
                                              "ppo.steps_per_env=32", "buffer.max_policy_lag=1"])
    service = ExplorerLearnerService(config, "e0")
    service.weights = _Weights()
    service.publish(bump=True)  # v1, as once the discriminator has a version
    trained: list[tuple[int, list[int]]] = []

    def update(segments, should_stop=None) -> dict:  # records, and moves the version as an update does
        trained.append((service.learner.version, [s.explorer_version for s in segments]))
        service.learner.bump_version()
        return {}

    service.learner.update = update
    service.segment_client = _SegmentReplies(  # one PPO batch (128 env steps) per segment
        SegmentReply(segments=[synthetic_segment(1), synthetic_segment(1), synthetic_segment(1)]),
        SegmentReply(segments=[synthetic_segment(1), synthetic_segment(2), synthetic_segment(3)]))
    for _ in range(8):  # the service's loop, without the session
        if service._steps_assembled() >= service.batch_steps:
            service._update()
        else:
            service._receive()
    assert trained == [(1, [1]), (2, [1]), (3, [2]), (4, [3])]
    assert all(version - ev <= 1 for version, evs in trained for ev in evs)
    # The third v1 went stale in the batch when v3 came; the fourth came stale (asked for at v1,
    # sent ahead of the first update, it arrived after the second).
    fields = service.collect_metrics()
    assert fields["segments_rejected_by_reason"]["stale"] == 2 and fields["segments_used"] == 4
    assert fields["policy_lag_max"] == 1 and fields["segments_queued"] == 0 and fields["version"] == 5
    assert fields["requests"] == 4
    # Each request asks only for what the batch lacks, none older than the lag allows at its version.
    assert service.segment_client.asked[1:] == [(1, 0), (1, 2), (1, 4)]


@pytest.mark.parametrize("module", ["services.learner_explorer.main", "services.learner_discriminator.main"])
def test_torch_threads_option_is_the_same_in_both_learners(module, capsys):
    """0 keeps torch's default in both learners; a negative count is refused by both, exit 2."""
    import argparse
    import importlib

    parser = argparse.ArgumentParser()
    importlib.import_module(module).add_arguments(parser)
    assert parser.parse_args([]).torch_threads == 1
    assert parser.parse_args(["--torch-threads", "0"]).torch_threads == 0
    for bad in ("-1", "two"):
        with pytest.raises(SystemExit) as exited:
            parser.parse_args(["--torch-threads", bad])
        assert exited.value.code == 2 and "must be a whole number >= 0" in capsys.readouterr().err
