"""SegmentTable: fresh segments out under the policy-lag rule, within a reply's limits."""

from __future__ import annotations

import pytest

from common.replay.segment_table import SegmentTable, segment_wire_bytes
from common.transport.metrics_schema import SEGMENT_QUEUE
from tests.common.transport.samples import make_segment


def segment(version: int, seed: int = 0, t: int = 8, e: int = 4):
    return make_segment(t=t, e=e, seed=seed).replace(explorer_version=version)


def test_the_lag_rule_min_version_and_what_each_reply_reports():
    """The buffer's replies, as tests/services/test_buffer.py sees them over Zenoh."""
    table = SegmentTable(capacity=64, max_lag=2)
    table.set_current_version(10)
    results = [table.insert(segment(version, seed)) for seed, version in enumerate([5, 9, 7, 9, 12])]
    assert results == [False, True, False, True, True]  # lag > 2 behind 10: 5 and 7 are stale
    first = table.reply(2)
    assert first.status == "ok" and [s.explorer_version for s in first.segments] == [9, 9]
    assert first.dropped_stale == 2 and first.queued == 1
    second = table.reply(10)
    assert [s.explorer_version for s in second.segments] == [12] and second.dropped_stale == 0
    empty = table.reply(1)
    assert empty.status == "empty" and empty.segments == []

    for seed, version in enumerate([11, 19, 18, 20]):
        table.insert(segment(version, seed))
    table.set_current_version(20)  # the 11 goes stale while queued
    reply = table.reply(10, min_explorer_version=19)
    assert [s.explorer_version for s in reply.segments] == [19, 20] and reply.dropped_stale == 1
    stats = table.stats()
    assert stats["below_min_version"] == 1 and stats["dropped_stale"] == 3 and stats["current_version"] == 20
    assert stats["served"] == 5 and stats["requests"] == 4


def test_a_reply_keeps_to_its_byte_budget_and_carries_the_rest():
    table = SegmentTable(capacity=64, max_lag=2)
    for seed in range(3):
        table.insert(segment(0, seed))
    one = segment_wire_bytes(segment(0))
    reply = table.reply(10, max_bytes=2 * one + 1)
    assert len(reply.segments) == 2
    assert reply.queued == 1 and len(table) == 1  # the third is carried, still counted as queued
    assert table.steps_held() == 32
    assert len(table.reply(10, max_bytes=one // 2).segments) == 1  # the first always fits
    assert table.reply(1).status == "empty"


def test_a_carried_segment_that_went_stale_is_not_served():
    table = SegmentTable(capacity=64, max_lag=1)
    table.insert(segment(0, 0))
    table.insert(segment(0, 1))
    table.insert(segment(2, 2))
    one = segment_wire_bytes(segment(0))
    assert len(table.reply(10, max_bytes=one).segments) == 1  # the second v0 is carried
    table.set_current_version(2)  # v0 lags by 2 > 1
    assert [s.explorer_version for s in table.reply(10).segments] == [2]


def test_takes_by_env_steps_for_the_in_process_trainer():
    table = SegmentTable(capacity=64, max_lag=2)
    for seed in range(5):
        table.insert(segment(0, seed, t=25))  # 100 env steps each
    assert table.steps_held() == 500
    assert len(table.take(max_steps=250)) == 2  # a third would exceed 250
    assert table.steps_held() == 300  # the one looked at is carried, not lost
    assert len(table.take(max_steps=100)) == 1
    table.insert(segment(0, 9, t=125))
    assert sum(s.num_samples for s in table.take(max_steps=1000)) == 700
    big = segment(0, 10, t=250)
    table.insert(big)
    assert table.take(max_steps=100) == [big]  # an oversized segment comes alone


def test_stats_are_the_buffers_segment_queue_metrics():
    table = SegmentTable.from_config(SimpleConfig(), current_version=3)
    assert set(table.stats()) == set(SEGMENT_QUEUE.names)
    assert table.current_version == 3 and table.max_lag == 2 and table.stats()["capacity"] == 7
    with pytest.raises(ValueError):
        table.insert(object())


class SimpleConfig:
    segment_queue = 7
    max_policy_lag = 2
