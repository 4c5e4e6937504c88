"""Paper 000's occlusion-removing front end (000 VI): deformation-graph tracking (VI-A) alternating
with TSDF fusion (VI-B), as a Tracker stage of the loop.

A reference surface lives in a canonical frame (the first cloud's). Each live cloud is answered in
three steps:

1. tracking: the graph (``tracking/graph.py``, eq. 6-7) moves the reference surface onto the live
   cloud; the parts the camera does not see follow through the as-rigid-as-possible term;
2. fusion: the live cloud, z-buffered into the depth image of a virtual camera at its viewpoint
   (``tracking/fusion.py``), is integrated into the canonical TSDF volume through the estimated
   deformation (eq. 8 and its weighted update): every voxel centre is warped into the live frame
   and compared with the depth there; occluded voxels keep what earlier frames saw;
3. the canonical surface is extracted by marching cubes and, every ``rebase_every`` clouds, the
   parts of it that extend the reference sideways (surface first seen now) join the reference
   (the graph keeps its nodes and transforms; the reference's own points never move).

The answer is the completed cloud: the live points (what the camera sees) and the reference as
tracked onto this cloud where no live point lies within ``gap`` (the previously seen but now
occluded parts; a part unseen for more than ``forget_after`` clouds is left out), thinned
together to one point per ``answer_voxel`` cell, live points first. The
perception resamples every frame to a fixed count, so the fewer pixels the object shows the denser
its live points lie, while the filled-in reference keeps ``track_voxel``'s spacing: unthinned, a
band hiding 30 % of a sheet held 9 % of the answer's points and a feature that counts points
(fpfh-pca's histogram, its pose block's centroid) saw the sheet 6 mm toward its seen side
(tests/test_graph_tsdf.py). The goal's cloud, tracked as a sequence of its own, is thinned alike.

Steps 2-3 of a cloud give the next cloud's tracking nothing but, every ``rebase_every`` clouds,
the grown reference, so they run in a worker process (:class:`Fusion`, which holds the volume,
through ``tracking/remote.py``) while the next cloud is tracked (the second core): a cloud is
answered once it is tracked and its fusion is joined during the next call, after that call's
tracking; a cloud whose fusion grows the reference waits for it before answering. The answers are
those of running the steps one after the other, whatever the processes' timing. ``flush()`` waits
for the last fusion (``surface`` does too).

Departures: the paper fuses the sensor's depth image; the loop hands trackers a segmented cloud
(only the object's points), so the depth image is rendered from that cloud (which also keeps the
background out of the volume). The paper's answer is the warped model alone; ours keeps the
camera's own points (thinned) where it has them (the model's visible part lags the cloth by
millimetres).
Point i is not the same material point from one answer to the next, so this tracker suits features
of the whole cloud (fpfh-pca), and the cpd tracker the point-wise ones.
"""

from __future__ import annotations

from concurrent.futures import Future
from dataclasses import dataclass, field

import numpy as np
from scipy import ndimage
from scipy.spatial import cKDTree

from shapeservo.cloud_ops import estimate_normals, voxel_downsample
from shapeservo.errors import BadInput
from shapeservo.tracking.fusion import DepthView, TSDFConfig, TSDFVolume
from shapeservo.tracking.graph import DeformationGraph, GraphConfig, GraphTracker
from shapeservo.tracking.remote import InThread, Remote
from shapeservo.types import PointCloud, check_number

MIN_SURFACE = 16  # vertices a surface needs to serve as the reference


def _graph() -> GraphConfig:
    """000's lambda_reg = 30 balances a data term over a dense depth image (some 10^4 to 10^5 points
    on the object); ours sums over about 10^3 (the surface thinned to 6 mm), so the same balance is
    lambda_reg = 1 (on cloth-occluded-v0's swinging cloth, 30 lets the visible part lag by 7-9 mm
    within 25 frames, 1 by 2 mm). The point-to-point weight 1: at 0.1 (5 iterations) the fit lost
    the swinging cloth of mask seed 11 and left mask seed 10's visible part at 5.5 mm against 2.4.
    Neither holds a slide along the surface, which nearest neighbours see only at its edges: the
    tests' sheet shifted in its own plane by 3.7 mm a frame left the model 24 mm behind after 12
    frames with 5 iterations and 18 with 10 (13 and 7 at 0.1; the answer's live points cover the
    seen part). Five Gauss-Newton iterations a frame: on mask seeds 10-13 and body seeds 10-11 of
    benchmarks/occlusion_tracking.py (seeds its tables do not use) the occluded part's error
    averaged 6.23 mm with 5, 6.44 with 6, 6.24 with 7 and 6.68 with 10 (5 to 7 are level within
    the runs' noise), and 7.30 with 4 (body seed 11 at 12.3 mm), at about half a frame's time of 10.
    Correspondences within 2 cm under a Huber weight beyond 3 mm: within 1 cm and unweighted the
    swinging cloth's motion outran them, within 2 cm unweighted a hidden part next to the visible
    one was drawn onto its rim. Damping 0.1: with the regulariser this weak, a cluster of nodes
    whose points lose their correspondences during a fit turns freely (on mask seed 0 at frame 23
    six such nodes turned by 53 degrees and moved up to 11 cm in one fit, and the occluded part's
    error went from 7 to 21 mm); the damping, large beside an unseen node's rotational terms and
    small beside a seen node's data, holds them. Half the last motion repeated (predict 0.5) starts
    each fit nearer the swinging cloth: over six 150-frame runs of cloth-occluded-v0 the occluded
    part's error went from 5.62 to 5.21 mm with the damping, and to 5.07 with both (at 1 it rose)."""
    return GraphConfig(max_distance=0.02, robust=0.003, iterations=5, lambda_reg=1.0, lambda_point=1.0,
                       damping=0.1, predict=0.5)


def _tsdf() -> TSDFConfig:
    return TSDFConfig(margin=0.05)


@dataclass(frozen=True)
class GraphTSDFConfig:
    """pixel_m: the virtual camera's pixel at the object's distance; splat_px: each point's splat
    radius in pixels; normal_radius m, normal_neighbours: the live normals' neighbourhood (Open3D);
    track_voxel m: the reference is the surface thinned to one point per cell of this size;
    rebase_every: the fused surface's new parts join the reference every that many clouds (a
    rebase costs about as much as a fit); gap m: the answer adds the tracked reference's points
    farther than this from every live point (the parts the camera does not see); band m: fusion
    updates the voxels within this of the surface (the surface grows by up to that much a frame);
    projective (off by default): the graph's fit is given the virtual camera's depth image of the
    live cloud, and a reference point it does not show is unseen (``GraphConfig.outline``).
    Nearest neighbours alone slide a still cloth toward the box sweeping beside it (44 mm in 6 s,
    benchmarks/still_drift.py; projective: 3.7 mm), but on the moving cloth of
    benchmarks/occlusion_tracking.py they keep the hidden part nearer (mask seed 0: 5.8 against
    8.9 mm on the occluded part, unthinned); graph, tsdf: the tracking and fusion settings
    (``_graph``: correspondences within 2 cm, Huber-weighted, 5 Gauss-Newton iterations; the
    volume 5 cm beyond the first cloud); answer_voxel m: the answer is thinned to one point per
    occupied cell of this size, the centroid of its live points, else of its added reference
    points (:func:`completed_on_grid`; None: the live points as the perception gives them and the
    added reference points as they are); forget_after: a reference point that no live point has
    come within ``gap`` of for more than this many clouds leaves the answer until one does again
    (None: it stays). A part hidden by an occluder is seen again once the occluder has passed;
    reference that the fit's in-plane slide (``_graph``) carried past the cloth's edge never is,
    and with None the answer kept it as a fringe of cloth that is not there. On mask seeds 10-13
    and body seeds 10-11 of benchmarks/occlusion_tracking.py the occluded part's error averaged
    5.65 mm with 30, 5.87 with 60 and 6.01 with None, the visible part's 2.19, 2.55 and 2.69 mm;
    fusion_process: fusion runs in a worker process (False: on
    a thread of this one, where it holds Python's global interpreter lock against the tracking for
    much of its time: on the clouds of mask seed 0 of benchmarks/occlusion_tracking.py, run after
    one another, a frame took 56 and 65 ms p50 in a process against 71 and 76 on a thread)."""

    pixel_m: float = 0.004
    splat_px: int = 1
    normal_radius: float = 0.015
    normal_neighbours: int = 30
    track_voxel: float = 0.006
    rebase_every: int = 5
    gap: float = 0.006
    band: float = 0.02
    projective: bool = False
    answer_voxel: float | None = 0.006
    forget_after: int | None = 30
    fusion_process: bool = True
    graph: GraphConfig = field(default_factory=_graph)
    tsdf: TSDFConfig = field(default_factory=_tsdf)

    def __post_init__(self) -> None:
        for name in ("pixel_m", "normal_radius", "track_voxel", "gap", "band"):
            check_number(f"graph-tsdf.{name}", getattr(self, name), above=0)
        if self.answer_voxel is not None:
            check_number("graph-tsdf.answer_voxel", self.answer_voxel, above=0)
        check_number("graph-tsdf.splat_px", self.splat_px, integer=True, at_least=0)
        check_number("graph-tsdf.rebase_every", self.rebase_every, integer=True, at_least=1)
        if self.forget_after is not None:
            check_number("graph-tsdf.forget_after", self.forget_after, integer=True, at_least=0)
        check_number("graph-tsdf.normal_neighbours", self.normal_neighbours, integer=True, at_least=3)


def completed_on_grid(live: np.ndarray, unseen: np.ndarray, voxel: float) -> np.ndarray:
    """The answer thinned: live (N, 3) and the tracked reference's unseen points (M, 3) on one grid
    of ``voxel`` m cells fixed in the world (cell floor(p / voxel)) -> (C, 3), one point per
    occupied cell: the centroid of its live points where it has any, else of its reference points.
    Written out in NumPy: Open3D's voxel_down_sample averages whatever lies in a cell, and its grid
    starts at the cloud it is given."""
    both = np.concatenate([live, unseen])
    cells = np.floor(both / voxel).astype(np.int64)
    cells -= cells.min(axis=0)
    span = cells.max(axis=0) + 1
    keys = (cells[:, 0] * span[1] + cells[:, 1]) * span[2] + cells[:, 2]
    keep = np.ones(len(both), dtype=bool)
    keep[len(live):] = ~np.isin(keys[len(live):], keys[:len(live)])
    _, cell, counts = np.unique(keys[keep], return_inverse=True, return_counts=True)
    kept = both[keep]
    return np.stack([np.bincount(cell, weights=kept[:, a]) for a in range(3)], axis=1) / counts[:, None]


def _view(points: np.ndarray, viewpoint: np.ndarray, cfg: GraphTSDFConfig) -> DepthView:
    """The virtual camera's depth image of ``points`` (N, 3) seen from ``viewpoint``."""
    return DepthView.of(points, viewpoint, cfg.pixel_m, cfg.splat_px)


class Fusion:
    """Steps 2-3 of the tracker (module docstring) and what they keep: the canonical TSDF volume,
    its surface, the reference that surface grows and the skinning of the voxel centres on the
    graph's nodes. It lives in the tracker's worker process (``GraphTSDFConfig.fusion_process``)."""

    def __init__(self, cfg: GraphTSDFConfig) -> None:
        self.cfg = cfg
        self._volume: TSDFVolume | None = None
        self._graph: DeformationGraph | None = None
        self._skin: tuple[np.ndarray, np.ndarray] | None = None  # the voxel centres' skinning (fixed nodes)
        self._surface = np.zeros((0, 3))  # (P, 3) the canonical surface after the last cloud
        self._reference = self._reference_normals = np.zeros((0, 3))  # (M, 3) canonical
        self._grown_last: tuple[np.ndarray, np.ndarray] | None = None  # what the last fuse grew, until adopted

    def surface(self) -> np.ndarray:
        """(P, 3) the canonical surface after the last cloud fused."""
        return self._surface

    def start(self, points: np.ndarray, viewpoint: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """A volume around ``points`` (N, 3) holding them alone; the reference (M, 3) and its normals
        (M, 3): the surface thinned. BadInput (and the last state kept) when the surface is too small."""
        volume = TSDFVolume.around(points, self.cfg.tsdf)
        surface, normals = self._integrate(volume, _view(points, viewpoint, self.cfg))
        self._volume, self._surface, self._graph, self._skin, self._grown_last = volume, surface, None, None, None
        self._reference, self._reference_normals = self._thinned(surface, normals)
        return self._reference, self._reference_normals

    def follow(self, graph: DeformationGraph) -> None:
        """Take the graph built on the reference (its nodes fixed until the next ``start``) and
        skin the voxel centres on it."""
        assert self._volume is not None
        self._graph, self._skin = graph, graph.skinning(self._volume.centres())

    def _integrate(self, volume: TSDFVolume, view: DepthView, warped: np.ndarray | None = None,
                   voxels: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Fuse the depth image ``view`` into ``voxels`` (all when None) through their ``warped``
        centres (None: identity); the new canonical surface (P, 3) and its normals (P, 3)."""
        volume.integrate(view.depth, view.intrinsics, view.T_world_cam, warped, voxels=voxels)
        surface, normals = volume.surface()
        if len(surface) < MIN_SURFACE:
            raise BadInput(f"graph-tsdf tracker: the fused surface has {len(surface)} vertices, need {MIN_SURFACE}")
        return surface, normals

    def _thinned(self, surface: np.ndarray, normals: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The surface thinned to ``track_voxel``, each point with the normal of its nearest vertex."""
        points = voxel_downsample(surface, self.cfg.track_voxel)
        return points, normals[cKDTree(surface).query(points)[1]]

    def _grown(self, surface: np.ndarray, normals: np.ndarray, live: np.ndarray, rotations: np.ndarray,
               translations: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
        """The reference (M', 3) and its normals with the fused surface's points that extend it
        sideways (None: nothing new): farther than one ``track_voxel`` from every reference point,
        but within half of one of its tangent plane there, and seen now: warped by the node
        transforms (``rotations``, ``translations``), within ``gap`` of a point of the cloud just
        fused, ``live`` (N, 3). A point off that plane is a second layer that a misplaced warp
        fused beside the surface, not new surface: the reference's own points never move, so the
        warp's errors do not feed back into it (with the whole fused surface as the reference they
        did: over four 150-frame runs of cloth-occluded-v0 the occluded part's error averaged 8.3 mm
        against 7.0). A point this cloud does not show is surface that earlier misplaced warps
        smeared into the volume, or surface seen since the last rebase and hidden now, which joins
        at a later rebase whose cloud shows it: without this test, on mask seeds 10-13 and body
        seeds 10-11 of benchmarks/occlusion_tracking.py the occluded part's error averaged 6.23 mm
        against 6.01 and the visible part's 3.44 against 2.69; with any cloud fused since the last
        rebase showing it instead, body seed 11's occluded error was 12.5 mm against 6.4
        (forget_after 30). (It does not stop the reference from growing where the fit slides
        in-plane: on a servo episode of cloth-occluded-v0 it still grew to 2.4-3 times the points of
        the cloth; see ``forget_after``.)"""
        points, point_normals = self._thinned(surface, normals)
        distance, nearest = cKDTree(self._reference).query(points)
        offset = np.abs(np.einsum("ij,ij->i", points - self._reference[nearest], self._reference_normals[nearest]))
        new = (distance > self.cfg.track_voxel) & (offset < self.cfg.track_voxel / 2)
        if new.any():
            assert self._graph is not None
            warped = self._graph.warp(points[new], rotations, translations)
            new[new] = cKDTree(live).query(warped, distance_upper_bound=self.cfg.gap)[0] <= self.cfg.gap
        if not new.any():
            return None
        return (np.concatenate([self._reference, points[new]]),
                np.concatenate([self._reference_normals, point_normals[new]]))

    def _band(self) -> np.ndarray:
        """Flat indices of the voxels within ``band`` of the canonical surface (a cube around each)."""
        assert self._volume is not None
        volume = self._volume
        shape = np.array(volume.shape)
        cells = np.clip(((self._surface - volume.lower) / volume.voxel).astype(int), 0, shape - 1)
        near = np.zeros(volume.shape, dtype=bool)
        near[tuple(cells.T)] = True
        reach = 2 * int(np.ceil(self.cfg.band / volume.voxel)) + 1
        return np.flatnonzero(ndimage.maximum_filter(near, size=reach))

    def fuse(self, points: np.ndarray, viewpoint: np.ndarray, view: DepthView | None, rotations: np.ndarray,
             translations: np.ndarray, rebase: bool) -> tuple[np.ndarray, np.ndarray] | None:
        """Fusion of one tracked cloud (steps 2-3): its depth image (``view``, made here from its
        points seen from ``viewpoint`` when None) integrated through the node transforms, the
        surface extracted, and (``rebase``) the grown reference, or None (kept until ``adopt`` takes it)."""
        assert self._volume is not None and self._graph is not None and self._skin is not None
        voxels = self._band()
        idx, weights = self._skin
        warped = self._graph.warp(self._volume.centres()[voxels], rotations, translations,
                                  skin=(idx[voxels], weights[voxels]))
        depth = view if view is not None else _view(points, viewpoint, self.cfg)
        self._surface, normals = self._integrate(self._volume, depth, warped, voxels)
        self._grown_last = self._grown(self._surface, normals, points, rotations, translations) if rebase else None
        return self._grown_last

    def adopt(self) -> None:
        """Take the last fusion's grown reference as the reference (the tracker has rebased its graph on it)."""
        assert self._grown_last is not None
        self._reference, self._reference_normals = self._grown_last
        self._grown_last = None


class GraphTSDFTracker:
    """``reset(cloud)`` starts the volume and the graph on ``cloud``; ``__call__(cloud)`` -> the
    completed surface in the live frame. Clouds need their ``viewpoint``. Deterministic.
    The first ``reset`` starts the fusion's worker process (about a second), which ``close()``
    ends, or the tracker's collection; a later ``reset`` starts a new one if it has died."""

    config_class = GraphTSDFConfig

    def __init__(self, cfg: GraphTSDFConfig | None = None) -> None:
        self.cfg = cfg or GraphTSDFConfig()
        self._graph = GraphTracker(self.cfg.graph)
        self._fusion: Remote | InThread | None = None  # holds the Fusion, started by the first reset
        self._started = False  # a reset has succeeded
        self._clouds = 0  # answered since the reset
        self._seen = np.zeros(0, dtype=np.int64)  # (M,) the last cloud (count) each reference point was seen on
        self._pending: Future[tuple[np.ndarray, np.ndarray] | None] | None = None  # the last call to the fusion

    @property
    def graph_tracker(self) -> GraphTracker:
        """The deformation-graph tracker, to inspect (its reference, state and warp); calling its
        reset, rebase or fit would put it out of step with the volume."""
        return self._graph

    @property
    def surface(self) -> np.ndarray:
        """(P, 3) the canonical surface after the last cloud's fusion (waited for, so the fusion's
        BadInput or RemoteDied can come out here, as from ``flush``); (0, 3) before a reset."""
        self.flush()
        if not self._started or self._fusion is None:
            return np.zeros((0, 3))
        return self._fusion.call("surface").result()

    def _checked(self, cloud: PointCloud) -> tuple[np.ndarray, np.ndarray]:
        if not isinstance(cloud, PointCloud):
            raise BadInput(f"graph-tsdf tracker: expected a PointCloud, got {type(cloud).__name__}")
        if cloud.viewpoint is None:
            raise BadInput("graph-tsdf tracker: the cloud has no viewpoint (the camera's optical centre)")
        if len(cloud) < MIN_SURFACE:
            raise BadInput(f"graph-tsdf tracker: {len(cloud)} points, need at least {MIN_SURFACE}")
        return cloud.points, cloud.viewpoint

    def flush(self) -> None:
        """Wait for the last cloud's fusion and let what it added to the reference take effect;
        its BadInput (a fused surface too small to go on with) comes out here."""
        pending, self._pending = self._pending, None
        if pending is not None:
            grown = pending.result()
            if grown is not None:
                self._graph.rebase(grown[0])
                # the new points are seen on the cloud whose fusion grew them (the last one counted)
                self._seen = np.concatenate([self._seen, np.full(len(grown[0]) - len(self._seen), self._clouds)])
                self._fusion.call("adopt")  # before the next fusion, which grows it further

    def reset(self, cloud: PointCloud) -> None:
        """A volume around ``cloud`` holding it alone, and a graph on its surface at the identity."""
        points, viewpoint = self._checked(cloud)
        if self._pending is not None:  # the last sequence's fusion: let it end, keep nothing of it
            self._pending.exception()
            self._pending = None
        if self._fusion is None or not self._fusion.alive:
            self._fusion = (Remote if self.cfg.fusion_process else InThread)(Fusion, self.cfg)
        self._started = False
        reference, _ = self._fusion.call("start", points, viewpoint).result()
        self._graph.reset(reference)
        self._fusion.call("follow", self._graph.graph).result()
        self._started = True
        self._clouds = 0
        self._seen = np.zeros(len(reference), dtype=np.int64)

    def close(self) -> None:
        """End the fusion's worker (a later ``reset`` starts a new one)."""
        self._pending, self._started = None, False
        if self._fusion is not None:
            self._fusion.close()
            self._fusion = None

    def __call__(self, cloud: PointCloud) -> PointCloud:
        """Track, fuse, extract (module docstring); the completed cloud: the live points and the
        tracked reference where they leave a gap, thinned (``answer_voxel``). BadInput on a bad
        cloud; TrackLost when the graph has lost the object (its state then stands)."""
        if not self._started or self._fusion is None:
            raise BadInput("graph-tsdf tracker: no reference yet; call reset(cloud) first")
        points, viewpoint = self._checked(cloud)
        c = self.cfg
        normals = estimate_normals(points, c.normal_radius, c.normal_neighbours, viewpoint)
        tree = cKDTree(points)
        view = _view(points, viewpoint, c) if c.projective else None
        fit = self._graph.fit(points, normals, tree, view)  # while the last cloud is fused
        self.flush()
        self._clouds += 1
        rebase = self._clouds % c.rebase_every == 0
        self._pending = self._fusion.call("fuse", points, viewpoint, view, fit.rotations, fit.translations, rebase)
        if rebase:  # the next cloud is tracked on the grown reference
            self.flush()
        far = tree.query(fit.warped, distance_upper_bound=c.gap)[0] > c.gap
        seen = self._seen[:len(far)]  # the reference the fit saw (a rebase above appends to it)
        seen[~far] = self._clouds
        if c.forget_after is not None:
            far &= self._clouds - seen <= c.forget_after
        unseen = fit.warped[far]
        completed = (np.concatenate([points, unseen]) if c.answer_voxel is None
                     else completed_on_grid(points, unseen, c.answer_voxel))
        return PointCloud(completed, frame=cloud.frame, stamp=cloud.stamp, viewpoint=viewpoint)
