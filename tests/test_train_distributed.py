"""Data-parallel training under torch.distributed: two CPU processes over gloo on loopback.

One spawned job checks what a torchrun user relies on: the ranks end with the same weights and
EMA, one step's averaged gradient is the gradient of the mean loss over both ranks' batches
computed by one process, only rank 0 writes checkpoints, and a run resumed on both ranks
continues exactly where the uninterrupted one goes.
"""

from __future__ import annotations

import json
import os
import socket
from pathlib import Path

import pytest
import torch
import torch.multiprocessing as mp
from safetensors.torch import load_file, save_file
from sgdapp.policy.data import build_frames, make_samples
from sgdapp.policy.distributed import World, start, stop, world_from_env
from sgdapp.policy.errors import CheckpointError
from sgdapp.policy.synthetic import reach_episode
from sgdapp.policy.train import TrainConfig, Trainer
from test_train import small_cfg

SEED, BATCH, STEPS = 3, 4, 3


def make(out: Path, world: World | None) -> Trainer:
    cfg = small_cfg(n_points=32)
    frames = build_frames([reach_episode(i, steps=10) for i in range(2)], cfg, seed=0)
    train = TrainConfig(steps=STEPS, batch_size=BATCH, warmup_steps=2, checkpoint_every=0, seed=SEED, device="cpu")
    return Trainer(cfg, train, frames, make_samples(frames, cfg), out, world=world)


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def state(tr: Trainer) -> dict[str, torch.Tensor]:
    model = {f"model.{k}": v.detach().clone().contiguous() for k, v in tr.model.state_dict().items()}
    return model | {f"ema.{k}": v.clone().contiguous() for k, v in tr.ema.state_dict().items()}


def rank_main(rank: int, tmp: str, port: int) -> None:
    """One rank, as torchrun would start it (its variables, then the trainer)."""
    os.environ.update(MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port), RANK=str(rank), WORLD_SIZE="2",
                      LOCAL_RANK=str(rank), LOCAL_WORLD_SIZE="2")
    torch.set_num_threads(1)
    world = world_from_env()
    assert world is not None and world.rank == rank
    start(world, torch.device("cpu"))
    try:
        d = Path(tmp)
        straight = make(d / f"r{rank}" / "A", world)
        straight.train_step()
        grads = {n: p.grad.contiguous() for n, p in straight.model.named_parameters() if p.grad is not None}
        save_file(grads, str(d / f"grad{rank}.safetensors"))
        straight.run(stop_at=2)  # writes the step-2 checkpoint (rank 0)
        straight.out_dir = d / f"r{rank}" / "A3"
        straight.run()
        save_file(state(straight), str(d / f"straight{rank}.safetensors"))
        resumed = make(d / f"r{rank}" / "B", world)
        resumed.resume(d / "r0" / "A")  # every rank reads rank 0's checkpoint
        assert resumed.step == 2
        resumed.run()
        save_file(state(resumed), str(d / f"resumed{rank}.safetensors"))
    finally:
        stop()


@pytest.fixture(scope="module")
def job(tmp_path_factory) -> Path:
    tmp = tmp_path_factory.mktemp("ddp")
    mp.spawn(rank_main, args=(str(tmp), free_port()), nprocs=2, join=True)
    return tmp


def test_ranks_hold_identical_weights_and_ema(job):
    a, b = load_file(str(job / "straight0.safetensors")), load_file(str(job / "straight1.safetensors"))
    assert a.keys() == b.keys() and any(k.startswith("ema.") for k in a)
    for k in a:
        torch.testing.assert_close(a[k], b[k], rtol=0, atol=0)


def test_averaged_gradient_is_the_gradient_of_the_concatenated_batch(job, tmp_path):
    """One process, both ranks' batches: the same indices (rank r's slice of the shared epoch
    order), the same augmentation and noise (rank r's generator, seeded SEED + r); the mean
    loss over the 2 x BATCH samples is the mean of the two equal-sized halves' losses."""
    torch.set_num_threads(1)
    ref = make(tmp_path, None)
    order = torch.randperm(ref.n_samples, generator=torch.Generator().manual_seed(SEED))
    ref.model.train()
    losses = []
    for rank in (0, 1):
        ref.gen = torch.Generator().manual_seed(SEED + rank)
        pts, lab, h, act = ref.batch_tensors(order[rank * BATCH : (rank + 1) * BATCH])
        losses.append(ref.model.loss(pts, lab, h, act, ref.gen))
    ref.opt.zero_grad(set_to_none=True)
    (sum(losses) / 2).backward()
    for rank in (0, 1):
        grads = load_file(str(job / f"grad{rank}.safetensors"))
        assert len(grads) == len(list(ref.model.parameters()))
        for name, p in ref.model.named_parameters():
            torch.testing.assert_close(grads[name], p.grad, rtol=1e-5, atol=1e-7)


def test_only_rank_0_writes_checkpoints(job):
    assert not (job / "r1").exists()
    trainer = json.loads((job / "r0" / "A" / "trainer.json").read_text())
    assert trainer["world_size"] == 2 and trainer["step"] == 2
    assert json.loads((job / "r0" / "A3" / "trainer.json").read_text())["step"] == STEPS
    tensors = load_file(str(job / "r0" / "A" / "optimizer.safetensors"))
    assert {"rng.torch.rank0", "rng.torch.rank1", "rng.order"} <= tensors.keys()
    assert not torch.equal(tensors["rng.torch.rank0"], tensors["rng.torch.rank1"])


def test_a_resumed_run_continues_on_every_rank(job):
    for rank in (0, 1):
        a, b = load_file(str(job / f"straight{rank}.safetensors")), load_file(str(job / f"resumed{rank}.safetensors"))
        for k in a:
            torch.testing.assert_close(a[k], b[k], rtol=0, atol=0)


def test_resume_with_another_number_of_processes_is_refused(job, tmp_path):
    torch.set_num_threads(1)
    with pytest.raises(CheckpointError, match="2 process"):
        make(tmp_path, None).resume(job / "r0" / "A")


def test_world_from_env():
    assert world_from_env({}) is None
    assert world_from_env({"WORLD_SIZE": "1", "RANK": "0"}) is None  # torchrun with one process: unchanged
    w = world_from_env({"WORLD_SIZE": "4", "RANK": "3", "LOCAL_RANK": "1", "LOCAL_WORLD_SIZE": "2"})
    assert w == World(3, 4, 1, 2) and not w.is_main


def test_each_local_process_gets_its_share_of_the_cores(monkeypatch, capsys):
    from sgdapp.app.commands import train

    monkeypatch.setattr(train.os, "cpu_count", lambda: 16)
    monkeypatch.setattr(train, "busy_cores", lambda: 0.2)
    assert train.choose_threads(None) is None and train.choose_threads(None, 4) == 4
    monkeypatch.setattr(train, "busy_cores", lambda: 4.2)  # 11.8 cores free
    assert train.choose_threads(None, 4) == 3 and train.choose_threads(None, 16) == 1
    assert train.choose_threads(2, 4) == 2


def test_torchrun_runs_sgdapp_train_with_rank_0_alone_printing(tmp_path):
    """The documented command, on two CPU processes: one set of progress lines, one checkpoint."""
    import subprocess
    import sys

    from sgdapp.app.cli import main

    data, ckpt = tmp_path / "push", tmp_path / "ckpt"
    assert main(["record", "--robot", "sim", "--teleop", "expert", "--task", "push", "--episodes", "1",
                 "--out", str(data), "--seed", "0", "--until-success", "--headless", "--width", "96",
                 "--height", "72"]) == 0
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc-per-node", "2",
           "-m", "sgdapp.app.cli", "train", str(data), "--out", str(ckpt), "--steps", "2", "--batch", "4",
           "--points", "32", "--device", "cpu", "--headless"]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=240)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    out = proc.stdout
    assert out.count("dataset: 1 episodes") == 1 and out.count("2/2 loss") == 1, out
    assert "cpu x 2 processes (batch 4 each)" in out and "steps of batch 8" in out
    assert json.loads((ckpt / "trainer.json").read_text())["world_size"] == 2


def test_a_global_batch_larger_than_the_samples_is_refused(tmp_path):
    from sgdapp.policy.errors import PolicyError

    cfg = small_cfg(n_points=32)
    frames = build_frames([reach_episode(0, steps=10)], cfg, seed=0)
    samples = make_samples(frames, cfg)
    train = TrainConfig(steps=1, batch_size=len(samples.obs_index), device="cpu")
    with pytest.raises(PolicyError, match="2 processes x batch"):
        Trainer(cfg, train, frames, samples, tmp_path, world=World(0, 2))
