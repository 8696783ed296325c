"""Whole-file writes that readers never see half done.

`write_atomically`: a temporary sibling, fsynced, then renamed over the target, so readers see the
old file or the new one and never half of one. Every state file of the services is written so:
checkpoints and their sidecars, a learner's published version and schedule, the buffer's snapshot
and its ``buffer.json``. Like `common.config` it sits below every room and imports none of them
(only the standard library: the buffer does not import torch).
"""

from __future__ import annotations

import os
import threading
from collections.abc import Callable
from pathlib import Path
from typing import BinaryIO


def write_atomically(path: str | os.PathLike, data: bytes | str | Callable[[BinaryIO], None], *,
                     fsync: bool = True) -> Path:
    """Write `path` whole or not at all: `data` (bytes, text as UTF-8, or a function that writes
    into the open binary file) goes to a temporary sibling, which is flushed, fsynced (unless
    `fsync` is False) and renamed over `path`. The parent folder is made when missing. On any
    error the temporary file is removed and `path` is left as it was. Returns `path`."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    # Unique per process and thread, so that concurrent writers never write into one temp file.
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}-{threading.get_ident()}")
    try:
        with open(tmp, "wb") as handle:
            if callable(data):
                data(handle)
            else:
                handle.write(data.encode("utf-8") if isinstance(data, str) else data)
            handle.flush()
            if fsync:
                os.fsync(handle.fileno())
        os.replace(tmp, path)  # readers see the old file or the new one, never half of one
    finally:
        if tmp.exists():
            tmp.unlink()
    return path
