"""MetaWorld demos and closed-loop evaluation, through the same recorder and policy as the stand-in.

Demos: MetaWorld's scripted policy drives the env until `info['success']` (at most 200 steps);
every step is written through `recorder.Dataset` / `EpisodeWriter` to MCAP like any recorded
demo, and only successful episodes stay in the index (failures go to the dataset's trash), as
DP3 keeps only successful expert runs. Demo seeds count up from 0 and are all below
`app.seeds.EVAL_SEED_BASE`; evaluation uses `app.seeds.eval_seeds`, so the two never meet.

Evaluation: `Policy.from_checkpoint` (one torch thread: batch-1 inference), the oracle labels
of the render, and the rollout's chunk rule: ask the policy when the previous chunk is used
up and execute all of its `n_action_steps` actions. The gripper command passes through
unthresholded because MetaWorld's experts use graded grab efforts (push closes to 0.6).
"""

from __future__ import annotations

import time
from collections import deque
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from sgdapp.app.evaluation import wilson_interval
from sgdapp.app.rollout import observation_arrays
from sgdapp.app.seeds import check_disjoint, eval_seeds, is_demo_seed
from sgdapp.drivers.interfaces import Action
from sgdapp.sim.metaworld import EPISODE_STEPS, MetaWorldConfig, MetaWorldEnv


@dataclass
class DemoReport:
    task: str
    dataset: str
    successful: int
    attempts: int
    seeds: list[int]
    failed_seeds: list[int]
    mean_steps: float
    wall_s: float


def record_demos(task: str, out: str | Path, n: int = 10, first_seed: int = 0, max_attempts: int | None = None,
                 config: MetaWorldConfig | None = None) -> DemoReport:
    """Record until the dataset holds `n` successful expert demos (resumes a partial dataset)."""
    from sgdapp.recorder.dataset import Dataset
    from sgdapp.recorder.writer import EpisodeInfo, WriterConfig

    cfg = config or MetaWorldConfig()
    if cfg.region_scale != 1.0 or any(cfg.camera_offset):
        raise ValueError("demos come from the demonstrated region and the nominal camera (k = 1, no offset)")
    ds = Dataset.create(out, name=f"metaworld-{task}")
    used = {e.seed for e in ds.entries if e.seed is not None}
    have = [e for e in ds.episodes()]
    env = MetaWorldEnv(task, cfg)
    writer_cfg = WriterConfig(block_when_full=True, fsync=False)  # offline: never drop a step
    failed: list[int] = []
    lengths: list[int] = []
    attempts, seed, t0 = 0, first_seed, time.perf_counter()
    limit = max_attempts if max_attempts is not None else 5 * n
    try:
        with ds.lock():
            while len(have) < n and attempts < limit:
                while seed in used:
                    seed += 1
                if not is_demo_seed(seed):
                    raise ValueError(f"seed {seed} is in the evaluation range")
                obs = env.reset(seed)
                info = EpisodeInfo(task=f"metaworld/{task}", robot="sawyer (metaworld v3)", camera=env.camera_info(),
                                   teleop="expert", seed=seed,
                                   extra={"metaworld_env": env.spec.env_name, "action_scale": env.action_scale,
                                          "objects": list(env.spec.objects), "max_steps": cfg.max_steps})
                writer = ds.begin_episode(info, writer_cfg)
                while not env.done:
                    action = env.expert_action()
                    writer.write(obs, action)
                    obs, _ = env.step(action)
                    if env.success:
                        break
                attempts += 1
                used.add(seed)
                if env.success:
                    have.append(ds.finish_episode(writer, success=True))
                    lengths.append(env.steps)
                else:
                    ds.discard(writer)
                    failed.append(seed)
    finally:
        env.close()
    if len(have) < n:
        raise RuntimeError(f"{task}: only {len(have)} of {n} expert demos succeeded in {attempts} attempts")
    return DemoReport(task, str(Path(out)), len(have), attempts, sorted(e.seed for e in have), failed,
                      float(np.mean(lengths)) if lengths else float("nan"), time.perf_counter() - t0)


@dataclass
class MWEpisode:
    seed: int
    success: bool
    steps: int
    error: str | None = None
    policy_ms_median: float | None = None


@dataclass
class MWEvalReport:
    task: str
    checkpoint: str
    episodes: int
    successes: int
    success_rate: float
    ci95_low: float
    ci95_high: float
    region_scale: float
    camera_offset: list[float]
    max_steps: int
    seeds: list[int]
    per_episode: list[dict[str, Any]]
    wall_s: float
    extra: dict[str, Any] = field(default_factory=dict)


def rollout(env: MetaWorldEnv, policy, seed: int, on_step: Callable[[MetaWorldEnv], None] | None = None) -> MWEpisode:
    """One closed-loop episode; any policy fault ends it as a failure with the reason kept.

    `on_step(env)` is called after every step (MetaWorld's info is `env.last_info`): how
    `scripts/metaworld_failures.py` sees where a failed episode went wrong."""
    from sgdapp.policy.errors import PolicyError

    obs = env.reset(seed)
    policy.reset()
    history: deque = deque(maxlen=max(1, int(policy.cfg.n_obs_steps)))
    pending: deque = deque()
    times: list[float] = []
    error = None
    try:
        while not env.done:
            history.append(observation_arrays(obs))
            if not pending:
                t0 = time.perf_counter()
                pending.extend(np.asarray(policy.act(list(history)), np.float64))
                times.append(1e3 * (time.perf_counter() - t0))
            row = pending.popleft()
            obs, _ = env.step(Action(row[:3].copy(), float(row[3])))
            if on_step is not None:
                on_step(env)
            if env.success:
                break
    except PolicyError as exc:
        error = f"{type(exc).__name__}: {exc}"
    times.sort()
    return MWEpisode(seed, env.success, env.steps, error, times[len(times) // 2] if times else None)


class ExpertPolicy:
    """MetaWorld's scripted policy (the demonstrator) behind the policy interface `rollout` uses,
    one action per chunk: its success on the evaluation scenes is the ceiling of its demos."""

    class cfg:  # noqa: N801 - read like Policy.cfg
        n_obs_steps = 1

    def __init__(self, env: MetaWorldEnv) -> None:
        self.env = env

    def reset(self) -> None:
        pass

    def act(self, history) -> np.ndarray:
        return self.env.expert_action().as_array()[None]


EXPERT = "expert (metaworld.policies)"
"""`MWEvalReport.checkpoint` of the scripted expert's evaluation."""


def evaluate(checkpoint: str | Path | None, task: str, episodes: int = 20, seed: int = 0,
             config: MetaWorldConfig | None = None, demo_seeds: list[int] | None = None,
             log=print) -> MWEvalReport:
    """Success rate of a checkpoint (None: the scripted expert) over `episodes` evaluation seeds,
    with a Wilson 95% interval."""
    cfg = config or MetaWorldConfig()
    seeds = eval_seeds(seed, episodes)
    if demo_seeds:
        check_disjoint(demo_seeds, seeds)
    if checkpoint is not None:  # loaded before the env exists, so a bad checkpoint leaves nothing open
        from sgdapp.policy.inference import Policy

        policy = Policy.from_checkpoint(checkpoint, threads=1, seed=seed)
    env = MetaWorldEnv(task, cfg)
    if checkpoint is None:
        policy = ExpertPolicy(env)
    reports: list[MWEpisode] = []
    t0 = time.perf_counter()
    try:
        for s in seeds:
            rep = rollout(env, policy, s)
            reports.append(rep)
            log(f"episode seed {s}: {'success' if rep.success else 'failure'} after {rep.steps} steps"
                f"{' (' + rep.error + ')' if rep.error else ''}")
    finally:
        env.close()
    k = sum(r.success for r in reports)
    lo, hi = wilson_interval(k, len(reports))
    source = EXPERT if checkpoint is None else str(checkpoint)
    return MWEvalReport(task=task, checkpoint=source, episodes=len(reports), successes=k,
                        success_rate=k / len(reports), ci95_low=lo, ci95_high=hi, region_scale=cfg.region_scale,
                        camera_offset=list(cfg.camera_offset), max_steps=cfg.max_steps, seeds=seeds,
                        per_episode=[asdict(r) for r in reports], wall_s=time.perf_counter() - t0)


__all__ = ["EPISODE_STEPS", "EXPERT", "DemoReport", "ExpertPolicy", "MWEvalReport", "evaluate", "record_demos",
           "rollout"]
