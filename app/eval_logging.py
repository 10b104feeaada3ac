"""Log policy rollouts (evaluation or deployment) as MCAP episodes of a dataset folder."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from sgdapp.app.rollout import StepRecord
from sgdapp.recorder.dataset import Dataset, EpisodeEntry
from sgdapp.recorder.writer import EpisodeInfo, EpisodeWriter


class EpisodeLogger:
    """One episode per rollout; the dataset lock is held while a rollout is being written."""

    def __init__(self, folder: Path, task: str, checkpoint: str, robot: str = "sim") -> None:
        self.dataset = Dataset.create(folder)
        self.task, self.checkpoint, self.robot = task, checkpoint, robot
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
            self._writer.write(record.obs, record.action, qd=record.obs.extras.get("qd"))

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
        return {"episode_started": self.started, "on_step": self.step, "episode_finished": self.finished}
