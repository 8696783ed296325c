"""`MetricsWatcher`: the latest metrics of every service of a run, kept from the metrics channel, with
liveliness and the weight versions the live weights servers confirm, summarised on demand.

What reads a run's metrics (`tandem metrics`, `tandem record`, the launcher's progress line, the
soak, load and oversize runs) watches through it. A received field that its service's record
does not declare, or one of the wrong type, is left out when the message is decoded, logged and
counted (``watcher.invalid_fields`` in the summary); the rest of the message is used.
"""

from __future__ import annotations

import collections
import logging
import threading
import time
from typing import Any

from common.transport.membership import MembershipWatcher
from common.transport.pubsub import QueueSubscriber
from common.transport.session import RateLimitedLog
from common.transport.weights_client import WeightsClient
from common.transport.keys import WEIGHT_KINDS
from common.transport.messages import Metrics
from services.metrics.summary import summarize

log = logging.getLogger("tandem.metrics")

RATE_WINDOW_S = 15.0  # counters are differenced over about this long


class MetricsWatcher:
    """Latest metrics per (service, id), an older message per service for rates, liveliness, versions.

    `listener(service, id, entry)`, when given, sees every accepted message (on the subscriber's
    thread). All zenoh objects are closed by `close()` (use it as a context manager).
    """

    def __init__(
        self,
        session: Any,
        keys: Any,
        *,
        rate_window: float = RATE_WINDOW_S,
        watch_alive: bool = True,
        listener: Any = None,
        pin_sources: bool = True,
    ) -> None:
        self.keys = keys
        self.rate_window = rate_window
        self.listener = listener  # listener(service, id, entry) on the subscriber's thread; keep it short
        self._lock = threading.Lock()
        self._latest: dict[tuple[str, str], dict[str, Any]] = {}
        self._history: dict[tuple[str, str], collections.deque] = {}
        self.messages = 0
        self.invalid_fields = 0  # received fields left out: undeclared in their service's record, or ill-typed
        self.last_invalid: str | None = None
        self._warn = RateLimitedLog(log, 10.0)
        self._closables: list[Any] = []
        self.subscriber = QueueSubscriber(session, keys.metrics_all, Metrics.decode, self._on_metrics,
                                          capacity=512, ring=True, name="metrics watcher")
        self._closables.append(self.subscriber)
        # Versions as each kind's gate accepted them (the live weights server's own session
        # confirmed them), never as a notice claims: a refused v1e9 notice used to be shown as
        # the run's version for good (issue 20). Pinned as the services are (transport.pin_sources).
        self.version_clients = {
            kind: WeightsClient(session, keys, kind, notices_only=True, pinned=pin_sources) for kind in WEIGHT_KINDS}
        self._closables.extend(self.version_clients.values())
        self.membership = MembershipWatcher(session, keys, debounce=1.0) if watch_alive else None
        if self.membership is not None:
            self._closables.append(self.membership)

    def _on_metrics(self, message: Any) -> None:
        entry = {"time": message.time, "fields": message.fields, "received": time.time()}
        member = (message.service, message.id)
        if message.problems:
            problem = f"{message.service}/{message.id}: " + "; ".join(message.problems)
            self._warn(logging.WARNING, "metrics fields left out (the rest is used): %s", problem)
        with self._lock:
            self.messages += 1
            if message.problems:
                self.invalid_fields += len(message.problems)
                self.last_invalid = problem
            self._latest[member] = entry
            history = self._history.setdefault(member, collections.deque())
            history.append(entry)
            while len(history) > 2 and entry["received"] - history[1]["received"] >= self.rate_window:
                history.popleft()
        if self.listener is not None:
            self.listener(message.service, message.id, entry)

    def snapshot(self) -> dict[str, Any]:
        with self._lock:
            latest = {k: dict(v) for k, v in self._latest.items()}
            previous = {k: dict(h[0]) for k, h in self._history.items() if len(h) > 1}
        alive = self.membership.members() if self.membership is not None else None
        return {"latest": latest, "previous": previous, "alive": alive, "versions": self.confirmed_versions()}

    def confirmed_versions(self) -> dict[str, int]:
        """Per weights kind, the version its live source's own session confirmed (kinds without one
        are left out): the only versions shown or recorded as accepted."""
        return {kind: client.version for kind, client in self.version_clients.items() if client.version is not None}

    def summary(self, now: float | None = None) -> dict[str, Any]:
        snap = self.snapshot()
        out = summarize(snap["latest"], previous=snap["previous"], alive=snap["alive"],
                        versions=snap["versions"], now=now)
        out["watcher"] = {"messages": self.messages, "rejected": self.subscriber.rejected,
                          "last_reject_reason": self.subscriber.last_reject_reason,
                          "invalid_fields": self.invalid_fields, "last_invalid": self.last_invalid}
        return out

    def latest_json(self) -> dict[str, Any]:
        """{"service/id": {"time", "received", "fields"}} for JSON output."""
        with self._lock:
            return {f"{s}/{i}": dict(v) for (s, i), v in sorted(self._latest.items())}

    def close(self) -> None:
        for thing in reversed(self._closables):
            try:
                thing.close()
            except Exception as error:  # noqa: BLE001 - keep closing the rest
                log.warning("closing %r: %s", thing, error)
        self._closables.clear()

    def __enter__(self) -> MetricsWatcher:
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()
