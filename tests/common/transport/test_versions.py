"""VersionGate: which weight versions a receiver follows (issue 10, findings 1 and 3; issue 20).

The senders here stand for zenoh session ids; tests/common/transport/test_identity.py checks
that zenoh reports them and that receivers use nothing else."""

from __future__ import annotations

from types import SimpleNamespace

from common.transport.versions import VersionGate, pinned_source_id, weights_source_pin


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
    assert stats["refused"] == {"not_live": 1, "not_pinned": 0, "second_source": 1, "far_ahead": 1, "older": 1,
                                "unconfirmed": 0}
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


def test_a_pinned_gate_follows_only_the_pinned_session_token_or_not():
    learner = pinned_source_id("run-a", "explorer")
    gate = VersionGate("explorer", pinned=learner)
    # first while no learner serves, with a token of its own: followed by an unpinned gate, not here
    assert not gate.offer("rogue", 5, live={"rogue"})
    assert gate.offer(learner, 3, live={"rogue", learner})
    assert not gate.offer("rogue", 4, live={"rogue", learner})
    assert gate.stats()["refused"]["not_pinned"] == 2 and gate.source == learner
    assert "run's explorer learner" in gate.stats()["last_refused"]


def test_a_pinned_source_that_goes_back_is_followed():
    """A restarted learner keeps its pinned id; resumed from an older checkpoint its versions may
    be lower than those it had served. Only it can be that session, so they are followed."""
    learner = pinned_source_id("run-a", "discriminator")
    gate = VersionGate("discriminator", pinned=learner)
    assert gate.offer(learner, 40, live={learner})
    assert gate.offer(learner, 12, live={learner}) and gate.version == 12
    assert gate.stats()["source_changes"] == 2 and gate.stats()["refused"]["older"] == 0
    unpinned = VersionGate("discriminator")  # there, a restart is another session: a lower number is a duplicate
    assert unpinned.offer("learner", 40, live={"learner"}) and not unpinned.offer("learner", 12, live={"learner"})


def test_pinned_ids_are_zenoh_ids_one_per_run_and_kind():
    ids = {pinned_source_id(run, kind) for run in ("a", "b") for kind in ("explorer", "discriminator")}
    assert len(ids) == 4
    for zid in ids:  # zenoh's form for a configured id: lowercase hex of at most 128 bits, no leading zero
        assert zid == format(int(zid, 16), "x") and len(zid) <= 32
    assert pinned_source_id("a", "explorer") == pinned_source_id("a", "explorer")
    on = SimpleNamespace(run="a", pin_sources=True)
    assert weights_source_pin(on, "explorer") == pinned_source_id("a", "explorer")
    assert weights_source_pin(SimpleNamespace(run="a", pin_sources=False), "explorer") is None
