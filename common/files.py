"""Whole-file writes that readers never see half done.

`write_atomically`: a temporary sibling, fsynced, then renamed over the target, so readers see the
old file or the new one and never half of one. Every state file of the services is written so:
checkpoints and their sidecars, a learner's published version and schedule, the buffer's snapshot
and its ``buffer.json``. Like `common.config` it sits below every room and imports none of them
(only the standard library: the buffer does not import torch).

`keep_aside`: a state file that cannot be read is renamed ``<name>.<why>-<time>-<pid>``, never
deleted or overwritten, so that the service can start without it and a person can still look at
it. The buffer (snapshot, journal) and the learners (checkpoints, schedule, published version)
use this one function; `read_json_state` reads a small JSON state file with it.
"""

from __future__ import annotations

import json
import logging
import os
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any, BinaryIO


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


def keep_aside(path: str | os.PathLike, why: str) -> Path:
    """Rename a file that could not be read to ``<name>.<why>-<time>-<pid>`` (kept, never
    overwritten: the pid and the second make the name unique per process start). Returns the new
    path."""
    path = Path(path)
    target = path.with_name(f"{path.name}.{why}-{time.strftime('%Y%m%d-%H%M%S')}-{os.getpid()}")
    os.replace(path, target)
    return target


def read_json_state(path: str | os.PathLike, parse: Callable[[Any], Any], *, logger: logging.Logger,
                    instead: str, kept_aside: list[str] | None = None) -> Any:
    """`parse` of the JSON in `path`, or None when there is no such file. A file that is no JSON,
    or whose content `parse` refuses (ValueError, TypeError, KeyError, AttributeError), is set
    aside with `keep_aside(path, "unreadable")`, one error line names it, its new name and what
    the caller does `instead`, and None is returned: a damaged state file costs what it held,
    never the start of the service. The new path is appended to `kept_aside` when given."""
    path = Path(path)
    try:
        text = path.read_bytes().decode("utf-8")
    except FileNotFoundError:
        return None
    except (OSError, UnicodeDecodeError) as error:
        problem: BaseException = error
    else:
        try:
            return parse(json.loads(text))
        except (ValueError, TypeError, KeyError, AttributeError) as error:
            problem = error
    try:
        moved = keep_aside(path, "unreadable")
        kept = moved.name
        if kept_aside is not None:
            kept_aside.append(str(moved))
    except OSError as error:  # it stays where it is; the service still starts
        kept = f"nothing (cannot rename it: {error})"
    logger.error("%s is unreadable (%s: %s): kept as %s; %s", path, type(problem).__name__, problem, kept, instead)
    return None
