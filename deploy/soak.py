"""`tandem soak`: a bounded soak of one real deployment, recorded every 30 s.

It runs ``tandem train`` (by default ``--preset smoke --actors 1``, its own port and logdir) for
``--minutes`` (at most 30) and, every ``--interval`` seconds, records

- the resident set size (RSS) of every process of the run (the launcher and each service; a
  restarted service keeps its label, so its line continues with the new process);
- the buffer's sequence counters for grids and segments (received, gap events, numbers lost,
  late, duplicates, sender restarts: `common.transport.sequence.SequenceTracker`), its size, inserted total
  and journal;
- the weight versions announced, and the restarts the launcher made.

``--kill-every M`` also ``kill -9``s one service every M minutes, in turn (actor, buffer,
learner-discriminator, learner-explorer, evaluator, router), to soak the restart path as well.
The summary then gives, per process, its RSS once every service has been restarted once and its
largest RSS after that: issue 20 asks that they stay within 10% of each other.

At the end it stops the run as Ctrl-C would and writes ``soak.json`` (every sample) and
``soak.png`` (RSS per process against minutes, and the buffer's grids and losses) under
``--out``, and prints a Markdown summary.

    tandem soak --minutes 5 --out /tmp/soak            # then see /tmp/soak/soak.png
    tandem soak --minutes 20 --kill-every 4 --out /tmp/soak-kill
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import signal
import socket
import subprocess
import sys
import time
import uuid
from pathlib import Path
from typing import Any

MAX_MINUTES = 30.0
KILL_ORDER = ("actor", "buffer", "learner-discriminator", "learner-explorer", "evaluator", "router")
FLAT_WITHIN = 0.10  # issue 20: RSS flat within 10% once each service has been restarted once
REPO_ROOT = Path(__file__).resolve().parent.parent


def free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


def label(cmdline: list[str]) -> str | None:
    """'buffer', 'actor a0-1f2e', ... for a `python -m common.cli <service> ... --id X` process."""
    if len(cmdline) < 4 or cmdline[1:3] != ["-m", "common.cli"]:
        return None
    service = cmdline[3]
    if service == "actor" and "--id" in cmdline:
        return f"actor {cmdline[cmdline.index('--id') + 1].split('-')[0]}"  # the slot: a0, a1, ...
    return service


def processes(launcher_pid: int) -> dict[str, Any]:
    """label -> psutil.Process for the launcher and each of its services."""
    import psutil

    found: dict[str, Any] = {}
    try:
        root = psutil.Process(launcher_pid)
        found["launcher"] = root
        for child in root.children(recursive=True):
            with contextlib.suppress(psutil.Error):
                name = label(child.cmdline())
                if name is not None:
                    found[name] = child
    except psutil.Error:
        pass
    return found


def rss_mb(process: Any) -> float | None:
    try:
        rss = process.memory_info().rss
    except Exception:  # noqa: BLE001 - it just died
        return None
    return rss / 2**20 if rss else None  # 0: a zombie, just killed


def buffer_fields(snapshot: dict[str, Any]) -> dict[str, Any]:
    fields = next((entry["fields"] for (service, _), entry in snapshot["latest"].items() if service == "buffer"), {})
    return {
        "pid": fields.get("pid"),
        "size": fields.get("size"),
        "inserted_total": fields.get("inserted_total"),
        "seq": fields.get("seq"),
        "journal": fields.get("journal"),
        "rejected": {topic: (value or {}).get("count") for topic, value in (fields.get("rejected") or {}).items()},
    }


def _count(path: Path, text: str) -> int:
    try:
        return path.read_text(errors="replace").count(text)
    except OSError:
        return 0


def plot(samples: list[dict[str, Any]], path: Path, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax_rss, ax_buf) = plt.subplots(2, 1, figsize=(9, 8), sharex=True)
    names = sorted({name for s in samples for name in s["rss_mb"]})
    for name in names:
        xs = [s["minutes"] for s in samples if s["rss_mb"].get(name) is not None]
        ys = [s["rss_mb"][name] for s in samples if s["rss_mb"].get(name) is not None]
        ax_rss.plot(xs, ys, marker=".", label=name)
    for s in samples:
        if s.get("killed"):
            ax_rss.axvline(s["minutes"], color="grey", lw=0.6, ls="--")
    ax_rss.set_ylabel("RSS (MiB)")
    ax_rss.set_title(title)
    ax_rss.legend(fontsize=7, ncol=3)
    ax_rss.grid(alpha=0.3)
    xs = [s["minutes"] for s in samples]
    size = [(s["buffer"].get("size") or 0) for s in samples]
    ax_buf.plot(xs, size, label="buffer size (grids)", color="k")
    ax_buf.set_ylabel("grids stored")
    ax_buf.set_xlabel("minutes")
    ax_buf.grid(alpha=0.3)
    ax_lost = ax_buf.twinx()
    for topic, colour in (("grids", "tab:red"), ("segments", "tab:blue")):
        lost = [((s["buffer"].get("seq") or {}).get(topic) or {}).get("lost") or 0 for s in samples]
        ax_lost.plot(xs, lost, color=colour, ls="--", label=f"{topic}: sequence numbers lost")
    ax_lost.set_ylabel("lost (buffer's count)")
    lines = ax_buf.get_legend_handles_labels()
    more = ax_lost.get_legend_handles_labels()
    ax_buf.legend(lines[0] + more[0], lines[1] + more[1], fontsize=7, loc="upper left")
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


def summary_markdown(result: dict[str, Any]) -> str:
    samples = result["samples"]
    lines = [f"soak of {result['minutes']:g} min ({result['argv']}), {len(samples)} samples every "
             f"{result['interval']:g} s, launcher exit status {result['exit_status']}", "",
             "| process | RSS first (MiB) | RSS last | RSS max | after every first restart: RSS then / max since |",
             "| --- | ---: | ---: | ---: | ---: |"]
    # the first sample taken after each service of KILL_ORDER had been killed once
    killed_so_far: set[str] = set()
    round_done = None
    for index, s in enumerate(samples):
        killed_so_far.update(s.get("killed", []))
        if round_done is None and killed_so_far >= set(KILL_ORDER):
            round_done = index + 1
    names = sorted({name for s in samples for name in s["rss_mb"]})
    for name in names:
        values = [s["rss_mb"][name] for s in samples if s["rss_mb"].get(name) is not None]
        if not values:
            continue
        flat = "-"
        later = [s["rss_mb"][name] for s in samples[round_done or len(samples):] if s["rss_mb"].get(name)]
        if later:
            growth = max(later) / later[0] - 1.0
            flat = (f"{later[0]:.0f} / {max(later):.0f} ({growth:+.0%}, "
                    f"{'flat' if growth <= FLAT_WITHIN else 'NOT flat'} within {FLAT_WITHIN:.0%})")
        lines.append(f"| {name} | {values[0]:.0f} | {values[-1]:.0f} | {max(values):.0f} | {flat} |")
    last = samples[-1] if samples else {"buffer": {}, "versions": {}, "restarts": 0}
    # a restarted buffer counts afresh: add up the last counters of each buffer process
    per_process: dict[Any, dict[str, Any]] = {}
    for s in samples:
        if s["buffer"].get("seq"):
            per_process[s["buffer"].get("pid")] = s["buffer"]["seq"]
    lines += ["", f"| buffer counter (summed over {len(per_process)} buffer process(es)) | grids | segments |",
              "| --- | ---: | ---: |"]
    for key in ("received", "gaps", "lost", "late", "duplicates", "restarts"):
        total = {topic: sum(((seq.get(topic) or {}).get(key) or 0) for seq in per_process.values())
                 for topic in ("grids", "segments")}
        lines.append(f"| {key} | {total['grids']} | {total['segments']} |")
    first_versions = next((s["versions"] for s in samples if s["versions"]), {})
    lines += ["", f"buffer size {last['buffer'].get('size')}, inserted {last['buffer'].get('inserted_total')}; "
              f"weight versions {first_versions} -> {last['versions']}; launcher restarts {last['restarts']}; "
              f"kills {[k for s in samples for k in s.get('killed', [])]}"]
    return "\n".join(lines)


def run(args: argparse.Namespace) -> int:
    # zenoh, imported by the soak that runs: `tandem soak --help` and the CLI's parser go without it.
    from common.transport.session import open_session
    from common.transport.keys import Keys
    from services.metrics.watcher import MetricsWatcher

    if not 0 < args.minutes <= MAX_MINUTES:
        print(f"tandem soak: error: --minutes must be in (0, {MAX_MINUTES:g}]", file=sys.stderr)
        return 2
    run_name = args.run or f"soak-{uuid.uuid4().hex[:6]}"
    logdir = Path(args.logdir or f"/tmp/tandem-{run_name}").resolve()
    out = Path(args.out).resolve()
    out.mkdir(parents=True, exist_ok=True)
    endpoint = args.listen or f"tcp/127.0.0.1:{free_port()}"
    argv = ["--preset", args.preset, "--actors", str(args.actors), "--run", run_name, "--listen", endpoint,
            "--logdir", str(logdir)]
    for item in args.set:
        argv += ["--set", item]
    env = {**os.environ, "PYTHONPATH": str(REPO_ROOT) + os.pathsep + os.environ.get("PYTHONPATH", "")}
    launcher_out = out / "launcher.out"
    handle = open(launcher_out, "w")
    launcher = subprocess.Popen([sys.executable, "-m", "common.cli", "train", *argv], cwd=REPO_ROOT, env=env,
                                stdout=handle, stderr=subprocess.STDOUT, start_new_session=True)
    print(f"tandem soak: tandem train {' '.join(argv)} (pid {launcher.pid}), {args.minutes:g} min", flush=True)
    samples: list[dict[str, Any]] = []
    code: int | None = None
    try:
        deadline = time.monotonic() + 120
        while "router ready" not in launcher_out.read_text(errors="replace"):
            if launcher.poll() is not None or time.monotonic() > deadline:
                print(f"tandem soak: the run did not start; see {launcher_out}", file=sys.stderr)
                return 1
            time.sleep(0.5)
        with open_session("client", connect=[endpoint], wait=30.0) as session, \
                MetricsWatcher(session, Keys(run_name)) as watch:
            began = time.monotonic()
            end = began + args.minutes * 60
            next_kill = began + args.kill_every * 60 if args.kill_every else None
            kills = 0
            while launcher.poll() is None:
                now = time.monotonic()
                killed: list[str] = []
                if next_kill is not None and now >= next_kill and now < end - args.interval:
                    target = KILL_ORDER[kills % len(KILL_ORDER)]
                    victim = next((p for name, p in processes(launcher.pid).items() if name.split()[0] == target), None)
                    if victim is not None:
                        with contextlib.suppress(Exception):
                            os.kill(victim.pid, signal.SIGKILL)
                            killed.append(target)
                    kills += 1
                    next_kill += args.kill_every * 60
                procs = processes(launcher.pid)
                snap = watch.snapshot()
                sample = {
                    "minutes": round((now - began) / 60, 3),
                    "rss_mb": {name: rss_mb(p) for name, p in procs.items()},
                    "pids": {name: p.pid for name, p in procs.items()},
                    "buffer": buffer_fields(snap),
                    "versions": dict(snap["versions"]),
                    "restarts": _count(launcher_out, "tandem train: restarted "),
                    "killed": killed,
                }
                samples.append(sample)
                rss = ", ".join(f"{k} {v:.0f}" for k, v in sample["rss_mb"].items() if v is not None)
                print(f"[{sample['minutes']:5.1f} min] RSS MiB: {rss}; buffer {sample['buffer']['size']}; versions "
                      f"{sample['versions']}; restarts {sample['restarts']}{'; killed ' + killed[0] if killed else ''}",
                      flush=True)
                if now >= end:
                    break
                time.sleep(max(0.0, min(args.interval, end - now) - (time.monotonic() - now)))
        if launcher.poll() is None:
            launcher.send_signal(signal.SIGINT)
            with contextlib.suppress(subprocess.TimeoutExpired):
                launcher.wait(30)
        code = launcher.poll()
    finally:
        if launcher.poll() is None:
            with contextlib.suppress(ProcessLookupError):
                os.killpg(launcher.pid, signal.SIGKILL)
            launcher.wait(10)
        handle.close()
    result = {"argv": "tandem train " + " ".join(argv), "minutes": args.minutes, "interval": args.interval,
              "exit_status": code, "samples": samples}
    (out / "soak.json").write_text(json.dumps(result, indent=1) + "\n")
    if samples:
        plot(samples, out / "soak.png", f"tandem soak: {args.preset}, {args.actors} actor(s), {args.minutes:g} min")
    print(summary_markdown(result))
    print(f"tandem soak: wrote {out / 'soak.json'} and {out / 'soak.png'}; logs under {logdir / 'logs'}")
    return 0 if code == 0 else 1


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--minutes", type=float, default=5.0, help=f"how long (at most {MAX_MINUTES:g})")
    parser.add_argument("--interval", type=float, default=30.0, help="seconds between samples")
    parser.add_argument("--preset", default="smoke")
    parser.add_argument("--actors", type=int, default=1)
    parser.add_argument("--set", action="append", default=[], metavar="SECTION.FIELD=VALUE",
                        help="passed to tandem train (repeatable)")
    parser.add_argument("--run", default=None, help="run name (default soak-<random>)")
    parser.add_argument("--logdir", default=None, help="the run's logdir (default /tmp/tandem-<run>)")
    parser.add_argument("--listen", default=None, help="router endpoint (default a free loopback port)")
    parser.add_argument("--out", default="soak", help="folder for soak.json, soak.png and launcher.out")
    parser.add_argument("--kill-every", type=float, default=0.0,
                        help=f"kill -9 one service every so many minutes, in turn: {', '.join(KILL_ORDER)}")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="tandem soak", description=__doc__.splitlines()[0])
    add_arguments(parser)
    return run(parser.parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
