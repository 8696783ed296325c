"""Checkpoint files and wire weights: round trips, refusals with both values named, corruption."""

from __future__ import annotations

import json
import os
from pathlib import Path

import pytest
import torch

from common.nets.checkpoint import (
    FORMAT_VERSION,
    CheckpointError,
    CheckpointMeta,
    UnreadableCheckpoint,
    checkpoint_generations,
    load_checkpoint,
    load_state_dict_bytes,
    save_checkpoint,
    state_dict_from_bytes,
    state_dict_to_bytes,
)
from common.nets.networks import DISCRIMINATOR_ARCHITECTURES, EXPLORER_ARCHITECTURES, build_discriminator, build_explorer


def _meta(kind: str = "discriminator", arch: str = "tiny", **changes) -> CheckpointMeta:
    values = dict(
        kind=kind, arch=arch, object_set="generated:1:10", object_fingerprint="f00d",
        num_classes=10, version=3, steps=12345, extra={"accuracy": 0.5, "config": {"lr": 1e-3}},
    )
    values.update(changes)
    return CheckpointMeta(**values)


def _assert_same_weights(a: torch.nn.Module, b: torch.nn.Module) -> None:
    sa, sb = a.state_dict(), b.state_dict()
    assert sa.keys() == sb.keys()
    for key in sa:
        assert torch.equal(sa[key], sb[key]), key


@pytest.fixture
def saved(tmp_path):
    torch.manual_seed(0)
    net = build_discriminator("tiny", 10)
    optimizer = torch.optim.Adam(net.parameters(), lr=1e-3)
    net(torch.zeros(2, 1, 60, 60, dtype=torch.uint8)).sum().backward()
    optimizer.step()  # so the optimizer has state worth saving
    path = save_checkpoint(tmp_path / "disc.pt", net, _meta(), optimizer=optimizer,
                           extra_state={"rng": torch.arange(3), "epoch": 7})
    return net, optimizer, path


def test_round_trip(saved):
    net, optimizer, path = saved
    loaded, meta, extras = load_checkpoint(path)
    _assert_same_weights(net, loaded)
    assert not loaded.training  # ready for inference
    x = torch.full((2, 1, 60, 60), 127, dtype=torch.uint8)
    with torch.no_grad():
        assert torch.equal(loaded(x), net.eval()(x))
    expected = _meta()
    assert meta.created  # filled in at save time
    assert meta == CheckpointMeta(**{**expected.to_dict(), "created": meta.created})
    assert meta.format_version == FORMAT_VERSION
    assert extras["extra_state"]["epoch"] == 7 and torch.equal(extras["extra_state"]["rng"], torch.arange(3))
    fresh = torch.optim.Adam(loaded.parameters(), lr=1e-3)
    fresh.load_state_dict(extras["optimizer"])
    assert fresh.state_dict()["state"][0]["step"] == optimizer.state_dict()["state"][0]["step"]


def test_sidecar_json(saved):
    _, _, path = saved
    sidecar = path.with_suffix(".json")
    assert sidecar.exists()
    data = json.loads(sidecar.read_text())
    assert CheckpointMeta(**data) == load_checkpoint(path)[1]
    # No temporary files left behind by the atomic writes.
    assert sorted(p.name for p in path.parent.iterdir()) == ["disc.json", "disc.pt"]


def test_explorer_round_trip(tmp_path):
    torch.manual_seed(1)
    net = build_explorer("small")
    path = save_checkpoint(tmp_path / "exp.pt", net, _meta("explorer", "small"))
    loaded, meta, extras = load_checkpoint(path, kind="explorer", arch="small", object_set="generated:1:10",
                                           object_fingerprint="f00d", num_classes=10)
    _assert_same_weights(net, loaded)
    assert extras == {} and meta.kind == "explorer" and meta.arch == "small"


@pytest.mark.parametrize("kind, arch", [
    (kind, arch) for kind, archs in (("discriminator", DISCRIMINATOR_ARCHITECTURES), ("explorer", EXPLORER_ARCHITECTURES))
    for arch in archs if arch != "paper"  # the paper's nets work the same way and take seconds to build
])
def test_every_architecture_round_trips_and_computes_the_same(tmp_path, kind, arch):
    """Including the nets with index tables built at construction (window, sparse), which no
    state dict holds: a loaded network must compute exactly what the saved one did."""
    from common.bench.networks import synthetic_grids
    import numpy as np

    torch.manual_seed(2)
    net = (build_discriminator(arch, 10) if kind == "discriminator" else build_explorer(arch)).eval()
    path = save_checkpoint(tmp_path / f"{kind}.pt", net, _meta(kind, arch))
    loaded, _, _ = load_checkpoint(path, kind=kind, arch=arch)
    x = torch.from_numpy(synthetic_grids(4, np.random.default_rng(0), with_marker=kind == "explorer"))
    with torch.no_grad():
        expected, got = net(x), loaded(x)
    for a, b in zip(expected if kind == "explorer" else (expected,), got if kind == "explorer" else (got,)):
        assert torch.equal(a, b)


@pytest.mark.parametrize(
    "field, expected, found",
    [
        ("kind", "explorer", "discriminator"),
        ("arch", "small", "tiny"),
        ("object_set", "reference", "generated:1:10"),
        ("object_fingerprint", "beef", "f00d"),
        ("num_classes", 7, 10),
    ],
)
def test_load_checkpoint_mismatch_names_both_values(saved, field, expected, found):
    _, _, path = saved
    with pytest.raises(CheckpointError) as info:
        load_checkpoint(path, **{field: expected})
    message = str(info.value)
    assert field in message and repr(expected) in message and repr(found) in message


def test_save_refuses_inconsistent_meta(tmp_path):
    with pytest.raises(CheckpointError, match="'small'.*'tiny'"):
        save_checkpoint(tmp_path / "x.pt", build_discriminator("small", 10), _meta())
    with pytest.raises(CheckpointError, match="num_classes"):
        save_checkpoint(tmp_path / "x.pt", build_discriminator("tiny", 10), _meta(num_classes=9))
    with pytest.raises(CheckpointError, match="JSON"):
        save_checkpoint(tmp_path / "x.pt", build_discriminator("tiny", 10), _meta(extra={"f": object()}))
    with pytest.raises(CheckpointError, match="numpy"):
        import numpy as np

        save_checkpoint(tmp_path / "x.pt", build_discriminator("tiny", 10), _meta(),
                        extra_state={"state": np.zeros(3)})
    with pytest.raises(CheckpointError, match="unknown arch"):
        save_checkpoint(tmp_path / "x.pt", build_discriminator("tiny", 10), _meta(arch="huge"))
    with pytest.raises(CheckpointError, match=".json"):
        save_checkpoint(tmp_path / "x.json", build_discriminator("tiny", 10), _meta())
    assert not list(tmp_path.iterdir())  # nothing written by a refused save


def test_corrupt_and_foreign_files(tmp_path, saved):
    _, _, path = saved
    data = path.read_bytes()
    truncated = tmp_path / "truncated.pt"
    truncated.write_bytes(data[: len(data) // 2])
    garbage = tmp_path / "garbage.pt"
    garbage.write_bytes(os.urandom(2048))
    empty = tmp_path / "empty.pt"
    empty.write_bytes(b"")
    foreign = tmp_path / "foreign.pt"
    torch.save({"weights": torch.zeros(2)}, foreign)
    not_dict = tmp_path / "list.pt"
    torch.save([1, 2, 3], not_dict)
    bad_meta = tmp_path / "badmeta.pt"
    torch.save({"meta": {"kind": "discriminator"}, "state_dict": {}}, bad_meta)
    for bad in (truncated, garbage, empty, foreign, not_dict, bad_meta):
        with pytest.raises(CheckpointError, match=str(bad.name)):
            load_checkpoint(bad)
    with pytest.raises(FileNotFoundError):
        load_checkpoint(tmp_path / "missing.pt")
    # A file that is no checkpoint at all is UnreadableCheckpoint (a learner sets it aside); a
    # readable one that is not what was asked for is a plain CheckpointError (it is refused).
    for bad in (truncated, garbage, empty, foreign, not_dict):
        with pytest.raises(UnreadableCheckpoint):
            load_checkpoint(bad)
    with pytest.raises(CheckpointError) as refused:
        load_checkpoint(path, kind="explorer")
    assert not isinstance(refused.value, UnreadableCheckpoint)


def test_keep_rotates_generations_newest_first(tmp_path):
    net = build_discriminator("tiny", 10)
    path = tmp_path / "discriminator.pt"
    assert checkpoint_generations(path, 3) == [path, tmp_path / "discriminator.1.pt", tmp_path / "discriminator.2.pt"]
    for version in (1, 2, 3, 4):
        save_checkpoint(path, net, _meta(version=version), keep=3)
    generations = checkpoint_generations(path, 3)
    assert [load_checkpoint(p)[1].version for p in generations] == [4, 3, 2]  # version 1 was dropped
    assert [json.loads(p.with_suffix(".json").read_text())["version"] for p in generations] == [4, 3, 2]
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(
        [p.name for p in generations] + [p.with_suffix(".json").name for p in generations])  # no stray files
    save_checkpoint(path, net, _meta(version=5))  # keep=1 (the default): only the newest changes
    assert [load_checkpoint(p)[1].version for p in generations] == [5, 3, 2]
    with pytest.raises(CheckpointError, match="keep must be at least 1"):
        save_checkpoint(path, net, _meta(), keep=0)


def test_newer_format_version_refused(tmp_path):
    path = save_checkpoint(tmp_path / "d.pt", build_discriminator("tiny", 10), _meta())
    payload = torch.load(path, weights_only=True)
    payload["meta"]["format_version"] = FORMAT_VERSION + 1
    torch.save(payload, path)
    with pytest.raises(CheckpointError, match=f"format_version {FORMAT_VERSION + 1}"):
        load_checkpoint(path)


def test_weights_mismatching_the_meta(tmp_path):
    """A file whose weights do not fit the architecture its metadata names."""
    path = save_checkpoint(tmp_path / "d.pt", build_discriminator("tiny", 10), _meta())
    payload = torch.load(path, weights_only=True)
    payload["state_dict"] = build_discriminator("small", 10).state_dict()
    torch.save(payload, path)
    with pytest.raises(CheckpointError, match="do not fit"):
        load_checkpoint(path)


def test_bytes_round_trip():
    torch.manual_seed(2)
    source = build_explorer("tiny")
    data = state_dict_to_bytes(source)
    assert isinstance(data, bytes)
    target = build_explorer("tiny")
    load_state_dict_bytes(target, data)
    _assert_same_weights(source, target)
    assert state_dict_from_bytes(data).keys() == source.state_dict().keys()


def test_bytes_errors():
    data = state_dict_to_bytes(build_explorer("tiny"))
    with pytest.raises(CheckpointError, match="do not fit"):
        load_state_dict_bytes(build_explorer("small"), data)
    with pytest.raises(CheckpointError, match="unreadable"):
        load_state_dict_bytes(build_explorer("tiny"), data[:100])
    with pytest.raises(CheckpointError, match="bytes"):
        load_state_dict_bytes(build_explorer("tiny"), "not bytes")


def test_checkpoint_sizes(tmp_path):
    """The committed models use the small arch and must stay under 5 MB; the paper's is ~26 MB."""
    small = save_checkpoint(tmp_path / "small.pt", build_discriminator("small", 10), _meta(arch="small"))
    assert small.stat().st_size < 5e6
    paper = save_checkpoint(tmp_path / "paper.pt", build_discriminator("paper", 10), _meta(arch="paper"))
    assert 25e6 < paper.stat().st_size < 27e6


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_cuda_checkpoint_loads_on_cpu(tmp_path):
    net = build_discriminator("small", 10).cuda().eval()
    x = torch.full((2, 1, 60, 60), 127, dtype=torch.uint8)
    with torch.no_grad():
        expected = net(x.cuda()).cpu()
    path = save_checkpoint(tmp_path / "gpu.pt", net, _meta(arch="small"))
    loaded, _, _ = load_checkpoint(path, map_location="cpu")
    with torch.no_grad():
        assert torch.allclose(loaded(x), expected, atol=1e-5)
    on_gpu, _, _ = load_checkpoint(path, map_location="auto")
    assert next(on_gpu.parameters()).is_cuda


def test_a_model_of_the_reference_set_before_the_frame_fix_is_refused(tmp_path):
    """The reference polygons moved to the authors' object frame; a discriminator trained on the
    old polygons has the old fingerprint, and loading it for the current set says why it fails."""
    from common.config.schema import default_reference_dir
    from common.agents.discriminators import CNNDiscriminator
    from common.sim.objects import DEFAULT_HEIGHT, ObjectSet, load_object_set
    from common.sim.reference_objects import read_reference_polygon

    old_meshes = default_reference_dir() / "objects" / "meshes"
    unshifted = ObjectSet("reference", tuple(read_reference_polygon(old_meshes / f"{i}.obj", DEFAULT_HEIGHT)
                                             for i in range(10)), DEFAULT_HEIGHT)
    current = load_object_set("reference")
    assert unshifted.fingerprint() != current.fingerprint()
    meta = CheckpointMeta(kind="discriminator", arch="tiny", object_set="reference",
                          object_fingerprint=unshifted.fingerprint(), num_classes=10, version=1, steps=0)
    path = save_checkpoint(tmp_path / "old.pt", build_discriminator("tiny", 10), meta)
    with pytest.raises(CheckpointError, match="object_fingerprint mismatch.*authors' frame; retrain it"):
        CNNDiscriminator.from_checkpoint(str(path), current)


COMMITTED_MODELS = sorted((Path(__file__).resolve().parents[3] / "models").glob("*/*.pt"))


@pytest.mark.parametrize("path", COMMITTED_MODELS, ids=lambda p: f"{p.parent.name}/{p.name}")
def test_every_committed_model_still_loads(path):
    """Models written by earlier versions of the code load into today's networks (issue 19's
    'nothing changes for users'): a renamed layer or a changed meta field fails here."""
    module, meta, _ = load_checkpoint(path)
    assert meta.kind in ("explorer", "discriminator") and path.stem == meta.kind
    assert all(torch.isfinite(t).all() for t in module.state_dict().values() if t.is_floating_point())


def test_the_repository_commits_models():
    assert len(COMMITTED_MODELS) >= 20  # the glob above found them: the parametrised test ran
