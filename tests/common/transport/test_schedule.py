"""`common.transport.schedule`: phase messages name a discriminator version that counts only once
the live discriminator source serves it (issue 20, goal 1: the alternating schedule's phases).

Real router process, real sessions: the genuine discriminator (weights source and phase
announcements) on one, an attacker on its own, as a rogue process would, and the follower on a
third, wired as the explorer learner wires it.
"""

from __future__ import annotations

import pytest

from common.transport.schedule import (
    EXPLORER,
    PhaseBroadcaster,
    PhaseWatcher,
    discriminator_phase,
    explorer_phase,
)
from common.transport.session import open_session
from common.transport.weights_client import WeightsClient
from common.transport.weights_server import WeightsServer
from tests.zenoh_fixtures import run_keys, wait_until, zenoh_router, zenoh_session  # noqa: F401 - fixtures

pytestmark = pytest.mark.timeout(90)

META = dict(arch="tiny", object_set="reference", num_classes=10)
FAR_AHEAD = 1_000_000


class ConfirmedPhases:
    """The explorer learner's wiring: a phase's discriminator version is a claim handed to the
    discriminator WeightsClient, and an explorer phase is followed once that client holds it."""

    def __init__(self, session, keys) -> None:
        self.watcher: PhaseWatcher | None = None
        self.versions = WeightsClient(session, keys, "discriminator", notices_only=True,
                                      on_update=lambda notice: self.watcher and self.watcher.recheck())
        self.watcher = PhaseWatcher(session, keys, only=EXPLORER,
                                    confirmed=lambda phase: self.versions.version == phase.discriminator_version,
                                    on_unconfirmed=lambda phase: self.versions.claim(phase.discriminator_version,
                                                                                     "phase"))

    def refused(self) -> int:
        return self.versions.unconfirmed_by_origin().get("phase", 0)

    def close(self) -> None:
        self.watcher.close()
        self.versions.close()


def test_a_phase_counts_only_once_the_live_source_serves_its_discriminator_version(
        zenoh_router, zenoh_session, run_keys):
    source = WeightsServer(zenoh_session, run_keys, "discriminator", "0")
    genuine = PhaseBroadcaster(zenoh_session, run_keys, "0", interval=0.3)
    source.publish(b"d", version=3, **META)
    with open_session("client", connect=[zenoh_router.endpoint]) as rogue, \
            open_session("client", connect=[zenoh_router.endpoint]) as own:
        forged = PhaseBroadcaster(rogue, run_keys, "0", interval=0.3)  # the learner's own sender id
        follower = ConfirmedPhases(own, run_keys)
        try:
            assert follower.versions.wait(3, timeout=10) is not None

            # A forged phase of the current iteration naming a far-ahead version, heard first:
            # never followed, and refused once the source, asked, serves v3.
            forged.announce(explorer_phase(0, 3 + FAR_AHEAD))
            assert wait_until(lambda: follower.refused() >= 1, 10), follower.versions.stats()
            assert follower.watcher.latest() is None
            assert follower.versions.gate.stats()["refused"]["unconfirmed"] >= 1
            assert follower.versions.version == 3

            # The genuine phase of the same iteration is followed all the same.
            genuine.announce(explorer_phase(0, 3))
            assert wait_until(lambda: follower.watcher.latest() == explorer_phase(0, 3), 10)

            # A forgery that orders above it (the next iteration) is refused too, and never
            # becomes the latest, so it cannot hide the genuine next phase of that iteration.
            refused_before = follower.refused()
            forged.announce(explorer_phase(1, 4 + FAR_AHEAD))
            assert wait_until(lambda: follower.refused() > refused_before, 10)
            assert follower.watcher.latest() == explorer_phase(0, 3)

            # The discriminator's own phases are not what an explorer follows.
            forged.announce(discriminator_phase(50, 3))
            genuine.announce(discriminator_phase(1, 3))
            source.publish(b"d", version=4, **META)
            genuine.announce(explorer_phase(1, 4))
            assert wait_until(lambda: follower.watcher.latest() == explorer_phase(1, 4), 10)
            assert follower.watcher.latest().discriminator_version == 4

            # A genuine phase heard before the client fetched its version is held, then followed
            # as soon as the source serves it, without waiting for a re-publication.
            genuine.interval = 3600.0  # no re-publication within this test's wait
            genuine.announce(explorer_phase(2, 5))
            assert not wait_until(lambda: follower.watcher.latest() == explorer_phase(2, 5), 0.5)
            source.publish(b"d", version=5, **META)
            assert wait_until(lambda: follower.watcher.latest() == explorer_phase(2, 5), 5)
            assert follower.versions.version == 5
        finally:
            follower.close()
            forged.close()
    genuine.close()
    source.close()
