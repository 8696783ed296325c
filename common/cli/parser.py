"""The `tandem` command: domain tools (eval, sweep, table, plot, classify, objects, bench) and the services.

`build_parser` declares every command but the services, with its options and help texts, and
hangs each on its handler (in `common.cli.evaluate`, `common.cli.tables`, `common.cli.tools`).
A service declares its own options (`add_arguments`); here it has only its name and its line of
help (`SERVICES`, from common/topology.py), so that `tandem --help` lists it. The first line above
is the description `tandem --help` prints.
"""

from __future__ import annotations

import argparse

from common.cli.evaluate import cmd_calibration, cmd_eval, cmd_sweep_noise
from common.cli.tables import cmd_plot, cmd_plot_terminations, cmd_table
from common.cli.tools import BENCHMARKS, cmd_bench, cmd_certs, cmd_classify, cmd_config, cmd_export, cmd_objects
from common.evaluation.options import DEVICE_HELP, add_sensor_argument, add_trial_arguments
from common.topology import TOPOLOGY

# command -> what it does: every program of common/topology.py, each handed its own argv
SERVICES = {service.name: service.help for service in TOPOLOGY.services}


class DefaultsHelpFormatter(argparse.ArgumentDefaultsHelpFormatter):
    """--help shows each option's default, except where there is none to show (None, a flag's False)."""

    def _get_help_string(self, action: argparse.Action) -> str | None:
        if action.default is None or action.default is False:
            return action.help
        return super()._get_help_string(action)


def build_parser() -> argparse.ArgumentParser:
    from common.config.presets import preset_help
    from common.config.schema import EpisodeConfig, EvalConfig, ObjectsConfig, WorldConfig

    parser = argparse.ArgumentParser(prog="tandem", description=__doc__.splitlines()[0])
    commands = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    objects = commands.add_parser("objects", help="object sets")
    objects_sub = objects.add_subparsers(dest="objects_command", required=True)
    show = objects_sub.add_parser("show", help="draw a set to a PNG")
    show.add_argument("set", help="'reference' or 'generated:SEED:N'")
    show.add_argument("--out", help="PNG path (default objects-<set>.png)")
    show.set_defaults(handler=cmd_objects)

    ev = commands.add_parser("eval", help="paired trials, reported like the paper's Table I",
                             formatter_class=DefaultsHelpFormatter)
    add_trial_arguments(ev)
    ev.add_argument("--noise", type=float, default=WorldConfig().sensor_noise, help="sensor flip probability")
    ev.add_argument("--json", help="write the summary and per-trial records here")
    ev.add_argument("--pictures", help="PNG of grids at termination (default beside --json)")
    ev.set_defaults(handler=cmd_eval)

    sweep = commands.add_parser("sweep", help="tandem eval at several settings, one JSON each")
    sweep_sub = sweep.add_subparsers(dest="sweep_command", required=True)
    sweep_noise = sweep_sub.add_parser(
        "noise", formatter_class=DefaultsHelpFormatter,
        help="the same paired trials at each sensor noise (the paper's noise figure)",
        description="tandem eval at each of --noises, with the same options otherwise; each point's "
                    "summary and records go to OUT_DIR/<explorer>-<discriminator>-noise<noise>.json, its "
                    "pictures beside. Then: tandem plot noise-sweep OUT_DIR/*.json ...")
    add_trial_arguments(sweep_noise)
    sweep_noise.add_argument("--noises", default=",".join(f"{noise:g}" for noise in EvalConfig().sweep_noises),
                             help="comma-separated sensor flip probabilities (config: eval.sweep_noises)")
    sweep_noise.add_argument("--out-dir", help="folder of the JSON files (default runs/sweep/<explorer>-"
                                               "<discriminator>)")
    sweep_noise.set_defaults(handler=cmd_sweep_noise)

    table = commands.add_parser("table", help="Table I in Markdown from `tandem eval --json` files, "
                                              "the paper's figures beside")
    table.add_argument("runs", nargs="+", metavar="RUN.json", help="files written by tandem eval --json")
    table.set_defaults(handler=cmd_table)

    plot = commands.add_parser("plot", help="the paper's figures from `tandem eval --json` files, as PNG")
    plot_sub = plot.add_subparsers(dest="plot_command", required=True)
    noise_plot = plot_sub.add_parser(
        "noise-sweep", help="success, #actions (±0.1 std) and EAR (±0.2 std) against sensor noise, one line "
                            "per method (the paper's noise figure)")
    noise_plot.add_argument("runs", nargs="+", metavar="EVAL.json",
                            help="files written by tandem eval --json or tandem sweep noise, e.g. runs/sweep/*/*.json")
    noise_plot.add_argument("--out", help="PNG path (default noise-sweep.png)")
    noise_plot.set_defaults(handler=cmd_plot)
    threshold_plot = plot_sub.add_parser(
        "threshold", help="success against #actions, one point per file labelled with the confidence "
                          "threshold its evaluation stopped at (the paper's threshold figure)")
    threshold_plot.add_argument("runs", nargs="+", metavar="EVAL.json",
                                help="files written by tandem eval --json, each model evaluated at the "
                                     "threshold it was co-trained with (--threshold)")
    threshold_plot.add_argument("--out", help="PNG path (default threshold.png)")
    threshold_plot.set_defaults(handler=cmd_plot)
    terminations_plot = plot_sub.add_parser(
        "terminations", formatter_class=DefaultsHelpFormatter,
        help="the grid at termination of one trial per object (rows) for each file (columns), a sensor "
             "flip two methods share circled (the paper's exploration-behaviour figure)",
        description="One column per file, in the order given, one row per object: the grid the "
                    "discriminator saw when that object's trial ended, the same trial (the lowest pictured "
                    "in every file) in each column. The files are `tandem eval --json` runs with the same "
                    "--objects, --seed and --noise, so that trial t meets the same object, pose and noise "
                    "draws everywhere; only their pictured trials (the first --pictures-count) keep grids, "
                    "so give a --pictures-count that reaches every object. Noise is drawn per reading: two "
                    "methods share a flip at one cell when they read that cell at the same reading "
                    "(always so in the start walk). The first trial where the two files of --flip-pair "
                    "share such a flip, and both grids still show it (or each --flip-trial), takes its "
                    "object's row, the flip circled in red. `tandem plot terminations` prints the "
                    "trials it drew.")
    terminations_plot.add_argument("runs", nargs="+", metavar="EVAL.json",
                                   help="files written by tandem eval --json, one per method (column)")
    terminations_plot.add_argument("--flip-pair", default="1,2", metavar="I,J",
                                   help="the two files, by their place among EVAL.json (1 is the first), whose "
                                        "shared flip is circled, e.g. TANDEM's and the Edge-follower's; none: "
                                        "no flip row")
    terminations_plot.add_argument("--flip-trial", type=int, action="append", metavar="TRIAL",
                                   help="a trial whose shared flip is circled, in its object's row (repeatable, "
                                        "one per object; default: the first pictured trial that has one)")
    terminations_plot.add_argument("--out", help="PNG path (default terminations.png)")
    terminations_plot.set_defaults(handler=cmd_plot_terminations)

    cal = commands.add_parser("calibration", help="a discriminator's calibration on held-out episodes of "
                                                  "several explorers: ECE, accuracy above the stop threshold, "
                                                  "reliability diagram", formatter_class=DefaultsHelpFormatter)
    cal.add_argument("--discriminator-checkpoint", required=True, help="discriminator.pt")
    cal.add_argument("--explorer-checkpoint", help="explorer.pt, for ppo among --explorers")
    cal.add_argument("--explorers", default="ppo,edge,not-go-back,random", help="comma-separated explorers")
    cal.add_argument("--objects", default=ObjectsConfig().set, help="'reference' or 'generated:SEED:N'")
    cal.add_argument("--noise", type=float, default=WorldConfig().sensor_noise, help="sensor flip probability")
    add_sensor_argument(cal)
    cal.add_argument("--trials", type=int, default=200, help="episodes per explorer")
    cal.add_argument("--seed", type=int, default=1, help="trial seed (tables use 0: these episodes are others)")
    cal.add_argument("--threshold", type=float, default=EpisodeConfig().confidence_threshold,
                     help="confidence that ends an episode")
    cal.add_argument("--max-actions", type=int, default=WorldConfig().max_actions,
                     help="moves after which an episode ends undecided")
    cal.add_argument("--workers", type=int, default=EvalConfig().workers, help="processes (0: all cores)")
    cal.add_argument("--bins", type=int, default=15, help="equal-width confidence bins of the ECE and diagram")
    cal.add_argument("--json", help="write the report here")
    cal.add_argument("--png", help="draw the reliability diagram here")
    cal.add_argument("--fit-temperature", metavar="OUT.pt",
                     help="fit a softmax temperature on the judged grids (temperature scaling: minimum "
                          "NLL) and write the discriminator with it here")
    cal.add_argument("--fit-on", help="explorer whose grids the temperature is fitted on (default: the first "
                                      "of --explorers)")
    cal.set_defaults(handler=cmd_calibration)

    cl = commands.add_parser("classify", help="name the object in each grid of a .npy array",
                             formatter_class=DefaultsHelpFormatter)
    cl.add_argument("--checkpoint", required=True, help="discriminator.pt")
    cl.add_argument("file", help="a .npy array of grids, (60, 60), (N, 60, 60) or (N, 1, 60, 60), of integers "
                                 "0 (free), 63 (finger), 127 (unexplored), 255 (contact)")
    cl.add_argument("--json", action="store_true", help="print {predictions, confidences}")
    cl.add_argument("--device", default="cpu", help=DEVICE_HELP)
    cl.set_defaults(handler=cmd_classify)

    bench = commands.add_parser("bench", help="print benchmark figures")
    bench.add_argument("what", choices=[*BENCHMARKS, "all"])
    bench.set_defaults(handler=cmd_bench)

    export = commands.add_parser("export", help="copy a run's checkpoints as a model (weights + metadata)")
    export.add_argument("checkpoints", help="a run's checkpoint folder, e.g. runs/cpu2/checkpoints")
    export.add_argument("out", help="model folder, e.g. models/cpu2")
    export.set_defaults(handler=cmd_export)

    config = commands.add_parser("config", help="print the resolved config as TOML")
    config.add_argument("--preset", help=preset_help())
    config.add_argument("--config", help="TOML file")
    config.add_argument("--set", action="append", default=[], help="section.field=value")
    config.add_argument("--fields", action="store_true", help="list every field with its help")
    config.add_argument("--write-presets", metavar="DIR", help="write every preset in full to DIR/<preset>.toml "
                        "(deploy/configs is made so; a test keeps it so)")
    config.add_argument("--write-start", metavar="DIR",
                        help="write the discriminator a fresh run of this config starts from, untrained, as "
                             "DIR/discriminator.pt (with discriminator.start = 'geometry': the known polygons' "
                             "templates), to evaluate what the prior alone knows")
    config.set_defaults(handler=cmd_config)

    certs = commands.add_parser("certs", help="make a development CA, TLS certificates and passwords for "
                                              "zenoh's TLS, login and access control")
    certs.add_argument("--out", default="certs", help="folder to write into (default ./certs)")
    certs.add_argument("--host", action="append", default=[],
                       help="a DNS name or IP address the router is reached at (repeatable; localhost and "
                            "127.0.0.1 are always in)")
    certs.add_argument("--days", type=int, default=365, help="validity of the certificates")
    certs.add_argument("--force", action="store_true",
                       help="replace existing certificates and passwords (an existing CA is kept)")
    certs.set_defaults(handler=cmd_certs)

    for name, help_text in SERVICES.items():
        commands.add_parser(name, help=help_text, add_help=False)
    return parser
