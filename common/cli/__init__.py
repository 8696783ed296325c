"""The front door: `tandem ...` (`main`, pyproject's entry point) and `python -m common.cli SERVICE`
(`__main__.py`, how the launcher starts each service).

`main` hands a service command to its module and every other command to the handler the parser
hangs on it. An error the user can fix (a bad option, config, file or checkpoint, no router) is
one line and a status of 2 (1: no router); anything else keeps its traceback, as a bug. The
commands live in the package's modules:

    parser.py    every command's options and help (`build_parser`), the services' names
    evaluate.py  `tandem eval`, `tandem sweep noise`, `tandem calibration`
    tables.py    `tandem table`, `tandem plot`: the paper's Table I and figures from eval files
    tools.py     `tandem objects`, `classify`, `bench`, `export`, `config`, `certs`

Services live in `services/<name>/main.py`, each exposing `add_arguments(parser)` and
`run(args) -> int`, and are declared, with `deploy`'s commands, in common/topology.py, which
names each one's module. They are imported only when invoked, so `tandem eval` never loads zenoh
and `tandem actor` never loads matplotlib; so is every room a command uses, inside the command's
own function, so that `tandem config` or `tandem eval --help` loads neither torch nor PyBullet.

This package is the front door: it may import any room of `common`, the services and `deploy`
(to start them), and no module of `common`, `services` or `deploy` imports it (`.importlinter`
says so). The trial options it shares with `tandem robot` live below it
(`common.evaluation.options`).
"""

from __future__ import annotations

import argparse
import importlib
import os
import sys

from common.cli.parser import SERVICES, build_parser
from common.evaluation.options import UsageError
from common.topology import TOPOLOGY


def _service_module(command: str):
    """The module of a service command, named by its entry in common/topology.py and imported
    here, only when invoked (so `tandem eval` never loads zenoh). tests/common/test_topology.py
    imports every entry's module, so a misspelt one fails there, not in a user's hands."""
    return importlib.import_module(TOPOLOGY.service(command).module)


def _run(argv: list[str]) -> int:
    if argv and argv[0] in SERVICES:
        module = _service_module(argv[0])
        parser = argparse.ArgumentParser(prog=f"tandem {argv[0]}", description=SERVICES[argv[0]])
        module.add_arguments(parser)
        return int(module.run(parser.parse_args(argv[1:])) or 0)
    parser = build_parser()
    args = parser.parse_args(argv)
    return int(args.handler(args) or 0)


def _user_error(error: Exception) -> tuple[str, int] | None:
    """(one line, exit status) for an error the user can fix by changing the command, its files or
    its router; None for anything else, which keeps its traceback because it is a bug.

    The error classes are imported here, after the fact: a command that never loaded torch or
    zenoh does not load them only to be able to catch their errors.
    """
    from common.config.schema import ConfigError

    if isinstance(error, (UsageError, ConfigError)):
        return str(error), 2
    if isinstance(error, FileNotFoundError):
        return (f"no such file: {error.filename}" if error.filename else str(error)), 2
    from common.nets.checkpoint import CheckpointError

    if isinstance(error, CheckpointError):  # wrong kind, object set or architecture; unreadable
        return str(error), 2
    from common.transport.security import SecurityConfigError
    from common.transport.session import RouterUnreachable

    if isinstance(error, SecurityConfigError):
        return str(error), 2
    if isinstance(error, RouterUnreachable):
        return str(error), 1
    return None


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    command = f"tandem {argv[0]}" if argv and not argv[0].startswith("-") else "tandem"
    try:
        code = _run(argv)
        sys.stdout.flush()  # a reader that went away shows here, where it is handled, not at exit
        return code
    except BrokenPipeError:
        # `tandem config | head`: the reader has all it wanted. The Python docs' recipe (signal
        # module, "Note on SIGPIPE"): point stdout at /dev/null, as Python flushes it again at exit.
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
        return 1
    except Exception as error:
        found = _user_error(error)
        if found is None:
            raise
        message, code = found
        print(f"{command}: error: {message}", file=sys.stderr)
        return code
