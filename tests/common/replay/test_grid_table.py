"""GridTable: insert and sample with the limiter's say, and its files (snapshot and journal) as the
buffer keeps them, down to the on-disk format the buffer wrote before the tables existed."""

from __future__ import annotations

import json
from types import SimpleNamespace

import numpy as np
import pytest

from common.bench.buffer import interleaved_batches
from common.config.build import build_config
from common.replay.grid_snapshot import take_snapshot, write_snapshot
from common.replay.grid_store import GridStore
from common.replay.grid_table import GridTable
from common.transport.codec import WireError
from common.transport.messages import GridBatch

OBJECTS = SimpleNamespace(spec="reference", num_classes=10, fingerprint=lambda: "0123456789abcdef")
OTHER_OBJECTS = SimpleNamespace(spec="generated:1:10", num_classes=10, fingerprint=lambda: "fedcba9876543210")


def smoke(*overrides: str):
    """The smoke preset: sampling from 200 grids, 4 samples per insert, tolerance 2000, 20% held out."""
    return build_config("smoke", overrides=list(overrides))


def grid_batches(total: int, batch_size: int = 64, seed: int = 0) -> list[GridBatch]:
    """GridBatches as actors send them: episodes of several grids, interleaved."""
    out = []
    for seq, batch in enumerate(interleaved_batches(np.random.default_rng(seed), total, batch_size=batch_size)):
        out.append(GridBatch(grids=batch["grids"], labels=batch["labels"].astype(np.int16),
                             episode_ids=batch["episode_ids"], step_indices=batch["step_indices"].astype(np.int32),
                             episode_end=batch["episode_end"], num_classes=10, object_set="reference",
                             sender="test-actor", seq=seq))
    return out


def decode(payload: bytes, attachment: bytes) -> GridBatch:
    """What the buffer's decoder does with a journal record: decode and check the object set."""
    batch = GridBatch.decode(payload, attachment)
    batch.wire = (attachment, payload)
    if batch.object_set != "reference":
        raise WireError(f"object set {batch.object_set!r}")
    return batch


def persisting(directory, objects=OBJECTS, *overrides: str) -> GridTable:
    return GridTable(smoke(*overrides), objects, seed=0, directory=directory, decode=decode)


def test_samples_wait_for_the_limiter_and_held_out_samples_never_do():
    table = GridTable(smoke(), OBJECTS, seed=0)
    assert table.rate_limited  # the async schedule
    empty = table.sample(8)
    assert empty.status == "not_ready" and "split is empty" in empty.message and empty.buffer_size == 0
    assert table.sample(8, "holdout").status == "empty"
    batches = grid_batches(1024)
    table.insert(batches[0])
    early = table.sample(8)
    assert early.status == "not_ready" and "sampling starts at 200" in early.message, early.message
    for batch in batches[1:]:
        table.insert(batch)
    reply = table.sample(512)
    assert reply.status == "ok" and reply.grids.shape == (512, 1, 60, 60) and reply.split == "train"
    assert reply.buffer_size == 1024 and reply.inserted_total == 1024 and 0 < reply.holdout_size < 512
    assert reply.num_classes == 10
    # Credit beyond 2000 samples ahead of 4 per insert was forgiven: 3072 more fit, 1024 after them do not.
    assert table.sample(3072).status == "ok"
    refused = table.sample(1024)
    assert refused.status == "not_ready" and "ratio" in refused.message and len(refused.labels) == 0
    assert refused.buffer_size == 1024
    assert table.sample(1024, "holdout").status == "ok"  # never rate limited
    limiter = table.limiter_stats()
    assert limiter["samples"] == 512 + 3072 and limiter["samples_refused"] == 2
    assert limiter["samples_per_insert_achieved"] == pytest.approx(3584 / 1024)


def test_the_alternating_schedule_samples_unlimited_and_seeds_repeat():
    table = GridTable(smoke("schedule.mode=alternating"), OBJECTS, seed=0)
    assert not table.rate_limited
    for batch in grid_batches(300):
        table.insert(batch)
    for _ in range(10):
        assert table.sample(256).status == "ok"  # 2560 samples of 300 grids: no limiter in the way
    a, b = table.sample(64, "holdout", seed=5), table.sample(64, "holdout", seed=5)
    assert np.array_equal(a.grids, b.grids) and np.array_equal(a.labels, b.labels)


def test_evictions_reach_the_limiter():
    """The limiter's size gate counts inserts less deletes: it must hear of every eviction."""
    table = GridTable(smoke("buffer.capacity=300"), OBJECTS, seed=0)
    for batch in grid_batches(1000):
        table.insert(batch)
    stats = table.stats()
    assert stats["size"] <= 300 and stats["evicted_total"] == 1000 - stats["size"]
    assert table.limiter_stats()["size"] == len(table) == stats["size"]


def test_a_refused_batch_changes_nothing(tmp_path):
    five = SimpleNamespace(spec="reference", num_classes=5, fingerprint=OBJECTS.fingerprint)
    table = GridTable(smoke(), five, seed=0, directory=tmp_path, decode=decode)
    with pytest.raises(ValueError, match="labels"):
        table.insert(grid_batches(64)[0])  # labels up to 9 for five classes
    assert len(table) == 0 and table.limiter_stats()["inserts"] == 0
    assert table.files_stats()["journal"]["records"] == 0
    table.close()


def test_a_table_without_files():
    table = GridTable(smoke(), OBJECTS, seed=0)
    assert table.snapshot_path is None and not table.journal_full and not table.save_in_background()
    assert table.files_stats() == {"saves": {"count": 0, "errors": 0, "last_s": None},
                                   "journal": {"replayed": 0, "write_errors": 0}, "files_kept_aside": []}
    table.close()
    with pytest.raises(ValueError, match="decode"):
        GridTable(smoke(), OBJECTS, directory="somewhere")


def test_journal_and_snapshot_bring_every_grid_back(tmp_path):
    batches = grid_batches(640)
    control = GridTable(smoke(), OBJECTS, seed=0)
    table = persisting(tmp_path)
    for batch in batches[:5]:
        table.insert(batch)
        control.insert(batch)
    assert table.files_stats()["journal"]["records"] == 5
    table.close(save=False)  # as a kill leaves it: the journal alone
    assert not (tmp_path / "buffer.npz").exists()

    table = persisting(tmp_path)
    assert len(table) == 320 and table.files_stats()["journal"]["replayed"] == 5
    for batch in batches[5:]:
        table.insert(batch)
        control.insert(batch)
    assert table.save_in_background()
    table.close()  # waits for that save, then writes the last one
    assert table.files_stats()["saves"]["count"] == 2
    assert (tmp_path / "buffer.npz").is_file()
    meta = json.loads((tmp_path / "buffer.json").read_text())
    assert meta["object_set"] == "reference" and meta["size"] == 640 and meta["num_classes"] == 10
    assert len(list(tmp_path.glob("buffer.journal.*"))) == 1  # the covered files are gone; the new one is empty

    restored = persisting(tmp_path)
    assert len(restored) == 640 and restored.files_stats()["journal"]["replayed"] == 0
    assert restored.sizes() == control.sizes()
    ours, theirs = restored.sample(256, "all", seed=3), control.sample(256, "all", seed=3)
    assert np.array_equal(ours.grids, theirs.grids) and np.array_equal(ours.labels, theirs.labels)
    assert restored.limiter_stats()["inserts"] == 640  # what came back counts as inserted
    restored.close()


def test_a_journal_record_cut_short_is_dropped(tmp_path):
    table = persisting(tmp_path)
    for batch in grid_batches(192):
        table.insert(batch)
    table.close(save=False)
    newest = max(tmp_path.glob("buffer.journal.*"), key=lambda p: int(p.suffix[1:]))
    with open(newest, "ab") as handle:
        handle.write(b"TJR1\x10\x00\x00\x00")  # half a record header: a write cut short by a kill
    table = persisting(tmp_path)
    assert len(table) == 192 and table.files_stats()["files_kept_aside"] == []
    table.close(save=False)


def _saved(directory, grids: int = 128) -> None:
    table = persisting(directory)
    for batch in grid_batches(grids):
        table.insert(batch)
    table.close()


def test_a_truncated_snapshot_is_kept_aside(tmp_path):
    _saved(tmp_path)
    snapshot = tmp_path / "buffer.npz"
    truncated = snapshot.read_bytes()[: snapshot.stat().st_size // 2]
    snapshot.write_bytes(truncated)
    table = persisting(tmp_path)
    kept = [p for p in tmp_path.iterdir() if p.name.startswith("buffer.npz.unreadable-")]
    assert len(kept) == 1 and kept[0].read_bytes() == truncated  # intact, under a new name
    assert table.files_stats()["files_kept_aside"] == [str(kept[0])]
    assert len(table) == 0  # its grids are in the kept file, not guessed at
    table.close(save=False)


def test_a_snapshot_of_another_object_set_is_kept_aside(tmp_path):
    _saved(tmp_path)
    table = persisting(tmp_path, OTHER_OBJECTS)
    assert len(table) == 0
    assert [p for p in tmp_path.iterdir() if p.name.startswith("buffer.npz.other-object-set-")]
    table.close(save=False)


def test_corrupt_metadata_never_costs_the_snapshot(tmp_path):
    _saved(tmp_path)
    (tmp_path / "buffer.json").write_bytes(b"{\x00 not json")
    for path in tmp_path.glob("buffer.journal.*"):
        path.unlink()  # only the snapshot can hold the grids now
    table = persisting(tmp_path)
    assert len(table) == 128
    kept = [p for p in tmp_path.iterdir() if p.name.startswith("buffer.json.unreadable-")]
    assert len(kept) == 1 and kept[0].read_bytes() == b"{\x00 not json"
    table.close(save=False)


def _write_buffer_files(directory, store: GridStore, *, inside: bool, generation: int = 0) -> None:
    """buffer.npz and buffer.json in the buffer's on-disk format, written here by hand as the buffer
    service wrote them before the tables (`inside`: the snapshot names its object set itself;
    older snapshots left that to buffer.json)."""
    arrays = take_snapshot(store)
    if inside:
        arrays["object_set"] = np.frombuffer(OBJECTS.spec.encode("utf-8"), np.uint8)
        arrays["object_fingerprint"] = np.frombuffer(OBJECTS.fingerprint().encode("utf-8"), np.uint8)
        arrays["journal_generation"] = np.array(generation, np.int64)
    write_snapshot(arrays, directory / "buffer.npz")
    meta = {"object_set": OBJECTS.spec, "fingerprint": OBJECTS.fingerprint(), "num_classes": 10,
            "size": len(store), "saved_at": 0.0}
    (directory / "buffer.json").write_text(json.dumps(meta, indent=2) + "\n")


@pytest.mark.parametrize("inside", [True, False], ids=["object-set-inside", "object-set-in-buffer-json"])
def test_buffer_files_written_before_the_tables_still_load(tmp_path, inside):
    store = GridStore(capacity=50_000, num_classes=10, seed=0, holdout_fraction=0.2)
    for batch in grid_batches(256):
        store.add_batch(batch)
    _write_buffer_files(tmp_path, store, inside=inside)
    table = persisting(tmp_path)
    stored, _, inserted = table.sizes()
    assert stored == inserted == 256 and table.files_stats()["files_kept_aside"] == []
    assert table.sample(64, seed=1).status == "ok"
    table.close(save=False)


def test_a_snapshot_that_names_no_object_set_is_kept_aside(tmp_path):
    store = GridStore(capacity=1000, num_classes=10, seed=0)
    store.add_batch(grid_batches(64)[0])
    _write_buffer_files(tmp_path, store, inside=False)
    (tmp_path / "buffer.json").unlink()
    table = persisting(tmp_path)
    assert len(table) == 0
    assert any(p.name.startswith("buffer.npz.unverified-") for p in tmp_path.iterdir())
    table.close(save=False)
