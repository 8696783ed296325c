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
* a `PhaseWatcher` (common.transport.phase_watcher) follows one announcer. A hint that could
  change what it follows wakes a query of that queryable, sent from the watcher's own thread
  (never zenoh's), and the watcher follows only a phase from a reply whose ``Reply.replier_id``
  is the announcer's: the run's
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
until `QUERY_TIMEOUT`, which delays the announcer's reply by that much at most. A watcher given
its own learner's broadcaster (`own`) takes hints equal to what that learner announces as its
own and asks nothing for them.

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

import logging
import threading
from dataclasses import dataclass, field
from typing import Any

from common.transport.codec import WireError
from common.transport.keys import Keys, check_weight_kind
from common.transport.messages import Control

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
