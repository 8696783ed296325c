"""GridStore: exact round trips, FIFO eviction, episodes with gaps, validation, holdout, compactness."""

from __future__ import annotations

from collections import Counter
from types import SimpleNamespace

import numpy as np
import pytest

from common.bench.buffer import interleaved_batches, synthetic_episode
from common.replay.grid_snapshot import take_snapshot
from common.replay.grid_store import GridStore, episode_in_holdout
from common.sim.grid import CONTACT, FREE, UNEXPLORED, GridFormatError
from common.transport.messages import SampleReply


@pytest.fixture(scope="module")
def batches():
    return list(interleaved_batches(np.random.default_rng(7), 12_000, concurrent=16, batch_size=256))


def fill(store: GridStore, batches, versions=True):
    """Add every batch; returns hash -> Counter of (label, episode, ev, dv) for what was inserted."""
    inserted: dict[bytes, Counter] = {}
    for k, batch in enumerate(batches):
        ev, dv = (k // 3, 100 + k // 5) if versions else (0, 0)
        store.add(**batch, explorer_version=ev, discriminator_version=dv)
        for grid, label, episode in zip(batch["grids"], batch["labels"], batch["episode_ids"]):
            inserted.setdefault(grid.tobytes(), Counter())[(int(label), int(episode), ev, dv)] += 1
    return inserted


# The pool's entry codes as `common.replay.grid_entries` documents them: 0 FREE, 1 CONTACT, 2 UNEXPLORED.
VALUE_OF_CODE = np.array([FREE, CONTACT, UNEXPLORED, UNEXPLORED], dtype=np.uint8)


def export(store: GridStore, split: str = "all") -> list[tuple]:
    """Every stored grid of `split`, oldest chunk first, as (bytes, label, episode, ev, dv).

    Read from the store's snapshot (what the buffer writes) and decoded here one entry list at a
    time, each chunk's keyframe then its deltas: an oracle apart from the store's own decoder.
    """
    arrays = take_snapshot(store)
    holdout = episode_in_holdout(arrays["c_episode"], float(arrays["holdout_fraction"]))
    rows = []
    for chunk, count in enumerate(arrays["c_count"].tolist()):
        if split != "all" and holdout[chunk] != (split == "holdout"):
            continue
        grid = np.full(3600, UNEXPLORED, dtype=np.uint8)
        for position in range(count):
            start = int(arrays["s_start"][chunk, position])
            entries = arrays["pool"][start : start + int(arrays["s_len"][chunk, position])]
            grid[entries >> 2] = VALUE_OF_CODE[entries & 3]
            rows.append((grid.tobytes(), int(arrays["s_label"][chunk, position]), int(arrays["c_episode"][chunk]),
                         int(arrays["s_ev"][chunk, position]), int(arrays["s_dv"][chunk, position])))
    return rows


def as_multiset(rows) -> Counter:
    return Counter(rows)


def inserted_multiset(inserted) -> Counter:
    out = Counter()
    for key, meta in inserted.items():
        for m, count in meta.items():
            out[(key, *m)] += count
    return out


@pytest.mark.parametrize("keyframe_interval", [1, 3, 16, 64])
def test_every_grid_comes_back_exactly(batches, keyframe_interval):
    store = GridStore(capacity=1_000_000, num_classes=10, seed=0, keyframe_interval=keyframe_interval)
    inserted = fill(store, batches)
    assert len(store) == 12_000
    assert as_multiset(export(store)) == inserted_multiset(inserted)


def test_sampled_grids_were_inserted_with_their_label(batches):
    store = GridStore(capacity=5_000, num_classes=10, seed=1)
    inserted = fill(store, batches)
    rng = np.random.default_rng(3)
    for _ in range(40):
        out = store.sample(256, rng=rng)
        assert out.grids.shape == (256, 1, 60, 60) and out.grids.dtype == np.uint8
        assert out.labels.shape == (256,) and out.labels.dtype == np.int16
        for grid, label in zip(out.grids, out.labels):
            assert int(label) in {meta[0] for meta in inserted[grid.tobytes()]}


def test_a_sample_is_the_reply_the_buffer_sends(batches):
    """sample() returns the wire's SampleReply, with the store's counts; it encodes as it is
    (the buffer adds only its id and object set) and decodes to the same grids and labels."""
    store = GridStore(capacity=5_000, num_classes=10, seed=1, holdout_fraction=0.2)
    fill(store, batches[:30])
    reply = store.sample(64, rng=np.random.default_rng(0), split="holdout")
    assert isinstance(reply, SampleReply) and reply.status == "ok" and reply.split == "holdout"
    assert (reply.num_classes, reply.buffer_size) == (10, len(store))
    assert reply.holdout_size == store.split_size("holdout") and reply.inserted_total == 30 * 256
    back = SampleReply.decode(*reply.encode())
    np.testing.assert_array_equal(back.grids, reply.grids)
    np.testing.assert_array_equal(back.labels, reply.labels)
    assert (back.buffer_size, back.holdout_size, back.inserted_total) == (
        reply.buffer_size, reply.holdout_size, reply.inserted_total)


def test_sampling_is_uniform_over_stored_grids():
    rng = np.random.default_rng(0)
    store = GridStore(capacity=1000, seed=0, keyframe_interval=4)
    # 3 episodes of 5, 2 and 9 grids: chunks are filled unevenly
    index = 0
    for episode, length in enumerate((5, 2, 9)):
        grid = np.full((60, 60), UNEXPLORED, dtype=np.uint8)
        grids = []
        for t in range(length):
            grid.flat[index] = FREE
            index += 1
            grids.append(grid.copy())
        store.add(np.stack(grids)[:, None], np.zeros(length, np.int64), np.full(length, episode), np.arange(length))
    counts = Counter(out.tobytes() for out in store.sample(64_000, rng=rng).grids)
    assert len(counts) == 16
    expected = 64_000 / 16
    assert max(abs(c - expected) for c in counts.values()) < 0.1 * expected


def test_sampling_a_sparse_split_is_uniform():
    rng = np.random.default_rng(1)
    store = GridStore(capacity=100_000, seed=0, keyframe_interval=16)
    episodes = np.arange(400)
    held = episodes[episode_in_holdout(episodes, 0.01)]
    assert 1 <= len(held) <= 12
    episode_of = {}
    for e in episodes:
        grids = single_episode_grids(20, start=int(e))
        grids[:, 0, 55, int(e) % 60] = CONTACT  # episode-unique cells: grids never repeat
        grids[:, 0, 58, int(e) // 60] = CONTACT
        store.add(grids, np.zeros(20, np.int64), np.full(20, e), np.arange(20))
        episode_of.update((g.tobytes(), int(e)) for g in grids)
    store.split_holdout(0.01)
    assert store.split_size("holdout") == 20 * len(held)
    out = store.sample(20_000, rng=rng, split="holdout")
    assert {episode_of[g.tobytes()] for g in out.grids} == set(held.tolist())
    counts = Counter(g.tobytes() for g in out.grids)
    assert len(counts) == 20 * len(held)
    expected = 20_000 / len(counts)
    assert max(abs(c - expected) for c in counts.values()) < 0.35 * expected


def single_episode_grids(n: int, start: int = 0) -> np.ndarray:
    """n grids, each revealing one more cell than the last (cells start .. start + n - 1)."""
    grids = np.full((n, 1, 60, 60), UNEXPLORED, dtype=np.uint8)
    for t in range(n):
        grids[t, 0].flat[: start + t + 1] = FREE
        grids[t, 0].flat[start + t] = CONTACT if t % 3 == 0 else FREE
    return grids


def test_fifo_eviction_single_episode_keeps_the_newest():
    K, capacity = 8, 100
    store = GridStore(capacity=capacity, keyframe_interval=K, seed=0)
    grids = single_episode_grids(1000, start=10)
    for begin in range(0, 1000, 7):
        end = min(begin + 7, 1000)
        store.add(grids[begin:end], np.zeros(end - begin, np.int64), np.zeros(end - begin, np.int64), np.arange(begin, end))
        assert min(end, capacity - K + 1) <= len(store) <= capacity
    stats = store.stats()
    assert stats["inserted_total"] == 1000 and stats["evicted_total"] + stats["size"] == 1000
    kept = [row[0] for row in export(store)]
    assert kept == [g.tobytes() for g in grids[1000 - len(store) :]]


def test_fifo_eviction_interleaved_matches_chunk_model():
    """Two alternating episodes; eviction removes whole chunks (keyframe + deltas), oldest first."""
    K, capacity = 4, 10
    store = GridStore(capacity=capacity, keyframe_interval=K, seed=0)
    a, b = single_episode_grids(40, start=5), single_episode_grids(40, start=500)
    model: list[list[bytes]] = []  # chunks, oldest first
    current = {}
    for t in range(40):
        for episode, grids in ((0, a), (1, b)):
            store.add(grids[t : t + 1], np.array([episode]), np.array([episode]), np.array([t]))
            key = grids[t].tobytes()
            while sum(len(c) for c in model) + 1 > capacity:
                evicted = model.pop(0)
                current = {e: c for e, c in current.items() if c is not evicted}
            chunk = current.get(episode)
            if chunk is None or len(chunk) == K:
                chunk = []
                model.append(chunk)
                current[episode] = chunk
            chunk.append(key)
            assert sorted(row[0] for row in export(store)) == sorted(k for c in model for k in c)
    assert len(store) <= capacity


def test_batch_larger_than_capacity_keeps_its_newest(batches):
    store = GridStore(capacity=500, num_classes=10, seed=0)
    big = {key: np.concatenate([b[key] for b in batches[:8]]) for key in batches[0]}
    assert store.add(**big) == 500
    assert len(store) == 500
    assert Counter(row[0] for row in export(store)) == Counter(g.tobytes() for g in big["grids"][-500:])
    assert store.stats()["evicted_total"] == len(big["grids"]) - 500


def test_eviction_under_interleaved_load_is_exact(batches):
    store = GridStore(capacity=3_000, num_classes=10, seed=0, keyframe_interval=16)
    inserted = fill(store, batches)
    assert 3_000 - 16 < len(store) <= 3_000
    rows = export(store)
    assert len(rows) == len(store)
    for key, *meta in rows:
        assert tuple(meta) in inserted[key]
    # chunk-granular FIFO: nothing from the first half of the stream survives
    early = {g.tobytes() for b in batches[: len(batches) // 2] for g in b["grids"]}
    late = {g.tobytes() for b in batches[len(batches) // 2 :] for g in b["grids"]}
    assert all(row[0] in late or row[0] not in early for row in rows)


def grow_episode(rng, length, flips=0.05):
    """One episode's grids with frequent noise flips and occasional big jumps."""
    grid = np.full(3600, UNEXPLORED, dtype=np.uint8)
    out = []
    for t in range(length):
        cell = int(rng.integers(3600))
        grid[cell] = CONTACT if rng.random() < 0.3 else FREE
        if rng.random() < flips:
            seen = np.flatnonzero(grid != UNEXPLORED)
            c = int(rng.choice(seen))
            grid[c] = CONTACT if grid[c] == FREE else FREE
        if rng.random() < 0.02:
            grid[rng.integers(3600, size=200)] = FREE  # a big jump, as after lost messages
        out.append(grid.reshape(1, 60, 60).copy())
    return np.stack(out)


def test_gaps_missing_and_evicted_predecessors_and_reused_ids():
    rng = np.random.default_rng(5)
    store = GridStore(capacity=150, keyframe_interval=8, seed=0, max_open_episodes=3, stale_after=40)
    inserted: Counter = Counter()
    episodes = {e: grow_episode(rng, 120) for e in range(6)}
    cursor = {e: 0 for e in episodes}
    step = {e: 0 for e in episodes}
    while any(cursor[e] < 120 for e in episodes):
        live = [e for e in episodes if cursor[e] < 120]
        picks = rng.choice(live, size=int(rng.integers(1, 12)))
        grids, labels, eps, steps, ends = [], [], [], [], []
        for e in picks:
            e = int(e)
            if cursor[e] >= 120:
                continue
            skip = int(rng.integers(0, 3))  # some grids never arrive
            cursor[e] = min(119, cursor[e] + skip)
            grids.append(episodes[e][cursor[e]])
            step[e] += 1 + skip
            if rng.random() < 0.03:
                step[e] = 0  # the id reused: steps go back
            labels.append(e % 4)
            eps.append(e)
            steps.append(step[e])
            ends.append(rng.random() < 0.02)  # ends, then the id comes back
            cursor[e] += 1
        if not grids:
            continue
        store.add(np.stack(grids), np.array(labels), np.array(eps), np.array(steps), np.array(ends))
        for g, label, e in zip(grids, labels, eps):
            inserted[(g.tobytes(), label, e)] += 1
        assert len(store) <= 150
        assert store.stats()["open_episodes"] <= 3
        for key, label, e, _, _ in export(store):
            assert inserted[(key, label, e)] > 0
    assert store.stats()["evicted_total"] > 0


def test_episode_end_closes_open_state_and_stale_episodes_are_closed(batches):
    store = GridStore(capacity=100_000, num_classes=10, seed=0, stale_after=500, max_open_episodes=1000)
    fill(store, batches)
    # 16 environments: only the running episodes are open
    assert store.stats()["open_episodes"] <= 16
    # episodes that never end go stale once enough other grids arrive
    store2 = GridStore(capacity=100_000, seed=0, stale_after=100)
    for e in range(50):
        store2.add(single_episode_grids(3, start=e), np.zeros(3, np.int64), np.full(3, e), np.arange(3))
        assert store2.stats()["open_episodes"] <= (100 + 100 // 4) // 3 + 2  # swept every stale_after/4
    store3 = GridStore(capacity=100_000, seed=0, max_open_episodes=5)
    for e in range(50):
        store3.add(single_episode_grids(3, start=e), np.zeros(3, np.int64), np.full(3, e), np.arange(3))
        assert store3.stats()["open_episodes"] <= 5


BAD_CASES = {
    "dtype": lambda b: dict(b, grids=b["grids"].astype(np.float32)),
    "shape": lambda b: dict(b, grids=b["grids"][:, :, :, :59]),
    "marker value": lambda b: dict(b, grids=_poke(b["grids"], 63)),
    "value 1": lambda b: dict(b, grids=_poke(b["grids"], 1)),
    "value 128": lambda b: dict(b, grids=_poke(b["grids"], 128)),
    "negative label": lambda b: dict(b, labels=_poke_1d(b["labels"], -1)),
    "label too large": lambda b: dict(b, labels=_poke_1d(b["labels"], 10)),
    "float labels": lambda b: dict(b, labels=b["labels"].astype(np.float64)),
    "labels length": lambda b: dict(b, labels=b["labels"][:-1]),
    "episode_ids length": lambda b: dict(b, episode_ids=b["episode_ids"][:-1]),
    "step_indices length": lambda b: dict(b, step_indices=b["step_indices"][1:]),
    "episode_end length": lambda b: dict(b, episode_end=b["episode_end"][1:]),
    "episode_end values": lambda b: dict(b, episode_end=_poke_1d(b["episode_end"].astype(np.int64), 2)),
    "float episode ids": lambda b: dict(b, episode_ids=b["episode_ids"].astype(np.float32)),
    "version bool": lambda b: dict(b, explorer_version=True),
    "version too large": lambda b: dict(b, discriminator_version=2**40),
}


def _poke(grids, value):
    out = grids.copy()
    out[-1, 0, 59, 59] = value
    return out


def _poke_1d(values, value):
    out = values.copy()
    out[-1] = value
    return out


@pytest.mark.parametrize("case", sorted(BAD_CASES))
def test_bad_input_is_rejected_and_leaves_the_store_unchanged(batches, case):
    store = GridStore(capacity=2_000, num_classes=10, seed=0)
    control = GridStore(capacity=2_000, num_classes=10, seed=0)
    for batch in batches[:10]:
        store.add(**batch)
        control.add(**batch)
    kwargs = BAD_CASES[case](dict(batches[10]))
    with pytest.raises(ValueError):
        store.add(**kwargs)
    assert store.stats() == control.stats()
    assert export(store) == export(control)
    # and nothing hidden (open episodes, counters) changed: both continue identically
    for batch in batches[10:16]:
        store.add(**batch)
        control.add(**batch)
    assert store.stats() == control.stats()
    assert export(store) == export(control)


def test_empty_and_single_grid_input():
    store = GridStore(capacity=10, seed=0)
    empty = np.zeros((0, 1, 60, 60), np.uint8)
    assert store.add(empty, np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros(0, np.int64)) == 0
    with pytest.raises(ValueError):
        store.sample(4)
    grid = single_episode_grids(1)[0]
    assert store.add(grid, np.array([3]), np.array([1]), np.array([0])) == 1  # (1, 60, 60)
    assert store.add(grid[0], np.array([3]), np.array([2]), np.array([0])) == 1  # (60, 60)
    out = store.sample(5)
    assert (out.grids == grid).all() and (out.labels == 3).all()
    assert store.sample(0).grids.shape == (0, 1, 60, 60)


def test_insert_runs_the_one_grid_check():
    store = GridStore(capacity=10, seed=0)
    grid = single_episode_grids(1)[0]
    # Any integer dtype holding the encoding is the same grid (common.sim.grid.as_grid_batch).
    assert store.add(grid.astype(np.int64), np.array([3]), np.array([1]), np.array([0])) == 1
    marked = grid.copy()
    marked[0, 2, 3] = 63
    with pytest.raises(GridFormatError, match=r"found 63 \(1 cells, the first in grid 0 at row 2, column 3\)"):
        store.add(marked, np.array([3]), np.array([2]), np.array([0]))
    assert len(store) == 1


def test_holdout_split_is_by_episode(batches):
    store = GridStore(capacity=1_000_000, num_classes=10, seed=0)
    inserted = fill(store, batches)
    sizes = store.split_holdout(0.3)
    assert sizes["train"] + sizes["holdout"] == len(store)
    train, holdout = export(store, "train"), export(store, "holdout")
    assert len(train) == sizes["train"] and len(holdout) == sizes["holdout"]
    train_eps, holdout_eps = {r[2] for r in train}, {r[2] for r in holdout}
    assert not train_eps & holdout_eps
    all_eps = np.array(sorted(train_eps | holdout_eps))
    assert set(all_eps[episode_in_holdout(all_eps, 0.3)].tolist()) == holdout_eps
    assert 0.15 < len(holdout_eps) / len(all_eps) < 0.45
    rng = np.random.default_rng(0)

    def episodes(reply):  # the episodes each sampled grid was inserted with (a grid may repeat)
        return [{meta[1] for meta in inserted[g.tobytes()]} for g in reply.grids]

    assert all(eps & holdout_eps for eps in episodes(store.sample(512, rng=rng, split="holdout")))
    assert all(eps & train_eps for eps in episodes(store.sample(512, rng=rng, split="train")))
    assert any(eps <= holdout_eps for eps in episodes(store.sample(2048, rng=rng, split="all")))
    # the same assignment when the fraction is given up front, and for grids arriving later
    fresh = GridStore(capacity=1_000_000, num_classes=10, seed=0, holdout_fraction=0.3)
    fill(fresh, batches)
    assert {r[2] for r in export(fresh, "holdout")} == holdout_eps
    assert fresh.stats()["holdout_size"] == sizes["holdout"]
    # a larger fraction only moves episodes into holdout
    store.split_holdout(0.5)
    assert holdout_eps <= {r[2] for r in export(store, "holdout")}
    store.split_holdout(0.0)
    with pytest.raises(ValueError):
        store.sample(1, split="holdout")
    with pytest.raises(ValueError):
        store.sample(1, split="test")
    with pytest.raises(ValueError):
        store.split_holdout(1.0)


def test_compact_on_typical_episodes(batches):
    store = GridStore(capacity=1_000_000, num_classes=10, seed=0)
    fill(store, batches)
    stats = store.stats()
    assert stats["size"] == 12_000
    assert stats["bytes_per_grid"] < 300
    assert stats["bytes_live_per_grid"] <= stats["bytes_per_grid"]
    # while evicting too
    small = GridStore(capacity=4_000, num_classes=10, seed=0)
    fill(small, batches)
    assert small.stats()["bytes_per_grid"] < 300


def test_compact_on_long_wide_episodes():
    rng = np.random.default_rng(11)
    store = GridStore(capacity=1_000_000, num_classes=10, seed=0)
    for batch in interleaved_batches(rng, 6_000, actions=2000, persistence=0.8, toward_object=0.1):
        store.add(**batch)
    assert store.stats()["bytes_per_grid"] < 300


def test_synthetic_episode_is_realistic():
    rng = np.random.default_rng(2)
    grids, label, steps = synthetic_episode(rng, label=3)
    assert label == 3 and grids.dtype == np.uint8 and grids.shape[1:] == (1, 60, 60)
    assert set(np.unique(grids).tolist()) <= {FREE, UNEXPLORED, CONTACT}
    assert (np.diff(steps) > 0).all()
    changed = np.count_nonzero(grids[1:] != grids[:-1], axis=(1, 2, 3))
    assert (changed == 1).all()  # one cell per pushed grid, as in co-training
    assert (grids[-1] == CONTACT).any()


def test_constructor_rejects_bad_parameters():
    for kwargs in ({"capacity": 0}, {"keyframe_interval": 0}, {"num_classes": 0}, {"holdout_fraction": 1.5}):
        with pytest.raises(ValueError):
            GridStore(**kwargs)


def test_bench_runs_and_reports():
    from common.bench.buffer import run

    lines: list[str] = []
    figures = run(out=lines.append, total_grids=3_000, sample_rounds=5)
    assert any("raw uint8 baseline" in line for line in lines)
    assert figures["grid_store_bytes_per_grid"] < 300 < figures["raw_bytes_per_grid"]
    assert figures["grid_store_sample_per_s"] > 0 and figures["grid_store_ingest_per_s"] > 0


def test_a_decoded_batch_is_not_scanned_again_but_must_have_the_wire_shape():
    """add_batch takes a GridBatch, whose grids its decode already checked (or the env wrote):
    the buffer's ingest scans each grid once. Its shape and dtype are still checked."""
    store = GridStore(capacity=10, seed=0)
    grid = single_episode_grids(1)[0].reshape(1, 1, 60, 60).astype(np.uint8)
    batch = SimpleNamespace(grids=grid, labels=np.array([3]), episode_ids=np.array([1]), step_indices=np.array([0]),
                            episode_end=np.array([True]), explorer_version=0, discriminator_version=0)
    assert store.add_batch(batch) == 1
    for wrong in (grid.astype(np.int64), grid.reshape(1, 60, 60)):
        with pytest.raises(ValueError, match=r"\(N, 1, 60, 60\) uint8"):
            store.add_batch(SimpleNamespace(**{**vars(batch), "grids": wrong}))
    assert len(store) == 1
