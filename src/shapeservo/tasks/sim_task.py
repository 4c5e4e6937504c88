"""What every simulated task shares, whatever its robot: build the world, move to the start and
settle, record a reachable goal after a seeded displacement, reset, and the injectable faults.

A robot family (``dual_gripper.DualGripperTask``, ``arm_task.ArmTask``) subclasses ``SimTask`` and
supplies the world, the robot and the seeded goal; a task family then only composes the scene and
sets parameters. Quasi-statically the object's shape is a function of the robot's coordinates
(wherever friction does not remember a path), so a goal recorded after a displacement from the
start is reachable by the servo.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Any

import numpy as np

from shapeservo.errors import BadInput
from shapeservo.robots.motion import hold, move_to
from shapeservo.robots.safety import Safety
from shapeservo.sim.camera import SimCamera, noise_seed
from shapeservo.sim.grippers import pad_equalities
from shapeservo.sim.occluder import OccludedCamera, Occluder
from shapeservo.sim.scene import kick
from shapeservo.sim.world import SimWorld
from shapeservo.tasks import Goal
from shapeservo.types import Frame, ObjectInfo

# the phases of a task's depth noise (camera.depth_noise), each its own stream of the task's seed, so
# that what one renders (a goal's path kept or not) leaves the others' draws alone; the episodes'
# stream starts once the task is built and goes on through its resets
SETUP_NOISE, GOAL_NOISE, EPISODE_NOISE = 0, 1, 2


@dataclass
class GoalPath:
    """A goal's recording (:meth:`SimTask.goal_path`): the motions to it and the frames of every
    tick on the way (``frames`` None: not kept; each frame some 4 MB at 640 x 480)."""

    task: SimTask
    frames: list[Frame] | None

    def reach(self, robot: Safety, target: np.ndarray) -> None:
        """Move to ``target`` (n,) at the goal's speed and settle its settle time, every tick's
        frame kept when frames are."""
        frames, camera, goal = self.frames, self.task.camera, self.task.config.goal
        watch = None if frames is None else lambda: frames.append(camera.capture())
        move_to(robot, target, goal.speed, each=watch)
        hold(robot, goal.settle_s, each=watch)

    def goal(self) -> Goal:
        """The Goal here: this instant's frame, the vertices and q, and the frames on the way.
        The frame's depth noise comes from a stream of its own, the same whether the path was kept."""
        task = self.task
        return Goal(frame=task.goal_frame(), vertices=task.ground_truth(), q=task.robot.state().q,
                    path=tuple(self.frames or ()))


class SimTask:
    """Builds the world and the robot, moves to the start, records a goal, then resets; every motion
    through Safety, so the task's own moves keep the limits too.

    The config needs ``camera``, ``success``, ``start_settle_s`` and ``goal`` with ``speed``,
    ``settle_s``, ``workspace_margin`` (in the robot's coordinates) and ``keep_path``."""

    config_class: type
    default_method: dict[str, str]
    default_overrides: tuple[str, ...] = ()
    stage_overrides: dict[str, tuple[str, ...]] = {}  # stage name -> its settings on this task (builder.resolve)
    name = "sim-task"  # the task id, for messages
    flex = "object"
    holders: tuple[str, ...] = ()  # the names of the pads that hold the object (grippers.grasp_names)
    robot_bodies: tuple[str, ...] = ()  # bodies the camera leaves out of the object's mask

    def __init__(self, config: Any = None, seed: int = 0) -> None:
        self.config = config or self.config_class()
        self.seed = seed
        self.success = self.config.success
        self.object_info = replace(self.make_object_info(), task=self.name)
        self.world = self.build_world()
        self.robot = self.sim_robot = self.make_robot(self.world)  # a runner may wrap self.robot
        self._grasp_model = (self.world.model.eq_obj2id.copy(), self.world.model.eq_data.copy())
        self._space = self.robot.command_space
        self.camera = self._noisy = SimCamera(self.world, self.config.camera, robot_bodies=self.robot_bodies,
                                              seed=noise_seed(seed, SETUP_NOISE))
        try:
            self._setup(np.random.default_rng(seed))
        except BaseException:  # a task that cannot be built leaves no GL context behind
            self.camera.close()
            raise

    # --- what a robot or task family supplies ----------------------------------------------
    def make_object_info(self) -> ObjectInfo:
        raise NotImplementedError

    def build_world(self) -> SimWorld:
        raise NotImplementedError

    def make_robot(self, world: SimWorld) -> Any:
        """The simulated Robot over ``world`` (its ``command_space`` an attribute)."""
        raise NotImplementedError

    def start_target(self, q: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """(n,) where the robot goes from where it was built, ``q``, before the start settles
        (``rng``: the task's seeded stream, for a random start)."""
        return q

    def goal_target(self, rng: np.random.Generator) -> np.ndarray:
        """(n,) the seeded goal's robot coordinates."""
        raise NotImplementedError

    def feasible(self, target: np.ndarray) -> bool:
        """Whether goal target (n,) may be used (beyond the command space's bounds)."""
        return True

    # --- shared --------------------------------------------------------------------------
    def _setup(self, rng: np.random.Generator) -> None:
        safe = Safety(self.robot)
        self.start_q = self.start_target(self.robot.state().q, rng)
        move_to(safe, self.start_q, self.config.goal.speed)
        hold(safe, self.config.start_settle_s)
        self._start_state = self.world.get_state()
        occluder = self.config.occluder
        if occluder.kind != "none":  # sized on the object at the start; the goal's frame clean unless asked
            self.camera = OccludedCamera(self.camera, Occluder(self.world, self.camera, occluder, self.ground_truth()))
            self.camera.occluder.active = occluder.goal
        self.goal = self.record_goal(safe, rng)
        if isinstance(self.camera, OccludedCamera):
            self.camera.occluder.active = True
        self.restart_noise(EPISODE_NOISE)  # what follows the goal draws alike whether its path was kept
        self.reset()

    def reachable_target(self, target: np.ndarray) -> np.ndarray:
        """``target`` (n,), or BadInput when it leaves the command space's bounds (less the goal's
        margin) or fails ``feasible``: a task's own goal rule may not ask for what Safety would refuse."""
        space, margin = self.robot.command_space, self.config.goal.workspace_margin
        inside = np.all(target >= space.position_lower + margin) and np.all(target <= space.position_upper - margin)
        if not (inside and self.feasible(target)):
            raise BadInput(f"{self.name}: goal target {np.round(target, 4)} leaves the workspace or the object")
        return target

    def record_goal(self, robot: Safety, rng: np.random.Generator) -> Goal:
        path = self.goal_path()
        path.reach(robot, self.reachable_target(self.goal_target(rng)))
        return path.goal()

    def goal_path(self) -> GoalPath:
        """A goal's recording from here: ``reach`` for each motion to it (every tick's frame kept
        when ``goal.keep_path``), ``goal()`` for the Goal where they end."""
        return GoalPath(self, [] if self.config.goal.keep_path else None)

    def ground_truth(self) -> np.ndarray:
        """(V, 3) the object's vertices, world frame."""
        return self.world.flex_vertices(0)

    def restart_noise(self, phase: int) -> None:
        """Restart the camera's depth noise on the stream of ``phase`` (SETUP_NOISE, ...)."""
        self._noisy.reseed(noise_seed(self.seed, phase))

    def goal_frame(self) -> Frame:
        """The goal's frame, now, its depth noise the goal's own stream."""
        self.restart_noise(GOAL_NOISE)
        return self.camera.capture()

    def reset(self) -> None:
        """The start state: the robot at the start, every grasp on its vertices (the depth noise
        goes on: ``restart_noise(EPISODE_NOISE)`` draws the first episode's again)."""
        m = self.world.model
        m.eq_obj2id[:], m.eq_data[:] = self._grasp_model  # a slip fault retargets the grasps
        self.sim_robot.command_space = self._space
        self.world.set_state(self._start_state)

    def release_grasp(self, holder: int) -> None:
        """Fault: pad ``holder`` (an index into ``holders``: 0 left, 1 right) lets go of the object."""
        for k in pad_equalities(self.world.model, self.holders[holder]):
            self.world.data.eq_active[k] = 0

    def blow_up(self) -> None:
        """Fault: a physics blow-up (every velocity set huge; the next step diverges)."""
        kick(self.world)

    def close(self) -> None:
        self.camera.close()
