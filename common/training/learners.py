"""The two learners' state, independent of how data reaches them.

Each learner owns its network, its trainer (`DiscriminatorTrainer` / `PPOLearner`), a weight
version that only ever increases, and checkpoint/resume. The learner services feed them with
batches fetched over Zenoh; the in-process runner feeds them from local stores. Neither copies
the algorithm.

Versions: 0 is the freshly initialised network, which is never published; every publication
is a new, larger version, and a resumed learner continues from the version in its checkpoint.

Finite weights only: `nonfinite()` names the tensors holding NaN or infinity, `save()` refuses to
write a checkpoint of such weights (`NonFiniteWeights`), and `restore(data)` puts back the last
good weights (the bytes last published) with a fresh optimiser state, whose moments a NaN
gradient poisons as well. The services check after every update, before they publish.

Generations: `save()` keeps the `KEEP_CHECKPOINTS` newest checkpoints (``explorer.pt``,
``explorer.1.pt``, ``explorer.2.pt``). `resume()` loads the newest readable one: a generation that
is no readable checkpoint (truncated, corrupt) is renamed ``<name>.unreadable-<time>-<pid>`` (as
the buffer's files are, `common.files.keep_aside`) and the next older one is tried, with one error
line naming both, so that a damaged file never stops a restarted learner. A readable checkpoint
of another kind or object set still stops it (`CheckpointError`): that file is somebody's.
"""

from __future__ import annotations

import logging
import time
from abc import ABC, abstractmethod
from pathlib import Path

import numpy as np

from common.files import keep_aside
from common.nets.checkpoint import (CheckpointMeta, UnreadableCheckpoint, checkpoint_generations, load_checkpoint,
                                    load_state_dict_bytes, save_checkpoint)
from common.config.modes import all_in_one, teacher_weight
from common.config.schema import TandemConfig
from common.training.discriminator import DiscriminatorTrainer
from common.training.geometric_prior import build_started_discriminator
from common.nets.networks import build_explorer, resolve_device
from common.training.ppo import PPOLearner
from common.transport.messages import Segment

log = logging.getLogger("tandem.learner")

KEEP_CHECKPOINTS = 3  # the newest checkpoint and the two before it (a minute apart by default)


class NonFiniteWeights(ValueError):
    """A learner's weights (or a loss) hold NaN or infinity: never published, never checkpointed."""


def nonfinite_stats(stats: dict) -> list[str]:
    """Names of an update's losses (``*loss``, entropy, approx_kl) that are NaN or infinite.
    Diagnostics such as explained_variance are NaN by definition on constant returns: not checked."""
    return sorted(k for k, v in stats.items() if (k.endswith("loss") or k in ("entropy", "approx_kl"))
                  and isinstance(v, float) and not np.isfinite(v))


class _Versioned(ABC):
    kind: str
    module: object
    version: int
    path: Path
    resumed_from: Path | None = None  # the generation `resume()` loaded
    kept_aside: tuple[str, ...] = ()  # where `resume()` moved unreadable generations

    def _meta(self, steps: int, extra: dict) -> CheckpointMeta:
        return CheckpointMeta(
            kind=self.kind, arch=self.arch, object_set=self.object_set.spec,
            object_fingerprint=self.object_set.fingerprint(), num_classes=self.num_classes,
            version=self.version, steps=steps, extra=extra, predictions=getattr(self.module, "predictions", 0),
        )

    def weights(self) -> dict:
        return {k: v.detach().cpu() for k, v in self.module.state_dict().items()}

    def bump_version(self) -> int:
        self.version += 1
        return self.version

    def nonfinite(self) -> list[str]:
        """Names of the parameters and buffers that hold NaN or infinity (empty when all finite)."""
        import torch

        bad = []
        for name, tensor in self.module.state_dict().items():
            if torch.is_tensor(tensor) and tensor.is_floating_point() and not bool(torch.isfinite(tensor).all()):
                bad.append(name)
        return bad

    def restore(self, data: bytes) -> None:
        """Load the weights in `data` (checkpoint.state_dict_to_bytes) and forget the optimiser's
        moments, which the step that broke the weights has poisoned too."""
        load_state_dict_bytes(self.module, data)
        self._algorithm().optimizer.state.clear()

    # What differs between the two learners' checkpoints: the trainer whose state rides along
    # (optimiser, counters), the key it is stored under, what counts as "steps", extra metadata.
    state_key: str

    @abstractmethod
    def _algorithm(self):
        """The trainer whose state_dict rides along in the checkpoint."""

    @abstractmethod
    def _steps(self) -> int:
        """What the checkpoint's `steps` counts (samples seen, env steps consumed)."""

    def _extra(self) -> dict:
        return {}

    @property
    def trained_steps(self) -> int:
        """What the checkpoint's `steps` counts: samples trained on, env steps consumed."""
        return self._steps()

    def save(self, path: str | Path | None = None) -> Path:
        bad = self.nonfinite()
        if bad:  # the checkpoint on disk stays the last good one
            raise NonFiniteWeights(f"{self.kind} v{self.version} has non-finite weights in {', '.join(bad[:5])}: "
                                   f"checkpoint not written")
        extra = {**self._extra(), "saved_at": time.time()}
        return save_checkpoint(
            path or self.path, self.module, self._meta(self._steps(), extra),
            extra_state={self.state_key: _plain(self._algorithm().state_dict())}, keep=KEEP_CHECKPOINTS,
        )

    def resume(self, path: str | Path | None = None) -> bool:
        """Load the newest readable generation of the checkpoint if there is one (refusing another
        kind, arch or object set); returns whether it did. Unreadable generations are set aside
        (see the module doc). The version continues from the loaded checkpoint's."""
        set_aside: list[str] = []
        kept: list[str] = []
        for candidate in checkpoint_generations(path or self.path, KEEP_CHECKPOINTS):
            if not candidate.is_file():
                continue
            try:
                self._load(candidate)
            except UnreadableCheckpoint as error:
                kept.append(str(keep_aside(candidate, "unreadable")))
                self.kept_aside = tuple(kept)
                set_aside.append(f"{error}; kept as {Path(kept[-1]).name}")
                continue
            if set_aside:
                log.error("%s: resumed from the older %s (v%d) because %s", self.kind, candidate, self.version,
                          "; and ".join(set_aside))
            self.resumed_from = candidate
            return True
        if set_aside:
            log.error("%s: no readable checkpoint left, starting afresh because %s", self.kind, "; and ".join(set_aside))
        return False

    def _load(self, path: Path) -> None:
        module, meta, extras = load_checkpoint(
            path, kind=self.kind, arch=self.arch, object_set=self.object_set.spec,
            object_fingerprint=self.object_set.fingerprint(), num_classes=self.num_classes,
            map_location=self.device, predictions=getattr(self.module, "predictions", None),
        )
        self.module.load_state_dict(module.state_dict())
        state = (extras.get("extra_state") or {}).get(self.state_key)
        if state:
            self._algorithm().load_state_dict(state)
        self.version = meta.version


class DiscriminatorLearner(_Versioned):
    kind = "discriminator"

    def __init__(self, config: TandemConfig, object_set, checkpoint_dir: str | Path | None = None, device=None):
        self.config = config
        self.object_set = object_set
        self.num_classes = object_set.num_classes
        self.arch = config.network.discriminator_arch
        self.device = resolve_device(device or config.network.device)
        # A checkpoint, when one resumes, overwrites what it starts from (discriminator.start).
        self.module = build_started_discriminator(config, object_set).to(self.device)
        self.trainer = DiscriminatorTrainer(self.module, config.discriminator, self.device)
        self.version = 0
        self.last_eval: dict = {}
        directory = Path(checkpoint_dir or config.learner.checkpoint_dir)
        self.path = directory / "discriminator.pt"

    def train_step(self, grids: np.ndarray, labels: np.ndarray) -> dict:
        return self.trainer.train_step(grids, labels)

    def train_on(self, sample, on_step=None) -> int:
        """Train on a buffer sample (`SampleReply`) as it is: `DiscriminatorTrainer.train_on`."""
        return self.trainer.train_on(sample, on_step)

    def evaluate(self, sample) -> dict:
        """Loss, accuracy and confidence on a held-out sample (`SampleReply`), kept in `last_eval`."""
        self.last_eval = self.trainer.evaluate(sample.grids, sample.labels)
        return self.last_eval

    state_key = "trainer"

    def _algorithm(self):
        return self.trainer

    def _steps(self) -> int:
        return self.trainer.samples_seen

    def _extra(self) -> dict:
        return {"last_eval": {k: float(v) for k, v in self.last_eval.items()}}


class ExplorerLearner(_Versioned):
    kind = "explorer"

    def __init__(self, config: TandemConfig, object_set, checkpoint_dir: str | Path | None = None, device=None):
        self.config = config
        self.object_set = object_set
        self.num_classes = object_set.num_classes
        self.arch = config.network.explorer_arch
        self.device = resolve_device(device or config.network.device)
        # An all-in-one explorer (episode.discriminator) also names the object: one action each.
        self.module = build_explorer(self.arch, self.num_classes if all_in_one(config) else 0).to(self.device)
        self.ppo = PPOLearner(self.module, config.ppo, self.device)
        self.version = 0
        directory = Path(checkpoint_dir or config.learner.checkpoint_dir)
        self.path = directory / "explorer.pt"

    def update(self, segments: list[Segment], env_steps_total: int | None = None, should_stop=None) -> dict:
        """One PPO update on the union of segments; bumps the version (the weights changed).
        `should_stop` may cut it short between minibatches (see PPOLearner.update). While the
        version is below ppo.teacher_updates the update also imitates the teacher (kickstarting)."""
        steps = sum(s.num_samples for s in segments)
        self.ppo.set_progress(env_steps_total if env_steps_total is not None else self.ppo.env_steps + steps)
        stats = self.ppo.update(segments, should_stop=should_stop,
                                teacher_weight=teacher_weight(self.config.ppo, self.version))
        self.bump_version()
        return stats

    state_key = "ppo"

    def _algorithm(self):
        return self.ppo

    def _steps(self) -> int:
        return self.ppo.env_steps


def _plain(state):
    """Trainer state dicts hold tensors, numbers and nested dicts/lists: all checkpoint-safe, but
    tuples and numpy scalars are not accepted by weights_only loading, so normalise them."""
    import torch

    if isinstance(state, dict):
        return {str(k) if not isinstance(k, int) else k: _plain(v) for k, v in state.items()}
    if isinstance(state, (list, tuple)):
        return [_plain(v) for v in state]
    if isinstance(state, np.generic):
        return state.item()
    if isinstance(state, np.ndarray):
        return torch.from_numpy(state.copy())
    return state
