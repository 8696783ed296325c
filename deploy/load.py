"""`tandem load`: synthetic actors at full speed into one real buffer (issue 20, goal 7).

It starts a real router and a real buffer service (``tandem router``, ``tandem buffer``, on a
free loopback port, with the preset's settings and a temporary state folder), then, for each
stage of ``--clients`` (by default 1, the baseline, then 16), that many client processes publish
real `GridBatch` and `Segment` messages as fast as the transport takes them, each with its own
sender id and sequence numbers, through the same `MessagePublisher` an actor uses. The grids are
synthetic episodes (`common.bench.buffer.synthetic_episode`) and the mix is an actor's: one
segment of the preset's shape (actor.segment_length x actor.num_envs) per ``--batches-per-segment``
grid batches of actor.publish_grids_every grids (24: what a posemix-shifts actor with guests sent).
Meanwhile this process samples as both learners do, one request in flight each: batches of
discriminator.batch_size grids, and up to 4 segments.

For each stage it reports

- grids/s and segments/s ingested: the store's inserted_total and the segment queue's put_total,
  over the stage's publishing time;
- what was sent, received and accepted, and where anything dropped is counted: sequence gaps and
  numbers lost (`SequenceTracker`), refused messages, segments the queue dropped as full or stale;
- the buffer's and the router's RSS, at the start and at most during the stage;
- the learners' sample latency (p50, p95, max) and how many requests were refused.

"Nothing accepted may be lost": every grid the buffer's subscriber accepted must be in the
store's inserted_total once the stage has drained, and the stage says so. It asserts nothing and
prints a Markdown table (and ``--json PATH`` writes the figures).

    tandem load                                   # 1 then 16 clients, 30 s each, posemix-shifts sizes
    tandem load --clients 16 --seconds 60 --json /tmp/load.json
"""

from __future__ import annotations

import argparse
import contextlib
import json
import multiprocessing
import os
import queue
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
import uuid
from pathlib import Path
from typing import Any

import numpy as np

REPO_ROOT = Path(__file__).resolve().parent.parent
READY_TIMEOUT_S = 120.0
DRAIN_TIMEOUT_S = 60.0
POOL_EPISODES = 6  # synthetic episodes per client, cycled under fresh episode ids
POOL_ACTIONS = 400
RELEASE_TIMEOUT_S = 120.0


# --------------------------------------------------------------------------------------------
# The synthetic actor (a spawned process: zenoh sessions do not survive fork)


def _segment(config: Any, grids: np.ndarray, rng: np.random.Generator) -> Any:
    """One PPO segment of the preset's shape, its observations drawn from `grids` with a marker."""
    from common.sim.grid import CURRENT, FREE
    from common.transport.messages import Segment

    steps, envs = config.actor.segment_length, config.actor.num_envs
    obs = grids[rng.integers(len(grids), size=steps * envs)].copy()
    flat = obs.reshape(len(obs), -1)
    free = flat == FREE
    # the marker on a free cell of each grid (the first one; every synthetic grid has some)
    flat[np.arange(len(flat)), free.argmax(axis=1)] = CURRENT
    shape = (steps, envs)
    return Segment(
        obs=obs.reshape(steps, envs, *obs.shape[1:]),
        actions=rng.integers(4, size=shape).astype(np.int8),
        logprobs=np.full(shape, np.log(0.25), dtype=np.float32),
        values=rng.random(shape, dtype=np.float32),
        rewards=(rng.random(shape) < 0.02).astype(np.float32),
        dones=rng.random(shape) < 0.02,
        bootstrap_values=rng.random(envs, dtype=np.float32),
        bootstrap_dones=np.zeros(envs, dtype=bool),
        explorer_version=0, discriminator_version=0,
    )


class _EpisodeStream:
    """Batches of `size` grids cut from a pool of synthetic episodes, each pass under fresh
    episode ids, so that the store sees new episodes throughout, as from a real actor."""

    def __init__(self, sender: str, size: int, num_classes: int, object_set: str, rng: np.random.Generator):
        from common.bench.buffer import synthetic_episode

        episodes = [synthetic_episode(rng, num_classes=num_classes, actions=POOL_ACTIONS)
                    for _ in range(POOL_EPISODES)]
        self.grids = np.concatenate([g for g, _, _ in episodes])
        self.labels = np.concatenate([np.full(len(g), label, dtype=np.int16) for g, label, _ in episodes])
        self.steps = np.concatenate([s for _, _, s in episodes]).astype(np.int32)
        self.episode = np.concatenate([np.full(len(g), i) for i, (g, _, _) in enumerate(episodes)])
        self.ends = np.zeros(len(self.grids), dtype=bool)
        self.ends[np.cumsum([len(g) for g, _, _ in episodes]) - 1] = True
        self.sender, self.size, self.num_classes, self.object_set = sender, size, num_classes, object_set
        self.position = 0
        self.passes = 0

    def next_batch(self) -> Any:
        from common.transport.messages import GridBatch, episode_id

        rows = (self.position + np.arange(self.size)) % len(self.grids)
        passes = self.passes + (self.position + np.arange(self.size)) // len(self.grids)
        ids = np.array([episode_id(self.sender, int(p) * POOL_EPISODES + int(e))
                        for p, e in zip(passes, self.episode[rows])], dtype=np.int64)
        self.position += self.size
        self.passes += self.position // len(self.grids)
        self.position %= len(self.grids)
        return GridBatch(grids=self.grids[rows], labels=self.labels[rows], episode_ids=ids,
                         step_indices=self.steps[rows], episode_end=self.ends[rows],
                         num_classes=self.num_classes, object_set=self.object_set,
                         explorer_version=0, discriminator_version=0)


def synthetic_actor(index: int, endpoint: str, config_path: str, batches_per_segment: int,
                    go: Any, stop: Any, release: Any, results: Any) -> None:
    """Publish grid batches and segments as fast as the transport takes them, from `go` to `stop`;
    keep the session open until `release`: closing it discards what zenoh still holds to send."""
    from common.config.build import build_config
    from common.sim.objects import load_object_set
    from common.transport.pubsub import MessagePublisher
    from common.transport.session import open_session, zenoh_message_limit
    from common.transport.keys import Keys

    config = build_config(toml_path=config_path)
    keys = Keys(config.transport.run)
    sender = f"load{index}-{uuid.uuid4().hex[:4]}"
    rng = np.random.default_rng(index)
    object_set = load_object_set(config.objects.set)
    stream = _EpisodeStream(sender, config.actor.publish_grids_every, object_set.num_classes, object_set.spec, rng)
    segment = _segment(config, stream.grids, rng)
    limit = zenoh_message_limit(config.transport)
    with open_session("client", connect=[endpoint], wait=30.0, shared_memory=config.transport.shared_memory) as session:
        grids = MessagePublisher(session, keys.grids, sender, reliable=True, max_message_bytes=limit)
        segments = MessagePublisher(session, keys.segments, sender, reliable=True, max_message_bytes=limit)
        results.put(("ready", index))
        go.wait()
        batches = sent_grids = sent_segments = 0
        began = time.monotonic()
        while not stop.is_set():
            batch = stream.next_batch()
            grids.publish(batch)
            batches += 1
            sent_grids += len(batch)
            if batches % batches_per_segment == 0:
                segments.publish(segment)
                sent_segments += 1
        results.put(("done", index, {
            "sender": sender, "seconds": time.monotonic() - began, "grids": sent_grids, "grid_batches": batches,
            "segments": sent_segments, "grid_publisher": grids.stats(), "segment_publisher": segments.stats(),
        }))
        release.wait(RELEASE_TIMEOUT_S)  # the buffer has taken in everything (or stopped moving)
        grids.close()
        segments.close()


# --------------------------------------------------------------------------------------------
# The real services


class ServiceProcess:
    """A `tandem <service>` subprocess with its output in a log file."""

    def __init__(self, name: str, argv: list[str], log_path: Path, ready_text: str) -> None:
        self.name = name
        self.log_path = log_path
        self.log = open(log_path, "w")
        env = {**os.environ, "PYTHONPATH": str(REPO_ROOT) + os.pathsep + os.environ.get("PYTHONPATH", "")}
        self.process = subprocess.Popen([sys.executable, "-m", "common.cli", *argv], stdout=self.log,
                                        stderr=subprocess.STDOUT, cwd=REPO_ROOT, env=env, start_new_session=True)
        deadline = time.monotonic() + READY_TIMEOUT_S
        while ready_text not in log_path.read_text(errors="replace"):
            if self.process.poll() is not None or time.monotonic() > deadline:
                raise RuntimeError(f"{name} did not start; its log:\n{log_path.read_text(errors='replace')[-3000:]}")
            time.sleep(0.1)

    def rss_mib(self) -> float:
        import psutil

        with contextlib.suppress(psutil.Error):
            return psutil.Process(self.process.pid).memory_info().rss / 2**20
        return float("nan")

    def stop(self) -> None:
        with contextlib.suppress(ProcessLookupError):
            os.killpg(self.process.pid, signal.SIGTERM)
        try:
            self.process.wait(15)
        except subprocess.TimeoutExpired:
            with contextlib.suppress(ProcessLookupError):
                os.killpg(self.process.pid, signal.SIGKILL)
            self.process.wait(5)
        self.log.close()


class Sampler(threading.Thread):
    """One learner's requests, one in flight, as fast as the buffer answers: latency and refusals."""

    def __init__(self, session: Any, keys: Any, config: Any, kind: str) -> None:
        super().__init__(daemon=True, name=f"sample {kind}")
        self.session, self.keys, self.config, self.kind = session, keys, config, kind
        self.latencies: list[float] = []
        self.items = 0
        self.refused = 0
        self.failed = 0
        self.running = threading.Event()
        self.finished = threading.Event()
        self.seq = 0

    def _request(self) -> tuple[bytes, bytes, str]:
        from common.transport.messages import SampleRequest, SegmentRequest

        self.seq += 1
        if self.kind == "grids":
            message = SampleRequest(batch_size=self.config.discriminator.batch_size, sender="load-sampler", seq=self.seq)
            return (*message.encode(), self.keys.buffer_sample)
        message = SegmentRequest(max_segments=4, min_explorer_version=0, sender="load-sampler", seq=self.seq)
        return (*message.encode(), self.keys.buffer_segments)

    def run(self) -> None:
        from common.transport.query import RequestError, request_async
        from common.transport.codec import WireError
        from common.transport.messages import SampleReply, SegmentReply

        limit = self.config.transport.max_message_bytes
        while not self.finished.is_set():
            if not self.running.is_set():
                self.running.wait(0.1)
                continue
            payload, attachment, key = self._request()
            started = time.monotonic()
            try:
                reply = request_async(self.session, key, payload, attachment, timeout=10.0).one()
                decoder = SampleReply if self.kind == "grids" else SegmentReply
                answer = decoder.decode(reply.payload, reply.attachment, limit)
            except (RequestError, WireError):
                self.failed += 1
                time.sleep(0.05)
                continue
            if self.running.is_set():
                self.latencies.append(time.monotonic() - started)
            if answer.status != "ok":
                self.refused += 1
                time.sleep(0.01)  # the learners back off too
                continue
            self.items += len(answer.grids) if self.kind == "grids" else len(answer.segments)

    def take(self) -> dict[str, Any]:
        """This stage's figures; starts the next stage's afresh."""
        latencies = np.array(self.latencies) * 1000.0
        out = {"requests": len(latencies), "items": self.items, "refused": self.refused, "failed": self.failed,
               "latency_ms": ({"p50": float(np.percentile(latencies, 50)), "p95": float(np.percentile(latencies, 95)),
                               "max": float(latencies.max())} if len(latencies) else None)}
        self.latencies, self.items, self.refused, self.failed = [], 0, 0, 0
        return out


def _buffer_fields(watch: Any) -> dict[str, Any]:
    snapshot = watch.snapshot()["latest"]
    return next((entry["fields"] for (service, _), entry in snapshot.items() if service == "buffer"), {})


def _fresh_buffer_fields(watch: Any, after: float, timeout: float = 20.0) -> dict[str, Any]:
    """The buffer's first metrics message sent after `after` (time.time())."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        snapshot = watch.snapshot()["latest"]
        for (service, _), entry in snapshot.items():
            if service == "buffer" and (entry.get("time") or 0) > after:  # stamped by the buffer
                return entry["fields"]
        time.sleep(0.2)
    return _buffer_fields(watch)


def _counters(fields: dict[str, Any]) -> dict[str, int]:
    """The buffer's cumulative counters that a stage's figures are differences of."""
    grids = fields.get("grids_received", {})
    segments = fields.get("segments_received", {})
    queue_stats = fields.get("segment_queue", {})
    seq = fields.get("seq", {})
    return {
        "grids_received": grids.get("received", 0), "grid_batches_accepted": grids.get("accepted", 0),
        "grid_batches_rejected": grids.get("rejected", 0),
        "segments_received": segments.get("received", 0), "segments_accepted": segments.get("accepted", 0),
        "segments_rejected": segments.get("rejected", 0),
        "inserted_total": fields.get("inserted_total", 0), "evicted_total": fields.get("evicted_total", 0),
        "segments_put": queue_stats.get("put_total", 0), "segments_queued": queue_stats.get("accepted", 0),
        "segments_dropped_full": queue_stats.get("dropped_full", 0),
        "segments_dropped_stale": queue_stats.get("dropped_stale", 0),
        "segments_taken": queue_stats.get("taken_segments", 0),
        "grid_seq_lost": seq.get("grids", {}).get("lost", 0), "grid_seq_gaps": seq.get("grids", {}).get("gaps", 0),
        "segment_seq_lost": seq.get("segments", {}).get("lost", 0),
        "segment_seq_gaps": seq.get("segments", {}).get("gaps", 0),
    }


def run_stage(clients: int, seconds: float, config_path: Path, endpoint: str, batches_per_segment: int,
              watch: Any, samplers: list[Sampler], services: dict[str, ServiceProcess]) -> dict[str, Any]:
    context = multiprocessing.get_context("spawn")
    go, stop, release, results = context.Event(), context.Event(), context.Event(), context.Queue()
    workers = [context.Process(target=synthetic_actor, daemon=True,
                               args=(i, endpoint, str(config_path), batches_per_segment, go, stop, release, results))
               for i in range(clients)]
    for worker in workers:
        worker.start()
    ready = 0
    while ready < clients:
        message = results.get(timeout=READY_TIMEOUT_S)
        ready += message[0] == "ready"
    before = _counters(_fresh_buffer_fields(watch, time.time()))
    rss_start = {name: service.rss_mib() for name, service in services.items()}
    rss_max = dict(rss_start)
    for sampler in samplers:
        sampler.take()
        sampler.running.set()
    began = time.monotonic()
    go.set()
    while time.monotonic() - began < seconds:
        time.sleep(0.5)
        for name, service in services.items():
            rss_max[name] = max(rss_max[name], service.rss_mib())
    stop.set()
    publishing_s = time.monotonic() - began
    # what the buffer had taken in by the stop: its rates (it drains the rest afterwards)
    at_stop = _counters(_fresh_buffer_fields(watch, time.time()))
    window_s = time.monotonic() - began  # to that metrics message: the rates err low, not high
    sent = []
    while len(sent) < clients:
        message = results.get(timeout=120.0)
        if message[0] == "done":
            sent.append(message[2])
    for sampler in samplers:
        sampler.running.clear()
    sampled = {sampler.kind: sampler.take() for sampler in samplers}
    # drained: the buffer has received every message sent, or its counters stood still for 3 s
    sent_batches = sum(s["grid_batches"] for s in sent)
    sent_segments = sum(s["segments"] for s in sent)
    deadline, still, after = time.monotonic() + DRAIN_TIMEOUT_S, 0, before
    while time.monotonic() < deadline:
        last, after = after, _counters(_fresh_buffer_fields(watch, time.time()))
        if (after["grids_received"] - before["grids_received"] >= sent_batches
                and after["segments_received"] - before["segments_received"] >= sent_segments):
            break
        still = still + 1 if after == last else 0
        if still >= 6:  # metrics every 0.5 s
            break
    release.set()
    for worker in workers:
        worker.join(30)
    for name, service in services.items():
        rss_max[name] = max(rss_max[name], service.rss_mib())
    delta = {key: after[key] - before[key] for key in after}
    sent_grids = sum(s["grids"] for s in sent)
    batch_size = sent_grids // sent_batches if sent_batches else 0
    accepted_grids = delta["inserted_total"]
    return {
        "clients": clients, "seconds": publishing_s, "sent": {
            "grids": sent_grids, "grid_batches": sent_batches, "segments": sent_segments,
            "blocked_s": round(sum(s["grid_publisher"]["blocked_s"] + s["segment_publisher"]["blocked_s"]
                                   for s in sent), 1),
            "dropped_oversized": sum(s["grid_publisher"].get("dropped_oversized", 0)
                                     + s["segment_publisher"].get("dropped_oversized", 0) for s in sent),
        },
        "buffer": delta,
        "grids_per_s": (at_stop["inserted_total"] - before["inserted_total"]) / window_s,
        "segments_per_s": (at_stop["segments_put"] - before["segments_put"]) / window_s,
        "sent_grids_per_s": sent_grids / publishing_s,
        "rss_mib": {"start": rss_start, "max": rss_max},
        "sampling": sampled,
        # "nothing accepted may be lost": the grids of every batch the subscriber accepted are in
        # the store's inserted_total (each batch holds actor.publish_grids_every grids)
        "accepted_not_stored": delta["grid_batches_accepted"] * batch_size - accepted_grids,
    }


def markdown(stages: list[dict[str, Any]], preset: str) -> str:
    lines = [f"Preset {preset!r} message sizes; one real router and buffer on this machine.", "",
             "| clients | grids/s | segments/s | grids sent / stored | batches lost (seq) | refused | segments dropped (full / stale) "
             "| buffer RSS MiB (start / max) | router RSS MiB (start / max) | grid sample p50 / p95 ms | segment sample p50 / p95 ms |",
             "| ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: |"]
    for stage in stages:
        b, rss, sampling = stage["buffer"], stage["rss_mib"], stage["sampling"]

        def latency(kind: str) -> str:
            figures = sampling.get(kind, {}).get("latency_ms")
            return f"{figures['p50']:.0f} / {figures['p95']:.0f}" if figures else "-"

        lines.append(
            f"| {stage['clients']} | {stage['grids_per_s']:,.0f} | {stage['segments_per_s']:.1f} "
            f"| {stage['sent']['grids']:,} / {b['inserted_total']:,} | {b['grid_seq_lost']} + {b['segment_seq_lost']} "
            f"| {b['grid_batches_rejected'] + b['segments_rejected']} "
            f"| {b['segments_dropped_full']} / {b['segments_dropped_stale']} "
            f"| {rss['start']['buffer']:.0f} / {rss['max']['buffer']:.0f} "
            f"| {rss['start']['router']:.0f} / {rss['max']['router']:.0f} "
            f"| {latency('grids')} | {latency('segments')} |")
    return "\n".join(lines)


def run(args: argparse.Namespace) -> int:
    from common.config.build import build_config, to_toml
    from common.transport.session import open_session
    from common.transport.keys import Keys
    from deploy.soak import free_port
    from services.metrics.watcher import MetricsWatcher

    stages = [int(n) for n in str(args.clients).split(",")]
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    run_name = f"load-{uuid.uuid4().hex[:6]}"
    workdir = Path(tempfile.mkdtemp(prefix="tandem-load-"))
    config = build_config(args.preset, overrides=[
        f"transport.run={run_name}", f"transport.listen={endpoint}", f"transport.router={endpoint}",
        f"learner.checkpoint_dir={workdir / 'checkpoints'}", "buffer.metrics_interval=0.5",
        *args.set])
    config_path = workdir / "config.toml"
    config_path.write_text(to_toml(config))
    services: dict[str, ServiceProcess] = {}
    results: list[dict[str, Any]] = []
    try:
        services["router"] = ServiceProcess("router", ["router", "--config", str(config_path), "--listen", endpoint,
                                                "--run", run_name, "--id", "router"],
                                     workdir / "router.log", "tandem router ready")
        services["buffer"] = ServiceProcess("buffer", ["buffer", "--config", str(config_path), "--id", "0"],
                                     workdir / "buffer.log", "tandem buffer 0 ready")
        with open_session("client", connect=[endpoint], wait=30.0, shared_memory=config.transport.shared_memory) \
                as session, MetricsWatcher(session, Keys(run_name)) as watch:
            samplers = [Sampler(session, Keys(run_name), config, kind) for kind in ("grids", "segments")]
            for sampler in samplers:
                sampler.start()
            for clients in stages:
                print(f"tandem load: {clients} client(s) for {args.seconds:g} s ...", flush=True)
                stage = run_stage(clients, args.seconds, config_path, endpoint, args.batches_per_segment, watch,
                                  samplers, services)
                results.append(stage)
                print(f"tandem load: {clients} client(s): {stage['grids_per_s']:,.0f} grids/s, "
                      f"{stage['segments_per_s']:.1f} segments/s", flush=True)
            for sampler in samplers:
                sampler.finished.set()
            for sampler in samplers:
                sampler.join(15)
    finally:
        for service in reversed(list(services.values())):
            service.stop()
        if not args.keep:
            shutil.rmtree(workdir, ignore_errors=True)
    print(markdown(results, args.preset))
    for stage in results:
        b = stage["buffer"]
        lost = stage["sent"]["grids"] - b["inserted_total"]
        print(f"{stage['clients']} client(s): {stage['sent']['grids']:,} grids sent, {b['inserted_total']:,} stored"
              f" ({lost:,} not stored: {b['grid_seq_lost']} grid batches lost in transport (sequence gaps), "
              f"{b['grid_batches_rejected']} refused; accepted but not stored: {stage['accepted_not_stored']:,})"
              f"; segments: {stage['sent']['segments']} sent, "
              f"{b['segments_put']} offered to the queue, {b['segments_dropped_full']} dropped as the queue was full, "
              f"{b['segments_taken']} taken by the sampler; publishers blocked {stage['sent']['blocked_s']} s in all")
    if args.json:
        Path(args.json).write_text(json.dumps({"preset": args.preset, "stages": results}, indent=1))
    return 0


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--clients", default="1,16", help="client counts, one stage each (default 1,16: "
                                                         "the baseline, then the issue's 16)")
    parser.add_argument("--seconds", type=float, default=30.0, help="publishing time per stage")
    parser.add_argument("--preset", default="posemix-shifts", help="whose message sizes and buffer settings")
    parser.add_argument("--set", action="append", default=[], metavar="SECTION.FIELD=VALUE",
                        help="config override (repeatable)")
    parser.add_argument("--batches-per-segment", type=int, default=24,
                        help="grid batches per segment from each client (24: a posemix-shifts actor's mix)")
    parser.add_argument("--json", default=None, help="write the figures here")
    parser.add_argument("--keep", action="store_true", help="keep the services' logs and state folder")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="tandem load", description=__doc__.splitlines()[0])
    add_arguments(parser)
    return run(parser.parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
