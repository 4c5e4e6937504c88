"""Every registered stage, fed bad input (hypothesis): each call returns finite values of the
right shape or raises a ShapeServoError; any other exception, or a NaN out, fails.

Stages come from the registries (PERCEPTIONS, TRACKERS, FEATURES, MODELS, CONTROLLERS), built
from their default ``config_class()`` and reset with a rope's ObjectInfo, so a stage registered
later is fuzzed with no new test code. ``make test`` runs the short profile (50 examples per
stage test, derandomized); ``make fuzz`` sets SHAPESERVO_FUZZ_EXAMPLES=10000 for the "fuzz"
profile. Either way the cases run per stage, and how they ended, are printed at the end (and
written to results/fuzz_counts.json under ``make fuzz``).
"""

from __future__ import annotations

import dataclasses
import functools
import json
import os
from collections import Counter, defaultdict
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from shapeservo.errors import ShapeServoError
from shapeservo.registry import CONTROLLERS, FEATURES, MODELS, PERCEPTIONS, TRACKERS
from shapeservo.types import CameraIntrinsics, ExplorationBatch, Frame, ObjectInfo, Percept, PointCloud
from tests.fuzz_strategies import cloud_points, float_arrays, frame_inputs, poses, rope_surface, seeds

EXAMPLES = os.environ.get("SHAPESERVO_FUZZ_EXAMPLES")
_slow_ok = [HealthCheck.too_slow, HealthCheck.data_too_large]
settings.register_profile("short", max_examples=50, deadline=None, derandomize=True, database=None,
                          suppress_health_check=_slow_ok)
settings.register_profile("fuzz", max_examples=int(EXAMPLES or 10_000), deadline=None, derandomize=False,
                          suppress_health_check=_slow_ok)
PROFILE = settings.get_profile("fuzz" if EXAMPLES else "short")  # applied per test, not loaded globally
ROPE = ObjectInfo(kind="rope", radius=0.006, keypoints=(0, 3, 7, 12))  # keypoints for the keypoint features

# stage -> how many examples ran, inputs the types refused to build (a Frame of the wrong shape, a
# PointCloud with NaN), calls of the stage, those that raised a typed error, and outputs checked
# finite; OPS: stage -> "method outcome" -> count, for the JSON
COLUMNS = ("examples", "inputs refused", "calls", "typed errors", "outputs checked")
COUNTS: defaultdict[str, Counter[str]] = defaultdict(Counter)
OPS: defaultdict[str, Counter[str]] = defaultdict(Counter)


@pytest.fixture(scope="module", autouse=True)
def report_counts(request: pytest.FixtureRequest) -> Any:
    """After the module: a table of the cases run per stage (and the JSON under ``make fuzz``)."""
    yield
    lines = [f"{'stage':<40}" + "".join(f"{c:>16}" for c in COLUMNS)]
    lines += [f"{stage:<40}" + "".join(f"{n[c]:>16}" for c in COLUMNS) for stage, n in sorted(COUNTS.items())]
    reporter = request.config.pluginmanager.get_plugin("terminalreporter")
    capture = request.config.pluginmanager.get_plugin("capturemanager")
    if reporter is not None and capture is not None:  # none in an xdist worker: nothing to print to
        with capture.global_and_fixture_disabled():  # what capsys.disabled() does, from a module fixture
            reporter.write("\n")
            reporter.write_line(f"fuzz cases per stage ({'fuzz' if EXAMPLES else 'short'} profile):")
            for line in lines:
                reporter.write_line(line)
    if EXAMPLES:
        out = Path("results/fuzz_counts.json")
        out.parent.mkdir(parents=True, exist_ok=True)
        table = {k: {"totals": dict(v), "by method": dict(sorted(OPS[k].items()))} for k, v in sorted(COUNTS.items())}
        out.write_text(json.dumps(table, indent=2))


def build_input(stage: str, make: Callable[..., Any], *args: Any) -> tuple[bool, Any]:
    """(True, make(*args)), or (False, None) when the types refuse the input with a ShapeServoError."""
    try:
        return True, make(*args)
    except ShapeServoError:
        COUNTS[stage]["inputs refused"] += 1
        return False, None


def attempt(stage: str, op: str, fn: Callable[..., Any], *args: Any) -> tuple[bool, Any]:
    """(True, fn(*args)), or (False, None) when it raised a ShapeServoError; anything else propagates."""
    COUNTS[stage]["calls"] += 1
    try:
        out = fn(*args)
    except ShapeServoError:
        COUNTS[stage]["typed errors"] += 1
        OPS[stage][f"{op} typed error"] += 1
        return False, None
    OPS[stage][f"{op} returned"] += 1
    return True, out


def assert_finite(out: Any, shape: tuple[int | None, ...], stage: str) -> np.ndarray:
    """``out`` is a float ndarray of ``shape`` (None: any length) with finite entries."""
    assert isinstance(out, np.ndarray) and out.dtype.kind == "f", f"{stage}: not a float array: {out!r}"
    assert out.ndim == len(shape) and all(s is None or s == a for s, a in zip(shape, out.shape)), \
        f"{stage}: shape {out.shape}, expected {shape}"
    assert np.all(np.isfinite(out)), f"{stage}: non-finite output {out}"
    COUNTS[stage]["outputs checked"] += 1
    return out


def build(registry: Any, name: str, **overrides: Any) -> Any:
    """The stage ``name`` from its default config (``overrides`` where the config has the field);
    perceptions and features, whose Protocols start an episode with reset(info), reset for a rope."""
    factory = registry.factory(name)
    cfg = factory.config_class()
    fields = {f.name for f in dataclasses.fields(cfg)}
    stage = factory(dataclasses.replace(cfg, **{k: v for k, v in overrides.items() if k in fields}))
    if registry is PERCEPTIONS or registry is FEATURES:
        stage.reset(ROPE)
    return stage


def names_or_skip(registry: Any) -> list[Any]:
    """Registered names to parametrize over, or one skipped case saying none is registered yet."""
    return registry.names() or [pytest.param(None, marks=pytest.mark.skip(reason=f"no {registry.kind} registered"))]


def perception_cases() -> list[Any]:
    """(name, overrides) per registered perception: small clouds; both masks where it has them."""
    cases = []
    for name in PERCEPTIONS.names():
        fields = {f.name for f in dataclasses.fields(PERCEPTIONS.factory(name).config_class)}
        masks = ("segmentation", "hsv") if "mask" in fields else (None,)
        for mask in masks:
            overrides = {"num_points": 64} | ({"mask": mask} if mask else {})
            cases.append(pytest.param(name, overrides, id=f"{name}-{mask}" if mask else name))
    return cases


def make_frame(kw: dict[str, Any]) -> Frame:
    intrinsics = CameraIntrinsics.from_fovy(*kw["size"], kw["fovy"])
    return Frame(depth=kw["depth"], intrinsics=intrinsics, T_world_cam=kw["T_world_cam"], stamp=kw["stamp"],
                 rgb=kw["rgb"], segmentation=kw["segmentation"])


def check_cloud(out: Any, n: int | None, what: str) -> None:
    assert isinstance(out, PointCloud), f"{what}: returned {type(out).__name__}, not a PointCloud"
    assert_finite(out.points, (n, 3), what)


@pytest.mark.parametrize(("name", "overrides"), perception_cases())
@PROFILE
@given(kw=frame_inputs(), floor=st.sampled_from([{}, {"min_points": 1}, {"min_points": 4}]))
def test_perception_returns_a_finite_cloud_or_a_typed_error(name: str, overrides: dict[str, Any],
                                                            kw: dict[str, Any], floor: dict[str, int]) -> None:
    """``floor``: the default min_points, or a low one so that tiny clouds reach the filters."""
    stage = f"perception {name} {overrides.get('mask', '')}".strip()
    COUNTS[stage]["examples"] += 1
    perception = build(PERCEPTIONS, name, **overrides, **floor)
    ok, frame = build_input(stage, make_frame, kw)  # a Frame refusing a wrong shape is a typed outcome too
    if ok:
        ok, cloud = attempt(stage, "__call__", perception, frame)
        if ok:
            check_cloud(cloud, getattr(perception.cfg, "num_points", None), stage)


# where the camera that saw a tracker's clouds was: none (graph-tsdf refuses such a cloud), in
# front of the rope clouds, at the origin, far away
VIEWPOINTS = st.sampled_from([None, (0.0, -0.5, 1.0), (0.0, 0.0, 0.0), (1e3, 0.0, 0.0)])


@pytest.mark.parametrize("name", names_or_skip(TRACKERS))
@PROFILE
@given(first=cloud_points(), second=cloud_points(), viewpoint=VIEWPOINTS)
def test_tracker_returns_a_finite_cloud_or_a_typed_error(name: str, first: Any, second: Any, viewpoint: Any) -> None:
    stage = f"tracker {name}"
    COUNTS[stage]["examples"] += 1
    tracker = build(TRACKERS, name, fusion_process=False)  # graph-tsdf fuses on a thread: a process an example is 1 s
    seen_from = functools.partial(PointCloud, viewpoint=viewpoint)
    try:
        ok, template = build_input(stage, seen_from, first)
        if ok and attempt(stage, "reset", tracker.reset, template)[0]:
            for points in (second, first):
                ok, cloud = build_input(stage, seen_from, points)
                if ok:
                    ok, out = attempt(stage, "__call__", tracker, cloud)
                    if ok:
                        check_cloud(out, None, stage)
    finally:
        getattr(tracker, "close", lambda: None)()  # graph-tsdf's fusion worker


@st.composite
def percepts(draw: st.DrawFn) -> dict[str, Any]:
    """Keyword arguments of a Percept: a small frame whose camera sits at the origin, the sim's
    place, far away, on the cloud or anywhere; the cloud's points; the ground-truth vertices."""
    points = draw(cloud_points())
    T = draw(poses())
    if draw(st.booleans()) and isinstance(points, np.ndarray) and points.ndim == 2 and points.shape[1:] == (3,):
        T[:3, 3] = points[0] if len(points) else T[:3, 3]
    vertices = points if draw(st.booleans()) else draw(cloud_points())
    return {"T_world_cam": T, "points": points, "vertices": vertices, "calls": draw(st.integers(1, 3))}


def make_percept(stage: str, kw: dict[str, Any]) -> Percept:
    """The frame, cloud and vertices of ``kw`` as a Percept; a part the types refuse is left out."""
    camera = CameraIntrinsics.from_fovy(4, 4, 45.0)
    frame = build_input(stage, Frame, np.zeros((4, 4)), camera, kw["T_world_cam"])[1]
    cloud = build_input(stage, PointCloud, kw["points"])[1]
    ok, percept = build_input(stage, Percept, frame, cloud, kw["vertices"])
    return percept if ok else Percept(frame, cloud)


def check_feature(feature: Any, percept: Percept, stage: str) -> None:
    """Read ``percept`` and check s (dim,) finite, or the typed error."""
    ok, s = attempt(stage, "__call__", feature, percept)
    if ok:
        assert_finite(s, (feature.dim,), stage)


@pytest.mark.parametrize("name", names_or_skip(FEATURES))
@PROFILE
@given(kw=percepts())
def test_feature_returns_a_finite_vector_or_a_typed_error(name: str, kw: dict[str, Any]) -> None:
    stage = f"feature {name}"
    COUNTS[stage]["examples"] += 1
    feature = build(FEATURES, name)
    assert feature.point_dim >= 1 and feature.dim % feature.point_dim == 0 and isinstance(feature.unit, str)
    percept = make_percept(stage, kw)
    if attempt(stage, "fit", feature.fit, [percept])[0]:
        for _ in range(kw["calls"]):  # again: frame-to-frame state (the previous order) must not break
            check_feature(feature, percept, stage)


MILLION = {
    "dense rope": lambda rng: rope_surface(rng, 10_000, 100),
    "identical": lambda rng: np.tile([[0.1, -0.2, 0.9]], (10**6, 1)),
    "collinear": lambda rng: np.outer(rng.uniform(0, 1, 10**6), [0.6, 0.0, 0.8]),
    "10 cm cube": lambda rng: rng.uniform(-0.05, 0.05, (10**6, 3)) + [0.0, 0.0, 0.8],
}


@pytest.mark.parametrize("cloud", list(MILLION))
@pytest.mark.parametrize("name", names_or_skip(FEATURES))
def test_feature_on_a_million_points(name: str, cloud: str) -> None:
    """10^6 points, a few explicit clouds (too large to draw per example)."""
    stage = f"feature {name} (10^6 points)"
    COUNTS[stage]["examples"] += 1
    points = MILLION[cloud](np.random.default_rng(0))
    check_feature(build(FEATURES, name), make_percept(stage, {"T_world_cam": np.eye(4), "points": points,
                                                              "vertices": points}), stage)


@st.composite
def model_sessions(draw: st.DrawFn) -> dict[str, Any]:
    """Sizes m, n; exploration samples (M, m), (M, n) with M from 0 to past 3n, consistent with a
    random J or not, any of them bad; then 1-6 calls of observe / command / jacobian / fit."""
    m, n = draw(st.integers(1, 30)), draw(st.integers(1, 8))
    M = draw(st.integers(0, 3 * n + 2))
    rng = np.random.default_rng(draw(seeds))
    J = rng.normal(size=(m, n))
    du = draw(float_arrays((M, n)))
    plant = draw(st.booleans()) and isinstance(du, np.ndarray) and du.shape == (M, n) and du.dtype.kind == "f"
    ds = du @ J.T if plant else draw(float_arrays((M, m)))
    calls = []
    for op in draw(st.lists(st.sampled_from(["observe", "observe", "command", "jacobian", "fit"]), max_size=6)):
        s, q = draw(float_arrays((m,))), draw(float_arrays((n,)))
        if op == "observe":
            step = draw(float_arrays((n,)))
            consistent = draw(st.booleans()) and isinstance(step, np.ndarray) and step.shape == (n,)
            args = (s, q, J @ step if consistent and step.dtype.kind == "f" else draw(float_arrays((m,))), step)
        elif op == "command":
            args = (s, q, draw(float_arrays((m,))))
        elif op == "jacobian":
            args = (s, q)
        else:
            k = draw(st.integers(0, 3 * n))
            args = (draw(float_arrays((k, m))), draw(float_arrays((k, n))))
        calls.append((op, args))
    return {"fit": (ds, du), "calls": calls}


def exploration(ds: Any, du: Any) -> Any:
    """The ExplorationBatch whose differences are ``ds``, ``du``; the raw pair when they cannot make
    one, which ``fit`` must then refuse with a typed error."""
    try:
        return ExplorationBatch.from_differences(ds, du)
    except ShapeServoError:
        return (ds, du)


def fitted_sizes(args: tuple[Any, Any]) -> tuple[int, int]:
    """(m, n) of the samples a fit accepted."""
    return np.shape(args[0])[1], np.shape(args[1])[1]


@pytest.mark.parametrize("name", names_or_skip(MODELS))
@PROFILE
@given(session=model_sessions())
def test_model_returns_finite_commands_or_a_typed_error(name: str, session: dict[str, Any]) -> None:
    stage = f"model {name}"
    COUNTS[stage]["examples"] += 1
    model = build(MODELS, name)
    fitted = attempt(stage, "fit", model.fit, exploration(*session["fit"]))[0]
    sizes = fitted_sizes(session["fit"]) if fitted else None
    for op, args in [*session["calls"], ("jacobian", (None, None))]:
        if op == "jacobian" and not hasattr(model, "jacobian"):
            continue
        call_args = (exploration(*args),) if op == "fit" else args
        ok, out = attempt(stage, op, getattr(model, op), *call_args)
        if ok and op == "fit":
            sizes = fitted_sizes(args)
        elif ok and op == "observe" and not getattr(model, "fits_exploration", True):
            continue  # a model that learns from teaching (002's) has nothing to refuse unfitted
        elif ok:
            assert sizes is not None, f"{stage}: {op} returned before any fit succeeded"
            m, n = sizes
            if op == "command":
                assert_finite(out, (n,), stage)
            elif op == "jacobian":  # also after every rejected update: J never turns non-finite
                assert_finite(out, (m, n), stage)


@st.composite
def control_sessions(draw: st.DrawFn) -> dict[str, Any]:
    """Sizes m, n; a linear plant to fit the model on (or none); reset's s0, s_goal, t0; then 1-4
    calls with s, q, t, any of them bad."""
    m, n = draw(st.integers(1, 30)), draw(st.integers(1, 8))
    rng = np.random.default_rng(draw(seeds))
    du = rng.uniform(-0.01, 0.01, (3 * n, n))
    fit = (du @ rng.normal(size=(m, n)).T, du) if draw(st.integers(0, 5)) else None
    reset = (draw(float_arrays((m,))), draw(float_arrays((m,))), draw(st.floats()))
    calls = [(draw(float_arrays((m,))), draw(float_arrays((n,))), draw(st.floats()))
             for _ in range(draw(st.integers(1, 4)))]
    return {"n": n, "fit": fit, "reset": reset, "calls": calls}


def controller_models(controller: str) -> list[str]:
    """The models a controller is fuzzed with: every one, or for a planning controller (its
    ``plans_with``) those and one that cannot plan (its PlanFailed path), not every learned model's
    costly fit again."""
    planning = getattr(CONTROLLERS.factory(controller), "plans_with", None)
    return MODELS.names() if planning is None else [m for m in MODELS.names() if m in (*planning, "linear")]


def controller_cases() -> list[Any]:
    cases = [pytest.param(c, m, id=f"{c}-{m}") for c in CONTROLLERS.names() for m in controller_models(c)]
    return cases or [pytest.param(None, None, marks=pytest.mark.skip(reason="no controller and model registered"))]


@pytest.mark.parametrize(("name", "model_name"), controller_cases())
@PROFILE
@given(session=control_sessions())
def test_controller_returns_finite_commands_or_a_typed_error(name: str, model_name: str,
                                                             session: dict[str, Any]) -> None:
    stage = f"controller {name} ({model_name})"
    COUNTS[stage]["examples"] += 1
    model = build(MODELS, model_name)
    if session["fit"] is not None:  # a model may refuse the samples (fuzzy: fewer states than rules)
        attempt(stage, "model fit", model.fit, exploration(*session["fit"]))
    controller = build(CONTROLLERS, name)
    attempt(stage, "reset", controller.reset, *session["reset"])
    n = session["n"]
    for s, q, t in session["calls"]:
        ok, u = attempt(stage, "__call__", controller, s, q, t, model)
        if ok:  # one command per robot axis; a q of another shape has no n to hold the answer to
            assert_finite(u, (n,) if np.shape(q) == (n,) else (None,), stage)
