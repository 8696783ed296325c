"""Per-sender sequence numbers on the receiving side: gaps, duplicates, reordering, restarts.

Every `common.transport.record.Message` carries its sender's id and a seq that the sender's
publisher counts up from 0; a subscriber that observes each message here sees any loss, however
quiet the transport kept it (Zenoh's DROP congestion control loses messages without an error).
"""

from __future__ import annotations

from dataclasses import dataclass


@dataclass
class _SenderState:
    next_seq: int
    missing: set[int]
    received: int = 0


class SequenceTracker:
    """Per-sender sequence numbers: counts gaps, duplicates, reordering and restarts.

    `observe(sender, seq)` returns one of 'first', 'ok', 'gap', 'late' (a missing one arrived:
    reordered), 'duplicate' or 'restart' (seq 0 again after higher ones: the sender restarted).
    `lost` is how many sequence numbers are missing right now; losses are never silent.
    Missing numbers are remembered up to `max_missing` per sender; beyond that they are still
    counted as lost, and one that turns up late then counts as a duplicate.
    """

    def __init__(self, max_missing: int = 100_000) -> None:
        self.max_missing = max_missing
        self._senders: dict[str, _SenderState] = {}
        self.received = 0
        self.gaps = 0  # gap events
        self.lost = 0  # sequence numbers currently missing
        self.late = 0  # arrived after a later one (reordered)
        self.duplicates = 0
        self.restarts = 0

    def observe(self, sender: str, seq: int) -> str:
        self.received += 1
        state = self._senders.get(sender)
        if state is None:
            self._senders[sender] = _SenderState(next_seq=seq + 1, missing=set(), received=1)
            return "first"
        state.received += 1
        if seq == state.next_seq:
            state.next_seq += 1
            return "ok"
        if seq > state.next_seq:
            gap = seq - state.next_seq
            self.gaps += 1
            self.lost += gap
            room = self.max_missing - len(state.missing)
            if room > 0:
                state.missing.update(range(max(state.next_seq, seq - room), seq))
            state.next_seq = seq + 1
            return "gap"
        if seq in state.missing:
            state.missing.discard(seq)
            self.lost -= 1
            self.late += 1
            return "late"
        if seq == 0:
            self.restarts += 1
            self.lost -= len(state.missing)  # a restarted sender will not send those
            self._senders[sender] = _SenderState(next_seq=1, missing=set(), received=1)
            return "restart"
        self.duplicates += 1
        return "duplicate"

    def stats(self) -> dict[str, int]:
        return {
            "received": self.received,
            "gaps": self.gaps,
            "lost": self.lost,
            "late": self.late,
            "duplicates": self.duplicates,
            "restarts": self.restarts,
            "senders": len(self._senders),
        }
