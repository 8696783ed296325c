"""Issue 20, goal 1: a weight version counts only when the zenoh session that holds the source's
liveliness token served it, that session named by the id zenoh reports, never by a payload field.

Real router process, real sessions (the attacker has its own, as a rogue process would).
"""

from __future__ import annotations

import time

import pytest
import zenoh

from common.transport.pubsub import notice_publisher
from common.transport.query import QueryServer, request
from common.transport.session import RouterUnreachable, make_config, open_session
from common.transport.versions import pinned_source_id
from common.transport.weights_client import WeightsClient
from common.transport.weights_server import WeightsServer
from common.transport.messages import Weights
from tests.zenoh_fixtures import (  # noqa: F401 - fixtures
    run_keys,
    wait_for_queryable,
    wait_for_subscribers,
    wait_until,
    zenoh_router,
    zenoh_session,
)

pytestmark = pytest.mark.timeout(60)

META = dict(arch="tiny", object_set="reference", num_classes=10)


def test_what_zenoh_reports_about_who_sent_what(zenoh_router, zenoh_session, run_keys):
    """The facts the identity check rests on (zenoh-python 1.10): a reply names the session that
    answered; a plain put names nobody, and a publisher may stamp any source id it has seen; a
    router refuses a second session that opens with an id already connected."""
    key = f"{run_keys.prefix}/probe"
    server = QueryServer(zenoh_session, key, lambda payload, attachment: (b"answer", b""), name="probe")
    try:
        with open_session("client", connect=[zenoh_router.endpoint]) as other:
            assert wait_for_queryable(other, key, 5)
            replies = request(other, key, timeout=5)
            assert [r.replier for r in replies] == [str(zenoh_session.info.zid())]

            samples = []
            subscriber = zenoh_session.declare_subscriber(f"{key}/put", lambda sample: samples.append(sample))
            try:
                publisher = other.declare_publisher(f"{key}/put")
                assert wait_for_subscribers(publisher, 5)
                publisher.put(b"plain")
                # A forger reuses an id it has seen (here the subscriber's own): zenoh passes it on.
                publisher.put(b"forged", source_info=zenoh.SourceInfo(subscriber.id, 1))
                assert wait_until(lambda: len(samples) == 2, 5)
                assert samples[0].source_info is None
                assert str(samples[1].source_info.source_id.zid) == str(zenoh_session.info.zid())
                publisher.undeclare()
            finally:
                subscriber.undeclare()

        clone = make_config("client", [zenoh_router.endpoint], extra={"id": str(zenoh_session.info.zid())})
        with pytest.raises(zenoh.ZError):
            zenoh.open(clone).close()
    finally:
        server.close()


def _genuine(session, keys, kind="explorer"):
    server = WeightsServer(session, keys, kind, "0")  # "0": the id the attacker copied
    server.publish(b"\x01" * 4000, version=1022, **META)
    return server


def test_a_forged_notice_in_the_learners_name_moves_no_version(zenoh_router, zenoh_session, run_keys):
    """The issue's attack: a notice stamped with the learner's sender id claiming its version +
    999,999. It used to be followed, and every real notice ignored after it."""
    server = _genuine(zenoh_session, run_keys)
    with open_session("client", connect=[zenoh_router.endpoint]) as actor, \
            open_session("client", connect=[zenoh_router.endpoint]) as attacker:
        client = WeightsClient(actor, run_keys, "explorer", poll_interval=0.2)
        versions_only = WeightsClient(actor, run_keys, "explorer", notices_only=True, poll_interval=0.2)
        try:
            assert client.wait(1022, timeout=10) is not None
            assert versions_only.wait(1022, timeout=10).version == 1022
            forged = server.latest().notice.replace(version=1022 + 999_999)
            assert forged.sender == "0"
            notices = notice_publisher(attacker, run_keys.weights_notice("explorer"))

            def refused() -> bool:
                notices.put(b"", attachment=forged.encode()[1])
                return all(c.gate.stats()["refused"]["unconfirmed"] >= 1 for c in (client, versions_only))

            assert wait_until(refused, 10, interval=0.2)
            assert client.version == 1022 and versions_only.version == 1022
            assert client.gate.stats()["version"] == 1022

            server.publish(b"\x02" * 4000, version=1023, **META)  # the genuine next version is followed
            assert client.wait(1023, timeout=10) is not None and client.latest() == (1023, b"\x02" * 4000)
            assert versions_only.wait(1023, timeout=10) is not None
            assert versions_only.latest() is None  # no weights fetched, only the version
            assert client.source == server.source_id == str(zenoh_session.info.zid())
            notices.undeclare()
        finally:
            client.close()
            versions_only.close()
    server.close()


class FakeWeightsServer:
    """The issue's fake: a queryable answering weight queries with all-zero weights stamped with
    the learner's sender id, version + 300, announced by notices too; optionally holding a source
    token (anyone may declare one without access control) under its own zid or the learner's."""

    def __init__(self, session, keys, genuine: Weights, token_id: str | None = None) -> None:
        notice = genuine.notice
        self.weights = Weights.build(bytes(notice.nbytes), kind=notice.kind, version=notice.version + 300,
                                     arch=notice.arch, object_set=notice.object_set, num_classes=notice.num_classes,
                                     sender=notice.sender, published_at=time.time())
        encoded, version = self.weights.encode(), self.weights.notice.encode()
        self.server = QueryServer(session, keys.weights_serve(notice.kind), lambda p, a: encoded, name="fake")
        self.version_server = QueryServer(session, keys.weights_version(notice.kind), lambda p, a: version,
                                          name="fake-version")
        self.notices = notice_publisher(session, keys.weights_notice(notice.kind))
        self.token = (session.liveliness().declare_token(keys.alive(f"weights-{notice.kind}", token_id))
                      if token_id else None)

    def announce(self) -> None:
        self.notices.put(b"", attachment=self.weights.notice.encode()[1])

    def close(self) -> None:
        self.server.close()
        self.version_server.close()
        self.notices.undeclare()
        if self.token is not None:
            self.token.undeclare()


@pytest.mark.parametrize("token", ["none", "learners_zid", "own_zid"])
def test_a_fake_weights_server_in_the_learners_name_is_never_used(zenoh_router, zenoh_session, run_keys, token):
    server = _genuine(zenoh_session, run_keys, "discriminator")
    genuine = server.latest()
    with open_session("client", connect=[zenoh_router.endpoint]) as actor, \
            open_session("client", connect=[zenoh_router.endpoint]) as attacker:
        token_id = {"none": None, "learners_zid": server.source_id, "own_zid": str(attacker.info.zid())}[token]
        client = WeightsClient(actor, run_keys, "discriminator", poll_interval=0.2)
        fake = None
        try:
            assert client.wait(1022, timeout=10) is not None
            fake = FakeWeightsServer(attacker, run_keys, genuine, token_id)
            # A reply from a session without a token is "not_live"; one from a second token holder
            # while the learner's lives is "second_source". Either way the fake is counted.
            reason = "second_source" if token == "own_zid" else "not_live"

            def refused() -> bool:
                fake.announce()
                return client.gate.stats()["refused"][reason] >= 1

            assert wait_until(refused, 10, interval=0.2), client.stats()
            assert client.latest() == (1022, genuine.data) and client.source == server.source_id
            server.publish(b"\x03" * 4000, version=1023, **META)
            assert client.wait(1023, timeout=10) is not None and client.latest() == (1023, b"\x03" * 4000)
        finally:
            client.close()
            if fake is not None:
                fake.close()
    server.close()


def test_a_pinned_client_refuses_a_source_token_holder_that_came_first(zenoh_router, run_keys):
    """What the pin adds on a deployment without access control: a rogue that declares a source
    token of its own and serves before the learner does was followed (first come); with the
    run's pinned id (what every service uses) it is refused, and the learner followed once it
    serves. An unpinned client, beside it, shows the difference."""
    learner_id = pinned_source_id(run_keys.run, "discriminator")
    with open_session("client", connect=[zenoh_router.endpoint]) as actor, \
            open_session("client", connect=[zenoh_router.endpoint]) as attacker:
        genuine = Weights.build(b"\x01" * 4000, kind="discriminator", version=1022, sender="0",
                                published_at=time.time(), **META)
        fake = FakeWeightsServer(attacker, run_keys, genuine, token_id=str(attacker.info.zid()))
        pinned = WeightsClient(actor, run_keys, "discriminator", poll_interval=0.2, pinned=True)
        unpinned = WeightsClient(actor, run_keys, "discriminator", poll_interval=0.2)
        server = None
        try:
            assert unpinned.wait(1322, timeout=10) is not None  # the fake's version + 300, all zeros
            assert wait_until(lambda: pinned.gate.stats()["refused"]["not_pinned"] >= 1, 10), pinned.stats()
            assert pinned.version is None
            with open_session("client", connect=[zenoh_router.endpoint], extra={"id": learner_id}) as learner:
                server = _genuine(learner, run_keys, "discriminator")
                assert pinned.wait(1022, timeout=10) is not None
                assert pinned.latest() == (1022, b"\x01" * 4000) and pinned.source == learner_id
                # while the learner is connected, nobody else can open a session with its id
                with pytest.raises(RouterUnreachable, match=learner_id):
                    with open_session("client", connect=[zenoh_router.endpoint], wait=0.5, extra={"id": learner_id}):
                        pass
                server.close()
                server = None
        finally:
            pinned.close()
            unpinned.close()
            fake.close()
            if server is not None:
                server.close()
