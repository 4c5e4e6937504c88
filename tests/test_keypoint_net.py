"""The keypoint network of 001 IV-A on a tiny configuration: losses at their known optima and
against brute force, the skeleton heatmap against eqs. 5-8, grid sampling's axis order, and the
network's contract (convex keypoints, shapes, gradients, training, seeding, bad input)."""

import itertools

import numpy as np
import pytest
import torch

from shapeservo.errors import BadInput
from shapeservo.features.keypoint_net import (
    KeypointNet,
    KeypointNetConfig,
    LossWeights,
    chamfer_loss,
    farthest_point_loss,
    geodesic_loss,
    level_tensors,
    prepare,
    sample_volume,
    skeleton_heat,
    total_loss,
)
from shapeservo.features.point_hierarchy import Level, ball_query, farthest_point_sample, hierarchy

TINY = KeypointNetConfig(num_keypoints=5, counts=(32, 16, 4), radii=(0.4, 0.8, 1.6), neighbours=6,
                         channels=(8, 16, 16), grid=8)
N = 96


def clouds(batch: int, seed: int = 0) -> np.ndarray:
    """(batch, N, 3) points on ellipsoids inside [-1, 1]^3."""
    rng = np.random.default_rng(seed)
    d = rng.normal(size=(batch, N, 3))
    return d / np.linalg.norm(d, axis=2, keepdims=True) * [0.9, 0.5, 0.3]


def batch_of(points: np.ndarray, cfg: KeypointNetConfig = TINY):
    levels = level_tensors([hierarchy(p, cfg.counts, cfg.radii, cfg.neighbours) for p in points])
    return torch.tensor(points, dtype=torch.float32), levels


def anchors_of(points: np.ndarray, k: int) -> torch.Tensor:
    return torch.tensor(np.stack([p[farthest_point_sample(p, k)] for p in points]), dtype=torch.float32)


# ---- losses


def test_chamfer_loss_known_value_zero_at_the_same_set_and_positive_off_it() -> None:
    a = torch.tensor([[[0.0, 0, 0]]])
    b = torch.tensor([[[1.0, 0, 0], [3.0, 0, 0]]])
    assert chamfer_loss(a, b).item() == pytest.approx(1.0 + (1.0 + 9.0) / 2)
    torch.manual_seed(0)
    x = torch.rand(2, 20, 3)
    assert chamfer_loss(x, x[:, torch.randperm(20)]).item() == 0.0
    assert chamfer_loss(x, x + 0.01).item() > 0


def test_chamfer_loss_gradient_matches_finite_differences() -> None:
    g = torch.Generator().manual_seed(0)
    a = torch.rand(1, 5, 3, generator=g, dtype=torch.float64, requires_grad=True)
    b = torch.rand(1, 7, 3, generator=g, dtype=torch.float64)
    assert torch.autograd.gradcheck(lambda x: chamfer_loss(x, b), (a,))


def test_farthest_point_loss_zero_at_the_anchors() -> None:
    anchors = torch.rand(3, 5, 3, generator=torch.Generator().manual_seed(0))
    assert farthest_point_loss(anchors[:, [4, 2, 0, 1, 3]], anchors).item() == 0.0
    assert farthest_point_loss(anchors * 0.5, anchors).item() > 0
    with pytest.raises(BadInput):
        farthest_point_loss(anchors, anchors[:, :4])


def brute_geodesic(weights: np.ndarray, assignment: np.ndarray, distances: np.ndarray) -> float:
    s, t = weights.shape[:2]
    total = 0.0
    for i in range(s):
        expected = []
        for j in range(t):
            a = assignment[i, j]
            geodesic = distances[i, j][a[:, None], a[None, :]]  # I(t) (N, N)
            expected.append(weights[i, j] @ geodesic @ weights[i, j].T)
        total += sum(np.sum((expected[p] - expected[q]) ** 2) for p, q in itertools.permutations(range(t), 2))
    return total / s


def random_geodesic_inputs(s: int, t: int, k: int, n: int, m: int, seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    weights = torch.softmax(torch.randn(s, t, k, n, generator=g, dtype=torch.float64), dim=-1)
    assignment = torch.randint(0, m, (s, t, n), generator=g)
    d = torch.rand(s, t, m, m, generator=g, dtype=torch.float64)
    distances = (d + d.transpose(-1, -2)) * (1 - torch.eye(m, dtype=torch.float64))
    return weights, assignment, distances


def test_geodesic_loss_equals_the_brute_force_n_by_n_sum() -> None:
    weights, assignment, distances = random_geodesic_inputs(s=2, t=3, k=4, n=6, m=3)
    got = geodesic_loss(weights, assignment, distances).item()
    assert got == pytest.approx(brute_geodesic(weights.numpy(), assignment.numpy(), distances.numpy()), rel=1e-12)
    assert got > 0


def test_geodesic_loss_zero_for_a_repeated_frame() -> None:
    weights, assignment, distances = random_geodesic_inputs(s=2, t=1, k=4, n=6, m=3)
    frames = [x.repeat(1, 4, *([1] * (x.ndim - 2))) for x in (weights, assignment, distances)]  # T = 4
    assert geodesic_loss(*frames).item() == 0.0


@pytest.mark.parametrize("bad", ["assignment range", "assignment dtype", "distances shape", "weights axes"])
def test_geodesic_loss_refuses_bad_input(bad: str) -> None:
    weights, assignment, distances = random_geodesic_inputs(s=1, t=2, k=3, n=6, m=3)
    if bad == "assignment range":
        assignment[0, 0, 0] = 3
    elif bad == "assignment dtype":
        assignment = assignment.int()
    elif bad == "distances shape":
        distances = distances[..., :2]
    else:
        weights = weights[0]
    with pytest.raises(BadInput):
        geodesic_loss(weights, assignment, distances)


def test_total_loss_is_the_weighted_sum_of_its_parts() -> None:
    torch.manual_seed(0)
    points = clouds(4)
    x, levels = batch_of(points)
    out = KeypointNet(TINY)(x, levels)
    assignment = torch.randint(0, 3, (2, 2, N))
    distances = torch.rand(2, 2, 3, 3)
    lambdas = LossWeights(sim=2.0, far=3.0, geo=0.5)
    total, parts = total_loss(out, x, anchors_of(points, 5), assignment, distances, lambdas)
    assert parts["geo"] > 0
    assert total.item() == pytest.approx(2.0 * parts["sim"] + 3.0 * parts["far"] + 0.5 * parts["geo"], rel=1e-6)
    assert parts["total"] == pytest.approx(total.item())
    with pytest.raises(BadInput):
        total_loss(out, x, anchors_of(points, 5), assignment)
    with pytest.raises(BadInput):
        total_loss(out, x, anchors_of(points, 5), assignment[:1], distances[:1])
    with pytest.raises(BadInput):
        LossWeights(sim=-1.0)


# ---- heatmap


def brute_heat(point: np.ndarray, keypoints: np.ndarray, weights: dict, nu: float) -> float:
    """(5)-(8) with the heat falling with distance."""
    best = 0.0
    for (i, j), s in weights.items():
        e = keypoints[j] - keypoints[i]
        alpha = np.clip((point - keypoints[i]) @ e / (e @ e), 0.0, 1.0)
        d = np.linalg.norm(point - (keypoints[i] + alpha * e))
        best = max(best, s * np.exp(-(d**2) / nu**2))
    return best


def test_skeleton_heat_on_an_edge_is_its_weight_and_matches_eqs_5_to_8() -> None:
    keypoints = torch.tensor([[[0.0, 0, 0], [1.0, 0, 0], [0.0, 1, 0], [0.2, 0.3, 0.9]]], dtype=torch.float64)
    edges = torch.triu_indices(4, 4, offset=1)
    s = torch.tensor([0.9, 0.3, 0.5, 0.4, 0.6, 0.2], dtype=torch.float64)
    on_edge = torch.tensor([[[0.4, 0.0, 0.0]]], dtype=torch.float64)  # on (0, 1), whose weight is the largest
    assert skeleton_heat(on_edge, keypoints, s, edges, 0.2).item() == pytest.approx(0.9, rel=1e-12)
    points = torch.rand(1, 50, 3, generator=torch.Generator().manual_seed(0), dtype=torch.float64) * 2 - 0.5
    got = skeleton_heat(points, keypoints, s, edges, 0.3)[0].numpy()
    weights = {(int(i), int(j)): float(w) for i, j, w in zip(edges[0], edges[1], s)}
    want = [brute_heat(p, keypoints[0].numpy(), weights, 0.3) for p in points[0].numpy()]
    np.testing.assert_allclose(got, want, rtol=1e-9, atol=1e-12)


def test_skeleton_heat_and_geodesic_loss_gradients_match_finite_differences() -> None:
    g = torch.Generator().manual_seed(1)
    keypoints = torch.rand(1, 4, 3, generator=g, dtype=torch.float64, requires_grad=True)
    points = torch.rand(1, 30, 3, generator=g, dtype=torch.float64)
    s = torch.tensor([0.9, 0.3, 0.5, 0.4, 0.6, 0.2], dtype=torch.float64, requires_grad=True)
    edges = torch.triu_indices(4, 4, offset=1)
    # the winning edge is chosen without autograd; its heat carries the whole gradient of the max
    assert torch.autograd.gradcheck(lambda k, w: skeleton_heat(points, k, w, edges, 0.3), (keypoints, s))
    weights, assignment, distances = random_geodesic_inputs(s=1, t=3, k=3, n=6, m=3)
    weights.requires_grad_(True)
    assert torch.autograd.gradcheck(lambda w: geodesic_loss(w, assignment, distances), (weights,))


def test_skeleton_heat_of_coincident_keypoints_is_finite_with_finite_gradients() -> None:
    keypoints = torch.zeros(1, 2, 3, requires_grad=True)
    points = torch.tensor([[[0.1, 0.0, 0.0], [0.0, 0.0, 0.0]]])
    heat = skeleton_heat(points, keypoints, torch.tensor([0.5]), torch.tensor([[0], [1]]), 0.2)
    np.testing.assert_allclose(heat.detach().numpy(), [[0.5 * np.exp(-0.25), 0.5]], rtol=1e-6)
    heat.sum().backward()
    assert torch.isfinite(keypoints.grad).all()


def test_sample_volume_reads_x_y_z_against_the_volume_w_h_d() -> None:
    g = 5
    volume = torch.arange(2 * g**3, dtype=torch.float64).reshape(2, 1, g, g, g)  # distinct values
    axis = torch.linspace(-1, 1, g, dtype=torch.float64)
    ix, iy, iz = 1, 3, 4
    point = torch.stack([axis[ix], axis[iy], axis[iz]]).expand(2, 1, 3)
    np.testing.assert_allclose(sample_volume(volume, point)[:, 0].numpy(), volume[:, 0, iz, iy, ix].numpy())
    halfway = point + torch.tensor([0.5 * (axis[1] - axis[0]), 0.0, 0.0], dtype=torch.float64)
    want = 0.5 * (volume[:, 0, iz, iy, ix] + volume[:, 0, iz, iy, ix + 1])
    np.testing.assert_allclose(sample_volume(volume, halfway)[:, 0].numpy(), want.numpy())


def test_the_heatmap_volume_holds_the_heat_of_its_grid_points() -> None:
    torch.manual_seed(0)
    net = KeypointNet(TINY)
    keypoints = torch.rand(2, TINY.num_keypoints, 3) * 1.6 - 0.8
    volume = net.heatmap(keypoints)
    g = TINY.grid
    assert volume.shape == (2, 1, g, g, g)
    axis = torch.linspace(-1, 1, g)
    iz, iy, ix = torch.meshgrid(*[torch.arange(g)] * 3, indexing="ij")
    grid_points = torch.stack([axis[ix], axis[iy], axis[iz]], dim=-1).reshape(1, -1, 3).expand(2, -1, -1)
    heat = skeleton_heat(grid_points, keypoints, torch.sigmoid(net.heatmap.edge_logits), net.heatmap.edges,
                         TINY.heat_nu).detach()
    np.testing.assert_allclose(volume.detach().reshape(2, -1).numpy(), heat.numpy(), rtol=1e-5, atol=1e-7)
    assert not torch.allclose(volume, volume.transpose(2, 4), atol=1e-3)  # the axis order matters here
    np.testing.assert_allclose(sample_volume(volume, grid_points).detach().numpy(), heat.numpy(), rtol=1e-4,
                               atol=1e-6)  # the grid coordinate of a point is computed, so not exactly whole


# ---- the network


@pytest.mark.parametrize("aggregation", ["wfa", "max"])
def test_forward_shapes_convex_keypoints_and_gradients(aggregation: str) -> None:
    torch.manual_seed(0)
    cfg = KeypointNetConfig(**{**TINY.__dict__, "aggregation": aggregation})
    net = KeypointNet(cfg)
    points = clouds(3)
    x, levels = batch_of(points, cfg)
    out = net(x, levels)
    assert out.weights.shape == (3, 5, N) and out.keypoints.shape == (3, 5, 3)
    assert out.reconstruction.shape == (3, cfg.counts[0], 3)
    assert torch.all(out.weights >= 0)
    np.testing.assert_allclose(out.weights.sum(-1).detach().numpy(), 1.0, rtol=1e-5)
    low, high = x.amin(dim=1, keepdim=True), x.amax(dim=1, keepdim=True)
    assert torch.all(out.keypoints >= low - 1e-6) and torch.all(out.keypoints <= high + 1e-6)
    loss, _ = total_loss(out, x, anchors_of(points, 5))
    loss.backward()
    for name, p in net.named_parameters():
        assert p.grad is not None and torch.isfinite(p.grad).all(), name
        assert p.grad.abs().sum() > 0, name


def test_a_few_adadelta_steps_lower_the_total_loss() -> None:
    torch.manual_seed(0)
    net = KeypointNet(TINY)
    points = clouds(4, seed=1)
    x, levels = batch_of(points)
    anchors = anchors_of(points, 5)
    assignment = torch.randint(0, 4, (2, 2, N))
    distances = torch.rand(2, 2, 4, 4)
    optimiser = torch.optim.Adadelta(net.parameters(), lr=0.1)
    losses = []
    for _ in range(6):
        loss, parts = total_loss(net(x, levels), x, anchors, assignment, distances)
        losses.append(parts["total"])
        optimiser.zero_grad()
        loss.backward()
        torch.nn.utils.clip_grad_norm_(net.parameters(), 1.0)
        optimiser.step()
    assert losses[-1] < losses[0]


def test_the_same_seed_gives_the_same_outputs() -> None:
    x, levels = batch_of(clouds(2))
    outs = []
    for _ in range(2):
        torch.manual_seed(7)
        outs.append(KeypointNet(TINY)(x, levels))
    for field in ("weights", "keypoints", "reconstruction"):
        assert torch.equal(getattr(outs[0], field), getattr(outs[1], field))


def test_encode_gives_the_weights_and_keypoints_of_forward() -> None:
    torch.manual_seed(0)
    net = KeypointNet(TINY).eval()
    x, levels = batch_of(clouds(2))
    with torch.no_grad():
        out = net(x, levels)
        weights, keypoints = net.encode(x, levels)
    assert torch.equal(weights, out.weights) and torch.equal(keypoints, out.keypoints)
    with pytest.raises(BadInput):
        net.encode(x[..., :2], levels)


def test_prepare_gives_a_batch_of_one_and_eval_mode_runs() -> None:
    torch.manual_seed(0)
    net = KeypointNet(TINY).eval()
    points = clouds(1)[0]
    levels = prepare(points, TINY)
    assert [tuple(c.shape) for c, _ in levels] == [(1, 32), (1, 16), (1, 4)]
    assert [tuple(nb.shape) for _, nb in levels] == [(1, 32, 6), (1, 16, 6), (1, 4, 6)]
    with torch.inference_mode():
        out = net(torch.tensor(points[None], dtype=torch.float32), levels)
    assert torch.isfinite(out.reconstruction).all()


def test_level_tensors_refuses_mismatched_clouds() -> None:
    a = hierarchy(clouds(1)[0], (16, 4), (0.4, 0.8), 6)
    b = hierarchy(clouds(1)[0], (16, 4), (0.4, 0.8), 5)
    with pytest.raises(BadInput):
        level_tensors([a, b])
    with pytest.raises(BadInput):
        level_tensors([a, a[:1]])
    with pytest.raises(BadInput):
        level_tensors([])


@pytest.mark.parametrize("bad", ["shape", "nan", "index shape", "index dtype", "index range", "levels", "too few"])
def test_forward_refuses_bad_input(bad: str) -> None:
    torch.manual_seed(0)
    net = KeypointNet(TINY)
    x, levels = batch_of(clouds(2))
    if bad == "shape":
        x = x[..., :2]
    elif bad == "nan":
        x[1, 3, 0] = float("nan")
    elif bad == "index shape":
        levels[1] = (levels[1][0], levels[1][1][:, :, :3])
    elif bad == "index dtype":
        levels[0] = (levels[0][0].int(), levels[0][1])
    elif bad == "index range":
        levels[2][1][0, 0, 0] = TINY.counts[1]
    elif bad == "levels":
        levels = levels[:2]
    else:
        x = x[:, :20]
    with pytest.raises(BadInput):
        net(x, levels)


@pytest.mark.parametrize(
    "change",
    [{"aggregation": "mean"}, {"counts": (16, 32, 4)}, {"radii": (0.1, 0.2)}, {"num_keypoints": 1},
     {"heat_nu": 0.0}, {"channels": (8, 0, 16)}, {"grid": 1}, {"offset_scale": -0.1}, {"counts": ()}],
)
def test_config_refuses_bad_values(change: dict) -> None:
    with pytest.raises(BadInput):
        KeypointNetConfig(**{**TINY.__dict__, **change})


def test_keypoints_do_not_depend_on_the_order_of_the_centres() -> None:
    """``hierarchy`` keeps its centres sorted by index (cheaper); in the order of choice the
    network finds the same keypoints."""
    points = clouds(1)[0]
    levels, previous = [], points
    for count, radius in zip(TINY.counts, TINY.radii):
        centres = farthest_point_sample(previous, count, ordered=True)
        levels.append(Level(centres, ball_query(previous, previous[centres], radius, TINY.neighbours)))
        previous = previous[centres]
    torch.manual_seed(0)
    net = KeypointNet(TINY).eval()
    x = torch.tensor(points, dtype=torch.float32)[None]
    with torch.no_grad():
        sorted_order = net.encode(x, prepare(points, TINY))[1]
        chosen_order = net.encode(x, level_tensors([levels]))[1]
    assert not np.array_equal(levels[0].centres, hierarchy(points, TINY.counts, TINY.radii, TINY.neighbours)[0].centres)
    torch.testing.assert_close(sorted_order, chosen_order, rtol=0, atol=1e-5)
