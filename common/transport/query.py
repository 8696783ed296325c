"""Request / reply over zenoh queries: `request` and `request_async` ask, `QueryServer` answers
(see ``../shared/notes/zenoh.md`` for the measurements behind each choice).

* Requests that may carry large replies use BLOCK: a fragmented reply under DROP that does not
  drain within 50 ms is discarded, and replies inherit the query's QoS.
* Oversized messages: a message above a receiver's ``transport/link/rx/max_message_size`` is
  discarded by zenoh with no trace a service can see (`common.transport.message_limit`), so
  `QueryServer` refuses, counts and logs those before they are put.
* `NotReady` ("nothing to serve yet") is answered apart from errors, and a querier's
  `RequestError` says when every answer was one.
"""

from __future__ import annotations

import contextlib
import logging
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import zenoh

from common.transport.message_limit import ZENOH_MAX_MESSAGE_BYTES, OversizeGuard
from common.transport.session import RateLimitedLog, payload_bytes
from common.transport.codec import WireError

log = logging.getLogger("tandem.transport")


# --------------------------------------------------------------------------------------------
# Request / reply


@dataclass
class Reply:
    """One reply to a request: `error` is None for a good reply, else the error's text.

    `replier` is the ZenohId (as text) of the session that answered, as zenoh reports it
    (``Reply.replier_id``), None when zenoh reports none. It is the only identity a receiver
    may trust: the replying session does not choose it (see WeightsClient)."""

    key: str
    payload: bytes
    attachment: bytes
    error: str | None = None
    replier: str | None = None

    @property
    def ok(self) -> bool:
        return self.error is None


class RequestError(RuntimeError):
    """No good reply: nobody answered in time, or every answer was an error.

    `not_ready` is True when every answer said the server has nothing to give yet (a
    `NotReady` reply), which is expected while a deployment starts, not a fault."""

    def __init__(self, message: str, not_ready: bool = False):
        super().__init__(message)
        self.not_ready = not_ready


# An error reply that starts with this says "nothing to serve yet", not "something went wrong".
NOT_READY_PREFIX = "not ready: "


def _replier(reply: zenoh.Reply) -> str | None:
    try:
        replier_id = reply.replier_id
    except Exception:  # noqa: BLE001 - an unstable API: without it, no identity
        return None
    return None if replier_id is None else str(replier_id.zid)


def _convert_reply(reply: zenoh.Reply) -> Reply:
    ok = reply.ok
    if ok is not None:
        return Reply(str(ok.key_expr), payload_bytes(ok.payload), payload_bytes(ok.attachment),
                     replier=_replier(reply))
    err = reply.err
    text = "error reply"
    if err is not None:
        raw = payload_bytes(err.payload)
        text = raw.decode("utf-8", "replace")[:2000] or text
    return Reply("", b"", b"", error=text)


class PendingRequest:
    """A get() in flight: replies collect in zenoh's channel until `result()` reads them."""

    def __init__(self, handler: Any, key: str, timeout: float) -> None:
        self._handler = handler
        self.key = key
        self.timeout = timeout
        self.started = time.monotonic()
        self._replies: list[Reply] | None = None

    def result(self) -> list[Reply]:
        """All replies (blocks until every queryable answered or the timeout passed)."""
        if self._replies is None:
            replies = []
            try:
                for reply in self._handler:
                    replies.append(_convert_reply(reply))
            except zenoh.ZError as error:
                replies.append(Reply("", b"", b"", error=f"request failed: {error}"))
            self._replies = replies
        return self._replies

    def one(self) -> Reply:
        """The first good reply; RequestError when there is none."""
        replies = self.result()
        for reply in replies:
            if reply.ok:
                return reply
        if not replies:
            raise RequestError(f"no reply on {self.key} within {self.timeout} s")
        not_ready = all((r.error or "").startswith(NOT_READY_PREFIX) for r in replies)
        raise RequestError(f"{self.key}: " + "; ".join(r.error or "" for r in replies), not_ready=not_ready)


def request_async(
    session: zenoh.Session,
    key: str,
    payload: bytes | None = None,
    attachment: bytes | None = None,
    timeout: float = 10.0,
    *,
    target: zenoh.QueryTarget | None = None,
    parameters: str | None = None,
    consolidation: zenoh.ConsolidationMode | None = None,
) -> PendingRequest:
    """Send a query and return at once; BLOCK so that large replies are never dropped."""
    selector = f"{key}?{parameters}" if parameters else key
    kwargs: dict[str, Any] = {"timeout": timeout, "congestion_control": zenoh.CongestionControl.BLOCK}
    if payload is not None:
        kwargs["payload"] = payload
    if attachment is not None:
        kwargs["attachment"] = attachment
    if target is not None:
        kwargs["target"] = target
    if consolidation is not None:
        kwargs["consolidation"] = consolidation
    handler = session.get(selector, **kwargs)
    return PendingRequest(handler, key, timeout)


def request(
    session: zenoh.Session,
    key: str,
    payload: bytes | None = None,
    attachment: bytes | None = None,
    timeout: float = 10.0,
    **kwargs: Any,
) -> list[Reply]:
    """session.get() and collect every reply, good ones and error ones (see Reply.ok)."""
    return request_async(session, key, payload, attachment, timeout, **kwargs).result()


class NotReady(WireError):
    """A query handler has nothing to answer with yet (e.g. no weights published so far)."""


class QueryServer:
    """A queryable drained by its own thread: `handle(payload, attachment)` -> (payload, attachment).

    A WireError from `handle` becomes an error reply with its message; any other exception is
    logged and becomes an error reply too. A `NotReady` from `handle` ("nothing to serve yet") is
    neither logged nor counted as an error: its reply starts with NOT_READY_PREFIX and it is
    counted in `not_ready`. The thread never dies on a bad query. A reply above zenoh's receive
    limit `max_message_bytes`, which zenoh would discard without a trace (the querier would only
    time out), is not sent: the querier gets an error reply saying so, and it is counted and
    logged (`OversizeGuard`, ``dropped_oversized``).
    """

    def __init__(
        self,
        session: zenoh.Session,
        key: str,
        handle: Callable[[bytes, bytes], tuple[bytes, bytes]],
        *,
        capacity: int = 16,
        name: str | None = None,
        log_interval: float = 5.0,
        max_message_bytes: int = ZENOH_MAX_MESSAGE_BYTES,
    ) -> None:
        self.key = key
        self.name = name or key
        self.handle = handle
        self.served = 0
        self.errors = 0
        self.not_ready = 0
        self.oversize = OversizeGuard(f"queryable {self.name}", max_message_bytes)
        self._log = RateLimitedLog(log, log_interval)
        self._queryable = session.declare_queryable(key, zenoh.handlers.FifoChannel(capacity), complete=True)
        self._thread = threading.Thread(target=self._serve, name=f"query:{self.name}", daemon=True)
        self._thread.start()

    def _serve(self) -> None:
        handler = self._queryable.handler
        while True:
            try:
                query = handler.recv()
            except zenoh.ZError:
                return
            except Exception as error:  # noqa: BLE001
                log.error("%s: receive failed: %s", self.name, error)
                return
            try:
                with query:
                    self._answer(query)
            except Exception as error:  # noqa: BLE001 - e.g. the querier went away
                self._log(logging.WARNING, "%s: could not answer a query: %s", self.name, error)

    def _answer(self, query: zenoh.Query) -> None:
        try:
            payload, attachment = self.handle(payload_bytes(query.payload), payload_bytes(query.attachment))
        except NotReady as error:
            self.not_ready += 1
            query.reply_err(f"{NOT_READY_PREFIX}{error}".encode("utf-8"))
            return
        except WireError as error:
            self.errors += 1
            self._log(logging.WARNING, "%s: bad query: %s", self.name, error)
            query.reply_err(str(error).encode("utf-8"))
            return
        except Exception as error:  # noqa: BLE001
            self.errors += 1
            log.exception("%s: query handler failed", self.name)
            query.reply_err(f"{type(error).__name__}: {error}".encode())
            return
        if not self.oversize.fits(self.key, payload, attachment):
            size = self.oversize.size(self.key, payload, attachment)
            query.reply_err(f"{self.name}: a reply of {size} bytes is above zenoh's receive limit of "
                            f"{self.oversize.limit} bytes: not sent".encode("utf-8"))
            return
        query.reply(self.key, payload, attachment=attachment)
        self.served += 1

    def stats(self) -> dict[str, int]:
        return {"served": self.served, "errors": self.errors, "not_ready": self.not_ready, **self.oversize.stats()}

    def close(self, timeout: float = 2.0) -> None:
        with contextlib.suppress(Exception):
            self._queryable.undeclare()
        if self._thread is not threading.current_thread():
            self._thread.join(timeout)

    def __enter__(self) -> QueryServer:
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()
