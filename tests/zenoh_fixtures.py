"""Pytest fixtures for tests against a real Zenoh router, started as its own process.

Import the fixtures you need into a test module (``from tests.zenoh_fixtures import
zenoh_router, zenoh_session, run_keys``); conftest.py stays the lead's. Each router listens on a
free loopback port, and `run_keys` gives every test its own run name, so tests sharing one router
never see each other's traffic.
"""

from __future__ import annotations

import contextlib
import os
import queue
import signal
import socket
import subprocess
import sys
import threading
import time
import uuid
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import pytest

from common.transport.session import open_session
from common.transport.keys import Keys

REPO_ROOT = Path(__file__).resolve().parent.parent


def free_port() -> int:
    """A TCP port on 127.0.0.1 that was free a moment ago."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


def wait_until(predicate: Callable[[], bool], timeout: float, interval: float = 0.01) -> bool:
    deadline = time.monotonic() + timeout
    while True:
        if predicate():
            return True
        if time.monotonic() >= deadline:
            return False
        time.sleep(interval)


def wait_for_matching(entity: Any, timeout: float) -> bool:
    """Block until a zenoh publisher (or querier) has a matching subscriber (or queryable), as
    zenoh itself reports it, or `timeout` seconds pass; returns whether it matched. Pub/sub keeps
    no history, so a test that must not lose its first messages waits on this, not on a sleep."""
    if entity.matching_status.matching:
        return True
    matched = threading.Event()
    listener = entity.declare_matching_listener(lambda status: status.matching and matched.set())
    try:
        # Checked again: a match made while the listener was being declared is not reported.
        return entity.matching_status.matching or matched.wait(timeout)
    finally:
        with contextlib.suppress(Exception):
            listener.undeclare()


def wait_for_subscribers(publisher: Any, timeout: float) -> bool:
    """`wait_for_matching` for a MessagePublisher or MetricsPublisher (the zenoh publisher inside)."""
    while hasattr(publisher, "_publisher"):
        publisher = publisher._publisher
    return wait_for_matching(publisher, timeout)


def wait_for_queryable(session: Any, key: str, timeout: float) -> bool:
    """Block until a queryable on `key` is reachable from `session` (`wait_for_matching` on a
    querier declared for the purpose), or `timeout` seconds pass; returns whether it is."""
    querier = session.declare_querier(key)
    try:
        return wait_for_matching(querier, timeout)
    finally:
        with contextlib.suppress(Exception):
            querier.undeclare()


class ChildProcess:
    """A Python child whose stdout lines are read on a thread; waits for a ready line."""

    def __init__(self, args: list[str], ready_text: str, timeout: float = 15.0) -> None:
        env = dict(os.environ)
        env["PYTHONPATH"] = str(REPO_ROOT) + os.pathsep + env.get("PYTHONPATH", "")
        env.setdefault("PYTHONUNBUFFERED", "1")
        self.process = subprocess.Popen(
            [sys.executable, *args],
            cwd=REPO_ROOT,
            env=env,
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            text=True,
        )
        self.lines: queue.Queue[str] = queue.Queue()
        self.output: list[str] = []
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()
        deadline = time.monotonic() + timeout
        while True:
            remaining = deadline - time.monotonic()
            if remaining <= 0 or self.process.poll() is not None and self.lines.empty():
                self.kill()
                raise RuntimeError(f"{args} did not print {ready_text!r}; output:\n" + "".join(self.output))
            try:
                line = self.lines.get(timeout=min(remaining, 0.1))
            except queue.Empty:
                continue
            if ready_text in line:
                break

    def _read(self) -> None:
        assert self.process.stdout is not None
        for line in self.process.stdout:
            self.output.append(line)
            self.lines.put(line)

    @property
    def pid(self) -> int:
        return self.process.pid

    def signal(self, sig: int) -> None:
        if self.process.poll() is None:
            self.process.send_signal(sig)

    def wait(self, timeout: float) -> int | None:
        try:
            return self.process.wait(timeout)
        except subprocess.TimeoutExpired:
            return None

    def kill(self) -> None:
        if self.process.poll() is None:
            self.process.kill()
        self.wait(5)

    def stop(self, timeout: float = 5.0) -> int | None:
        """SIGTERM, then SIGKILL if it has not exited within `timeout`."""
        self.signal(signal.SIGTERM)
        code = self.wait(timeout)
        if code is None:
            self.kill()
        return code


class RouterProcess(ChildProcess):
    """`python -m services.router.main` on a free loopback port."""

    def __init__(self, port: int | None = None, extra: list[str] | None = None) -> None:
        self.port = port or free_port()
        self.endpoint = f"tcp/127.0.0.1:{self.port}"
        super().__init__(
            ["-m", "services.router.main", "--listen", self.endpoint, "--metrics-interval", "0.5", *(extra or [])],
            ready_text="tandem router ready",
        )


TOKEN_HOLDER = """
import sys, time
from common.transport.membership import declare_alive
from common.transport.session import open_session
from common.transport.keys import Keys
endpoint, run, service, ident = sys.argv[1:5]
with open_session("client", connect=[endpoint]) as session:
    token = declare_alive(session, Keys(run), service, ident)
    print("token declared", flush=True)
    while True:  # holds the token until killed
        time.sleep(1)
"""


def start_token_holder(endpoint: str, run: str, service: str, ident: str) -> ChildProcess:
    """A child process that holds the liveliness token alive/<service>/<ident> until killed."""
    return ChildProcess(["-c", TOKEN_HOLDER, endpoint, run, service, ident], ready_text="token declared")


@pytest.fixture(scope="module")
def zenoh_router() -> Iterator[RouterProcess]:
    """A router process for the whole module; yields the RouterProcess (see .endpoint)."""
    router = RouterProcess()
    try:
        yield router
    finally:
        router.stop()


@pytest.fixture
def zenoh_session(zenoh_router: RouterProcess):
    """A client session to the module's router, closed after the test."""
    with open_session("client", connect=[zenoh_router.endpoint], wait=5.0) as session:
        yield session


@pytest.fixture
def learner_session(zenoh_router: RouterProcess, run_keys: Keys):
    """A factory: ``learner_session(kind)`` is a client session to the module's router opened as
    the test run's `kind` learner, with its pinned id (`pinned_source_id`): the services follow
    weights only from that session. Closed after the test."""
    from common.transport.versions import pinned_source_id

    with contextlib.ExitStack() as stack:
        sessions: dict[str, Any] = {}

        def open_as(kind: str):
            if kind not in sessions:
                sessions[kind] = stack.enter_context(open_session(
                    "client", connect=[zenoh_router.endpoint], wait=5.0,
                    extra={"id": pinned_source_id(run_keys.run, kind)}))
            return sessions[kind]

        yield open_as


@pytest.fixture
def run_keys() -> Keys:
    """Keys of a run name unique to this test."""
    return Keys(f"test-{uuid.uuid4().hex[:10]}")
