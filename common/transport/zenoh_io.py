"""Thin helpers over zenoh-python 1.10 that every tandem service uses.

What they encode (see ``../shared/notes/zenoh.md`` for the measurements behind each choice):

* Sessions: multicast scouting off, explicit endpoints, shared memory on with a pool big enough
  for multi-MB weights, a receive limit above any message we send. `open_session` always closes
  the session (a declared callback left at interpreter exit hangs Python); sessions must be
  opened after any fork, so start worker processes with the ``spawn`` method.
* Data (grids, segments) goes with `CongestionControl.BLOCK`: the default DROP lost most of a
  burst to a slow consumer. Metrics go with DROP at background priority.
* Receivers never use plain Python callbacks: `QueueSubscriber` drains a bounded FifoChannel on
  its own thread, decodes and validates, counts what it rejects, and never dies on bad input.
* Weights: `WeightsServer` publishes a small notice (again every second, so late joiners and
  lost notices heal) and serves the bytes from a queryable; `WeightsClient` pulls them with
  `get()` in the background when a newer version is announced, and once at start.
* Oversized messages: a message above a receiver's ``transport/link/rx/max_message_size`` is
  discarded by zenoh with no trace a service can see (`common.transport.message_limit`), so
  `MessagePublisher` and `QueryServer` refuse, count and log those before they are put.
* Requests that may carry large replies use BLOCK: a fragmented reply under DROP that does not
  drain within 50 ms is discarded, and replies inherit the query's QoS.
* Membership: liveliness tokens, watched with history and debounced leaves (a router restart
  yields DELETE then PUT for every token).
"""

from __future__ import annotations

import contextlib
import json
import logging
import re
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Generic, TypeVar

import zenoh

from common.transport.message_limit import ZENOH_MAX_MESSAGE_BYTES, OversizeGuard, receive_limit
from common.transport.versions import SOURCE_SERVICE, VersionGate
from common.transport.wire import (
    DEFAULT_MAX_BYTES,
    Keys,
    Metrics,
    SequenceTracker,
    Weights,
    WeightsNotice,
    WireError,
)

log = logging.getLogger("tandem.transport")

T = TypeVar("T")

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

    def __init__(self, endpoints: list[str], waited: float, error: BaseException) -> None:
        self.endpoints = list(endpoints)
        self.reason = zenoh_error_text(error)  # zenoh's own words, for logs
        super().__init__(
            f"cannot reach the router at {', '.join(self.endpoints)} (no answer for {waited:.0f} s): start it "
            f"with `tandem router` (or everything with `tandem train`), or check --connect / transport.router"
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
    warned = False
    while True:
        try:
            session = zenoh.open(config)
            break
        except zenoh.ZError as error:
            if time.monotonic() >= deadline:
                if mode == "client" and connect:
                    raise RouterUnreachable(connect, wait, error) from error
                raise
            if not warned:
                log.warning("cannot open a zenoh session (%s); retrying for up to %.0f s", zenoh_error_text(error), wait)
                warned = True
            time.sleep(0.2)
    try:
        yield session
    finally:
        with contextlib.suppress(Exception):
            session.close()


# --------------------------------------------------------------------------------------------
# Security: zenoh's own TLS, user/password authentication and access control, from the
# transport section of the config. All off by default; see deploy/README.md.

ROLES = ("learner-explorer", "learner-discriminator", "buffer", "actor", "evaluator", "observer")
LEARNER_ROLES = {"learner-explorer": "explorer", "learner-discriminator": "discriminator"}
_LOOPBACK_HOSTS = {"localhost", "127.0.0.1", "::1", "[::1]"}
ACL_MESSAGES = ("put", "delete", "declare_subscriber", "query", "reply", "declare_queryable",
                "liveliness_token", "liveliness_query", "declare_liveliness_subscriber")


class SecurityConfigError(ValueError):
    """The transport section asks for a security setting that cannot work as given."""


def endpoint_parts(endpoint: str) -> tuple[str, str]:
    """(protocol, host) of a zenoh endpoint such as tls/10.0.0.5:7447 or tcp/[::1]:7447."""
    proto, _, rest = str(endpoint).partition("/")
    address = rest.split("#", 1)[0]
    host = address.rsplit(":", 1)[0] if ":" in address else address
    return proto, host


def is_loopback_endpoint(endpoint: str) -> bool:
    proto, host = endpoint_parts(endpoint)
    return proto in ("unixsock-stream", "unixpipe") or host in _LOOPBACK_HOSTS or host.startswith("127.")


def tls_enabled(transport: Any) -> bool:
    return bool(getattr(transport, "tls_ca", "") or getattr(transport, "tls_certificate", ""))


def read_credentials(path: str, role: str | None) -> tuple[str, str]:
    """(user, password) for `role` from a file of user:password lines, or its only line."""
    entries: dict[str, str] = {}
    try:
        text = Path(path).read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as error:
        raise SecurityConfigError(f"transport.credentials_file {path}: cannot read it: {error}") from None
    for number, line in enumerate(text.splitlines(), 1):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        user, sep, password = line.partition(":")
        if not sep or not user or not password:
            raise SecurityConfigError(f"transport.credentials_file {path}, line {number}: expected user:password")
        entries[user] = password
    if role is not None and role in entries:
        return role, entries[role]
    if len(entries) == 1:
        return next(iter(entries.items()))
    raise SecurityConfigError(f"transport.credentials_file {path} has no line for {role!r} "
                              f"(it has: {', '.join(sorted(entries)) or 'nothing'})")


def _rule(rule_id: str, messages: list[str], key_exprs: list[str], flows: tuple[str, ...] = ("ingress",)) -> dict:
    return {"id": rule_id, "messages": messages, "flows": list(flows), "permission": "allow", "key_exprs": key_exprs}


def access_control(roles: tuple[str, ...] = ROLES) -> dict[str, Any]:
    """The router's zenoh `access_control` section: deny by default, grants by user name.

    Rules are checked on what each client sends into the router (ingress). Everyone logged in
    may subscribe to metrics, weights notices and control messages, watch liveliness, publish its
    own metrics and hold its own liveliness token (under its role's name). On top of that:
    - everyone: ask the weights-version queryables (``weights/*/version``: a version, confirmed
      by the session serving it, never weights; common.transport.versions);
    - learner-explorer / learner-discriminator: publish their kind's weights notice, serve and
      answer their kind's weights and weights-version queryables, hold their kind's
      weights-source liveliness token (alive/weights-<kind>/<zid>), publish control (phase)
      messages, query the buffer;
    - buffer: subscribe to grids and segments, serve and answer the buffer's queryables;
    - actor: publish grids and segments, query the weights queryables;
    - evaluator: query the weights queryables;
    - observer (`tandem metrics`, `tandem record`): only what everyone may.
    Everything the router forwards to a client (egress) is allowed: what a client may receive
    is decided by what it was allowed to declare.
    """
    t = "tandem/*"
    rules = [
        _rule("read-shared", ["declare_subscriber"],
              [f"{t}/metrics/**", f"{t}/weights/*/notice", f"{t}/control/**"]),
        _rule("watch-alive", ["declare_liveliness_subscriber", "liveliness_query"], [f"{t}/alive/**"]),
        _rule("ask-versions", ["query"], [f"{t}/weights/*/version"]),
        _rule("forward-all", list(ACL_MESSAGES), ["**"], flows=("egress",)),
    ]
    policies = [{"id": "everyone", "rules": ["read-shared", "watch-alive", "ask-versions", "forward-all"],
                 "subjects": ["everyone"]}]
    subjects = [{"id": "everyone", "usernames": list(roles)}]
    for role in roles:
        subjects.append({"id": role, "usernames": [role]})
        own = [f"own-{role}"]
        rules.append(_rule(f"own-{role}", ["put", "delete"], [f"{t}/metrics/{role}/*"]))
        rules.append(_rule(f"alive-{role}", ["liveliness_token"], [f"{t}/alive/{role}/*"]))
        own.append(f"alive-{role}")
        if role in LEARNER_ROLES:
            kind = LEARNER_ROLES[role]
            buffer_key = "segments" if kind == "explorer" else "sample"
            rules += [
                _rule(f"{role}-notice", ["put"], [f"{t}/weights/{kind}/notice", f"{t}/control/**"]),
                _rule(f"{role}-serve", ["declare_queryable", "reply"],
                      [f"{t}/weights/{kind}/serve", f"{t}/weights/{kind}/version"]),
                _rule(f"{role}-pull", ["query"], [f"{t}/buffer/{buffer_key}"]),
                # the token that names the live source of this kind's weights (common.transport.versions)
                _rule(f"{role}-source", ["liveliness_token"], [f"{t}/alive/weights-{kind}/*"]),
            ]
            own += [f"{role}-notice", f"{role}-serve", f"{role}-pull", f"{role}-source"]
        elif role == "buffer":
            rules += [
                _rule("buffer-ingest", ["declare_subscriber"], [f"{t}/data/grids", f"{t}/data/segments"]),
                _rule("buffer-serve", ["declare_queryable", "reply"], [f"{t}/buffer/sample", f"{t}/buffer/segments"]),
            ]
            own += ["buffer-ingest", "buffer-serve"]
        elif role == "actor":
            rules += [
                _rule("actor-data", ["put"], [f"{t}/data/grids", f"{t}/data/segments"]),
                _rule("actor-weights", ["query"], [f"{t}/weights/*/serve"]),
            ]
            own += ["actor-data", "actor-weights"]
        elif role == "evaluator":
            rules.append(_rule("evaluator-weights", ["query"], [f"{t}/weights/*/serve"]))
            own.append("evaluator-weights")
        policies.append({"id": role, "rules": own, "subjects": [role]})
    return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subjects, "policies": policies}


def _need_file(path: str, field: str) -> str:
    if not Path(path).is_file():
        raise SecurityConfigError(f"transport.{field}: no such file {path!r} (make development files with `tandem certs`)")
    return str(Path(path).resolve())


def security_settings(transport: Any, mode: str, role: str | None = None,
                      endpoints: list[str] | None = None) -> dict[str, Any]:
    """Zenoh config paths for the TLS, user/password and access-control fields of `transport`.

    `mode` is "router" (listens: certificate, user dictionary, access control) or "client"
    (connects: CA, credentials of `role`). Empty fields add nothing, so the default config gives
    plain TCP with no login, as before. Raises SecurityConfigError on settings that cannot work.
    """
    settings: dict[str, Any] = {}
    tls = tls_enabled(transport)
    endpoints = list(endpoints or [])
    if tls:
        plain = [e for e in endpoints if endpoint_parts(e)[0] != "tls"]
        if plain:
            raise SecurityConfigError(f"TLS is configured (transport.tls_*) but {', '.join(plain)} is not a "
                                      "tls/HOST:PORT endpoint")
        if transport.tls_ca:
            settings["transport/link/tls/root_ca_certificate"] = _need_file(transport.tls_ca, "tls_ca")
        if mode == "router":
            if not (transport.tls_certificate and transport.tls_private_key):
                raise SecurityConfigError("a TLS router needs transport.tls_certificate and transport.tls_private_key")
            settings["transport/link/tls/listen_certificate"] = _need_file(transport.tls_certificate, "tls_certificate")
            settings["transport/link/tls/listen_private_key"] = _need_file(transport.tls_private_key, "tls_private_key")
            if transport.tls_mutual:
                if not transport.tls_ca:
                    raise SecurityConfigError("transport.tls_mutual needs transport.tls_ca to verify clients")
                settings["transport/link/tls/enable_mtls"] = True
        else:
            if not transport.tls_ca:
                raise SecurityConfigError("a TLS client needs transport.tls_ca to verify the router")
            if transport.tls_mutual:
                if not (transport.tls_certificate and transport.tls_private_key):
                    raise SecurityConfigError("transport.tls_mutual: the services need transport.tls_certificate "
                                              "and transport.tls_private_key")
                settings["transport/link/tls/enable_mtls"] = True
                settings["transport/link/tls/connect_certificate"] = _need_file(transport.tls_certificate, "tls_certificate")
                settings["transport/link/tls/connect_private_key"] = _need_file(transport.tls_private_key, "tls_private_key")
    elif any(endpoint_parts(e)[0] == "tls" for e in endpoints):
        raise SecurityConfigError("a tls/ endpoint needs transport.tls_ca (and, on the router, "
                                  "transport.tls_certificate and transport.tls_private_key)")
    if mode == "router":
        if transport.users_file:
            settings["transport/auth/usrpwd/dictionary_file"] = _need_file(transport.users_file, "users_file")
        if transport.access_control:
            if not transport.users_file:
                raise SecurityConfigError("transport.access_control grants rights by user name: set transport.users_file")
            settings["access_control"] = access_control()
    elif transport.credentials_file:
        user, password = read_credentials(transport.credentials_file, role)
        settings["transport/auth/usrpwd/user"] = user
        settings["transport/auth/usrpwd/password"] = password
    return settings


def insecure_listen_warning(transport: Any, listen: str) -> str | None:
    """The warning a router gives when it listens beyond loopback without TLS, else None."""
    if is_loopback_endpoint(listen) or endpoint_parts(listen)[0] == "tls":
        return None
    missing = ["TLS"]
    if not transport.users_file:
        missing.append("user/password authentication")
    if not transport.access_control:
        missing.append("access control")
    return (f"the router listens on {listen}, beyond loopback, without {', '.join(missing)}: anyone who reaches "
            "it can read and replace training data and weights (see deploy/README.md, 'Security')")


def open_client(transport_config: Any, role: str | None = None,
                **kwargs: Any) -> contextlib.AbstractContextManager[zenoh.Session]:
    """open_session in client mode towards `transport_config.router` (a TransportConfig), with its
    TLS and credentials; `role` picks the user from transport.credentials_file (default observer)."""
    endpoint = transport_config.router
    extra = security_settings(transport_config, "client", role or "observer", [endpoint])
    extra.update(kwargs.pop("extra", None) or {})
    kwargs.setdefault("max_message_bytes", zenoh_message_limit(transport_config))
    return open_session("client", connect=[endpoint], extra=extra, **kwargs)


def zenoh_message_limit(transport_config: Any) -> int:
    """The zenoh receive limit for `transport.max_message_bytes` (`message_limit.receive_limit`)."""
    return receive_limit(getattr(transport_config, "max_message_bytes", None))


def _bytes(zbytes: Any) -> bytes:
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


# --------------------------------------------------------------------------------------------
# Publishers


def data_publisher(session: zenoh.Session, key: str) -> zenoh.Publisher:
    """Reliable, BLOCK: a slow subscriber slows the sender instead of losing data."""
    return session.declare_publisher(key, congestion_control=zenoh.CongestionControl.BLOCK, priority=zenoh.Priority.DATA)


def metrics_publisher(session: zenoh.Session, key: str) -> zenoh.Publisher:
    """DROP at background priority: metrics never stall a service."""
    return session.declare_publisher(key, congestion_control=zenoh.CongestionControl.DROP, priority=zenoh.Priority.BACKGROUND)


def notice_publisher(session: zenoh.Session, key: str) -> zenoh.Publisher:
    """Small latest-wins notices: DROP at high data priority (they are re-sent periodically)."""
    return session.declare_publisher(key, congestion_control=zenoh.CongestionControl.DROP, priority=zenoh.Priority.DATA_HIGH)


class MessagePublisher:
    """Publishes wire messages on one key, stamping each with this sender's id and next seq.

    reliable=True (data) uses BLOCK; reliable=False (metrics) uses DROP at background priority.
    Counters: sent, bytes (payload + header as sent), blocked_s (time spent inside put()), and
    dropped_oversized: messages above zenoh's receive limit `max_message_bytes`
    (`zenoh_message_limit` of the run's transport config), which zenoh would discard without a
    trace. Those are not put, but logged (`OversizeGuard`) and given a seq, so that the receiver's
    sequence counters show the loss too.
    """

    def __init__(self, session: zenoh.Session, key: str, sender: str, *, reliable: bool = True, first_seq: int = 0,
                 max_message_bytes: int = ZENOH_MAX_MESSAGE_BYTES) -> None:
        self.key = key
        self.sender = sender
        self.seq = first_seq
        self.sent = 0
        self.bytes = 0
        self.blocked_s = 0.0
        self.oversize = OversizeGuard(f"publisher {sender}", max_message_bytes)
        self._publisher = data_publisher(session, key) if reliable else metrics_publisher(session, key)
        self._lock = threading.Lock()

    def publish(self, message: Any) -> int:
        """Encode and put `message` (a copy stamped with sender and seq); returns its seq."""
        with self._lock:
            seq = self.seq
            stamped = message.replace(sender=self.sender, seq=seq)
            payload, attachment = stamped.encode()
            if not self.oversize.fits(self.key, payload, attachment):
                self.seq += 1
                return seq
            started = time.perf_counter()
            self._publisher.put(payload, attachment=attachment)
            self.blocked_s += time.perf_counter() - started
            self.seq += 1
            self.sent += 1
            self.bytes += len(payload) + len(attachment)
            return seq

    def stats(self) -> dict[str, Any]:
        return {"sent": self.sent, "bytes": self.bytes, "blocked_s": round(self.blocked_s, 4), "next_seq": self.seq,
                **self.oversize.stats()}

    def close(self) -> None:
        with contextlib.suppress(Exception):
            self._publisher.undeclare()

    def __enter__(self) -> MessagePublisher:
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()


class MetricsPublisher:
    """Metrics of one service instance on metrics/<service>/<id>, DROP at background priority."""

    def __init__(self, session: zenoh.Session, keys: Keys, service: str, id: str) -> None:
        self.service = service
        self.id = id
        self._publisher = MessagePublisher(session, keys.metrics(service, id), f"{service}/{id}", reliable=False)

    def publish(self, fields: dict[str, Any]) -> None:
        try:
            self._publisher.publish(Metrics(service=self.service, id=self.id, fields=fields))
        except (WireError, zenoh.ZError) as error:
            log.warning("metrics of %s/%s not sent: %s", self.service, self.id, error)

    def close(self) -> None:
        self._publisher.close()


# --------------------------------------------------------------------------------------------
# Subscribers


class QueueSubscriber(Generic[T]):
    """Subscribe with a bounded FifoChannel drained by its own thread.

    Each sample is decoded with `decoder(payload, attachment)`; a decoder exception counts as a
    rejection (logged with its reason, rate-limited) and the thread carries on. Good messages go
    to `on_message(message)`; an exception there is logged and counted, never fatal. When a
    `tracker` is given, every accepted message with a sender and seq is observed by it.

    A full channel back-pressures the senders (with BLOCK publishers); a link blocked for 5 s
    is closed by zenoh, so keep on_message short. Pass ring=True to keep only the newest
    `capacity` samples instead (metrics watchers).
    """

    def __init__(
        self,
        session: zenoh.Session,
        key: str,
        decoder: Callable[[bytes, bytes], T],
        on_message: Callable[[T], Any],
        *,
        capacity: int = 64,
        ring: bool = False,
        tracker: SequenceTracker | None = None,
        name: str | None = None,
        log_interval: float = 5.0,
    ) -> None:
        self.key = key
        self.name = name or key
        self.decoder = decoder
        self.on_message = on_message
        self.tracker = tracker
        self.received = 0
        self.accepted = 0
        self.rejected = 0
        self.deletes = 0
        self.handler_errors = 0
        self.bytes = 0
        self.last_reject_reason: str | None = None
        self._log = RateLimitedLog(log, log_interval)
        channel = zenoh.handlers.RingChannel(capacity) if ring else zenoh.handlers.FifoChannel(capacity)
        self._subscriber = session.declare_subscriber(key, channel)
        self._closed = threading.Event()
        self._thread = threading.Thread(target=self._drain, name=f"sub:{self.name}", daemon=True)
        self._thread.start()

    def _drain(self) -> None:
        handler = self._subscriber.handler
        while not self._closed.is_set():
            try:
                sample = handler.recv()
            except zenoh.ZError:
                return  # undeclared or session closed
            except Exception as error:  # noqa: BLE001 - the thread must not die
                log.error("%s: receive failed: %s", self.name, error)
                return
            self._handle(sample)

    def _handle(self, sample: zenoh.Sample) -> None:
        self.received += 1
        if sample.kind != zenoh.SampleKind.PUT:
            self.deletes += 1
            return
        try:
            payload = _bytes(sample.payload)
            attachment = _bytes(sample.attachment)
            self.bytes += len(payload) + len(attachment)
            message = self.decoder(payload, attachment)
        except Exception as error:  # noqa: BLE001 - bad input is counted, never fatal
            self.rejected += 1
            reason = str(error) if isinstance(error, WireError) else f"{type(error).__name__}: {error}"
            self.last_reject_reason = reason
            where = self.name if self.name == str(sample.key_expr) else f"{self.name} ({sample.key_expr})"
            self._log(logging.WARNING, "%s: rejected a message: %s", where, reason)
            return
        self.accepted += 1
        if self.tracker is not None:
            sender, seq = getattr(message, "sender", None), getattr(message, "seq", None)
            if isinstance(sender, str) and isinstance(seq, int):
                outcome = self.tracker.observe(sender, seq)
                if outcome not in ("ok", "first"):
                    self._log(logging.WARNING, "%s: sequence %s from %s at seq %d", self.name, outcome, sender, seq)
        try:
            self.on_message(message)
        except Exception:  # noqa: BLE001
            self.handler_errors += 1
            log.exception("%s: message handler failed", self.name)

    def stats(self) -> dict[str, Any]:
        out = {
            "received": self.received,
            "accepted": self.accepted,
            "rejected": self.rejected,
            "handler_errors": self.handler_errors,
            "bytes": self.bytes,
        }
        if self.tracker is not None:
            out["seq"] = self.tracker.stats()
        return out

    def close(self, timeout: float = 2.0) -> None:
        self._closed.set()
        with contextlib.suppress(Exception):
            self._subscriber.undeclare()
        if self._thread is not threading.current_thread():
            self._thread.join(timeout)

    def __enter__(self) -> QueueSubscriber[T]:
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()


# --------------------------------------------------------------------------------------------
# Request / reply


@dataclass
class Reply:
    """One reply to a request: `error` is None for a good reply, else the error's text.

    `replier` is the ZenohId (as text) of the session that answered, as zenoh reports it
    (``Reply.replier_id``), None when zenoh reports none. It is the only identity a receiver
    may trust: the replying session does not choose it (see WeightsClient)."""

    key: str
    payload: bytes
    attachment: bytes
    error: str | None = None
    replier: str | None = None

    @property
    def ok(self) -> bool:
        return self.error is None


class RequestError(RuntimeError):
    """No good reply: nobody answered in time, or every answer was an error.

    `not_ready` is True when every answer said the server has nothing to give yet (a
    `NotReady` reply), which is expected while a deployment starts, not a fault."""

    def __init__(self, message: str, not_ready: bool = False):
        super().__init__(message)
        self.not_ready = not_ready


# An error reply that starts with this says "nothing to serve yet", not "something went wrong".
NOT_READY_PREFIX = "not ready: "


def _replier(reply: zenoh.Reply) -> str | None:
    try:
        replier_id = reply.replier_id
    except Exception:  # noqa: BLE001 - an unstable API: without it, no identity
        return None
    return None if replier_id is None else str(replier_id.zid)


def _convert_reply(reply: zenoh.Reply) -> Reply:
    ok = reply.ok
    if ok is not None:
        return Reply(str(ok.key_expr), _bytes(ok.payload), _bytes(ok.attachment), replier=_replier(reply))
    err = reply.err
    text = "error reply"
    if err is not None:
        raw = _bytes(err.payload)
        text = raw.decode("utf-8", "replace")[:2000] or text
    return Reply("", b"", b"", error=text)


class PendingRequest:
    """A get() in flight: replies collect in zenoh's channel until `result()` reads them."""

    def __init__(self, handler: Any, key: str, timeout: float) -> None:
        self._handler = handler
        self.key = key
        self.timeout = timeout
        self.started = time.monotonic()
        self._replies: list[Reply] | None = None

    def result(self) -> list[Reply]:
        """All replies (blocks until every queryable answered or the timeout passed)."""
        if self._replies is None:
            replies = []
            try:
                for reply in self._handler:
                    replies.append(_convert_reply(reply))
            except zenoh.ZError as error:
                replies.append(Reply("", b"", b"", error=f"request failed: {error}"))
            self._replies = replies
        return self._replies

    def one(self) -> Reply:
        """The first good reply; RequestError when there is none."""
        replies = self.result()
        for reply in replies:
            if reply.ok:
                return reply
        if not replies:
            raise RequestError(f"no reply on {self.key} within {self.timeout} s")
        not_ready = all((r.error or "").startswith(NOT_READY_PREFIX) for r in replies)
        raise RequestError(f"{self.key}: " + "; ".join(r.error or "" for r in replies), not_ready=not_ready)


def request_async(
    session: zenoh.Session,
    key: str,
    payload: bytes | None = None,
    attachment: bytes | None = None,
    timeout: float = 10.0,
    *,
    target: zenoh.QueryTarget | None = None,
    parameters: str | None = None,
    consolidation: zenoh.ConsolidationMode | None = None,
) -> PendingRequest:
    """Send a query and return at once; BLOCK so that large replies are never dropped."""
    selector = f"{key}?{parameters}" if parameters else key
    kwargs: dict[str, Any] = {"timeout": timeout, "congestion_control": zenoh.CongestionControl.BLOCK}
    if payload is not None:
        kwargs["payload"] = payload
    if attachment is not None:
        kwargs["attachment"] = attachment
    if target is not None:
        kwargs["target"] = target
    if consolidation is not None:
        kwargs["consolidation"] = consolidation
    handler = session.get(selector, **kwargs)
    return PendingRequest(handler, key, timeout)


def request(
    session: zenoh.Session,
    key: str,
    payload: bytes | None = None,
    attachment: bytes | None = None,
    timeout: float = 10.0,
    **kwargs: Any,
) -> list[Reply]:
    """session.get() and collect every reply, good ones and error ones (see Reply.ok)."""
    return request_async(session, key, payload, attachment, timeout, **kwargs).result()


class NotReady(WireError):
    """A query handler has nothing to answer with yet (e.g. no weights published so far)."""


class QueryServer:
    """A queryable drained by its own thread: `handle(payload, attachment)` -> (payload, attachment).

    A WireError from `handle` becomes an error reply with its message; any other exception is
    logged and becomes an error reply too. A `NotReady` from `handle` ("nothing to serve yet") is
    neither logged nor counted as an error: its reply starts with NOT_READY_PREFIX and it is
    counted in `not_ready`. The thread never dies on a bad query. A reply above zenoh's receive
    limit `max_message_bytes`, which zenoh would discard without a trace (the querier would only
    time out), is not sent: the querier gets an error reply saying so, and it is counted and
    logged (`OversizeGuard`, ``dropped_oversized``).
    """

    def __init__(
        self,
        session: zenoh.Session,
        key: str,
        handle: Callable[[bytes, bytes], tuple[bytes, bytes]],
        *,
        capacity: int = 16,
        name: str | None = None,
        log_interval: float = 5.0,
        max_message_bytes: int = ZENOH_MAX_MESSAGE_BYTES,
    ) -> None:
        self.key = key
        self.name = name or key
        self.handle = handle
        self.served = 0
        self.errors = 0
        self.not_ready = 0
        self.oversize = OversizeGuard(f"queryable {self.name}", max_message_bytes)
        self._log = RateLimitedLog(log, log_interval)
        self._queryable = session.declare_queryable(key, zenoh.handlers.FifoChannel(capacity), complete=True)
        self._thread = threading.Thread(target=self._serve, name=f"query:{self.name}", daemon=True)
        self._thread.start()

    def _serve(self) -> None:
        handler = self._queryable.handler
        while True:
            try:
                query = handler.recv()
            except zenoh.ZError:
                return
            except Exception as error:  # noqa: BLE001
                log.error("%s: receive failed: %s", self.name, error)
                return
            try:
                with query:
                    self._answer(query)
            except Exception as error:  # noqa: BLE001 - e.g. the querier went away
                self._log(logging.WARNING, "%s: could not answer a query: %s", self.name, error)

    def _answer(self, query: zenoh.Query) -> None:
        try:
            payload, attachment = self.handle(_bytes(query.payload), _bytes(query.attachment))
        except NotReady as error:
            self.not_ready += 1
            query.reply_err(f"{NOT_READY_PREFIX}{error}".encode("utf-8"))
            return
        except WireError as error:
            self.errors += 1
            self._log(logging.WARNING, "%s: bad query: %s", self.name, error)
            query.reply_err(str(error).encode("utf-8"))
            return
        except Exception as error:  # noqa: BLE001
            self.errors += 1
            log.exception("%s: query handler failed", self.name)
            query.reply_err(f"{type(error).__name__}: {error}".encode())
            return
        if not self.oversize.fits(self.key, payload, attachment):
            size = self.oversize.size(self.key, payload, attachment)
            query.reply_err(f"{self.name}: a reply of {size} bytes is above zenoh's receive limit of "
                            f"{self.oversize.limit} bytes: not sent".encode("utf-8"))
            return
        query.reply(self.key, payload, attachment=attachment)
        self.served += 1

    def stats(self) -> dict[str, int]:
        return {"served": self.served, "errors": self.errors, "not_ready": self.not_ready, **self.oversize.stats()}

    def close(self, timeout: float = 2.0) -> None:
        with contextlib.suppress(Exception):
            self._queryable.undeclare()
        if self._thread is not threading.current_thread():
            self._thread.join(timeout)

    def __enter__(self) -> QueryServer:
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()


# --------------------------------------------------------------------------------------------
# Weights


class NoWeightsYet(NotReady):
    """The weights server has nothing to serve yet."""


class WeightsServer:
    """Holds the latest weights of one kind, serves them from a queryable, announces each version.

    publish() stores the bytes (encoded once), then puts a WeightsNotice; the notice is put again
    every `republish_interval` seconds so late joiners and lost notices catch up quickly. A
    second queryable (``weights/<kind>/version``) answers with the notice alone, for receivers
    that need the version, not the weights (the buffer, the explorer learner, monitoring); access
    control may let them ask it without letting them read weights.

    The server's identity is its session's ZenohId (`source_id`): its liveliness token is
    ``alive/weights-<kind>/<zid>``, and receivers check that zid against the replier id zenoh
    reports for each reply. `sender` (the service's id) is stamped in notices for people reading
    logs; no receiver trusts it.
    """

    def __init__(
        self,
        session: zenoh.Session,
        keys: Keys,
        kind: str,
        sender: str,
        *,
        republish_interval: float = 1.0,
        max_bytes: int = DEFAULT_MAX_BYTES,
    ) -> None:
        self.kind = kind
        self.sender = sender
        self.source_id = str(session.info.zid())
        self.max_bytes = max_bytes
        self.republish_interval = republish_interval
        self._lock = threading.Lock()
        self._latest: Weights | None = None
        self._encoded: tuple[bytes, bytes] | None = None
        self._notice_seq = 0
        self._notices = notice_publisher(session, keys.weights_notice(kind))
        self._server = QueryServer(session, keys.weights_serve(kind), self._handle, name=f"weights:{kind}",
                                   max_message_bytes=receive_limit(max_bytes))
        self._version_server = QueryServer(session, keys.weights_version(kind), self._handle_version,
                                           name=f"version:{kind}")
        # Receivers follow versions only from the session that holds this token (common.transport.versions).
        self._token = session.liveliness().declare_token(keys.alive(SOURCE_SERVICE[kind], self.source_id))
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._republish, name=f"notice:{kind}", daemon=True)
        self._thread.start()

    def publish(self, data: bytes, *, version: int, arch: str, object_set: str, num_classes: int) -> WeightsNotice:
        """Make `data` the latest weights (version must grow) and announce it."""
        weights = Weights.build(
            data,
            kind=self.kind,
            version=version,
            arch=arch,
            object_set=object_set,
            num_classes=num_classes,
            published_at=time.time(),
            sender=self.sender,
        )
        encoded = weights.encode(self.max_bytes)
        with self._lock:
            if self._latest is not None and version <= self._latest.notice.version:
                raise ValueError(f"version {version} is not newer than {self._latest.notice.version}")
            self._latest, self._encoded = weights, encoded
        self._announce()
        return weights.notice

    def latest(self) -> Weights | None:
        with self._lock:
            return self._latest

    def _announce(self) -> None:
        with self._lock:
            if self._latest is None:
                return
            notice = self._latest.notice.replace(seq=self._notice_seq)
            self._notice_seq += 1
        payload, attachment = notice.encode()
        try:
            self._notices.put(payload, attachment=attachment)
        except zenoh.ZError as error:
            log.warning("weights notice %s v%d not sent: %s", self.kind, notice.version, error)

    def _republish(self) -> None:
        while not self._stop.wait(self.republish_interval):
            self._announce()

    def _handle(self, payload: bytes, attachment: bytes) -> tuple[bytes, bytes]:
        with self._lock:
            encoded = self._encoded
        if encoded is None:
            raise NoWeightsYet(f"no {self.kind} weights published yet")
        return encoded

    def _handle_version(self, payload: bytes, attachment: bytes) -> tuple[bytes, bytes]:
        latest = self.latest()
        if latest is None:
            raise NoWeightsYet(f"no {self.kind} weights published yet")
        return latest.notice.encode()

    def stats(self) -> dict[str, Any]:
        latest = self.latest()
        return {"version": None if latest is None else latest.notice.version, **self._server.stats()}

    def close(self) -> None:
        self._stop.set()
        self._thread.join(2.0)
        self._server.close()
        self._version_server.close()
        with contextlib.suppress(Exception):
            self._notices.undeclare()
        with contextlib.suppress(Exception):
            self._token.undeclare()

    def __enter__(self) -> WeightsServer:
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()


@dataclass
class _Served:
    """What one verified reply held: the session that sent it (zid from zenoh) and its content."""

    source: str
    notice: WeightsNotice
    weights: Weights | None  # None when only the notice was asked for


class WeightsClient:
    """Follows the newest weights of one kind: reacts to notices, pulls the bytes by query.

    A background thread fetches when a notice announces another version than the one held, and
    retries every `poll_interval` while it has none; fetched weights are checked (schema, size,
    sha256, kind) before they replace the current ones. `latest()` returns (version, bytes) or
    None; `on_update(weights)` runs on the fetch thread after each new version. With
    `notices_only` the client asks ``weights/<kind>/version`` for the notice alone (no bytes):
    `version` is then the version its source confirmed, `latest()` stays None and `on_update`
    gets the WeightsNotice.

    Identity (issue 20): a version counts only when it comes in a reply from the session that
    holds the live ``alive/weights-<kind>/<zid>`` token, that session named by the replier id
    zenoh reports (``Reply.replier_id``), not by the ``sender`` a payload claims. Zenoh fills the
    replier id from the replying session's own zid; `Query.reply` has no argument to set it, and
    a router refuses a second session that opens with a zid already connected (probed on
    zenoh-python 1.10.2). Notices arrive by pub/sub, whose source zenoh does not report
    (``Sample.source_info`` is empty for an ordinary put and settable by any publisher), so a
    notice only wakes a fetch: it never sets a version. A notice that claims more than its
    source then serves is refused as ``unconfirmed``, and further fetches wait `poll_interval`
    (a flood of fake notices cannot make the client fetch without pause).

    The gate (`common.transport.versions.VersionGate`) refuses replies from sessions without a
    token, and a second live source; a source that replaced a gone one is followed even below
    the version held. The fetch asks every queryable (no consolidation) and takes the source's
    reply. `accept(weights)`, when given, runs before fetched weights replace the current ones:
    raising refuses them (for instance non-finite weights), which are counted in
    ``weights_refused`` while the previous weights stay.
    """

    def __init__(
        self,
        session: zenoh.Session,
        keys: Keys,
        kind: str,
        *,
        on_update: Callable[[Any], Any] | None = None,
        timeout: float = 10.0,
        poll_interval: float = 1.0,
        max_bytes: int = DEFAULT_MAX_BYTES,
        accept: Callable[[Weights], Any] | None = None,
        notices_only: bool = False,
    ) -> None:
        self.kind = kind
        self.on_update = on_update
        self.accept = accept
        self.notices_only = notices_only
        self.gate = VersionGate(kind)
        self.weights_refused = 0
        # (source zid, version) of the last weights `accept` refused: a refused version is not
        # fetched again (its notice is re-sent every second); the next newer one is.
        self._refused: tuple[str, int] | None = None
        self._source_service = SOURCE_SERVICE[kind]
        self.timeout = timeout
        self.poll_interval = poll_interval
        self.max_bytes = max_bytes
        self.fetches = 0
        self.fetch_failures = 0
        self.not_ready = 0  # fetches answered "nothing yet": expected while a deployment starts
        self.notices_heard = 0
        self.last_error: str | None = None
        self._session = session
        self._serve_key = keys.weights_version(kind) if notices_only else keys.weights_serve(kind)
        self._cond = threading.Condition()
        self._latest: _Served | None = None
        self._announced = -1  # the newest version a notice claimed (a claim, not a version followed)
        self._claims_lock = threading.Lock()
        self._claims: set[int] = set()  # versions notices claimed since the last fetch began
        self._wake = threading.Event()
        self._stop = threading.Event()
        self._log = RateLimitedLog(log, 5.0)
        # A source coming or going may change what to follow: fetch again.
        self._sources = MembershipWatcher(session, keys, SOURCE_SERVICE[kind],
                                          on_change=lambda joined, left: self._wake.set())
        self._notices = QueueSubscriber(
            session,
            keys.weights_notice(kind),
            WeightsNotice.decode,
            self._on_notice,
            capacity=8,
            ring=True,
            name=f"notice:{kind}",
        )
        self._thread = threading.Thread(target=self._fetch_loop, name=f"weights:{kind}", daemon=True)
        self._thread.start()

    @property
    def version(self) -> int | None:
        """The version held, as its live source served it (None before the first)."""
        with self._cond:
            return None if self._latest is None else self._latest.notice.version

    @property
    def source(self) -> str | None:
        """The zid of the session the held version came from."""
        with self._cond:
            return None if self._latest is None else self._latest.source

    def latest(self) -> tuple[int, bytes] | None:
        """(version, weight bytes) of the newest weights fetched, or None; never blocks."""
        with self._cond:
            if self._latest is None or self._latest.weights is None:
                return None
            return self._latest.notice.version, self._latest.weights.data

    def latest_weights(self) -> Weights | None:
        with self._cond:
            return None if self._latest is None else self._latest.weights

    def wait(self, min_version: int = 0, timeout: float | None = None) -> Weights | WeightsNotice | None:
        """Block until a version of at least `min_version` is held (or timeout); for startup and
        tests. Returns the Weights (the WeightsNotice with `notices_only`)."""
        deadline = None if timeout is None else time.monotonic() + timeout
        with self._cond:
            while self._latest is None or self._latest.notice.version < min_version:
                remaining = None if deadline is None else deadline - time.monotonic()
                if remaining is not None and remaining <= 0:
                    return None
                self._cond.wait(remaining)
            return self._latest.notice if self.notices_only else self._latest.weights

    def _live_sources(self) -> set[str]:
        return {id for _, id in self._sources.members(self._source_service)}

    def _on_notice(self, notice: WeightsNotice) -> None:
        # Only a hint: who sent it is unknown (see the class docstring), so it sets no version.
        if notice.kind != self.kind:
            return
        self.notices_heard += 1
        self._announced = max(self._announced, notice.version)
        if notice.version == self.version:
            return  # the source re-sending what is held
        with self._claims_lock:
            if len(self._claims) < 64:  # a flood of distinct fake claims is bounded here
                self._claims.add(notice.version)
        self._wake.set()

    def _fetch_loop(self) -> None:
        while not self._stop.is_set():
            self._wake.clear()  # before fetching: a notice during the fetch wakes the next wait
            unconfirmed = self._fetch()
            if unconfirmed:
                self._stop.wait(self.poll_interval)  # fake notices: fetch at most once per poll_interval
            # Without weights, retry every poll_interval; with them, wait for a notice or a change
            # of sources (the server re-sends its notice every second, so a lost one costs about that).
            self._wake.wait(self.poll_interval if self.version is None else None)

    def _replies(self, pending: PendingRequest) -> tuple[list[_Served], list[tuple[str, str]], list[str]]:
        """The good replies, decoded, with the zid zenoh reports for each; the undecodable ones as
        (zid, problem); and the problems of replies without any zid."""
        served, undecodable, problems = [], [], []
        for reply in pending.result():
            if not reply.ok:
                continue
            if reply.replier is None:
                problems.append("a reply without the replier id zenoh reports (no identity)")
                continue
            try:
                if self.notices_only:
                    notice, weights = WeightsNotice.decode(reply.payload, reply.attachment), None
                else:
                    weights = Weights.decode(reply.payload, reply.attachment, self.max_bytes)
                    notice = weights.notice
                if notice.kind != self.kind:
                    raise WireError(f"asked for {self.kind} weights, got {notice.kind}")
            except WireError as error:
                undecodable.append((reply.replier, str(error)))
                continue
            served.append(_Served(reply.replier, notice, weights))
        return served, undecodable, problems

    def _fetch(self) -> bool:
        """Fetch once; True when notices claimed a version the source, asked since, did not serve."""
        if self._stop.is_set():
            return False
        self.fetches += 1
        with self._claims_lock:
            claims, self._claims = self._claims, set()
        try:
            # Every server's reply, unconsolidated (zenoh would keep one of several replies on the
            # same key, and a rogue queryable could win that choice): the source's is taken.
            pending = request_async(self._session, self._serve_key, timeout=self.timeout,
                                    target=zenoh.QueryTarget.ALL, consolidation=zenoh.ConsolidationMode.NONE)
            served, undecodable, problems = self._replies(pending)
            repliers = {s.source for s in served} | {zid for zid, _ in undecodable}
            if repliers and not repliers & self._live_sources():
                # Just started: the tokens' history may still be on its way.
                self._sources.wait_for(lambda members: any(m[1] in repliers for m in members), 1.0)
            live = self._live_sources()
            # Who answered is checked before what they said: a session without a token is
            # refused (and counted) whatever its reply holds.
            for zid, problem in undecodable:
                if zid in live:
                    problems.append(problem)
                else:
                    self.gate.refuse_not_live(zid, problem)
            for other in [s for s in served if s.source not in live]:
                self.gate.offer(other.source, other.notice.version, live)  # counted as not_live
            candidates = [s for s in served if s.source in live]
            source = self.gate.source
            mine = [s for s in candidates if s.source == source] if source in live else candidates
            if not mine:
                pending.one()  # raises the RequestError of no good reply, not-ready included
                raise WireError("no reply from a live weights source: " + ("; ".join(problems[:3]) or
                                f"{len(repliers)} from sessions without a {self._source_service} token"))
            chosen = max(mine, key=lambda s: s.notice.version)
            for other in candidates:
                if other.source != chosen.source:
                    self.gate.offer(other.source, other.notice.version, live)  # counted as second_source
        except (RequestError, WireError, zenoh.ZError) as error:
            if getattr(error, "not_ready", False):
                self.not_ready += 1
            else:
                self.fetch_failures += 1
            self.last_error = str(error)
            if not self._stop.is_set():
                self._log(logging.INFO, "%s weights not fetched: %s", self.kind, error)
            return False
        unconfirmed = sorted(v for v in claims if v > chosen.notice.version)
        for claimed in unconfirmed:
            self.gate.refuse_unconfirmed(claimed, chosen.notice.version, chosen.source)
        self._take(chosen)
        return bool(unconfirmed)

    def _take(self, served: _Served) -> None:
        version = served.notice.version
        if not self.gate.offer(served.source, version, self._live_sources()):
            return
        with self._cond:
            latest = self._latest
        if latest is not None and latest.source == served.source and version <= latest.notice.version:
            return
        if self._refused == (served.source, version):
            return
        if self.accept is not None and served.weights is not None:
            try:
                self.accept(served.weights)
            except Exception as error:  # noqa: BLE001 - refused: the previous weights stay
                self._refused = (served.source, version)
                self.weights_refused += 1
                self.last_error = f"v{version} refused: {error}"[:500]
                self._log(logging.ERROR, "%s weights v%d from session %s refused, keeping v%s: %s", self.kind,
                          version, served.source, None if latest is None else latest.notice.version, error)
                return
        with self._cond:
            self._latest = served
            self._cond.notify_all()
        if self.on_update is not None:
            try:
                self.on_update(served.notice if self.notices_only else served.weights)
            except Exception:  # noqa: BLE001
                log.exception("%s weights: on_update failed", self.kind)

    def stats(self) -> dict[str, Any]:
        return {
            "version": self.version,
            "source": self.source,
            "announced": self._announced,
            "notices_heard": self.notices_heard,
            "fetches": self.fetches,
            "fetch_failures": self.fetch_failures,
            "not_ready": self.not_ready,
            "notices_rejected": self._notices.rejected,
            "weights_refused": self.weights_refused,
            "gate": self.gate.stats(),
        }

    def close(self) -> None:
        self._stop.set()
        self._wake.set()
        self._notices.close()
        self._sources.close()
        self._thread.join(2.0)  # a fetch in flight ends with the session; the thread is a daemon

    def __enter__(self) -> WeightsClient:
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()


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
