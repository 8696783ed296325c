"""The messages of tandem's training traffic, each declared once by its fields.

Every message is a dataclass with ``encode() -> (payload, attachment)`` and a classmethod
``decode(payload, attachment) -> message``, both generic (`common.transport.record`): the fields
below say what each is on the wire (`common.transport.fields`), and what a message adds is a rule
over several of its fields, where it needs one. Decoding validates everything before building a
message and raises `WireError` naming what is wrong. Grids are checked by the one grid check,
`common.sim.grid.as_grid_batch`, when decoded; encode() converts arrays to their dtypes
(refusing lossy casts) and trusts the sender's own grids.

The keys they travel on are `common.transport.keys.Keys`. The robot driver protocol's messages
live in `common.transport.driver_wire`; what each service may say in its `Metrics` is declared in
`common.transport.metrics_schema`, one record per service.
"""

from __future__ import annotations

import hashlib
import time
from dataclasses import dataclass, field
from typing import Any, ClassVar

import numpy as np

from common.sim.grid import GRID_SHAPE, NUM_MOVES
from common.transport import metrics_schema
from common.transport.codec import DEFAULT_MAX_BYTES, MAX_ID_LENGTH, MAX_VERSION, WireError
from common.transport.fields import (
    DISCRIMINATOR_VIEW,
    EXPLORER_VIEW,
    Array,
    Blob,
    Dim,
    Float,
    Inline,
    Int,
    JsonDict,
    MessageList,
    Str,
    wire,
)
from common.transport.keys import WEIGHT_KINDS, check_key_chunk
from common.transport.record import Message, WireRecord

SPLITS = ("train", "holdout")
REPLY_STATUSES = ("ok", "not_ready", "empty", "error")
NO_TEACHER = -1  # Segment.teacher_actions where no teacher move was asked

# Sane bounds of a PPO segment's numbers: the paper's reward is 0 or 1, so a value (a discounted
# return) stays within REWARD_BOUND / (1 - gamma); a sampled move of log-probability below
# LOGPROB_MIN (a chance of e**-100) is never drawn. Anything outside is corrupt or hostile: one
# reward of 3e38 turned a learner's weights to NaN.
REWARD_BOUND = 100.0
VALUE_BOUND = 1e4
LOGPROB_MIN = -100.0
_LOGPROB_SLACK = 1e-4  # float32 log-softmax of a sure move may come out a hair above 0

# Field kinds several messages share.
_VERSION = Int(0, MAX_VERSION)
_NUM_CLASSES = Int(1, 32767)  # labels travel as int16
_OBJECT_SET = Str(max_len=1024)
_SPLIT = Str(max_len=32, choices=SPLITS)
_STATUS = Str(max_len=32, choices=REPLY_STATUSES)
_STATUS_MESSAGE = Str(max_len=2000, truncate=True)  # the why of a refusal, cut rather than refused
_COUNT = Int(0)
_NAME = Str(max_len=MAX_ID_LENGTH, allow_empty=False)


def _check_labels(labels: np.ndarray, num_classes: int, schema: str) -> None:
    if labels.size and (labels.min() < 0 or labels.max() >= num_classes):
        raise WireError(f"{schema}: labels must be in [0, {num_classes}); found [{labels.min()}, {labels.max()}]")


def _check_status_carries(status: str, count: int, what: str, schema: str) -> None:
    """status 'ok' carries at least one `what`; a refusal carries none and says why."""
    if status == "ok" and count == 0:
        raise WireError(f"{schema}: status 'ok' needs at least one {what}")
    if status != "ok" and count != 0:
        raise WireError(f"{schema}: status {status!r} carries no {what}s")


def episode_id(actor_id: str, counter: int) -> int:
    """A globally unique int64 episode id: 32 bits of a hash of `actor_id`, 31 bits of counter.

    Unique as long as actor ids do not collide in their hash (1 in ~4e9 per pair) and one actor
    runs fewer than 2**31 episodes.
    """
    digest = hashlib.blake2b(actor_id.encode("utf-8"), digest_size=4).digest()
    high = int.from_bytes(digest, "big") & 0x7FFFFFFF
    return (high << 31) | (int(counter) & 0x7FFFFFFF)


@dataclass(kw_only=True, eq=False)
class GridBatch(Message):
    """Labelled grids for the discriminator, actor -> buffer.

    grids (N, 1, 60, 60) uint8 in the discriminator's view (no marker: values 0, 127, 255);
    labels (N,) int16 in [0, num_classes); episode_ids (N,) int64, globally unique (see
    `episode_id`); step_indices (N,) int32 >= 0; episode_end (N,) bool, True on the last grid of
    an episode. explorer_version and discriminator_version are the weights that produced them.
    """

    SCHEMA: ClassVar[str] = "tandem.GridBatch"
    num_classes: int = wire(_NUM_CLASSES)
    object_set: str = wire(_OBJECT_SET, default="reference")
    explorer_version: int = wire(_VERSION, default=0)
    discriminator_version: int = wire(_VERSION, default=0)
    grids: np.ndarray = wire(Array("uint8", ("N", *GRID_SHAPE), grids=DISCRIMINATOR_VIEW))
    labels: np.ndarray = wire(Array("int16", ("N",)))
    episode_ids: np.ndarray = wire(Array("int64", ("N",)))
    step_indices: np.ndarray = wire(Array("int32", ("N",), lo=0))
    episode_end: np.ndarray = wire(Array("bool", ("N",)))

    def __len__(self) -> int:
        return int(np.shape(self.grids)[0])

    @classmethod
    def validate(cls, values: dict[str, Any], schema: str, decoded: bool) -> None:
        _check_labels(values["labels"], values["num_classes"], schema)


_STEPS = Dim("T", at_least=1)
_ENVS = Dim("E", at_least=1)


@dataclass(kw_only=True, eq=False)
class Segment(Message):
    """A PPO rollout segment of E envs x T steps, actor -> buffer -> explorer learner: the one
    record of it from the actor's loop (common.training.actor_core) to the PPO update
    (common.training.ppo, whose docstring gives the time-major conventions), in process too.

    obs (T, E, 1, 60, 60) uint8 in the explorer's view (with the marker), T, E >= 1; actions
    (T, E) int8 in [0, 4) (moves), or [0, 4 + N) for an all-in-one explorer of N objects (the
    explorer learner refuses actions its own network does not have); logprobs, values, rewards
    (T, E) float32, finite (logprobs <= 0); dones (T, E) bool, True where the step ended an
    episode; bootstrap_values (E,) float32 is the value of the obs after the last step and
    bootstrap_dones (E,) bool whether that obs starts a new episode. teacher_actions (T, E) int8
    is the kickstarting teacher's move in each obs (ppo.teacher), -1 where none was asked
    (NO_TEACHER); None means none throughout.
    """

    SCHEMA: ClassVar[str] = "tandem.Segment"
    explorer_version: int = wire(_VERSION, default=0)
    discriminator_version: int = wire(_VERSION, default=0)
    obs: np.ndarray = wire(Array("uint8", (_STEPS, _ENVS, *GRID_SHAPE), grids=EXPLORER_VIEW))
    actions: np.ndarray = wire(Array("int8", ("T", "E"), lo=0))
    logprobs: np.ndarray = wire(Array("float32", ("T", "E"), finite=True, lo=LOGPROB_MIN, hi=_LOGPROB_SLACK,
                                      range_text=f"in [{LOGPROB_MIN}, 0]"))
    values: np.ndarray = wire(Array("float32", ("T", "E"), finite=True, magnitude=VALUE_BOUND))
    rewards: np.ndarray = wire(Array("float32", ("T", "E"), finite=True, magnitude=REWARD_BOUND))
    dones: np.ndarray = wire(Array("bool", ("T", "E")))
    bootstrap_values: np.ndarray = wire(Array("float32", ("E",), finite=True, magnitude=VALUE_BOUND))
    bootstrap_dones: np.ndarray = wire(Array("bool", ("E",)))
    teacher_actions: np.ndarray | None = wire(
        Array("int8", ("T", "E"), lo=NO_TEACHER, hi=NUM_MOVES - 1, fill=NO_TEACHER,
              range_text=f"moves in [0, {NUM_MOVES}) or -1 for none"),
        default=None)

    @property
    def num_steps(self) -> int:
        return int(np.shape(self.obs)[0])

    @property
    def num_envs(self) -> int:
        return int(np.shape(self.obs)[1])

    @property
    def num_samples(self) -> int:
        """Env steps it holds, T x E: what a PPO update and the segment queues count."""
        return self.num_steps * self.num_envs


@dataclass(kw_only=True)
class SampleRequest(Message):
    """Discriminator learner -> buffer: `batch_size` grids from `split`, drawn with `seed`."""

    SCHEMA: ClassVar[str] = "tandem.SampleRequest"
    MAX_BATCH: ClassVar[int] = 1 << 16
    batch_size: int = wire(Int(1, MAX_BATCH))
    split: str = wire(_SPLIT, default="train")
    seed: int | None = wire(Int(0, optional=True), default=None)


@dataclass(kw_only=True, eq=False)
class SampleReply(Message):
    """Buffer -> discriminator learner: grids (N, 1, 60, 60) uint8 and labels (N,) int16.

    The one record of a sampled batch: `GridStore.sample` returns it, the buffer sends it, the
    learners (service and in-process) train on it as it is.

    status 'ok' carries N >= 1 grids; 'not_ready' (buffer below min_size_to_sample or the
    sample/insert ratio says wait), 'empty' and 'error' carry none and say why in `message`.
    buffer_size and holdout_size are the buffer's counts when it replied. The grids and labels
    come from the grid store, which checked them on insert: their values are checked again where
    they cross the next trust boundary, on decode.
    """

    SCHEMA: ClassVar[str] = "tandem.SampleReply"
    # The reply's header has always carried GridBatch's two versions, as zeros: they stay on the
    # wire so that the bytes, and receivers of the older code, stay as they were.
    WIRE_CONSTANTS: ClassVar[tuple[tuple[str, Any], ...]] = (("explorer_version", 0), ("discriminator_version", 0))
    status: str = wire(_STATUS, default="ok")
    message: str = wire(_STATUS_MESSAGE, default="")
    buffer_size: int = wire(_COUNT, default=0)
    holdout_size: int = wire(_COUNT, default=0)
    inserted_total: int = wire(_COUNT, default=0)
    split: str = wire(_SPLIT, default="train")
    num_classes: int = wire(_NUM_CLASSES)
    object_set: str = wire(_OBJECT_SET, default="reference")
    grids: np.ndarray = wire(Array("uint8", ("N", *GRID_SHAPE), grids=DISCRIMINATOR_VIEW))
    labels: np.ndarray = wire(Array("int16", ("N",)))

    @classmethod
    def refusal(cls, status: str, message: str, num_classes: int = 1, **fields: Any) -> SampleReply:
        """A reply with no grids: not_ready, empty or error."""
        return cls(
            grids=np.zeros((0, *GRID_SHAPE), np.uint8),
            labels=np.zeros(0, np.int16),
            num_classes=num_classes,
            status=status,
            message=message,
            **fields,
        )

    def __len__(self) -> int:
        return int(np.shape(self.grids)[0])

    @classmethod
    def validate(cls, values: dict[str, Any], schema: str, decoded: bool) -> None:
        _check_status_carries(values["status"], values["grids"].shape[0], "grid", schema)
        if decoded:
            _check_labels(values["labels"], values["num_classes"], schema)


@dataclass(kw_only=True)
class SegmentRequest(Message):
    """Explorer learner -> buffer: up to `max_segments` segments no older than min_explorer_version."""

    SCHEMA: ClassVar[str] = "tandem.SegmentRequest"
    max_segments: int = wire(Int(1, 4096), default=1)
    min_explorer_version: int = wire(_COUNT, default=0)


@dataclass(kw_only=True, eq=False)
class SegmentReply(Message):
    """Buffer -> explorer learner: zero or more Segments (each keeps its sender, seq, versions).

    status 'ok' carries at least one segment; 'not_ready'/'empty'/'error' none.
    dropped_stale counts segments the buffer dropped for policy lag since its last reply.
    """

    SCHEMA: ClassVar[str] = "tandem.SegmentReply"
    status: str = wire(_STATUS, default="ok")
    message: str = wire(_STATUS_MESSAGE, default="")
    queued: int = wire(_COUNT, default=0)
    dropped_stale: int = wire(_COUNT, default=0)
    segments: list[Segment] = wire(MessageList(Segment), default_factory=list)

    @classmethod
    def validate_header(cls, values: dict[str, Any], schema: str) -> None:
        _check_status_carries(values["status"], len(values["segments"]), "segment", schema)


def _check_sha256(value: str, name: str, schema: str) -> None:
    if len(value) != 64 or any(c not in "0123456789abcdef" for c in value):
        raise WireError(f"{schema}: {name} must be 64 lowercase hex digits, got {value[:70]!r}")


@dataclass(kw_only=True, eq=True)
class WeightsNotice(Message):
    """The latest weights of one kind: small, published on every update and periodically."""

    SCHEMA: ClassVar[str] = "tandem.WeightsNotice"
    kind: str = wire(Str(max_len=64, choices=WEIGHT_KINDS))
    version: int = wire(_VERSION)
    arch: str = wire(Str(max_len=256))
    object_set: str = wire(_OBJECT_SET)
    num_classes: int = wire(_COUNT)
    nbytes: int = wire(_COUNT)
    sha256: str = wire(Str(max_len=64, check=_check_sha256))
    published_at: float = wire(Float(lo=0.0), default=0.0)  # time.time() of publication (WeightsServer stamps it)

    @classmethod
    def for_bytes(cls, weights: bytes, **fields: Any) -> WeightsNotice:
        """A notice describing `weights` (nbytes and sha256 computed here)."""
        return cls(nbytes=len(weights), sha256=hashlib.sha256(weights).hexdigest(), **fields)


@dataclass(kw_only=True, eq=False)
class Weights(WireRecord):
    """Weight bytes (opaque here: checkpoint.state_dict_to_bytes) with their notice, whose header
    entries (sender and seq among them) are the message's own.

    Both sides verify that the bytes are `notice.nbytes` long and match the notice's sha256.
    """

    SCHEMA: ClassVar[str] = "tandem.Weights"
    notice: WeightsNotice = wire(Inline(WeightsNotice))
    data: bytes = wire(Blob())

    @classmethod
    def build(cls, data: bytes, **notice_fields: Any) -> Weights:
        data = bytes(data)
        return cls(notice=WeightsNotice.for_bytes(data, **notice_fields), data=data)

    @classmethod
    def validate(cls, values: dict[str, Any], schema: str, decoded: bool) -> None:
        data, notice = values["data"], values["notice"]
        what = "payload" if decoded else "data"
        if len(data) != notice.nbytes:
            raise WireError(f"{schema}: {what} has {len(data)} bytes, the notice says {notice.nbytes}")
        if hashlib.sha256(data).hexdigest() != notice.sha256:
            raise WireError(f"{schema}: {what} does not match the notice's sha256 {notice.sha256[:12]}...")


@dataclass(kw_only=True)
class Metrics(Message):
    """One service's metrics: a JSON dict of the fields its record in `metrics_schema` declares.

    NaN and infinity are sent as null. The payload is the JSON (service, id, time, fields);
    the attachment is the usual small header. Encoding refuses a field the service's record does
    not declare, or one of the wrong type (and a service without a record beyond the common
    fields). Decoding keeps the fields that follow the record and leaves out the others, each
    named in `problems` (not on the wire), for the reader to log and count: one odd field does
    not cost the whole message. A message sent without a sender is sent as "<service>/<id>".
    """

    SCHEMA: ClassVar[str] = "tandem.Metrics"
    MAX_BODY_BYTES: ClassVar[int] = 1024 * 1024
    service: str = wire(_NAME, body=True)
    id: str = wire(_NAME, body=True)
    time: float = wire(Float(), body=True, default_factory=time.time)
    fields: dict[str, Any] = wire(JsonDict(), body=True, default_factory=dict)
    problems: tuple[str, ...] = ()  # what decoding left out, and why

    def encode(self, max_bytes: int = DEFAULT_MAX_BYTES) -> tuple[bytes, bytes]:
        if not self.sender:
            return self.replace(sender=f"{self.service}/{self.id}").encode(max_bytes)
        return super().encode(max_bytes)

    @classmethod
    def validate(cls, values: dict[str, Any], schema: str, decoded: bool) -> None:
        service = values["service"]
        fields, problems = metrics_schema.record_of(service).check(values["fields"])
        if not decoded:
            if problems:
                raise WireError(f"{schema}: {service} metrics: " + "; ".join(problems))
            return
        if service not in metrics_schema.RECORDS:
            problems.insert(0, f"service {service!r} has no declared metrics record (only the common fields count)")
        values["fields"], values["problems"] = fields, tuple(problems)


def _check_control_name(value: str, name: str, schema: str) -> None:
    check_key_chunk(value, "control name")  # it names the key it travels on: control/<what>


@dataclass(kw_only=True)
class Control(Message):
    """A control message on control/<what>, e.g. the schedule phase: a small JSON dict."""

    SCHEMA: ClassVar[str] = "tandem.Control"
    what: str = wire(Str(max_len=MAX_ID_LENGTH, allow_empty=False, check=_check_control_name))
    time: float = wire(Float(), default_factory=time.time)
    data: dict[str, Any] = wire(JsonDict(), default_factory=dict)
