"""The part of the episode loop that the actor and the evaluation share: judge, end.

Both loops run K episodes side by side on a `FingerVecEnv` (the actor's `ActorCore.step` in
`common.training.actor_core`, the evaluation's `_run_chunk` in `common.evaluation.trials`), and
both follow the authors' loop: the discriminator judges each env's grid before the move, the
explorer picks the move, the env makes it, and the episode ends after that move when the
confidence exceeded the threshold or the env truncated it at the action limit.

`EpisodeJudge` holds what that loop keeps between steps: each env's last judgement (its most
probable object and that object's probability) and whether the view it judged is out of date.
The discriminator's view (the grid without the marker) changes only when a pixel does, so only
the envs whose view changed are judged again; the others reuse their last judgement, which is
exact. Each caller keeps what is its own around this: which judge runs (a torch or incremental
discriminator, ICP, the Bayes posterior told every reading), what it records, how it picks moves.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

# A judge of some envs: given their slots, the most probable object of each and its probability.
Judge = Callable[[np.ndarray], tuple[np.ndarray, np.ndarray]]


class EpisodeJudge:
    def __init__(self, num_envs: int, num_classes: int, threshold: float):
        self.threshold = threshold
        self.prediction = np.zeros(num_envs, dtype=np.int64)
        self.confidence = np.full(num_envs, 1.0 / num_classes)
        self.stale = np.ones(num_envs, dtype=bool)  # the last judgement is of another view

    def restart(self, slots=slice(None)) -> None:
        """Forget the judgements of `slots` (all by default): a new episode, or new weights."""
        self.stale[slots] = True

    def judge(self, judge: Judge, slots: np.ndarray | None = None) -> np.ndarray:
        """Judge again those of `slots` (all envs when None) whose view changed since their last
        judgement, with `judge`; returns the slots judged."""
        stale = self.stale.nonzero()[0] if slots is None else slots[self.stale[slots]]
        if len(stale):
            prediction, confidence = judge(stale)
            self.prediction[stale] = prediction
            self.confidence[stale] = confidence
            self.stale[stale] = False
        return stale

    def moved(self, view_changed: np.ndarray, slots: np.ndarray | None = None) -> None:
        """After the env's step: the envs whose view changed (`FingerVecEnv.view_changed`, of
        `slots` or of all envs) need judging again."""
        if slots is None:
            self.stale |= view_changed
        else:
            self.stale[slots] |= view_changed[slots]

    def confident(self, confidence: np.ndarray) -> np.ndarray:
        """The end rule's first half: the confidence exceeds the threshold (strictly)."""
        return confidence > self.threshold

    @staticmethod
    def ended(confident: np.ndarray, truncated: np.ndarray) -> np.ndarray:
        """The end rule: an episode ends after its move when it was confident or truncated."""
        return confident | truncated
