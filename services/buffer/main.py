"""`tandem buffer`: the replay buffer between the actors and the two learners.

Inputs (pub/sub, BLOCK publishers, each drained by its own thread from a bounded FifoChannel):
- ``data/grids``: `GridBatch` of labelled grids. Decoded with ``transport.max_message_bytes``,
  checked against this buffer's object set (``objects.set``: its number of classes and its spec
  must match), then stored in a compact FIFO `GridStore` of ``buffer.capacity`` grids (the
  paper's 1e6), whose held-out split is ``discriminator.test_fraction`` of the *episodes*
  (hashed episode ids). The oldest grids are evicted first. Sequence numbers per sender are
  tracked so that losses are counted, never silent.
- ``data/segments``: PPO `Segment` messages, queued in a bounded `SegmentQueue` that drops
  segments whose explorer version lags the current one by more than ``buffer.max_policy_lag``.
- the current explorer version (for that lag check), from a notices-only `WeightsClient`: a
  notice only wakes a query, and the version counts once the session holding the live explorer
  weights token answers it (`common.transport.versions`); refusals are counted in the
  ``explorer_version_gate`` metrics.

Anything malformed, of another schema or version, oversized, or inconsistent with the object set
is rejected: logged (rate limited), counted per topic with its last reason, and the service goes
on; the store validates a batch completely before changing anything.

Outputs (queryables):
- ``buffer/sample``: `SampleRequest` -> `SampleReply` with a batch drawn uniformly (with
  replacement) from the requested split, with the buffer's size, held-out size and inserted
  total. In async mode train-split requests pass the sample-to-insert limiter
  (`SampleToInsertRatio`, the same parameters as `common.training.inprocess`); a refused request gets
  ``status="not_ready"`` and the reason. Held-out requests are never rate limited. In
  alternating mode (``schedule.mode``) the discriminator trains whole epochs on the buffer as it
  is, as inprocess does, so no request is rate limited. A request with a seed is drawn with that
  seed.
- ``buffer/segments``: `SegmentRequest` -> `SegmentReply` with up to ``max_segments`` fresh
  segments (oldest first; ones below ``min_explorer_version`` are dropped and counted), or
  ``status="empty"``.

Metrics (``metrics/buffer/<id>``, every ``buffer.metrics_interval`` seconds): size, capacity, fill,
inserted/evicted totals, bytes per grid, bytes used, insert and sample rates over the last
interval, limiter stats, rejections per topic with the last reason, sequence gaps and losses,
segment queue stats and the current explorer version.

Persistence: every batch the store accepts is appended to a journal
(``<learner.checkpoint_dir>/buffer.journal.<generation>``, `common.replay.journal`) and flushed to the
operating system before the next message is read, so a ``kill -9`` loses none of them: on start
the buffer loads its last snapshot and replays the journal after it. Every ``buffer.save_interval``
seconds, when the journal passes 256 MB, and on exit the store is written to ``buffer.npz``
(which names its object set and the journal generation it covers; ``buffer.json`` beside it is
informational) and the journal files it covers are deleted. What a crash can still lose: the
batches waiting in the subscriber's queue (up to 64) and those sent while the buffer is down;
both show up as sequence gaps. A snapshot that cannot be read (truncated, corrupt, of another
object set) or a corrupt buffer.json is renamed ``<name>.<why>-<time>`` with an error naming
it, never overwritten. A periodic save copies the store under the lock (tens of ms for 1e6
grids) and writes it from a thread, so ingest and sampling go on. 1e6 grids take about 40 MB.
``--no-persist`` turns all of this off.

    tandem buffer --connect tcp/127.0.0.1:7447 --run default --preset smoke
"""

from __future__ import annotations

import argparse
import json
import logging
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np

from common.sim.grid import GRID_SHAPE
from common.replay.grid_snapshot import load_snapshot, take_snapshot, write_snapshot
from common.replay.grid_store import GridStore
from common.files import keep_aside, write_atomically
from common.replay.journal import Journal, JournalError, journal_files, read_records
from common.replay.rate_limiter import SampleToInsertRatio
from common.transport.metrics_schema import BUFFER as BUFFER_METRICS
from common.transport.schedule import MODES
from common.replay.segment_queue import SegmentQueue
from common.transport.pubsub import QueueSubscriber
from common.transport.query import QueryServer
from common.transport.session import zenoh_message_limit
from common.transport.weights_client import WeightsClient
from common.transport.codec import WireError
from common.transport.messages import (
    GridBatch,
    SampleReply,
    SampleRequest,
    Segment,
    SegmentReply,
    SegmentRequest,
    WeightsNotice,
)
from common.transport.sequence import SequenceTracker
from services.base import Service, add_common_arguments, add_config_flags, config_from_args, configure_logging

log = logging.getLogger("tandem.buffer")

STORE_FILE = "buffer.npz"
STORE_META_FILE = "buffer.json"
JOURNAL_NAME = "buffer.journal"  # buffer.journal.<generation>: every accepted batch since the snapshot
JOURNAL_MAX_BYTES = 256 * 1024 * 1024  # a journal this large makes the next snapshot come early
_GRID_BYTES = int(np.prod(GRID_SHAPE)) + 2  # a grid and its int16 label on the wire, uncompressed


class _Rejections:
    """Rejected messages of one topic or queryable: how many, and the last one's reason."""

    def __init__(self) -> None:
        self.count = 0
        self.last_reason: str | None = None
        self.last_time: float | None = None

    def add(self, reason: str) -> None:
        self.count += 1
        self.last_reason = reason[:500]
        self.last_time = time.time()

    def stats(self) -> dict[str, Any]:
        return {"count": self.count, "last_reason": self.last_reason, "last_time": self.last_time}


class BufferService(Service):
    name = "buffer"

    def __init__(self, config, instance_id: str | None = None, *, persist: bool = True) -> None:
        super().__init__(config, instance_id)
        # The object meshes (trimesh, seconds), imported when a buffer is made, not by `tandem
        # buffer --help` or the modules that import this one.
        from common.sim.objects import load_object_set

        if config.schedule.mode not in MODES:
            raise ValueError(f"schedule.mode must be one of {MODES}, got {config.schedule.mode!r}")
        self.metrics_interval = config.buffer.metrics_interval
        self.persist = persist
        self.object_set = load_object_set(config.objects.set, config.objects.resolved_reference_dir())
        self.num_classes = self.object_set.num_classes
        self.max_bytes = int(config.transport.max_message_bytes)
        self.rate_limited = config.schedule.mode == "async"
        buffer = config.buffer
        self.checkpoint_dir = Path(config.learner.checkpoint_dir)
        self.store_path = self.checkpoint_dir / STORE_FILE
        self._lock = threading.Lock()  # the store is not thread-safe: inserts, samples, stats, save
        self._rng = np.random.default_rng(config.seed)
        self.files_kept_aside: list[str] = []
        self.journal: Journal | None = None
        self.journal_replayed = 0  # batches replayed from the journal at start
        self.journal_write_errors = 0
        snapshot_generation = 0
        self.store = None
        if persist:
            self.store, snapshot_generation = self._load_store()
        if self.store is None:
            self.store = GridStore(
                capacity=buffer.capacity, num_classes=self.num_classes, seed=config.seed,
                holdout_fraction=config.discriminator.test_fraction,
            )
        if persist:
            self.journal = self._replay_journal(snapshot_generation)
        self.limiter = SampleToInsertRatio.from_config(config)
        if len(self.store):
            self.limiter.on_insert(len(self.store))
        self.segments = SegmentQueue.from_config(buffer)
        self.grid_tracker = SequenceTracker()
        self.segment_tracker = SequenceTracker()
        self.rejected = {"grids": _Rejections(), "segments": _Rejections(), "sample_requests": _Rejections(),
                         "segment_requests": _Rejections()}
        self.explorer_version = 0
        # The explorer version for the lag check comes only from the live explorer weights server,
        # as its own session's reply confirms it: one fake notice far ahead used to make the
        # buffer drop every real segment as stale (issues 10 and 20).
        self.explorer_weights: WeightsClient | None = None
        self.samples_served = {"train": 0, "holdout": 0}
        self.sample_requests = 0
        self.refused = {"not_ready": 0, "empty": 0, "error": 0}
        self.segments_served = 0
        self.segment_requests = 0
        self.segments_below_min_version = 0
        self._segment_carry: Segment | None = None  # taken but did not fit in a reply
        self._dropped_stale_reported = 0
        self._evicted_seen = self.store.stats()["evicted_total"]
        self._last_rates = (time.monotonic(), self.store.stats()["inserted_total"], 0)
        self.grid_sub = self.segment_sub = None
        self.sample_server = self.segment_server = None  # the queryables, from setup
        self.saves = 0
        self.save_errors = 0
        self.last_save_s: float | None = None
        self._save_thread: threading.Thread | None = None
        self._next_save = time.monotonic() + config.buffer.save_interval

    # -- persistence -----------------------------------------------------------------------------
    def _keep_aside(self, path: Path, why: str, problem: str) -> None:
        """A file that cannot be used is renamed, never overwritten, and the reason logged."""
        kept = keep_aside(path, why)
        self.files_kept_aside.append(str(kept))
        log.error("%s: %s; kept as %s", path, problem, kept.name)

    def _load_store(self) -> tuple[GridStore | None, int]:
        """(store, first journal generation it does not cover) from buffer.npz, or (None, 0).

        An unreadable or truncated buffer.npz, or one of another object set, is renamed (kept,
        never overwritten by the next save) with a clear error, and the buffer starts from the
        journal alone. buffer.json is informational: the snapshot carries its own object set."""
        path, meta_path = self.store_path, self.store_path.with_name(STORE_META_FILE)
        if not path.is_file():
            return None, 0
        meta: dict | None = None
        if meta_path.is_file():
            try:
                meta = json.loads(meta_path.read_text(encoding="utf-8"))
                if not isinstance(meta, dict):
                    raise ValueError("not a JSON object")
            except (OSError, ValueError) as error:
                self._keep_aside(meta_path, "unreadable", f"unreadable metadata ({error}); {path.name} is used as it is")
                meta = None
        try:
            with np.load(path, allow_pickle=False) as data:
                inside = {key: bytes(data[key]).decode("utf-8") for key in ("object_set", "object_fingerprint")
                          if key in data.files}
                generation = int(data["journal_generation"]) if "journal_generation" in data.files else 0
            spec = inside.get("object_set", (meta or {}).get("object_set"))
            fingerprint = inside.get("object_fingerprint", (meta or {}).get("fingerprint"))
            if spec is None:
                self._keep_aside(path, "unverified", "no record of its object set (its buffer.json is unreadable)")
                return None, 0
            if spec != self.object_set.spec or fingerprint != self.object_set.fingerprint():
                self._keep_aside(path, "other-object-set", f"holds grids of object set {spec!r}, not "
                                 f"{self.object_set.spec!r} (or of another version of it)")
                return None, 0
            store = load_snapshot(path, seed=self.config.seed)
        except Exception as error:  # noqa: BLE001 - a truncated zip, a bad array: keep it, start anew
            self._keep_aside(path, "unreadable", f"unreadable snapshot ({type(error).__name__}: {error})")
            return None, 0
        if store.num_classes != self.num_classes:
            self._keep_aside(path, "other-object-set", f"has {store.num_classes} classes, this object set {self.num_classes}")
            return None, 0
        store.capacity = int(self.config.buffer.capacity)  # a smaller capacity evicts at the next insert
        store.split_holdout(self.config.discriminator.test_fraction)
        log.info("reloaded %d grids from %s", len(store), path)
        return store, generation

    def _replay_journal(self, snapshot_generation: int) -> Journal:
        """Insert the batches journalled after the snapshot; open the next journal file."""
        directory = self.checkpoint_dir
        files = journal_files(directory, JOURNAL_NAME)
        replayed = grids = 0
        for generation, path in files:
            if generation < snapshot_generation:
                path.unlink(missing_ok=True)  # covered by the snapshot
                continue
            try:
                for attachment, payload in read_records(path):
                    try:
                        batch = self._decode_grids(payload, attachment)
                        self.store.add_batch(batch)
                    except ValueError as error:  # a WireError or a refusal: as when it first came
                        log.warning("%s: a journalled batch is refused again: %s", path, error)
                        continue
                    replayed += 1
                    grids += len(batch)
            except (JournalError, OSError) as error:
                self._keep_aside(path, "unreadable", f"journal replay stopped ({error})")
        self.journal_replayed = replayed
        last = max([snapshot_generation, *(g + 1 for g, _ in files)])
        if replayed:
            log.info("replayed %d journalled batches (%d grids) after the snapshot: %d grids stored", replayed,
                     grids, len(self.store))
        return Journal(directory, JOURNAL_NAME, last)

    def _save_store(self) -> None:
        """Write the store: a snapshot taken under the lock, written without it (atomically)."""
        started = time.monotonic()
        with self._lock:
            size = len(self.store)
            snapshot = take_snapshot(self.store)
            generation = self.journal.rotate() if self.journal is not None else 0  # what comes after
        copied = time.monotonic() - started
        snapshot["object_set"] = np.frombuffer(self.object_set.spec.encode("utf-8"), np.uint8)
        snapshot["object_fingerprint"] = np.frombuffer(self.object_set.fingerprint().encode("utf-8"), np.uint8)
        snapshot["journal_generation"] = np.array(generation, np.int64)
        write_snapshot(snapshot, self.store_path)
        meta = {"object_set": self.object_set.spec, "fingerprint": self.object_set.fingerprint(),
                "num_classes": self.num_classes, "size": size, "saved_at": time.time()}
        write_atomically(self.store_path.with_name(STORE_META_FILE), json.dumps(meta, indent=2) + "\n")
        if self.journal is not None:
            self.journal.remove_before(generation)  # the snapshot holds what they held
        self.saves += 1
        self.last_save_s = time.monotonic() - started
        log.info("saved %d grids to %s in %.2f s (%.3f s holding the lock)", size, self.store_path,
                 self.last_save_s, copied)

    def _periodic_save(self) -> None:
        try:
            self._save_store()
        except Exception as error:  # noqa: BLE001 - a failed snapshot must not stop the buffer
            self.save_errors += 1
            log.error("periodic save to %s failed: %s", self.store_path, error)

    def tick(self) -> bool:
        self.stop_event.wait(0.1)
        interval = self.config.buffer.save_interval
        journal_full = self.journal is not None and self.journal.bytes > JOURNAL_MAX_BYTES
        if (self.persist and (journal_full or (interval > 0 and time.monotonic() >= self._next_save))
                and (self._save_thread is None or not self._save_thread.is_alive())):
            self._next_save = time.monotonic() + interval
            self._save_thread = threading.Thread(target=self._periodic_save, name="buffer-save", daemon=True)
            self._save_thread.start()
        return True

    # -- service ---------------------------------------------------------------------------------
    def setup(self, session) -> None:
        keys = self.keys
        self.grid_sub = self.closing(QueueSubscriber(
            session, keys.grids, self._guarded("grids", self._decode_grids), self._on_grids, capacity=64,
            tracker=self.grid_tracker, name="grids",
        ))
        self.segment_sub = self.closing(QueueSubscriber(
            session, keys.segments, self._guarded("segments", lambda p, a: Segment.decode(p, a, self.max_bytes)),
            self._on_segment,
            capacity=64, tracker=self.segment_tracker, name="segments",
        ))
        self.explorer_weights = self.closing(WeightsClient(session, keys, "explorer", notices_only=True,
                                                           on_update=self._on_explorer_version))
        limit = zenoh_message_limit(self.config.transport)  # a reply above it would vanish: refused, counted
        self.sample_server = self.closing(QueryServer(session, keys.buffer_sample, self._serve_sample, name="sample",
                                                      max_message_bytes=limit))
        self.segment_server = self.closing(QueryServer(session, keys.buffer_segments, self._serve_segments,
                                                       name="segments", max_message_bytes=limit))
        log.info("buffer: capacity %d, %d grids stored, object set %r (%d classes), %s sampling",
                 self.store.capacity, len(self.store), self.object_set.spec, self.num_classes,
                 "rate-limited" if self.rate_limited else "unlimited (alternating)")

    def teardown(self) -> None:
        if self.persist:
            # The subscribers are closed after teardown: stop them first so nothing lands mid-save.
            for sub in (self.grid_sub, self.segment_sub):
                if sub is not None:
                    sub.close()
            if self._save_thread is not None:
                self._save_thread.join()  # a periodic save in flight; the final one must win
            try:
                self._save_store()
            except Exception as error:  # noqa: BLE001 - never hang the exit on a failed save
                log.error("could not save the buffer to %s: %s (the journal keeps its grids)", self.store_path, error)
            if self.journal is not None:
                self.journal.close()

    # -- grids -----------------------------------------------------------------------------------
    def _decode_grids(self, payload: bytes, attachment: bytes) -> GridBatch:
        batch = GridBatch.decode(payload, attachment, self.max_bytes)
        batch.wire = (attachment, payload)  # what the journal keeps once the store accepts it
        if batch.num_classes != self.num_classes:
            raise WireError(f"GridBatch from {batch.sender!r} has num_classes {batch.num_classes}, "
                            f"this buffer's object set {self.object_set.spec!r} has {self.num_classes}")
        if batch.object_set != self.object_set.spec:
            raise WireError(f"GridBatch from {batch.sender!r} is of object set {batch.object_set!r}, "
                            f"this buffer holds {self.object_set.spec!r}")
        return batch

    def _on_grids(self, batch: GridBatch) -> None:
        try:
            with self._lock:
                stored = self.store.add_batch(batch)
                evicted = self.store.stats()["evicted_total"]
                if self.journal is not None:
                    try:
                        self.journal.append(*batch.wire)
                    except OSError as error:  # e.g. a full disk: the grids are stored, not durable
                        self.journal_write_errors += 1
                        log.error("journal write failed (%s): grids since the last snapshot may be lost in a crash",
                                  error)
        except ValueError as error:  # validated before any change: the store is intact
            self.rejected["grids"].add(f"store refused a batch from {batch.sender!r}: {error}")
            log.warning("grids: store refused a batch from %r: %s", batch.sender, error)
            return
        self.limiter.on_insert(stored)
        if evicted > self._evicted_seen:
            self.limiter.on_delete(evicted - self._evicted_seen)
            self._evicted_seen = evicted

    # -- segments --------------------------------------------------------------------------------
    def _on_segment(self, segment: Segment) -> None:
        self.segments.put(segment)

    def _on_explorer_version(self, notice: WeightsNotice) -> None:
        """A version the live explorer weights server confirmed (WeightsClient, notices only)."""
        if notice.version != self.explorer_version:
            self.explorer_version = notice.version
            self.segments.set_current_version(notice.version)

    def _serve_segments(self, payload: bytes, attachment: bytes) -> tuple[bytes, bytes]:
        try:
            request = SegmentRequest.decode(payload, attachment)
        except WireError as error:
            self.rejected["segment_requests"].add(str(error))
            raise
        self.segment_requests += 1
        chosen: list[Segment] = []
        nbytes = 0
        budget = self.max_bytes - 4096
        while len(chosen) < request.max_segments:
            if self._segment_carry is not None:
                item, self._segment_carry = self._segment_carry, None
                if self.segments.stale(item):
                    continue  # went stale while carried
            else:
                taken = self.segments.take(max_segments=1)
                if not taken:
                    break
                item = taken[0]
            if item.explorer_version < request.min_explorer_version:
                self.segments_below_min_version += 1
                continue
            size = item.num_samples * (int(np.prod(GRID_SHAPE)) + 18)
            if chosen and nbytes + size > budget:
                self._segment_carry = item
                break
            chosen.append(item)
            nbytes += size
        stats = self.segments.stats()
        dropped = stats["dropped_stale"] - self._dropped_stale_reported
        self._dropped_stale_reported = stats["dropped_stale"]
        queued = stats["size"] + (self._segment_carry is not None)
        if not chosen:
            reply = SegmentReply(status="empty", message="no fresh segments queued", queued=queued,
                                 dropped_stale=dropped, sender=self.id)
        else:
            reply = SegmentReply(segments=chosen, queued=queued, dropped_stale=dropped, sender=self.id)
            self.segments_served += len(chosen)
        return reply.encode(self.max_bytes)

    # -- samples ---------------------------------------------------------------------------------
    def _refusal(self, status: str, message: str, split: str, sizes: tuple[int, int, int]) -> tuple[bytes, bytes]:
        self.refused[status] += 1
        reply = SampleReply.refusal(
            status, message, num_classes=self.num_classes, split=split, buffer_size=sizes[0],
            holdout_size=sizes[1], inserted_total=sizes[2], object_set=self.object_set.spec, sender=self.id,
        )
        return reply.encode(self.max_bytes)

    def _sizes(self) -> tuple[int, int, int]:
        """(stored, held out, inserted in all); call with the lock held."""
        stats = self.store.stats()
        return stats["size"], stats["holdout_size"], stats["inserted_total"]

    def _serve_sample(self, payload: bytes, attachment: bytes) -> tuple[bytes, bytes]:
        try:
            request = SampleRequest.decode(payload, attachment)
        except WireError as error:
            self.rejected["sample_requests"].add(str(error))
            raise
        self.sample_requests += 1
        n, split = request.batch_size, request.split
        with self._lock:
            sizes = self._sizes()
            available = self.store.split_size(split)
        if n * _GRID_BYTES > self.max_bytes - 4096:
            return self._refusal("error", f"{n} grids exceed the {self.max_bytes}-byte message limit; "
                                 f"ask for at most {(self.max_bytes - 4096) // _GRID_BYTES}", split, sizes)
        if available == 0:
            status = "not_ready" if split == "train" else "empty"
            return self._refusal(status, f"the {split} split is empty ({sizes[0]} grids stored)", split, sizes)
        if split == "train" and self.rate_limited and not self.limiter.try_sample(n):
            if sizes[0] < self.limiter.min_size_to_sample:
                reason = f"{sizes[0]} grids stored, sampling starts at {self.limiter.min_size_to_sample}"
            else:
                reason = (f"sample/insert ratio reached: {self.limiter.max_samples_now()} samples allowed now, "
                          f"{n} asked (target {self.limiter.samples_per_insert} per insert)")
            return self._refusal("not_ready", reason, split, sizes)
        rng = self._rng if request.seed is None else np.random.default_rng(request.seed)
        with self._lock:
            reply = self.store.sample(n, rng, split=split)
        self.samples_served[split] += n
        reply.object_set, reply.sender = self.object_set.spec, self.id
        return reply.encode(self.max_bytes)

    # -- metrics ---------------------------------------------------------------------------------
    def _guarded(self, topic: str, decoder):
        """`decoder`, with every failure counted in this topic's rejections (then re-raised, so the
        subscriber counts and logs it too)."""

        def decode(payload: bytes, attachment: bytes):
            try:
                return decoder(payload, attachment)
            except Exception as error:
                reason = str(error) if isinstance(error, WireError) else f"{type(error).__name__}: {error}"
                self.rejected[topic].add(reason)
                raise

        return decode

    def metrics(self) -> dict[str, Any]:
        with self._lock:
            store = self.store.stats()
        now = time.monotonic()
        served = self.samples_served["train"] + self.samples_served["holdout"]
        then, inserted_before, served_before = self._last_rates
        elapsed = max(1e-6, now - then)
        self._last_rates = (now, store["inserted_total"], served)
        limiter = self.limiter.stats()
        achieved = limiter["samples"] / limiter["inserts"] if limiter["inserts"] else 0.0
        return BUFFER_METRICS.build(**{
            "size": store["size"],
            "capacity": store["capacity"],
            "fill": store["size"] / store["capacity"],
            "train_size": store["train_size"],
            "holdout_size": store["holdout_size"],
            "inserted_total": store["inserted_total"],
            "evicted_total": store["evicted_total"],
            "bytes_per_grid": store["bytes_per_grid"],
            "bytes_used": store["bytes_used"],
            "bytes_live_per_grid": store["bytes_live_per_grid"],
            "open_episodes": store["open_episodes"],
            "insert_rate": (store["inserted_total"] - inserted_before) / elapsed,
            "sample_rate": (served - served_before) / elapsed,
            "samples_served": dict(self.samples_served),
            "sample_requests": self.sample_requests,
            "refused": dict(self.refused),
            "rate_limited": self.rate_limited,
            "limiter": {**limiter, "samples_per_insert_achieved": achieved},
            "rejected": {topic: r.stats() for topic, r in self.rejected.items()},
            "grids_received": self.grid_sub.stats() if self.grid_sub is not None else {},
            "segments_received": self.segment_sub.stats() if self.segment_sub is not None else {},
            "seq": {"grids": self.grid_tracker.stats(), "segments": self.segment_tracker.stats()},
            "segment_queue": {**self.segments.stats(), "served": self.segments_served,
                              "requests": self.segment_requests, "below_min_version": self.segments_below_min_version},
            "explorer_version": self.explorer_version,
            "explorer_version_gate": self.explorer_weights.gate.stats() if self.explorer_weights is not None else {},
            "saves": {"count": self.saves, "errors": self.save_errors, "last_s": self.last_save_s},
            "journal": {**(self.journal.stats() if self.journal is not None else {}), "replayed": self.journal_replayed,
                        "write_errors": self.journal_write_errors},
            "files_kept_aside": list(self.files_kept_aside),
            "query_servers": {name: server.stats() for name, server in (("sample", self.sample_server),
                                                                       ("segments", self.segment_server))
                              if server is not None},
        })


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_common_arguments(parser)
    add_config_flags(parser, "buffer.metrics_interval")
    parser.add_argument("--no-persist", action="store_true",
                        help="neither reload nor save <learner.checkpoint_dir>/buffer.npz")


def run(args: argparse.Namespace) -> int:
    configure_logging(args.log_level)
    try:
        config = config_from_args(args)
        service = BufferService(config, args.id, persist=not args.no_persist)
    except ValueError as error:  # a bad config, object set or schedule mode
        log.error("cannot start: %s", error)
        return 2
    return service.main()
