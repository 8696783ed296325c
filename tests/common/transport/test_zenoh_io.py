"""common.transport.zenoh_io and the router service, against a real router process on a free port."""

from __future__ import annotations

import json
import logging
import signal
import time

import numpy as np
import pytest
import zenoh

from common.transport.zenoh_io import (
    MembershipWatcher,
    MessagePublisher,
    MetricsPublisher,
    QueryServer,
    QueueSubscriber,
    RequestError,
    RouterUnreachable,
    WeightsClient,
    WeightsServer,
    declare_alive,
    make_config,
    open_session,
    request,
    request_async,
)
from common.transport.wire import GridBatch, Metrics, SampleReply, SampleRequest, Segment, SequenceTracker
from tests.common.transport.test_wire import make_grid_batch, make_segment, realistic_grids
from tests.zenoh_fixtures import (  # noqa: F401 - fixtures
    RouterProcess,
    free_port,
    run_keys,
    start_token_holder,
    wait_for_matching,
    wait_for_queryable,
    wait_for_subscribers,
    wait_until,
    zenoh_router,
    zenoh_session,
)

pytestmark = pytest.mark.timeout(60)


def test_make_config():
    config = make_config("client", connect=["tcp/127.0.0.1:7447"])
    assert json.loads(config.get_json("mode")) == "client"
    assert json.loads(config.get_json("scouting/multicast/enabled")) is False
    assert json.loads(config.get_json("connect/endpoints")) == ["tcp/127.0.0.1:7447"]
    assert json.loads(config.get_json("transport/link/rx/max_message_size")) >= 64 * 1024 * 1024
    assert json.loads(config.get_json("transport/shared_memory/transport_optimization/pool_size")) >= 64 * 1024 * 1024
    router = make_config("router", listen=["tcp/0.0.0.0:7447"], lease_ms=3000)
    assert json.loads(router.get_json("listen/endpoints")) == ["tcp/0.0.0.0:7447"]
    assert json.loads(router.get_json("transport/link/tx/lease")) == 3000
    with pytest.raises(ValueError):
        make_config("server")


def test_open_session_without_router_raises_after_waiting():
    started = time.monotonic()
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    with pytest.raises(RouterUnreachable) as caught:
        with open_session("client", connect=[endpoint], wait=0.5):
            pass
    assert 0.4 < time.monotonic() - started < 5
    # What to do, not where in zenoh's Rust sources it failed.
    message = str(caught.value)
    assert endpoint in message and "`tandem router`" in message and "--connect" in message
    assert ".rs:" not in message and ".rs:" not in caught.value.reason and caught.value.reason
    assert isinstance(caught.value.__cause__, zenoh.ZError)


def test_messages_cross_the_router(zenoh_router, zenoh_session, run_keys):
    grids, segments, metrics = [], [], []
    with (
        open_session("client", connect=[zenoh_router.endpoint]) as other,
        QueueSubscriber(zenoh_session, run_keys.grids, GridBatch.decode, grids.append) as grid_sub,
        QueueSubscriber(zenoh_session, run_keys.segments, Segment.decode, segments.append),
        QueueSubscriber(zenoh_session, run_keys.metrics_all, Metrics.decode, metrics.append, ring=True),
    ):
        grid_pub = MessagePublisher(other, run_keys.grids, "actor-1")
        segment_pub = MessagePublisher(other, run_keys.segments, "actor-1")
        metrics_pub = MetricsPublisher(other, run_keys, "actor", "1")
        # The subscriptions have reached the router and come back to the other session.
        assert all(wait_for_subscribers(p, 5) for p in (grid_pub, segment_pub, metrics_pub))
        batch = make_grid_batch(64)
        assert grid_pub.publish(batch) == 0 and grid_pub.publish(batch) == 1
        segment_pub.publish(make_segment())
        metrics_pub.publish({"steps_per_s": 10.0})
        assert wait_until(lambda: len(grids) == 2 and len(segments) == 1 and len(metrics) == 1, 5)
        np.testing.assert_array_equal(grids[1].grids, batch.grids)
        assert [g.seq for g in grids] == [0, 1] and grids[0].sender == "actor-1"
        np.testing.assert_array_equal(segments[0].obs, make_segment().obs)
        assert metrics[0].fields == {"steps_per_s": 10.0} and metrics[0].service == "actor"
        assert grid_sub.stats()["accepted"] == 2 and grid_pub.stats()["sent"] == 2


def test_queue_subscriber_counts_garbage_and_keeps_delivering(zenoh_router, zenoh_session, run_keys, caplog):
    got = []
    tracker = SequenceTracker()
    sub = QueueSubscriber(zenoh_session, run_keys.grids, GridBatch.decode, got.append, tracker=tracker, log_interval=0.0)
    with open_session("client", connect=[zenoh_router.endpoint]) as other:
        raw = other.declare_publisher(run_keys.grids, congestion_control=zenoh.CongestionControl.BLOCK)
        assert wait_for_matching(raw, 5)
        good_payload, good_header = make_grid_batch(8).replace(sender="a", seq=0).encode()
        bomb = __import__("zstandard").ZstdCompressor().compress(bytes(50_000_000))
        with caplog.at_level(logging.WARNING, logger="tandem.transport"):
            raw.put(b"\x00garbage")  # no attachment at all
            raw.put(b"garbage", attachment=b"\xff\xfe")
            raw.put(good_payload, attachment=good_header.replace(b'"v":1', b'"v":99'))
            raw.put(bomb, attachment=good_header)
            raw.put(good_payload, attachment=good_header)
            for seq in (1, 2):
                put(raw, make_grid_batch(8).replace(sender="a", seq=seq).encode())
            raw.put(b"not a segment", attachment=make_segment().encode()[1])
            put(raw, make_grid_batch(8).replace(sender="a", seq=3).encode())
            assert wait_until(lambda: sub.accepted == 4 and sub.rejected == 5, 5), sub.stats()
    assert [m.seq for m in got] == [0, 1, 2, 3]
    assert tracker.stats()["lost"] == 0 and tracker.gaps == 0
    assert "wrong schema" in sub.last_reject_reason
    messages = " ".join(r.getMessage() for r in caplog.records)
    assert "missing header" in messages and "not ours" in messages and "zstd frame holds 50000000 bytes" in messages
    sub.close()


def put(publisher, encoded) -> None:
    payload, attachment = encoded
    publisher.put(payload, attachment=attachment)


def test_handler_errors_do_not_kill_the_subscriber(zenoh_session, run_keys):
    seen = []

    def flaky(message):
        seen.append(message.seq)
        if message.seq == 0:
            raise RuntimeError("boom")

    with QueueSubscriber(zenoh_session, run_keys.grids, GridBatch.decode, flaky) as sub:
        publisher = MessagePublisher(zenoh_session, run_keys.grids, "a")
        assert wait_for_subscribers(publisher, 5)
        publisher.publish(make_grid_batch(2))
        publisher.publish(make_grid_batch(2))
        assert wait_until(lambda: len(seen) == 2, 5)
        assert sub.handler_errors == 1 and sub.accepted == 2


def test_block_publishing_5000_grids_loses_none(zenoh_router, zenoh_session, run_keys):
    """BLOCK + a bounded FifoChannel + a slow consumer: the sender slows down, nothing is lost."""
    tracker = SequenceTracker()
    received = []

    def slow_consumer(batch: GridBatch) -> None:
        time.sleep(0.01)  # the slow consumer under test, not a wait
        received.append(len(batch))

    base = make_grid_batch(250)
    with QueueSubscriber(zenoh_session, run_keys.grids, GridBatch.decode, slow_consumer, capacity=2, tracker=tracker) as sub:
        with open_session("client", connect=[zenoh_router.endpoint]) as actor:
            publisher = MessagePublisher(actor, run_keys.grids, "actor-7")
            assert wait_for_subscribers(publisher, 5)
            started = time.perf_counter()
            for _ in range(20):
                publisher.publish(base)
            assert wait_until(lambda: sum(received) == 5000, 20), (sum(received), sub.stats())
            elapsed = time.perf_counter() - started
    stats = tracker.stats()
    assert stats == {"received": 20, "gaps": 0, "lost": 0, "late": 0, "duplicates": 0, "restarts": 0, "senders": 1}
    assert sub.rejected == 0
    print(f"\n5000 grids in 20 batches through the router with a 10 ms/batch consumer: {elapsed:.2f} s")


def test_request_reply_and_error_replies(zenoh_router, zenoh_session, run_keys):
    def handle(payload: bytes, attachment: bytes):
        req = SampleRequest.decode(payload, attachment)
        if req.split == "holdout":
            raise ValueError("no holdout yet")
        grids = realistic_grids(req.batch_size, seed=req.seed or 0)
        return SampleReply(grids=grids, labels=np.zeros(req.batch_size, np.int16), num_classes=10, sender="buffer").encode()

    with QueryServer(zenoh_session, run_keys.buffer_sample, handle) as server:
        with open_session("client", connect=[zenoh_router.endpoint]) as learner:
            assert wait_for_queryable(learner, run_keys.buffer_sample, 5)
            reply = request_async(learner, run_keys.buffer_sample, *SampleRequest(batch_size=32, seed=3).encode(),
                                  timeout=5).one()
            sample = SampleReply.decode(reply.payload, reply.attachment)
            assert len(sample) == 32 and sample.status == "ok"
            np.testing.assert_array_equal(sample.grids, realistic_grids(32, seed=3))

            pending = request_async(learner, run_keys.buffer_sample, *SampleRequest(batch_size=8).encode(), timeout=5)
            assert len(SampleReply.decode(pending.one().payload, pending.one().attachment)) == 8

            replies = request(learner, run_keys.buffer_sample, *SampleRequest(batch_size=8, split="holdout").encode(), timeout=5)
            assert len(replies) == 1 and not replies[0].ok and "no holdout yet" in replies[0].error
            with pytest.raises(RequestError, match="no holdout"):
                request_async(learner, run_keys.buffer_sample, *SampleRequest(batch_size=8, split="holdout").encode()).one()
            replies = request(learner, run_keys.buffer_sample, b"junk", b"junk", timeout=5)
            assert not replies[0].ok and "not valid JSON" in replies[0].error
            started = time.monotonic()
            with pytest.raises(RequestError, match="no reply"):
                request_async(learner, run_keys.prefix + "/nobody/home", timeout=1).one()
            assert time.monotonic() - started < 2
        assert server.served == 2 and server.errors == 3


def test_weights_late_joiner_and_updates(zenoh_router, zenoh_session, run_keys):
    rng = np.random.default_rng(0)
    v1 = rng.bytes(3_000_000)
    v2 = rng.bytes(3_000_000)
    meta = dict(arch="tiny", object_set="reference", num_classes=10)
    with WeightsServer(zenoh_session, run_keys, "explorer", "le") as server:
        server.publish(v1, version=1, **meta)
        with pytest.raises(ValueError, match="not newer"):
            server.publish(v2, version=1, **meta)
        with open_session("client", connect=[zenoh_router.endpoint]) as actor:
            started = time.monotonic()
            client = WeightsClient(actor, run_keys, "explorer")
            got = client.wait(1, timeout=5)
            first = time.monotonic() - started
            assert got is not None and client.latest() == (1, v1)
            assert first < 1.0, f"late joiner took {first:.3f} s"

            started = time.monotonic()
            server.publish(v2, version=2, **meta)
            assert client.wait(2, timeout=5) is not None
            update = time.monotonic() - started
            assert client.latest() == (2, v2) and update < 1.0, f"update took {update:.3f} s"
            assert client.stats()["fetch_failures"] == 0
            client.close()
    print(f"\n3 MB weights: late joiner {first * 1000:.0f} ms, new version {update * 1000:.0f} ms")


def test_weights_client_before_server(zenoh_router, zenoh_session, run_keys):
    """A client that starts first keeps polling, then picks the weights up once published."""
    updates = []
    with open_session("client", connect=[zenoh_router.endpoint]) as actor:
        client = WeightsClient(actor, run_keys, "discriminator", on_update=lambda w: updates.append(w.notice.version), poll_interval=0.2)
        assert wait_until(lambda: client.stats()["fetch_failures"] >= 1, 5)
        assert client.latest() is None
        with WeightsServer(zenoh_session, run_keys, "discriminator", "ld") as server:
            server.publish(b"\x07" * 5000, version=4, arch="tiny", object_set="reference", num_classes=10)
            assert client.wait(4, timeout=1.5) is not None
            assert client.latest() == (4, b"\x07" * 5000) and updates == [4]
        client.close()


def test_weights_not_published_yet_is_not_an_error(zenoh_router, zenoh_session, run_keys):
    """A server with nothing to serve answers "not ready": the client counts that apart from its
    failures, and the server apart from its errors, so a starting deployment shows no faults."""
    with WeightsServer(zenoh_session, run_keys, "explorer", "le") as server:
        with open_session("client", connect=[zenoh_router.endpoint]) as actor:
            client = WeightsClient(actor, run_keys, "explorer", poll_interval=0.1)
            deadline = time.monotonic() + 5
            while client.stats()["not_ready"] < 2 and time.monotonic() < deadline:
                time.sleep(0.05)
            stats = client.stats()
            assert stats["not_ready"] >= 2 and stats["fetch_failures"] == 0, stats
            assert server.stats()["errors"] == 0 and server.stats()["not_ready"] >= 2
            server.publish(b"\x01" * 100, version=1, arch="tiny", object_set="reference", num_classes=10)
            assert client.wait(1, timeout=2) is not None
            client.close()


def test_membership_sees_a_killed_process_leave(zenoh_router, zenoh_session, run_keys):
    changes = []
    token = declare_alive(zenoh_session, run_keys, "learner", "0")  # keep it: dropping it undeclares
    with MembershipWatcher(zenoh_session, run_keys, debounce=0.3, on_change=lambda j, l: changes.append((j, l))) as watcher:
        assert watcher.wait_for(lambda m: ("learner", "0") in m, 3)
        holder = start_token_holder(zenoh_router.endpoint, run_keys.run, "actor", "5")
        try:
            assert watcher.wait_for(lambda m: ("actor", "5") in m, 5), watcher.members()
            assert watcher.members("actor") == {("actor", "5")}
            killed = time.monotonic()
            holder.process.send_signal(signal.SIGKILL)
            assert watcher.wait_for(lambda m: ("actor", "5") not in m, 5), watcher.members()
            vanished = time.monotonic() - killed
        finally:
            holder.kill()
        assert ("learner", "0") in watcher.members()
        assert any(("actor", "5") in left for _, left in changes)
        token.undeclare()
        assert watcher.wait_for(lambda m: ("learner", "0") not in m, 3)
    print(f"\nSIGKILLed token holder left the membership after {vanished:.2f} s (debounce 0.3 s)")


def test_router_metrics_and_clean_exit_on_sigterm(run_keys):
    router = RouterProcess(extra=["--run", run_keys.run])
    try:
        metrics = []
        with open_session("client", connect=[router.endpoint]) as session:  # the run's one service: the router
            with QueueSubscriber(session, run_keys.metrics_all, Metrics.decode, metrics.append, ring=True):
                assert wait_until(lambda: metrics, 3)
        assert metrics[0].service == "router" and "uptime_s" in metrics[0].fields
        started = time.monotonic()
        router.signal(signal.SIGTERM)
        code = router.wait(3)
        assert code == 0 and time.monotonic() - started < 2.0, router.output
    finally:
        router.kill()


def test_router_exits_on_sigint():
    router = RouterProcess()
    try:
        router.signal(signal.SIGINT)
        assert router.wait(3) == 0
    finally:
        router.kill()


def test_router_restart_heals_without_a_membership_flicker(run_keys):
    """Clients reconnect by themselves; the DELETE/PUT of every token is debounced away."""
    router = RouterProcess()
    port = router.port
    try:
        with (
            open_session("client", connect=[router.endpoint]) as service,
            open_session("client", connect=[router.endpoint]) as observer,
        ):
            token = declare_alive(service, run_keys, "buffer", "0")
            changes = []
            got = []
            with (
                MembershipWatcher(observer, run_keys, debounce=3.0, on_change=lambda j, l: changes.append((j, l))) as watcher,
                QueueSubscriber(observer, run_keys.grids, GridBatch.decode, got.append) as sub,
            ):
                assert watcher.wait_for(lambda m: ("buffer", "0") in m, 3)
                router.kill()
                router = RouterProcess(port=port)
                publisher = MessagePublisher(service, run_keys.grids, "a")
                batch = make_grid_batch(4)

                def delivered() -> bool:
                    publisher.publish(batch)  # puts during the outage are lost; keep trying
                    return sub.accepted > 0

                assert wait_until(delivered, 10, interval=0.1), "no delivery after the router restart"
                assert ("buffer", "0") in watcher.members()
                assert all(not left for _, left in changes), changes
            token.undeclare()
    finally:
        router.kill()


def test_messages_over_the_configured_limit_are_dropped_on_arrival(zenoh_router, zenoh_session, run_keys):
    """Issue 10, finding 6: the receive limit of a service's session follows
    transport.max_message_bytes, so a huge message is discarded by zenoh before it is
    reassembled, and what follows still arrives. (Between the two limits the service's own
    decoder refuses, counts and logs: tests/services/test_buffer.py.)"""
    from common.config import build_config
    from common.transport.zenoh_io import open_client, zenoh_message_limit

    config = build_config("smoke", overrides=[f"transport.router={zenoh_router.endpoint}",
                                              "transport.max_message_bytes=2000000"])
    assert zenoh_message_limit(config.transport) == 2_000_000 + 256 * 1024 + (1 << 20)
    key = f"{run_keys.prefix}/probe/huge"
    # Across hosts, as a hostile sender would be: no shared memory (on one host zenoh may carry a
    # large payload as a small shared-memory reference, which this limit does not see; the
    # service's decoder still refuses it).
    with open_client(config.transport, wait=5.0, shared_memory=False) as service, \
            open_session("client", connect=[zenoh_router.endpoint], shared_memory=False) as remote:
        subscriber = service.declare_subscriber(key, zenoh.handlers.FifoChannel(8))
        publisher = remote.declare_publisher(key, congestion_control=zenoh.CongestionControl.BLOCK)
        assert wait_for_matching(publisher, 5)
        for size in (1000, 8_000_000, 2000):
            publisher.put(b"x" * size)
        got = []
        deadline = time.monotonic() + 5
        while len(got) < 2 and time.monotonic() < deadline:
            sample = subscriber.handler.try_recv()
            if sample is None:
                time.sleep(0.05)
                continue
            got.append(len(sample.payload.to_bytes()))
        time.sleep(0.3)  # deliberately waited out: the dropped 8 MB message must not turn up late
        while (sample := subscriber.handler.try_recv()) is not None:
            got.append(len(sample.payload.to_bytes()))
        assert got == [1000, 2000]
        publisher.undeclare()
        subscriber.undeclare()


def test_messages_above_the_receive_limit_are_refused_counted_and_logged_by_the_sender(zenoh_router, run_keys,
                                                                                     caplog):
    """Issue 20, goal 5: zenoh discards a message above a receiver's limit with no trace a
    service can see (put() succeeds; only a TRACE line in the receiver), so the sender refuses it:
    counted (dropped_oversized), logged once, its seq skipped so the receiver sees a gap. A reply
    above the limit becomes an error reply that says why, instead of a querier's timeout."""
    from common.transport.message_limit import OversizeGuard

    limit = 1 << 20  # every session here, as one run's config gives them all
    endpoint = [zenoh_router.endpoint]
    received: list[GridBatch] = []
    with open_session("client", connect=endpoint, max_message_bytes=limit, shared_memory=False) as service, \
            open_session("client", connect=endpoint, max_message_bytes=limit, shared_memory=False) as actor, \
            QueueSubscriber(service, run_keys.grids, GridBatch.decode, received.append) as subscriber:
        publisher = MessagePublisher(actor, run_keys.grids, "actor-1", max_message_bytes=limit)
        assert wait_for_subscribers(publisher, 5)
        small, huge = make_grid_batch(64), make_grid_batch(16384)  # 8 kB and 1.8 MB encoded
        with caplog.at_level(logging.ERROR, logger="tandem.transport"):
            assert [publisher.publish(batch) for batch in (small, huge, huge, small)] == [0, 1, 2, 3]
        assert wait_until(lambda: len(received) == 2, 10)
        assert [batch.seq for batch in received] == [0, 3]
        stats = publisher.stats()
        assert stats["sent"] == 2 and stats["dropped_oversized"] == 2 and stats["largest_oversized_bytes"] > limit
        lines = [r.getMessage() for r in caplog.records if "above zenoh's receive limit" in r.getMessage()]
        assert len(lines) == 1, lines  # logged once, counted twice
        assert "actor-1" in lines[0] and f"receive limit of {limit} bytes" in lines[0]
        assert subscriber.stats()["accepted"] == 2

        def handle(payload: bytes, attachment: bytes):
            size = int(payload.decode())
            return b"x" * size, b""

        with QueryServer(service, run_keys.buffer_sample, handle, max_message_bytes=limit) as server:
            assert wait_for_queryable(actor, run_keys.buffer_sample, 5)
            assert len(request_async(actor, run_keys.buffer_sample, b"1000", b"", timeout=5).one().payload) == 1000
            replies = request(actor, run_keys.buffer_sample, str(2 * limit).encode(), b"", timeout=5)
            assert len(replies) == 1 and not replies[0].ok
            assert f"above zenoh's receive limit of {limit} bytes: not sent" in replies[0].error
            assert server.stats()["dropped_oversized"] == 1 and server.served == 1
        publisher.close()
    # The guard's arithmetic: what zenoh reassembles, framing included, against the limit.
    guard = OversizeGuard("test", 10_000)
    assert guard.fits("k", b"x" * 8000, b"y" * 900) and not guard.fits("k", b"x" * 9000, b"y" * 900)


def test_waiting_for_a_match_is_what_zenoh_reports(zenoh_router, zenoh_session, run_keys):
    """Publishers and queriers learn of subscribers and queryables through the router; a wait on
    zenoh's matching status replaces guessing how long that takes."""
    with open_session("client", connect=[zenoh_router.endpoint]) as other:
        publisher = MessagePublisher(other, run_keys.grids, "a")
        assert not wait_for_subscribers(publisher, 0.2)  # nobody subscribes yet
        assert not wait_for_queryable(other, run_keys.buffer_sample, 0.2)
        with QueueSubscriber(zenoh_session, run_keys.grids, GridBatch.decode, lambda m: None), \
                QueryServer(zenoh_session, run_keys.buffer_sample, lambda p, a: (b"", b"")):
            assert wait_for_subscribers(publisher, 5)
            assert wait_for_queryable(other, run_keys.buffer_sample, 5)
