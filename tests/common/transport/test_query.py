"""common.transport.query, against a real router process on a free port."""

from __future__ import annotations

import time

import numpy as np
import pytest

from common.transport.query import QueryServer, RequestError, request, request_async
from common.transport.session import open_session
from common.transport.messages import SampleReply, SampleRequest
from tests.common.transport.samples import realistic_grids
from tests.zenoh_fixtures import (  # noqa: F401 - fixtures
    run_keys,
    wait_for_queryable,
    zenoh_router,
    zenoh_session,
)

pytestmark = pytest.mark.timeout(60)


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
