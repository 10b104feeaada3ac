"""Record demonstrations into a dataset: the loop shared by the headless and interactive recorders.

A step source (the MuJoCo stand-in, later the real arm and camera) produces observations, an
operator (scripted expert, keyboard, SpaceMouse) turns each into an action, and every
(observation, action) pair goes to the episode writer, whose thread keeps the loop's timing.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Protocol, runtime_checkable

from sgdapp.drivers.interfaces import Action, CameraInfo, Observation
from sgdapp.recorder.dataset import Dataset, EpisodeEntry
from sgdapp.recorder.writer import EpisodeInfo, WriterConfig


class StepSource(Protocol):
    """Anything that can be reset and stepped at the control rate (SimEnv fits)."""

    @property
    def camera_info(self) -> CameraInfo: ...

    @property
    def done(self) -> bool: ...

    def reset(self, seed: int) -> Observation: ...

    def step(self, action: Action) -> Observation: ...

    def success(self) -> bool: ...


@runtime_checkable
class RelabellingSource(Protocol):
    """A source whose executed motion differs from the operator's action (jogs add to the stream's
    target): it says what to record so that the label means what a policy's action means."""

    def recorded_action(self, obs: Observation, action: Action) -> Action: ...


class Operator(Protocol):
    def act(self, obs: Observation) -> Action: ...


@dataclass(frozen=True)
class RecordConfig:
    task: str
    episodes: int
    out: Path
    seed: int = 0
    robot: str = "sim"
    teleop: str = "expert"
    note: str = ""
    extra_steps: int = 3  # steps kept after success, so the demo shows the object settled
    until_success: bool = False  # count only successful episodes towards `episodes`
    max_attempts: int | None = None
    writer: WriterConfig = field(default_factory=WriterConfig)


FrameHook = Callable[[int, int, Observation], None]  # (episode id, frame, obs)


def record_episode(ds: Dataset, source: StepSource, operator: Operator, info: EpisodeInfo, seed: int,
                   writer_config: WriterConfig | None = None, extra_steps: int = 3,
                   on_frame: FrameHook | None = None, qd: Callable[[], object] | None = None) -> EpisodeEntry:
    """Run one episode to success (+extra_steps) or the time limit, writing every step.

    The dataset lock must be held. If the loop fails, the partial episode is closed, kept and
    indexed as unsuccessful (a demo is expensive; the user can discard it), then the error is raised.
    """
    obs = source.reset(seed)
    writer = ds.begin_episode(info, writer_config)
    ep_id = int(writer.path.stem.split("_")[-1])
    done_at = None
    frame = 0
    relabel = source.recorded_action if isinstance(source, RelabellingSource) else None
    try:
        if hasattr(operator, "reset"):
            operator.reset()
        while not source.done:
            action = operator.act(obs)
            writer.write(obs, action if relabel is None else relabel(obs, action), qd=None if qd is None else qd())
            if on_frame is not None:
                on_frame(ep_id, frame, obs)
            frame += 1
            obs = source.step(action)
            if done_at is None and source.success():
                done_at = frame
                writer.event("success", t=obs.t)
            if done_at is not None and frame >= done_at + extra_steps:
                break
    except BaseException as exc:
        writer.event("note", interrupted_by=type(exc).__name__)
        try:
            ds.finish_episode(writer, success=False, note=f"interrupted: {type(exc).__name__}: {exc}")
        except Exception:
            writer.abort()
        raise
    return ds.finish_episode(writer, success=bool(source.success()), note=info.operator_note)


def record_sim(cfg: RecordConfig, width: int = 320, height: int = 240, region_scale: float = 1.0,
               log: Callable[[str], None] = print, on_frame: FrameHook | None = None) -> list[EpisodeEntry]:
    """Record `cfg.episodes` demos of the stand-in with its scripted expert as the operator."""
    from sgdapp.sim.env import SimConfig, SimEnv
    from sgdapp.sim.experts import make_expert

    env = SimEnv(cfg.task, SimConfig(width=width, height=height, region_scale=region_scale))
    expert = make_expert(env)
    ds = Dataset.create(cfg.out)
    recorded: list[EpisodeEntry] = []
    attempts = cfg.max_attempts or (3 * cfg.episodes if cfg.until_success else cfg.episodes)
    with ds.lock():
        for k in range(attempts):
            good = sum(e.success is True for e in recorded) if cfg.until_success else len(recorded)
            if good >= cfg.episodes:
                break
            seed = cfg.seed + k
            info = EpisodeInfo(task=cfg.task, robot=cfg.robot, camera=env.camera_info, teleop=cfg.teleop,
                               seed=seed, operator_note=cfg.note,
                               extra={"region_scale": region_scale, "control_hz": env.config.control_hz})
            entry = record_episode(ds, env, expert, info, seed, cfg.writer, cfg.extra_steps, on_frame,
                                   qd=lambda: env.robot_state().qd)
            recorded.append(entry)
            log(f"episode {entry.id:6d}  seed {seed:5d}  {entry.frames:4d} frames  {entry.duration:6.1f} s  "
                f"{'success' if entry.success else 'FAILED '}  dropped {entry.dropped}  -> {entry.file}")
    return recorded
