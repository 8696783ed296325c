"""Supervised training of the discriminator on labelled grids, without transport.

The discriminator learns object identity from partial occupancy grids with cross-entropy and
Adam. Grids are (B, 1, 60, 60) uint8 in the grid encoding; the buffer stores them with the
finger's marker already replaced by FREE (the actor does it as it queues them, at the finger's
cell: `common.training.actor_core`, ``_queue_grids``), and the networks of
`common.nets.networks` strip it themselves too. The trainer passes grids to the module unchanged.

Batches arrive as the buffer's `common.transport.messages.SampleReply` (from `GridStore.sample` in
process, over Zenoh in the service), and `DiscriminatorTrainer.train_on` trains on one as it is.
Two schedules use it. The asynchronous learner trains on batches as the buffer grants them. The
authors' alternating iteration (``../shared/reference/README.md``; paper Alg. 1) is
`DiscriminatorIteration`, the one definition of an epoch that the in-process runner and the
learner service both run::

    iteration = DiscriminatorIteration(trainer, config, train_size=store.split_size("train"))
    iteration.run(draw=lambda n, following: store.sample(n, rng, "train"),
                  evaluate=lambda: trainer.evaluate(holdout.grids, holdout.labels)["accuracy"])

that is: a fresh Adam on the previous weights; `epochs_per_iteration` epochs, each of
(train-split size // batch size) batches drawn from the train split; the held-out accuracy after
every epoch; and at the end the weights of the best epoch.
"""

from __future__ import annotations

import copy
from collections.abc import Callable, Mapping

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F

from common.config.schema import DiscriminatorTrainConfig
from common.sim.grid import quarter_turns
from common.nets.networks import to_tensor


def _module_device(module: nn.Module) -> torch.device:
    for parameter in module.parameters():
        return parameter.device
    return torch.device("cpu")


def _turned_randomly(grids: torch.Tensor) -> torch.Tensor:
    """Each grid turned by a random multiple of 90 degrees about the object's centre: an exact
    symmetry of the task (`common.sim.grid.quarter_turns`), worth four times the data."""
    turns = torch.randint(4, (grids.shape[0],))
    out = grids.clone()
    for k in (1, 2, 3):
        chosen = (turns == k).nonzero().flatten().to(grids.device)
        if len(chosen):
            out[chosen] = quarter_turns(grids[chosen], k)
    return out


class DiscriminatorTrainer:
    """Adam + cross-entropy on a discriminator (``forward(grids) -> logits (B, N)``).

    Counts `updates` (gradient steps) and `samples_seen` (grids trained on). Keeps, on request,
    a copy of the weights of the best held-out accuracy seen since `clear_best`. When `device` is
    None it trains where the module's parameters are.
    """

    def __init__(
        self,
        module: nn.Module,
        config: DiscriminatorTrainConfig,
        device: torch.device | str | None = None,
    ):
        self.config = config
        self.device = torch.device(device) if device is not None else _module_device(module)
        self.module = module.to(self.device)
        self.optimizer = self._new_optimizer()
        self.updates = 0
        self.samples_seen = 0
        self.best_accuracy: float | None = None
        self._best_weights: dict[str, torch.Tensor] | None = None

    def _new_optimizer(self) -> torch.optim.Optimizer:
        return torch.optim.Adam(self.module.parameters(), lr=self.config.learning_rate)

    def _tensors(self, grids, labels) -> tuple[torch.Tensor, torch.Tensor]:
        if isinstance(grids, torch.Tensor):
            grids = grids.to(self.device)
        else:
            grids = to_tensor(grids, self.device)
        labels = torch.as_tensor(np.asarray(labels) if not isinstance(labels, torch.Tensor) else labels)
        labels = labels.to(self.device, dtype=torch.long).reshape(-1)
        if grids.shape[0] != labels.shape[0]:
            raise ValueError(f"{grids.shape[0]} grids but {labels.shape[0]} labels")
        return grids, labels

    # -- training -------------------------------------------------------------------------------

    def train_step(self, grids_uint8, labels) -> dict[str, float]:
        """One Adam step on a batch; returns its loss and accuracy (measured before the step)."""
        grids, labels = self._tensors(grids_uint8, labels)
        if self.config.quarter_turns:
            grids = _turned_randomly(grids)
        self.module.train()
        logits = self.module(grids)
        loss = F.cross_entropy(logits, labels)
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        self.optimizer.step()
        self.updates += 1
        self.samples_seen += int(labels.shape[0])
        accuracy = (logits.detach().argmax(dim=-1) == labels).float().mean()
        return {"loss": float(loss.detach()), "accuracy": float(accuracy)}

    def train_on(self, sample, on_step: Callable[[dict[str, float]], bool | None] | None = None) -> int:
        """One `train_step` per `config.batch_size` grids of `sample` (a `SampleReply`, or anything
        with grids and labels), in order; the last step may be smaller. `on_step(stats)` runs after
        each step and ends the batch early by returning False (a non-finite loss, a stop request).
        Returns the steps taken."""
        grids, labels, size = sample.grids, sample.labels, self.config.batch_size
        steps = 0
        for start in range(0, len(labels), size):
            stats = self.train_step(grids[start:start + size], labels[start:start + size])
            steps += 1
            if on_step is not None and on_step(stats) is False:
                break
        return steps

    @torch.no_grad()
    def evaluate(self, grids, labels, batch_size: int = 1024) -> dict[str, float]:
        """Mean loss, accuracy and confidence (largest class probability) in eval mode."""
        num_samples = len(labels)
        if num_samples == 0:
            return {"loss": float("nan"), "accuracy": float("nan"), "mean_confidence": float("nan")}
        labels = np.asarray(labels) if not isinstance(labels, torch.Tensor) else labels
        was_training = self.module.training
        self.module.eval()
        loss_sum = correct_sum = confidence_sum = 0.0
        for start in range(0, num_samples, batch_size):
            batch, batch_labels = self._tensors(
                grids[start : start + batch_size], labels[start : start + batch_size]
            )
            logits = self.module(batch).float()
            loss_sum += float(F.cross_entropy(logits, batch_labels, reduction="sum"))
            probabilities = torch.softmax(logits, dim=-1)
            confidence, predicted = probabilities.max(dim=-1)
            correct_sum += float((predicted == batch_labels).sum())
            confidence_sum += float(confidence.sum())
        self.module.train(was_training)
        return {
            "loss": loss_sum / num_samples,
            "accuracy": correct_sum / num_samples,
            "mean_confidence": confidence_sum / num_samples,
        }

    def reset_optimizer(self) -> None:
        """A fresh Adam (the authors' alternating iteration): moments cleared, weights kept."""
        self.optimizer = self._new_optimizer()

    # -- best-epoch snapshot --------------------------------------------------------------------

    def snapshot_best(self, accuracy: float) -> bool:
        """Copy the current weights if `accuracy` beats the best since `clear_best`; True if so."""
        accuracy = float(accuracy)
        if np.isnan(accuracy):
            return False
        if self.best_accuracy is not None and accuracy <= self.best_accuracy:
            return False
        self.best_accuracy = accuracy
        self._best_weights = {
            name: tensor.detach().to("cpu", copy=True) for name, tensor in self.module.state_dict().items()
        }
        return True

    def restore_best(self) -> bool:
        """Load the best snapshot's weights, if there is one; True if weights were loaded.

        The optimizer is left as it is; the next iteration starts with `reset_optimizer` anyway.
        """
        if self._best_weights is None:
            return False
        self.module.load_state_dict(self._best_weights)
        return True

    def clear_best(self) -> None:
        """Forget the snapshot, e.g. at the start of an alternating iteration with a new test set."""
        self.best_accuracy = None
        self._best_weights = None

    # -- checkpoints ----------------------------------------------------------------------------

    def state_dict(self) -> dict:
        return {
            "module": self.module.state_dict(),
            "optimizer": self.optimizer.state_dict(),
            "updates": self.updates,
            "samples_seen": self.samples_seen,
            "best_accuracy": self.best_accuracy,
            "best_module": copy.copy(self._best_weights),
        }

    def load_state_dict(self, state: Mapping) -> None:
        self.module.load_state_dict(state["module"])
        self.optimizer.load_state_dict(state["optimizer"])
        self.updates = int(state["updates"])
        self.samples_seen = int(state["samples_seen"])
        self.best_accuracy = state.get("best_accuracy")
        best = state.get("best_module")
        self._best_weights = dict(best) if best is not None else None


class DiscriminatorIteration:
    """The authors' alternating iteration (paper Alg. 1): the one place that says what an epoch is.

    `run` resets the optimizer (a fresh Adam on the previous weights) and forgets the best
    snapshot; trains `epochs_per_iteration` epochs of `steps_per_epoch` = max(1, train_size //
    batch_size) batches, sampled with replacement from the train split, `batches_per_draw` of
    them per draw; measures held-out accuracy after every epoch, keeping a copy of the weights of
    the best (`DiscriminatorTrainer.snapshot_best`); and ends on those weights.

    `train_size` is the train split's size when the iteration starts. `grids_per_draw` caps what
    one draw asks for (the service's message size, ``learner.fetch_grids``); by default a draw is
    one batch. `epoch` (None before the first) and `accuracies` (one per finished epoch) say where
    it is, for metrics.
    """

    def __init__(self, trainer: DiscriminatorTrainer, config: DiscriminatorTrainConfig, train_size: int,
                 grids_per_draw: int | None = None) -> None:
        self.trainer = trainer
        self.batch_size = int(config.batch_size)
        self.epochs = int(config.epochs_per_iteration)
        self.steps_per_epoch = max(1, int(train_size) // self.batch_size)
        per_draw = 1 if grids_per_draw is None else int(grids_per_draw) // self.batch_size
        self.batches_per_draw = max(1, min(self.steps_per_epoch, per_draw))
        self.epoch: int | None = None
        self.accuracies: list[float] = []

    def draws(self) -> list[tuple[int, int]]:
        """(epoch, batches) of every draw in order: each epoch's steps, `batches_per_draw` at a time."""
        full, rest = divmod(self.steps_per_epoch, self.batches_per_draw)
        one_epoch = [self.batches_per_draw] * full + ([rest] if rest else [])
        return [(epoch, batches) for epoch in range(self.epochs) for batches in one_epoch]

    def run(
        self,
        draw: Callable[[int, int | None], object | None],
        evaluate: Callable[[], float | None],
        train: Callable[[object], object] | None = None,
        should_stop: Callable[[], bool] = lambda: False,
    ) -> bool:
        """Run the iteration; True when it finished (on the best epoch's weights).

        `draw(grids, following)` returns a sample of `grids` grids of the train split (a
        `SampleReply`), or None when the caller is stopping; `following` is the size of the next
        draw (None after the last), for a caller that fetches ahead. `train(sample)` trains on it
        (`trainer.train_on` by default). `evaluate()` returns the held-out accuracy, or None when
        there is no held-out data (no snapshot then: the iteration ends on its last epoch's
        weights). When stopped (`draw` gives None or `should_stop()` turns true between draws)
        it returns False at once, leaving the weights as they are and the best not restored.
        """
        trainer = self.trainer
        trainer.reset_optimizer()
        trainer.clear_best()
        self.epoch, self.accuracies = None, []
        train = train or trainer.train_on
        plan = self.draws()
        for index, (epoch, batches) in enumerate(plan):
            self.epoch = epoch
            following = plan[index + 1][1] * self.batch_size if index + 1 < len(plan) else None
            sample = None if should_stop() else draw(batches * self.batch_size, following)
            if sample is None:
                return False
            train(sample)
            if index + 1 == len(plan) or plan[index + 1][0] != epoch:  # the epoch ends
                accuracy = evaluate()
                if accuracy is not None:
                    trainer.snapshot_best(accuracy)
                    self.accuracies.append(float(accuracy))
        trainer.restore_best()
        return True
