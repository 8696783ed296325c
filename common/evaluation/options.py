"""The options of one evaluation on the command line, shared by `tandem eval`, `tandem sweep
noise` (`common.cli`) and `tandem robot run` (`services.robot`): the arguments, the `EvalSpec`
they describe, the check of its names, and `UsageError`, the bad input of any command.

They live here, below the CLI and the services, so that a service takes them without importing
the CLI that starts it. Imports of the rest of `common` are made when an option is used: the CLI
imports this module for every command.
"""

from __future__ import annotations

import argparse
from pathlib import Path


class UsageError(Exception):
    """Bad input to a command: printed without a traceback, exit code 2."""


DEVICE_HELP = "torch device of the networks: auto (CUDA when present), cpu, cuda or cuda:N"


def add_sensor_argument(parser: argparse.ArgumentParser) -> None:
    from common.config.schema import SENSOR_MODELS, WorldConfig, field_help

    parser.add_argument("--sensor", default=WorldConfig().sensor, choices=SENSOR_MODELS,
                        help={name: text for name, _, text in field_help(WorldConfig)}["sensor"])


def add_trial_arguments(parser: argparse.ArgumentParser) -> None:
    """The options of one evaluation, all but its noise and where it writes: `tandem eval`,
    `tandem sweep noise` and `tandem robot run` share them. Defaults come from common/config/schema.py
    where it has them."""
    from common.config.schema import (BAYES_READINGS, BayesConfig, EpisodeConfig, EvalConfig, ObjectsConfig, WorldConfig,
                                      field_help)
    from common.registry import DISCRIMINATORS, spoken_list

    world, episode, evaluation = WorldConfig(), EpisodeConfig(), EvalConfig()
    parser.add_argument("--explorer", default="edge", help=f"{spoken_list(evaluated_explorers())} (a policy that "
                                                           "also names the object: no --discriminator)")
    parser.add_argument("--explorer-checkpoint", help=f"explorer.pt for --explorer {spoken_list(policies())}")
    parser.add_argument("--discriminator", default="icp", help=spoken_list(DISCRIMINATORS.names()))
    parser.add_argument("--discriminator-checkpoint",
                        help=f"discriminator.pt for --discriminator {spoken_list(discriminators_from_checkpoints())}")
    parser.add_argument("--objects", default=ObjectsConfig().set, help="'reference' or 'generated:SEED:N'")
    parser.add_argument("--trials", type=int, default=evaluation.trials, help="episodes, each from its own seeded start")
    parser.add_argument("--seed", type=int, default=evaluation.seed,
                        help="same seed, same objects/poses/noise for every method")
    add_sensor_argument(parser)
    parser.add_argument("--threshold", type=float, default=episode.confidence_threshold,
                        help="confidence that ends an episode")
    parser.add_argument("--max-actions", type=int, default=world.max_actions,
                        help="moves after which a trial ends undecided")
    parser.add_argument("--workers", type=int, default=evaluation.workers, help="processes (0: all cores)")
    parser.add_argument("--envs-per-worker", type=int, default=evaluation.envs_per_worker,
                        help="envs batched in one process")
    parser.add_argument("--pictures-count", type=int, default=evaluation.sample_pictures,
                        help="trials drawn in the PNG, the first N; --json keeps their grids at termination "
                             "and flipped readings (for tandem plot terminations)")
    parser.add_argument("--device", default=evaluation.device, help=DEVICE_HELP)
    parser.add_argument("--stochastic", action="store_true",
                        help="ppo: sample moves from the policy as in training, instead of the most probable "
                             "move with the known-contact rule")
    parser.add_argument("--no-loop-escape", action="store_true",
                        help="ppo: keep the most probable move even where an observation comes back within "
                             "an episode (a cycle until the action cap); by default such a move is drawn "
                             "from the policy")
    bayes_help = {name: text for name, _, text in field_help(BayesConfig)}
    bayes = BayesConfig()
    parser.add_argument("--bayes-yaws", type=int, default=bayes.yaws, help="bayes: " + bayes_help["yaws"])
    parser.add_argument("--bayes-shifts", type=int, default=bayes.shifts, help="bayes: " + bayes_help["shifts"])
    parser.add_argument("--bayes-yaw-subsamples", type=int, default=bayes.yaw_subsamples,
                        help="bayes: " + bayes_help["yaw_subsamples"])
    parser.add_argument("--bayes-shift-subsamples", type=int, default=bayes.shift_subsamples,
                        help="bayes: " + bayes_help["shift_subsamples"])
    parser.add_argument("--bayes-mismatch", type=float, default=bayes.mismatch,
                        help="bayes: " + bayes_help["mismatch"])
    parser.add_argument("--bayes-refine-above", type=float, default=bayes.refine_above,
                        help="bayes: " + bayes_help["refine_above"])
    parser.add_argument("--bayes-readings", choices=BAYES_READINGS, default=bayes.readings,
                        help="bayes: " + bayes_help["readings"])
    parser.add_argument("--bayes-noise", type=float,
                        help="bayes: the flip probability it assumes (default: the evaluation's noise, the true one)")


def bayes_options(args: argparse.Namespace) -> dict:
    options = {"yaws": args.bayes_yaws, "shifts": args.bayes_shifts, "yaw_subsamples": args.bayes_yaw_subsamples,
               "shift_subsamples": args.bayes_shift_subsamples, "mismatch": args.bayes_mismatch,
               "refine_above": args.bayes_refine_above}
    if args.bayes_readings != "all":
        # Named only where it is not the default, so that a record says what it always said
        # unless it was judged on grids alone (records of either kind compare as before).
        options["readings"] = args.bayes_readings
    if args.bayes_noise is not None:
        if not 0.0 < args.bayes_noise < 0.5:
            raise UsageError("--bayes-noise is a flip probability in (0, 0.5)")
        options["sensor_noise"] = args.bayes_noise
    if min(options["yaws"], options["shifts"], options["yaw_subsamples"], options["shift_subsamples"]) < 1:
        raise UsageError("--bayes-yaws, --bayes-shifts and the subsample counts must be at least 1")
    if not 0.0 <= options["mismatch"] < 0.5:
        raise UsageError("--bayes-mismatch is a probability in [0, 0.5)")
    return options


def eval_spec(args: argparse.Namespace, noise: float):
    """The EvalSpec that the options of `add_trial_arguments` describe, at sensor noise `noise`."""
    from common.evaluation.all_in_one import ALL_IN_ONE, NO_DISCRIMINATOR
    from common.evaluation.trials import EvalSpec

    return EvalSpec(
        explorer=args.explorer,
        # An all-in-one explorer names the object itself: there is no discriminator to choose.
        discriminator=NO_DISCRIMINATOR if args.explorer == ALL_IN_ONE else args.discriminator,
        objects=args.objects,
        noise=noise,
        sensor=args.sensor,
        trials=args.trials,
        seed=args.seed,
        explorer_checkpoint=args.explorer_checkpoint,
        discriminator_checkpoint=args.discriminator_checkpoint,
        threshold=args.threshold,
        max_actions=args.max_actions,
        workers=args.workers,
        envs_per_worker=args.envs_per_worker,
        sample_pictures=args.pictures_count,
        device=args.device,
        stochastic=args.stochastic,
        escape_loops=not args.no_loop_escape,
        discriminator_options=bayes_options(args) if args.discriminator == "bayes" else None,
    )


def evaluated_explorers() -> tuple[str, ...]:
    """What `--explorer` takes: the declared explorers (common/registry.py), then the all-in-one
    policy, which is no explorer of its own but a loop that also names the object."""
    from common.evaluation.all_in_one import ALL_IN_ONE
    from common.registry import EXPLORERS

    return (*EXPLORERS.names(), ALL_IN_ONE)


def policies() -> tuple[str, ...]:
    """The --explorer values that are a trained policy, loaded from --explorer-checkpoint."""
    from common.evaluation.all_in_one import ALL_IN_ONE
    from common.registry import learned_explorers

    return (*learned_explorers(), ALL_IN_ONE)


def discriminators_from_checkpoints() -> tuple[str, ...]:
    """The --discriminator values whose weights come from --discriminator-checkpoint."""
    from common.registry import DISCRIMINATORS

    return DISCRIMINATORS.names(lambda entry: entry.needs_checkpoint)


def check_names(spec) -> None:
    from common.evaluation.all_in_one import ALL_IN_ONE
    from common.registry import DISCRIMINATORS, spoken_list

    explorers, learned = evaluated_explorers(), policies()
    if spec.explorer not in explorers:
        raise UsageError(f"unknown explorer '{spec.explorer}'; known: {', '.join(explorers)}")
    if spec.explorer != ALL_IN_ONE and spec.discriminator not in DISCRIMINATORS:
        raise UsageError(f"unknown discriminator '{spec.discriminator}'; known: {', '.join(DISCRIMINATORS.names())}")
    if spec.explorer in learned and not spec.explorer_checkpoint:
        raise UsageError(f"--explorer {spec.explorer} needs --explorer-checkpoint")
    if spec.stochastic and not spec.escape_loops:
        raise UsageError("--no-loop-escape applies to greedy moves; --stochastic samples every move")
    if spec.stochastic and spec.explorer not in learned:
        raise UsageError(f"--stochastic applies to --explorer {spoken_list(learned)} (the others are what they are)")
    if spec.discriminator in discriminators_from_checkpoints() and not spec.discriminator_checkpoint:
        raise UsageError(f"--discriminator {spec.discriminator} needs --discriminator-checkpoint")
    for path in (spec.explorer_checkpoint, spec.discriminator_checkpoint):
        if path and not Path(path).is_file():
            raise UsageError(f"checkpoint not found: {path}")
