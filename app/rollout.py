"""The one closed loop: `sgdapp eval`, `sgdapp deploy` and the MetaWorld benchmark all run it.

Every control step: label the observation (oracle, or the first-frame mask tracked onwards),
keep the last `n_obs` observations, ask the policy for a chunk when the previous one is used
up, and hand the chunk's next action to the `Env`, which moves the arm the way every
environment does (the delta becomes a TCP target clamped to the workspace box, Ruckig streams
it at the controller rate, the robot servos to it). Any fault (a NaN from the policy, an
unreachable target, a lost robot) ends the episode as a failure with the arm stopped and the
exception kept.
"""

from __future__ import annotations

import time
from collections import deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np
from sgdapp.drivers.interfaces import Action, Env, Observation, RobotError


class ChunkPolicy(Protocol):
    """What the loop needs of a policy (sgdapp.policy's Policy fits through `PolicyAdapter`)."""

    n_obs_steps: int

    def reset(self) -> None: ...

    def act(self, history: list[Observation]) -> list[Action]: ...


@dataclass(frozen=True)
class PolicyView:
    """What the policy saw and predicted at one call, for logs and viewers: the newest
    observation's SGP cloud in its reference frame, where that frame sat, the whole horizon."""

    points: np.ndarray
    """(N, 3) in the reference frame."""
    categories: np.ndarray
    """(N,) SGP category of each point (0 background, 1..n objects, then the robot if kept)."""
    T_base_reference: np.ndarray
    """(4, 4) the reference frame in the base frame."""
    horizon: np.ndarray
    """(H, action_dim) the predicted actions [dx, dy, dz, gripper, (dyaw)], base frame; the
    first ones are the chunk executed."""

    def chunk_poses(self, tcp: np.ndarray) -> np.ndarray:
        """(H, 4, 4) TCP poses the horizon leads to from `tcp`, deltas accumulated as predicted
        (before the executor's per-step clip and workspace clamp, which the targets show)."""
        tcp = np.asarray(tcp, dtype=np.float64)
        d = np.cumsum(np.asarray(self.horizon, dtype=np.float64)[:, :3], axis=0)
        yaw = np.cumsum(self.horizon[:, 4]) if self.horizon.shape[1] > 4 else np.zeros(len(d))
        poses = np.tile(np.eye(4), (len(d), 1, 1))
        c, s = np.cos(yaw), np.sin(yaw)
        rz = np.zeros((len(d), 3, 3))
        rz[:, 0, 0], rz[:, 0, 1], rz[:, 1, 0], rz[:, 1, 1], rz[:, 2, 2] = c, -s, s, c, 1.0
        poses[:, :3, :3] = rz @ tcp[:3, :3]
        poses[:, :3, 3] = tcp[:3, 3] + d
        return poses


class ViewablePolicy(Protocol):
    """An optional hook of a `ChunkPolicy`: what its last `act` saw and predicted."""

    def last_view(self) -> PolicyView | None: ...


def policy_view(policy: object) -> PolicyView | None:
    """The policy's view of its last call, for policies that offer one; None for the rest."""
    hook = getattr(policy, "last_view", None)
    return hook() if callable(hook) else None


def observation_arrays(obs: Observation) -> dict[str, np.ndarray | None]:
    """The arrays sgdapp.policy takes for one step."""
    return {"depth": obs.depth, "labels": obs.labels, "K": obs.K, "T_base_camera": obs.T_base_camera, "h": obs.h}


class PolicyAdapter:
    """Wraps `sgdapp.policy.inference.Policy` (arrays in, arrays out) as a `ChunkPolicy`."""

    def __init__(self, policy: Any) -> None:
        self.policy = policy
        self.n_obs_steps = int(policy.cfg.n_obs_steps)
        self._arrays: dict[int, tuple[Observation, dict[str, np.ndarray | None]]] = {}

    def reset(self) -> None:
        self.policy.reset()
        self._arrays = {}

    def act(self, history: list[Observation]) -> list[Action]:
        # The same (frozen) Observation gets the same arrays object back, so the policy reuses
        # the cloud it built for it at the previous call instead of building it again.
        previous, self._arrays = self._arrays, {}
        for o in history:
            hit = self._arrays.get(id(o)) or previous.get(id(o))
            self._arrays[id(o)] = hit if hit is not None and hit[0] is o else (o, observation_arrays(o))
        chunk = np.asarray(self.policy.act([self._arrays[id(o)][1] for o in history]), dtype=np.float64)
        if chunk.ndim != 2 or chunk.shape[1] < 4:
            raise ValueError(f"the policy returned a chunk of shape {chunk.shape}, not (steps, >= 4)")
        if not np.all(np.isfinite(chunk)):
            raise ValueError("the policy returned a non-finite action (NaN or inf); refused before it reached the "
                             "robot, arm stopped")
        return [Action(row[:3].copy(), float(row[3]), float(row[4]) if len(row) > 4 else 0.0, "policy")
                for row in chunk]

    @property
    def use(self) -> dict[str, int | str]:
        """How the network is being used (what `--set` may change after training), for reports."""
        cfg = self.policy.cfg
        use: dict[str, int | str] = {"n_action_steps": int(cfg.n_action_steps),
                                     "action_ensemble": str(cfg.action_ensemble),
                                     "inference_steps": int(cfg.diffusion.inference_steps)}
        if cfg.sgp.remember_occluded:  # reports from before the memory existed keep their keys
            use |= {"remember_occluded": 1, "hidden_below": int(cfg.sgp.hidden_below),
                    "carry_radius": str(cfg.sgp.carry_radius)}
        return use

    def last_view(self) -> PolicyView | None:
        """The newest cloud and the full horizon of the last `act`, as the policy kept them
        (nothing is built again)."""
        clouds = getattr(self.policy, "last_clouds", None)
        horizon = getattr(self.policy, "last_horizon", None)
        if not clouds or horizon is None:
            return None
        c = clouds[-1]
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = c.rotation, c.origin
        return PolicyView(c.points, c.labels, T, np.asarray(horizon))


def load_policy(checkpoint: str, device: str = "auto", seed: int = 0, threads: int = 1,
                overrides: Sequence[str] = ()) -> PolicyAdapter:
    """Load a checkpoint for the control loop, with `threads` torch threads (inference runs at
    batch 1, where extra intra-op threads cost more than they save on a CPU). `overrides` change
    how the network is used (see `Policy.from_checkpoint`)."""
    import torch
    from sgdapp.policy.inference import Policy

    torch.set_num_threads(threads)
    return PolicyAdapter(Policy.from_checkpoint(checkpoint, device=device, seed=seed, overrides=overrides))


class Labeler(Protocol):
    """Label images for the loop: `first` on the episode's first frame, `next` afterwards."""

    def first(self, obs: Observation) -> np.ndarray: ...

    def next(self, obs: Observation) -> np.ndarray: ...


class OracleLabeler:
    """The renderer's segmentation (the stand-in, MetaWorld): objects 1..N, the robot's label kept."""

    def first(self, obs: Observation) -> np.ndarray:
        if obs.labels is None:
            raise ValueError("oracle labels need a camera that renders segmentation (a simulator)")
        return obs.labels

    next = first


@dataclass(frozen=True)
class EpisodeSettings:
    max_steps: int | None = None  # None: the env's time limit
    gripper_threshold: float | None = 0.5
    """Demos recorded by a UR5e gripper are binary open/closed, so the command is thresholded;
    None passes it through (MetaWorld's experts use graded grab efforts: push closes to 0.6)."""
    extra_steps: int = 0  # steps to keep going after success


@dataclass
class StepRecord:
    step: int
    obs: Observation
    action: Action | None
    view: PolicyView | None = None
    """Set on the steps where the policy was asked for a chunk (policies with `last_view`)."""
    target: np.ndarray | None = None
    """The TCP target the env executed for this step (4x4), filled in before `after_step`
    by envs that expose `last_target`."""


@dataclass
class RolloutResult:
    success: bool
    steps: int
    steps_to_success: int | None
    error: str | None = None
    policy_ms: list[float] = field(default_factory=list)
    fault: BaseException | None = field(default=None, repr=False, compare=False)
    """The exception that ended the episode (typed; `error` is its one-line text)."""


def _with_labels(obs: Observation, labels: np.ndarray) -> Observation:
    return Observation(t=obs.t, rgb=obs.rgb, depth=obs.depth, K=obs.K, T_base_camera=obs.T_base_camera, q=obs.q,
                       tcp=obs.tcp, gripper=obs.gripper, h=obs.h, labels=labels, extras=obs.extras)


def run_episode(env: Env, policy: ChunkPolicy, labeler: Labeler, first: Observation,
                settings: EpisodeSettings = EpisodeSettings(),
                on_step: Callable[[StepRecord], None] | None = None,
                should_stop: Callable[[], bool] | None = None,
                after_step: Callable[[StepRecord], None] | None = None) -> RolloutResult:
    """Run the policy from `first` (the observation after `env.reset`) until success, the step
    limit, a stop request or a fault; `env.end_episode` is called in every case.

    `on_step` sees every observation with the action chosen for it (for logging and the live view),
    before the env moves; `after_step` sees the same record once the step was executed, with its
    target (steps that fault never get there).
    """
    policy.reset()
    history: deque[Observation] = deque(maxlen=max(1, policy.n_obs_steps))
    pending: deque[Action] = deque()
    max_steps = settings.max_steps if settings.max_steps is not None else env.max_steps
    result = RolloutResult(success=False, steps=0, steps_to_success=None)
    success_at: int | None = None
    obs = first
    try:
        for step in range(max_steps):
            if should_stop is not None and should_stop():
                result.error = "stopped by the operator"
                break
            obs = _with_labels(obs, labeler.first(obs) if step == 0 else labeler.next(obs))
            history.append(obs)
            while len(history) < (history.maxlen or 1):  # pad at the start of an episode
                history.appendleft(history[0])
            view = None
            if not pending:
                t0 = time.perf_counter()
                chunk = policy.act(list(history))
                result.policy_ms.append(1e3 * (time.perf_counter() - t0))
                if not chunk:
                    raise RobotError("the policy returned an empty chunk")
                pending.extend(chunk)
                view = policy_view(policy)
            action = pending.popleft()
            if settings.gripper_threshold is not None:
                action = Action(action.delta_xyz, 1.0 if action.gripper >= settings.gripper_threshold else 0.0,
                                action.delta_yaw, action.source)
            record = StepRecord(step, obs, action, view)
            if on_step is not None:
                on_step(record)
            obs = env.step(action)
            if after_step is not None:
                record.target = getattr(env, "last_target", None)
                after_step(record)
            result.steps = step + 1
            if success_at is None and env.success():
                success_at = step + 1
            if success_at is not None and result.steps >= success_at + settings.extra_steps:
                break
    except Exception as exc:  # every fault ends the episode with the arm stopped, the reason kept
        result.error = f"{type(exc).__name__}: {exc}"
        result.fault = exc
        env.end_episode(exc)
    except BaseException as exc:  # Ctrl-C and friends: stop the arm, then let it propagate
        env.end_episode(exc)
        raise
    else:
        env.end_episode(None)
    result.steps_to_success = success_at
    result.success = success_at is not None and env.success()
    return result
