"""common.transport.weights_server and common.transport.weights_client, against a real router
process on a free port."""

from __future__ import annotations

import time

import numpy as np
import pytest

from common.transport.session import open_session
from common.transport.weights_client import WeightsClient
from common.transport.weights_server import WeightsServer
from tests.zenoh_fixtures import (  # noqa: F401 - fixtures
    run_keys,
    wait_until,
    zenoh_router,
    zenoh_session,
)

pytestmark = pytest.mark.timeout(60)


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
