"""The Bayes limit's cost per step: `info-gain` + `bayes`, with and without the refinement.

Run: `tandem bench bayes` (or `python -m common.bench.bayes --episodes 40`). Prints figures;
asserts nothing. One process plays the same episodes (0.5% noise, seed 1, 8 envs side by side)
twice: with the grid's posterior only (`refine_above` 1, the baseline) and with the default
refinement on continuous poses. A step's time covers all of it: the env step, the posterior
update, the information gains and the explorer's fallback walk, and the refinements. CPU time
of this process, so a busy machine slows the figures less than wall time (both are printed);
one episode is played first, untimed, so that imports and map loading are not counted, and each
configuration is played `repeats` times, alternating, with the fastest kept.
"""

from __future__ import annotations

import argparse
import time


def _play(episodes: int, refine_above: float | None) -> tuple[int, float, float, float]:
    """(steps, CPU seconds, wall seconds, success rate) of `episodes` trials in this process."""
    from common.evaluation.trials import EvalSpec, _run_chunk

    options = {} if refine_above is None else {"refine_above": refine_above}
    spec = EvalSpec("info-gain", "bayes", noise=0.005, trials=episodes, seed=1, workers=1, envs_per_worker=8,
                    sample_pictures=0, discriminator_options=options)
    cpu, wall = time.process_time(), time.perf_counter()
    records = _run_chunk(spec, list(range(episodes)), keep_grids=set())
    cpu, wall = time.process_time() - cpu, time.perf_counter() - wall
    steps = sum(record.actions for record in records)
    return steps, cpu, wall, sum(record.success for record in records) / len(records)


def run(episodes: int = 40, repeats: int = 2) -> None:
    from common.config.schema import BayesConfig

    _play(1, None)  # imports, maps: not timed
    configurations = (("the grid's only (baseline)", 1.0),
                      (f"refined above {BayesConfig().refine_above} (the default)", None))
    best: dict[str, tuple] = {}
    for _ in range(repeats):
        for name, refine_above in configurations:
            played = _play(episodes, refine_above)
            if name not in best or played[1] < best[name][1]:
                best[name] = played
    print(f"info-gain + bayes, {episodes} episodes at 0.5% noise (seed 1), 8 envs in one process, "
          f"fastest of {repeats}:")
    print("| posterior | steps | ms a step (CPU) | ms a step (wall) | success |")
    print("|---|---|---|---|---|")
    for name, _ in configurations:
        steps, cpu, wall, success = best[name]
        print(f"| {name} | {steps} | {cpu / steps * 1000:.2f} | {wall / steps * 1000:.2f} | {success:.3f} |")


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=int, default=40)
    parser.add_argument("--repeats", type=int, default=2)
    options = parser.parse_args()
    run(options.episodes, options.repeats)
