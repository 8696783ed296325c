"""Zenoh's receive limit, and the senders' guard that keeps messages above it visible.

Every session is opened with ``transport/link/rx/max_message_size`` = `receive_limit` of
``transport.max_message_bytes`` (`common.transport.session.zenoh_message_limit`). What zenoh
1.10 does with a message above a receiver's limit, measured on loopback (a router and two
clients, limit 1 MiB, a 2 MiB put; issue 20, goal 5):

- the sender's ``put()`` returns None and raises nothing; its session has no counter for it;
- the receiving process (the router, or a subscriber whose own limit is the smaller) discards
  the fragments as they arrive. Its only trace is a TRACE-level line of
  ``zenoh_transport::unicast::universal::rx``, "Defragmentation buffer full: <n> bytes.
  Capacity: <limit>.", then one "First fragment received without start marker" per remaining
  fragment: nothing at DEBUG or above, and TRACE logs every fragment of every message;
- the admin space (``@/<zid>/router``, ``@/<zid>/session/**``, also with ``?_stats=true``) lists
  sessions and links but no counters (this wheel is built without zenoh's stats);
- the messages before and after it arrive: the link stays up.

So the receiving side cannot see them, and the senders refuse them instead: `OversizeGuard`
checks each message against the limit before it is put, counts what it refuses
(``dropped_oversized`` in the sender's stats, which its metrics carry, so ``tandem metrics``
lists it with the other dropped counters) and logs the first refusal at once, then at most one
line a minute with the count. This holds when the receivers share the sender's
``transport.max_message_bytes`` (one config for the run, as ``tandem train`` and the multi-host
setup give them); a sender with a larger limit than its router's is not caught.
"""

from __future__ import annotations

import logging
import threading
import time

from common.transport.codec import MAX_HEADER_BYTES

log = logging.getLogger("tandem.transport")

ZENOH_MAX_MESSAGE_BYTES = 256 * 1024 * 1024  # the largest receive limit we configure
# Zenoh's framing of one message beyond payload + attachment: 33-48 bytes measured (1.10,
# loopback, a 7-byte key); 1 KiB also covers long keys, so a refused message is always one
# zenoh would have discarded or within 1 KiB of it.
WIRE_OVERHEAD_BYTES = 1024


def receive_limit(max_message_bytes: int | None) -> int:
    """Zenoh's receive limit for ``transport.max_message_bytes``: a whole message (payload,
    header and key) of that size fits, with room to spare; anything larger is discarded by zenoh
    as it arrives, before it is reassembled, so a burst of huge messages cannot grow a process
    (issue 10, finding 6). Messages between the two limits reach the service, which refuses,
    counts and logs them."""
    limit = max_message_bytes or ZENOH_MAX_MESSAGE_BYTES
    return min(ZENOH_MAX_MESSAGE_BYTES, int(limit) + MAX_HEADER_BYTES + (1 << 20))


class OversizeGuard:
    """Refuses the messages of one sender (a publisher, a queryable's replies) that zenoh's
    receive limit `limit` would discard without a trace: counted in `refused`, the largest in
    `largest`, logged at once the first time and then at most every `log_interval` seconds."""

    def __init__(self, what: str, limit: int = ZENOH_MAX_MESSAGE_BYTES, *, log_interval: float = 60.0) -> None:
        self.what = what
        self.limit = int(limit)
        self.refused = 0
        self.largest = 0
        self.log_interval = log_interval
        self._logged_at = -float("inf")
        self._refused_logged = 0
        self._lock = threading.Lock()

    def size(self, key: str, payload: bytes, attachment: bytes | None) -> int:
        """The bytes zenoh reassembles for this message, framing included (an upper bound)."""
        return len(payload) + len(attachment or b"") + len(key.encode("utf-8")) + WIRE_OVERHEAD_BYTES

    def fits(self, key: str, payload: bytes, attachment: bytes | None = None) -> bool:
        """True when the message fits the limit; else it is counted, maybe logged, and False."""
        size = self.size(key, payload, attachment)
        if size <= self.limit:
            return True
        with self._lock:
            self.refused += 1
            self.largest = max(self.largest, size)
            now = time.monotonic()
            if now - self._logged_at < self.log_interval:
                return False
            since, self._refused_logged, self._logged_at = self.refused - self._refused_logged, self.refused, now
        log.error("%s: not sent: a message of %d bytes on %s is above zenoh's receive limit of %d bytes "
                  "(transport.max_message_bytes + 1.25 MiB), which receivers discard without a trace; "
                  "%d refused since the last report, %d in all (dropped_oversized in this sender's metrics)",
                  self.what, size, key, self.limit, since, self.refused)
        return False

    def stats(self) -> dict[str, int]:
        return {"dropped_oversized": self.refused, "largest_oversized_bytes": self.largest}
