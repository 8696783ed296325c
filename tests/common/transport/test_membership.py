"""common.transport.membership, against a real router process on a free port."""

from __future__ import annotations

import signal
import time

import pytest

from common.transport.membership import MembershipWatcher, declare_alive
from common.transport.pubsub import MessagePublisher, QueueSubscriber
from common.transport.session import open_session
from common.transport.messages import GridBatch
from tests.common.transport.samples import make_grid_batch
from tests.zenoh_fixtures import (  # noqa: F401 - fixtures
    RouterProcess,
    run_keys,
    start_token_holder,
    wait_until,
    zenoh_router,
    zenoh_session,
)

pytestmark = pytest.mark.timeout(60)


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
