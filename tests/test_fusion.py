"""TSDF fusion through a deformation (000 VI-B), the z-buffer and the look-at camera: known answers
from analytically rendered planes and spheres."""

from __future__ import annotations

import numpy as np
import pytest

from shapeservo.errors import BadInput
from shapeservo.tracking.fusion import DepthView, TSDFConfig, TSDFVolume, look_at_camera, zbuffer
from shapeservo.types import CameraIntrinsics

VOXEL = 0.005
K_SMALL = CameraIntrinsics.from_fovy(160, 120, 45.0)  # about 4 mm pixels at 0.6 m
UP = np.array([0.0, 0.0, 1.0])


def _rays(K: CameraIntrinsics, T: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The optical centre (3,) and (H, W, 3) world rays r with camera-frame z component 1, so that
    the point of depth z on the ray through a pixel centre is o + z r."""
    v, u = np.mgrid[0 : K.height, 0 : K.width].astype(float)
    r = np.stack([(u - K.cx) / K.fx, (v - K.cy) / K.fy, np.ones_like(u)], axis=-1)
    return T[:3, 3], r @ T[:3, :3].T


def plane_depth(K: CameraIntrinsics, T: np.ndarray, n: np.ndarray, c: float, half: float | None = None,
                centre: np.ndarray | None = None) -> np.ndarray:
    """Depth image of the plane n . p = c, limited to the square |p_i - centre_i| < half on the
    world axes other than the normal's largest one (None: unlimited); 0 where a ray misses."""
    o, r = _rays(K, T)
    with np.errstate(divide="ignore", invalid="ignore"):
        z = (c - n @ o) / (r @ n)
    p = o + z[..., None] * r
    ok = np.isfinite(z) & (z > 0)
    if half is not None:
        centre = np.zeros(3) if centre is None else centre
        for axis in np.argsort(np.abs(n))[:2]:
            ok &= np.abs(p[..., axis] - centre[axis]) < half
    return np.where(ok, z, 0.0)


def sphere_depth(K: CameraIntrinsics, T: np.ndarray, centre: np.ndarray, rho: float) -> np.ndarray:
    o, r = _rays(K, T)
    oc = o - centre
    a, b, c = (r * r).sum(-1), 2.0 * (r @ oc), oc @ oc - rho**2
    disc = b * b - 4 * a * c
    z = (-b - np.sqrt(np.maximum(disc, 0.0))) / (2 * a)
    return np.where((disc > 0) & (z > 0), z, 0.0)


def project(K: CameraIntrinsics, T: np.ndarray, p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(N, 2) pixel coordinates (u, v) and (N,) depths of world points p (N, 3)."""
    cam = (p - T[:3, 3]) @ T[:3, :3]
    return cam[:, :2] / cam[:, 2:3] * [K.fx, K.fy] + [K.cx, K.cy], cam[:, 2]


def fronto_volume(cfg: TSDFConfig | None = None) -> TSDFVolume:
    """A volume around the plane z = 0.6 in front of a camera at the origin (T = I); its voxel
    centres along z are 0.5525, 0.5575, ..., so the plane lies halfway between two of them."""
    return TSDFVolume(np.array([-0.15, -0.15, 0.55]), np.array([0.15, 0.15, 0.65]), cfg)


def fronto_depth(z: float = 0.6) -> np.ndarray:
    return plane_depth(K_SMALL, np.eye(4), UP, z, half=0.1)


def voxel_at(vol: TSDFVolume, p: np.ndarray) -> tuple[int, int, int]:
    i, j, k = np.floor((np.asarray(p) - vol.lower) / vol.voxel).astype(int)
    return int(i), int(j), int(k)


# ---------------------------------------------------------------------------------------------------------
# the volume's geometry


def test_grid_and_centres():
    vol = TSDFVolume(np.array([0.0, 0.0, 0.0]), np.array([0.1, 0.051, 0.004]))
    assert vol.shape == (20, 11, 2)  # ceil of extent / voxel, at least 2
    c = vol.centres()
    assert c.shape == (20 * 11 * 2, 3)
    np.testing.assert_allclose(c[0], [0.0025, 0.0025, 0.0025])
    # C order matching tsdf.ravel(): the last axis runs fastest
    np.testing.assert_allclose(c[1], [0.0025, 0.0025, 0.0075])
    np.testing.assert_allclose(c[2], [0.0025, 0.0075, 0.0025])
    np.testing.assert_allclose(c.reshape(20, 11, 2, 3)[7, 3, 1], [0.0375, 0.0175, 0.0075])
    assert vol.tsdf.shape == vol.weight.shape == vol.shape
    assert np.all(vol.tsdf == 1.0) and np.all(vol.weight == 0.0)
    vs, ns = vol.surface()
    assert vs.shape == ns.shape == (0, 3)


def test_around_adds_the_margin():
    pts = np.array([[0.0, 0.0, 0.0], [0.3, 0.2, 0.0]])  # flat: no extent along z
    vol = TSDFVolume.around(pts, TSDFConfig(margin=0.02))
    np.testing.assert_allclose(vol.lower, [-0.02, -0.02, -0.02])
    assert np.all(vol.upper >= [0.32, 0.22, 0.02] - np.array(1e-12))
    assert vol.shape == (68, 48, 8)
    flat = TSDFVolume.around(pts, TSDFConfig(margin=0.0))
    assert flat.shape[2] == 2  # widened to two voxels


# ---------------------------------------------------------------------------------------------------------
# known surfaces


def test_fronto_parallel_plane_is_exact():
    vol = fronto_volume()
    n = vol.integrate(fronto_depth(), K_SMALL, np.eye(4))
    assert n == int(np.count_nonzero(vol.weight)) > 0
    verts, normals = vol.surface()
    assert len(verts) > 1000
    # a fronto-parallel plane gives a linear field, which marching cubes interpolates exactly
    assert np.abs(verts[:, 2] - 0.6).max() < 1e-6
    # nothing outside the observed footprint |x|, |y| < 0.1
    assert np.abs(verts[:, :2]).max() < 0.1
    assert np.abs(verts[:, :2]).max() > 0.1 - 2 * VOXEL
    np.testing.assert_allclose(np.linalg.norm(normals, axis=1), 1.0, atol=1e-9)
    np.testing.assert_allclose(normals, np.tile([0.0, 0.0, -1.0], (len(normals), 1)), atol=1e-6)  # to the camera


def test_tilted_plane_within_a_fraction_of_a_voxel():
    # the table z = 0 seen obliquely from above: ~2 mm pixels at the target
    corners = np.array([[0.15, 0.15, 0.0], [-0.15, -0.15, 0.0], [0.15, -0.15, 0.0], [-0.15, 0.15, 0.0]])
    K, T = look_at_camera(np.array([0.1, -0.25, 0.45]), np.zeros(3), corners, 0.002)
    vol = TSDFVolume(np.array([-0.15, -0.15, -0.05]), np.array([0.15, 0.15, 0.05]))
    vol.integrate(plane_depth(K, T, UP, 0.0, half=0.1), K, T)
    verts, normals = vol.surface()
    assert len(verts) > 1000
    # nearest-pixel lookup quantises the depth: measured 0.47 mm at most (0.09 voxel)
    assert np.abs(verts[:, 2]).max() < 0.15 * VOXEL
    assert np.abs(verts[:, :2]).max() < 0.1
    angle = np.degrees(np.arccos(np.clip(normals @ UP, -1, 1)))  # up: toward the camera
    assert angle.max() < 10.0 and np.median(angle) < 3.0


def test_sphere_from_six_views():
    centre, rho = np.array([0.02, -0.01, 0.3]), 0.05
    vol = TSDFVolume(centre - 0.09, centre + 0.09)
    box = centre + 0.08 * np.vstack([np.eye(3), -np.eye(3)])
    for axis in np.vstack([np.eye(3), -np.eye(3)]):
        viewpoint = centre + 0.4 * (axis + [0.1, 0.2, 0.3]) / np.linalg.norm(axis + [0.1, 0.2, 0.3])
        K, T = look_at_camera(viewpoint, centre, box, 0.002)
        assert vol.integrate(sphere_depth(K, T, centre, rho), K, T) > 0
    verts, normals = vol.surface()
    radial = verts - centre
    dist = np.linalg.norm(radial, axis=1)
    err = np.abs(dist - rho)
    assert err.max() < VOXEL  # measured 3.3 mm (0.66 voxel), at the views' silhouettes
    assert np.percentile(err, 95) < 0.5 * VOXEL  # measured 0.34 voxel
    outward = np.sum(radial / dist[:, None] * normals, axis=1)
    assert np.median(outward) > 0.95 and outward.min() > 0.0
    # closed: every direction of the sphere has a vertex near it
    k = np.arange(200) + 0.5
    phi, cos_t = np.pi * (1 + 5**0.5) * k, 1 - 2 * k / 200
    sin_t = np.sqrt(1 - cos_t**2)
    probe = centre + rho * np.stack([np.cos(phi) * sin_t, np.sin(phi) * sin_t, cos_t], axis=1)
    gap = np.linalg.norm(probe[:, None, :] - verts[None, :, :], axis=2).min(axis=1)
    assert gap.max() < VOXEL


# ---------------------------------------------------------------------------------------------------------
# the weighted update


def test_same_image_twice_keeps_D_and_doubles_omega():
    vol = fronto_volume()
    depth = fronto_depth()
    vol.integrate(depth, K_SMALL, np.eye(4))
    D1, W1 = vol.tsdf.copy(), vol.weight.copy()
    vol.integrate(depth, K_SMALL, np.eye(4))
    np.testing.assert_allclose(vol.tsdf, D1, atol=1e-12)
    np.testing.assert_array_equal(vol.weight, 2 * W1)
    assert set(np.unique(W1)) == {0.0, 1.0}


def test_weight_stops_at_max_weight():
    vol = fronto_volume(TSDFConfig(max_weight=3.0))
    for _ in range(5):
        vol.integrate(fronto_depth(), K_SMALL, np.eye(4), weight=1.0)
    assert set(np.unique(vol.weight)) == {0.0, 3.0}
    vol.reset()
    assert np.all(vol.weight == 0) and np.all(vol.tsdf == 1)
    assert vol.surface()[0].shape == (0, 3)


def test_moved_plane_averages_by_the_formula():
    tau = 0.015
    vol = fronto_volume()
    vol.integrate(fronto_depth(0.6), K_SMALL, np.eye(4), weight=1.0)
    vol.integrate(fronto_depth(0.602), K_SMALL, np.eye(4), weight=2.0)
    for zc in (0.5975, 0.6125, 0.5525):  # in front, behind, and far in front (clipped to 1)
        idx = voxel_at(vol, [0.0025, -0.0025, zc])
        np.testing.assert_allclose(vol.centres().reshape(*vol.shape, 3)[idx], [0.0025, -0.0025, zc], atol=1e-12)
        d1 = float(np.clip((0.6 - zc) / tau, -1, 1))
        d2 = float(np.clip((0.602 - zc) / tau, -1, 1))
        assert vol.tsdf[idx] == pytest.approx((d1 * 1.0 + d2 * 2.0) / 3.0, abs=1e-12)
        assert vol.weight[idx] == 3.0
    assert vol.tsdf[voxel_at(vol, [0.0025, -0.0025, 0.5525])] == 1.0
    # the surface of the average of two linear fields, weights 1 and 2
    verts, _ = vol.surface()
    assert np.abs(verts[:, 2] - (0.6 + 2 * 0.602) / 3).max() < 1e-6


def test_voxels_behind_the_surface_are_left_alone():
    vol = fronto_volume()
    vol.integrate(fronto_depth(0.6), K_SMALL, np.eye(4))
    W = vol.weight.reshape(-1)
    z = vol.centres()[:, 2]
    inside = (np.abs(vol.centres()[:, :2]).max(axis=1) < 0.08)
    assert np.all(W[inside & (z > 0.6 + 0.015 + 1e-9)] == 0)  # I - z < -tau: no information
    assert np.all(W[inside & (z <= 0.6 + 0.015 - 1e-9)] == 1)


# ---------------------------------------------------------------------------------------------------------
# the deformation


def test_warped_centres_give_the_surface_in_the_reference_frame():
    offset = np.array([0.004, -0.003, 0.007])
    depth = fronto_depth(0.6)
    vol = fronto_volume()
    vol.integrate(depth, K_SMALL, np.eye(4), warped=vol.centres() + offset)
    verts, normals = vol.surface()
    assert len(verts) > 1000
    assert np.abs(verts[:, 2] - (0.6 - offset[2])).max() < 1e-6  # the live plane minus the offset
    # the live footprint |x|, |y| < 0.1 moved back by the offset
    assert np.all(np.abs(verts[:, :2] + offset[:2]) < 0.1 + 1e-9)
    np.testing.assert_allclose(normals[:, 2], -1.0, atol=1e-6)
    # a callable warp is the same
    other = fronto_volume()
    other.integrate(depth, K_SMALL, np.eye(4), warped=lambda x: x + offset)
    np.testing.assert_array_equal(other.tsdf, vol.tsdf)
    np.testing.assert_array_equal(other.weight, vol.weight)


def test_camera_pose_is_used():
    # the world plane z = 0.6 seen from above by a camera moved and turned
    T = np.eye(4)
    T[:3, :3] = [[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]]  # optical axis: world -z
    T[:3, 3] = [0.01, 0.02, 1.2]
    depth = plane_depth(K_SMALL, T, UP, 0.6, half=0.1)
    vol = fronto_volume()
    vol.integrate(depth, K_SMALL, T)
    verts, normals = vol.surface()
    assert len(verts) > 1000
    assert np.abs(verts[:, 2] - 0.6).max() < 1e-6
    np.testing.assert_allclose(normals[:, 2], 1.0, atol=1e-6)  # toward this camera, above


def test_occluded_voxels_keep_their_values():
    vol = fronto_volume()
    vol.integrate(fronto_depth(0.6), K_SMALL, np.eye(4))
    D1, W1 = vol.tsdf.copy().ravel(), vol.weight.copy().ravel()
    occluded = fronto_depth(0.6)
    occluded[:, :70] = 0.45  # a nearer plane over the left part of the image (outside the volume)
    vol.integrate(occluded, K_SMALL, np.eye(4))
    uv, _ = project(K_SMALL, np.eye(4), vol.centres())
    covered = (uv[:, 0] < 69.0) & (W1 > 0)
    seen = (uv[:, 0] > 71.0) & (W1 > 0)
    assert covered.sum() > 1000 and seen.sum() > 1000
    np.testing.assert_array_equal(vol.tsdf.ravel()[covered], D1[covered])
    np.testing.assert_array_equal(vol.weight.ravel()[covered], W1[covered])
    assert np.all(vol.weight.ravel()[seen] == 2.0)
    # the occluded part of the plane is still in the reference surface
    verts, _ = vol.surface()
    assert verts[:, 0].min() < -0.09 and np.abs(verts[:, 2] - 0.6).max() < 1e-6


def test_no_return_and_nan_are_skipped():
    vol = fronto_volume()
    depth = fronto_depth(0.6)
    depth[:60] = np.nan
    vol.integrate(depth, K_SMALL, np.eye(4))
    uv, _ = project(K_SMALL, np.eye(4), vol.centres())
    assert np.all(vol.weight.ravel()[uv[:, 1] < 59.0] == 0)
    assert vol.integrate(np.zeros((120, 160)), K_SMALL, np.eye(4)) == 0


# ---------------------------------------------------------------------------------------------------------
# z-buffer and the virtual camera


def cloth_grid(n: int = 45, size: float = 0.3, jitter: float = 0.001, seed: int = 0) -> np.ndarray:
    """n x n points over a size x size square on the table z = 0, jittered in x and y."""
    rng = np.random.default_rng(seed)
    g = np.linspace(-size / 2, size / 2, n)
    x, y = np.meshgrid(g, g)
    pts = np.stack([x.ravel(), y.ravel(), np.zeros(n * n)], axis=1)
    pts[:, :2] += rng.uniform(-jitter, jitter, (n * n, 2))
    return pts


def test_zbuffer_of_a_sparse_cloth_is_hole_free():
    pts = cloth_grid()  # 2025 points, ~6.8 mm apart
    K, T = look_at_camera(np.array([0.0, 0.0, 0.6]), np.zeros(3), pts, 0.005)  # straight down
    depth = zbuffer(pts, K, T, radius_px=1)
    assert depth.shape == (K.height, K.width)
    hit = depth > 0
    np.testing.assert_allclose(depth[hit], 0.6, atol=1e-9)
    o, r = _rays(K, T)
    ground = o + 0.6 * r  # where each pixel's ray meets the table
    inner = np.all(np.abs(ground[..., :2]) < 0.15 - 0.002, axis=-1)
    assert inner.sum() > 3000 and np.all(hit[inner])  # no holes
    assert not np.any(hit & np.any(np.abs(ground[..., :2]) > 0.152 + 2 * 0.005, axis=-1))
    # without splatting the same cloud leaves holes
    assert not np.all(zbuffer(pts, K, T, radius_px=0)[inner] > 0)


def test_a_depth_view_shows_what_lies_on_its_seen_pixels_and_not_behind_them():
    """A plane z = 0 seen from 0.5 m straight above, its half x > 0 cut away: a point on the seen
    half is shown, one over the cut-away half is not, nor one 3 cm below the seen surface (hidden
    by it), nor one behind the camera; one 3 cm above it (in front: nothing hides it) is."""
    x, y = np.meshgrid(np.linspace(-0.1, 0.0, 26), np.linspace(-0.1, 0.1, 51))
    plane = np.stack([x.ravel(), y.ravel(), np.zeros(x.size)], axis=1)
    view = DepthView.of(plane, np.array([-0.05, 0.0, 0.5]), 0.004)
    probes = np.array([[-0.05, 0.02, 0.0], [0.05, 0.02, 0.0], [-0.05, 0.02, -0.03], [-0.05, 0.02, -0.01],
                       [-0.05, 0.02, 0.03], [-0.05, 0.02, 0.7]])
    np.testing.assert_array_equal(view.shows(probes, behind=0.02), [True, False, False, True, True, False])
    # widened by 3 pixels (12 mm at the plane, beyond the 1-pixel splat), the seen region reaches
    # 1 cm over the cut, not 2 cm; by 10 pixels (the image padded to hold them) 3.5 cm, not 6 cm
    over = np.array([[0.01, 0.0, 0.0], [0.02, 0.0, 0.0], [0.035, 0.0, 0.0], [0.06, 0.0, 0.0]])
    np.testing.assert_array_equal(view.widened(3).shows(over, 0.02), [True, False, False, False])
    np.testing.assert_array_equal(view.widened(10).shows(over, 0.02), [True, True, True, False])
    assert view.widened(0) is view
    # no return where the depth is not a positive number
    holes = view.depth.copy()
    holes[holes > 0] = np.nan
    assert not DepthView(holes, view.intrinsics, view.T_world_cam).shows(probes, 0.02).any()
    with pytest.raises(BadInput, match="depth"):
        DepthView(np.zeros((3, 3)), view.intrinsics, view.T_world_cam)
    with pytest.raises(BadInput, match="pixels"):
        view.widened(-1)


def test_zbuffer_depth_is_the_nearest_point():
    rng = np.random.default_rng(1)
    K = CameraIntrinsics(64, 48, 60.0, 60.0, 31.5, 23.5)
    T = np.eye(4)
    pts = np.column_stack([rng.uniform(-0.3, 0.3, 500), rng.uniform(-0.2, 0.2, 500), rng.uniform(0.5, 1.0, 500)])
    depth = zbuffer(pts, K, T, radius_px=0)
    uv, z = project(K, T, pts)
    pix = np.floor(uv + 0.5).astype(int)
    expected: dict[tuple[int, int], float] = {}
    for (u, v), zz in zip(pix, z):
        if 0 <= u < K.width and 0 <= v < K.height:
            expected[(v, u)] = min(expected.get((v, u), np.inf), zz)
    assert np.count_nonzero(depth) == len(expected)
    for key, zz in expected.items():
        assert abs(depth[key] - zz) < 1e-9
    # two points on one ray: the nearer wins, in either order, and with splatting
    ray = np.array([[0.1, 0.05, 1.0]])
    for pair in (np.vstack([ray, 0.5 * ray]), np.vstack([0.5 * ray, ray])):
        for r in (0, 1, 2):
            d = zbuffer(pair, K, T, radius_px=r)
            assert np.count_nonzero(d) == (2 * r + 1) ** 2
            np.testing.assert_allclose(d[d > 0], 0.5, atol=1e-12)
    # a sparse front surface hides a dense one behind it, splats included
    g = np.arange(-0.1, 0.1001, 0.02)  # 2.4 pixels apart at 0.5 m
    front = np.array([[x, y, 0.5] for x in g for y in g])
    g = np.arange(-0.4, 0.4001, 0.01)  # 0.6 pixels apart at 1 m, beyond the front's footprint
    back = np.array([[x, y, 1.0] for x in g for y in g])
    d = zbuffer(np.vstack([back, front]), K, T, radius_px=1)
    uv, _ = project(K, T, front)
    lo, hi = np.floor(uv.min(axis=0)).astype(int), np.ceil(uv.max(axis=0)).astype(int)
    np.testing.assert_allclose(d[lo[1] : hi[1] + 1, lo[0] : hi[0] + 1], 0.5, atol=1e-12)
    assert np.sum(np.abs(d - 1.0) < 1e-12) > 1000
    # points behind the camera or outside the image leave nothing
    assert not zbuffer(np.array([[0.0, 0.0, -1.0], [5.0, 0.0, 1.0]]), K, T).any()
    assert not zbuffer(np.zeros((0, 3)), K, T).any()


def test_look_at_camera_centres_the_target_and_holds_the_points():
    rng = np.random.default_rng(2)
    target = np.array([0.4, 0.1, 0.05])
    pts = target + rng.normal(0, 0.08, (300, 3))
    for viewpoint in (np.array([0.4, -0.3, 0.6]), np.array([0.4, 0.1, 0.8]), np.array([1.0, 0.1, 0.05])):
        K, T = look_at_camera(viewpoint, target, pts, 0.004)
        R = T[:3, :3]
        np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-12)
        assert np.linalg.det(R) == pytest.approx(1.0)
        np.testing.assert_allclose(T[:3, 3], viewpoint)
        dist = np.linalg.norm(target - viewpoint)
        np.testing.assert_allclose(R[:, 2], (target - viewpoint) / dist, atol=1e-12)  # optical axis
        assert K.fx == K.fy == pytest.approx(dist / 0.004)  # pixel_m wide at the target
        assert K.width % 2 == 1 and K.height % 2 == 1
        uv, z = project(K, T, target[None])
        np.testing.assert_allclose(uv[0], [(K.width - 1) / 2, (K.height - 1) / 2], atol=1e-9)
        uv, z = project(K, T, pts)
        assert np.all(z > 0)
        assert np.all(uv >= 0) and np.all(uv[:, 0] <= K.width - 1) and np.all(uv[:, 1] <= K.height - 1)
        # just large enough: a point reaches within a few pixels of a border
        margin = min(uv[:, 0].min(), K.width - 1 - uv[:, 0].max(), uv[:, 1].min(), K.height - 1 - uv[:, 1].max())
        assert margin < 4
        # the image x axis is horizontal (no roll) where the view is not vertical
        if abs(R[2, 2]) < 0.99:
            assert abs(R[2, 0]) < 1e-12 and R[2, 1] < 0  # y points down


def test_fusing_zbuffered_clouds_reconstructs_the_cloth():
    # the loop's path: the object's points and the camera centre -> virtual camera -> depth -> TSDF
    pts = cloth_grid()
    vol = TSDFVolume.around(pts)
    K, T = look_at_camera(np.array([0.05, -0.3, 0.55]), pts.mean(axis=0), pts, 0.005)
    depth = zbuffer(pts, K, T)
    # the splats' weighted average is unbiased on this oblique surface (the nearest depth alone sits
    # ~2.5 mm too near): measured |mean| 0.03 mm, median 0.14 mm inside
    err = (depth - plane_depth(K, T, UP, 0.0))[plane_depth(K, T, UP, 0.0, half=0.14) > 0]
    assert abs(err.mean()) < 2e-4 and np.median(np.abs(err)) < 5e-4
    vol.integrate(depth, K, T)
    verts, normals = vol.surface()
    assert len(verts) > 1000
    inner = np.abs(verts[:, :2]).max(axis=1) < 0.14
    assert np.abs(verts[inner, 2]).max() < 0.4 * VOXEL  # measured 1.4 mm
    assert np.abs(verts[:, 2]).max() < VOXEL  # measured 4.1 mm at the edges, where splats overhang
    assert np.median(normals[:, 2]) > 0.99


# ---------------------------------------------------------------------------------------------------------
# refused input


@pytest.mark.parametrize("kwargs", [
    {"voxel": 0.0}, {"voxel": float("nan")}, {"truncation": -0.01}, {"truncation": 0.004},
    {"max_weight": 0.0}, {"margin": -0.01}, {"max_voxels": 1.5}, {"max_voxels": True}, {"max_voxels": 4},
])
def test_invalid_config(kwargs):
    with pytest.raises(BadInput):
        TSDFConfig(**kwargs)


@pytest.mark.parametrize("lower, upper", [
    (np.zeros(2), np.ones(2)), (np.zeros(3), np.ones((1, 3))), (np.array([0.0, 0, np.nan]), np.ones(3)),
    (np.zeros(3), np.array([1.0, 1, np.inf])), (np.zeros(3), np.array([1.0, 0.0, 1.0])),
    (np.ones(3), np.zeros(3)), (np.zeros(3), np.ones(3)),  # the last: 200^3 voxels > max_voxels
])
def test_invalid_bounds(lower, upper):
    with pytest.raises(BadInput):
        TSDFVolume(lower, upper)


def test_invalid_around():
    with pytest.raises(BadInput):
        TSDFVolume.around(np.zeros((0, 3)))
    with pytest.raises(BadInput):
        TSDFVolume.around(np.zeros((4, 2)))
    with pytest.raises(BadInput):
        TSDFVolume.around(np.array([[0.0, 0.0, np.nan]]))


def test_invalid_integrate_input():
    vol = fronto_volume()
    depth, I4 = fronto_depth(), np.eye(4)
    V = len(vol.centres())
    scaled = np.diag([2.0, 2.0, 2.0, 1.0])
    bad_calls = [
        lambda: vol.integrate(depth[:-1], K_SMALL, I4),
        lambda: vol.integrate(depth.T, K_SMALL, I4),
        lambda: vol.integrate(depth, K_SMALL, I4[:3]),
        lambda: vol.integrate(depth, K_SMALL, scaled),
        lambda: vol.integrate(depth, K_SMALL, np.full((4, 4), np.nan)),
        lambda: vol.integrate(depth, K_SMALL, I4, warped=np.zeros((V - 1, 3))),
        lambda: vol.integrate(depth, K_SMALL, I4, warped=np.zeros((V, 2))),
        lambda: vol.integrate(depth, K_SMALL, I4, warped=np.full((V, 3), np.nan)),
        lambda: vol.integrate(depth, K_SMALL, I4, warped=lambda x: x[:10]),
        lambda: vol.integrate(depth, K_SMALL, I4, weight=0.0),
        lambda: vol.integrate(depth, K_SMALL, I4, weight=float("inf")),
        lambda: vol.integrate(depth, "camera", I4),
    ]
    for call in bad_calls:
        with pytest.raises(BadInput):
            call()
    assert np.all(vol.weight == 0)  # nothing was fused by a refused call


def test_invalid_zbuffer_and_camera_input():
    K = CameraIntrinsics(64, 48, 60.0, 60.0, 31.5, 23.5)
    pts = np.array([[0.0, 0.0, 1.0]])
    for call in (
        lambda: zbuffer(np.zeros((3, 2)), K, np.eye(4)),
        lambda: zbuffer(np.array([[0.0, np.inf, 1.0]]), K, np.eye(4)),
        lambda: zbuffer(pts, K, np.eye(3)),
        lambda: zbuffer(pts, K, np.eye(4), radius_px=-1),
        lambda: zbuffer(pts, K, np.eye(4), radius_px=1.5),
        lambda: look_at_camera(np.zeros(3), np.zeros(3), pts, 0.005),  # viewpoint = target
        lambda: look_at_camera(np.zeros(3), np.ones(3), -pts, 0.005),  # a point behind the camera
        lambda: look_at_camera(np.zeros(3), np.ones(3), pts, 0.0),
        lambda: look_at_camera(np.zeros(2), np.ones(3), pts, 0.005),
        lambda: look_at_camera(np.zeros(3), np.ones(3), np.ones((2, 2)), 0.005),
        lambda: look_at_camera(np.zeros(3), np.array([0.0, 0.0, 1.0]), np.array([[1.0, 0.0, 1e-4]]), 0.005),
    ):
        with pytest.raises(BadInput):
            call()
