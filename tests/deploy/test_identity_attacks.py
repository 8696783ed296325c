"""Issue 20, goal 1 (acceptance): each attack of the issue, replayed against one real smoke
deployment (`tandem train`: router, buffer, both learners, an actor, the evaluator), from a
session of the attacker's own, as a rogue process on an open deployment would:

1. explorer notices stamped with the learner's sender id ``0`` claiming its version + 999,999;
2. a fake discriminator weights server stamping sender ``0``, serving all-zero weights as the
   genuine version + 300, and announcing them;
3. segments claiming the explorer learner's version + 99,999 (they used to make it jump there);
4. the same fake served from a second rogue session that also declares a discriminator source
   token of its own, as anyone may without access control (refused: it is not the run's pinned
   learner session, `common.transport.versions.pinned_source_id`).

While the attacks go on, both learners' versions keep rising, the actor follows them, its
weights come from the genuine sources' sessions, the learner never jumps, and every receiver
counts what it refused. Waits are generous; no timing is asserted.
"""

from __future__ import annotations

import threading
import time
import uuid

import pytest
import torch

from common.nets.checkpoint import state_dict_to_bytes
from common.nets.networks import build_discriminator
from common.transport.membership import MembershipWatcher
from common.transport.pubsub import MessagePublisher, notice_publisher
from common.transport.query import QueryServer
from common.transport.session import open_session
from common.transport.versions import pinned_source_id
from common.transport.weights_client import WeightsClient
from common.transport.keys import Keys
from common.transport.messages import Weights, WeightsNotice
from services.metrics.watcher import MetricsWatcher
from tests.deploy.test_faults import KINDS, _fields
from tests.deploy.test_launch import LauncherRun, _wait
from tests.services.test_learner_explorer import synthetic_segment
from tests.zenoh_fixtures import free_port

FORGED_AHEAD = 999_999  # just inside the gates' far-ahead limit, as in the issue
FAKE_AHEAD = 300
SEGMENT_AHEAD = 99_999


class Attacker:
    """Replays the three attacks every half second from its own session until stopped."""

    def __init__(self, session, keys: Keys, explorer: WeightsNotice, discriminator: Weights, squatter) -> None:
        self.keys = keys
        self.explorer = explorer
        self.notices = notice_publisher(session, keys.weights_notice("explorer"))
        genuine = discriminator.notice
        zeros = build_discriminator(genuine.arch, genuine.num_classes)
        with torch.no_grad():
            for parameter in zeros.parameters():
                parameter.zero_()
        self.fake = Weights.build(state_dict_to_bytes(zeros), kind="discriminator", version=genuine.version + FAKE_AHEAD,
                                  arch=genuine.arch, object_set=genuine.object_set, num_classes=genuine.num_classes,
                                  sender=genuine.sender, published_at=time.time())
        encoded = self.fake.encode()
        self.queries = 0

        def serve(payload: bytes, attachment: bytes) -> tuple[bytes, bytes]:
            self.queries += 1
            return encoded

        self.fake_server = QueryServer(session, keys.weights_serve("discriminator"), serve, name="fake")
        self.fake_version = QueryServer(session, keys.weights_version("discriminator"),
                                        lambda payload, attachment: self.fake.notice.encode(), name="fake-version")
        self.fake_notices = notice_publisher(session, keys.weights_notice("discriminator"))
        # Attack 4: a session that says it is a discriminator weights source, and serves the fake.
        self.squatter_token = squatter.liveliness().declare_token(
            keys.alive("weights-discriminator", str(squatter.info.zid())))
        self.squatter_server = QueryServer(squatter, keys.weights_serve("discriminator"), serve, name="squatter")
        self.segments = MessagePublisher(session, keys.segments, "attacker")
        self.explorer_learner_version = explorer.version
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._loop, daemon=True)
        self._thread.start()

    def _loop(self) -> None:
        while not self._stop.wait(0.5):
            forged = self.explorer.replace(version=self.explorer.version + FORGED_AHEAD)
            self.notices.put(b"", attachment=forged.encode()[1])
            self.fake_notices.put(b"", attachment=self.fake.notice.encode()[1])
            self.segments.publish(synthetic_segment(self.explorer_learner_version + SEGMENT_AHEAD))

    def close(self) -> None:
        self._stop.set()
        self._thread.join(5)
        self.fake_server.close()
        self.fake_version.close()
        self.squatter_server.close()
        self.squatter_token.undeclare()
        for publisher in (self.notices, self.fake_notices):
            publisher.undeclare()
        self.segments.close()


@pytest.mark.timeout(1200)
def test_the_issues_attacks_move_no_version_and_training_goes_on(tmp_path):
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    run_name = f"identity-{uuid.uuid4().hex[:6]}"
    logdir = (tmp_path / "run").resolve()
    argv = ["--preset", "smoke", "--actors", "1", "--no-record", "--run", run_name, "--listen", endpoint,
            "--logdir", str(logdir), "--set", "evaluator.trials=2", "--set", "evaluator.interval=60"]
    run = LauncherRun(argv, tmp_path / "launcher.out")
    attacker = None
    try:
        _wait(lambda: "router ready" in run.text(), 120, "router ready", run, logdir)
        keys = Keys(run_name)
        with open_session("client", connect=[endpoint], wait=30.0) as session, \
                MetricsWatcher(session, keys) as watch, \
                open_session("client", connect=[endpoint], wait=30.0) as rogue, \
                open_session("client", connect=[endpoint], wait=30.0) as squatter:

            def versions() -> dict[str, dict]:
                return watch.summary()["versions"]

            def actor_follows(floor: dict[str, int]) -> bool:
                now = versions()
                return all((now[k]["published"] or 0) > floor[k] and (now[k]["actors_min"] or 0) > floor[k]
                           for k in KINDS)

            _wait(lambda: actor_follows({"explorer": 1, "discriminator": 1}), 400,
                  "both learners publishing and the actor using their weights", run, logdir)

            # What the attacker sees, as anyone can: the current notice and weights.
            with WeightsClient(rogue, keys, "discriminator") as peek:
                discriminator = _wait(lambda: peek.latest_weights(), 30, "the discriminator's weights", run, logdir)
            with WeightsClient(rogue, keys, "explorer", notices_only=True) as peek:
                explorer = _wait(lambda: peek.wait(1, timeout=1), 30, "the explorer's version", run, logdir)
            attacker = Attacker(rogue, keys, explorer, discriminator, squatter)
            before = {k: versions()[k]["published"] for k in KINDS}
            print(f"attacks start at explorer v{before['explorer']}, discriminator v{before['discriminator']}")

            # Every receiver refuses and counts: the actor, the buffer, the explorer learner.
            def refused() -> bool:
                actor, buffer = _fields(watch, "actor"), _fields(watch, "buffer")
                learner = _fields(watch, "learner-explorer")
                clients = actor.get("weights_clients") or {}
                return (((clients.get("explorer") or {}).get("gate") or {}).get("refused", {}).get("unconfirmed", 0) >= 1
                        and ((clients.get("discriminator") or {}).get("gate") or {}).get("refused", {})
                        .get("not_live", 0) >= 1
                        and ((clients.get("discriminator") or {}).get("gate") or {}).get("refused", {})
                        .get("not_pinned", 0) >= 1
                        and (buffer.get("explorer_version_gate") or {}).get("refused", {}).get("unconfirmed", 0) >= 1
                        and (learner.get("segments_rejected_by_reason") or {}).get("foreign_version", 0) >= 1)

            _wait(refused, 300, "the actor, the buffer and the explorer learner refusing the attacks", run, logdir)
            assert attacker.queries > 0  # the fake was asked, as in the issue, and not believed

            # Training goes on: both versions rise past the attack's start, the actor follows.
            _wait(lambda: actor_follows(before), 600, "both versions rising and the actor following them", run, logdir)
            now = versions()
            for kind in KINDS:
                assert now[kind]["published"] < before[kind] + FAKE_AHEAD, now  # no jump to a claimed version
            assert _fields(watch, "learner-explorer")["version"] < before["explorer"] + SEGMENT_AHEAD

            # The actor's weights come from the learners' pinned sessions, which hold source
            # tokens; the squatter holds one too, and is not followed.
            with MembershipWatcher(session, keys) as sources:
                _wait(lambda: {s for s, _ in sources.members()} >= {"weights-explorer", "weights-discriminator"},
                      30, "the source tokens", run, logdir)
                holders = {service: {ident for s, ident in sources.members() if s == service}
                           for service in ("weights-explorer", "weights-discriminator")}
            clients = _fields(watch, "actor")["weights_clients"]
            for kind in KINDS:
                assert clients[kind]["source"] == pinned_source_id(run_name, kind), clients
                assert clients[kind]["source"] in holders[f"weights-{kind}"], (holders, clients)
            assert holders["weights-discriminator"] == {pinned_source_id(run_name, "discriminator"),
                                                        str(squatter.info.zid())}, holders
            assert str(rogue.info.zid()) not in holders["weights-discriminator"]
            attacker.close()
            attacker = None
        assert run.process.poll() is None, run.text()[-3000:]
    finally:
        if attacker is not None:
            attacker.close()
        run.kill()
