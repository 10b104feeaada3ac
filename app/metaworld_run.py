"""MetaWorld demos and closed-loop evaluation, through the same recorder and policy as the stand-in.

Demos: MetaWorld's scripted policy drives the env until `info['success']` (at most 200 steps);
every step is written through `recorder.Dataset` / `EpisodeWriter` to MCAP like any recorded
demo, and only successful episodes stay in the index (failures go to the dataset's trash), as
DP3 keeps only successful expert runs. Demo seeds count up from 0 and are all below
`app.seeds.EVAL_SEED_BASE`; evaluation uses `app.seeds.eval_seeds`, so the two never meet.

Evaluation: the one closed loop (`app.evaluation.evaluate`) in a `MetaWorldEnv`, with the oracle
labels of the render. The gripper command passes through unthresholded because MetaWorld's
experts use graded grab efforts (push closes to 0.6).
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from sgdapp.app.evaluation import EpisodeReport, EvalReport, EvalSettings
from sgdapp.app.evaluation import evaluate as run_evaluation
from sgdapp.app.rollout import ChunkPolicy, EpisodeSettings, load_policy
from sgdapp.app.seeds import check_disjoint, eval_seeds, is_demo_seed
from sgdapp.drivers.interfaces import SgdappError
from sgdapp.sim.metaworld.env import EPISODE_STEPS, MetaWorldConfig, MetaWorldEnv
from sgdapp.sim.metaworld.expert import EXPERT, ExpertPolicy


class DemoError(SgdappError, RuntimeError):
    """The expert demos cannot be recorded as asked (settings, seeds, too many failures)."""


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
                 config: MetaWorldConfig | None = None, hold: int = 0) -> DemoReport:
    """Record until the dataset holds `n` successful expert demos (resumes a partial dataset).

    `hold` keeps recording that many steps after the first success, the expert still acting (as
    GDP3's recorder does): a demo cut at the first success ends wherever the object first came
    within the task's tolerance, so the policy never sees the expert close in on the goal itself."""
    from sgdapp.recorder.dataset import Dataset
    from sgdapp.recorder.writer import EpisodeInfo, WriterConfig

    cfg = config or MetaWorldConfig()
    if cfg.region_scale != 1.0 or any(cfg.camera_offset):
        raise DemoError("demos come from the demonstrated region and the nominal camera (k = 1, no offset)")
    if hold < 0:
        raise DemoError(f"hold must be >= 0 steps, got {hold}")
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
                    raise DemoError(f"seed {seed} is in the evaluation range")
                obs = env.reset(seed)
                info = EpisodeInfo(task=f"metaworld/{task}", robot="sawyer (metaworld v3)", camera=env.camera_info(),
                                   teleop="expert", seed=seed,
                                   extra={"metaworld_env": env.spec.env_name, "action_scale": env.action_scale,
                                          "objects": list(env.spec.objects), "max_steps": cfg.max_steps,
                                          "view": view_name(cfg), "hold_steps": hold})
                writer = ds.begin_episode(info, writer_cfg)
                succeeded_at = None
                while not env.done:
                    action = env.expert_action()
                    writer.write(obs, action)
                    obs = env.step(action)
                    if succeeded_at is None and env.success():
                        succeeded_at = env.steps
                    if succeeded_at is not None and env.steps >= succeeded_at + hold:
                        break
                attempts += 1
                used.add(seed)
                if succeeded_at is not None:
                    have.append(ds.finish_episode(writer, success=True))
                    lengths.append(succeeded_at)
                else:
                    ds.discard(writer)
                    failed.append(seed)
    finally:
        env.close()
    if len(have) < n:
        raise DemoError(f"{task}: only {len(have)} of {n} expert demos succeeded in {attempts} attempts")
    seeds = sorted(e.seed for e in have if e.seed is not None)
    return DemoReport(task, str(Path(out)), len(have), attempts, seeds, failed,
                      float(np.mean(lengths)) if lengths else float("nan"), time.perf_counter() - t0)


def view_name(cfg: MetaWorldConfig) -> str:
    """The `--view` a config came from (`sim.metaworld.env.view_config`)."""
    return "corner2" if cfg.camera_position is None else "near"


def evaluate(checkpoint: str | Path | None, task: str, episodes: int = 20, seed: int = 0,
             config: MetaWorldConfig | None = None, demo_seeds: list[int] | None = None,
             log: Callable[[str], None] = print, overrides: Sequence[str] = ()) -> EvalReport:
    """Success rate of a checkpoint (None: the scripted expert) over `episodes` evaluation seeds,
    through the one closed loop (`app.evaluation.evaluate`), with a Wilson 95% interval.
    `overrides` change how the checkpoint is used (`sgdapp eval --set`)."""
    cfg = config or MetaWorldConfig()
    settings = EvalSettings(task=task, episodes=episodes, seed=seed, region_scale=cfg.region_scale,
                            camera_offset=cfg.camera_offset, width=cfg.width, height=cfg.height,
                            loop=EpisodeSettings(gripper_threshold=None))  # graded grab efforts
    if demo_seeds:
        check_disjoint(demo_seeds, eval_seeds(seed, episodes))
    policy: ChunkPolicy | None = None
    if checkpoint is not None:  # loaded before the env exists, so a bad checkpoint leaves nothing open
        policy = load_policy(str(checkpoint), seed=seed, threads=1, overrides=overrides)
    env = MetaWorldEnv(task, cfg)

    def progress(rep: EpisodeReport) -> None:
        log(f"episode seed {rep.seed}: {'success' if rep.success else 'failure'} after {rep.steps} steps"
            f"{' (' + rep.error + ')' if rep.error else ''}")

    try:
        report = run_evaluation(env, policy or ExpertPolicy(env), settings,
                                checkpoint=EXPERT if checkpoint is None else str(checkpoint), on_episode=progress)
    finally:
        env.close()
    report.extra["view"] = view_name(cfg)
    return report


__all__ = ["EPISODE_STEPS", "EXPERT", "DemoReport", "ExpertPolicy", "evaluate", "record_demos"]
