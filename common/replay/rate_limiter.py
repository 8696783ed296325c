"""Sample-to-insert rate limiting for the discriminator's buffer, after DeepMind Reverb.

Reverb's ``SampleToInsertRatio(samples_per_insert, min_size_to_sample, error_buffer)`` keeps the
learner's sampling in step with the actors' inserting. Sampling is blocked until the table holds
``min_size_to_sample`` items; afterwards the balance

    samples - samples_per_insert * (inserts - min_size_to_sample)

must stay within ``[-error_buffer, +error_buffer]``, and whichever side would push it out waits.

Our policy
----------
Actors are remote processes publishing over the network: the buffer cannot make them wait. So:

* **Samples run ahead** (the learner would exceed ``samples_per_insert`` per grid beyond the
  tolerance, or the store is below ``min_size_to_sample``): the sample request is *refused*
  (``try_sample`` returns False and ``samples_refused`` counts it); the learner waits for more
  grids. This is exactly Reverb's behaviour.
* **Inserts run ahead** (the learner cannot keep up): the insert is *still stored* (the store
  evicts its oldest grids) and the limiter counts the grids that Reverb would have held back in
  ``insert_overrun``. The learner is always allowed to sample in this state. With
  ``forgive_insert_overrun`` (the default) the sample credit beyond the window is dropped
  (``forgiven_samples``), so the balance is pinned at the window's edge: when the actors later
  slow down, the learner may not binge on a backlog of credit and re-sample a small set of grids
  far more than ``samples_per_insert`` times. With it off, the credit is kept and the learner may
  sample as fast as it can until the balance is back inside the window.

``on_insert`` returns how many of its grids Reverb would have held back. ``error_buffer`` must
be at least ``max(1, samples_per_insert)`` (as in Reverb, a narrower window could block both
sides), and should be at least the learner's batch size, or a whole batch may never fit in the
window.

Thread-safe: every method takes an internal lock.
"""

from __future__ import annotations

import math
import threading

from common.config.schema import TandemConfig


class SampleToInsertRatio:
    def __init__(
        self,
        samples_per_insert: float,
        min_size_to_sample: int,
        error_buffer: float,
        forgive_insert_overrun: bool = True,
    ) -> None:
        samples_per_insert = float(samples_per_insert)
        error_buffer = float(error_buffer)
        if not samples_per_insert > 0 or not math.isfinite(samples_per_insert):
            raise ValueError(f"samples_per_insert must be a positive number, got {samples_per_insert}")
        if int(min_size_to_sample) < 1:
            raise ValueError(f"min_size_to_sample must be >= 1, got {min_size_to_sample}")
        if not error_buffer >= max(1.0, samples_per_insert) or not math.isfinite(error_buffer):
            raise ValueError(
                f"error_buffer must be >= max(1, samples_per_insert) = {max(1.0, samples_per_insert)}, "
                f"got {error_buffer}"
            )
        self.samples_per_insert = samples_per_insert
        self.min_size_to_sample = int(min_size_to_sample)
        self.error_buffer = error_buffer
        self.forgive_insert_overrun = bool(forgive_insert_overrun)
        self._lock = threading.Lock()
        self._inserts = 0
        self._deletes = 0
        self._samples = 0
        self._forgiven = 0.0
        self._insert_overrun = 0
        # Samples taken beyond the window: none, as every sample goes through try_sample, which
        # refuses instead. Kept at 0 in stats() because the buffer's metrics declare it.
        self._sample_overrun = 0
        self._samples_refused = 0

    @classmethod
    def from_config(cls, config: TandemConfig, **kwargs) -> "SampleToInsertRatio":
        """The grid table's limiter (the buffer's and the in-process runner's): ``buffer.*``, with
        the window (``samples_per_insert_tolerance``) widened to at least one discriminator batch
        and to ``samples_per_insert`` (see the module doc: a narrower one could block both sides)."""
        buffer = config.buffer
        error_buffer = max(buffer.samples_per_insert_tolerance, config.discriminator.batch_size,
                           buffer.samples_per_insert)
        return cls(buffer.samples_per_insert, buffer.min_size_to_sample, error_buffer, **kwargs)

    # the balance is "sample credit": spi * inserts - samples (- forgiven credit); Reverb's diff
    def _credit(self, extra_inserts: int = 0, extra_samples: int = 0) -> float:
        inserts = self._inserts + extra_inserts
        return self.samples_per_insert * inserts - (self._samples + extra_samples) - self._forgiven

    @property
    def _min_credit(self) -> float:
        return self.samples_per_insert * self.min_size_to_sample - self.error_buffer

    @property
    def _max_credit(self) -> float:
        return self.samples_per_insert * self.min_size_to_sample + self.error_buffer

    def _size(self) -> int:
        return self._inserts - self._deletes

    @staticmethod
    def _check_count(n: int) -> int:
        if isinstance(n, bool) or int(n) != n or n < 0:
            raise ValueError(f"count must be a non-negative integer, got {n!r}")
        return int(n)

    def _can_sample(self, n: int) -> bool:
        return self._size() >= self.min_size_to_sample and self._credit(extra_samples=n) >= self._min_credit

    def max_samples_now(self) -> int:
        """The largest n that try_sample(n) allows now (0 while sampling is blocked)."""
        with self._lock:
            if self._size() < self.min_size_to_sample:
                return 0
            return max(0, math.floor(self._credit() - self._min_credit + 1e-9))

    def try_sample(self, n: int = 1) -> bool:
        """Atomically: if `n` samples are allowed, record them and return True; else count a refusal."""
        n = self._check_count(n)
        with self._lock:
            if not self._can_sample(n):
                self._samples_refused += 1
                return False
            self._samples += n
            return True

    def on_insert(self, n: int = 1) -> int:
        """Record `n` inserted grids; returns how many of them Reverb would have held back."""
        n = self._check_count(n)
        with self._lock:
            before = self._credit()
            self._inserts += n
            if self._size() <= self.min_size_to_sample:
                return 0
            after = self._credit()
            if after <= self._max_credit:
                return 0
            excess = after - max(before, self._max_credit)
            over = min(n, math.ceil(excess / self.samples_per_insert - 1e-9))
            self._insert_overrun += over
            if self.forgive_insert_overrun:
                self._forgiven += after - self._max_credit
            return over

    def on_delete(self, n: int = 1) -> None:
        """Record `n` grids evicted from the store (the size gate uses inserts - deletes)."""
        n = self._check_count(n)
        with self._lock:
            self._deletes += n

    def _balance(self) -> float:
        """samples - spi * (inserts - min_size), less forgiven credit: negative = learner behind."""
        return -(self._credit() - self.samples_per_insert * self.min_size_to_sample)

    def stats(self) -> dict:
        with self._lock:
            return {
                "inserts": self._inserts,
                "samples": self._samples,
                "deletes": self._deletes,
                "size": self._size(),
                "balance": self._balance(),
                "insert_overrun": self._insert_overrun,
                "forgiven_samples": self._forgiven,
                "sample_overrun": self._sample_overrun,
                "samples_refused": self._samples_refused,
                "can_sample": self._can_sample(1),
                "samples_per_insert": self.samples_per_insert,
                "min_size_to_sample": self.min_size_to_sample,
                "error_buffer": self.error_buffer,
            }
