"""Actor speed: env steps/s of one actor process with inference, per network architecture.

Run: `tandem bench actor` (or `python -m services.actor.bench`). Prints two markdown tables and
returns the figures; asserts nothing. Each row is an `ActorCore` (the actor service's whole
algorithm, without Zenoh) with explorer and discriminator weights set, so that every step runs
the explorer over the K envs and the discriminator wherever a view changed, publishing to an
in-memory sink that only counts. The baseline, measured in the same run and with the same K, is
the bare `FingerVecEnv` with random moves: what the actor would reach if inference and its own
bookkeeping were free. The cheap pair ("window" explorer, "sparse" discriminator, evaluated by
`common.nets.incremental`) is meant to keep at least half of it; the second table shows how that
share grows with K, as the fixed cost of each numpy call is spread over more envs. One intra-op
torch thread, as in the service (one actor process per core).
"""

from __future__ import annotations

import time

from common.training.actor_core import ActorCore
from common.config.build import build_config
from common.nets import networks
from common.nets.networks import build_discriminator, build_explorer
from services.base import set_torch_threads


CHEAP_PAIR = ("window", "sparse")


def default_pairs() -> list[tuple[str, str]]:
    """(explorer, discriminator) architectures: each shared one with itself, each explorer-only
    CNN with the small discriminator, and the cheap pair."""
    shared = [a for a in networks.ARCHITECTURES
              if a not in networks.EXPLORER_ONLY and a not in networks.DISCRIMINATOR_ONLY]
    return [(a, a) for a in shared] + [("ego", "small"), ("ego", "tiny"), CHEAP_PAIR]


class CountingSink:
    """Counts what the actor emits and keeps nothing."""

    def __init__(self) -> None:
        self.grid_count = 0
        self.segment_count = 0
        self.episode_count = 0

    def grids(self, records) -> None:
        self.grid_count += len(records.labels)

    def segment(self, record) -> None:
        self.segment_count += 1

    def episode(self, record) -> None:
        self.episode_count += 1


def segment_length_for(num_envs: int) -> int:
    """Segment length that keeps a segment's grids near 15 MB (4,096 steps) for many envs."""
    return max(16, min(128, 4096 // num_envs))


def _config(explorer: str, discriminator: str, num_envs: int, max_actions: int):
    return build_config(overrides=[
        f"network.explorer_arch={explorer}", f"network.discriminator_arch={discriminator}", "network.device=cpu",
        f"actor.num_envs={num_envs}", f"world.max_actions={max_actions}",
        f"actor.segment_length={segment_length_for(num_envs)}",
    ])


def bare_env_steps(num_envs: int, seconds: float, max_actions: int = 2000) -> float:
    """Env steps/s of FingerVecEnv with random moves, resetting envs at the action limit."""
    from common.bench.env import vec_env_steps

    config = _config("tiny", "tiny", num_envs, max_actions)
    return vec_env_steps(seconds, num_envs, config.objects.set, config.world,
                         cache_dir=config.objects.resolved_cache_dir(),
                         reference_dir=config.objects.resolved_reference_dir())


def actor_steps(pair: tuple[str, str] | None, num_envs: int, seconds: float, max_actions: int = 2000,
                device: str = "cpu") -> dict:
    """Env steps/s of an ActorCore with the (explorer, discriminator) nets in use on every step.

    pair None: no weights at all (random moves, no discriminator), the core's own overhead.
    """
    explorer, discriminator = pair or ("tiny", "tiny")
    config = _config(explorer, discriminator, num_envs, max_actions)
    sink = CountingSink()
    core = ActorCore(config, f"bench-{explorer}-{discriminator}", sink, seed=0, device=device)
    if pair is not None:
        core.set_explorer_weights(1, build_explorer(explorer).state_dict())
        core.set_discriminator_weights(1, build_discriminator(discriminator, core.num_classes).state_dict())
    for _ in range(3):  # warm up (first forward passes allocate)
        core.step()
    start_steps = core.stats.env_steps
    started = time.perf_counter()
    while time.perf_counter() - started < seconds:
        for _ in range(10):
            core.step()
    elapsed = time.perf_counter() - started
    steps = core.stats.env_steps - start_steps
    core.close()
    return {"steps_per_s": steps / elapsed, "segments": sink.segment_count, "grids": sink.grid_count,
            "episodes": sink.episode_count}


def run(out=print, seconds: float = 5.0, num_envs: int = 16, pairs: list[tuple[str, str]] | None = None,
        device: str = "cpu", scaling_envs: tuple[int, ...] = (16, 64, 128, 256)) -> dict:
    set_torch_threads(1)
    pairs = default_pairs() if pairs is None else pairs
    figures = _architecture_table(out, seconds, num_envs, pairs, device)
    if scaling_envs:
        out("")
        figures.update(_scaling_table(out, seconds, scaling_envs, device))
    return figures


def _scaling_table(out, seconds: float, env_counts: tuple[int, ...], device: str) -> dict:
    explorer, discriminator = CHEAP_PAIR
    out(f"| envs per actor | bare FingerVecEnv steps/s | ActorCore, no weights | '{explorer}' + "
        f"'{discriminator}' steps/s | share of bare env |")
    out("|---|---|---|---|---|")
    figures = {}
    for num_envs in env_counts:
        bare = bare_env_steps(num_envs, seconds)
        no_weights = actor_steps(None, num_envs, seconds)["steps_per_s"]
        cheap = actor_steps(CHEAP_PAIR, num_envs, seconds, device=device)["steps_per_s"]
        figures[f"cheap_pair_{num_envs}_envs"] = {"bare": bare, "no_weights": no_weights, "cheap": cheap}
        out(f"| {num_envs} | {bare:,.0f} | {no_weights:,.0f} ({no_weights / bare:.0%}) | {cheap:,.0f} "
            f"| **{cheap / bare:.0%}** |")
    return figures


def _architecture_table(out, seconds: float, num_envs: int, pairs: list[tuple[str, str]], device: str) -> dict:
    bare = bare_env_steps(num_envs, seconds)
    no_weights = actor_steps(None, num_envs, seconds)["steps_per_s"]
    rows = {pair: actor_steps(pair, num_envs, seconds, device=device) for pair in pairs}
    figures = {"bare_env_steps_per_s": bare, "no_weights_steps_per_s": no_weights,
               **{f"{e}+{d}_steps_per_s": r["steps_per_s"] for (e, d), r in rows.items()}}
    out(f"| actor process, {num_envs} envs, 1 torch thread, inference on {device} | env steps/s | share of bare env |")
    out("|---|---|---|")
    out(f"| bare FingerVecEnv, random moves (baseline) | {bare:,.0f} | 100% |")
    out(f"| ActorCore without weights (random moves, no discriminator) | {no_weights:,.0f} | {no_weights / bare:.0%} |")
    for (explorer, discriminator), row in rows.items():
        rate = row["steps_per_s"]
        out(f"| ActorCore, '{explorer}' explorer + '{discriminator}' discriminator | {rate:,.0f} | {rate / bare:.0%} |")
    return figures


if __name__ == "__main__":
    run()
