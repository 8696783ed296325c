"""common.transport.sequence: per-sender gaps, duplicates, reordering and restarts."""

from __future__ import annotations

from common.transport.sequence import SequenceTracker


def test_sequence_tracker():
    tracker = SequenceTracker()
    assert tracker.observe("a", 0) == "first"
    assert tracker.observe("a", 1) == "ok"
    assert tracker.observe("a", 4) == "gap"  # 2 and 3 missing
    assert tracker.stats()["lost"] == 2 and tracker.gaps == 1
    assert tracker.observe("a", 2) == "late"
    assert tracker.observe("a", 2) == "duplicate"
    assert tracker.observe("a", 4) == "duplicate"
    assert tracker.stats()["lost"] == 1 and tracker.late == 1 and tracker.duplicates == 2
    assert tracker.observe("b", 10) == "first"  # another sender, its own numbering
    assert tracker.observe("b", 11) == "ok"
    assert tracker.observe("a", 0) == "restart"
    assert tracker.stats()["lost"] == 0 and tracker.restarts == 1
    assert tracker.observe("a", 1) == "ok"
    assert tracker.stats()["senders"] == 2 and tracker.received == 10
