"""The learners' state: finite weights only (issue 10, finding 2).

A learner whose weights went NaN used to write them as its checkpoint on the way out, and the
actors then crash-looped on resume. Now a checkpoint of non-finite weights is never written (the
last good one stays), no checkpoint or weights payload holding NaN loads, and `restore` puts the
last good weights back with a fresh optimiser.
"""

from __future__ import annotations

import logging
import threading

import pytest
import torch

from common.nets.checkpoint import CheckpointError, load_checkpoint, state_dict_from_bytes, state_dict_to_bytes
from common.config.build import build_config
from common.training.learners import (KEEP_CHECKPOINTS, DiscriminatorLearner, ExplorerLearner, NonFiniteWeights,
                                     nonfinite_stats)
from common.sim.objects import load_object_set
from services.base import Service
from tests.zenoh_fixtures import zenoh_router  # noqa: F401


@pytest.fixture(scope="module")
def object_set():
    return load_object_set("reference")


@pytest.mark.parametrize("learner_class", [ExplorerLearner, DiscriminatorLearner])
def test_non_finite_weights_are_never_checkpointed_and_never_load(learner_class, object_set, tmp_path):
    config = build_config("smoke")
    learner = learner_class(config, object_set, checkpoint_dir=tmp_path, device="cpu")
    learner.version = 3
    learner.save()
    good = learner.path.read_bytes()
    good_weights = state_dict_to_bytes(learner.module)
    assert learner.nonfinite() == []

    name, tensor = next((n, p) for n, p in learner.module.named_parameters())
    with torch.no_grad():
        tensor.view(-1)[0] = float("nan")
    learner.version = 4
    assert learner.nonfinite() == [name]
    with pytest.raises(NonFiniteWeights, match=f"non-finite weights in {name}"):
        learner.save()
    assert learner.path.read_bytes() == good  # the last good checkpoint is untouched

    # Neither a NaN payload from the wire nor a NaN checkpoint written by an older version loads.
    with pytest.raises(CheckpointError, match="non-finite"):
        state_dict_from_bytes(state_dict_to_bytes(learner.module))
    bad_path = tmp_path / "old-nan.pt"
    from common.nets.checkpoint import save_checkpoint

    save_checkpoint(bad_path, learner.module, learner._meta(0, {}))  # not through save(): as a bug would
    with pytest.raises(CheckpointError, match="non-finite"):
        load_checkpoint(bad_path, kind=learner.kind)

    # restore: the last good weights back, the optimiser's poisoned moments forgotten
    learner._algorithm().optimizer.state[tensor]["exp_avg"] = torch.full_like(tensor, float("nan"))
    learner.restore(good_weights)
    assert learner.nonfinite() == [] and len(learner._algorithm().optimizer.state) == 0
    learner.save()
    meta = load_checkpoint(learner.path, kind=learner.kind)[1]
    assert meta.version == 4


@pytest.mark.parametrize("learner_class", [ExplorerLearner, DiscriminatorLearner])
def test_an_unreadable_checkpoint_is_set_aside_and_the_one_before_resumed(learner_class, object_set, tmp_path, caplog):
    config = build_config("smoke")
    learner = learner_class(config, object_set, checkpoint_dir=tmp_path, device="cpu")
    last = KEEP_CHECKPOINTS + 1  # one more save than generations kept: the oldest was dropped
    for version in range(1, last + 1):
        learner.version = version
        learner.save()
    newest, previous = learner.path, learner.path.with_name(f"{learner.kind}.1.pt")
    data = newest.read_bytes()
    newest.write_bytes(data[: len(data) // 2])  # a disk that lost the file's tail

    again = learner_class(config, object_set, checkpoint_dir=tmp_path, device="cpu")
    with caplog.at_level(logging.ERROR, logger="tandem.learner"):
        assert again.resume()
    assert again.version == last - 1 and again.resumed_from == previous
    kept = sorted(tmp_path.glob(f"{learner.kind}.pt.unreadable-*"))
    assert len(kept) == 1 and kept[0].read_bytes() == data[: len(data) // 2]  # kept as it was
    assert not newest.exists()
    line = next(r.getMessage() for r in caplog.records if "resumed from the older" in r.getMessage())
    assert str(previous) in line and str(newest) in line and kept[0].name in line

    # The next checkpoint is the newest again; the one resumed from stays as an older generation.
    again.bump_version()
    again.save()
    third = learner_class(config, object_set, checkpoint_dir=tmp_path, device="cpu")
    assert third.resume() and third.version == last and third.resumed_from == newest

    # Nothing readable left: every generation set aside, a fresh start (never a crash loop).
    for path in tmp_path.glob(f"{learner.kind}*.pt"):
        path.write_bytes(b"")
    fresh = learner_class(config, object_set, checkpoint_dir=tmp_path, device="cpu")
    with caplog.at_level(logging.ERROR, logger="tandem.learner"):
        assert not fresh.resume()
    assert fresh.version == 0 and not list(tmp_path.glob(f"{learner.kind}*.pt"))
    assert any("no readable checkpoint left, starting afresh" in r.getMessage() for r in caplog.records)


def test_nonfinite_stats_names_the_bad_losses():
    stats = {"policy_loss": float("nan"), "value_loss": 1.0, "entropy": float("inf"), "n": 3,
             "explained_variance": float("nan")}  # NaN on constant returns: a diagnostic, not a loss
    assert nonfinite_stats(stats) == ["entropy", "policy_loss"]


class _FailingService(Service):
    """A real service whose loop fails on its third turn, recording what its teardown saw."""

    name = "failing"

    def __init__(self, config):
        super().__init__(config, "failing-1")
        self.turns = 0
        self.seen_at_teardown = "teardown not run"

    def tick(self) -> bool:
        self.turns += 1
        if self.turns == 3:
            raise RuntimeError("the update broke")
        return True

    def teardown(self) -> None:
        self.seen_at_teardown = self.failed


def test_teardown_knows_the_loop_failed(zenoh_router):
    """A learner's teardown skips its checkpoint when `failed` is set; here the base class is
    shown to set it (and to leave it None after a clean stop)."""
    config = build_config("smoke", overrides=[f"transport.router={zenoh_router.endpoint}"])
    service = _FailingService(config)
    with pytest.raises(RuntimeError, match="the update broke"):
        service.main()
    assert isinstance(service.seen_at_teardown, RuntimeError)

    clean = _FailingService(config)
    clean.turns = 10
    threading.Timer(0.5, clean.request_stop).start()
    assert clean.main() == 0 and clean.seen_at_teardown is None
