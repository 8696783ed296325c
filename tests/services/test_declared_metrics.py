"""Every service's metrics follow its declared record in common.transport.metrics_schema, exactly.

Each service is built in this process and asked for its metrics in every mode that sends other
fields (before and after setup, async and alternating, before and after a first evaluation): the
union of the fields sent must be the record's fields, nested records included, and every message
must encode (`messages.Metrics.encode` refuses what is not declared).
"""

from __future__ import annotations

import threading
from typing import Any

import pytest

from common.config.build import build_config
from common.transport import metrics_schema
from common.transport.metrics_schema import MetricsRecord
from common.transport.pubsub import QueueSubscriber
from common.transport.keys import Keys
from common.transport.messages import Metrics
from tests.zenoh_fixtures import zenoh_router, zenoh_session  # noqa: F401 - fixtures

pytestmark = pytest.mark.timeout(300)


def config(tmp_path, *overrides: str):
    return build_config("smoke", None, [f"learner.checkpoint_dir={tmp_path / 'checkpoints'}", "actor.num_envs=1",
                                        *overrides])


def sent_names(record: MetricsRecord, messages: list[dict[str, Any]]) -> dict[str, set[str]]:
    """{record path: names sent there} over `messages`, into nested records too."""
    out: dict[str, set[str]] = {record.name: set()}
    for fields in messages:
        out[record.name] |= set(fields)
        for name, value in fields.items():
            spec = record[name] if name in record else None
            if spec is not None and isinstance(spec.type, MetricsRecord) and isinstance(value, dict):
                out.setdefault(f"{record.name}.{name}", set()).update(value)
    return out


def declared_names(record: MetricsRecord) -> dict[str, set[str]]:
    out = {record.name: set(record.names)}
    for name in record.names:
        if isinstance(record[name].type, MetricsRecord):
            out[f"{record.name}.{name}"] = set(record[name].type.names)
    return out


def assert_exactly_declared(service: str, messages: list[dict[str, Any]]) -> None:
    record = metrics_schema.record_of(service)
    assert record.name == service
    for fields in messages:
        Metrics(service=service, id="test", fields=fields).encode()  # refuses anything undeclared
    assert sent_names(record, messages) == declared_names(record)


def test_buffer_sends_exactly_its_record(tmp_path):
    from services.buffer.main import BufferService

    for mode in ("async", "alternating"):
        service = BufferService(config(tmp_path, f"schedule.mode={mode}"), "b0", persist=False)
        assert_exactly_declared("buffer", [service.collect_metrics()])


def test_learner_explorer_sends_exactly_its_record(tmp_path):
    from services.learner_explorer.main import ExplorerLearnerService

    messages = [ExplorerLearnerService(config(tmp_path, f"schedule.mode={mode}"), "e0").collect_metrics()
                for mode in ("async", "alternating")]
    assert "phase" not in messages[0] and messages[1]["phase"] == "idle"
    assert_exactly_declared("learner-explorer", messages)


def test_learner_discriminator_sends_exactly_its_record(tmp_path):
    from services.learner_discriminator.main import DiscriminatorLearnerService

    messages = [DiscriminatorLearnerService(config(tmp_path, f"schedule.mode={mode}"), "d0").collect_metrics()
                for mode in ("async", "alternating")]
    assert "epoch" not in messages[0] and "epoch" in messages[1]
    assert_exactly_declared("learner-discriminator", messages)


def test_evaluator_sends_exactly_its_record(tmp_path):
    from services.evaluator.main import EvaluatorService

    service = EvaluatorService(config(tmp_path), "v0", started=0.0)
    before = service.collect_metrics()
    service.last = {"success": 0.5, "actions_mean": 40.0, "actions_std": 3.0, "explored_mean": 50.0,
                    "ear_mean": 0.1, "explorer_version": 3, "discriminator_version": 4, "elapsed_s": 120.0,
                    "seconds": 30.0, "finished_at": 150.0}
    after = service.collect_metrics()
    assert "greedy_success" not in before and after["greedy_success"] == 0.5
    assert_exactly_declared("evaluator", [before, after])


def test_actor_sends_exactly_its_record(tmp_path, zenoh_session):  # noqa: F811
    from services.actor.main import ActorService

    service = ActorService(config(tmp_path), "a0", seed=0)
    starting = service.collect_metrics()
    assert set(starting) == {"uptime_s", "pid", "state"}
    service.setup(zenoh_session)
    try:
        service.core.step()
        running = service.collect_metrics()
    finally:
        service.teardown()
        for thing in reversed(service._closables):
            thing.close()
    assert running["envs"] == 1 and running["env_steps"] >= 1
    assert_exactly_declared("actor", [starting, running])


def test_router_sends_exactly_its_record(zenoh_router, zenoh_session):  # noqa: F811
    got: list[Metrics] = []
    arrived = threading.Event()

    def on_message(message: Metrics) -> None:
        if message.service == "router":
            got.append(message)
            arrived.set()

    # the module's router runs under the default run name
    with QueueSubscriber(zenoh_session, Keys("default").metrics_all, Metrics.decode, on_message, ring=True):
        assert arrived.wait(30), "no router metrics"
    assert got[0].problems == ()
    assert_exactly_declared("router", [got[0].fields])


def test_every_service_name_has_a_record():
    from services.actor.main import ActorService
    from services.buffer.main import BufferService
    from services.evaluator.main import EvaluatorService
    from services.learner_discriminator.main import DiscriminatorLearnerService
    from services.learner_explorer.main import ExplorerLearnerService

    names = {c.name for c in (ActorService, BufferService, EvaluatorService, DiscriminatorLearnerService,
                              ExplorerLearnerService)}
    assert set(metrics_schema.RECORDS) == names | {"router"}
