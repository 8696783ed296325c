"""Where zenoh leaves a trace of a message above the receive limit (issue 20, goal 5).

``python -m common.bench.oversize_trace [limit_bytes [size_bytes]]`` starts a zenoh router in a
child process with ``RUST_LOG=zenoh_transport=trace`` and zenoh's logging on, and the given
receive limit (default 1 MiB); then two client sessions (shared memory off, as across hosts):
one subscribes, the other puts 1,000 bytes, `size_bytes` (default 2 MiB) and 1,000 bytes. It
prints what `put()` returned, what the subscriber received, what the admin space holds (with
``?_stats=true`` too), and the router's log lines that are not per-fragment noise.
"""

from __future__ import annotations

import json
import os
import re
import socket
import subprocess
import sys
import tempfile
import time

NOISE = ("Received: TransportMessage", "First fragment received without start marker")
ANSI = re.compile(r"\x1b\[[0-9;]*m")


def _router(endpoint: str, limit: int, seconds: float) -> None:
    import zenoh

    from common.transport.session import make_config

    zenoh.init_log_from_env_or("warn")
    # The admin space switched on (the project's router leaves it off), to show it has no counter either.
    config = make_config("router", listen=[endpoint], shared_memory=False, max_message_bytes=limit,
                         extra={"adminspace/enabled": True, "adminspace/permissions/read": True})
    with zenoh.open(config):
        print("probe router ready", flush=True)
        time.sleep(seconds)


def run(limit: int = 1 << 20, size: int = 2 << 20, out=print) -> None:
    from common.transport.session import open_session

    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        endpoint = f"tcp/127.0.0.1:{probe.getsockname()[1]}"
    log = tempfile.NamedTemporaryFile("w+", suffix=".log", delete=False)
    env = {**os.environ, "RUST_LOG": "zenoh_transport=trace"}
    router = subprocess.Popen([sys.executable, "-m", "common.bench.oversize_trace", "--router", endpoint, str(limit)],
                              stdout=log, stderr=subprocess.STDOUT, env=env)
    try:
        deadline = time.monotonic() + 30
        while "probe router ready" not in open(log.name, errors="replace").read():
            if time.monotonic() > deadline or router.poll() is not None:
                raise RuntimeError(f"the probe router did not start; see {log.name}")
            time.sleep(0.1)
        received: list[int] = []
        with open_session("client", connect=[endpoint], shared_memory=False, max_message_bytes=limit) as receiver, \
                open_session("client", connect=[endpoint], shared_memory=False) as sender:
            subscriber = receiver.declare_subscriber("probe/oversize", lambda s: received.append(len(s.payload.to_bytes())))
            time.sleep(0.5)
            for n in (1000, size, 1000):
                out(f"put({n} bytes) returned {sender.put('probe/oversize', os.urandom(n))!r}")
                time.sleep(1.0)
            out(f"the subscriber received: {received}")
            for selector in ("@/*/router?_stats=true", "@/*/session/**?_stats=true"):
                for reply in sender.get(selector, timeout=2.0):
                    if reply.ok is not None:
                        text = reply.ok.payload.to_string()
                        out(f"admin {reply.ok.key_expr}: stats {'present' if 'stats' in json.loads(text) else 'absent'}")
            subscriber.undeclare()
    finally:
        router.terminate()
        router.wait(10)
    lines = [ANSI.sub("", line).strip() for line in open(log.name, errors="replace") if not any(n in line for n in NOISE)]
    out(f"router log ({log.name}), without per-fragment lines:")
    for line in lines:
        if "Defragmentation" in line or "WARN" in line or "ERROR" in line:
            out("  " + line[:300])


if __name__ == "__main__":
    if sys.argv[1:2] == ["--router"]:
        _router(sys.argv[2], int(sys.argv[3]), 120.0)  # terminated by run()
    else:
        run(*(int(a) for a in sys.argv[1:3]))
