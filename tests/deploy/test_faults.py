"""Fault test (issue 10, acceptance): one real smoke deployment, each service `kill -9`ed in turn.

For the actor, each learner, the evaluator and the buffer it shows that the launcher restarts
it, that both weight versions keep rising afterwards (a restarted learner continues above its
own last version), and, for the buffer, that the restarted buffer reloads (snapshot + journal)
at least every grid it had reported storing before the kill: what a kill can lose is only the
batches still queued in its subscriber and those sent while it is down (services/buffer/main.py,
docs/reliability.md). Last the router (issue 20): the launcher restarts it on the same
endpoint, every service reconnects by itself, the buffer keeps what it stored, and both weight
versions rise again; the run then stops cleanly, leaving no process behind. The pause is printed.
Waits are generous; no timing is asserted.
"""

from __future__ import annotations

import os
import re
import signal
import time
import uuid

import pytest

from common.transport.session import open_session
from common.transport.keys import Keys
from services.metrics.watcher import MetricsWatcher
from tests.deploy.test_launch import LauncherRun, _survivors, _wait
from tests.zenoh_fixtures import free_port

KINDS = ("explorer", "discriminator")
VICTIMS = ("buffer", "actor", "learner-discriminator", "learner-explorer", "evaluator", "router")


def _fields(watch: MetricsWatcher, service: str) -> dict:
    return next((entry["fields"] for (name, _), entry in watch.snapshot()["latest"].items() if name == service), {})


@pytest.mark.timeout(1500)
def test_each_service_killed_in_turn_restarts_and_training_goes_on(tmp_path):
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    run_name = f"faults-{uuid.uuid4().hex[:6]}"
    logdir = (tmp_path / "run").resolve()
    argv = ["--preset", "smoke", "--actors", "1", "--no-record", "--run", run_name, "--listen", endpoint,
            "--logdir", str(logdir), "--set", "evaluator.trials=4", "--set", "evaluator.interval=10",
            "--set", "buffer.capacity=1000000"]  # no eviction: every grid stored before the kill must come back
    run = LauncherRun(argv, tmp_path / "launcher.out")
    try:
        _wait(lambda: "router ready" in run.text(), 120, "router ready", run, logdir)
        with open_session("client", connect=[endpoint], wait=30.0) as session, \
                MetricsWatcher(session, Keys(run_name)) as watch:

            def versions() -> dict[str, int]:
                return dict(watch.snapshot()["versions"])

            _wait(lambda: all(versions().get(k, 0) >= 2 for k in KINDS) and (_fields(watch, "buffer").get("size") or 0)
                  > 0, 300, "both learners publishing and grids stored", run, logdir)
            for victim_service in VICTIMS:
                [victim] = run.services(victim_service)
                restarts_before = run.text().count("restarted ")
                before = versions()
                stored = None
                if victim_service == "buffer":
                    # what the buffer last reported storing, from the process about to be killed
                    _wait(lambda: _fields(watch, "buffer").get("pid") == victim.pid, 30, "the buffer's metrics",
                          run, logdir)
                    stored = _fields(watch, "buffer")
                    assert stored["size"] < stored["capacity"], "the store must not evict during the test"
                size_before = _fields(watch, "buffer").get("size") or 0
                os.kill(victim.pid, signal.SIGKILL)
                killed_at = time.monotonic()

                # it restarts: a new process of the same service, and (via metrics) it is running
                _wait(lambda: run.text().count("restarted ") > restarts_before, 120,
                      f"the launcher restarting {victim_service}", run, logdir)
                [replacement] = _wait(lambda: [p for p in run.services(victim_service) if p.pid != victim.pid] or None,
                                      60, f"a new {victim_service} process", run, logdir)
                if victim_service == "router":
                    print(f"router killed: restarted as pid {replacement.pid} "
                          f"{time.monotonic() - killed_at:.1f} s after the kill")
                if victim_service != "actor":  # an actor has a fresh id; the others report under their own
                    _wait(lambda: _fields(watch, victim_service).get("pid") == replacement.pid, 240,
                          f"metrics from the restarted {victim_service}", run, logdir)
                if stored is not None:
                    reloaded = _fields(watch, "buffer")
                    log = (logdir / "logs" / "buffer.log").read_text(errors="replace")
                    start = log.rfind("tandem train starts buffer")
                    # what it reloaded (snapshot + journal) before its subscribers opened
                    found = (re.search(r"after the snapshot: (\d+) grids stored", log[start:])
                             or re.search(r"reloaded (\d+) grids", log[start:]))
                    assert found, log[start:][-2000:]
                    first_report = int(found.group(1))
                    # every grid it reported storing before the kill came back
                    print(f"buffer killed after reporting {stored['size']} grids stored; the restarted one "
                          f"reloaded {first_report}")
                    assert first_report >= stored["size"], (first_report, stored["size"])
                    assert reloaded["size"] >= stored["size"]
                    # and it stores new grids again
                    _wait(lambda: (_fields(watch, "buffer").get("size") or 0) > first_report, 180,
                          "new grids in the restarted buffer", run, logdir)

                # weight versions keep rising, above what was published before the kill
                _wait(lambda: all(versions().get(k, 0) > before.get(k, 0) for k in KINDS), 300,
                      f"both weight versions rising after the {victim_service} kill", run, logdir)
                if victim_service == "router":
                    # nothing the buffer stored was lost while its router was away
                    print(f"router killed: both weight versions rose again {time.monotonic() - killed_at:.1f} s "
                          "after the kill")
                    assert (_fields(watch, "buffer").get("size") or 0) >= size_before

            assert run.process.poll() is None, "no kill may stop the run"
            run.process.send_signal(signal.SIGTERM)
            code = run.process.wait(60)
        assert code == 0, run.text()[-3000:]
        deadline = time.monotonic() + 10
        while _survivors(run, logdir) and time.monotonic() < deadline:
            time.sleep(0.2)
        assert not _survivors(run, logdir), _survivors(run, logdir)
    finally:
        run.kill()
