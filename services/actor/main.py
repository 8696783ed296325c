"""`tandem actor`: K PyBullet envs in one process, publishing grids and PPO segments over Zenoh.

The algorithm is `common.training.actor_core.ActorCore` (the authors' episode loop, batched inference over
K envs). This service is the transport around it:

- a sink that publishes labelled grids as `GridBatch` on keys.grids and PPO segments as
  `Segment` on keys.segments, both reliable with congestion control BLOCK and a sequence number
  per message (a slow buffer slows the actor down instead of losing data, and a gap shows up in
  the buffer's sequence tracker), and that folds finished episodes into the metrics;
- a `WeightsClient` for each of "explorer" and "discriminator" that fetches in the background
  (at start, so a late joiner gets the current weights at once, and on every newer notice). The
  fetch thread also decodes the bytes (`state_dict_from_bytes`), so the step loop only swaps
  the decoded tensors in at the start of its next tick: new weights are in use within a tick of
  their arrival, and a slow fetch never stalls stepping;
- heartbeat metrics every `actor.metrics_interval` seconds (see `ActorService.metrics`),
  including the weight-broadcast latency: learner publish (`WeightsNotice.published_at`, wall
  clock) to the tick that first uses the weights. Weights published before this actor started
  are its initial pickup, reported as their age, not as broadcast latency.

Until explorer weights exist ActorCore moves at random and emits no segments, and until
discriminator weights exist no episode ends early: the paper's initial random buffer.

    tandem actor --connect tcp/HOST:7447 --envs 8 [--preset cpu2] [--set section.field=value]
"""

from __future__ import annotations

import argparse
import logging
import sys
import threading
import time
import zlib
from collections import deque
from dataclasses import dataclass
from typing import Any

import numpy as np

from common.training.actor_core import ActorCore, EpisodeRecord
from common.nets.checkpoint import state_dict_from_bytes
from common.transport.metrics_schema import ACTOR as ACTOR_METRICS
from common.config.modes import trained_kinds
from common.config.schema import TandemConfig
from common.transport.pubsub import MessagePublisher
from common.transport.session import zenoh_message_limit
from common.transport.weights_client import WeightsClient
from common.transport.keys import WEIGHT_KINDS
from common.transport.messages import GridBatch, Segment, Weights
from services.base import Service, add_common_arguments, run_service, set_torch_threads

log = logging.getLogger("tandem.actor")

EPISODE_WINDOW = 100  # episodes over which success rate, length and confident-end rate are taken


@dataclass
class _Decoded:
    """Weights fetched and decoded on the fetch thread, waiting for the step loop."""

    version: int
    state_dict: dict
    published_at: float
    arrived_at: float  # wall clock when decoding finished


class _Latency:
    """Publish -> first use, seconds, of the weight versions this actor saw being published."""

    def __init__(self) -> None:
        self.last: float | None = None
        self.total = 0.0
        self.count = 0
        self.max = 0.0

    def add(self, seconds: float) -> None:
        self.last = seconds
        self.total += seconds
        self.count += 1
        self.max = max(self.max, seconds)

    @property
    def mean(self) -> float | None:
        return self.total / self.count if self.count else None

    def stats(self) -> dict[str, Any]:
        return {
            "last_s": None if self.last is None else round(self.last, 4),
            "mean_s": None if self.mean is None else round(self.mean, 4),
            "max_s": round(self.max, 4) if self.count else None,
            "count": self.count,
        }


class ActorService(Service):
    name = "actor"

    def __init__(self, config: TandemConfig, instance_id: str | None = None, seed: int | None = None) -> None:
        super().__init__(config, instance_id)
        self.metrics_interval = config.actor.metrics_interval
        # Distinct actors explore differently: the run's seed mixed with this actor's id.
        self.seed = seed if seed is not None else int(
            np.random.SeedSequence([config.seed, zlib.crc32(self.id.encode())]).generate_state(1)[0]
        )
        self.core: ActorCore | None = None
        self.object_set = ""
        self.started_wall = time.time()
        self._lock = threading.Lock()
        self._pending: dict[str, _Decoded] = {}
        self._clients: dict[str, WeightsClient] = {}
        self._latency = {kind: _Latency() for kind in WEIGHT_KINDS}
        self._initial_age: dict[str, float] = {}
        self._last_latency: float | None = None  # the latest publish -> use of either kind
        self.weights_applied = {kind: 0 for kind in WEIGHT_KINDS}
        self.weights_rejected = {kind: 0 for kind in WEIGHT_KINDS}
        self.episodes: deque[EpisodeRecord] = deque(maxlen=EPISODE_WINDOW)
        self.episodes_total = 0
        self.grids_published = 0
        self.grid_batches_published = 0
        self.segments_published = 0
        self.publish_errors = 0
        self._rate_mark = (time.monotonic(), 0, 0)  # (time, env steps, episodes) at the last metrics

    # -- setup -----------------------------------------------------------------------------------
    def setup(self, session) -> None:
        set_torch_threads(1)
        # A message above the receivers' zenoh limit would vanish: refused, counted and logged instead.
        limit = zenoh_message_limit(self.config.transport)
        self.grid_publisher = self.closing(MessagePublisher(session, self.keys.grids, self.id, reliable=True,
                                                            max_message_bytes=limit))
        self.segment_publisher = self.closing(MessagePublisher(session, self.keys.segments, self.id, reliable=True,
                                                               max_message_bytes=limit))
        self.core = ActorCore(self.config, self.id, self, seed=self.seed)
        self.object_set = self.core.env.object_set.spec
        self._rate_mark = (time.monotonic(), 0, 0)
        for kind in trained_kinds(self.config):  # a fixed explorer or ICP needs no weights
            # Created after the core exists: the first fetch (at once) may finish before setup does.
            self._clients[kind] = self.closing(WeightsClient(
                session, self.keys, kind, accept=self._on_weights,
                poll_interval=self.config.actor.weights_poll, max_bytes=self.config.transport.max_message_bytes,
                pinned=self.config.transport.pin_sources,
            ))
        log.info("actor %s: %d envs, objects %r, explorer %s (%s), discriminator %s (%s), seed %d", self.id,
                 self.core.num_envs, self.object_set, self.config.actor.explorer, self.config.network.explorer_arch,
                 self.config.episode.discriminator, self.config.network.discriminator_arch, self.seed)

    # -- weights (fetch thread) ------------------------------------------------------------------
    def _on_weights(self, weights: Weights) -> None:
        """Decode fetched weights for the step loop; raises (the client then keeps the previous
        ones and counts the refusal) on another arch, undecodable bytes or non-finite values."""
        notice = weights.notice
        kind = notice.kind
        expected_arch = self.config.network.explorer_arch if kind == "explorer" else self.config.network.discriminator_arch
        if notice.arch != expected_arch:
            self.weights_rejected[kind] += 1
            raise ValueError(f"{kind} weights v{notice.version} are arch {notice.arch!r}, this actor runs "
                             f"{expected_arch!r}")
        try:
            state_dict = state_dict_from_bytes(weights.data)  # refuses NaN and infinity too
        except Exception:
            self.weights_rejected[kind] += 1
            raise
        with self._lock:
            # The client hands over versions in the order it follows them (a new source may start
            # below the version in use: common.transport.versions), so the latest handed over wins.
            self._pending[kind] = _Decoded(notice.version, state_dict, notice.published_at, time.time())

    def _apply_weights(self) -> None:
        with self._lock:
            if not self._pending:
                return
            pending, self._pending = self._pending, {}
        core = self.core
        for kind, decoded in pending.items():
            in_use = core.explorer_version if kind == "explorer" else core.discriminator_version
            if decoded.version == in_use:
                continue
            try:
                if kind == "explorer":
                    core.set_explorer_weights(decoded.version, decoded.state_dict)
                else:
                    core.set_discriminator_weights(decoded.version, decoded.state_dict)
            except Exception as error:  # noqa: BLE001 - e.g. shapes that do not fit this net
                self.weights_rejected[kind] += 1
                log.error("%s weights v%d do not load: %s", kind, decoded.version, error)
                continue
            self.weights_applied[kind] += 1
            now = time.time()
            if decoded.published_at >= self.started_wall:
                self._last_latency = max(0.0, now - decoded.published_at)
                self._latency[kind].add(self._last_latency)
            else:
                self._initial_age[kind] = now - decoded.published_at
            log.info("%s weights v%d in use (%.3f s after publication)", kind, decoded.version,
                     now - decoded.published_at)

    # -- the loop --------------------------------------------------------------------------------
    def tick(self) -> bool:
        self._apply_weights()
        self.core.step()
        return True

    def teardown(self) -> None:
        if self.core is not None:
            try:
                self.core.close()  # publishes the grids still pending
            except Exception as error:  # noqa: BLE001
                log.warning("closing the actor core: %s", error)

    # -- the sink ActorCore calls ----------------------------------------------------------------
    def grids(self, batch: GridBatch) -> None:
        try:
            self.grid_publisher.publish(batch)
        except Exception:
            self.publish_errors += 1
            raise
        self.grids_published += len(batch)
        self.grid_batches_published += 1

    def segment(self, segment: Segment) -> None:
        try:
            self.segment_publisher.publish(segment)
        except Exception:
            self.publish_errors += 1
            raise
        self.segments_published += 1

    def episode(self, record: EpisodeRecord) -> None:
        self.episodes.append(record)
        self.episodes_total += 1

    # -- metrics ---------------------------------------------------------------------------------
    def metrics(self) -> dict[str, Any]:
        core = self.core
        if core is None:
            return ACTOR_METRICS.build(state="starting")
        now = time.monotonic()
        last_time, last_steps, last_episodes = self._rate_mark
        elapsed = now - last_time
        steps, episodes_total = core.stats.env_steps, self.episodes_total
        self._rate_mark = (now, steps, episodes_total)
        window = list(self.episodes)
        latencies = [lat for lat in self._latency.values() if lat.count]
        all_count = sum(lat.count for lat in latencies)
        fields: dict[str, Any] = {
            "envs": core.num_envs,
            "env_steps": steps,
            "steps_per_s": (steps - last_steps) / elapsed if elapsed > 0 else None,
            "episodes": episodes_total,
            "episodes_per_s": (episodes_total - last_episodes) / elapsed if elapsed > 0 else None,
            "success_rate": float(np.mean([e.success for e in window])) if window else None,
            "episode_length": float(np.mean([e.actions for e in window])) if window else None,
            "confident_rate": float(np.mean([e.confident for e in window])) if window else None,
            "episode_window": len(window),
            "grids_published": self.grids_published,
            "grid_batches_published": self.grid_batches_published,
            "segments_published": self.segments_published,
            "publish_errors": self.publish_errors,
            "guest_envs": core.guests.num_envs if core.guests is not None else 0,
            "guest_episodes": ({} if core.guests is None else {
                name: {"episodes": int(core.guests.episodes[i]), "right": int(core.guests.successes[i])}
                for i, name in enumerate(core.guests.names)}),
            "explorer_version": core.explorer_version,  # NO_WEIGHTS (0): none yet (random explorer)
            "discriminator_version": core.discriminator_version,  # NO_WEIGHTS (0): none yet (no early ends)
            "weight_latency_last_s": None if self._last_latency is None else round(self._last_latency, 4),
            "weight_latency_mean_s": (
                round(sum(lat.total for lat in latencies) / all_count, 4) if all_count else None
            ),
            "weight_latency": {kind: lat.stats() for kind, lat in self._latency.items()},
            "weights_initial_age_s": {kind: round(age, 3) for kind, age in self._initial_age.items()},
            "weights_applied": dict(self.weights_applied),
            "weights_rejected": dict(self.weights_rejected),
            "weights_clients": {kind: client.stats() for kind, client in self._clients.items()},
            "publishers": {"grids": self.grid_publisher.stats(), "segments": self.segment_publisher.stats()},
        }
        return ACTOR_METRICS.build(**fields)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_common_arguments(parser)
    parser.add_argument("--envs", type=int, default=None,
                        help="environments stepped in this process (overrides actor.num_envs)")
    parser.add_argument("--seed", type=int, default=None,
                        help="this actor's seed (default: derived from the run's seed and the actor id)")


def run(args: argparse.Namespace) -> int:
    if args.envs is not None:
        if args.envs < 1:
            print("tandem actor: error: --envs must be at least 1", file=sys.stderr)
            return 2
        args.set = [*(args.set or []), f"actor.num_envs={args.envs}"]
    return run_service(lambda config, instance_id: ActorService(config, instance_id, seed=args.seed), args)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="tandem actor", description=__doc__.splitlines()[0])
    add_arguments(parser)
    return run(parser.parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
