"""The learners' replay client: pulls from one of the buffer's tables, one request in flight.

The buffer answers two queryables, ``buffer/sample`` (`SampleRequest` -> `SampleReply`, the grid
table) and ``buffer/segments`` (`SegmentRequest` -> `SegmentReply`, the segment table). A learner
pulls, so that it sets the pace (``../shared/notes/zenoh.md``): it asks, and while the answer
travels it trains on the previous one. `ReplayClient` is that pattern once, for both learners:

* at most one request in flight: `send` asks unless a request is already on its way, `receive`
  waits for the one in flight and decodes (and checks) its reply;
* `fetch` is the discriminator's step: the reply to a request asking this (the one in flight when
  it asks the same, else a new one), and after a good reply the next request sent at once
  (``then``), so that it travels while the caller trains;
* back-off: `backoff_s(reply)` says how long to wait after a refusal (the limiter said wait, or no
  fresh segments) and after no reply at all; the caller waits, so that a stop request still ends
  the wait at once.

A reply is the table's message, a refusal included (status other than "ok"); no reply at all is a
`NoReply` saying why: nobody answered, every answer was an error, or the reply could not be used
(``bad_reply``: undecodable, or of another object set). `SampleClient` and `SegmentClient` name
the two tables' requests.
"""

from __future__ import annotations

import time
from collections import deque
from dataclasses import dataclass
from typing import Any

from common.transport.codec import WireError
from common.transport.keys import Keys
from common.transport.messages import SampleReply, SampleRequest, SegmentReply, SegmentRequest
from common.transport.query import PendingRequest, RequestError, request_async

NO_REPLY_BACKOFF_S = 0.5  # no buffer answered: it may be starting or restarting
SAMPLE_REFUSED_BACKOFF_S = 0.1  # the limiter said wait: grids come in at the actors' pace
SEGMENTS_EMPTY_BACKOFF_S = 0.05  # no fresh segments yet: an actor's next segment is close
SEGMENT_REQUEST_TIMEOUT_S = 5.0  # the buffer answers a segment request at once


@dataclass(frozen=True)
class NoReply:
    """Why a request brought no usable reply; `bad_reply` when one came that could not be used."""

    reason: str
    bad_reply: bool = False

    def __str__(self) -> str:
        return self.reason


class ReplayClient:
    """Requests `request_type` on `key` and decodes `reply_type`, with at most one request in flight.

    `check(reply)`, when given, raises WireError for a reply this learner cannot use."""

    def __init__(self, session, key: str, sender: str, request_type, reply_type, *, max_bytes: int,
                 timeout: float, refused_backoff_s: float, no_reply_backoff_s: float = NO_REPLY_BACKOFF_S,
                 check=None) -> None:
        self.session = session
        self.key = key
        self.sender = sender
        self.request_type = request_type
        self.reply_type = reply_type
        self.max_bytes = max_bytes
        self.timeout = timeout
        self.refused_backoff_s = refused_backoff_s
        self.no_reply_backoff_s = no_reply_backoff_s
        self.check = check
        self.seq = 0
        self.sent = 0
        self.ok = 0
        self.refused = 0
        self.no_reply = 0  # requests that got no answer, or could not be sent
        self.bad_replies = 0  # answers that could not be used
        self.last_error: str | None = None
        self.latency: deque = deque(maxlen=100)
        self._in_flight: tuple[PendingRequest, dict[str, Any], float] | None = None
        self._send_error: str | None = None

    @staticmethod
    def _asks(asks: dict[str, Any]) -> dict[str, Any]:
        return {name: value for name, value in asks.items() if value is not None}  # None: the field's default

    @property
    def in_flight(self) -> dict[str, Any] | None:
        """What the request in flight asks (None when none is)."""
        return None if self._in_flight is None else dict(self._in_flight[1])

    def send(self, **asks: Any) -> bool:
        """Send a request asking `asks` (the request's fields) unless one is in flight; True when
        one is in flight now. A request that cannot be sent is counted in `no_reply`."""
        if self._in_flight is not None:
            return True
        asks = self._asks(asks)
        request = self.request_type(**asks, sender=self.sender, seq=self.seq)
        self.seq += 1
        payload, attachment = request.encode()
        try:
            pending = request_async(self.session, self.key, payload, attachment, timeout=self.timeout)
        except Exception as error:  # noqa: BLE001 - e.g. the session is closing; the next send tries again
            self.no_reply += 1
            self.last_error = self._send_error = f"request not sent: {type(error).__name__}: {error}"[:500]
            return False
        self._in_flight = (pending, asks, time.monotonic())
        self._send_error = None
        self.sent += 1
        return True

    def receive(self):
        """The reply to the request in flight, waiting for it (a refusal is a reply too), or a
        `NoReply` saying why there is none."""
        if self._in_flight is None:
            return NoReply(self._send_error or "no request in flight")
        pending, _, started = self._in_flight
        self._in_flight = None
        try:
            raw = pending.one()
        except RequestError as error:
            return self._failed(str(error), bad=False)
        except Exception as error:  # noqa: BLE001 - e.g. the session is closing
            return self._failed(f"{type(error).__name__}: {error}", bad=False)
        try:
            reply = self.reply_type.decode(raw.payload, raw.attachment, self.max_bytes)
            if self.check is not None:
                self.check(reply)
        except WireError as error:
            return self._failed(str(error), bad=True)
        except Exception as error:  # noqa: BLE001 - a reply that breaks the decoder is a bad one too
            return self._failed(f"{type(error).__name__}: {error}", bad=True)
        self.latency.append(time.monotonic() - started)
        if reply.status == "ok":
            self.ok += 1
        else:
            self.refused += 1
            self.last_error = f"{reply.status}: {reply.message}"
        return reply

    def _failed(self, reason: str, *, bad: bool) -> NoReply:
        if bad:
            self.bad_replies += 1
        else:
            self.no_reply += 1
        self.last_error = reason[:500]
        return NoReply(self.last_error, bad_reply=bad)

    def fetch(self, then: dict[str, Any] | None = None, **asks: Any):
        """The reply to a request asking `asks`: the one in flight when it asks the same, else a
        new one (what is in flight then is abandoned). After a good reply the request `then`
        asks for is sent at once."""
        if self._in_flight is not None and self._in_flight[1] != self._asks(asks):
            self._in_flight = None  # asks for something else: its reply is not wanted
        self.send(**asks)
        reply = self.receive()
        if then and not isinstance(reply, NoReply) and reply.status == "ok":
            self.send(**then)
        return reply

    def backoff_s(self, reply) -> float:
        """How long to wait before asking again after `reply` (a refusal or a NoReply)."""
        return self.no_reply_backoff_s if isinstance(reply, NoReply) else self.refused_backoff_s

    def stats(self) -> dict[str, Any]:
        lat = sorted(self.latency)
        return {
            "sent": self.sent, "ok": self.ok, "refused": self.refused, "failed": self.no_reply + self.bad_replies,
            "last_error": self.last_error,
            "latency_ms_p50": 1000 * lat[len(lat) // 2] if lat else None,
            "latency_ms_max": 1000 * lat[-1] if lat else None,
        }


class SampleClient(ReplayClient):
    """Grids from the buffer's grid table, checked to be of this learner's object set."""

    def __init__(self, session, keys: Keys, sender: str, *, max_bytes: int, timeout: float, num_classes: int,
                 object_set: str) -> None:
        def check(reply: SampleReply) -> None:
            if reply.num_classes != num_classes or reply.object_set != object_set:
                raise WireError(f"the buffer holds object set {reply.object_set!r} ({reply.num_classes} classes), "
                                f"this learner {object_set!r} ({num_classes})")

        super().__init__(session, keys.buffer_sample, sender, SampleRequest, SampleReply, max_bytes=max_bytes,
                         timeout=timeout, refused_backoff_s=SAMPLE_REFUSED_BACKOFF_S, check=check)

    def fetch_samples(self, n: int, split: str = "train", *, prefetch: int | None = None,
                      seed: int | None = None) -> SampleReply | NoReply:
        """n grids of `split` (drawn with `seed` when given: such a request is never one sent
        ahead); after a good reply, a request of `prefetch` grids of the same split is sent."""
        then = {"batch_size": int(prefetch), "split": split} if prefetch else None
        return self.fetch(then, batch_size=int(n), split=split, seed=seed)


class SegmentClient(ReplayClient):
    """PPO segments from the buffer's segment table."""

    def __init__(self, session, keys: Keys, sender: str, *, max_bytes: int,
                 timeout: float = SEGMENT_REQUEST_TIMEOUT_S) -> None:
        super().__init__(session, keys.buffer_segments, sender, SegmentRequest, SegmentReply, max_bytes=max_bytes,
                         timeout=timeout, refused_backoff_s=SEGMENTS_EMPTY_BACKOFF_S)

    def request(self, max_segments: int, min_explorer_version: int) -> bool:
        """Ask for up to `max_segments` fresh segments none older than `min_explorer_version`,
        unless a request is in flight (its reply is used as it is)."""
        return self.send(max_segments=int(max_segments), min_explorer_version=int(min_explorer_version))
