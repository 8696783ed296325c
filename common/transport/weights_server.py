"""The serving side of weights: `WeightsServer` publishes a small notice (again every second, so
late joiners and lost notices heal) and serves the bytes from a queryable; its receivers are
`common.transport.weights_client.WeightsClient` (see ``../shared/notes/zenoh.md``).
"""

from __future__ import annotations

import contextlib
import logging
import threading
import time
from typing import Any

import zenoh

from common.transport.message_limit import receive_limit
from common.transport.pubsub import notice_publisher
from common.transport.query import NotReady, QueryServer
from common.transport.versions import SOURCE_SERVICE
from common.transport.codec import DEFAULT_MAX_BYTES
from common.transport.keys import Keys
from common.transport.messages import Weights, WeightsNotice

log = logging.getLogger("tandem.transport")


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
