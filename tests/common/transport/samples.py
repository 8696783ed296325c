"""Sample messages and header tampering shared by the transport tests (and the services' tests)."""

from __future__ import annotations

import json

import numpy as np

from common.sim.grid import CURRENT, GRID_SHAPE
from common.transport.messages import GridBatch, Segment, Weights, episode_id


def realistic_grids(n: int, seed: int = 0, marker: bool = False) -> np.ndarray:
    """Mostly unexplored, a free walk and a contact blob, like the world's grids."""
    rng = np.random.default_rng(seed)
    grids = np.full((n, *GRID_SHAPE), 127, np.uint8)
    for i in range(n):
        r0, c0 = rng.integers(10, 40, size=2)
        grids[i, 0, r0 : r0 + 15, c0 : c0 + 12] = 255
        walk = rng.integers(0, 60, size=(40, 2))
        grids[i, 0, walk[:, 0], walk[:, 1]] = 0
        if marker:
            grids[i, 0, walk[0, 0], walk[0, 1]] = CURRENT
    return grids


def make_grid_batch(n: int = 32, seed: int = 0) -> GridBatch:
    rng = np.random.default_rng(seed)
    return GridBatch(
        grids=realistic_grids(n, seed),
        labels=rng.integers(0, 10, n).astype(np.int16),
        episode_ids=np.array([episode_id("actor-1", i // 8) for i in range(n)], np.int64),
        step_indices=(np.arange(n) % 8).astype(np.int32),
        episode_end=(np.arange(n) % 8) == 7,
        num_classes=10,
        object_set="reference",
        explorer_version=3,
        discriminator_version=5,
        sender="actor-1",
        seq=7,
    )


def make_segment(t: int = 8, e: int = 4, seed: int = 0) -> Segment:
    rng = np.random.default_rng(seed)
    return Segment(
        obs=realistic_grids(t * e, seed, marker=True).reshape(t, e, *GRID_SHAPE),
        actions=rng.integers(0, 4, (t, e)).astype(np.int8),
        logprobs=-rng.random((t, e)).astype(np.float32),
        values=rng.normal(size=(t, e)).astype(np.float32),
        rewards=rng.normal(size=(t, e)).astype(np.float32),
        dones=rng.random((t, e)) < 0.1,
        bootstrap_values=rng.normal(size=e).astype(np.float32),
        bootstrap_dones=np.zeros(e, bool),
        explorer_version=2,
        discriminator_version=4,
        sender="actor-2",
        seq=11,
    )


def weights_msg(data: bytes = b"\x01\x02" * 1000, version: int = 4) -> Weights:
    return Weights.build(data, kind="discriminator", version=version, arch="tiny", object_set="reference", num_classes=10, sender="ld")


DELETE = object()  # a tamper() value that removes the field


def tamper(attachment: bytes, **changes) -> bytes:
    """The header with fields changed (or removed, with DELETE), as a hostile sender would send it."""
    header = json.loads(attachment)
    for key, value in changes.items():
        if value is DELETE:
            header.pop(key, None)
        else:
            header[key] = value
    return json.dumps(header).encode()


def array_specs(attachment: bytes) -> list[dict]:
    return json.loads(attachment)["arrays"]
