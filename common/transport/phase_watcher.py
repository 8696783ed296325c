"""Following the alternating schedule's phases by who announces them (common.transport.schedule,
"Trust"): `PhaseWatcher` takes a phase heard on ``control/phase`` as a hint only, asks the
announcing learner's queryable (``announced_phase_key``) from its own thread, and follows only a
reply from that learner's own zenoh session (`AnnouncerIdentity`: its pinned session id, or with
``transport.pin_sources`` off the session holding its live weights source token). `judge_hint`
says why a hint is refused (`REFUSALS`). The protocol, the phase records and `PhaseBroadcaster`,
the announcing side, are in common.transport.schedule.
"""

from __future__ import annotations

import contextlib
import logging
import threading
import time
from collections.abc import Callable
from typing import Any

from common.transport.codec import WireError
from common.transport.keys import Keys, check_weight_kind
from common.transport.schedule import (PHASES, REPUBLISH_INTERVAL, Phase, PhaseBroadcaster, announced_phase_key,
                                       decode_phase, phase_key, same_phase)
from common.transport.versions import SOURCE_SERVICE, pinned_source_id

log = logging.getLogger("tandem.schedule")

# A watcher's queries of its announcer (see "Trust"): without a hint every POLL_INTERVAL seconds;
# after each, none for QUERY_PAUSE seconds (a flood of forged hints costs the announcer at most
# one reply per pause, a genuine phase at most one pause); each waits at most QUERY_TIMEOUT for
# the replies.
POLL_INTERVAL = 5 * REPUBLISH_INTERVAL
QUERY_PAUSE = REPUBLISH_INTERVAL / 4
QUERY_TIMEOUT = 2 * REPUBLISH_INTERVAL
# Why a watcher did not follow a phase it heard of (PhaseWatcher.refused); see "Trust".
REFUSALS = ("not_announcer", "not_announced", "unanswered")


def judge_hint(hint: Phase, announced: Phase | None, followed: Phase | None = None) -> str | None:
    """Why a phase heard on pub/sub is refused once the announcer answered `announced` (None: no
    reply of the announcer's came), `followed` being the latest phase followed from it; None
    when it is not refused: it is what the announcer announces, or an older phase (a late
    genuine message, or a harmless one: it can change nothing). A hint that orders above the
    announcer's phase, or names another discriminator version at its order or at the order of
    the phase followed, is not announced by it: whatever iteration and version it names, it is
    forged."""
    if announced is None:
        return "unanswered"
    if same_phase(hint, announced):
        return None
    if hint.is_after(announced) or hint.order == announced.order:
        return "not_announced"
    if followed is not None and hint.order == followed.order and not same_phase(hint, followed):
        return "not_announced"
    return None


class AnnouncerIdentity:
    """Which zenoh session is the `kind` learner, whose phase announcements a watcher follows.

    Pinned (``transport.pin_sources``, the default): the session with the run's
    `pinned_source_id(run, kind)`, the id that learner opens its session with. Unpinned: the
    session holding the live ``alive/weights-<kind>/<zid>`` source token, the first such one
    while its token lives (a second live one is refused, as `VersionGate` does), then whichever
    holds it after. `refusal(replier)` is None for the announcer, else why not."""

    TOKEN_WAIT = 1.0  # seconds a reply of an unknown session waits for the tokens' history (at start)

    def __init__(self, session: Any, keys: Keys, kind: str, *, pinned: bool = True) -> None:
        self.kind = check_weight_kind(kind)
        self.pinned = pinned_source_id(keys.run, kind) if pinned else None
        self._service = SOURCE_SERVICE[kind]
        self._sources = None
        self._followed: str | None = None
        if self.pinned is None:
            from common.transport.membership import MembershipWatcher  # zenoh: see PhaseBroadcaster

            self._sources = MembershipWatcher(session, keys, self._service)

    def _live(self) -> set[str]:
        return {zid for _, zid in self._sources.members(self._service)}

    def refusal(self, replier: str | None) -> str | None:
        if replier is None:
            return "a reply without the replier id zenoh reports (no identity)"
        if self.pinned is not None:
            return None if replier == self.pinned else f"the run's {self.kind} learner is session {self.pinned!r}"
        if replier not in self._live():
            self._sources.wait_for(lambda members: (self._service, replier) in members, self.TOKEN_WAIT)
        live = self._live()
        if replier not in live:
            return f"session {replier!r} holds no {self._service} token"
        if self._followed is not None and self._followed != replier and self._followed in live:
            return f"session {self._followed!r}, which holds a {self._service} token too, is the one followed"
        self._followed = replier
        return None

    def close(self) -> None:
        if self._sources is not None:
            self._sources.close()


class PhaseWatcher:
    """The latest phase the `announcer` learner announces, by the protocol's order (latest wins).

    Phases heard on phase_key(keys) are hints only (see the module doc, "Trust"): a hint that
    could change what the watcher follows (one that orders above the latest, or names another
    discriminator version at its order) wakes a query of ``announced_phase_key(keys, announcer)``
    on the watcher's own thread, and only a reply from the announcer's session
    (`AnnouncerIdentity`, `pinned` as ``transport.pin_sources``) is followed; hints are then
    judged against it (`judge_hint`) and refusals counted in `refused` by reason (`REFUSALS`).
    `own`, a broadcaster of the watcher's own learner: hints equal to what it announces now are
    that learner's own and need no query.

    `on_change(phase)` runs on the watcher's thread for each phase that orders above the
    previous latest; keep it short.

    A watcher given `confirmed(phase)` follows only the announced phases for which it returns
    True (the explorer learner's: the discriminator version named is the one the live
    discriminator source serves). A phase that orders above the latest but is not confirmed yet
    is held, at most `HELD_PHASES` of them for `HOLD_SECONDS` each, and taken by `recheck()`
    (call it when what `confirmed` reads changes) once it is; an unconfirmed phase never blocks
    a later genuine one, since it is never the latest. `on_unconfirmed(phase)` runs (on the
    watcher's thread) for each announced phase not followed for want of confirmation: a held
    one, or one of the latest's order naming another discriminator version.
    `only`, when given, is the one kind of phase ("explorer" or "discriminator") to follow;
    hints and announcements of the other kind are ignored.
    """

    HELD_PHASES = 16
    HOLD_SECONDS = 10 * REPUBLISH_INTERVAL  # a genuine announcement is re-sent every second meanwhile
    HINTS_HELD = 16  # distinct hints kept between two queries: a flood is bounded here

    def __init__(self, session: Any, keys: Keys, *, announcer: str, pinned: bool = True,
                 on_change: Callable[[Phase], Any] | None = None,
                 confirmed: Callable[[Phase], bool] | None = None,
                 on_unconfirmed: Callable[[Phase], Any] | None = None, only: str | None = None,
                 own: PhaseBroadcaster | None = None, poll_interval: float = POLL_INTERVAL,
                 query_timeout: float = QUERY_TIMEOUT, query_pause: float = QUERY_PAUSE,
                 log_interval: float = 10.0) -> None:
        from common.transport.pubsub import QueueSubscriber  # zenoh: see PhaseBroadcaster
        from common.transport.session import RateLimitedLog

        if only is not None and only not in PHASES:
            raise ValueError(f"only must be one of {PHASES} or None, got {only!r}")
        self.announcer = check_weight_kind(announcer)
        self.on_change = on_change
        self.confirmed = confirmed
        self.on_unconfirmed = on_unconfirmed
        self.only = only
        self.own = own
        self.poll_interval = poll_interval
        self.query_timeout = query_timeout
        self.query_pause = query_pause
        self.heard = 0  # phase messages heard on pub/sub (hints)
        self.queries = 0
        self.refused = {reason: 0 for reason in REFUSALS}
        self.last_refused: str | None = None
        self._logs = {reason: RateLimitedLog(log, log_interval) for reason in REFUSALS}
        self._session = session
        self._key = announced_phase_key(keys, self.announcer)
        self.identity = AnnouncerIdentity(session, keys, self.announcer, pinned=pinned)
        self._cond = threading.Condition()
        self._latest: Phase | None = None
        # (order, discriminator version) -> (phase, when held): announced phases not confirmed
        # yet that order above the latest, oldest first
        self._held: dict[tuple[tuple[int, int], int], tuple[Phase, float]] = {}
        # (order, discriminator version) -> hint heard since the last query began, oldest first
        self._hints: dict[tuple[tuple[int, int], int], Phase] = {}
        self._wake = threading.Event()
        self._wake.set()  # ask at once: a (re)starting learner learns where the run is
        self._stop = threading.Event()
        # A ring of the newest hints: a flood of forgeries never back-pressures a genuine publisher.
        self._subscriber = QueueSubscriber(session, phase_key(keys), decode_phase, self._on_hint,
                                           capacity=64, ring=True, name="phase")
        self._thread = threading.Thread(target=self._ask_loop, name=f"phase-ask:{self.announcer}", daemon=True)
        self._thread.start()

    # -- hints (pub/sub, the subscriber's thread) ------------------------------------------------
    def _on_hint(self, phase: Phase) -> None:
        with self._cond:
            self.heard += 1
            if self.only is not None and phase.phase != self.only:
                return
            if self.own is not None and same_phase(phase, self.own.current):
                return  # this learner's own announcement
            latest = self._latest
            if latest is not None and not phase.is_after(latest) and not (
                    phase.order == latest.order and phase.discriminator_version != latest.discriminator_version):
                return  # a re-publication of the latest, or an older phase: it could change nothing
            key = (phase.order, phase.discriminator_version)
            self._hints.pop(key, None)
            self._hints[key] = phase
            while len(self._hints) > self.HINTS_HELD:
                del self._hints[next(iter(self._hints))]
        self._wake.set()

    # -- the announcer's word (queries, the watcher's thread) ------------------------------------
    def _ask_loop(self) -> None:
        while not self._stop.is_set():
            self._wake.wait(self.poll_interval)
            if self._stop.is_set():
                return
            self._wake.clear()  # before asking: a hint heard meanwhile wakes the next query
            with self._cond:
                hints, self._hints = list(self._hints.values()), {}
            try:
                announced = self._ask()
            except Exception as error:  # noqa: BLE001 - e.g. the session closing; the next wake asks again
                if self._stop.is_set():
                    return
                log.warning("phase announcer %s not asked: %s", self.announcer, error)
                announced = None
            if announced is not None:
                self._consider(announced)
            followed = self.latest()
            for hint in hints:
                reason = judge_hint(hint, announced, followed)
                if reason is not None:
                    self._refuse(reason, f"phase {hint} heard: the {self.announcer} learner announces "
                                         f"{'nothing (no reply)' if announced is None else announced}")
            self._stop.wait(self.query_pause)  # hints heard meanwhile wait for the next query

    def _ask(self) -> Phase | None:
        """The phase the announcer's session serves now; None when it sent none. Replies of any
        other session are refused (``not_announcer``) whatever they hold."""
        import zenoh

        from common.transport.query import request

        self.queries += 1
        # Every queryable's reply, unconsolidated (zenoh would keep one of several replies on the
        # same key, and a rogue queryable could win that choice): the announcer's is taken.
        replies = request(self._session, self._key, timeout=self.query_timeout, target=zenoh.QueryTarget.ALL,
                          consolidation=zenoh.ConsolidationMode.NONE)
        announced = None
        for reply in replies:
            if not reply.ok:
                continue  # an error reply (nothing announced yet, a timeout) holds no phase
            why = self.identity.refusal(reply.replier)
            if why is not None:
                self._refuse("not_announcer", f"a reply from {reply.replier!r}: {why}")
                continue
            try:
                phase = decode_phase(reply.payload, reply.attachment)
            except WireError as error:
                log.warning("the %s learner's phase reply cannot be read: %s", self.announcer, error)
                continue
            if phase.is_after(announced):
                announced = phase
        return announced

    def _refuse(self, reason: str, why: str) -> None:
        with self._cond:
            self.refused[reason] += 1
            self.last_refused = f"{reason}: {why}"[:300]
        # Quieter for a hint while the announcer is away (a learner still starting, or restarting).
        level = logging.INFO if reason == "unanswered" else logging.WARNING
        self._logs[reason](level, "phase not followed (%s): %s", reason, why)

    def _consider(self, phase: Phase) -> None:
        """The announcer's own phase: follow it by the protocol's order (and `confirmed`)."""
        taken = unconfirmed = False
        with self._cond:
            if self.only is not None and phase.phase != self.only:
                return
            latest = self._latest
            if not phase.is_after(latest):
                # What is followed already, or older; one of the latest's order naming another
                # discriminator version, under confirmation, is a conflicting claim to report.
                unconfirmed = (self.confirmed is not None and latest is not None and phase.order == latest.order
                               and phase.discriminator_version != latest.discriminator_version)
            elif self.confirmed is None or self.confirmed(phase):
                self._take(phase)
                taken = True
            else:
                self._hold(phase)
                unconfirmed = True
        if taken and self.on_change is not None:
            self.on_change(phase)
        if unconfirmed and self.on_unconfirmed is not None:
            self.on_unconfirmed(phase)

    def _take(self, phase: Phase) -> None:  # with self._cond held
        self._latest = phase
        for key in [key for key, (held, _) in self._held.items() if not held.is_after(phase)]:
            del self._held[key]
        self._cond.notify_all()

    def _hold(self, phase: Phase) -> None:  # with self._cond held
        key = (phase.order, phase.discriminator_version)
        self._held.pop(key, None)
        self._held[key] = (phase, time.monotonic())
        while len(self._held) > self.HELD_PHASES:
            del self._held[next(iter(self._held))]

    def recheck(self) -> Phase | None:
        """Follow the latest held phase that is confirmed now, if any (returned); drop held phases
        older than `HOLD_SECONDS`."""
        if self.confirmed is None:
            return None
        with self._cond:
            expired = time.monotonic() - self.HOLD_SECONDS
            for key in [key for key, (_, since) in self._held.items() if since < expired]:
                del self._held[key]
            ready = [phase for phase, _ in self._held.values() if self.confirmed(phase)]
            if not ready:
                return None
            phase = max(ready, key=lambda p: p.order)
            self._take(phase)
        if self.on_change is not None:
            self.on_change(phase)
        return phase

    def latest(self) -> Phase | None:
        with self._cond:
            return self._latest

    def wait_for(self, predicate: Callable[[Phase], bool], timeout: float | None = None,
                 stop: threading.Event | None = None) -> Phase | None:
        """The latest phase once predicate(latest) holds; None on timeout or when `stop` is set."""
        deadline = None if timeout is None else time.monotonic() + timeout
        with self._cond:
            while self._latest is None or not predicate(self._latest):
                if stop is not None and stop.is_set():
                    return None
                remaining = 0.1 if deadline is None else min(0.1, deadline - time.monotonic())
                if remaining <= 0:
                    return None
                self._cond.wait(remaining)
            return self._latest

    def refused_by_reason(self) -> dict[str, int]:
        with self._cond:
            return dict(self.refused)

    def stats(self) -> dict[str, Any]:
        latest = self.latest()
        with self._cond:
            refused, last_refused = dict(self.refused), self.last_refused
        return {"announcer": self.announcer, "heard": self.heard, "undecodable": self._subscriber.rejected,
                "queries": self.queries, "refused": refused, "last_refused": last_refused,
                "latest": None if latest is None else latest.data()}

    def close(self) -> None:
        self._stop.set()
        self._wake.set()
        with contextlib.suppress(Exception):
            self._subscriber.close()
        self._thread.join(2.0)  # a query in flight ends by its timeout; the thread is a daemon
        self.identity.close()
