"""The explorer's reinforcement learning: the paper's sparse reward, GAE and clipped PPO.

No transport here, only its record: actors use `PolicyActor` to pick moves for a batch of
grids and hand the steps they took to a learner as `common.transport.messages.Segment`s, the one
record of a segment from the actor's loop to the update (over Zenoh or in process);
`PPOLearner.update` turns one or more segments into one PPO update. The in-process runner and
the distributed services call the same classes. The update follows the usual clipped-PPO recipe (as in CleanRL's ppo.py): GAE
advantages, then `update_epochs` passes of `num_minibatches` minibatches with a clipped ratio
loss, an optionally clipped value loss, an entropy bonus and gradient-norm clipping.

Time-major conventions of a Segment, for T steps of E environments:

- ``obs[t]`` is the grid the explorer saw when it chose ``actions[t]``; ``logprobs[t]`` and
  ``values[t]`` are the acting policy's log-probability of that action and its value estimate.
- ``rewards[t]`` is the reward for action t.
- ``dones[t]`` is True when the episode ended AT step t, i.e. after action t (the discriminator
  became confident, or the episode hit its action limit). ``obs[t + 1]`` is then the first grid
  of a new episode, and nothing is bootstrapped across the boundary.
- ``bootstrap_values`` is the value estimate of the grid after the last step, ``obs[T]``, and
  ``bootstrap_dones`` says whether that grid starts a new episode. With consistent data
  ``bootstrap_dones == dones[T - 1]``; the two are OR-ed, so either one stops the bootstrap.
- ``teacher_actions[t]`` is the kickstarting teacher's move in ``obs[t]`` (``ppo.teacher``), or
  ``NO_TEACHER``; None when no teacher was asked.

A truncated episode (action limit) is treated like a terminated one: its last step is not
bootstrapped, as in CleanRL.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence

import numpy as np
import torch
import torch.nn as nn
from torch.distributions import Categorical

from common.config.schema import PPOConfig
from common.nets.networks import to_tensor
from common.transport.messages import NO_TEACHER, Segment

# The annealed learning rate never falls below this fraction of the initial one, so that a run
# that goes past total_steps (or a resumed one) keeps learning a little instead of freezing.
MIN_LR_FRACTION = 0.01


# --- the paper's reward -----------------------------------------------------------------------------


def confidence_reward(confident: np.ndarray, correct: np.ndarray | None = None) -> np.ndarray:
    """The explorer's sparse reward for one step of each env: 1 where the episode ended
    confidently, else 0 (float32); the actor pays it (`common.training.actor_core`).

    `confident` is where the discriminator's largest class probability, on the grid before the
    move, exceeded ``episode.confidence_threshold`` (for an all-in-one explorer: where its action
    named an object). With `correct` (``ppo.reward = "correct"``, and every all-in-one guess) the
    reward is paid only where the prediction is also right; without it, the paper's reward, blind
    to correctness. Because the episode ends at the first confident step, it is paid once.
    """
    rewarded = np.asarray(confident, dtype=bool)
    if correct is not None:
        rewarded = rewarded & np.asarray(correct, dtype=bool)
    return rewarded.astype(np.float32)


# --- advantages -----------------------------------------------------------------------------------


def compute_gae(
    rewards: np.ndarray,
    values: np.ndarray,
    dones: np.ndarray,
    bootstrap_values: np.ndarray,
    gamma: float,
    gae_lambda: float,
    bootstrap_dones: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Generalised advantage estimates and returns, (T, E) float32 each, vectorised over E.

    With ``nonterminal[t] = 1 - dones[t]`` (the episode did not end after action t) and
    ``next_value[t] = values[t + 1]`` for t < T-1, ``bootstrap_values`` for t = T-1:

        delta[t] = rewards[t] + gamma * next_value[t] * nonterminal[t] - values[t]
        adv[t]   = delta[t] + gamma * gae_lambda * nonterminal[t] * adv[t + 1]     (adv[T] = 0)
        returns  = adv + values

    So a done at step t keeps reward t but cuts both the bootstrap from ``values[t + 1]`` (a
    different episode) and the propagation of later advantages. For the last step the mask is
    ``1 - (dones[T-1] | bootstrap_dones)`` when `bootstrap_dones` is given.
    """
    rewards = np.asarray(rewards, dtype=np.float64)
    values = np.asarray(values, dtype=np.float64)
    dones = np.asarray(dones, dtype=bool)
    if rewards.shape != values.shape or rewards.shape != dones.shape or rewards.ndim != 2:
        raise ValueError(
            f"rewards, values and dones must all be (T, E); got {rewards.shape}, {values.shape}, {dones.shape}"
        )
    num_steps = rewards.shape[0]
    nonterminal = 1.0 - dones.astype(np.float64)
    if bootstrap_dones is not None:
        nonterminal[-1] *= 1.0 - np.asarray(bootstrap_dones, dtype=np.float64)
    next_values = np.empty_like(values)
    next_values[:-1] = values[1:]
    next_values[-1] = np.asarray(bootstrap_values, dtype=np.float64)

    deltas = rewards + gamma * next_values * nonterminal - values
    advantages = np.zeros_like(values)
    running = np.zeros(values.shape[1])
    for t in reversed(range(num_steps)):
        running = deltas[t] + gamma * gae_lambda * nonterminal[t] * running
        advantages[t] = running
    returns = advantages + values
    return advantages.astype(np.float32), returns.astype(np.float32)


def explained_variance(predictions: np.ndarray, targets: np.ndarray) -> float:
    """1 - Var(targets - predictions) / Var(targets); NaN when the targets do not vary."""
    variance = float(np.var(targets))
    if variance == 0.0:
        return float("nan")
    return float(1.0 - np.var(targets - predictions) / variance)


# --- the policy ---------------------------------------------------------------------------------


def _policy_outputs(module: nn.Module, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """(logits (B, A), value (B,)) from an explorer module; a (B, 1) value is flattened."""
    logits, value = module(obs)
    return logits, value.reshape(-1)


def _policy_inputs(module: nn.Module, obs: torch.Tensor) -> tuple[torch.Tensor, ...]:
    """The explorer's parameter-free inputs (`Explorer.inputs`), or the grids themselves for a
    module without that split."""
    return module.inputs(obs) if hasattr(module, "inputs") else (obs,)


def _policy_outputs_from(module: nn.Module, inputs: tuple[torch.Tensor, ...]) -> tuple[torch.Tensor, torch.Tensor]:
    if hasattr(module, "from_inputs"):
        logits, value = module.from_inputs(inputs)
    else:
        logits, value = module(inputs[0])
    return logits, value.reshape(-1)


def _as_tensor(grids, device: torch.device) -> torch.Tensor:
    """A uint8 grid batch (numpy or torch) as a tensor on `device`; the network normalises it."""
    if isinstance(grids, torch.Tensor):
        return grids.to(device)
    return to_tensor(grids, device)


def _module_device(module: nn.Module) -> torch.device:
    for parameter in module.parameters():
        return parameter.device
    return torch.device("cpu")


class PolicyActor:
    """Batched action selection for actors: sample a move for each grid, without gradients.

    `module` is an explorer (``forward(grids) -> (logits (B, 4), value (B,))``). The actor only
    reads it, always in eval mode (no dropout), even when it shares the module with an
    in-process learner; `set_weights` loads the learner's latest published weights (tensors or
    numpy arrays).
    """

    def __init__(self, module: nn.Module, device: torch.device | str | None = None):
        self.device = torch.device(device) if device is not None else _module_device(module)
        self.module = module.to(self.device)
        self.module.eval()

    def _forward(self, grids) -> tuple[torch.Tensor, torch.Tensor]:
        self.module.eval()
        return _policy_outputs(self.module, _as_tensor(grids, self.device))

    @torch.no_grad()
    def act(self, grids, deterministic: bool = False) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(actions (B,) int64, logprobs (B,) float32, values (B,) float32) for grids (B, 1, 60, 60).

        Actions are sampled from the policy, or its most probable move when `deterministic`.
        """
        logits, values = self._forward(grids)
        distribution = Categorical(logits=logits)
        actions = logits.argmax(dim=-1) if deterministic else distribution.sample()
        logprobs = distribution.log_prob(actions)
        return (
            actions.cpu().numpy().astype(np.int64),
            logprobs.float().cpu().numpy(),
            values.float().cpu().numpy(),
        )

    @torch.no_grad()
    def value(self, grids) -> np.ndarray:
        """Value estimates (B,) float32, e.g. the bootstrap values at the end of a segment."""
        _, values = self._forward(grids)
        return values.float().cpu().numpy()

    @torch.no_grad()
    def probabilities(self, grids) -> np.ndarray:
        """Move probabilities (B, 4) float32, for evaluation's 'next most probable move' rule."""
        logits, _ = self._forward(grids)
        return torch.softmax(logits.float(), dim=-1).cpu().numpy()

    def set_weights(self, state_dict: Mapping) -> None:
        weights = {name: torch.as_tensor(value) for name, value in state_dict.items()}
        self.module.load_state_dict(weights)
        self.module.eval()


# --- the learner --------------------------------------------------------------------------------


class PPOLearner:
    """Clipped PPO on segments; counts its updates and the env steps it was told about.

    `env_steps` is what `set_progress` was last given (the learner cannot know how many steps
    actors took in total, e.g. when stale segments are dropped); it drives lr annealing.
    `samples_trained` counts the samples `update` has used. When `device` is None the learner
    trains where the module's parameters are.

    `train_mode` is the module mode of the update's forward passes. True (the usual PPO
    implementations, e.g. Stable-Baselines3) keeps dropout on while actors sample with it off,
    which makes the ratio noisy for a net with dropout (the "paper" explorer); False compares
    like with like. It makes no difference to a net without dropout.
    """

    def __init__(
        self,
        module: nn.Module,
        config: PPOConfig,
        device: torch.device | str | None = None,
        *,
        train_mode: bool = True,
    ):
        self.config = config
        self.train_mode = train_mode
        self.device = torch.device(device) if device is not None else _module_device(module)
        self.module = module.to(self.device)
        self.optimizer = torch.optim.Adam(self.module.parameters(), lr=config.learning_rate, eps=1e-5)
        self.updates = 0
        self.env_steps = 0
        self.samples_trained = 0
        self.set_progress(0)

    # -- learning rate --------------------------------------------------------------------------

    @property
    def learning_rate(self) -> float:
        return float(self.optimizer.param_groups[0]["lr"])

    def set_progress(self, env_steps: int) -> None:
        """Record the env steps taken so far and anneal the learning rate linearly towards 0.

        lr = max(1 - env_steps / total_steps, MIN_LR_FRACTION) * learning_rate when anneal_lr,
        else learning_rate.
        """
        self.env_steps = int(env_steps)
        fraction = 1.0
        if self.config.anneal_lr and self.config.total_steps > 0:
            fraction = max(1.0 - self.env_steps / self.config.total_steps, MIN_LR_FRACTION)
        for group in self.optimizer.param_groups:
            group["lr"] = fraction * self.config.learning_rate

    # -- the update -----------------------------------------------------------------------------

    def _flatten(self, segments: Sequence[Segment]) -> dict[str, np.ndarray]:
        """GAE per segment, then every segment's (T, E) fields flattened and joined."""
        parts: dict[str, list[np.ndarray]] = {k: [] for k in ("obs", "actions", "logprobs", "values", "advantages",
                                                              "returns", "teacher_actions")}
        for segment in segments:
            advantages, returns = compute_gae(
                segment.rewards,
                segment.values,
                segment.dones,
                segment.bootstrap_values,
                self.config.gamma,
                self.config.gae_lambda,
                bootstrap_dones=segment.bootstrap_dones,
            )
            n = segment.num_samples
            parts["obs"].append(np.asarray(segment.obs).reshape(n, *segment.obs.shape[2:]))
            parts["actions"].append(np.asarray(segment.actions, dtype=np.int64).reshape(n))
            parts["logprobs"].append(np.asarray(segment.logprobs, dtype=np.float32).reshape(n))
            parts["values"].append(np.asarray(segment.values, dtype=np.float32).reshape(n))
            parts["advantages"].append(advantages.reshape(n))
            parts["returns"].append(returns.reshape(n))
            teacher = (np.full(n, NO_TEACHER, dtype=np.int64) if segment.teacher_actions is None
                       else np.asarray(segment.teacher_actions, dtype=np.int64).reshape(n))
            parts["teacher_actions"].append(teacher)
        shapes = {p.shape[1:] for p in parts["obs"]}
        if len(shapes) != 1:
            raise ValueError(f"segments disagree on the grid shape: {sorted(shapes)}")
        return {name: np.concatenate(chunks) for name, chunks in parts.items()}

    def update(self, segments: Segment | Sequence[Segment],
               should_stop: Callable[[], bool] | None = None, teacher_weight: float = 0.0) -> dict[str, float]:
        """One PPO update on the union of the given segments; returns its statistics.

        Statistics are means over every minibatch of every epoch: policy_loss, value_loss,
        entropy, approx_kl (the low-variance estimator (ratio - 1) - log ratio), clipfrac (share
        of samples whose ratio left [1 - clip, 1 + clip]); plus explained_variance of the
        acting values against the returns, the learning_rate used, num_samples, and
        `minibatches` done.

        `should_stop`, asked before each minibatch, ends the update early when it returns True
        (a service asked to stop within seconds, in the middle of an update that takes longer):
        the minibatches already done stay applied, and `interrupted` is 1.0 in the statistics.

        `teacher_weight` > 0 (kickstarting, ``ppo.teacher``) adds that weight times the mean
        cross-entropy of the policy against the teacher's recorded moves, over the minibatch's
        steps that have one; `teacher_loss` and `teacher_agreement` (the share of those steps
        whose most probable move is the teacher's) are then in the statistics.
        """
        segments = [segments] if isinstance(segments, Segment) else list(segments)
        if not segments:
            raise ValueError("update needs at least one segment")
        cfg = self.config
        batch = self._flatten(segments)
        num_samples = len(batch["actions"])

        # The module's parameter-free inputs, once for the whole batch: for the window explorer
        # they cost three times the rest of a training step (docs/benchmarks.md).
        with torch.no_grad():
            inputs = _policy_inputs(self.module, _as_tensor(batch["obs"], self.device))
        actions = torch.as_tensor(batch["actions"], device=self.device)
        old_logprobs = torch.as_tensor(batch["logprobs"], device=self.device)
        old_values = torch.as_tensor(batch["values"], device=self.device)
        advantages = torch.as_tensor(batch["advantages"], device=self.device)
        returns = torch.as_tensor(batch["returns"], device=self.device)
        teacher_actions = torch.as_tensor(batch["teacher_actions"], device=self.device)
        kickstart = teacher_weight > 0 and bool((teacher_actions != NO_TEACHER).any())

        num_minibatches = max(1, min(cfg.num_minibatches, num_samples))
        totals = {"policy_loss": 0.0, "value_loss": 0.0, "entropy": 0.0, "approx_kl": 0.0, "clipfrac": 0.0}
        if kickstart:
            totals.update(teacher_loss=0.0, teacher_agreement=0.0)
        count = 0
        self.module.train(self.train_mode)
        interrupted = False
        for _epoch in range(cfg.update_epochs):
            order = torch.randperm(num_samples, device=self.device)
            for index in torch.tensor_split(order, num_minibatches):
                if should_stop is not None and should_stop():
                    interrupted = True
                    break
                logits, new_values = _policy_outputs_from(self.module, tuple(part[index] for part in inputs))
                distribution = Categorical(logits=logits)
                new_logprobs = distribution.log_prob(actions[index])
                entropy = distribution.entropy().mean()
                log_ratio = new_logprobs - old_logprobs[index]
                ratio = log_ratio.exp()

                with torch.no_grad():
                    approx_kl = ((ratio - 1.0) - log_ratio).mean()
                    clipfrac = ((ratio - 1.0).abs() > cfg.clip_coef).float().mean()

                mb_advantages = advantages[index]
                if cfg.norm_adv and mb_advantages.numel() > 1:
                    mb_advantages = (mb_advantages - mb_advantages.mean()) / (mb_advantages.std() + 1e-8)

                policy_loss = torch.max(
                    -mb_advantages * ratio,
                    -mb_advantages * torch.clamp(ratio, 1.0 - cfg.clip_coef, 1.0 + cfg.clip_coef),
                ).mean()

                mb_returns = returns[index]
                if cfg.clip_vloss:
                    mb_old_values = old_values[index]
                    clipped_values = mb_old_values + torch.clamp(
                        new_values - mb_old_values, -cfg.clip_coef, cfg.clip_coef
                    )
                    value_loss = 0.5 * torch.max(
                        (new_values - mb_returns) ** 2, (clipped_values - mb_returns) ** 2
                    ).mean()
                else:
                    value_loss = 0.5 * ((new_values - mb_returns) ** 2).mean()

                loss = policy_loss - cfg.ent_coef * entropy + cfg.vf_coef * value_loss
                if kickstart:
                    # On-policy distillation: the states are the student's own, the targets
                    # the teacher's moves in them, so nothing is off-policy for PPO's ratio.
                    taught = teacher_actions[index]
                    has_teacher = taught != NO_TEACHER
                    if bool(has_teacher.any()):
                        teacher_loss = nn.functional.cross_entropy(logits[has_teacher], taught[has_teacher])
                        loss = loss + teacher_weight * teacher_loss
                        with torch.no_grad():
                            agreement = (logits[has_teacher].argmax(dim=1) == taught[has_teacher]).float().mean()
                        totals["teacher_loss"] += float(teacher_loss.detach())
                        totals["teacher_agreement"] += float(agreement)
                self.optimizer.zero_grad(set_to_none=True)
                loss.backward()
                nn.utils.clip_grad_norm_(self.module.parameters(), cfg.max_grad_norm)
                self.optimizer.step()

                totals["policy_loss"] += float(policy_loss.detach())
                totals["value_loss"] += float(value_loss.detach())
                totals["entropy"] += float(entropy.detach())
                totals["approx_kl"] += float(approx_kl)
                totals["clipfrac"] += float(clipfrac)
                count += 1
            if interrupted:
                break

        self.updates += 1
        self.samples_trained += num_samples
        stats = {name: total / max(count, 1) for name, total in totals.items()}
        stats["explained_variance"] = explained_variance(batch["values"], batch["returns"])
        stats["learning_rate"] = self.learning_rate
        stats["num_samples"] = float(num_samples)
        stats["minibatches"] = float(count)
        stats["interrupted"] = float(interrupted)
        stats["teacher_weight"] = float(teacher_weight if kickstart else 0.0)
        return stats

    # -- checkpoints ----------------------------------------------------------------------------

    def state_dict(self) -> dict:
        return {
            "module": self.module.state_dict(),
            "optimizer": self.optimizer.state_dict(),
            "updates": self.updates,
            "env_steps": self.env_steps,
            "samples_trained": self.samples_trained,
        }

    def load_state_dict(self, state: Mapping) -> None:
        self.module.load_state_dict(state["module"])
        self.optimizer.load_state_dict(state["optimizer"])
        self.updates = int(state["updates"])
        self.samples_trained = int(state.get("samples_trained", 0))
        self.set_progress(int(state["env_steps"]))  # the lr follows this config's schedule
