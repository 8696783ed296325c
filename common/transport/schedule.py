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
(`Phase.order`). Every receiver keeps the greatest it has seen ("latest wins"); a message that
orders at or below it is a re-publication, or a stale one, and is ignored. Arrival order does not
matter, so a lost message is healed by the next re-publication.

Who sends what
--------------
* Discriminator learner (``services.learner_discriminator``):
  1. on start, listens `LISTEN_ON_START` seconds for the current phase (and reads its own last
     phase from ``<checkpoint_dir>/discriminator_schedule.json``) and continues from the greater;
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
  (`PhaseBroadcaster`), with a fresh time stamp, until it announces another; a learner that
  restarts picks the protocol up from the latest message it hears. Both learners re-publishing
  the same phase is harmless.

Trust
-----
Phase messages are pub/sub, and zenoh does not report who put one (see
common.transport.versions): on an open deployment anyone may announce any phase. A discriminator
version named in a phase is therefore only a hint. The explorer learner follows an explorer phase
only once its discriminator version is the one the live discriminator weights source serves, as
its discriminator `WeightsClient` confirmed it from a reply of the session holding the source
token (`PhaseWatcher` with `confirmed`); it hands the named version to that client as a claim,
which is refused and counted as ``unconfirmed`` when the source serves less. An unconfirmed
phase is held a few seconds, never followed, and never blocks the genuine next one. The
discriminator learner, the source of every genuine version, follows only the explorer's
hand-overs (explorer phases are its own announcements), and only those naming a version it
published. The iteration numbers are not bound to anything: only access control (learner
identities alone may publish control messages) keeps a rogue session from announcing another
iteration with a genuine version.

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
from common.transport.keys import Keys
from common.transport.messages import Control

log = logging.getLogger("tandem.schedule")

PHASE_CONTROL = "phase"  # keys.control(PHASE_CONTROL)
DISCRIMINATOR = "discriminator"
EXPLORER = "explorer"
PHASES = (DISCRIMINATOR, EXPLORER)  # in the order they run within one iteration
MODES = ("async", "alternating")
REPUBLISH_INTERVAL = 1.0  # seconds between re-publications of the latest phase
LISTEN_ON_START = 2.5  # seconds a (re)starting learner listens before acting; > REPUBLISH_INTERVAL


def phase_key(keys: Keys) -> str:
    return keys.control(PHASE_CONTROL)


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
    """Decoder for a QueueSubscriber on phase_key(keys)."""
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


class PhaseBroadcaster:
    """Announces a phase now and again every `interval` seconds until another is announced."""

    def __init__(self, session: Any, keys: Keys, sender: str, *, interval: float = REPUBLISH_INTERVAL) -> None:
        # zenoh, imported by the sessions that announce or follow phases: the phase records and
        # MODES are read without it (the services' argument parsing, the in-process runner).
        from common.transport.pubsub import MessagePublisher

        self.interval = interval
        self.announced = 0
        self._publisher = MessagePublisher(session, phase_key(keys), sender)
        self._lock = threading.Lock()
        self._current: Phase | None = None
        self._stop = threading.Event()
        self._wake = threading.Event()
        self._thread = threading.Thread(target=self._loop, name="phase-broadcast", daemon=True)
        self._thread.start()

    @property
    def current(self) -> Phase | None:
        with self._lock:
            return self._current

    def announce(self, phase: Phase) -> None:
        with self._lock:
            self._current = phase
        self.announced += 1
        self._send(phase)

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

    def close(self) -> None:
        self._stop.set()
        self._thread.join(2.0)
        self._publisher.close()


class PhaseWatcher:
    """The latest phase heard on phase_key(keys), by the protocol's order (latest wins).

    `on_change(phase)` runs on the subscriber's thread for each phase that orders above the
    previous latest; keep it short.

    Phase messages are pub/sub, whose sender zenoh does not report (see common.transport.versions),
    so anyone who can publish on the key can announce any phase. A watcher given
    `confirmed(phase)` follows only phases for which it returns True (the explorer learner's: the
    discriminator version named is the one the live discriminator source serves). A phase that
    orders above the latest but is not confirmed yet is held, at most `HELD_PHASES` of them for
    `HOLD_SECONDS` each, and taken by `recheck()` (call it when what `confirmed` reads changes)
    once it is; an unconfirmed phase never blocks a later genuine one, since it is never the
    latest. `on_unconfirmed(phase)` runs (on the subscriber's thread) for each announcement not
    followed for want of confirmation: a held one, or one of the latest's order naming another
    discriminator version; re-publications of the latest and older phases are not reported.
    `only`, when given, is the one kind of phase ("explorer" or "discriminator") to follow;
    announcements of the other kind are heard and ignored.
    """

    HELD_PHASES = 16
    HOLD_SECONDS = 10 * REPUBLISH_INTERVAL  # a genuine announcement is re-sent every second meanwhile

    def __init__(self, session: Any, keys: Keys, *, on_change: Callable[[Phase], Any] | None = None,
                 confirmed: Callable[[Phase], bool] | None = None,
                 on_unconfirmed: Callable[[Phase], Any] | None = None, only: str | None = None) -> None:
        from common.transport.pubsub import QueueSubscriber  # zenoh: see PhaseBroadcaster

        if only is not None and only not in PHASES:
            raise ValueError(f"only must be one of {PHASES} or None, got {only!r}")
        self.on_change = on_change
        self.confirmed = confirmed
        self.on_unconfirmed = on_unconfirmed
        self.only = only
        self.heard = 0
        self._cond = threading.Condition()
        self._latest: Phase | None = None
        # (order, discriminator version) -> (phase, when held): unconfirmed announcements that
        # order above the latest, oldest first
        self._held: dict[tuple[tuple[int, int], int], tuple[Phase, float]] = {}
        self._subscriber = QueueSubscriber(session, phase_key(keys), decode_phase, self._on_phase,
                                           capacity=64, name="phase")

    def _on_phase(self, phase: Phase) -> None:
        taken = unconfirmed = False
        with self._cond:
            self.heard += 1
            if self.only is not None and phase.phase != self.only:
                return
            latest = self._latest
            if not phase.is_after(latest):
                # A re-publication or a stale message; under confirmation, one of the latest's
                # order naming another discriminator version is a conflicting claim to report.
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

    def stats(self) -> dict[str, Any]:
        latest = self.latest()
        return {"heard": self.heard, "rejected": self._subscriber.rejected,
                "latest": None if latest is None else latest.data()}

    def close(self) -> None:
        with contextlib.suppress(Exception):
            self._subscriber.close()
