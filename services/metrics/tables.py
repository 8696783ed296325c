"""The metrics summary as tables (`services.metrics.summary`): rich renderables for the live view,
plain text for ``--once``, and `fmt`, the short cell every table and the progress line use.
"""

from __future__ import annotations

import io
import time
from typing import Any


def fmt(value: Any, kind: str = "") -> str:
    """A short cell; '-' for missing values."""
    if value is None:
        return "-"
    if isinstance(value, bool):
        return "yes" if value else "no"
    if isinstance(value, (int, float)):
        if kind == "pct":
            return f"{100 * value:.1f}%"
        if kind == "int":
            return f"{int(round(value)):,}"
        if kind == "rate":
            return f"{value:,.1f}" if abs(value) < 1000 else f"{value:,.0f}"
        if float(value).is_integer() and abs(value) < 1e15:
            return f"{int(value):,}"
        if abs(value) >= 100:
            return f"{value:,.1f}"
        return f"{value:.4g}"
    if isinstance(value, dict):
        return ", ".join(f"{k}={fmt(v)}" for k, v in value.items()) or "-"
    return str(value)


def _version_cell(entry: dict[str, Any]) -> str:
    if entry.get("actors_min") is None:
        return "-"
    low, high = fmt(entry["actors_min"], "int"), fmt(entry.get("actors_max"), "int")
    return low if low == high else f"{low}..{high}"


def build_tables(summary: dict[str, Any], run: str = "", endpoint: str = "") -> Any:
    """A rich renderable: overview, learners and versions, one row per service, rejections."""
    from rich.columns import Columns
    from rich.console import Group
    from rich.table import Table

    actors, buffer, versions = summary["actors"], summary["buffer"], summary["versions"]
    title = "tandem"
    if run:
        title += f" run {run!r}"
    if endpoint:
        title += f" via {endpoint}"
    title += time.strftime("  %H:%M:%S")

    overview = Table(title=title, title_justify="left", show_header=True, header_style="bold")
    for column in ("actors", "envs", "steps/s", "eps/s", "success", "ep length"):
        overview.add_column(column, justify="right")
    overview.add_row(
        fmt(actors.get("alive"), "int"), fmt(actors.get("envs"), "int"), fmt(actors.get("steps_per_s"), "rate"),
        fmt(actors.get("episodes_per_s"), "rate"), fmt(actors.get("success_rate"), "pct"),
        fmt(actors.get("episode_length"), "rate"),
    )
    overview.caption = "success, ep length: last 100 episodes"
    overview.caption_justify = "left"

    store = Table(show_header=True, header_style="bold", title="buffer", title_justify="left")
    for column in ("grids", "fill", "inserts/s", "samples/s", "segments"):
        store.add_column(column, justify="right")
    size = fmt(buffer.get("size"), "int")
    if buffer.get("capacity") is not None:
        size += f" / {fmt(buffer['capacity'], 'int')}"
    store.add_row(size, fmt(buffer.get("fill"), "pct"), fmt(buffer.get("inserts_per_s"), "rate"),
                  fmt(buffer.get("samples_per_s"), "rate"), fmt(buffer.get("segments_queued"), "int"))

    learners = Table(show_header=True, header_style="bold", title="learners and weights", title_justify="left")
    for column in ("learner", "alive", "loss", "accuracy", "updates/s", "updates", "version",
                   "actors use", "lag"):
        learners.add_column(column, justify="right" if column != "learner" else "left")
    for kind in ("discriminator", "explorer"):
        learner = summary["learners"].get(kind) or {}
        entry = versions.get(kind, {})
        loss = fmt(learner.get("loss"))
        if kind == "explorer" and learner.get("value_loss") is not None:
            loss += f" (v {fmt(learner['value_loss'])})"
        learners.add_row(
            f"{kind} {learner.get('id') or ''}".strip(), fmt(learner.get("alive")) if learner else "-", loss,
            fmt(learner.get("accuracy"), "pct"), fmt(learner.get("updates_per_s"), "rate"),
            fmt(learner.get("updates"), "int"), fmt(entry.get("published"), "int"), _version_cell(entry),
            fmt(entry.get("lag"), "int"),
        )

    evaluator = summary.get("evaluator")
    greedy = None
    if evaluator:
        greedy = Table(show_header=True, header_style="bold", title_justify="left",
                       title="greedy evaluation (fixed seed, newest weights)")
        for column in ("success", "actions", "explored", "explorer v", "discriminator v", "at minute", "trials",
                       "evaluations", "state"):
            greedy.add_column(column, justify="right" if column != "state" else "left")
        actions = fmt(evaluator.get("greedy_actions"), "rate")
        if evaluator.get("greedy_actions_std") is not None:
            actions += f" ± {fmt(evaluator['greedy_actions_std'], 'rate')}"
        elapsed = evaluator.get("elapsed_s")
        state = evaluator.get("state") or "-"
        if evaluator.get("evaluating_for_s") is not None:
            state += f" ({fmt(evaluator['evaluating_for_s'], 'int')} s)"
        greedy.add_row(
            fmt(evaluator.get("greedy_success"), "pct"), actions, fmt(evaluator.get("greedy_explored"), "rate"),
            fmt(evaluator.get("explorer_version"), "int"), fmt(evaluator.get("discriminator_version"), "int"),
            fmt(None if elapsed is None else elapsed / 60.0, "rate"), fmt(evaluator.get("trials"), "int"),
            fmt(evaluator.get("evaluations"), "int"), state,
        )

    services = Table(show_header=True, header_style="bold", title="services", title_justify="left")
    for column in ("service", "id", "alive", "age s", "uptime s", "key figures", "rejected"):
        services.add_column(column, justify="left" if column in ("service", "id", "key figures") else "right")
    for row in summary["services"]:
        services.add_row(
            row["service"], row["id"], fmt(row["alive"]), fmt(row["age_s"]), fmt(row["uptime_s"], "int"),
            _key_figures(row), fmt(sum(row["rejected"].values()) if row["rejected"] else None, "int"),
        )
    for member in summary.get("alive") or []:
        service, _, ident = member.partition("/")
        if not any(r["service"] == service and r["id"] == ident for r in summary["services"]):
            services.add_row(service, ident, "yes", "-", "-", "(no metrics yet)", "-")

    parts = [Columns([overview, store], padding=(0, 4)), learners, *([greedy] if greedy is not None else []),
             services]
    nonzero = [(name, {k: v for k, v in values.items() if v})
               for group in (summary["rejected"], summary.get("dropped") or {}, summary.get("errors") or {})
               for name, values in group.items()]
    watcher = summary.get("watcher") or {}
    nonzero.append(("(received here)", {k: v for k, v in (("messages rejected", watcher.get("rejected")),
                                                           ("fields left out", watcher.get("invalid_fields"))) if v}))
    nonzero = [(name, values) for name, values in nonzero if values]
    if nonzero:
        problems = Table(show_header=True, header_style="bold", title="rejected / dropped / errors (non-zero counters)",
                         title_justify="left")
        problems.add_column("service")
        problems.add_column("counters")
        for name, values in nonzero:
            problems.add_row(name, fmt(values))
        parts.append(problems)
    return Group(*parts)


def _key_figures(row: dict[str, Any]) -> str:
    role = row["role"]
    if role == "actor":
        items = [("envs", row.get("envs"), "int"), ("steps/s", row.get("steps_per_s"), "rate"),
                 ("eps/s", row.get("episodes_per_s"), "rate"), ("success", row.get("success_rate"), "pct"),
                 ("length", row.get("episode_length"), "rate"), ("explorer v", row.get("explorer_version"), "int"),
                 ("discriminator v", row.get("discriminator_version"), "int")]
    elif role == "buffer":
        items = [("size", row.get("size"), "int"), ("fill", row.get("fill"), "pct"),
                 ("inserts/s", row.get("inserts_per_s"), "rate"), ("samples/s", row.get("samples_per_s"), "rate"),
                 ("segments", row.get("segments_queued"), "int")]
    elif role.startswith("learner"):
        items = [("v", row.get("version"), "int"), ("loss", row.get("loss"), ""),
                 ("acc", row.get("accuracy"), "pct"), ("updates/s", row.get("updates_per_s"), "rate")]
    elif role == "evaluator":
        items = [("greedy success", row.get("greedy_success"), "pct"), ("actions", row.get("greedy_actions"), "rate"),
                 ("explorer v", row.get("explorer_version"), "int"),
                 ("discriminator v", row.get("discriminator_version"), "int"),
                 ("evaluations", row.get("evaluations"), "int")]
    else:
        return ""
    return "  ".join(f"{name} {fmt(value, kind)}" for name, value, kind in items if value is not None)


def render_text(summary: dict[str, Any], run: str = "", endpoint: str = "", width: int = 160) -> str:
    """The tables as plain text (no colours, no live updates)."""
    from rich.console import Console

    buffer = io.StringIO()
    console = Console(file=buffer, width=width, color_system=None, force_terminal=False, highlight=False)
    console.print(build_tables(summary, run, endpoint))
    return buffer.getvalue()
