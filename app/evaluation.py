"""Closed-loop evaluation of a policy in any `Env`: rollouts, success rates, Wilson intervals.

`evaluate(env, policy, settings)` is the one harness: the stand-in (`sgdapp eval`), MetaWorld
(`sgdapp metaworld eval`) and the benchmarks all report through it, with one `EvalReport`
whose scene fields say what was varied (None where a setting does not apply).
"""

from __future__ import annotations

import json
import math
import platform
import sys
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, TypeVar

from sgdapp.app.failures import (
    EpisodeTrace,
    GoalState,
    TaskState,
    classify_failure,
    count_failures,
    episode_geometry,
    success_by_distance,
)
from sgdapp.app.rollout import ChunkPolicy, EpisodeSettings, Labeler, OracleLabeler, StepRecord, run_episode
from sgdapp.app.seeds import eval_seeds
from sgdapp.drivers.interfaces import Env

if TYPE_CHECKING:
    from sgdapp.sim.env import SimEnv

E = TypeVar("E", bound=Env)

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
    masks: str = "oracle"  # oracle | click
    loop: EpisodeSettings = field(default_factory=EpisodeSettings)
    # The scene: how the env was built (the stand-in's builder reads them; the report keeps them).
    region_scale: float = 1.0
    camera_offset: tuple[float, float, float, float, float, float] = (0.0,) * 6
    width: int = 320
    height: int = 240
    calibrated: bool = True
    """False: the policy is given the camera's nominal pose although it was moved by
    `camera_offset` (see `sim.env.SimConfig.calibrated`)."""


@dataclass
class EpisodeReport:
    seed: int
    success: bool
    steps: int
    steps_to_success: int | None
    error: str | None
    policy_ms_median: float | None
    failure: str | None = None
    """Why it failed (app.failures), where the env knows the task's state; None on success."""
    geometry: dict[str, Any] | None = None
    """Where the object started and ended and the hand ended, and with a known goal how far the
    object started, ended and came from it (`app.failures.episode_geometry`); None where the env
    does not know the object."""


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
    per_episode: list[dict[str, Any]]
    mean_steps_to_success: float | None
    wall_s: float
    max_steps: int | None = None
    gripper_threshold: float | None = None
    machine: str = field(default_factory=lambda: f"{platform.machine()} {platform.processor()}".strip())
    checkpoint: str | None = None
    failures: dict[str, int] = field(default_factory=dict)
    """Failed episodes per failure class (app.failures), where the env knows the task's state."""
    errors: int = 0
    """Episodes that ended on an error (a fault or an exception), not on the task's own outcome:
    such a run measured the software, not the policy, and the command exits non-zero on it."""
    policy_use: dict[str, int | str] = field(default_factory=dict)
    """The checkpoint's use as scored (`n_action_steps`, `action_ensemble`, `inference_steps`), after any `--set`:
    two reports of one checkpoint can differ in it."""
    by_distance: list[dict[str, Any]] = field(default_factory=list)
    """Successes per 0.1 m band of the object's start-to-goal distance, where the env knows the
    goal: whether failures gather on the long pushes of a wide start region."""
    extra: dict[str, Any] = field(default_factory=dict)

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


EpisodeHook = Callable[[int, StepRecord], None]  # (seed, record)


def make_labeler(kind: str, n_objects: int) -> Labeler:
    if kind == "oracle":
        return OracleLabeler()
    if kind == "click":
        from sgdapp.app.masking import ClickTrackLabeler

        return ClickTrackLabeler(n_objects=n_objects)
    raise ValueError(f"unknown mask source {kind!r}; use oracle or click")


def evaluate(env: E, policy: ChunkPolicy, settings: EvalSettings, checkpoint: str | None = None,
             n_objects: int = 1, on_step: EpisodeHook | None = None,
             on_episode: Callable[[EpisodeReport], None] | None = None,
             episode_started: Callable[[int, E], None] | None = None,
             episode_finished: Callable[[int, E, EpisodeReport], None] | None = None,
             after_step: EpisodeHook | None = None) -> EvalReport:
    """Roll `policy` out in `env` on `settings.episodes` fresh evaluation seeds (never demo seeds).

    `n_objects` is how many objects the click masks segment. The caller owns (and closes) `env`.
    `on_step` and `after_step` are `run_episode`'s hooks, told the seed.
    """
    seeds = eval_seeds(settings.seed, settings.episodes)
    reports: list[EpisodeReport] = []
    t0 = time.perf_counter()
    state = env if isinstance(env, TaskState) else None  # a simulator: failures can be classified
    for seed in seeds:
        first = env.reset(seed)
        if episode_started is not None:
            episode_started(seed, env)
        trace = EpisodeTrace()

        def hook(rec: StepRecord, s: int = seed, trace: EpisodeTrace = trace) -> None:
            if state is not None:
                trace.add(rec.obs.tcp[:3, 3], rec.action.gripper if rec.action is not None else 0.0, state.object_pos())
            if on_step is not None:
                on_step(s, rec)

        executed = None if after_step is None else (lambda rec, s=seed: after_step(s, rec))
        res = run_episode(env, policy, make_labeler(settings.masks, n_objects), first, settings.loop, on_step=hook,
                          after_step=executed)
        ms = sorted(res.policy_ms)
        failure = None
        geometry = None
        if state is not None:
            if not res.success:
                failure = classify_failure(trace, state.grasping, res.error)
            geometry = episode_geometry(trace, env.goal_pos() if isinstance(env, GoalState) else None)
        rep = EpisodeReport(seed=seed, success=res.success, steps=res.steps, steps_to_success=res.steps_to_success,
                            error=res.error, policy_ms_median=ms[len(ms) // 2] if ms else None, failure=failure,
                            geometry=geometry)
        reports.append(rep)
        if episode_finished is not None:
            episode_finished(seed, env, rep)
        if on_episode is not None:
            on_episode(rep)
    k = sum(r.success for r in reports)
    per_episode = [asdict(r) for r in reports]
    lo, hi = wilson_interval(k, len(reports))
    done = [r.steps_to_success for r in reports if r.steps_to_success is not None]
    return EvalReport(task=settings.task, episodes=len(reports), successes=k, success_rate=k / len(reports),
                      ci95_low=lo, ci95_high=hi, region_scale=settings.region_scale,
                      camera_offset=list(settings.camera_offset), calibrated=settings.calibrated,
                      masks=settings.masks, seeds=seeds, per_episode=per_episode,
                      mean_steps_to_success=sum(done) / len(done) if done else None,
                      wall_s=time.perf_counter() - t0,
                      max_steps=settings.loop.max_steps if settings.loop.max_steps is not None else env.max_steps,
                      gripper_threshold=settings.loop.gripper_threshold, checkpoint=checkpoint,
                      failures=count_failures([r.failure for r in reports]),
                      errors=sum(r.error is not None for r in reports),
                      by_distance=success_by_distance(per_episode),
                      policy_use=dict(getattr(policy, "use", None) or {}))


def standin_env(settings: EvalSettings) -> SimEnv:
    """The stand-in scene `settings` describe (region, camera offset, image size, calibration)."""
    from sgdapp.sim.env import SimConfig, SimEnv

    return SimEnv(settings.task, SimConfig(width=settings.width, height=settings.height,
                                           region_scale=settings.region_scale, camera_offset=settings.camera_offset,
                                           calibrated=settings.calibrated))


def errors_exit(report: EvalReport) -> int:
    """The exit status of an eval command: 0 when every episode ran to its own outcome, 1 when
    some ended on errors (the report is written either way); the reason goes to stderr."""
    if not report.errors:
        return 0
    first = next((r["error"] for r in report.per_episode if r.get("error")), "")
    print(f"error: {report.errors} of {report.episodes} episodes ended on an error, not a task outcome "
          f"(first: {first})", file=sys.stderr)
    return 1


def save_report(report: EvalReport, path: Path) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(report.to_dict(), indent=2))
