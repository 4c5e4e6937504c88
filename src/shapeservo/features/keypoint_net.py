"""The self-supervised keypoint network of 001 IV-A (eqs. 1-13), in torch.

Encoder: PointNet++ set abstraction whose local features are pooled by WFA, weighted feature
aggregation (eqs. 2-4), then feature propagation back to the N input points, which gives K logits
per point; a softmax over the points gives the weights W (K, N) and the keypoints kappa = W X (1).
Decoder: a skeleton of all K(K-1)/2 keypoint pairs with learned edge weights drawn as a heatmap on
a 16^3 grid (eqs. 5-9), sampled at the encoder's points and refined coarse to fine with the
encoder's features into a reconstruction of the cloud (10). Losses: Chamfer similarity of the
reconstruction to the input, Chamfer distance of the keypoints to the cloud's farthest points, and
the geodesic consistency of the keypoints over a sequence (11-13).

Every coordinate is normalised: the caller centres and scales each cloud so the object fits in
about [-1, 1]^3, where the heatmap grid lies. Sampling and grouping indices come from
:mod:`shapeservo.features.point_hierarchy` (``prepare`` for one cloud, ``level_tensors`` for a batch).

Where the paper leaves a choice open, or where this module departs from it:

- WFA weights (3) are normalised by a softmax over a centre's k neighbours, per channel: the paper
  gives no normalisation, and a plain weighted sum (4) grows with k and with the weights' scale.
  The weight MLP narrows to C / 4 hidden channels (the paper gives no widths; see WFA_BOTTLENECK).
- (8) prints exp(+d^2 / nu^2), which grows without bound away from the skeleton; the heat must fall
  with distance, so exp(-d^2 / nu^2) is used.
- OUR DEPARTURE, the output of the decoder: each reconstructed point is a convex combination of the
  keypoints plus a bounded offset, x_r = softmax(a_r) . kappa + offset_scale * tanh(b_r), with the
  K logits a_r and the offset b_r from the decoder's last MLP. A decoder that outputs coordinates
  next to the encoder's known point positions could copy them and leave the keypoints untrained;
  this way the reconstruction, and so the similarity loss, can only come through the keypoints.
- The geodesic matrix I(t) (N, N) of (11) is approximated through M anchor points (each point takes
  its anchor's distances), so W I W^T is computed as (W A) D_a (W A)^T without an N x N matrix.

Once trained, ``KeypointNet.encode`` runs the encoder alone: the keypoints do not need the decoder.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor, nn

from shapeservo.errors import BadInput
from shapeservo.features.point_hierarchy import Level, hierarchy
from shapeservo.types import check_number

AGGREGATIONS = ("wfa", "max")
# Squared edge length (normalised units) below which two keypoints count as one point in (7): the
# projection then stays at kappa_i instead of dividing by nearly zero.
EDGE_EPS = 1e-8
# Added to the distances of inverse-distance interpolation, so a target point that is a source
# point takes that point's features instead of dividing by zero.
INTERPOLATION_EPS = 1e-8
# The WFA weight MLP of (3) maps 3 + C to C through C / WFA_BOTTLENECK hidden channels: the paper
# gives no width, and the C x C products over every neighbour of every centre are most of the
# encoder's time; a C-wide hidden layer would cost twice the point MLP's, this a half.
WFA_BOTTLENECK = 4
# PointNet++ feature propagation interpolates from this many nearest coarser points.
INTERPOLATION_NEIGHBOURS = 3


@dataclass(frozen=True)
class KeypointNetConfig:
    """num_keypoints K; counts, radii, neighbours: the set-abstraction levels (centres, ball radius
    in normalised units, k neighbours per centre); channels: output width of each level;
    aggregation: "wfa" (001's, eqs. 2-4) or "max" (PointNet++ max pooling, the ablation); grid:
    heatmap points per side over [-1, 1]^3 (16: 4096 points, (9)); heat_nu: nu of (8), normalised
    units; offset_scale: the largest offset of a reconstructed point from its convex combination of
    keypoints, normalised units (see the module docstring)."""

    num_keypoints: int = 16
    counts: tuple[int, ...] = (256, 64, 16)
    radii: tuple[float, ...] = (0.15, 0.3, 0.6)
    neighbours: int = 16
    channels: tuple[int, ...] = (64, 128, 256)
    aggregation: str = "wfa"
    grid: int = 16
    heat_nu: float = 0.2
    offset_scale: float = 0.1

    def __post_init__(self) -> None:
        # two keypoints at least: the skeleton of (8) needs one edge
        check_number("KeypointNetConfig.num_keypoints", self.num_keypoints, integer=True, at_least=2)
        for name in ("counts", "radii", "channels"):
            value = getattr(self, name)
            if isinstance(value, str | bytes) or not isinstance(value, Sequence) or not value:
                raise BadInput(f"KeypointNetConfig.{name} must be a non-empty sequence, got {value!r}")
            object.__setattr__(self, name, tuple(value))
        if not len(self.counts) == len(self.radii) == len(self.channels):
            raise BadInput(f"KeypointNetConfig: counts {self.counts}, radii {self.radii} and channels "
                           f"{self.channels} must have one entry per level each")
        for i, (count, radius, width) in enumerate(zip(self.counts, self.radii, self.channels)):
            check_number(f"KeypointNetConfig.counts[{i}]", count, integer=True, at_least=1)
            check_number(f"KeypointNetConfig.radii[{i}]", radius, above=0)
            check_number(f"KeypointNetConfig.channels[{i}]", width, integer=True, at_least=1)
        if any(a <= b for a, b in zip(self.counts, self.counts[1:])):
            raise BadInput(f"KeypointNetConfig.counts must strictly decrease, got {self.counts}")
        check_number("KeypointNetConfig.neighbours", self.neighbours, integer=True, at_least=1)
        if self.aggregation not in AGGREGATIONS:
            raise BadInput(f"KeypointNetConfig.aggregation must be one of {AGGREGATIONS}, got {self.aggregation!r}")
        check_number("KeypointNetConfig.grid", self.grid, integer=True, at_least=2)
        check_number("KeypointNetConfig.heat_nu", self.heat_nu, above=0)
        check_number("KeypointNetConfig.offset_scale", self.offset_scale, at_least=0)


@dataclass
class KeypointOutput:
    """weights W (B, K, N), rows summing to 1 over the points; keypoints kappa (B, K, 3) = W X (1);
    reconstruction X_r (B, R, 3) at R = counts[0] points (10)."""

    weights: Tensor
    keypoints: Tensor
    reconstruction: Tensor


def _gather(values: Tensor, index: Tensor) -> Tensor:
    """values (B, P, C) at index (B, *S) -> (B, *S, C)."""
    batch, count, width = values.shape
    # rows of the flattened batch: on CPU index_select is 8-15x the speed of torch.gather here
    rows = (index.reshape(batch, -1) + count * torch.arange(batch, device=index.device)[:, None]).reshape(-1)
    return values.reshape(batch * count, width).index_select(0, rows).reshape(*index.shape, width)


class _PointMLP(nn.Module):
    """Shared MLP over the last axis of (..., C_in) -> (..., C_out): Linear, BatchNorm, ReLU per layer;
    ``plain_last`` leaves the last layer a bare Linear (logits)."""

    def __init__(self, widths: Sequence[int], plain_last: bool = False) -> None:
        super().__init__()
        layers: list[nn.Module] = []
        for i, (a, b) in enumerate(zip(widths, widths[1:])):
            if plain_last and i == len(widths) - 2:
                layers.append(nn.Linear(a, b))
            else:  # the BatchNorm's shift makes a bias redundant; its backward needs no output, so ReLU in place
                layers += [nn.Linear(a, b, bias=False), nn.BatchNorm1d(b), nn.ReLU(inplace=True)]
        self.layers = nn.Sequential(*layers)

    def forward(self, x: Tensor) -> Tensor:
        return self.layers(x.reshape(-1, x.shape[-1])).reshape(*x.shape[:-1], -1)


class _SetAbstraction(nn.Module):
    """One set-abstraction level with WFA (eqs. 2-4) or max pooling."""

    def __init__(self, in_features: int, width: int, aggregation: str) -> None:
        super().__init__()
        self.point_mlp = _PointMLP((3 + in_features, width, width))
        hidden = max(1, width // WFA_BOTTLENECK)
        self.weight_mlp = _PointMLP((3 + width, hidden, width), plain_last=True) if aggregation == "wfa" else None

    def forward(self, xyz: Tensor, features: Tensor, centres: Tensor, neighbours: Tensor) -> tuple[Tensor, Tensor]:
        """xyz (B, P, 3), features (B, P, F), centres (B, M), neighbours (B, M, k) -> the centres'
        positions (B, M, 3) and features (B, M, C)."""
        centre_xyz = _gather(xyz, centres)
        offsets = _gather(xyz, neighbours) - centre_xyz[:, :, None]  # Y_ij - Y_i
        local = self.point_mlp(torch.cat([offsets, _gather(features, neighbours)], dim=-1))  # (2) in 001
        if self.weight_mlp is None:
            return centre_xyz, local.amax(dim=2)
        logits = self.weight_mlp(torch.cat([offsets, local - local.mean(dim=2, keepdim=True)], dim=-1))  # (3) in 001
        # softmax over the k neighbours, per channel: the paper does not normalise w, and a plain sum
        # grows with k; this keeps F_i a convex combination, between mean and max pooling
        return centre_xyz, (torch.softmax(logits, dim=2) * local).sum(dim=2)  # (4) in 001


def _interpolation(source: Tensor, target: Tensor) -> tuple[Tensor, Tensor]:
    """PointNet++ feature propagation weights from source (B, S, 3) to target (B, T, 3): indices
    (B, T, n) of the n <= 3 nearest source points and their inverse-distance weights (B, T, n)."""
    # the positions are data, not learned, so the weights carry no gradient (and keep none in memory)
    with torch.no_grad():
        n = min(INTERPOLATION_NEIGHBOURS, source.shape[1])
        # the n smallest of |t|^2 + |s|^2 - 2 t.s from one product; the root only of those kept
        squared = torch.baddbmm((source * source).sum(dim=-1)[:, None], target, source.transpose(1, 2), alpha=-2.0)
        squared, index = squared.add_((target * target).sum(dim=-1, keepdim=True)).topk(n, dim=-1, largest=False)
        weight = 1.0 / (squared.clamp_min_(0.0).sqrt_() + INTERPOLATION_EPS)
        return index, weight / weight.sum(dim=-1, keepdim=True)


def _interpolate(features: Tensor, interpolation: tuple[Tensor, Tensor]) -> Tensor:
    """features (B, S, C) at the source points -> (B, T, C) at the target points."""
    index, weight = interpolation
    return (_gather(features, index) * weight[..., None]).sum(dim=2)


def skeleton_heat(points: Tensor, keypoints: Tensor, edge_weights: Tensor, edges: Tensor, nu: float) -> Tensor:
    """D (B, P) of (8) at points (B, P, 3): the largest s_e exp(-d_e^2 / nu^2) over the skeleton's
    edges (2, E) between keypoints (B, K, 3), with weights s (E,) in (0, 1] and d_e the distance to
    the segment (5-7). (8) prints exp(+d^2 / nu^2), a sign typo: the heat must fall with distance."""
    # The max over edges passes its gradient to the winning edge alone, so the winner of each point
    # is found without autograd (P x E values, in place) and only its heat is computed with it.
    with torch.no_grad():
        start = keypoints[:, edges[0]]  # kappa_i (B, E, 3)
        edge = keypoints[:, edges[1]] - start  # kappa_j - kappa_i
        length2 = (edge * edge).sum(dim=-1)[:, None]  # (B, 1, E)
        # (g - kappa_i).(kappa_j - kappa_i) and |g - kappa|^2 by matrix products, no (B, P, E, 3) array
        along = torch.baddbmm(-(start * edge).sum(dim=-1)[:, None], points, edge.transpose(1, 2))  # (B, P, E)
        to_start2 = torch.baddbmm((start * start).sum(dim=-1)[:, None], points, start.transpose(1, 2),
                                  alpha=-2.0).add_((points * points).sum(dim=-1, keepdim=True))  # |g - kappa_i|^2
        alpha = (along * (1.0 / length2.clamp_min(EDGE_EPS))).clamp_(0.0, 1.0)  # (7), clamped as (6)
        # |g - kappa_i - alpha e|^2 = |g - kappa_i|^2 - alpha (2 (g - kappa_i).e - alpha |e|^2)  (5)
        along.mul_(2.0).sub_(alpha * length2).mul_(alpha)
        score = to_start2.sub_(along).mul_(-1.0 / nu**2).add_(torch.log(edge_weights))
        best = score.argmax(dim=-1)  # (B, P): the edge of the largest s_e exp(-d_e^2 / nu^2)
    start = _gather(keypoints, edges[0][best])  # (B, P, 3)
    edge = _gather(keypoints, edges[1][best]) - start
    offset = points - start
    alpha = ((offset * edge).sum(dim=-1) / (edge * edge).sum(dim=-1).clamp_min(EDGE_EPS)).clamp(0.0, 1.0)  # (6-7)
    distance2 = ((offset - alpha[..., None] * edge) ** 2).sum(dim=-1)  # (5)
    return edge_weights[best] * torch.exp(-distance2 / nu**2)  # (8) in 001


def sample_volume(volume: Tensor, points: Tensor) -> Tensor:
    """volume (B, 1, G, G, G) indexed [z, y, x] over [-1, 1]^3 (grid point i at -1 + 2 i / (G - 1)),
    trilinearly interpolated at points (B, P, 3) -> (B, P); points outside take the border's value."""
    grid = points[:, :, None, None, :]  # grid_sample reads (x, y, z) against the volume's (W, H, D)
    sampled = F.grid_sample(volume, grid, mode="bilinear", padding_mode="border", align_corners=True)
    return sampled.reshape(points.shape[:2])


class _SkeletonHeatmap(nn.Module):
    """The grid heatmap Gamma (9) of the skeleton of all keypoint pairs with learned weights."""

    def __init__(self, num_keypoints: int, grid: int, nu: float) -> None:
        super().__init__()
        self.nu = nu
        self.grid = grid
        self.register_buffer("edges", torch.triu_indices(num_keypoints, num_keypoints, offset=1), persistent=False)
        # s_ij = sigmoid(parameter), starting at 1/2 on every edge
        self.edge_logits = nn.Parameter(torch.zeros(self.edges.shape[1]))
        axis = torch.linspace(-1.0, 1.0, grid)
        z, y, x = torch.meshgrid(axis, axis, axis, indexing="ij")  # x fastest: the volume's [z, y, x] order
        self.register_buffer("grid_points", torch.stack([x, y, z], dim=-1).reshape(-1, 3), persistent=False)

    def forward(self, keypoints: Tensor) -> Tensor:
        """keypoints (B, K, 3) -> Gamma (B, 1, G, G, G), indexed [z, y, x] as ``sample_volume`` reads it."""
        batch = keypoints.shape[0]
        points = self.grid_points.expand(batch, -1, -1)
        heat = skeleton_heat(points, keypoints, torch.sigmoid(self.edge_logits), self.edges, self.nu)
        return heat.reshape(batch, 1, self.grid, self.grid, self.grid)


class KeypointNet(nn.Module):
    """Encoder, skeleton heatmap and hierarchical decoder of 001 IV-A (see the module docstring)."""

    def __init__(self, cfg: KeypointNetConfig | None = None) -> None:
        super().__init__()
        self.cfg = cfg = cfg or KeypointNetConfig()
        widths, k = cfg.channels, cfg.num_keypoints
        # level 0 groups the absolute xyz of the points as their features (PointNet++'s use_xyz)
        self.encoder = nn.ModuleList(_SetAbstraction(f, c, cfg.aggregation) for f, c in zip((3, *widths), widths))
        self.propagate = nn.ModuleList(_PointMLP((widths[i + 1] + widths[i], widths[i], widths[i]))
                                       for i in range(len(widths) - 1))
        self.point_head = _PointMLP((widths[0] + 3, widths[0], k), plain_last=True)
        self.heatmap = _SkeletonHeatmap(k, cfg.grid, cfg.heat_nu)
        # decoder level i reads [Gamma (1), psi_en (C_i), the coarser decoder's features (C_{i+1})] (10)
        inputs = [1 + c + (widths[i + 1] if i + 1 < len(widths) else 0) for i, c in enumerate(widths)]
        self.decoder = nn.ModuleList(
            _PointMLP((inputs[0], widths[0], k + 3), plain_last=True) if i == 0 else _PointMLP((inputs[i], c, c))
            for i, c in enumerate(widths))

    def forward(self, points: Tensor, levels: Sequence[tuple[Tensor, Tensor]]) -> KeypointOutput:
        """points (B, N, 3) normalised; levels: per set-abstraction level, centres (B, M_l) and
        neighbours (B, M_l, k) as ``level_tensors`` stacks them."""
        weights, keypoints, positions, features, coarse_to_fine = self._encode(self._checked(points, levels), levels)
        volume = self.heatmap(keypoints)  # (9) in 001
        decoded = None
        for i in reversed(range(len(positions))):
            parts = [sample_volume(volume, positions[i])[..., None], features[i]]
            if decoded is not None:  # Proj: the coarser decoder's features at this level's points
                parts.append(_interpolate(decoded, coarse_to_fine[i]))
            decoded = self.decoder[i](torch.cat(parts, dim=-1))  # (10) in 001
        k = self.cfg.num_keypoints
        mix, offset = decoded[..., :k], decoded[..., k:]
        reconstruction = torch.softmax(mix, dim=-1) @ keypoints + self.cfg.offset_scale * torch.tanh(offset)
        return KeypointOutput(weights=weights, keypoints=keypoints, reconstruction=reconstruction)

    def encode(self, points: Tensor, levels: Sequence[tuple[Tensor, Tensor]]) -> tuple[Tensor, Tensor]:
        """The encoder alone, all that detecting keypoints needs once trained: weights W (B, K, N)
        and keypoints (B, K, 3), as ``forward`` gives them, for points and levels as it takes them."""
        weights, keypoints, *_ = self._encode(self._checked(points, levels), levels)
        return weights, keypoints

    def _encode(
        self, points: Tensor, levels: Sequence[tuple[Tensor, Tensor]]
    ) -> tuple[Tensor, Tensor, list[Tensor], list[Tensor], list[tuple[Tensor, Tensor]]]:
        """W, kappa, and for the decoder each level's positions, features and interpolation from
        the next coarser level."""
        positions, features = [], []
        xyz, feats = points, points
        for level, (centres, neighbours) in zip(self.encoder, levels):
            xyz, feats = level(xyz, feats, centres, neighbours)
            positions.append(xyz)
            features.append(feats)
        # level i+1 onto level i, computed once for the encoder's propagation and the decoder
        coarse_to_fine = [_interpolation(positions[i + 1], positions[i]) for i in range(len(positions) - 1)]
        propagated = features[-1]
        for i in reversed(range(len(coarse_to_fine))):
            propagated = self.propagate[i](torch.cat([_interpolate(propagated, coarse_to_fine[i]), features[i]], -1))
        to_points = _interpolate(propagated, _interpolation(positions[0], points))
        logits = self.point_head(torch.cat([to_points, points], dim=-1))  # phi_en (B, N, K)
        weights = torch.softmax(logits.transpose(1, 2), dim=-1)  # (1) in 001: W over the N points
        keypoints = weights @ points  # (1) in 001: kappa = W X
        return weights, keypoints, positions, features, coarse_to_fine

    def _checked(self, points: Tensor, levels: Sequence[tuple[Tensor, Tensor]]) -> Tensor:
        """points as the parameters' dtype; BadInput unless they and the level indices fit the config."""
        cfg = self.cfg
        if not isinstance(points, Tensor) or not points.is_floating_point() or points.ndim != 3 \
                or points.shape[2] != 3:
            raise BadInput(f"KeypointNet: points must be a float tensor (B, N, 3), got {_described(points)}")
        batch, n = points.shape[:2]
        if batch < 1 or n < cfg.counts[0]:
            raise BadInput(f"KeypointNet: a batch of {batch} clouds of {n} points, need at least one cloud of "
                           f"counts[0] = {cfg.counts[0]} points")
        if not bool(torch.isfinite(points).all()):
            raise BadInput("KeypointNet: points contain non-finite values")
        if len(levels) != len(cfg.counts):
            raise BadInput(f"KeypointNet: {len(levels)} levels of indices, the config has {len(cfg.counts)}")
        previous = n
        for i, (level, count) in enumerate(zip(levels, cfg.counts)):
            want = ((batch, count), (batch, count, cfg.neighbours))
            if len(level) != 2 or any(not isinstance(t, Tensor) or t.dtype != torch.int64 or tuple(t.shape) != s
                                      for t, s in zip(level, want)):
                got = ", ".join(_described(t) for t in level)
                raise BadInput(f"KeypointNet: level {i} indices must be int64 tensors of shapes {want}, got {got}")
            if any(t.numel() and not (0 <= int(t.min()) and int(t.max()) < previous) for t in level):
                raise BadInput(f"KeypointNet: level {i} indices must lie in [0, {previous})")
            previous = count
        return points.to(self.heatmap.edge_logits.dtype)


def level_tensors(levels_per_cloud: Sequence[Sequence[Level]]) -> list[tuple[Tensor, Tensor]]:
    """The hierarchies of B clouds stacked per level: [(centres (B, M_l), neighbours (B, M_l, k))]."""
    clouds = [tuple(levels) for levels in levels_per_cloud]
    if not clouds or any(not all(isinstance(level, Level) for level in levels) for levels in clouds):
        raise BadInput("level_tensors: needs one sequence of Levels per cloud, at least one cloud")
    if len({len(levels) for levels in clouds}) != 1:
        raise BadInput(f"level_tensors: clouds have different numbers of levels {[len(c) for c in clouds]}")
    stacked = []
    for i in range(len(clouds[0])):
        shapes = {(c[i].centres.shape, c[i].neighbours.shape) for c in clouds}
        if len(shapes) != 1:
            raise BadInput(f"level_tensors: level {i} has different shapes across the clouds: {sorted(shapes)}")
        stacked.append((torch.from_numpy(np.stack([c[i].centres for c in clouds])),
                        torch.from_numpy(np.stack([c[i].neighbours for c in clouds]))))
    return stacked


def prepare(points: np.ndarray, cfg: KeypointNetConfig) -> list[tuple[Tensor, Tensor]]:
    """The level indices of one normalised cloud (N, 3) as a batch of 1, for ``KeypointNet.forward``."""
    return level_tensors([hierarchy(points, cfg.counts, cfg.radii, cfg.neighbours)])


def _described(value: object) -> str:
    """What a bad argument was, for an error message: a tensor's dtype and shape, else its type."""
    if isinstance(value, Tensor):
        return f"{str(value.dtype).removeprefix('torch.')} {tuple(value.shape)}"
    return type(value).__name__


def _check_points(name: str, value: Tensor, ndim: int = 3) -> None:
    if not isinstance(value, Tensor) or not value.is_floating_point() or value.ndim != ndim or value.shape[-1] != 3:
        raise BadInput(f"{name} must be a float tensor of {ndim} axes ending in 3, got "
                       f"{_described(value)}")


def _nearest(a: Tensor, b: Tensor) -> Tensor:
    """(B, P) the index of the nearest of b (B, Q, 3) to each of a (B, P, 3): the argmin over q of
    |b_q|^2 - 2 a_p . b_q, |a_p - b_q|^2 less a constant of the row, in one product. Each direction
    gets its own product so both argmins run along contiguous rows."""
    return torch.baddbmm((b * b).sum(dim=-1)[:, None], a, b.transpose(1, 2), alpha=-2.0).argmin(dim=2)


def chamfer_loss(a: Tensor, b: Tensor) -> Tensor:
    """L_sim: the batch mean of mean_p min_q |a_p - b_q|^2 + mean_q min_p |a_p - b_q|^2 for a
    (B, P, 3) and b (B, Q, 3)."""
    _check_points("chamfer_loss: a", a)
    _check_points("chamfer_loss: b", b)
    if a.shape[0] != b.shape[0] or not (a.shape[1] and b.shape[1]):
        raise BadInput(f"chamfer_loss: batches must match and be non-empty, got {tuple(a.shape)}, {tuple(b.shape)}")
    # nearest pairs found by matrix products, their distances then taken exactly: exactly 0 at
    # a == b, and the min's gradient is the chosen pair's
    with torch.no_grad():
        to_b, to_a = _nearest(a, b), _nearest(b, a)
    a_to_b = ((a - _gather(b, to_b)) ** 2).sum(dim=-1).mean(dim=1)
    b_to_a = ((b - _gather(a, to_a)) ** 2).sum(dim=-1).mean(dim=1)
    return (a_to_b + b_to_a).mean()


def farthest_point_loss(keypoints: Tensor, anchors: Tensor) -> Tensor:
    """L_far: the Chamfer loss between keypoints (B, K, 3) and anchors (B, K, 3), the cloud's K
    farthest-point-sampled points (``points[farthest_point_sample(points, K)]``), which pulls the
    keypoints apart and onto the surface."""
    _check_points("farthest_point_loss: keypoints", keypoints)
    if not isinstance(anchors, Tensor) or anchors.shape != keypoints.shape:
        raise BadInput(f"farthest_point_loss: anchors must have the keypoints' shape {tuple(keypoints.shape)}, "
                       f"got {_described(anchors)}")
    return chamfer_loss(keypoints, anchors)


def geodesic_loss(weights: Tensor, assignment: Tensor, anchor_distances: Tensor) -> Tensor:
    """L_geo (12), the mean over S sequences of sum_{t1 != t2} ||W(t1) I(t1) W(t1)^T - W(t2) I(t2) W(t2)^T||_F^2.

    weights (S, T, K, N); assignment (S, T, N) int64: the anchor of each point; anchor_distances
    (S, T, M, M): geodesic distances between the M anchors of each frame. I(t)(m, n) is taken as
    the distance between the anchors of points m and n, so W I W^T = (W A) D (W A)^T with A the
    (N, M) one-hot of the assignment, never an N x N matrix.
    """
    if not isinstance(weights, Tensor) or not weights.is_floating_point() or weights.ndim != 4:
        raise BadInput(f"geodesic_loss: weights must be a float tensor (S, T, K, N), got "
                       f"{_described(weights)}")
    s, t, k, n = weights.shape
    if not isinstance(assignment, Tensor) or assignment.dtype != torch.int64 or assignment.shape != (s, t, n):
        raise BadInput(f"geodesic_loss: assignment must be an int64 tensor {(s, t, n)}, got "
                       f"{_described(assignment)}")
    if not isinstance(anchor_distances, Tensor) or anchor_distances.ndim != 4 or anchor_distances.shape[:2] != (s, t) \
            or anchor_distances.shape[2] != anchor_distances.shape[3]:
        raise BadInput(f"geodesic_loss: anchor_distances must be a tensor ({s}, {t}, M, M), got "
                       f"{_described(anchor_distances)}")
    m = anchor_distances.shape[2]
    if assignment.numel() and not (0 <= int(assignment.min()) and int(assignment.max()) < m):
        raise BadInput(f"geodesic_loss: assignment must name anchors in [0, {m})")
    # W A: each point's weight added onto its anchor's column
    per_anchor = weights.new_zeros(s, t, k, m).scatter_add(-1, assignment[:, :, None, :].expand(s, t, k, n), weights)
    expected = per_anchor @ anchor_distances.to(weights.dtype) @ per_anchor.transpose(-1, -2)  # (11) in 001
    difference = expected[:, :, None] - expected[:, None, :]  # every ordered pair; t1 == t2 adds 0
    return (difference**2).sum(dim=(1, 2, 3, 4)).mean()  # (12) in 001


@dataclass(frozen=True)
class LossWeights:
    """lambda_sim, lambda_far, lambda_geo of (13)."""

    sim: float = 10.0
    far: float = 1.0
    geo: float = 0.1

    def __post_init__(self) -> None:
        for name in ("sim", "far", "geo"):
            check_number(f"LossWeights.{name}", getattr(self, name), at_least=0)


def total_loss(
    out: KeypointOutput,
    points: Tensor,
    anchors: Tensor,
    assignment: Tensor | None = None,
    anchor_distances: Tensor | None = None,
    lambdas: LossWeights | None = None,
) -> tuple[Tensor, dict[str, float]]:
    """L_all (13) of a batch: points (B, N, 3) the input, anchors (B, K, 3) for L_far; for L_geo the
    batch holds S sequences of T frames in order (B = S T) with assignment (S, T, N) and
    anchor_distances (S, T, M, M) as ``geodesic_loss`` takes them, or neither (L_geo = 0).
    Returns the weighted sum and its parts as floats: {"sim", "far", "geo", "total"}."""
    lambdas = lambdas or LossWeights()
    sim = chamfer_loss(out.reconstruction, points)
    far = farthest_point_loss(out.keypoints, anchors)
    if (assignment is None) != (anchor_distances is None):
        raise BadInput("total_loss: give both assignment and anchor_distances for the geodesic loss, or neither")
    if assignment is None:
        geo = sim.new_zeros(())
    else:
        batch, k, n = out.weights.shape
        if not isinstance(assignment, Tensor) or assignment.ndim != 3 or assignment.shape[0] * assignment.shape[1] \
                != batch:
            raise BadInput(f"total_loss: assignment must be (S, T, N) with S T = the batch {batch}, got "
                           f"{_described(assignment)}")
        geo = geodesic_loss(out.weights.reshape(*assignment.shape[:2], k, n), assignment, anchor_distances)
    total = lambdas.sim * sim + lambdas.far * far + lambdas.geo * geo  # (13) in 001
    parts = {"sim": sim, "far": far, "geo": geo, "total": total}
    return total, {name: float(value.detach()) for name, value in parts.items()}
