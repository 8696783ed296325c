"""The alternating schedule's phase protocol (paper Alg. 1), in one place for both learners.

In ``schedule.mode = "alternating"`` the two learner services take turns, as
`common.training.inprocess.InProcessTrainer._run_alternating` does in one process. They coordinate with
`Control` messages on ``keys.control(PHASE_CONTROL)`` (``tandem/<run>/control/phase``), whose
data is

    {"phase": "discriminator" | "explorer", "iteration": i, "discriminator_version": v, ...}

(more keys may follow, e.g. "explorer_version"; parsers ignore keys they do not know).

Meaning
-------
* ``("discriminator", i, v)``: iteration i's discriminator phase. The discriminator learner
  trains (fresh Adam, previous weights, ``discriminator.epochs_per_iteration`` epochs, keeping
  the best held-out epoch); the explorer learner does not train. v is the discriminator version
  current when the message was made.
* ``("explorer", i, v)``: iteration i's explorer phase. The discriminator learner has finished
  iteration i and published weights version v, which stay frozen until the next discriminator
  phase. The explorer learner trains ``schedule.explorer_steps_per_iteration`` env steps using
  only segments whose ``discriminator_version == v`` (as inprocess' ``required_discriminator``),
  and waits until actors run discriminator v (their segments say so) before that.

Order: messages are totally ordered by ``(iteration, 0 for discriminator / 1 for explorer)``
(`Phase.order`). Every receiver keeps the greatest its announcer confirmed ("latest wins", see
"Trust"); a message that orders at or below it is a re-publication, or a stale one, and is
ignored. Arrival order does not matter, so a lost message is healed by the next re-publication.

Who sends what
--------------
* Discriminator learner (``services.learner_discriminator``):
  1. on start, waits `LISTEN_ON_START` seconds to learn the current phase from the explorer
     learner (and reads its own last phase from ``<checkpoint_dir>/discriminator_schedule.json``)
     and continues from the greater;
     with neither, it starts at iteration 0;
  2. announces ``("discriminator", i, v)``, waits until the buffer holds
     ``schedule.initial_random_grids`` grids (``SampleReply.buffer_size``), runs iteration i,
     bumps and publishes its weights (version v'), then announces ``("explorer", i, v')``;
  3. waits for ``("discriminator", j)`` with ``j > i`` and runs iteration j.
* Explorer learner (``services.learner_explorer``): on ``("explorer", i, v)`` it trains its
  iteration against discriminator v, then announces ``("discriminator", i + 1, v)`` and idles
  until it sees ``("explorer", i + 1, v'')``. Its first weights are published only after the
  discriminator's first (as inprocess), so that until then actors random-walk and fill the
  buffer, as the paper's random initial buffer.
* Whoever announced a phase re-publishes it every `REPUBLISH_INTERVAL` seconds
  (`PhaseBroadcaster`), with a fresh time stamp, until it announces another, and serves it to
  queries meanwhile (see "Trust"); a learner that restarts picks the protocol up from what the
  other learner announces. Both learners re-publishing the same phase is harmless.

Trust
-----
Phase messages are pub/sub, and zenoh does not report who put one (``Sample.source_info`` is
empty for an ordinary put and settable by any publisher; see common.transport.versions): on an
open deployment anyone may publish any phase. So a phase heard on ``control/phase`` is only a
*hint*, and a phase counts only when the learner that announces that kind of phase says so
itself, identified by zenoh's own session id, exactly as weights and versions are:

* every `PhaseBroadcaster` also serves the phase it announces now from a queryable,
  ``control/phase/announcer/<kind>`` (`announced_phase_key`), `<kind>` being the announcing
  learner's weights kind: the discriminator learner's explorer phases (and its own discriminator
  phases) under ``discriminator``, the explorer learner's hand-overs under ``explorer``;
* a `PhaseWatcher` follows one announcer. A hint that could change what it follows wakes a
  query of that queryable, sent from the watcher's own thread (never zenoh's), and the watcher
  follows only a phase from a reply whose ``Reply.replier_id`` is the announcer's: the run's
  `pinned_source_id(run, kind)` (the learners open their sessions with it while
  ``transport.pin_sources`` is true, the default; a router refuses a second session with an id
  already connected), or, with the pin off, the session holding the live ``weights-<kind>``
  source token (the first one followed while its token lives, as `VersionGate` does). It also
  asks every `POLL_INTERVAL` seconds without a hint, so a lost or drowned hint costs that much.

Refusals, counted by reason in `PhaseWatcher.refused` (`REFUSALS`) and logged, rate limited:
``not_announcer``: a reply from any other session (a rogue queryable on the key);
``not_announced``: a hint that the announcer, asked after it was heard, does not announce (it
orders above what the announcer serves, or names another discriminator version at that order or
at the order of the phase followed): a forgery, whatever iteration and version it names, even
the genuine current discriminator version with another iteration (`judge_hint`); ``unanswered``: a
hint while no announcer's reply came (absent, or announcing nothing yet). A hint never becomes
the latest phase, so a refused one never blocks the genuine one after it, and the announcer's
reply is followed whatever hints came with it. A flood of forged hints costs at most one query
per `QUERY_PAUSE` seconds; hints come through a ring of the newest ones, so a flood never
back-pressures a genuine publisher. A rogue queryable that never replies holds a query open
until `QUERY_TIMEOUT`, which delays the announcer's reply by that much at most. A watcher given its own learner's broadcaster (`own`) takes
hints equal to what that learner announces as its own and asks nothing for them.

On top of identity, what a phase names is still checked. The explorer learner follows an
explorer phase only once its discriminator version is the one the live discriminator weights
source serves, as its discriminator `WeightsClient` confirmed it from a reply of that source's
session (`PhaseWatcher` with `confirmed`); it hands the named version to that client as a claim,
refused and counted as ``unconfirmed`` when the source serves less. An announced phase not yet
confirmed is held a few seconds and followed once it is (`recheck`). The discriminator learner,
the source of every genuine version, follows only the explorer learner's hand-overs, and only
those naming a version it published. With access control on, only the learners may put control
messages, serve their own announcer key and query the other's (common/topology.py).

Actors may keep acting during either phase (the buffer keeps their grids; the discriminator's
epoch size is fixed when its iteration starts) or pause during the discriminator phase; both are
consistent with the protocol. In async mode nobody sends phase messages.
"""

from __future__ import annotations

import contextlib
import logging
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from common.transport.codec import WireError
from common.transport.keys import Keys, check_weight_kind
from common.transport.messages import Control
from common.transport.versions import SOURCE_SERVICE, pinned_source_id

log = logging.getLogger("tandem.schedule")

PHASE_CONTROL = "phase"  # keys.control(PHASE_CONTROL)
DISCRIMINATOR = "discriminator"
EXPLORER = "explorer"
PHASES = (DISCRIMINATOR, EXPLORER)  # in the order they run within one iteration
MODES = ("async", "alternating")
REPUBLISH_INTERVAL = 1.0  # seconds between re-publications of the latest phase
# seconds a (re)starting learner waits to learn the current phase before acting: its watcher
# asks at once, and a hint comes every REPUBLISH_INTERVAL
LISTEN_ON_START = 2.5
# A watcher's queries of its announcer (see "Trust"): without a hint every POLL_INTERVAL seconds;
# after each, none for QUERY_PAUSE seconds (a flood of forged hints costs the announcer at most
# one reply per pause, a genuine phase at most one pause); each waits at most QUERY_TIMEOUT for
# the replies.
POLL_INTERVAL = 5 * REPUBLISH_INTERVAL
QUERY_PAUSE = REPUBLISH_INTERVAL / 4
QUERY_TIMEOUT = 2 * REPUBLISH_INTERVAL
# Why a watcher did not follow a phase it heard of (PhaseWatcher.refused); see "Trust".
REFUSALS = ("not_announcer", "not_announced", "unanswered")


def phase_key(keys: Keys) -> str:
    return keys.control(PHASE_CONTROL)


def announced_phase_key(keys: Keys, announcer: str) -> str:
    """The queryable where the `announcer` learner ("discriminator" or "explorer": its weights
    kind, which names its pinned session too) serves the phase it announces now: a key of its
    own under ``control/phase/``, which the phase messages' key does not match."""
    return f"{phase_key(keys)}/announcer/{check_weight_kind(announcer)}"


@dataclass(frozen=True)
class Phase:
    """One phase of the alternating schedule (see the module doc)."""

    phase: str
    iteration: int
    discriminator_version: int
    extra: dict[str, Any] = field(default_factory=dict, compare=False)

    def __post_init__(self) -> None:
        if self.phase not in PHASES:
            raise WireError(f"phase must be one of {PHASES}, got {self.phase!r}")
        for name in ("iteration", "discriminator_version"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 0:
                raise WireError(f"phase {name} must be a non-negative integer, got {value!r}")

    @property
    def order(self) -> tuple[int, int]:
        """The protocol's total order: (iteration, 0 discriminator / 1 explorer)."""
        return (self.iteration, PHASES.index(self.phase))

    def is_after(self, other: Phase | None) -> bool:
        return other is None or self.order > other.order

    def data(self) -> dict[str, Any]:
        return {**self.extra, "phase": self.phase, "iteration": self.iteration,
                "discriminator_version": self.discriminator_version}

    def to_control(self, sender: str = "", seq: int = 0) -> Control:
        return Control(what=PHASE_CONTROL, data=self.data(), sender=sender, seq=seq)

    def __str__(self) -> str:
        return f"{self.phase}#{self.iteration} (discriminator v{self.discriminator_version})"


def discriminator_phase(iteration: int, discriminator_version: int, **extra: Any) -> Phase:
    """The discriminator trains iteration `iteration`."""
    return Phase(DISCRIMINATOR, int(iteration), int(discriminator_version), dict(extra))


def explorer_phase(iteration: int, discriminator_version: int, **extra: Any) -> Phase:
    """The explorer trains iteration `iteration` against frozen discriminator `discriminator_version`."""
    return Phase(EXPLORER, int(iteration), int(discriminator_version), dict(extra))


def parse_phase(control: Control) -> Phase:
    """The Phase a Control message announces; WireError when it is not a valid phase message."""
    if not isinstance(control, Control):
        raise WireError(f"expected a Control message, got {type(control).__name__}")
    if control.what != PHASE_CONTROL:
        raise WireError(f"control message is about {control.what!r}, not {PHASE_CONTROL!r}")
    data = dict(control.data)
    for name in ("phase", "iteration", "discriminator_version"):
        if name not in data:
            raise WireError(f"phase message lacks {name!r}")
    phase, iteration, version = data.pop("phase"), data.pop("iteration"), data.pop("discriminator_version")
    if not isinstance(phase, str):
        raise WireError(f"phase must be a string, got {phase!r}")
    return Phase(phase, iteration, version, data)


def decode_phase(payload: Any, attachment: Any) -> Phase:
    """Decoder for a QueueSubscriber on phase_key(keys), and for an announcer's replies."""
    return parse_phase(Control.decode(payload, attachment))


def phase_from_dict(data: Any) -> Phase | None:
    """A Phase from `Phase.data()` as stored in a JSON file; None when it is not one."""
    if not isinstance(data, dict):
        return None
    try:
        rest = dict(data)
        return Phase(rest.pop("phase"), rest.pop("iteration"), rest.pop("discriminator_version"), rest)
    except (KeyError, WireError):
        return None


def same_phase(a: Phase | None, b: Phase | None) -> bool:
    """The same place in the protocol naming the same discriminator version (extras aside)."""
    return a is not None and b is not None and a.order == b.order and a.discriminator_version == b.discriminator_version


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


class PhaseBroadcaster:
    """Announces a phase now and again every `interval` seconds until another is announced, and
    serves the phase it announces now on ``announced_phase_key(keys, kind)``: `kind` is the
    announcing learner's weights kind, whose pinned session id its followers trust (see "Trust")."""

    def __init__(self, session: Any, keys: Keys, sender: str, *, kind: str,
                 interval: float = REPUBLISH_INTERVAL) -> None:
        # zenoh, imported by the sessions that announce or follow phases: the phase records and
        # MODES are read without it (the services' argument parsing, the in-process runner).
        from common.transport.pubsub import MessagePublisher
        from common.transport.query import QueryServer

        self.kind = check_weight_kind(kind)
        self.sender = sender
        self.interval = interval
        self.announced = 0
        self._publisher = MessagePublisher(session, phase_key(keys), sender)
        self._lock = threading.Lock()
        self._current: Phase | None = None
        # Declared before anything is announced: a follower that hears a hint finds it answering.
        self._server = QueryServer(session, announced_phase_key(keys, self.kind), self._answer,
                                   name=f"phase:{self.kind}")
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._loop, name="phase-broadcast", daemon=True)
        self._thread.start()

    @property
    def current(self) -> Phase | None:
        with self._lock:
            return self._current

    def announce(self, phase: Phase) -> None:
        with self._lock:
            self._current = phase  # served before it is heard: a hint's query finds it
        self.announced += 1
        self._send(phase)

    def _answer(self, payload: bytes, attachment: bytes) -> tuple[bytes, bytes]:
        from common.transport.query import NotReady

        phase = self.current
        if phase is None:
            raise NotReady("no phase announced yet")
        return phase.to_control(sender=self.sender).encode()

    def _send(self, phase: Phase) -> None:
        try:
            self._publisher.publish(phase.to_control())  # a fresh Control: a fresh time stamp
        except Exception as error:  # noqa: BLE001 - the next re-publication tries again
            log.warning("phase %s not sent: %s", phase, error)

    def _loop(self) -> None:
        while not self._stop.wait(self.interval):
            phase = self.current
            if phase is not None:
                self._send(phase)

    def stats(self) -> dict[str, Any]:
        return {"announced": self.announced, "served": self._server.stats()}

    def close(self) -> None:
        self._stop.set()
        self._thread.join(2.0)
        self._server.close()
        self._publisher.close()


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
