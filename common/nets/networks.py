"""The discriminator and explorer networks, chosen by architecture name.

Every network takes the raw grid batch, (B, 1, 60, 60) uint8 in the encoding of `common.sim.grid`
(float tensors holding the same values 0, 63, 127, 255 are accepted too), and normalises it
inside, so that actors, learners and evaluators never preprocess and can never disagree about
how. Two input encodings are used:

- "scaled" (the paper's nets): one channel, value / 255. This is what the authors fed their CNN.
  It places "unexplored" (0.5) halfway between "free" (0) and "contact" (1), which a linear filter
  cannot tell apart from a blurred contact; the paper's nets are kept faithful anyway.
- "onehot" (our cheaper nets): one channel per cell state, so that free, unexplored, contact and
  the finger are independent features and zero padding reads as "off the grid", which is none of
  them. With so few parameters this is worth more than the extra input channels cost.

The discriminator maps the finger marker (63) to free (0) itself: the paper removes the marker
before the discriminator, and doing it inside means a caller that forgets cannot feed it a value
it never saw in training. Discriminators return logits (B, N); softmax them for probabilities.
Explorers return (action logits (B, 4), value (B,)).

Architectures (`ARCHITECTURES`, declared in `common.registry` with the kinds of network each can be
and the body builder below that makes it, "common.nets.networks:paper_body"; config reads them
there without torch):

- "paper": the paper's Fig. 2 nets, about 130 MFLOP per grid. conv(32, 3, 1) - ReLU - conv(64, 3,
  1) - ReLU - max-pool 2 - dropout 0.25 - flatten (64 * 28 * 28 = 50176) - fc(50176, 128) - ReLU -
  dropout 0.5 - fc(128, N), and for the explorer separate weights with an actor fc(128, 4) and a
  critic fc(128, 1) in place of the last layer.
- "small": about 4.5 MFLOP, meant to co-train on a 2-core CPU. Three 3x3 stride-2 convolutions
  (60 -> 30 -> 15 -> 8) then fc(2048, 128). A 3x3 kernel at stride 2 still covers every input
  cell, so a single 5 mm contact pixel reaches the features; the receptive field at the 8 x 8
  map is 15 cells (7.5 cm) and the fully connected layer sees the whole map, which a polygon up
  to 20 cm across needs, while keeping where each edge fragment lies relative to the others.
- "tiny": about 0.4 MFLOP, for smoke tests; 4x4 patches, one stride-2 conv, fc(1024, 32).
- "ego" (explorer only): what to touch next depends on the grid around the finger, wherever the
  finger is, so the explorer looks through a 21 x 21 window centred on the finger (full
  resolution, off-grid cells read as none of the states) beside a 4x-pooled view of the whole
  grid and the finger's absolute cell. The window makes edge-like behaviour translation
  invariant, which a net that must learn it separately at every position of a 60 x 60 grid
  pays for in samples; on a CPU samples are what is short. About 2 MFLOP.

Two more are built so that an actor can run them for a few microseconds per env step
(`common.nets.incremental` has their actor-side evaluators, which must agree with these modules):

- "window" (explorer only): a CleanRL-sized MLP (two layers of 64, ReLU) over the one-hot
  11 x 11 window around the finger, the free and contact fractions of each 6 x 6 block of the
  grid, and the finger's cell. Its overview part is linear in the per-cell states, so an actor
  keeps it up to date as single cells change instead of recomputing it.
- "sparse" (discriminator only): a linear layer over the one-hot state of every cell (free or
  contact; unexplored contributes nothing), its weights tied within 2x2, 4x4 and 6x6 blocks,
  then ReLU, fc(128, 128), ReLU, dropout 0.5, head. A step changes at most one cell of the
  discriminator's view, so an actor updates the first layer's output by one row difference (as
  NNUE chess evaluators do), and a grid costs its revealed cells rather than its 3,600. It has
  no translation invariance beyond its blocks; the objects are centred, so where a contact lies
  is itself evidence.
- "posemix" (discriminator only, `common.nets.posemix`): one learned contact template per object,
  turned to 72 yaws; each (object, yaw) scores the revealed cells by their log-likelihood, and
  the class logit mixes the yaws. Linear in the cells too, so actors evaluate it the same way.
  It is the one that judges grids from any explorer (issue 17, docs/results.md).
- "posemix-shifts" (discriminator only): posemix whose hypotheses also hold the object's shift,
  3 x 3 offsets within the pose prior's +-5 mm, so that a cell near an outline is not a coin toss.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np
import torch
from torch import nn

from common import registry
from common.nets.posemix import POSEMIX_SHIFTS, PoseMixtureHead, PoseMixtureTrunk
from common.sim.grid import CONTACT, CURRENT, FREE, GRID_SHAPE, GRID_SIZE, NUM_MOVES, UNEXPLORED

# The declared architectures, as the tuples and sets the rest of the program tests names against.
ARCHITECTURES: tuple[str, ...] = registry.ARCHITECTURES.names()
DISCRIMINATOR_ARCHITECTURES: tuple[str, ...] = registry.architectures_of("discriminator")
EXPLORER_ARCHITECTURES: tuple[str, ...] = registry.architectures_of("explorer")
EXPLORER_ONLY: frozenset[str] = frozenset(ARCHITECTURES) - frozenset(DISCRIMINATOR_ARCHITECTURES)
DISCRIMINATOR_ONLY: frozenset[str] = frozenset(ARCHITECTURES) - frozenset(EXPLORER_ARCHITECTURES)
EGO_WINDOW = 21  # cells; odd, so the finger sits in the middle
WINDOW = 11  # the "window" explorer's view around the finger, in cells (odd)
OVERVIEW_BLOCK = 6  # the "window" explorer's overview averages blocks of this many cells a side
OVERVIEW_BLOCKS = GRID_SIZE // OVERVIEW_BLOCK  # 10 x 10 blocks
WINDOW_HIDDEN = 64
SPARSE_HIDDEN = 128
SPARSE_BLOCKS = (2, 4, 6)  # the "sparse" discriminator ties its cell weights within blocks of these sides
KINDS: tuple[str, ...] = ("discriminator", "explorer")


def _check_arch(arch: str) -> None:
    if arch not in registry.ARCHITECTURES:
        raise ValueError(f"unknown network architecture {arch!r}; known: {', '.join(registry.ARCHITECTURES.names())}")


def _check_num_classes(num_classes: int) -> None:
    if isinstance(num_classes, bool) or not isinstance(num_classes, (int, np.integer)) or num_classes < 1:
        raise ValueError(f"num_classes must be a positive integer, got {num_classes!r}")


class GridEncoder(nn.Module):
    """Turns a grid batch, (B, 1, 60, 60) uint8 (or float holding the same values), into the float
    input of the first convolution. The grids are trusted: they were checked where they entered
    (`common.sim.grid.as_grid_batch`), so a forward pass spends nothing on checking them again.

    mode "scaled": 1 channel, value / 255. mode "onehot": channels (free, unexplored, contact),
    plus a marker channel between free and unexplored when the marker is kept. mode "raw": the
    grid itself, for nets that encode cells their own way.
    strip_marker: the marker counts as free (the discriminator's view); "raw" leaves that to the net.
    """

    def __init__(self, mode: str, strip_marker: bool):
        super().__init__()
        if mode not in ("scaled", "onehot", "raw"):
            raise ValueError(f"unknown grid encoding {mode!r}; known: scaled, onehot, raw")
        self.mode = mode
        self.strip_marker = strip_marker
        if mode in ("scaled", "raw"):
            self.out_channels = 1
        else:
            self.out_channels = 3 if strip_marker else 4

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if not isinstance(x, torch.Tensor):
            raise TypeError(f"grids must be a torch.Tensor (use networks.to_tensor), got {type(x).__name__}")
        if self.mode == "raw":
            return x
        marker = x == CURRENT
        if self.mode == "scaled":
            values = x.to(torch.float32)
            if self.strip_marker:
                values = values.masked_fill(marker, float(FREE))
            return values / 255.0
        free, unexplored, contact = x == FREE, x == UNEXPLORED, x == CONTACT
        if self.strip_marker:
            channels = (free | marker, unexplored, contact)
        else:
            channels = (free, marker, unexplored, contact)
        return torch.cat(channels, dim=1).to(torch.float32)


class Body(NamedTuple):
    """What an architecture builds below the heads: the grid encoder, the trunk and the width of
    its features; and a head of its own for a discriminator that turns features into class
    logits otherwise than by one linear layer (posemix), else None."""

    encoder: GridEncoder
    trunk: nn.Module
    width: int
    head: nn.Module | None = None


_KIND_WITH_ARTICLE = {"discriminator": "a discriminator", "explorer": "an explorer"}


def _build_body(arch: str, kind: str, num_classes: int | None) -> Body:
    kinds = registry.ARCHITECTURES.entry(arch).kinds
    if kind not in kinds:
        raise ValueError(f"{arch!r} is {_KIND_WITH_ARTICLE[kinds[0]]} architecture; {kind}s: "
                         f"{', '.join(registry.architectures_of(kind))}")
    return registry.ARCHITECTURES.builder(arch)(kind, num_classes)


def paper_body(kind: str, num_classes: int | None) -> Body:
    encoder = GridEncoder("scaled", strip_marker=kind == "discriminator")
    trunk = nn.Sequential(
        nn.Conv2d(encoder.out_channels, 32, kernel_size=3, stride=1),  # 60 -> 58
        nn.ReLU(),
        nn.Conv2d(32, 64, kernel_size=3, stride=1),  # 58 -> 56
        nn.ReLU(),
        nn.MaxPool2d(2),  # 56 -> 28
        nn.Dropout(0.25),
        nn.Flatten(),
        nn.Linear(64 * 28 * 28, 128),  # 50176 -> 128
        nn.ReLU(),
        nn.Dropout(0.5),
    )
    return Body(encoder, trunk, 128)


def small_body(kind: str, num_classes: int | None) -> Body:
    encoder = GridEncoder("onehot", strip_marker=kind == "discriminator")
    layers: list[nn.Module] = [
        nn.Conv2d(encoder.out_channels, 16, kernel_size=3, stride=2, padding=1),  # 60 -> 30
        nn.ReLU(),
        nn.Conv2d(16, 32, kernel_size=3, stride=2, padding=1),  # 30 -> 15
        nn.ReLU(),
        nn.Conv2d(32, 32, kernel_size=3, stride=2, padding=1),  # 15 -> 8
        nn.ReLU(),
        nn.Flatten(),
        nn.Linear(32 * 8 * 8, 128),
        nn.ReLU(),
    ]
    # Dropout only in the discriminator: in the explorer it would make the PPO ratio between
    # the rollout's (eval) and the update's (train) log-probabilities noisy.
    if kind == "discriminator":
        layers.append(nn.Dropout(0.25))
    return Body(encoder, nn.Sequential(*layers), 128)


def tiny_body(kind: str, num_classes: int | None) -> Body:
    encoder = GridEncoder("onehot", strip_marker=kind == "discriminator")
    trunk = nn.Sequential(
        nn.Conv2d(encoder.out_channels, 8, kernel_size=4, stride=4),  # 60 -> 15, non-overlapping patches
        nn.ReLU(),
        nn.Conv2d(8, 16, kernel_size=3, stride=2, padding=1),  # 15 -> 8
        nn.ReLU(),
        nn.Flatten(),
        nn.Linear(16 * 8 * 8, 32),
        nn.ReLU(),
    )
    return Body(encoder, trunk, 32)


class EgocentricTrunk(nn.Module):
    """One-hot grid (B, 4, 60, 60) with the marker in channel 1 -> features (B, 128)."""

    def __init__(self, in_channels: int, window: int = EGO_WINDOW):
        super().__init__()
        self.window = window
        self.pad = window // 2
        self.local = nn.Sequential(
            nn.Conv2d(in_channels, 16, kernel_size=3, padding=1),  # 21 x 21
            nn.ReLU(),
            nn.Conv2d(16, 32, kernel_size=3, stride=2, padding=1),  # 11 x 11
            nn.ReLU(),
            nn.Conv2d(32, 32, kernel_size=3, stride=2, padding=1),  # 6 x 6
            nn.ReLU(),
            nn.Flatten(),
        )
        self.overview = nn.Sequential(
            nn.AvgPool2d(4),  # 60 -> 15: what has been explored where, coarsely
            nn.Conv2d(in_channels, 16, kernel_size=3, stride=2, padding=1),  # 8 x 8
            nn.ReLU(),
            nn.Flatten(),
        )
        self.fc = nn.Sequential(nn.Linear(32 * 6 * 6 + 16 * 8 * 8 + 2, 128), nn.ReLU())

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        batch = x.shape[0]
        flat = x[:, 1].reshape(batch, -1).argmax(dim=1)  # the finger's cell (marker channel)
        rows, cols = flat // GRID_SIZE, flat % GRID_SIZE
        padded = nn.functional.pad(x, (self.pad, self.pad, self.pad, self.pad))
        offsets = torch.arange(self.window, device=x.device)
        r = (rows[:, None] + offsets)[:, :, None]  # padded coordinates of the window's rows
        c = (cols[:, None] + offsets)[:, None, :]
        b = torch.arange(batch, device=x.device)[:, None, None]
        window = padded.permute(0, 2, 3, 1)[b, r, c].permute(0, 3, 1, 2)  # (B, C, 21, 21)
        position = torch.stack((rows, cols), dim=1).to(x.dtype) / (GRID_SIZE - 1)
        return self.fc(torch.cat((self.local(window), self.overview(x), position), dim=1))


def ego_body(kind: str, num_classes: int | None) -> Body:
    encoder = GridEncoder("onehot", strip_marker=False)
    return Body(encoder, EgocentricTrunk(encoder.out_channels), 128)


def cell_states(flat: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """(free, contact) masks of flattened grids, the marker counting as free."""
    return (flat == FREE) | (flat == CURRENT), flat == CONTACT


class WindowTrunk(nn.Module):
    """Raw grid (B, 1, 60, 60) with the marker -> features (B, 64) of the "window" explorer.

    Input features, in the order `common.nets.incremental` relies on:
    - the window: for each of its WINDOW x WINDOW cells (row-major around the finger), the
      one-hot (free, unexplored, contact); a cell off the grid is all zeros. The finger's own
      cell is free.
    - the overview: free fraction of each 6 x 6 block, then contact fraction of each block
      (blocks row-major); unexplored is what is left, so it needs no input of its own.
    - the finger's (row, col) / 59.
    Each part has its own first-layer weights; their outputs are summed, then ReLU. (ReLU, not
    CleanRL's tanh, because on this CPU numpy's tanh costs as much as the layer before it.)
    """

    def __init__(self, window: int = WINDOW, hidden: int = WINDOW_HIDDEN):
        super().__init__()
        if window % 2 != 1:
            raise ValueError(f"the window must have an odd size, got {window}")
        self.window = window
        half = window // 2
        offsets = torch.arange(-half, half + 1)
        self.register_buffer("row_offsets", offsets.repeat_interleave(window), persistent=False)
        self.register_buffer("col_offsets", offsets.repeat(window), persistent=False)
        self.window_layer = nn.Linear(3 * window * window, hidden)
        self.overview_layer = nn.Linear(2 * OVERVIEW_BLOCKS * OVERVIEW_BLOCKS, hidden)
        self.position_layer = nn.Linear(2, hidden)
        self.hidden_layer = nn.Linear(hidden, hidden)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.from_inputs(self.inputs(x))

    def inputs(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """The parameter-free part: (window one-hot (B, 3 * WINDOW^2), overview (B, 200),
        position (B, 2)), float32. It costs three quarters of a training step, so a PPO update
        computes it once per batch rather than once per minibatch and epoch."""
        batch = x.shape[0]
        flat = x.reshape(batch, GRID_SIZE * GRID_SIZE)
        cell = (flat == CURRENT).to(torch.int32).argmax(dim=1)
        rows, cols = cell // GRID_SIZE, cell % GRID_SIZE
        r = rows[:, None] + self.row_offsets
        c = cols[:, None] + self.col_offsets
        inside = (r >= 0) & (r < GRID_SIZE) & (c >= 0) & (c < GRID_SIZE)
        index = r.clamp(0, GRID_SIZE - 1) * GRID_SIZE + c.clamp(0, GRID_SIZE - 1)
        values = torch.gather(flat, 1, index)
        free, contact = cell_states(values)
        window = torch.stack((free, values == UNEXPLORED, contact), dim=2) & inside[:, :, None]
        free_all, contact_all = cell_states(flat)
        blocks = torch.stack((free_all, contact_all), dim=1).to(torch.float32).reshape(
            batch, 2, OVERVIEW_BLOCKS, OVERVIEW_BLOCK, OVERVIEW_BLOCKS, OVERVIEW_BLOCK)
        overview = blocks.sum(dim=(3, 5)).reshape(batch, -1) / (OVERVIEW_BLOCK * OVERVIEW_BLOCK)
        position = torch.stack((rows, cols), dim=1).to(torch.float32) / (GRID_SIZE - 1)
        return window.reshape(batch, -1).to(torch.float32), overview, position

    def from_inputs(self, inputs: tuple[torch.Tensor, torch.Tensor, torch.Tensor]) -> torch.Tensor:
        window, overview, position = inputs
        h = torch.relu(self.window_layer(window) + self.overview_layer(overview) + self.position_layer(position))
        return torch.relu(self.hidden_layer(h))


def window_body(kind: str, num_classes: int | None) -> Body:
    return Body(GridEncoder("raw", strip_marker=False), WindowTrunk(), WINDOW_HIDDEN)


class SparseCellsTrunk(nn.Module):
    """Raw grid (B, 1, 60, 60) -> features (B, 128) of the "sparse" discriminator.

    The first layer is linear in the (free, contact) state of every cell, the marker counting
    as free. Its weights are tied within blocks: for each block size in SPARSE_BLOCKS there is one
    weight vector per block and state, and a cell's weight is the sum of its blocks' at every
    size. Tying gives what a CNN gets from pooling, tolerance to a contact lying a cell or two
    off, which whole episodes held out showed the untied version lacked: for the same 45 s of
    training on edge-follower grids, held-out accuracy was 0.32 untied, 0.48 with blocks of 2, 4
    and 6, and 0.51 with dropout 0.5 as well (the small CNN: 0.52 in 60 s). It stays linear per
    cell, so `effective_cell_weight` is all that `common.nets.incremental` needs.
    """

    def __init__(self, hidden: int = SPARSE_HIDDEN, blocks: tuple[int, ...] = SPARSE_BLOCKS, dropout: float = 0.5):
        super().__init__()
        if not blocks or any(GRID_SIZE % b for b in blocks):
            raise ValueError(f"block sizes must divide {GRID_SIZE}, got {blocks}")
        self.blocks = tuple(blocks)
        self.block_weights = nn.ParameterList()
        rows, cols = np.divmod(np.arange(GRID_SIZE * GRID_SIZE), GRID_SIZE)
        for index, block in enumerate(self.blocks):
            per_side = GRID_SIZE // block
            # Scaled so that a grid's pre-activations start near unit size: about a hundred
            # revealed cells, each summing one weight per block size.
            weight = torch.randn(2 * per_side * per_side, hidden) / math.sqrt(100 * len(self.blocks))
            self.block_weights.append(nn.Parameter(weight))
            block_of_cell = torch.from_numpy((rows // block) * per_side + cols // block)
            # Row of each (state, cell) input in this block size's weights: free cells, then contact.
            self.register_buffer(f"rows_{index}", torch.cat((block_of_cell, block_of_cell + per_side * per_side)),
                                 persistent=False)
        self.bias = nn.Parameter(torch.zeros(hidden))
        self.hidden_layer = nn.Linear(hidden, hidden)
        self.dropout = nn.Dropout(dropout)
        self._cached_weight: tuple[tuple, torch.Tensor] | None = None

    def effective_cell_weight(self) -> torch.Tensor:
        """(2 * 3600, hidden): the first layer's weight of each input, free cells then contact."""
        return sum(weight[getattr(self, f"rows_{index}")] for index, weight in enumerate(self.block_weights))

    def _inference_weight(self) -> torch.Tensor:
        # Building the effective weight costs more than a small batch's forward pass; without
        # gradients it is reused until a block weight changes (an optimiser step or a
        # load_state_dict bumps the tensor's version) or moves.
        key = tuple((w.data_ptr(), w._version) for w in self.block_weights)
        if self._cached_weight is None or self._cached_weight[0] != key:
            self._cached_weight = (key, self.effective_cell_weight())
        return self._cached_weight[1]

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        batch = x.shape[0]
        free, contact = cell_states(x.reshape(batch, GRID_SIZE * GRID_SIZE))
        states = torch.cat((free, contact), dim=1)
        if torch.is_grad_enabled():
            h = states.to(torch.float32) @ self.effective_cell_weight()
        else:
            # Inference sums only the revealed cells' rows: a grid reveals a few hundred of its
            # 3,600 cells. The same sum as the product above, to float rounding (tested).
            grid_of, inputs = states.nonzero(as_tuple=True)
            offsets = torch.zeros(batch, dtype=torch.long, device=x.device)
            offsets[1:] = torch.bincount(grid_of, minlength=batch).cumsum(0)[:-1]
            h = nn.functional.embedding_bag(inputs, self._inference_weight(), offsets, mode="sum")
        h = torch.relu(h + self.bias)
        return self.dropout(torch.relu(self.hidden_layer(h)))


def sparse_body(kind: str, num_classes: int | None) -> Body:
    return Body(GridEncoder("raw", strip_marker=True), SparseCellsTrunk(), SPARSE_HIDDEN)


def posemix_body(kind: str, num_classes: int | None) -> Body:
    # Its trunk scores (object, yaw) hypotheses; its head mixes each object's over the yaws.
    trunk = PoseMixtureTrunk(num_classes)
    return Body(GridEncoder("raw", strip_marker=True), trunk, trunk.num_classes * trunk.poses,
                PoseMixtureHead(num_classes, trunk.poses))


def posemix_shifts_body(kind: str, num_classes: int | None) -> Body:
    # As posemix, with (object, yaw, shift) hypotheses: 3 x 3 shifts per yaw.
    trunk = PoseMixtureTrunk(num_classes, shifts=POSEMIX_SHIFTS)
    return Body(GridEncoder("raw", strip_marker=True), trunk, trunk.num_classes * trunk.poses,
                PoseMixtureHead(num_classes, trunk.poses))


class Discriminator(nn.Module):
    """Grid -> object logits (B, N). `kind`, `arch` and `num_classes` travel with checkpoints."""

    kind = "discriminator"

    def __init__(self, arch: str, num_classes: int):
        super().__init__()
        _check_arch(arch)
        _check_num_classes(num_classes)
        self.arch = arch
        self.num_classes = int(num_classes)
        body = _build_body(arch, self.kind, self.num_classes)
        self.encoder, self.trunk = body.encoder, body.trunk
        self.head = body.head if body.head is not None else nn.Linear(body.width, self.num_classes)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.head(self.trunk(self.encoder(x)))


def _layer_init(layer: nn.Module, std: float) -> None:
    # CleanRL's PPO init: orthogonal weights with gain `std`, zero bias.
    nn.init.orthogonal_(layer.weight, std)
    if layer.bias is not None:
        nn.init.constant_(layer.bias, 0.0)


class Explorer(nn.Module):
    """Grid (with marker) -> (action logits (B, 4 + predictions), state value (B,)).

    Actions 0-3 are the moves. An all-in-one explorer (the paper's baseline that needs no
    discriminator) has `predictions` more, one per object: action 4 + k says "object k" and ends
    the episode. The trunk is the same either way; only the actor head is wider.
    """

    kind = "explorer"

    def __init__(self, arch: str, predictions: int = 0):
        super().__init__()
        _check_arch(arch)
        if isinstance(predictions, bool) or not isinstance(predictions, (int, np.integer)) or predictions < 0:
            raise ValueError(f"predictions must be a non-negative integer, got {predictions!r}")
        self.arch = arch
        # The explorer does not depend on the object set's size; kept for a uniform interface.
        self.num_classes = None
        self.predictions = int(predictions)
        self.num_actions = NUM_MOVES + self.predictions
        body = _build_body(arch, self.kind, None)
        self.encoder, self.trunk = body.encoder, body.trunk
        self.actor = nn.Linear(body.width, self.num_actions)
        self.critic = nn.Linear(body.width, 1)
        for module in self.trunk.modules():
            if isinstance(module, (nn.Conv2d, nn.Linear)):
                _layer_init(module, math.sqrt(2.0))
        # Small actor gain: near-uniform initial policy. Unit critic gain: values start near 0.
        _layer_init(self.actor, 0.01)
        _layer_init(self.critic, 1.0)

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        return self.from_inputs(self.inputs(x))

    def inputs(self, x: torch.Tensor) -> tuple[torch.Tensor, ...]:
        """What the parameters see: the encoded grid, or the trunk's own parameter-free inputs
        where it has them. Depends on the grid only, so it can be computed once and reused
        while the weights change (`forward(x) == from_inputs(inputs(x))`)."""
        encoded = self.encoder(x)
        return self.trunk.inputs(encoded) if hasattr(self.trunk, "inputs") else (encoded,)

    def from_inputs(self, inputs: tuple[torch.Tensor, ...]) -> tuple[torch.Tensor, torch.Tensor]:
        features = self.trunk.from_inputs(inputs) if hasattr(self.trunk, "from_inputs") else self.trunk(inputs[0])
        return self.actor(features), self.critic(features).squeeze(-1)


def build_discriminator(arch: str, num_classes: int) -> Discriminator:
    """A freshly initialised discriminator; forward(x) -> logits (B, num_classes)."""
    return Discriminator(arch, num_classes)


def build_explorer(arch: str, predictions: int = 0) -> Explorer:
    """A freshly initialised explorer; forward(x) -> (logits (B, 4 + predictions), value (B,))."""
    return Explorer(arch, predictions)


def build_network(kind: str, arch: str, num_classes: int | None = None, predictions: int = 0) -> nn.Module:
    """Either kind by name; num_classes is required for a discriminator and ignored otherwise;
    predictions (an all-in-one explorer's prediction actions) only applies to an explorer."""
    if kind == "discriminator":
        if num_classes is None:
            raise ValueError("a discriminator needs num_classes")
        return build_discriminator(arch, num_classes)
    if kind == "explorer":
        return build_explorer(arch, predictions)
    raise ValueError(f"unknown network kind {kind!r}; known: {', '.join(KINDS)}")


def resolve_device(spec: str = "auto") -> torch.device:
    """'auto': CUDA when present, else CPU. 'cpu', 'cuda' and 'cuda:N' are taken as given,
    but asking for CUDA on a machine without it is an error rather than a silent CPU run."""
    if not isinstance(spec, str):
        raise ValueError(f"device must be a string ('auto', 'cpu', 'cuda', 'cuda:N'), got {spec!r}")
    spec = spec.strip().lower()
    if spec == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if spec == "cpu":
        return torch.device("cpu")
    if spec == "cuda" or spec.startswith("cuda:"):
        if not torch.cuda.is_available():
            raise ValueError(f"device {spec!r} requested but CUDA is not available; use 'auto' or 'cpu'")
        try:
            device = torch.device(spec)
        except RuntimeError as error:
            raise ValueError(f"bad device {spec!r}: {error}") from error
        if device.index is not None and device.index >= torch.cuda.device_count():
            raise ValueError(f"device {spec!r} requested but only {torch.cuda.device_count()} CUDA device(s) exist")
        return device
    raise ValueError(f"unknown device {spec!r}; use 'auto', 'cpu', 'cuda' or 'cuda:N'")


def to_tensor(grids: np.ndarray, device: torch.device | str = "cpu") -> torch.Tensor:
    """A uint8 grid array, (B, 1, 60, 60) or a single (1, 60, 60) / (60, 60) grid, as a
    (B, 1, 60, 60) uint8 tensor on `device`. On the CPU the tensor shares the array's memory
    when the array is contiguous; the bytes, not floats, cross to a GPU (4x less to copy).
    Not checked: grids were checked where they entered (`common.sim.grid.as_grid_batch`)."""
    array = np.asarray(grids).reshape(-1, *GRID_SHAPE)
    # torch.from_numpy needs a contiguous array and warns on a read-only one; only then copy.
    if not array.flags.c_contiguous:
        array = np.ascontiguousarray(array)
    if not array.flags.writeable:
        array = array.copy()
    tensor = torch.from_numpy(array)
    device = torch.device(device)
    if device.type != "cpu":
        tensor = tensor.to(device, non_blocking=True)
    return tensor


def count_flops(module: nn.Module, input_shape: tuple[int, ...] = (1, *GRID_SHAPE)) -> int:
    """FLOPs of one forward on a batch of `input_shape`: 2 per multiply-add of every Conv2d and
    Linear (biases, activations and pooling are not counted), measured with forward hooks."""
    total = 0

    def conv_hook(layer: nn.Conv2d, _inputs, output: torch.Tensor) -> None:
        nonlocal total
        per_output = (layer.in_channels // layer.groups) * math.prod(layer.kernel_size)
        total += 2 * output.numel() * per_output

    def linear_hook(layer: nn.Linear, _inputs, output: torch.Tensor) -> None:
        nonlocal total
        total += 2 * output.numel() * layer.in_features

    handles = []
    for layer in module.modules():
        if isinstance(layer, nn.Conv2d):
            handles.append(layer.register_forward_hook(conv_hook))
        elif isinstance(layer, nn.Linear):
            handles.append(layer.register_forward_hook(linear_hook))
    was_training = module.training
    try:
        parameter = next(module.parameters(), None)
        device = parameter.device if parameter is not None else torch.device("cpu")
        module.eval()
        with torch.no_grad():
            # All free, as float: a valid grid for our nets and an ordinary input for any other.
            module(torch.zeros(input_shape, dtype=torch.float32, device=device))
    finally:
        for handle in handles:
            handle.remove()
        module.train(was_training)
    return int(total)


def count_parameters(module: nn.Module) -> int:
    return int(sum(p.numel() for p in module.parameters()))
