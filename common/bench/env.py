"""Env speed: steps/s with random moves on one core, beside a bare loop of getClosestPoints calls.

Run: `tandem bench env` (or `python -m common.bench.env`). Prints figures; asserts nothing.
The baseline, a bare `getClosestPoints` loop in the same run, is what an env that queries
PyBullet on every step (the authors' design) is bound by; the gap shows what the per-episode
contact cache buys.
"""

from __future__ import annotations

import time

import numpy as np


def _bare_closest_points(seconds: float) -> float:
    """Seconds per getClosestPoints call with the finger moved to a random cell each time."""
    import pybullet

    from common.sim.env import FingerVecEnv

    env = FingerVecEnv(1, "reference", seed=0)
    env.reset(0)
    world, body = env.world, env.episodes[0]._body
    rng = np.random.default_rng(0)
    cells = rng.integers(0, 60, size=(100_000, 2)).tolist()
    calls = 0
    started = time.perf_counter()
    while time.perf_counter() - started < seconds:
        for row, col in cells[calls % 90_000 : calls % 90_000 + 1000]:
            pybullet.resetBasePositionAndOrientation(
                world.finger, (row * 0.005, col * 0.005, world.config.finger_height),
                world._finger_orientation, physicsClientId=world.client,
            )
            pybullet.getClosestPoints(world.finger, body, 0.0, physicsClientId=world.client)
        calls += 1000
    elapsed = time.perf_counter() - started
    env.close()
    return elapsed / calls


def _gym_env_steps(seconds: float, max_actions: int = 2000) -> tuple[float, int]:
    from common.config.schema import WorldConfig
    from common.sim.env import FloatingFingerEnv

    env = FloatingFingerEnv("reference", WorldConfig(max_actions=max_actions))
    env.reset(seed=0)
    rng = np.random.default_rng(0)
    moves = rng.integers(0, 4, size=1_000_000).tolist()
    steps = episodes = 0
    started = time.perf_counter()
    while time.perf_counter() - started < seconds:
        for move in moves[steps % 900_000 : steps % 900_000 + 1000]:
            _, _, _, truncated, _ = env.step(move)
            if truncated:
                env.reset()
                episodes += 1
        steps += 1000
    elapsed = time.perf_counter() - started
    env.close()
    return steps / elapsed, episodes


def vec_env_steps(seconds: float, num_envs: int = 16, objects="reference", config=None, **paths) -> float:
    """Steps/s of FingerVecEnv with random moves, resetting envs at the action limit; the bare
    env baseline that the actor bench compares against."""
    from common.sim.env import FingerVecEnv

    env = FingerVecEnv(num_envs, objects, config, seed=0, **paths)
    env.reset_all()
    rng = np.random.default_rng(0)
    batches = rng.integers(0, 4, size=(1000, num_envs))
    steps = 0
    started = time.perf_counter()
    while time.perf_counter() - started < seconds:
        for moves in batches:
            env.step(moves)
            for index in np.flatnonzero(env.truncated):
                env.reset(int(index))
        steps += len(batches) * num_envs
    elapsed = time.perf_counter() - started
    env.close()
    return steps / elapsed


def _reset_times(count: int = 200) -> tuple[float, float]:
    from common.sim.env import FingerVecEnv

    started = time.perf_counter()
    env = FingerVecEnv(1, "reference", seed=0)
    env.reset(0)
    cold = time.perf_counter() - started
    started = time.perf_counter()
    for _ in range(count):
        env.reset(0)
    warm = (time.perf_counter() - started) / count
    env.close()
    return cold, warm


def run(out=print, seconds: float = 5.0) -> dict:
    per_call = _bare_closest_points(seconds / 2)
    gym_rate, episodes = _gym_env_steps(seconds)
    vec_rate = vec_env_steps(seconds)
    cold, warm = _reset_times()
    figures = {
        "closest_points_us": per_call * 1e6,
        "closest_points_per_s": 1 / per_call,
        "gym_env_steps_per_s": gym_rate,
        "vec_env_steps_per_s": vec_rate,
        "reset_cold_s": cold,
        "reset_ms": warm * 1e3,
    }
    out("| measure (one core, random moves, reference objects) | figure |")
    out("|---|---|")
    out(f"| bare getClosestPoints call (baseline) | {per_call * 1e6:.1f} µs = {1 / per_call:,.0f} calls/s |")
    out(f"| FloatingFingerEnv.step, 2000-action episodes ({episodes} resets) | {gym_rate:,.0f} steps/s |")
    out(f"| FingerVecEnv.step, 16 envs | {vec_rate:,.0f} steps/s |")
    out(f"| first reset (world, URDFs, first pose) | {cold * 1e3:.0f} ms |")
    out(f"| reset (new pose, border walk) | {warm * 1e3:.2f} ms |")
    return figures


if __name__ == "__main__":
    run()
