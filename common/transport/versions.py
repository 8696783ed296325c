"""Which weight versions to follow, so that a fake version notice cannot hijack training.

Issue 10 found two attacks on the version numbers: a rogue notice announcing discriminator
version 2e9 made every actor ignore the genuine versions below it for good (every episode ran to
the action cap, and nothing was logged); and one 288-byte explorer notice made the buffer drop
every real segment as stale. Both worked because receivers followed the largest number they had
ever heard, from anyone.

A `VersionGate` follows one *source* per kind instead: the id of a live weights server. Every
`WeightsServer` holds a liveliness token ``alive/weights-<kind>/<sender>`` (`SOURCE_SERVICE`)
for as long as it serves, and stamps its id as the sender of its notices and weights. A gate:

- refuses versions from a sender that holds no such token (``not_live``);
- follows the first live sender it hears, and keeps following it while its token lives; a
  second live sender is refused (``second_source``) and logged, since two learners of one kind
  in one run is a fault an operator must see;
- accepts any version from a *new* source once the old one's token is gone (a learner that
  restarted under another id, possibly from an older checkpoint): a number heard before from
  someone else never blocks a genuine one;
- refuses from its source a version more than `max_ahead` beyond the last one it accepted from
  it (``far_ahead``), and versions below that one (``older``, not logged: a late duplicate).

Without zenoh's access control anyone can declare such a token; with it (see deploy/README.md)
only learner identities can, so a version is only ever taken from a learner. Refusals are
counted by reason (`stats`) and logged, rate limited.
"""

from __future__ import annotations

import logging
import threading
import time
from typing import Any

log = logging.getLogger("tandem.versions")

SOURCE_SERVICE = {"explorer": "weights-explorer", "discriminator": "weights-discriminator"}
MAX_AHEAD = 1_000_000  # a learner publishes one version per update: never this many at once
REASONS = ("not_live", "second_source", "far_ahead", "older")


class VersionGate:
    """The version to follow for one weights kind; thread-safe. See the module docstring."""

    def __init__(self, kind: str, *, max_ahead: int = MAX_AHEAD, log_interval: float = 10.0) -> None:
        self.kind = kind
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
        """Whether to follow `version` announced by `sender`, given the ids of live sources."""
        with self._lock:
            if sender not in live:
                return self._refuse("not_live", sender, version, f"{sender!r} holds no {SOURCE_SERVICE[self.kind]} token")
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
                return self._refuse("older", sender, version, f"below v{self.version}", quiet=True)
            if version > self.version + self.max_ahead:
                return self._refuse("far_ahead", sender, version,
                                    f"more than {self.max_ahead} beyond v{self.version}, the last it announced")
            self.version = int(version)
            return True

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
