"""common.transport.replay_client: one request in flight, the next sent as a good reply arrives,
refusals and silence told apart; against a stand-in buffer, then against real tables behind a
real router on a free port."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest

import common.transport.replay_client as replay_client
from common.config.build import build_config
from common.replay.grid_table import GridTable
from common.replay.segment_table import SegmentTable
from common.transport.keys import Keys
from common.transport.messages import SampleReply, SampleRequest, SegmentRequest
from common.transport.query import QueryServer, Reply, RequestError
from common.transport.replay_client import NoReply, SampleClient, SegmentClient
from common.transport.session import open_session
from tests.common.transport.samples import make_grid_batch, make_segment, realistic_grids
from tests.zenoh_fixtures import run_keys, wait_for_queryable, zenoh_router, zenoh_session  # noqa: F401 - fixtures

KEYS = Keys("replay-client-test")


class FakeBuffer:
    """Stands in for the session and the buffer's queryables: records each request as it is sent
    and answers it (`answer(request)`: a reply message or an exception) when the client waits."""

    def __init__(self, answer) -> None:
        self.answer = answer
        self.requests: list = []
        self.refuse_to_send = False

    def request_async(self, session, key, payload, attachment, timeout):
        if self.refuse_to_send:
            raise RuntimeError("session closing")
        request = (SampleRequest if key == KEYS.buffer_sample else SegmentRequest).decode(payload, attachment)
        self.requests.append(request)
        return SimpleNamespace(one=lambda: self._reply(request))

    def _reply(self, request) -> Reply:
        result = self.answer(request)
        if isinstance(result, Exception):
            raise result
        payload, attachment = result.encode()
        return Reply("key", payload, attachment)


def grids_reply(request: SampleRequest, object_set: str = "reference") -> SampleReply:
    n = request.batch_size
    return SampleReply(grids=realistic_grids(n, seed=request.seed or 0), labels=np.zeros(n, np.int16), num_classes=10,
                       split=request.split, object_set=object_set)


@pytest.fixture
def buffer(monkeypatch) -> FakeBuffer:
    fake = FakeBuffer(grids_reply)
    monkeypatch.setattr(replay_client, "request_async", fake.request_async)
    return fake


def sample_client() -> SampleClient:
    return SampleClient(None, KEYS, "learner", max_bytes=64 << 20, timeout=1.0, num_classes=10, object_set="reference")


def asked(fake: FakeBuffer) -> list[tuple]:
    return [(r.batch_size, r.split, r.seed) for r in fake.requests]


def test_the_next_request_travels_while_the_caller_trains(buffer):
    client = sample_client()
    reply = client.fetch_samples(64, prefetch=64)
    assert reply.status == "ok" and len(reply) == 64
    assert asked(buffer) == [(64, "train", None), (64, "train", None)]  # the next one sent at once
    assert client.in_flight == {"batch_size": 64, "split": "train"}
    client.fetch_samples(64, prefetch=128)  # the one in flight is the one wanted
    assert asked(buffer)[2:] == [(128, "train", None)]
    assert [r.seq for r in buffer.requests] == [0, 1, 2] and {r.sender for r in buffer.requests} == {"learner"}
    assert client.stats()["sent"] == 3 and client.stats()["ok"] == 2


def test_a_request_for_something_else_or_with_a_seed_is_sent_anew(buffer):
    client = sample_client()
    client.fetch_samples(64, prefetch=64)
    assert len(client.fetch_samples(256)) == 256  # not what was in flight: asked again, no prefetch
    assert asked(buffer)[2:] == [(256, "train", None)] and client.in_flight is None
    client.fetch_samples(32, prefetch=32)
    seeded = client.fetch_samples(32, seed=7)  # a seeded draw is never the one sent ahead
    assert asked(buffer)[-1] == (32, "train", 7)
    np.testing.assert_array_equal(seeded.grids, realistic_grids(32, seed=7))


def test_refusals_silence_and_bad_replies_are_told_apart(buffer):
    client = sample_client()
    buffer.answer = lambda request: SampleReply.refusal("not_ready", "ratio reached", num_classes=10)
    refused = client.fetch_samples(64, prefetch=64)
    assert refused.status == "not_ready" and client.in_flight is None  # nothing sent ahead of a refusal
    assert client.backoff_s(refused) == replay_client.SAMPLE_REFUSED_BACKOFF_S
    assert client.stats()["last_error"] == "not_ready: ratio reached"

    buffer.answer = lambda request: RequestError("no reply within 1.0 s")
    silent = client.fetch_samples(64)
    assert isinstance(silent, NoReply) and not silent.bad_reply and "no reply" in str(silent)
    assert client.backoff_s(silent) == replay_client.NO_REPLY_BACKOFF_S

    buffer.answer = lambda request: grids_reply(request, object_set="generated:1:10")
    other = client.fetch_samples(64)
    assert isinstance(other, NoReply) and other.bad_reply and "generated:1:10" in str(other)

    buffer.refuse_to_send = True
    unsent = client.fetch_samples(64)
    assert isinstance(unsent, NoReply) and "request not sent" in str(unsent)
    stats = client.stats()
    assert (stats["refused"], stats["failed"], client.no_reply, client.bad_replies) == (1, 3, 2, 1)
    buffer.refuse_to_send = False
    buffer.answer = grids_reply
    assert client.fetch_samples(8).status == "ok"  # and it goes on


def test_segment_requests_keep_one_in_flight(buffer):
    client = SegmentClient(None, KEYS, "ppo", max_bytes=64 << 20)
    table = SegmentTable(capacity=8, max_lag=2)
    for seed in range(3):
        table.insert(make_segment(seed=seed))
    buffer.answer = lambda request: table.reply(request.max_segments, request.min_explorer_version)
    assert client.request(2, min_explorer_version=0)
    assert client.request(5, min_explorer_version=1)  # one is in flight: it stays as it was
    assert [(r.max_segments, r.min_explorer_version) for r in buffer.requests] == [(2, 0)]
    reply = client.receive()
    assert reply.status == "ok" and len(reply.segments) == 2 and reply.queued == 1
    assert isinstance(client.receive(), NoReply)  # nothing in flight
    client.request(5, 0)
    assert len(client.receive().segments) == 1
    client.request(5, 0)
    empty = client.receive()
    assert empty.status == "empty" and client.backoff_s(empty) == replay_client.SEGMENTS_EMPTY_BACKOFF_S


@pytest.mark.timeout(60)
def test_against_the_tables_behind_a_real_router(zenoh_router, zenoh_session, run_keys):
    config = build_config("smoke", overrides=["schedule.mode=alternating"])
    table = GridTable(config, SimpleNamespace(num_classes=10, spec="reference"), seed=0)
    table.insert(make_grid_batch(200))

    def serve(payload: bytes, attachment: bytes):
        request = SampleRequest.decode(payload, attachment)
        return table.sample(request.batch_size, request.split, seed=request.seed).encode()

    with QueryServer(zenoh_session, run_keys.buffer_sample, serve):
        with open_session("client", connect=[zenoh_router.endpoint]) as learner:
            assert wait_for_queryable(learner, run_keys.buffer_sample, 5)
            client = SampleClient(learner, run_keys, "learner", max_bytes=64 << 20, timeout=5.0, num_classes=10,
                                  object_set="reference")
            reply = client.fetch_samples(64, prefetch=64)
            assert reply.status == "ok" and reply.grids.shape == (64, 1, 60, 60) and reply.buffer_size == 200
            assert client.fetch_samples(64).status == "ok" and client.stats()["sent"] == 2
            segments = SegmentClient(learner, run_keys, "ppo", max_bytes=64 << 20, timeout=0.5)
            segments.request(1, 0)
            silent = segments.receive()  # no segment queryable here: silence, then NoReply
            assert isinstance(silent, NoReply) and not silent.bad_reply
