"""`tandem table` and `tandem plot`: the paper's Table I in Markdown and its figures as PNG, from
`tandem eval --json` files, the paper's figures beside ours."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from common.evaluation.options import UsageError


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


def format_noise(noise: float) -> str:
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
            f"| {label} | {format_noise(noise)} | {summary['trials']} "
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


def cmd_table(args: argparse.Namespace) -> int:
    print(table_markdown(_read_eval_files(args.runs)))
    return 0


def cmd_plot(args: argparse.Namespace) -> int:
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


def cmd_plot_terminations(args: argparse.Namespace) -> int:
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
