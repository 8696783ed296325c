"""`tandem record`: write the metrics stream to TensorBoard event files, so training shows as curves.

Every numeric field of every metrics message becomes one scalar tag ``<service>/<id>/<field>``
(nested fields join with '/'): the fields its service's record in
`common.transport.metrics_schema` declares, since decoding leaves out any other. Every
``--interval`` seconds the aggregates that `tandem metrics` shows are written too:

* ``actors/...``: alive, envs, steps_per_s, episodes_per_s, success_rate, episode_length,
  env_steps_total (a counter that survives actor restarts);
* ``buffers/...``: size, fill, inserts_per_s, samples_per_s, segments_queued;
* ``learners/<kind>/...``: version, loss, accuracy, updates_per_s (and the PPO losses);
* ``versions/<kind>/...``: published, actors_min, lag;
* ``evaluator/...``: once per finished greedy evaluation (`tandem evaluator`): greedy_success,
  greedy_actions, greedy_explored, the explorer and discriminator versions evaluated, elapsed_s
  (the run's wall time when that evaluation began) and eval_seconds.

Versions (issue 20): ``versions/<kind>/published`` is what the live weights source's own session
confirmed, and ``learners/<kind>/version``, ``versions/<kind>/actors_min`` and ``actors_max`` are
never above it. A metrics message could be anyone's on an open deployment, so the fields where a
learner reports its own version (`services.metrics.summary.LEARNER_OWN_VERSIONS`) or an actor or
the evaluator the versions it holds (`services.metrics.summary.HELD_VERSIONS`) get no
``<service>/<id>/`` curve, and ``evaluator/explorer_version`` and ``discriminator_version`` are
written only up to the confirmed version of their kind.

The step is whole seconds since the first recording into this log directory (kept in the file
``.tandem_record_start``, so a restarted run continues its curves), or with ``--step env_steps``
the actors' total env steps. Event files are flushed every ``--flush-secs`` and on SIGINT/SIGTERM.

    tandem record --logdir runs/demo/tb --connect tcp/HOST:7447 --run demo
    tensorboard --logdir runs/demo/tb
    tandem record --logdir runs/demo/tb --plot docs/training_curves.png    # draw, then exit
    tandem record --logdir runs/demo/tb --greedy docs/greedy_success.png   # greedy success vs minutes

`plot_curves(logdir, png_path)` draws success rate, episode length, discriminator accuracy and
the losses against time from the event files (for docs/); `plot_greedy(logdir, png_path)` draws
the evaluator's greedy success and actions against wall-clock minutes and `greedy_table` says
when it first reached 0.8, 0.9, 0.95 and 0.98.
"""

from __future__ import annotations

import argparse
import json
import logging
import queue
import signal
import sys
import threading
import time
from pathlib import Path
from typing import Any

from common.files import read_json_state, write_atomically
from common.transport import metrics_schema
from common.transport.session import open_client
from common.transport.keys import Keys
from services.base import add_common_arguments, config_from_args, configure_logging
from services.metrics.summary import (ACTOR_FIELDS, EVALUATOR_FIELDS, HELD_VERSIONS, LEARNER_OWN_VERSIONS,
                                     at_most_confirmed, flatten, number, role_of)
from services.metrics.watcher import MetricsWatcher

log = logging.getLogger("tandem.record")

START_FILE = ".tandem_record_start"
SKIP_FIELDS = {metrics_schema.PID.name}  # numeric, but no curve to look at

# Aggregates written every interval: tag -> path into summarize()'s output.
AGGREGATES: dict[str, tuple[str, ...]] = {
    "actors/alive": ("actors", "alive"),
    "actors/envs": ("actors", "envs"),
    "actors/steps_per_s": ("actors", "steps_per_s"),
    "actors/episodes_per_s": ("actors", "episodes_per_s"),
    "actors/success_rate": ("actors", "success_rate"),
    "actors/episode_length": ("actors", "episode_length"),
    "buffers/size": ("buffer", "size"),
    "buffers/fill": ("buffer", "fill"),
    "buffers/inserts_per_s": ("buffer", "inserts_per_s"),
    "buffers/samples_per_s": ("buffer", "samples_per_s"),
    "buffers/segments_queued": ("buffer", "segments_queued"),
    "rejected/total": ("rejected_total",),
}
# Written once per evaluation (a new `evaluations` count), not on every heartbeat of the evaluator:
# tag -> the evaluator's declared field.
EVALUATOR_TAGS: dict[str, str] = {f"evaluator/{name}": EVALUATOR_FIELDS[name] for name in (
    "greedy_success", "greedy_actions", "greedy_explored", "explorer_version", "discriminator_version", "elapsed_s",
    "eval_seconds",
)}
EVALUATIONS = EVALUATOR_FIELDS["evaluations"]
# Fields that are claims about versions (the module doc): no per-service curve. The held versions
# by their declared field names.
VERSION_CLAIMS: dict[str, tuple[str, ...]] = {
    **LEARNER_OWN_VERSIONS,
    **{role: tuple((ACTOR_FIELDS if role == "actor" else EVALUATOR_FIELDS)[column] for column in columns)
       for role, columns in HELD_VERSIONS.items()},
}
# evaluator/<tag> -> the weights kind whose confirmed version caps it
EVALUATOR_VERSION_TAGS = {f"evaluator/{column}": kind for column, kind in HELD_VERSIONS["evaluator"].items()}
ENV_STEPS = ACTOR_FIELDS["env_steps"]
GREEDY_THRESHOLDS = (0.8, 0.9, 0.95, 0.98)  # issue 18 asks for the minutes to 0.95 and 0.98
for _kind in ("discriminator", "explorer"):
    for _name in ("version", "loss", "accuracy", "train_accuracy", "updates_per_s", "policy_loss", "value_loss",
                  "entropy"):
        AGGREGATES[f"learners/{_kind}/{_name}"] = ("learners", _kind, _name)
    for _name in ("published", "actors_min", "actors_max", "lag"):
        AGGREGATES[f"versions/{_kind}/{_name}"] = ("versions", _kind, _name)


def _dig(data: Any, path: tuple[str, ...]) -> Any:
    for part in path:
        if not isinstance(data, dict):
            return None
        data = data.get(part)
    return data


def _tag_part(text: str) -> str:
    return "".join(c if c.isalnum() or c in "-_." else "_" for c in str(text)) or "_"


def scalars_of(service: str, ident: str, fields: dict[str, Any]) -> dict[str, float]:
    """{"<service>/<id>/<field>": value} for every numeric (or boolean) field, nested with '/',
    but the versions a service reports as its own or as held (claims: see the module doc)."""
    out: dict[str, float] = {}
    prefix = f"{_tag_part(service)}/{_tag_part(ident)}"
    claims = VERSION_CLAIMS.get(role_of(service), ())
    for name, value in flatten(fields).items():
        if name in SKIP_FIELDS or name in claims:
            continue
        as_number = float(value) if isinstance(value, bool) else number(value)
        if as_number is None:
            continue
        tag = "/".join(_tag_part(part) for part in name.split("."))
        out[f"{prefix}/{tag}"] = as_number
    return out


def aggregate_scalars(summary: dict[str, Any]) -> dict[str, float]:
    """The aggregate tags of one summarize() output that have a value."""
    out = {}
    for tag, path in AGGREGATES.items():
        value = number(_dig(summary, path))
        if value is not None:
            out[tag] = value
    return out


class EnvStepCounter:
    """Total env steps over all actors, monotone across actor restarts (a counter that drops restarts)."""

    def __init__(self) -> None:
        self.total = 0.0
        self._last: dict[tuple[str, str], float] = {}

    def observe(self, service: str, ident: str, fields: dict[str, Any]) -> None:
        if role_of(service) != "actor":
            return
        steps = number(fields.get(ENV_STEPS))
        if steps is None:
            return
        last = self._last.get((service, ident))
        if last is None or steps < last:  # first sight, or the actor restarted from 0
            self.total += steps
        else:
            self.total += steps - last
        self._last[(service, ident)] = steps


class Recorder:
    """Writes scalars into one SummaryWriter; steps are seconds since the log directory's first start."""

    def __init__(self, logdir: str | Path, *, step_mode: str = "seconds", flush_secs: float = 5.0) -> None:
        from torch.utils.tensorboard import SummaryWriter

        if step_mode not in ("seconds", "env_steps"):
            raise ValueError(f"step_mode must be 'seconds' or 'env_steps', got {step_mode!r}")
        self.logdir = Path(logdir)
        self.logdir.mkdir(parents=True, exist_ok=True)
        self.step_mode = step_mode
        self.start = self._start_time()
        self.env_steps = EnvStepCounter()
        self._evaluations: dict[tuple[str, str], float] = {}  # the last evaluation count seen per evaluator
        self.writer = SummaryWriter(log_dir=str(self.logdir), flush_secs=max(1, int(flush_secs)))
        self.written = 0
        self._lock = threading.Lock()

    def _start_time(self) -> float:
        """The run's first start, kept in START_FILE so that a restarted recorder's steps go on
        from where they were; an unreadable file is set aside (`common.files.read_json_state`)."""
        path = self.logdir / START_FILE
        start = read_json_state(path, lambda data: float(data["start"]), logger=log,
                                instead="steps count from now (TensorBoard's time axis starts again)")
        if start is None:
            start = time.time()
            write_atomically(path, json.dumps({"start": start}))
        return start

    def step(self, wall_time: float | None = None) -> int:
        if self.step_mode == "env_steps":
            return int(self.env_steps.total)
        return max(0, int((wall_time if wall_time is not None else time.time()) - self.start))

    def record_message(self, service: str, ident: str, fields: dict[str, Any], wall_time: float | None = None,
                       confirmed: dict[str, int] | None = None) -> int:
        """Write one metrics message's scalars; returns how many. `confirmed`: per weights kind, the
        version its live source confirmed (`MetricsWatcher.confirmed_versions`), which caps the
        versions an evaluation reports; a kind without one gets no version tag."""
        wall_time = time.time() if wall_time is None else wall_time
        self.env_steps.observe(service, ident, fields)
        scalars = scalars_of(service, ident, fields)
        if role_of(service) == "evaluator":
            scalars.update(self._new_evaluation(service, ident, fields, confirmed or {}))
        return self._write(scalars, wall_time)

    def _new_evaluation(self, service: str, ident: str, fields: dict[str, Any],
                        confirmed: dict[str, int]) -> dict[str, float]:
        """The evaluator/... scalars when this message reports an evaluation not written yet."""
        count = number(fields.get(EVALUATIONS))
        if count is None or count < 1 or number(fields.get(EVALUATOR_TAGS["evaluator/greedy_success"])) is None:
            return {}
        if self._evaluations.get((service, ident)) == count:
            return {}
        self._evaluations[(service, ident)] = count
        out = {}
        for tag, name in EVALUATOR_TAGS.items():
            value = number(fields.get(name))
            if tag in EVALUATOR_VERSION_TAGS:
                value = at_most_confirmed(value, confirmed.get(EVALUATOR_VERSION_TAGS[tag]))
            if value is not None:
                out[tag] = value
        return out

    def record_summary(self, summary: dict[str, Any], wall_time: float | None = None) -> int:
        wall_time = time.time() if wall_time is None else wall_time
        scalars = aggregate_scalars(summary)
        scalars["actors/env_steps_total"] = self.env_steps.total
        return self._write(scalars, wall_time)

    def _write(self, scalars: dict[str, float], wall_time: float) -> int:
        step = self.step(wall_time)
        with self._lock:
            for tag, value in scalars.items():
                self.writer.add_scalar(tag, value, global_step=step, walltime=wall_time)
            self.written += len(scalars)
        return len(scalars)

    def flush(self) -> None:
        with self._lock:
            self.writer.flush()

    def close(self) -> None:
        with self._lock:
            self.writer.flush()
            self.writer.close()


# --------------------------------------------------------------------------------------------
# Reading back and plotting


def _event_dirs(logdir: Path) -> list[Path]:
    return sorted({p.parent for p in Path(logdir).rglob("events.out.tfevents.*")})


def read_scalars(logdir: str | Path) -> dict[str, list[tuple[float, int, float]]]:
    """{tag: [(wall_time, step, value), ...]} from every event file under `logdir`, sorted by step."""
    from tensorboard.backend.event_processing.event_accumulator import SCALARS, EventAccumulator

    merged: dict[str, list[tuple[float, int, float]]] = {}
    for directory in _event_dirs(Path(logdir)):
        accumulator = EventAccumulator(str(directory), size_guidance={SCALARS: 0})
        accumulator.Reload()
        for tag in accumulator.Tags().get("scalars", []):
            merged.setdefault(tag, []).extend((e.wall_time, e.step, e.value) for e in accumulator.Scalars(tag))
    for events in merged.values():
        events.sort(key=lambda e: (e[1], e[0]))
    return merged


PLOT_PANELS: list[tuple[str, list[str], str]] = [
    ("success rate (last 100 episodes)", ["actors/success_rate"], "success rate"),
    ("episode length (last 100 episodes)", ["actors/episode_length"], "actions"),
    ("discriminator accuracy", ["learners/discriminator/accuracy", "learners/discriminator/train_accuracy"],
     "accuracy"),
    ("losses", ["learners/discriminator/loss", "learners/explorer/loss", "learners/explorer/value_loss"], "loss"),
]


def plot_curves(logdir: str | Path, png_path: str | Path, *, x: str = "step") -> dict[str, int]:
    """Draw success rate, episode length, discriminator accuracy and losses vs time into a PNG.

    x='step' uses the recorded step (seconds since start, shown in minutes); x='wall' uses wall
    time since the first event. Returns {tag: points drawn}; a panel without data says so.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    scalars = read_scalars(logdir)
    step_mode = "seconds"
    if "actors/env_steps_total" in scalars and _steps_look_like_env_steps(scalars):
        step_mode = "env_steps"
    drawn: dict[str, int] = {}
    wall0 = min((events[0][0] for events in scalars.values() if events), default=0.0)
    figure, axes = plt.subplots(2, 2, figsize=(12, 8), constrained_layout=True)
    for axis, (title, tags, ylabel) in zip(axes.flat, PLOT_PANELS):
        any_data = False
        for tag in tags:
            events = scalars.get(tag, [])
            if not events:
                continue
            if x == "wall":
                xs = [(e[0] - wall0) / 60.0 for e in events]
            elif step_mode == "env_steps":
                xs = [e[1] for e in events]
            else:
                xs = [e[1] / 60.0 for e in events]
            axis.plot(xs, [e[2] for e in events], label=tag, linewidth=1.2)
            drawn[tag] = len(events)
            any_data = True
        axis.set_title(title)
        axis.set_ylabel(ylabel)
        axis.set_xlabel("env steps" if step_mode == "env_steps" and x != "wall" else "minutes")
        axis.grid(True, alpha=0.3)
        if any_data:
            axis.legend(fontsize=8)
        else:
            axis.text(0.5, 0.5, "no data", ha="center", va="center", transform=axis.transAxes, color="gray")
    figure.suptitle(f"tandem training curves: {Path(logdir)}")
    png_path = Path(png_path)
    png_path.parent.mkdir(parents=True, exist_ok=True)
    figure.savefig(png_path, dpi=110)
    plt.close(figure)
    return drawn


def _steps_look_like_env_steps(scalars: dict[str, list[tuple[float, int, float]]]) -> bool:
    """True when steps track the env-steps counter rather than seconds."""
    events = scalars.get("actors/env_steps_total", [])
    if len(events) < 2:
        return False
    return all(abs(step - value) < 1.0 for _, step, value in events[-5:]) and events[-1][2] > 0


def greedy_points(scalars: dict[str, list[tuple[float, int, float]]]) -> list[dict[str, float]]:
    """One {"minutes", "success", "actions", "explorer_version", "discriminator_version"} per
    recorded evaluation, in order. Minutes are the evaluator's `elapsed_s` (the run's wall time
    when the evaluation began); after a resume, whose clock starts again, the time of the run
    before is added, so minutes count training time. Without `elapsed_s` the recorded step is used.
    """
    by_event: dict[str, dict[tuple[float, int], float]] = {
        tag: {(wall, step): value for wall, step, value in scalars.get(tag, [])} for tag in EVALUATOR_TAGS
    }
    points = []
    offset = previous = 0.0
    for (wall, step), success in sorted(by_event["evaluator/greedy_success"].items()):
        elapsed = by_event["evaluator/elapsed_s"].get((wall, step))
        raw = float(step) if elapsed is None else elapsed
        if raw + offset < previous:  # a resumed run's evaluator counts from its own start
            offset = previous
        seconds = raw + offset
        previous = seconds
        # TensorBoard keeps float32, so a success of 0.95 comes back as 0.9499999881 and would
        # not count as reaching 0.95; the evaluator publishes it rounded to 4 places anyway.
        point = {"minutes": seconds / 60.0, "success": round(success, 4)}
        for name in ("greedy_actions", "explorer_version", "discriminator_version"):
            point[name.replace("greedy_", "")] = by_event[f"evaluator/{name}"].get((wall, step))
        points.append(point)
    return points


def minutes_to_reach(points: list[dict[str, float]], thresholds=GREEDY_THRESHOLDS) -> dict[float, dict | None]:
    """{threshold: the first point whose greedy success is at least it, or None}."""
    return {t: next((p for p in points if p["success"] >= t), None) for t in thresholds}


def greedy_table(points: list[dict[str, float]], thresholds=GREEDY_THRESHOLDS) -> str:
    """A Markdown table of the minutes needed to first reach each greedy success threshold."""
    lines = ["| greedy success | first reached at minute | explorer v | discriminator v | actions |",
             "|---|---|---|---|---|"]

    def cell(value: Any, digits: int = 0) -> str:
        return "-" if value is None else f"{value:.{digits}f}"

    for threshold, point in minutes_to_reach(points, thresholds).items():
        if point is None:
            best = max((p["success"] for p in points), default=None)
            lines.append(f"| >= {threshold:g} | not reached (best {cell(best, 3)}) | - | - | - |")
        else:
            lines.append(f"| >= {threshold:g} | {point['minutes']:.1f} | {cell(point.get('explorer_version'))} "
                         f"| {cell(point.get('discriminator_version'))} | {cell(point.get('actions'), 1)} |")
    return "\n".join(lines)


def plot_greedy(logdir: str | Path, png_path: str | Path, thresholds=GREEDY_THRESHOLDS) -> list[dict[str, float]]:
    """Greedy success and actions against wall-clock minutes, from the evaluator's recorded
    metrics under `logdir`, into a PNG; returns the points drawn."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    points = greedy_points(read_scalars(logdir))
    figure, (top, bottom) = plt.subplots(2, 1, figsize=(9, 7), sharex=True, constrained_layout=True)
    minutes = [p["minutes"] for p in points]
    if points:
        top.plot(minutes, [p["success"] for p in points], marker="o", markersize=3, linewidth=1.2)
        actions = [(p["minutes"], p["actions"]) for p in points if p.get("actions") is not None]
        if actions:
            bottom.plot(*zip(*actions), marker="o", markersize=3, linewidth=1.2, color="tab:orange")
    else:
        top.text(0.5, 0.5, "no evaluations recorded", ha="center", va="center", transform=top.transAxes,
                 color="gray")
    # One label per evaluation: thresholds first reached at the same one share it (they overlapped).
    reached: dict[int, tuple[dict, list[float]]] = {}
    for threshold, point in minutes_to_reach(points, thresholds).items():
        top.axhline(threshold, color="gray", linewidth=0.6, linestyle=":")
        if point is not None:
            reached.setdefault(id(point), (point, []))[1].append(threshold)
    for row, (point, reached_there) in enumerate(reached.values()):
        top.annotate(f"{' / '.join(f'{t:g}' for t in reached_there)} at {point['minutes']:.0f} min",
                     (point["minutes"], point["success"]), textcoords="offset points",
                     xytext=(6, -12 - 10 * row), fontsize=8)
    top.set_ylim(0.0, 1.02)
    top.set_ylabel("greedy success")
    top.set_title("greedy success (evaluator: fixed seed, newest weights)")
    bottom.set_ylabel("mean actions")
    bottom.set_xlabel("wall-clock minutes since the run started")
    for axis in (top, bottom):
        axis.grid(True, alpha=0.3)
    figure.suptitle(f"tandem greedy evaluation: {Path(logdir)}")
    png_path = Path(png_path)
    png_path.parent.mkdir(parents=True, exist_ok=True)
    figure.savefig(png_path, dpi=110)
    plt.close(figure)
    return points


# --------------------------------------------------------------------------------------------
# Command


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_common_arguments(parser, default_id=None)
    parser.add_argument("--logdir", required=True, help="directory for the TensorBoard event files")
    parser.add_argument("--step", choices=("seconds", "env_steps"), default="seconds",
                        help="x axis: seconds since the first recording here (default) or total env steps")
    parser.add_argument("--interval", type=float, default=2.0, help="seconds between aggregate scalars")
    parser.add_argument("--flush-secs", type=float, default=5.0, help="seconds between flushes to disk")
    parser.add_argument("--seconds", type=float, default=0.0, help="stop after this long (0: until a signal)")
    parser.add_argument("--plot", metavar="PNG", help="draw the curves already in --logdir into PNG and exit")
    parser.add_argument("--greedy", metavar="PNG",
                        help="draw the evaluator's greedy success against minutes into PNG, print the minutes "
                             "to reach 0.8, 0.9, 0.95 and 0.98, and exit")


def record(config: Any, logdir: str | Path, stop: threading.Event, *, step_mode: str = "seconds",
           interval: float = 2.0, flush_secs: float = 5.0, seconds: float = 0.0,
           ready: threading.Event | None = None) -> dict[str, Any]:
    """Record until `stop` is set (or `seconds` passed); returns counts. Always closes the writer."""
    keys = Keys(config.transport.run)
    recorder = Recorder(logdir, step_mode=step_mode, flush_secs=flush_secs)
    inbox: queue.SimpleQueue = queue.SimpleQueue()
    messages = 0
    deadline = time.monotonic() + seconds if seconds > 0 else None
    try:
        with open_client(config.transport, wait=30.0) as session:
            with MetricsWatcher(session, keys, listener=lambda s, i, e: inbox.put((s, i, e)),
                                pin_sources=config.transport.pin_sources) as watcher:
                print(f"tandem record ready: run {keys.run!r} into {recorder.logdir}", flush=True)
                if ready is not None:
                    ready.set()
                next_summary = time.monotonic() + interval
                next_flush = time.monotonic() + flush_secs
                while True:
                    finished = stop.is_set() or (deadline is not None and time.monotonic() >= deadline)
                    try:
                        while True:
                            service, ident, entry = inbox.get_nowait()
                            recorder.record_message(service, ident, entry["fields"], entry["received"],
                                                    confirmed=watcher.confirmed_versions())
                            messages += 1
                    except queue.Empty:
                        pass
                    now = time.monotonic()
                    if now >= next_summary or finished:
                        recorder.record_summary(watcher.summary())
                        next_summary = now + interval
                    if now >= next_flush:
                        recorder.flush()
                        next_flush = now + flush_secs
                    if finished:
                        break
                    stop.wait(0.25)
    finally:
        recorder.close()
        log.info("recorded %d messages, %d scalars into %s", messages, recorder.written, recorder.logdir)
    return {"messages": messages, "scalars": recorder.written, "logdir": str(recorder.logdir)}


def run(args: argparse.Namespace) -> int:
    configure_logging(args.log_level)
    if args.plot or args.greedy:
        if args.plot:
            drawn = plot_curves(args.logdir, args.plot)
            print(f"curves drawn to {args.plot}: "
                  + (", ".join(f"{t} ({n})" for t, n in drawn.items()) or "no data"))
        if args.greedy:
            points = plot_greedy(args.logdir, args.greedy)
            print(f"greedy success of {len(points)} evaluations drawn to {args.greedy}")
            print(greedy_table(points))
        return 0
    config = config_from_args(args)
    stop = threading.Event()

    def _stop(signum: int, _frame: Any) -> None:
        log.info("signal %d: flushing and stopping", signum)
        stop.set()

    previous = {sig: signal.signal(sig, _stop) for sig in (signal.SIGINT, signal.SIGTERM)}
    try:
        counts = record(config, args.logdir, stop, step_mode=args.step, interval=args.interval,
                        flush_secs=args.flush_secs, seconds=args.seconds)
    except Exception as error:  # noqa: BLE001 - e.g. no router answers
        log.error("record failed: %s", error)
        return 1
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
    print(f"tandem record: {counts['messages']} messages, {counts['scalars']} scalars in {counts['logdir']}",
          flush=True)
    return 0


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="tandem record", description=__doc__.splitlines()[0])
    add_arguments(parser)
    return run(parser.parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
