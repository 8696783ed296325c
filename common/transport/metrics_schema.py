"""The metrics schema: what each service says in its `messages.Metrics` messages, declared once.

Every service publishes a flat JSON object of fields on ``metrics/<service>/<id>`` (see
`messages.Metrics`). Each service's fields are one `MetricsRecord` below: a name, a type, a unit
and a one-line meaning per field. The services build their metrics with `MetricsRecord.build`,
which refuses a field the record does not declare; `messages.Metrics.encode` refuses one too, so a
field cannot be sent without being declared. `messages.Metrics.decode` checks a received message
against its service's record: an unknown or ill-typed field is left out of the message's
fields and named in its ``problems`` (the readers log and count them), and the rest is used.
`tandem metrics`, `tandem record` and the progress line of `tandem train` read values by these
names only.

Types: ``int`` a whole number, ``float`` any number, ``bool``, ``str``, ``list``, ``dict`` a
JSON object whose keys are not declared (counters per topic or kind, another component's
stats), or a nested `MetricsRecord` whose fields are declared like the service's own. Any field
may be null: not known yet, or NaN or infinity, which JSON cannot carry. A declared field may be
absent from a message (some are sent only in one schedule mode, or after a first evaluation).

Units: ``s`` seconds of duration, ``epoch s`` a wall-clock time (``time.time()``), ``count`` a
counter or a number of things, ``fraction`` a value in [0, 1], ``version`` a weights version
(0: none yet), ``x/s`` a rate, ``bytes``, ``actions`` a number of finger moves; '' for none.

This module imports nothing of tandem: `messages` imports it.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any, Union

import numpy as np

FieldType = Union[type, "MetricsRecord"]
_TYPES = (int, float, bool, str, list, dict)


class MetricsSchemaError(ValueError):
    """Metrics that do not follow their service's declared record (on the sending side)."""


@dataclass(frozen=True)
class MetricField:
    """One declared metrics field: its name, type (see the module doc), unit and meaning."""

    name: str
    type: FieldType
    unit: str
    meaning: str

    def __post_init__(self) -> None:
        if not self.name or "." in self.name or "/" in self.name:
            raise MetricsSchemaError(f"metrics field name {self.name!r} must be non-empty, without '.' or '/'")
        if not (self.type in _TYPES or isinstance(self.type, MetricsRecord)):
            raise MetricsSchemaError(f"metrics field {self.name!r}: type {self.type!r} is not one of "
                                     f"int, float, bool, str, list, dict or a MetricsRecord")
        if not self.meaning:
            raise MetricsSchemaError(f"metrics field {self.name!r} needs a meaning")

    @property
    def type_name(self) -> str:
        return "record" if isinstance(self.type, MetricsRecord) else self.type.__name__


@dataclass(frozen=True)
class MetricsRecord:
    """The declared fields of one service's metrics (or of a nested part of them)."""

    name: str
    meaning: str
    fields: tuple[MetricField, ...]
    _by_name: dict[str, MetricField] = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        by_name: dict[str, MetricField] = {}
        for spec in self.fields:
            if spec.name in by_name:
                raise MetricsSchemaError(f"metrics record {self.name!r} declares {spec.name!r} twice")
            by_name[spec.name] = spec
        object.__setattr__(self, "_by_name", by_name)

    @property
    def names(self) -> tuple[str, ...]:
        return tuple(self._by_name)

    def __contains__(self, name: object) -> bool:
        return name in self._by_name

    def __getitem__(self, name: str) -> MetricField:
        return self._by_name[name]

    def field(self, path: str) -> MetricField:
        """The declared field at a dotted path ('segment_queue.size'); KeyError if none is."""
        record: MetricsRecord = self
        spec: MetricField | None = None
        for part in path.split("."):
            if spec is not None:
                if not isinstance(spec.type, MetricsRecord):
                    raise KeyError(f"{self.name} metrics: {spec.name!r} has no declared fields, so no {path!r}")
                record = spec.type
            if part not in record:
                raise KeyError(f"{self.name} metrics declare no field {path!r}")
            spec = record[part]
        assert spec is not None
        return spec

    def paths(self, **paths: str) -> dict[str, str]:
        """{reader's name: declared path}, checked: a reader names only declared fields."""
        for path in paths.values():
            self.field(path)
        return dict(paths)

    def build(self, **values: Any) -> dict[str, Any]:
        """A service's metrics fields, refusing any name this record does not declare and any
        value of the wrong type (`MetricsSchemaError`). Numpy scalars count as their Python type."""
        problems = _problems(self, values, "")[1]
        if problems:
            raise MetricsSchemaError(f"{self.name} metrics: " + "; ".join(problems))
        return dict(values)

    def check(self, fields: Mapping[str, Any]) -> tuple[dict[str, Any], list[str]]:
        """(the fields that follow this record, one problem per field left out): for decoding."""
        return _problems(self, fields, "")


def _type_ok(spec: MetricField, value: Any) -> bool:
    kind = spec.type
    if value is None:
        return True
    if isinstance(value, (bool, np.bool_)):
        return kind is bool
    if kind is int:
        return isinstance(value, (int, np.integer))
    if kind is float:  # any number; NaN and infinity travel as null
        return isinstance(value, (int, float, np.integer, np.floating))
    if kind is str:
        return isinstance(value, str)
    if kind is list:
        return isinstance(value, (list, tuple, np.ndarray))
    return isinstance(value, Mapping)  # dict, or a nested record (checked field by field)


def _problems(record: MetricsRecord, fields: Mapping[str, Any], prefix: str) -> tuple[dict[str, Any], list[str]]:
    kept: dict[str, Any] = {}
    problems: list[str] = []
    if not isinstance(fields, Mapping):
        return kept, [f"{prefix.rstrip('.') or record.name}: expected an object, got {type(fields).__name__}"]
    for name, value in fields.items():
        path = f"{prefix}{name}"
        spec = record._by_name.get(name) if isinstance(name, str) else None
        if spec is None:
            problems.append(f"{path!r} is not declared")
            continue
        if not _type_ok(spec, value):
            problems.append(f"{path!r} should be {spec.type_name}, got {type(value).__name__}")
            continue
        if isinstance(spec.type, MetricsRecord) and value is not None:
            inner, inner_problems = _problems(spec.type, value, f"{path}.")
            problems.extend(inner_problems)
            value = inner
        kept[name] = value
    return kept, problems


def F(name: str, kind: FieldType, unit: str, meaning: str) -> MetricField:  # noqa: N802 - reads as a table
    return MetricField(name, kind, unit, meaning)


# --------------------------------------------------------------------------------------------
# Fields every service sends (`services.base.Service.publish_metrics`)

UPTIME = F("uptime_s", float, "s", "time since this process started")
PID = F("pid", int, "", "the process id")
SERVICE_COMMON = (UPTIME, PID)


def _service(name: str, meaning: str, *fields: MetricField) -> MetricsRecord:
    return MetricsRecord(name, meaning, (*SERVICE_COMMON, *fields))


# --------------------------------------------------------------------------------------------
# actor

ACTOR = _service(
    "actor", "one actor process: K environments stepped in lockstep, publishing grids and PPO segments",
    F("state", str, "", "'starting' until the environments exist (then no other field is sent)"),
    F("envs", int, "count", "environments stepped in this process"),
    F("env_steps", int, "count", "env steps taken since the process started"),
    F("steps_per_s", float, "steps/s", "env steps per second since the previous metrics message"),
    F("episodes", int, "count", "episodes finished since the process started"),
    F("episodes_per_s", float, "episodes/s", "episodes finished per second since the previous metrics message"),
    F("success_rate", float, "fraction", "episodes classified correctly, over the last episode_window episodes"),
    F("episode_length", float, "actions", "mean moves per episode, over the last episode_window episodes"),
    F("confident_rate", float, "fraction", "episodes ended early by a confident discriminator, same window"),
    F("episode_window", int, "count", "episodes behind the three rates above (at most 100)"),
    F("grids_published", int, "count", "labelled grids sent to the buffer"),
    F("grid_batches_published", int, "count", "GridBatch messages sent to the buffer"),
    F("segments_published", int, "count", "PPO segments sent to the buffer"),
    F("publish_errors", int, "count", "grid or segment messages that failed to send"),
    F("guest_envs", int, "count", "envs driven by fixed explorers beside the policy's (actor.guest_envs)"),
    F("guest_episodes", dict, "count", "per guest explorer: episodes finished and how many named the object right"),
    F("explorer_version", int, "version", "explorer weights in use (0: none yet, a random explorer)"),
    F("discriminator_version", int, "version", "discriminator weights in use (0: none yet, no early ends)"),
    F("weight_latency_last_s", float, "s", "publication to first use of the newest weights of either kind"),
    F("weight_latency_mean_s", float, "s", "mean publication-to-use time over both kinds"),
    F("weight_latency", dict, "", "per weights kind: last_s, mean_s, max_s, count of publication-to-use times"),
    F("weights_initial_age_s", dict, "s", "per kind: age of the weights found at start (published before it)"),
    F("weights_applied", dict, "count", "per kind: weights versions loaded into the networks"),
    F("weights_rejected", dict, "count", "per kind: weights refused (another arch, bad bytes, shapes)"),
    F("weights_clients", dict, "", "per kind: the weights client's stats (fetches, notices, gate)"),
    F("publishers", dict, "", "the grid and segment publishers' stats (sent, bytes, blocked_s, next_seq, "
      "dropped_oversized: messages above zenoh's receive limit, refused)"),
)

# --------------------------------------------------------------------------------------------
# buffer

SEGMENT_QUEUE = MetricsRecord("segment_queue", "the buffer's queue of PPO segments for the explorer learner", (
    F("size", int, "count", "segments queued now"),
    F("capacity", int, "count", "segments the queue holds at most"),
    F("steps_held", int, "count", "env steps in the queued segments"),
    F("current_version", int, "version", "the explorer version the staleness check compares with"),
    F("max_lag", int, "version", "segments older than current_version - max_lag are stale"),
    F("put_total", int, "count", "segments offered to the queue"),
    F("accepted", int, "count", "segments queued"),
    F("dropped_full", int, "count", "segments dropped because the queue was full"),
    F("dropped_stale_put", int, "count", "segments stale on arrival"),
    F("dropped_stale_queued", int, "count", "segments that went stale while queued"),
    F("dropped_stale", int, "count", "dropped_stale_put + dropped_stale_queued"),
    F("taken_segments", int, "count", "segments taken out for the learner"),
    F("taken_steps", int, "count", "env steps in the segments taken out"),
    F("served", int, "count", "segments sent to the learner in replies"),
    F("requests", int, "count", "segment requests answered"),
    F("below_min_version", int, "count", "segments held back: older than the learner's minimum version"),
))

SAMPLE_LIMITER = MetricsRecord("limiter", "the buffer's sample-to-insert ratio limiter (Reverb's)", (
    F("inserts", int, "count", "grids inserted, as the limiter counts them"),
    F("samples", int, "count", "grids sampled"),
    F("deletes", int, "count", "grids evicted"),
    F("size", int, "count", "inserts - deletes"),
    F("balance", float, "", "samples - samples_per_insert * (inserts - min_size_to_sample)"),
    F("insert_overrun", int, "count", "inserted grids Reverb would have held back"),
    F("forgiven_samples", float, "count", "sample credit dropped so that inserts never wait"),
    F("sample_overrun", int, "count", "samples beyond the tolerance"),
    F("samples_refused", int, "count", "sample requests refused by the ratio"),
    F("can_sample", bool, "", "whether one sample would be allowed now"),
    F("samples_per_insert", float, "", "the target: samples per inserted grid"),
    F("min_size_to_sample", int, "count", "grids needed before the first sample"),
    F("error_buffer", float, "count", "the tolerance around the target, in samples"),
    F("samples_per_insert_achieved", float, "", "samples / inserts so far"),
))

BUFFER = _service(
    "buffer", "the replay buffer: the grid store for the discriminator and the segment queue for the explorer",
    F("size", int, "count", "grids stored"),
    F("capacity", int, "count", "grids the store holds at most"),
    F("fill", float, "fraction", "size / capacity"),
    F("train_size", int, "count", "stored grids of the training split"),
    F("holdout_size", int, "count", "stored grids of the held-out split"),
    F("inserted_total", int, "count", "grids inserted since the store began (survives restarts)"),
    F("evicted_total", int, "count", "grids evicted to make room"),
    F("bytes_per_grid", float, "bytes", "store memory per stored grid"),
    F("bytes_used", int, "bytes", "memory of the store's arrays"),
    F("bytes_live_per_grid", float, "bytes", "memory in use per stored grid"),
    F("open_episodes", int, "count", "episodes whose last grid has not arrived"),
    F("insert_rate", float, "grids/s", "grids inserted per second since the previous metrics message"),
    F("sample_rate", float, "grids/s", "grids sampled per second since the previous metrics message"),
    F("samples_served", dict, "count", "grids sampled per split (train, holdout)"),
    F("sample_requests", int, "count", "sample requests received"),
    F("refused", dict, "count", "sample requests refused, per reason (not_ready, empty, error)"),
    F("rate_limited", bool, "", "whether the sample-to-insert ratio applies (async schedule)"),
    F("limiter", SAMPLE_LIMITER, "", SAMPLE_LIMITER.meaning),
    F("rejected", dict, "count", "per topic: messages refused (count, last_reason, last_time)"),
    F("grids_received", dict, "", "the grid subscriber's stats"),
    F("segments_received", dict, "", "the segment subscriber's stats"),
    F("seq", dict, "", "per topic (grids, segments): sequence-number tracking (gaps, lost, late, duplicates)"),
    F("segment_queue", SEGMENT_QUEUE, "", SEGMENT_QUEUE.meaning),
    F("explorer_version", int, "version", "the explorer version the live weights server's own session confirmed"),
    F("explorer_version_gate", dict, "", "which explorer versions were followed or refused, and why (by reason)"),
    F("saves", dict, "", "store snapshots: count, errors, last_s (seconds the last one took)"),
    F("journal", dict, "", "the insert journal's stats, replayed batches and write errors"),
    F("files_kept_aside", list, "", "unusable files renamed aside at start"),
    F("query_servers", dict, "", "the sample and segment queryables' stats (served, errors, not_ready, "
      "dropped_oversized: replies above zenoh's receive limit, refused)"),
)

# --------------------------------------------------------------------------------------------
# learners

_CHECKPOINTS = F("checkpoints", int, "count", "checkpoints written")
_LAST_NONFINITE = F("last_nonfinite", str, "", "what the last NaN or infinity was found in")
_LEARNER_KEPT_ASIDE = F("files_kept_aside", list, "", "unreadable state files (checkpoints, schedule, published "
                        "version) renamed aside at start")

LEARNER_EXPLORER = _service(
    "learner-explorer", "the explorer learner: PPO updates from the actors' segments, explorer weights out",
    F("version", int, "version", "the explorer weights version trained"),
    F("published_version", int, "version", "the version last published (null: waiting for a discriminator)"),
    F("waiting_for_discriminator", bool, "", "no weights published yet: the discriminator's first come first"),
    F("discriminator_version_seen", int, "version", "the newest discriminator version its live weights server confirmed (never a phase's claim)"),
    F("discriminator_version_gate", dict, "", "which discriminator versions were followed or refused, and why"),
    F("resumed", bool, "", "whether the learner resumed from a checkpoint"),
    _LEARNER_KEPT_ASIDE,
    F("updates", int, "count", "PPO updates by this process"),
    F("updates_total", int, "count", "PPO updates including those before a resume"),
    F("updates_per_s", float, "updates/s", "PPO updates per second since the previous metrics message"),
    F("env_steps", int, "count", "env steps trained on (including before a resume)"),
    F("env_steps_consumed", int, "count", "the same as env_steps"),
    F("batch_steps", int, "count", "env steps per PPO update (ppo.num_envs * ppo.steps_per_env)"),
    F("policy_lag_mean", float, "version", "mean policy lag of the last update's segments"),
    F("policy_lag_max", float, "version", "largest policy lag in the last update"),
    F("policy_lag_mean_total", float, "version", "mean policy lag over every segment used"),
    F("segments_received", int, "count", "segments received from the buffer"),
    F("segments_used", int, "count", "segments trained on"),
    F("segments_rejected", int, "count", "segments refused, all reasons"),
    F("segments_rejected_by_reason", dict, "count", "segments refused, per reason"),
    F("segments_queued", int, "count", "segments in the PPO batch being assembled (the buffer keeps the rest)"),
    F("steps_queued", int, "count", "env steps in the PPO batch being assembled"),
    F("requests", int, "count", "segment requests sent to the buffer"),
    F("request_failures", int, "count", "segment requests without a usable reply"),
    F("empty_replies", int, "count", "replies without segments"),
    F("update_seconds", float, "s", "time spent in PPO updates"),
    F("publish_seconds", float, "s", "time spent publishing weights"),
    _CHECKPOINTS,
    F("nonfinite_updates", int, "count", "updates undone for NaN or infinity"),
    _LAST_NONFINITE,
    F("schedule", str, "", "schedule.mode: 'async' or 'alternating'"),
    F("weights_server", dict, "", "the weights server's stats (version, served, errors)"),
    F("policy_loss", float, "", "PPO clipped policy loss of the last update"),
    F("value_loss", float, "", "PPO value loss of the last update"),
    F("entropy", float, "nats", "mean policy entropy in the last update"),
    F("approx_kl", float, "nats", "approximate KL divergence of the last update"),
    F("clipfrac", float, "fraction", "share of samples whose ratio was clipped in the last update"),
    F("explained_variance", float, "", "how much of the returns' variance the value head explains"),
    F("teacher_weight", float, "", "kickstarting (ppo.teacher): the imitation loss's weight in the last update"),
    F("teacher_loss", float, "nats", "kickstarting: cross-entropy against the teacher's moves in the last update"),
    F("teacher_agreement", float, "fraction", "kickstarting: taught steps whose likeliest move was the teacher's"),
    F("learning_rate", float, "", "the optimiser's learning rate now"),
    F("phase", str, "", "alternating: the phase this learner is in ('explorer', ... or 'idle')"),
    F("iteration", int, "count", "alternating: the iteration it is in or waits for"),
    F("iteration_steps", int, "count", "alternating: env steps consumed in this iteration"),
    F("completed_iteration", int, "count", "alternating: the last explorer iteration finished (-1: none)"),
    F("phase_heard", dict, "", "alternating: the last explorer phase followed (announced by the "
                               "discriminator learner's own session, its discriminator version confirmed by "
                               "the live source)"),
    F("phases_rejected", int, "count", "alternating: explorer phases heard and not followed, all reasons"),
    F("phases_rejected_by_reason", dict, "count", "alternating: per reason: who said it, 'not_announcer' "
                                                  "(a reply from another session), 'not_announced' (a phase "
                                                  "the announcer does not announce: forged), 'unanswered' (no "
                                                  "announcer's reply); then what it names, 'unconfirmed' (above "
                                                  "the version the source serves when asked), 'older' (below it)"),
)

LEARNER_DISCRIMINATOR = _service(
    "learner-discriminator", "the discriminator learner: batches from the buffer, discriminator weights out",
    F("mode", str, "", "schedule.mode: 'async' or 'alternating'"),
    F("version", int, "version", "the discriminator weights version trained"),
    F("resumed", bool, "", "whether the learner resumed from a checkpoint"),
    F("resumed_version", int, "version", "the version it resumed at"),
    _LEARNER_KEPT_ASIDE,
    F("published", int, "count", "weights publications by this process"),
    F("last_publish_time", float, "epoch s", "when weights were last published"),
    F("last_publish_age_s", float, "s", "time since the last publication"),
    F("loss", float, "", "mean training loss over the last 100 batches"),
    F("train_accuracy", float, "fraction", "mean training accuracy over the last 100 batches"),
    F("holdout_accuracy", float, "fraction", "accuracy on held-out grids (the best epoch's, when alternating)"),
    F("holdout_loss", float, "", "loss on held-out grids"),
    F("holdout_evaluated", int, "count", "held-out grids in the last measurement"),
    F("updates", int, "count", "gradient steps (including before a resume)"),
    F("samples_seen", int, "count", "grids trained on (including before a resume)"),
    F("updates_per_s", float, "updates/s", "gradient steps per second since the previous metrics message"),
    F("samples_per_s", float, "grids/s", "grids trained on per second since the previous metrics message"),
    F("buffer_size", int, "count", "grids in the buffer, from its last reply"),
    F("buffer_holdout_size", int, "count", "held-out grids in the buffer, from its last reply"),
    F("buffer_inserted_total", int, "count", "grids ever inserted in the buffer, from its last reply"),
    F("not_ready", int, "count", "sample requests the buffer refused as not ready"),
    F("no_reply", int, "count", "sample requests without a reply"),
    F("waiting_s", float, "s", "time spent waiting for the buffer"),
    F("requests", dict, "", "the sample fetcher's stats"),
    _CHECKPOINTS,
    F("nonfinite_undone", int, "count", "times NaN or infinity in the loss or weights was undone"),
    _LAST_NONFINITE,
    F("last_checkpoint_time", float, "epoch s", "when the last checkpoint was written"),
    F("device", str, "", "the torch device it trains on"),
    F("weights", dict, "", "the weights server's stats (version, served, errors)"),
    F("phase", str, "", "alternating: the phase this learner is in"),
    F("iteration", int, "count", "alternating: the iteration it is in"),
    F("epoch", int, "count", "alternating: the epoch within the iteration"),
    F("epoch_accuracies", list, "fraction", "alternating: held-out accuracy after each epoch of this iteration"),
    F("best_epoch_accuracy", float, "fraction", "alternating: the best of those"),
    F("iterations_done", int, "count", "alternating: iterations finished by this process"),
    F("phase_heard", dict, "", "alternating: the phase watcher's stats (the explorer's hand-overs it followed), "
                               "with 'rejected_by_reason': 'not_announcer', 'not_announced', 'unanswered' (as "
                               "the explorer learner's) and 'unpublished_version' (a hand-over naming a version "
                               "this learner never published)"),
    F("phases_rejected", int, "count", "alternating: hand-overs heard and not followed, all reasons"),
)

# --------------------------------------------------------------------------------------------
# evaluator

EVALUATOR = _service(
    "evaluator", "greedy trials of the newest weights, every so often; the last evaluation's results",
    F("state", str, "", "'starting', 'waiting' or 'evaluating'"),
    F("method", str, "", "'<explorer> + <discriminator>' evaluated"),
    F("evaluations", int, "count", "evaluations finished"),
    F("evaluations_given_up", int, "count", "evaluations given up for newer weights (evaluator.give_up_after)"),
    F("trials", int, "count", "trials per evaluation"),
    F("seed", int, "", "the trials' fixed seed"),
    F("interval_s", float, "s", "seconds between evaluations"),
    F("niceness", int, "", "this process's scheduling niceness"),
    F("run_started", float, "epoch s", "when the run started (elapsed_s counts from here)"),
    F("evaluating_for_s", float, "s", "how long the running evaluation has taken so far (null: none runs)"),
    F("newest_explorer_version", int, "version", "the newest explorer weights received"),
    F("newest_discriminator_version", int, "version", "the newest discriminator weights received"),
    F("weights_rejected", dict, "count", "per kind: weights refused"),
    F("evaluation_errors", int, "count", "evaluations that failed"),
    F("weights_clients", dict, "", "per kind: the weights client's stats"),
    F("greedy_success", float, "fraction", "last evaluation: trials classified correctly"),
    F("greedy_actions", float, "actions", "last evaluation: mean moves per trial"),
    F("greedy_actions_std", float, "actions", "last evaluation: standard deviation of the moves per trial"),
    F("greedy_explored", float, "cells", "last evaluation: mean grid cells explored per trial"),
    F("greedy_ear", float, "", "last evaluation: mean of the trials' EAR"),
    F("explorer_version", int, "version", "last evaluation: the explorer version evaluated"),
    F("discriminator_version", int, "version", "last evaluation: the discriminator version evaluated"),
    F("elapsed_s", float, "s", "last evaluation: the run's wall time when it began"),
    F("eval_seconds", float, "s", "last evaluation: how long it took"),
    F("evaluated_at", float, "epoch s", "last evaluation: when it finished"),
)

# --------------------------------------------------------------------------------------------
# router

ROUTER = MetricsRecord("router", "the Zenoh router that every other service connects to", (
    UPTIME,
    PID,  # a restarted router is told apart by it (the launcher restarts a dead one)
    F("listen", str, "", "the endpoint it listens on"),
    F("transports", dict, "count", "connected sessions per kind (client, peer, router)"),
    F("alive", dict, "count", "liveliness tokens per service"),
))

RECORDS: dict[str, MetricsRecord] = {r.name: r for r in (ROUTER, BUFFER, LEARNER_DISCRIMINATOR, LEARNER_EXPLORER,
                                                          ACTOR, EVALUATOR)}
# The fields every service sends, and all that a service without a record of its own may send.
COMMON = MetricsRecord("common", "the fields every service sends", SERVICE_COMMON)


def record_of(service: str) -> MetricsRecord:
    """The declared record of `service` (its name as in metrics/<service>/<id>); `COMMON` for a
    service without one."""
    return RECORDS.get(service, COMMON)
