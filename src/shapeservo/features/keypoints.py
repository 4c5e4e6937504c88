"""Keypoint features: a points of the object stacked into S in R^{3a} (001 II, IV-B).

001 detects K keypoints with a self-supervised network and keeps the a of them that lie in a
region of interest (ROI), a = 4 in its tasks (IV-A, footnote 3). Two stand-ins need no network:

- keypoints-oracle: ORACLE, the simulator's vertices at the task's indices (ObjectInfo.keypoints),
  simulation only; it separates control from perception.
- keypoints-tracked: from the cloud alone, a points chosen by farthest-point sampling in the ROI
  of the start cloud, then followed onto every new cloud by registering the start cloud to it:
  ``registration="cpd"`` (default), rigid then non-rigid Coherent Point Drift
  (:mod:`shapeservo.tracking.cpd_tracker`); ``"icp"``, rigid ICP of the whole start cloud, then of
  a patch around each keypoint.

Which is better depends on the object. On a rope, rigid registration slides along the rope's
axis, which nothing on a tube's surface pins (rope-docking-v0 at the tool's 0.04 rad/s: ICP up to
54 mm off, CPD at most 4 mm, whose mixture must cover the whole rope, ends included). On a
resampled sheet CPD's centroids wander along the surface by millimetres where ICP's patches hold
(a rigidly moved sheet: CPD at most 8-9 mm, ICP 3-4 mm).

The registration is ICP written here on NumPy/SciPy rather than Open3D's ``registration_icp``:
Open3D gathers correspondences over threads in no fixed order, so its sums, and its results, may
differ in the last bits from run to run; and point-to-point ICP (all Open3D offers without target
normals) is biased by a millimetre or more on independently resampled clouds, where point-to-plane
is not (a rigidly moved sheet of 2000 points: 0.6-1.5 mm against under 0.2 mm per registration).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from shapeservo.cloud_ops import estimate_normals, farthest_point_indices, voxel_downsample
from shapeservo.errors import BadInput, NotFitted
from shapeservo.tracking.cpd import check_parameter
from shapeservo.tracking.cpd_tracker import CPDTracker, CPDTrackerConfig
from shapeservo.types import ObjectInfo, Percept, check_number

Roi = tuple[tuple[float, float, float], tuple[float, float, float]]
REGISTRATIONS = ("cpd", "icp")
# an ICP iteration whose update moves no coordinate of the transform by more than this has converged
ICP_TOLERANCE = 1e-9
# ICP leaves alone the motions whose singular value is below this fraction of the largest. The
# whole cloud constrains nearly everything; a keypoint's small patch (point-to-plane only) cannot
# see sliding along a flat surface, and there the whole cloud's prediction must stand instead.
GLOBAL_RCOND = 1e-3
LOCAL_RCOND = 0.05


@dataclass(frozen=True)
class OracleKeypointsConfig:
    """a = ``count`` keypoints; the task's ObjectInfo.keypoints must name as many vertices."""

    count: int = 4

    def __post_init__(self) -> None:
        check_number("keypoints-oracle.count", self.count, integer=True, at_least=1)


class OracleKeypointsFeature:
    """ORACLE, simulation only: s (3a,) the ground-truth vertices (V, 3) at ObjectInfo.keypoints, in
    that order. ``reset(info)`` takes the indices; dim = 3 * count is known before it."""

    learned = False
    config_class = OracleKeypointsConfig
    point_dim = 3
    unit = "m"

    def __init__(self, cfg: OracleKeypointsConfig | None = None) -> None:
        self.cfg = cfg or OracleKeypointsConfig()
        self.dim = 3 * self.cfg.count
        self._indices: np.ndarray | None = None

    def reset(self, info: ObjectInfo) -> None:
        """Take the vertex indices (a,) from ``info.keypoints``; BadInput unless it names ``count``."""
        if info.keypoints is None:
            raise BadInput("keypoints-oracle: the task gives no keypoint vertex indices (ObjectInfo.keypoints)")
        if len(info.keypoints) != self.cfg.count:
            raise BadInput(f"keypoints-oracle: the task names {len(info.keypoints)} keypoints, the config "
                           f"count is {self.cfg.count}")
        self._indices = np.array(info.keypoints, dtype=int)

    def fit(self, percepts: Sequence[Percept]) -> None:
        """Nothing to learn."""

    def __call__(self, percept: Percept) -> np.ndarray:
        if self._indices is None:
            raise NotFitted("keypoints-oracle: call reset(ObjectInfo(keypoints=...)) first")
        if percept.gt_vertices is None:
            raise BadInput("keypoints-oracle needs ground-truth vertices (simulation only)")
        vertices = np.asarray(percept.gt_vertices)
        if self._indices.max() >= len(vertices):
            raise BadInput(f"keypoints-oracle: vertex index {self._indices.max()} out of range for "
                           f"{len(vertices)} vertices")
        return vertices[self._indices].ravel()


@dataclass(frozen=True)
class TrackedKeypointsConfig:
    """a = ``count`` keypoints. ``window`` m: radius of each keypoint's patch of start points (its
    local registration) and of the ball in which a current cloud must show ``min_points`` points
    for the keypoint to count as visible. ``max_step`` m: the farthest a material point moves
    between consecutive clouds (their correspondence distance). ``max_jump`` m: the farthest it
    moves between the start and a cloud out of time order (the goal); a restart's correspondence
    distance starts there and halves. ``voxel`` m: grid of the start cloud the whole-cloud
    registration moves; its correspondence distance halves from ``max_step`` (or ``max_jump``)
    down to two voxels. ``normal_radius`` m, ``normal_max_nn``: the neighbourhood of each current
    point's normal. ``min_points``: correspondences a registration needs. ``iterations``: ICP
    iterations per distance. ``registration``: "cpd" or "icp" (the module docstring compares
    them); ``cpd_*``: the CPD tracker's settings. ``slide_weight``: share of the offset along the
    surface in the whole-cloud registration (see :func:`rigid_step`); on a 20 x 10 cm curved sheet
    of 2000 resampled points, 0 tracks a rigid motion within 0.3 mm but lets the keypoints slide by
    up to 9.5 cm once the sheet twists by 1.5 cm; 0.1 gives 2.5-3.6 mm and 15 mm."""

    count: int = 4
    registration: str = "cpd"
    window: float = 0.02
    max_step: float = 0.02
    max_jump: float = 0.1
    voxel: float = 0.004
    normal_radius: float = 0.01
    normal_max_nn: int = 30
    min_points: int = 10
    iterations: int = 30
    slide_weight: float = 0.1
    cpd_points: int = 300
    cpd_beta: float = 1.0
    cpd_lamb: float = 2.0
    cpd_w: float = 0.1
    cpd_min_share: float = 0.1

    def __post_init__(self) -> None:
        check_number("keypoints-tracked.count", self.count, integer=True, at_least=1)
        if self.registration not in REGISTRATIONS:
            raise BadInput(f"keypoints-tracked.registration must be one of {REGISTRATIONS}, got {self.registration!r}")
        check_number("keypoints-tracked.window", self.window, above=0)
        check_number("keypoints-tracked.max_step", self.max_step, above=0)
        check_number("keypoints-tracked.max_jump", self.max_jump, at_least=self.max_step)
        check_number("keypoints-tracked.voxel", self.voxel, above=0)
        check_number("keypoints-tracked.normal_radius", self.normal_radius, above=0)
        check_number("keypoints-tracked.normal_max_nn", self.normal_max_nn, integer=True, at_least=3)
        check_number("keypoints-tracked.min_points", self.min_points, integer=True, at_least=6)
        check_number("keypoints-tracked.iterations", self.iterations, integer=True, at_least=1)
        check_number("keypoints-tracked.slide_weight", self.slide_weight, at_least=0, at_most=1)
        check_number("keypoints-tracked.cpd_points", self.cpd_points, integer=True, at_least=4)
        check_parameter("keypoints-tracked.cpd_beta", self.cpd_beta)
        check_parameter("keypoints-tracked.cpd_lamb", self.cpd_lamb)
        check_number("keypoints-tracked.cpd_w", self.cpd_w, at_least=0, at_most=0.99)
        check_number("keypoints-tracked.cpd_min_share", self.cpd_min_share, at_least=0, at_most=1)

    def tracker_config(self) -> CPDTrackerConfig:
        """The CPD tracker's settings: the voxel grid, the step between clouds, and a median distance
        of half the window from the cloud as the mark of a lost track."""
        return CPDTrackerConfig(points=self.cpd_points, voxel=self.voxel, beta=self.cpd_beta, lamb=self.cpd_lamb,
                                w=self.cpd_w, max_step=self.max_step, lost=self.window / 2,
                                min_share=self.cpd_min_share)


def rigid_step(points: np.ndarray, targets: np.ndarray, normals: np.ndarray, slide_weight: float,
               rcond: float) -> np.ndarray:
    """(4, 4) small rigid motion (rotation about the centroid) taking ``points`` (N, 3) towards their
    partners ``targets`` (N, 3): linearised least squares of each offset's component along the
    partner's unit normal (N, 3), weight 1, plus its component along the surface, weight
    ``slide_weight`` (0: point-to-plane, 1: point-to-point). Point-to-plane is exact where the
    surface curves but blind to sliding along it; the sliding share lets edges hold it, at the cost
    of the nearest-neighbour noise of a resampled cloud. Motions whose singular value lies below
    ``rcond`` of the largest are left out: there the initial guess stands instead of noise."""
    centre = points.mean(axis=0)
    arms = points - centre
    radius = max(float(np.sqrt(np.mean(np.sum(arms**2, axis=1)))), 1e-12)  # rotation columns in metres
    jacobian = np.zeros((len(points), 3, 6))  # d(offset)/d(rotation vector * radius, translation)
    jacobian[:, 0, 1], jacobian[:, 0, 2], jacobian[:, 1, 2] = arms[:, 2], -arms[:, 1], arms[:, 0]
    jacobian[:, :, :3] -= jacobian[:, :, :3].transpose(0, 2, 1)  # w x arm
    jacobian[:, :, :3] /= radius
    jacobian[:, :, 3:] = np.eye(3)
    weight = slide_weight * np.eye(3) + (1.0 - slide_weight) * normals[:, :, None] * normals[:, None, :]
    weighted = weight @ jacobian
    hessian = np.einsum("nab,nac->bc", jacobian, weighted)
    x = np.linalg.pinv(hessian, rcond=rcond**2, hermitian=True) @ np.einsum("nac,na->c", weighted, targets - points)
    rotation = Rotation.from_rotvec(x[:3] / radius).as_matrix()
    transform = np.eye(4)
    transform[:3, :3], transform[:3, 3] = rotation, centre + x[3:] - rotation @ centre
    return transform


def apply(transform: np.ndarray, points: np.ndarray) -> np.ndarray:
    """``points`` (N, 3) moved by ``transform`` (4, 4)."""
    return points @ transform[:3, :3].T + transform[:3, 3]


def icp(source: np.ndarray, target: cKDTree, normals: np.ndarray, init: np.ndarray, distances: Sequence[float],
        iterations: int, min_matches: int, slide_weight: float, rcond: float) -> tuple[np.ndarray, int]:
    """ICP with the metric of :func:`rigid_step`: the (4, 4) transform taking ``source`` (N, 3) onto
    the cloud of ``target`` whose points have unit ``normals`` (M, 3), refined from ``init`` at each
    correspondence distance (m) of ``distances`` in turn (nearest neighbours within it), and the
    number of correspondences at its last iteration. Stops as soon as fewer than ``min_matches``
    points have a partner (the caller then refuses the transform)."""
    transform = init.copy()
    matches = 0
    for distance in distances:
        for _ in range(iterations):
            moved = apply(transform, source)
            dist, idx = target.query(moved, distance_upper_bound=distance)
            found = np.isfinite(dist)
            matches = int(found.sum())
            if matches < min_matches:
                return transform, matches
            update = rigid_step(moved[found], target.data[idx[found]], normals[idx[found]], slide_weight, rcond)
            transform = update @ transform
            if np.max(np.abs(update - np.eye(4))) < ICP_TOLERANCE:
                break
    return transform, matches


def coarse_to_fine(coarse: float, fine: float) -> list[float]:
    """Correspondence distances (m) from ``coarse`` halving while above ``fine``, then ``fine``."""
    distances = []
    while coarse > fine:
        distances.append(coarse)
        coarse /= 2
    return [*distances, fine]


@dataclass(frozen=True)
class _Start:
    """The start cloud the keypoints were chosen on: cloud (M, 3) on the voxel grid, keypoints (a, 3),
    patches: a arrays (P_k, 3) of its points within the window of each, and the ROI it used; with
    CPD, the tracker whose reference is ``cloud`` and the keypoints' indices (a,) into it."""

    cloud: np.ndarray
    keypoints: np.ndarray
    patches: tuple[np.ndarray, ...]
    roi: Roi | None
    tracker: CPDTracker | None = None
    indices: np.ndarray | None = None


@dataclass(frozen=True)
class _Last:
    """The last cloud read: its stamp (s), the rigid motion (4, 4) taking the start cloud to it, and
    poses (a, 4, 4) taking each keypoint's start patch to it."""

    stamp: float
    motion: np.ndarray
    poses: np.ndarray


class TrackedKeypointsFeature:
    """s: (3a,) a keypoints followed on the cloud alone, in the order farthest-point sampling chose them.

    Choice: on the start cloud, farthest-point sampling among its points inside ObjectInfo.roi (all
    points when None), from the point farthest from their centroid; each keypoint keeps its patch
    of start points within ``window``. Every later cloud: the start cloud is registered onto it
    (rigid ICP from the last cloud's pose, ``max_step``), which predicts each patch's pose from its
    last one; each patch is then registered onto the cloud from that prediction, point-to-plane, in
    the directions its surface constrains. Registering the start, never the last frame, onto each
    cloud keeps errors from adding up and makes s nearly a function of the shape alone: the same
    cloud gives the same keypoints (within 1 mm) whether reached frame by frame or by a restart.
    A keypoint with fewer than ``min_points`` current points within ``window`` of its prediction
    is occluded and keeps the prediction; a cloud the start no longer matches is BadInput.

    With ``registration="cpd"`` the start cloud is the CPD tracker's reference (its voxel
    centroids thinned to ``cpd_points``), the keypoints are chosen among those points, and every
    cloud registers the reference rigidly, then non-rigidly (``cpd_beta``, ``cpd_lamb`` in CPD's
    normalised units, ``cpd_w`` the outlier share); the keypoints are the registered reference at
    their indices. An occluded keypoint (fewer than ``min_points`` within ``window`` of its rigid
    prediction) takes the rigid step's position, since the non-rigid one folds hidden parts onto
    the visible rim.

    Time order (PointCloud.stamp): a cloud stamped later than the last one read continues from
    it; any other (the first after ``fit`` or ``reset``, or one stamped no later than the last)
    restarts: the start cloud is registered onto it from where it was chosen, coarse to fine from
    ``max_jump``. In the loop, ``fit`` gets the exploration, whose first percept is the start, and
    chooses the keypoints there; the goal percept, read next, restarts from the start; the
    exploration's first percept, stamped before the goal (the task records the goal, then resets
    the world's clock to the start), restarts again; the rest of the exploration and the servo
    continue frame to frame. So no cloud is tracked from the goal. ``reset`` forgets the last
    cloud and keeps the keypoints ``fit`` chose unless the ROI changed; without ``fit``, the first
    cloud after ``reset`` chooses them. Nothing is random: the same clouds give the same s.
    """

    learned = True
    config_class = TrackedKeypointsConfig
    point_dim = 3
    unit = "m"

    def __init__(self, cfg: TrackedKeypointsConfig | None = None) -> None:
        self.cfg = cfg or TrackedKeypointsConfig()
        self.dim = 3 * self.cfg.count
        self._roi: Roi | None = None
        self._fitted: _Start | None = None
        self._start: _Start | None = None
        self._last: _Last | None = None

    def reset(self, info: ObjectInfo) -> None:
        """Start an episode in ``info.roi``: forget the last cloud; keep the fitted start if its ROI is this one."""
        self._roi = info.roi
        if self._fitted is not None and self._fitted.roi != info.roi:
            self._fitted = None
        self._start, self._last = self._fitted, None
        if self._start is not None and self._start.tracker is not None:
            self._start.tracker.restart()

    def fit(self, percepts: Sequence[Percept]) -> None:
        """Choose the keypoints on ``percepts[0]``, the start of the exploration; the rest are not read."""
        if len(percepts) == 0:
            raise BadInput("keypoints-tracked: fit needs at least one percept (the start)")
        points, _ = self._points(percepts[0])
        self._fitted = self._start = self._choose(points)
        self._last = None

    @property
    def keypoints(self) -> np.ndarray:
        """(a, 3) the keypoints on the start cloud; NotFitted before one was chosen."""
        if self._start is None:
            raise NotFitted("keypoints-tracked: no start cloud yet; call fit(percepts) or read a percept")
        return self._start.keypoints.copy()

    def _points(self, percept: Percept) -> tuple[np.ndarray, float]:
        """The percept's cloud (N, 3) and stamp (s); BadInput unless it has ``count`` finite points."""
        if percept.cloud is None:
            raise BadInput("keypoints-tracked needs a percept with a cloud")
        points = np.asarray(percept.cloud.points, dtype=float)
        stamp = float(percept.cloud.stamp)
        if points.ndim != 2 or points.shape[1] != 3:
            raise BadInput(f"keypoints-tracked: cloud points must have shape (N, 3), got {points.shape}")
        if not np.all(np.isfinite(points)) or not np.isfinite(stamp):
            raise BadInput("keypoints-tracked: the cloud has non-finite points or stamp")
        if len(points) < self.cfg.count:
            raise BadInput(f"keypoints-tracked: {len(points)} points, need at least count = {self.cfg.count}")
        return points, stamp

    def _choose(self, points: np.ndarray) -> _Start:
        """The start: keypoints by farthest-point sampling among ``points`` (N, 3) inside the ROI."""
        tracker = None
        if self.cfg.registration == "cpd":
            tracker = CPDTracker(self.cfg.tracker_config())
            tracker.reset(points)
            points = tracker.reference
        inside = np.arange(len(points))
        if self._roi is not None:
            lower, upper = (np.asarray(b) for b in self._roi)
            inside = inside[np.all((points >= lower) & (points <= upper), axis=1)]
        if len(inside) < self.cfg.count:
            raise BadInput(f"keypoints-tracked: {len(inside)} points inside the ROI {self._roi}, need "
                           f"count = {self.cfg.count}")
        indices = inside[farthest_point_indices(points[inside], self.cfg.count)]
        keypoints = points[indices]
        if tracker is not None:
            return _Start(points, keypoints, (), self._roi, tracker, indices)
        tree = cKDTree(points)
        patches = tuple(points[tree.query_ball_point(k, self.cfg.window)] for k in keypoints)
        return _Start(voxel_downsample(points, self.cfg.voxel), keypoints, patches, self._roi)

    def __call__(self, percept: Percept) -> np.ndarray:
        c = self.cfg
        points, stamp = self._points(percept)
        if self._start is None:
            self._start = self._choose(points)
            self._last = _Last(stamp, np.eye(4), np.broadcast_to(np.eye(4), (c.count, 4, 4)))
            return self._start.keypoints.flatten()
        start, last = self._start, self._last
        if start.tracker is not None:  # the tracker keeps the time order itself; fit and reset restart it
            tracked = start.tracker.track(points, stamp)
            predicted = tracked.rigid[start.indices]
            visible = cKDTree(points).query_ball_point(predicted, c.window, return_length=True) >= c.min_points
            return np.where(visible[:, None], tracked.points[start.indices], predicted).ravel()
        tree = cKDTree(points)
        # the metric ignores a normal's sign; facing the camera when there is one
        towards = np.zeros(3) if percept.frame is None else percept.frame.camera_position
        normals = estimate_normals(points, c.normal_radius, c.normal_max_nn, towards)
        # ends two voxels close: the start's voxel centroids lie that near a true partner, and a
        # start point whose surface is hidden now finds no false one at the hole's rim
        fine = min(2 * c.voxel, c.max_step)
        if last is not None and stamp > last.stamp:
            init, previous = last.motion, last.poses
            global_distances, local_distances = coarse_to_fine(c.max_step, fine), [c.max_step]
        else:  # no predecessor (the goal, or a cloud from before the last one): restart from the start
            init, previous = np.eye(4), np.broadcast_to(np.eye(4), (c.count, 4, 4))
            global_distances = coarse_to_fine(c.max_jump, fine)
            local_distances = coarse_to_fine(min(c.window, c.max_jump), c.max_step)
        motion, matches = icp(start.cloud, tree, normals, init, global_distances, c.iterations, c.min_points,
                              c.slide_weight, GLOBAL_RCOND)
        if matches < c.min_points:
            raise BadInput(f"keypoints-tracked: lost track, {matches} points of the start cloud within "
                           f"{global_distances[-1]} m of this one, need {c.min_points}")
        change = motion @ np.linalg.inv(init)
        poses = np.empty((c.count, 4, 4))
        for k, (keypoint, patch) in enumerate(zip(start.keypoints, start.patches)):
            predicted = change @ previous[k]
            visible = tree.query_ball_point(apply(predicted, keypoint[None])[0], c.window, return_length=True)
            poses[k] = predicted
            if visible >= c.min_points and len(patch) >= c.min_points:
                refined, found = icp(patch, tree, normals, predicted, local_distances, c.iterations,
                                     c.min_points, 0.0, LOCAL_RCOND)
                if found >= c.min_points:
                    poses[k] = refined
        self._last = _Last(stamp, motion, poses)
        return np.stack([apply(pose, k[None])[0] for pose, k in zip(poses, start.keypoints)]).ravel()
