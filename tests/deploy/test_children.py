"""`deploy.children`: a child started with `make_child_setup` dies with its SIGKILLed parent."""

from __future__ import annotations

import os
import subprocess
import sys
import time

import psutil

from tests.zenoh_fixtures import REPO_ROOT


CHILD_HOLDER = """
import os, subprocess, sys, time
from deploy.children import make_child_setup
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
