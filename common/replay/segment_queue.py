"""The queue of PPO rollout segments under the segment table, bounded and with a policy-lag limit.

A segment is a `common.transport.messages.Segment`, or anything with integer attributes
``explorer_version`` (the explorer weights that acted) and ``num_samples`` (the env steps it
holds, T x E). The queue

* is FIFO and bounded: putting into a full queue first discards stale segments, then the oldest
  (``dropped_full``);
* drops a segment whose ``explorer_version`` lags the current version by more than ``max_lag``
  (``current - explorer_version > max_lag``), both when it is put (``dropped_stale_put``) and
  while it waits (``dropped_stale_queued``: the version moved on after it was queued; checked at
  every take, and before dropping fresh segments from a full queue).
  Segments from a version newer than the current one (the learner has not announced it yet) are
  kept;
* ``take(max_steps)`` pops the oldest segments whose steps add up to at most ``max_steps``; a
  single segment larger than ``max_steps`` is returned alone rather than blocking the queue.
  ``take(max_segments=n)`` pops up to n segments whatever their size (the buffer's replies).

``set_current_version`` only records the version; stale segments are discarded lazily at the next
put or take. Thread-safe: every method takes an internal lock.
"""

from __future__ import annotations

import numbers
import threading
from collections import deque
from typing import Any


def _int_attr(segment: Any, name: str) -> int:
    value = getattr(segment, name, None)
    if isinstance(value, bool) or not isinstance(value, numbers.Integral):
        raise ValueError(f"segment.{name} must be an integer, got {value!r}")
    return int(value)


def oldest_fresh_version(current_version: int, max_lag: int) -> int:
    """The policy-lag rule, in weight versions: a segment collected with explorer version ``v`` is
    fresh while ``v >= current_version - max_lag`` (it lags by ``max_lag`` versions at the most).
    The queue here (the buffer's segment table) drops segments below it; the explorer learner
    asks the buffer for none below it and trains on none below it. Never below 0, the first
    version."""
    return max(0, int(current_version) - int(max_lag))


class SegmentQueue:
    def __init__(self, capacity: int = 64, max_lag: int = 2, current_version: int = 0) -> None:
        if int(capacity) < 1:
            raise ValueError(f"capacity must be >= 1, got {capacity}")
        if int(max_lag) < 0:
            raise ValueError(f"max_lag must be >= 0, got {max_lag}")
        self.capacity = int(capacity)
        self.max_lag = int(max_lag)
        self._current = int(current_version)
        self._queue: deque = deque()
        self._steps_held = 0
        self._lock = threading.Lock()
        self._put_total = 0
        self._accepted = 0
        self._dropped_full = 0
        self._dropped_stale_put = 0
        self._dropped_stale_queued = 0
        self._taken_segments = 0
        self._taken_steps = 0

    def stale(self, segment: Any) -> bool:
        """Whether `segment` breaks the policy-lag rule at the current version."""
        return segment.explorer_version < oldest_fresh_version(self._current, self.max_lag)

    def _prune(self) -> int:
        """Discard every stale segment in place; returns how many."""
        if not any(self.stale(s) for s in self._queue):
            return 0
        kept = deque(s for s in self._queue if not self.stale(s))
        dropped = len(self._queue) - len(kept)
        self._queue = kept
        self._steps_held = sum(s.num_samples for s in kept)
        return dropped

    def set_current_version(self, version: int) -> None:
        if isinstance(version, bool) or int(version) != version:
            raise ValueError(f"version must be an integer, got {version!r}")
        with self._lock:
            self._current = int(version)

    def put(self, segment: Any) -> bool:
        """Queue `segment`; returns False when it was dropped as stale."""
        _int_attr(segment, "explorer_version")
        steps = _int_attr(segment, "num_samples")
        if steps < 0:
            raise ValueError(f"segment.num_samples must be >= 0, got {steps}")
        with self._lock:
            self._put_total += 1
            if self.stale(segment):
                self._dropped_stale_put += 1
                return False
            if len(self._queue) >= self.capacity:
                self._dropped_stale_queued += self._prune()
            while len(self._queue) >= self.capacity:
                oldest = self._queue.popleft()
                self._steps_held -= oldest.num_samples
                self._dropped_full += 1
            self._queue.append(segment)
            self._steps_held += steps
            self._accepted += 1
            return True

    def take(self, max_steps: int | None = None, max_segments: int | None = None) -> list:
        """Pop the oldest fresh segments, at most `max_steps` env steps and at most
        `max_segments` segments in all (None: no such limit)."""
        for name, limit in (("max_steps", max_steps), ("max_segments", max_segments)):
            if limit is not None and (isinstance(limit, bool) or int(limit) != limit or limit < 1):
                raise ValueError(f"{name} must be a positive integer or None, got {limit!r}")
        with self._lock:
            self._dropped_stale_queued += self._prune()
            taken: list = []
            total = 0
            while self._queue and (max_segments is None or len(taken) < max_segments):
                steps = self._queue[0].num_samples
                if max_steps is not None and taken and total + steps > max_steps:
                    break
                taken.append(self._queue.popleft())
                total += steps
                self._steps_held -= steps
                if max_steps is not None and total >= max_steps:
                    break
            self._taken_segments += len(taken)
            self._taken_steps += total
            return taken

    def __len__(self) -> int:
        with self._lock:
            return len(self._queue)

    def steps_held(self) -> int:
        with self._lock:
            return self._steps_held

    def stats(self) -> dict:
        with self._lock:
            return {
                "size": len(self._queue),
                "capacity": self.capacity,
                "steps_held": self._steps_held,
                "current_version": self._current,
                "max_lag": self.max_lag,
                "put_total": self._put_total,
                "accepted": self._accepted,
                "dropped_full": self._dropped_full,
                "dropped_stale_put": self._dropped_stale_put,
                "dropped_stale_queued": self._dropped_stale_queued,
                "dropped_stale": self._dropped_stale_put + self._dropped_stale_queued,
                "taken_segments": self._taken_segments,
                "taken_steps": self._taken_steps,
            }
