"""Zenoh's own security, switched on by the transport section: TLS, user/password, access control.

Against a real `tandem router` process with all three on (certificates and passwords from
`tandem certs`), and real client sessions opened the way services open them (`open_client` with
a role). Issue 10, finding 1: no authentication, and anyone could serve weights.
"""

from __future__ import annotations

import json
import os
import stat
import time
import uuid
from pathlib import Path

import pytest
import zenoh

from common.transport.certs import write_dev_pki
from common.config.build import build_config
from common.config.schema import TransportConfig
from common.topology import TOPOLOGY
from common.transport.query import request
from common.transport.security import (
    SecurityConfigError,
    access_control,
    insecure_listen_warning,
    read_credentials,
    security_settings,
)
from common.transport.session import RouterUnreachable, open_client, open_session
from common.transport.keys import Keys
from tests.zenoh_fixtures import ChildProcess, free_port, wait_for_matching, wait_until


def test_certs_writes_a_ca_router_certificate_and_passwords(tmp_path):
    from cryptography import x509

    files = write_dev_pki(tmp_path, ["10.9.8.7", "learner.example"])
    ca = x509.load_pem_x509_certificate(files["ca"].read_bytes())
    router = x509.load_pem_x509_certificate(files["router"].read_bytes())
    assert router.issuer == ca.subject
    router.verify_directly_issued_by(ca)
    names = router.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
    assert {str(ip) for ip in names.get_values_for_type(x509.IPAddress)} == {"127.0.0.1", "10.9.8.7"}
    assert set(names.get_values_for_type(x509.DNSName)) == {"localhost", "learner.example"}
    for name in ("ca_key", "router_key", "client_key", "users", "credentials:actor"):
        assert stat.S_IMODE(os.stat(files[name]).st_mode) == 0o600, name
    users = dict(line.split(":", 1) for line in files["users"].read_text().splitlines())
    assert set(users) == set(TOPOLOGY.roles())
    assert read_credentials(str(files["credentials:all"]), "actor") == ("actor", users["actor"])
    assert read_credentials(str(files["credentials:actor"]), "buffer") == ("actor", users["actor"])  # its only user
    with pytest.raises(FileExistsError):
        write_dev_pki(tmp_path)
    again = write_dev_pki(tmp_path, ["10.9.8.6"], force=True)  # new router certificate, same CA
    assert again["ca"].read_bytes() == files["ca"].read_bytes()
    x509.load_pem_x509_certificate(again["router"].read_bytes()).verify_directly_issued_by(ca)


def test_default_transport_is_plain_and_warns_only_beyond_loopback():
    plain = TransportConfig()
    assert security_settings(plain, "router", endpoints=[plain.listen]) == {}
    assert security_settings(plain, "client", "actor", [plain.router]) == {}
    assert insecure_listen_warning(plain, "tcp/127.0.0.1:7447") is None
    assert insecure_listen_warning(plain, "tls/0.0.0.0:7447") is None
    warning = insecure_listen_warning(plain, "tcp/0.0.0.0:7447")
    assert warning and "without TLS" in warning


def test_settings_that_cannot_work_are_refused_with_a_clear_message(tmp_path):
    files = write_dev_pki(tmp_path)
    tls = TransportConfig(tls_ca=str(files["ca"]), tls_certificate=str(files["router"]),
                          tls_private_key=str(files["router_key"]))
    with pytest.raises(SecurityConfigError, match="not a tls/HOST:PORT endpoint"):
        security_settings(tls, "router", endpoints=["tcp/0.0.0.0:7447"])
    with pytest.raises(SecurityConfigError, match="needs transport.tls_ca"):
        security_settings(TransportConfig(), "client", "actor", ["tls/127.0.0.1:7447"])
    with pytest.raises(SecurityConfigError, match="set transport.users_file"):
        security_settings(TransportConfig(access_control=True), "router", endpoints=["tcp/127.0.0.1:7447"])
    with pytest.raises(SecurityConfigError, match="no such file"):
        security_settings(TransportConfig(tls_ca=str(tmp_path / "missing.pem")), "client", "actor",
                          ["tls/127.0.0.1:7447"])
    with pytest.raises(SecurityConfigError, match="no line for 'learner-explorer'"):
        both = tmp_path / "two.txt"
        both.write_text("actor:a\nbuffer:b\n")
        read_credentials(str(both), "learner-explorer")


def test_access_control_is_deny_by_default_and_names_every_role():
    acl = access_control()
    assert acl["enabled"] is True and acl["default_permission"] == "deny"
    rules = {rule["id"]: rule for rule in acl["rules"]}
    assert all(rule["permission"] == "allow" for rule in rules.values())
    granted = {p["id"]: p["rules"] for p in acl["policies"]}
    weight_rules = {rid for rid, r in rules.items()
                    if r["flows"] == ["ingress"] and set(r["messages"]) & {"put", "declare_queryable", "reply"}
                    and any("/weights/" in k for k in r["key_exprs"])}
    holders = {role for role, ids in granted.items() if set(ids) & weight_rules}
    assert holders == {"learner-explorer", "learner-discriminator"}


def test_access_rules_are_those_users_routers_run():
    """Frozen: access_control_frozen.json was written by access_control before its rules came
    from common/topology.py. The router's rules decide who may do what in a user's deployment, so
    declaring them elsewhere must not change a rule, an id or an order, for the default roles or
    for a list a caller picks. A change of the rules themselves rewrites the file, on purpose."""
    frozen = json.loads((Path(__file__).parent / "access_control_frozen.json").read_text())
    assert access_control() == frozen["default"]
    assert access_control(("actor", "observer")) == frozen["actor,observer"]
    assert access_control(("learner-discriminator", "buffer")) == frozen["learner-discriminator,buffer"]


# --------------------------------------------------------------------------------------------
# Against a real router with TLS, login and access control


@pytest.fixture(scope="module")
def secure_router(tmp_path_factory):
    folder = tmp_path_factory.mktemp("pki")
    files = write_dev_pki(folder)
    port = free_port()
    endpoint = f"tls/127.0.0.1:{port}"
    overrides = [
        f"transport.listen={endpoint}", f"transport.router={endpoint}",
        f"transport.tls_ca={files['ca']}", f"transport.tls_certificate={files['router']}",
        f"transport.tls_private_key={files['router_key']}", f"transport.users_file={files['users']}",
        f"transport.credentials_file={files['credentials:all']}", "transport.access_control=true",
    ]
    args = ["-m", "services.router.main", "--metrics-interval", "0.5"]
    for override in overrides:
        args += ["--set", override]
    router = ChildProcess(args, ready_text="tandem router ready", timeout=30)
    try:
        yield build_config(overrides=overrides), files, router
    finally:
        router.stop()


def _client(transport: TransportConfig, **fields) -> TransportConfig:
    return TransportConfig(**{**transport.__dict__, **fields})


def test_secure_router_says_what_is_on(secure_router):
    _, _, router = secure_router
    text = "".join(router.output)
    assert "TLS on, login on, access control on" in text
    assert "beyond loopback" not in text


def test_clients_without_valid_credentials_or_tls_are_refused(secure_router, tmp_path):
    config, files, _ = secure_router
    endpoint = config.transport.router
    with pytest.raises(RouterUnreachable):  # TLS, but no user at all
        with open_client(_client(config.transport, credentials_file=""), wait=0.0):
            pass
    wrong = tmp_path / "wrong.txt"
    wrong.write_text("actor:not-the-password\n")
    with pytest.raises(RouterUnreachable):
        with open_client(_client(config.transport, credentials_file=str(wrong)), role="actor", wait=0.0):
            pass
    with pytest.raises(RouterUnreachable):  # plain TCP to the TLS port
        with open_session("client", connect=["tcp/" + endpoint.split("/", 1)[1]], wait=0.0):
            pass
    other_ca = write_dev_pki(tmp_path / "other")["ca"]
    with pytest.raises(RouterUnreachable):  # a router this CA did not sign is not trusted
        with open_client(_client(config.transport, tls_ca=str(other_ca)), role="actor", wait=0.0):
            pass
    with open_client(config.transport, role="actor", wait=5.0) as session:
        assert session.info.zid() is not None


def _collector(session, key):
    got = []
    subscriber = session.declare_subscriber(key, lambda sample: got.append(bytes(sample.payload.to_bytes())))
    return got, subscriber


def _put_when_heard(session, key, payload):
    """Put once zenoh reports a subscriber this session can reach on `key`: the put then leaves
    the session, and whether it arrives is the router's access control's doing alone."""
    publisher = session.declare_publisher(key)
    try:
        assert wait_for_matching(publisher, 5.0), f"no subscriber on {key} reached this session"
        publisher.put(payload)
    finally:
        publisher.undeclare()


def test_roles_may_do_only_their_own_part(secure_router):
    config, _, _ = secure_router
    keys = Keys(f"sec{uuid.uuid4().hex[:8]}")
    t = config.transport
    with (
        open_client(t, role="actor", wait=5.0) as actor,
        open_client(t, role="buffer", wait=5.0) as buffer,
        open_client(t, role="learner-explorer", wait=5.0) as learner,
        open_client(t, role="observer", wait=5.0) as observer,
        open_client(t, role="evaluator", wait=5.0) as evaluator,
    ):
        grids, grid_sub = _collector(buffer, keys.grids)
        notices, notice_sub = _collector(observer, keys.weights_notice("explorer"))
        metrics, metrics_sub = _collector(observer, keys.metrics_all)
        stolen, steal_sub = _collector(observer, keys.grids)  # an observer may not read training data

        # Actors publish grids and their own metrics: both arrive.
        _put_when_heard(actor, keys.grids, b"grid-from-actor")
        _put_when_heard(actor, keys.metrics("actor", "a1"), b"actor-metrics")
        assert wait_until(lambda: b"grid-from-actor" in grids and b"actor-metrics" in metrics, 5.0)
        # ... but may not pose as a learner: a weights notice and a queryable of theirs go nowhere.
        _put_when_heard(actor, keys.weights_notice("explorer"), b"fake-notice")
        _put_when_heard(actor, keys.metrics("learner-explorer", "x"), b"fake-learner-metrics")
        fake = actor.declare_queryable(keys.weights_serve("explorer"),
                                       lambda query: query.reply(keys.weights_serve("explorer"), b"fake-weights"),
                                       complete=True)
        # The learner's notices and weights do get through.
        _put_when_heard(learner, keys.weights_notice("explorer"), b"real-notice")
        real = learner.declare_queryable(keys.weights_serve("explorer"),
                                         lambda query: query.reply(keys.weights_serve("explorer"), b"real-weights"),
                                         complete=True)
        # Nobody but the learner may publish into a learner's place, not even the buffer.
        _put_when_heard(buffer, keys.weights_notice("explorer"), b"buffer-notice")
        _put_when_heard(learner, keys.grids, b"grid-from-learner")
        _put_when_heard(observer, keys.grids, b"grid-from-observer")
        # Another session that may ask for weights asks, and asks every queryable (a complete one
        # alone would satisfy the default target): the actor's own queryable would answer the
        # actor locally, whatever the router allows. Ask until the learner's has reached it.
        replies = []

        def answered() -> bool:
            replies[:] = request(evaluator, keys.weights_serve("explorer"), timeout=3.0,
                                 target=zenoh.QueryTarget.ALL)
            return bool(replies)

        assert wait_until(answered, 15.0, interval=0.1)
        answers = {r.payload for r in replies if r.ok}
        assert answers == {b"real-weights"}, replies
        assert wait_until(lambda: b"real-notice" in notices, 5.0)
        # Deliberately waited out: what must not arrive (the refused puts, sent before the real
        # notice but by other sessions, so not ordered with it) is given time to show up.
        time.sleep(0.5)
        assert b"fake-notice" not in notices and b"buffer-notice" not in notices
        assert b"fake-learner-metrics" not in metrics
        assert grids.count(b"grid-from-learner") == 0 and grids.count(b"grid-from-observer") == 0
        assert b"grid-from-actor" not in stolen  # (its own put reaches its own session locally)
        # Only a learner may hold the token that names the live source of its kind's weights.
        fake_source = actor.liveliness().declare_token(keys.alive("weights-explorer", "rogue"))
        real_source = learner.liveliness().declare_token(keys.alive("weights-explorer", "real"))
        sources = set()

        def real_source_seen() -> bool:
            sources.update(str(reply.ok.key_expr) for reply in
                           observer.liveliness().get(keys.alive_of("weights-explorer"), timeout=2.0) if reply.ok)
            return keys.alive("weights-explorer", "real") in sources

        assert wait_until(real_source_seen, 10.0, interval=0.05), sources
        assert sources == {keys.alive("weights-explorer", "real")}, sources  # the rogue's token was refused
        fake_source.undeclare()
        real_source.undeclare()
        for thing in (fake, real, grid_sub, notice_sub, metrics_sub, steal_sub):
            thing.undeclare()


def test_router_warns_once_when_listening_beyond_loopback_without_tls():
    router = ChildProcess(["-m", "services.router.main", "--listen", f"tcp/0.0.0.0:{free_port()}",
                           "--metrics-interval", "0.5"], ready_text="tandem router ready", timeout=30)
    try:
        # Deliberately waited out: the warning comes before "ready"; this gives a repeat (say,
        # one per metrics message, every 0.5 s) time to show that it would.
        time.sleep(1.5)
    finally:
        router.stop()
    text = "".join(router.output)
    assert text.count("beyond loopback, without TLS") == 1, text


def test_versions_follow_the_learners_session_under_access_control(secure_router):
    """Issue 20 with TLS, login and access control on: zenoh still reports the replying session,
    so weights and versions are followed from the learner's session; the buffer and an observer
    may ask for versions (not weights); an actor, logged in, that serves weights and announces
    versions in the learner's name (holding a token under the learner's zid) moves nothing."""
    from common.transport.pubsub import notice_publisher
    from common.transport.weights_client import WeightsClient
    from common.transport.weights_server import WeightsServer
    from tests.common.transport.test_identity import FakeWeightsServer

    config, _, _ = secure_router
    keys = Keys(f"sec{uuid.uuid4().hex[:8]}")
    t = config.transport
    meta = dict(arch="tiny", object_set="reference", num_classes=10)
    with (
        open_client(t, role="learner-explorer", wait=5.0) as learner,
        open_client(t, role="actor", wait=5.0) as actor,
        open_client(t, role="buffer", wait=5.0) as buffer,
        open_client(t, role="observer", wait=5.0) as observer,
    ):
        server = WeightsServer(learner, keys, "explorer", "0")
        server.publish(b"\x01" * 1000, version=1022, **meta)
        weights = WeightsClient(actor, keys, "explorer", poll_interval=0.2)
        versions = [WeightsClient(session, keys, "explorer", notices_only=True, poll_interval=0.2)
                    for session in (buffer, observer)]
        fake = None
        try:
            for client in (weights, *versions):
                assert client.wait(1022, timeout=15) is not None, client.stats()
                assert client.source == str(learner.info.zid())
            fake = FakeWeightsServer(actor, keys, server.latest(), token_id=server.source_id)
            forged = notice_publisher(actor, keys.weights_notice("explorer"))
            for _ in range(5):
                fake.announce()
                forged.put(b"", attachment=server.latest().notice.replace(version=1022 + 999_999).encode()[1])
            server.publish(b"\x02" * 1000, version=1023, **meta)
            for client in (weights, *versions):
                assert client.wait(1023, timeout=15) is not None, client.stats()
                assert client.version == 1023 and client.source == server.source_id
            assert weights.latest() == (1023, b"\x02" * 1000)
            forged.undeclare()
        finally:
            for thing in (weights, *versions, fake, server):
                if thing is not None:
                    thing.close()
