"""The paper's figures from `tandem eval --json` summaries (`tandem plot ...`).

- `noise_sweep_figure`: success rate, #actions and EAR against sensor noise, one line per method,
  as the paper's noise figure (#actions shaded ±0.1 std, EAR ±0.2 std).
- `threshold_figure`: success rate against #actions, one point per evaluation labelled with the
  confidence threshold it stopped at, as the paper's threshold figure.

The summaries are grouped into methods by what was evaluated (explorer, discriminator, their
checkpoints, ...); each method is named by a function the caller gives, so that the figures use
the same names as `tandem table`.
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable
from pathlib import Path

import numpy as np

from common.evaluation.trials import trial_ears

# What makes two evaluations the same method on a noise sweep: everything but the noise (and the
# trial count and seed, which a sweep keeps the same; the title says when they differ).
NOISE_SWEEP_FIELDS = ("explorer", "discriminator", "explorer_checkpoint", "discriminator_checkpoint", "objects",
                      "threshold", "max_actions", "stochastic", "escape_loops", "discriminator_options")
# On the threshold figure each threshold is a model of its own, co-trained at that threshold:
# the checkpoints differ within a method, the noise does not.
THRESHOLD_FIELDS = ("explorer", "discriminator", "objects", "noise", "max_actions", "stochastic", "escape_loops",
                    "discriminator_options")

ACTIONS_BAND = 0.1  # the paper's noise figure shades #actions ±0.1 std
EAR_BAND = 0.2  # and EAR ±0.2 std


class FigureError(ValueError):
    """Summaries that do not make the figure asked for (two files for one point, ...)."""


def _field_text(name: str, value) -> str:
    """What tells a method apart in its legend entry, short: 'discriminator models/fixed-edge'."""
    if name == "noise":
        return f"noise {100 * float(value):g}%"
    if name.endswith("_checkpoint"):
        kind = name.removesuffix("_checkpoint")
        if value is None:
            return f"no {kind} checkpoint"
        path = Path(str(value))  # models/x/discriminator.pt says no more than models/x
        return f"{kind} {path.parent if path.name == f'{kind}.pt' and str(path.parent) != '.' else path}"
    if isinstance(value, dict):
        return f"{name} {json.dumps(value, sort_keys=True)}"
    return f"{name.replace('_', ' ')} {value}"


def group_runs(summaries: list[dict], fields: tuple[str, ...], name: Callable[[dict], str]) -> dict[str, list[dict]]:
    """The summaries of each method together, methods in order of first appearance, each named by
    `name(summary)`. Methods that get one name (e.g. TANDEM with two different checkpoints) have
    what tells them apart appended to it."""
    groups: dict[str, list[dict]] = {}
    for summary in summaries:
        key = json.dumps([summary.get(field) for field in fields], sort_keys=True, default=str)
        groups.setdefault(key, []).append(summary)
    names = {key: name(members[0]) for key, members in groups.items()}
    named: dict[str, list[dict]] = {}
    for key, members in groups.items():
        label = names[key]
        rivals = [other for other, other_label in names.items() if other_label == label]
        if len(rivals) > 1:
            differing = [field for field in fields
                         if len({json.dumps(groups[other][0].get(field), sort_keys=True, default=str)
                                 for other in rivals}) > 1]
            label += ", " + ", ".join(_field_text(field, members[0].get(field)) for field in differing)
        named[label] = members
    return named


def ear_std(summary: dict) -> float:
    """The per-trial std of the effective action rate: from the trial records when the file keeps
    them, else the summary's own `ear_std` (files from before it had one have records)."""
    records = summary.get("records")
    if records:
        return float(trial_ears([r["actions"] for r in records], [r["explored"] for r in records]).std())
    return float(summary.get("ear_std", math.nan))


def _where(summary: dict) -> str:
    return summary.get("_path", "a summary")


def _points(members: list[dict], by: str, label: str) -> list[dict]:
    """The members sorted by `by`; two of one value are refused (which one would the line show?)."""
    ordered = sorted(members, key=lambda s: float(s[by]))
    for first, second in zip(ordered, ordered[1:]):
        if float(first[by]) == float(second[by]):
            raise FigureError(f"{label}: two evaluations at {by} {float(first[by]):g} "
                              f"({_where(first)} and {_where(second)}); give one per point")
    return ordered


def _counts(summaries: list[dict], key: str) -> str:
    """The values of `key` among the summaries, e.g. '200' or '200, 1000' (numbers in order)."""
    values = {summary.get(key) for summary in summaries}
    numeric = all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in values)
    return ", ".join(str(v) for v in sorted(values, key=float if numeric else str))


def _checkpoint_lines(groups: dict[str, list[dict]]) -> list[str]:
    """Which weights each method used: a pair's name alone does not say (the Edge-follower row's
    discriminator may be TANDEM's)."""
    lines = []
    for label, members in groups.items():
        parts = []
        for kind in ("explorer", "discriminator"):
            checkpoints = sorted({str(s[f"{kind}_checkpoint"]) for s in members if s.get(f"{kind}_checkpoint")})
            if checkpoints:
                parts.append(f"{kind} {', '.join(checkpoints)}")
        if parts:
            lines.append(f"{label}: {'; '.join(parts)}")
    return lines


def _legend_columns(groups: dict) -> int:
    """As many legend entries side by side as fit the figure's width (about 170 characters)."""
    longest = max(len(label) for label in groups)
    return max(1, min(len(groups), 3, 170 // (longest + 8)))


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def noise_sweep_figure(summaries: list[dict], name: Callable[[dict], str]):
    """Three panels against sensor noise (%): success rate; #actions, mean with ±0.1 std shaded;
    EAR, mean with ±0.2 std shaded. One line per method."""
    if not summaries:
        raise FigureError("no evaluations to draw")
    groups = group_runs(summaries, NOISE_SWEEP_FIELDS, name)
    plt = _pyplot()
    figure, axes = plt.subplots(1, 3, figsize=(13, 4.4), layout="constrained")
    success_axis, actions_axis, ear_axis = axes
    for label, members in groups.items():
        points = _points(members, "noise", label)
        noise = np.array([100 * float(s["noise"]) for s in points])
        success = np.array([float(s["success_rate"]) for s in points])
        actions = np.array([float(s["actions_mean"]) for s in points])
        actions_spread = ACTIONS_BAND * np.array([float(s["actions_std"]) for s in points])
        ear = np.array([float(s["ear_mean"]) for s in points])
        ear_spread = EAR_BAND * np.array([ear_std(s) for s in points])
        (line,) = success_axis.plot(noise, success, marker="o", label=label)
        colour = line.get_color()
        actions_axis.plot(noise, actions, marker="o", color=colour)
        actions_axis.fill_between(noise, actions - actions_spread, actions + actions_spread, color=colour, alpha=0.2,
                                  linewidth=0)
        ear_axis.plot(noise, ear, marker="o", color=colour)
        if np.isfinite(ear_spread).all():  # a file without records or ear_std has no band
            ear_axis.fill_between(noise, ear - ear_spread, ear + ear_spread, color=colour, alpha=0.2, linewidth=0)
    success_axis.set_title("Success rate")
    actions_axis.set_title(f"#Actions (±{ACTIONS_BAND:g} std shaded)")
    ear_axis.set_title(f"Effective action rate (±{EAR_BAND:g} std shaded)")
    for axis in axes:
        axis.set_xlabel("sensor noise (%)")
        axis.grid(True, alpha=0.3)
    title = [f"Sensor noise sweep: objects {_counts(summaries, 'objects')}, {_counts(summaries, 'trials')} trials "
             f"per point, seed {_counts(summaries, 'seed')}", *_checkpoint_lines(groups)]
    figure.suptitle("\n".join(title), fontsize=9)
    figure.legend(loc="outside lower center", ncol=_legend_columns(groups), frameon=False)
    figure.groups = groups  # what was drawn, for a caller (and a test) to read
    return figure


def threshold_figure(summaries: list[dict], name: Callable[[dict], str]):
    """Success rate against mean #actions, one point per evaluation, each labelled with the
    confidence threshold it stopped at; the points of one method joined in threshold order."""
    if not summaries:
        raise FigureError("no evaluations to draw")
    groups = group_runs(summaries, THRESHOLD_FIELDS, name)
    plt = _pyplot()
    figure, axis = plt.subplots(figsize=(6.4, 4.8), layout="constrained")
    for label, members in groups.items():
        points = sorted(members, key=lambda s: float(s["threshold"]))
        actions = [float(s["actions_mean"]) for s in points]
        success = [float(s["success_rate"]) for s in points]
        (line,) = axis.plot(actions, success, marker="o", label=label)
        for x, y, summary in zip(actions, success, points):
            axis.annotate(f"{float(summary['threshold']):g}", (x, y), textcoords="offset points", xytext=(6, 6),
                          fontsize=8, bbox={"boxstyle": "round,pad=0.2", "facecolor": "white",
                                            "edgecolor": line.get_color()})
    axis.set_xlabel("#actions (mean)")
    axis.set_ylabel("success rate")
    axis.grid(True, alpha=0.3)
    axis.legend(fontsize=8)
    axis.margins(x=0.12, y=0.1)  # room for the labels of the outermost points
    noises = ", ".join(f"{100 * float(n):g}%" for n in sorted({float(s["noise"]) for s in summaries}))
    axis.set_title(f"Confidence threshold\nobjects {_counts(summaries, 'objects')}, noise {noises}, "
                   f"{_counts(summaries, 'trials')} trials per point", fontsize=9)
    figure.groups = groups
    return figure


def save_figure(figure, path: Path) -> Path:
    plt = _pyplot()
    path.parent.mkdir(parents=True, exist_ok=True)
    figure.savefig(path, dpi=100)
    plt.close(figure)
    return path
