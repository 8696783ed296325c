"""Which weight versions to follow, so that a fake version notice cannot hijack training.

Issue 10 found that receivers followed the largest version number they had ever heard, from
anyone. Issue 20 found that the fix, one live *source* per kind, still believed the sender id a
message claimed: a notice stamped with the learner's id (``0``, visible to anyone) froze the
explorer, and a fake weights server stamping that id had its all-zero weights put in use.

A source is now a zenoh *session*, named by the ZenohId zenoh itself reports, never by a field in
a payload:

- every `WeightsServer` holds a liveliness token ``alive/weights-<kind>/<zid>`` (`SOURCE_SERVICE`),
  `<zid>` being its own session's ``session.info.zid()``;
- a version is offered to a gate only from a *reply* to a weights query, with the replier's id
  that zenoh reports (``Reply.replier_id``). Zenoh fills it from the replying session; no API
  call sets it, and a router refuses a second session that opens with a zid already connected
  (checked with zenoh-python 1.10.2, see common.transport.weights_client.WeightsClient);
- notices (pub/sub) carry no such id (``Sample.source_info`` is empty for an ordinary put, and a
  publisher may set it to any id it has seen), so a notice is only a hint to fetch: a version a
  notice claims counts once its source's reply confirms it. A claim above what the source then
  serves is refused as ``unconfirmed``. The alternating schedule's phase messages, pub/sub too,
  name a discriminator version in the same way: the explorer learner hands it to its
  discriminator `WeightsClient` as a claim (`WeightsClient.claim`) and trains against it only
  once the source serves it.

A gate, fed (zid, version) from verified replies:

- refuses versions from a session that holds no such token (``not_live``), and, when pinned,
  from any session but the pinned one (``not_pinned``, below);
- follows the first live source it hears, and keeps following it while its token lives; a
  second live source is refused (``second_source``) and logged, since two learners of one kind
  in one run is a fault an operator must see;
- accepts any version from a *new* source once the old one's token is gone (a learner that
  restarted, hence another session, possibly from an older checkpoint): a number heard before
  from someone else never blocks a genuine one;
- refuses from its source a version more than `max_ahead` beyond the last one it accepted from
  it (``far_ahead``), and versions below that one (``older``, not logged: a late duplicate),
  except from a pinned source: a learner that restarted from an older checkpoint keeps its
  pinned id, and its lower versions are followed (a `source_changes`, logged).

On an open deployment (no access control) anyone may declare a source token. So a run's learners
also open their sessions with a *pinned* id (`pinned_source_id`: derived from the run name and
the weights kind, so a remote actor knows it with no coordination), and the services' gates
refuse every other session (``not_pinned``), token or not. A router refuses a session whose id is
already connected, so while the learner is connected no one else can be it. What is left on an
open deployment: a rogue that takes the pinned id while the learner is not connected (before it
starts, or while it restarts). The learner then cannot connect, and says so on every retry; the
rogue's weights are followed until an operator stops it. With zenoh's access control on (see
deploy/README.md) only learner identities may declare source tokens or serve weights.
`transport.pin_sources = false` turns the pin off (then the first live source is followed).
Refusals are counted by reason (`stats`) and logged, rate limited.
"""

from __future__ import annotations

import hashlib
import logging
import threading
import time
from typing import Any

log = logging.getLogger("tandem.versions")

SOURCE_SERVICE = {"explorer": "weights-explorer", "discriminator": "weights-discriminator"}
MAX_AHEAD = 1_000_000  # a learner publishes one version per update: never this many at once
REASONS = ("not_live", "not_pinned", "second_source", "far_ahead", "older", "unconfirmed")


def pinned_source_id(run: str, kind: str) -> str:
    """The zenoh session id of run `run`'s `kind` learner: a 128-bit number from the run name and
    the kind, in zenoh's form for a configured id (lowercase hex, no leading zeros). Every host
    computes the same one, and two runs or two kinds never share one."""
    digest = hashlib.sha256(f"tandem/{run}/{SOURCE_SERVICE[kind]}".encode()).digest()
    return format(int.from_bytes(digest[:16], "big") or 1, "x")


def weights_source_pin(transport_config: Any, kind: str) -> str | None:
    """The session id a service's gate for `kind` weights follows, from a TransportConfig (its
    `run` and `pin_sources`); None when the pin is off."""
    if not getattr(transport_config, "pin_sources", True):
        return None
    return pinned_source_id(transport_config.run, kind)


class VersionGate:
    """The version to follow for one weights kind; thread-safe. See the module docstring."""

    def __init__(self, kind: str, *, max_ahead: int = MAX_AHEAD, log_interval: float = 10.0,
                 pinned: str | None = None) -> None:
        self.kind = kind
        self.pinned = pinned  # the only session followed (`pinned_source_id`); None: any live source
        self.max_ahead = int(max_ahead)
        self.source: str | None = None
        self.version: int | None = None  # the last version accepted from the source
        self.source_changes = 0
        self.refused = {reason: 0 for reason in REASONS}
        self.last_refused: str | None = None
        self._lock = threading.Lock()
        self._log_interval = log_interval
        self._last_log: dict[str, float] = {}

    def offer(self, sender: str, version: int, live: set[str]) -> bool:
        """Whether to follow `version` served by the session `sender` (its zid, as zenoh reports
        it for a reply), given the zids that hold a live source token."""
        with self._lock:
            if sender not in live:
                return self._refuse("not_live", sender, version, f"{sender!r} holds no {SOURCE_SERVICE[self.kind]} token")
            if self.pinned is not None and sender != self.pinned:
                return self._refuse("not_pinned", sender, version,
                                    f"the run's {self.kind} learner is session {self.pinned!r}, not {sender!r}")
            if self.source is not None and sender != self.source and self.source in live:
                return self._refuse("second_source", sender, version,
                                    f"{self.source!r} is still serving {self.kind} weights; two sources in one run")
            if sender != self.source:
                if self.source is not None:
                    log.warning("%s weights: following %r from v%d (source %r at v%s is gone)", self.kind, sender,
                                version, self.source, self.version)
                self.source, self.version = sender, int(version)
                self.source_changes += 1
                return True
            if version < self.version:
                if self.pinned is None:
                    return self._refuse("older", sender, version, f"below v{self.version}", quiet=True)
                # Only the run's learner can be the pinned session, and a learner never goes back
                # but by restarting from an older checkpoint (with the same id): follow it there.
                log.warning("%s weights: the learner went back from v%d to v%d (restarted from an older "
                            "checkpoint?)", self.kind, self.version, version)
                self.version = int(version)
                self.source_changes += 1
                return True
            if version > self.version + self.max_ahead:
                return self._refuse("far_ahead", sender, version,
                                    f"more than {self.max_ahead} beyond v{self.version}, the last it announced")
            self.version = int(version)
            return True

    def admits(self, sender: str) -> bool:
        """Whether session `sender` may be followed at all: the pinned one, or any when unpinned."""
        return self.pinned is None or sender == self.pinned

    def refuse_unconfirmed(self, claimed: int, served: int, source: str, origin: str = "notice") -> None:
        """Count a claim of `claimed` (made by a message of kind `origin`: a notice, a phase of the
        alternating schedule) when its source, asked afterwards, served `served`."""
        with self._lock:
            self._refuse("unconfirmed", f"a {origin}", claimed, f"the source {source!r} serves v{served}")

    def refuse_not_live(self, sender: str, why: str) -> None:
        """Count a reply from session `sender` (no token) whose version could not even be read."""
        with self._lock:
            self._refuse("not_live", sender, -1, f"{sender!r} holds no {SOURCE_SERVICE[self.kind]} token; {why}")

    def _refuse(self, reason: str, sender: str, version: int, why: str, quiet: bool = False) -> bool:
        self.refused[reason] += 1
        self.last_refused = f"{reason}: v{version} from {sender!r}: {why}"[:300]
        now = time.monotonic()
        if not quiet and now - self._last_log.get(reason, -float("inf")) >= self._log_interval:
            self._last_log[reason] = now
            log.warning("%s weights: refused v%d from %r (%s): %s", self.kind, version, sender, reason, why)
        return False

    def stats(self) -> dict[str, Any]:
        with self._lock:
            return {"source": self.source, "version": self.version, "source_changes": self.source_changes,
                    "refused": dict(self.refused), "last_refused": self.last_refused}
