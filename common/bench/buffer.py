"""Benchmark of the discriminator's grid buffer: `GridStore` against raw uint8 storage.

``python -m common.bench.buffer [total_grids [keyframe_interval]]`` synthesises typical episodes, interleaves 16 of
them as actors would, and prints ingest grids/s, sample grids/s (batches of 256), bytes per stored
grid and the projected memory for the paper's 1e6 grids, for both stores in the same run. Speeds
are given in wall time and in this process's CPU time (the better figure on a shared machine).

The episodes emulate what the tandem world produces without running it: an object blob (a
class-dependent lobed shape near the centre), a diagonal walk from (0, 0) until first contact,
then a random walk that is drawn toward the object (30% of moves), keeps its last direction
(50%) or moves at random (20%); each action reveals the target cell as FREE or
CONTACT (the finger moves only into free cells), a reading is flipped with probability
`noise` (0.5%, the paper's training noise), and, as in co-training, a grid is pushed only when
it differs from the last pushed one.
"""

from __future__ import annotations

import heapq
import sys
import time
from typing import Callable, Iterator

import numpy as np

from common.sim.grid import CONTACT, FREE, GRID_SHAPE, GRID_SIZE, MOVE_DELTAS, UNEXPLORED
from common.replay.grid_store import GridStore

CELLS = GRID_SIZE * GRID_SIZE


def object_mask(rng: np.random.Generator, label: int) -> np.ndarray:
    """A (60, 60) bool blob whose lobe count and aspect depend on `label`."""
    lobes = label % 5 + 1
    aspect = 1.0 + 0.15 * (label // 5)
    radius = rng.uniform(8.0, 13.0)
    centre = 30.0 + rng.uniform(-2.0, 2.0, size=2)
    phase = rng.uniform(0.0, 2 * np.pi)
    rows, cols = np.mgrid[0:GRID_SIZE, 0:GRID_SIZE].astype(np.float64)
    dr, dc = (rows - centre[0]) * aspect, cols - centre[1]
    angle = np.arctan2(dr, dc)
    boundary = radius * (1.0 + 0.25 * np.cos(lobes * angle + phase)) if lobes > 1 else radius
    return np.hypot(dr, dc) <= boundary


def synthetic_episode(
    rng: np.random.Generator,
    label: int | None = None,
    num_classes: int = 10,
    actions: int | None = None,
    noise: float = 0.005,
    toward_object: float = 0.3,
    persistence: float = 0.5,
) -> tuple[np.ndarray, int, np.ndarray]:
    """One episode's pushed grids: (grids (T, 1, 60, 60) uint8, label, step_indices (T,) int64)."""
    if label is None:
        label = int(rng.integers(num_classes))
    if actions is None:
        actions = int(rng.integers(200, 2001))
    mask = object_mask(rng, label)
    centre = np.argwhere(mask).mean(axis=0)
    grid = np.full((GRID_SIZE, GRID_SIZE), UNEXPLORED, dtype=np.uint8)
    row, col = 0, 0
    grid[0, 0] = FREE
    pushed, steps = [grid.copy()], [0]
    moves = rng.integers(0, 4, size=actions)
    choice = rng.random(actions)
    greedy = choice < toward_object
    keep = choice > 1.0 - persistence
    move = 0
    flips = rng.random(actions) < noise
    diagonal = True
    for step in range(actions):
        if diagonal:
            move = 2 if step % 2 == 0 else 1  # down, right, down, ... along the diagonal
        elif greedy[step]:
            d_row, d_col = centre[0] - row, centre[1] - col
            move = (2 if d_row > 0 else 0) if abs(d_row) >= abs(d_col) else (1 if d_col > 0 else 3)
        elif not keep[step]:
            move = int(moves[step])
        target_row, target_col = row + int(MOVE_DELTAS[move][0]), col + int(MOVE_DELTAS[move][1])
        if not (0 <= target_row < GRID_SIZE and 0 <= target_col < GRID_SIZE):
            continue
        touching = bool(mask[target_row, target_col])
        reading = touching != bool(flips[step])
        value = CONTACT if reading else FREE
        if reading:
            diagonal = False
        elif not touching:
            row, col = target_row, target_col
        if grid[target_row, target_col] != value:
            grid[target_row, target_col] = value
            pushed.append(grid.copy())
            steps.append(step + 1)
    return np.stack(pushed)[:, None], label, np.asarray(steps, dtype=np.int64)


def interleaved_batches(
    rng: np.random.Generator,
    total_grids: int,
    concurrent: int = 16,
    batch_size: int = 256,
    num_classes: int = 10,
    **episode_kwargs,
) -> Iterator[dict[str, np.ndarray]]:
    """Batches for GridStore.add from `concurrent` environments stepping in lockstep.

    Each environment runs episodes back to back (fresh episode ids); the grids are merged in
    global step order, cut into batches of `batch_size`, with episode_end on each last grid.
    """
    next_id = int(rng.integers(1, 2**40))
    heap: list[tuple[int, int]] = []
    running: list[list] = []
    for env in range(concurrent):
        grids, label, steps = synthetic_episode(rng, num_classes=num_classes, **episode_kwargs)
        running.append([grids, label, steps, next_id, 0, 0])  # ..., episode id, cursor, start time
        next_id += 1
        heapq.heappush(heap, (int(steps[0]), env))
    produced = 0
    while produced < total_grids:
        take = min(batch_size, total_grids - produced)
        out_grids = np.empty((take,) + GRID_SHAPE, dtype=np.uint8)
        labels = np.empty(take, dtype=np.int64)
        episodes = np.empty(take, dtype=np.int64)
        step_idx = np.empty(take, dtype=np.int64)
        ends = np.zeros(take, dtype=bool)
        for k in range(take):
            _, env = heapq.heappop(heap)
            state = running[env]
            grids, label, steps, episode, cursor, start = state
            out_grids[k] = grids[cursor]
            labels[k], episodes[k], step_idx[k] = label, episode, steps[cursor]
            cursor += 1
            if cursor == len(grids):
                ends[k] = True
                start += int(steps[-1]) + 1
                grids, label, steps = synthetic_episode(rng, num_classes=num_classes, **episode_kwargs)
                state[:] = [grids, label, steps, next_id, 0, start]
                next_id += 1
            else:
                state[4] = cursor
            heapq.heappush(heap, (state[5] + int(state[2][state[4]]), env))
        produced += take
        yield {"grids": out_grids, "labels": labels, "episode_ids": episodes, "step_indices": step_idx, "episode_end": ends}


class RawGridStore:
    """The baseline: a ring of raw (60, 60) uint8 grids plus labels and versions."""

    def __init__(self, capacity: int, seed: int | None = None) -> None:
        self.capacity = capacity
        self.grids = np.zeros((capacity, CELLS), dtype=np.uint8)
        self.labels = np.zeros(capacity, dtype=np.int16)
        self.ev = np.zeros(capacity, dtype=np.int32)
        self.dv = np.zeros(capacity, dtype=np.int32)
        self.head = 0
        self.size = 0
        self.rng = np.random.default_rng(seed)

    def add(self, grids, labels, episode_ids, step_indices, episode_end=None, explorer_version=0, discriminator_version=0):
        n = len(grids)
        slots = (self.head + np.arange(n)) % self.capacity
        self.grids[slots] = grids.reshape(n, CELLS)
        self.labels[slots] = labels
        self.ev[slots] = explorer_version
        self.dv[slots] = discriminator_version
        self.head = (self.head + n) % self.capacity
        self.size = min(self.capacity, self.size + n)
        return n

    def sample(self, batch_size: int) -> dict[str, np.ndarray]:
        slots = self.rng.integers(0, self.size, batch_size)
        return {
            "grids": self.grids[slots].reshape((batch_size,) + GRID_SHAPE),
            "labels": self.labels[slots].astype(np.int64),
            "explorer_version": self.ev[slots].astype(np.int64),
            "discriminator_version": self.dv[slots].astype(np.int64),
        }

    def bytes_per_grid(self) -> float:
        total = self.grids.nbytes + self.labels.nbytes + self.ev.nbytes + self.dv.nbytes
        return total / self.capacity


def _time_ingest(store, batches) -> tuple[float, float]:
    """(wall seconds, CPU seconds of this process) to add every batch."""
    wall, cpu = time.perf_counter(), time.process_time()
    for version, batch in enumerate(batches):
        store.add(**batch, explorer_version=version // 8, discriminator_version=version // 8)
    return time.perf_counter() - wall, time.process_time() - cpu


def _time_sample(sample: Callable[[], dict], rounds: int) -> tuple[float, float]:
    wall, cpu = time.perf_counter(), time.process_time()
    for _ in range(rounds):
        sample()
    return time.perf_counter() - wall, time.process_time() - cpu


def run(out: Callable[[str], None] = print, total_grids: int = 60_000, seed: int = 0, batch_size: int = 256,
        sample_batch: int = 256, sample_rounds: int = 200, keyframe_interval: int = 16) -> dict[str, float]:
    """Run the benchmark, print a report through `out`, and return the figures."""
    rng = np.random.default_rng(seed)
    begin = time.perf_counter()
    batches = list(interleaved_batches(rng, total_grids, batch_size=batch_size))
    generated = time.perf_counter() - begin
    all_ends = np.concatenate([b["episode_end"] for b in batches])
    revealed = np.mean([np.count_nonzero(b["grids"] != UNEXPLORED) / len(b["grids"]) for b in batches])
    out(f"synthetic data: {total_grids} grids in batches of {batch_size} from 16 interleaved episodes "
        f"({int(all_ends.sum())} episodes ended, mean {revealed:.0f} revealed cells per grid), made in {generated:.1f} s")

    figures: dict[str, float] = {}
    store = GridStore(capacity=1_000_000, num_classes=10, seed=seed, keyframe_interval=keyframe_interval)
    ingest = _time_ingest(store, batches)
    stats = store.stats()
    sampled = _time_sample(lambda: store.sample(sample_batch), sample_rounds)
    evicting = GridStore(capacity=total_grids // 2, num_classes=10, seed=seed, keyframe_interval=keyframe_interval)
    evict = _time_ingest(evicting, batches)
    raw = RawGridStore(capacity=total_grids, seed=seed)
    raw_ingest = _time_ingest(raw, batches)
    raw_sampled = _time_sample(lambda: raw.sample(sample_batch), sample_rounds)
    n_sampled = sample_rounds * sample_batch
    rows = [
        ("GridStore (K=%d)" % keyframe_interval, "grid_store", ingest, sampled, stats["bytes_per_grid"]),
        ("  live arrays only", "grid_store_live", None, None, stats["bytes_live_per_grid"]),
        ("  capacity N/2, evicting", "grid_store_evicting", evict, None, evicting.stats()["bytes_per_grid"]),
        ("raw uint8 baseline", "raw", raw_ingest, raw_sampled, raw.bytes_per_grid()),
    ]
    out(f"{'':26s}{'ingest grids/s':>22s}{'sample grids/s':>22s}{'bytes/grid':>12s}{'MB per 1e6':>12s}")
    out(f"{'':26s}{'wall':>11s}{'cpu':>11s}{'wall':>11s}{'cpu':>11s}")
    for name, key, ing, smp, per_grid in rows:
        line = f"{name:26s}"
        if ing is not None:
            figures[f"{key}_ingest_per_s"], figures[f"{key}_ingest_cpu_per_s"] = total_grids / ing[0], total_grids / ing[1]
            line += f"{total_grids / ing[0]:11,.0f}{total_grids / ing[1]:11,.0f}"
        else:
            line += " " * 22
        if smp is not None:
            figures[f"{key}_sample_per_s"], figures[f"{key}_sample_cpu_per_s"] = n_sampled / smp[0], n_sampled / smp[1]
            line += f"{n_sampled / smp[0]:11,.0f}{n_sampled / smp[1]:11,.0f}"
        else:
            line += " " * 22
        figures[f"{key}_bytes_per_grid"] = per_grid
        out(line + f"{per_grid:12.1f}{per_grid:12.1f}")
    out(f"GridStore stats: {stats}")
    out(f"compression vs raw: {raw.bytes_per_grid() / stats['bytes_per_grid']:.0f}x; "
        f"projected for 1e6 grids: {stats['bytes_per_grid']:.0f} MB (raw {raw.bytes_per_grid():.0f} MB)")
    return figures


if __name__ == "__main__":
    run(
        total_grids=int(sys.argv[1]) if len(sys.argv) > 1 else 60_000,
        keyframe_interval=int(sys.argv[2]) if len(sys.argv) > 2 else 16,
    )
