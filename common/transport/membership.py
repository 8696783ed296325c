"""Membership: liveliness tokens (`declare_alive`), watched with history and debounced leaves
(`MembershipWatcher`; a router restart yields DELETE then PUT for every token).
"""

from __future__ import annotations

import contextlib
import logging
import threading
import time
from collections.abc import Callable
from typing import Any

import zenoh

from common.transport.keys import Keys

log = logging.getLogger("tandem.transport")


# --------------------------------------------------------------------------------------------
# Liveliness


def declare_alive(session: zenoh.Session, keys: Keys, service: str, id: str) -> zenoh.LivelinessToken:
    """A liveliness token on alive/<service>/<id>; it vanishes when the session ends or dies.

    Keep the returned token for as long as the service lives: dropping it undeclares it.
    """
    return session.liveliness().declare_token(keys.alive(service, id))


class MembershipWatcher:
    """The set of alive (service, id) pairs, from liveliness tokens.

    Joins count at once; a leave counts only once the token stayed away for `debounce` seconds
    (a router restart yields DELETE then PUT for every token). Duplicate PUTs are ignored.
    `on_change(joined, left)` runs on the watcher's thread with sets of (service, id).
    """

    def __init__(
        self,
        session: zenoh.Session,
        keys: Keys,
        service: str | None = None,
        *,
        debounce: float = 0.5,
        on_change: Callable[[set[tuple[str, str]], set[tuple[str, str]]], Any] | None = None,
        tick: float = 0.05,
    ) -> None:
        self.keys = keys
        self.debounce = debounce
        self.on_change = on_change
        self.tick = tick
        self.joins = 0
        self.leaves = 0
        self._lock = threading.Lock()
        self._changed = threading.Condition(self._lock)
        self._members: set[tuple[str, str]] = set()
        self._absent_since: dict[tuple[str, str], float] = {}
        key = keys.alive_of(service) if service else keys.alive_all
        self._subscriber = session.liveliness().declare_subscriber(key, zenoh.handlers.FifoChannel(1024), history=True)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._watch, name="membership", daemon=True)
        self._thread.start()

    def members(self, service: str | None = None) -> set[tuple[str, str]]:
        with self._lock:
            return {m for m in self._members if service is None or m[0] == service}

    def wait_for(self, predicate: Callable[[set[tuple[str, str]]], bool], timeout: float) -> bool:
        """Block until predicate(members) holds; False on timeout."""
        deadline = time.monotonic() + timeout
        with self._changed:
            while not predicate(set(self._members)):
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    return False
                self._changed.wait(remaining)
            return True

    def _watch(self) -> None:
        handler = self._subscriber.handler
        while not self._stop.is_set():
            try:
                sample = handler.try_recv()
            except zenoh.ZError:
                return
            except Exception as error:  # noqa: BLE001
                log.error("membership: receive failed: %s", error)
                return
            joined: set[tuple[str, str]] = set()
            left: set[tuple[str, str]] = set()
            if sample is not None:
                self._apply(sample, joined)
            now = time.monotonic()
            with self._lock:
                for member, since in list(self._absent_since.items()):
                    if now - since >= self.debounce:
                        del self._absent_since[member]
                        if member in self._members:
                            self._members.discard(member)
                            left.add(member)
                            self.leaves += 1
                if joined or left:
                    self._changed.notify_all()
            if (joined or left) and self.on_change is not None:
                try:
                    self.on_change(joined, left)
                except Exception:  # noqa: BLE001
                    log.exception("membership: on_change failed")
            if sample is None:
                self._stop.wait(self.tick)

    def _apply(self, sample: zenoh.Sample, joined: set[tuple[str, str]]) -> None:
        member = self.keys.parse_alive(str(sample.key_expr))
        if member is None:
            return
        with self._lock:
            if sample.kind == zenoh.SampleKind.PUT:
                self._absent_since.pop(member, None)
                if member not in self._members:
                    self._members.add(member)
                    joined.add(member)
                    self.joins += 1
            elif member in self._members and member not in self._absent_since:
                self._absent_since[member] = time.monotonic()

    def close(self) -> None:
        self._stop.set()
        with contextlib.suppress(Exception):
            self._subscriber.undeclare()
        self._thread.join(2.0)

    def __enter__(self) -> MembershipWatcher:
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()
