"""Safety never exceeds its velocity and workspace limits, whatever it is asked (hypothesis)."""

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from shapeservo.robots.safety import Safety, safe_command
from shapeservo.types import CommandSpace

SPACE = CommandSpace("cartesian_velocity", tuple("abcdef"), np.full(6, 0.1),
                     np.array([-0.5, -0.3, 0.4] * 2), np.array([0.5, 0.3, 1.0] * 2))
anything = st.floats(allow_nan=True, allow_infinity=True, width=64)


@settings(max_examples=300, deadline=None)
@given(u=arrays(np.float64, 6, elements=anything),
       frac=arrays(np.float64, 6, elements=st.floats(0.0, 1.0)),
       dt=st.floats(1e-3, 1.0))
def test_limits_hold_inside_the_box(u, frac, dt):
    q = SPACE.position_lower + frac * (SPACE.position_upper - SPACE.position_lower)
    sent, _ = safe_command(u, q, dt, SPACE)
    assert np.all(np.isfinite(sent))
    assert np.all(np.abs(sent) <= SPACE.velocity_limit)
    nxt = q + sent * dt
    assert np.all(nxt >= SPACE.position_lower - 1e-12) and np.all(nxt <= SPACE.position_upper + 1e-12)


@settings(max_examples=200, deadline=None)
@given(u=arrays(np.float64, 6, elements=st.floats(-1.0, 1.0)),
       q=arrays(np.float64, 6, elements=st.floats(-2.0, 2.0)), dt=st.floats(1e-3, 1.0))
def test_outside_the_box_only_motions_back_in(u, q, dt):
    sent, _ = safe_command(u, q, dt, SPACE)
    assert np.all(np.abs(sent) <= SPACE.velocity_limit)
    below, above = q < SPACE.position_lower, q > SPACE.position_upper
    assert np.all(sent[below] >= 0) and np.all(sent[above] <= 0)


def test_non_finite_and_wrong_shape_become_zero_and_an_event():
    class Recorder:
        command_space = SPACE
        sent = []

        def state(self):
            from shapeservo.types import RobotState
            return RobotState(np.array([0.0, 0.0, 0.7] * 2), 1.5)

        def apply(self, u, dt):
            self.sent.append(u)

        def stop(self):
            pass

    safety = Safety(Recorder())
    safety.apply(np.array([np.nan, 0, 0, 0, 0, 0]), 0.1)
    safety.apply(np.zeros(5), 0.1)
    assert all(np.array_equal(u, np.zeros(6)) for u in Recorder.sent)
    assert [e.kind for e in safety.events] == ["non_finite_or_bad_shape"] * 2
    assert safety.events[0].time == 1.5
