"""Network checkpoints: weights plus the metadata needed to rebuild and to refuse the wrong one.

A checkpoint is one `.pt` file written by `torch.save`, holding only plain containers, strings,
numbers and tensors so that it loads with `torch.load(weights_only=True)` (no pickled classes, so
loading a file cannot run code):

    {"meta": CheckpointMeta as a dict, "state_dict": {name: tensor},
     "optimizer": optimizer.state_dict() (optional), "extra_state": anything plain (optional)}

Beside it, `<name>.json` repeats the metadata for people and scripts that do not want torch. The
`.pt` is the authority; the sidecar is never read back by the loaders.

Loading checks the metadata against what the caller expects (kind, architecture, object set, its
fingerprint, number of classes) before touching the weights, because a discriminator trained on
another object set loads without a shape error whenever the set has as many objects, and would
then silently name the wrong objects.

Generations: `save_checkpoint(..., keep=n)` keeps the n newest checkpoints of one path,
``<name>.pt`` the newest and ``<name>.1.pt`` ... ``<name>.<n-1>.pt`` the older ones (sidecars
``<name>.1.json`` ...), so that a newest one that cannot be read (a disk that lost its tail)
leaves one to resume from (`checkpoint_generations`). A file that cannot be read at all raises
`UnreadableCheckpoint`, unlike a readable checkpoint of another kind or object set, which is
somebody's and is refused as it is.
"""

from __future__ import annotations

import dataclasses
import io
import json
import math
import os
import pickle
import shutil
import zipfile
from dataclasses import dataclass, field
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

import torch
from torch import nn

from common.files import write_atomically
from common.nets.networks import ARCHITECTURES, KINDS, build_network, resolve_device

FORMAT_VERSION = 1


class CheckpointError(ValueError):
    """A checkpoint is unreadable, malformed, or not the one the caller asked for."""


class UnreadableCheckpoint(CheckpointError):
    """The file is no readable checkpoint at all (truncated, corrupt, another format): a learner
    sets it aside and resumes from an older generation. A readable checkpoint of another kind,
    architecture or object set raises the plain CheckpointError instead: it is refused, not moved."""


@dataclass
class CheckpointMeta:
    kind: str  # "discriminator" | "explorer"
    arch: str
    object_set: str  # e.g. "reference", "generated:1:10"
    object_fingerprint: str
    num_classes: int
    version: int  # weight version (monotonic, set by learners)
    steps: int  # env steps / samples seen at save time
    format_version: int = FORMAT_VERSION
    created: str = ""  # ISO time; filled in at save time when empty
    extra: dict = field(default_factory=dict)  # free-form, JSON-serialisable (metrics, config)
    # Explorers only: prediction actions beside the 4 moves (an all-in-one explorer's, one per
    # object; 0 for every other explorer and for checkpoints written before the field existed).
    predictions: int = 0
    # Discriminators only: the softmax temperature its probabilities are read at (logits / T).
    # Learners write 1; `tandem temperature` fits one on held-out episodes so that confidence means
    # what it says where the stop rule reads it (1 for checkpoints written before the field existed).
    temperature: float = 1.0

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, data: Any, source: str = "checkpoint") -> "CheckpointMeta":
        """Rebuild from a stored dict, with a CheckpointError naming any missing or mistyped field."""
        if not isinstance(data, dict):
            raise CheckpointError(f"{source}: metadata is a {type(data).__name__}, not a dict")
        values: dict[str, Any] = {}
        for f in dataclasses.fields(cls):
            if f.name not in data:
                if f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING:
                    raise CheckpointError(f"{source}: metadata lacks the field '{f.name}'")
                continue
            values[f.name] = data[f.name]
        meta = cls(**values)
        _check_meta_types(meta, source)
        return meta


_META_TYPES: dict[str, type] = {
    "kind": str,
    "arch": str,
    "object_set": str,
    "object_fingerprint": str,
    "num_classes": int,
    "version": int,
    "steps": int,
    "format_version": int,
    "created": str,
    "extra": dict,
    "predictions": int,
    "temperature": float,
}


def _check_meta_types(meta: CheckpointMeta, source: str) -> None:
    for name, expected_type in _META_TYPES.items():
        value = getattr(meta, name)
        if not isinstance(value, expected_type) or (expected_type is int and isinstance(value, bool)):
            raise CheckpointError(
                f"{source}: metadata field '{name}' must be {expected_type.__name__}, found {value!r}"
            )
    if meta.kind not in KINDS:
        raise CheckpointError(f"{source}: unknown kind {meta.kind!r}; known: {', '.join(KINDS)}")
    if meta.arch not in ARCHITECTURES:
        raise CheckpointError(f"{source}: unknown arch {meta.arch!r}; known: {', '.join(ARCHITECTURES)}")
    if meta.num_classes < 1:
        raise CheckpointError(f"{source}: num_classes must be positive, found {meta.num_classes}")
    if not (math.isfinite(meta.temperature) and meta.temperature > 0):
        raise CheckpointError(f"{source}: temperature must be a positive finite number, found {meta.temperature}")
    if meta.format_version > FORMAT_VERSION:
        raise CheckpointError(
            f"{source}: format_version {meta.format_version} is newer than this code's {FORMAT_VERSION}; "
            "update tandem to read it"
        )
    if meta.format_version < 1:
        raise CheckpointError(f"{source}: invalid format_version {meta.format_version}")
    if meta.predictions < 0 or (meta.predictions and meta.kind != "explorer"):
        raise CheckpointError(f"{source}: predictions must be 0, or positive for an explorer; found "
                              f"{meta.predictions} for a {meta.kind}")


def _check_plain(value: Any, where: str) -> None:
    """extra_state must load under weights_only=True: plain containers, scalars, strings, tensors."""
    if value is None or isinstance(value, (bool, int, float, str, bytes, torch.Tensor)):
        return
    if isinstance(value, (list, tuple)):
        for index, item in enumerate(value):
            _check_plain(item, f"{where}[{index}]")
        return
    if isinstance(value, dict):
        for key, item in value.items():
            if not isinstance(key, (str, int)):
                raise CheckpointError(f"{where}: dict key {key!r} must be str or int")
            _check_plain(item, f"{where}[{key!r}]")
        return
    raise CheckpointError(
        f"{where}: {type(value).__module__}.{type(value).__name__} cannot be stored in a checkpoint "
        "(it would not load with weights_only=True); convert it to a tensor, list or dict"
    )


def _cpu_state_dict(module: nn.Module) -> dict[str, torch.Tensor]:
    # CPU copies so that a checkpoint written on a GPU machine loads anywhere without map_location.
    return {name: tensor.detach().cpu() for name, tensor in module.state_dict().items()}


def write_json_atomically(path: str | os.PathLike, data: Any) -> None:
    """`data` as JSON at `path`, which readers see whole or not at all (a learner's small state
    files: published versions, the schedule)."""
    write_atomically(path, json.dumps(data, indent=2) + "\n")


def published_version_of(data: Any) -> int:
    """The version in what `write_json_atomically(path, {"version": v, ...})` wrote (a learner's
    ``<kind>_published.json``); ValueError when it holds no positive whole version."""
    version = data.get("version") if isinstance(data, dict) else None
    if not isinstance(version, int) or isinstance(version, bool) or version < 1:
        raise ValueError(f"no positive whole 'version' in {str(data)[:80]!r}")
    return version


def _check_module_matches(module: nn.Module, kind: Any, arch: Any, num_classes: Any, source: str,
                          predictions: int = 0) -> None:
    """Compare what a module says it is with a checkpoint's metadata."""
    for name, found in (("kind", kind), ("arch", arch), ("predictions", predictions)):
        own = getattr(module, name, None)
        if own is not None and own != found:
            raise CheckpointError(f"{source}: {name} mismatch: module is {own!r}, checkpoint has {found!r}")
    own_classes = getattr(module, "num_classes", None)  # None for explorers: any set size fits
    if own_classes is not None and own_classes != num_classes:
        raise CheckpointError(
            f"{source}: num_classes mismatch: module has {own_classes!r}, checkpoint has {num_classes!r}"
        )


def checkpoint_generations(path: str | os.PathLike, keep: int) -> list[Path]:
    """The paths of `keep` generations of the checkpoint `path`, newest first:
    ``explorer.pt``, ``explorer.1.pt``, ``explorer.2.pt`` for keep=3."""
    path = Path(path)
    return [path] + [path.with_name(f"{path.stem}.{n}{path.suffix}") for n in range(1, keep)]


def _copy_over(source: Path, target: Path) -> None:
    """`target` becomes a copy of `source` (a hard link where the file system allows one: no
    bytes copied, and the next atomic write of `source` gives `source` a new file, not this one)."""
    temporary = target.with_name(f".{target.name}.link-{os.getpid()}")
    temporary.unlink(missing_ok=True)
    try:
        os.link(source, temporary)
    except OSError:
        shutil.copyfile(source, temporary)
    os.replace(temporary, target)


def _rotate_generations(path: Path, keep: int) -> None:
    """Before a new checkpoint replaces `path`: every older generation moves one step back (the
    oldest is dropped) and `path` is copied to generation 1. `path` itself stays in place
    throughout, so a crash at any point leaves a checkpoint to resume from."""
    generations = checkpoint_generations(path, keep)
    for older, newer in zip(reversed(generations[1:]), reversed(generations[:-1])):
        for suffix in (path.suffix, ".json"):
            source, target = newer.with_suffix(suffix), older.with_suffix(suffix)
            if not source.is_file():
                continue
            if newer == path:
                _copy_over(source, target)
            else:
                os.replace(source, target)


def save_checkpoint(
    path: str | os.PathLike,
    module: nn.Module,
    meta: CheckpointMeta,
    optimizer: torch.optim.Optimizer | None = None,
    extra_state: Any = None,
    keep: int = 1,
) -> Path:
    """Write `path` (the .pt) and `path.with_suffix('.json')` (the metadata), each atomically.

    `meta.created` is set to the current UTC time when empty; `meta.extra` must be
    JSON-serialisable and is stored as its JSON round trip, so that the .pt and the sidecar agree.
    With `keep` > 1 the checkpoint already at `path` becomes ``<name>.1.pt`` first, and so on back
    to ``<name>.<keep-1>.pt`` (`checkpoint_generations`). Returns the .pt path.
    """
    path = Path(path)
    if path.suffix == ".json":
        raise CheckpointError(f"{path}: a checkpoint path must not end in .json (that is the sidecar's name)")
    if not isinstance(meta, CheckpointMeta):
        raise CheckpointError(f"meta must be a CheckpointMeta, got {type(meta).__name__}")
    try:
        extra = json.loads(json.dumps(meta.extra))
    except (TypeError, ValueError) as error:
        raise CheckpointError(f"{path}: meta.extra is not JSON-serialisable: {error}") from error
    created = meta.created or datetime.now(timezone.utc).isoformat(timespec="seconds")
    meta = dataclasses.replace(meta, created=created, extra=extra)
    _check_meta_types(meta, str(path))
    _check_module_matches(module, meta.kind, meta.arch, meta.num_classes, f"saving {path}", meta.predictions)
    if extra_state is not None:
        _check_plain(extra_state, "extra_state")
    if keep < 1:
        raise CheckpointError(f"{path}: keep must be at least 1 (the checkpoint itself), got {keep}")

    payload: dict[str, Any] = {"meta": meta.to_dict(), "state_dict": _cpu_state_dict(module)}
    if optimizer is not None:
        payload["optimizer"] = optimizer.state_dict()
    if extra_state is not None:
        payload["extra_state"] = extra_state

    if keep > 1:
        _rotate_generations(path, keep)
    write_atomically(path, lambda handle: torch.save(payload, handle))
    write_atomically(path.with_suffix(".json"), json.dumps(meta.to_dict(), indent=2, sort_keys=True) + "\n")
    return path


def _first_line(error: BaseException) -> str:
    # torch's weights_only errors run to a page and advise weights_only=False, which we never want.
    lines = str(error).strip().splitlines()
    return f"{type(error).__name__}: {lines[0][:300] if lines else ''}"


def _load_payload(path: Path, map_location: Any) -> dict[str, Any]:
    if not path.exists():
        raise FileNotFoundError(f"no checkpoint at {path}")
    try:
        payload = torch.load(path, map_location=map_location, weights_only=True)
    except (RuntimeError, pickle.UnpicklingError, EOFError, zipfile.BadZipFile, OSError, ValueError,
            AttributeError, KeyError, TypeError, IndexError) as error:
        # torch.load reports a corrupt or foreign file through many exception types.
        raise UnreadableCheckpoint(f"{path} is not a readable tandem checkpoint: {_first_line(error)}") from error
    if not isinstance(payload, dict) or "meta" not in payload or "state_dict" not in payload:
        found = sorted(payload) if isinstance(payload, dict) else type(payload).__name__
        raise UnreadableCheckpoint(f"{path} is not a tandem checkpoint: expected keys 'meta' and 'state_dict', found {found}")
    if not isinstance(payload["state_dict"], dict) or not all(
        isinstance(v, torch.Tensor) for v in payload["state_dict"].values()
    ):
        raise UnreadableCheckpoint(f"{path}: 'state_dict' is not a mapping of names to tensors")
    return payload


def _check_expected(meta: CheckpointMeta, source: str, **expected: Any) -> None:
    for name, want in expected.items():
        if want is None:
            continue
        found = getattr(meta, name)
        if found != want:
            why = ""
            if name == "object_fingerprint":
                # Same set name, other polygons: e.g. a model trained before the reference set moved
                # to the authors' object frame. Its weights describe objects that are not these.
                why = (f" (it was trained on other polygons for object set {meta.object_set!r}, such as the "
                       "reference set before it moved to the authors' frame; retrain it)")
            raise CheckpointError(f"{source}: {name} mismatch: expected {want!r}, found {found!r}{why}")


def check_finite(state_dict: dict[str, torch.Tensor], source: str) -> None:
    """Raise CheckpointError naming the tensors of `state_dict` that hold NaN or infinity:
    such weights are never loaded, wherever they come from (a file, the wire)."""
    bad = [name for name, tensor in state_dict.items()
           if isinstance(tensor, torch.Tensor) and tensor.is_floating_point() and not bool(torch.isfinite(tensor).all())]
    if bad:
        more = f" and {len(bad) - 5} more" if len(bad) > 5 else ""
        raise CheckpointError(f"{source}: non-finite weights (NaN or infinity) in {', '.join(bad[:5])}{more}")


def _load_weights(module: nn.Module, state_dict: dict[str, torch.Tensor], source: str, assign: bool = False) -> None:
    check_finite(state_dict, source)
    try:
        module.load_state_dict(state_dict, strict=True, assign=assign)
    except RuntimeError as error:
        what = f"{getattr(module, 'arch', '?')} {getattr(module, 'kind', type(module).__name__)}"
        raise CheckpointError(f"{source}: weights do not fit the {what}: {error}") from error


def _extras(payload: dict[str, Any]) -> dict[str, Any]:
    return {key: payload[key] for key in ("optimizer", "extra_state") if key in payload}


def _device(map_location: Any) -> torch.device:
    if isinstance(map_location, str):
        return resolve_device(map_location)
    return torch.device(map_location)


def _materialise_derived_buffers(module: nn.Module, meta: CheckpointMeta) -> None:
    """Non-persistent buffers (index tables a network computes when it is built, such as the
    window explorer's offsets) are in no state dict, so a network built on the meta device still
    lacks them after loading: take them from one built for real. Only networks that have such
    buffers pay for that build, and theirs are small."""
    missing = [name for name, buffer in module.named_buffers() if buffer.is_meta]
    if not missing:
        return
    fresh = dict(build_network(meta.kind, meta.arch, meta.num_classes, meta.predictions).named_buffers())
    for name in missing:
        owner_name, _, attribute = name.rpartition(".")
        owner = module.get_submodule(owner_name) if owner_name else module
        owner._buffers[attribute] = fresh[name]


def load_checkpoint(
    path: str | os.PathLike,
    kind: str | None = None,
    arch: str | None = None,
    object_set: str | None = None,
    object_fingerprint: str | None = None,
    num_classes: int | None = None,
    map_location: Any = "cpu",
    predictions: int | None = None,
) -> tuple[nn.Module, CheckpointMeta, dict[str, Any]]:
    """Build the network a checkpoint describes and load its weights.

    Every expectation given (not None) must match the metadata, else CheckpointError naming the
    expected and the found value. Returns (module in eval mode on `map_location` ('auto' allowed),
    metadata, {"optimizer": ..., "extra_state": ...} for those present). Learners call .train().
    """
    path = Path(path)
    device = _device(map_location)
    payload = _load_payload(path, map_location=device)
    meta = CheckpointMeta.from_dict(payload["meta"], str(path))
    _check_expected(
        meta, str(path), kind=kind, arch=arch, object_set=object_set,
        object_fingerprint=object_fingerprint, num_classes=num_classes, predictions=predictions,
    )
    # Built on the meta device, then given the loaded tensors: initialising first would cost
    # seconds for the paper explorer (an orthogonal init of a 50176 x 128 matrix) only to be
    # overwritten.
    with torch.device("meta"):
        module = build_network(meta.kind, meta.arch, meta.num_classes, meta.predictions)
    _load_weights(module, payload["state_dict"], str(path), assign=True)
    _materialise_derived_buffers(module, meta)
    if any(t.is_meta for t in [*module.parameters(), *module.buffers()]):
        raise CheckpointError(f"{path}: some of the network's tensors are missing from the checkpoint")
    module.to(device)
    module.eval()  # an actor or evaluator that forgets eval() would otherwise run with dropout
    return module, meta, _extras(payload)


def state_dict_to_bytes(module: nn.Module) -> bytes:
    """The module's weights as bytes for the wire (CPU tensors, so any receiver can load them)."""
    buffer = io.BytesIO()
    torch.save(_cpu_state_dict(module), buffer)
    return buffer.getvalue()


def state_dict_from_bytes(data: bytes, map_location: Any = "cpu") -> dict[str, torch.Tensor]:
    """Decode `state_dict_to_bytes` output (weights_only, so bytes from the network cannot run code)."""
    if not isinstance(data, (bytes, bytearray, memoryview)):
        raise CheckpointError(f"weights payload must be bytes, got {type(data).__name__}")
    try:
        state_dict = torch.load(io.BytesIO(bytes(data)), map_location=map_location, weights_only=True)
    except (RuntimeError, pickle.UnpicklingError, EOFError, zipfile.BadZipFile, OSError, ValueError,
            AttributeError, KeyError, TypeError, IndexError) as error:
        raise CheckpointError(f"weights payload ({len(data)} bytes) is unreadable: {_first_line(error)}") from error
    if not isinstance(state_dict, dict) or not all(isinstance(v, torch.Tensor) for v in state_dict.values()):
        raise CheckpointError("weights payload is not a mapping of names to tensors")
    check_finite(state_dict, "weights payload")
    return state_dict


def load_state_dict_bytes(module: nn.Module, data: bytes) -> None:
    """Load `state_dict_to_bytes` output into `module` in place (it keeps its device and mode)."""
    _load_weights(module, state_dict_from_bytes(data), "weights payload")
