"""The "posemix" discriminator: learned object templates, scored at every yaw, mixed over yaws.

Why this shape. The object lies at an unknown yaw (uniform over the circle) and within a cell of
the nominal centre. A reading of one cell tells what it tells only through the pose: a contact 8
cells east of the centre is evidence for a long object at some yaws and for a wide one at others.
A net that maps the grid to classes directly has to learn that coupling separately at every yaw
and from whatever cells an explorer happens to probe, and the `sparse` and CNN discriminators did
not: they learned the grids their own explorer makes, and on scattered probes (`random`,
`not-go-back`, `info-gain`) were confident and wrong (issue 17). This net builds the coupling in,
the way a group convolution builds in rotation:

- Each object k has a learned template t_k on an object-frame grid of the world grid's spacing
  (60 x 60 cells of 5 mm, centred on the object): the logit of "the finger is in contact here".
- For every yaw r of `POSEMIX_YAWS`, equally spaced, the template is rotated onto the world grid
  (bilinear resampling about the nominal centre; fixed sampling grids, no parameters), giving a
  contact probability p = eps + (1 - 2 eps) sigmoid(t) per cell, with a learned floor eps for
  flips and for what the template cannot know.
- A hypothesis (k, r) scores the grid by the log-likelihood of its revealed cells: log p for a
  contact, log(1 - p) for a free cell, nothing for an unexplored one. That is linear in the
  per-cell states, so the score table (2 x 3600 cells, K x R hypotheses) is the first layer's
  effective weight, and an actor keeps the scores up to date with one row per step, as it does
  for `sparse` (`common.nets.incremental`).
- The class logit is log-mean-exp over yaws of beta times the scores, plus a per-class bias:
  beta (learned, starts at 1) tempers a likelihood whose cells are not quite independent (the
  shift, the finger's tessellation, a sensor's systematic errors), which is what keeps the
  confidence calibrated.

Nothing about the polygons is built into it: its own initialisation is the same centred blob,
with a little noise, for every object (`discriminator.start = "geometry"` starts the templates
from the polygons instead, common.training.geometric_prior), and labelled grids do the rest. It
is translation-blind beyond the one-cell shift the pose prior allows (the templates' blur absorbs
that), which is right for this task and would not be for objects anywhere on the plane.

"posemix-shifts" also hypothesises that shift: each (object, yaw) is scored at `POSEMIX_SHIFTS`
x `POSEMIX_SHIFTS` offsets across the pose prior's +-5 mm, and the head mixes over yaws and
shifts alike. Why: with the shift folded into the templates' blur, every cell near an outline
reads as a coin toss, and the cells' evidence is counted as independent when it is not (they
share one shift). The exact posterior with 3 x 3 shifts and no refinement is right on 0.98 of
edge-follower trials where one shift gets 0.81 (100 trials, seed 1; docs/results.md).

How: the (object, yaw) map is moved by each fraction of a cell by bilinear interpolation of its
probabilities (`shift_blend`). Blending the log-likelihoods instead would let the trunk score
moved grids with the unmoved table at posemix's cost. It was tried, and it multiplies the
neighbouring maps, which is sharper than the map at the true fraction: from the polygons alone it
was right on only 0.79 of the same trials (0.98 with the probabilities blended). So the table is
9 times posemix's (6,480 hypotheses). A training step costs about 0.7-1 s on two cores against
0.1 s, whatever the batch, since the table costs and the grids do not; the preset trains it on
larger batches, less often.
"""

from __future__ import annotations

import math

import numpy as np
import torch
from torch import nn

from common.sim.grid import CONTACT, CURRENT, FREE, GRID_SIZE

POSEMIX_YAWS = 72  # hypothesised yaws, 5 degrees apart: 1.75 cells of arc at a 20-cell radius
TEMPLATE_SIZE = GRID_SIZE  # the object-frame template's side, in cells of the world grid's size
CENTRE_CELL = GRID_SIZE // 2  # the nominal object centre (0.15 m on a 5 mm grid) is cell 30
_INITIAL_FLOOR = 0.02  # eps at the start: more than the 0.5% flips, for the templates' blur
_BLOB_RADIUS = 12.0  # cells: the initial template, a disc about the size of a mid-sized polygon
_BLOB_HEIGHT = 1.5  # logits at its centre (and minus that far outside)
_NOISE_SCALE = 2.5  # cells: the width of the initial noise's blobs (see _initial_templates)
_NOISE_HEIGHT = 1.5  # the initial noise's standard deviation, in logits
_REACH = 24.0  # cells: beyond this the templates start free (a 20 cm polygon, grown by the finger)
_FAR_LOGIT = -4.0  # their logit there
POSEMIX_SHIFTS = 3  # "posemix-shifts": hypothesised shifts per axis (offsets -2/3, 0, 2/3 of a cell)
# The pose prior's shift spans +-5 mm per axis (world.translate_range 0.01 m): 2 cells of 5 mm.
# The hypothesised shifts sit at the centres of equal bins of that span.
SHIFT_SPAN_CELLS = 2.0


def _cell_states(flat: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    # The marker counts as free, as in every discriminator (networks.cell_states).
    return (flat == FREE) | (flat == CURRENT), flat == CONTACT


def _initial_templates(num_classes: int, size: int) -> torch.Tensor:
    """(K, 1, S, S) starting logits: a centred blob, plus smooth noise that differs by object.

    The noise must be smooth and not small. A template that looks the same at every yaw (a
    disc) gives every yaw the same share of each grid's gradient, so its update is the average
    over turns, a disc again: it can learn its radius and nothing else. Blobs of noise a few
    cells wide make some yaws fit a grid better than others from the first step, and from there
    each yaw's share follows the evidence, as in EM. The logits stay within a few units, where
    the sigmoid still passes gradient."""
    cells = torch.arange(size, dtype=torch.float32) - size // 2
    radius = torch.sqrt(cells[:, None] ** 2 + cells[None, :] ** 2)
    blob = _BLOB_HEIGHT * torch.tanh((_BLOB_RADIUS - radius) / 3.0)
    blob = torch.where(radius > _REACH, torch.full_like(blob, _FAR_LOGIT), blob)
    # Offsets as a range, not a mask of `cells`: checkpoints build the network on the meta
    # device, where boolean indexing has no shape to give.
    reach = int(3 * _NOISE_SCALE)
    offsets = torch.arange(-reach, reach + 1, dtype=torch.float32)
    kernel = torch.exp(-0.5 * (offsets / _NOISE_SCALE) ** 2)
    kernel = (kernel[:, None] * kernel[None, :])[None, None] / kernel.sum() ** 2
    noise = nn.functional.conv2d(torch.randn(num_classes, 1, size, size), kernel, padding="same")
    noise *= _NOISE_HEIGHT / noise.std()
    # No noise beyond the reach of any polygon the world holds: there the cells are free for
    # every object, and noise would only have to be unlearned, one rarely probed cell at a time.
    noise *= (radius <= _REACH).to(noise.dtype)
    return blob.expand(num_classes, 1, size, size) + noise


def _rotation_sampling_grids(yaws: int, size: int) -> torch.Tensor:
    """(yaws, 60, 60, 2) `grid_sample` coordinates: for yaw r and world cell (i, j), where in the
    object-frame template (normalised, align_corners=True) that cell lies. World cell offsets
    from the centre are rotated by -yaw into the object frame."""
    cells = torch.arange(GRID_SIZE, dtype=torch.float64) - CENTRE_CELL
    di, dj = torch.meshgrid(cells, cells, indexing="ij")
    angles = torch.arange(yaws, dtype=torch.float64) * (2 * math.pi / yaws)
    cos, sin = torch.cos(angles)[:, None, None], torch.sin(angles)[:, None, None]
    oi = cos * di + sin * dj  # rotation by -yaw
    oj = -sin * di + cos * dj
    half = (size - 1) / 2.0
    template_centre = size // 2
    # grid_sample's last axis is (x = column, y = row), each in [-1, 1] over the template.
    x = (oj + template_centre - half) / half
    y = (oi + template_centre - half) / half
    return torch.stack((x, y), dim=-1).to(torch.float32)


def shift_offsets(shifts: int) -> np.ndarray:
    """(shifts,) cell offsets of the hypothesised shifts along one axis: the centres of equal bins
    of the pose prior's span (one shift: none)."""
    return -SHIFT_SPAN_CELLS / 2 + (np.arange(shifts) + 0.5) * (SHIFT_SPAN_CELLS / shifts)


def shift_blend(shifts: int) -> tuple[np.ndarray, np.ndarray]:
    """The whole-cell shifts that the hypothesised ones are blended from, and the blend.

    Returns (J,) whole-cell offsets per axis, and (shifts^2, J^2) bilinear weights: row s (a
    hypothesised shift (i, j), row-major) gives the weight of each whole-cell shift (row-major)."""
    offsets = shift_offsets(shifts)
    whole = np.arange(np.floor(offsets.min() + 1e-9), np.ceil(offsets.max() - 1e-9) + 1).astype(int)
    weights = np.zeros((shifts, len(whole)))
    for index, offset in enumerate(offsets):
        below = int(np.floor(offset + 1e-9))
        fraction = offset - below
        weights[index, below - whole[0]] += 1 - fraction
        if fraction > 1e-9:
            weights[index, below + 1 - whole[0]] += fraction
    return whole, np.kron(weights, weights)


class PoseMixtureTrunk(nn.Module):
    """Raw grid (B, 1, 60, 60) -> hypothesis scores (B, K * P), object-major, for P = yaws x
    shifts^2 poses (yaw-major, then the shift row-major). See the module doc."""

    def __init__(self, num_classes: int, yaws: int = POSEMIX_YAWS, size: int = TEMPLATE_SIZE, shifts: int = 1):
        super().__init__()
        self.num_classes = int(num_classes)
        self.yaws = int(yaws)
        self.shifts = int(shifts)
        self.poses = self.yaws * self.shifts * self.shifts
        self.templates = nn.Parameter(_initial_templates(self.num_classes, size))
        self.floor_logit = nn.Parameter(torch.tensor(math.log(_INITIAL_FLOOR / (1 - _INITIAL_FLOOR))))
        self.register_buffer("sampling", _rotation_sampling_grids(self.yaws, size), persistent=False)
        # Per hypothesised shift, its bilinear blend as (whole-cell di, whole-cell dj, weight)
        # terms: what moves a probability map by that fraction of a cell.
        whole, blend = shift_blend(self.shifts)
        self.shift_terms = [[(int(whole[d // len(whole)]), int(whole[d % len(whole)]), float(w))
                             for d, w in enumerate(row) if w > 0] for row in blend]
        self.margin = int(np.abs(whole).max())
        self._cached_weight: tuple[tuple, torch.Tensor] | None = None

    @torch.no_grad()
    def start_from(self, probability: torch.Tensor, floor: float, clip: float = 0.003) -> None:
        """Set the templates to contact probabilities (K, S, S) in the object frame, kept within
        [clip, 1 - clip] so that the logits stay where the sigmoid passes gradient, and the floor
        eps to `floor` (common.training.geometric_prior makes both from the known polygons)."""
        if probability.shape != (self.num_classes, *self.templates.shape[-2:]):
            raise ValueError(f"templates are {tuple(self.templates.shape[-2:])} per object for "
                             f"{self.num_classes} objects, got {tuple(probability.shape)}")
        if not 0.0 < floor < 0.5:
            raise ValueError(f"the floor must lie in (0, 0.5), got {floor}")
        p = probability.to(self.templates).clamp(clip, 1 - clip)
        self.templates.copy_(torch.log(p / (1 - p))[:, None])
        # floor = sigmoid(floor_logit) / 2 (contact_probability).
        self.floor_logit.fill_(math.log(2 * floor / (1 - 2 * floor)))

    def contact_probability(self) -> torch.Tensor:
        """(R, K, 60, 60): each hypothesis's probability of contact at each world cell."""
        # Every yaw samples every object's template: input (R, K, S, S) against R sampling grids.
        templates = self.templates.reshape(1, self.num_classes, *self.templates.shape[-2:])
        rotated = nn.functional.grid_sample(templates.expand(self.yaws, -1, -1, -1), self.sampling,
                                            mode="bilinear", padding_mode="border", align_corners=True)
        floor = torch.sigmoid(self.floor_logit) * 0.5  # eps < 0.5, so a reading always means something
        return floor + (1 - 2 * floor) * torch.sigmoid(rotated)

    def shifted_contact_probability(self) -> torch.Tensor:
        """(60, 60, K, P): each hypothesis's probability of contact at each world cell, cells first.
        A fractional shift moves the (object, yaw) map by bilinear interpolation of its
        probabilities, reading the floor beyond the grid's edge."""
        p = self.contact_probability().permute(2, 3, 1, 0)  # (60, 60, K, R)
        if self.shifts == 1:
            return p
        m = self.margin
        floor = torch.sigmoid(self.floor_logit) * 0.5
        padded = nn.functional.pad(p.permute(2, 3, 0, 1), (m, m, m, m)).permute(2, 3, 0, 1)  # zeros...
        edge = torch.ones(GRID_SIZE + 2 * m, GRID_SIZE + 2 * m, 1, 1, dtype=p.dtype, device=p.device)
        edge[m:m + GRID_SIZE, m:m + GRID_SIZE] = 0
        padded = padded + edge * floor  # ...and the floor where they lie off the grid
        moved = []
        for terms in self.shift_terms:
            # Moved by (di, dj): cell (i, j) reads the map at (i - di, j - dj).
            moved.append(sum(w * padded[m - di:m - di + GRID_SIZE, m - dj:m - dj + GRID_SIZE]
                             for di, dj, w in terms))
        return torch.stack(moved, dim=-1).reshape(GRID_SIZE, GRID_SIZE, self.num_classes, self.poses)

    def effective_cell_weight(self) -> torch.Tensor:
        """(2 * 3600, K * P): each (state, cell) input's log-likelihood under each hypothesis, free
        cells then contact cells; hypotheses object-major (column k * P + p). What the trunk sums,
        and `common.nets.incremental` with it, one row per revealed cell."""
        p = self.shifted_contact_probability().reshape(GRID_SIZE * GRID_SIZE, self.num_classes * self.poses)
        return torch.cat((torch.log1p(-p), torch.log(p)), dim=0)

    def _inference_weight(self) -> torch.Tensor:
        # As SparseCellsTrunk: rebuilt only when a parameter changes or moves.
        key = tuple((w.data_ptr(), w._version) for w in (self.templates, self.floor_logit))
        if self._cached_weight is None or self._cached_weight[0] != key:
            self._cached_weight = (key, self.effective_cell_weight())
        return self._cached_weight[1]

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        batch = x.shape[0]
        free, contact = _cell_states(x.reshape(batch, GRID_SIZE * GRID_SIZE))
        # Only revealed cells contribute, so the sum runs over their rows: a grid reveals a few
        # hundred of its 3,600 cells, and a dense product would cost ten times as much.
        grid_of, inputs = torch.cat((free, contact), dim=1).nonzero(as_tuple=True)
        offsets = torch.zeros(batch, dtype=torch.long, device=x.device)
        offsets[1:] = torch.bincount(grid_of, minlength=batch).cumsum(0)[:-1]
        weight = self.effective_cell_weight() if torch.is_grad_enabled() else self._inference_weight()
        return nn.functional.embedding_bag(inputs, weight, offsets, mode="sum")


class PoseMixtureHead(nn.Module):
    """Hypothesis scores (B, K * P) -> class logits (B, K): log-mean-exp over the P poses of beta x
    score, plus a bias per class."""

    def __init__(self, num_classes: int, poses: int = POSEMIX_YAWS):
        super().__init__()
        self.num_classes = int(num_classes)
        self.poses = int(poses)
        self.log_beta = nn.Parameter(torch.zeros(()))  # beta = exp(log_beta), 1 at the start
        self.bias = nn.Parameter(torch.zeros(self.num_classes))

    def forward(self, scores: torch.Tensor) -> torch.Tensor:
        tempered = torch.exp(self.log_beta) * scores.reshape(-1, self.num_classes, self.poses)
        return torch.logsumexp(tempered, dim=2) - math.log(self.poses) + self.bias


def posemix_logits_of_sums(sums: np.ndarray, beta: float, bias: np.ndarray, num_classes: int) -> np.ndarray:
    """numpy twin of PoseMixtureHead for actors: (n, K * R) running scores -> (n, K) logits."""
    tempered = (beta * sums).reshape(len(sums), num_classes, -1)
    top = tempered.max(axis=2, keepdims=True)
    mixed = np.log(np.exp(tempered - top).mean(axis=2)) + top[:, :, 0]
    return (mixed + bias).astype(np.float32)
