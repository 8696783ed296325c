"""Zenoh sessions as every tandem service opens them, and the small helpers the other transport
modules share (see ``../shared/notes/zenoh.md`` for the measurements behind each choice).

* Sessions: multicast scouting off, explicit endpoints, shared memory as asked (`make_config`
  turns it on with a pool big enough for multi-MB weights; the services follow
  `transport.shared_memory`, off by default, because each publisher's pool stays mapped in every
  receiver after the publisher dies: 67 MiB per restarted service in the router), a receive
  limit above any message we send. `open_session` always closes the session (a declared
  callback left at interpreter exit hangs Python); sessions must be opened after any fork, so
  start worker processes with the ``spawn`` method.
* `open_client` opens a service's client session towards the run's router with the TLS and
  credentials of the transport config (`common.transport.security`), and its receive limit
  (`zenoh_message_limit`).
* `payload_bytes` and `RateLimitedLog` serve the publishers, subscribers, queryables and weights
  client built on top of these sessions.
"""

from __future__ import annotations

import contextlib
import json
import logging
import re
import threading
import time
from collections.abc import Iterator
from typing import Any

import zenoh

from common.topology import OBSERVER
from common.transport.message_limit import ZENOH_MAX_MESSAGE_BYTES, receive_limit
from common.transport.security import security_settings

log = logging.getLogger("tandem.transport")

DEFAULT_SHM_POOL_BYTES = 64 * 1024 * 1024  # holds a 25 MB paper-sized state dict twice over
MODES = ("router", "client", "peer")


# --------------------------------------------------------------------------------------------
# Config and sessions


def make_config(
    mode: str = "client",
    connect: list[str] | None = None,
    listen: list[str] | None = None,
    *,
    shared_memory: bool = True,
    shm_pool_bytes: int = DEFAULT_SHM_POOL_BYTES,
    max_message_bytes: int = ZENOH_MAX_MESSAGE_BYTES,
    lease_ms: int | None = None,
    extra: dict[str, Any] | None = None,
) -> zenoh.Config:
    """A zenoh.Config for `mode` with explicit endpoints and multicast scouting off.

    `extra` maps config paths ("transport/link/tx/lease") to JSON-able values, applied last.
    """
    if mode not in MODES:
        raise ValueError(f"mode must be one of {MODES}, got {mode!r}")
    config = zenoh.Config()
    settings: dict[str, Any] = {
        "mode": mode,
        "scouting/multicast/enabled": False,
        "connect/endpoints": list(connect or []),
        "listen/endpoints": list(listen or []),
        "transport/link/rx/max_message_size": int(max_message_bytes),
        "transport/shared_memory/enabled": bool(shared_memory),
    }
    if shared_memory:
        settings["transport/shared_memory/transport_optimization/enabled"] = True
        settings["transport/shared_memory/transport_optimization/pool_size"] = int(shm_pool_bytes)
    if lease_ms is not None:
        settings["transport/link/tx/lease"] = int(lease_ms)
    settings.update(extra or {})
    for path, value in settings.items():
        config.insert_json5(path, json.dumps(value))
    return config


_RUST_LOCATION = re.compile(r"\s+at \S+\.rs:\d+\.?")


def zenoh_error_text(error: BaseException) -> str:
    """A ZError's message without the Rust source location zenoh appends (of no use to a user)."""
    return _RUST_LOCATION.sub("", str(error)).strip()


class RouterUnreachable(ConnectionError):
    """A client session found no router at its endpoints: the user starts one or fixes the address."""

    def __init__(self, endpoints: list[str], waited: float, error: BaseException,
                 session_id: str | None = None) -> None:
        self.endpoints = list(endpoints)
        self.reason = zenoh_error_text(error)  # zenoh's own words, for logs
        # A router refuses a session whose configured id is already connected, in the same words.
        held = (f"; or another session already holds this session's id {session_id} (a second learner of "
                f"this kind in the run, or someone posing as it)" if session_id else "")
        super().__init__(
            f"cannot reach the router at {', '.join(self.endpoints)} (no answer for {waited:.0f} s): start it "
            f"with `tandem router` (or everything with `tandem train`), or check --connect / transport.router{held}"
        )


@contextlib.contextmanager
def open_session(
    mode: str = "client",
    connect: list[str] | None = None,
    listen: list[str] | None = None,
    *,
    config: zenoh.Config | None = None,
    wait: float = 10.0,
    **config_kwargs: Any,
) -> Iterator[zenoh.Session]:
    """Open a session and always close it, on success, error or KeyboardInterrupt.

    A client session raises at once when no router answers; this retries for up to `wait`
    seconds (so a service may start before its router) and then raises the last ZError.
    """
    if config is None:
        config = make_config(mode, connect, listen, **config_kwargs)
    deadline = time.monotonic() + max(0.0, wait)
    session_id = (config_kwargs.get("extra") or {}).get("id")  # a configured id, named if refused
    warned = False
    while True:
        try:
            session = zenoh.open(config)
            break
        except zenoh.ZError as error:
            if time.monotonic() >= deadline:
                if mode == "client" and connect:
                    raise RouterUnreachable(connect, wait, error, session_id) from error
                raise
            if not warned:
                held = f" (or another session holds its id {session_id})" if session_id else ""
                log.warning("cannot open a zenoh session (%s)%s; retrying for up to %.0f s", zenoh_error_text(error),
                            held, wait)
                warned = True
            time.sleep(0.2)
    try:
        yield session
    finally:
        with contextlib.suppress(Exception):
            session.close()



def open_client(transport_config: Any, role: str | None = None,
                **kwargs: Any) -> contextlib.AbstractContextManager[zenoh.Session]:
    """open_session in client mode towards `transport_config.router` (a TransportConfig), with its
    TLS and credentials; `role` picks the user from transport.credentials_file (default observer)."""
    endpoint = transport_config.router
    extra = security_settings(transport_config, "client", role or OBSERVER, [endpoint])
    extra.update(kwargs.pop("extra", None) or {})
    kwargs.setdefault("max_message_bytes", zenoh_message_limit(transport_config))
    kwargs.setdefault("shared_memory", bool(getattr(transport_config, "shared_memory", False)))
    return open_session("client", connect=[endpoint], extra=extra, **kwargs)


def zenoh_message_limit(transport_config: Any) -> int:
    """The zenoh receive limit for `transport.max_message_bytes` (`message_limit.receive_limit`)."""
    return receive_limit(getattr(transport_config, "max_message_bytes", None))


def payload_bytes(zbytes: Any) -> bytes:
    """The bytes of a zenoh payload or attachment (`zenoh.ZBytes`); b"" for None, the value zenoh
    gives a sample or query that came without one, so callers need no None check."""
    if zbytes is None:
        return b""
    return zbytes.to_bytes()


class RateLimitedLog:
    """Logs at most one message per `interval` seconds and says how many it held back."""

    def __init__(self, logger: logging.Logger, interval: float = 5.0) -> None:
        self.logger = logger
        self.interval = interval
        self._last = -float("inf")
        self._held = 0
        self._lock = threading.Lock()

    def __call__(self, level: int, message: str, *args: Any) -> None:
        with self._lock:
            now = time.monotonic()
            if now - self._last < self.interval:
                self._held += 1
                return
            held, self._held, self._last = self._held, 0, now
        if held:
            message += f" (and {held} more since the last report)"
        self.logger.log(level, message, *args)
