"""The smaller commands: `tandem objects show`, `classify`, `bench`, `export`, `config` and `certs`."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from common.evaluation.options import UsageError


def cmd_objects(args: argparse.Namespace) -> int:
    from common.sim.objects import load_object_set, render_object_set
    from common.sim.polygons import ObjectSetError

    try:
        object_set = load_object_set(args.set)
    except ObjectSetError as error:
        raise UsageError(str(error)) from error
    out = Path(args.out or f"objects-{args.set.replace(':', '_')}.png")
    render_object_set(object_set, out)
    print(f"{object_set.num_classes} objects of set '{object_set.spec}' drawn to {out}")
    return 0


CLASSIFY_INPUT = ("classify reads one array saved by numpy.save: (60, 60), (N, 60, 60) or (N, 1, 60, 60) "
                  "integers 0 (free), 63 (finger), 127 (unexplored), 255 (contact)")


def _not_npy(path: Path) -> str | None:
    """What a file is when it is not a .npy file, judged by its first bytes; None for a .npy file.

    np.load takes whatever lacks the .npy and .npz magic for pickled data, and would say so
    of a text file too.
    """
    with path.open("rb") as handle:
        head = handle.read(4096)
    if head.startswith(b"\x93NUMPY"):
        return None
    if not head:
        return "empty"
    if head.startswith(b"PK\x03\x04"):
        return "a zip archive (an .npz of several arrays? save the one array with numpy.save)"
    if head.startswith(b"\x80"):
        return "pickled Python data"
    if b"\x00" not in head:
        text = head.decode("utf-8", "replace")
        if sum(ch.isprintable() or ch.isspace() for ch in text) >= 0.95 * len(text):
            return "a text file"
    return "a binary file without the .npy header"


def cmd_classify(args: argparse.Namespace) -> int:
    import numpy as np

    from common.nets.checkpoint import CheckpointError
    from common.agents.discriminators import CNNDiscriminator
    from common.sim.grid import GridFormatError, as_grid_batch, strip_marker

    path = Path(args.file)
    if not path.is_file():
        raise UsageError(f"no such file: {path}")
    what = _not_npy(path)
    if what is not None:
        raise UsageError(f"{path} is {what}, not a .npy array; {CLASSIFY_INPUT}")
    try:
        array = np.load(path, allow_pickle=False)
    except (ValueError, OSError) as error:
        raise UsageError(f"{path} is not a .npy array numpy can read ({error}); {CLASSIFY_INPUT}") from error
    try:
        batch = as_grid_batch(array, allow_marker=True)
    except GridFormatError as error:
        raise UsageError(f"{path}: {error}") from error
    try:
        discriminator = CNNDiscriminator.from_checkpoint(args.checkpoint, device=args.device)
    except (CheckpointError, FileNotFoundError) as error:
        raise UsageError(str(error)) from error
    probs = discriminator.predict_proba(strip_marker(batch))
    predictions = probs.argmax(axis=1).tolist()
    confidences = probs.max(axis=1).tolist()
    if args.json:
        print(json.dumps({"predictions": predictions, "confidences": confidences}))
    else:
        for index, (prediction, confidence) in enumerate(zip(predictions, confidences)):
            print(f"{index}\tclass {prediction}\tconfidence {confidence:.4f}")
    return 0


BENCHMARKS = ("env", "networks", "icp", "bayes", "buffer", "actor", "robot")


def _benchmark(target: str):
    """The function that prints one benchmark's figures, imported only when asked for."""
    if target == "env":
        from common.bench.env import run
    elif target == "networks":
        from common.bench.networks import run
    elif target == "icp":
        from common.bench.icp import run
    elif target == "bayes":
        from common.bench.bayes import run
    elif target == "buffer":
        from common.bench.buffer import run
    elif target == "actor":
        from services.actor.bench import run
    elif target == "robot":
        from common.bench.robot import run
    else:
        raise KeyError(target)
    return run


def cmd_bench(args: argparse.Namespace) -> int:
    for target in BENCHMARKS if args.what == "all" else [args.what]:
        runner = _benchmark(target)
        print(f"## {target}")
        runner()
    return 0


def cmd_export(args: argparse.Namespace) -> int:
    """Copy a run's checkpoints as a model: weights and metadata only, no optimiser state,
    so that the pair stays small enough to commit and loads anywhere with weights_only. A run
    that trains one network (a fixed explorer's discriminator, PPO-ICP, All-in-one) has one."""
    from common.nets.checkpoint import CheckpointError, load_checkpoint, save_checkpoint

    source, target = Path(args.checkpoints), Path(args.out)
    kinds = [kind for kind in ("explorer", "discriminator") if (source / f"{kind}.pt").is_file()]
    if not kinds:
        raise UsageError(f"no explorer.pt or discriminator.pt checkpoint in {source}")
    written = []
    for kind in kinds:
        path = source / f"{kind}.pt"
        try:
            module, meta, _ = load_checkpoint(path, kind=kind)
        except CheckpointError as error:
            raise UsageError(str(error)) from error
        meta.extra = {**meta.extra, "exported_from": str(path)}
        written.append(save_checkpoint(target / f"{kind}.pt", module, meta))
    for path in written:
        print(f"{path} ({path.stat().st_size / 1e6:.2f} MB) and {path.with_suffix('.json')}")
    return 0


def cmd_config(args: argparse.Namespace) -> int:
    from common.config.build import build_config, display_floats, to_toml
    from common.config.schema import field_help

    if args.fields:
        for name, default, help_text in field_help():
            print(f"{name} = {display_floats(default)!r}\n    {help_text}")
        return 0
    if args.write_presets:
        from common.config.build import preset_file_text
        from common.config.presets import PRESETS

        folder = Path(args.write_presets)
        folder.mkdir(parents=True, exist_ok=True)
        for name in sorted(PRESETS):
            (folder / f"{name}.toml").write_text(preset_file_text(name))
        print(f"wrote {len(PRESETS)} presets to {folder}/<preset>.toml")
        return 0
    config = build_config(args.preset, args.config, args.set)
    if args.write_start:
        return _write_start(config, Path(args.write_start), args.preset)
    print(to_toml(config, for_display=True))
    return 0


def _write_start(config, folder: Path, preset: str | None) -> int:
    """The discriminator a fresh learner of `config` starts from (its first weights, before any
    grid), saved as a model: what the polygons alone know, with discriminator.start = "geometry"."""
    from common.nets.checkpoint import CheckpointMeta, save_checkpoint
    from common.sim.objects import load_object_set
    from common.training.geometric_prior import build_started_discriminator

    objects = load_object_set(config.objects.set)
    module = build_started_discriminator(config, objects)
    meta = CheckpointMeta(kind="discriminator", arch=config.network.discriminator_arch, object_set=objects.spec,
                          object_fingerprint=objects.fingerprint(), num_classes=objects.num_classes, version=0,
                          steps=0, extra={"untrained_start": config.discriminator.start, "preset": preset})
    path = save_checkpoint(folder / "discriminator.pt", module, meta)
    print(f"{path}: the untrained {config.network.discriminator_arch} discriminator "
          f"(discriminator.start = {config.discriminator.start!r})")
    return 0


def cmd_certs(args: argparse.Namespace) -> int:
    from common.transport.certs import main_certs

    return main_certs(args)
