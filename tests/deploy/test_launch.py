"""`tandem train` (`deploy.launch`): the command's exit status and help, and real end-to-end runs."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
import time
import uuid
from pathlib import Path

import psutil
import pytest

from deploy import launch
from deploy.children import tail
from tests.deploy.test_children import _gone
from tests.deploy.test_plan import parse
from tests.zenoh_fixtures import REPO_ROOT, free_port, wait_until


def test_module_runs_as_cli_command():
    result = subprocess.run([sys.executable, "-m", "common.cli", "train", "--help"], cwd=REPO_ROOT,
                            capture_output=True, text=True, timeout=60)
    assert result.returncode == 0
    for flag in ("--preset", "--config", "--set", "--actors", "--envs", "--run", "--listen", "--logdir",
                 "--duration", "--no-record"):
        assert flag in result.stdout


def test_a_bad_config_exits_with_status_2(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    assert launch.run(parse("--set", "nonsense", "--logdir", str(tmp_path / "bad"))) == 2


# --------------------------------------------------------------------------------------------
# End to end: tandem train --preset smoke --actors 2, Ctrl-C, restart with the same logdir


class LauncherRun:
    """`tandem train` as a subprocess; records every descendant pid it ever had."""

    def __init__(self, argv: list[str], out: Path) -> None:
        self.out_path = out
        self.out = open(out, "a")
        env = {**os.environ, "PYTHONPATH": str(REPO_ROOT) + os.pathsep + os.environ.get("PYTHONPATH", "")}
        self.process = subprocess.Popen([sys.executable, "-m", "common.cli", "train", *argv], cwd=REPO_ROOT, env=env,
                                        stdout=self.out, stderr=subprocess.STDOUT, start_new_session=True)
        self.descendants: dict[int, str] = {}
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._sample, daemon=True)
        self._thread.start()

    def _sample(self) -> None:
        try:
            root = psutil.Process(self.process.pid)
        except psutil.NoSuchProcess:
            return
        while not self._stop.is_set():
            try:
                for child in root.children(recursive=True):
                    if child.pid not in self.descendants:
                        try:
                            self.descendants[child.pid] = " ".join(child.cmdline()[3:6])
                        except psutil.Error:
                            self.descendants[child.pid] = "?"
            except psutil.Error:
                return
            self._stop.wait(0.3)

    def services(self, service: str) -> list[psutil.Process]:
        found = []
        for child in psutil.Process(self.process.pid).children():
            with_cmd = child.cmdline()
            if len(with_cmd) > 3 and with_cmd[3] == service:
                found.append(child)
        return found

    def text(self) -> str:
        return self.out_path.read_text(errors="replace")

    def interrupt(self, timeout: float) -> tuple[int | None, float]:
        started = time.monotonic()
        self.process.send_signal(signal.SIGINT)
        try:
            code = self.process.wait(timeout)
        except subprocess.TimeoutExpired:
            code = None
        elapsed = time.monotonic() - started
        self._stop.set()
        self._thread.join(2)
        return code, elapsed

    def kill(self) -> None:
        self._stop.set()
        if self.process.poll() is None:
            os.killpg(self.process.pid, signal.SIGKILL)
            self.process.wait(5)
        for pid in self.descendants:
            try:
                psutil.Process(pid).kill()
            except psutil.Error:
                pass
        self.out.close()


def _wait(predicate, timeout: float, what: str, run: LauncherRun, logdir: Path):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if run.process.poll() is not None:
            break
        value = predicate()
        if value:
            return value
        time.sleep(0.25)  # the predicates read what the watcher already holds: cheap
    logs = "\n".join(f"--- {p.name}\n" + tail(p, 15) for p in sorted((logdir / "logs").glob("*.log")))
    pytest.fail(f"{what} did not happen within {timeout:.0f} s (launcher status {run.process.poll()})\n"
                f"launcher output:\n{run.text()[-4000:]}\n{logs}")


def _survivors(run: LauncherRun, logdir: Path) -> list[str]:
    alive = [f"{pid} {cmd}" for pid, cmd in run.descendants.items() if not _gone(pid)]
    for process in psutil.process_iter(["pid", "cmdline"]):
        cmdline = " ".join(process.info["cmdline"] or [])
        if str(logdir) in cmdline and process.pid != os.getpid() and not _gone(process.pid):
            alive.append(f"{process.pid} {cmdline}")
    return alive


@pytest.mark.timeout(420)
def test_train_end_to_end_stop_and_resume(tmp_path):
    from common.transport.session import open_session
    from common.transport.keys import Keys
    from services.metrics.watcher import MetricsWatcher

    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    run_name = f"e2e-{uuid.uuid4().hex[:8]}"
    logdir = (tmp_path / "run").resolve()
    # A short greedy evaluation: the test needs one to happen, and 20 trials of 300 moves at the
    # evaluator's low priority took 73 s of this test's 117; 4 trials of 300 still took 22 s, as
    # smoke's early pairs are never confident, so the trials are capped at 150 moves, and the
    # evaluator runs at normal priority (its low priority has tests of its own).
    argv = ["--preset", "smoke", "--actors", "2", "--run", run_name, "--listen", endpoint, "--logdir", str(logdir),
            "--set", "evaluator.trials=4", "--set", "evaluator.interval=5", "--set", "world.max_actions=150",
            "--set", "evaluator.nice=0"]
    keys = Keys(run_name)

    # ---- first run: data flows, both learners publish, actors pick the versions up
    first = LauncherRun(argv, tmp_path / "launcher-1.out")
    try:
        _wait(lambda: "router ready" in first.text(), 90, "router ready", first, logdir)
        with open_session("client", connect=[endpoint], wait=30.0) as session, MetricsWatcher(session, keys) as watch:
            summary = _wait(lambda: (lambda s: s if s["actors"]["reporting"] >= 2 else None)(watch.summary()),
                            150, "two actors reporting", first, logdir)
            initial = {kind: summary["versions"][kind]["actors_min"] for kind in ("explorer", "discriminator")}

            def flowing():
                s = watch.summary()
                buffer = next((r for r in s["services"] if r["role"] == "buffer"), {})
                versions = watch.snapshot()["versions"]
                used = {kind: s["versions"][kind]["actors_min"] for kind in ("explorer", "discriminator")}
                ok = ((buffer.get("inserted") or 0) > 0
                      and ((buffer.get("segments_in") or 0) > 0 or (s["actors"]["segments"] or 0) > 0)
                      and versions.get("explorer", 0) >= 3 and versions.get("discriminator", 0) >= 3
                      and all(used[k] is not None and used[k] >= 2 and used[k] > (initial[k] or 0) for k in used))
                return s if ok else None

            _wait(flowing, 210, "grids, segments and weight versions flowing", first, logdir)
            # the evaluator greedily evaluates the learners' weights
            evaluated = _wait(lambda: (lambda e: e if e and (e.get("evaluations") or 0) >= 1 else None)(
                watch.summary()["evaluator"]), 240, "a greedy evaluation", first, logdir)
            assert 0.0 <= evaluated["greedy_success"] <= 1.0 and evaluated["explorer_version"] >= 1

            # a killed actor is replaced by a new one
            victim = first.services("actor")[0]
            victim_id = victim.cmdline()[victim.cmdline().index("--id") + 1]
            victim.kill()
            _wait(lambda: "died unexpectedly" in first.text(), 20, "the launcher noticing the dead actor",
                  first, logdir)
            _wait(lambda: len([m for m in watch.membership.members("actor") if m[1] != victim_id]) >= 2,
                  120, "a replacement actor", first, logdir)
            assert ("actor", victim_id) not in watch.membership.members("actor")
            before_stop = dict(watch.snapshot()["versions"])

            code, elapsed = first.interrupt(timeout=20)
        assert code == 0, first.text()[-3000:]
        assert elapsed < 10.5, f"stopping took {elapsed:.1f} s"
        assert not _survivors(first, logdir), _survivors(first, logdir)
        text = first.text()
        assert "env steps/s" in text and "explorer v" in text  # the progress line, plain in a log
        assert "did not stop within the grace period" not in text  # a clean stop is not called a failure
        assert len(first.descendants) >= 8  # router, record, buffer, 2 learners, 2 actors + the replacement
        for name in ("explorer.pt", "discriminator.pt"):
            assert (logdir / "checkpoints" / name).is_file()
        assert (logdir / "config.toml").is_file()
        assert list((logdir / "tb").glob("events.out.tfevents.*"))
        for name in ("router", "record", "buffer", "learner-discriminator", "learner-explorer", "actor-0", "actor-1",
                     "evaluator", "launcher"):
            assert (logdir / "logs" / f"{name}.log").is_file(), name
        stop_lines = [line for line in (logdir / "logs" / "launcher.log").read_text().splitlines() if " stop: " in line]
        order = [line.split(" stop: ")[1].split()[0] for line in stop_lines]
        assert order == ["actor/evaluator", "learner-explorer/learner-discriminator", "buffer", "record", "router"], \
            stop_lines
    finally:
        first.kill()

    # ---- restart with the same logdir: the learners resume, versions continue above the old ones
    second = LauncherRun(argv, tmp_path / "launcher-2.out")
    try:
        _wait(lambda: "router ready" in second.text(), 90, "router ready (restart)", second, logdir)
        with open_session("client", connect=[endpoint], wait=30.0) as session, MetricsWatcher(session, keys) as watch:
            seen: dict[str, list[int]] = {"explorer": [], "discriminator": []}

            def above_previous():
                versions = watch.snapshot()["versions"]
                for kind in seen:
                    if kind in versions and (not seen[kind] or seen[kind][-1] != versions[kind]):
                        seen[kind].append(versions[kind])
                return all(seen[k] and seen[k][-1] > before_stop.get(k, 0) for k in seen)

            _wait(above_previous, 180, "versions above the previous run's", second, logdir)
            for kind, history in seen.items():
                assert min(history) >= before_stop.get(kind, 0), (kind, history, before_stop)
            code, elapsed = second.interrupt(timeout=20)
        assert code == 0, second.text()[-3000:]
        assert elapsed < 10.5, f"stopping took {elapsed:.1f} s"
        assert not _survivors(second, logdir), _survivors(second, logdir)
    finally:
        second.kill()


@pytest.mark.timeout(240)
def test_sigkilled_launcher_leaves_no_orphans(tmp_path):
    logdir = (tmp_path / "run").resolve()
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    run = LauncherRun(["--preset", "smoke", "--actors", "1", "--no-record", "--run", f"kill-{uuid.uuid4().hex[:6]}",
                       "--listen", endpoint, "--logdir", str(logdir)], tmp_path / "launcher.out")
    try:
        _wait(lambda: "services started" in run.text(), 150, "all services started", run, logdir)
        # The sampler thread finds the children as it goes: wait until it has seen every one alive now.
        assert wait_until(lambda: {child.pid for child in psutil.Process(run.process.pid).children(recursive=True)}
                          <= set(run.descendants), 10.0, interval=0.05), run.descendants
        assert len(run.descendants) >= 5, run.descendants
        run.process.send_signal(signal.SIGKILL)
        run.process.wait(5)
        deadline = time.monotonic() + 5
        while _survivors(run, logdir) and time.monotonic() < deadline:
            time.sleep(0.1)
        assert not _survivors(run, logdir), _survivors(run, logdir)
    finally:
        run.kill()


# --------------------------------------------------------------------------------------------
# tandem train --in-process: the same co-training in one process, no router, no services


def _in_process(argv: list[str], out: Path) -> subprocess.Popen:
    env = {**os.environ, "PYTHONPATH": str(REPO_ROOT) + os.pathsep + os.environ.get("PYTHONPATH", "")}
    with open(out, "a") as handle:
        return subprocess.Popen([sys.executable, "-m", "common.cli", "train", "--in-process", *argv], cwd=REPO_ROOT,
                                env=env, stdout=handle, stderr=subprocess.STDOUT, start_new_session=True)


def test_in_process_trains_writes_checkpoints_resumes_and_stops_on_sigterm(tmp_path):
    from common.nets.checkpoint import load_checkpoint

    logdir = tmp_path / "inproc"
    out = tmp_path / "out.txt"
    first = _in_process(["--preset", "smoke", "--logdir", str(logdir), "--duration", "6"], out)
    assert first.wait(timeout=180) == 0, tail(out)
    checkpoints = logdir / "checkpoints"
    versions = {}
    for kind in ("discriminator", "explorer"):
        _, meta, _ = load_checkpoint(checkpoints / f"{kind}.pt", kind=kind)
        versions[kind] = meta.version
    # Both learned: the discriminator from the store's samples, the explorer from PPO segments
    # once the discriminator's first weights had reached the actor.
    assert versions["discriminator"] >= 1 and versions["explorer"] >= 1, versions
    assert (logdir / "config.toml").is_file()
    # No process of any service was started: this mode never opens a zenoh session.
    assert "router ready" not in out.read_text()

    # The same command without a preset reuses the saved config and resumes both learners; SIGTERM
    # stops it after the step in progress, with its checkpoints written, status 0.
    second = _in_process(["--logdir", str(logdir)], out)
    assert wait_until(lambda: "resumed explorer" in out.read_text() and "elapsed of" in out.read_text(),
                      timeout=120), tail(out)
    time.sleep(2.0)
    second.send_signal(signal.SIGTERM)
    assert second.wait(timeout=60) == 0, tail(out)
    text = out.read_text()
    assert f"resumed discriminator v{versions['discriminator']}" in text, text
    _, meta, _ = load_checkpoint(checkpoints / "explorer.pt", kind="explorer")
    assert meta.version >= versions["explorer"]
    assert text.rstrip().splitlines()[-1].startswith("tandem train: checkpoints:"), text
