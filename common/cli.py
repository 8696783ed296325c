"""The `tandem` command: domain tools (eval, sweep, table, plot, classify, objects, bench) and the services.

Services live in `services/<name>/main.py`, each exposing `add_arguments(parser)` and
`run(args) -> int`. They are imported only when invoked, so `tandem eval` never loads zenoh and
`tandem actor` never loads matplotlib; so is every room a command uses, inside the command's own
function, so that `tandem config` or `tandem eval --help` loads neither torch nor PyBullet.

This module is the front door: it may import any room of `common`, the services and `deploy`
(to start them), and no module of `common`, `services` or `deploy` imports it (`.importlinter`
says so). The trial options it shares with `tandem robot` live below it
(`common.evaluation.options`).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
from pathlib import Path

from common.evaluation.options import (DEVICE_HELP, UsageError, add_sensor_argument, add_trial_arguments,
                                       check_names, eval_spec)

# command -> what it does; `_service_module` names the module with add_arguments(parser) and run(args)
SERVICES = {
    "router": "a Zenoh router session (no external binary)",
    "actor": "K PyBullet envs; publishes grids, PPO segments and metrics",
    "buffer": "stores labelled grids and PPO segments, serves samples",
    "learner-explorer": "PPO learner; publishes explorer weights",
    "learner-discriminator": "CNN learner; publishes discriminator weights",
    "metrics": "live table of every service's metrics",
    "record": "write the metrics stream to TensorBoard event files",
    "evaluator": "greedy trials of the newest weights, every so often, as metrics",
    "train": "start router, buffer, both learners and N actors on this machine",
    "soak": "run a smoke deployment for N minutes, recording RSS, sequence gaps and restarts",
    "load": "synthetic actors at full speed into one real buffer: grids/s, drops, RSS, sample latency",
    "robot": "a trained pair on a finger through a driver over Zenoh (run), or the simulated finger (serve-sim)",
}


def _service_module(command: str):
    """The module of a service command. Imported here, only when invoked (so `tandem eval`
    never loads zenoh), by plain import statements that tools following imports can see."""
    if command == "router":
        from services.router import main as module
    elif command == "actor":
        from services.actor import main as module
    elif command == "buffer":
        from services.buffer import main as module
    elif command == "learner-explorer":
        from services.learner_explorer import main as module
    elif command == "learner-discriminator":
        from services.learner_discriminator import main as module
    elif command == "metrics":
        from services.metrics import main as module
    elif command == "record":
        from services.metrics import record as module
    elif command == "evaluator":
        from services.evaluator import main as module
    elif command == "train":
        from deploy import launch as module
    elif command == "soak":
        from deploy import soak as module
    elif command == "load":
        from deploy import load as module
    elif command == "robot":
        from services.robot import main as module
    else:
        raise KeyError(command)
    return module


def _cmd_objects(args: argparse.Namespace) -> int:
    from common.sim.objects import ObjectSetError, load_object_set, render_object_set

    try:
        object_set = load_object_set(args.set)
    except ObjectSetError as error:
        raise UsageError(str(error)) from error
    out = Path(args.out or f"objects-{args.set.replace(':', '_')}.png")
    render_object_set(object_set, out)
    print(f"{object_set.num_classes} objects of set '{object_set.spec}' drawn to {out}")
    return 0


def _prepare_discriminator(spec) -> None:
    """Build what a discriminator caches (bayes: its maps) once here, not in every worker at once."""
    if spec.discriminator != "bayes":
        return
    from common.agents.bayes import hypothesis_grid, load_maps
    from common.config import WorldConfig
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


def _cmd_eval(args: argparse.Namespace) -> int:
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


def _cmd_sweep_noise(args: argparse.Namespace) -> int:
    """`tandem eval` at each of several sensor noises: one JSON (and its pictures) per noise."""
    noises = _parse_noises(args.noises)
    base = eval_spec(args, noises[0])
    check_names(base)
    out_dir = Path(args.out_dir or f"runs/sweep/{base.explorer}-{base.discriminator}")
    summaries = []
    for index, noise in enumerate(noises, 1):
        spec = dataclasses.replace(base, noise=noise)
        print(f"## noise {_format_noise(noise)} ({index} of {len(noises)})")
        _prepare_discriminator(spec)
        path = out_dir / sweep_file_name(spec)
        summaries.append(_evaluate_and_report(spec, path, path.with_suffix(".png")))
    print(f"## {len(noises)} noises, {base.trials} trials each")
    print(table_markdown(summaries))
    print(f"plot them with: tandem plot noise-sweep {out_dir}/*.json --out noise-sweep.png")
    return 0


def _cmd_calibration(args: argparse.Namespace) -> int:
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


# The paper's Table I (Xu et al. 2022): method -> noise -> (actions, std, explored, std, success).
PAPER_TABLE_I = {
    "Random-walk": {0.001: (1427, 654.8, 354.8, 148.9, 0.31), 0.005: (1350, 667.4, 338.3, 148.5, 0.27)},
    "Not-go-back": {0.001: (684.5, 565.9, 466.6, 320.4, 0.49), 0.005: (621.4, 524.7, 427.9, 293.8, 0.43)},
    "Info-gain": {0.001: (435.1, 397.5, 341.7, 250.3, 0.45), 0.005: (365.1, 360.6, 291.2, 232.2, 0.42)},
    "Edge-follower": {0.001: (60.05, 218.6, 33.01, 15.95, 0.91), 0.005: (95.24, 282.5, 32.48, 32.81, 0.75)},
    "Edge-ICP": {0.001: (136.1, 339.1, 72.29, 16.78, 0.94), 0.005: (400.6, 719.4, 75.63, 41.35, 0.81)},
    "PPO-ICP": {0.001: (921.2, 679.1, 286.2, 189.6, 0.35), 0.005: (860.4, 698.3, 231.7, 172.4, 0.31)},
    "All-in-one": {0.001: (28.63, 207.8, 3.827, 6.735, 0.23), 0.005: (66.05, 328.0, 6.229, 15.15, 0.22)},
    "TANDEM": {0.001: (54.97, 106.5, 44.74, 37.32, 0.96), 0.005: (64.76, 109.3, 49.71, 36.27, 0.95)},
}
# Our (explorer, discriminator) -> the paper's method of the same pair. The paper's fixed
# explorers each used a CNN trained with that explorer; Edge-ICP and PPO-ICP used ICP.
_PAPER_METHOD = {
    ("random", "cnn"): "Random-walk", ("not-go-back", "cnn"): "Not-go-back", ("info-gain", "cnn"): "Info-gain",
    ("edge", "cnn"): "Edge-follower", ("edge", "icp"): "Edge-ICP", ("ppo", "icp"): "PPO-ICP",
    ("ppo", "cnn"): "TANDEM", ("all-in-one", "none"): "All-in-one",
}
_PAPER_EXPLORER_METHOD = {"random": "Random-walk", "not-go-back": "Not-go-back", "info-gain": "Info-gain",
                          "edge": "Edge-follower", "ppo": "TANDEM", "all-in-one": "All-in-one"}
_PAPER_DISCRIMINATOR = {"Random-walk": "cnn", "Not-go-back": "cnn", "Info-gain": "cnn", "Edge-follower": "cnn",
                        "Edge-ICP": "icp", "PPO-ICP": "icp", "TANDEM": "cnn", "All-in-one": "none"}


def _paper_row(explorer: str, discriminator: str) -> tuple[str | None, str | None]:
    """(the paper's method beside this row, a footnote when it is not quite the same method)."""
    method = _PAPER_METHOD.get((explorer, discriminator))
    if discriminator == "bayes":
        return None, ("not in the paper: the Bayes posterior over objects and poses under the simulator's "
                      "own model, the limit for these readings"
                      + ("; info-gain over it maximises the expected object-entropy reduction of the "
                         "posterior, not the paper's CNN formula" if explorer == "info-gain" else ""))
    if method is not None:
        return method, None
    method = _PAPER_EXPLORER_METHOD.get(explorer)
    if method is None:
        return None, "not in the paper"
    return method, (f"the paper's {method} used discriminator '{_PAPER_DISCRIMINATOR[method]}'; "
                    f"this row uses '{discriminator}', so the paper's figures are for scale only")


def row_name(explorer: str, discriminator: str, *, markdown: bool = True) -> str:
    """A method's name as Table I's rows give it: the paper's method, if it has one, and the pair,
    e.g. 'TANDEM (`ppo` + `cnn`)'; without Markdown, 'TANDEM (ppo + cnn)' and 'info-gain + bayes'."""
    method, _ = _paper_row(explorer, discriminator)
    tick = "`" if markdown else ""
    pair = f"{tick}{explorer}{tick} + {tick}{discriminator}{tick}"
    if method:
        return f"{method} ({pair})"
    return f"({pair})" if markdown else pair


def _format_noise(noise: float) -> str:
    return f"{100 * noise:g}%"


def table_markdown(summaries: list[dict]) -> str:
    """Table I in Markdown: one row per eval summary, the paper's figures beside, footnotes below."""
    lines = ["| method | noise | trials | #actions | #explored pixels | success | EAR "
             "| paper #actions | paper #explored | paper success |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    notes: list[str] = []
    for summary in summaries:
        explorer, discriminator = str(summary["explorer"]), str(summary["discriminator"])
        noise = float(summary["noise"])
        method, note = _paper_row(explorer, discriminator)
        if explorer == "ppo" and not summary.get("stochastic") and summary.get("escape_loops") is False:
            note = "; ".join(filter(None, [note, "greedy moves kept in cycles (--no-loop-escape)"]))
        if summary.get("stochastic"):
            note = "; ".join(filter(None, [note, "moves sampled from the policy (--stochastic), not its most "
                                                 "probable move as in the paper's evaluation"]))
        label = row_name(explorer, discriminator)
        if note:
            if note not in notes:
                notes.append(note)
            label += f" [{notes.index(note) + 1}]"
        paper = PAPER_TABLE_I.get(method or "", {}).get(round(noise, 6))
        if paper:
            actions, actions_std, explored, explored_std, success = paper
            paper_cells = f"{actions:g} ± {actions_std:g} | {explored:g} ± {explored_std:g} | {success:.2f}"
        else:
            paper_cells = "— | — | —"
        lines.append(
            f"| {label} | {_format_noise(noise)} | {summary['trials']} "
            f"| {summary['actions_mean']:.1f} ± {summary['actions_std']:.1f} "
            f"| {summary['explored_mean']:.1f} ± {summary['explored_std']:.1f} "
            f"| {summary['success_rate']:.3f} | {summary['ear_mean']:.3f} | {paper_cells} |"
        )
    if notes:
        lines.append("")
        lines.extend(f"[{i}] {note}." for i, note in enumerate(notes, 1))
    return "\n".join(lines)


# What every `tandem eval --json` file holds, and what the commands that read them need.
_EVAL_KEYS = ("explorer", "discriminator", "noise", "trials", "actions_mean", "actions_std", "explored_mean",
              "explored_std", "success_rate", "ear_mean")


def _read_eval_files(names: list[str], keys: tuple[str, ...] = _EVAL_KEYS) -> list[dict]:
    """The summaries of `tandem eval --json` files, in the order given; a UsageError names a file
    that cannot be read or lacks one of `keys`."""
    summaries = []
    for name in names:
        path = Path(name)
        try:
            summary = json.loads(path.read_text())
        except OSError as error:
            raise UsageError(f"cannot read {path}: {error}") from error
        except json.JSONDecodeError as error:
            raise UsageError(f"{path} is not JSON: {error}") from error
        missing = [k for k in keys if not isinstance(summary, dict) or k not in summary]
        if missing:
            raise UsageError(f"{path} is not a `tandem eval --json` file (no {', '.join(missing)})")
        summary["_path"] = str(path)
        summaries.append(summary)
    return summaries


def _cmd_table(args: argparse.Namespace) -> int:
    print(table_markdown(_read_eval_files(args.runs)))
    return 0


def _cmd_plot(args: argparse.Namespace) -> int:
    from common.evaluation.figures import FigureError, noise_sweep_figure, save_figure, threshold_figure

    threshold = args.plot_command == "threshold"
    summaries = _read_eval_files(args.runs, (*_EVAL_KEYS, "threshold") if threshold else _EVAL_KEYS)
    name = lambda summary: row_name(str(summary["explorer"]), str(summary["discriminator"]),  # noqa: E731
                                    markdown=False)
    try:
        figure = (threshold_figure if threshold else noise_sweep_figure)(summaries, name)
    except FigureError as error:
        raise UsageError(str(error)) from error
    out = Path(args.out or f"{args.plot_command}.png")
    print(f"{len(summaries)} evaluations drawn to {save_figure(figure, out)}")
    return 0


def _parse_flip_pair(text: str, files: int) -> tuple[int, int] | None:
    """'1,2' -> (0, 1): two of the files given, by their place on the command line; 'none' -> None."""
    if text.strip().lower() == "none":
        return None
    try:
        first, second = (int(item) for item in text.split(","))
    except ValueError as error:
        raise UsageError(f"--flip-pair is two places among the files given, e.g. 1,2, or none; not {text!r}") from error
    if first == second or not (1 <= first <= files and 1 <= second <= files):
        raise UsageError(f"--flip-pair {text}: two different places among the {files} files given (1 to {files})")
    return first - 1, second - 1


def _cmd_plot_terminations(args: argparse.Namespace) -> int:
    from common.evaluation.figures import FigureError, save_figure, terminations_figure

    summaries = _read_eval_files(args.runs, (*_EVAL_KEYS, "records"))
    flip_pair = _parse_flip_pair(args.flip_pair, len(summaries)) if len(summaries) > 1 else None
    if args.flip_trial and flip_pair is None:
        raise UsageError("--flip-trial needs a --flip-pair of two files")
    name = lambda summary: row_name(str(summary["explorer"]), str(summary["discriminator"]),  # noqa: E731
                                    markdown=False)
    try:
        figure = terminations_figure(summaries, name, flip_pair, args.flip_trial)
    except FigureError as error:
        raise UsageError(str(error)) from error
    out = Path(args.out or "terminations.png")
    save_figure(figure, out)
    rows = ", ".join(f"object {obj} trial {trial}" for obj, trial in figure.rows)
    print(f"{len(figure.rows)} objects by {len(summaries)} methods drawn to {out}: {rows}")
    for trial, (reading, row, col, contact) in figure.flips:
        print(f"circled: trial {trial}, reading {reading}, cell ({row}, {col}) read "
              f"{'contact' if contact else 'free'}, shared by {figure.methods[flip_pair[0]]} and "
              f"{figure.methods[flip_pair[1]]}")
    if flip_pair is not None and not figure.flips:
        print(f"no pictured trial has a flipped reading that files {flip_pair[0] + 1} and {flip_pair[1] + 1} share "
              f"at one cell and still show; evaluate more trials with as many --pictures-count")
    if figure.missing:
        print(f"objects without a trial pictured in every file: {', '.join(map(str, figure.missing))}; evaluate "
              f"more trials with as many --pictures-count")
    return 0


CLASSIFY_INPUT = ("classify reads one array saved by numpy.save: (60, 60), (N, 60, 60) or (N, 1, 60, 60) "
                  "integers 0 (free), 63 (finger), 127 (unexplored), 255 (contact)")


def _not_npy(path: Path) -> str | None:
    """What a file is when it is not a .npy file, judged by its first bytes; None for a .npy file.

    np.load takes whatever lacks the .npy and .npz magic for pickled data, and would say so
    of a text file too.
    """
    with path.open("rb") as handle:
        head = handle.read(4096)
    if head.startswith(b"\x93NUMPY"):
        return None
    if not head:
        return "empty"
    if head.startswith(b"PK\x03\x04"):
        return "a zip archive (an .npz of several arrays? save the one array with numpy.save)"
    if head.startswith(b"\x80"):
        return "pickled Python data"
    if b"\x00" not in head:
        text = head.decode("utf-8", "replace")
        if sum(ch.isprintable() or ch.isspace() for ch in text) >= 0.95 * len(text):
            return "a text file"
    return "a binary file without the .npy header"


def _cmd_classify(args: argparse.Namespace) -> int:
    import numpy as np

    from common.nets.checkpoint import CheckpointError
    from common.agents.discriminators import CNNDiscriminator
    from common.sim.grid import GridFormatError, as_grid_batch, strip_marker

    path = Path(args.file)
    if not path.is_file():
        raise UsageError(f"no such file: {path}")
    what = _not_npy(path)
    if what is not None:
        raise UsageError(f"{path} is {what}, not a .npy array; {CLASSIFY_INPUT}")
    try:
        array = np.load(path, allow_pickle=False)
    except (ValueError, OSError) as error:
        raise UsageError(f"{path} is not a .npy array numpy can read ({error}); {CLASSIFY_INPUT}") from error
    try:
        batch = as_grid_batch(array, allow_marker=True)
    except GridFormatError as error:
        raise UsageError(f"{path}: {error}") from error
    try:
        discriminator = CNNDiscriminator.from_checkpoint(args.checkpoint, device=args.device)
    except (CheckpointError, FileNotFoundError) as error:
        raise UsageError(str(error)) from error
    probs = discriminator.predict_proba(strip_marker(batch))
    predictions = probs.argmax(axis=1).tolist()
    confidences = probs.max(axis=1).tolist()
    if args.json:
        print(json.dumps({"predictions": predictions, "confidences": confidences}))
    else:
        for index, (prediction, confidence) in enumerate(zip(predictions, confidences)):
            print(f"{index}\tclass {prediction}\tconfidence {confidence:.4f}")
    return 0


BENCHMARKS = ("env", "networks", "icp", "bayes", "buffer", "actor", "robot")


def _benchmark(target: str):
    """The function that prints one benchmark's figures, imported only when asked for."""
    if target == "env":
        from common.bench.env import run
    elif target == "networks":
        from common.bench.networks import run
    elif target == "icp":
        from common.agents.icp import benchmark as run
    elif target == "bayes":
        from common.bench.bayes import run
    elif target == "buffer":
        from common.bench.buffer import run
    elif target == "actor":
        from services.actor.bench import run
    elif target == "robot":
        from common.bench.robot import run
    else:
        raise KeyError(target)
    return run


def _cmd_bench(args: argparse.Namespace) -> int:
    for target in BENCHMARKS if args.what == "all" else [args.what]:
        runner = _benchmark(target)
        print(f"## {target}")
        runner()
    return 0


def _cmd_export(args: argparse.Namespace) -> int:
    """Copy a run's checkpoints as a model: weights and metadata only, no optimiser state,
    so that the pair stays small enough to commit and loads anywhere with weights_only. A run
    that trains one network (a fixed explorer's discriminator, PPO-ICP, All-in-one) has one."""
    from common.nets.checkpoint import CheckpointError, load_checkpoint, save_checkpoint

    source, target = Path(args.checkpoints), Path(args.out)
    kinds = [kind for kind in ("explorer", "discriminator") if (source / f"{kind}.pt").is_file()]
    if not kinds:
        raise UsageError(f"no explorer.pt or discriminator.pt checkpoint in {source}")
    written = []
    for kind in kinds:
        path = source / f"{kind}.pt"
        try:
            module, meta, _ = load_checkpoint(path, kind=kind)
        except CheckpointError as error:
            raise UsageError(str(error)) from error
        meta.extra = {**meta.extra, "exported_from": str(path)}
        written.append(save_checkpoint(target / f"{kind}.pt", module, meta))
    for path in written:
        print(f"{path} ({path.stat().st_size / 1e6:.2f} MB) and {path.with_suffix('.json')}")
    return 0


def _cmd_config(args: argparse.Namespace) -> int:
    from common.config import build_config, display_floats, field_help, to_toml

    if args.fields:
        for name, default, help_text in field_help():
            print(f"{name} = {display_floats(default)!r}\n    {help_text}")
        return 0
    if args.write_presets:
        from common.config import PRESETS, preset_file_text

        folder = Path(args.write_presets)
        folder.mkdir(parents=True, exist_ok=True)
        for name in sorted(PRESETS):
            (folder / f"{name}.toml").write_text(preset_file_text(name))
        print(f"wrote {len(PRESETS)} presets to {folder}/<preset>.toml")
        return 0
    print(to_toml(build_config(args.preset, args.config, args.set), for_display=True))
    return 0


def _cmd_certs(args: argparse.Namespace) -> int:
    from common.transport.certs import main_certs

    return main_certs(args)


class DefaultsHelpFormatter(argparse.ArgumentDefaultsHelpFormatter):
    """--help shows each option's default, except where there is none to show (None, a flag's False)."""

    def _get_help_string(self, action: argparse.Action) -> str | None:
        if action.default is None or action.default is False:
            return action.help
        return super()._get_help_string(action)


def build_parser() -> argparse.ArgumentParser:
    from common.config import EpisodeConfig, EvalConfig, ObjectsConfig, WorldConfig, preset_help

    parser = argparse.ArgumentParser(prog="tandem", description=__doc__.splitlines()[0])
    commands = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    objects = commands.add_parser("objects", help="object sets")
    objects_sub = objects.add_subparsers(dest="objects_command", required=True)
    show = objects_sub.add_parser("show", help="draw a set to a PNG")
    show.add_argument("set", help="'reference' or 'generated:SEED:N'")
    show.add_argument("--out", help="PNG path (default objects-<set>.png)")
    show.set_defaults(handler=_cmd_objects)

    ev = commands.add_parser("eval", help="paired trials, reported like the paper's Table I",
                             formatter_class=DefaultsHelpFormatter)
    add_trial_arguments(ev)
    ev.add_argument("--noise", type=float, default=WorldConfig().sensor_noise, help="sensor flip probability")
    ev.add_argument("--json", help="write the summary and per-trial records here")
    ev.add_argument("--pictures", help="PNG of grids at termination (default beside --json)")
    ev.set_defaults(handler=_cmd_eval)

    sweep = commands.add_parser("sweep", help="tandem eval at several settings, one JSON each")
    sweep_sub = sweep.add_subparsers(dest="sweep_command", required=True)
    sweep_noise = sweep_sub.add_parser(
        "noise", formatter_class=DefaultsHelpFormatter,
        help="the same paired trials at each sensor noise (the paper's noise figure)",
        description="tandem eval at each of --noises, with the same options otherwise; each point's "
                    "summary and records go to OUT_DIR/<explorer>-<discriminator>-noise<noise>.json, its "
                    "pictures beside. Then: tandem plot noise-sweep OUT_DIR/*.json ...")
    add_trial_arguments(sweep_noise)
    sweep_noise.add_argument("--noises", default=",".join(f"{noise:g}" for noise in EvalConfig().sweep_noises),
                             help="comma-separated sensor flip probabilities (config: eval.sweep_noises)")
    sweep_noise.add_argument("--out-dir", help="folder of the JSON files (default runs/sweep/<explorer>-"
                                               "<discriminator>)")
    sweep_noise.set_defaults(handler=_cmd_sweep_noise)

    table = commands.add_parser("table", help="Table I in Markdown from `tandem eval --json` files, "
                                              "the paper's figures beside")
    table.add_argument("runs", nargs="+", metavar="RUN.json", help="files written by tandem eval --json")
    table.set_defaults(handler=_cmd_table)

    plot = commands.add_parser("plot", help="the paper's figures from `tandem eval --json` files, as PNG")
    plot_sub = plot.add_subparsers(dest="plot_command", required=True)
    noise_plot = plot_sub.add_parser(
        "noise-sweep", help="success, #actions (±0.1 std) and EAR (±0.2 std) against sensor noise, one line "
                            "per method (the paper's noise figure)")
    noise_plot.add_argument("runs", nargs="+", metavar="EVAL.json",
                            help="files written by tandem eval --json or tandem sweep noise, e.g. runs/sweep/*/*.json")
    noise_plot.add_argument("--out", help="PNG path (default noise-sweep.png)")
    noise_plot.set_defaults(handler=_cmd_plot)
    threshold_plot = plot_sub.add_parser(
        "threshold", help="success against #actions, one point per file labelled with the confidence "
                          "threshold its evaluation stopped at (the paper's threshold figure)")
    threshold_plot.add_argument("runs", nargs="+", metavar="EVAL.json",
                                help="files written by tandem eval --json, each model evaluated at the "
                                     "threshold it was co-trained with (--threshold)")
    threshold_plot.add_argument("--out", help="PNG path (default threshold.png)")
    threshold_plot.set_defaults(handler=_cmd_plot)
    terminations_plot = plot_sub.add_parser(
        "terminations", formatter_class=DefaultsHelpFormatter,
        help="the grid at termination of one trial per object (rows) for each file (columns), a sensor "
             "flip two methods share circled (the paper's exploration-behaviour figure)",
        description="One column per file, in the order given, one row per object: the grid the "
                    "discriminator saw when that object's trial ended, the same trial (the lowest pictured "
                    "in every file) in each column. The files are `tandem eval --json` runs with the same "
                    "--objects, --seed and --noise, so that trial t meets the same object, pose and noise "
                    "draws everywhere; only their pictured trials (the first --pictures-count) keep grids, "
                    "so give a --pictures-count that reaches every object. Noise is drawn per reading: two "
                    "methods share a flip at one cell when they read that cell at the same reading "
                    "(always so in the start walk). The first trial where the two files of --flip-pair "
                    "share such a flip, and both grids still show it (or each --flip-trial), takes its "
                    "object's row, the flip circled in red. `tandem plot terminations` prints the "
                    "trials it drew.")
    terminations_plot.add_argument("runs", nargs="+", metavar="EVAL.json",
                                   help="files written by tandem eval --json, one per method (column)")
    terminations_plot.add_argument("--flip-pair", default="1,2", metavar="I,J",
                                   help="the two files, by their place among EVAL.json (1 is the first), whose "
                                        "shared flip is circled, e.g. TANDEM's and the Edge-follower's; none: "
                                        "no flip row")
    terminations_plot.add_argument("--flip-trial", type=int, action="append", metavar="TRIAL",
                                   help="a trial whose shared flip is circled, in its object's row (repeatable, "
                                        "one per object; default: the first pictured trial that has one)")
    terminations_plot.add_argument("--out", help="PNG path (default terminations.png)")
    terminations_plot.set_defaults(handler=_cmd_plot_terminations)

    cal = commands.add_parser("calibration", help="a discriminator's calibration on held-out episodes of "
                                                  "several explorers: ECE, accuracy above the stop threshold, "
                                                  "reliability diagram", formatter_class=DefaultsHelpFormatter)
    cal.add_argument("--discriminator-checkpoint", required=True, help="discriminator.pt")
    cal.add_argument("--explorer-checkpoint", help="explorer.pt, for ppo among --explorers")
    cal.add_argument("--explorers", default="ppo,edge,not-go-back,random", help="comma-separated explorers")
    cal.add_argument("--objects", default=ObjectsConfig().set, help="'reference' or 'generated:SEED:N'")
    cal.add_argument("--noise", type=float, default=WorldConfig().sensor_noise, help="sensor flip probability")
    add_sensor_argument(cal)
    cal.add_argument("--trials", type=int, default=200, help="episodes per explorer")
    cal.add_argument("--seed", type=int, default=1, help="trial seed (tables use 0: these episodes are others)")
    cal.add_argument("--threshold", type=float, default=EpisodeConfig().confidence_threshold,
                     help="confidence that ends an episode")
    cal.add_argument("--max-actions", type=int, default=WorldConfig().max_actions,
                     help="moves after which an episode ends undecided")
    cal.add_argument("--workers", type=int, default=EvalConfig().workers, help="processes (0: all cores)")
    cal.add_argument("--bins", type=int, default=15, help="equal-width confidence bins of the ECE and diagram")
    cal.add_argument("--json", help="write the report here")
    cal.add_argument("--png", help="draw the reliability diagram here")
    cal.add_argument("--fit-temperature", metavar="OUT.pt",
                     help="fit a softmax temperature on the judged grids (temperature scaling: minimum "
                          "NLL) and write the discriminator with it here")
    cal.add_argument("--fit-on", help="explorer whose grids the temperature is fitted on (default: the first "
                                      "of --explorers)")
    cal.set_defaults(handler=_cmd_calibration)

    cl = commands.add_parser("classify", help="name the object in each grid of a .npy array",
                             formatter_class=DefaultsHelpFormatter)
    cl.add_argument("--checkpoint", required=True, help="discriminator.pt")
    cl.add_argument("file", help="a .npy array of grids, (60, 60), (N, 60, 60) or (N, 1, 60, 60), of integers "
                                 "0 (free), 63 (finger), 127 (unexplored), 255 (contact)")
    cl.add_argument("--json", action="store_true", help="print {predictions, confidences}")
    cl.add_argument("--device", default="cpu", help=DEVICE_HELP)
    cl.set_defaults(handler=_cmd_classify)

    bench = commands.add_parser("bench", help="print benchmark figures")
    bench.add_argument("what", choices=[*BENCHMARKS, "all"])
    bench.set_defaults(handler=_cmd_bench)

    export = commands.add_parser("export", help="copy a run's checkpoints as a model (weights + metadata)")
    export.add_argument("checkpoints", help="a run's checkpoint folder, e.g. runs/cpu2/checkpoints")
    export.add_argument("out", help="model folder, e.g. models/cpu2")
    export.set_defaults(handler=_cmd_export)

    config = commands.add_parser("config", help="print the resolved config as TOML")
    config.add_argument("--preset", help=preset_help())
    config.add_argument("--config", help="TOML file")
    config.add_argument("--set", action="append", default=[], help="section.field=value")
    config.add_argument("--fields", action="store_true", help="list every field with its help")
    config.add_argument("--write-presets", metavar="DIR", help="write every preset in full to DIR/<preset>.toml "
                        "(deploy/configs is made so; a test keeps it so)")
    config.set_defaults(handler=_cmd_config)

    certs = commands.add_parser("certs", help="make a development CA, TLS certificates and passwords for "
                                              "zenoh's TLS, login and access control")
    certs.add_argument("--out", default="certs", help="folder to write into (default ./certs)")
    certs.add_argument("--host", action="append", default=[],
                       help="a DNS name or IP address the router is reached at (repeatable; localhost and "
                            "127.0.0.1 are always in)")
    certs.add_argument("--days", type=int, default=365, help="validity of the certificates")
    certs.add_argument("--force", action="store_true",
                       help="replace existing certificates and passwords (an existing CA is kept)")
    certs.set_defaults(handler=_cmd_certs)

    for name, help_text in SERVICES.items():
        commands.add_parser(name, help=help_text, add_help=False)
    return parser


def _run(argv: list[str]) -> int:
    if argv and argv[0] in SERVICES:
        module = _service_module(argv[0])
        parser = argparse.ArgumentParser(prog=f"tandem {argv[0]}", description=SERVICES[argv[0]])
        module.add_arguments(parser)
        return int(module.run(parser.parse_args(argv[1:])) or 0)
    parser = build_parser()
    args = parser.parse_args(argv)
    return int(args.handler(args) or 0)


def _user_error(error: Exception) -> tuple[str, int] | None:
    """(one line, exit status) for an error the user can fix by changing the command, its files or
    its router; None for anything else, which keeps its traceback because it is a bug.

    The error classes are imported here, after the fact: a command that never loaded torch or
    zenoh does not load them only to be able to catch their errors.
    """
    from common.config import ConfigError

    if isinstance(error, (UsageError, ConfigError)):
        return str(error), 2
    if isinstance(error, FileNotFoundError):
        return (f"no such file: {error.filename}" if error.filename else str(error)), 2
    from common.nets.checkpoint import CheckpointError

    if isinstance(error, CheckpointError):  # wrong kind, object set or architecture; unreadable
        return str(error), 2
    from common.transport.security import SecurityConfigError
    from common.transport.session import RouterUnreachable

    if isinstance(error, SecurityConfigError):
        return str(error), 2
    if isinstance(error, RouterUnreachable):
        return str(error), 1
    return None


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    command = f"tandem {argv[0]}" if argv and not argv[0].startswith("-") else "tandem"
    try:
        code = _run(argv)
        sys.stdout.flush()  # a reader that went away shows here, where it is handled, not at exit
        return code
    except BrokenPipeError:
        # `tandem config | head`: the reader has all it wanted. The Python docs' recipe (signal
        # module, "Note on SIGPIPE"): point stdout at /dev/null, as Python flushes it again at exit.
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
        return 1
    except Exception as error:
        found = _user_error(error)
        if found is None:
            raise
        message, code = found
        print(f"{command}: error: {message}", file=sys.stderr)
        return code


if __name__ == "__main__":
    sys.exit(main())
