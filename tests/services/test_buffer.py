"""The buffer service, as a real process behind a real router, fed and queried over Zenoh."""

from __future__ import annotations

import json
import time

import numpy as np
import pytest

from common.transport.pubsub import MessagePublisher, data_publisher, notice_publisher
from common.transport.query import request, request_async
from common.transport.session import open_session
from common.transport.weights_server import WeightsServer
from common.transport.messages import SampleReply, SampleRequest, SegmentReply, SegmentRequest
from tests.common.transport.test_identity import FakeWeightsServer
from tests.common.transport.samples import make_segment
from tests.services.helpers import GridSource, MetricsWatcher, ServiceProcess, grid_label
from tests.zenoh_fixtures import (learner_session, run_keys, wait_for_subscribers, wait_until,  # noqa: F401 - fixtures
                                  zenoh_router, zenoh_session)

pytestmark = pytest.mark.timeout(90)


def start_buffer(router, keys, checkpoint_dir, *extra: str) -> ServiceProcess:
    return ServiceProcess("buffer", router.endpoint, keys.run, "--metrics-interval", "0.3",
                          "--set", f"learner.checkpoint_dir={checkpoint_dir}", *extra)


def sample(session, keys, n: int, split: str = "train", seed: int | None = None) -> SampleReply:
    payload, attachment = SampleRequest(batch_size=n, split=split, seed=seed, sender="test").encode()
    reply = request_async(session, keys.buffer_sample, payload, attachment, timeout=5.0).one()
    return SampleReply.decode(reply.payload, reply.attachment)


def take_segments(session, keys, max_segments: int, min_version: int = 0) -> SegmentReply:
    payload, attachment = SegmentRequest(max_segments=max_segments, min_explorer_version=min_version).encode()
    reply = request_async(session, keys.buffer_segments, payload, attachment, timeout=5.0).one()
    return SegmentReply.decode(reply.payload, reply.attachment)


def ready_metrics(session, keys) -> MetricsWatcher:
    watcher = MetricsWatcher(session, keys, "buffer")
    watcher.wait_for(lambda f: "size" in f, timeout=10)
    # Our session knows the buffer's subscriptions once a publisher of each key matches them;
    # every publisher the test declares later in this session then sees them too.
    for key in (keys.grids, keys.segments, keys.weights_notice("explorer")):
        with MessagePublisher(session, key, "probe") as probe:
            assert wait_for_subscribers(probe, 10), key
    return watcher


def publish_grids(session, keys, batches: int, size: int) -> None:
    """`batches` GridBatch messages of `size` grids each, from one test actor."""
    source = GridSource()
    grids = MessagePublisher(session, keys.grids, "test-actor")
    for _ in range(batches):
        grids.publish(source.batch(size))
    grids.close()


def assert_labels_match(reply: SampleReply) -> None:
    assert reply.status == "ok", reply.message
    assert reply.grids.shape == (len(reply.labels), 1, 60, 60)
    read_back = [grid_label(grid) for grid in reply.grids]
    assert read_back == reply.labels.tolist()


def test_ingests_grids_and_serves_labelled_samples(zenoh_router, zenoh_session, run_keys, tmp_path):
    buffer = start_buffer(zenoh_router, run_keys, tmp_path)
    try:
        with ready_metrics(zenoh_session, run_keys) as metrics:
            empty = sample(zenoh_session, run_keys, 8)
            assert empty.status == "not_ready" and empty.buffer_size == 0
            source = GridSource()
            grids = MessagePublisher(zenoh_session, run_keys.grids, "test-actor")
            grids.publish(source.batch(100))
            metrics.wait_for(lambda f: f["size"] == 100, timeout=10)
            early = sample(zenoh_session, run_keys, 8)
            assert early.status == "not_ready" and "200" in early.message, early.message  # min_size_to_sample
            for _ in range(9):
                grids.publish(source.batch(100))
            fields = metrics.wait_for(lambda f: f["size"] == 1000, timeout=10)
            assert fields["inserted_total"] == 1000 and fields["capacity"] == 50_000
            assert fields["rejected"]["grids"]["count"] == 0
            assert fields["seq"]["grids"]["gaps"] == 0 and fields["seq"]["grids"]["received"] == 10

            reply = sample(zenoh_session, run_keys, 512)
            assert_labels_match(reply)
            assert reply.split == "train" and reply.num_classes == 10 and reply.object_set == "reference"
            assert reply.buffer_size == 1000 and reply.inserted_total == 1000
            assert 0 < reply.holdout_size < 500  # about 20% of 125 episodes
            holdout = sample(zenoh_session, run_keys, 256, split="holdout")
            assert_labels_match(holdout)
            a, b = (sample(zenoh_session, run_keys, 64, split="holdout", seed=5) for _ in range(2))
            assert np.array_equal(a.grids, b.grids) and np.array_equal(a.labels, b.labels)

            # Rate limit (smoke: 4 samples per insert, tolerance 2000): the learner may run at most
            # 2 x 2000 samples ahead of 4 per insert (credit beyond that is forgiven); 512 are taken.
            assert sample(zenoh_session, run_keys, 3072).status == "ok"
            refused = sample(zenoh_session, run_keys, 1024)
            assert refused.status == "not_ready" and "ratio" in refused.message, refused.message
            assert sample(zenoh_session, run_keys, 1024, split="holdout").status == "ok"  # never rate limited
            grids.publish(source.batch(200))  # 800 more samples of credit
            metrics.wait_for(lambda f: f["size"] == 1200, timeout=10)
            assert sample(zenoh_session, run_keys, 512).status == "ok"

            fields = metrics.wait_for(lambda f: f["samples_served"]["train"] == 512 + 3072 + 512, timeout=10)
            assert fields["refused"]["not_ready"] >= 3
            assert fields["limiter"]["samples_refused"] >= 2
            assert fields["limiter"]["samples_per_insert_achieved"] == pytest.approx(4096 / 1200)
            assert fields["bytes_per_grid"] > 0 and fields["bytes_used"] > 0
            assert fields["fill"] == pytest.approx(1200 / 50_000)
            grids.close()
    finally:
        buffer.stop()


def _bad_version(message) -> tuple[bytes, bytes]:
    payload, attachment = message.encode()
    header = json.loads(attachment)
    header["v"] = 99
    return payload, json.dumps(header).encode()


def test_rejects_bad_messages_and_keeps_serving(zenoh_router, zenoh_session, run_keys, tmp_path):
    limit = 2_000_000
    buffer = start_buffer(zenoh_router, run_keys, tmp_path, "--set", f"transport.max_message_bytes={limit}")
    try:
        with ready_metrics(zenoh_session, run_keys) as metrics:
            source = GridSource()
            grids = MessagePublisher(zenoh_session, run_keys.grids, "test-actor")
            segments = MessagePublisher(zenoh_session, run_keys.segments, "test-actor")
            # Bytes as they are, on the actors' keys with the actors' QoS.
            raw_grids = data_publisher(zenoh_session, run_keys.grids)
            raw_segments = data_publisher(zenoh_session, run_keys.segments)
            grids.publish(source.batch(300))
            metrics.wait_for(lambda f: f["size"] == 300, timeout=10)

            big = source.batch(700)  # 2.5 MB of arrays: over the buffer's 2 MB limit
            assert big.grids.nbytes > limit
            bad_grids = [
                (b"\x00garbage\xff", b"not json"),
                (b"\x00garbage\xff", None),  # no header at all
                make_segment().encode(),  # another schema
                _bad_version(source.batch(10)),
                big.encode(max_bytes=64 << 20),
                source.batch(10, num_classes=5, labels=np.zeros(10, np.int16)).encode(),  # not our set's classes
                source.batch(10, object_set="generated:1:10").encode(),  # another object set
            ]
            for payload, attachment in bad_grids:
                raw_grids.put(payload, attachment=attachment)
            huge_segment = make_segment(t=16, e=40)
            assert huge_segment.obs.nbytes > limit
            bad_segments = [
                (b"garbage", b"{}"),
                source.batch(10).encode(),
                _bad_version(make_segment()),
                huge_segment.encode(max_bytes=64 << 20),
            ]
            for payload, attachment in bad_segments:
                raw_segments.put(payload, attachment=attachment)
            fields = metrics.wait_for(
                lambda f: f["rejected"]["grids"]["count"] == len(bad_grids)
                and f["rejected"]["segments"]["count"] == len(bad_segments),
                timeout=10,
            )
            assert fields["rejected"]["grids"]["last_reason"]
            assert "generated:1:10" in fields["rejected"]["grids"]["last_reason"]
            assert fields["size"] == 300 and fields["segment_queue"]["size"] == 0

            # Bad queries get error replies; the buffer goes on.
            replies = request(zenoh_session, run_keys.buffer_sample, b"", b"junk", timeout=5.0)
            assert replies and not replies[0].ok
            too_many = sample(zenoh_session, run_keys, 1000)  # 3.6 MB > the 2 MB limit
            assert too_many.status == "error" and "limit" in too_many.message

            # Still ingesting and serving.
            grids.publish(source.batch(100))
            segments.publish(make_segment())
            fields = metrics.wait_for(lambda f: f["size"] == 400 and f["segment_queue"]["size"] == 1, timeout=10)
            assert fields["rejected"]["sample_requests"]["count"] == 1
            assert_labels_match(sample(zenoh_session, run_keys, 256))
            assert buffer.process.poll() is None
            grids.close()
            segments.close()
    finally:
        buffer.stop()


META = dict(arch="tiny", object_set="reference", num_classes=10)


def test_stale_segments_are_dropped(zenoh_router, zenoh_session, run_keys, tmp_path, learner_session):
    buffer = start_buffer(zenoh_router, run_keys, tmp_path)
    # The test publishes versions as the explorer learner does: from a weights server.
    explorer = WeightsServer(learner_session("explorer"), run_keys, "explorer", "test-explorer")
    try:
        with ready_metrics(zenoh_session, run_keys) as metrics:
            segments = MessagePublisher(zenoh_session, run_keys.segments, "test-actor")

            def announce(version: int) -> None:
                explorer.publish(b"w", version=version, **META)
                assert metrics.wait_for(lambda f: f.get("explorer_version") == version, timeout=10)

            announce(10)
            made = {}
            for seed, version in enumerate([5, 9, 7, 9, 12]):  # lag > 2 behind 10: 5 and 7 are stale
                segment = make_segment(seed=seed).replace(explorer_version=version)
                made[seed] = segment
                segments.publish(segment)
            fields = metrics.wait_for(lambda f: f["segment_queue"]["put_total"] == 5, timeout=10)
            assert fields["segment_queue"]["dropped_stale_put"] == 2 and fields["segment_queue"]["size"] == 3

            first = take_segments(zenoh_session, run_keys, 2)
            assert first.status == "ok" and [s.explorer_version for s in first.segments] == [9, 9]
            assert first.dropped_stale == 2 and first.queued == 1
            assert np.array_equal(first.segments[0].obs, made[1].obs)
            assert np.array_equal(first.segments[1].actions, made[3].actions)
            assert first.segments[0].sender == "test-actor" and first.segments[0].seq == 1
            second = take_segments(zenoh_session, run_keys, 10)
            assert [s.explorer_version for s in second.segments] == [12] and second.dropped_stale == 0
            assert take_segments(zenoh_session, run_keys, 1).status == "empty"

            # Segments that go stale while queued are dropped too; min_explorer_version filters.
            for seed, version in enumerate([11, 19, 18, 20]):
                segments.publish(make_segment(seed=seed).replace(explorer_version=version))
            metrics.wait_for(lambda f: f["segment_queue"]["size"] == 4, timeout=10)
            announce(20)
            reply = take_segments(zenoh_session, run_keys, 10, min_version=19)
            assert [s.explorer_version for s in reply.segments] == [19, 20]
            assert reply.dropped_stale == 1  # the 11: 20 - 11 > 2
            fields = metrics.wait_for(lambda f: f["segment_queue"]["below_min_version"] == 1, timeout=10)
            assert fields["segment_queue"]["dropped_stale"] == 3 and fields["explorer_version"] == 20
            assert fields["seq"]["segments"]["gaps"] == 0
            segments.close()
    finally:
        explorer.close()
        buffer.stop()


def test_forged_explorer_versions_do_not_stop_explorer_training(zenoh_router, zenoh_session, run_keys, tmp_path,
                                                                learner_session):
    """Issue 10, finding 3, and issue 20, attack 1: a notice announcing a far-ahead explorer
    version, even stamped with the learner's own sender id, made the buffer drop every real
    segment as stale. The buffer now takes versions only from the reply of the session holding
    the live explorer weights token; the forged notice and a fake weights server are refused."""
    buffer = start_buffer(zenoh_router, run_keys, tmp_path, "--no-persist")
    explorer = WeightsServer(learner_session("explorer"), run_keys, "explorer", "0")
    fake = None
    try:
        with ready_metrics(zenoh_session, run_keys) as metrics, \
                open_session("client", connect=[zenoh_router.endpoint]) as attacker:
            explorer.publish(b"w", version=4, **META)
            assert metrics.wait_for(lambda f: f.get("explorer_version") == 4, timeout=10)
            notices = notice_publisher(attacker, run_keys.weights_notice("explorer"))
            forged = explorer.latest().notice.replace(version=4 + 999_999)  # sender "0", as the learner's
            fake = FakeWeightsServer(attacker, run_keys, explorer.latest())

            def refused() -> bool:
                notices.put(b"", attachment=forged.encode()[1])
                refusals = ((metrics.fields() or {}).get("explorer_version_gate") or {}).get("refused", {})
                return refusals.get("unconfirmed", 0) >= 1 and refusals.get("not_live", 0) >= 1

            assert wait_until(refused, timeout=10, interval=0.2), metrics.fields()
            segments = MessagePublisher(zenoh_session, run_keys.segments, "test-actor")
            for seed in range(3):
                segments.publish(make_segment(seed=seed).replace(explorer_version=4))
            fields = metrics.wait_for(lambda f: f["segment_queue"]["put_total"] == 3, timeout=10)
            assert fields["explorer_version"] == 4
            assert fields["segment_queue"]["dropped_stale_put"] == 0 and fields["segment_queue"]["size"] == 3
            assert [s.explorer_version for s in take_segments(zenoh_session, run_keys, 3).segments] == [4, 4, 4]
            explorer.publish(b"w", version=5, **META)  # the genuine next version still counts
            assert metrics.wait_for(lambda f: f.get("explorer_version") == 5, timeout=10)
            notices.undeclare()
            segments.close()
            fake.close()
        assert "(unconfirmed)" in buffer.text() and "(not_live)" in buffer.text()
    finally:
        explorer.close()
        buffer.stop()


def test_store_survives_a_restart(zenoh_router, zenoh_session, run_keys, tmp_path):
    buffer = start_buffer(zenoh_router, run_keys, tmp_path)
    try:
        with ready_metrics(zenoh_session, run_keys) as metrics:
            publish_grids(zenoh_session, run_keys, batches=4, size=150)
            metrics.wait_for(lambda f: f["size"] == 600, timeout=10)
        buffer.stop()
        assert buffer.stop_seconds < 10
        assert (tmp_path / "buffer.npz").is_file() and (tmp_path / "buffer.json").is_file()
        buffer = start_buffer(zenoh_router, run_keys, tmp_path)
        with ready_metrics(zenoh_session, run_keys) as metrics:
            fields = metrics.wait_for(lambda f: f["uptime_s"] >= 0, timeout=10)
            assert fields["size"] == 600 and fields["inserted_total"] == 600
            reply = sample(zenoh_session, run_keys, 256)
            assert_labels_match(reply)
            assert reply.buffer_size == 600
    finally:
        buffer.stop()


def test_periodic_snapshot_survives_a_kill(zenoh_router, zenoh_session, run_keys, tmp_path):
    """With buffer.save_interval set, a buffer that is SIGKILLed (no clean exit, no final save)
    restarts with the grids of its last snapshot, and kept ingesting while it saved."""
    buffer = start_buffer(zenoh_router, run_keys, tmp_path, "--set", "buffer.save_interval=0.5")
    try:
        with ready_metrics(zenoh_session, run_keys) as metrics:
            publish_grids(zenoh_session, run_keys, batches=3, size=100)
            metrics.wait_for(lambda f: f["size"] == 300, timeout=10)
            saved = metrics.wait_for(lambda f: f["saves"]["count"] >= 2, timeout=10)
            assert saved["saves"]["errors"] == 0
        buffer.kill()  # SIGKILL: only a periodic snapshot can have written buffer.npz
        buffer.wait(5)
        assert (tmp_path / "buffer.npz").is_file()
        buffer = start_buffer(zenoh_router, run_keys, tmp_path)
        with ready_metrics(zenoh_session, run_keys) as metrics:
            fields = metrics.wait_for(lambda f: f["uptime_s"] >= 0, timeout=10)
            assert fields["size"] == 300
            assert_labels_match(sample(zenoh_session, run_keys, 128))
    finally:
        buffer.stop()


def test_capacity_evicts_the_oldest_grids(zenoh_router, zenoh_session, run_keys, tmp_path):
    buffer = start_buffer(zenoh_router, run_keys, tmp_path, "--no-persist", "--set", "buffer.capacity=500")
    try:
        with ready_metrics(zenoh_session, run_keys) as metrics:
            grids = MessagePublisher(zenoh_session, run_keys.grids, "test-actor")
            old = GridSource("old-actor", classes=[0, 1, 2, 3, 4])
            new = GridSource("new-actor", classes=[5, 6, 7, 8, 9])
            for _ in range(6):
                grids.publish(old.batch(100))
            for _ in range(6):
                grids.publish(new.batch(100))
            fields = metrics.wait_for(lambda f: f["inserted_total"] == 1200, timeout=10)
            assert 500 - 16 < fields["size"] <= 500  # whole chunks of up to 16 grids go at once
            assert fields["evicted_total"] == 1200 - fields["size"] and fields["capacity"] == 500
            for split in ("train", "holdout"):
                reply = sample(zenoh_session, run_keys, 512, split=split)
                assert_labels_match(reply)
                assert reply.labels.min() >= 5  # only the newest grids are left
            grids.close()
    finally:
        buffer.stop()


# --------------------------------------------------------------------------------------------
# Issue 10, finding 5: a buffer that loses nothing it accepted, and never overwrites what it
# could not read.


def _restart_size(router, keys, session, checkpoint_dir) -> tuple[ServiceProcess, dict]:
    buffer = start_buffer(router, keys, checkpoint_dir)
    with ready_metrics(session, keys) as metrics:
        fields = metrics.wait_for(lambda f: f["uptime_s"] >= 0, timeout=10)
    return buffer, fields


def test_a_killed_buffer_loses_no_accepted_grid(zenoh_router, zenoh_session, run_keys, tmp_path):
    """kill -9 with no snapshot written yet (save_interval 600 s): every grid comes back from
    the journal; a journal record cut short by the kill is dropped, the rest replayed."""
    buffer = start_buffer(zenoh_router, run_keys, tmp_path)
    try:
        with ready_metrics(zenoh_session, run_keys) as metrics:
            publish_grids(zenoh_session, run_keys, batches=5, size=100)
            fields = metrics.wait_for(lambda f: f["size"] == 500 and f["journal"]["records"] == 5, timeout=10)
            assert fields["saves"]["count"] == 0
        buffer.kill()
        buffer.wait(5)
        assert not (tmp_path / "buffer.npz").exists()
        buffer, fields = _restart_size(zenoh_router, run_keys, zenoh_session, tmp_path)
        assert fields["size"] == 500 and fields["journal"]["replayed"] == 5
        assert_labels_match(sample(zenoh_session, run_keys, 128))
        with ready_metrics(zenoh_session, run_keys) as metrics:
            publish_grids(zenoh_session, run_keys, batches=2, size=50)
            metrics.wait_for(lambda f: f["size"] == 600, timeout=10)
        buffer.kill()
        buffer.wait(5)
        # A write cut short by the kill: half a record at the end of the newest journal file.
        newest = max(tmp_path.glob("buffer.journal.*"), key=lambda p: int(p.suffix[1:]))
        with open(newest, "ab") as handle:
            handle.write(b"TJR1\x10\x00\x00\x00")
        buffer, fields = _restart_size(zenoh_router, run_keys, zenoh_session, tmp_path)
        assert fields["size"] == 600 and fields["files_kept_aside"] == []
        buffer.stop()  # a clean exit snapshots and compacts the journal
        assert (tmp_path / "buffer.npz").is_file()
        buffer, fields = _restart_size(zenoh_router, run_keys, zenoh_session, tmp_path)
        assert fields["size"] == 600 and fields["journal"]["replayed"] == 0
    finally:
        buffer.stop()


def test_corrupt_metadata_never_costs_the_snapshot(zenoh_router, zenoh_session, run_keys, tmp_path):
    buffer = start_buffer(zenoh_router, run_keys, tmp_path, "--set", "buffer.save_interval=0.3")
    try:
        with ready_metrics(zenoh_session, run_keys) as metrics:
            publish_grids(zenoh_session, run_keys, batches=3, size=100)
            metrics.wait_for(lambda f: f["size"] == 300 and f["saves"]["count"] >= 2, timeout=10)
        buffer.stop()
        (tmp_path / "buffer.json").write_bytes(b"{\x00 not json")
        for path in tmp_path.glob("buffer.journal.*"):
            path.unlink()  # only the snapshot can hold the grids now
        buffer, fields = _restart_size(zenoh_router, run_keys, zenoh_session, tmp_path)
        assert fields["size"] == 300
        kept = [p for p in tmp_path.iterdir() if p.name.startswith("buffer.json.unreadable-")]
        assert len(kept) == 1 and kept[0].read_bytes() == b"{\x00 not json"
        assert "unreadable metadata" in buffer.text()
    finally:
        buffer.stop()


def test_a_truncated_snapshot_is_kept_aside_with_a_clear_error(zenoh_router, zenoh_session, run_keys, tmp_path):
    buffer = start_buffer(zenoh_router, run_keys, tmp_path)
    try:
        with ready_metrics(zenoh_session, run_keys) as metrics:
            publish_grids(zenoh_session, run_keys, batches=2, size=100)
            metrics.wait_for(lambda f: f["size"] == 200, timeout=10)
        buffer.stop()
        snapshot = tmp_path / "buffer.npz"
        truncated = snapshot.read_bytes()[: snapshot.stat().st_size // 2]
        snapshot.write_bytes(truncated)
        buffer, fields = _restart_size(zenoh_router, run_keys, zenoh_session, tmp_path)
        kept = [p for p in tmp_path.iterdir() if p.name.startswith("buffer.npz.unreadable-")]
        assert len(kept) == 1 and kept[0].read_bytes() == truncated  # intact, under a new name
        assert fields["files_kept_aside"] == [str(kept[0])]
        text = buffer.text()
        assert "unreadable snapshot (BadZipFile" in text and "Traceback" not in text
        assert fields["size"] == 0  # its grids are in the kept file, not guessed at
    finally:
        buffer.stop()
