"""common.transport.pubsub, against a real router process on a free port."""

from __future__ import annotations

import logging
import time

import numpy as np
import pytest
import zenoh

from common.transport.pubsub import MessagePublisher, MetricsPublisher, QueueSubscriber
from common.transport.query import QueryServer, request, request_async
from common.transport.session import open_session
from common.transport.messages import GridBatch, Metrics, Segment
from common.transport.sequence import SequenceTracker
from tests.common.transport.samples import make_grid_batch, make_segment
from tests.zenoh_fixtures import (  # noqa: F401 - fixtures
    run_keys,
    wait_for_matching,
    wait_for_queryable,
    wait_for_subscribers,
    wait_until,
    zenoh_router,
    zenoh_session,
)

pytestmark = pytest.mark.timeout(60)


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
