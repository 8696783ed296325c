"""`tandem metrics`: a live table of every service's metrics, from any machine that reaches the router.

It subscribes to ``tandem/<run>/metrics/**`` (a ring channel: only the newest messages matter),
watches the liveliness tokens ``tandem/<run>/alive/**`` and the weight versions the live weights
servers confirm (a notice alone is never shown), and shows:

* actors and envs alive, env steps/s and episodes/s summed over actors, success rate and
  episode length over the actors' last 100 episodes;
* the buffer's fill and its sample and insert rates;
* each learner's loss, accuracy and updates/s;
* weight versions: what each learner published, what the actors use, and the policy lag;
* the evaluator's last greedy evaluation: success, actions, explored cells, the weight versions
  it evaluated and the run's minutes when it began;
* every rejected-message counter any service reports.

Values are read by the names that each service's record in `common.transport.metrics_schema`
declares, one name per value; what a service has not sent yet reads '-'. A received field that
its record does not declare, or one of the wrong type, is left out when the message is decoded,
logged and counted (``watcher.invalid_fields`` in the summary); the rest of the message is used.
Rates are the services' own (``steps_per_s``, ``insert_rate``, ``updates_per_s``...); where one
is null, it is derived from the counter beside it between two messages.

    tandem metrics --connect tcp/HOST:7447 --run NAME              # live table, Ctrl-C to quit
    tandem metrics --run NAME --once --seconds 5 --json             # one snapshot for scripts

`summarize(latest)` is a pure function from the latest metrics per (service, id) to the rows
shown, so it is tested without any network.
"""

from __future__ import annotations

import argparse
import collections
import io
import json
import logging
import math
import signal
import sys
import threading
import time
from collections.abc import Iterable, Mapping
from typing import Any

from common.transport import metrics_schema
from common.transport.membership import MembershipWatcher
from common.transport.pubsub import QueueSubscriber
from common.transport.session import RateLimitedLog, open_client
from common.transport.weights_client import WeightsClient
from common.transport.wire import WEIGHT_KINDS, Keys, Metrics
from services.base import add_common_arguments, config_from_args, configure_logging

log = logging.getLogger("tandem.metrics")

RATE_WINDOW_S = 15.0  # counters are differenced over about this long
STALE_AFTER_S = 15.0  # without liveliness information, older metrics are not counted
EPISODE_WINDOW = 100  # actors report success and length over their last 100 episodes

# What the table shows, by the names each service's record in common.transport.metrics_schema
# declares: {the summary's name: the declared field (a dotted path into a nested record)}.
# `paths` checks every name against the record, so a renamed field fails here, not as a '-'.
ACTOR_FIELDS: dict[str, str] = metrics_schema.ACTOR.paths(
    envs="envs", steps_per_s="steps_per_s", episodes_per_s="episodes_per_s", env_steps="env_steps",
    episodes="episodes", success_rate="success_rate", episode_length="episode_length", window="episode_window",
    grids="grids_published", segments="segments_published", explorer_version="explorer_version",
    discriminator_version="discriminator_version",
)
BUFFER_FIELDS: dict[str, str] = metrics_schema.BUFFER.paths(
    size="size", capacity="capacity", fill="fill", inserts_per_s="insert_rate", samples_per_s="sample_rate",
    inserted="inserted_total", sampled="limiter.samples", segments_queued="segment_queue.size",
    segments_in="segment_queue.put_total", segments_out="segment_queue.taken_segments",
)
# Both learners fill the same columns; what one of them does not have reads '-'.
LEARNER_COLUMNS = ("version", "loss", "accuracy", "train_accuracy", "policy_loss", "value_loss", "entropy",
                   "updates_per_s", "updates", "env_steps")
LEARNER_DISCRIMINATOR_FIELDS: dict[str, str] = metrics_schema.LEARNER_DISCRIMINATOR.paths(
    version="version", loss="loss", accuracy="holdout_accuracy", train_accuracy="train_accuracy",
    updates_per_s="updates_per_s", updates="updates",
)
LEARNER_EXPLORER_FIELDS: dict[str, str] = metrics_schema.LEARNER_EXPLORER.paths(
    version="version", loss="policy_loss", policy_loss="policy_loss", value_loss="value_loss", entropy="entropy",
    updates_per_s="updates_per_s", updates="updates", env_steps="env_steps",
)
EVALUATOR_FIELDS: dict[str, str] = metrics_schema.EVALUATOR.paths(**{name: name for name in (
    "greedy_success", "greedy_actions", "greedy_actions_std", "greedy_explored", "explorer_version",
    "discriminator_version", "elapsed_s", "evaluations", "trials", "seed", "eval_seconds", "evaluating_for_s",
)})
UPTIME = metrics_schema.UPTIME.name

# Counters differenced into rates when a service's own rate is null (its first message).
ACTOR_RATES = {"steps_per_s": "env_steps", "episodes_per_s": "episodes"}
BUFFER_RATES = {"inserts_per_s": "inserted", "samples_per_s": "sampled"}
LEARNER_RATES = {"updates_per_s": "updates"}

# role -> (the fields read, the rates derived)
ROLE_FIELDS: dict[str, tuple[dict[str, str], dict[str, str]]] = {
    "actor": (ACTOR_FIELDS, ACTOR_RATES),
    "buffer": (BUFFER_FIELDS, BUFFER_RATES),
    "learner_discriminator": (LEARNER_DISCRIMINATOR_FIELDS, LEARNER_RATES),
    "learner_explorer": (LEARNER_EXPLORER_FIELDS, LEARNER_RATES),
    "evaluator": (EVALUATOR_FIELDS, {}),
}


# --------------------------------------------------------------------------------------------
# Pure helpers


def role_of(service: str) -> str:
    """'actor', 'buffer', 'learner_discriminator', 'learner_explorer', 'router', 'evaluator' for a
    service with a declared metrics record ('-' and '_' alike), 'other' for any other name."""
    name = service.lower().replace("_", "-")
    return name.replace("-", "_") if name in metrics_schema.RECORDS else "other"


def flatten(fields: Any, prefix: str = "", depth: int = 0) -> dict[str, Any]:
    """Nested dicts as one dict with dotted keys; lists and scalars are leaves."""
    out: dict[str, Any] = {}
    if not isinstance(fields, Mapping) or depth > 16:
        return out
    for key, value in fields.items():
        name = f"{prefix}{key}"
        if isinstance(value, Mapping):
            out.update(flatten(value, f"{name}.", depth + 1))
        else:
            out[name] = value
    return out


def number(value: Any) -> float | None:
    """A finite float from an int or float (not a bool); None for anything else."""
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        return None
    value = float(value)
    return value if math.isfinite(value) else None


def _value(flat: Mapping[str, Any], path: str) -> float | None:
    """The number at a declared (dotted) path of flattened fields; None when absent or null."""
    return number(flat.get(path))


def _entry(value: Any) -> tuple[dict[str, Any], float | None, float | None]:
    """(fields, sender time, local receive time) of one `latest` value.

    A value is either {"fields": {...}, "time": t, "received": r} (what the watcher stores) or a
    plain dict of fields.
    """
    if isinstance(value, Mapping) and isinstance(value.get("fields"), Mapping):
        return dict(value["fields"]), number(value.get("time")), number(value.get("received"))
    if isinstance(value, Mapping):
        return dict(value), None, None
    return {}, None, None


def _split_key(key: Any) -> tuple[str, str]:
    if isinstance(key, tuple) and len(key) == 2:
        return str(key[0]), str(key[1])
    text = str(key)
    if "/" in text:
        service, ident = text.split("/", 1)
        return service, ident
    return text, ""


def _rate(now_value: float | None, then_value: float | None, now_t: float | None, then_t: float | None) -> float | None:
    if None in (now_value, then_value, now_t, then_t):
        return None
    dt = now_t - then_t  # type: ignore[operator]
    delta = now_value - then_value  # type: ignore[operator]
    if dt < 0.5 or delta < 0:  # too close to tell, or the service restarted
        return None
    return delta / dt


def _extract(flat: Mapping[str, Any], table: Mapping[str, str]) -> dict[str, float | None]:
    return {name: _value(flat, path) for name, path in table.items()}


def counters(flat: Mapping[str, Any], words: tuple[str, ...]) -> dict[str, float]:
    """Numeric fields whose name contains one of `words` (e.g. 'reject'), non-zero or not.

    Timestamps and rates beside such counters ('rejected.grids.last_time') are not counters.
    """
    out = {}
    for name, value in flat.items():
        lower = name.lower()
        *parents, leaf = lower.split(".")
        if any(part.startswith("by_") or "_by_" in part for part in parents):
            continue  # a breakdown of a total that is counted already
        if "time" in leaf or leaf.startswith("last") or leaf.endswith(("_s", "_per_s", "rate", "fraction")):
            continue
        if any(word in lower for word in words):
            as_number = number(value)
            if as_number is not None:
                out[name] = as_number
    return out


def _round(value: float | None, digits: int = 4) -> float | None:
    return None if value is None else round(value, digits)


def _sum(values: Iterable[float | None]) -> float | None:
    present = [v for v in values if v is not None]
    return sum(present) if present else None


def _weighted_mean(pairs: Iterable[tuple[float | None, float]]) -> float | None:
    total = weight_sum = 0.0
    for value, weight in pairs:
        if value is None or weight <= 0:
            continue
        total += value * weight
        weight_sum += weight
    return total / weight_sum if weight_sum else None


def summarize(
    latest: Mapping[Any, Any],
    *,
    previous: Mapping[Any, Any] | None = None,
    alive: Iterable[tuple[str, str]] | None = None,
    versions: Mapping[str, int] | None = None,
    now: float | None = None,
    stale_after: float = STALE_AFTER_S,
) -> dict[str, Any]:
    """Table rows from the latest metrics of each (service, id).

    latest: {(service, id) or "service/id": {"fields": {...}, "time": t, "received": r} or {...fields}}.
    previous: the same for an older message of each service (rates from counters), optional.
    alive: (service, id) pairs holding a liveliness token; None when unknown (then freshness,
        `stale_after` seconds on the receive time, decides who counts).
    versions: per weights kind, the version its live weights server confirmed (what the gate
        accepted, `common.transport.versions`), optional.
    now: the local time.time() the receive times compare with (default: now).

    Returns a JSON-able dict: "actors", "buffer", "learners", "versions", "evaluator" (the last
    greedy evaluation, None without an evaluator), "rejected" (and
    "rejected_total"), "dropped", "errors", "services" (one row per service), "alive".
    Missing values are None.
    """
    now = time.time() if now is None else now
    alive_set = None if alive is None else {(str(s), str(i)) for s, i in alive}
    previous = previous or {}
    prev_by_key = {_split_key(k): v for k, v in previous.items()}

    rows: list[dict[str, Any]] = []
    for key, value in latest.items():
        service, ident = _split_key(key)
        fields, sent, received = _entry(value)
        flat = flatten(fields)
        role = role_of(service)
        age = None if received is None else max(0.0, now - received)
        if alive_set is not None:
            is_alive: bool | None = (service, ident) in alive_set
        else:
            is_alive = None
        counted = is_alive if is_alive is not None else (age is None or age <= stale_after)
        row: dict[str, Any] = {
            "service": service,
            "id": ident,
            "role": role,
            "alive": is_alive,
            "counted": bool(counted),
            "age_s": _round(age, 1),
            "uptime_s": _value(flat, UPTIME),
        }
        table, rates = ROLE_FIELDS.get(role, ({}, {}))
        if role.startswith("learner_"):
            row.update(dict.fromkeys(LEARNER_COLUMNS))
        row.update(_extract(flat, table))
        if role == "evaluator":
            row["state"] = fields.get("state") if isinstance(fields.get("state"), str) else None
        if rates and (service, ident) in prev_by_key:
            prev_fields, prev_sent, _ = _entry(prev_by_key[(service, ident)])
            prev_flat = flatten(prev_fields)
            for rate_name, counter_name in rates.items():
                if row.get(rate_name) is None:
                    then = _value(prev_flat, table[counter_name])
                    row[rate_name] = _rate(row.get(counter_name), then, sent, prev_sent)
        if role == "buffer" and row.get("fill") is None and row.get("size") is not None and row.get("capacity"):
            row["fill"] = row["size"] / row["capacity"]
        row["rejected"] = counters(flat, ("reject",))
        row["dropped"] = counters(flat, ("dropped", "lost"))
        row["errors"] = {k: v for k, v in counters(flat, ("error", "failure")).items()
                         if k.lower().endswith(("errors", "failures"))}
        rows.append(row)
    rows.sort(key=lambda r: (_ROLE_ORDER.get(r["role"], 9), r["service"], r["id"]))

    actors = [r for r in rows if r["role"] == "actor" and r["counted"]]
    actor_members = None if alive_set is None else {m for m in alive_set if role_of(m[0]) == "actor"}

    def weight(row: dict[str, Any]) -> float:
        if row.get("window") is not None:
            return row["window"]
        if row.get("episodes") is not None:
            return min(row["episodes"], EPISODE_WINDOW)
        return 1.0

    actor_summary = {
        "alive": len(actor_members) if actor_members is not None else len(actors),
        "reporting": len(actors),
        "envs": _sum(r.get("envs") for r in actors),
        "steps_per_s": _sum(r.get("steps_per_s") for r in actors),
        "episodes_per_s": _sum(r.get("episodes_per_s") for r in actors),
        "env_steps": _sum(r.get("env_steps") for r in actors),
        "episodes": _sum(r.get("episodes") for r in actors),
        "success_rate": _weighted_mean((r.get("success_rate"), weight(r)) for r in actors),
        "episode_length": _weighted_mean((r.get("episode_length"), weight(r)) for r in actors),
        "grids": _sum(r.get("grids") for r in actors),
        "segments": _sum(r.get("segments") for r in actors),
    }

    buffers = [r for r in rows if r["role"] == "buffer" and r["counted"]]
    buffer_summary = {
        "alive": (len({m for m in alive_set if role_of(m[0]) == "buffer"}) if alive_set is not None else len(buffers)),
        "size": _sum(r.get("size") for r in buffers),
        "capacity": _sum(r.get("capacity") for r in buffers),
        "fill": None,
        "inserts_per_s": _sum(r.get("inserts_per_s") for r in buffers),
        "samples_per_s": _sum(r.get("samples_per_s") for r in buffers),
        "inserted": _sum(r.get("inserted") for r in buffers),
        "sampled": _sum(r.get("sampled") for r in buffers),
        "segments_queued": _sum(r.get("segments_queued") for r in buffers),
    }
    if buffer_summary["size"] is not None and buffer_summary["capacity"]:
        buffer_summary["fill"] = buffer_summary["size"] / buffer_summary["capacity"]
    elif len(buffers) == 1:
        buffer_summary["fill"] = buffers[0].get("fill")

    learners: dict[str, dict[str, Any] | None] = {}
    for kind in ("discriminator", "explorer"):
        mine = [r for r in rows if r["role"] == f"learner_{kind}"]
        live = [r for r in mine if r["counted"]] or mine
        if not live:
            learners[kind] = None
            continue
        best = min(live, key=lambda r: r["age_s"] if r["age_s"] is not None else 0.0)
        learners[kind] = {name: best.get(name) for name in ("service", "id", "alive", *LEARNER_COLUMNS)}

    version_summary: dict[str, dict[str, Any]] = {}
    for kind in ("explorer", "discriminator"):
        learner = learners.get(kind)
        published = learner.get("version") if learner else None
        noticed = number((versions or {}).get(kind))
        if noticed is not None and (published is None or noticed > published):
            published = noticed
        used = [r[f"{kind}_version"] for r in actors if r.get(f"{kind}_version") is not None]
        used_min = min(used) if used else None
        lag = None
        if published is not None and used_min is not None and used_min >= 0:
            lag = max(0.0, published - used_min)
        version_summary[kind] = {
            "published": published,
            "actors_min": used_min,
            "actors_max": max(used) if used else None,
            "lag": lag,
        }

    evaluators = [r for r in rows if r["role"] == "evaluator"]
    evaluator = None
    if evaluators:  # the freshest one that counts (one runs per deployment)
        best = min([r for r in evaluators if r["counted"]] or evaluators,
                   key=lambda r: r["age_s"] if r["age_s"] is not None else 0.0)
        evaluator = {name: best.get(name) for name in ("service", "id", "alive", "state", *EVALUATOR_FIELDS)}

    rejected = {f"{r['service']}/{r['id']}": r["rejected"] for r in rows if r["rejected"]}
    dropped = {f"{r['service']}/{r['id']}": r["dropped"] for r in rows if r["dropped"]}
    errors = {f"{r['service']}/{r['id']}": r["errors"] for r in rows if r["errors"]}
    return {
        "actors": actor_summary,
        "buffer": buffer_summary,
        "learners": learners,
        "versions": version_summary,
        "evaluator": evaluator,
        "rejected": rejected,
        "rejected_total": sum(sum(v.values()) for v in rejected.values()),
        "dropped": dropped,
        "errors": errors,
        "services": rows,
        "alive": sorted(f"{s}/{i}" for s, i in alive_set) if alive_set is not None else None,
    }


_ROLE_ORDER = {"router": 0, "buffer": 1, "learner_discriminator": 2, "learner_explorer": 3, "actor": 4,
               "evaluator": 5, "other": 6}


# --------------------------------------------------------------------------------------------
# Formatting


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


# --------------------------------------------------------------------------------------------
# The watcher


class MetricsWatcher:
    """Latest metrics per (service, id), an older message per service for rates, liveliness, versions.

    `listener(service, id, entry)`, when given, sees every accepted message (on the subscriber's
    thread). All zenoh objects are closed by `close()` (use it as a context manager).
    """

    def __init__(
        self,
        session: Any,
        keys: Any,
        *,
        rate_window: float = RATE_WINDOW_S,
        watch_alive: bool = True,
        listener: Any = None,
    ) -> None:
        self.keys = keys
        self.rate_window = rate_window
        self.listener = listener  # listener(service, id, entry) on the subscriber's thread; keep it short
        self._lock = threading.Lock()
        self._latest: dict[tuple[str, str], dict[str, Any]] = {}
        self._history: dict[tuple[str, str], collections.deque] = {}
        self.messages = 0
        self.invalid_fields = 0  # received fields left out: undeclared in their service's record, or ill-typed
        self.last_invalid: str | None = None
        self._warn = RateLimitedLog(log, 10.0)
        self._closables: list[Any] = []
        self.subscriber = QueueSubscriber(session, keys.metrics_all, Metrics.decode, self._on_metrics,
                                          capacity=512, ring=True, name="metrics watcher")
        self._closables.append(self.subscriber)
        # Versions as each kind's gate accepted them (the live weights server's own session
        # confirmed them), never as a notice claims: a refused v1e9 notice used to be shown as
        # the run's version for good (issue 20).
        self.version_clients = {kind: WeightsClient(session, keys, kind, notices_only=True) for kind in WEIGHT_KINDS}
        self._closables.extend(self.version_clients.values())
        self.membership = MembershipWatcher(session, keys, debounce=1.0) if watch_alive else None
        if self.membership is not None:
            self._closables.append(self.membership)

    def _on_metrics(self, message: Any) -> None:
        entry = {"time": message.time, "fields": message.fields, "received": time.time()}
        member = (message.service, message.id)
        if message.problems:
            problem = f"{message.service}/{message.id}: " + "; ".join(message.problems)
            self._warn(logging.WARNING, "metrics fields left out (the rest is used): %s", problem)
        with self._lock:
            self.messages += 1
            if message.problems:
                self.invalid_fields += len(message.problems)
                self.last_invalid = problem
            self._latest[member] = entry
            history = self._history.setdefault(member, collections.deque())
            history.append(entry)
            while len(history) > 2 and entry["received"] - history[1]["received"] >= self.rate_window:
                history.popleft()
        if self.listener is not None:
            self.listener(message.service, message.id, entry)

    def snapshot(self) -> dict[str, Any]:
        with self._lock:
            latest = {k: dict(v) for k, v in self._latest.items()}
            previous = {k: dict(h[0]) for k, h in self._history.items() if len(h) > 1}
        alive = self.membership.members() if self.membership is not None else None
        versions = {kind: client.version for kind, client in self.version_clients.items() if client.version is not None}
        return {"latest": latest, "previous": previous, "alive": alive, "versions": versions}

    def summary(self, now: float | None = None) -> dict[str, Any]:
        snap = self.snapshot()
        out = summarize(snap["latest"], previous=snap["previous"], alive=snap["alive"],
                        versions=snap["versions"], now=now)
        out["watcher"] = {"messages": self.messages, "rejected": self.subscriber.rejected,
                          "last_reject_reason": self.subscriber.last_reject_reason,
                          "invalid_fields": self.invalid_fields, "last_invalid": self.last_invalid}
        return out

    def latest_json(self) -> dict[str, Any]:
        """{"service/id": {"time", "received", "fields"}} for JSON output."""
        with self._lock:
            return {f"{s}/{i}": dict(v) for (s, i), v in sorted(self._latest.items())}

    def close(self) -> None:
        for thing in reversed(self._closables):
            try:
                thing.close()
            except Exception as error:  # noqa: BLE001 - keep closing the rest
                log.warning("closing %r: %s", thing, error)
        self._closables.clear()

    def __enter__(self) -> MetricsWatcher:
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()


# --------------------------------------------------------------------------------------------
# Command


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_common_arguments(parser, default_id=None)
    parser.add_argument("--once", action="store_true", help="collect for --seconds, print one snapshot, exit")
    parser.add_argument("--json", action="store_true", help="with --once: print the snapshot as JSON")
    parser.add_argument("--seconds", type=float, default=5.0,
                        help="with --once: how long to collect (default 5; actors report every 1-2 s)")
    parser.add_argument("--refresh", type=float, default=1.0, help="seconds between redraws of the live table")
    parser.add_argument("--width", type=int, default=160, help="with --once: text width")


def run(args: argparse.Namespace) -> int:
    configure_logging(args.log_level if not args.once else "WARNING")
    config = config_from_args(args)
    keys = Keys(config.transport.run)
    endpoint = config.transport.router
    stop = threading.Event()

    def _stop(*_: Any) -> None:
        stop.set()

    previous = {sig: signal.signal(sig, _stop) for sig in (signal.SIGINT, signal.SIGTERM)}
    try:
        try:
            session_context = open_client(config.transport, wait=10.0)
            session = session_context.__enter__()
        except Exception as error:  # noqa: BLE001 - no router answers (RouterUnreachable says what to do)
            print(f"tandem metrics: error: {error}", file=sys.stderr)
            return 1
        try:
            with MetricsWatcher(session, keys) as watcher:
                if args.once:
                    stop.wait(max(0.0, args.seconds))
                    summary = watcher.summary()
                    if args.json:
                        out = {"run": keys.run, "endpoint": endpoint, "time": time.time(), "summary": summary,
                               "latest": watcher.latest_json()}
                        print(json.dumps(out, default=str))
                    else:
                        print(render_text(summary, keys.run, endpoint, args.width), end="")
                    return 0
                return _live(watcher, keys.run, endpoint, stop, args.refresh)
        finally:
            session_context.__exit__(None, None, None)
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)


def _live(watcher: MetricsWatcher, run_name: str, endpoint: str, stop: threading.Event, refresh: float) -> int:
    from rich.live import Live

    with Live(build_tables(watcher.summary(), run_name, endpoint), refresh_per_second=4, screen=False) as live:
        while not stop.wait(max(0.1, refresh)):
            live.update(build_tables(watcher.summary(), run_name, endpoint))
    return 0


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="tandem metrics", description=__doc__.splitlines()[0])
    add_arguments(parser)
    return run(parser.parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
