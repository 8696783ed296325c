"""Network shapes, encodings, the paper's layer sizes, helpers and the benchmark functions."""

from __future__ import annotations

import functools

import numpy as np
import pytest
import torch
from torch import nn

from common import registry
from common.bench.networks import compare_accuracy, run, synthetic_grids
from common.sim.grid import CONTACT, CURRENT, FREE, UNEXPLORED
from common.nets.networks import (
    ARCHITECTURES,
    DISCRIMINATOR_ARCHITECTURES,
    EXPLORER_ARCHITECTURES,
    build_discriminator,
    build_explorer,
    build_network,
    count_flops,
    count_parameters,
    resolve_device,
    to_tensor,
)


@functools.lru_cache(maxsize=None)
def _net(kind: str, arch: str, num_classes: int = 5) -> nn.Module:
    """One network per (kind, arch) for the read-only tests: the paper explorer's orthogonal init
    alone takes seconds."""
    torch.manual_seed(0)
    return build_network(kind, arch, num_classes).eval()


@pytest.fixture
def one_thread():
    """Training tests on one thread: on a loaded 2-core machine, two torch threads per process
    were measured 5x slower than one."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


@pytest.fixture(scope="module")
def grids() -> np.ndarray:
    return synthetic_grids(3, np.random.default_rng(0), with_marker=True)


def test_architecture_names():
    assert ARCHITECTURES == ("paper", "small", "tiny", "ego", "window", "sparse", "posemix", "posemix-shifts")
    assert DISCRIMINATOR_ARCHITECTURES == ("paper", "small", "tiny", "sparse", "posemix", "posemix-shifts")
    assert EXPLORER_ARCHITECTURES == ("paper", "small", "tiny", "ego", "window")
    assert ARCHITECTURES == registry.ARCHITECTURES.names()  # what config validates against
    for explorer_only in ("ego", "window"):
        with pytest.raises(ValueError, match=f"'{explorer_only}' is an explorer architecture; discriminators: "
                                             "paper, small, tiny, sparse, posemix, posemix-shifts"):
            build_discriminator(explorer_only, 10)
    with pytest.raises(ValueError, match="'sparse' is a discriminator architecture; explorers: paper, small, tiny, "
                                         "ego, window"):
        build_explorer("sparse")
    with pytest.raises(ValueError, match="unknown network architecture 'bogus'; known: paper, small"):
        build_explorer("bogus")


@pytest.mark.parametrize("entry", list(registry.ARCHITECTURES), ids=lambda entry: entry.name)
def test_every_declared_architecture_builds_the_kinds_it_declares(entry):
    assert callable(registry.ARCHITECTURES.builder(entry.name))
    for kind in ("discriminator", "explorer"):
        if kind in entry.kinds:
            net = _net(kind, entry.name)
            assert (net.kind, net.arch) == (kind, entry.name)
        else:
            with pytest.raises(ValueError, match=f"{entry.name!r} is an? {entry.kinds[0]} architecture"):
                build_network(kind, entry.name, 5)


@pytest.mark.parametrize("arch", DISCRIMINATOR_ARCHITECTURES)
def test_discriminator_output(arch, grids):
    net = _net("discriminator", arch, 7)
    with torch.no_grad():
        logits = net(torch.from_numpy(grids))
    assert logits.shape == (3, 7)
    assert logits.dtype == torch.float32
    assert torch.isfinite(logits).all()
    assert (net.kind, net.arch, net.num_classes) == ("discriminator", arch, 7)


@pytest.mark.parametrize("arch", EXPLORER_ARCHITECTURES)
def test_explorer_output(arch, grids):
    net = _net("explorer", arch)
    with torch.no_grad():
        logits, value = net(torch.from_numpy(grids))
    assert logits.shape == (3, 4) and value.shape == (3,)
    assert logits.dtype == value.dtype == torch.float32
    # Actor gain 0.01: the initial policy is close to uniform over the 4 moves.
    probs = torch.softmax(logits, dim=1)
    assert torch.allclose(probs, torch.full_like(probs, 0.25), atol=0.05)
    assert (net.kind, net.arch) == ("explorer", arch)


@pytest.mark.parametrize("arch", EXPLORER_ARCHITECTURES)
def test_explorer_from_its_inputs_is_its_forward(arch, grids):
    """A PPO update computes `inputs` once per batch and trains `from_inputs` on them: the two
    halves must compose to the forward pass, gradients included."""
    net = _net("explorer", arch)
    x = torch.from_numpy(grids)
    with torch.no_grad():
        inputs = net.inputs(x)
    assert all(not part.requires_grad for part in inputs)
    logits, value = net.from_inputs(inputs)
    expected_logits, expected_value = net(x)
    torch.testing.assert_close(logits, expected_logits)
    torch.testing.assert_close(value, expected_value)
    (logits.sum() + value.sum()).backward()
    assert all(p.grad is not None for p in net.parameters() if p.requires_grad)


KIND_ARCH_PAIRS = [("discriminator", a) for a in DISCRIMINATOR_ARCHITECTURES] + [
    ("explorer", a) for a in EXPLORER_ARCHITECTURES]


@pytest.mark.parametrize("kind, arch", KIND_ARCH_PAIRS)
def test_uint8_and_float_inputs_agree(kind, arch, grids):
    net = _net(kind, arch)
    x = torch.from_numpy(grids)
    with torch.no_grad():
        a, b = net(x), net(x.float())
    for left, right in zip(a if kind == "explorer" else (a,), b if kind == "explorer" else (b,)):
        assert torch.equal(left, right)


@pytest.mark.parametrize("arch", DISCRIMINATOR_ARCHITECTURES)
def test_discriminator_ignores_marker(arch):
    """The discriminator sees the marker as free, whether or not the caller stripped it."""
    net = _net("discriminator", arch)
    stripped = np.full((1, 1, 60, 60), UNEXPLORED, np.uint8)
    stripped[0, 0, 10:20, 10:20] = FREE
    stripped[0, 0, 20, 10:20] = CONTACT
    marked = stripped.copy()
    marked[0, 0, 15, 15] = CURRENT
    with torch.no_grad():
        assert torch.equal(net(torch.from_numpy(stripped)), net(torch.from_numpy(marked)))


@pytest.mark.parametrize("arch", EXPLORER_ARCHITECTURES)
def test_explorer_sees_marker(arch):
    net = _net("explorer", arch)
    base = np.full((1, 1, 60, 60), FREE, np.uint8)
    marked = base.copy()
    marked[0, 0, 30, 30] = CURRENT
    with torch.no_grad():
        assert not torch.equal(net(torch.from_numpy(base))[1], net(torch.from_numpy(marked))[1])


def test_ego_explorer_looks_through_a_window_centred_on_the_finger():
    """Two grids that are the same around the finger, shifted by a few cells, give the same
    window features: only the overview and the absolute position differ."""
    net = build_explorer("ego").eval()
    grid = np.full((2, 1, 60, 60), UNEXPLORED, np.uint8)
    for b, (row, col) in enumerate([(30, 30), (33, 27)]):
        grid[b, 0, row, col] = CURRENT
        grid[b, 0, row + 1, col - 2 : col + 3] = CONTACT
    encoded = net.encoder(torch.from_numpy(grid))
    trunk = net.trunk
    captured = {}
    trunk.local.register_forward_hook(lambda m, i, o: captured.update(window=i[0]))
    with torch.no_grad():
        net(torch.from_numpy(grid))
    window = captured["window"]
    assert window.shape == (2, encoded.shape[1], 21, 21)
    assert torch.equal(window[0], window[1])
    assert window[0, 1, 10, 10] == 1  # the finger in the middle


def test_paper_layer_sizes():
    disc = build_discriminator("paper", 10)
    convs = [m for m in disc.modules() if isinstance(m, nn.Conv2d)]
    linears = [m for m in disc.modules() if isinstance(m, nn.Linear)]
    assert [(c.in_channels, c.out_channels, c.kernel_size, c.stride) for c in convs] == [
        (1, 32, (3, 3), (1, 1)),
        (32, 64, (3, 3), (1, 1)),
    ]
    assert [(l.in_features, l.out_features) for l in linears] == [(50176, 128), (128, 10)]
    assert sorted(m.p for m in disc.modules() if isinstance(m, nn.Dropout)) == [0.25, 0.5]
    assert any(isinstance(m, nn.MaxPool2d) and m.kernel_size == 2 for m in disc.modules())
    assert 129e6 < count_flops(disc) < 132e6

    explorer = _net("explorer", "paper")
    linears = [m for m in explorer.modules() if isinstance(m, nn.Linear)]
    assert [(l.in_features, l.out_features) for l in linears] == [(50176, 128), (128, 4), (128, 1)]
    assert 129e6 < count_flops(explorer) < 132e6
    # Separate weights: the two nets share no parameter tensors.
    assert not {id(p) for p in disc.parameters()} & {id(p) for p in explorer.parameters()}


def test_explorer_orthogonal_init():
    net = build_explorer("small")
    actor = net.actor.weight.detach()
    # Orthogonal rows scaled by the gain: W W^T = gain^2 I for a (4, 128) matrix.
    assert torch.allclose(actor @ actor.T, 0.01**2 * torch.eye(4), atol=1e-7)
    critic = net.critic.weight.detach()
    assert torch.isclose(critic.norm(), torch.tensor(1.0), atol=1e-5)
    assert not net.actor.bias.detach().any() and not net.critic.bias.detach().any()


def test_cheaper_architectures_budget():
    for kind in ("discriminator", "explorer"):
        assert 2e6 <= count_flops(_net(kind, "small", 10)) <= 5e6
        assert count_flops(_net(kind, "tiny", 10)) < 1e6
    # A committed small model must stay under 5 MB of float32 weights.
    assert count_parameters(_net("discriminator", "small", 10)) * 4 < 5e6


def test_count_flops_hand_computed():
    net = nn.Sequential(nn.Conv2d(1, 2, 3), nn.Flatten(), nn.Linear(2 * 58 * 58, 3))
    expected = 2 * (2 * 58 * 58 * 9) + 2 * (2 * 58 * 58 * 3)
    assert count_flops(net) == expected
    assert count_flops(net, (4, 1, 60, 60)) == 4 * expected
    assert net.training  # mode restored


def test_unknown_arch_and_bad_arguments():
    with pytest.raises(ValueError, match="known: paper, small, tiny"):
        build_discriminator("huge", 10)
    with pytest.raises(ValueError, match="known: paper, small, tiny"):
        build_explorer("huge")
    with pytest.raises(ValueError, match="num_classes"):
        build_discriminator("tiny", 0)
    with pytest.raises(ValueError, match="kind"):
        build_network("critic", "tiny", 3)


def test_to_tensor_shares_memory():
    array = synthetic_grids(2, np.random.default_rng(1), with_marker=False)
    tensor = to_tensor(array, "cpu")
    assert tensor.dtype == torch.uint8 and tensor.shape == (2, 1, 60, 60)
    assert tensor.data_ptr() == array.ctypes.data  # no copy on the CPU
    assert to_tensor(array[0], torch.device("cpu")).shape == (1, 1, 60, 60)
    strided = np.repeat(array, 2, axis=3)[..., ::2]  # a non-contiguous view of the same grids
    assert torch.equal(to_tensor(strided), torch.from_numpy(array))


def test_resolve_device():
    assert resolve_device("cpu") == torch.device("cpu")
    expected = "cuda" if torch.cuda.is_available() else "cpu"
    assert resolve_device("auto").type == expected
    assert resolve_device().type == expected
    with pytest.raises(ValueError, match="unknown device"):
        resolve_device("tpu")
    if not torch.cuda.is_available():
        with pytest.raises(ValueError, match="CUDA is not available"):
            resolve_device("cuda")


def test_benchmark_run_rows(one_thread):
    lines: list[str] = []
    rows = run(out=lines.append, seconds=0.02, archs=("tiny",), thread_counts=(1,), batch_size=8)
    assert [(r["arch"], r["kind"], r["threads"]) for r in rows] == [
        ("tiny", "discriminator", 1),
        ("tiny", "explorer", 1),
    ]
    for row in rows:
        assert row["forward_per_s"] > 0 and row["train_per_s"] > 0
        assert row["params"] > 0 and 0 < row["mflop"] < 1 and 0 < row["checkpoint_mb"] < 1
    assert any(line.startswith("| tiny | discriminator | 1 |") for line in lines)


def _separable_dataset(n: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Class 0 touches a contact wall in the top half, class 1 in the bottom half."""
    grids = np.full((n, 1, 60, 60), UNEXPLORED, np.uint8)
    labels = rng.integers(0, 2, n)
    for i, label in enumerate(labels):
        row = rng.integers(5, 25) + 30 * label
        col = rng.integers(5, 45)
        grids[i, 0, row - 3:row, col:col + 10] = FREE
        grids[i, 0, row, col:col + 10] = CONTACT
    return grids, labels


def test_compare_accuracy_learns_a_separable_task(one_thread):
    rng = np.random.default_rng(0)
    train_x, train_y = _separable_dataset(256, rng)
    test_x, test_y = _separable_dataset(64, rng)
    results = compare_accuracy(
        train_x, train_y, test_x, test_y, archs=("tiny",), seconds_per_arch=60.0,
        max_steps=60, device="cpu", out=None,
    )
    (row,) = results
    assert row["arch"] == "tiny" and row["steps"] == 60 and row["samples"] == 60 * 64
    assert row["test_accuracy"] >= 0.9, row


def test_compare_accuracy_rejects_bad_data():
    rng = np.random.default_rng(0)
    x, y = _separable_dataset(8, rng)
    with pytest.raises(ValueError, match="labels"):
        compare_accuracy(x, y[:4], x, y, archs=("tiny",), seconds_per_arch=1.0, out=None)
    with pytest.raises(ValueError, match="num_classes"):
        compare_accuracy(x, y, x, y, archs=("tiny",), seconds_per_arch=1.0, num_classes=1, out=None)
    with pytest.raises(ValueError, match="known"):
        compare_accuracy(x, y, x, y, archs=("big",), seconds_per_arch=1.0, out=None)


def test_window_explorer_sees_the_same_window_wherever_the_finger_is():
    """The window part of the 'window' explorer's input is the same for two grids that match
    around the finger; cells off the grid read as no state at all."""
    net = build_explorer("window").eval()
    grid = np.full((3, 1, 60, 60), UNEXPLORED, np.uint8)
    for b, (row, col) in enumerate([(30, 30), (33, 27), (0, 0)]):
        grid[b, 0, row, col] = CURRENT
        grid[b, 0, min(row + 1, 59), max(col - 2, 0):col + 3] = CONTACT
    captured = {}
    net.trunk.window_layer.register_forward_hook(lambda m, i, o: captured.update(window=i[0]))
    with torch.no_grad():
        net(torch.from_numpy(grid))
    window = captured["window"].reshape(3, 11 * 11, 3)
    assert torch.equal(window[0], window[1])
    assert window[0, 60].tolist() == [1.0, 0.0, 0.0]  # the finger's own cell reads free
    assert window[2, 0].tolist() == [0.0, 0.0, 0.0]  # above-left of (0, 0): off the grid
    assert int(window[2].sum()) == 36  # only the 6 x 6 on-grid cells have a state


def test_sparse_discriminator_ties_weights_within_blocks():
    """Cells that share every block (here (0, 0) and (0, 1): one 2x2, 4x4 and 6x6 block) have
    the same first-layer weights, so the net cannot tell a contact at one from the other."""
    net = build_discriminator("sparse", 10).eval()
    weight = net.trunk.effective_cell_weight()
    assert weight.shape == (2 * 3600, 128)
    assert torch.equal(weight[0], weight[1]) and torch.equal(weight[3600], weight[3601])
    assert not torch.equal(weight[0], weight[2])  # (0, 2) is in another 2x2 block
    a = np.full((1, 1, 60, 60), UNEXPLORED, np.uint8)
    b = a.copy()
    a[0, 0, 0, 0] = CONTACT
    b[0, 0, 0, 1] = CONTACT
    with torch.no_grad():
        assert torch.equal(net(torch.from_numpy(a)), net(torch.from_numpy(b)))


def test_sparse_inference_path_equals_the_training_path_and_follows_new_weights(grids):
    """Without gradients the sparse net sums only revealed cells' rows, from a cached weight;
    it must equal the dense product, also after an optimiser step and a load_state_dict."""
    torch.manual_seed(1)
    net = build_discriminator("sparse", 10).eval()
    x = torch.from_numpy(grids)
    optimizer = torch.optim.SGD(net.parameters(), lr=0.5)
    for _ in range(2):
        with torch.no_grad():
            fast = net(x)
        dense = net(x)
        assert torch.allclose(fast, dense.detach(), atol=1e-5)
        optimizer.zero_grad()
        dense.sum().backward()
        optimizer.step()  # the cached weight is now stale and must not be used
    other = build_discriminator("sparse", 10).eval()
    net.load_state_dict(other.state_dict())
    with torch.no_grad():
        assert torch.allclose(net(x), other(x), atol=1e-6)
