"""The key expressions of tandem's Zenoh traffic, all under ``tandem/<run>/``, and their checks.

A key is made of chunks separated by '/'; the run name, a service, an id and a control name each
become one chunk, so none may hold '/' or a character Zenoh gives a meaning to (wildcards '*',
'$', '?', '#', '@') or white space. Which message travels on which key is said beside each key.
"""

from __future__ import annotations

from common.transport.codec import MAX_ID_LENGTH, WireError

WEIGHT_KINDS = ("explorer", "discriminator")
_FORBIDDEN_KEY_CHARS = set("/*$?#@ \t\r\n")


def check_key_chunk(value: str, what: str) -> str:
    if not isinstance(value, str) or not value:
        raise WireError(f"{what} must be a non-empty string, got {value!r}")
    if len(value) > MAX_ID_LENGTH:
        raise WireError(f"{what} is longer than {MAX_ID_LENGTH} characters: {value[:40]!r}...")
    bad = sorted(set(value) & _FORBIDDEN_KEY_CHARS)
    if bad:
        raise WireError(f"{what} {value!r} contains characters not allowed in a key chunk: {bad}")
    return value


class Keys:
    """Every key expression of one run, all under ``tandem/<run>/``.

    >>> keys = Keys("demo")
    >>> keys.grids, keys.weights_notice("explorer"), keys.alive("actor", "3")
    ('tandem/demo/data/grids', 'tandem/demo/weights/explorer/notice', 'tandem/demo/alive/actor/3')
    """

    def __init__(self, run: str = "default") -> None:
        self.run = check_key_chunk(run, "run name")
        self.prefix = f"tandem/{run}"
        self.grids = f"{self.prefix}/data/grids"  # GridBatch, actor -> buffer
        self.segments = f"{self.prefix}/data/segments"  # Segment, actor -> buffer
        self.buffer_sample = f"{self.prefix}/buffer/sample"  # queryable: SampleRequest -> SampleReply
        self.buffer_segments = f"{self.prefix}/buffer/segments"  # queryable: SegmentRequest -> SegmentReply
        self.metrics_all = f"{self.prefix}/metrics/**"
        self.alive_all = f"{self.prefix}/alive/**"
        self.control_all = f"{self.prefix}/control/**"

    def weights_notice(self, kind: str) -> str:
        """Small WeightsNotice messages: the latest version of `kind`."""
        return f"{self.prefix}/weights/{check_weight_kind(kind)}/notice"

    def weights_serve(self, kind: str) -> str:
        """The queryable that answers with the latest Weights of `kind`."""
        return f"{self.prefix}/weights/{check_weight_kind(kind)}/serve"

    def weights_version(self, kind: str) -> str:
        """The queryable that answers with the latest WeightsNotice of `kind` alone: the version,
        confirmed by the session that serves it, for those that need no weights."""
        return f"{self.prefix}/weights/{check_weight_kind(kind)}/version"

    def metrics(self, service: str, id: str) -> str:
        return f"{self.prefix}/metrics/{check_key_chunk(service, 'service')}/{check_key_chunk(id, 'id')}"

    def alive(self, service: str, id: str) -> str:
        return f"{self.prefix}/alive/{check_key_chunk(service, 'service')}/{check_key_chunk(id, 'id')}"

    def alive_of(self, service: str) -> str:
        return f"{self.prefix}/alive/{check_key_chunk(service, 'service')}/*"

    def control(self, what: str) -> str:
        return f"{self.prefix}/control/{check_key_chunk(what, 'control name')}"

    # The robot driver protocol (messages in common.transport.driver_wire), one driver per name:
    # `tandem robot run` queries them, a driver (`tandem robot serve-sim`, a real arm's) serves them.
    def robot_command(self, driver: str) -> str:
        """Queryable: TrialStart -> TrialReady and MoveCommand -> MoveReply, served in order."""
        return f"{self.prefix}/robot/{check_key_chunk(driver, 'driver name')}/command"

    def robot_heartbeat(self, driver: str) -> str:
        """Queryable: Heartbeat -> DriverStatus."""
        return f"{self.prefix}/robot/{check_key_chunk(driver, 'driver name')}/heartbeat"

    def robot_stop(self, driver: str) -> str:
        """Queryable: EmergencyStop -> StopAck, apart from the commands so it never waits behind a move."""
        return f"{self.prefix}/robot/{check_key_chunk(driver, 'driver name')}/stop"

    def _parse_two(self, key: str, section: str) -> tuple[str, str] | None:
        head = f"{self.prefix}/{section}/"
        key = str(key)
        if not key.startswith(head):
            return None
        rest = key[len(head) :].split("/")
        if len(rest) != 2 or not rest[0] or not rest[1]:
            return None
        return rest[0], rest[1]

    def parse_alive(self, key: str) -> tuple[str, str] | None:
        """(service, id) of an alive/<service>/<id> key, or None for any other key."""
        return self._parse_two(key, "alive")

    def __repr__(self) -> str:
        return f"Keys({self.run!r})"


def check_weight_kind(kind: str) -> str:
    if kind not in WEIGHT_KINDS:
        raise WireError(f"weights kind must be one of {WEIGHT_KINDS}, got {kind!r}")
    return kind
