"""What a new user meets at the front door (issue 9): one-line errors, pipes, no router; and the
commands dispatched by the modules common/topology.py names."""

from __future__ import annotations

import subprocess
import sys

import pytest

from common.cli import main as cli_main
from tests.zenoh_fixtures import REPO_ROOT


@pytest.mark.parametrize("args, message", [
    (["--preset", "nope"], "unknown preset 'nope'"),
    (["--set", "world.bad=1"], "unknown config field 'world.bad'"),
    (["--set", "world.step=abc"], "world.step: expected a number, got 'abc'"),
    (["--config", "/nonexistent/tandem.toml"], "cannot read config /nonexistent/tandem.toml"),
])
def test_config_errors_are_one_line_and_status_2(args, message, capsys):
    assert cli_main(["config", *args]) == 2
    captured = capsys.readouterr()
    assert captured.out == ""
    assert captured.err.startswith(f"tandem config: error: {message}") and captured.err.count("\n") == 1


def test_service_config_errors_are_one_line_too(capsys):
    assert cli_main(["metrics", "--preset", "nope", "--once", "--seconds", "0"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("tandem metrics: error: unknown preset 'nope'") and err.count("\n") == 1


def test_a_reader_that_stops_early_is_no_error():
    """`tandem config | head`: the reader closes the pipe before tandem writes; no BrokenPipeError."""
    process = subprocess.Popen([sys.executable, "-m", "common.cli", "config", "--preset", "smoke"], cwd=REPO_ROOT,
                               stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    process.stdout.close()  # long before the interpreter has started and written anything
    err = process.stderr.read()
    assert process.wait(120) == 1  # the status Python's own recipe gives a broken pipe
    assert err == ""


def test_no_router_says_what_to_do(capsys, caplog):
    from tests.zenoh_fixtures import free_port

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    # --wait 1: the default 10 s of retrying would only slow the suite down
    assert cli_main(["metrics", "--connect", endpoint, "--once", "--seconds", "0", "--wait", "1"]) == 1
    err = capsys.readouterr().err
    assert f"tandem metrics: error: cannot reach the router at {endpoint} (no answer for 1 s)" in err
    assert "`tandem router`" in err and "--connect" in err
    assert ".rs:" not in err and ".rs:" not in caplog.text  # zenoh's Rust source location, nor in the warning
    assert "retrying" in caplog.text


def test_commands_are_dispatched_from_the_topology():
    """Every service command is handed to the module its entry in common/topology.py names, with
    that entry's help, and the benchmarks resolve to what `tandem bench` calls."""
    import common.cli as cli
    from common.cli import tools
    from common.topology import TOPOLOGY

    assert cli.SERVICES == {service.name: service.help for service in TOPOLOGY.services}
    for command in cli.SERVICES:
        module = cli._service_module(command)
        assert module.__name__ == TOPOLOGY.service(command).module
        assert callable(module.add_arguments) and callable(module.run)
    for target in tools.BENCHMARKS:
        assert callable(tools._benchmark(target))
