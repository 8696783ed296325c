"""`deploy.supervisor`: the stop tiers, and stopping real children that exit on SIGTERM or ignore it."""

from __future__ import annotations

import io
import signal
import sys

import pytest

from common.topology import TOPOLOGY
from deploy import supervisor
from deploy.children import Child, tail
from deploy.plan import ChildSpec, resolve
from tests.deploy.test_plan import parse


def test_stop_tiers():
    assert [tier[0] for tier, _ in supervisor.STOP_TIERS] == ["actor", "learner-explorer", "buffer", "record", "router"]
    assert supervisor.STOP_TIERS[0][0] == ("actor", "evaluator")


IGNORES_SIGTERM = ("import signal, time; signal.signal(signal.SIGTERM, signal.SIG_IGN); print('ready', flush=True); "
                   "time.sleep(120)")
EXITS_ON_SIGTERM = ("import signal, sys, time; signal.signal(signal.SIGTERM, lambda *_: sys.exit(0)); "
                    "print('ready', flush=True); time.sleep(120)")


@pytest.mark.timeout(240)
def test_stop_tells_the_recorder_first_and_keeps_the_banner_for_what_matters(tmp_path, capsys, monkeypatch):
    """Real children that stop on SIGTERM or ignore it: the recorder is told to stop before anyone
    else (and once); a killed actor is reported in a plain line, a killed buffer with the banner."""
    out = io.StringIO()
    launcher = supervisor.Launcher(resolve(parse("--logdir", str(tmp_path), "--actors", "0", "--grace", "1")),
                                   out=out)
    scripts = {"actor": IGNORES_SIGTERM, "learner-explorer": EXITS_ON_SIGTERM, "buffer": IGNORES_SIGTERM,
               "record": EXITS_ON_SIGTERM}
    try:
        for service, script in scripts.items():
            name = "actor-0" if service == "actor" else service
            child = launcher.spawn(ChildSpec(name, service, [sys.executable, "-c", script], "0", ready_text="ready",
                                             essential=TOPOLOGY.service(service).launch.essential))
            assert launcher.wait_ready(child, 90), tail(child.log_path)
        signals: list[tuple[str, int]] = []
        signal_group = Child.signal_group

        def recorded(child, sig):
            signals.append((child.spec.name, sig))
            signal_group(child, sig)

        monkeypatch.setattr(Child, "signal_group", recorded)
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
