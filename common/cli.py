"""The `tandem` command: domain tools (eval, classify, objects, bench) and the services.

Services live in `services/<name>/main.py`, each exposing `add_arguments(parser)` and
`run(args) -> int`. They are imported only when invoked, so `tandem eval` never loads zenoh and
`tandem actor` never loads matplotlib.
"""

from __future__ import annotations

import argparse
import importlib
import json
import sys
from pathlib import Path

# command -> module with add_arguments(parser) and run(args)
SERVICES = {
    "router": ("services.router.main", "a Zenoh router session (no external binary)"),
    "actor": ("services.actor.main", "K PyBullet envs; publishes grids, PPO segments and metrics"),
    "buffer": ("services.buffer.main", "stores labelled grids and PPO segments, serves samples"),
    "learner-explorer": ("services.learner_explorer.main", "PPO learner; publishes explorer weights"),
    "learner-discriminator": (
        "services.learner_discriminator.main",
        "CNN learner; publishes discriminator weights",
    ),
    "metrics": ("services.metrics.main", "live table of every service's metrics"),
    "record": ("services.metrics.record", "write the metrics stream to TensorBoard event files"),
    "evaluator": ("services.evaluator.main", "greedy trials of the newest weights, every so often, as metrics"),
    "train": ("deploy.launch", "start router, buffer, both learners and N actors on this machine"),
}


class UsageError(Exception):
    """Bad input to a command: printed without a traceback, exit code 2."""


def _cmd_objects(args: argparse.Namespace) -> int:
    from common.objects import ObjectSetError, load_object_set, render_object_set

    try:
        object_set = load_object_set(args.set)
    except ObjectSetError as error:
        raise UsageError(str(error)) from error
    out = Path(args.out or f"objects-{args.set.replace(':', '_')}.png")
    render_object_set(object_set, out)
    print(f"{object_set.num_classes} objects of set '{object_set.spec}' drawn to {out}")
    return 0


def _cmd_eval(args: argparse.Namespace) -> int:
    from common.evaluation import TABLE_HEADER, EvalSpec, evaluate, save_pictures, table_row, write_json

    if not 0.0 <= args.noise <= 1.0:
        raise UsageError("--noise is a probability in [0, 1]")
    spec = EvalSpec(
        explorer=args.explorer,
        discriminator=args.discriminator,
        objects=args.objects,
        noise=args.noise,
        trials=args.trials,
        seed=args.seed,
        explorer_checkpoint=args.explorer_checkpoint,
        discriminator_checkpoint=args.discriminator_checkpoint,
        threshold=args.threshold,
        max_actions=args.max_actions,
        workers=args.workers,
        envs_per_worker=args.envs_per_worker,
        sample_pictures=args.pictures_count,
        device=args.device,
        stochastic=args.stochastic,
    )
    _check_names(spec)
    summary = evaluate(spec)
    print(f"{summary['trials']} trials, objects '{spec.objects}', noise {spec.noise}, seed {spec.seed}, "
          f"{summary['seconds']:.1f} s")
    print(TABLE_HEADER)
    print(table_row(summary))
    if args.json:
        write_json(summary, Path(args.json))
        print(f"records written to {args.json}")
    pictures = Path(args.pictures) if args.pictures else (
        Path(args.json).with_suffix(".png") if args.json else Path("runs/eval") / f"{spec.explorer}-{spec.discriminator}.png"
    )
    saved = save_pictures(summary, pictures)
    if saved:
        print(f"grids at termination of {len(summary['_final_grids'])} trials drawn to {saved}")
    return 0


def _check_names(spec) -> None:
    from common.discriminators import DISCRIMINATOR_NAMES
    from common.explorers import EXPLORER_NAMES

    if spec.explorer not in EXPLORER_NAMES:
        raise UsageError(f"unknown explorer '{spec.explorer}'; known: {', '.join(EXPLORER_NAMES)}")
    if spec.discriminator not in DISCRIMINATOR_NAMES:
        raise UsageError(f"unknown discriminator '{spec.discriminator}'; known: {', '.join(DISCRIMINATOR_NAMES)}")
    if spec.explorer == "ppo" and not spec.explorer_checkpoint:
        raise UsageError("--explorer ppo needs --explorer-checkpoint")
    if spec.stochastic and spec.explorer != "ppo":
        raise UsageError("--stochastic applies to --explorer ppo (the others are what they are)")
    if spec.discriminator == "cnn" and not spec.discriminator_checkpoint:
        raise UsageError("--discriminator cnn needs --discriminator-checkpoint")
    for path in (spec.explorer_checkpoint, spec.discriminator_checkpoint):
        if path and not Path(path).is_file():
            raise UsageError(f"checkpoint not found: {path}")


def _cmd_classify(args: argparse.Namespace) -> int:
    import numpy as np

    from common.checkpoint import CheckpointError
    from common.discriminators import CNNDiscriminator
    from common.grid import GridFormatError, as_grid_batch, strip_marker

    path = Path(args.file)
    if not path.is_file():
        raise UsageError(f"no such file: {path}")
    try:
        array = np.load(path, allow_pickle=False)
    except (ValueError, OSError) as error:
        raise UsageError(f"{path} is not a .npy array: {error}") from error
    if not isinstance(array, np.ndarray):
        raise UsageError(f"{path} holds {type(array).__name__}, not one array")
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


def _cmd_bench(args: argparse.Namespace) -> int:
    targets = ["env", "networks", "icp", "buffer", "actor", "transport"] if args.what == "all" else [args.what]
    modules = {
        "env": "common.bench_env",
        "networks": "common.bench_networks",
        "icp": "common.icp",
        "buffer": "common.bench_buffer",
        "actor": "services.actor.bench",
        "transport": "services.bench_transport",
    }
    for target in targets:
        module = importlib.import_module(modules[target])
        runner = getattr(module, "run", None) or getattr(module, "benchmark")
        print(f"## {target}")
        runner()
    return 0


def _cmd_export(args: argparse.Namespace) -> int:
    """Copy a run's two checkpoints as a model: weights and metadata only, no optimiser state,
    so that the pair stays small enough to commit and loads anywhere with weights_only."""
    from common.checkpoint import CheckpointError, load_checkpoint, save_checkpoint

    source, target = Path(args.checkpoints), Path(args.out)
    written = []
    for kind in ("explorer", "discriminator"):
        path = source / f"{kind}.pt"
        if not path.is_file():
            raise UsageError(f"no {kind} checkpoint at {path}")
        try:
            module, meta, _ = load_checkpoint(path, kind=kind)
        except CheckpointError as error:
            raise UsageError(str(error)) from error
        meta.extra = {**meta.extra, "exported_from": str(path)}
        written.append(save_checkpoint(target / f"{kind}.pt", module, meta))
    for path in written:
        print(f"{path} ({path.stat().st_size / 1e6:.2f} MB) and {path.with_suffix('.json')}")
    return 0


def _cmd_config(args: argparse.Namespace) -> int:
    from common.config import build_config, field_help, to_toml

    if args.fields:
        for name, default, help_text in field_help():
            print(f"{name} = {default!r}\n    {help_text}")
        return 0
    print(to_toml(build_config(args.preset, args.config, args.set)))
    return 0


def _cmd_certs(args: argparse.Namespace) -> int:
    from common.certs import main_certs

    return main_certs(args)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="tandem", description=__doc__.splitlines()[0])
    commands = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    objects = commands.add_parser("objects", help="object sets")
    objects_sub = objects.add_subparsers(dest="objects_command", required=True)
    show = objects_sub.add_parser("show", help="draw a set to a PNG")
    show.add_argument("set", help="'reference' or 'generated:SEED:N'")
    show.add_argument("--out", help="PNG path (default objects-<set>.png)")
    show.set_defaults(handler=_cmd_objects)

    ev = commands.add_parser("eval", help="paired trials, reported like the paper's Table I")
    ev.add_argument("--explorer", default="edge", help="random, not-go-back, info-gain, edge or ppo")
    ev.add_argument("--explorer-checkpoint", help="explorer.pt for --explorer ppo")
    ev.add_argument("--discriminator", default="icp", help="cnn or icp")
    ev.add_argument("--discriminator-checkpoint", help="discriminator.pt for --discriminator cnn")
    ev.add_argument("--objects", default="reference", help="'reference' or 'generated:SEED:N'")
    ev.add_argument("--noise", type=float, default=0.005, help="sensor flip probability")
    ev.add_argument("--trials", type=int, default=1000)
    ev.add_argument("--seed", type=int, default=0, help="same seed, same objects/poses/noise for every method")
    ev.add_argument("--json", help="write the summary and per-trial records here")
    ev.add_argument("--threshold", type=float, default=0.98, help="confidence that ends an episode")
    ev.add_argument("--max-actions", type=int, default=2000)
    ev.add_argument("--workers", type=int, default=0, help="processes (0: all cores)")
    ev.add_argument("--envs-per-worker", type=int, default=8, help="envs batched in one process")
    ev.add_argument("--pictures", help="PNG of grids at termination (default beside --json)")
    ev.add_argument("--pictures-count", type=int, default=16, help="trials drawn in the PNG")
    ev.add_argument("--device", default="cpu", help="auto, cpu or cuda")
    ev.add_argument("--stochastic", action="store_true",
                    help="ppo: sample moves from the policy as in training, instead of the most probable "
                         "move with the known-contact rule")
    ev.set_defaults(handler=_cmd_eval)

    cl = commands.add_parser("classify", help="name the object in each grid of a .npy array")
    cl.add_argument("--checkpoint", required=True, help="discriminator.pt")
    cl.add_argument("file", help=".npy uint8 array: (60, 60), (1, 60, 60) or (N, 1, 60, 60)")
    cl.add_argument("--json", action="store_true", help="print {predictions, confidences}")
    cl.add_argument("--device", default="cpu")
    cl.set_defaults(handler=_cmd_classify)

    bench = commands.add_parser("bench", help="print benchmark figures")
    bench.add_argument("what", choices=["env", "networks", "icp", "buffer", "actor", "transport", "all"])
    bench.set_defaults(handler=_cmd_bench)

    export = commands.add_parser("export", help="copy a run's checkpoints as a model (weights + metadata)")
    export.add_argument("checkpoints", help="a run's checkpoint folder, e.g. runs/cpu2/checkpoints")
    export.add_argument("out", help="model folder, e.g. models/cpu2")
    export.set_defaults(handler=_cmd_export)

    config = commands.add_parser("config", help="print the resolved config as TOML")
    config.add_argument("--preset")
    config.add_argument("--config", help="TOML file")
    config.add_argument("--set", action="append", default=[], help="section.field=value")
    config.add_argument("--fields", action="store_true", help="list every field with its help")
    config.set_defaults(handler=_cmd_config)

    certs = commands.add_parser("certs", help="make a development CA, TLS certificates and passwords for "
                                              "zenoh's TLS, login and access control")
    certs.add_argument("--out", default="certs", help="folder to write into (default ./certs)")
    certs.add_argument("--host", action="append", default=[],
                       help="a DNS name or IP address the router is reached at (repeatable; localhost and "
                            "127.0.0.1 are always in)")
    certs.add_argument("--days", type=int, default=365, help="validity of the certificates")
    certs.add_argument("--force", action="store_true",
                       help="replace existing certificates and passwords (an existing CA is kept)")
    certs.set_defaults(handler=_cmd_certs)

    for name, (_, help_text) in SERVICES.items():
        commands.add_parser(name, help=help_text, add_help=False)
    return parser


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv and argv[0] in SERVICES:
        module_name, help_text = SERVICES[argv[0]]
        module = importlib.import_module(module_name)
        parser = argparse.ArgumentParser(prog=f"tandem {argv[0]}", description=help_text)
        module.add_arguments(parser)
        return int(module.run(parser.parse_args(argv[1:])) or 0)
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return int(args.handler(args) or 0)
    except UsageError as error:
        print(f"tandem {args.command}: error: {error}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
