"""`tandem buffer`: the replay buffer between the actors and the two learners.

Inputs (pub/sub, BLOCK publishers, each drained by its own thread from a bounded FifoChannel):
- ``data/grids``: `GridBatch` of labelled grids. Decoded with ``transport.max_message_bytes``,
  checked against this buffer's object set (``objects.set``: its number of classes and its spec
  must match), then inserted into the grid table (`common.replay.grid_table`: a compact FIFO
  `GridStore` of ``buffer.capacity`` grids, the paper's 1e6, with its limiter and files), whose
  held-out split is ``discriminator.test_fraction`` of the *episodes* (hashed episode ids). The
  oldest grids are evicted first. Sequence numbers per sender are tracked so that losses are
  counted, never silent.
- ``data/segments``: PPO `Segment` messages, inserted into the segment table
  (`common.replay.segment_table`), a bounded queue that drops segments whose explorer version
  lags the current one by more than ``buffer.max_policy_lag``.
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

Persistence (the grid table's files, `common.replay.grid_files`; this service only says when
to save): every batch the store accepts is appended to a journal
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
import logging
import time
from pathlib import Path
from typing import Any

import numpy as np

from common.replay.grid_table import GridTable
from common.replay.segment_table import SegmentTable
from common.sim.grid import GRID_SHAPE
from common.transport.codec import WireError
from common.transport.messages import GridBatch, SampleRequest, Segment, SegmentRequest, WeightsNotice
from common.transport.metrics_schema import BUFFER as BUFFER_METRICS
from common.transport.pubsub import QueueSubscriber
from common.transport.query import QueryServer
from common.transport.schedule import MODES
from common.transport.sequence import SequenceTracker
from common.transport.session import zenoh_message_limit
from common.transport.weights_client import WeightsClient
from services.base import Service, add_common_arguments, add_config_flags, config_from_args, configure_logging

log = logging.getLogger("tandem.buffer")

_GRID_BYTES = int(np.prod(GRID_SHAPE)) + 2  # a grid and its int16 label on the wire, uncompressed
_HEADER_ROOM = 4096  # bytes of a reply's message kept for its header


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
        # The tables: grids (store, limiter, snapshot and journal) and segments (queue and lag rule).
        self.grids = GridTable(config, self.object_set, seed=config.seed,
                               directory=Path(config.learner.checkpoint_dir) if persist else None,
                               decode=self._decode_grids)
        self.rate_limited = self.grids.rate_limited
        self.segments = SegmentTable.from_config(config.buffer)
        self.grid_tracker = SequenceTracker()
        self.segment_tracker = SequenceTracker()
        self.rejected = {"grids": _Rejections(), "segments": _Rejections(), "sample_requests": _Rejections(),
                         "segment_requests": _Rejections()}
        # The explorer version for the lag check comes only from the live explorer weights server,
        # as its own session's reply confirms it: one fake notice far ahead used to make the
        # buffer drop every real segment as stale (issues 10 and 20).
        self.explorer_weights: WeightsClient | None = None
        self.samples_served = {"train": 0, "holdout": 0}
        self.sample_requests = 0
        self.refused = {"not_ready": 0, "empty": 0, "error": 0}
        self._last_rates = (time.monotonic(), self.grids.sizes()[2], 0)
        self.grid_sub = self.segment_sub = None
        self.sample_server = self.segment_server = None  # the queryables, from setup
        self._next_save = time.monotonic() + config.buffer.save_interval

    # -- persistence: the grid table's files; here only when to save ------------------------------
    def tick(self) -> bool:
        self.stop_event.wait(0.1)
        interval = self.config.buffer.save_interval
        due = self.grids.journal_full or (interval > 0 and time.monotonic() >= self._next_save)
        if self.persist and due and self.grids.save_in_background():
            self._next_save = time.monotonic() + interval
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
            self.segments.insert,
            capacity=64, tracker=self.segment_tracker, name="segments",
        ))
        self.explorer_weights = self.closing(WeightsClient(
            session, keys, "explorer", notices_only=True, on_update=self._on_explorer_version,
            pinned=self.config.transport.pin_sources))
        limit = zenoh_message_limit(self.config.transport)  # a reply above it would vanish: refused, counted
        self.sample_server = self.closing(QueryServer(session, keys.buffer_sample, self._serve_sample, name="sample",
                                                      max_message_bytes=limit))
        self.segment_server = self.closing(QueryServer(session, keys.buffer_segments, self._serve_segments,
                                                       name="segments", max_message_bytes=limit))
        log.info("buffer: capacity %d, %d grids stored, object set %r (%d classes), %s sampling",
                 self.grids.stats()["capacity"], len(self.grids), self.object_set.spec, self.num_classes,
                 "rate-limited" if self.rate_limited else "unlimited (alternating)")

    def teardown(self) -> None:
        if self.persist:
            # The subscribers are closed after teardown: stop them first so nothing lands mid-save.
            for sub in (self.grid_sub, self.segment_sub):
                if sub is not None:
                    sub.close()
            self.grids.close()  # waits for a save in flight, writes the last snapshot

    # -- grids -----------------------------------------------------------------------------------
    def _decode_grids(self, payload: bytes, attachment: bytes) -> GridBatch:
        """A GridBatch off the wire (or out of the journal), of this buffer's object set."""
        batch = GridBatch.decode(payload, attachment, self.max_bytes)
        batch.wire = (attachment, payload)  # what the journal keeps once the table accepts it
        if batch.num_classes != self.num_classes:
            raise WireError(f"GridBatch from {batch.sender!r} has num_classes {batch.num_classes}, "
                            f"this buffer's object set {self.object_set.spec!r} has {self.num_classes}")
        if batch.object_set != self.object_set.spec:
            raise WireError(f"GridBatch from {batch.sender!r} is of object set {batch.object_set!r}, "
                            f"this buffer holds {self.object_set.spec!r}")
        return batch

    def _on_grids(self, batch: GridBatch) -> None:
        try:
            self.grids.insert(batch)
        except ValueError as error:  # validated before any change: the table is intact
            self.rejected["grids"].add(f"store refused a batch from {batch.sender!r}: {error}")
            log.warning("grids: store refused a batch from %r: %s", batch.sender, error)

    # -- segments --------------------------------------------------------------------------------
    def _on_explorer_version(self, notice: WeightsNotice) -> None:
        """A version the live explorer weights server confirmed (WeightsClient, notices only)."""
        if notice.version != self.segments.current_version:
            self.segments.set_current_version(notice.version)

    def _serve_segments(self, payload: bytes, attachment: bytes) -> tuple[bytes, bytes]:
        try:
            request = SegmentRequest.decode(payload, attachment)
        except WireError as error:
            self.rejected["segment_requests"].add(str(error))
            raise
        reply = self.segments.reply(request.max_segments, request.min_explorer_version,
                                    max_bytes=self.max_bytes - _HEADER_ROOM)
        reply.sender = self.id
        return reply.encode(self.max_bytes)

    # -- samples ---------------------------------------------------------------------------------
    def _serve_sample(self, payload: bytes, attachment: bytes) -> tuple[bytes, bytes]:
        try:
            request = SampleRequest.decode(payload, attachment)
        except WireError as error:
            self.rejected["sample_requests"].add(str(error))
            raise
        self.sample_requests += 1
        n, split = request.batch_size, request.split
        if n * _GRID_BYTES > self.max_bytes - _HEADER_ROOM:
            reply = self.grids.refusal("error", f"{n} grids exceed the {self.max_bytes}-byte message limit; ask "
                                       f"for at most {(self.max_bytes - _HEADER_ROOM) // _GRID_BYTES}", split)
        else:
            reply = self.grids.sample(n, split, seed=request.seed)
        if reply.status == "ok":
            self.samples_served[split] += n
        else:
            self.refused[reply.status] += 1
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
        store = self.grids.stats()
        now = time.monotonic()
        served = self.samples_served["train"] + self.samples_served["holdout"]
        then, inserted_before, served_before = self._last_rates
        elapsed = max(1e-6, now - then)
        self._last_rates = (now, store["inserted_total"], served)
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
            "limiter": self.grids.limiter_stats(),
            "rejected": {topic: r.stats() for topic, r in self.rejected.items()},
            "grids_received": self.grid_sub.stats() if self.grid_sub is not None else {},
            "segments_received": self.segment_sub.stats() if self.segment_sub is not None else {},
            "seq": {"grids": self.grid_tracker.stats(), "segments": self.segment_tracker.stats()},
            "segment_queue": self.segments.stats(),
            "explorer_version": self.segments.current_version,
            "explorer_version_gate": self.explorer_weights.gate.stats() if self.explorer_weights is not None else {},
            **self.grids.files_stats(),  # saves, journal, files_kept_aside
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
