"""common.transport.session (and the router service that sessions connect to), against a real
router process on a free port."""

from __future__ import annotations

import json
import signal
import time

import pytest
import zenoh

from common.transport.pubsub import QueueSubscriber
from common.transport.session import RouterUnreachable, make_config, open_session
from common.transport.messages import Metrics
from tests.zenoh_fixtures import (  # noqa: F401 - fixtures
    RouterProcess,
    free_port,
    run_keys,
    wait_for_matching,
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


def test_messages_over_the_configured_limit_are_dropped_on_arrival(zenoh_router, zenoh_session, run_keys):
    """Issue 10, finding 6: the receive limit of a service's session follows
    transport.max_message_bytes, so a huge message is discarded by zenoh before it is
    reassembled, and what follows still arrives. (Between the two limits the service's own
    decoder refuses, counts and logs: tests/services/test_buffer.py.)"""
    from common.config.build import build_config
    from common.transport.session import open_client, zenoh_message_limit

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


PUBLISH_AND_LEAVE = """
import os, sys, time
import zenoh
from common.config.schema import TransportConfig
from common.transport.session import open_client
with open_client(TransportConfig(router=sys.argv[1]), wait=10.0) as session:
    publisher = session.declare_publisher("probe/shm", congestion_control=zenoh.CongestionControl.BLOCK)
    for _ in range(5):
        publisher.put(os.urandom(4 << 20))
    time.sleep(1.0)  # closing the session at once would discard what zenoh still holds
"""


@pytest.mark.timeout(120)
def test_services_sessions_leave_no_shared_memory_pool_behind():
    """Issue 20's 67 MiB steps: with zenoh's shared memory on, every new publishing session mapped
    its 64 MiB pool into the router (and each receiver), which kept it after the publisher left,
    so each restarted service grew them. The services' sessions (transport.shared_memory, off by
    default) must leave the router's RSS flat across publishers that come and go."""
    import subprocess
    import sys

    import psutil

    from common.config.schema import TransportConfig
    from common.transport.session import open_client
    from tests.zenoh_fixtures import REPO_ROOT

    assert TransportConfig().shared_memory is False
    router = RouterProcess()
    received = []
    try:
        with open_client(TransportConfig(router=router.endpoint), wait=10.0) as session:
            subscriber = session.declare_subscriber("probe/shm", lambda sample: received.append(len(sample.payload)))
            rss = []
            for _ in range(3):
                subprocess.run([sys.executable, "-c", PUBLISH_AND_LEAVE, router.endpoint], cwd=REPO_ROOT, check=True,
                               timeout=60)
                time.sleep(1.0)
                rss.append(psutil.Process(router.process.pid).memory_info().rss / 2**20)
            subscriber.undeclare()
        assert len(received) == 15 and set(received) == {4 << 20}
        # shared memory added a pool's worth (about 67 MiB) per publisher: 134 MiB over these two
        assert rss[-1] - rss[0] < 30, rss
    finally:
        router.stop()
