"""`common.transport.schedule`: a phase counts only as the announcing learner's own session says
it (zenoh's replier id), and an explorer phase's discriminator version only once the live
discriminator source serves it (issue 20, goal 1: the alternating schedule's phases).

Real router process, real sessions: the genuine discriminator learner (weights source and phase
announcements) on a session opened with its pinned id, an attacker on its own, as a rogue
process would, and the follower on a third, wired as the explorer learner wires it. The first
tests need no router: how a heard phase is judged, and the router's access rules for the
announcers' queryables; the last runs those rules in a router with TLS, login and access
control on.
"""

from __future__ import annotations

import uuid

import pytest
import zenoh

from common.transport.keys import Keys
from common.transport.phase_watcher import REFUSALS, PhaseWatcher, judge_hint
from common.transport.schedule import (
    DISCRIMINATOR,
    EXPLORER,
    PhaseBroadcaster,
    announced_phase_key,
    discriminator_phase,
    explorer_phase,
)
from common.transport.security import access_control
from common.transport.session import open_client, open_session
from common.transport.versions import pinned_source_id
from common.transport.weights_client import WeightsClient
from common.transport.weights_server import WeightsServer
from tests.zenoh_fixtures import wait_until
from tests.zenoh_fixtures import learner_session, run_keys, zenoh_router  # noqa: F401 - fixtures
# the secure router the security tests start: TLS, login and common/topology.py's access rules
from tests.common.transport.test_security import secure_router  # noqa: F401 - a fixture

pytestmark = pytest.mark.timeout(90)

META = dict(arch="tiny", object_set="reference", num_classes=10)
FAR_AHEAD = 1_000_000


# --------------------------------------------------------------------------------------------
# Without a router


def test_a_heard_phase_counts_only_as_what_the_announcer_says():
    announced = explorer_phase(4, 7)
    # What the announcer announces, or older (a late genuine message): not refused, not followed
    # either (only the announcer's reply is).
    for hint in (explorer_phase(4, 7, explorer_version=3), discriminator_phase(4, 7), explorer_phase(3, 6),
                 discriminator_phase(2, 999)):
        assert judge_hint(hint, announced) is None, hint
    # The attack: the genuine current version, another iteration; and the far-ahead versions.
    for hint in (explorer_phase(5, 7), discriminator_phase(5, 7), explorer_phase(4, 8), explorer_phase(4, 6),
                 explorer_phase(9, 7 + FAR_AHEAD)):
        assert judge_hint(hint, announced) == "not_announced", hint
    # At the order of the phase followed, another version: it contradicts what was announced.
    followed = explorer_phase(3, 6)
    assert judge_hint(explorer_phase(3, 6), announced, followed) is None
    assert judge_hint(explorer_phase(3, 9), announced, followed) == "not_announced"
    # Nobody the watcher trusts answered: not followed, counted apart.
    assert judge_hint(explorer_phase(0, 1), None) == "unanswered"
    assert set(REFUSALS) == {"not_announcer", "not_announced", "unanswered"}


def _allowed(acl: dict, role: str, message: str, key: str) -> bool:
    rules = {rule["id"]: rule for rule in acl["rules"]}
    names = [rule for policy in acl["policies"] if policy["id"] in (role, "everyone") for rule in policy["rules"]]
    return any(message in rules[name]["messages"] and "ingress" in rules[name]["flows"]
               and any(zenoh.KeyExpr(expr).includes(zenoh.KeyExpr(key)) for expr in rules[name]["key_exprs"])
               for name in names)


def test_under_access_control_each_learner_serves_its_phases_and_only_the_other_learner_asks():
    acl, keys = access_control(), Keys("r")
    roles = [subject["id"] for subject in acl["subjects"] if subject["id"] != "everyone"]
    for announcer, follower in (("discriminator", "learner-explorer"), ("explorer", "learner-discriminator")):
        key = announced_phase_key(keys, announcer)
        assert key == f"tandem/r/control/phase/announcer/{announcer}"
        servers = {role for role in roles if _allowed(acl, role, "declare_queryable", key)
                   and _allowed(acl, role, "reply", key)}
        askers = {role for role in roles if _allowed(acl, role, "query", key)}
        assert servers == {f"learner-{announcer}"}, key
        assert askers == {follower}, key


# --------------------------------------------------------------------------------------------
# Against a real router


class ConfirmedPhases:
    """The explorer learner's wiring: it follows the discriminator learner's announcements
    (pinned), and an explorer phase's discriminator version is a claim handed to the
    discriminator WeightsClient, the phase followed once that client holds it."""

    def __init__(self, session, keys) -> None:
        self.watcher: PhaseWatcher | None = None
        self.followed: list = []  # every phase followed, in order
        self.versions = WeightsClient(session, keys, "discriminator", notices_only=True,
                                      on_update=lambda notice: self.watcher and self.watcher.recheck())
        self.watcher = PhaseWatcher(session, keys, announcer="discriminator", only=EXPLORER,
                                    on_change=self.followed.append,
                                    confirmed=lambda phase: self.versions.version == phase.discriminator_version,
                                    on_unconfirmed=lambda phase: self.versions.claim(phase.discriminator_version,
                                                                                     "phase"))

    def refused(self, reason: str | None = None) -> int:
        by_reason = self.watcher.refused_by_reason()
        return sum(by_reason.values()) if reason is None else by_reason[reason]

    def unconfirmed_claims(self) -> int:
        return self.versions.unconfirmed_by_origin().get("phase", 0)

    def close(self) -> None:
        self.watcher.close()
        self.versions.close()


def test_a_phase_counts_only_as_the_announcers_session_says_and_once_its_version_is_served(
        zenoh_router, learner_session, run_keys):
    learner = learner_session("discriminator")  # the discriminator learner's pinned session
    source = WeightsServer(learner, run_keys, "discriminator", "0")
    genuine = PhaseBroadcaster(learner, run_keys, "0", kind="discriminator", interval=0.3)
    source.publish(b"d", version=3, **META)
    with open_session("client", connect=[zenoh_router.endpoint]) as rogue, \
            open_session("client", connect=[zenoh_router.endpoint]) as own:
        # The learner's own sender id, and a queryable of its own on the announcer's key.
        forged = PhaseBroadcaster(rogue, run_keys, "0", kind="discriminator", interval=0.3)
        follower = ConfirmedPhases(own, run_keys)
        try:
            assert follower.versions.wait(3, timeout=10) is not None

            # A forged phase of the current iteration naming a far-ahead version, heard before the
            # learner announced anything: never followed, and refused without even waking a
            # version fetch; the rogue's queryable answered it, and that is refused too.
            forged.announce(explorer_phase(0, 3 + FAR_AHEAD))
            assert wait_until(lambda: follower.refused("unanswered") >= 1
                              and follower.refused("not_announcer") >= 1, 10), follower.watcher.stats()
            assert follower.watcher.latest() is None
            assert follower.unconfirmed_claims() == 0 and follower.versions.version == 3

            # The genuine phase of the same iteration is followed all the same.
            genuine.announce(explorer_phase(0, 3))
            assert wait_until(lambda: follower.watcher.latest() == explorer_phase(0, 3), 10)

            # Forgeries that order above it are refused (not what the learner announces) and never
            # become the latest, so they cannot hide the genuine next phase: one far ahead, and
            # one naming the genuine current version and another iteration, which a check of the
            # version alone followed (the explorer then trained iteration 1 in iteration 0's place).
            for forgery in (explorer_phase(1, 4 + FAR_AHEAD), explorer_phase(1, 3), explorer_phase(7, 3)):
                refused_before = follower.refused("not_announced")
                forged.announce(forgery)
                assert wait_until(lambda: follower.refused("not_announced") > refused_before, 10), forgery
                assert follower.watcher.latest() == explorer_phase(0, 3)

            # The discriminator's own phases are not what an explorer follows.
            forged.announce(discriminator_phase(50, 3))
            genuine.announce(discriminator_phase(1, 3))
            source.publish(b"d", version=4, **META)
            genuine.announce(explorer_phase(1, 4))
            assert wait_until(lambda: follower.watcher.latest() == explorer_phase(1, 4), 10)
            assert follower.watcher.latest().discriminator_version == 4

            # A genuine phase announced before the client fetched its version is held, its
            # version claimed (and refused while the source serves v4), then followed as soon
            # as the source serves it, without waiting for a re-publication.
            genuine.interval = 3600.0  # no re-publication within this test's wait
            genuine.announce(explorer_phase(2, 5))
            assert wait_until(lambda: follower.unconfirmed_claims() >= 1, 10), follower.versions.stats()
            assert follower.watcher.latest() == explorer_phase(1, 4)
            source.publish(b"d", version=5, **META)
            assert wait_until(lambda: follower.watcher.latest() == explorer_phase(2, 5), 10)
            assert follower.versions.version == 5

            # The genuine iterations, in order, and nothing else.
            assert follower.followed == [explorer_phase(0, 3), explorer_phase(1, 4), explorer_phase(2, 5)]
        finally:
            follower.close()
            forged.close()
    genuine.close()
    source.close()


def test_without_the_pin_the_announcer_is_the_session_holding_the_source_token(zenoh_router, run_keys):
    """transport.pin_sources = false: the learner's session has a random id; the one to follow is
    the session holding the live weights-discriminator token, as for weights. A pinned watcher
    follows neither of these sessions: only the run's pinned id counts."""
    endpoint = zenoh_router.endpoint
    with open_session("client", connect=[endpoint]) as learner, open_session("client", connect=[endpoint]) as rogue, \
            open_session("client", connect=[endpoint]) as own:
        source = WeightsServer(learner, run_keys, "discriminator", "0")  # holds the token
        genuine = PhaseBroadcaster(learner, run_keys, "0", kind="discriminator", interval=0.3)
        forged = PhaseBroadcaster(rogue, run_keys, "0", kind="discriminator", interval=0.3)
        unpinned = PhaseWatcher(own, run_keys, announcer="discriminator", pinned=False, only=EXPLORER)
        pinned = PhaseWatcher(own, run_keys, announcer="discriminator", only=EXPLORER)
        try:
            genuine.announce(explorer_phase(0, 1))
            assert wait_until(lambda: unpinned.latest() == explorer_phase(0, 1), 10), unpinned.stats()
            forged.announce(explorer_phase(1, 1))
            assert wait_until(lambda: unpinned.refused_by_reason()["not_announced"] >= 1
                              and unpinned.refused_by_reason()["not_announcer"] >= 1, 10), unpinned.stats()
            assert unpinned.latest() == explorer_phase(0, 1)
            assert wait_until(lambda: pinned.refused_by_reason()["not_announcer"] >= 2, 10), pinned.stats()
            assert pinned.latest() is None
        finally:
            for thing in (unpinned, pinned, forged, genuine, source):
                thing.close()


def test_a_learners_own_announcements_need_no_answer(zenoh_router, learner_session, run_keys):
    """The discriminator learner hears its own discriminator phases too: they are no hint, so
    nothing is refused while the explorer learner has announced nothing yet."""
    session = learner_session("discriminator")
    mine = PhaseBroadcaster(session, run_keys, "d", kind="discriminator", interval=0.2)
    watcher = PhaseWatcher(session, run_keys, announcer="explorer", only=DISCRIMINATOR, own=mine)
    explorer = None
    try:
        mine.announce(discriminator_phase(0, 0))
        assert wait_until(lambda: watcher.heard >= 3, 10)
        assert sum(watcher.refused_by_reason().values()) == 0 and watcher.latest() is None, watcher.stats()
        explorer = PhaseBroadcaster(learner_session("explorer"), run_keys, "e", kind="explorer")
        explorer.announce(discriminator_phase(1, 0))  # the explorer's hand-over
        assert wait_until(lambda: watcher.latest() == discriminator_phase(1, 0), 10), watcher.stats()
    finally:
        for thing in (watcher, mine, explorer):
            if thing is not None:
                thing.close()


# --------------------------------------------------------------------------------------------
# Against a real router with TLS, login and access control


def test_under_access_control_the_learners_follow_each_other_and_no_other_role_can_answer(secure_router):
    """The rules let each learner serve its own announcer key and ask the other's: both
    directions of the protocol work, from the learners' pinned sessions. An actor, logged in,
    may neither publish a phase, nor answer on a learner's announcer key, nor ask one."""
    config, _, _ = secure_router
    keys = Keys(f"sec{uuid.uuid4().hex[:8]}")
    t = config.transport

    def as_learner(kind: str):
        return open_client(t, role=f"learner-{kind}", wait=5.0, extra={"id": pinned_source_id(keys.run, kind)})

    with as_learner("discriminator") as discriminator, as_learner("explorer") as explorer, \
            open_client(t, role="actor", wait=5.0) as actor:
        announces = {kind: PhaseBroadcaster(session, keys, kind, kind=kind, interval=0.3)
                     for kind, session in (("discriminator", discriminator), ("explorer", explorer))}
        rogue = PhaseBroadcaster(actor, keys, "discriminator", kind="discriminator", interval=0.3)
        # The explorer learner's watcher asks often here, so that a rogue's reply would show soon.
        explorer_follows = PhaseWatcher(explorer, keys, announcer="discriminator", only=EXPLORER, poll_interval=0.3)
        discriminator_follows = PhaseWatcher(discriminator, keys, announcer="explorer", only=DISCRIMINATOR,
                                             own=announces["discriminator"])
        actor_asks = PhaseWatcher(actor, keys, announcer="discriminator", poll_interval=0.3)
        try:
            rogue.announce(explorer_phase(5, 1))
            announces["discriminator"].announce(explorer_phase(0, 1))
            assert wait_until(lambda: explorer_follows.latest() == explorer_phase(0, 1), 15), explorer_follows.stats()
            announces["explorer"].announce(discriminator_phase(1, 1))
            assert wait_until(lambda: discriminator_follows.latest() == discriminator_phase(1, 1), 15), \
                discriminator_follows.stats()
            # The actor hears the learners' phases (everyone may read control/**) but its queries
            # never reach them, and its own phase and replies never reach anyone.
            queries = explorer_follows.queries
            assert wait_until(lambda: explorer_follows.queries >= queries + 5 and actor_asks.queries >= 5, 30)
            assert explorer_follows.refused_by_reason() == dict.fromkeys(REFUSALS, 0), explorer_follows.stats()
            assert explorer_follows.latest() == explorer_phase(0, 1)
            assert actor_asks.latest() is None and actor_asks.heard >= 1, actor_asks.stats()
        finally:
            for thing in (actor_asks, discriminator_follows, explorer_follows, rogue, *announces.values()):
                thing.close()
