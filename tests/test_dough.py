"""Paper 002's dough in MuJoCo: a press leaves a dent that stays, an untouched dough stays put, a
reset brings back the plastic state, and dough-indent-v0 runs the paper's teach-and-transfer
method end to end (teaching cached in a library, the press within the hand's force limit)."""

import numpy as np
import pytest

from shapeservo.bench.runner import run_one
from shapeservo.builder import Method, resolve
from shapeservo.robots.motion import hold
from shapeservo.robots.safety import Safety
from shapeservo.sim.dough import DoughConfig
from shapeservo.tasks.dough import DoughPose, DoughTaskConfig, PressSpec, applied_presses, build_world, execute
from shapeservo.types import Force

SMALL_DOUGH = DoughConfig(count=(9, 5), cells=(4, 4, 2))
SETTLE_MM = 0.05  # what a settled dough may move in 2 s, pressed or not
SMALL_RUN = ("dough.count=[9, 5]", "dough.cells=[4, 4, 2]", "teach.magnitudes=[2.5, 3.5]", "success.max_time_s=20.0")


def moved_mm(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.max(np.linalg.norm(a - b, axis=1)) * 1e3)


@pytest.fixture(scope="module")
def small_world():
    cfg = DoughTaskConfig(dough=SMALL_DOUGH)
    built = build_world(cfg, DoughPose(), "dough-test")
    yield cfg, built
    built.close()


@pytest.mark.sim
def test_an_indentation_persists_after_release_and_an_untouched_dough_does_not_drift(small_world):
    cfg, built = small_world
    world, hand = built.world, built.hand
    world.set_state(built.start)
    rest = world.flex_vertices(0)
    hold(Safety(hand), 2.0)
    assert moved_mm(world.flex_vertices(0), rest) < SETTLE_MM  # untouched: stays put
    hand.contact_log = []
    execute(built, [PressSpec(0.0, 0.5, 3.5).force(cfg.dough, DoughPose())], cfg.press)
    (force, _), = applied_presses(hand.contact_log)
    assert abs(force.magnitude - 3.5) < 0.6  # finger 3's contact reached the asked force (its PID's overshoot)
    pressed = world.flex_vertices(0)
    dent = rest - pressed
    assert moved_mm(pressed, rest) > 1.0  # the dent stays after the finger has opened and the hand left
    tip = int(np.argmin(np.linalg.norm(rest - [cfg.dough.radius, 0.0, 0.5 * cfg.dough.height], axis=1)))
    assert np.allclose(rest[tip], [cfg.dough.radius, 0.0, 0.5 * cfg.dough.height], atol=1e-3)  # the pressed rim vertex
    assert dent[tip, 0] > 0.5e-3  # pushed in, towards the axis
    hold(Safety(hand), 2.0)
    assert moved_mm(world.flex_vertices(0), pressed) < SETTLE_MM  # and does not creep back
    plastic = world.data.plastic.copy()
    assert np.any(plastic != 0)
    world.set_state(built.start)  # the reset state carries the plastic strain: back to untouched
    np.testing.assert_allclose(world.flex_vertices(0), rest, atol=1e-9)
    assert not np.any(world.data.plastic)


def run_papers_method(tmp_path, monkeypatch, task: str, seed: int, overrides: tuple[str, ...], presses: int,
                      imprint: bool = True) -> dict:
    """One episode of 002's method on ``task`` (its teaching cached under tmp_path): every press executed within
    the hand's force limit, every 002 measure reported (the supporting fingers' imprint where they touch the
    dough), the teach library cached and the transfer figure drawn."""
    monkeypatch.setenv("SHAPESERVO_CACHE", str(tmp_path / "cache"))
    run = resolve(task, Method(), seed, overrides)
    assert run.method == Method("teach-library", "cloud", "teach-transfer")
    m = run_one(run, tmp_path)
    assert m["failure_reason"] in (None, "timeout"), m["failure_reason"]
    assert m["presses_executed"] == m["presses_desired"] == presses
    assert m["limits"]["within_limits"] and m["limits"]["max_force_excess_n"] == 0.0
    for key in ("chamfer_m", "hausdorff_m", "force_error_n", "chamfer_untouched_m"):
        assert np.isfinite(m[key]), key
    assert np.isfinite(m["support_imprint_m"]) if imprint else m["support_imprint_m"] is None
    assert m["feature_error"] == "feature_chamfer_m"
    assert list((tmp_path / "cache" / "teach").glob(f"{task}-*.h5"))  # the teaching was cached
    folder = tmp_path / task / "teach-library+cloud+teach-transfer" / f"seed{seed}"
    assert (folder / "transfer.png").stat().st_size > 0  # 002's figures of the plan
    return m


@pytest.mark.sim
def test_the_papers_method_presses_once_within_the_force_limit(tmp_path, monkeypatch):
    run_papers_method(tmp_path, monkeypatch, "dough-indent-v0", 3, SMALL_RUN, presses=1)


# --- dough-square-v0: the mould ---------------------------------------------------------------------------------

SQUARE_SMALL = ("dough.count=[9, 5]", "dough.cells=[4, 4, 2]", "offsets=[0.0]", "teach.azimuths_deg=[0, 180]")
PRESS_N, FLAT_MM = 8.0, 3.0  # an 8 N press through a plate flattens the small dough's side 5.0 mm


@pytest.mark.sim
def test_a_press_through_the_mould_flattens_its_side_and_the_plate_springs_back_to_the_frame():
    cfg = resolve("dough-square-v0", Method(), 0, SQUARE_SMALL).configs["task"]
    built = build_world(cfg, DoughPose(), "dough-square-test")
    try:
        world = built.world
        rest = world.flex_vertices(0)
        slides = [world.model.jnt_qposadr[world.model.joint(f"plate{k}_slide").id] for k in range(4)]
        top = rest[:, 2] > 0.9 * cfg.dough.height
        x = cfg.mould.outer(cfg.dough.radius)
        execute(built, [Force(np.array([x, 0.0, 0.5 * cfg.dough.height]), np.array([-1.0, 0.0, 0.0]), PRESS_N)],
                cfg.press)
        pressed = world.flex_vertices(0)
        assert rest[top, 0].max() - pressed[top, 0].max() > FLAT_MM * 1e-3  # the top's rim at azimuth 0 came in
        assert pressed[top, 0].min() - rest[top, 0].min() > -1e-3  # the far side held by its plate (0.4 mm)
        assert np.all(np.abs(world.data.qpos[slides]) < 0.5e-3)  # every plate back at its frame
    finally:
        built.close()


@pytest.mark.sim
def test_dough_square_plans_a_press_per_side_with_each_sides_own_force(tmp_path, monkeypatch):
    m = run_papers_method(tmp_path, monkeypatch, "dough-square-v0", 5, (*SQUARE_SMALL, "success.max_time_s=40.0"),
                          presses=2, imprint=False)
    assert m["chamfer_m"] < m["chamfer_untouched_m"]  # the presses came nearer the desired shape than none
    assert m["force_error_n"] < 1.5  # per press, against the goal's 4.5-7.5 N a side
