"""One child process of `tandem train`: how it is started so that it never outlives the launcher
(its own session, ``PR_SET_PDEATHSIG``, the launcher a child subreaper), its environment, its
process group signalled as one, and its log file.
"""

from __future__ import annotations

import contextlib
import ctypes
import ctypes.util
import os
import signal
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TextIO

from deploy.plan import ChildSpec

REPO_ROOT = Path(__file__).resolve().parent.parent

PR_SET_PDEATHSIG = 1
PR_SET_CHILD_SUBREAPER = 36


# --------------------------------------------------------------------------------------------
# Linux process hygiene


def _libc() -> Any:
    if not sys.platform.startswith("linux"):
        return None
    try:
        return ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6", use_errno=True)
    except OSError:
        return None


_LIBC = _libc()


def make_child_setup(parent_pid: int, death_signal: int = signal.SIGKILL):
    """A preexec_fn: die with `death_signal` when the parent dies; exit at once if it already has.

    PR_SET_PDEATHSIG follows the parent *thread* that forked, so children must be started from
    a thread that lives as long as the launcher (the main thread here).
    """

    def setup() -> None:
        if _LIBC is not None:
            _LIBC.prctl(PR_SET_PDEATHSIG, int(death_signal), 0, 0, 0)
        if os.getppid() != parent_pid:  # the launcher died between fork and prctl
            os._exit(1)

    return setup


def become_subreaper() -> bool:
    """Orphaned grandchildren get reparented to this process (so they can be found and killed)."""
    if _LIBC is None:
        return False
    return _LIBC.prctl(PR_SET_CHILD_SUBREAPER, 1, 0, 0, 0) == 0


def child_env() -> dict[str, str]:
    env = dict(os.environ)
    env["PYTHONUNBUFFERED"] = "1"
    env["PYTHONPATH"] = str(REPO_ROOT) + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
    return env


@dataclass
class Child:
    spec: ChildSpec
    process: subprocess.Popen
    log_path: Path
    log_file: TextIO
    log_offset: int = 0
    started: float = field(default_factory=time.monotonic)
    stopping: bool = False

    @property
    def pid(self) -> int:
        return self.process.pid

    def poll(self) -> int | None:
        return self.process.poll()

    def signal_group(self, sig: int) -> None:
        """Signal the child's whole process group (its session); fall back to the child alone."""
        if self.process.poll() is not None:
            with contextlib.suppress(ProcessLookupError, PermissionError):
                os.killpg(self.process.pid, sig)  # leftovers in its group
            return
        try:
            os.killpg(self.process.pid, sig)
        except (ProcessLookupError, PermissionError):
            with contextlib.suppress(ProcessLookupError):
                self.process.send_signal(sig)

    def close_log(self) -> None:
        with contextlib.suppress(Exception):
            self.log_file.close()


def tail(path: Path, lines: int = 20) -> str:
    try:
        with open(path, "rb") as handle:
            handle.seek(0, os.SEEK_END)
            size = handle.tell()
            handle.seek(max(0, size - 16384))
            text = handle.read().decode("utf-8", "replace")
    except OSError:
        return ""
    return "\n".join(text.splitlines()[-lines:])
