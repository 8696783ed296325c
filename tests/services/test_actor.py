"""The actor service against a real router: what it publishes, and how it picks up weights.

Actors run as real processes (`python -m services.actor.main`, smoke preset); the test stands
in for the learners with real `WeightsServer`s and watches grids, segments and metrics with
ordinary subscribers.
"""

from __future__ import annotations

import contextlib
import time

import numpy as np
import pytest

from common.training.actor_core import NO_WEIGHTS
from common.nets.checkpoint import state_dict_to_bytes
from common.sim.grid import CURRENT, GRID_SHAPE
from common.nets.networks import build_discriminator, build_explorer
from common.transport.membership import MembershipWatcher
from common.transport.session import open_session
from common.transport.versions import pinned_source_id
from common.transport.weights_server import WeightsServer
from common.transport.codec import WireError
from common.transport.messages import GridBatch, Segment, Weights, WeightsNotice
from tests.services.actor_helpers import Collector, MetricsWatch, start_actor, stop_all
from tests.zenoh_fixtures import learner_session, run_keys, zenoh_router, zenoh_session  # noqa: F401

NUM_CLASSES = 10  # the reference object set


def publish(server: WeightsServer, module, version: int, arch: str = "tiny") -> WeightsNotice:
    return server.publish(state_dict_to_bytes(module), version=version, arch=arch, object_set="reference",
                          num_classes=NUM_CLASSES)


# --------------------------------------------------------------------------------------------
# published_at on the wire


def test_published_at_travels_with_notice_and_weights_and_is_required():
    data = b"weights"
    weights = Weights.build(data, kind="explorer", version=3, arch="tiny", object_set="reference", num_classes=10,
                            published_at=1234.5)
    decoded = Weights.decode(*weights.encode())
    assert decoded.notice.published_at == 1234.5
    notice = WeightsNotice.decode(*weights.notice.encode())
    assert notice.published_at == 1234.5 and notice == weights.notice
    # Every sender stamps it: a header without the field is not one of ours.
    import json

    payload, attachment = weights.notice.encode()
    header = json.loads(attachment)
    del header["published_at"]
    with pytest.raises(WireError, match="published_at"):
        WeightsNotice.decode(payload, json.dumps(header).encode())
    for bad in (-1.0, float("nan"), "soon", True):
        with pytest.raises(WireError):
            weights.notice.replace(published_at=bad).encode()
    header["published_at"] = -5
    with pytest.raises(WireError):
        WeightsNotice.decode(payload, json.dumps(header).encode())


def test_weights_server_stamps_publication_time(zenoh_session, run_keys):
    with WeightsServer(zenoh_session, run_keys, "explorer", "test") as server:
        before = time.time()
        notice = publish(server, build_explorer("tiny"), 1)
        assert before <= notice.published_at <= time.time()


# --------------------------------------------------------------------------------------------
# The actor process


def test_actor_publishes_grids_then_versioned_segments_and_picks_up_new_weights(zenoh_router, zenoh_session, run_keys,
                                                                                learner_session):
    grids = Collector(zenoh_session, run_keys.grids, GridBatch.decode)
    segments = Collector(zenoh_session, run_keys.segments, Segment.decode)
    metrics = MetricsWatch(zenoh_session, run_keys, "actor")
    explorer_server = WeightsServer(learner_session("explorer"), run_keys, "explorer", "test-learner")
    discriminator_server = WeightsServer(learner_session("discriminator"), run_keys, "discriminator", "test-learner")
    actor = None
    try:
        actor = start_actor(zenoh_router.endpoint, run_keys, "a1", "--envs", "3")
        # Without weights: a random explorer fills the initial buffer with grids, and no segments.
        assert grids.wait_for(lambda items: len(items) >= 3, 20), "no grid batches"
        batches = grids.items
        assert [b.seq for b in batches[:3]] == [0, 1, 2] and {b.sender for b in batches} == {"a1"}
        first = batches[0]
        assert first.num_classes == NUM_CLASSES and first.object_set == "reference"
        assert first.grids.shape[1:] == GRID_SHAPE and not (first.grids == CURRENT).any()
        assert first.explorer_version == 0 and first.discriminator_version == 0
        fields = metrics.wait_for("a1", lambda f: f.get("grids_published", 0) >= 3 * 64, 10)
        assert fields is not None and fields["envs"] == 3 and fields["explorer_version"] == NO_WEIGHTS
        assert fields["segments_published"] == 0 and not segments.items
        assert fields["grids_published"] >= 3 * 64 and fields["steps_per_s"] > 0

        # Explorer weights v1: segments follow, stamped with that version.
        publish(explorer_server, build_explorer("tiny"), 1)
        assert segments.wait_for(lambda items: any(s.explorer_version == 1 for s in items), 15), "no segments"
        segment = next(s for s in segments.items if s.explorer_version == 1)
        assert segment.obs.shape == (32, 3, *GRID_SHAPE) and segment.sender == "a1"
        assert segment.discriminator_version == 0  # no discriminator weights yet
        assert all(s.explorer_version == 1 for s in segments.items)

        # A newer version: in use within about a second of publication.
        torch_module = build_explorer("tiny")
        published = time.monotonic()
        publish(explorer_server, torch_module, 2)
        fields = metrics.wait_for("a1", lambda f: f["explorer_version"] == 2, 5)
        seen_after = time.monotonic() - published
        assert fields is not None, "the actor did not switch to explorer v2"
        latency = fields["weight_latency"]["explorer"]
        assert latency["count"] >= 1 and 0 <= latency["last_s"] < 1.0, latency
        assert seen_after < 1.0 + 0.25 + 0.5  # latency + metrics interval + slack for a loaded machine
        assert segments.wait_for(lambda items: any(s.explorer_version == 2 for s in items), 10)
        # Every segment says which weights made it: no v1 segment after the first v2 one.
        versions = [s.explorer_version for s in segments.items]
        assert versions == sorted(versions)

        # Discriminator weights: used for confidence, stamped on segments and grids.
        publish(discriminator_server, build_discriminator("tiny", NUM_CLASSES), 1)
        fields = metrics.wait_for("a1", lambda f: f["discriminator_version"] == 1, 5)
        assert fields is not None and fields["weight_latency"]["discriminator"]["last_s"] < 1.0
        assert segments.wait_for(lambda items: any(s.discriminator_version == 1 for s in items), 10)
        assert grids.wait_for(lambda items: any(b.discriminator_version == 1 for b in items), 10)
        assert fields["weight_latency_mean_s"] < 1.0 and fields["publish_errors"] == 0
        assert fields["episodes"] >= 0 and "success_rate" in fields and "confident_rate" in fields
        # Sequence numbers: gap-free per stream.
        seqs = [b.seq for b in grids.items]
        assert seqs == list(range(len(seqs)))
        assert grids.rejected == 0 and segments.rejected == 0
    finally:
        stop_all(actor)
        for thing in (grids, segments, metrics, explorer_server, discriminator_server):
            thing.close()


def test_late_actor_gets_current_weights_at_once_and_survives_a_killed_peer(zenoh_router, zenoh_session, run_keys,
                                                                            learner_session):
    explorer_server = WeightsServer(learner_session("explorer"), run_keys, "explorer", "test-learner")
    discriminator_server = WeightsServer(learner_session("discriminator"), run_keys, "discriminator", "test-learner")
    metrics = MetricsWatch(zenoh_session, run_keys, "actor")
    grids = Collector(zenoh_session, run_keys.grids, GridBatch.decode)
    members = MembershipWatcher(zenoh_session, run_keys, "actor", debounce=0.2)
    first = late = None
    try:
        first = start_actor(zenoh_router.endpoint, run_keys, "early", "--envs", "2")
        publish(explorer_server, build_explorer("tiny"), 5)
        publish(discriminator_server, build_discriminator("tiny", NUM_CLASSES), 7)
        assert metrics.wait_for("early", lambda f: f["explorer_version"] == 5 and f["discriminator_version"] == 7, 10)

        # A new actor joining the running deployment: the current weights at once.
        late = start_actor(zenoh_router.endpoint, run_keys, "late", "--envs", "2")
        ready = time.monotonic()
        fields = metrics.wait_for("late", lambda f: f.get("explorer_version") == 5 and f.get("discriminator_version") == 7, 5)
        assert fields is not None, metrics.latest("late")
        assert time.monotonic() - ready < 2.0
        # Published before it started: an initial pickup, not a broadcast latency.
        assert fields["weight_latency"]["explorer"]["count"] == 0
        assert set(fields["weights_initial_age_s"]) == {"explorer", "discriminator"}

        # kill -9 of one actor leaves the other running.
        assert members.wait_for(lambda m: {("actor", "early"), ("actor", "late")} <= m, 5)
        first.kill()
        assert members.wait_for(lambda m: ("actor", "early") not in m and ("actor", "late") in m, 5)
        count = sum(1 for b in grids.items if b.sender == "late")
        steps = metrics.latest("late")["env_steps"]
        assert grids.wait_for(lambda items: sum(1 for b in items if b.sender == "late") >= count + 3, 10)
        assert metrics.wait_for("late", lambda f: f["env_steps"] > steps, 5)
        assert late.process.poll() is None
    finally:
        stop_all(late, first)
        for thing in (members, grids, metrics, explorer_server, discriminator_server):
            thing.close()


def test_actor_stops_cleanly_on_sigterm_and_flushes_its_grids(zenoh_router, zenoh_session, run_keys):
    grids = Collector(zenoh_session, run_keys.grids, GridBatch.decode)
    actor = start_actor(zenoh_router.endpoint, run_keys, "term", "--envs", "2")
    try:
        assert grids.wait_for(lambda items: len(items) >= 2, 20)
        started = time.monotonic()
        assert actor.stop(timeout=10) == 0
        assert time.monotonic() - started < 10
        assert "actor term stopping" in "".join(actor.output)
        # The last batch is the partial one teardown flushed; the stream has no gaps. Deliberately
        # waited out: nothing says how many batches a stopped actor sent, so its last one is given
        # time to arrive.
        time.sleep(0.3)
        seqs = [b.seq for b in grids.items]
        assert seqs == list(range(len(seqs)))
        assert np.all([len(b) > 0 for b in grids.items])
    finally:
        actor.kill()
        grids.close()


# --------------------------------------------------------------------------------------------
# Issue 10: versions that cannot be hijacked (finding 1), non-finite weights (finding 2)


class RogueWeights:
    """What the issue's probe did: a queryable answering weight queries (complete=True, like the
    genuine one) and notices announcing a version far ahead, from a session of its own (as a rogue
    process has) that holds no ``alive/weights-<kind>`` token."""

    def __init__(self, session, keys, kind: str, module, version: int = 2_000_000_000, arch: str = "tiny") -> None:
        from common.transport.pubsub import notice_publisher
        from common.transport.query import QueryServer

        self.weights = Weights.build(state_dict_to_bytes(module), kind=kind, version=version, arch=arch,
                                     object_set="reference", num_classes=NUM_CLASSES, sender="rogue",
                                     published_at=time.time())
        encoded = self.weights.encode()
        self.server = QueryServer(session, keys.weights_serve(kind), lambda p, a: encoded, name="rogue")
        self.notices = notice_publisher(session, keys.weights_notice(kind))

    def announce(self) -> None:
        payload, attachment = self.weights.notice.encode()
        self.notices.put(payload, attachment=attachment)

    def close(self) -> None:
        self.server.close()
        self.notices.undeclare()


def _nan_module(module):
    import torch

    with torch.no_grad():
        next(module.parameters()).view(-1)[0] = float("nan")
    return module


def test_actor_ignores_rogue_versions_refuses_nan_weights_and_follows_a_restarted_learner(
        zenoh_router, zenoh_session, run_keys, learner_session):
    sessions = contextlib.ExitStack()
    rogue_zenoh = sessions.enter_context(open_session("client", connect=[zenoh_router.endpoint]))
    explorer_server = WeightsServer(learner_session("explorer"), run_keys, "explorer", "learner-e")
    # Its own session, closed below as a killed learner's would be.
    first_learner = contextlib.ExitStack()
    discriminator_zenoh = first_learner.enter_context(open_session(
        "client", connect=[zenoh_router.endpoint], extra={"id": pinned_source_id(run_keys.run, "discriminator")}))
    discriminator_server = WeightsServer(discriminator_zenoh, run_keys, "discriminator", "learner-d")
    metrics = MetricsWatch(zenoh_session, run_keys, "actor")
    rogues = []
    actor = restarted = None
    try:
        publish(explorer_server, build_explorer("tiny"), 1)
        publish(discriminator_server, build_discriminator("tiny", NUM_CLASSES), 5)
        actor = start_actor(zenoh_router.endpoint, run_keys, "a1", "--envs", "2")
        assert metrics.wait_for("a1", lambda f: f.get("explorer_version") == 1 and f["discriminator_version"] == 5, 20)

        # Finding 1: a rogue queryable and notices at 2e9, for both kinds. Nothing changes.
        rogues = [RogueWeights(rogue_zenoh, run_keys, "explorer", build_explorer("tiny")),
                  RogueWeights(rogue_zenoh, run_keys, "discriminator", build_discriminator("tiny", NUM_CLASSES))]
        for _ in range(3):
            for rogue in rogues:
                rogue.announce()
            time.sleep(0.3)  # announced three times over 0.9 s, as a persistent rogue would
        publish(explorer_server, build_explorer("tiny"), 2)  # genuine versions below 2e9 still count
        fields = metrics.wait_for("a1", lambda f: f["explorer_version"] == 2
                                  and f["weights_clients"]["explorer"]["gate"]["refused"]["not_live"] >= 1, 10)
        assert fields is not None, metrics.latest("a1")
        assert fields["discriminator_version"] == 5
        fields = metrics.wait_for("a1", lambda f: f["weights_clients"]["discriminator"]["gate"]["refused"]["not_live"]
                                  >= 1, 10)
        assert fields is not None, metrics.latest("a1")
        gate = fields["weights_clients"]["discriminator"]["gate"]
        assert gate["source"] == discriminator_server.source_id and gate["refused"]["unconfirmed"] >= 1

        # Finding 2: NaN weights (here from the genuine server itself) are refused; v2 stays.
        publish(explorer_server, _nan_module(build_explorer("tiny")), 3)
        fields = metrics.wait_for("a1", lambda f: f["weights_clients"]["explorer"]["weights_refused"] >= 1, 10)
        assert fields is not None and fields["explorer_version"] == 2 and fields["weights_rejected"]["explorer"] >= 1
        publish(explorer_server, build_explorer("tiny"), 4)
        assert metrics.wait_for("a1", lambda f: f["explorer_version"] == 4, 10)

        # The discriminator learner restarts from an older checkpoint: another process, so another
        # zenoh session, with the same pinned id. The actor follows its lower number once the old
        # session's source token is gone.
        discriminator_server.close()
        first_learner.close()
        restarted_zenoh = sessions.enter_context(open_session(
            "client", connect=[zenoh_router.endpoint], extra={"id": pinned_source_id(run_keys.run, "discriminator")}))
        restarted = WeightsServer(restarted_zenoh, run_keys, "discriminator", "learner-d2")
        publish(restarted, build_discriminator("tiny", NUM_CLASSES), 3)
        fields = metrics.wait_for("a1", lambda f: f["discriminator_version"] == 3, 10)
        assert fields is not None, metrics.latest("a1")
        assert fields["weights_clients"]["discriminator"]["gate"]["source"] == restarted.source_id
        assert actor.process.poll() is None
    finally:
        stop_all(actor)
        for thing in (metrics, explorer_server, discriminator_server, restarted, *rogues):
            if thing is not None:
                thing.close()
        first_learner.close()
        sessions.close()
