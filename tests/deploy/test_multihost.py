"""Across machines: router, buffer and learners on one host, actors on another.

The two hosts are network namespaces on this machine joined by a veth pair, made and removed by
the test. The actors only know the router's address (`--connect tls/HOST:PORT`); the test checks
that their grids reach the buffer and that their metrics are seen on the router's host, with
zenoh's TLS, user/password login and access control all switched on.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
import uuid

import pytest

pytestmark = pytest.mark.skipif(
    os.geteuid() != 0 or shutil.which("ip") is None, reason="needs root and iproute2 for network namespaces"
)

SUBNET = "10.211.{}.{}"  # addresses of our own namespaced test hosts only


def _ip(*args: str) -> None:
    subprocess.run(["ip", *args], check=True, capture_output=True, timeout=30)


@pytest.fixture
def two_hosts():
    tag = uuid.uuid4().hex[:6]
    host_a, host_b = f"tdm-a-{tag}", f"tdm-b-{tag}"
    veth_a, veth_b = f"tva{tag}", f"tvb{tag}"
    octet = int(tag[:2], 16) % 200 + 20
    address_a, address_b = SUBNET.format(octet, 1), SUBNET.format(octet, 2)
    try:
        _ip("netns", "add", host_a)
        _ip("netns", "add", host_b)
        _ip("link", "add", veth_a, "type", "veth", "peer", "name", veth_b)
        _ip("link", "set", veth_a, "netns", host_a)
        _ip("link", "set", veth_b, "netns", host_b)
        for host, veth, address in ((host_a, veth_a, address_a), (host_b, veth_b, address_b)):
            _ip("-n", host, "addr", "add", f"{address}/24", "dev", veth)
            _ip("-n", host, "link", "set", veth, "up")
            _ip("-n", host, "link", "set", "lo", "up")
        yield host_a, host_b, address_a
    finally:
        for host in (host_a, host_b):
            subprocess.run(["ip", "netns", "pids", host], capture_output=True)
            pids = subprocess.run(["ip", "netns", "pids", host], capture_output=True, text=True).stdout.split()
            for pid in pids:
                try:
                    os.kill(int(pid), signal.SIGKILL)
                except (ProcessLookupError, ValueError):
                    pass
            subprocess.run(["ip", "netns", "del", host], capture_output=True)


def _start(host: str, *args: str, log) -> subprocess.Popen:
    command = ["ip", "netns", "exec", host, sys.executable, "-m", "common.cli", *args]
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    return subprocess.Popen(command, stdout=log, stderr=subprocess.STDOUT, env=env, cwd=os.getcwd())


def _wait_for_line(path, text: str, process: subprocess.Popen, timeout: float = 60.0) -> None:
    """Until a child that logs to `path` has printed `text` (it is ready), or fail."""
    deadline = time.monotonic() + timeout
    while text not in path.read_text():
        assert process.poll() is None, f"{path.name}: exited before printing {text!r}:\n{path.read_text()[-2000:]}"
        assert time.monotonic() < deadline, f"{path.name}: no {text!r} within {timeout} s:\n{path.read_text()[-2000:]}"
        time.sleep(0.05)


def _snapshot(host: str, endpoint: str, run: str, security: list[str]) -> dict:
    result = subprocess.run(
        ["ip", "netns", "exec", host, sys.executable, "-m", "common.cli", "metrics", "--connect", endpoint,
         "--run", run, "--once", "--json", "--seconds", "4", *security],
        capture_output=True, text=True, timeout=60,
    )
    assert result.returncode == 0, result.stderr[-2000:]
    return json.loads(result.stdout)


# A rogue or a learner on a host: serve explorer weights and announce a version ("serve"), or look
# for them ("query": prints how many replies and notices it got, as JSON). Sessions are opened as
# services open them, from the same transport fields.
PROBE = """
import json, sys, time
from common.config.build import build_config
from common.transport.query import request
from common.transport.session import open_client
from common.transport.keys import Keys
mode, role, run, *overrides = sys.argv[1:]
keys = Keys(run)
transport = build_config(overrides=overrides).transport
try:
    session_context = open_client(transport, role=role, wait=0.0)
    session = session_context.__enter__()
except Exception as error:
    # zenoh's own words (RouterUnreachable keeps them as .reason): refused by the router, not by us
    print(json.dumps({"opened": False, "error": str(getattr(error, "reason", error))[:300]}), flush=True)
    sys.exit(0)
serve = keys.weights_serve("explorer")
if mode == "serve":
    queryable = session.declare_queryable(serve, lambda query: query.reply(serve, b"weights-of-" + role.encode()),
                                          complete=True)
    print("serving", flush=True)
    while True:  # notices every 0.2 s, as a learner re-sends its latest version
        session.put(keys.weights_notice("explorer"), b"notice-of-" + role.encode())
        time.sleep(0.2)
notices = []
subscriber = session.declare_subscriber(keys.weights_notice("explorer"), lambda s: notices.append(s.payload.to_bytes()))
replies = []
for _ in range(6):
    replies += [r.payload.decode() for r in request(session, serve, timeout=1.0) if r.ok]
    if replies and notices:
        break
    # A window, not a wait for readiness: what must not arrive (a rogue's weights and notices)
    # gets the same six tries as what must.
    time.sleep(0.3)
subscriber.undeclare()
print(json.dumps({"opened": True, "replies": sorted(set(replies)), "notices": sorted({n.decode() for n in notices})}),
      flush=True)
session_context.__exit__(None, None, None)
"""


def _probe(host: str, mode: str, role: str, run: str, security: list[str], log=None):
    overrides = [item for item in security if item != "--set"]
    command = ["ip", "netns", "exec", host, sys.executable, "-c", PROBE, mode, role, run, *overrides]
    if mode == "serve":
        return subprocess.Popen(command, stdout=log, stderr=subprocess.STDOUT, cwd=os.getcwd())
    result = subprocess.run(command, capture_output=True, text=True, timeout=60, cwd=os.getcwd())
    assert result.returncode == 0, result.stderr[-2000:]
    return json.loads(result.stdout.strip().splitlines()[-1])


def _security(tmp_path, address: str, endpoint: str) -> tuple[list[str], dict]:
    """--set arguments that switch on TLS, login and access control, and the files behind them.
    Each host gets only what it needs: the actors' host the CA and the actor's password."""
    from common.transport.certs import write_dev_pki

    files = write_dev_pki(tmp_path / "pki", [address])
    tls = [f"transport.tls_ca={files['ca']}", f"transport.router={endpoint}"]
    router = [f"transport.listen={endpoint}", f"transport.tls_certificate={files['router']}",
              f"transport.tls_private_key={files['router_key']}", f"transport.users_file={files['users']}",
              "transport.access_control=true"]

    def login(role: str) -> list[str]:
        return [f"transport.credentials_file={files[f'credentials:{role}']}"]

    def args(items: list[str]) -> list[str]:
        return [part for item in items for part in ("--set", item)]

    return args(tls + router), {role: args(tls + login(role)) for role in
                                ("buffer", "actor", "observer", "learner-explorer")} | {"none": args(tls)}


def test_remote_actors_feed_the_buffer_and_report_metrics_with_security_on(two_hosts, tmp_path):
    """TLS, user/password login and access control all on, across two hosts (issue 10, finding 1).

    The remote actor's grids reach the buffer and its metrics the observer; a client without
    credentials is refused, and an actor's credentials cannot serve weights or announce a version,
    where a learner's can."""
    host_a, host_b, address_a = two_hosts
    endpoint = f"tls/{address_a}:7447"
    run = f"mh{uuid.uuid4().hex[:6]}"
    router_security, security = _security(tmp_path, address_a, endpoint)
    common = ["--run", run, "--preset", "smoke", "--connect", endpoint]
    processes = []
    logs = {name: open(tmp_path / f"{name}.log", "w") for name in ("router", "buffer", "actor", "rogue", "learner")}
    try:
        processes.append(_start(host_a, "router", "--listen", endpoint, "--run", run, *router_security,
                                log=logs["router"]))
        _wait_for_line(tmp_path / "router.log", "tandem router ready", processes[-1])
        processes.append(_start(host_a, "buffer", *common, *security["buffer"], log=logs["buffer"]))
        processes.append(_start(host_b, "actor", *common, *security["actor"], "--envs", "2", "--id", "remote-actor",
                                log=logs["actor"]))
        deadline = time.monotonic() + 120
        seen_actor = inserted = False
        while time.monotonic() < deadline and not (seen_actor and inserted):
            time.sleep(3)  # paces the polls: each snapshot is a process of its own, watching for 4 s
            for process in processes:
                assert process.poll() is None, f"a service exited: see {tmp_path}"
            snapshot = _snapshot(host_a, endpoint, run, security["observer"])
            latest = snapshot.get("latest", {})
            seen_actor = any(key.startswith("actor/remote-actor") for key in latest)
            buffer = next((v.get("fields", {}) for k, v in latest.items() if k.startswith("buffer/")), {})
            inserted = (buffer.get("inserted_total") or 0) > 0
        assert seen_actor, "the remote actor's metrics never reached the router's host"
        assert inserted, "the remote actor's grids never reached the buffer"

        refused = _probe(host_b, "query", "observer", run, security["none"])
        assert refused["opened"] is False, f"a client without credentials got in: {refused}"
        assert "Unable to connect" in refused["error"], refused  # refused by the router, not by our own checks

        rogue = _probe(host_b, "serve", "actor", run, security["actor"], log=logs["rogue"])
        processes.append(rogue)
        _wait_for_line(tmp_path / "rogue.log", "serving", rogue)
        seen = _probe(host_a, "query", "actor", run, security["actor"])
        assert seen == {"opened": True, "replies": [], "notices": []}, f"the actor's weights got through: {seen}"

        learner = _probe(host_a, "serve", "learner-explorer", run, security["learner-explorer"], log=logs["learner"])
        processes.append(learner)
        _wait_for_line(tmp_path / "learner.log", "serving", learner)
        seen = _probe(host_b, "query", "actor", run, security["actor"])
        assert seen["replies"] == ["weights-of-learner-explorer"], seen
        assert seen["notices"] == ["notice-of-learner-explorer"], seen
        router_log = (tmp_path / "router.log").read_text()
        assert "beyond loopback" not in router_log and "access control on" in router_log
    finally:
        for process in reversed(processes):
            process.send_signal(signal.SIGTERM)
        for process in processes:
            try:
                process.wait(timeout=15)
            except subprocess.TimeoutExpired:
                process.kill()
        for log in logs.values():
            log.close()
