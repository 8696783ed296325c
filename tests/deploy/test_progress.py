"""deploy.progress: the progress line of `tandem train`, from the services' metrics over a real router."""

from __future__ import annotations

import io
import time

import pytest

from common.config.schema import TransportConfig
from common.transport.pubsub import MetricsPublisher, notice_publisher
from common.transport.session import open_session
from common.transport.weights_server import WeightsServer
from deploy.progress import Progress, clock, progress_line
from services.metrics.summary import summarize
from tests.zenoh_fixtures import learner_session, run_keys, wait_until, zenoh_router, zenoh_session  # noqa: F401

pytestmark = pytest.mark.timeout(120)

ACTOR = {"envs": 128, "env_steps": 50_000, "steps_per_s": 1234.4, "episodes": 900, "success_rate": 0.75,
         "episode_length": 61.0, "episode_window": 100, "explorer_version": 6, "discriminator_version": 11}
BUFFER = {"size": 250_000, "capacity": 1_000_000, "fill": 0.25}


def test_the_line_holds_time_speed_versions_success_and_fill():
    now = time.time()
    entry = lambda fields: {"fields": fields, "time": now, "received": now}  # noqa: E731
    summary = summarize({("actor", "a0"): entry(ACTOR), ("buffer", "0"): entry(BUFFER),
                         ("learner-explorer", "0"): entry({"version": 7}),
                         ("learner-discriminator", "0"): entry({"version": 12})},
                        versions={"explorer": 7, "discriminator": 12}, now=now)
    line = progress_line(summary, 75.0, 600.0)
    assert line == ("0:01:15 elapsed, 0:08:45 left | 1,234 env steps/s | explorer v7, discriminator v12 | "
                    "success 75.0%, episode length 61.0 (last 100) | buffer 25.0% full")
    assert progress_line(summary, 75.0, None).startswith("0:01:15 elapsed (Ctrl-C stops) |")
    assert progress_line(None, 3.0, None).endswith("waiting for the services' metrics")
    nothing = progress_line(summarize({}, now=now), 1.0, None)  # nothing published yet
    assert "explorer v-, discriminator v-" in nothing and nothing.endswith("| buffer -")
    assert clock(3 * 3600 + 62) == "3:01:02"


def _weights_servers(learner_session, keys, explorer: int, discriminator: int) -> dict[str, WeightsServer]:
    """Both kinds' live weights sources, each on the run's pinned learner session, serving the
    versions given."""
    servers = {kind: WeightsServer(learner_session(kind), keys, kind, "0") for kind in ("explorer", "discriminator")}
    servers["explorer"].publish(b"e", version=explorer, arch="tiny", object_set="reference", num_classes=10)
    servers["discriminator"].publish(b"d", version=discriminator, arch="tiny", object_set="reference",
                                     num_classes=10)
    return servers


def test_plain_lines_from_metrics_over_the_router(zenoh_router, zenoh_session, run_keys, learner_session):
    """Not a terminal: the line is printed as it comes due, with what the services published."""
    out = io.StringIO()
    progress = Progress(TransportConfig(router=zenoh_router.endpoint, run=run_keys.run), out, 600.0,
                        interactive=None, log_interval=0.2, first_line=0.2)
    assert progress.interactive is False  # a StringIO is no terminal
    servers = _weights_servers(learner_session, run_keys, 7, 12)
    publishers = [MetricsPublisher(zenoh_session, run_keys, service, ident)
                  for service, ident in (("actor", "a0"), ("buffer", "0"), ("learner-explorer", "0"),
                                         ("learner-discriminator", "0"))]
    fields = [ACTOR, BUFFER, {"version": 7}, {"version": 12}]
    progress.open(wait=5.0)
    try:
        def printed() -> bool:
            for publisher, message in zip(publishers, fields):
                publisher.publish(message)
            progress.update()
            return "explorer v7, discriminator v12" in out.getvalue()

        assert wait_until(printed, 30, interval=0.3), out.getvalue()
        line = out.getvalue().splitlines()[-1]
        assert line.startswith("tandem train: 0:00:") and "1,234 env steps/s" in line
        assert "success 75.0%" in line and "buffer 25.0% full" in line
        assert progress.print_above("a message") is False  # no live line: the launcher prints itself
    finally:
        progress.close()
        for thing in (*publishers, *servers.values()):
            thing.close()


def test_a_terminal_gets_a_live_line_with_messages_above_it(zenoh_router, run_keys):
    out = io.StringIO()
    progress = Progress(TransportConfig(router=zenoh_router.endpoint, run=run_keys.run), out, None,
                        interactive=True)
    progress.open(wait=5.0)
    try:
        assert progress.print_above("tandem train: restarted actor-0") is True
        progress.update(time.monotonic() + 5.0)  # due: redrawn in place
    finally:
        progress.close()
    text = out.getvalue()
    assert "tandem train: restarted actor-0" in text and "waiting for the services' metrics" in text


def test_a_version_every_gate_refused_is_never_shown(zenoh_router, zenoh_session, run_keys, learner_session):
    """Issue 20, goal 4: after a v10^9 notice that every receiver refused, the progress line and
    `tandem metrics` (the same MetricsWatcher) read 'explorer v1,000,000,000' for the rest of the
    run. They now show the versions the live weights servers' own sessions confirmed."""
    out = io.StringIO()
    progress = Progress(TransportConfig(router=zenoh_router.endpoint, run=run_keys.run), out, 600.0,
                        interactive=None, log_interval=0.2, first_line=0.2)
    servers = _weights_servers(learner_session, run_keys, 7, 12)
    publishers = [MetricsPublisher(zenoh_session, run_keys, "actor", "a0"),
                  MetricsPublisher(zenoh_session, run_keys, "buffer", "0")]
    progress.open(wait=5.0)
    try:
        with open_session("client", connect=[zenoh_router.endpoint]) as attacker:
            forged = {kind: notice_publisher(attacker, run_keys.weights_notice(kind)) for kind in servers}

            def refused_and_shown() -> bool:
                for publisher, message in zip(publishers, (ACTOR, BUFFER)):
                    publisher.publish(message)
                for kind, server in servers.items():
                    claim = server.latest().notice.replace(version=10**9)  # the learner's own sender id
                    forged[kind].put(b"", attachment=claim.encode()[1])
                progress.update()
                clients = progress.watcher.version_clients.values()
                return (all(c.gate.stats()["refused"]["unconfirmed"] >= 1 for c in clients)
                        and "explorer v7, discriminator v12" in out.getvalue().splitlines()[-1])

            assert wait_until(refused_and_shown, 30, interval=0.3), out.getvalue()
            for publisher in forged.values():
                publisher.undeclare()
        assert "1,000,000,000" not in out.getvalue()
        versions = progress.watcher.summary()["versions"]
        assert versions["explorer"]["published"] == 7 and versions["discriminator"]["published"] == 12
    finally:
        progress.close()
        for thing in (*publishers, *servers.values()):
            thing.close()


def test_a_version_only_a_learners_metrics_claim_is_never_shown(zenoh_router, zenoh_session, run_keys, learner_session):
    """Issue 20, goal 4: `tandem metrics` and the progress line showed a learner's own reported
    version whenever it was above the confirmed one, and any session may publish metrics under a
    learner's name. An attacker's learner metrics claiming v10^9 now move nothing shown: the
    versions are those the live weights servers' own sessions confirmed."""
    out = io.StringIO()
    progress = Progress(TransportConfig(router=zenoh_router.endpoint, run=run_keys.run), out, 600.0,
                        interactive=None, log_interval=0.2, first_line=0.2)
    servers = _weights_servers(learner_session, run_keys, 7, 12)
    progress.open(wait=5.0)
    try:
        with open_session("client", connect=[zenoh_router.endpoint]) as attacker:
            forged = [MetricsPublisher(attacker, run_keys, "actor", "a0"),
                      MetricsPublisher(attacker, run_keys, "learner-explorer", "0"),
                      MetricsPublisher(attacker, run_keys, "learner-discriminator", "0")]
            claims = [ACTOR, {"version": 10**9, "published_version": 10**9}, {"version": 10**9 + 1}]

            def claims_heard_and_line_printed() -> bool:
                for publisher, message in zip(forged, claims):
                    publisher.publish(message)
                progress.update()
                learners = progress.watcher.summary()["services"]
                heard = sum(1 for row in learners if row["role"].startswith("learner_"))
                lines = out.getvalue().splitlines()
                return heard == 2 and bool(lines) and "explorer v7, discriminator v12" in lines[-1]

            assert wait_until(claims_heard_and_line_printed, 30, interval=0.3), out.getvalue()
            for publisher in forged:
                publisher.close()
        summary = progress.watcher.summary()
        assert summary["versions"]["explorer"]["published"] == 7
        assert summary["versions"]["discriminator"]["published"] == 12
        assert summary["learners"]["explorer"]["version"] == 7
        assert summary["learners"]["discriminator"]["version"] == 12
        assert "1,000,000,00" not in out.getvalue()
    finally:
        progress.close()
        for server in servers.values():
            server.close()
