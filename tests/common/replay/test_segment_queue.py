"""SegmentQueue: bounded FIFO of PPO segments with policy-lag dropping."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pytest

from common.replay.segment_queue import SegmentQueue, oldest_fresh_version


@dataclass
class Segment:
    explorer_version: int
    num_samples: int = 128
    tag: str = ""


def check_counters(queue: SegmentQueue) -> None:
    s = queue.stats()
    assert s["put_total"] == s["accepted"] + s["dropped_stale_put"]
    assert s["accepted"] == s["size"] + s["taken_segments"] + s["dropped_full"] + s["dropped_stale_queued"]
    assert s["dropped_stale"] == s["dropped_stale_put"] + s["dropped_stale_queued"]


def test_fifo_and_take_by_steps():
    queue = SegmentQueue(capacity=10, max_lag=2)
    for k in range(5):
        queue.put(Segment(0, 100, f"s{k}"))
    assert queue.steps_held() == 500
    assert [s.tag for s in queue.take(250)] == ["s0", "s1"]
    assert [s.tag for s in queue.take(100)] == ["s2"]
    assert [s.tag for s in queue.take()] == ["s3", "s4"]
    assert queue.take(100) == []
    queue.put(Segment(0, 500, "big"))
    queue.put(Segment(0, 10, "small"))
    assert [s.tag for s in queue.take(100)] == ["big"]  # an oversized segment comes alone
    assert queue.stats()["taken_steps"] == 500 + 500
    check_counters(queue)


def test_full_queue_drops_the_oldest():
    queue = SegmentQueue(capacity=3, max_lag=2)
    for k in range(7):
        assert queue.put(Segment(0, 1, f"s{k}"))
    assert len(queue) == 3
    assert queue.stats()["dropped_full"] == 4
    assert [s.tag for s in queue.take()] == ["s4", "s5", "s6"]
    check_counters(queue)


def test_stale_segments_are_dropped_at_put():
    queue = SegmentQueue(capacity=10, max_lag=2)
    queue.set_current_version(5)
    assert not queue.put(Segment(2))  # lag 3
    assert queue.put(Segment(3))  # lag 2: kept
    assert queue.put(Segment(7))  # ahead of the learner: kept
    s = queue.stats()
    assert s["dropped_stale_put"] == 1 and s["size"] == 2
    check_counters(queue)


def test_staleness_is_rechecked_at_take():
    queue = SegmentQueue(capacity=10, max_lag=1)
    for version in (0, 1, 2, 2):
        queue.put(Segment(version, tag=f"v{version}"))
    queue.set_current_version(3)  # v0 and v1 are now too old
    assert len(queue) == 4  # discarded lazily
    taken = queue.take()
    assert [s.tag for s in taken] == ["v2", "v2"]
    assert queue.stats()["dropped_stale_queued"] == 2
    check_counters(queue)


def test_full_queue_discards_stale_before_fresh():
    queue = SegmentQueue(capacity=3, max_lag=0)
    queue.put(Segment(0, tag="old"))
    queue.put(Segment(1, tag="a"))
    queue.put(Segment(1, tag="b"))
    queue.set_current_version(1)
    queue.put(Segment(1, tag="c"))
    s = queue.stats()
    assert s["dropped_full"] == 0 and s["dropped_stale_queued"] == 1
    assert [seg.tag for seg in queue.take()] == ["a", "b", "c"]
    check_counters(queue)


def test_random_traffic_keeps_counters_consistent():
    rng = np.random.default_rng(0)
    queue = SegmentQueue(capacity=8, max_lag=2)
    version = 0
    for _ in range(3000):
        r = rng.random()
        if r < 0.6:
            queue.put(Segment(version - int(rng.integers(0, 5)), int(rng.integers(1, 200))))
        elif r < 0.7:
            version += 1
            queue.set_current_version(version)
        else:
            for seg in queue.take(int(rng.integers(1, 600))):
                assert version - seg.explorer_version <= 2
        assert len(queue) <= 8
        check_counters(queue)


def test_validation_and_config():
    queue = SegmentQueue()
    for bad in (object(), Segment("1"), Segment(1, -1), Segment(1, 2.5)):
        with pytest.raises(ValueError):
            queue.put(bad)
    with pytest.raises(ValueError):
        queue.take(0)
    with pytest.raises(ValueError):
        SegmentQueue(capacity=0)
    assert queue.put(Segment(np.int64(0), np.int32(4)))
    queue = SegmentQueue(capacity=5, max_lag=1, current_version=3)
    assert queue.capacity == 5 and queue.max_lag == 1 and queue.stats()["current_version"] == 3


def test_the_policy_lag_rule():
    """One rule for the queue, the buffer's carried segment and the learner's request floor."""
    assert oldest_fresh_version(5, 2) == 3 and oldest_fresh_version(1, 2) == 0 and oldest_fresh_version(4, 0) == 4
    queue = SegmentQueue(capacity=4, max_lag=2, current_version=5)
    assert queue.stale(Segment(2)) and not queue.stale(Segment(3)) and not queue.stale(Segment(6))


def test_take_by_count_ignores_the_segments_sizes():
    """The buffer replies with up to n segments, whatever steps each holds."""
    queue = SegmentQueue(capacity=10, max_lag=2)
    for k, size in enumerate((10, 500, 3)):
        queue.put(Segment(explorer_version=0, num_samples=size, tag=str(k)))
    assert [s.tag for s in queue.take(max_segments=2)] == ["0", "1"]
    assert queue.steps_held() == 3 and queue.stats()["taken_steps"] == 510
    with pytest.raises(ValueError, match="max_segments"):
        queue.take(max_segments=0)
