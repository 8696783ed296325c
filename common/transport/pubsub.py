"""Publishers and subscribers of tandem's wire messages (see ``../shared/notes/zenoh.md`` for
the measurements behind each choice).

* Data (grids, segments) goes with `CongestionControl.BLOCK`: the default DROP lost most of a
  burst to a slow consumer. Metrics go with DROP at background priority.
* Receivers never use plain Python callbacks: `QueueSubscriber` drains a bounded FifoChannel on
  its own thread, decodes and validates, counts what it rejects, and never dies on bad input.
* Oversized messages: a message above a receiver's ``transport/link/rx/max_message_size`` is
  discarded by zenoh with no trace a service can see (`common.transport.message_limit`), so
  `MessagePublisher` refuses, counts and logs those before they are put.
"""

from __future__ import annotations

import contextlib
import logging
import threading
import time
from collections.abc import Callable
from typing import Any, Generic, TypeVar

import zenoh

from common.transport.message_limit import ZENOH_MAX_MESSAGE_BYTES, OversizeGuard
from common.transport.session import RateLimitedLog, payload_bytes
from common.transport.codec import WireError
from common.transport.keys import Keys
from common.transport.messages import Metrics
from common.transport.sequence import SequenceTracker

log = logging.getLogger("tandem.transport")

T = TypeVar("T")


# --------------------------------------------------------------------------------------------
# Publishers


def data_publisher(session: zenoh.Session, key: str) -> zenoh.Publisher:
    """Reliable, BLOCK: a slow subscriber slows the sender instead of losing data."""
    return session.declare_publisher(key, congestion_control=zenoh.CongestionControl.BLOCK, priority=zenoh.Priority.DATA)


def metrics_publisher(session: zenoh.Session, key: str) -> zenoh.Publisher:
    """DROP at background priority: metrics never stall a service."""
    return session.declare_publisher(key, congestion_control=zenoh.CongestionControl.DROP, priority=zenoh.Priority.BACKGROUND)


def notice_publisher(session: zenoh.Session, key: str) -> zenoh.Publisher:
    """Small latest-wins notices: DROP at high data priority (they are re-sent periodically)."""
    return session.declare_publisher(key, congestion_control=zenoh.CongestionControl.DROP, priority=zenoh.Priority.DATA_HIGH)


class MessagePublisher:
    """Publishes wire messages on one key, stamping each with this sender's id and next seq.

    reliable=True (data) uses BLOCK; reliable=False (metrics) uses DROP at background priority.
    Counters: sent, bytes (payload + header as sent), blocked_s (time spent inside put()), and
    dropped_oversized: messages above zenoh's receive limit `max_message_bytes`
    (`zenoh_message_limit` of the run's transport config), which zenoh would discard without a
    trace. Those are not put, but logged (`OversizeGuard`) and given a seq, so that the receiver's
    sequence counters show the loss too.
    """

    def __init__(self, session: zenoh.Session, key: str, sender: str, *, reliable: bool = True, first_seq: int = 0,
                 max_message_bytes: int = ZENOH_MAX_MESSAGE_BYTES) -> None:
        self.key = key
        self.sender = sender
        self.seq = first_seq
        self.sent = 0
        self.bytes = 0
        self.blocked_s = 0.0
        self.oversize = OversizeGuard(f"publisher {sender}", max_message_bytes)
        self._publisher = data_publisher(session, key) if reliable else metrics_publisher(session, key)
        self._lock = threading.Lock()

    def publish(self, message: Any) -> int:
        """Encode and put `message` (a copy stamped with sender and seq); returns its seq."""
        with self._lock:
            seq = self.seq
            stamped = message.replace(sender=self.sender, seq=seq)
            payload, attachment = stamped.encode()
            if not self.oversize.fits(self.key, payload, attachment):
                self.seq += 1
                return seq
            started = time.perf_counter()
            self._publisher.put(payload, attachment=attachment)
            self.blocked_s += time.perf_counter() - started
            self.seq += 1
            self.sent += 1
            self.bytes += len(payload) + len(attachment)
            return seq

    def stats(self) -> dict[str, Any]:
        return {"sent": self.sent, "bytes": self.bytes, "blocked_s": round(self.blocked_s, 4), "next_seq": self.seq,
                **self.oversize.stats()}

    def close(self) -> None:
        with contextlib.suppress(Exception):
            self._publisher.undeclare()

    def __enter__(self) -> MessagePublisher:
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()


class MetricsPublisher:
    """Metrics of one service instance on metrics/<service>/<id>, DROP at background priority."""

    def __init__(self, session: zenoh.Session, keys: Keys, service: str, id: str) -> None:
        self.service = service
        self.id = id
        self._publisher = MessagePublisher(session, keys.metrics(service, id), f"{service}/{id}", reliable=False)

    def publish(self, fields: dict[str, Any]) -> None:
        try:
            self._publisher.publish(Metrics(service=self.service, id=self.id, fields=fields))
        except (WireError, zenoh.ZError) as error:
            log.warning("metrics of %s/%s not sent: %s", self.service, self.id, error)

    def close(self) -> None:
        self._publisher.close()


# --------------------------------------------------------------------------------------------
# Subscribers


class QueueSubscriber(Generic[T]):
    """Subscribe with a bounded FifoChannel drained by its own thread.

    Each sample is decoded with `decoder(payload, attachment)`; a decoder exception counts as a
    rejection (logged with its reason, rate-limited) and the thread carries on. Good messages go
    to `on_message(message)`; an exception there is logged and counted, never fatal. When a
    `tracker` is given, every accepted message with a sender and seq is observed by it.

    A full channel back-pressures the senders (with BLOCK publishers); a link blocked for 5 s
    is closed by zenoh, so keep on_message short. Pass ring=True to keep only the newest
    `capacity` samples instead (metrics watchers).
    """

    def __init__(
        self,
        session: zenoh.Session,
        key: str,
        decoder: Callable[[bytes, bytes], T],
        on_message: Callable[[T], Any],
        *,
        capacity: int = 64,
        ring: bool = False,
        tracker: SequenceTracker | None = None,
        name: str | None = None,
        log_interval: float = 5.0,
    ) -> None:
        self.key = key
        self.name = name or key
        self.decoder = decoder
        self.on_message = on_message
        self.tracker = tracker
        self.received = 0
        self.accepted = 0
        self.rejected = 0
        self.deletes = 0
        self.handler_errors = 0
        self.bytes = 0
        self.last_reject_reason: str | None = None
        self._log = RateLimitedLog(log, log_interval)
        channel = zenoh.handlers.RingChannel(capacity) if ring else zenoh.handlers.FifoChannel(capacity)
        self._subscriber = session.declare_subscriber(key, channel)
        self._closed = threading.Event()
        self._thread = threading.Thread(target=self._drain, name=f"sub:{self.name}", daemon=True)
        self._thread.start()

    def _drain(self) -> None:
        handler = self._subscriber.handler
        while not self._closed.is_set():
            try:
                sample = handler.recv()
            except zenoh.ZError:
                return  # undeclared or session closed
            except Exception as error:  # noqa: BLE001 - the thread must not die
                log.error("%s: receive failed: %s", self.name, error)
                return
            self._handle(sample)

    def _handle(self, sample: zenoh.Sample) -> None:
        self.received += 1
        if sample.kind != zenoh.SampleKind.PUT:
            self.deletes += 1
            return
        try:
            payload = payload_bytes(sample.payload)
            attachment = payload_bytes(sample.attachment)
            self.bytes += len(payload) + len(attachment)
            message = self.decoder(payload, attachment)
        except Exception as error:  # noqa: BLE001 - bad input is counted, never fatal
            self.rejected += 1
            reason = str(error) if isinstance(error, WireError) else f"{type(error).__name__}: {error}"
            self.last_reject_reason = reason
            where = self.name if self.name == str(sample.key_expr) else f"{self.name} ({sample.key_expr})"
            self._log(logging.WARNING, "%s: rejected a message: %s", where, reason)
            return
        self.accepted += 1
        if self.tracker is not None:
            sender, seq = getattr(message, "sender", None), getattr(message, "seq", None)
            if isinstance(sender, str) and isinstance(seq, int):
                outcome = self.tracker.observe(sender, seq)
                if outcome not in ("ok", "first"):
                    self._log(logging.WARNING, "%s: sequence %s from %s at seq %d", self.name, outcome, sender, seq)
        try:
            self.on_message(message)
        except Exception:  # noqa: BLE001
            self.handler_errors += 1
            log.exception("%s: message handler failed", self.name)

    def stats(self) -> dict[str, Any]:
        out = {
            "received": self.received,
            "accepted": self.accepted,
            "rejected": self.rejected,
            "handler_errors": self.handler_errors,
            "bytes": self.bytes,
        }
        if self.tracker is not None:
            out["seq"] = self.tracker.stats()
        return out

    def close(self, timeout: float = 2.0) -> None:
        self._closed.set()
        with contextlib.suppress(Exception):
            self._subscriber.undeclare()
        if self._thread is not threading.current_thread():
            self._thread.join(timeout)

    def __enter__(self) -> QueueSubscriber[T]:
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()
