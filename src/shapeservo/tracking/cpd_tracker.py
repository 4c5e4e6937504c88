"""A deformable object followed from cloud to cloud by Coherent Point Drift (002 III).

The tracker keeps a reference, the first cloud it was given thinned to at most ``points`` points,
and answers every later cloud with that reference moved onto it: point i of the answer is always
the same material point, so the answer is correspondence-consistent, and parts that the camera
no longer sees follow the coherent displacement field of the parts it does (002 III-B).

Each cloud is registered in two steps, both onto the cloud thinned to a ``voxel`` grid: rigid CPD
(without scale) of the reference, then non-rigid CPD of the rigidly moved reference (``beta``,
``lamb`` in the normalised units of :mod:`shapeservo.tracking.cpd`; ``w`` the outlier share).
The reference itself, never the last answer, is registered every time, so errors do not add up
over frames. A cloud stamped later than the last one continues from the last rigid transform
with the last fit's sigma^2 widened by ``step``^2 (at most ``max_step``^2); any other
(the first, or one stamped no later than the last: a goal recorded out of time order) restarts
from the identity with CPD's own coarse start, so the answer depends on that cloud alone.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from shapeservo.cloud_ops import farthest_point_indices, voxel_downsample
from shapeservo.errors import BadInput, TrackLost
from shapeservo.tracking.cpd import check_parameter, nonrigid_cpd, rigid_cpd
from shapeservo.types import PointCloud, check_number


@dataclass(frozen=True)
class CPDTrackerConfig:
    """points: the reference's size (the first cloud's voxel centroids thinned by farthest-point
    sampling); voxel m: the grid every cloud is thinned to; beta, lamb, w: non-rigid CPD's kernel
    width, smoothness weight and outlier share; max_step m: how far a material point moves between
    consecutive clouds at most; step m: how far it typically moves (a continuation's EM starts at
    the last fit's variance plus step^2, capped at max_step^2); lost m: an answer whose median
    distance to the cloud exceeds this plus the cloud's own point spacing (the median distance
    from a point to its nearest neighbour: a sparse cloud lies farther from any point) has lost
    the object; min_share: so has a cloud that fills fewer voxels than this share of the first
    cloud's (most of the object gone: the registration of a few points says nothing; a strip of
    a fifth of a sheet still tracks its keypoints within 1.2-3.4 mm, so the default leaves it
    alone); rank: the kernel eigenpairs the
    non-rigid step keeps (None: all); iterations, tolerance: each EM's limits. A restart's EM
    starts coarse and needs them tight: at tolerance 1e-3 it stops 5-10 mm short on a 20 cm sheet,
    so that a cloud reached by restart and the same cloud reached frame by frame disagree; at 1e-5
    they agree within about 1 mm."""

    points: int = 300
    voxel: float = 0.005
    beta: float = 1.0
    lamb: float = 2.0
    w: float = 0.1
    max_step: float = 0.02
    step: float = 0.005
    lost: float = 0.01
    min_share: float = 0.1
    rank: int | None = 40
    iterations: int = 100
    tolerance: float = 1e-5

    def __post_init__(self) -> None:
        check_number("cpd-tracker.points", self.points, integer=True, at_least=4)
        for name in ("voxel", "max_step", "step", "lost"):
            check_number(f"cpd-tracker.{name}", getattr(self, name), above=0)
        for name in ("beta", "lamb"):
            check_parameter(f"cpd-tracker.{name}", getattr(self, name))
        check_number("cpd-tracker.w", self.w, at_least=0, at_most=0.99)
        check_number("cpd-tracker.min_share", self.min_share, at_least=0, at_most=1)
        check_number("cpd-tracker.iterations", self.iterations, integer=True, at_least=1)
        if self.rank is not None:
            check_number("cpd-tracker.rank", self.rank, integer=True, at_least=1)
        check_number("cpd-tracker.tolerance", self.tolerance, at_least=0)


@dataclass(frozen=True)
class Tracked:
    """The reference registered onto a cloud: points (M, 3), and rigid (M, 3) its rigid step alone,
    the prediction for parts the camera does not see (where the non-rigid step can fold them onto
    the visible rim, as 002 III-A describes)."""

    points: np.ndarray
    rigid: np.ndarray


@dataclass(frozen=True)
class _Last:
    """The last cloud answered: its stamp (s), the rigid part (4, 4) of its registration and the
    variance (m^2) the rigid step ended at."""

    stamp: float
    rigid: np.ndarray
    sigma2: float


class CPDTracker:
    """``reset(cloud)`` takes the reference; ``track(points, stamp)`` -> (M, 3) the reference moved
    onto ``points`` (N, 3); ``__call__(PointCloud) -> PointCloud`` the same as a Tracker stage.
    Deterministic: the same clouds give the same answers."""

    config_class = CPDTrackerConfig

    def __init__(self, cfg: CPDTrackerConfig | None = None) -> None:
        self.cfg = cfg or CPDTrackerConfig()
        self._reference: np.ndarray | None = None
        self._last: _Last | None = None
        self._cells = 0  # the voxels the reference's cloud filled

    @property
    def reference(self) -> np.ndarray:
        """(M, 3) the reference points; BadInput before ``reset``."""
        if self._reference is None:
            raise BadInput("cpd tracker: no reference yet; call reset(cloud) first")
        return self._reference.copy()

    def reset(self, cloud: PointCloud | np.ndarray) -> None:
        """Take the reference from ``cloud`` and forget the last answer."""
        points = self._thinned(cloud)
        cells = len(points)
        if len(points) > self.cfg.points:
            points = points[farthest_point_indices(points, self.cfg.points)]
        if len(points) < 4:
            raise BadInput(f"cpd tracker: the reference has {len(points)} distinct points after thinning to "
                           f"{self.cfg.voxel} m, need 4")
        self._reference, self._last, self._cells = points, None, cells

    def restart(self) -> None:
        """Forget the last answer: the next cloud is registered from scratch."""
        self._last = None

    def _thinned(self, cloud: PointCloud | np.ndarray) -> np.ndarray:
        points = np.asarray(cloud.points if isinstance(cloud, PointCloud) else cloud, dtype=float)
        if points.ndim != 2 or points.shape[1] != 3 or not np.all(np.isfinite(points)):
            raise BadInput(f"cpd tracker: a cloud must be finite (N, 3) points, got shape {points.shape}")
        if len(points) < 4:
            raise BadInput(f"cpd tracker: {len(points)} points, need at least 4")
        return voxel_downsample(points, self.cfg.voxel)

    def track(self, points: np.ndarray, stamp: float) -> Tracked:
        """The reference registered onto ``points`` (N, 3) stamped ``stamp`` s. BadInput when the
        cloud is unusable, TrackLost when the registration has lost the object (the last answer
        then stands for the next cloud)."""
        c = self.cfg
        reference = self.reference
        check_number("cpd tracker: stamp", stamp)
        target = self._thinned(points)
        if len(target) < 4:
            raise BadInput(f"cpd tracker: {len(target)} points after thinning to {c.voxel} m, need 4")
        if len(target) < c.min_share * self._cells:
            raise TrackLost(f"cpd tracker: lost track, the cloud fills {len(target)} voxels of {c.voxel} m against "
                            f"the first cloud's {self._cells} (min_share {c.min_share:g}): most of the object is gone")
        follows = self._last is not None and stamp > self._last.stamp
        start = self._last.rigid if follows else np.eye(4)
        # a continuation starts from where the last fit ended, widened by a step of motion at most
        sigma2 = min(c.max_step**2, self._last.sigma2 + c.step**2) if follows else None
        initial = reference @ start[:3, :3].T + start[:3, 3]
        try:
            rigid = rigid_cpd(target, initial, w=c.w, scale=False, max_iterations=c.iterations,
                              tolerance=c.tolerance, sigma2=sigma2)
            warped = nonrigid_cpd(target, rigid.moved, beta=c.beta, lamb=c.lamb, w=c.w, max_iterations=c.iterations,
                                  tolerance=c.tolerance, sigma2=max(rigid.sigma2, (c.voxel / 2) ** 2),
                                  low_rank=None if c.rank is None else min(c.rank, len(reference)))
        except BadInput as exc:
            raise TrackLost(f"cpd tracker: lost track ({exc})") from exc
        tree = cKDTree(target)
        distance = float(np.median(tree.query(warped.moved)[0]))
        spacing = float(np.median(tree.query(target, k=2)[0][:, 1]))
        if not distance <= c.lost + spacing:
            raise TrackLost(f"cpd tracker: lost track, the registered reference lies {distance:.4f} m (median) "
                           f"from the cloud, more than {c.lost} m beyond its point spacing {spacing:.4f} m")
        step = np.eye(4)
        step[:3, :3], step[:3, 3] = rigid.rotation, rigid.translation
        self._last = _Last(float(stamp), step @ start, rigid.sigma2)
        return Tracked(warped.moved, rigid.moved)

    def __call__(self, cloud: PointCloud) -> PointCloud:
        """The reference moved onto ``cloud``, in its frame and with its stamp."""
        return PointCloud(self.track(cloud.points, cloud.stamp).points, frame=cloud.frame, stamp=cloud.stamp,
                          viewpoint=cloud.viewpoint)
