"""A compiled MuJoCo model and its data, stepped with divergence checks (dm_control's layering)."""

from __future__ import annotations

from collections.abc import Callable

import mujoco
import numpy as np

from shapeservo.errors import BadInput, SimulationDiverged
from shapeservo.sim.steps import whole_steps

_INSTABILITY_WARNINGS = (
    mujoco.mjtWarning.mjWARN_BADQACC,
    mujoco.mjtWarning.mjWARN_BADQVEL,
    mujoco.mjtWarning.mjWARN_BADQPOS,
)


class SimWorld:
    """Owns ``model`` and ``data``; the only place physics is advanced.

    ``pre_step`` callbacks run before every ``mj_step``, in order: a kinematic body follows its
    path there (003's tool and hands), a camera stream renders its frames at its own rate.
    """

    def __init__(self, model: mujoco.MjModel) -> None:
        self.model = model
        self.data = mujoco.MjData(model)
        self.pre_step: list[Callable[[], None]] = []
        self._state_spec = mujoco.mjtState.mjSTATE_INTEGRATION
        mujoco.mj_forward(self.model, self.data)

    @property
    def timestep(self) -> float:
        return float(self.model.opt.timestep)

    @property
    def time(self) -> float:
        return float(self.data.time)

    def steps_for(self, seconds: float) -> int:
        """Number of physics steps in ``seconds``, a whole multiple of the timestep (``whole_steps``)."""
        return whole_steps(seconds, self.timestep)

    def step(self, n: int = 1, ctrl_rate: np.ndarray | None = None) -> None:
        """Advance ``n`` steps; ``ctrl_rate`` (nu,) is added to ``ctrl`` per second of simulated time.

        Raises SimulationDiverged on a non-finite state or an instability warning, the warning
        MuJoCo would otherwise answer with a silent reset.
        """
        m, d = self.model, self.data
        before = [int(d.warning[w].number) for w in _INSTABILITY_WARNINGS]
        dctrl = None if ctrl_rate is None else np.asarray(ctrl_rate, dtype=float) * self.timestep
        for _ in range(n):
            if dctrl is not None:
                d.ctrl += dctrl
            for callback in self.pre_step:
                callback()
            mujoco.mj_step(m, d)
            if not (np.isfinite(d.qpos).all() and np.isfinite(d.qvel).all()):
                raise SimulationDiverged(f"non-finite state at t={d.time:.3f} s")
        after = [int(d.warning[w].number) for w in _INSTABILITY_WARNINGS]
        for w, b, a in zip(_INSTABILITY_WARNINGS, before, after):
            if a > b:
                raise SimulationDiverged(f"MuJoCo warning {w.name} at t={d.time:.3f} s")

    def get_state(self) -> np.ndarray:
        """The full integration state (time, qpos, qvel, act, ctrl, eq_active, ...)."""
        size = mujoco.mj_stateSize(self.model, self._state_spec)
        state = np.empty(size)
        mujoco.mj_getState(self.model, self.data, state, self._state_spec)
        return state

    def set_state(self, state: np.ndarray) -> None:
        mujoco.mj_setState(self.model, self.data, np.asarray(state, dtype=float), self._state_spec)
        mujoco.mj_forward(self.model, self.data)

    def place_static_body(self, name: str, pos: np.ndarray, rot: np.ndarray) -> None:
        """Move the world-fixed body ``name`` to ``pos`` (3,) with orientation ``rot`` (3, 3) (columns =
        its axes in the world frame); a change of the model, kept across ``set_state``."""
        quat = np.empty(4)
        mujoco.mju_mat2Quat(quat, np.asarray(rot, dtype=float).ravel())
        body = self.model.body(name).id
        self.model.body_pos[body] = pos
        self.model.body_quat[body] = quat
        mujoco.mj_forward(self.model, self.data)

    def flex_vertices(self, flex_id: int = 0) -> np.ndarray:
        """(V, 3) current vertex positions of flex ``flex_id`` in the world frame (a copy)."""
        m = self.model
        start = m.flex_vertadr[flex_id]
        return self.data.flexvert_xpos[start : start + m.flex_vertnum[flex_id]].copy()

    def flex_triangles(self, flex_id: int = 0) -> np.ndarray:
        """(T, 3) vertex indices (into ``flex_vertices``) of each triangle of a 2-d flex (a shell)."""
        m = self.model
        if int(m.flex_dim[flex_id]) != 2:
            raise BadInput(f"flex {flex_id} has dimension {int(m.flex_dim[flex_id])}; triangles need a 2-d flex")
        start, count = m.flex_elemdataadr[flex_id], m.flex_elemnum[flex_id]
        return m.flex_elem[start: start + 3 * count].reshape(count, 3).copy()

