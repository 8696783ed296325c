"""RSS of a router and a buffer after a burst of oversized messages (issue 10, finding 6).

``python -m deploy.oversize [count_huge [huge_mb [count_between [reconnects]]]]`` starts its own
``tandem router`` and ``tandem buffer --no-persist`` (preset smoke, so
``transport.max_message_bytes`` is 64 MiB, on a free loopback port), then, from a client with
shared memory off (as a sender on another host would be), publishes on the grids key:

1. `count_huge` messages of `huge_mb` MB (default 4 x 200 MB): above zenoh's receive limit
   (`common.transport.session.zenoh_message_limit`), so zenoh discards them as they arrive;
2. `count_between` messages just over ``max_message_bytes`` but under zenoh's limit (default
   8): they reach the buffer, whose decoder refuses, counts and logs them;

and prints the RSS of both processes before, right after each burst and 10 s later, with the
buffer's rejected-grids counter from its metrics. Then `reconnects` fresh client sessions each
send one 10 MiB message (under the limit) and leave, with the RSS after each: what the router
keeps per session that sent a large message.

Like `tandem soak` (`deploy.soak`), it runs real services and watches them through the metrics
(`services.metrics.watcher.MetricsWatcher`), so it lives in `deploy/`, above the services.
"""

from __future__ import annotations

import os
import socket
import subprocess
import sys
import time
import uuid
from pathlib import Path

REPO_ROOT = Path(__file__).resolve().parent.parent


def _free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


def _start(argv: list[str], log: Path, ready: str) -> subprocess.Popen:
    env = {**os.environ, "PYTHONPATH": str(REPO_ROOT), "PYTHONUNBUFFERED": "1"}
    handle = open(log, "w")
    process = subprocess.Popen([sys.executable, "-m", "common.cli", *argv], cwd=REPO_ROOT, env=env, stdout=handle,
                               stderr=subprocess.STDOUT, start_new_session=True)
    deadline = time.monotonic() + 90
    while ready not in log.read_text(errors="replace"):
        if process.poll() is not None or time.monotonic() > deadline:
            raise RuntimeError(f"{argv[0]} did not start; see {log}")
        time.sleep(0.2)
    return process


def _grid_header() -> bytes:
    """The attachment (header) of a real one-grid GridBatch of the reference set."""
    import numpy as np

    from common.sim.grid import GRID_SHAPE
    from common.transport.messages import GridBatch

    batch = GridBatch(grids=np.zeros((1,) + GRID_SHAPE, np.uint8), labels=np.zeros(1, np.int64),
                      episode_ids=np.ones(1, np.int64), step_indices=np.zeros(1, np.int64),
                      episode_end=np.zeros(1, bool), num_classes=10, sender="bench-oversize", seq=0)
    return batch.encode()[1]


def run(count_huge: int = 4, huge_mb: int = 200, count_between: int = 8, reconnects: int = 4, out=print) -> dict[str, dict[str, float]]:
    import psutil
    import zenoh

    from common.config.build import build_config
    from common.transport.session import open_session, zenoh_message_limit
    from common.transport.keys import Keys
    from services.metrics.watcher import MetricsWatcher

    run_name = f"oversize-{uuid.uuid4().hex[:6]}"
    endpoint = f"tcp/127.0.0.1:{_free_port()}"
    logdir = Path(f"/tmp/tandem-{run_name}")
    logdir.mkdir(parents=True, exist_ok=True)
    common = ["--preset", "smoke", "--run", run_name]
    router = _start(["router", "--listen", endpoint, *common], logdir / "router.log", "tandem router ready")
    buffer = None
    figures: dict[str, dict[str, float]] = {}
    try:
        buffer = _start(["buffer", "--connect", endpoint, *common, "--no-persist", "--id", "0"], logdir / "buffer.log",
                        "tandem buffer 0 ready")
        config = build_config("smoke")
        limit, zenoh_limit = config.transport.max_message_bytes, zenoh_message_limit(config.transport)
        procs = {"router": psutil.Process(router.pid), "buffer": psutil.Process(buffer.pid)}
        keys = Keys(run_name)
        with open_session("client", connect=[endpoint], shared_memory=False) as session, \
                MetricsWatcher(session, keys) as watch:
            publisher = session.declare_publisher(keys.grids, congestion_control=zenoh.CongestionControl.BLOCK)

            def rejected() -> int | None:
                for (service, _), entry in watch.snapshot()["latest"].items():
                    if service == "buffer":
                        return ((entry["fields"].get("rejected") or {}).get("grids") or {}).get("count")
                return None

            def measure(stage: str) -> None:
                figures[stage] = {name: p.memory_info().rss / 2**20 for name, p in procs.items()}
                time.sleep(2.5)  # one metrics interval
                figures[stage]["buffer_rejected_grids"] = rejected()
                out(f"{stage:40s} router {figures[stage]['router']:6.0f} MiB  buffer {figures[stage]['buffer']:6.0f} MiB"
                    f"  buffer rejected grids {figures[stage]['buffer_rejected_grids']}")

            time.sleep(2.0)
            out(f"max_message_bytes {limit / 2**20:.0f} MiB, zenoh receive limit {zenoh_limit / 2**20:.2f} MiB")
            measure("before")
            huge = os.urandom(1 << 20) * huge_mb  # MiB blocks: not compressible, nothing special
            for _ in range(count_huge):
                publisher.put(huge)
            measure(f"after {count_huge} x {huge_mb} MiB")
            del huge
            time.sleep(10)
            measure("10 s later")
            between = os.urandom(limit + (zenoh_limit - limit) // 2)
            header = _grid_header()  # a real GridBatch header: the refusal is for the size
            for _ in range(count_between):
                publisher.put(between, attachment=header)
            measure(f"after {count_between} x {len(between) / 2**20:.1f} MiB")
            del between
            time.sleep(10)
            measure("10 s later ")
            publisher.undeclare()
            # Not oversized: fresh sessions that each send one large message (as a restarted
            # learner does with its weights) and leave, to see what the router keeps per session.
            message = os.urandom(10 << 20)
            for n in range(reconnects):
                with open_session("client", connect=[endpoint], shared_memory=False) as fresh:
                    fresh.put(keys.grids, message, attachment=header, congestion_control=zenoh.CongestionControl.BLOCK)
                    time.sleep(1.0)
                measure(f"session {n + 1} sent 10 MiB and left")
    finally:
        for process in (buffer, router):
            if process is not None:
                process.terminate()
                try:
                    process.wait(15)
                except subprocess.TimeoutExpired:
                    process.kill()
    out(f"logs: {logdir}")
    return figures


if __name__ == "__main__":
    run(*(int(a) for a in sys.argv[1:5]))
