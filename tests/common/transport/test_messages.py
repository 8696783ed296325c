"""The messages of common.transport.messages: every one round-trips, keeps the header it has always
had, and refuses what its declaration or its rules refuse."""

from __future__ import annotations

import hashlib
import json

import numpy as np
import pytest
import zstandard

from common.sim.grid import CURRENT, GRID_SHAPE
from common.transport.codec import SCHEMA_VERSION, WireError
from common.transport.messages import (
    Control,
    GridBatch,
    Metrics,
    SampleReply,
    SampleRequest,
    Segment,
    SegmentReply,
    SegmentRequest,
    Weights,
    WeightsNotice,
    episode_id,
)
from tests.common.transport.samples import (
    array_specs,
    make_grid_batch,
    make_segment,
    realistic_grids,
    tamper,
    weights_msg,
)


# ------------------------------------------------------------------------------------------
# Round trips


def test_grid_batch_round_trip_and_compression():
    batch = make_grid_batch(256)
    payload, attachment = batch.encode()
    header = json.loads(attachment)
    assert header["schema"] == "tandem.GridBatch" and header["v"] == SCHEMA_VERSION
    assert header["codec"] == "zstd" and len(payload) < batch.grids.nbytes / 5
    back = GridBatch.decode(payload, attachment)
    for name in ("grids", "labels", "episode_ids", "step_indices", "episode_end"):
        np.testing.assert_array_equal(getattr(back, name), getattr(batch, name))
        assert getattr(back, name).dtype == getattr(batch, name).dtype
    assert (back.num_classes, back.object_set, back.explorer_version, back.discriminator_version) == (10, "reference", 3, 5)
    assert (back.sender, back.seq, len(back)) == ("actor-1", 7, 256)
    assert back.grids.flags.writeable


def test_empty_grid_batch_round_trips():
    batch = make_grid_batch(0)
    back = GridBatch.decode(*batch.encode())
    assert len(back) == 0 and back.grids.shape == (0, *GRID_SHAPE)


def test_lossless_dtype_conversion_on_encode():
    batch = make_grid_batch(4).replace(labels=[1, 2, 3, 4], step_indices=[0, 1, 2, 3], episode_end=[0, 0, 0, 1])
    back = GridBatch.decode(*batch.encode())
    assert back.labels.dtype == np.int16 and back.episode_end.tolist() == [False, False, False, True]
    with pytest.raises(WireError, match="without loss"):
        make_grid_batch(4).replace(labels=np.array([1, 2, 3, 40000])).encode()


def test_segment_round_trip():
    segment = make_segment()
    back = Segment.decode(*segment.encode())
    for name in ("obs", "actions", "logprobs", "values", "rewards", "dones", "bootstrap_values", "bootstrap_dones"):
        np.testing.assert_array_equal(getattr(back, name), getattr(segment, name))
        assert getattr(back, name).dtype == getattr(segment, name).dtype
    assert (back.num_steps, back.num_envs, back.explorer_version, back.sender, back.seq) == (8, 4, 2, "actor-2", 11)
    # No teacher (the paper's PPO): every step says so.
    assert back.teacher_actions.dtype == np.int8 and (back.teacher_actions == -1).all()


def test_segment_carries_the_teachers_moves():
    teacher = np.random.default_rng(1).integers(-1, 4, (8, 4))
    back = Segment.decode(*make_segment().replace(teacher_actions=teacher).encode())
    np.testing.assert_array_equal(back.teacher_actions, teacher)


def test_weights_and_notice_round_trip():
    data = np.random.default_rng(0).bytes(100_000)
    weights = weights_msg(data)
    payload, attachment = weights.encode()
    assert payload == data  # weights are sent raw: they do not compress
    back = Weights.decode(payload, attachment)
    assert back.data == data and back.notice == weights.notice
    assert back.notice.sha256 == hashlib.sha256(data).hexdigest() and back.notice.nbytes == len(data)
    notice_back = WeightsNotice.decode(*weights.notice.encode())
    assert notice_back == weights.notice


def test_requests_and_replies_round_trip():
    request = SampleRequest(batch_size=64, split="holdout", seed=9, sender="ld", seq=2)
    assert SampleRequest.decode(*request.encode()) == request
    assert SampleRequest.decode(*SampleRequest(batch_size=1).encode()).seed is None

    reply = SampleReply(grids=realistic_grids(16), labels=np.arange(16, dtype=np.int16) % 10, num_classes=10, split="train", buffer_size=500, holdout_size=100, inserted_total=600, sender="buffer")
    back = SampleReply.decode(*reply.encode())
    np.testing.assert_array_equal(back.grids, reply.grids)
    np.testing.assert_array_equal(back.labels, reply.labels)
    assert (back.status, back.buffer_size, back.holdout_size, back.inserted_total) == ("ok", 500, 100, 600)
    refusal = SampleReply.decode(*SampleReply.refusal("not_ready", "200 of 1000 grids", num_classes=10).encode())
    assert refusal.status == "not_ready" and len(refusal) == 0 and "200" in refusal.message

    seg_request = SegmentRequest(max_segments=3, min_explorer_version=5, sender="le", seq=1)
    assert SegmentRequest.decode(*seg_request.encode()) == seg_request

    segments = [make_segment(8, 4, seed=1), make_segment(4, 2, seed=2).replace(sender="actor-9", seq=99)]
    seg_reply = SegmentReply(segments=segments, queued=7, dropped_stale=2, sender="buffer")
    back = SegmentReply.decode(*seg_reply.encode())
    assert [s.sender for s in back.segments] == ["actor-2", "actor-9"] and [s.seq for s in back.segments] == [11, 99]
    np.testing.assert_array_equal(back.segments[1].obs, segments[1].obs)
    np.testing.assert_array_equal(back.segments[0].rewards, segments[0].rewards)
    assert (back.queued, back.dropped_stale) == (7, 2)
    empty = SegmentReply.decode(*SegmentReply(status="empty", message="no segments").encode())
    assert empty.segments == [] and empty.status == "empty"


def test_metrics_and_control_round_trip():
    metrics = Metrics(service="actor", id="3", fields={"steps_per_s": np.float32(12.5), "success_rate": float("nan"),
                                                       "env_steps": np.int64(4), "weights_applied": {"a": [1, 2]}}, seq=5)
    back = Metrics.decode(*metrics.encode())
    assert back.service == "actor" and back.id == "3" and back.seq == 5 and back.sender == "actor/3"
    assert back.fields == {"steps_per_s": 12.5, "success_rate": None, "env_steps": 4, "weights_applied": {"a": [1, 2]}}
    assert back.problems == ()
    assert abs(back.time - metrics.time) < 1e-6
    control = Control(what="phase", data={"phase": "discriminator", "iteration": 3})
    assert Control.decode(*control.encode()).data == {"phase": "discriminator", "iteration": 3}


# ------------------------------------------------------------------------------------------
# Malformed input


def test_segment_numbers_outside_sane_bounds_are_refused():
    """Issue 10, finding 2: a segment with rewards of 3e38 passed validation and turned the
    explorer's weights to NaN. Finite but absurd rewards, values and log-probabilities are
    refused on both sides of the wire."""
    segment = make_segment()
    payload, attachment = segment.encode()
    raw = bytearray(zstandard.ZstdDecompressor().decompress(payload))
    rewards_at = segment.obs.nbytes + segment.actions.nbytes + segment.logprobs.nbytes + segment.values.nbytes
    raw[rewards_at : rewards_at + 4] = np.float32(3e38).tobytes()
    with pytest.raises(WireError, match=r"\|rewards\| must be at most 100"):
        Segment.decode(bytes(raw), tamper(attachment, codec="raw"))
    cases = {
        "rewards": (np.float32(3e38), r"\|rewards\| must be at most"),
        "values": (np.float32(-1e6), r"\|values\| must be at most"),
        "logprobs": (np.float32(-1e4), r"logprobs must be in \[-100"),
    }
    for name, (value, match) in cases.items():
        array = getattr(segment, name).copy()
        array[2, 3] = value
        with pytest.raises(WireError, match=match):
            segment.replace(**{name: array}).encode()
    boot = segment.bootstrap_values.copy()
    boot[0] = 5e4
    with pytest.raises(WireError, match=r"\|bootstrap_values\| must be at most"):
        segment.replace(bootstrap_values=boot).encode()
    # the paper's rewards (0 or 1) and ordinary values and log-probabilities pass
    ok = segment.replace(rewards=np.ones((8, 4), np.float32), logprobs=np.full((8, 4), -30.0, np.float32))
    assert Segment.decode(*ok.encode()).rewards.max() == 1.0


def test_versions_beyond_the_exact_range_are_refused():
    payload, attachment = make_grid_batch(4).encode()
    with pytest.raises(WireError, match="explorer_version.*above"):
        GridBatch.decode(payload, tamper(attachment, explorer_version=10**30))


def test_bad_shapes_and_dtypes():
    payload, attachment = make_grid_batch(4).encode()
    specs = array_specs(attachment)

    wrong_dtype = [dict(s) for s in specs]
    wrong_dtype[1]["dtype"] = "<u2"  # labels declared uint16: same size, wrong type
    with pytest.raises(WireError, match="'labels' must be int16"):
        GridBatch.decode(payload, tamper(attachment, arrays=wrong_dtype))

    big_endian = [dict(s) for s in specs]
    big_endian[1]["dtype"] = ">i2"
    with pytest.raises(WireError, match="'labels' must be int16"):
        GridBatch.decode(payload, tamper(attachment, arrays=big_endian))

    object_dtype = [dict(s) for s in specs]
    object_dtype[1]["dtype"] = "|O"
    with pytest.raises(WireError, match="not allowed"):
        GridBatch.decode(payload, tamper(attachment, arrays=object_dtype))

    reshaped = [dict(s) for s in specs]
    reshaped[0]["shape"] = [4, 60, 60, 1]
    with pytest.raises(WireError, match=r"\(N, 1, 60, 60\)"):
        GridBatch.decode(payload, tamper(attachment, arrays=reshaped))

    # labels one shorter, episode ids one longer: the byte total still matches the payload
    shifted = [dict(s) for s in specs]
    shifted[1]["shape"] = [3]
    shifted[4]["shape"] = [6]
    with pytest.raises(WireError, match="'labels' must have shape"):
        GridBatch.decode(payload, tamper(attachment, arrays=shifted, raw_nbytes=json.loads(attachment)["raw_nbytes"]))

    negative = [dict(s) for s in specs]
    negative[0]["shape"] = [-4, 1, 60, 60]
    with pytest.raises(WireError, match="invalid shape"):
        GridBatch.decode(payload, tamper(attachment, arrays=negative))

    renamed = [dict(s) for s in specs]
    renamed[2]["name"] = "episode_id"
    with pytest.raises(WireError, match="unexpected arrays|missing"):
        GridBatch.decode(payload, tamper(attachment, arrays=renamed))

    with pytest.raises(WireError, match="shape"):
        make_grid_batch(4).replace(labels=np.zeros(3, np.int16)).encode()
    with pytest.raises(WireError, match="must be uint8"):
        make_grid_batch(4).replace(grids=np.zeros((4, 1, 60, 60), np.float32)).encode()


def test_bad_values_rejected_on_both_sides():
    batch = make_grid_batch(4)
    marked = batch.grids.copy()
    marked[0, 0, 5, 5] = CURRENT  # the discriminator's view has no marker
    # Grids are checked once, where they arrive: encode() trusts the sender's, decode() refuses.
    with pytest.raises(WireError, match=r"tandem.GridBatch: 'grids': grid values must be 0 \(free\), 127 "
                                        r"\(unexplored\), 255 \(contact\); found 63 \(1 cells, the first in grid 0 at row 5"):
        GridBatch.decode(*batch.replace(grids=marked).encode())
    with pytest.raises(WireError, match="labels must be in"):
        batch.replace(labels=np.array([0, 1, 2, 10], np.int16)).encode()
    with pytest.raises(WireError, match="labels must be in"):
        batch.replace(labels=np.array([0, -1, 2, 3], np.int16)).encode()

    # Tamper with raw payloads to check the receiving side independently of encode().
    raw = make_grid_batch(4).replace(grids=np.zeros((4, 1, 60, 60), np.uint8))
    payload, attachment = raw.encode()
    raw_payload = bytearray(zstandard.ZstdDecompressor().decompress(payload))
    raw_header = tamper(attachment, codec="raw")
    assert len(GridBatch.decode(bytes(raw_payload), raw_header)) == 4
    bad = bytearray(raw_payload)
    bad[100] = 63
    with pytest.raises(WireError, match=r"found 63 "):
        GridBatch.decode(bytes(bad), raw_header)
    bad = bytearray(raw_payload)
    labels_at = 4 * 3600
    bad[labels_at : labels_at + 2] = np.int16(99).tobytes()
    with pytest.raises(WireError, match="labels must be in"):
        GridBatch.decode(bytes(bad), raw_header)
    bad = bytearray(raw_payload)
    bad[-1] = 2  # episode_end bool holding a 2
    with pytest.raises(WireError, match="other than 0 and 1"):
        GridBatch.decode(bytes(bad), raw_header)


def test_segment_bad_values():
    segment = make_segment()
    rewards = segment.rewards.copy()
    rewards[1, 1] = np.nan
    with pytest.raises(WireError, match="NaN"):
        segment.replace(rewards=rewards).encode()
    values = segment.values.copy()
    values[0, 0] = np.inf
    with pytest.raises(WireError, match="NaN or infinity"):
        segment.replace(values=values).encode()
    with pytest.raises(WireError, match="actions must be non-negative"):
        segment.replace(actions=np.full((8, 4), -1, np.int8)).encode()
    with pytest.raises(WireError, match=r"teacher_actions must be moves in \[0, 4\) or -1"):
        segment.replace(teacher_actions=np.full((8, 4), 4, np.int8)).encode()
    with pytest.raises(WireError, match="teacher_actions"):
        segment.replace(teacher_actions=np.zeros((8, 3), np.int8)).encode()
    # An all-in-one explorer's predictions (4 + object) travel too; the learner checks its own range.
    segment.replace(actions=np.full((8, 4), 13, np.int8)).encode()
    with pytest.raises(WireError, match=r"logprobs must be in \[-100.0, 0\]"):
        segment.replace(logprobs=np.ones((8, 4), np.float32)).encode()
    obs = segment.obs.copy()
    obs[0, 1, 0, 0, 0] = 1
    with pytest.raises(WireError, match=r"'obs': grid values must be .*63 \(finger\).*; found 1 \(1 cells, the first in grid 1 "):
        Segment.decode(*segment.replace(obs=obs).encode())  # the receiver checks the grids
    with pytest.raises(WireError, match="bootstrap_values"):
        segment.replace(bootstrap_values=np.zeros(3, np.float32)).encode()

    # A NaN smuggled into the payload is caught on receipt.
    payload, attachment = segment.encode()
    raw = bytearray(zstandard.ZstdDecompressor().decompress(payload))
    offset = segment.obs.nbytes + segment.actions.nbytes + segment.logprobs.nbytes  # values start here
    raw[offset : offset + 4] = np.float32(np.nan).tobytes()
    with pytest.raises(WireError, match="'values' contains NaN"):
        Segment.decode(bytes(raw), tamper(attachment, codec="raw"))


def test_weights_verification():
    weights = weights_msg()
    payload, attachment = weights.encode()
    with pytest.raises(WireError, match="payload has"):
        Weights.decode(payload[:-1], attachment)
    tampered = bytearray(payload)
    tampered[0] ^= 0xFF
    with pytest.raises(WireError, match="sha256"):
        Weights.decode(bytes(tampered), attachment)
    with pytest.raises(WireError, match="sha256 must be"):
        Weights.decode(payload, tamper(attachment, sha256="abc"))
    with pytest.raises(WireError, match="kind must be"):
        Weights.decode(payload, tamper(attachment, kind="critic"))
    with pytest.raises(WireError, match="exceeds the limit"):
        Weights.decode(payload, attachment, max_bytes=100)
    with pytest.raises(WireError, match="wrong schema"):
        WeightsNotice.decode(payload, attachment)
    with pytest.raises(WireError, match="no payload"):
        WeightsNotice.decode(b"x", weights.notice.encode()[1])
    with pytest.raises(WireError, match="sha256"):
        Weights(notice=weights.notice, data=b"\x00" * weights.notice.nbytes).encode()


def test_request_and_reply_validation():
    _, attachment = SampleRequest(batch_size=8).encode()
    with pytest.raises(WireError, match="above"):
        SampleRequest.decode(b"", tamper(attachment, batch_size=10**9))
    with pytest.raises(WireError, match="split"):
        SampleRequest.decode(b"", tamper(attachment, split="test"))
    with pytest.raises(WireError, match="batch_size"):
        SampleRequest(batch_size=0).encode()
    with pytest.raises(WireError, match="carries no grids"):
        SampleReply(grids=realistic_grids(2), labels=np.zeros(2, np.int16), num_classes=3, status="not_ready").encode()
    with pytest.raises(WireError, match="at least one grid"):
        SampleReply.refusal("ok", "", num_classes=3).encode()
    with pytest.raises(WireError, match="status must be"):
        SampleReply.refusal("maybe", "", num_classes=3).encode()
    payload, attachment = SegmentReply(segments=[make_segment(2, 2)]).encode()
    with pytest.raises(WireError, match="at least one segment"):
        SegmentReply.decode(payload, tamper(attachment, segments=[]))
    items = json.loads(attachment)["segments"]
    items[0]["explorer_version"] = -3
    with pytest.raises(WireError, match="explorer_version"):
        SegmentReply.decode(payload, tamper(attachment, segments=items))


def test_metrics_validation():
    payload, attachment = Metrics(service="buffer", id="0", fields={"size": 1}).encode()
    with pytest.raises(WireError, match="not valid JSON"):
        Metrics.decode(b"{oops", attachment)
    with pytest.raises(WireError, match="NaN"):
        Metrics.decode(b'{"service":"a","id":"b","time":1.0,"fields":{"x":NaN}}', attachment)
    with pytest.raises(WireError, match="'fields' is missing"):
        Metrics.decode(b'{"service":"a","id":"b","time":1.0}', attachment)
    with pytest.raises(WireError, match="exceeds"):
        Metrics.decode(b" " * (Metrics.MAX_BODY_BYTES + 1), attachment)
    with pytest.raises(WireError, match="not JSON"):
        Metrics(service="a", id="b", fields={"x": object()}).encode()


def test_sample_reply_values_are_checked_where_they_arrive():
    """The buffer's replies carry grids the store validated on insert: encode checks shapes and
    status only, and decode, the next trust boundary, checks every value."""
    grids = realistic_grids(4)
    grids[0, 0, 0, 0] = 1  # not a grid value
    payload, attachment = SampleReply(grids=grids, labels=np.zeros(4, np.int16), num_classes=10).encode()
    with pytest.raises(WireError, match="grids"):
        SampleReply.decode(payload, attachment)
    payload, attachment = SampleReply(grids=realistic_grids(4), labels=np.full(4, 10, np.int16), num_classes=10).encode()
    with pytest.raises(WireError, match="labels"):
        SampleReply.decode(payload, attachment)


def test_episode_ids_are_unique_across_actors():
    ids = {episode_id(f"actor-{a}", c) for a in range(50) for c in range(200)}
    assert len(ids) == 50 * 200
    assert all(0 <= i < 2**63 for i in ids)


# ------------------------------------------------------------------------------------------
# The wire layout


_COMMON = ["schema", "v", "sender", "seq"]
_PACKING = ["codec", "raw_nbytes", "arrays"]
_NOTICE = ["kind", "version", "arch", "object_set", "num_classes", "nbytes", "sha256", "published_at"]


@pytest.mark.parametrize("message, keys, arrays", [
    (make_grid_batch(4), ["num_classes", "object_set", "explorer_version", "discriminator_version", *_PACKING],
     ["grids", "labels", "episode_ids", "step_indices", "episode_end"]),
    (make_segment(), ["explorer_version", "discriminator_version", *_PACKING],
     ["obs", "actions", "logprobs", "values", "rewards", "dones", "bootstrap_values", "bootstrap_dones", "teacher_actions"]),
    (weights_msg().notice, _NOTICE, None),
    (weights_msg(), _NOTICE, None),
    (SampleRequest(batch_size=1), ["batch_size", "split", "seed"], None),
    (SampleReply.refusal("empty", "", num_classes=3), ["status", "message", "buffer_size", "holdout_size", "inserted_total",
     "split", "num_classes", "object_set", "explorer_version", "discriminator_version", *_PACKING], ["grids", "labels"]),
    (SegmentRequest(), ["max_segments", "min_explorer_version"], None),
    (SegmentReply(segments=[make_segment(2, 2)]), ["status", "message", "queued", "dropped_stale", "segments", *_PACKING],
     ["0/obs", "0/actions", "0/logprobs", "0/values", "0/rewards", "0/dones", "0/bootstrap_values", "0/bootstrap_dones",
      "0/teacher_actions"]),
    (Metrics(service="buffer", id="0", fields={"size": 1}), [], None),
    (Control(what="phase"), ["what", "time", "data"], None),
])
def test_headers_keep_the_layout_they_have_always_had(message, keys, arrays):
    """Declaration order is wire order: the header's keys and the payload's arrays are those the
    older, hand-written codec sent and reads (and that the buffer's journal holds on disk)."""
    _, attachment = message.encode()
    header = json.loads(attachment)
    assert list(header) == _COMMON + keys
    if arrays is not None:
        assert [spec["name"] for spec in header["arrays"]] == arrays


def test_bytes_of_a_request_and_a_listed_segment():
    assert SampleRequest(batch_size=64, split="holdout", seed=9, sender="ld", seq=2).encode() == (
        b"", b'{"schema":"tandem.SampleRequest","v":1,"sender":"ld","seq":2,"batch_size":64,"split":"holdout","seed":9}')
    _, attachment = SegmentReply(segments=[make_segment(2, 2)]).encode()
    assert json.loads(attachment)["segments"] == [{"sender": "actor-2", "seq": 11, "explorer_version": 2,
                                                   "discriminator_version": 4}]
    assert json.loads(Metrics(service="buffer", id="0", time=1.5, fields={"size": 1}).encode()[0]) == {
        "service": "buffer", "id": "0", "time": 1.5, "fields": {"size": 1}}
