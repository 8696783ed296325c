"""Across machines: router, buffer and learners on one host, actors on another.

The two hosts are network namespaces on this machine joined by a veth pair, made and removed by
the test. The actors only know the router's address (`--connect tcp/HOST:PORT`); the test checks
that their grids reach the buffer and that their metrics are seen on the router's host.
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


def _snapshot(host: str, endpoint: str, run: str) -> dict:
    result = subprocess.run(
        ["ip", "netns", "exec", host, sys.executable, "-m", "common.cli", "metrics", "--connect", endpoint,
         "--run", run, "--once", "--json", "--seconds", "4"],
        capture_output=True, text=True, timeout=60,
    )
    assert result.returncode == 0, result.stderr[-2000:]
    return json.loads(result.stdout)


def test_remote_actors_feed_the_buffer_and_report_metrics(two_hosts, tmp_path):
    host_a, host_b, address_a = two_hosts
    endpoint = f"tcp/{address_a}:7447"
    run = f"mh{uuid.uuid4().hex[:6]}"
    common = ["--run", run, "--preset", "smoke", "--connect", endpoint]
    processes = []
    logs = {name: open(tmp_path / f"{name}.log", "w") for name in ("router", "buffer", "actor")}
    try:
        processes.append(_start(host_a, "router", "--listen", endpoint, "--run", run, log=logs["router"]))
        time.sleep(2)
        processes.append(_start(host_a, "buffer", *common, log=logs["buffer"]))
        processes.append(_start(host_b, "actor", *common, "--envs", "2", "--id", "remote-actor", log=logs["actor"]))
        deadline = time.monotonic() + 120
        seen_actor = inserted = False
        while time.monotonic() < deadline and not (seen_actor and inserted):
            time.sleep(3)
            for process in processes:
                assert process.poll() is None, f"a service exited: see {tmp_path}"
            snapshot = _snapshot(host_a, endpoint, run)
            latest = snapshot.get("latest", {})
            seen_actor = any(key.startswith("actor/remote-actor") for key in latest)
            buffer = next((v.get("fields", {}) for k, v in latest.items() if k.startswith("buffer/")), {})
            inserted = (buffer.get("inserted_total") or 0) > 0
        assert seen_actor, "the remote actor's metrics never reached the router's host"
        assert inserted, "the remote actor's grids never reached the buffer"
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
