"""The simulated grippers: a validated config, a state with actuator targets and grasps, and
Safety keeping the targets in the box and the grippers within the rope's reach."""

import numpy as np
import pytest

from shapeservo.errors import BadInput
from shapeservo.robots.safety import Safety
from shapeservo.sim.grippers import GrippersConfig


@pytest.mark.parametrize("field, value", [
    ("max_speed", 0.0), ("kp", -1.0), ("mass", np.nan), ("radius", np.inf), ("start_separation", 0),
    ("max_separation", 0.0), ("max_separation", np.inf), ("grasp_inset", -0.01), ("kp", "2000"), ("mass", True),
    ("workspace_lower", (0.0, 0.0)), ("workspace_upper", (0.5, np.nan, 1.1)),
])
def test_config_rejects_bad_values_naming_the_field(field, value):
    with pytest.raises(BadInput, match=field):
        GrippersConfig(**{field: value})


def test_config_needs_lower_below_upper_on_every_axis():
    with pytest.raises(BadInput, match="workspace_lower.*on z"):
        GrippersConfig(workspace_lower=(-0.5, -0.35, 1.1), workspace_upper=(0.5, 0.35, 1.1))
    assert GrippersConfig(kp=2000, max_separation=0.72).max_separation == 0.72  # ints are numbers too


@pytest.mark.sim
def test_state_targets_grasps_and_safety_limits_in_simulation():
    from shapeservo.sim.camera import CameraConfig
    from shapeservo.sim.grippers import SimGrippers
    from shapeservo.sim.rope_scene import RopeSceneConfig, build_rope_world, grasp_span

    cfg = RopeSceneConfig(camera=CameraConfig(width=64, height=48))
    span = grasp_span(cfg)
    grippers_cfg = GrippersConfig(max_separation=span, workspace_upper=(0.5, 0.35, 0.85))
    world = build_rope_world(cfg)
    robot = SimGrippers(world, grippers_cfg)
    assert robot.command_space.max_separation == span
    state = robot.state()
    assert state.grasped == (True, True)
    assert np.allclose(state.q_target, state.q)

    start = state.q_target
    robot.apply(np.array([0.0, 0.0, 0.1, 0.0, 0.0, 0.1]), 0.1)
    state = robot.state()
    assert state.q_target - start == pytest.approx([0.0, 0.0, 0.01, 0.0, 0.0, 0.01])  # the target leads,
    assert state.q[2] < state.q_target[2] and state.q[5] < state.q_target[5]  # q follows

    # up into the 0.85 m ceiling and apart, beyond the rope between the grasps, for 1.5 s
    top, apart = 0.0, 0.0
    with Safety(robot) as safety:
        for _ in range(15):
            safety.apply(np.array([-0.1, 0.0, 0.1, 0.1, 0.0, 0.1]), 0.1)
            state = robot.state()
            top = max(top, state.q_target[2], state.q_target[5])
            apart = max(apart, np.linalg.norm(state.q_target[:3] - state.q_target[3:]))
    assert top <= 0.85 + 1e-9 and apart <= span + 1e-9
    kinds = {e.kind for e in safety.events}
    assert {"workspace_limited", "separation_limited"} <= kinds
    assert np.allclose(robot.state().q_target, robot.state().q)  # stopped on exit: holds where it is

    world.data.eq_active[world.model.equality("grasp_right").id] = 0
    assert robot.state().grasped == (True, False)
