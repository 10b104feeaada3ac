"""Motion streaming: low-rate TCP targets in, jerk-limited servo targets at the control rate out.

One streamer serves the stand-in and the real arm. Targets (teleop at 30 Hz, a policy chunk at
10 Hz) are clamped to a workspace box, then Ruckig's position interface runs every control cycle
over four degrees of freedom (x, y, z, yaw about the base z axis; roll and pitch stay as they
were at `reset`). Ruckig ignores position limits and its waypoints are a paid feature, so we
stream single targets and keep the box ourselves: a target whose braking path would leave the
box is pulled inwards until Ruckig's own trajectory extrema fit.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Protocol, runtime_checkable

import numpy as np
from ruckig import InputParameter, OutputParameter, Result, Ruckig
from sgdapp.drivers.interfaces import Action, Robot, RobotError, RobotState
from sgdapp.drivers.transforms import yaw_rotation

_HOMOGENEOUS_ROW = np.array([0.0, 0.0, 0.0, 1.0])


@dataclass(frozen=True)
class WorkspaceBox:
    """Axis-aligned box in the base frame (m) the TCP may never leave."""

    lo: tuple[float, float, float] = (-0.75, -0.75, 0.02)
    hi: tuple[float, float, float] = (0.75, 0.75, 0.9)

    def __post_init__(self) -> None:
        lo, hi = np.asarray(self.lo, float), np.asarray(self.hi, float)
        if lo.shape != (3,) or hi.shape != (3,) or not (np.all(np.isfinite(lo)) and np.all(np.isfinite(hi))):
            raise ValueError("workspace box needs finite 3-vectors")
        if np.any(lo >= hi):
            raise ValueError("workspace box lo must be below hi on every axis")

    def clamp(self, p: np.ndarray) -> np.ndarray:
        return np.clip(np.asarray(p, dtype=np.float64), self.lo, self.hi)

    def contains(self, p: np.ndarray, tol: float = 1e-9) -> bool:
        p = np.asarray(p, dtype=np.float64)
        return bool(np.all(p >= np.asarray(self.lo) - tol) and np.all(p <= np.asarray(self.hi) + tol))


@dataclass(frozen=True)
class MotionLimits:
    """Per-axis limits for x, y, z (m/s, m/s^2, m/s^3) and yaw (rad/s, rad/s^2, rad/s^3)."""

    velocity: float = 0.25
    acceleration: float = 1.0
    jerk: float = 10.0
    yaw_velocity: float = 1.0
    yaw_acceleration: float = 4.0
    yaw_jerk: float = 40.0

    def __post_init__(self) -> None:
        for name in ("velocity", "acceleration", "jerk", "yaw_velocity", "yaw_acceleration", "yaw_jerk"):
            v = getattr(self, name)
            if not (isinstance(v, int | float) and math.isfinite(v) and v > 0):
                raise ValueError(f"{name} must be a positive finite number")

    def vectors(self) -> tuple[list[float], list[float], list[float]]:
        return ([self.velocity] * 3 + [self.yaw_velocity],
                [self.acceleration] * 3 + [self.yaw_acceleration],
                [self.jerk] * 3 + [self.yaw_jerk])


@dataclass(frozen=True)
class StreamerConfig:
    period: float = 0.002
    box: WorkspaceBox = field(default_factory=WorkspaceBox)
    limits: MotionLimits = field(default_factory=MotionLimits)
    max_delta: float = 0.05  # m: one action's delta is clipped to this length
    box_iterations: int = 8


class MotionStreamer:
    """Call `set_target` at any rate and `step` once per control cycle."""

    def __init__(self, config: StreamerConfig, tcp: np.ndarray) -> None:
        self.config = config
        self._otg = Ruckig(4, config.period)
        self._inp = InputParameter(4)
        self._out = OutputParameter(4)
        v, a, j = config.limits.vectors()
        self._inp.max_velocity, self._inp.max_acceleration, self._inp.max_jerk = v, a, j
        # The box as floats: `step` runs every 2 ms cycle and clamps three scalars.
        self._lo = tuple(float(x) for x in config.box.lo)
        self._hi = tuple(float(x) for x in config.box.hi)
        self.reset(tcp)

    def reset(self, tcp: np.ndarray) -> None:
        """Start from rest at `tcp` (clamped into the box); its roll/pitch are kept from now on."""
        T = np.asarray(tcp, dtype=np.float64)
        if T.shape != (4, 4) or not np.all(np.isfinite(T)):
            raise RobotError("streamer start pose is not a finite 4x4 matrix")
        yaw = tool_yaw(T)
        self._R0 = yaw_rotation(-yaw) @ T[:3, :3]  # orientation with the yaw taken out
        p = self.config.box.clamp(T[:3, 3])
        self._pos = np.array([*p, yaw])
        self._vel = [0.0] * 4  # Ruckig's lists; arrays only when asked for
        self._acc = [0.0] * 4
        self._pose_yaw = math.nan  # `pose` caches its rotation for the last yaw
        self._pose_R = np.eye(3)
        self._target = self._pos.copy()
        self._inp.current_position = self._pos.tolist()
        self._inp.current_velocity = [0.0] * 4
        self._inp.current_acceleration = [0.0] * 4
        self._inp.target_position = self._target.tolist()
        self._finished = True
        self._fit_first = False  # the last plan's first trajectory was checked and fit the box
        self._prepared = False  # the next cycle's point is already computed (`prepare`)

    # -- targets -------------------------------------------------------------------------------

    def set_target(self, xyz: np.ndarray, yaw: float | None = None) -> np.ndarray:
        """Set the goal (clamped into the box); returns the goal actually used (x, y, z, yaw)."""
        xyz = np.asarray(xyz, dtype=np.float64).reshape(3)
        if not np.all(np.isfinite(xyz)) or (yaw is not None and not math.isfinite(yaw)):
            raise RobotError("motion target is not finite")
        goal_yaw = self._target[3] if yaw is None else _unwrap(float(yaw), self._pos[3])
        self._target = np.array([*self.config.box.clamp(xyz), goal_yaw])
        self._finished = False
        self._prepared = False
        return self._target.copy()

    @property
    def target(self) -> np.ndarray:
        return self._target.copy()

    def target_pose(self) -> np.ndarray:
        """The goal as a TCP pose (4x4, base frame): its x, y, z and yaw, with the roll and pitch
        the stream keeps. What a log shows as the executed target of a step."""
        T = np.eye(4)
        T[:3, :3] = yaw_rotation(float(self._target[3])) @ self._R0
        T[:3, 3] = self._target[:3]
        return T

    @property
    def position(self) -> np.ndarray:
        """Current (x, y, z, yaw) of the stream."""
        return self._pos.copy()

    @property
    def velocity(self) -> np.ndarray:
        return np.array(self._vel, dtype=np.float64)

    @property
    def acceleration(self) -> np.ndarray:
        return np.array(self._acc, dtype=np.float64)

    @property
    def finished(self) -> bool:
        return self._finished

    # -- the per-cycle update ------------------------------------------------------------------

    def prepare(self) -> None:
        """Compute the next cycle's point now, so that the next `step` only takes it up.

        A new target is where a cycle's work goes (Ruckig plans a new trajectory and the box check
        may replan it several times): a streamer fed targets between cycles prepares them there,
        off the cycle's critical path. Nothing moves until `step`, so the point is the same.
        """
        if not self._finished and not self._prepared:
            self._plan()
            self._prepared = True

    def step(self) -> np.ndarray:
        """Advance one control cycle; returns the TCP servo target (4x4)."""
        if self._prepared or not self._finished:  # a prepared point is taken even if it ends the motion
            if not self._prepared:
                self._plan()
            self._prepared = False
            out = self._out
            out.pass_to_input(self._inp)
            x, y, z, yaw = out.new_position
            self._vel = out.new_velocity
            self._acc = out.new_acceleration
            # Numerical guard only: planning keeps the trajectory inside the box. (min/max on
            # floats is np.clip without its per-call overhead: the same values, NaN included.)
            lo, hi = self._lo, self._hi
            self._pos = np.array([min(max(x, lo[0]), hi[0]), min(max(y, lo[1]), hi[1]),
                                  min(max(z, lo[2]), hi[2]), yaw])
        return self.pose()

    def _plan(self) -> None:
        lo, hi = self._lo, self._hi
        goal = self._target.copy()
        for it in range(max(1, self.config.box_iterations)):
            result, used = self._update(goal)
            if it == 0 and used is not goal and not np.array_equal(used, goal):
                # Keep the nudged goal from now on: alternating between the two replans every cycle.
                self._target = used.copy()
            goal = used
            if it == 0 and self._fit_first and not self._out.new_calculation:
                break  # Ruckig kept last cycle's trajectory, which was checked and fits
            ext = self._out.trajectory.position_extrema
            over = [max(0.0, ext[i].max - hi[i]) for i in range(3)]
            under = [max(0.0, lo[i] - ext[i].min) for i in range(3)]
            fits = max(over) <= 1e-9 and max(under) <= 1e-9
            if it == 0:
                self._fit_first = fits
            if fits:
                break
            goal[:3] = np.clip(goal[:3] - np.array(over) + np.array(under), lo, hi)
        self._finished = result == Result.Finished and np.allclose(goal, self._target)

    def _update(self, goal: np.ndarray) -> tuple[Result, np.ndarray]:
        """One Ruckig update towards `goal`.

        Ruckig 0.19 raises on a few exact boundary profiles (from rest, a displacement of
        exactly 2 j t^3, e.g. 2 cm with a = 1 and j = 10). Moving the goal a micrometre towards
        the current position steps off that case and stays inside the box (both are in it).
        """
        for k in range(4):
            # k = 0 is the goal itself (the common case, every cycle); then ever larger nudges.
            trial = goal if k == 0 else goal - 1e-6 * 10 ** (k - 1) * np.sign(goal - self._pos)
            self._inp.target_position = trial.tolist()
            try:
                result = self._otg.update(self._inp, self._out)
            except Exception as exc:  # RuckigError is not importable as a class in every build
                last: Exception = exc
                continue
            if result not in (Result.Working, Result.Finished):
                raise RobotError(f"Ruckig failed: {result}")
            return result, trial
        raise RobotError(f"Ruckig failed for target {goal.tolist()}: {last}")

    def pose(self) -> np.ndarray:
        """The stream's TCP pose (a new 4x4). The rotation is recomputed only when the yaw moved:
        most cycles translate only."""
        yaw = self._pos[3]
        if yaw != self._pose_yaw:
            self._pose_R = yaw_rotation(yaw) @ self._R0
            self._pose_yaw = yaw
        T = np.empty((4, 4))
        T[:3, :3] = self._pose_R
        T[:3, 3] = self._pos[:3]
        T[3] = _HOMOGENEOUS_ROW
        return T


def tool_yaw(T: np.ndarray) -> float:
    """Yaw of the tool about the base z axis, from the tool x axis projected on the base xy plane."""
    x = np.asarray(T)[:3, 0]
    if math.hypot(x[0], x[1]) < 1e-6:  # x axis vertical: fall back to the y axis
        y = np.asarray(T)[:3, 1]
        return math.atan2(y[1], y[0]) - math.pi / 2
    return math.atan2(x[1], x[0])


def _unwrap(angle: float, near: float) -> float:
    return near + (angle - near + math.pi) % (2 * math.pi) - math.pi


def actions_to_targets(start: np.ndarray, actions: Sequence[Action], config: StreamerConfig,
                       yaw0: float = 0.0) -> np.ndarray:
    """Turn a chunk of relative actions into absolute (x, y, z, yaw) targets.

    Deltas accumulate from `start` (xyz) in the base frame; each delta is clipped to
    `max_delta` and each target clamped into the box, so a wild policy output cannot ask for a
    far jump. Returns an (N, 4) array.
    """
    p = config.box.clamp(np.asarray(start, dtype=np.float64).reshape(3))
    yaw = float(yaw0)
    out = np.empty((len(actions), 4))
    for i, a in enumerate(actions):
        d = np.asarray(a.delta_xyz, dtype=np.float64).reshape(3)
        if not np.all(np.isfinite(d)) or not math.isfinite(a.delta_yaw):
            raise RobotError(f"action {i} is not finite")
        n = float(np.linalg.norm(d))
        if n > config.max_delta:
            d *= config.max_delta / n
        p = config.box.clamp(p + d)
        yaw += float(a.delta_yaw)
        out[i] = [*p, yaw]
    return out


def step_goal(state: RobotState, action: Action, streamer: MotionStreamer) -> np.ndarray:
    """The (x, y, z, yaw) target of one step: the action's delta applied to the measured TCP.

    This is how the demos' actions were made (target = measured pose + delta), and the one rule
    every path that executes an action follows (the stand-in, the real arm's servo thread).
    """
    return actions_to_targets(state.tcp[:3, 3], [action], streamer.config, streamer.target[3])[0]


def stream_chunk(robot: Robot, streamer: MotionStreamer, actions: Sequence[Action],
                 step_duration: float = 0.1, relative_to: str = "measured") -> RobotState:
    """Execute a policy chunk: one target per action, `step_duration` seconds each.

    With `relative_to="measured"` (the default) each delta is applied to the TCP as measured
    when its step starts, which is how the demos' actions were made (target = measured pose +
    delta): if the arm lags behind the stream, the targets wait for it instead of running away
    (a policy that keeps asking for "2 cm down" while the arm is still catching up would
    otherwise drive the target through the table). `relative_to="target"` accumulates the
    deltas from the stream's own target (jogging by key presses).
    The gripper command of each action is sent when its step starts. Returns the last state.
    """
    if relative_to not in ("measured", "target"):
        raise ValueError(f"relative_to must be 'measured' or 'target', got {relative_to!r}")
    cycles = max(1, round(step_duration / streamer.config.period))
    state = robot.state()
    planned = actions_to_targets(streamer.target[:3], actions, streamer.config, streamer.target[3])
    for i, action in enumerate(actions):
        goal = step_goal(state, action, streamer) if relative_to == "measured" else planned[i]
        streamer.set_target(goal[:3], goal[3])
        robot.set_gripper(float(np.clip(action.gripper, 0.0, 1.0)))
        for _ in range(cycles):
            robot.servo_tcp(streamer.step())
            state = robot.sync()
    return state


@dataclass(frozen=True)
class JointLimits:
    """Per-joint limits of a joint-space move (rad/s, rad/s^2, rad/s^3): slow, as a first move
    from an unknown pose should be (a UR's default moveJ speed is about 1 rad/s)."""

    velocity: float = 0.5
    acceleration: float = 1.0
    jerk: float = 10.0


@runtime_checkable
class JointMover(Protocol):
    """A robot that runs a joint move itself, every cycle on its own clock (the UR5e's servo
    process); `stream_joint_move` hands the move over to it."""

    def move_joints(self, q_goal: np.ndarray, limits: JointLimits = ..., timeout: float = ...,
                    should_stop: Callable[[], bool] | None = None) -> RobotState: ...


def stream_joint_move(robot: Robot, q_goal: np.ndarray, limits: JointLimits = JointLimits(),
                      timeout: float = 30.0, should_stop: Callable[[], bool] | None = None) -> RobotState:
    """Move to `q_goal` in joint space from wherever the arm is: a jerk-limited Ruckig trajectory
    over the six joints, one `servo_joints` per control cycle, starting from the measured joints.

    This is the way home from a pose the Cartesian stream cannot start from (outside the
    workspace box, or a tool orientation other than the cell's). `should_stop` is asked before
    every cycle; once it answers True the arm is stopped and the move ends where it is. A robot
    that moves its joints itself (`JointMover`) is handed the move. Raises
    RobotError if the goal is not finite or the move does not finish within `timeout` seconds of
    control time.
    """
    if isinstance(robot, JointMover):
        return robot.move_joints(q_goal, limits, timeout=timeout, should_stop=should_stop)
    q_goal = np.asarray(q_goal, dtype=np.float64).reshape(-1)
    if q_goal.shape != (6,) or not np.all(np.isfinite(q_goal)):
        raise RobotError(f"joint goal is not a finite 6-vector: {q_goal!r}")
    otg, inp, out = Ruckig(6, robot.period), InputParameter(6), OutputParameter(6)
    state = robot.state()
    inp.current_position = np.asarray(state.q, dtype=np.float64).tolist()
    inp.current_velocity = [0.0] * 6
    inp.current_acceleration = [0.0] * 6
    inp.target_position = q_goal.tolist()
    inp.max_velocity = [limits.velocity] * 6
    inp.max_acceleration = [limits.acceleration] * 6
    inp.max_jerk = [limits.jerk] * 6
    for _ in range(max(1, int(timeout / robot.period))):
        if should_stop is not None and should_stop():
            robot.stop()
            return robot.sync()
        result = otg.update(inp, out)
        if result not in (Result.Working, Result.Finished):
            raise RobotError(f"Ruckig failed on the joint move: {result}")
        robot.servo_joints(np.array(out.new_position))
        state = robot.sync()
        out.pass_to_input(inp)
        if result == Result.Finished:
            return state
    raise RobotError(f"the joint move did not finish within {timeout:.0f} s")
