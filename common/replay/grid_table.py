"""The grid table: the discriminator's replay, shaped like a DeepMind Reverb table.

A Reverb table is a sampler, a remover and a rate limiter; here they are the compact FIFO
`GridStore` (uniform sampling with replacement, oldest grids evicted first, a held-out split of
hashed episodes), the `SampleToInsertRatio` limiter, and, as one further concern, its files (a
snapshot and a journal, `common.replay.grid_files`). Clients insert a `GridBatch` and sample a
split; they never see the store, the limiter or the files. The buffer service and the in-process
trainer (`common.training.inprocess`) both use it, so that what one decides the other does too.

* `insert(batch)` stores a batch (checked whole before anything changes: a ValueError leaves the
  table as it was), journals it when the table persists, and tells the limiter what was
  inserted and what was evicted.
* `sample(n, split)` returns a `SampleReply`: n grids drawn uniformly from the split, or a
  refusal saying why not. An empty train split is ``not_ready`` (the actors will fill it), an
  empty held-out split ``empty``. With ``rate_limited`` (the async schedule) train-split samples
  need the limiter's say and a refused one is ``not_ready``; held-out samples never do. The
  alternating schedule trains whole epochs on the table as it is, so it samples unlimited.
* With a ``directory`` the table loads its last snapshot and replays the journal after it when it
  is made (``decode`` turns a journal record back into a batch, checked as when it first came),
  and `save` / `save_in_background` / `close` write it.

Thread-safe: one lock serialises the store, the journal and the snapshot copy; the limiter has
its own.
"""

from __future__ import annotations

import logging
import threading
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from common.config.schema import TandemConfig
from common.replay.grid_files import GridFiles
from common.replay.grid_store import GridStore
from common.replay.rate_limiter import SampleToInsertRatio
from common.transport.messages import GridBatch, SampleReply

log = logging.getLogger("tandem.buffer")


class GridTable:
    """Store, limiter and files of labelled grids; see the module doc.

    `object_set` is anything with ``spec``, ``num_classes`` and ``fingerprint()``
    (`common.sim.objects.ObjectSet`; ``fingerprint`` is only asked for when the table persists).
    `rate_limited` defaults to the async schedule (``schedule.mode``)."""

    def __init__(self, config: TandemConfig, object_set: Any, *, seed: int | None = None,
                 rate_limited: bool | None = None, directory: str | Path | None = None,
                 decode: Callable[[bytes, bytes], GridBatch] | None = None) -> None:
        if directory is not None and decode is None:
            raise ValueError("a table that persists needs `decode` to replay its journal")
        self.object_set = object_set
        self.num_classes = int(object_set.num_classes)
        self.rate_limited = config.schedule.mode == "async" if rate_limited is None else bool(rate_limited)
        self._lock = threading.Lock()
        self._rng = np.random.default_rng(seed)  # draws of requests without a seed of their own
        self._files = None if directory is None else GridFiles(directory, object_set)
        capacity, fraction = config.buffer.capacity, config.discriminator.test_fraction
        store, generation = None, 0
        if self._files is not None:
            store, generation = self._files.load_snapshot(seed=seed, capacity=capacity, holdout_fraction=fraction)
        self._store = store if store is not None else GridStore(
            capacity=capacity, num_classes=self.num_classes, seed=seed, holdout_fraction=fraction)
        if self._files is not None:
            self._files.replay_journal(self._store, generation, decode)
        self._limiter = SampleToInsertRatio.from_config(config)
        if len(self._store):
            self._limiter.on_insert(len(self._store))  # what the snapshot and journal brought back
        self._evicted_seen = self._store.stats()["evicted_total"]
        self._save_thread: threading.Thread | None = None

    # -- insert ----------------------------------------------------------------------------------
    def insert(self, batch: GridBatch) -> int:
        """Store `batch`; returns how many grids were stored. Raises ValueError (the table
        unchanged) when the store refuses it."""
        with self._lock:
            stored = self._store.add_batch(batch)
            evicted = self._store.stats()["evicted_total"]
            if self._files is not None:
                self._files.append(batch)
        self._limiter.on_insert(stored)
        if evicted > self._evicted_seen:
            # The limiter's size gate counts inserts less deletes: it must hear of evictions.
            self._limiter.on_delete(evicted - self._evicted_seen)
            self._evicted_seen = evicted
        return stored

    # -- sample ----------------------------------------------------------------------------------
    def sample(self, batch_size: int, split: str = "train", seed: int | None = None) -> SampleReply:
        """`batch_size` grids of `split` (with `seed` when given), or a refusal saying why not."""
        with self._lock:
            available, stored = self._store.split_size(split), len(self._store)
        if available == 0:
            status = "not_ready" if split == "train" else "empty"
            return self.refusal(status, f"the {split} split is empty ({stored} grids stored)", split)
        limiter = self._limiter
        if split == "train" and self.rate_limited and not limiter.try_sample(batch_size):
            if stored < limiter.min_size_to_sample:
                reason = f"{stored} grids stored, sampling starts at {limiter.min_size_to_sample}"
            else:
                reason = (f"sample/insert ratio reached: {limiter.max_samples_now()} samples allowed now, "
                          f"{batch_size} asked (target {limiter.samples_per_insert} per insert)")
            return self.refusal("not_ready", reason, split)
        rng = self._rng if seed is None else np.random.default_rng(seed)
        with self._lock:
            return self._store.sample(batch_size, rng, split=split)

    def refusal(self, status: str, message: str, split: str = "train") -> SampleReply:
        """A reply without grids (not_ready, empty or error) that carries the table's counts."""
        stored, holdout, inserted = self.sizes()
        return SampleReply.refusal(status, message, num_classes=self.num_classes, split=split, buffer_size=stored,
                                   holdout_size=holdout, inserted_total=inserted)

    # -- sizes and stats -------------------------------------------------------------------------
    def __len__(self) -> int:
        with self._lock:
            return len(self._store)

    def split_size(self, split: str = "train") -> int:
        with self._lock:
            return self._store.split_size(split)

    def sizes(self) -> tuple[int, int, int]:
        """(stored, held out, inserted in all)."""
        with self._lock:
            stats = self._store.stats()
        return stats["size"], stats["holdout_size"], stats["inserted_total"]

    def stats(self) -> dict[str, Any]:
        """The store's stats (`GridStore.stats`)."""
        with self._lock:
            return self._store.stats()

    def limiter_stats(self) -> dict[str, Any]:
        """The limiter's stats and the samples per insert achieved so far."""
        stats = self._limiter.stats()
        achieved = stats["samples"] / stats["inserts"] if stats["inserts"] else 0.0
        return {**stats, "samples_per_insert_achieved": achieved}

    def files_stats(self) -> dict[str, Any]:
        """``saves``, ``journal`` and ``files_kept_aside`` (empty ones when the table keeps no files)."""
        if self._files is None:
            return {"saves": {"count": 0, "errors": 0, "last_s": None},
                    "journal": {"replayed": 0, "write_errors": 0}, "files_kept_aside": []}
        return self._files.stats()

    # -- files -----------------------------------------------------------------------------------
    @property
    def snapshot_path(self) -> Path | None:
        """Where the snapshot is written (None when the table keeps no files)."""
        return None if self._files is None else self._files.snapshot_path

    @property
    def journal_full(self) -> bool:
        return self._files is not None and self._files.journal_full

    def save(self) -> None:
        """Write a snapshot now (the snapshot copy under the lock, the write without it); raises
        on failure. Nothing when the table keeps no files."""
        if self._files is not None:
            self._files.save(self._store, self._lock)

    def _save_logged(self) -> None:
        try:
            self.save()
        except Exception as error:  # noqa: BLE001 - a failed snapshot must not stop the table
            self._files.save_errors += 1
            log.error("periodic save to %s failed: %s", self.snapshot_path, error)

    def save_in_background(self) -> bool:
        """Start a save on a thread, so that inserts and samples go on meanwhile; False (nothing
        started) while one is still running or when the table keeps no files."""
        if self._files is None or (self._save_thread is not None and self._save_thread.is_alive()):
            return False
        self._save_thread = threading.Thread(target=self._save_logged, name="buffer-save", daemon=True)
        self._save_thread.start()
        return True

    def close(self, save: bool = True) -> None:
        """Wait for a save in flight, write the last snapshot (when `save`; a failure is logged, the
        journal keeps the grids) and close the journal. Stop inserting first."""
        if self._files is None:
            return
        if self._save_thread is not None:
            self._save_thread.join()  # a periodic save in flight; the final one must win
        if save:
            try:
                self.save()
            except Exception as error:  # noqa: BLE001 - never hang the exit on a failed save
                log.error("could not save the buffer to %s: %s (the journal keeps its grids)",
                          self.snapshot_path, error)
        self._files.close()
