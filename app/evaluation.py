"""Closed-loop evaluation in the stand-in: rollouts, success rates and Wilson intervals."""

from __future__ import annotations

import math
import platform
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import numpy as np
from sgdapp.app.rollout import ChunkPolicy, Labeler, OracleLabeler, RolloutConfig, StepRecord, run_episode
from sgdapp.app.seeds import eval_seeds
from sgdapp.drivers.interfaces import Camera, CameraFrame, CameraInfo

Z95 = 1.959963984540054


def wilson_interval(successes: int, n: int, z: float = Z95) -> tuple[float, float]:
    """Wilson score interval of a binomial proportion (95% by default)."""
    if n <= 0:
        raise ValueError("the interval needs at least one episode")
    if not 0 <= successes <= n:
        raise ValueError("successes must be in 0..n")
    p = successes / n
    denom = 1 + z * z / n
    centre = (p + z * z / (2 * n)) / denom
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / denom
    return max(0.0, centre - half), min(1.0, centre + half)


@dataclass(frozen=True)
class EvalSettings:
    task: str
    episodes: int = 20
    seed: int = 0
    region_scale: float = 1.0
    camera_offset: tuple[float, float, float, float, float, float] = (0.0,) * 6
    masks: str = "oracle"  # oracle | click
    width: int = 320
    height: int = 240
    calibrated: bool = True
    """False: the camera is moved by `camera_offset` but the policy is given its nominal pose, as
    after a bump nobody re-calibrated, so every back-projected point is displaced; with True the
    policy back-projects with the moved camera's true extrinsics."""


@dataclass
class EpisodeReport:
    seed: int
    success: bool
    steps: int
    steps_to_success: int | None
    error: str | None
    policy_ms_median: float | None


@dataclass
class EvalReport:
    task: str
    episodes: int
    successes: int
    success_rate: float
    ci95_low: float
    ci95_high: float
    region_scale: float
    camera_offset: list[float]
    calibrated: bool
    masks: str
    seeds: list[int]
    per_episode: list[dict]
    mean_steps_to_success: float | None
    wall_s: float
    machine: str = field(default_factory=lambda: f"{platform.machine()} {platform.processor()}".strip())
    checkpoint: str | None = None

    def to_dict(self) -> dict:
        return asdict(self)


EpisodeHook = Callable[[int, StepRecord], None]  # (seed, record)


class StaleCalibration:
    """A camera that has moved since it was calibrated: frames from where it is now, and the
    pose it had when calibrated as its extrinsics."""

    def __init__(self, camera: Camera, calibrated_pose: np.ndarray) -> None:
        self.camera = camera
        self.calibrated_pose = np.array(calibrated_pose, dtype=np.float64)

    @property
    def info(self) -> CameraInfo:
        return replace(self.camera.info, T_base_camera=self.calibrated_pose.copy())

    def read(self) -> CameraFrame:
        return self.camera.read()

    def close(self) -> None:
        self.camera.close()


def make_labeler(kind: str, env) -> Labeler:
    if kind == "oracle":
        return OracleLabeler()
    if kind == "click":
        from sgdapp.app.masking import ClickTrackLabeler

        return ClickTrackLabeler(n_objects=len(env.task.labelled_bodies))
    raise ValueError(f"unknown mask source {kind!r}; use oracle or click")


def evaluate(policy: ChunkPolicy, settings: EvalSettings, checkpoint: str | None = None,
             on_step: EpisodeHook | None = None, on_episode: Callable[[EpisodeReport], None] | None = None,
             episode_started: Callable[[int, object], None] | None = None,
             episode_finished: Callable[[int, object, EpisodeReport], None] | None = None) -> EvalReport:
    """Roll `policy` out on `settings.episodes` fresh evaluation seeds of the stand-in."""
    from sgdapp.sim.env import SimConfig, SimEnv

    env = SimEnv(settings.task, SimConfig(width=settings.width, height=settings.height,
                                          region_scale=settings.region_scale,
                                          camera_offset=settings.camera_offset))
    camera = env.camera
    if not settings.calibrated:
        camera = StaleCalibration(env.camera, env.config.camera().nominal_pose)
    seeds = eval_seeds(settings.seed, settings.episodes)
    reports: list[EpisodeReport] = []
    t0 = time.perf_counter()
    try:
        for seed in seeds:
            env.reset(seed)
            labeler = make_labeler(settings.masks, env)
            if episode_started is not None:
                episode_started(seed, env)
            hook = None if on_step is None else (lambda rec, s=seed: on_step(s, rec))
            res = run_episode(env.robot, camera, policy, labeler,
                              RolloutConfig(max_steps=env.time_limit_steps), success=env.success, on_step=hook)
            ms = sorted(res.policy_ms)
            rep = EpisodeReport(seed=seed, success=res.success, steps=res.steps,
                                steps_to_success=res.steps_to_success, error=res.error,
                                policy_ms_median=ms[len(ms) // 2] if ms else None)
            reports.append(rep)
            if episode_finished is not None:
                episode_finished(seed, env, rep)
            if on_episode is not None:
                on_episode(rep)
    finally:
        env.close()
    k = sum(r.success for r in reports)
    lo, hi = wilson_interval(k, len(reports))
    done = [r.steps_to_success for r in reports if r.steps_to_success is not None]
    return EvalReport(task=settings.task, episodes=len(reports), successes=k, success_rate=k / len(reports),
                      ci95_low=lo, ci95_high=hi, region_scale=settings.region_scale,
                      camera_offset=list(settings.camera_offset), calibrated=settings.calibrated,
                      masks=settings.masks, seeds=seeds,
                      per_episode=[asdict(r) for r in reports],
                      mean_steps_to_success=sum(done) / len(done) if done else None,
                      wall_s=time.perf_counter() - t0, checkpoint=checkpoint)


def save_report(report: EvalReport, path: Path) -> None:
    import json

    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(report.to_dict(), indent=2))
