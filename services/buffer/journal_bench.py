"""What the buffer's journal costs: ingest speed with and without it, disk per grid, replay speed.

``python -m services.buffer.journal_bench [total_grids [batch_size]]`` encodes synthetic grids
(`common.bench.buffer.interleaved_batches`, the actors' default batch of 64) as the `GridBatch`
messages actors publish, and feeds them through the buffer's own receive path
(`BufferService._decode_grids` then `_on_grids`: decode, then the grid table's insert: store,
journal) twice in one process: with ``persist`` off (store only) and on (store + journal append
and flush per batch). It prints ingest grids/s (wall and this process's CPU) for both, the
journal's bytes per grid on disk, how fast a restarted buffer replays it, and the snapshot's
bytes per grid and write time.

It lives beside the service it measures (as `services.actor.bench` does): it drives the
service's own methods, and nothing in `common` imports `services`.
"""

from __future__ import annotations

import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from common.bench.buffer import interleaved_batches
from common.config.build import build_config
from common.transport.messages import GridBatch
from services.buffer.main import BufferService


def _messages(total: int, batch_size: int, seed: int) -> list[tuple[bytes, bytes]]:
    rng = np.random.default_rng(seed)
    out = []
    for seq, batch in enumerate(interleaved_batches(rng, total, batch_size=batch_size)):
        message = GridBatch(grids=batch["grids"], labels=batch["labels"], episode_ids=batch["episode_ids"],
                            step_indices=batch["step_indices"], episode_end=batch["episode_end"], num_classes=10,
                            object_set="reference", explorer_version=seq // 8, discriminator_version=seq // 8,
                            sender="bench", seq=seq)
        out.append(message.encode())
    return out


def _service(directory: Path, persist: bool):
    config = build_config("smoke", None, [f"learner.checkpoint_dir={directory}", "buffer.capacity=1000000"])
    return BufferService(config, "bench", persist=persist)


def _ingest(service, messages) -> tuple[float, float]:
    wall, cpu = time.perf_counter(), time.process_time()
    for payload, attachment in messages:
        service._on_grids(service._decode_grids(payload, attachment))
    return time.perf_counter() - wall, time.process_time() - cpu


def run(total: int = 60_000, batch_size: int = 64, seed: int = 0, out=print) -> dict[str, float]:
    messages = _messages(total, batch_size, seed)
    wire = sum(len(p) + len(a) for p, a in messages)
    out(f"{total} synthetic grids in {len(messages)} GridBatch messages of {batch_size}: "
        f"{wire / total:.1f} wire bytes per grid")
    figures: dict[str, float] = {}
    with tempfile.TemporaryDirectory() as tmp:
        for persist in (False, True):
            directory = Path(tmp) / ("journal" if persist else "plain")
            service = _service(directory, persist)
            wall, cpu = _ingest(service, messages)
            key = "journal" if persist else "no_journal"
            figures[f"{key}_ingest_per_s"], figures[f"{key}_ingest_cpu_per_s"] = total / wall, total / cpu
            out(f"ingest {'store + journal' if persist else 'store only':16s} {total / wall:10,.0f} grids/s wall "
                f"{total / cpu:10,.0f} grids/s CPU")
            if not persist:
                continue
            service.grids.close(save=False)  # the journal as a kill would leave it: no snapshot
            journal_bytes = sum(p.stat().st_size for p in directory.glob("buffer.journal.*"))
            figures["journal_bytes_per_grid"] = journal_bytes / total
            began = time.perf_counter()
            restarted = _service(directory, True)  # what a restarted buffer does: replay the journal
            replay = time.perf_counter() - began
            assert len(restarted.grids) == total, (len(restarted.grids), total)
            figures["replay_per_s"] = total / replay
            began = time.perf_counter()
            restarted.grids.save()
            save = time.perf_counter() - began
            snapshot_bytes = restarted.grids.snapshot_path.stat().st_size
            figures["snapshot_bytes_per_grid"], figures["snapshot_s"] = snapshot_bytes / total, save
            restarted.grids.close(save=False)
            out(f"journal on disk {journal_bytes / total:.1f} bytes per grid ({journal_bytes / 2**20:.1f} MiB); "
                f"a restart replays it at {total / replay:,.0f} grids/s ({replay:.1f} s, including start-up)")
            out(f"snapshot buffer.npz {snapshot_bytes / total:.1f} bytes per grid, written in {save:.2f} s; "
                f"it replaces the journal it covers")
    out(f"journal overhead on ingest: {100 * (1 - figures['journal_ingest_per_s'] / figures['no_journal_ingest_per_s']):.0f}% "
        f"wall, {100 * (1 - figures['journal_ingest_cpu_per_s'] / figures['no_journal_ingest_cpu_per_s']):.0f}% CPU")
    return figures


if __name__ == "__main__":
    run(total=int(sys.argv[1]) if len(sys.argv) > 1 else 60_000,
        batch_size=int(sys.argv[2]) if len(sys.argv) > 2 else 64)
