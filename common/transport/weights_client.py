"""The receiving side of weights: `WeightsClient` pulls them with `get()` in the background when
a newer version is announced, and once at start, from the live source that
`common.transport.weights_server.WeightsServer` names with its liveliness token (see
``../shared/notes/zenoh.md``).
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import zenoh

from common.transport.membership import MembershipWatcher
from common.transport.pubsub import QueueSubscriber
from common.transport.query import PendingRequest, RequestError, request_async
from common.transport.session import RateLimitedLog
from common.transport.versions import SOURCE_SERVICE, VersionGate, pinned_source_id
from common.transport.codec import DEFAULT_MAX_BYTES, WireError
from common.transport.keys import Keys
from common.transport.messages import Weights, WeightsNotice

log = logging.getLogger("tandem.transport")

CLAIMS_HELD = 64  # distinct claimed versions kept per origin between two fetches: a flood is bounded here


# --------------------------------------------------------------------------------------------
# Weights


@dataclass
class _Served:
    """What one verified reply held: the session that sent it (zid from zenoh) and its content."""

    source: str
    notice: WeightsNotice
    weights: Weights | None  # None when only the notice was asked for


class WeightsClient:
    """Follows the newest weights of one kind: reacts to notices, pulls the bytes by query.

    A background thread fetches when a notice announces another version than the one held, and
    retries every `poll_interval` while it has none; fetched weights are checked (schema, size,
    sha256, kind) before they replace the current ones. `latest()` returns (version, bytes) or
    None; `on_update(weights)` runs on the fetch thread after each new version. With
    `notices_only` the client asks ``weights/<kind>/version`` for the notice alone (no bytes):
    `version` is then the version its source confirmed, `latest()` stays None and `on_update`
    gets the WeightsNotice.

    Identity (issue 20): a version counts only when it comes in a reply from the session that
    holds the live ``alive/weights-<kind>/<zid>`` token, that session named by the replier id
    zenoh reports (``Reply.replier_id``), not by the ``sender`` a payload claims. Zenoh fills the
    replier id from the replying session's own zid; `Query.reply` has no argument to set it, and
    a router refuses a second session that opens with a zid already connected (probed on
    zenoh-python 1.10.2). Notices arrive by pub/sub, whose source zenoh does not report
    (``Sample.source_info`` is empty for an ordinary put and settable by any publisher), so a
    notice only wakes a fetch: it never sets a version. A notice that claims more than its
    source then serves is refused as ``unconfirmed``, and further fetches wait `poll_interval`
    (a flood of fake notices cannot make the client fetch without pause). `claim(version, origin)`
    does the same for a version another kind of message names (the alternating schedule's phase
    messages): a hint to fetch, refused as ``unconfirmed`` and counted per origin
    (`unconfirmed_by_origin`) when the source, asked afterwards, serves less.

    The gate (`common.transport.versions.VersionGate`) refuses replies from sessions without a
    token, from any session but the run's `pinned_source_id` for this kind when `pinned` (the
    services follow `transport.pin_sources`), and a second live source; a source that replaced a gone one, or a pinned
    one that went back (a restart from an older checkpoint), is followed even below the version
    held. The fetch asks every queryable (no consolidation) and takes the source's
    reply. `accept(weights)`, when given, runs before fetched weights replace the current ones:
    raising refuses them (for instance non-finite weights), which are counted in
    ``weights_refused`` while the previous weights stay.
    """

    def __init__(
        self,
        session: zenoh.Session,
        keys: Keys,
        kind: str,
        *,
        on_update: Callable[[Any], Any] | None = None,
        timeout: float = 10.0,
        poll_interval: float = 1.0,
        max_bytes: int = DEFAULT_MAX_BYTES,
        accept: Callable[[Weights], Any] | None = None,
        notices_only: bool = False,
        pinned: bool = False,
    ) -> None:
        self.kind = kind
        self.on_update = on_update
        self.accept = accept
        self.notices_only = notices_only
        self.gate = VersionGate(kind, pinned=pinned_source_id(keys.run, kind) if pinned else None)
        self.weights_refused = 0
        # (source zid, version) of the last weights `accept` refused: a refused version is not
        # fetched again (its notice is re-sent every second); the next newer one is.
        self._refused: tuple[str, int] | None = None
        self._source_service = SOURCE_SERVICE[kind]
        self.timeout = timeout
        self.poll_interval = poll_interval
        self.max_bytes = max_bytes
        self.fetches = 0
        self.fetch_failures = 0
        self.not_ready = 0  # fetches answered "nothing yet": expected while a deployment starts
        self.notices_heard = 0
        self.last_error: str | None = None
        self._session = session
        self._serve_key = keys.weights_version(kind) if notices_only else keys.weights_serve(kind)
        self._cond = threading.Condition()
        self._latest: _Served | None = None
        self._announced = -1  # the newest version a notice claimed (a claim, not a version followed)
        self._claims_lock = threading.Lock()
        # (origin, version) claimed since the last fetch began, by notices or `claim`
        self._claims: set[tuple[str, int]] = set()
        self._unconfirmed: dict[str, int] = {}  # per origin: claims the source did not serve
        self._wake = threading.Event()
        self._stop = threading.Event()
        self._log = RateLimitedLog(log, 5.0)
        # A source coming or going may change what to follow: fetch again.
        self._sources = MembershipWatcher(session, keys, SOURCE_SERVICE[kind],
                                          on_change=lambda joined, left: self._wake.set())
        self._notices = QueueSubscriber(
            session,
            keys.weights_notice(kind),
            WeightsNotice.decode,
            self._on_notice,
            capacity=8,
            ring=True,
            name=f"notice:{kind}",
        )
        self._thread = threading.Thread(target=self._fetch_loop, name=f"weights:{kind}", daemon=True)
        self._thread.start()

    @property
    def version(self) -> int | None:
        """The version held, as its live source served it (None before the first)."""
        with self._cond:
            return None if self._latest is None else self._latest.notice.version

    @property
    def source(self) -> str | None:
        """The zid of the session the held version came from."""
        with self._cond:
            return None if self._latest is None else self._latest.source

    def latest(self) -> tuple[int, bytes] | None:
        """(version, weight bytes) of the newest weights fetched, or None; never blocks."""
        with self._cond:
            if self._latest is None or self._latest.weights is None:
                return None
            return self._latest.notice.version, self._latest.weights.data

    def latest_weights(self) -> Weights | None:
        with self._cond:
            return None if self._latest is None else self._latest.weights

    def wait(self, min_version: int = 0, timeout: float | None = None) -> Weights | WeightsNotice | None:
        """Block until a version of at least `min_version` is held (or timeout); for startup and
        tests. Returns the Weights (the WeightsNotice with `notices_only`)."""
        deadline = None if timeout is None else time.monotonic() + timeout
        with self._cond:
            while self._latest is None or self._latest.notice.version < min_version:
                remaining = None if deadline is None else deadline - time.monotonic()
                if remaining is not None and remaining <= 0:
                    return None
                self._cond.wait(remaining)
            return self._latest.notice if self.notices_only else self._latest.weights

    def _live_sources(self) -> set[str]:
        return {id for _, id in self._sources.members(self._source_service)}

    def _on_notice(self, notice: WeightsNotice) -> None:
        # Only a hint: who sent it is unknown (see the class docstring), so it sets no version.
        if notice.kind != self.kind:
            return
        self.notices_heard += 1
        self._announced = max(self._announced, notice.version)
        self.claim(notice.version, "notice")

    def claim(self, version: int, origin: str) -> None:
        """A message of kind `origin` says the source serves `version`: only a hint, as a notice is.
        It wakes a fetch; the version counts once the source serves it (`version`, `on_update`),
        and a claim above what the source then serves is refused as ``unconfirmed`` and counted
        under `origin` (`unconfirmed_by_origin`). Safe to call from a subscriber's callback."""
        if version == self.version:
            return  # what is held: nothing to confirm
        with self._claims_lock:
            if sum(1 for held, _ in self._claims if held == origin) < CLAIMS_HELD:
                self._claims.add((origin, int(version)))
        self._wake.set()

    def _fetch_loop(self) -> None:
        while not self._stop.is_set():
            self._wake.clear()  # before fetching: a notice during the fetch wakes the next wait
            unconfirmed = self._fetch()
            if unconfirmed:
                self._stop.wait(self.poll_interval)  # fake notices: fetch at most once per poll_interval
            # Without weights, retry every poll_interval; with them, wait for a notice or a change
            # of sources (the server re-sends its notice every second, so a lost one costs about that).
            self._wake.wait(self.poll_interval if self.version is None else None)

    def _replies(self, pending: PendingRequest) -> tuple[list[_Served], list[tuple[str, str]], list[str]]:
        """The good replies, decoded, with the zid zenoh reports for each; the undecodable ones as
        (zid, problem); and the problems of replies without any zid."""
        served, undecodable, problems = [], [], []
        for reply in pending.result():
            if not reply.ok:
                continue
            if reply.replier is None:
                problems.append("a reply without the replier id zenoh reports (no identity)")
                continue
            try:
                if self.notices_only:
                    notice, weights = WeightsNotice.decode(reply.payload, reply.attachment), None
                else:
                    weights = Weights.decode(reply.payload, reply.attachment, self.max_bytes)
                    notice = weights.notice
                if notice.kind != self.kind:
                    raise WireError(f"asked for {self.kind} weights, got {notice.kind}")
            except WireError as error:
                undecodable.append((reply.replier, str(error)))
                continue
            served.append(_Served(reply.replier, notice, weights))
        return served, undecodable, problems

    def _fetch(self) -> bool:
        """Fetch once; True when notices claimed a version the source, asked since, did not serve."""
        if self._stop.is_set():
            return False
        self.fetches += 1
        with self._claims_lock:
            claims, self._claims = self._claims, set()
        try:
            # Every server's reply, unconsolidated (zenoh would keep one of several replies on the
            # same key, and a rogue queryable could win that choice): the source's is taken.
            pending = request_async(self._session, self._serve_key, timeout=self.timeout,
                                    target=zenoh.QueryTarget.ALL, consolidation=zenoh.ConsolidationMode.NONE)
            served, undecodable, problems = self._replies(pending)
            repliers = {s.source for s in served} | {zid for zid, _ in undecodable}
            if repliers and not repliers & self._live_sources():
                # Just started: the tokens' history may still be on its way.
                self._sources.wait_for(lambda members: any(m[1] in repliers for m in members), 1.0)
            live = self._live_sources()
            # Who answered is checked before what they said: a session without a token is
            # refused (and counted) whatever its reply holds.
            for zid, problem in undecodable:
                if zid in live:
                    problems.append(problem)
                else:
                    self.gate.refuse_not_live(zid, problem)
            for other in [s for s in served if s.source not in live or not self.gate.admits(s.source)]:
                self.gate.offer(other.source, other.notice.version, live)  # counted as not_live or not_pinned
            candidates = [s for s in served if s.source in live and self.gate.admits(s.source)]
            source = self.gate.source
            mine = [s for s in candidates if s.source == source] if source in live else candidates
            if not mine:
                pending.one()  # raises the RequestError of no good reply, not-ready included
                raise WireError("no reply from a live weights source: " + ("; ".join(problems[:3]) or
                                f"{len(repliers)} from sessions without a {self._source_service} token"))
            chosen = max(mine, key=lambda s: s.notice.version)
            for other in candidates:
                if other.source != chosen.source:
                    self.gate.offer(other.source, other.notice.version, live)  # counted as second_source
        except (RequestError, WireError, zenoh.ZError) as error:
            if getattr(error, "not_ready", False):
                self.not_ready += 1
            else:
                self.fetch_failures += 1
            self.last_error = str(error)
            if not self._stop.is_set():
                self._log(logging.INFO, "%s weights not fetched: %s", self.kind, error)
            return False
        unconfirmed = sorted((version, origin) for origin, version in claims if version > chosen.notice.version)
        for claimed, origin in unconfirmed:
            self.gate.refuse_unconfirmed(claimed, chosen.notice.version, chosen.source, origin)
            with self._claims_lock:
                self._unconfirmed[origin] = self._unconfirmed.get(origin, 0) + 1
        self._take(chosen)
        return bool(unconfirmed)

    def _take(self, served: _Served) -> None:
        version = served.notice.version
        changes = self.gate.source_changes
        if not self.gate.offer(served.source, version, self._live_sources()):
            return
        adopted = self.gate.source_changes != changes  # a new source, or a pinned one that went back
        with self._cond:
            latest = self._latest
        if latest is not None and latest.source == served.source and (
                version == latest.notice.version or (version < latest.notice.version and not adopted)):
            return
        if self._refused == (served.source, version):
            return
        if self.accept is not None and served.weights is not None:
            try:
                self.accept(served.weights)
            except Exception as error:  # noqa: BLE001 - refused: the previous weights stay
                self._refused = (served.source, version)
                self.weights_refused += 1
                self.last_error = f"v{version} refused: {error}"[:500]
                self._log(logging.ERROR, "%s weights v%d from session %s refused, keeping v%s: %s", self.kind,
                          version, served.source, None if latest is None else latest.notice.version, error)
                return
        with self._cond:
            self._latest = served
            self._cond.notify_all()
        if self.on_update is not None:
            try:
                self.on_update(served.notice if self.notices_only else served.weights)
            except Exception:  # noqa: BLE001
                log.exception("%s weights: on_update failed", self.kind)

    def unconfirmed_by_origin(self) -> dict[str, int]:
        """Claims the source, asked after them, did not serve, per origin ("notice", "phase", ...)."""
        with self._claims_lock:
            return dict(self._unconfirmed)

    def stats(self) -> dict[str, Any]:
        return {
            "version": self.version,
            "source": self.source,
            "announced": self._announced,
            "notices_heard": self.notices_heard,
            "fetches": self.fetches,
            "fetch_failures": self.fetch_failures,
            "not_ready": self.not_ready,
            "notices_rejected": self._notices.rejected,
            "weights_refused": self.weights_refused,
            "unconfirmed_claims": self.unconfirmed_by_origin(),
            "gate": self.gate.stats(),
        }

    def close(self) -> None:
        self._stop.set()
        self._wake.set()
        self._notices.close()
        self._sources.close()
        self._thread.join(2.0)  # a fetch in flight ends with the session; the thread is a daemon

    def __enter__(self) -> WeightsClient:
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()
