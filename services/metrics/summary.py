"""The metrics summary: `summarize(latest)`, a pure function from the latest metrics message of each
(service, id) to the rows `tandem metrics` shows and `tandem record` writes, so it is tested
without any network.

Values are read by the names that each service's record in `common.transport.metrics_schema`
declares, one name per value (the field tables below); what a service has not sent yet is None.
Rates are the services' own (``steps_per_s``, ``insert_rate``, ``updates_per_s``...); where one
is null, it is derived from the counter beside it between two messages.

Versions (issue 20): a learner's metrics message says which version it publishes, but on an open
deployment any session may send a metrics message under its name, so that number is a claim. What
is shown as a kind's version (``versions[kind]["published"]``) is the one its live weights source's
own session confirmed (`versions`, from the watcher's gated `WeightsClient`s), and a learner's
``version`` never goes above it. The same holds for the versions an actor or the evaluator reports
holding: each comes from that service's own gate, but its metrics message could be anyone's, so it
is shown only up to the confirmed version of its kind (`HELD_VERSIONS`), and not at all while
nothing of that kind is confirmed.
"""

from __future__ import annotations

import math
import time
from collections.abc import Iterable, Mapping
from typing import Any

from common.transport import metrics_schema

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
# The fields where a learner reports the version it publishes: claims, shown only as far as the
# live source confirmed them (the summary) or not at all (the recorder's per-service curves).
# "weights" and "weights_server" hold the learners' WeightsServer stats, not declared key by key.
LEARNER_OWN_VERSIONS: dict[str, tuple[str, ...]] = {
    "learner_discriminator": ("version", "resumed_version", "weights.version"),
    "learner_explorer": ("version", "published_version", "weights_server.version"),
}
for _role, _paths in LEARNER_OWN_VERSIONS.items():
    for _path in _paths:  # a renamed field fails here, not as a claim left in
        metrics_schema.RECORDS[_role.replace("_", "-")].field(_path.split(".")[0])
# The versions an actor or the evaluator reports holding, by the summary's column name, and the
# weights kind each one is of: capped at that kind's confirmed version (the module doc).
HELD_VERSIONS: dict[str, dict[str, str]] = {
    role: {f"{kind}_version": kind for kind in ("explorer", "discriminator")} for role in ("actor", "evaluator")
}
for _role, _columns in HELD_VERSIONS.items():
    for _column in _columns:  # the columns are read from the declared records
        assert _column in (ACTOR_FIELDS if _role == "actor" else EVALUATOR_FIELDS), (_role, _column)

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


def at_most_confirmed(reported: float | None, confirmed: Any) -> float | None:
    """A reported version (a learner's own, or one an actor or the evaluator says it holds), never
    above the version the kind's live source confirmed; None when nothing is confirmed (a report
    alone is a claim anyone could send)."""
    confirmed = number(confirmed)
    if reported is None or confirmed is None:
        return None
    return min(reported, confirmed)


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
        accepted, `common.transport.versions`). The only source of the versions shown as
        published; a learner's own `version` and the versions actors and the evaluator report
        holding are capped at it, and without it all of them read None.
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
        if role.startswith("learner_"):
            row["version"] = at_most_confirmed(row["version"], (versions or {}).get(role[len("learner_"):]))
        for column, kind in HELD_VERSIONS.get(role, {}).items():
            row[column] = at_most_confirmed(row.get(column), (versions or {}).get(kind))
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
        published = number((versions or {}).get(kind))  # confirmed by the live source, never a claim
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
