"""The closed loop shared by `sgdapp deploy` and `sgdapp eval`.

Every 10 Hz step: read the camera and the robot, label the frame (oracle, or the first-frame
mask tracked onwards), keep the last `n_obs` observations, ask the policy for a chunk when
the previous one is used up, and execute the chunk's next action through the same path as on
the real arm: the delta becomes a TCP target clamped to the workspace box, Ruckig streams it
at the controller rate, and the robot servos to it. Any fault (a NaN from the policy, an
unreachable target, a lost robot) stops the arm and ends the episode as a failure, with the
reason kept.
"""

from __future__ import annotations

import contextlib
import time
from collections import deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np
from sgdapp.drivers.interfaces import Action, Camera, Observation, Robot, RobotError
from sgdapp.drivers.motion import MotionStreamer, StreamerConfig, stream_chunk
from sgdapp.drivers.servo_loop import ServoLoop
from sgdapp.sim.workspace import sim_streamer_config


class ChunkPolicy(Protocol):
    """What the loop needs of a policy (sgdapp.policy's Policy fits through `PolicyAdapter`)."""

    n_obs_steps: int

    def reset(self) -> None: ...

    def act(self, history: list[Observation]) -> list[Action]: ...


def observation_arrays(obs: Observation) -> dict[str, np.ndarray | None]:
    """The arrays sgdapp.policy takes for one step."""
    return {"depth": obs.depth, "labels": obs.labels, "K": obs.K, "T_base_camera": obs.T_base_camera, "h": obs.h}


class PolicyAdapter:
    """Wraps `sgdapp.policy.inference.Policy` (arrays in, arrays out) as a `ChunkPolicy`."""

    def __init__(self, policy) -> None:
        self.policy = policy
        self.n_obs_steps = int(policy.cfg.n_obs_steps)

    def reset(self) -> None:
        self.policy.reset()

    def act(self, history: list[Observation]) -> list[Action]:
        chunk = np.asarray(self.policy.act([observation_arrays(o) for o in history]), dtype=np.float64)
        if chunk.ndim != 2 or chunk.shape[1] < 4 or not np.all(np.isfinite(chunk)):
            raise ValueError(f"policy chunk has shape {chunk.shape} or is not finite")
        return [Action(row[:3].copy(), float(row[3]), float(row[4]) if len(row) > 4 else 0.0, "policy")
                for row in chunk]


def load_policy(checkpoint: str, device: str = "auto", seed: int = 0, threads: int = 1,
                overrides: Sequence[str] = ()) -> PolicyAdapter:
    """Load a checkpoint for the control loop.

    Inference runs at batch 1, where torch's intra-op threads cost far more than they save on a
    CPU (measured: 50 ms with one thread, 200 ms median and 1.4 s p95 with two), so one thread.
    """
    import torch
    from sgdapp.policy.inference import Policy

    torch.set_num_threads(threads)

    return PolicyAdapter(Policy.from_checkpoint(checkpoint, device=device, seed=seed, overrides=overrides))


class Labeler(Protocol):
    """Label images for the loop: `first` on the episode's first frame, `next` afterwards."""

    def first(self, obs: Observation) -> np.ndarray: ...

    def next(self, obs: Observation) -> np.ndarray: ...


class OracleLabeler:
    """The stand-in renderer's segmentation, objects 1..N and the robot label kept."""

    def first(self, obs: Observation) -> np.ndarray:
        if obs.labels is None:
            raise ValueError("oracle labels need a camera that renders segmentation (the stand-in)")
        return obs.labels

    next = first




@dataclass(frozen=True)
class RolloutConfig:
    max_steps: int = 200
    control_hz: float = 10.0
    gripper_threshold: float | None = 0.5  # demos are binary open/closed; None passes values through
    extra_steps: int = 0  # steps to keep going after success
    # A real controller halts the arm when no target arrives for its watchdog time (100 ms), and a
    # step's other work (camera, tracker, log, inference) takes longer on a small CPU: stream from a
    # thread of its own for the whole episode (drivers.servo_loop). Off for the stand-in, whose time
    # only advances when it is stepped (deterministic).
    servo_thread: bool = False
    streamer: StreamerConfig = field(default_factory=sim_streamer_config)  # the stand-in's; a real cell passes its own


@dataclass
class StepRecord:
    step: int
    obs: Observation
    action: Action | None


@dataclass
class RolloutResult:
    success: bool
    steps: int
    steps_to_success: int | None
    error: str | None = None
    policy_ms: list[float] = field(default_factory=list)
    fault: Exception | None = field(default=None, repr=False, compare=False)
    """The exception that ended the episode (typed; `error` is its one-line text)."""


def observe(robot: Robot, camera: Camera) -> Observation:
    state = robot.state()
    frame = camera.read()
    info = camera.info
    return Observation(t=state.t, rgb=frame.rgb, depth=frame.depth, K=info.K, T_base_camera=info.T_base_camera,
                       q=state.q, tcp=state.tcp, gripper=state.gripper, h=state.h, labels=frame.labels,
                       extras={"qd": state.qd, "fingertips": state.fingertips})


def _with_labels(obs: Observation, labels: np.ndarray) -> Observation:
    return Observation(t=obs.t, rgb=obs.rgb, depth=obs.depth, K=obs.K, T_base_camera=obs.T_base_camera, q=obs.q,
                       tcp=obs.tcp, gripper=obs.gripper, h=obs.h, labels=labels, extras=obs.extras)


def run_episode(robot: Robot, camera: Camera, policy: ChunkPolicy, labeler: Labeler, config: RolloutConfig,
                success: Callable[[], bool] | None = None,
                on_step: Callable[[StepRecord], None] | None = None,
                should_stop: Callable[[], bool] | None = None,
                dry_run: bool = False) -> RolloutResult:
    """Run the policy until success, the step limit, a stop request or a fault.

    `on_step` sees every observation with the action chosen for it (for logging and the live
    view). With `dry_run` the loop observes and plans but sends nothing to the arm.
    """
    policy.reset()
    history: deque[Observation] = deque(maxlen=max(1, policy.n_obs_steps))
    pending: deque[Action] = deque()
    streamer = MotionStreamer(config.streamer, robot.state().tcp)
    step_s = 1.0 / config.control_hz
    result = RolloutResult(success=False, steps=0, steps_to_success=None)
    success_at: int | None = None
    try:
        with contextlib.ExitStack() as stack:
            loop = stack.enter_context(ServoLoop(robot, streamer)) if config.servo_thread and not dry_run else None
            for step in range(config.max_steps):
                if should_stop is not None and should_stop():
                    result.error = "stopped by the operator"
                    break
                obs = observe(robot, camera)
                labels = labeler.first(obs) if step == 0 else labeler.next(obs)
                obs = _with_labels(obs, labels)
                history.append(obs)
                while len(history) < history.maxlen:  # pad at the start of an episode
                    history.appendleft(history[0])
                if not pending:
                    t0 = time.perf_counter()
                    chunk = policy.act(list(history))
                    result.policy_ms.append(1e3 * (time.perf_counter() - t0))
                    if not chunk:
                        raise RobotError("the policy returned an empty chunk")
                    pending.extend(chunk)
                action = pending.popleft()
                if config.gripper_threshold is not None:
                    action = Action(action.delta_xyz, 1.0 if action.gripper >= config.gripper_threshold else 0.0,
                                    action.delta_yaw, action.source)
                if on_step is not None:
                    on_step(StepRecord(step, obs, action))
                if loop is not None:
                    loop.execute(action, step_s)
                elif not dry_run:
                    stream_chunk(robot, streamer, [action], step_duration=step_s)
                result.steps = step + 1
                if success is not None and success_at is None and success():
                    success_at = step + 1
                if success_at is not None and result.steps >= success_at + config.extra_steps:
                    break
    except Exception as exc:  # every fault ends the episode with the arm stopped, the reason kept
        result.error = f"{type(exc).__name__}: {exc}"
        result.fault = exc
        robot.stop()
    except BaseException:  # Ctrl-C and friends: stop the arm, then let it propagate
        robot.stop()
        raise
    result.steps_to_success = success_at
    result.success = success_at is not None and (success is None or success())
    return result
