"""Plain data passed between the stages of the loop (docs/architecture.md).

All arrays are NumPy float64 at stage boundaries unless stated otherwise; shapes are
validated on construction and a mismatch raises :class:`~shapeservo.errors.BadInput`.
Camera frames use the OpenCV convention (x right, y down, z forward).
"""

from __future__ import annotations

import math
import numbers
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np

from shapeservo.errors import BadInput

# The segmentation label of the manipulated object in simulated frames (0 background, 2 the robot).
OBJECT_LABEL = 1


def as_array(
    name: str,
    value: Any,
    shape: Sequence[int | None],
    dtype: Any = np.float64,
    finite: bool = False,
    copy: bool = True,
) -> np.ndarray:
    """Return ``value`` as a read-only array of ``dtype`` whose shape matches ``shape``: a copy, or
    with ``copy=False`` a read-only view of ``value`` where it already is such an array (for a
    caller that only reads it at once, as a hot path that copies it elsewhere anyway; the view's
    flag is all that keeps it from writing to the caller's array).

    ``None`` in ``shape`` matches any length. An integer ``dtype`` takes only integral values within
    its range (numpy would truncate 1.7 to 1, wrap 300 to 44 in uint8, and turn a float image in
    [0, 1] into zeros). Raises BadInput naming ``name`` otherwise.
    """
    try:
        if np.iscomplexobj(value) and np.dtype(dtype).kind != "c":
            raise TypeError("complex values")  # numpy would drop the imaginary part with a warning
        if np.dtype(dtype).kind in "iu":
            _check_integers(value, np.dtype(dtype))
        arr = np.array(value, dtype=dtype, copy=True) if copy else np.asarray(value, dtype=dtype).view()
    except (TypeError, ValueError, OverflowError) as exc:
        raise BadInput(f"{name}: cannot convert to {np.dtype(dtype).name} array ({exc})") from exc
    if arr.ndim != len(shape) or any(s is not None and s != a for s, a in zip(shape, arr.shape)):
        want = "(" + ", ".join("*" if s is None else str(s) for s in shape) + ")"
        raise BadInput(f"{name}: expected shape {want}, got {arr.shape}")
    if finite and not np.all(np.isfinite(arr)):
        raise BadInput(f"{name}: contains non-finite values")
    arr.setflags(write=False)
    return arr


def _check_integers(value: Any, dtype: np.dtype) -> None:
    """ValueError unless every element of ``value`` is an integer that ``dtype`` (an integer dtype)
    holds; an array of a dtype that casts safely to it (the common case) is not scanned."""
    source = np.asarray(value)
    if source.dtype.kind == "b" or np.can_cast(source.dtype, dtype, casting="safe"):
        return
    if source.dtype.kind in "iuf" and source.size:
        limits = np.iinfo(dtype)
        low, high = np.min(source), np.max(source)
        # a float bound of max itself rounds up to 2^bits (2^63 would wrap): below max + 1, exact
        below_top = high < float(limits.max) + 1.0 if source.dtype.kind == "f" else high <= limits.max
        if not (low >= limits.min and below_top):  # NaN fails too
            raise ValueError(f"values from {low} to {high}, beyond [{limits.min}, {limits.max}]")
        if source.dtype.kind == "f" and not np.all(np.floor(source) == source):
            raise ValueError("non-integral values")


def check_number(
    name: str,
    value: Any,
    *,
    integer: bool = False,
    at_least: float | None = None,
    above: float | None = None,
    at_most: float | None = None,
) -> None:
    """Raise BadInput naming ``name`` unless ``value`` is a finite real number (an integer when
    ``integer``; never a bool) with ``at_least <= value``, ``above < value`` and ``value <= at_most``."""
    ok = isinstance(value, numbers.Integral if integer else numbers.Real) and not isinstance(value, bool)
    ok = ok and (isinstance(value, numbers.Integral) or math.isfinite(value))
    ok = ok and (at_least is None or value >= at_least) and (above is None or value > above)
    if not (ok and (at_most is None or value <= at_most)):
        bounds = " and ".join(f"{op} {b:g}" for op, b in ((">=", at_least), (">", above), ("<=", at_most))
                              if b is not None)
        want = ("an integer" if integer else "a finite number") + (f" {bounds}" if bounds else "")
        raise BadInput(f"{name} must be {want}, got {value!r}")


def _check_stamp(name: str, value: Any) -> None:
    """BadInput unless ``value`` is a real number (s). A NaN or future stamp is a time the loop's
    frame gate refuses as a stale frame (an event, the frame not kept), so it is let through here."""
    if isinstance(value, bool) or not isinstance(value, numbers.Real):
        raise BadInput(f"{name} must be a number of seconds, got {value!r}")


def check_numbers(name: str, value: Any, n: int) -> tuple[float, ...]:
    """``value`` as a tuple of ``n`` finite floats; raises BadInput naming ``name`` otherwise."""
    if isinstance(value, str | bytes) or not isinstance(value, Sequence | np.ndarray) or len(value) != n:
        raise BadInput(f"{name} must be {n} numbers, got {value!r}")
    for k, v in enumerate(value):
        check_number(f"{name}[{k}]", v)
    return tuple(float(v) for v in value)


@dataclass(frozen=True)
class CameraIntrinsics:
    """Pinhole intrinsics of a ``width`` x ``height`` image: focal lengths and principal point in pixels."""

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float

    def __post_init__(self) -> None:
        for name in ("width", "height"):
            check_number(f"intrinsics.{name}", getattr(self, name), integer=True, at_least=1)
        for name in ("fx", "fy"):
            check_number(f"intrinsics.{name}", getattr(self, name), above=0)
        for name in ("cx", "cy"):
            check_number(f"intrinsics.{name}", getattr(self, name))

    @classmethod
    def from_fovy(cls, width: int, height: int, fovy_deg: float) -> CameraIntrinsics:
        """Square pixels, f = 0.5 H / tan(fovy / 2), centre ((W-1)/2, (H-1)/2) as MuJoCo renders."""
        f = 0.5 * height / np.tan(np.deg2rad(fovy_deg) / 2.0)
        return cls(width, height, float(f), float(f), (width - 1) / 2.0, (height - 1) / 2.0)

    @property
    def matrix(self) -> np.ndarray:
        """K: (3, 3)."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])


@dataclass(frozen=True)
class ObjectInfo:
    """Facts about the manipulated object that a task knows and a stage may need.

    kind: "rope", "cloth", ... label: its segmentation label in simulated frames. radius: the
    cross-section radius (m) of a rod-like object, or None. keypoints: indices into the ground-truth
    vertices of the material points a keypoint feature follows (001 IV-A: a points in the region
    of interest), or None. roi: (lower (3,), upper (3,)) world box (m) in which keypoints are
    chosen, or None for the whole cloud. task: the registered name of the task the object belongs
    to (a simulated task's), or None where no task vouches for it (a lab file's object): a stage
    trained offline on one task's data refuses another task's object. Stages receive it in
    ``reset(info)``, so no stage hard-codes a task's constant.
    """

    kind: str = "object"
    label: int = OBJECT_LABEL
    radius: float | None = None
    keypoints: tuple[int, ...] | None = None
    roi: tuple[tuple[float, float, float], tuple[float, float, float]] | None = None
    task: str | None = None

    def __post_init__(self) -> None:
        if self.task is not None and not (isinstance(self.task, str) and self.task):
            raise BadInput(f"ObjectInfo.task must be a task's name or None, got {self.task!r}")
        if self.radius is not None and not (np.isfinite(self.radius) and self.radius > 0):
            raise BadInput(f"ObjectInfo.radius must be a positive number of metres or None, got {self.radius}")
        if self.keypoints is not None:
            if not self.keypoints or any(not isinstance(i, int | np.integer) or i < 0 for i in self.keypoints):
                raise BadInput(f"ObjectInfo.keypoints must be non-negative vertex indices, got {self.keypoints!r}")
            object.__setattr__(self, "keypoints", tuple(int(i) for i in self.keypoints))
        if self.roi is not None:
            lower, upper = (as_array(f"ObjectInfo.roi[{k}]", b, (3,), finite=True) for k, b in enumerate(self.roi))
            if np.any(lower >= upper):
                raise BadInput(f"ObjectInfo.roi: lower {lower} must lie below upper {upper} on every axis")
            object.__setattr__(self, "roi", (tuple(map(float, lower)), tuple(map(float, upper))))


@dataclass(frozen=True)
class Frame:
    """One RGB-D capture.

    depth: (H, W) metres along the optical axis; 0 or NaN where there is no return.
    rgb: (H, W, 3) uint8 or None. segmentation: (H, W) int32 object labels or None (simulation).
    T_world_cam: (4, 4) pose of the camera (OpenCV axes) in the world. views: the frames other
    cameras captured at the same instant (002's two Ensenso cameras), fused by perception into
    one cloud; each has its own size, intrinsics and pose, and no views of its own. history: the
    frames this camera's stream delivered just before this one, newest first (003 III-B averages
    the last three depth images); each without views or history of its own.
    """

    depth: np.ndarray
    intrinsics: CameraIntrinsics
    T_world_cam: np.ndarray
    stamp: float = 0.0
    rgb: np.ndarray | None = None
    segmentation: np.ndarray | None = None
    views: tuple[Frame, ...] = ()
    history: tuple[Frame, ...] = ()

    def __post_init__(self) -> None:
        if not isinstance(self.intrinsics, CameraIntrinsics):
            raise BadInput(f"Frame.intrinsics must be CameraIntrinsics, got {type(self.intrinsics).__name__}")
        _check_stamp("Frame.stamp", self.stamp)
        h, w = self.intrinsics.height, self.intrinsics.width
        object.__setattr__(self, "depth", as_array("Frame.depth", self.depth, (h, w)))
        object.__setattr__(
            self, "T_world_cam", as_array("Frame.T_world_cam", self.T_world_cam, (4, 4), finite=True)
        )
        if self.rgb is not None:
            object.__setattr__(self, "rgb", as_array("Frame.rgb", self.rgb, (h, w, 3), np.uint8))
        if self.segmentation is not None:
            seg = as_array("Frame.segmentation", self.segmentation, (h, w), np.int32)
            object.__setattr__(self, "segmentation", seg)
        views = tuple(self.views)
        if any(not isinstance(v, Frame) or v.views or v.history for v in views):
            raise BadInput("Frame.views must be Frames without views of their own")
        object.__setattr__(self, "views", views)
        history = tuple(self.history)
        if any(not isinstance(f, Frame) or f.views or f.history for f in history):
            raise BadInput("Frame.history must be Frames without views or history of their own")
        object.__setattr__(self, "history", history)

    @property
    def all_views(self) -> tuple[Frame, ...]:
        """This frame (without its views) and every view, the captures perception fuses."""
        return (self if not self.views else replace(self, views=()), *self.views)

    @property
    def camera_position(self) -> np.ndarray:
        """(3,) optical centre in the world frame."""
        return self.T_world_cam[:3, 3]


@dataclass(frozen=True)
class PointCloud:
    """points: (N, 3) in ``frame``; normals: (N, 3) or None; colors: (N, 3) in [0, 1] or None;
    viewpoint: (3,) the optical centre of the camera that saw the points, in ``frame``, or None
    (a tracker's depth fusion projects the cloud from there)."""

    points: np.ndarray
    frame: str = "world"
    stamp: float = 0.0
    normals: np.ndarray | None = None
    colors: np.ndarray | None = None
    viewpoint: np.ndarray | None = None

    def __post_init__(self) -> None:
        _check_stamp("PointCloud.stamp", self.stamp)
        pts = as_array("PointCloud.points", self.points, (None, 3), finite=True)
        object.__setattr__(self, "points", pts)
        if self.viewpoint is not None:
            object.__setattr__(self, "viewpoint", as_array("PointCloud.viewpoint", self.viewpoint, (3,), finite=True))
        for attr in ("normals", "colors"):
            val = getattr(self, attr)
            if val is not None:
                object.__setattr__(self, attr, as_array(f"PointCloud.{attr}", val, (len(pts), 3)))

    def __len__(self) -> int:
        return len(self.points)


@dataclass(frozen=True)
class Force:
    """A force applied to the object (002 III): its application ``point`` (3,) and unit
    ``direction`` (3,) in the world frame (m), its ``magnitude`` in N (>= 0)."""

    point: np.ndarray
    direction: np.ndarray
    magnitude: float

    def __post_init__(self) -> None:
        object.__setattr__(self, "point", as_array("Force.point", self.point, (3,), finite=True))
        d = as_array("Force.direction", self.direction, (3,), finite=True)
        if not np.any(d):
            raise BadInput("Force.direction must be a non-zero vector")
        norm = float(np.linalg.norm(d))
        if not 0 < norm < np.inf:  # a huge (or tiny) direction: scaled first so that its norm is finite
            d = d / np.max(np.abs(d))
            norm = float(np.linalg.norm(d))
        object.__setattr__(self, "direction", as_array("Force.direction", d / norm, (3,)))
        check_number("Force.magnitude", self.magnitude, at_least=0)
        object.__setattr__(self, "magnitude", float(self.magnitude))

    @property
    def vector(self) -> np.ndarray:
        """(3,) magnitude times direction, N."""
        return self.magnitude * self.direction


@dataclass(frozen=True)
class TeachRecord:
    """One taught press sequence (002 III, the teach scenario): the known ``forces``, applied in
    order to the object's initial shape (one for a single press), seen in frame ``initial``
    before and in frame ``final`` after (the hand gone)."""

    forces: tuple[Force, ...]
    initial: Frame
    final: Frame

    def __post_init__(self) -> None:
        object.__setattr__(self, "forces", taught_forces("TeachRecord", self.forces))


@dataclass(frozen=True)
class TeachSample:
    """A TeachRecord perceived: the forces and the clouds PC_init, PC_teach of the two shapes."""

    forces: tuple[Force, ...]
    initial: PointCloud
    final: PointCloud

    def __post_init__(self) -> None:
        object.__setattr__(self, "forces", taught_forces("TeachSample", self.forces))


def taught_forces(name: str, forces: Any) -> tuple[Force, ...]:
    """``forces`` as a non-empty tuple of Forces, else BadInput."""
    forces = tuple(forces) if isinstance(forces, (list, tuple)) else forces
    if not isinstance(forces, tuple) or not forces or not all(isinstance(f, Force) for f in forces):
        raise BadInput(f"{name}.forces must be a non-empty sequence of Force, got {forces!r}")
    return forces


@dataclass(frozen=True)
class Percept:
    """What a Feature reads: the frame, its (tracked) cloud, and in simulation the ground truth.

    gt_vertices: (V, 3) object vertices from the simulator; only ``oracle-*`` features and the
    metrics may read it.
    """

    frame: Frame | None
    cloud: PointCloud | None
    gt_vertices: np.ndarray | None = None

    def __post_init__(self) -> None:
        if self.gt_vertices is not None:
            gt = as_array("Percept.gt_vertices", self.gt_vertices, (None, 3), finite=True)
            object.__setattr__(self, "gt_vertices", gt)


@dataclass(frozen=True)
class CommandSpace:
    """What a Robot's command ``u`` means and its hard limits.

    kind: e.g. "cartesian_velocity" (stacked gripper velocities), "joint_velocity", "tool_twist".
    labels: one name per component. velocity_limit: (n,) per-axis |u| bound in SI units.
    position_lower / position_upper: (n,) bounds of the integrated coordinate q (the workspace box
    for Cartesian commands, joint limits for joint commands). max_separation: for two stacked
    Cartesian points (n = 6), the largest distance (m) allowed between q[:3] and q[3:], or None.
    force_axes: the components that are force setpoints (N) rather than velocities, as a hand's
    force-controlled fingers (kind "force", 002 III-C): there u_i is the setpoint itself, q_i the
    measured force and q_target_i the setpoint in force; [position_lower_i, position_upper_i] bounds
    the setpoint (the fingertip force limit) and velocity_limit_i its rate of change (N/s).
    rotation_axes: () or three consecutive components (i, i + 1, i + 2) of q that are a rotation
    vector r (rad) of an orientation R = exp([r]x); u there is r's rate dr/dt as everywhere, which
    the robot turns at with the angular velocity w = J_l(r) dr/dt in the same frame for the tick
    (dR/dt = [w]x R: a UR's speedL turning getActualTCPPose's rotation vector). Safety keeps w
    within the velocity limit and the exact rotation in the box. coast_s: how long the robot may go on at its
    last command after ``apply`` returns (a velocity stream its controller holds until the next
    command or its own watchdog, s; 0 for a robot that stops with the command): the position and
    separation limits hold over dt + coast_s.
    """

    kind: str
    labels: tuple[str, ...]
    velocity_limit: np.ndarray
    position_lower: np.ndarray
    position_upper: np.ndarray
    max_separation: float | None = None
    force_axes: tuple[int, ...] = ()
    rotation_axes: tuple[int, ...] = ()
    coast_s: float = 0.0

    def __post_init__(self) -> None:
        n = len(self.labels)
        if n == 0:
            raise BadInput("CommandSpace: needs at least one component")
        for attr in ("velocity_limit", "position_lower", "position_upper"):
            object.__setattr__(self, attr, as_array(f"CommandSpace.{attr}", getattr(self, attr), (n,), finite=True))
        if self.max_separation is not None:
            if n != 6:
                raise BadInput(f"CommandSpace.max_separation needs two stacked 3-d points (n = 6), got n = {n}")
            if not (np.isfinite(self.max_separation) and self.max_separation > 0):
                raise BadInput(f"CommandSpace.max_separation must be a positive number, got {self.max_separation}")
        if np.any(self.velocity_limit <= 0):
            raise BadInput(f"CommandSpace.velocity_limit must be positive, got {self.velocity_limit}")
        axes = tuple(self.force_axes)
        if len(set(axes)) != len(axes) or any(not isinstance(i, int | np.integer) or not 0 <= i < n for i in axes):
            raise BadInput(f"CommandSpace.force_axes must be distinct component indices below {n}, got {axes!r}")
        object.__setattr__(self, "force_axes", tuple(int(i) for i in axes))
        turn = tuple(self.rotation_axes)
        first = turn[0] if turn and isinstance(turn[0], int | np.integer) and not isinstance(turn[0], bool) else None
        if turn and not (first is not None and 0 <= first <= n - 3 and turn == tuple(range(first, first + 3))):
            raise BadInput(f"CommandSpace.rotation_axes must be () or three consecutive component indices "
                           f"below {n}, got {turn!r}")
        if set(turn) & set(self.force_axes):
            raise BadInput(f"CommandSpace: rotation_axes {turn} and force_axes {self.force_axes} overlap")
        if turn and self.max_separation is not None:
            raise BadInput("CommandSpace: max_separation is for two stacked points, which a rotation vector is not")
        object.__setattr__(self, "rotation_axes", tuple(int(i) for i in turn))
        check_number("CommandSpace.coast_s", self.coast_s, at_least=0)
        if np.any(self.position_lower >= self.position_upper):
            raise BadInput("CommandSpace: position_lower must lie below position_upper on every axis")

    @property
    def dim(self) -> int:
        return len(self.labels)

    def hold(self, q_target: np.ndarray | None) -> np.ndarray:
        """(n,) the command that keeps the robot where it is: zero velocities, and on the force
        axes the setpoints ``q_target`` holds now, clipped into the force limit (0 where it is
        None or not finite), so a skipped tick does not open a hand's fingers mid-press."""
        u = np.zeros(self.dim)
        if self.force_axes and q_target is not None:
            f = list(self.force_axes)
            held = np.nan_to_num(np.asarray(q_target, dtype=float)[f], nan=0.0, posinf=0.0, neginf=0.0)
            u[f] = np.clip(held, self.position_lower[f], self.position_upper[f])  # never past the force limit
        return u

    @property
    def velocity_axes(self) -> np.ndarray:
        """(n,) bool: the components that are velocities (every one but ``force_axes``)."""
        mask = np.ones(self.dim, dtype=bool)
        mask[list(self.force_axes)] = False
        return mask

    def contains(self, q: np.ndarray) -> bool:
        """Whether coordinates q (n,) lie inside the position bounds and the separation limit."""
        q = as_array("CommandSpace.contains q", q, (self.dim,), finite=True)
        inside = bool(np.all(q >= self.position_lower) and np.all(q <= self.position_upper))
        if self.max_separation is None:
            return inside
        return inside and float(np.linalg.norm(q[:3] - q[3:])) <= self.max_separation


@dataclass(frozen=True)
class RobotState:
    """q: (n,) the integrated coordinate of the command space (gripper positions, joint angles),
    measured. q_target: (n,) where the actuators are driven to now (it leads q), or None when the
    robot does not report it. grasped: one bool per gripper, whether it still holds the object,
    or None when the robot cannot tell. stamp: the robot's clock (s)."""

    q: np.ndarray
    stamp: float = 0.0
    q_target: np.ndarray | None = None
    grasped: tuple[bool, ...] | None = None

    def __post_init__(self) -> None:
        _check_stamp("RobotState.stamp", self.stamp)
        object.__setattr__(self, "q", as_array("RobotState.q", self.q, (None,)))
        if self.q_target is not None:
            object.__setattr__(self, "q_target", as_array("RobotState.q_target", self.q_target, self.q.shape))
        if self.grasped is not None:
            object.__setattr__(self, "grasped", tuple(bool(g) for g in self.grasped))


@dataclass(frozen=True)
class ExplorationBatch:
    """The settled states an exploration visited, in order (the start first): s (M+1, m) features
    and q (M+1, n) robot coordinates. ds, du: (M, m), (M, n) consecutive differences, the
    (feature velocity, robot velocity) pairs that difference-based models fit (001 IV-B, 000 VII-B)."""

    s: np.ndarray
    q: np.ndarray

    def __post_init__(self) -> None:
        s = as_array("ExplorationBatch.s", self.s, (None, None), finite=True)
        object.__setattr__(self, "s", s)
        object.__setattr__(self, "q", as_array("ExplorationBatch.q", self.q, (len(s), None), finite=True))
        if len(s) < 2 or s.shape[1] < 1 or self.q.shape[1] < 1:
            raise BadInput(f"ExplorationBatch: needs at least 2 states of >= 1 component, got s {s.shape}, "
                           f"q {self.q.shape}")

    @property
    def ds(self) -> np.ndarray:
        return np.diff(self.s, axis=0)

    @property
    def du(self) -> np.ndarray:
        return np.diff(self.q, axis=0)

    @classmethod
    def from_differences(cls, ds: np.ndarray, du: np.ndarray) -> ExplorationBatch:
        """The batch whose consecutive differences are ds (M, m) and du (M, n), starting at zero."""
        ds = as_array("ds", ds, (None, None), finite=True)
        du = as_array("du", du, (len(ds), None), finite=True)
        with np.errstate(over="ignore", invalid="ignore"):  # an overflowing sum is refused as non-finite
            return cls(s=np.vstack([np.zeros((1, ds.shape[1])), np.cumsum(ds, axis=0)]),
                       q=np.vstack([np.zeros((1, du.shape[1])), np.cumsum(du, axis=0)]))


@dataclass(frozen=True)
class EpisodeLog:
    """Everything one episode recorded, one row per control tick.

    t: (T,) seconds since the servo started. s: (T, m) features. s_goal: (m,). q: (T, n) robot
    coordinates. u: (T, n) commands sent after Safety. gt_error: (T,) mean ground-truth vertex
    distance to the goal in m (NaN without ground truth). gt_axis_error: (T, 3) mean absolute
    vertex error per world axis or None. latency_ms: stage -> (T,) milliseconds.
    events: (time, text) from Safety and the loop. failure_reason: None on a clean run.
    feature_point_dim / feature_unit: s is made of points of this many components, in this unit
    (3 and "m" for stacked 3-d points; 1 and "" for a dimensionless vector such as PCA scores).
    funnel: (T, 2, m) the controller's bounds on the error s - s_goal at each tick, lower then
    upper (a funnel controller's, 001 (22)), or None for a controller without bounds.
    feature_ordered: False when s stacks an unordered set of points (a cloud): its error is then
    the symmetric Chamfer distance to the goal's set, not a per-point difference.
    """

    t: np.ndarray
    s: np.ndarray
    s_goal: np.ndarray
    q: np.ndarray
    u: np.ndarray
    gt_error: np.ndarray
    latency_ms: Mapping[str, np.ndarray]
    events: tuple[tuple[float, str], ...] = ()
    failure_reason: str | None = None
    gt_axis_error: np.ndarray | None = None
    info: Mapping[str, Any] = field(default_factory=dict)
    feature_point_dim: int = 1
    feature_unit: str = ""
    funnel: np.ndarray | None = None
    feature_ordered: bool = True

    def __post_init__(self) -> None:
        t = as_array("EpisodeLog.t", self.t, (None,))
        n = len(t)
        m = len(np.atleast_1d(self.s_goal))
        object.__setattr__(self, "t", t)
        object.__setattr__(self, "s_goal", as_array("EpisodeLog.s_goal", self.s_goal, (m,)))
        object.__setattr__(self, "s", as_array("EpisodeLog.s", self.s, (n, m)))
        object.__setattr__(self, "q", as_array("EpisodeLog.q", self.q, (n, None)))
        object.__setattr__(self, "u", as_array("EpisodeLog.u", self.u, (n, self.q.shape[1])))
        object.__setattr__(self, "gt_error", as_array("EpisodeLog.gt_error", self.gt_error, (n,)))
        lat = {k: as_array(f"EpisodeLog.latency_ms[{k}]", v, (n,)) for k, v in self.latency_ms.items()}
        object.__setattr__(self, "latency_ms", lat)
        if self.feature_point_dim < 1 or m % self.feature_point_dim:
            raise BadInput(f"EpisodeLog: feature_point_dim {self.feature_point_dim} does not divide m = {m}")
        if self.funnel is not None:
            object.__setattr__(self, "funnel", as_array("EpisodeLog.funnel", self.funnel, (n, 2, m)))

    @property
    def feature_error(self) -> np.ndarray:
        """(T,) RMS over the feature's points of their error norm, sqrt(mean_k ||s_k - s*_k||^2):
        a per-point error (per-component RMS when points have one component), in ``feature_unit``;
        it does not grow with the number of points. An unordered feature: the symmetric Chamfer
        distance of each tick's set to the goal's (``chamfer_distance``); NaN where s is not read."""
        k = len(self.s_goal) // self.feature_point_dim
        if not self.feature_ordered:
            from shapeservo.distances import chamfer_distance  # scipy stays out of a bare import of types

            goal = self.s_goal.reshape(k, self.feature_point_dim)
            return np.array([chamfer_distance(s.reshape(k, self.feature_point_dim), goal) if np.all(np.isfinite(s))
                             else np.nan for s in self.s])
        e = (self.s - self.s_goal).reshape(len(self.t), k, self.feature_point_dim)
        return np.sqrt(np.mean(np.sum(e**2, axis=2), axis=1))

