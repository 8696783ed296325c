"""The discriminator learner service against a real buffer process and router.

The test plays the actors (publishing labelled grids into the buffer) and, in alternating mode,
the explorer learner's side of the phase protocol (common.transport.schedule).
"""

from __future__ import annotations

import threading
import time

import pytest

from common.nets.checkpoint import load_checkpoint, load_state_dict_bytes
from common.nets.networks import build_discriminator
from common.transport.pubsub import MessagePublisher
from common.transport.messages import Control
from common.transport.phase_watcher import PhaseWatcher
from common.transport.schedule import (
    DISCRIMINATOR,
    EXPLORER,
    Phase,
    PhaseBroadcaster,
    discriminator_phase,
    explorer_phase,
    parse_phase,
    phase_key,
)
from common.transport.session import open_session
from common.transport.weights_client import WeightsClient
from tests.services.actor_helpers import Collector
from tests.services.helpers import Feeder, GridSource, MetricsWatcher, ServiceProcess
from tests.zenoh_fixtures import learner_session, run_keys, wait_until, zenoh_router, zenoh_session  # noqa: F401

pytestmark = pytest.mark.timeout(120)


def start(service: str, router, keys, checkpoint_dir, *extra: str) -> ServiceProcess:
    return ServiceProcess(service, router.endpoint, keys.run, "--metrics-interval", "0.3",
                          "--set", f"learner.checkpoint_dir={checkpoint_dir}", *extra)


def start_learner(router, keys, checkpoint_dir, *extra: str) -> ServiceProcess:
    return start("learner-discriminator", router, keys, checkpoint_dir, *extra)


class VersionLog:
    """Every discriminator version a WeightsClient fetched, in order."""

    def __init__(self, session, keys) -> None:
        self.versions: list[int] = []
        self.latest = None
        self._lock = threading.Lock()
        self.client = WeightsClient(session, keys, "discriminator", on_update=self._on, poll_interval=0.2)

    def _on(self, weights) -> None:
        with self._lock:
            self.versions.append(weights.notice.version)
            self.latest = weights

    def close(self) -> None:
        self.client.close()


def test_async_learner_publishes_versions_checkpoints_and_resumes(zenoh_router, zenoh_session, run_keys, tmp_path):
    checkpoints = tmp_path / "checkpoints"
    buffer = start("buffer", zenoh_router, run_keys, tmp_path / "buffer", "--no-persist")
    learner = None
    feeder = None
    try:
        learner = start_learner(zenoh_router, run_keys, checkpoints, "--set", "learner.publish_interval=1.0",
                                "--holdout-interval", "2", "--holdout-samples", "512")
        metrics = MetricsWatcher(zenoh_session, run_keys, "learner-discriminator")
        versions = VersionLog(zenoh_session, run_keys)
        metrics.wait_for(lambda f: f["version"] == 0, timeout=10)
        publisher = MessagePublisher(zenoh_session, run_keys.grids, "test-actor")
        feeder = Feeder(publisher, GridSource(), per_batch=128, interval=0.25)

        assert wait_until(lambda: len(versions.versions) >= 3, timeout=45, interval=0.1), versions.versions
        seen = list(versions.versions)
        assert seen[0] >= 1 and seen == sorted(set(seen)), seen
        weights = versions.latest
        assert weights.notice.arch == "tiny" and weights.notice.num_classes == 10
        assert weights.notice.object_set == "reference"
        load_state_dict_bytes(build_discriminator("tiny", 10), weights.data)  # the bytes are a loadable state dict
        fields = metrics.wait_for(lambda f: f["holdout_accuracy"] is not None and f["updates"] >= 20, timeout=30)
        assert fields["samples_seen"] == 64 * fields["updates"]
        assert fields["buffer_size"] > 0 and fields["loss"] is not None and fields["last_publish_time"]
        assert 0.0 <= fields["holdout_accuracy"] <= 1.0

        last_seen = versions.versions[-1]
        learner.stop()  # SIGTERM: publishes what trained since, checkpoints, exits within 10 s
        path = checkpoints / "discriminator.pt"
        assert path.is_file()
        _, saved, _ = load_checkpoint(path)
        assert saved.version >= last_seen and saved.kind == "discriminator" and saved.steps > 0
        versions.close()

        learner = start_learner(zenoh_router, run_keys, checkpoints, "--set", "learner.publish_interval=1.0")
        resumed = VersionLog(zenoh_session, run_keys)
        assert wait_until(lambda: resumed.versions, timeout=15, interval=0.05)
        assert resumed.versions[0] == saved.version  # the resumed weights, published at once
        fields = metrics.wait_for(lambda f: f["resumed"] and f["resumed_version"] == saved.version, timeout=10)
        assert fields["samples_seen"] >= saved.steps
        assert wait_until(lambda: resumed.versions[-1] > saved.version, timeout=30, interval=0.1), resumed.versions
        assert resumed.versions == sorted(set(resumed.versions))
        resumed.close()
        metrics.close()
    finally:
        if feeder is not None:
            feeder.stop()
        if learner is not None:
            learner.stop()
        buffer.stop()


def test_alternating_learner_follows_the_phase_protocol(zenoh_router, zenoh_session, run_keys, tmp_path,
                                                        learner_session):
    alternating = ["--set", "schedule.mode=alternating", "--set", "schedule.initial_random_grids=600",
                   "--set", "discriminator.epochs_per_iteration=2"]
    checkpoints = tmp_path / "checkpoints"
    buffer = start("buffer", zenoh_router, run_keys, tmp_path / "buffer", "--no-persist", *alternating)
    learner = None
    # The test plays the explorer learner, from its pinned session: the discriminator learner
    # follows hand-overs only as that session answers them.
    explorer = PhaseBroadcaster(learner_session("explorer"), run_keys, "test-explorer", kind="explorer")
    phases = PhaseWatcher(zenoh_session, run_keys, announcer="discriminator")  # what the learner announces
    try:
        learner = start_learner(zenoh_router, run_keys, checkpoints, *alternating)
        metrics = MetricsWatcher(zenoh_session, run_keys, "learner-discriminator")
        versions = VersionLog(zenoh_session, run_keys)
        source = GridSource()
        grids = MessagePublisher(zenoh_session, run_keys.grids, "test-actor")

        # Iteration 0 waits for the initial random buffer.
        first = phases.wait_for(lambda p: p.phase == DISCRIMINATOR, timeout=15)
        assert first.iteration == 0 and first.discriminator_version == 0
        grids.publish(source.batch(400))
        metrics.wait_for(lambda f: f["buffer_size"] == 400, timeout=10)
        time.sleep(1.0)
        assert phases.latest().phase == DISCRIMINATOR and not versions.versions
        grids.publish(source.batch(400))

        done = phases.wait_for(lambda p: p.phase == EXPLORER, timeout=30)
        assert done.iteration == 0 and done.discriminator_version == 1
        assert versions.client.wait(1, timeout=10) is not None
        fields = metrics.wait_for(lambda f: f["iterations_done"] == 1, timeout=10)
        assert len(fields["epoch_accuracies"]) == 2 and fields["phase"] == EXPLORER
        assert fields["updates"] == 2 * ((800 - fields["buffer_holdout_size"]) // 64)  # N_d epochs of train/batch
        heard = phases.heard
        assert wait_until(lambda: phases.heard >= heard + 2, timeout=5)  # re-published every second
        time.sleep(1.0)
        assert versions.versions == [1]  # frozen during the explorer phase

        explorer.announce(discriminator_phase(1, 1))  # the explorer finished iteration 0
        done = phases.wait_for(lambda p: p.phase == EXPLORER and p.iteration == 1, timeout=30)
        assert done.discriminator_version == 2
        learner.stop()
        assert load_checkpoint(checkpoints / "discriminator.pt")[1].version == 2

        # A restarted learner hears where the run is and keeps waiting for the explorer.
        learner = start_learner(zenoh_router, run_keys, checkpoints, *alternating)
        resumed = VersionLog(zenoh_session, run_keys)
        assert resumed.client.wait(2, timeout=15) is not None
        metrics.wait_for(lambda f: f["resumed_version"] == 2 and f["phase"] == EXPLORER and f["iteration"] == 1,
                         timeout=15)
        explorer.announce(discriminator_phase(2, 2))
        done = phases.wait_for(lambda p: p.phase == EXPLORER and p.iteration == 2, timeout=30)
        assert done.discriminator_version == 3
        assert resumed.client.wait(3, timeout=10) is not None
        versions.close()
        resumed.close()
        metrics.close()
        grids.close()
    finally:
        explorer.close()
        phases.close()
        if learner is not None:
            learner.stop()
        buffer.stop()


def decode_with_sender(payload: bytes, attachment: bytes) -> tuple[str, Phase]:
    """A phase message as (the sender it names, the phase): only the test knows who sent what."""
    control = Control.decode(payload, attachment)
    return control.sender, parse_phase(control)


def test_forged_phases_neither_hide_the_hand_over_nor_move_the_iteration(
        zenoh_router, zenoh_session, run_keys, tmp_path, learner_session):
    """Issue 20, goal 1: anyone may publish a phase message. A forged ("explorer", i + 1, v + 10^6)
    used to become the latest phase this learner heard, so the explorer's genuine hand-over
    ("discriminator", i + 1), which orders below it, was ignored and the schedule froze for good;
    a forged ("discriminator", 5, v + 10^6) made it run iteration 5. Once hand-overs had to name a
    version it published, a forged ("discriminator", j, v) naming one still made it run iteration
    j early (the schedule skipped iterations). It now follows only hand-overs as the explorer
    learner's pinned session answers them, naming a version it published, and counts the others;
    the attacker's session also answers on the explorer's announcer key, and is refused."""
    alternating = ["--set", "schedule.mode=alternating", "--set", "schedule.initial_random_grids=600",
                   "--set", "discriminator.epochs_per_iteration=1"]
    ahead = 1_000_000
    buffer = start("buffer", zenoh_router, run_keys, tmp_path / "buffer", "--no-persist", *alternating)
    learner = None
    # The test plays the explorer learner, from its pinned session.
    explorer = PhaseBroadcaster(learner_session("explorer"), run_keys, "test-explorer", kind="explorer")
    # Every phase message, forged or not, with the sender it names: the test and the attacker
    # both name "test-explorer", so the others are the learner's.
    announced = Collector(zenoh_session, phase_key(run_keys), decode_with_sender)

    def learners(phase: str) -> list[tuple[int, int]]:
        """(iteration, version) of each phase of this kind the learner announced, each once, in order."""
        return list(dict.fromkeys((p.iteration, p.discriminator_version) for sender, p in announced.items
                                  if sender != "test-explorer" and p.phase == phase))

    def learner_announced(phase: str, iteration: int, version: int, timeout: float) -> bool:
        return announced.wait_for(lambda items: (iteration, version) in learners(phase), timeout)

    def refused(fields, reason: str) -> int:
        return (((fields.get("phase_heard") or {}).get("rejected_by_reason")) or {}).get(reason, 0)

    with open_session("client", connect=[zenoh_router.endpoint]) as rogue:
        forgeries = [PhaseBroadcaster(rogue, run_keys, "test-explorer", kind="explorer", interval=0.3)
                     for _ in range(3)]
        try:
            learner = start_learner(zenoh_router, run_keys, tmp_path / "checkpoints", *alternating)
            metrics = MetricsWatcher(zenoh_session, run_keys, "learner-discriminator")
            grids = MessagePublisher(zenoh_session, run_keys.grids, "test-actor")
            assert learner_announced(DISCRIMINATOR, 0, 0, 15), announced.items[-5:]
            source = GridSource()
            for _ in range(2):
                grids.publish(source.batch(400))
            assert learner_announced(EXPLORER, 0, 1, 60), announced.items[-5:]

            forgeries[0].announce(explorer_phase(1, 1 + ahead))
            forgeries[1].announce(discriminator_phase(5, 1 + ahead))
            # The attack a version check alone let through: v1, which it published, and an
            # iteration the explorer never handed over. The explorer learner has announced
            # nothing yet: unanswered, and the rogue's replies are not the explorer learner's.
            forgeries[2].announce(discriminator_phase(3, 1))
            fields = metrics.wait_for(lambda f: refused(f, "unanswered") >= 2 and refused(f, "not_announcer") >= 1,
                                      timeout=10)
            assert fields["phase"] == EXPLORER and fields["iteration"] == 0, fields
            explorer.announce(discriminator_phase(1, 1))  # the explorer finished iteration 0
            assert learner_announced(EXPLORER, 1, 2, 60), announced.items[-5:]
            fields = metrics.wait_for(lambda f: f["iterations_done"] == 2, timeout=10)
            assert fields["iteration"] == 1 and fields["version"] == 2

            # While the explorer trains iteration 1, a forged hand-over of iteration 2 naming v2
            # (published, current) is refused again and again: not what the explorer announces.
            # (Counted with the other forgery's refusals: a few more than two of each.)
            forgeries[2].announce(discriminator_phase(2, 2))
            refused_then = refused(fields, "not_announced")
            fields = metrics.wait_for(lambda f: refused(f, "not_announced") >= refused_then + 6, timeout=20)
            assert fields["phase"] == EXPLORER and fields["iteration"] == 1 and fields["iterations_done"] == 2, fields
            assert all(iteration < 2 for iteration, _ in learners(DISCRIMINATOR)), learners(DISCRIMINATOR)
            explorer.announce(discriminator_phase(2, 2))  # the genuine hand-over of iteration 2
            assert learner_announced(EXPLORER, 2, 3, 60), announced.items[-5:]
            fields = metrics.wait_for(lambda f: f["iterations_done"] == 3, timeout=10)
            assert fields["iteration"] == 2 and fields["version"] == 3

            # The genuine iterations ran in order, each once, none early.
            assert learners(DISCRIMINATOR) == [(0, 0), (1, 1), (2, 2)], announced.items[-10:]
            assert learners(EXPLORER) == [(0, 1), (1, 2), (2, 3)], announced.items[-10:]
            by_reason = fields["phase_heard"]["rejected_by_reason"]
            assert by_reason["not_announced"] >= 2 and by_reason["not_announcer"] >= 1, by_reason
            assert fields["phases_rejected"] == sum(by_reason.values())
            grids.close()
            metrics.close()
        finally:
            for thing in (*forgeries, explorer, announced):
                thing.close()
            if learner is not None:
                learner.stop()
            buffer.stop()


def test_killed_learner_never_reuses_a_published_version(zenoh_router, zenoh_session, run_keys, tmp_path):
    checkpoints = tmp_path / "checkpoints"
    buffer = start("buffer", zenoh_router, run_keys, tmp_path / "buffer", "--no-persist")
    learner = None
    feeder = None
    try:
        # Checkpoints far apart: SIGKILL lands after publications the checkpoint does not know.
        learner = start_learner(zenoh_router, run_keys, checkpoints, "--set", "learner.publish_interval=0.5",
                                "--set", "learner.checkpoint_interval=600")
        versions = VersionLog(zenoh_session, run_keys)
        feeder = Feeder(MessagePublisher(zenoh_session, run_keys.grids, "test-actor"), GridSource(),
                        per_batch=128, interval=0.25)
        assert wait_until(lambda: versions.versions and versions.versions[-1] >= 2, timeout=45, interval=0.1)
        learner.kill()
        last_seen = versions.versions[-1]
        versions.close()
        assert not (checkpoints / "discriminator.pt").exists()  # no checkpoint yet, only publications

        learner = start_learner(zenoh_router, run_keys, checkpoints)
        resumed = VersionLog(zenoh_session, run_keys)
        assert wait_until(lambda: resumed.versions, timeout=15, interval=0.05)
        assert resumed.versions[0] > last_seen, (resumed.versions, last_seen)
        resumed.close()
    finally:
        if feeder is not None:
            feeder.stop()
        if learner is not None:
            learner.stop()
        buffer.stop()


class _TableClient:
    """Stands in for the service's SampleClient: replies straight from a grid table, as the buffer does."""

    def __init__(self, table, refuse_first: int = 0) -> None:
        self.table, self.refuse, self.asked = table, refuse_first, []

    def fetch_samples(self, n, split="train", *, prefetch=None, seed=None):
        self.asked.append((n, split, prefetch))
        if self.refuse > 0:
            self.refuse -= 1
            return self.table.refusal("not_ready", "wait", split)
        return self.table.sample(n, split, seed=seed)

    def backoff_s(self, reply) -> float:
        return 0.1


class _Recorder:
    def __init__(self) -> None:
        self.items = []

    def announce(self, phase) -> None:
        self.items.append(phase)

    def publish(self, data, version, **notice) -> None:
        self.items.append(version)

    def latest(self):
        return self.items[-1] if self.items else None


def test_the_service_runs_the_shared_iteration_on_what_the_buffer_sends(tmp_path):
    """Without a session: one alternating iteration of the service is a DiscriminatorIteration
    over the buffer's replies (requests of up to learner.fetch_grids grids, a refusal asked again),
    then the weights are published as v1 and the explorer's phase announced."""
    from types import SimpleNamespace

    from common.config.build import build_config
    from common.replay.grid_table import GridTable
    from services.learner_discriminator.main import DiscriminatorLearnerService

    config = build_config("smoke", overrides=[
        f"learner.checkpoint_dir={tmp_path}", "schedule.mode=alternating", "schedule.initial_random_grids=600",
        "discriminator.epochs_per_iteration=2", "learner.fetch_grids=256"])
    table = GridTable(config, SimpleNamespace(num_classes=10, spec="reference"), seed=0)  # alternating: unlimited
    table.insert(GridSource().batch(800))
    service = DiscriminatorLearnerService(config, "d0")
    service.weights, service.broadcaster = _Recorder(), _Recorder()
    service.train_client, service.holdout_client = _TableClient(table, refuse_first=2), _TableClient(table)
    assert service._iteration(0) is True
    train = table.split_size("train")
    steps = train // 64
    assert service.learner.trainer.updates == 2 * steps and service.learner.version == 1
    assert service.weights.items == [1] and service.iterations_done == 1
    assert [(p.phase, p.iteration, p.discriminator_version) for p in service.broadcaster.items] == [
        (DISCRIMINATOR, 0, 0), (EXPLORER, 0, 1)]
    asked = [n for n, split, _ in service.train_client.asked if n > 1]
    assert sum(asked) == 2 * steps * 64 + 256 and max(asked) == 256  # 4 batches a request; the refused one again
    assert len(service.iteration.accuracies) == 2 and service.holdout_accuracy == max(service.iteration.accuracies)
    assert service.holdout_client.asked == [(service.eval_samples, "holdout", None)]  # once per iteration
    assert (tmp_path / "discriminator.pt").is_file()
