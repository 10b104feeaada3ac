"""Log policy rollouts (evaluation or deployment) as MCAP episodes of a dataset folder.

Besides what every episode holds, a rollout keeps what the policy saw and chose (see
`PolicyViewLog`): that is how a user finds out why the arm missed a grasp.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

from sgdapp.app.rollout import StepRecord
from sgdapp.recorder.dataset import Dataset, EpisodeEntry
from sgdapp.recorder.writer import EpisodeInfo, EpisodeWriter, PolicyRecord


@dataclass(frozen=True)
class PolicyViewLog:
    """Which of the policy's channels a rollout log gets, all on by default. Measured on a 20 s
    stand-in rollout (docs/evaluation.md): the clouds add about 30% to the file, the chunks and
    targets about 2%, each well under a millisecond per step; so the cloud has its own switch."""

    cloud: bool = True  # /policy/cloud: the SGP cloud of each policy call
    chunk: bool = True  # /policy/chunk: the predicted horizon as TCP poses
    targets: bool = True  # /policy/target: the TCP target executed at each step

    @classmethod
    def off(cls) -> PolicyViewLog:
        return cls(cloud=False, chunk=False, targets=False)

    @classmethod
    def from_flags(cls, on: bool, cloud: bool = True) -> PolicyViewLog:
        """The command line's --[no-]log-policy-view and --[no-]log-policy-cloud."""
        return cls(cloud=cloud) if on else cls.off()


def log_step(writer: EpisodeWriter, rec: StepRecord, view_log: PolicyViewLog) -> None:
    """Write a step (before the env moves), and the policy's view when it was asked this step."""
    writer.write(rec.obs, rec.action, qd=rec.obs.extras.get("qd"))
    view = rec.view
    if view is None or not (view_log.cloud or view_log.chunk):
        return
    writer.write_policy(PolicyRecord(
        T_base_reference=view.T_base_reference,
        points=view.points if view_log.cloud else None,
        categories=view.categories if view_log.cloud else None,
        chunk=view.chunk_poses(rec.obs.tcp) if view_log.chunk else None))


def log_target(writer: EpisodeWriter, rec: StepRecord, view_log: PolicyViewLog) -> None:
    """Write the TCP target the env executed for the step (after it moved)."""
    if view_log.targets and rec.target is not None:
        writer.write_target(rec.target)


class EpisodeLogger:
    """One episode per rollout; the dataset lock is held while a rollout is being written."""

    def __init__(self, folder: Path, task: str, checkpoint: str, robot: str = "sim",
                 policy_view: PolicyViewLog | None = None) -> None:
        self.dataset = Dataset.create(folder)
        self.task, self.checkpoint, self.robot = task, checkpoint, robot
        self.policy_view = policy_view if policy_view is not None else PolicyViewLog()
        self._writer: EpisodeWriter | None = None
        self._lock: Any = None  # the dataset lock's context while an episode is written
        self.entries: list[EpisodeEntry] = []

    def started(self, seed: int, env: Any) -> None:
        self._lock = self.dataset.lock()
        self._lock.__enter__()
        info = EpisodeInfo(task=self.task, robot=self.robot, camera=env.camera_info, teleop="policy", seed=seed,
                           operator_note=f"rollout of {self.checkpoint}",
                           extra={"checkpoint": self.checkpoint, "region_scale": env.config.region_scale,
                                  "camera_offset": list(env.config.camera_offset)})
        self._writer = self.dataset.begin_episode(info)

    def step(self, _seed: int, record: StepRecord) -> None:
        if self._writer is not None:
            log_step(self._writer, record, self.policy_view)

    def executed(self, _seed: int, record: StepRecord) -> None:
        if self._writer is not None:
            log_target(self._writer, record, self.policy_view)

    def finished(self, _seed: int, _env, report) -> None:
        try:
            if self._writer is not None:
                note = report.error or ""
                self.entries.append(self.dataset.finish_episode(self._writer, success=report.success, note=note))
        finally:
            self._writer = None
            if self._lock is not None:
                self._lock.__exit__(None, None, None)
                self._lock = None

    def hooks(self) -> dict:
        return {"episode_started": self.started, "on_step": self.step, "after_step": self.executed,
                "episode_finished": self.finished}
