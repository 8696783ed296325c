"""`tandem eval`, `tandem sweep noise` and `tandem calibration`: paired trials of an explorer and a
discriminator, reported like the paper's Table I, at one noise or several, and a discriminator's
calibration on the episodes of several explorers."""

from __future__ import annotations

import argparse
import dataclasses
from pathlib import Path

from common.cli.tables import format_noise, table_markdown
from common.evaluation.options import UsageError, check_names, eval_spec


def _prepare_discriminator(spec) -> None:
    """Build what a discriminator caches (bayes: its maps) once here, not in every worker at once."""
    if spec.discriminator != "bayes":
        return
    from common.agents.bayes_maps import hypothesis_grid, load_maps
    from common.config.schema import WorldConfig
    from common.sim.objects import load_object_set

    options = spec.discriminator_options
    load_maps(load_object_set(spec.objects), WorldConfig(sensor_noise=spec.noise),
              hypothesis_grid(options["yaws"], options["shifts"], options["yaw_subsamples"],
                              options["shift_subsamples"]))


def _evaluate_and_report(spec, json_path: Path | None, pictures: Path) -> dict:
    """Run one evaluation, print its row, write its JSON (when given a path) and its pictures."""
    from common.evaluation.trials import TABLE_HEADER, evaluate, pose_line, save_pictures, table_row, write_json

    summary = evaluate(spec)
    print(f"{summary['trials']} trials, objects '{spec.objects}', noise {spec.noise}, seed {spec.seed}, "
          f"{summary['seconds']:.1f} s")
    print(TABLE_HEADER)
    print(table_row(summary))
    print(f"median actions {summary['actions_median']:.0f}; {summary['truncated']} trials ended by the "
          f"{spec.max_actions}-action cap"
          + (f"; {summary['trials_with_loop_escapes']} greedy trials drew moves to leave a cycle"
             if spec.explorer == "ppo" and spec.escape_loops and not spec.stochastic else ""))
    if pose_line(summary):
        print(pose_line(summary))
    if json_path is not None:
        write_json(summary, json_path)
        print(f"records written to {json_path}")
    saved = save_pictures(summary, pictures)
    if saved:
        print(f"grids at termination of {len(summary['_final_grids'])} trials drawn to {saved}")
    return summary


def cmd_eval(args: argparse.Namespace) -> int:
    if not 0.0 <= args.noise <= 1.0:
        raise UsageError("--noise is a probability in [0, 1]")
    spec = eval_spec(args, args.noise)
    check_names(spec)
    _prepare_discriminator(spec)
    pictures = Path(args.pictures) if args.pictures else (
        Path(args.json).with_suffix(".png") if args.json else Path("runs/eval") / f"{spec.explorer}-{spec.discriminator}.png"
    )
    _evaluate_and_report(spec, Path(args.json) if args.json else None, pictures)
    return 0


def _parse_noises(text: str) -> list[float]:
    """'0.006,0.01' -> [0.006, 0.01]: distinct flip probabilities, at least one."""
    try:
        noises = [float(item) for item in text.split(",") if item.strip()]
    except ValueError as error:
        raise UsageError(f"--noises is a comma-separated list of numbers, not {text!r}") from error
    if not noises:
        raise UsageError("--noises names at least one noise")
    if any(not 0.0 <= noise <= 1.0 for noise in noises):
        raise UsageError("--noises are probabilities in [0, 1]")
    if len(set(noises)) != len(noises):
        raise UsageError(f"--noises names a noise twice: {text}")
    return noises


def sweep_file_name(spec) -> str:
    """One sweep point's JSON, e.g. 'ppo-cnn-noise0.006.json': `tandem plot noise-sweep DIR/*.json`
    takes a folder's points by a glob."""
    return f"{spec.explorer}-{spec.discriminator}-noise{spec.noise:g}.json"


def cmd_sweep_noise(args: argparse.Namespace) -> int:
    """`tandem eval` at each of several sensor noises: one JSON (and its pictures) per noise."""
    noises = _parse_noises(args.noises)
    base = eval_spec(args, noises[0])
    check_names(base)
    out_dir = Path(args.out_dir or f"runs/sweep/{base.explorer}-{base.discriminator}")
    summaries = []
    for index, noise in enumerate(noises, 1):
        spec = dataclasses.replace(base, noise=noise)
        print(f"## noise {format_noise(noise)} ({index} of {len(noises)})")
        _prepare_discriminator(spec)
        path = out_dir / sweep_file_name(spec)
        summaries.append(_evaluate_and_report(spec, path, path.with_suffix(".png")))
    print(f"## {len(noises)} noises, {base.trials} trials each")
    print(table_markdown(summaries))
    print(f"plot them with: tandem plot noise-sweep {out_dir}/*.json --out noise-sweep.png")
    return 0


def cmd_calibration(args: argparse.Namespace) -> int:
    from common.evaluation.calibration import calibration_report, markdown_table, reliability_diagram, write_report
    from common.evaluation.trials import EvalSpec

    explorers = [name.strip() for name in args.explorers.split(",") if name.strip()]
    if not explorers:
        raise UsageError("--explorers names at least one explorer")
    base = EvalSpec(explorer=explorers[0], discriminator="cnn", objects=args.objects, noise=args.noise,
                    sensor=args.sensor, trials=args.trials, seed=args.seed, explorer_checkpoint=args.explorer_checkpoint,
                    discriminator_checkpoint=args.discriminator_checkpoint, threshold=args.threshold,
                    max_actions=args.max_actions, workers=args.workers, sample_pictures=0)
    for name in explorers:
        check_names(dataclasses.replace(base, explorer=name))
    if args.fit_on and args.fit_on not in explorers:
        raise UsageError(f"--fit-on {args.fit_on} is not among --explorers {','.join(explorers)}")
    report = calibration_report(base, explorers, bins=args.bins)
    print(markdown_table(report))
    if args.json:
        write_report(report, Path(args.json))
        print(f"report written to {args.json}")
    if args.png:
        print(f"reliability diagram drawn to {reliability_diagram(report, Path(args.png))}")
    if args.fit_temperature:
        from common.evaluation.calibration import write_tempered

        fit = write_tempered(Path(args.discriminator_checkpoint), Path(args.fit_temperature), report,
                             args.fit_on or explorers[0], bins=args.bins)
        before, after = fit["before"], fit["after"]
        print(f"temperature {fit['old_temperature']:.4g} -> {fit['temperature']:.4g}, fitted on "
              f"{before['grids']} grids of '{fit['fitted_on']}', written to {fit['checkpoint']}; on those grids "
              f"ECE {before['ece']:.3f} -> {after['ece']:.3f}, accuracy at confidence >= {args.threshold} "
              f"{before['confident_accuracy']:.3f} ({before['confident_share']:.3f} of grids) -> "
              f"{after['confident_accuracy']:.3f} ({after['confident_share']:.3f}); run calibration on "
              f"the new checkpoint for its own episodes")
    return 0
