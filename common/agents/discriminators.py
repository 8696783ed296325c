"""Discriminators: a grid without the finger's marker in, a distribution over the objects out.

Every discriminator follows the `Discriminator` protocol: ``num_classes`` and
``predict_proba(grids)``, where ``grids`` is an (B, 1, 60, 60) uint8 batch in the encoding of
`common.sim.grid` with the current-position marker already replaced by FREE (the discriminator's view),
and the answer is a (B, num_classes) float64 array whose rows sum to 1.

Two kinds exist, as in the paper:

* ``"cnn"``: `CNNDiscriminator`, a torch module from `common.nets.networks` (usually loaded from a
  checkpoint), whose softmax is the distribution;
* ``"icp"``: `common.agents.icp.ICPDiscriminator`, the paper's Edge-ICP / PPO-ICP matcher, which needs no
  training;
* ``"bayes"``: `common.agents.bayes.BayesDiscriminator`, the exact posterior over objects and poses under
  the simulator's own model: the limit no discriminator can beat on the same readings.

A discriminator that can also say where the object lies is a `PoseEstimator`: ICP (its best
alignment) and Bayes (the posterior over poses) are; the CNN is not. `tandem eval` asks it for the
pose of its prediction when a trial ends and reports the errors (`common.sim.pose`).

Each name is declared once in `common.registry`, with the function here that builds it
("common.agents.discriminators:build_icp"), and `make_discriminator` calls whichever a name picks.
The builders import ICP and Bayes only when asked for them.
"""

from __future__ import annotations

from typing import Any, Mapping, Protocol, runtime_checkable

import numpy as np
import torch

from common.agents.bayes import BayesDiscriminator
from common.registry import DISCRIMINATORS
from common.sim.grid import CURRENT, FREE, grid_batch_view


@runtime_checkable
class Discriminator(Protocol):
    """What every discriminator offers: the number of objects and a batched predict_proba."""

    num_classes: int

    def predict_proba(self, grids: np.ndarray) -> np.ndarray:
        """(B, 1, 60, 60) uint8 without the marker -> (B, num_classes) float, rows sum to 1."""
        ...


@runtime_checkable
class PoseEstimator(Protocol):
    """A discriminator that also estimates the pose of an object it judges.

    `judged` is what the discriminator judges in an evaluation: a followed env slot (an int) for
    one that follows readings (``follows_readings``), else one grid without the marker, (60, 60)
    or (1, 60, 60). The answer is the pose of object `label` (default: its own prediction) in the
    env's convention, a `common.sim.pose.PoseEstimate`, or None where it cannot tell (ICP with
    fewer contact cells than it aligns)."""

    def estimate_pose(self, judged: Any, label: int | None = None) -> Any:
        ...


def _object_set_identity(object_set: Any) -> tuple[str | None, str | None, int | None]:
    """(spec, fingerprint, num_classes) of an ObjectSet, a spec string, or None."""
    if object_set is None:
        return None, None, None
    if isinstance(object_set, str):
        return object_set, None, None
    spec = getattr(object_set, "spec", None)
    fingerprint = object_set.fingerprint() if hasattr(object_set, "fingerprint") else None
    num_classes = getattr(object_set, "num_classes", None)
    return spec, fingerprint, num_classes


class CNNDiscriminator:
    """A learned discriminator: softmax of a torch module's logits, batched, without gradients.

    The module takes a (B, 1, 60, 60) uint8 or float tensor and returns (B, N) logits (see
    `common.nets.networks.build_discriminator`). It is moved to `device` (``"auto"``: CUDA when there
    is one) and kept in eval mode; `set_weights` replaces its weights, for actors that receive new
    ones from a learner.
    """

    def __init__(self, module: torch.nn.Module, device: Any = None, batch_size: int = 1024,
                 num_classes: int | None = None):
        # The networks (common.nets), imported by the CNN alone: ICP and Bayes never need them.
        from common.nets.networks import resolve_device

        self.device = device if isinstance(device, torch.device) else resolve_device(device or "auto")
        self.module = module.to(self.device)
        self.module.eval()
        self.batch_size = int(batch_size)
        if num_classes is None:
            num_classes = getattr(module, "num_classes", None)
        if num_classes is None:  # ask the module once, on an empty grid
            with torch.no_grad():
                probe = torch.full((1, 1, 60, 60), 127, dtype=torch.uint8, device=self.device)
                num_classes = int(self._logits(probe).shape[-1])
        self.num_classes = int(num_classes)
        self.meta = None  # CheckpointMeta when loaded from a checkpoint
        # Probabilities are softmax(logits / temperature); a checkpoint's own temperature is used.
        self.temperature = 1.0

    # ------------------------------------------------------------------ weights
    def set_weights(self, state_dict: Mapping[str, Any]) -> None:
        """Load new weights (e.g. from the learner) into the wrapped module; stays in eval mode."""
        self.module.load_state_dict(state_dict)
        self.module.eval()

    def load_state_dict(self, state_dict: Mapping[str, Any]) -> None:
        self.set_weights(state_dict)

    def state_dict(self) -> dict[str, Any]:
        return self.module.state_dict()

    # ------------------------------------------------------------------ inference
    def _logits(self, batch: torch.Tensor) -> torch.Tensor:
        out = self.module(batch)
        if isinstance(out, (tuple, list)):
            out = out[0]
        return out

    def predict_proba(self, grids: np.ndarray) -> np.ndarray:
        batch = grid_batch_view(grids)
        if (batch == CURRENT).any():  # the discriminator never sees the marker
            batch = batch.copy()
            batch[batch == CURRENT] = FREE
        n = batch.shape[0]
        out = np.empty((n, self.num_classes), dtype=np.float64)
        if n == 0:
            return out
        from common.nets.networks import to_tensor  # see __init__

        was_training = self.module.training
        self.module.eval()
        try:
            with torch.no_grad():
                for start in range(0, n, self.batch_size):
                    chunk = to_tensor(np.ascontiguousarray(batch[start:start + self.batch_size]), self.device)
                    logits = self._logits(chunk).double() / self.temperature
                    out[start:start + len(chunk)] = torch.softmax(logits, dim=-1).cpu().numpy()
        finally:
            if was_training:
                self.module.train()
        return out

    def predict(self, grids: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(predictions (B,), confidences (B,), probabilities (B, N))."""
        probs = self.predict_proba(grids)
        return probs.argmax(axis=1), probs.max(axis=1), probs

    # ------------------------------------------------------------------ loading
    @classmethod
    def from_checkpoint(cls, path: str, object_set: Any = None, device: Any = "auto") -> "CNNDiscriminator":
        """Load a discriminator checkpoint; refuses one of another kind or for another object set."""
        from common.nets.checkpoint import load_checkpoint  # see __init__

        spec, fingerprint, num_classes = _object_set_identity(object_set)
        module, meta, _extra = load_checkpoint(
            path,
            kind="discriminator",
            object_set=spec,
            object_fingerprint=fingerprint,
            num_classes=num_classes,
            map_location="cpu",
        )
        disc = cls(module, device=device, num_classes=getattr(meta, "num_classes", None))
        disc.meta = meta
        disc.temperature = float(meta.temperature)
        return disc


def _loaded(object_set: Any) -> Any:
    """An ObjectSet, given one or its spec string."""
    if isinstance(object_set, str):
        from common.sim.objects import load_object_set

        return load_object_set(object_set)
    return object_set


def build_cnn(object_set: Any, *, checkpoint: str | None, device: Any, **_others: Any) -> CNNDiscriminator:
    if not checkpoint:
        raise ValueError(
            "discriminator 'cnn' needs a checkpoint: pass checkpoint=PATH to a discriminator "
            "checkpoint (written by the learner), or use discriminator 'icp', which needs none"
        )
    return CNNDiscriminator.from_checkpoint(checkpoint, object_set=object_set, device=device)


def build_icp(object_set: Any, *, world: Any, **_others: Any) -> Discriminator:
    from common.agents.icp import ICPDiscriminator

    return ICPDiscriminator(_loaded(object_set), world=world)


def build_bayes(object_set: Any, *, world: Any, options: Mapping[str, Any] | None, **_others: Any) -> Discriminator:
    return BayesDiscriminator(_loaded(object_set), world=world, **dict(options or {}))


def make_discriminator(name: str, object_set: Any, checkpoint: str | None = None, world: Any = None,
                       device: Any = "auto", options: Mapping[str, Any] | None = None) -> Discriminator:
    """Build a discriminator by name: ``"cnn"`` (from `checkpoint`, required), ``"icp"`` or ``"bayes"``.

    `object_set` is an ObjectSet or its spec string (``"reference"``, ``"generated:SEED:N"``).
    `options` go to the ``"bayes"`` constructor (yaws, shifts, mismatch; see `common.config.BayesConfig`);
    `world` gives it the sensor noise and pose prior it must assume. Each builder (`build_cnn`, ...;
    common/registry.py names them) takes the object set and, as keywords, those of checkpoint,
    world, device and options it needs.
    """
    build = DISCRIMINATORS.builder(str(name).strip().lower())
    return build(object_set, checkpoint=checkpoint, world=world, device=device, options=options)
