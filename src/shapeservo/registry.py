"""Name -> factory registries for tasks, perceptions, trackers, features, models and controllers.

A factory is either a callable or a lazy ``"module:attribute"`` string, so heavy imports (torch,
mujoco) happen only when the name is built, as Gymnasium's entry points do. Every registered stage
has a frozen ``config_class`` whose ``__post_init__`` checks its fields with :func:`check_number`.
"""

from __future__ import annotations

import difflib
import importlib
from collections.abc import Callable, Iterator
from typing import Any, Generic, TypeVar

from shapeservo.errors import DuplicateName, MissingExtra, UnknownName
from shapeservo.extras import EXTRA_OF, install_hint, require

T = TypeVar("T")


class Registry(Generic[T]):
    """A named collection of factories of one kind of stage."""

    def __init__(self, kind: str) -> None:
        self.kind = kind
        self._entries: dict[str, Callable[..., T] | str] = {}
        self._summaries: dict[str, str] = {}
        self._requires: dict[str, tuple[str, ...]] = {}

    def register(self, name: str, factory: Callable[..., T] | str, summary: str = "",
                 requires: tuple[str, ...] = ()) -> None:
        """Add ``name``; ``requires``: the optional modules (keys of ``extras.EXTRA_OF``) it cannot
        work without, imported or not by its module (``require``). A second registration of the
        same name raises DuplicateName."""
        if name in self._entries:
            raise DuplicateName(f"{self.kind} {name!r} is already registered")
        self._entries[name] = factory
        self._summaries[name] = summary
        self._requires[name] = requires

    def factory(self, name: str) -> Callable[..., T]:
        """The callable behind ``name``; unknown names raise UnknownName with close matches, a
        module that cannot be imported without an optional extra MissingExtra naming it."""
        entry = self._entry(name)
        if isinstance(entry, str):
            module, _, attr = entry.partition(":")
            try:
                imported = importlib.import_module(module)
            except ModuleNotFoundError as exc:  # an extra the module imports at its top (torch)
                top = (exc.name or "").partition(".")[0]
                if top not in EXTRA_OF:
                    raise
                require(f"{self.kind} {name!r}", top)
                raise
            entry = self._entries[name] = getattr(imported, attr)
        return entry

    def require(self, name: str) -> None:
        """MissingExtra unless the optional modules ``name`` was registered with are installed:
        a caller that will build and run it asks before any work (a module imported lazily, as
        scikit-learn by fpfh-pca's fit, would fail only then)."""
        self._entry(name)
        require(f"{self.kind} {name!r}", *self._requires[name])

    def available(self, name: str) -> bool:
        """Whether ``name`` can be built here: its module imports and its optional modules are installed."""
        try:
            self.require(name)
            self.factory(name)
        except MissingExtra:
            return False
        return True

    def _entry(self, name: str) -> Callable[..., T] | str:
        try:
            return self._entries[name]
        except KeyError:
            close = difflib.get_close_matches(name, list(self._entries), n=3, cutoff=0.5)
            hint = f"; did you mean {', '.join(map(repr, close))}?" if close else ""
            known = ", ".join(sorted(self._entries))
            raise UnknownName(f"unknown {self.kind} {name!r}{hint} (known: {known})") from None

    def summary(self, name: str) -> str:
        """The one-line summary of ``name``, ending in the extra it needs ("needs shapeservo[learn]")."""
        self._entry(name)  # validates the name, imports nothing
        return "; ".join(part for part in (self._summaries[name], install_hint(self._requires[name])) if part)

    def names(self) -> list[str]:
        return sorted(self._entries)

    def __contains__(self, name: object) -> bool:
        return name in self._entries

    def __iter__(self) -> Iterator[str]:
        return iter(self.names())


TASKS: Registry[Any] = Registry("task")
PERCEPTIONS: Registry[Any] = Registry("perception")
TRACKERS: Registry[Any] = Registry("tracker")
FEATURES: Registry[Any] = Registry("feature")
MODELS: Registry[Any] = Registry("model")
CONTROLLERS: Registry[Any] = Registry("controller")


def real_task(task: str) -> bool:
    """Whether ``task`` runs on real devices (its class says ``real = True``: lab-v0)."""
    return bool(getattr(TASKS.factory(task), "real", False))


_TASKS_000 = (  # paper 000's five dual-arm tasks (000 VII-B, Fig. 10)
    ("towel-bend-v0", "shapeservo.tasks.towel_bend:TowelBendTask",
     "a rolled towel (thick soft rod) held at both ends, bent to a recorded shape (000 task 1)"),
    ("fabric-peg-v0", "shapeservo.tasks.fabric_peg:FabricPegTask",
     "a cloth strip with a hole, brought over a fixed peg and lowered onto it (000 task 2)"),
    ("sheet-bend-v0", "shapeservo.tasks.sheet_bend:SheetBendTask",
     "a stiff plastic sheet held at two corners, bent to a recorded shape (000 task 3)"),
    ("towel-fold-v0", "shapeservo.tasks.towel_fold:TowelFoldTask",
     "a towel on the table held at two corners and folded over itself, self-collision on (000 task 4)"),
    ("sponge-v0", "shapeservo.tasks.sponge:SpongeTask",
     "a soft block grasped at two top edges, squeezed and twisted (000 task 5)"),
)


_TASKS_001 = (  # paper 001's arm tasks (001 V-D)
    ("sponge-shape-v0", "shapeservo.tasks.sponge_shape:SpongeShapeTask",
     "a sponge bar clamped at one end, the arm's pad on the other deforms it to a recorded shape (001 task 1)"),
    ("rope-docking-v0", "shapeservo.tasks.rope_docking:RopeDockingTask",
     "the arm's pad holds a red rope's end and docks its free end on a static green rope's end (001 task 2)"),
    ("scarf-dressing-v0", "shapeservo.tasks.scarf_dressing:ScarfDressingTask",
     "the arm shapes a hanging scarf strip, then descends to lay it on a mannequin's shoulder (001 task 3)"),
)


def _register_builtins() -> None:
    """The shipped implementations, by lazy entry point (their modules import on first use)."""
    TASKS.register(
        "rope-reshape-v0",
        "shapeservo.tasks.rope_reshape:RopeReshapeTask",
        "hanging rope between two Cartesian grippers, reach a recorded reachable shape",
    )
    for name, module, summary in (*_TASKS_000, *_TASKS_001):
        TASKS.register(name, module, summary)
    TASKS.register(
        "cloth-occluded-v0",
        "shapeservo.tasks.cloth_occluded:ClothOccludedTask",
        "a hanging cloth bent to a recorded shape while a moving box hides about 30 % of it (000 VI)",
    )
    TASKS.register(
        "dough-indent-v0",
        "shapeservo.tasks.dough:DoughIndentTask",
        "a plastic dough disc, a three-finger hand presses one indentation unlike every taught one (002 IV-A)",
    )
    TASKS.register(
        "dough-square-v0",
        "shapeservo.tasks.dough_square:DoughSquareTask",
        "the dough disc in a four-plate mould, pressed four times along each side into a square (002 IV-B)",
    )
    TASKS.register(
        "ply-comanip-v0",
        "shapeservo.tasks.ply_comanip:PlyComanipTask",
        "a human's hands and the robot's tool carry a ply; keep it at rest from a tool camera's depth (003)",
    )
    TASKS.register(
        "lab-v0",
        "shapeservo.tasks.lab:LabTask",
        "real devices from a lab file: a RealSense or a ROS bag, a UR arm over ur_rtde (docs/hardware.md)",
    )
    PERCEPTIONS.register(
        "depth",
        "shapeservo.perception.depth_pipeline:DepthPerception",
        "mask (segmentation or HSV + depth range), back-project, outlier filter, voxel grid, resample to N",
    )
    TRACKERS.register(
        "cpd",
        "shapeservo.tracking.cpd_tracker:CPDTracker",
        "the first cloud's points registered onto every cloud by rigid then non-rigid CPD (002 III)",
    )
    TRACKERS.register(
        "graph-tsdf",
        "shapeservo.tracking.graph_tsdf:GraphTSDFTracker",
        "deformation-graph ARAP tracking alternating with TSDF fusion: a completed surface (000 VI)",
    )
    FEATURES.register(
        "rope-curve",
        "shapeservo.features.rope_curve:RopeCurveFeature",
        "k points equally spaced along the rope's centre line, from the cloud",
    )
    FEATURES.register(
        "oracle-vertices",
        "shapeservo.features.oracle_vertices:OracleVerticesFeature",
        "ORACLE: the same k points from the simulator's vertices",
    )
    FEATURES.register(
        "fpfh-pca",
        "shapeservo.features.fpfh_pca:FpfhPcaFeature",
        "extended FPFH of the cloud (normals facing the camera) projected on K principal components (000 IV)",
        requires=("sklearn",),
    )
    FEATURES.register(
        "keypoints-oracle",
        "shapeservo.features.keypoints:OracleKeypointsFeature",
        "ORACLE: the task's a = 4 keypoint vertices from the simulator (001 IV-B's S)",
    )
    FEATURES.register(
        "keypoints-tracked",
        "shapeservo.features.keypoints:TrackedKeypointsFeature",
        "a = 4 points chosen on the first cloud in the region of interest, followed from cloud to cloud",
    )
    FEATURES.register(
        "keypoints-learned",
        "shapeservo.features.keypoints_learned:LearnedKeypointsFeature",
        "a = 4 keypoints of 001's self-supervised network (train with shapeservo train keypoints)",
        requires=("torch",),
    )
    FEATURES.register(
        "depth-cnn",
        "shapeservo.features.depth_cnn:DepthCnnFeature",
        "the human-robot displacement from the frame's ply depth, by a CNN ensemble (003 III-B, III-C)",
        requires=("torch",),
    )
    FEATURES.register(
        "oracle-displacement",
        "shapeservo.features.oracle_displacement:OracleDisplacementFeature",
        "ORACLE: ply-comanip-v0's true human-robot displacement, to judge the twist servo alone (003)",
    )
    FEATURES.register(
        "cloud",
        "shapeservo.features.cloud_points:CloudPointsFeature",
        "the cloud itself: a farthest-point subset, an unordered set (002's teach-and-transfer)",
    )
    MODELS.register(
        "teach-library",
        "shapeservo.models.teach_library:TeachLibrary",
        "taught forces and shapes; a force transferred to a desired shape by rigid then non-rigid CPD (002 III)",
    )
    MODELS.register(
        "broyden",
        "shapeservo.models.broyden:BroydenJacobian",
        "least-squares initial Jacobian, then rank-1 Broyden updates",
    )
    MODELS.register(
        "linear",
        "shapeservo.models.linear:SlidingWindowLinear",
        "sliding-window least-squares linear model (000's baseline)",
    )
    MODELS.register(
        "dnn",
        "shapeservo.models.dnn:DnnInverseModel",
        "online-learned inverse network ds -> du, 30(+9 pose)-16-8-8-6 linear, MSE, RMSProp (000 V)",
        requires=("torch",),
    )
    MODELS.register(
        "gp",
        "shapeservo.models.gp:GaussianProcessInverse",
        "online Gaussian-process inverse map ds -> du on a sliding window (000's baseline)",
        requires=("sklearn",),
    )
    MODELS.register(
        "lm",
        "shapeservo.models.lm:LinearInverseModel",
        "linear inverse model du = A ds, ridge least squares on a sliding window (000 Table I's LM)",
    )
    MODELS.register(
        "fuzzy",
        "shapeservo.models.fuzzy:FuzzyJacobian",
        "adaptive fuzzy Jacobian over [s; q], 9 Gaussian rules on K-means centres, update law (30) (001 IV-B)",
        requires=("sklearn",),
    )
    MODELS.register(
        "enn",
        "shapeservo.models.enn:EnnJacobian",
        "online neural-network Jacobian estimator [s; q] -> J, trained on |ds - J du|^2 (001's ENN baseline)",
        requires=("torch",),
    )
    MODELS.register(
        "none",
        "shapeservo.models.no_model:NoModel",
        "no deformation model, for a controller that needs none (twist-servo, 003 III-D)",
    )
    CONTROLLERS.register(
        "ppc",
        "shapeservo.control.ppc:PrescribedPerformance",
        "prescribed-performance control: per-axis funnels, error transformation, J^+ law (29) (001 IV-C)",
    )
    CONTROLLERS.register(
        "teach-transfer",
        "shapeservo.control.teach_transfer:TeachTransfer",
        "plans forces from the start and desired clouds with teach-library, presses them with the hand (002 III-C)",
    )
    CONTROLLERS.register(
        "gain-servo",
        "shapeservo.control.gain_servo:GainServo",
        "u = -lambda J^+ (s - s*), damped pseudo-inverse, saturated (000 III)",
    )
    CONTROLLERS.register(
        "twist-servo",
        "shapeservo.control.twist_servo:TwistServo",
        "tool twist u = gain (d - d_ref), each axis clipped to max_speed (5 cm/s); needs no model (003 III-D)",
    )


_register_builtins()
