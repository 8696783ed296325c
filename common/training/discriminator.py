"""Supervised training of the discriminator on labelled grids, without transport.

The discriminator learns object identity from partial occupancy grids with cross-entropy and
Adam. Grids are (B, 1, 60, 60) uint8 in the grid encoding; the buffer stores them with the
finger's marker already replaced by FREE (`common.sim.grid.strip_marker`), and the networks of
`common.nets.networks` strip it themselves too. The trainer passes grids to the module unchanged.

Two schedules use it. The asynchronous learner just calls `train_step` on sampled batches. The
authors' alternating iteration (``../shared/reference/README.md``) is::

    trainer.reset_optimizer()          # a fresh Adam, the previous weights
    trainer.clear_best()
    train, test = train_test_split(len(labels), config.test_fraction, rng)
    for epoch in range(config.epochs_per_iteration):
        trainer.train_epoch(grids[train], labels[train], rng=rng)
        trainer.snapshot_best(trainer.evaluate(grids[test], labels[test])["accuracy"])
    trainer.restore_best()             # keep the epoch with the best held-out accuracy
"""

from __future__ import annotations

import copy
from collections.abc import Mapping

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F

from common.config import DiscriminatorTrainConfig
from common.sim.grid import quarter_turns
from common.nets.networks import to_tensor


def train_test_split(
    num_samples: int, test_fraction: float, rng: np.random.Generator | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """Shuffled (train indices, test indices); the test share is round(test_fraction * n)."""
    rng = rng if rng is not None else np.random.default_rng()
    order = rng.permutation(num_samples)
    num_test = int(round(test_fraction * num_samples))
    return order[num_test:], order[:num_test]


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

    def train_epoch(
        self, grids, labels, batch_size: int | None = None, rng: np.random.Generator | None = None
    ) -> dict[str, float]:
        """One shuffled pass in batches of `batch_size` (config's by default); mean loss/accuracy.

        The last batch may be smaller. Each batch is copied from `grids` as it is needed, so
        `grids` may be a large array or a memory map.
        """
        batch_size = batch_size or self.config.batch_size
        rng = rng if rng is not None else np.random.default_rng()
        num_samples = len(labels)
        order = rng.permutation(num_samples)
        loss_sum = correct_sum = 0.0
        for start in range(0, num_samples, batch_size):
            index = np.sort(order[start : start + batch_size])
            stats = self.train_step(grids[index], np.asarray(labels)[index])
            loss_sum += stats["loss"] * len(index)
            correct_sum += stats["accuracy"] * len(index)
        total = max(num_samples, 1)
        return {"loss": loss_sum / total, "accuracy": correct_sum / total}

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
