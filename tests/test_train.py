"""Training: the loss really falls, runs are deterministic for a seed, resume continues exactly."""

import numpy as np
import pytest
import torch
from sgdapp.policy.config import ModelConfig
from sgdapp.policy.data import build_frames, cache_key, load_frames, make_samples, save_frames
from sgdapp.policy.errors import CheckpointError, PolicyError, PolicyInputError
from sgdapp.policy.presets import make_config
from sgdapp.policy.synthetic import reach_episode
from sgdapp.policy.train import TrainConfig, Trainer, lr_factor, resolve_device

pytestmark = pytest.mark.usefixtures("one_torch_thread")


def small_cfg(preset="sgd", n_points=64):
    cfg = make_config(preset)
    cfg.sgp.n_points = n_points
    cfg.model = ModelConfig(encoder_dims=(32, 64, 128), down_dims=(64, 128), step_embed_dim=64)
    return cfg.validate()


def test_overfits_one_short_demo(tmp_path):
    """One 20-step demo, 250 steps: the denoising loss falls at least tenfold."""
    cfg = small_cfg("no-aug", n_points=128)
    frames = build_frames([reach_episode(0, steps=20)], cfg)
    train = TrainConfig(steps=250, batch_size=20, lr=1e-3, warmup_steps=20, checkpoint_every=0, device="cpu")
    losses = Trainer(cfg, train, frames, make_samples(frames, cfg), tmp_path).run()
    first, last = np.mean(losses[:10]), np.mean(losses[-20:])
    assert first / last >= 10, (first, last)


def test_bfloat16_unet_option_still_overfits_and_keeps_float32_state(tmp_path):
    """TrainConfig.unet_precision=bfloat16 (an option): the same overfit as float32, with float32
    weights, gradients and optimiser state; an unknown precision is refused."""
    cfg = small_cfg("no-aug", n_points=128)
    frames = build_frames([reach_episode(0, steps=20)], cfg)
    train = TrainConfig(steps=250, batch_size=20, lr=1e-3, warmup_steps=20, checkpoint_every=0, device="cpu",
                        unet_precision="bfloat16")
    tr = Trainer(cfg, train, frames, make_samples(frames, cfg), tmp_path)
    losses = tr.run()
    assert np.mean(losses[:10]) / np.mean(losses[-20:]) >= 10
    assert {p.dtype for p in tr.model.parameters()} == {torch.float32}
    assert {p.grad.dtype for p in tr.model.parameters()} == {torch.float32}
    with pytest.raises(PolicyError, match="unet_precision"):
        TrainConfig(unet_precision="float16").validate()


def test_flow_head_learns_the_demo_actions_in_one_step(tmp_path):
    """The one-step flow head (sgd-flow), trained on one demo, predicts that demo's action chunks
    from pure noise in one U-Net call: much closer than the best constant guess, the data mean."""
    cfg = small_cfg("sgd-flow", n_points=128)
    cfg.augment.yaw = False
    frames = build_frames([reach_episode(0, steps=20)], cfg)
    train = TrainConfig(steps=300, batch_size=20, lr=1e-3, warmup_steps=20, checkpoint_every=0, device="cpu")
    tr = Trainer(cfg, train, frames, make_samples(frames, cfg), tmp_path)
    tr.run()
    tr.model.eval()
    idx = torch.arange(tr.n_samples)
    pts, lab, h, act = tr.batch_tensors(idx)
    with torch.no_grad():
        cond = tr.model.condition(pts, lab, h)
        pred = tr.model.sample(cond, torch.Generator().manual_seed(1))
    err = (pred - act).abs().mean()
    constant = (act - act.mean(dim=(0, 1), keepdim=True)).abs().mean()
    assert err < 0.35 * constant, (float(err), float(constant))


def make_trainer(tmp_path, steps, seed=0, ckpt_every=0, n_action_steps=None):
    cfg = small_cfg()
    if n_action_steps is not None:
        cfg.n_action_steps = n_action_steps
    frames = build_frames([reach_episode(i, steps=10) for i in range(2)], cfg, seed=seed)
    train = TrainConfig(steps=steps, batch_size=8, warmup_steps=2, checkpoint_every=ckpt_every, seed=seed,
                        device="cpu")
    return Trainer(cfg, train, frames, make_samples(frames, cfg), tmp_path)


def weights(tr):
    return {k: v.clone() for k, v in tr.model.state_dict().items()}


def test_deterministic_for_a_seed(tmp_path):
    a, b = make_trainer(tmp_path / "a", 6), make_trainer(tmp_path / "b", 6)
    la, lb = a.run(), b.run()
    assert la == lb
    for k, v in weights(a).items():
        torch.testing.assert_close(v, weights(b)[k], rtol=0, atol=0)
    c = make_trainer(tmp_path / "c", 6, seed=1)
    assert c.run() != la


def test_training_never_reads_n_action_steps(tmp_path):
    """How many actions of a chunk are executed is a deploy-time choice: two runs that differ only
    in n_action_steps train the same weights bit for bit, so a checkpoint can be re-scored with
    `--set n_action_steps=N` and that is what a training with that default would have given."""
    runs = []
    for n in (1, 3):
        tr = make_trainer(tmp_path / f"n{n}", 6, n_action_steps=n)
        runs.append((tr.run(), weights(tr)))
    assert runs[0][0] == runs[1][0]
    for k, v in runs[0][1].items():
        torch.testing.assert_close(v, runs[1][1][k], rtol=0, atol=0)


def test_two_thread_training_is_repeatable(tmp_path):
    """The main job trains on a fixed two threads so a newcomer gets the printed figure: with the same
    thread count, two runs are bit for bit the same (batches big enough for torch to split)."""
    torch.set_num_threads(2)
    cfg = small_cfg(n_points=128)
    frames = build_frames([reach_episode(i, steps=20) for i in range(3)], cfg)
    runs = []
    for name in ("a", "b"):
        train = TrainConfig(steps=5, batch_size=48, warmup_steps=2, checkpoint_every=0, device="cpu", threads=2)
        tr = Trainer(cfg, train, frames, make_samples(frames, cfg), tmp_path / name)
        runs.append((tr.run(), weights(tr)))
    assert runs[0][0] == runs[1][0]
    for k, v in runs[0][1].items():
        torch.testing.assert_close(v, runs[1][1][k], rtol=0, atol=0)


def test_resume_continues_the_same_run(tmp_path):
    straight = make_trainer(tmp_path / "s", 8)
    ls = straight.run()
    first = make_trainer(tmp_path / "r", 8, ckpt_every=5)
    l1 = first.run(stop_at=5)  # stop early, as an interrupted run would
    again = make_trainer(tmp_path / "r", 8)
    again.resume()
    assert again.step == 5
    l2 = again.run()
    assert l1 + l2 == ls
    for k, v in weights(straight).items():
        torch.testing.assert_close(v, weights(again)[k], rtol=0, atol=0)


def test_resume_refuses_a_different_config(tmp_path):
    tr = make_trainer(tmp_path, 2)
    tr.run()
    other = make_trainer(tmp_path, 2)
    other.cfg.augment.yaw = False
    with pytest.raises(CheckpointError, match="different config"):
        other.resume()


def test_lr_schedule_warms_up_then_decays():
    assert lr_factor(0, 1000, 100) == pytest.approx(0.01)
    assert lr_factor(99, 1000, 100) == pytest.approx(1.0)
    assert lr_factor(550, 1000, 100) == pytest.approx(0.5, abs=0.01)
    assert lr_factor(999, 1000, 100) < 0.001
    assert lr_factor(9, 100, 500) == pytest.approx(1.0)  # warm-up capped at a tenth of the run


def test_frames_cache_round_trip_and_key(tmp_path):
    cfg = small_cfg()
    frames = build_frames([reach_episode(0, steps=5)], cfg)
    path = tmp_path / "c.npz"
    save_frames(frames, path)
    again = load_frames(path)
    for k in ("points", "labels", "h", "rotation", "action", "episode_start"):
        np.testing.assert_array_equal(getattr(again, k), getattr(frames, k))
    assert load_frames(tmp_path / "missing.npz") is None
    k1 = cache_key(cfg.sgp, False, 0, ["e1"])
    assert k1 == cache_key(cfg.sgp, False, 0, ["e1"])
    cfg.sgp.frame = "base"
    assert cache_key(cfg.sgp, False, 0, ["e1"]) != k1


def test_samples_pad_and_use_the_current_frame():
    cfg = small_cfg()
    frames = build_frames([reach_episode(0, steps=6), reach_episode(1, steps=4)], cfg)
    s = make_samples(frames, cfg)
    assert s.obs_index.shape == (10, 2)
    assert s.obs_index[0].tolist() == [0, 0] and s.obs_index[6].tolist() == [6, 6]
    assert s.obs_index[5].tolist() == [4, 5]
    # the last sample of an episode: one real action, then zero motion holding the gripper
    last = s.action[9]
    np.testing.assert_array_equal(last[1:, :3], 0)
    assert np.all(last[1:, 3] == last[0, 3])


def test_bad_datasets_are_clear_errors(tmp_path):
    cfg = small_cfg()
    with pytest.raises(PolicyInputError, match="no episodes"):
        build_frames([], cfg)
    ep = reach_episode(0, steps=4)
    ep["action"] = ep["action"][:3]
    with pytest.raises(PolicyInputError, match="disagree"):
        build_frames([ep], cfg)
    ep = reach_episode(0, steps=4)
    del ep["h"]
    with pytest.raises(PolicyInputError, match="lacks"):
        build_frames([ep], cfg)
    ep = reach_episode(0, steps=4)
    ep["depth"][2] = 0
    with pytest.raises(PolicyInputError, match="frame 2"):
        build_frames([ep], cfg)
    with pytest.raises(PolicyError, match="device"):
        resolve_device("tpu")
