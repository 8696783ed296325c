"""`tandem train`: config resolution, command lines, process hygiene, and one real end-to-end run."""

from __future__ import annotations

import argparse
import io
import os
import signal
import subprocess
import sys
import threading
import time
import tomllib
import uuid
from pathlib import Path

import psutil
import pytest

from common.config import ConfigError, build_config
from deploy import launch
from tests.zenoh_fixtures import REPO_ROOT, free_port, wait_until

def parse(*argv: str) -> argparse.Namespace:
    parser = argparse.ArgumentParser()
    launch.add_arguments(parser)
    return parser.parse_args(list(argv))


# --------------------------------------------------------------------------------------------
# Config resolution and command lines


def test_default_actor_count_leaves_room_for_learners():
    assert launch.default_actor_count(1) == 1
    assert launch.default_actor_count(2) == 1
    assert launch.default_actor_count(4) == 3
    assert launch.default_actor_count(8) == 6
    assert launch.default_actor_count(16) == 13
    assert launch.default_actor_count() >= 1


def test_connect_endpoint():
    assert launch.connect_endpoint("tcp/0.0.0.0:7447") == "tcp/127.0.0.1:7447"
    assert launch.connect_endpoint("tcp/127.0.0.1:9000") == "tcp/127.0.0.1:9000"
    assert launch.connect_endpoint("tcp/10.1.2.3:7447") == "tcp/10.1.2.3:7447"
    assert launch.connect_endpoint("tcp/[::]:7447") == "tcp/[::1]:7447"


def test_resolve_layers_preset_config_overrides_and_flags(tmp_path):
    toml = tmp_path / "mine.toml"
    toml.write_text('[ppo]\nnum_envs = 6\n[actor]\nnum_envs = 3\n')
    args = parse("--preset", "smoke", "--config", str(toml), "--set", "ppo.gamma=0.9", "--envs", "5",
                 "--run", "r1", "--listen", "tcp/0.0.0.0:7999", "--logdir", str(tmp_path / "logs"), "--no-record")
    plan = launch.resolve(args, cpus=2)
    config = plan.config
    assert config.network.explorer_arch == "tiny"  # preset
    assert config.ppo.num_envs == 6  # TOML over preset
    assert config.ppo.gamma == 0.9  # --set over TOML
    assert config.actor.num_envs == 5  # --envs over everything
    assert config.transport.run == "r1" and plan.run == "r1"
    assert config.transport.listen == "tcp/0.0.0.0:7999"
    assert config.transport.router == "tcp/127.0.0.1:7999"
    assert plan.logdir == (tmp_path / "logs").resolve()
    assert Path(config.learner.checkpoint_dir) == plan.logdir / "checkpoints"
    assert plan.actors == 1 and plan.record is False and plan.duration is None
    assert plan.tb_dir == plan.logdir / "tb" and plan.log_dir == plan.logdir / "logs"


def test_resolve_defaults_and_errors(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    plan = launch.resolve(parse("--preset", "cpu2", "--actors", "3"))
    assert plan.run == "default"
    assert plan.logdir == (tmp_path / "runs" / "default").resolve()
    assert plan.actors == 3 and plan.record is True
    assert plan.config.network.discriminator_arch == "small"
    assert launch.resolve(parse("--run", "x")).logdir == (tmp_path / "runs" / "x").resolve()
    with pytest.raises(ConfigError):
        launch.resolve(parse("--set", "ppo.no_such_field=1"))
    with pytest.raises(ConfigError):
        launch.resolve(parse("--envs", "0"))
    with pytest.raises(ConfigError):
        launch.resolve(parse("--duration", "-1"))
    assert launch.run(parse("--set", "nonsense", "--logdir", str(tmp_path / "bad"))) == 2


def test_saved_config_is_reused_on_restart(tmp_path):
    logdir = tmp_path / "run"
    first = launch.resolve(parse("--preset", "smoke", "--set", "seed=7", "--logdir", str(logdir), "--run", "keep"))
    path = launch.write_config(first)
    assert path == logdir.resolve() / "config.toml"
    with open(path, "rb") as handle:
        assert tomllib.load(handle)["learner"]["checkpoint_dir"] == str(logdir.resolve() / "checkpoints")
    assert build_config(None, path) == first.config  # the file is the whole config
    again = launch.resolve(parse("--logdir", str(logdir)))
    assert again.resumed_config
    assert again.config == first.config and again.run == "keep"
    # an explicit preset starts from the preset instead
    fresh = launch.resolve(parse("--preset", "cpu2", "--logdir", str(logdir)))
    assert not fresh.resumed_config and fresh.config.seed == 0 and fresh.run == "default"


def test_a_saved_config_cut_short_is_refused_not_completed_with_defaults(tmp_path):
    logdir = tmp_path / "run"
    path = launch.write_config(launch.resolve(parse("--preset", "smoke", "--logdir", str(logdir))))
    lines = path.read_text().splitlines(keepends=True)
    cut = "".join(lines[: len(lines) // 2])  # cut at a line end: still valid TOML, half the fields
    path.write_text(cut)
    with pytest.raises(ConfigError, match="config.toml lacks .*: it is damaged"):
        launch.resolve(parse("--logdir", str(logdir)))
    assert path.read_text() == cut  # left as it was
    again = launch.resolve(parse("--preset", "smoke", "--logdir", str(logdir)))  # the way out the error names
    launch.write_config(again)
    assert launch.resolve(parse("--logdir", str(logdir))).config == again.config  # whole again


def test_command_lines(tmp_path):
    plan = launch.resolve(parse("--preset", "smoke", "--actors", "3", "--run", "cmd", "--logdir", str(tmp_path),
                                "--listen", "tcp/127.0.0.1:7555"))
    specs = launch.build_specs(plan)
    assert [s.service for s in specs] == ["router", "record", "buffer", "learner-discriminator",
                                          "learner-explorer", "actor", "actor", "actor", "evaluator"]
    config_path = str(plan.config_path)
    for spec in specs:
        assert spec.argv[:4] == [sys.executable, "-m", "common.cli", spec.service]
        assert spec.argv[4:6] == ["--config", config_path]  # every service shares one TOML
    router = specs[0]
    assert router.argv[6:] == ["--listen", "tcp/127.0.0.1:7555", "--run", "cmd", "--id", "router"]
    assert router.ready_text == "tandem router ready"
    assert specs[1].argv[6:] == ["--logdir", str(plan.tb_dir)]
    actors = specs[5:8]
    assert [a.name for a in actors] == ["actor-0", "actor-1", "actor-2"]
    evaluator = specs[8]
    assert evaluator.argv[6:] == ["--id", "0", "--started", repr(plan.started)]  # elapsed_s counts from the launch
    assert evaluator.ready_text == "tandem evaluator 0 ready" and not evaluator.essential
    ids = [a.argv[a.argv.index("--id") + 1] for a in actors]
    assert len(set(ids)) == 3 and all(i.startswith(f"a{n}-") for n, i in enumerate(ids))
    assert launch.actor_spec(plan, 0).instance_id != actors[0].instance_id  # a replacement gets a new id
    # every service is restarted; a crash loop of these stops the run
    assert {s.service for s in specs if s.essential} == {"router", "buffer", "learner-discriminator",
                                                         "learner-explorer"}
    assert [tier[0] for tier, _ in launch.STOP_TIERS] == ["actor", "learner-explorer", "buffer", "record", "router"]
    assert launch.STOP_TIERS[0][0] == ("actor", "evaluator")
    no_record = launch.build_specs(launch.resolve(parse("--no-record", "--actors", "0", "--logdir", str(tmp_path),
                                                        "--set", "evaluator.enabled=false")))
    assert [s.service for s in no_record] == ["router", "buffer", "learner-discriminator", "learner-explorer"]


def test_module_runs_as_cli_command():
    result = subprocess.run([sys.executable, "-m", "common.cli", "train", "--help"], cwd=REPO_ROOT,
                            capture_output=True, text=True, timeout=60)
    assert result.returncode == 0
    for flag in ("--preset", "--config", "--set", "--actors", "--envs", "--run", "--listen", "--logdir",
                 "--duration", "--no-record"):
        assert flag in result.stdout


CHILD_HOLDER = """
import os, subprocess, sys, time
from deploy.launch import make_child_setup
child = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(120)"], start_new_session=True,
                         preexec_fn=make_child_setup(os.getpid()))
print(child.pid, flush=True)
time.sleep(120)
"""


def _gone(pid: int) -> bool:
    try:
        return psutil.Process(pid).status() == psutil.STATUS_ZOMBIE
    except psutil.NoSuchProcess:
        return True


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="prctl is Linux-only")
def test_children_die_with_a_sigkilled_parent():
    holder = subprocess.Popen([sys.executable, "-c", CHILD_HOLDER], cwd=REPO_ROOT, stdout=subprocess.PIPE, text=True,
                              env={**os.environ, "PYTHONPATH": str(REPO_ROOT)})
    try:
        child_pid = int(holder.stdout.readline())
        assert not _gone(child_pid)
        holder.kill()
        holder.wait(5)
        deadline = time.monotonic() + 5
        while not _gone(child_pid) and time.monotonic() < deadline:
            time.sleep(0.05)
        assert _gone(child_pid), "the child outlived its SIGKILLed parent"
    finally:
        holder.kill()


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
        time.sleep(1.0)
    logs = "\n".join(f"--- {p.name}\n" + launch.tail(p, 15) for p in sorted((logdir / "logs").glob("*.log")))
    pytest.fail(f"{what} did not happen within {timeout:.0f} s (launcher status {run.process.poll()})\n"
                f"launcher output:\n{run.text()[-4000:]}\n{logs}")


def _survivors(run: LauncherRun, logdir: Path) -> list[str]:
    alive = [f"{pid} {cmd}" for pid, cmd in run.descendants.items() if not _gone(pid)]
    for process in psutil.process_iter(["pid", "cmdline"]):
        cmdline = " ".join(process.info["cmdline"] or [])
        if str(logdir) in cmdline and process.pid != os.getpid() and not _gone(process.pid):
            alive.append(f"{process.pid} {cmdline}")
    return alive


IGNORES_SIGTERM = ("import signal, time; signal.signal(signal.SIGTERM, signal.SIG_IGN); print('ready', flush=True); "
                   "time.sleep(120)")
EXITS_ON_SIGTERM = ("import signal, sys, time; signal.signal(signal.SIGTERM, lambda *_: sys.exit(0)); "
                    "print('ready', flush=True); time.sleep(120)")


@pytest.mark.timeout(240)
def test_stop_tells_the_recorder_first_and_keeps_the_banner_for_what_matters(tmp_path, capsys, monkeypatch):
    """Real children that stop on SIGTERM or ignore it: the recorder is told to stop before anyone
    else (and once); a killed actor is reported in a plain line, a killed buffer with the banner."""
    out = io.StringIO()
    launcher = launch.Launcher(launch.resolve(parse("--logdir", str(tmp_path), "--actors", "0", "--grace", "1")),
                               out=out)
    scripts = {"actor": IGNORES_SIGTERM, "learner-explorer": EXITS_ON_SIGTERM, "buffer": IGNORES_SIGTERM,
               "record": EXITS_ON_SIGTERM}
    try:
        for service, script in scripts.items():
            name = "actor-0" if service == "actor" else service
            child = launcher.spawn(launch.ChildSpec(name, service, [sys.executable, "-c", script], "0",
                                                    ready_text="ready"))
            assert launcher.wait_ready(child, 90), launch.tail(child.log_path)
        signals: list[tuple[str, int]] = []
        signal_group = launch.Child.signal_group

        def recorded(child, sig):
            signals.append((child.spec.name, sig))
            signal_group(child, sig)

        monkeypatch.setattr(launch.Child, "signal_group", recorded)
        launcher.stop_all()
    finally:
        for child in launcher.children:
            child.process.kill()
    terms = [name for name, sig in signals if sig == signal.SIGTERM]
    assert terms == ["record", "actor-0", "learner-explorer", "buffer"]
    printed, err = out.getvalue(), capsys.readouterr().err
    assert "actor-0 (pid" in printed and "did not stop within the grace period: killed" in printed
    assert "!" * 78 in err and "buffer (pid" in err and "actor-0" not in err
    assert "record" not in err and "learner-explorer" not in err  # they stopped: nothing to report
    assert "exit statuses: actor-0=-9, learner-explorer=0, buffer=-9, record=0" in printed


@pytest.mark.timeout(420)
def test_train_end_to_end_stop_and_resume(tmp_path):
    from common.transport.session import open_session
    from common.transport.wire import Keys
    from services.metrics.main import MetricsWatcher

    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    run_name = f"e2e-{uuid.uuid4().hex[:8]}"
    logdir = (tmp_path / "run").resolve()
    # A short greedy evaluation: the test needs one to happen, and 20 trials of 300 moves at the
    # evaluator's low priority took 73 s of this test's 117.
    argv = ["--preset", "smoke", "--actors", "2", "--run", run_name, "--listen", endpoint, "--logdir", str(logdir),
            "--set", "evaluator.trials=4", "--set", "evaluator.interval=5"]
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


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="prctl is Linux-only")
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
