"""VersionGate: which weight versions a receiver follows (issue 10, findings 1 and 3; issue 20).

The senders here stand for zenoh session ids; tests/common/transport/test_identity.py checks
that zenoh reports them and that receivers use nothing else."""

from __future__ import annotations

from common.transport.versions import VersionGate


def test_follows_one_live_source_and_refuses_the_rest_by_reason():
    gate = VersionGate("explorer", max_ahead=1000)
    assert not gate.offer("rogue", 2_000_000_000, live={"learner"})  # no token: not a source
    assert gate.offer("learner", 3, live={"learner"})
    assert gate.offer("learner", 4, live={"learner"}) and gate.version == 4
    assert not gate.offer("learner", 3, live={"learner"})  # a late duplicate
    assert not gate.offer("learner", 5000, live={"learner"})  # far ahead of what it announced
    assert not gate.offer("other", 9, live={"learner", "other"})  # a second live source
    assert gate.offer("learner", 5, live={"learner", "other"}) and gate.version == 5
    stats = gate.stats()
    assert stats["refused"] == {"not_live": 1, "second_source": 1, "far_ahead": 1, "older": 1, "unconfirmed": 0}
    assert stats["source"] == "learner" and "other" in stats["last_refused"]


def test_a_new_source_is_followed_below_the_old_number_once_the_old_one_is_gone():
    gate = VersionGate("discriminator")
    assert gate.offer("learner-1", 2_000_000_000, live={"learner-1"})
    assert not gate.offer("learner-2", 7, live={"learner-1", "learner-2"})
    assert gate.offer("learner-2", 7, live={"learner-2"})  # learner-1's token is gone
    assert gate.version == 7 and gate.source == "learner-2" and gate.stats()["source_changes"] == 2


def test_a_notice_its_source_does_not_confirm_is_refused_and_moves_nothing():
    gate = VersionGate("explorer")
    assert gate.offer("learner", 7, live={"learner"})
    gate.refuse_unconfirmed(7 + 999_999, served=7, source="learner")
    stats = gate.stats()
    assert stats["version"] == 7 and stats["refused"]["unconfirmed"] == 1
    assert "v1000006" in stats["last_refused"] and "serves v7" in stats["last_refused"]
    assert gate.offer("learner", 8, live={"learner"}) and gate.version == 8
