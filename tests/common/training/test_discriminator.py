"""Discriminator training: learning a separable task, the best-epoch snapshot, the alternating
iteration (one definition of an epoch), checkpoints."""

from __future__ import annotations

import io

import numpy as np
import pytest
import torch

from common.config.schema import DiscriminatorTrainConfig
from common.training.discriminator import DiscriminatorIteration, DiscriminatorTrainer
from common.sim.grid import CONTACT, FREE, GRID_SIZE, OBJECT_CENTRE_CELL, UNEXPLORED
from common.nets.networks import build_discriminator


def two_class_grids(rng, n):
    """Class 0: contact pixels in the left half; class 1: in the right half. Free pixels anywhere."""
    labels = rng.integers(0, 2, size=n)
    grids = np.full((n, 1, GRID_SIZE, GRID_SIZE), UNEXPLORED, dtype=np.uint8)
    half = GRID_SIZE // 2
    for i, label in enumerate(labels):
        rows = rng.integers(0, GRID_SIZE, size=30)
        cols = rng.integers(0, GRID_SIZE, size=30)
        grids[i, 0, rows, cols] = FREE
        rows = rng.integers(0, GRID_SIZE, size=8)
        cols = rng.integers(0, half, size=8) + (half if label else 0)
        grids[i, 0, rows, cols] = CONTACT
    return grids, labels


def weights_of(module):
    return {k: v.detach().clone() for k, v in module.state_dict().items()}


def assert_same_weights(a, b):
    assert a.keys() == b.keys()
    for name in a:
        torch.testing.assert_close(a[name], b[name])


@pytest.fixture(autouse=True)
def _seed():
    torch.manual_seed(0)


def test_learns_left_versus_right_contacts():
    rng = np.random.default_rng(0)
    trainer = DiscriminatorTrainer(build_discriminator("tiny", 2), DiscriminatorTrainConfig(batch_size=32), "cpu")
    test_grids, test_labels = two_class_grids(rng, 256)
    before = trainer.evaluate(test_grids, test_labels)
    for _ in range(150):
        grids, labels = two_class_grids(rng, 32)
        stats = trainer.train_step(grids, labels)
    after = trainer.evaluate(test_grids, test_labels, batch_size=100)  # batches of 100, 100, 56
    assert set(stats) == {"loss", "accuracy"}
    assert after["accuracy"] > 0.9, (before, after)
    assert after["loss"] < before["loss"]
    assert 0.5 <= after["mean_confidence"] <= 1.0
    assert trainer.updates == 150 and trainer.samples_seen == 150 * 32


def test_evaluate_is_exact_and_does_not_train():
    rng = np.random.default_rng(1)
    module = build_discriminator("tiny", 3)
    trainer = DiscriminatorTrainer(module, DiscriminatorTrainConfig())
    grids, _ = two_class_grids(rng, 10)
    labels = np.arange(10) % 3
    before = weights_of(module)
    stats = trainer.evaluate(grids, labels, batch_size=4)
    assert_same_weights(before, weights_of(module))
    module.eval()
    with torch.no_grad():
        probabilities = torch.softmax(module(torch.from_numpy(grids)), dim=-1)
    expected_loss = float(-torch.log(probabilities[torch.arange(10), torch.from_numpy(labels)]).mean())
    assert stats["loss"] == pytest.approx(expected_loss, rel=1e-5)
    assert stats["accuracy"] == pytest.approx(float((probabilities.argmax(-1).numpy() == labels).mean()))
    assert stats["mean_confidence"] == pytest.approx(float(probabilities.max(-1).values.mean()), rel=1e-5)
    assert trainer.updates == 0


def test_reset_optimizer_keeps_weights_and_clears_moments():
    rng = np.random.default_rng(2)
    trainer = DiscriminatorTrainer(build_discriminator("tiny", 2), DiscriminatorTrainConfig(learning_rate=1e-3))
    trainer.train_step(*two_class_grids(rng, 8))
    assert trainer.optimizer.state_dict()["state"]
    before = weights_of(trainer.module)
    trainer.reset_optimizer()
    assert_same_weights(before, weights_of(trainer.module))
    assert not trainer.optimizer.state_dict()["state"]
    assert trainer.optimizer.param_groups[0]["lr"] == 1e-3
    trainer.train_step(*two_class_grids(rng, 8))  # the fresh optimizer drives the same parameters
    changed = weights_of(trainer.module)
    assert any(not torch.equal(before[k], changed[k]) for k in before)


def test_best_snapshot_is_restored():
    rng = np.random.default_rng(3)
    trainer = DiscriminatorTrainer(build_discriminator("tiny", 2), DiscriminatorTrainConfig(learning_rate=1e-2))
    assert trainer.restore_best() is False  # nothing to restore yet
    assert trainer.snapshot_best(0.7) is True
    best = weights_of(trainer.module)
    for _ in range(3):
        trainer.train_step(*two_class_grids(rng, 16))
    assert trainer.snapshot_best(0.6) is False  # worse: the snapshot stays
    assert trainer.snapshot_best(0.7) is False  # a tie does not replace it
    assert trainer.best_accuracy == 0.7
    assert trainer.restore_best() is True
    assert_same_weights(best, weights_of(trainer.module))

    trainer.train_step(*two_class_grids(rng, 16))
    assert trainer.snapshot_best(0.8) is True
    better = weights_of(trainer.module)
    trainer.train_step(*two_class_grids(rng, 16))
    trainer.restore_best()
    assert_same_weights(better, weights_of(trainer.module))

    trainer.clear_best()
    assert trainer.best_accuracy is None and trainer.restore_best() is False


class Sample:
    """What the buffer sends (a SampleReply's grids and labels), drawn with replacement."""

    def __init__(self, grids, labels):
        self.grids, self.labels = grids, labels


def test_train_on_takes_one_step_per_batch_and_stops_when_told():
    rng = np.random.default_rng(6)
    trainer = DiscriminatorTrainer(build_discriminator("tiny", 2), DiscriminatorTrainConfig(batch_size=32))
    sample = Sample(*two_class_grids(rng, 100))
    seen = []
    assert trainer.train_on(sample, on_step=seen.append) == 4  # 32, 32, 32, 4
    assert trainer.updates == 4 and trainer.samples_seen == 100 and len(seen) == 4
    assert trainer.train_on(sample, on_step=lambda stats: False) == 1  # e.g. a non-finite loss
    assert trainer.updates == 5


def test_alternating_iteration_keeps_best_epoch():
    """The authors' iteration: fresh Adam, epochs of train // batch sampled batches, the held-out
    accuracy after each, and the weights of the best epoch at the end."""
    rng = np.random.default_rng(4)
    config = DiscriminatorTrainConfig(batch_size=32, epochs_per_iteration=3)
    trainer = DiscriminatorTrainer(build_discriminator("tiny", 2), config)
    trainer.train_step(*two_class_grids(rng, 8))
    assert trainer.optimizer.state_dict()["state"]
    grids, labels = two_class_grids(rng, 160)
    test_grids, test_labels = two_class_grids(rng, 40)
    iteration = DiscriminatorIteration(trainer, config, train_size=len(labels))
    assert iteration.steps_per_epoch == 5 and iteration.draws() == [(e, 1) for e in range(3) for _ in range(5)]
    draws, snapshots = [], []

    def draw(n, following):
        if not draws:  # the first draw: a fresh Adam on the previous weights
            assert not trainer.optimizer.state_dict()["state"] and trainer.updates == 1
        draws.append((n, following))
        index = rng.integers(0, len(labels), n)
        return Sample(grids[index], labels[index])

    def evaluate():
        snapshots.append(weights_of(trainer.module))
        return trainer.evaluate(test_grids, test_labels)["accuracy"]

    assert iteration.run(draw, evaluate) is True
    assert draws == [(32, 32)] * 14 + [(32, None)]
    assert trainer.updates == 1 + 3 * 5 and trainer.samples_seen == 8 + 3 * 160
    assert len(iteration.accuracies) == 3 and iteration.epoch == 2
    best_epoch = int(np.argmax(iteration.accuracies))  # the first of equals, as ties do not replace
    assert trainer.best_accuracy == iteration.accuracies[best_epoch]
    assert_same_weights(snapshots[best_epoch], weights_of(trainer.module))


def test_iteration_draws_several_batches_at_once_and_stops_without_restoring():
    rng = np.random.default_rng(7)
    config = DiscriminatorTrainConfig(batch_size=16, epochs_per_iteration=2)
    trainer = DiscriminatorTrainer(build_discriminator("tiny", 2), config)
    iteration = DiscriminatorIteration(trainer, config, train_size=16 * 7, grids_per_draw=16 * 3)
    assert iteration.draws() == [(0, 3), (0, 3), (0, 1), (1, 3), (1, 3), (1, 1)]
    assert DiscriminatorIteration(trainer, config, 16 * 7, grids_per_draw=10**6).draws() == [(0, 7), (1, 7)]
    assert DiscriminatorIteration(trainer, config, 5).steps_per_epoch == 1  # at least one step
    grids, labels = two_class_grids(rng, 64)
    calls = []

    def draw(n, following):
        calls.append(n)
        return Sample(grids[:n], labels[:n]) if len(calls) < 5 else None  # stopping during epoch 1

    snapshots = []

    def evaluate():
        snapshots.append(weights_of(trainer.module))
        return 0.5

    assert iteration.run(draw, evaluate) is False
    assert calls == [48, 48, 16, 48, 48] and trainer.updates == 7 + 3
    assert iteration.accuracies == [0.5] and iteration.epoch == 1
    assert trainer.best_accuracy == 0.5  # epoch 0 was kept, but the stopped run did not go back to it
    now = weights_of(trainer.module)
    assert any(not torch.equal(snapshots[0][k], now[k]) for k in now)
    # No held-out data: no snapshot, the iteration ends on its last epoch
    stopped = DiscriminatorIteration(trainer, config, 16)
    assert stopped.run(lambda n, f: Sample(grids[:n], labels[:n]), evaluate=lambda: None) is True
    assert stopped.accuracies == [] and trainer.best_accuracy is None


def test_state_dict_round_trip():
    rng = np.random.default_rng(5)
    config = DiscriminatorTrainConfig()
    trainer = DiscriminatorTrainer(build_discriminator("tiny", 2), config)
    trainer.train_step(*two_class_grids(rng, 8))
    trainer.snapshot_best(0.5)
    trainer.train_step(*two_class_grids(rng, 8))

    buffer = io.BytesIO()
    torch.save(trainer.state_dict(), buffer)
    buffer.seek(0)
    resumed = DiscriminatorTrainer(build_discriminator("tiny", 2), config)
    resumed.load_state_dict(torch.load(buffer, weights_only=True))
    assert (resumed.updates, resumed.samples_seen, resumed.best_accuracy) == (2, 16, 0.5)
    assert_same_weights(weights_of(trainer.module), weights_of(resumed.module))

    grids, labels = two_class_grids(rng, 8)
    trainer.train_step(grids, labels)
    resumed.train_step(grids, labels)  # same optimizer moments: the same step
    assert_same_weights(weights_of(trainer.module), weights_of(resumed.module))
    trainer.restore_best()
    resumed.restore_best()
    assert_same_weights(weights_of(trainer.module), weights_of(resumed.module))


def ring_grids(rng, n, quadrant):
    """Class 0: contacts 3-8 cells from the object's centre cell; class 1: 14-22 cells away (a
    task a quarter turn leaves as it is). Contacts lie only in `quadrant` (row sign, col sign)."""
    labels = rng.integers(0, 2, size=n)
    grids = np.full((n, 1, GRID_SIZE, GRID_SIZE), UNEXPLORED, dtype=np.uint8)
    for i, label in enumerate(labels):
        low, high = (3, 8) if label == 0 else (14, 22)
        radius = rng.uniform(low, high, size=10)
        angle = rng.uniform(0, np.pi / 2, size=10)
        rows = (OBJECT_CENTRE_CELL + quadrant[0] * radius * np.cos(angle)).astype(int)
        cols = (OBJECT_CENTRE_CELL + quadrant[1] * radius * np.sin(angle)).astype(int)
        grids[i, 0, rows, cols] = CONTACT
    return grids, labels


@pytest.mark.parametrize("turns", [False, True])
def test_quarter_turns_teach_what_the_other_quadrants_look_like(turns):
    """Trained on grids whose contacts all lie up and left of the centre, a net with weights of
    its own per cell knows nothing of the other quadrants; trained on quarter-turned grids it
    has seen them all, and recognises the opposite quadrant's grids."""
    rng = np.random.default_rng(0)
    grids, labels = ring_grids(rng, 1024, (-1, -1))
    opposite, opposite_labels = ring_grids(rng, 512, (1, 1))
    torch.manual_seed(0)
    trainer = DiscriminatorTrainer(build_discriminator("sparse", 2),
                                   DiscriminatorTrainConfig(quarter_turns=turns, learning_rate=3e-3))
    for _ in range(200):
        index = rng.integers(0, len(labels), 64)
        trainer.train_step(grids[index], labels[index])
    assert trainer.evaluate(grids, labels)["accuracy"] > 0.9
    accuracy = trainer.evaluate(opposite, opposite_labels)["accuracy"]
    if turns:
        assert accuracy > 0.9
    else:
        assert accuracy < 0.75


def test_mismatched_labels_are_rejected():
    trainer = DiscriminatorTrainer(build_discriminator("tiny", 2), DiscriminatorTrainConfig())
    grids, _ = two_class_grids(np.random.default_rng(6), 4)
    with pytest.raises(ValueError, match="labels"):
        trainer.train_step(grids, np.zeros(3, dtype=np.int64))
