"""The metrics schema: declared records, strict building and encoding, lenient decoding."""

from __future__ import annotations

import json

import numpy as np
import pytest

from common.transport import metrics_schema
from common.transport.metrics_schema import (
    BUFFER,
    COMMON,
    RECORDS,
    F,
    MetricField,
    MetricsRecord,
    MetricsSchemaError,
    record_of,
)
from common.transport.codec import WireError
from common.transport.messages import Metrics


def test_every_record_declares_each_field_once_with_a_type_unit_and_meaning():
    assert set(RECORDS) == {"actor", "buffer", "learner-explorer", "learner-discriminator", "evaluator", "router"}
    for service, record in RECORDS.items():
        assert record.name == service and record.meaning
        assert "uptime_s" in record, service  # every service says how long it has run
        for name in record.names:
            spec = record[name]
            assert isinstance(spec, MetricField) and spec.name == name and spec.meaning
            assert isinstance(spec.unit, str)
    assert record_of("actor") is RECORDS["actor"]
    assert record_of("no-such-service") is COMMON and COMMON.names == ("uptime_s", "pid")


def test_a_record_refuses_odd_declarations():
    with pytest.raises(MetricsSchemaError, match="twice"):
        MetricsRecord("x", "x", (F("a", int, "", "a"), F("a", float, "", "again")))
    with pytest.raises(MetricsSchemaError, match="type"):
        F("a", complex, "", "a")
    with pytest.raises(MetricsSchemaError, match="meaning"):
        F("a", int, "", "")
    with pytest.raises(MetricsSchemaError, match="without"):
        F("a.b", int, "", "dotted")


def test_build_refuses_undeclared_and_ill_typed_fields():
    fields = BUFFER.build(size=np.int64(3), fill=0.5, capacity=10, rate_limited=np.bool_(True), insert_rate=2,
                          refused={"not_ready": 1}, files_kept_aside=[], segment_queue={"size": 2}, explorer_version=None)
    assert fields["size"] == 3 and fields["segment_queue"] == {"size": 2}
    with pytest.raises(MetricsSchemaError, match="'grids_stored' is not declared"):
        BUFFER.build(size=1, grids_stored=2)
    with pytest.raises(MetricsSchemaError, match="'size' should be int, got float"):
        BUFFER.build(size=1.5)
    with pytest.raises(MetricsSchemaError, match="'capacity' should be int, got bool"):
        BUFFER.build(capacity=True)
    with pytest.raises(MetricsSchemaError, match="'fill' should be float, got str"):
        BUFFER.build(fill="half")
    with pytest.raises(MetricsSchemaError, match="'segment_queue.sizes' is not declared"):
        BUFFER.build(segment_queue={"sizes": 1})
    with pytest.raises(MetricsSchemaError, match="'limiter' should be record, got int"):
        BUFFER.build(limiter=3)


def test_field_paths_name_only_declared_fields():
    assert BUFFER.field("segment_queue.size").type is int
    assert BUFFER.field("fill").unit == "fraction"
    assert BUFFER.paths(queued="segment_queue.size") == {"queued": "segment_queue.size"}
    for path in ("segments_queued", "segment_queue.length", "fill.x", "store.size"):
        with pytest.raises(KeyError):
            BUFFER.field(path)


def test_encode_refuses_what_the_record_does_not_declare():
    Metrics(service="actor", id="0", fields={"env_steps": 5, "steps_per_s": float("inf")}).encode()
    with pytest.raises(WireError, match="'fps' is not declared"):
        Metrics(service="actor", id="0", fields={"fps": 10.0}).encode()
    with pytest.raises(WireError, match="'env_steps' should be int"):
        Metrics(service="actor", id="0", fields={"env_steps": "many"}).encode()
    with pytest.raises(WireError, match="'anything' is not declared"):
        Metrics(service="newcomer", id="0", fields={"uptime_s": 1.0, "anything": 1}).encode()


def _tampered(service: str, fields: dict) -> tuple[bytes, bytes]:
    """A message as another sender might send it: encoded without the schema's check."""
    _, attachment = Metrics(service="actor", id="0").encode()
    body = {"service": service, "id": "0", "time": 1.0, "fields": fields}
    return json.dumps(body).encode(), attachment


def test_decode_keeps_what_follows_the_record_and_names_the_rest():
    payload, attachment = _tampered("buffer", {
        "size": 7, "fill": 0.5, "grids_stored": 9, "capacity": "a lot",
        "segment_queue": {"size": 2, "length": 3}, "limiter": [1], "rejected": {"grids": {"count": 1}},
    })
    message = Metrics.decode(payload, attachment)
    assert message.fields == {"size": 7, "fill": 0.5, "segment_queue": {"size": 2},
                              "rejected": {"grids": {"count": 1}}}
    assert len(message.problems) == 4
    text = "; ".join(message.problems)
    for name in ("'grids_stored' is not declared", "'capacity' should be int, got str",
                 "'segment_queue.length' is not declared", "'limiter' should be record, got list"):
        assert name in text
    # a service without a record: only the common fields count
    message = Metrics.decode(*_tampered("newcomer", {"uptime_s": 3.0, "anything": 1}))
    assert message.fields == {"uptime_s": 3.0}
    assert "no declared metrics record" in message.problems[0] and "'anything'" in message.problems[1]
    # what is not a metrics message at all still fails as a whole
    with pytest.raises(WireError, match="'fields'"):
        Metrics.decode(json.dumps({"service": "buffer", "id": "0", "time": 1.0, "fields": [1]}).encode(), attachment)


def test_the_module_doc_names_every_type_used():
    used = {spec.type_name for record in RECORDS.values() for spec in record.fields}
    assert used <= {"int", "float", "bool", "str", "list", "dict", "record"}
    for word in ("``int``", "``float``", "``bool``", "``str``", "``list``", "``dict``", "`MetricsRecord`"):
        assert word in metrics_schema.__doc__
