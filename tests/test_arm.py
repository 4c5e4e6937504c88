"""The simulated UR10e: DH kinematics with known answers, an MJCF chain equal to them, joint-velocity
tracking within 0.04 rad/s, targets clipped at the joint limits, a pad that holds bodies, and
validated configs."""

import math

import mujoco
import numpy as np
import pytest

from shapeservo.errors import BadInput
from shapeservo.sim.arm import (
    Q_START,
    UR10E_DH,
    ArmConfig,
    SimArm,
    arm_test_xml,
    arm_xml,
    base_transform,
    dh_forward,
    dh_frames,
)
from shapeservo.sim.grippers import pad_equalities
from shapeservo.sim.world import SimWorld

# measured peak joint speed under a constant command at the cap: 0.04005 rad/s (0.13 % over)
SPEED_MARGIN = 0.01  # 1 % of max_joint_speed
LAG = 0.005  # rad: a ramp-tracking servo trails its target by 2 zeta sqrt(I / kp) |u|, 2.4 mrad measured


def make_arm(cfg: ArmConfig) -> SimArm:
    return SimArm(SimWorld(mujoco.MjModel.from_xml_string(arm_test_xml(cfg))), cfg)


def test_dh_forward_at_zero_is_the_stretched_arm_of_the_table():
    d, a = UR10E_DH.d, UR10E_DH.a
    T = dh_forward(np.zeros(6))
    # q = 0: the arm lies along -x; d4 and d6 offset the wrist along -y, d5 drops it along -z
    assert T[:3, 3] == pytest.approx([a[1] + a[2], -(d[3] + d[5]), d[0] - d[4]], abs=1e-12)
    assert T[:3, 3] == pytest.approx([-1.18425, -0.2907, 0.06085], abs=1e-12)
    assert T[:3, :3] == pytest.approx(np.array([[1, 0, 0], [0, 0, -1], [0, 1, 0]]), abs=1e-12)
    base = base_transform((0.5, -0.2, 0.8), math.pi / 2)
    moved = dh_forward(np.zeros(6), base)
    assert moved[:3, 3] == pytest.approx([0.5 + 0.2907, -0.2 - 1.18425, 0.8 + 0.06085], abs=1e-12)
    assert moved == pytest.approx(base @ T, abs=1e-12)


def test_dh_frames_run_from_the_base_to_the_flange(rng):
    q = rng.uniform(-3, 3, 6)
    base = base_transform((0.1, 0.2, 0.3), 0.4)
    frames = dh_frames(q, base)
    assert frames.shape == (7, 4, 4)
    assert frames[0] == pytest.approx(base) and frames[6] == pytest.approx(dh_forward(q, base))
    assert frames[1][:3, 3] == pytest.approx(base[:3, 3] + base[:3, 2] * UR10E_DH.d[0])  # the shoulder over the base
    for T in frames:
        assert T[:3, :3] @ T[:3, :3].T == pytest.approx(np.eye(3), abs=1e-12)
    with pytest.raises(BadInput, match="shape"):
        dh_forward(np.zeros(5))
    with pytest.raises(BadInput, match="non-finite"):
        dh_forward(np.array([0, 0, np.nan, 0, 0, 0]))


@pytest.mark.sim
def test_the_mujoco_flange_site_equals_dh_forward_at_random_angles(rng):
    cfg = ArmConfig(base_position=(0.3, -0.4, 0.7), base_yaw=2.1)
    arm = make_arm(cfg)
    m, d = arm.world.model, arm.world.data
    assert d.qpos == pytest.approx(Q_START, abs=1e-12)  # qpos0 is the start
    for _ in range(20):
        q = rng.uniform(cfg.lower, cfg.upper)
        d.qpos[:] = q
        mujoco.mj_kinematics(m, d)
        want = dh_forward(q, cfg.base_pose)
        got = arm.flange_pose()
        assert np.abs(got[:3, 3] - want[:3, 3]).max() < 1e-9
        assert np.abs(got[:3, :3] - want[:3, :3]).max() < 1e-9
        tcp = want[:3, 3] + cfg.tool_offset * want[:3, 2]
        assert np.abs(arm.tool_position() - tcp).max() < 1e-9


@pytest.mark.sim
def test_the_start_points_the_tool_down_in_front_of_the_base():
    arm = make_arm(ArmConfig())
    T = arm.flange_pose()
    assert T[:3, 2] == pytest.approx([0, 0, -1], abs=1e-12)
    assert arm.tool_position() == pytest.approx([0.65, 0.0, 0.35], abs=1e-4)
    state = arm.state()
    assert state.q == pytest.approx(Q_START) and state.q_target == pytest.approx(Q_START)
    assert state.stamp == 0.0 and state.grasped is None


@pytest.mark.sim
def test_a_constant_joint_velocity_moves_q_by_u_t_within_the_speed_limit():
    arm = make_arm(ArmConfig())
    h = arm.world.timestep
    u = np.array([0.04, -0.04, 0.03, -0.02, 0.04, -0.01])
    q0 = arm.state().q
    peak, lag = 0.0, 0.0
    for k in range(1, 1501):  # 3 s, one physics step per command
        arm.apply(u, h)
        state = arm.state()
        peak = max(peak, float(np.abs(arm.world.data.qvel).max()))
        assert state.q_target == pytest.approx(q0 + u * k * h, abs=1e-9)
        lag = max(lag, float(np.abs(state.q - q0 - u * k * h).max()))
    assert state.stamp == pytest.approx(3.0)
    assert lag < LAG
    for _ in range(10):  # hold for 1 s: q settles on the target
        arm.apply(np.zeros(6), 0.1)
        peak = max(peak, float(np.abs(arm.world.data.qvel).max()))
    assert arm.state().q - q0 == pytest.approx(u * 3.0, abs=1e-6)
    assert peak <= arm.cfg.max_joint_speed * (1 + SPEED_MARGIN)


@pytest.mark.sim
def test_targets_stop_at_the_joint_limits_and_stop_holds():
    start = np.array(Q_START)
    lower, upper = start - 0.03, start + 0.02
    arm = make_arm(ArmConfig(joint_lower=tuple(lower), joint_upper=tuple(upper)))
    u = np.array([0.04, -0.04, 0.04, -0.04, 0.04, 0.0])
    for _ in range(20):  # 2 s: 0.08 rad, beyond every limit
        arm.apply(u, 0.1)
    state = arm.state()
    want = np.array([upper[0], lower[1], upper[2], lower[3], upper[4], start[5]])
    assert np.array_equal(state.q_target, want)
    assert state.q == pytest.approx(want, abs=1e-4)
    assert np.all(state.q <= upper + 1e-4) and np.all(state.q >= lower - 1e-4)
    arm.apply(-u, 0.1)  # back off the limit at once: no wound-up target
    assert arm.state().q_target == pytest.approx(want - u * 0.1, abs=1e-12)

    arm.apply(u, 0.1)
    arm.stop()
    arm.stop()  # idempotent
    held = arm.state()
    assert np.array_equal(held.q_target, np.clip(held.q, lower, upper))
    arm.apply(np.zeros(6), 0.5)
    assert arm.state().q == pytest.approx(held.q, abs=5e-3)


@pytest.mark.sim
def test_command_space_and_apply_rejects_bad_commands():
    cfg = ArmConfig(max_joint_speed=0.05)
    arm = make_arm(cfg)
    space = arm.command_space
    assert space.kind == "joint_velocity" and space.labels == ("q1", "q2", "q3", "q4", "q5", "q6")
    assert np.array_equal(space.velocity_limit, np.full(6, 0.05)) and space.max_separation is None
    assert np.array_equal(space.position_lower, cfg.lower) and np.array_equal(space.position_upper, cfg.upper)
    assert space.position_upper[2] == math.pi and space.position_upper[0] == 2 * math.pi
    for bad in (np.zeros(5), np.full(6, np.nan), np.full(6, 0.06)):
        with pytest.raises(BadInput):
            arm.apply(bad, 0.1)
    with pytest.raises(BadInput, match="whole number"):
        arm.apply(np.zeros(6), 0.003)


@pytest.mark.sim
def test_a_model_compiled_in_radians_is_refused():
    cfg = ArmConfig()
    xml = arm_test_xml(cfg).replace('<mujoco model="arm_test">', '<mujoco model="arm_test"><compiler angle="radian"/>')
    with pytest.raises(BadInput, match="joint ranges"):
        SimArm(SimWorld(mujoco.MjModel.from_xml_string(xml)), cfg)


@pytest.mark.sim
def test_the_pad_connects_hold_bodies_at_the_pad_points():
    cfg = ArmConfig(pad_offsets=((0.02, 0.0), (-0.02, 0.0)))
    bodies, equalities, actuators = arm_xml(cfg, pad=["ball_0", "ball_1"])
    tool = dh_forward(np.array(Q_START), cfg.base_pose)
    balls = ""
    for k, (x, y) in enumerate(cfg.pad_offsets):
        p = tool[:3, 3] + tool[:3, :3] @ [x, y, cfg.tool_offset]
        balls += (f'<body name="ball_{k}" pos="{" ".join(repr(float(v)) for v in p)}"><freejoint/>'
                  '<geom type="sphere" size="0.01" mass="0.05" contype="0" conaffinity="0"/></body>')
    xml = f"""<mujoco><option timestep="0.002" integrator="discrete" solver="Newton"/>
      <worldbody>{bodies}{balls}</worldbody><equality>{equalities}</equality><actuator>{actuators}</actuator></mujoco>"""
    world = SimWorld(mujoco.MjModel.from_xml_string(xml))
    arm = SimArm(world, cfg)
    m, d = world.model, world.data
    eqs = pad_equalities(m, "arm")
    assert [m.equality(k).name for k in eqs] == ["grasp_arm", "grasp_arm_1"]
    assert arm.state().grasped == (False,)
    d.eq_active[eqs] = 1
    assert arm.state().grasped == (True,)
    for _ in range(10):
        arm.apply(np.array([0.04, 0.0, 0.0, 0.0, 0.0, 0.04]), 0.1)
    mujoco.mj_kinematics(m, d)
    for k in range(2):
        assert d.xpos[m.body(f"ball_{k}").id] == pytest.approx(d.site_xpos[m.site(f"arm_pad_{k}").id], abs=1e-4)
    with pytest.raises(BadInput, match="pad bodies"):
        arm_xml(cfg, pad=["ball_0"])


@pytest.mark.parametrize("field, value", [
    ("base_position", (0.0, 0.0)), ("base_position", (0.0, np.nan, 0.0)), ("base_yaw", np.inf),
    ("base_yaw", "0"), ("joint_lower", (-1.0,) * 5), ("joint_upper", (1.0, 1.0, 1.0, 1.0, 1.0, np.nan)),
    ("q_start", np.zeros((2, 3))), ("q_start", "abcdef"), ("max_joint_speed", 0.0), ("kp", -1.0), ("kp", True),
    ("dampratio", np.nan), ("armature", -0.1), ("joint_damping", -1.0), ("link_radius", 0.0), ("tool_mass", 0),
    ("pad_half_size", (0.03, 0.03, 0.0)), ("pad_half_size", (0.03, 0.03)), ("pad_offsets", ()),
    ("pad_offsets", ((0.0, 0.0, 0.0),)), ("pad_offsets", ((0.0, np.nan),)),
])
def test_config_rejects_bad_values_naming_the_field(field, value):
    with pytest.raises(BadInput, match=field):
        ArmConfig(**{field: value})


def test_config_checks_limits_and_the_start_against_them():
    with pytest.raises(BadInput, match="q3.*UR10e"):
        ArmConfig(joint_upper=(6.0, 6.0, 4.0, 6.0, 6.0, 6.0))  # the elbow turns +-pi only
    with pytest.raises(BadInput, match="q1"):
        ArmConfig(joint_lower=(3.0, -6.0, -3.0, -6.0, -6.0, -6.0), joint_upper=(3.0, 6.0, 3.0, 6.0, 6.0, 6.0))
    with pytest.raises(BadInput, match=r"q_start\[1\]"):
        ArmConfig(joint_upper=(6.0, -2.0, 3.0, 6.0, 6.0, 6.0))
    with pytest.raises(BadInput, match="outside the pad face"):
        ArmConfig(pad_offsets=((0.05, 0.0),))
    cfg = ArmConfig(base_position=np.array([1, 2, 3]), q_start=list(Q_START), kp=2000)  # ints and arrays are numbers
    assert cfg.base_position == (1.0, 2.0, 3.0) and cfg.q_start == Q_START
    hash(cfg)  # stays a hashable frozen config
