"""How fast each network architecture is here, and how well each discriminator learns in a budget.

    python -m common.bench.networks [--seconds 3] [--archs paper,small,tiny]
    python -m common.bench.networks --accuracy [--accuracy-seconds 60] [--archs small,sparse]

`run` prints, for every architecture and both kinds, parameters, MFLOP per forward, checkpoint
size, and forward and training samples per second at batch 64, once with one torch thread and
once with all of this machine's cores, as a markdown table. Loops are bounded by wall-clock time,
not iterations, so the paper's slow nets and the tiny ones cost the same to measure.

`compare_accuracy` trains each discriminator architecture for the same wall-clock budget on
given grids and reports held-out accuracy: on a 2-core CPU, what matters is not which net is best
per sample but which is best per second.
"""

from __future__ import annotations

import argparse
import os
import time
from typing import Any, Callable, Iterable, Sequence

import numpy as np
import torch
import torch.nn.functional as F

from common.nets.checkpoint import state_dict_to_bytes
from common.sim.grid import CONTACT, CURRENT, FREE, GRID_SHAPE, NUM_MOVES, UNEXPLORED, as_grid_batch
from common.nets.networks import (
    ARCHITECTURES,
    DISCRIMINATOR_ARCHITECTURES,
    DISCRIMINATOR_ONLY,
    EXPLORER_ONLY,
    KINDS,
    build_network,
    count_flops,
    count_parameters,
    resolve_device,
)


def _available_cores() -> int:
    # The affinity mask, not os.cpu_count(): a container may see 64 CPUs and be allowed 2.
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:
        return max(1, os.cpu_count() or 1)


def synthetic_grids(batch: int, rng: np.random.Generator, with_marker: bool) -> np.ndarray:
    """Valid grids that look like mid-episode ones: mostly unexplored, some free, a few contacts."""
    values = np.array([UNEXPLORED, FREE, CONTACT], dtype=np.uint8)
    grids = rng.choice(values, size=(batch, *GRID_SHAPE), p=[0.80, 0.17, 0.03])
    if with_marker:
        cells = rng.integers(0, GRID_SHAPE[1] * GRID_SHAPE[2], size=batch)
        grids.reshape(batch, -1)[np.arange(batch), cells] = CURRENT
    return grids


def _rate(step: Callable[[], None], seconds: float, batch: int) -> float:
    """Samples per second of `step`, repeated until `seconds` have passed (after one warm-up)."""
    step()  # first call pays for allocation and kernel selection
    count = 0
    start = time.perf_counter()
    while True:
        step()
        count += 1
        elapsed = time.perf_counter() - start
        if elapsed >= seconds:
            return count * batch / elapsed


def _train_step(kind: str, model: torch.nn.Module, optimizer: torch.optim.Optimizer, x: torch.Tensor,
                targets: dict[str, torch.Tensor]) -> Callable[[], None]:
    if kind == "discriminator":
        def step() -> None:
            loss = F.cross_entropy(model(x), targets["labels"])
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            optimizer.step()
        return step

    def step() -> None:
        # The shape of a PPO update with the authors' coefficients: clipped ratio surrogate,
        # value loss, entropy bonus, gradient clipping. The data are random; the cost is the same.
        logits, value = model(x)
        dist = torch.distributions.Categorical(logits=logits)
        ratio = torch.exp(dist.log_prob(targets["actions"]) - targets["old_logp"])
        advantages = targets["advantages"]
        policy_loss = torch.max(-advantages * ratio, -advantages * ratio.clamp(0.9, 1.1)).mean()
        value_loss = 0.5 * (value - targets["returns"]).pow(2).mean()
        loss = policy_loss - 0.05 * dist.entropy().mean() + 0.5 * value_loss
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), 0.5)
        optimizer.step()
    return step


def run(
    out: Callable[[str], Any] = print,
    seconds: float = 3.0,
    archs: Iterable[str] = ARCHITECTURES,
    kinds: Iterable[str] = KINDS,
    batch_size: int = 64,
    thread_counts: Sequence[int] | None = None,
    num_classes: int = 10,
) -> list[dict[str, Any]]:
    """Measure every (arch, kind, thread count) on the CPU; print a markdown table; return its rows.

    `seconds` bounds each forward and each training measurement separately.
    """
    if seconds <= 0 or batch_size < 1:
        raise ValueError(f"seconds must be positive and batch_size at least 1; got {seconds}, {batch_size}")
    archs, kinds = list(archs), list(kinds)
    for arch in archs:
        if arch not in ARCHITECTURES:
            raise ValueError(f"unknown network architecture {arch!r}; known: {', '.join(ARCHITECTURES)}")
    if thread_counts is None:
        thread_counts = sorted({1, _available_cores()})
    rng = np.random.default_rng(0)
    original_threads = torch.get_num_threads()
    rows: list[dict[str, Any]] = []
    try:
        for arch in archs:
            for kind in kinds:
                if (kind == "discriminator" and arch in EXPLORER_ONLY) or (
                        kind == "explorer" and arch in DISCRIMINATOR_ONLY):
                    continue  # an architecture of the other kind only
                torch.manual_seed(0)
                model = build_network(kind, arch, num_classes)
                x = torch.from_numpy(synthetic_grids(batch_size, rng, with_marker=kind == "explorer"))
                targets = {
                    "labels": torch.randint(0, num_classes, (batch_size,)),
                    "actions": torch.randint(0, NUM_MOVES, (batch_size,)),
                    "old_logp": torch.full((batch_size,), float(np.log(1.0 / NUM_MOVES))),
                    "advantages": torch.randn(batch_size),
                    "returns": torch.rand(batch_size),
                }
                base = {
                    "arch": arch,
                    "kind": kind,
                    "params": count_parameters(model),
                    "mflop": count_flops(model) / 1e6,
                    "checkpoint_mb": len(state_dict_to_bytes(model)) / 1e6,
                }
                for threads in thread_counts:
                    torch.set_num_threads(int(threads))
                    model.eval()

                    def forward() -> None:
                        with torch.no_grad():
                            model(x)

                    forward_rate = _rate(forward, seconds, batch_size)
                    model.train()
                    optimizer = torch.optim.Adam(model.parameters(), lr=1e-3)
                    train_rate = _rate(_train_step(kind, model, optimizer, x, targets), seconds, batch_size)
                    rows.append({**base, "threads": int(threads), "forward_per_s": forward_rate,
                                 "train_per_s": train_rate})
    finally:
        torch.set_num_threads(original_threads)

    out(f"torch {torch.__version__}, {_available_cores()} core(s), batch {batch_size}, {seconds:g} s per measurement")
    out("")
    out("| arch | kind | threads | params | MFLOP/forward | checkpoint MB | forward samples/s | train samples/s |")
    out("| --- | --- | ---: | ---: | ---: | ---: | ---: | ---: |")
    for row in rows:
        out(
            f"| {row['arch']} | {row['kind']} | {row['threads']} | {row['params']:,} | {row['mflop']:.2f} "
            f"| {row['checkpoint_mb']:.2f} | {row['forward_per_s']:,.0f} | {row['train_per_s']:,.0f} |"
        )
    return rows


def _check_dataset(grids: np.ndarray, labels: np.ndarray, name: str) -> tuple[np.ndarray, np.ndarray]:
    grids = as_grid_batch(grids)
    labels = np.asarray(labels)
    if labels.ndim != 1 or not np.issubdtype(labels.dtype, np.integer):
        raise ValueError(f"{name} labels must be a 1-D integer array, got shape {labels.shape} dtype {labels.dtype}")
    if len(labels) != len(grids):
        raise ValueError(f"{name}: {len(grids)} grids but {len(labels)} labels")
    if len(labels) == 0:
        raise ValueError(f"{name} set is empty")
    if labels.min() < 0:
        raise ValueError(f"{name} labels must be non-negative, found {int(labels.min())}")
    return grids, labels.astype(np.int64)


@torch.no_grad()
def _evaluate(model: torch.nn.Module, grids: torch.Tensor, labels: torch.Tensor, batch: int = 1024) -> tuple[float, float]:
    model.eval()
    correct, loss_sum = 0, 0.0
    for start in range(0, len(grids), batch):
        logits = model(grids[start:start + batch])
        target = labels[start:start + batch]
        loss_sum += float(F.cross_entropy(logits, target, reduction="sum"))
        correct += int((logits.argmax(1) == target).sum())
    return correct / len(grids), loss_sum / len(grids)


def compare_accuracy(
    train_grids: np.ndarray,
    train_labels: np.ndarray,
    test_grids: np.ndarray,
    test_labels: np.ndarray,
    archs: Iterable[str] = ("small", "tiny"),
    seconds_per_arch: float = 60.0,
    *,
    num_classes: int | None = None,
    batch_size: int = 64,
    learning_rate: float = 1e-3,
    device: str = "auto",
    seed: int = 0,
    max_steps: int | None = None,
    out: Callable[[str], Any] | None = print,
) -> list[dict[str, Any]]:
    """Train a fresh discriminator of each arch for `seconds_per_arch` of wall clock (or
    `max_steps` Adam steps, whichever comes first) and measure accuracy on the test grids.

    Grids are uint8 (N, 1, 60, 60), with or without the marker (the discriminator strips it);
    labels are integers in [0, num_classes), num_classes defaulting to the largest label + 1.
    Returns one dict per arch: arch, params, mflop, steps, samples, epochs, train_seconds,
    train_accuracy (on up to 5,000 training grids), test_accuracy, test_loss.
    """
    train_grids, train_labels = _check_dataset(train_grids, train_labels, "train")
    test_grids, test_labels = _check_dataset(test_grids, test_labels, "test")
    largest = int(max(train_labels.max(), test_labels.max()))
    if num_classes is None:
        num_classes = largest + 1
    elif largest >= num_classes:
        raise ValueError(f"labels go up to {largest} but num_classes is {num_classes}")
    if seconds_per_arch <= 0 or batch_size < 1 or (max_steps is not None and max_steps < 1):
        raise ValueError("seconds_per_arch must be positive, batch_size and max_steps at least 1")
    archs = list(archs)
    for arch in archs:
        if arch not in ARCHITECTURES:
            raise ValueError(f"unknown network architecture {arch!r}; known: {', '.join(ARCHITECTURES)}")

    torch_device = resolve_device(device)
    # Grids stay uint8 on the device (1/4 of float) and are encoded inside the network.
    x_train = torch.from_numpy(np.ascontiguousarray(train_grids)).to(torch_device)
    y_train = torch.from_numpy(train_labels).to(torch_device)
    x_test = torch.from_numpy(np.ascontiguousarray(test_grids)).to(torch_device)
    y_test = torch.from_numpy(test_labels).to(torch_device)
    train_eval = slice(0, min(len(x_train), 5000))
    batch_size = min(batch_size, len(x_train))

    results: list[dict[str, Any]] = []
    for arch in archs:
        torch.manual_seed(seed)
        generator = torch.Generator(device="cpu").manual_seed(seed)
        model = build_network("discriminator", arch, num_classes).to(torch_device)
        optimizer = torch.optim.Adam(model.parameters(), lr=learning_rate)
        model.train()
        steps, samples = 0, 0
        order = torch.randperm(len(x_train), generator=generator).to(torch_device)
        cursor = 0
        start = time.perf_counter()
        while time.perf_counter() - start < seconds_per_arch and (max_steps is None or steps < max_steps):
            if cursor + batch_size > len(order):  # a new epoch: reshuffle, drop the ragged tail
                order = torch.randperm(len(x_train), generator=generator).to(torch_device)
                cursor = 0
            index = order[cursor:cursor + batch_size]
            cursor += batch_size
            loss = F.cross_entropy(model(x_train[index]), y_train[index])
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            optimizer.step()
            steps += 1
            samples += len(index)
        train_seconds = time.perf_counter() - start
        train_accuracy, _ = _evaluate(model, x_train[train_eval], y_train[train_eval])
        test_accuracy, test_loss = _evaluate(model, x_test, y_test)
        row = {
            "arch": arch,
            "params": count_parameters(model),
            "mflop": count_flops(model) / 1e6,
            "steps": steps,
            "samples": samples,
            "epochs": samples / len(x_train),
            "train_seconds": train_seconds,
            "train_accuracy": train_accuracy,
            "test_accuracy": test_accuracy,
            "test_loss": test_loss,
        }
        results.append(row)
        if out is not None:
            out(
                f"{arch}: {steps} steps ({row['epochs']:.2f} epochs) in {train_seconds:.1f} s, "
                f"train acc {train_accuracy:.3f}, test acc {test_accuracy:.3f}, test loss {test_loss:.3f}"
            )
    return results


def main(argv: Sequence[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=3.0, help="time bound of each measurement")
    parser.add_argument("--archs", default=",".join(ARCHITECTURES), help="comma-separated architectures")
    parser.add_argument("--batch-size", type=int, default=64)
    parser.add_argument("--accuracy", action="store_true",
                        help="instead: held-out accuracy of each discriminator for equal training time")
    parser.add_argument("--accuracy-seconds", type=float, default=90.0, help="training seconds per architecture")
    args = parser.parse_args(argv)
    if args.accuracy:
        archs = [a for a in args.archs.split(",") if a] if args.archs != ",".join(ARCHITECTURES) else None
        accuracy_benchmark(seconds_per_arch=args.accuracy_seconds, archs=archs)
        return
    run(seconds=args.seconds, archs=[a for a in args.archs.split(",") if a], batch_size=args.batch_size)


def collect_labelled_grids(explorer: str = "edge", episodes: int = 400, max_actions: int = 150,
                           noise: float = 0.005, num_envs: int = 16, seed: int = 0):
    """Real grids for the accuracy comparison: the discriminator's view after every move that
    revealed a pixel, from `episodes` episodes of `explorer` on the reference objects.
    Returns (grids, labels, episode_ids)."""
    from common.config.schema import WorldConfig
    from common.sim.env import FingerVecEnv
    from common.agents.explorers import make_explorer
    from common.sim.grid import strip_marker

    env = FingerVecEnv(num_envs, "reference", WorldConfig(sensor_noise=noise, max_actions=max_actions), seed=seed)
    policy = make_explorer(explorer, num_envs, seed=seed)
    env.reset_all()
    episode_of = np.arange(num_envs)
    started = num_envs
    grids, labels, ids = [], [], []
    while started < episodes + num_envs:
        env.step(policy.act(env.grids, env.positions))
        rows = np.flatnonzero(env.revealed)
        if len(rows):
            grids.append(strip_marker(env.grids[rows]))
            labels.append(env.labels[rows])
            ids.append(episode_of[rows].copy())
        for index in np.flatnonzero(env.truncated).tolist():
            env.reset(index)
            policy.reset(index)
            episode_of[index] = started
            started += 1
    env.close()
    return np.concatenate(grids), np.concatenate(labels), np.concatenate(ids)


def accuracy_benchmark(out=print, seconds_per_arch: float = 90.0, episodes: int = 400,
                       archs: Sequence[str] | None = None) -> list[dict]:
    """Held-out accuracy of each discriminator architecture (default: all) for the same
    wall-clock budget, on grids of edge-following episodes (0.5% noise); whole episodes are held
    out (1 in 5)."""
    archs = list(archs or DISCRIMINATOR_ARCHITECTURES)
    unknown = [a for a in archs if a not in DISCRIMINATOR_ARCHITECTURES]
    if unknown:
        raise ValueError(f"not discriminator architectures: {unknown}; known: {', '.join(DISCRIMINATOR_ARCHITECTURES)}")
    grids, labels, ids = collect_labelled_grids(episodes=episodes)
    test = ids % 5 == 0
    out(f"{len(grids)} grids from {episodes} edge-follower episodes; {int(test.sum())} held out by episode")
    return compare_accuracy(grids[~test], labels[~test], grids[test], labels[test],
                            archs=archs, seconds_per_arch=seconds_per_arch,
                            num_classes=10, device="cpu", out=out)


if __name__ == "__main__":
    main()
