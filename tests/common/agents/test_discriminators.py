import numpy as np
import pytest
import torch

from common.nets.checkpoint import CheckpointError, CheckpointMeta, save_checkpoint
from common.agents.discriminators import (
    CNNDiscriminator,
    Discriminator,
    make_discriminator,
)
from common.sim.grid import CONTACT, CURRENT, FREE, UNEXPLORED
from common.nets.networks import build_discriminator, build_explorer
from common.registry import DISCRIMINATORS


def _grids(n, seed=0):
    rng = np.random.default_rng(seed)
    grids = np.full((n, 1, 60, 60), UNEXPLORED, dtype=np.uint8)
    for g in grids:
        cells = rng.integers(0, 60, size=(40, 2))
        g[0, cells[:20, 0], cells[:20, 1]] = CONTACT
        g[0, cells[20:, 0], cells[20:, 1]] = FREE
    return grids


def _save(tmp_path, module, kind, num_classes, object_set="reference", name="ck.pt"):
    meta = CheckpointMeta(kind=kind, arch="tiny", object_set=object_set, object_fingerprint="fp",
                          num_classes=num_classes, version=1, steps=0)
    return save_checkpoint(tmp_path / name, module, meta)


def test_names():
    assert DISCRIMINATORS.names() == ("cnn", "icp", "bayes")


def test_cnn_rows_sum_to_one_and_batches():
    torch.manual_seed(0)
    disc = CNNDiscriminator(build_discriminator("tiny", 5), device="cpu", batch_size=3)
    assert disc.num_classes == 5
    assert isinstance(disc, Discriminator)
    grids = _grids(7)
    probs = disc.predict_proba(grids)
    assert probs.shape == (7, 5)
    assert np.all(probs >= 0)
    np.testing.assert_allclose(probs.sum(axis=1), 1.0, atol=1e-9)
    # chunking does not change the answer
    whole = CNNDiscriminator(disc.module, device="cpu", batch_size=100).predict_proba(grids)
    np.testing.assert_allclose(probs, whole, atol=1e-6)
    # a stray marker is read as free
    marked = grids.copy()
    marked[:, 0, 0, 0] = CURRENT
    freed = grids.copy()
    freed[:, 0, 0, 0] = FREE
    np.testing.assert_allclose(disc.predict_proba(marked), disc.predict_proba(freed), atol=1e-9)
    assert disc.predict_proba(np.zeros((0, 1, 60, 60), np.uint8)).shape == (0, 5)
    pred, conf, p = disc.predict(grids)
    assert np.array_equal(pred, probs.argmax(1)) and np.allclose(conf, probs.max(1))


def test_cnn_set_weights():
    torch.manual_seed(0)
    disc = CNNDiscriminator(build_discriminator("tiny", 4), device="cpu")
    other = build_discriminator("tiny", 4)
    with torch.no_grad():
        other.head.bias.copy_(torch.tensor([10.0, 0.0, 0.0, 0.0]))
        other.head.weight.zero_()
    disc.set_weights(other.state_dict())
    probs = disc.predict_proba(_grids(2))
    assert np.all(probs[:, 0] > 0.99)
    assert not disc.module.training


def test_cnn_from_checkpoint(tmp_path):
    torch.manual_seed(0)
    module = build_discriminator("tiny", 3)
    path = _save(tmp_path, module, "discriminator", 3)
    disc = CNNDiscriminator.from_checkpoint(path, object_set="reference", device="cpu")
    assert disc.num_classes == 3 and disc.meta.kind == "discriminator"
    ref = CNNDiscriminator(module, device="cpu").predict_proba(_grids(2))
    np.testing.assert_allclose(disc.predict_proba(_grids(2)), ref, atol=1e-6)
    made = make_discriminator("cnn", "reference", checkpoint=str(path), device="cpu")
    assert isinstance(made, CNNDiscriminator)
    with pytest.raises(CheckpointError, match="object_set"):
        CNNDiscriminator.from_checkpoint(path, object_set="generated:1:3", device="cpu")
    explorer_path = _save(tmp_path, build_explorer("tiny"), "explorer", 1, name="ex.pt")
    with pytest.raises(CheckpointError, match="kind"):
        CNNDiscriminator.from_checkpoint(explorer_path, device="cpu")


def test_make_discriminator_errors():
    with pytest.raises(ValueError, match="checkpoint"):
        make_discriminator("cnn", "reference")
    with pytest.raises(ValueError, match="unknown discriminator"):
        make_discriminator("oracle", "reference")


def test_make_icp():
    disc = make_discriminator("icp", "generated:1:2")
    assert disc.num_classes == 2
    probs = disc.predict_proba(np.full((2, 1, 60, 60), UNEXPLORED, np.uint8))
    np.testing.assert_allclose(probs.sum(axis=1), 1.0)
