"""`RigEnv`: a rig (the real arm or the stand-in's) as an `Env`, for deploying, recording and jogging.

Every action goes the one way an action becomes motion (`drivers.motion.step_goal`: the delta on
the measured TCP; an operator's jog through `teleop_step` adds to the stream's target instead): on
the stand-in synchronously through `drivers.motion.stream_chunk` (its time advances only when it is
stepped, so it stays deterministic); on a real arm through a servo stream that servos every
control cycle from the episode's first step to its end, so the 500 Hz stream never waits for the
10 Hz loop (a UR controller halts the arm after 100 ms without a target): the UR5e's servo process
(`drivers.ur5e.servo_process`) by default, or a `drivers.servo_loop.ServoLoop` thread.

The robot is reached only through `HaltableRobot`: once `halt()` is called (any thread), the next
servo command stops the arm instead, so the stop key halts it within one control cycle whatever
the 10 Hz step is doing.
"""

from __future__ import annotations

import logging
import threading

import numpy as np
from sgdapp.app.hardware import Rig, reset_scene
from sgdapp.drivers.camera_watchdog import TimedCamera
from sgdapp.drivers.interfaces import (
    Action,
    Camera,
    CameraInfo,
    Observation,
    Robot,
    RobotError,
    RobotState,
    UnreachableTargetError,
)
from sgdapp.drivers.loop_stats import LoopStats
from sgdapp.drivers.motion import (
    MotionStreamer,
    StreamerConfig,
    WorkspaceBox,
    actions_to_targets,
    stream_chunk,
    stream_joint_move,
    tool_yaw,
)
from sgdapp.drivers.servo_loop import ServoStream, StreamingRobot, open_servo_stream
from sgdapp.sim.workspace import sim_streamer_config

log = logging.getLogger(__name__)


class HaltedError(RobotError):
    """The operator pressed stop; the arm was stopped before this servo command."""


class HaltableRobot:
    """A Robot proxy that refuses every servo command once `halted` is set, stopping the arm.

    A gripper command is sent only when it changes: on a real gripper each one is a socket
    round trip, and the loop repeats the same command every step.
    """

    def __init__(self, robot: Robot, halted: threading.Event) -> None:
        self.robot, self.halted = robot, halted
        self.period = robot.period
        self.cycles_after_halt = 0
        self.gripper_sent: float | None = None

    def gate(self) -> None:
        """Once halted: stop the arm and raise HaltedError (a stream in a servo process calls this
        while the loop waits for cycles)."""
        if self.halted.is_set():
            self.robot.stop()
            raise HaltedError("stopped by the operator (stop key)")

    def servo_tcp(self, tcp: np.ndarray) -> None:
        self.gate()
        self.robot.servo_tcp(tcp)

    def servo_joints(self, q: np.ndarray) -> None:
        self.gate()
        self.robot.servo_joints(q)

    def sync(self) -> RobotState:
        s = self.robot.sync()
        if self.halted.is_set():
            self.cycles_after_halt += 1
        return s

    def set_gripper(self, position: float, speed: float = 1.0, force: float = 1.0) -> None:
        if not self.halted.is_set() and position != self.gripper_sent:
            self.robot.set_gripper(position, speed, force)
            self.gripper_sent = position

    def state(self) -> RobotState:
        return self.robot.state()

    def stop(self) -> None:
        self.robot.stop()

    def hold(self) -> None:
        self.robot.hold()

    def close(self) -> None:
        self.robot.close()

    def __enter__(self) -> HaltableRobot:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class RigEnv:
    """The `Env` of a rig at `control_hz`, plus what the recorder needs between episodes
    (jogging with `idle`, `pause`, `go_home`, `set_gripper`).

    `servo_thread` (default: on for a real arm) streams from a servo stream owned by the env from
    the first step after `reset` until `end_episode`, `pause` or a halt. With `dry_run` a step
    observes but moves nothing. A real rig's frames must come within `camera_timeout` s (the
    stand-in renders synchronously and cannot stall).
    """

    def __init__(self, rig: Rig, control_hz: float = 10.0, max_steps: int | None = None,
                 box: WorkspaceBox | None = None, servo_thread: bool | None = None, dry_run: bool = False,
                 camera_timeout: float = 2.0) -> None:
        self.rig = rig
        self.camera: Camera = rig.camera if rig.kind == "sim" else TimedCamera(rig.camera, camera_timeout)
        self.control_hz = control_hz
        self._max_steps = max_steps
        self.servo_thread = rig.kind != "sim" if servo_thread is None else servo_thread
        self.dry_run = dry_run
        self.halted = threading.Event()
        self.robot = HaltableRobot(rig.robot, self.halted)
        box = box if box is not None else rig.cell_config.box
        period = float(rig.robot.period)
        # The stand-in moves through the very stream its demos and evaluations use; a real arm gets
        # the streamer's conservative default limits.
        config = sim_streamer_config(period, box) if rig.kind == "sim" else StreamerConfig(period=period, box=box)
        self.streamer = MotionStreamer(config, rig.robot.state().tcp)
        self.steps = 0
        self.last_target: np.ndarray | None = None
        """The TCP target (4x4, base frame) the last `step` executed; None when it moved nothing."""
        self.warning = ""
        self._loop: ServoStream | None = None
        self.loop_stats: LoopStats | None = None
        """Set to a LoopStats to measure a servo thread's timing (benchmarks; a servo process keeps its own)."""
        if rig.kind == "sim" and rig.env is not None and rig.env.seed is None:
            reset_scene(rig.env, 0)  # a fresh MuJoCo model is not at home until its first reset
            self.streamer.reset(rig.robot.state().tcp)

    # -- the Env protocol ----------------------------------------------------------------------
    @property
    def max_steps(self) -> int:
        if self._max_steps is not None:
            return self._max_steps
        return self.rig.env.max_steps if self.rig.env is not None else 600

    def reset(self, seed: int) -> Observation:
        """New episode: the stand-in resets its scene; a real arm is driven home first."""
        self._end_stream()
        self.clear_halt()
        self.steps = 0
        if self.rig.env is not None and self.rig.kind == "sim":
            reset_scene(self.rig.env, seed)
            self.robot.gripper_sent = None  # the scene reset opened the gripper
        else:
            self.go_home()
        self.pause()
        return self.observe()

    def step(self, action: Action) -> Observation:
        """One control step. A halt ends it early with the arm stopped (then `done` is true)."""
        return self._step(action, jog=False)

    def _step(self, action: Action, jog: bool) -> Observation:
        self.last_target = None
        if not self.dry_run and not self.halted.is_set():
            try:
                self._move(action, jog)
                self.last_target = self.streamer.target_pose()
            except HaltedError:  # the operator's stop, not a fault: the arm is stopped, the episode over
                self._end_stream()
        self.steps += 1
        return self.observe()

    def success(self) -> bool:
        return bool(self.rig.env.success()) if self.rig.kind == "sim" and self.rig.env is not None else False

    def end_episode(self, fault: BaseException | None = None) -> None:
        """Stop streaming. After a fault the arm is stopped; otherwise it is held still, so the
        watchdog stays out of what follows (closing and hashing the log)."""
        self._end_stream()
        if fault is not None:
            self.rig.robot.stop()
        elif not self.halted.is_set():
            try:
                self.rig.robot.hold()
            except RobotError as exc:
                log.warning("could not hold the arm after the episode: %s", exc)
        self.streamer.reset(self.rig.robot.state().tcp)

    # -- motion ----------------------------------------------------------------------------------
    def _move(self, action: Action, jog: bool = False) -> None:
        """One step's motion. A policy's or expert's delta applies to the measured TCP (`step_goal`);
        an operator's jog (`jog`) to the stream's own target, so that every press is carried out in
        full: at a real arm's stream limits a 1 cm jog takes about 0.3 s, several 10 Hz steps, and
        applied to the measured TCP each later step (a zero action too) would retarget the stream
        to where the arm had got so far and cut the rest of the jog off."""
        step_s = 1.0 / self.control_hz
        if not self.servo_thread:
            stream_chunk(self.robot, self.streamer, [action], step_duration=step_s,
                         relative_to="target" if jog else "measured")
            return
        if self._loop is None:
            self._loop = open_servo_stream(self.robot, self.streamer, inner=self.rig.robot, gate=self.robot.gate,
                                           stats=self.loop_stats)
        if not jog:
            self._loop.execute(action, step_s)
            return
        goal = self.jog_goal(action)
        self._loop.set_target(goal[:3], goal[3])
        self.robot.set_gripper(float(np.clip(action.gripper, 0.0, 1.0)))
        self._loop.wait_cycles(max(1, round(step_s / self.streamer.config.period)))

    def jog_goal(self, action: Action) -> np.ndarray:
        """Where an operator's jog sends the stream: (x, y, z, yaw), the press added to the stream's
        own target (clipped and clamped as every target is)."""
        target = self.streamer.target
        return actions_to_targets(target[:3], [action], self.streamer.config, target[3])[0]

    def recorded_action(self, obs: Observation, action: Action) -> Action:
        """The action a demo records for a jog, seen at `obs`: the jog's goal minus the measured TCP.

        A jog moves the stream's target, and a 1 cm press takes a real arm some 0.3 s (several
        10 Hz steps) to carry out; a policy's delta, by contrast, applies to the TCP as measured
        (`step_goal`). Recording the press itself would label the steps the arm is still moving
        through as zero, and a policy trained on them would stop short; goal minus measured is
        the delta that, executed as a policy's is, sends the arm where the operator sent it.
        Yaw accumulates on the stream's target in both paths, so it keeps the press."""
        goal = self.jog_goal(action)
        delta = goal[:3] - np.asarray(obs.tcp, dtype=np.float64)[:3, 3]
        return Action(delta_xyz=delta, gripper=action.gripper, delta_yaw=action.delta_yaw, source=action.source)

    def _end_stream(self) -> None:
        """End the servo thread, if one runs (the arm keeps its last target until told otherwise)."""
        loop, self._loop = self._loop, None
        if loop is not None:
            loop.close()

    @property
    def motion_done(self) -> bool:
        """Whether the arm has carried out its last target and is at rest. The app's own streamer
        knows when it runs the trajectory (the stand-in, the servo thread); a servo process plans in
        its own process, so there the arm's measured pose and speed say it."""
        if self._loop is None or not isinstance(self.rig.robot, StreamingRobot):
            return self.streamer.finished
        state = self.rig.robot.state()
        goal = self.streamer.target
        off = float(np.linalg.norm(state.tcp[:3, 3] - goal[:3]))
        turn = abs((tool_yaw(state.tcp) - goal[3] + np.pi) % (2 * np.pi) - np.pi)
        return off < 1e-3 and turn < 2e-3 and float(np.max(np.abs(state.qd))) < 1e-2

    @property
    def done(self) -> bool:
        return self.steps >= self.max_steps or self.halted.is_set()

    @property
    def cycles_after_halt(self) -> int:
        """Servo cycles that ran after a halt was requested (0, or 1 when it came mid-cycle)."""
        return self.robot.cycles_after_halt

    def halt(self) -> None:
        """The stop key (any thread). A servo thread sees it at its next cycle; a servo process is
        told at once, since the 10 Hz loop may be busy (inference) for a while before it looks."""
        self.halted.set()
        if self._loop is not None and isinstance(self.rig.robot, StreamingRobot):
            self.rig.robot.stop()

    def clear_halt(self) -> None:
        self.halted.clear()
        self.robot.cycles_after_halt = 0

    def pause(self) -> None:
        """About to stop streaming for a while (file I/O, inference, waiting for keys): tell a real
        controller to hold still, so its 100 ms watchdog does not halt the arm. The next step
        resumes streaming."""
        self._end_stream()
        self.rig.robot.hold()
        self.streamer.reset(self.rig.robot.state().tcp)

    def go_home(self, max_s: float = 30.0) -> None:
        """Drive the arm to the cell's home joints from wherever it is, in joint space (as a UR's
        moveJ): a real arm starts where it was left, possibly outside the workspace box or with
        another tool orientation, where a Cartesian stream could not start. The halt key works
        throughout; the Cartesian stream restarts from wherever the arm ends up."""
        self._end_stream()
        self.set_gripper(0.0)
        try:
            stream_joint_move(self.rig.robot, np.asarray(self.rig.cell_config.home_q), timeout=max_s,
                              should_stop=self.halted.is_set)
        finally:
            self.streamer.reset(self.rig.robot.state().tcp)

    def teleop_step(self, action: Action) -> Observation:
        """`step` for an operator: the jog adds to the stream's target (not to the measured TCP; see
        `_move`), and an unreachable target holds the arm with a warning instead of ending the
        episode (the operator jogs elsewhere)."""
        try:
            return self._step(action, jog=True)
        except UnreachableTargetError as exc:
            self._end_stream()
            self.warning = f"target out of reach, arm held: {exc}"
            self.streamer.reset(self.rig.robot.state().tcp)
            return self.observe()

    def idle(self, action: Action) -> Observation:
        """A step outside an episode (jogging, live view): not counted towards the time limit."""
        obs = self.teleop_step(action)
        self.steps -= 1
        return obs

    def set_gripper(self, value: float) -> None:
        """Gripper command outside a step (idle toggling), sent only when it changes."""
        self.robot.set_gripper(float(np.clip(value, 0.0, 1.0)))

    @property
    def gripper(self) -> float:
        """The last gripper command sent (0 before any)."""
        return self.robot.gripper_sent or 0.0

    @property
    def camera_info(self) -> CameraInfo:
        return self.rig.camera.info

    def release_camera(self) -> None:
        """Free the camera's per-thread resources (call from the thread that ran the episodes)."""
        release = getattr(self.camera, "release", None)
        if release is not None:
            release()

    def observe(self) -> Observation:
        s = self.rig.robot.state()
        f = self.camera.read()
        cam = self.camera.info
        return Observation(t=s.t, rgb=f.rgb, depth=f.depth, K=cam.K, T_base_camera=cam.T_base_camera, q=s.q,
                           tcp=s.tcp, gripper=s.gripper, h=s.h, labels=f.labels,
                           extras={"qd": s.qd, "fingertips": s.fingertips})
