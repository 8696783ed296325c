"""The segment table: the explorer's replay, PPO rollout segments under the policy-lag rule.

As a Reverb table it is a FIFO sampler and remover (a segment is given out once) with the lag
rule as its limiter: the bounded `common.replay.segment_queue.SegmentQueue` drops a segment
whose explorer version lags the current one by more than ``buffer.max_policy_lag``, on insert
and while it waits. Clients insert segments, set the current explorer version and take fresh
segments; the buffer service answers ``buffer/segments`` from it and the in-process trainer
takes its PPO batches from it.

`take` pops the oldest fresh segments within the limits it is given: a number of segments, a
number of env steps (a segment larger than that comes alone rather than blocking the table),
a byte budget (the reply's message size), and a minimum explorer version (the learner's own
floor: older ones are dropped and counted in ``below_min_version``). A segment taken out but
over a budget is carried, ahead of the queue, to the next take, where it is checked for
staleness again. `reply` wraps a take in the buffer's `SegmentReply`.

Thread-safe: every method takes an internal lock (the queue has its own as well).
"""

from __future__ import annotations

import threading
from typing import Any

import numpy as np

from common.config.schema import BufferConfig
from common.replay.segment_queue import SegmentQueue
from common.sim.grid import GRID_SHAPE
from common.transport.messages import Segment, SegmentReply

# A segment on the wire: its grids, and 18 bytes of action, log-prob, value, reward and done per step.
_SEGMENT_STEP_BYTES = int(np.prod(GRID_SHAPE)) + 18


def segment_wire_bytes(segment: Segment) -> int:
    """About the bytes a segment takes in a reply (its arrays, uncompressed)."""
    return segment.num_samples * _SEGMENT_STEP_BYTES


class SegmentTable:
    def __init__(self, capacity: int = 64, max_lag: int = 2, current_version: int = 0) -> None:
        self._queue = SegmentQueue(capacity, max_lag, current_version)
        self._lock = threading.Lock()
        self._carry: Segment | None = None  # taken out, but over the last take's budget
        self._served = 0
        self._requests = 0
        self._below_min_version = 0
        self._dropped_stale_reported = 0

    @classmethod
    def from_config(cls, config: BufferConfig, current_version: int = 0) -> "SegmentTable":
        return cls(capacity=config.segment_queue, max_lag=config.max_policy_lag, current_version=current_version)

    @property
    def max_lag(self) -> int:
        return self._queue.max_lag

    @property
    def current_version(self) -> int:
        return self._queue.stats()["current_version"]

    def set_current_version(self, version: int) -> None:
        """The explorer version the lag rule compares with; stale segments go at the next insert or take."""
        self._queue.set_current_version(version)

    def insert(self, segment: Segment) -> bool:
        """Queue `segment`; False when it was dropped as stale. ValueError for one without integer
        ``explorer_version`` and ``num_samples``."""
        return self._queue.put(segment)

    def _next(self) -> Segment | None:
        """The oldest fresh segment, the carried one first (call with the lock held)."""
        while self._carry is not None:
            item, self._carry = self._carry, None
            if not self._queue.stale(item):
                return item  # else it went stale while carried
        taken = self._queue.take(max_segments=1)
        return taken[0] if taken else None

    def take(self, max_segments: int | None = None, *, max_steps: int | None = None, max_bytes: int | None = None,
             min_explorer_version: int = 0) -> list[Segment]:
        """Pop the oldest fresh segments: at most `max_segments` of them, `max_steps` env steps and
        `max_bytes` (`segment_wire_bytes`) in all, none below `min_explorer_version` (None: no
        such limit). The first segment always fits."""
        chosen: list[Segment] = []
        steps = nbytes = 0
        with self._lock:
            while max_segments is None or len(chosen) < max_segments:
                if max_steps is not None and steps >= max_steps:
                    break
                item = self._next()
                if item is None:
                    break
                if item.explorer_version < min_explorer_version:
                    self._below_min_version += 1
                    continue
                size = segment_wire_bytes(item)
                if chosen and ((max_steps is not None and steps + item.num_samples > max_steps)
                               or (max_bytes is not None and nbytes + size > max_bytes)):
                    self._carry = item
                    break
                chosen.append(item)
                steps += item.num_samples
                nbytes += size
            self._served += len(chosen)
        return chosen

    def reply(self, max_segments: int, min_explorer_version: int = 0, max_bytes: int | None = None) -> SegmentReply:
        """The buffer's answer to a `SegmentRequest`: a take, how many are still queued, and how
        many went stale since the previous reply. The sender is the caller's to fill in."""
        with self._lock:
            self._requests += 1
        chosen = self.take(max_segments, max_bytes=max_bytes, min_explorer_version=min_explorer_version)
        stats = self._queue.stats()
        with self._lock:
            dropped = stats["dropped_stale"] - self._dropped_stale_reported
            self._dropped_stale_reported = stats["dropped_stale"]
            queued = stats["size"] + (self._carry is not None)
        if not chosen:
            return SegmentReply(status="empty", message="no fresh segments queued", queued=queued,
                                dropped_stale=dropped)
        return SegmentReply(segments=chosen, queued=queued, dropped_stale=dropped)

    def __len__(self) -> int:
        with self._lock:
            return len(self._queue) + (self._carry is not None)

    def steps_held(self) -> int:
        """Env steps waiting (stale ones included until the next take drops them)."""
        with self._lock:
            return self._queue.steps_held() + (0 if self._carry is None else self._carry.num_samples)

    def stats(self) -> dict[str, Any]:
        """The queue's stats, with what the takes served and the requests answered: the buffer's
        ``segment_queue`` metrics."""
        with self._lock:
            return {**self._queue.stats(), "served": self._served, "requests": self._requests,
                    "below_min_version": self._below_min_version}
