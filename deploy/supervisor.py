"""The supervision of one `tandem train`'s children (`Launcher`): start them in order, waiting for
the ready lines of those the rest need; watch them and restart any that dies, with a backoff,
stopping the run when an essential one keeps dying; stop them by tiers, SIGTERM then SIGKILL,
within the grace period. What to run is `deploy.plan`'s; how one child is started and signalled,
`deploy.children`'s.
"""

from __future__ import annotations

import contextlib
import logging
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any, TextIO

from common.topology import TOPOLOGY, Topology
from deploy.children import Child, become_subreaper, child_env, make_child_setup, tail
from deploy.plan import ACTOR, ROUTER, ChildSpec, Plan, build_specs, learner_services, restart_spec, write_config

log = logging.getLogger("tandem.train")

# A crash loop of an essential service (common.topology, Launch.essential) is fatal: this many
# deaths within this many seconds.
ESSENTIAL_CRASH_LIMIT = 5
ESSENTIAL_CRASH_WINDOW_S = 600.0


def stop_tiers(topology: Topology = TOPOLOGY) -> list[tuple[tuple[str, ...], float]]:
    """(services, share of the grace period) by tier, from each service's Launch.stop_share."""
    launched = [s for s in topology.services if s.launch is not None]
    shares = sorted({s.launch.stop_share for s in launched})
    return [(tuple(s.name for s in launched if s.launch.stop_share == share), share) for share in shares]


# Stop order, by tier: actors first, router last. A tier gets SIGTERM as soon as the one before
# it has exited or reached its deadline, a share of the grace period counted from the first
# SIGTERM (the shares, and why each is so, are in common/topology.py).
STOP_TIERS = stop_tiers()
# Told to stop with the first tier, awaited in its own: for a slow exit whose last records do not
# matter (the recorder's).
EARLY_SIGTERM = tuple(s.name for s in TOPOLOGY.services if s.launch is not None and s.launch.early_sigterm)
READY_TIMEOUT_S = {s.name: s.launch.ready_timeout_s for s in TOPOLOGY.launched()
                   if s.launch.ready_timeout_s is not None}
RESTART_BACKOFF_S = (1.0, 30.0)  # first delay, cap; doubles per crash within RESTART_WINDOW_S
# Everything waits while the router is down (zenoh drops what is put meanwhile), so it comes back
# at once: its endpoint's port is free again as soon as the dead process's socket is closed.
ROUTER_RESTART_BACKOFF_S = (0.05, 5.0)
RESTART_WINDOW_S = 60.0


class Launcher:
    """Starts, watches and stops the children of one `tandem train`."""

    def __init__(self, plan: Plan, out: TextIO | None = None) -> None:
        self.plan = plan
        self.out = out or sys.stdout
        self.children: list[Child] = []
        self.stop_requested = threading.Event()
        self.kill_now = threading.Event()
        self.stop_reason = ""
        self.exit_code = 0
        self.restarts: dict[str, list[float]] = {}
        self.deaths: dict[str, list[float]] = {}  # monotonic times each child name died unexpectedly
        self._pending_restarts: list[tuple[float, ChildSpec]] = []
        self._signals = 0
        self.pid = os.getpid()
        self.subreaper = False
        self.progress: Any = None  # deploy.progress.Progress while the services run

    # -- messages --------------------------------------------------------------------------------
    def say(self, message: str) -> None:
        text = f"tandem train: {message}"
        if self.progress is None or not self.progress.print_above(text):
            print(text, file=self.out, flush=True)
        log.info(message)

    def shout(self, message: str) -> None:
        banner = "!" * 78
        text = f"{banner}\ntandem train: {message}\n{banner}"
        # Above the live line when there is one: the terminal shows stdout and stderr alike.
        if self.progress is None or not self.progress.print_above(text):
            print(text, file=sys.stderr, flush=True)
        log.error(message)

    def start_progress(self) -> None:
        """The live progress line (deploy.progress); the run goes on without it if it fails."""
        from deploy.progress import Progress

        progress = Progress(self.plan.config.transport, self.out, self.plan.duration)
        try:
            progress.open()
        except Exception as error:  # noqa: BLE001 - a missing progress line must not stop training
            self.say(f"no progress line ({error}); `tandem metrics` shows the same figures")
            return
        self.progress = progress

    def stop_progress(self) -> None:
        if self.progress is not None:
            progress, self.progress = self.progress, None
            progress.close()

    # -- signals ---------------------------------------------------------------------------------
    def install_signal_handlers(self) -> dict[int, Any]:
        def handler(signum: int, _frame: Any) -> None:
            self._signals += 1
            if self._signals == 1:
                self.stop_reason = f"signal {signal.Signals(signum).name}"
                self.stop_requested.set()
            else:
                self.kill_now.set()

        previous = {}
        for sig in (signal.SIGINT, signal.SIGTERM, signal.SIGHUP):
            with contextlib.suppress(ValueError, OSError):
                previous[sig] = signal.signal(sig, handler)
        return previous

    # -- starting --------------------------------------------------------------------------------
    def spawn(self, spec: ChildSpec) -> Child:
        self.plan.log_dir.mkdir(parents=True, exist_ok=True)
        log_path = self.plan.log_dir / f"{spec.name}.log"
        log_file = open(log_path, "a", buffering=1, encoding="utf-8")
        log_file.write(f"\n===== {time.strftime('%Y-%m-%d %H:%M:%S')} tandem train starts {spec.service} "
                       f"{spec.instance_id}: {' '.join(spec.argv)}\n")
        log_file.flush()
        log_offset = log_file.tell()
        process = subprocess.Popen(
            spec.argv,
            stdin=subprocess.DEVNULL,
            stdout=log_file,
            stderr=subprocess.STDOUT,
            cwd=str(Path.cwd()),
            env=child_env(),
            start_new_session=True,
            preexec_fn=make_child_setup(self.pid),
        )
        child = Child(spec, process, log_path, log_file, log_offset=log_offset)
        self.children.append(child)
        log.info("started %s (%s %s) pid %d, log %s", spec.name, spec.service, spec.instance_id, process.pid, log_path)
        return child

    def wait_ready(self, child: Child, timeout: float) -> bool:
        """Wait for the child's ready line in its log; False if it exits or the time runs out."""
        if child.spec.ready_text is None:
            return True
        deadline = time.monotonic() + timeout
        offset = child.log_offset  # where this child's own output begins
        seen = ""
        while time.monotonic() < deadline and not self.stop_requested.is_set():
            try:
                with open(child.log_path, "r", encoding="utf-8", errors="replace") as handle:
                    handle.seek(offset)
                    seen += handle.read()
                    offset = handle.tell()
            except OSError:
                pass
            if child.spec.ready_text in seen:
                return True
            if child.poll() is not None:
                return False
            time.sleep(0.1)
        return False

    def start_all(self) -> bool:
        """Start every child in order; False when a fatal one failed to come up."""
        specs = build_specs(self.plan)
        for spec in specs:
            if self.stop_requested.is_set():
                return False
            child = self.spawn(spec)
            timeout = READY_TIMEOUT_S.get(spec.service)
            if timeout is None:
                continue
            if not self.wait_ready(child, timeout):
                if self.stop_requested.is_set():
                    return False
                code = child.poll()
                what = f"exited with status {code}" if code is not None else f"not ready after {timeout:.0f} s"
                if spec.service == ROUTER or code is not None:
                    self.shout(f"{spec.name} {what}; see {child.log_path}\n{tail(child.log_path)}")
                    self.exit_code = 1
                    return False
                self.say(f"warning: {spec.name} {what}; starting the rest anyway")
            elif spec.service == ROUTER:
                self.say(f"router ready on {self.plan.listen}")
        return True

    # -- watching --------------------------------------------------------------------------------
    def _restart_delay(self, spec: ChildSpec) -> float:
        now = time.monotonic()
        recent = [t for t in self.restarts.get(spec.name, []) if now - t < RESTART_WINDOW_S]
        recent.append(now)
        self.restarts[spec.name] = recent
        first, cap = ROUTER_RESTART_BACKOFF_S if spec.service == ROUTER else RESTART_BACKOFF_S
        return min(cap, first * 2 ** (len(recent) - 1))

    def check_children(self) -> None:
        for child in list(self.children):
            code = child.poll()
            if code is None or child.stopping:
                continue
            self.children.remove(child)
            child.signal_group(signal.SIGKILL)  # whatever it left in its group
            child.close_log()
            uptime = time.monotonic() - child.started
            message = (f"{child.spec.name} ({child.spec.service} {child.spec.instance_id}, pid {child.pid}) died "
                       f"unexpectedly with status {code} after {uptime:.0f} s; last lines of {child.log_path}:\n"
                       f"{tail(child.log_path)}")
            now = time.monotonic()
            deaths = [t for t in self.deaths.get(child.spec.name, []) if now - t < ESSENTIAL_CRASH_WINDOW_S] + [now]
            self.deaths[child.spec.name] = deaths
            if child.spec.essential and len(deaths) >= ESSENTIAL_CRASH_LIMIT:
                self.shout(message + f"\nit died {len(deaths)} times in {ESSENTIAL_CRASH_WINDOW_S:.0f} s: "
                           "stopping everything")
                self.exit_code = 1
                self.stop_reason = f"{child.spec.name} died"
                self.stop_requested.set()
                return
            delay = self._restart_delay(child.spec)
            self.shout(message + f"\nrestarting {child.spec.name} in {delay:.{0 if delay >= 1 else 2}f} s")
            self._pending_restarts.append((time.monotonic() + delay, restart_spec(self.plan, child.spec)))

    def start_pending(self) -> None:
        now = time.monotonic()
        due = [item for item in self._pending_restarts if item[0] <= now]
        for item in due:
            self._pending_restarts.remove(item)
            child = self.spawn(item[1])
            self.say(f"restarted {item[1].name} as {item[1].service} {item[1].instance_id} (pid {child.pid})")

    def reap_adopted(self) -> None:
        """Wait for grandchildren reparented to us (as a subreaper); never touches our own children."""
        if not self.subreaper:
            return
        import psutil

        ours = {child.pid for child in self.children}
        try:
            adopted = [p for p in psutil.Process(self.pid).children() if p.pid not in ours]
        except psutil.Error:
            return
        for process in adopted:
            with contextlib.suppress(ChildProcessError, OSError):
                if process.status() == psutil.STATUS_ZOMBIE:
                    os.waitpid(process.pid, os.WNOHANG)

    def watch(self) -> None:
        started = self.progress.started if self.progress is not None else time.monotonic()  # one clock for both
        last_reap = 0.0
        while not self.stop_requested.is_set():
            if self.progress is not None:
                self.progress.update()
            if self.plan.duration is not None and time.monotonic() - started >= self.plan.duration:
                self.stop_reason = f"--duration {self.plan.duration:g} s reached"
                self.stop_requested.set()
                break
            self.check_children()
            if self.stop_requested.is_set():
                break
            self.start_pending()
            if time.monotonic() - last_reap > 2.0:
                self.reap_adopted()
                last_reap = time.monotonic()
            self.stop_requested.wait(0.2)

    # -- stopping --------------------------------------------------------------------------------
    def stop_all(self) -> None:
        """SIGTERM in reverse start order by tier, SIGKILL survivors; within `plan.grace` s."""
        began = time.monotonic()
        grace = self.plan.grace
        self._pending_restarts.clear()
        for child in self.children:
            child.stopping = True
        tiers = [(services, began + share * grace) for services, share in STOP_TIERS]
        for child in self.children:
            if child.spec.service in EARLY_SIGTERM and child.poll() is None:
                child.signal_group(signal.SIGTERM)
        for services, deadline in tiers:
            members = [c for c in self.children if c.spec.service in services]
            if not members:
                continue
            for child in members:
                if child.poll() is None and child.spec.service not in EARLY_SIGTERM:
                    child.signal_group(signal.SIGTERM)
            tier_began = time.monotonic()
            while time.monotonic() < deadline and not self.kill_now.is_set():
                if all(c.poll() is not None for c in members):
                    break
                time.sleep(0.05)
            left = [c.spec.name for c in members if c.poll() is None]
            log.info("stop: %s %s in %.1f s%s", "/".join(services), "exited" if not left else "signalled",
                     time.monotonic() - tier_began, f"; still running: {', '.join(left)}" if left else "")
            if self.kill_now.is_set():
                break
        survivors = [c for c in self.children if c.poll() is None]
        for child in self.children:
            child.signal_group(signal.SIGKILL)  # survivors and anything left in their groups
        hard_deadline = began + grace + 0.4
        for child in self.children:
            with contextlib.suppress(subprocess.TimeoutExpired):
                child.process.wait(max(0.05, hard_deadline - time.monotonic()))
        for child in survivors:
            code = child.poll()
            if code == 0:  # it finished its exit between the last look and the SIGKILL: a clean stop
                continue
            message = f"{child.spec.name} (pid {child.pid}) did not stop within the grace period: killed"
            if child.spec.essential:
                self.shout(message)
            else:  # an actor, the evaluator or the recorder loses nothing that matters
                self.say(message)
        self.kill_adopted()
        for child in self.children:
            child.close_log()
        codes = {c.spec.name: c.poll() for c in self.children}
        self.say(f"stopped in {time.monotonic() - began:.1f} s; exit statuses: "
                 + ", ".join(f"{name}={code}" for name, code in codes.items()))
        self.children.clear()

    def kill_adopted(self) -> None:
        """SIGKILL and reap any descendant still around (grandchildren reparented to us)."""
        try:
            import psutil
        except ImportError:
            return
        try:
            leftovers = psutil.Process(self.pid).children(recursive=True)
        except psutil.Error:
            return
        ours = {child.pid for child in self.children}
        for process in leftovers:
            with contextlib.suppress(psutil.Error):
                if process.pid not in ours:
                    log.warning("killing leftover process %d (%s)", process.pid, " ".join(process.cmdline()[:4]))
                process.kill()
        psutil.wait_procs(leftovers, timeout=1.0)
        for process in leftovers:
            if process.pid not in ours:
                with contextlib.suppress(ChildProcessError, OSError):
                    os.waitpid(process.pid, os.WNOHANG)

    # -- all together ----------------------------------------------------------------------------
    def banner(self) -> None:
        plan = self.plan
        config = plan.config
        named = [s.name for s in build_specs(plan) if s.service != ACTOR]
        logs = ", ".join(f"{name}.log" for name in named) + (", actor-<i>.log" if plan.actors else "")
        learners = learner_services(config)
        lines = [
            f"run {plan.run!r}: router on {plan.listen}, buffer, {' and '.join(learners)}, {plan.actors} actor(s) x "
            f"{config.actor.num_envs} envs (explorer {config.actor.explorer}, episodes ended by "
            f"{config.episode.discriminator}){', evaluator' if plan.evaluator else ''} (config: {plan.source})",
            f"  config       {plan.config_path}",
            f"  logs         {plan.log_dir}/ ({logs})",
            f"  checkpoints  {plan.checkpoint_dir}",
        ]
        if plan.record:
            lines.append(f"  tensorboard  tensorboard --logdir {plan.tb_dir}")
        lines.append(f"  metrics      tandem metrics --connect {plan.endpoint} --run {plan.run}")
        lines.append(f"  more actors  tandem actor --connect {plan.endpoint} --config {plan.config_path} --envs K"
                     + ("" if not plan.listen.startswith("tcp/127.") else "  (listen on tcp/0.0.0.0 for other hosts)"))
        lines.append(f"  stop         Ctrl-C, or kill -TERM {self.pid}"
                     + (f"; stops by itself after {plan.duration:g} s" if plan.duration else ""))
        for line in lines:
            self.say(line)

    def run(self) -> int:
        previous = self.install_signal_handlers()
        self.subreaper = become_subreaper()
        try:
            write_config(self.plan)
            self.banner()
            if self.start_all():
                self.say(f"all {len(self.children)} services started")
                self.start_progress()
                self.watch()
            if self.stop_reason:
                self.say(f"stopping ({self.stop_reason})")
        except Exception as error:  # noqa: BLE001 - never leave children behind
            self.shout(f"launcher failed: {type(error).__name__}: {error}")
            self.exit_code = 1
        finally:
            self.stop_progress()  # its session closes while the router still answers
            self.stop_all()
            for sig, handler in previous.items():
                with contextlib.suppress(ValueError, OSError):
                    signal.signal(sig, handler)
        return self.exit_code
