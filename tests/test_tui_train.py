"""Train screen through the pilot: progress shows, cancel stops and keeps a loadable checkpoint."""

from __future__ import annotations

import threading
import time
from pathlib import Path

import numpy as np
from sgdapp.app.tui.app import SgdApp
from sgdapp.app.tui.train_screen import TrainerJob, TrainProgress, TrainScreen
from test_tui_support import fast_keys, wait_for  # noqa: F401

SIZE = (90, 30)


class FakeJob:
    """Counts steps until told to stop; writes a marker file as its 'checkpoint'."""

    description = "fake"

    def __init__(self, tmp: Path, total: int = 10_000, delay: float = 0.002) -> None:
        self.total_steps, self.tmp, self.delay = total, tmp, delay
        self.steps = 0

    def run(self, on_progress, should_stop) -> Path:
        t0 = time.perf_counter()
        for s in range(1, self.total_steps + 1):
            time.sleep(self.delay)
            self.steps = s
            rate = s / (time.perf_counter() - t0)
            on_progress(TrainProgress(s, self.total_steps, 1.0 / s, rate, (self.total_steps - s) / rate))
            if should_stop():
                break
        (self.tmp / "ckpt").mkdir(exist_ok=True)
        (self.tmp / "ckpt" / "step.txt").write_text(str(self.steps))
        return self.tmp / "ckpt"


async def test_progress_then_cancel_keeps_checkpoint(tmp_path):
    job = FakeJob(tmp_path)
    app = SgdApp(lambda: TrainScreen(job))
    async with app.run_test(size=SIZE) as pilot:
        screen = app.screen
        await wait_for(pilot, lambda: screen.last is not None and screen.last.step > 20)
        stats = str(screen.query_one("#stats").render())
        assert "steps/s" in stats and "ETA" in stats
        assert len(screen.losses) > 5 and screen.losses[-1] < screen.losses[0]
        await pilot.press("c")
        await wait_for(pilot, lambda: screen.state == "cancelled")
        assert job.steps < job.total_steps
        assert (tmp_path / "ckpt" / "step.txt").read_text() == str(job.steps)
        assert "checkpoint kept" in str(screen.query_one("#stats").render())
        await pilot.press("escape")
    assert app.return_code == 0 and app.result == tmp_path / "ckpt"


async def test_failed_job_says_why(tmp_path):
    class Broken(FakeJob):
        def run(self, on_progress, should_stop):
            on_progress(TrainProgress(1, 10, float("nan"), 1.0, 9.0))
            raise RuntimeError("training diverged: loss is nan at step 1")

    app = SgdApp(lambda: TrainScreen(Broken(tmp_path)))
    async with app.run_test(size=SIZE) as pilot:
        screen = app.screen
        await wait_for(pilot, lambda: screen.state == "failed")
        assert "diverged" in str(screen.query_one("#stats").render())


def test_trainer_job_cancel_saves_current_step(tmp_path):
    """With the real Trainer: a cancel from the callback still writes a checkpoint at that step."""
    from sgdapp.policy.checkpoint import load_trainer
    from sgdapp.policy.data import build_frames, make_samples
    from sgdapp.policy.presets import make_config
    from sgdapp.policy.train import TrainConfig, Trainer

    rng = np.random.default_rng(0)
    T, H, W = 12, 24, 32
    K = np.array([[30.0, 0, 16], [0, 30.0, 12], [0, 0, 1]])
    Tbc = np.eye(4)
    Tbc[:3, 3] = [0.4, 0, 0.6]
    Tbc[:3, :3] = np.diag([1.0, -1.0, -1.0])
    depth = np.full((T, H, W), 0.6, np.float32) + rng.uniform(0, 0.01, (T, H, W)).astype(np.float32)
    labels = np.zeros((T, H, W), np.int32)
    labels[:, 8:14, 10:18] = 1
    h = np.tile(np.array([0.4, 0, 0.3, 0.4, 0.04, 0.3, 0.4, -0.04, 0.3]), (T, 1))
    action = np.concatenate([rng.normal(0, 0.01, (T, 3)), np.zeros((T, 1))], axis=1)
    ep = {"depth": depth, "labels": labels, "K": K, "T_base_camera": np.tile(Tbc, (T, 1, 1)), "h": h,
          "action": action, "delta_yaw": np.zeros(T)}
    cfg = make_config("sgd", "small")
    frames = build_frames([ep], cfg)
    trainer = Trainer(cfg, TrainConfig(steps=50, batch_size=4, checkpoint_every=0, device="cpu"), frames,
                      make_samples(frames, cfg), tmp_path / "ck")
    job = TrainerJob(trainer)
    stop = threading.Event()
    seen = []

    def progress(p):
        seen.append(p.step)
        if p.step == 3:
            stop.set()

    out = job.run(progress, stop.is_set)
    assert job.cancelled and seen == [1, 2, 3]
    trainer_state, _ = load_trainer(out)
    assert trainer_state["step"] == 3
