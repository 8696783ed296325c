"""The paper's figures from `tandem eval --json` summaries (`tandem plot ...`).

- `noise_sweep_figure`: success rate, #actions and EAR against sensor noise, one line per method,
  as the paper's noise figure (#actions shaded ±0.1 std, EAR ±0.2 std).
- `threshold_figure`: success rate against #actions, one point per evaluation labelled with the
  confidence threshold it stopped at, as the paper's threshold figure.
- `terminations_figure`: the grid at termination of one trial per object (rows) for each method
  (columns), the same trial for every method, with a sensor flip that two methods read at the
  same cell circled in both, as the paper's exploration-behaviour figure.

The summaries are grouped into methods by what was evaluated (explorer, discriminator, their
checkpoints, ...); each method is named by a function the caller gives, so that the figures use
the same names as `tandem table`.
"""

from __future__ import annotations

import json
import math
import textwrap
from collections.abc import Callable
from pathlib import Path

import numpy as np

from common.evaluation.trials import PICTURE_COLOURS, trial_ears
from common.sim.grid import CONTACT, CURRENT, FREE, grid_from_text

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


# Two files of the terminations figure are two methods when any of these differ (the noise, seed
# and object set must not: the trials would not be paired).
TERMINATION_FIELDS = NOISE_SWEEP_FIELDS
PAIRED_FIELDS = ("objects", "seed", "noise")
SHARED_FLIP_COLOUR = (0.9, 0.0, 0.0)
OTHER_FLIP_COLOUR = (1.0, 0.6, 0.0)


def pictured_trials(summary: dict) -> dict[int, dict]:
    """trial -> record, for the trials whose record keeps its grid at termination (`final_grid`)."""
    return {int(r["trial"]): r for r in summary.get("records") or [] if r.get("final_grid") is not None}


def _flips(record: dict) -> list[tuple[int, int, int, int]]:
    return [tuple(int(v) for v in flip) for flip in record.get("flips") or []]


def standing_flips(record: dict) -> list[tuple[int, int, int, int]]:
    """The flipped readings the grid at termination still shows: the cell holds what the flip
    read (contact, or free / the finger), so no later reading of it was right. One per cell,
    the last flip there."""
    grid = grid_from_text(record["final_grid"])
    last = {}
    for flip in _flips(record):
        last[(flip[1], flip[2])] = flip
    shown = []
    for (row, col), flip in sorted(last.items(), key=lambda item: item[1][0]):
        value = grid[row, col]
        if (value == CONTACT) == bool(flip[3]) and value in (CONTACT, FREE, CURRENT):
            shown.append(flip)
    return shown


def shared_flips(first: dict, second: dict) -> list[tuple[int, int, int, int]]:
    """The flips two records of one trial share (one draw: same reading index, same cell) that
    both grids at termination still show, in reading order."""
    theirs = set(standing_flips(second))
    return [flip for flip in standing_flips(first) if flip in theirs]


def find_shared_flip(first: dict, second: dict, trials: list[int]) -> tuple[int, tuple] | None:
    """(trial, flip): the first of `trials` in which both summaries' records share a flip that both
    grids still show (`shared_flips`); None when none does."""
    mine, theirs = pictured_trials(first), pictured_trials(second)
    for trial in trials:
        if trial in mine and trial in theirs:
            flips = shared_flips(mine[trial], theirs[trial])
            if flips:
                return trial, flips[0]
    return None


def _check_paired(summaries: list[dict]) -> None:
    for field in PAIRED_FIELDS:
        values = {json.dumps(s.get(field)) for s in summaries}
        if len(values) > 1:
            raise FigureError(f"the files differ in {field} ({', '.join(sorted(values))}): their trials are not "
                              f"paired; evaluate every method with the same --objects, --seed and --noise")


def termination_rows(summaries: list[dict], flip_pair: tuple[int, int] | None = (0, 1),
                     flip_trials: list[int] | None = None) -> dict:
    """What the terminations figure draws: `rows`, (object, trial) in object order, the lowest
    trial of each object pictured in every file; `missing`, objects some file's records have
    but no trial pictured in every file shows; `flips`, [(trial, flip)] for the two files of
    `flip_pair` (indices): for each of `flip_trials`, or else for the first common trial that
    has one, the first flip both read at the same cell and still show. A flip's trial takes its
    object's row."""
    if not summaries:
        raise FigureError("no evaluations to draw")
    _check_paired(summaries)
    pictured = [pictured_trials(s) for s in summaries]
    for summary, trials in zip(summaries, pictured):
        if not trials:
            raise FigureError(f"{_where(summary)} keeps no grids at termination: evaluate again with --json "
                              f"(its pictured trials, --pictures-count, keep theirs)")
    common = sorted(set.intersection(*(set(trials) for trials in pictured)))
    for trial in common:
        objects = {int(trials[trial]["object"]) for trials in pictured}
        if len(objects) > 1:
            raise FigureError(f"trial {trial} is of objects {sorted(objects)} in different files: not paired trials")
    first_trial: dict[int, int] = {}
    for trial in common:
        first_trial.setdefault(int(pictured[0][trial]["object"]), trial)
    flips: list[tuple[int, tuple]] = []
    if flip_pair is not None:
        first, second = flip_pair
        if not (0 <= first < len(summaries) and 0 <= second < len(summaries)) or first == second:
            raise FigureError(f"the flip pair names two of the {len(summaries)} files given")
        for trial in flip_trials or []:
            if trial not in common:
                raise FigureError(f"trial {trial} is not pictured in every file (pictured in all: "
                                  f"{common[0]}..{common[-1]})" if common else "no trial is pictured in every file")
            shared = shared_flips(pictured[first][trial], pictured[second][trial])
            if not shared:
                raise FigureError(f"in trial {trial}, {_where(summaries[first])} and {_where(summaries[second])} "
                                  f"share no flipped reading that both grids still show")
            flips.append((trial, shared[0]))
        if not flip_trials:
            found = find_shared_flip(summaries[first], summaries[second], common)
            flips = [found] if found is not None else []
        objects = [int(pictured[0][trial]["object"]) for trial, _ in flips]
        if len(set(objects)) < len(objects):
            raise FigureError(f"the flip trials {', '.join(str(t) for t, _ in flips)} are of objects {objects}: "
                              f"one row per object, so one flip trial per object")
        for obj, (trial, _) in zip(objects, flips):
            first_trial[obj] = trial
    seen = {int(r["object"]) for s in summaries for r in s.get("records") or []}
    return {"rows": sorted(first_trial.items()), "missing": sorted(seen - set(first_trial)), "flips": flips}


def _circle(axis, row: int, col: int, colour, radius: float, width: float) -> None:
    from matplotlib.patches import Circle

    axis.add_patch(Circle((col, row), radius, fill=False, edgecolor=colour, linewidth=width))


def terminations_figure(summaries: list[dict], name: Callable[[dict], str], flip_pair: tuple[int, int] | None = (0, 1),
                        flip_trials: list[int] | None = None):
    """One column per summary (method), one row per object: the grid at termination of that
    object's trial (`termination_rows`), the same trial in every column, titled with the
    prediction and #actions. Each flip the `flip_pair` share (`termination_rows`) is circled in
    red wherever a method read that same flip and still shows it; other flips a grid still shows
    are circled thin in orange. `figure.rows`, `figure.flips`, `figure.missing` and
    `figure.methods` say what was drawn."""
    layout = termination_rows(summaries, flip_pair, flip_trials)
    groups = group_runs(summaries, TERMINATION_FIELDS, name)
    for label, members in groups.items():
        if len(members) > 1:
            raise FigureError(f"{_where(members[0])} and {_where(members[1])} are one method ({label}); give each "
                              f"method once")
    methods = list(groups)
    rows, flips = layout["rows"], layout["flips"]
    circled = dict(flips)
    if not rows:
        raise FigureError("no trial is pictured in every file")
    pictured = [pictured_trials(s) for s in summaries]
    plt = _pyplot()
    from matplotlib.lines import Line2D
    from matplotlib.patches import Patch

    colours = np.zeros((256, 3))
    for value, (_, colour) in PICTURE_COLOURS.items():
        colours[value] = colour
    columns = len(summaries)
    figure, axes = plt.subplots(len(rows), columns, figsize=(1.9 * columns + 0.6, 2.05 * len(rows) + 1.6),
                                squeeze=False, layout="constrained")
    for row_index, (obj, trial) in enumerate(rows):
        for column, trials in enumerate(pictured):
            axis = axes[row_index, column]
            record = trials[trial]
            axis.imshow(colours[grid_from_text(record["final_grid"])], interpolation="nearest")
            axis.set_xticks([])
            axis.set_yticks([])
            shared = trial in circled
            for other in standing_flips(record):
                if shared and other == circled[trial]:
                    _circle(axis, other[1], other[2], SHARED_FLIP_COLOUR, 2.6, 1.6)
                else:
                    _circle(axis, other[1], other[2], OTHER_FLIP_COLOUR, 1.8, 0.9)
            mark = "ok" if record["success"] else "WRONG"
            axis.set_title(f"-> {record['prediction']} ({mark}), {record['actions']} actions", fontsize=7,
                           color="black" if record["success"] else (0.75, 0.0, 0.0))
            if row_index == 0:
                axis.annotate(methods[column], (0.5, 1.0), xytext=(0, 16), xycoords="axes fraction",
                              textcoords="offset points", ha="center", va="bottom", fontsize=8, weight="bold",
                              wrap=True)
            if column == 0:
                axis.set_ylabel(f"object {obj}\ntrial {trial}" + ("\n(shared flip)" if shared else ""), fontsize=8)
    title = [f"Grids at termination, one trial per object, the same trial in every column: objects "
             f"{_counts(summaries, 'objects')}, noise {100 * float(summaries[0]['noise']):g}%, seed "
             f"{_counts(summaries, 'seed')}"]
    if flip_pair is not None:
        first, second = flip_pair
        pair = f"{methods[first]} and {methods[second]}"
        for trial, (reading, row, col, contact) in flips:
            where = "in the start walk" if reading < int(pictured[first][trial].get("start_readings") or 0) else \
                "after the start walk"
            title.append(f"red circle: the flipped reading {pair} share in trial {trial} (reading {reading}, {where}, "
                         f"cell ({row}, {col}) read {'contact' if contact else 'free'})")
        if not flips:
            title.append(f"no pictured trial has a flip that {pair} share and still show")
    if layout["missing"]:
        title.append(f"objects without a trial pictured in every file: {', '.join(map(str, layout['missing']))}")
    title.extend(_checkpoint_lines(groups))
    width = max(50, int(15 * figure.get_figwidth()))  # characters of 8 pt text across the figure
    figure.suptitle("\n".join(textwrap.fill(line, width, subsequent_indent="  ") for line in title), fontsize=8)
    handles = [Patch(facecolor=colour, edgecolor="0.3", label=label) for label, colour in PICTURE_COLOURS.values()]
    handles.append(Line2D([], [], marker="o", linestyle="", markerfacecolor="none", markeredgecolor=SHARED_FLIP_COLOUR,
                          markersize=9, markeredgewidth=1.6, label="flip the pair share (same reading, same cell)"))
    handles.append(Line2D([], [], marker="o", linestyle="", markerfacecolor="none", markeredgecolor=OTHER_FLIP_COLOUR,
                          markersize=6, markeredgewidth=0.9, label="other flip still shown"))
    figure.legend(handles=handles, loc="outside lower center", ncol=len(handles) if columns > 3 else 3, fontsize=8,
                  frameon=False)
    figure.rows, figure.flips, figure.missing, figure.methods = rows, flips, layout["missing"], methods
    return figure


def save_figure(figure, path: Path) -> Path:
    plt = _pyplot()
    path.parent.mkdir(parents=True, exist_ok=True)
    figure.savefig(path, dpi=100)
    plt.close(figure)
    return path
