"""SGD model, normaliser, presets, checkpoints and inference, on tiny synthetic data."""

import json

import numpy as np
import pytest
import torch
from sgdapp.policy.config import FORMAT_VERSION, ConfigError, ModelConfig, PolicyConfig
from sgdapp.policy.data import build_frames, fit_normalizer, make_samples
from sgdapp.policy.errors import CheckpointError, EmptyCloudError, PolicyInputError
from sgdapp.policy.inference import Policy
from sgdapp.policy.network.diffusion import PointCloudDiffusionNet
from sgdapp.policy.normalizer import MinMax
from sgdapp.policy.presets import METHOD_PRESETS, SIZES, make_config
from sgdapp.policy.synthetic import reach_episode
from sgdapp.policy.train import TrainConfig, Trainer

pytestmark = pytest.mark.usefixtures("one_torch_thread")


def tiny(preset="sgd", **top):
    cfg = make_config(preset, **top)
    cfg.sgp.n_points = 64
    cfg.model = ModelConfig(
        encoder_dims=(16, 32), encoder_out=32, h_dims=(32, 32), down_dims=(32, 64), step_embed_dim=32
    )
    return cfg.validate()


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    """A tiny policy trained for a few steps and saved."""
    cfg = tiny()
    eps = [reach_episode(i, steps=12) for i in range(2)]
    frames = build_frames(eps, cfg)
    out = tmp_path_factory.mktemp("ckpt")
    tr = Trainer(cfg, TrainConfig(steps=4, batch_size=8, checkpoint_every=0, device="cpu"), frames,
                 make_samples(frames, cfg), out)
    tr.run()
    return out, eps


def obs(ep, t):
    return {k: ep[k][t] for k in ("depth", "labels", "T_base_camera", "h")} | {"K": ep["K"]}


def test_normaliser_round_trip_and_flat_dims():
    x = np.random.default_rng(0).normal(size=(100, 4)).astype(np.float32)
    x[:, 2] = 0.3  # constant: only centred
    n = MinMax.fit(x)
    y = n.normalize(x)
    assert y[:, [0, 1, 3]].min() == pytest.approx(-1) and y[:, [0, 1, 3]].max() == pytest.approx(1)
    np.testing.assert_allclose(y[:, 2], 0.0, atol=1e-6)
    np.testing.assert_allclose(n.unnormalize(y), x, atol=1e-5)
    t = torch.from_numpy(x)
    torch.testing.assert_close(n.unnormalize(n.normalize(t)), t, atol=1e-5, rtol=0)


def test_normaliser_covers_the_augmented_actions():
    """Actions along x only must not be squeezed into a flat y range when yaw is augmented."""
    cfg = tiny()
    frames = build_frames([reach_episode(0, steps=30)], cfg)
    samples = make_samples(frames, cfg)

    n = fit_normalizer(frames, samples, cfg.augment)
    r = float(np.linalg.norm(samples.action[..., :2], axis=-1).max())
    assert n.action.high[0] == pytest.approx(r, rel=0.02) and n.action.high[1] == pytest.approx(r, rel=0.02)
    assert n.action.low[3] == 0.0 and n.action.high[3] == 1.0


def test_cloud_draws_repeat_each_episode_with_its_own_point_sample():
    """augment.cloud_draws = 3: every episode three times, same h and actions, another draw of the
    large categories' points each time; the first draw is the one-draw build (same caches)."""
    eps = [reach_episode(i, steps=10) for i in range(2)]
    one, three = tiny(), tiny()
    three.augment.cloud_draws = 3
    f1, f3 = build_frames(eps, one), build_frames(eps, three)
    assert f3.n_episodes == 3 * f1.n_episodes and len(f3.points) == 3 * len(f1.points)
    np.testing.assert_array_equal(f3.points[:10], f1.points[:10])  # episode 0, first draw
    for d in range(3):
        copy = slice(10 * d, 10 * d + 10)
        np.testing.assert_array_equal(f3.h[copy], f1.h[:10])
        np.testing.assert_array_equal(f3.action[copy], f1.action[:10])
    assert not np.array_equal(f3.points[10:20], f3.points[:10])  # another draw of the same frames
    obs = make_samples(f3, three).obs_index
    copy_of = np.searchsorted(f3.episode_start, obs, side="right")  # the episode copy of each observed frame
    assert (copy_of == copy_of[:, -1:]).all()  # no sample joins two copies
    with pytest.raises(ConfigError, match="cloud_draws"):
        three.augment.cloud_draws = 0
        three.validate()


def test_model_shapes():
    cfg = tiny()
    m = PointCloudDiffusionNet(cfg)
    pts, lab = torch.randn(3, 2, 64, 3), torch.randint(0, 2, (3, 2, 64))
    h, act = torch.randn(3, 2, 9), torch.rand(3, 4, 4)
    cond = m.condition(pts, lab, h)
    assert cond.shape == (3, 2 * (32 + 32))
    assert m.unet(act, torch.tensor([0, 5, 99]), cond).shape == (3, 4, 4)
    assert m.sample(cond, torch.Generator().manual_seed(0)).shape == (3, 4, 4)
    loss = m.loss(pts, lab, h, act, torch.Generator().manual_seed(0))
    assert loss.ndim == 0 and torch.isfinite(loss)


def test_film_table_is_the_per_step_unet():
    """The sampler's precomputed FiLM table gives the U-Net's own output at every DDIM step."""
    cfg = tiny()
    cfg.model.down_dims = (32, 64, 64)  # three levels: every kind of block is in the table
    m = PointCloudDiffusionNet(cfg)
    with torch.no_grad():
        for p in m.parameters():  # away from the near-zero init so a wrong split would show
            p.add_(torch.randn_like(p) * 0.1)
        cond, x = torch.randn(2, 2 * (32 + 32)), torch.randn(2, 4, 4)
        steps = torch.tensor([99, 60, 30, 0])
        table = m.unet.film_table(steps, cond)
        for t, films in zip(steps, table, strict=True):
            want = m.unet(x, t.expand(2), cond)
            torch.testing.assert_close(m.unet.denoise(x, films), want, rtol=1e-5, atol=1e-5)
            assert want.abs().max() > 1e-2


@pytest.mark.parametrize("prediction", ["sample", "epsilon"])
@pytest.mark.parametrize("clip", [True, False])
def test_ddim_coefficients_are_diffusers_step(prediction, clip):
    """The closed-form DDIM step the ONNX sampler runs is diffusers' `DDIMScheduler.step`, clip included."""
    from diffusers import DDIMScheduler
    from sgdapp.policy.onnx_sampler import ddim_coefficients

    sched = DDIMScheduler(
        num_train_timesteps=100, beta_schedule="squaredcos_cap_v2", clip_sample=clip,
        prediction_type=prediction, set_alpha_to_one=True,
    )  # fmt: skip
    sched.set_timesteps(10)
    coefs, clip_range = ddim_coefficients(sched)
    assert coefs.shape == (10, 5) and (clip_range is not None) == clip
    gen = torch.Generator().manual_seed(0)
    for t, (u, v, a, b, c) in zip(sched.timesteps, coefs.tolist(), strict=True):
        x, y = 2 * torch.randn(1, 4, 4, generator=gen), 2 * torch.randn(1, 4, 4, generator=gen)  # past the clip
        p0 = u * x + v * y
        p0 = p0.clamp(-clip_range, clip_range) if clip else p0
        torch.testing.assert_close(a * p0 + b * x + c * y, sched.step(y, t, x).prev_sample, rtol=1e-5, atol=1e-5)


def test_onnx_sampler_is_the_torch_chain_and_falls_back_off_its_shape():
    """ONNX Runtime's whole DDIM chain gives torch's actions at batch 1; other shapes use torch."""
    pytest.importorskip("onnxruntime")
    from sgdapp.policy.onnx_sampler import OnnxSampler

    cfg = tiny()
    cfg.model.down_dims = (32, 64, 64)  # three levels: down, mid and up blocks, a ConvTranspose
    m = PointCloudDiffusionNet(cfg).eval()
    with torch.no_grad():
        for p in m.parameters():  # away from the near-zero init so a wrong graph would show
            p.add_(torch.randn_like(p) * 0.1)
    fast = OnnxSampler(m)
    for seed in range(3):
        gen = torch.Generator().manual_seed(seed)
        cond, noise = 2 * torch.randn(1, m.cond_dim, generator=gen), torch.randn(1, 4, 4, generator=gen)
        want = m.ddim(noise, cond)
        torch.testing.assert_close(fast(noise, cond), want, rtol=1e-5, atol=1e-5)
        assert want.abs().max() > 1e-2
    cond = torch.randn(1, m.cond_dim)
    a = m.sample(cond, torch.Generator().manual_seed(3), fast)
    torch.testing.assert_close(a, m.sample(cond, torch.Generator().manual_seed(3)), rtol=1e-5, atol=1e-5)
    cond2, noise2 = torch.randn(2, m.cond_dim), torch.randn(2, 4, 4)  # not the exported shape: torch answers
    torch.testing.assert_close(fast(noise2, cond2), m.ddim(noise2, cond2), rtol=0, atol=0)


def test_flow_chain_lands_on_the_predicted_chunk():
    """The flow head's Euler chain: one step is the U-Net's clipped prediction from pure noise at
    the noise-level embedding of t = 0; with more steps, the last step still lands on a prediction."""
    cfg = tiny("sgd-flow")
    m = PointCloudDiffusionNet(cfg).eval()
    with torch.no_grad():
        for p in m.parameters():
            p.add_(torch.randn_like(p) * 0.1)
    gen = torch.Generator().manual_seed(0)
    cond, noise = torch.randn(2, m.cond_dim, generator=gen), torch.randn(2, 4, 4, generator=gen)
    t0 = torch.full((2,), float(cfg.diffusion.train_steps))
    one = m.chain(noise, cond)
    torch.testing.assert_close(one, m.unet(noise, t0, cond).clamp(-1, 1))
    cfg.diffusion.inference_steps = 4
    x = m.chain(noise, cond)
    assert x.abs().max() <= 1.0 and not torch.allclose(x, one)


@pytest.mark.parametrize("steps", [1, 3])
def test_onnx_sampler_runs_the_flow_head(steps):
    pytest.importorskip("onnxruntime")
    from sgdapp.policy.onnx_sampler import OnnxSampler

    cfg = tiny("sgd-flow")
    cfg.diffusion.inference_steps = steps
    m = PointCloudDiffusionNet(cfg).eval()
    with torch.no_grad():
        for p in m.parameters():
            p.add_(torch.randn_like(p) * 0.1)
    fast = OnnxSampler(m)
    gen = torch.Generator().manual_seed(5)
    cond, noise = 2 * torch.randn(1, m.cond_dim, generator=gen), torch.randn(1, 4, 4, generator=gen)
    torch.testing.assert_close(fast(noise, cond), m.chain(noise, cond), rtol=1e-5, atol=1e-5)


def test_flow_head_needs_sample_prediction():
    cfg = tiny("sgd-flow")
    cfg.diffusion.prediction_type = "epsilon"
    with pytest.raises(ConfigError, match="flow head"):
        cfg.validate()
    cfg.diffusion.prediction_type, cfg.diffusion.head = "sample", "consistency"
    with pytest.raises(ConfigError, match="unknown head"):
        cfg.validate()


def test_onnx_sampler_that_disagrees_with_torch_is_not_used(monkeypatch):
    """A graph off the torch chain (here: wrong DDIM coefficients) is refused when built; torch stays."""
    pytest.importorskip("onnxruntime")
    from sgdapp.policy import onnx_sampler

    real = onnx_sampler.ddim_coefficients
    monkeypatch.setattr(onnx_sampler, "ddim_coefficients", lambda s: (real(s)[0] * 1.01, real(s)[1]))
    m = PointCloudDiffusionNet(tiny()).eval()
    assert onnx_sampler.onnx_sampler(m) is None
    monkeypatch.setattr(onnx_sampler, "ddim_coefficients", real)
    assert onnx_sampler.onnx_sampler(m) is not None


def test_policy_keeps_torch_without_onnxruntime(trained, monkeypatch):
    """No onnxruntime: the policy still acts (through torch) with the same actions to ~1e-5."""
    import sys

    out, eps = trained
    hist = [obs(eps[0], 0), obs(eps[0], 1)]
    fast = Policy.from_checkpoint(out, device="cpu")
    monkeypatch.setitem(sys.modules, "onnxruntime", None)
    plain = Policy.from_checkpoint(out, device="cpu")
    assert plain.sampler is None
    if fast.sampler is not None:
        np.testing.assert_allclose(fast.predict(hist), plain.predict(hist), rtol=1e-4, atol=1e-5)


def test_horizon_16_and_delta_yaw_shapes():
    cfg = tiny(horizon=16, n_action_steps=8, use_delta_yaw=True)
    m = PointCloudDiffusionNet(cfg)
    cond = m.condition(torch.randn(2, 2, 64, 3), torch.zeros(2, 2, 64, dtype=torch.long), torch.randn(2, 2, 9))
    assert m.sample(cond, torch.Generator()).shape == (2, 16, 5)


def test_encoder_winner_shortcut_matches_full_gradients():
    cfg = tiny()
    enc = PointCloudDiffusionNet(cfg).points.double()
    pts, lab = torch.randn(4, 100, 3, dtype=torch.float64), torch.randint(0, 2, (4, 100))
    w = torch.randn(4, 32, dtype=torch.float64)
    (enc(pts, lab) * w).sum().backward()
    fast = [p.grad.clone() for p in enc.parameters()]
    enc.zero_grad()
    full = enc.out_norm(enc.project(enc.per_point(enc.scaled(pts), lab).amax(dim=1)))
    (full * w).sum().backward()
    for a, p in zip(fast, enc.parameters(), strict=True):
        torch.testing.assert_close(a, p.grad)


def test_presets_differ_exactly_where_they_should():
    base = make_config("sgd").to_dict()

    def diff(name):
        d = make_config(name).to_dict()
        out = {}
        for sec in ("sgp", "augment", "model", "diffusion"):
            out |= {f"{sec}.{k}": v for k, v in d[sec].items() if v != base[sec][k]}
        return out

    metres = {"model.point_scale": 1.0, "model.point_radius": 0.0}  # the base frame has no gripper origin
    assert diff("dp3") == {"sgp.frame": "base", "sgp.sampling": "uniform", "augment.yaw": False} | metres
    assert diff("no-cat") == {"sgp.sampling": "uniform"}
    assert diff("base-frame") == {"sgp.frame": "base"} | metres
    assert diff("no-aug") == {"augment.yaw": False}
    assert diff("sgd-flow") == {"diffusion.head": "flow", "diffusion.inference_steps": 1}
    assert set(METHOD_PRESETS) == {"sgd", "dp3", "no-cat", "base-frame", "no-aug", "sgd-flow"}
    paper = make_config("sgd", size="paper")
    assert paper.model.down_dims == (512, 1024, 2048) and paper.sgp.n_points == 1024
    assert set(SIZES) >= {"small", "paper"}
    with pytest.raises(ConfigError, match="unknown preset"):
        make_config("nope")


def test_config_json_round_trip_and_version_check():
    cfg = make_config("dp3", size="paper")
    again = PolicyConfig.from_json(cfg.to_json())
    assert again == cfg
    data = json.loads(cfg.to_json())
    data["format_version"] = FORMAT_VERSION + 1
    with pytest.raises(ConfigError, match="format_version"):
        PolicyConfig.from_dict(data)
    data["format_version"] = FORMAT_VERSION
    data["model"]["bogus"] = 1
    with pytest.raises(ConfigError, match="bogus"):
        PolicyConfig.from_dict(data)


def test_checkpoint_round_trip_gives_identical_predictions(trained):
    out, eps = trained
    hist = [obs(eps[0], 0), obs(eps[0], 1)]
    a = Policy.from_checkpoint(out, device="cpu")
    b = Policy.from_checkpoint(out, device="cpu")
    pa, pb = a.predict(hist), b.predict(hist)
    np.testing.assert_array_equal(pa, pb)
    assert pa.shape == (4, 4)
    assert a.act(hist).shape == (a.cfg.n_action_steps, 4) and a.cfg.n_action_steps == 1  # replans every step
    a.reset()
    np.testing.assert_array_equal(a.predict(hist), pa)  # reset restarts the noise sequence
    # the saved EMA weights are exactly what the model holds after loading
    from safetensors.torch import load_file

    saved = load_file(str(out / "ema.safetensors"))
    for k, v in a.model.state_dict().items():
        torch.testing.assert_close(v, saved[k], rtol=0, atol=0)


def test_act_pads_a_short_history(trained):
    out, eps = trained
    p = Policy.from_checkpoint(out, device="cpu")
    one = p.predict([obs(eps[0], 0)])
    p.reset()
    first = obs(eps[0], 0)
    two = p.predict([first, first])
    np.testing.assert_array_equal(one, two)


def test_each_observation_cloud_is_built_once_as_in_training(trained, monkeypatch):
    """The older step of the history was the newest at the last call: its cloud is reused (one
    cloud per frame, as the trainer builds them), not sampled again at every call."""
    import sgdapp.policy.inference as inference

    out, eps = trained
    built = []
    real = inference.observation_cloud
    monkeypatch.setattr(inference, "observation_cloud", lambda *a: built.append(a[0]) or real(*a))
    p = Policy.from_checkpoint(out, device="cpu")
    o0, o1, o2 = (obs(eps[0], t) for t in range(3))
    c01 = p.clouds([o0, o1])
    c12 = p.clouds([o1, o2])
    assert len(built) == 3 and c12[0] is c01[1]
    p.clouds([o2 | {}, o2])  # an equal but new object is a new observation
    assert len(built) == 4
    p.reset()
    p.clouds([o1, o2])
    assert len(built) == 6  # a new episode builds afresh


def test_the_last_call_shows_its_clouds_and_whole_horizon_without_rebuilding(trained, monkeypatch):
    """What a log keeps of a policy call: the clouds `act` used (the same objects) and all H
    predicted steps, of which `act` returns the first n_action_steps; through the rollout's adapter
    the newest cloud with its reference frame."""
    import sgdapp.policy.inference as inference
    from sgdapp.app.rollout import PolicyAdapter
    from sgdapp.drivers.interfaces import Observation

    out, eps = trained
    p = Policy.from_checkpoint(out, device="cpu")
    assert p.last_clouds == [] and p.last_horizon is None
    o0, o1 = obs(eps[0], 0), obs(eps[0], 1)
    chunk = p.act([o0, o1])
    assert p.last_horizon.shape == (p.cfg.horizon, p.cfg.action_dim)
    np.testing.assert_array_equal(chunk, p.last_horizon[: p.cfg.n_action_steps])
    built = []
    real = inference.observation_cloud
    monkeypatch.setattr(inference, "observation_cloud", lambda *a: built.append(a) or real(*a))
    clouds = p.last_clouds
    assert p.clouds([o0, o1])[1] is clouds[1] and not built  # the cache, not a rebuild
    p.reset()
    assert p.last_clouds == [] and p.last_horizon is None

    adapter = PolicyAdapter(p)
    assert adapter.last_view() is None
    ep = eps[0]
    history = [Observation(t=0.1 * t, rgb=np.zeros((1, 1, 3), np.uint8), depth=ep["depth"][t], K=ep["K"],
                           T_base_camera=ep["T_base_camera"][t], q=np.zeros(6), tcp=np.eye(4), gripper=0.0,
                           h=ep["h"][t], labels=ep["labels"][t]) for t in (0, 1)]
    actions = adapter.act(history)
    view = adapter.last_view()
    newest = p.last_clouds[-1]
    assert view.points is newest.points and view.categories is newest.labels  # handed on, not copied
    np.testing.assert_allclose(view.T_base_reference[:3, 3], newest.origin)
    np.testing.assert_allclose(view.T_base_reference[:3, 3], ep["h"][1][:3], atol=1e-6)  # gripper-centred
    assert len(view.horizon) == p.cfg.horizon and len(actions) == p.cfg.n_action_steps
    np.testing.assert_allclose(view.horizon[0, :3], actions[0].delta_xyz)


def test_action_ensemble_averages_what_consecutive_chunks_predicted_for_this_step():
    from sgdapp.policy.inference import ensemble_action

    old = np.array([[0.0, 0, 0, 0.0], [1.0, 1, 1, 1.0], [2, 2, 2, 0.0], [3, 3, 3, 0.0]])
    new = np.array([[5.0, 6, 7, 0.2], [9, 9, 9, 0.0], [9, 9, 9, 0.0], [9, 9, 9, 0.0]])
    # the call a step ago predicted this step at its row 1
    np.testing.assert_allclose(ensemble_action([old, new], "gripper"), [5, 6, 7, 0.6])
    np.testing.assert_allclose(ensemble_action([old, new], "all"), [3, 3.5, 4, 0.6])
    np.testing.assert_allclose(ensemble_action([new], "all"), new[0])


def test_action_ensemble_acts_one_step_at_a_time_and_forgets_at_reset(trained, tmp_path):
    out, eps = trained
    p = Policy.from_checkpoint(out, device="cpu", overrides=["n_action_steps=1", "action_ensemble=gripper"])
    history = [obs(eps[0], 0), obs(eps[0], 1)]
    first = p.act(history)
    assert first.shape == (1, p.cfg.action_dim)
    np.testing.assert_allclose(first[0], p.last_horizon[0])  # one call: nothing to average yet
    older = p.last_horizon
    second = p.act([obs(eps[0], 1), obs(eps[0], 2)])
    np.testing.assert_allclose(second[0, :3], p.last_horizon[0, :3])
    assert second[0, 3] == pytest.approx((older[1, 3] + p.last_horizon[0, 3]) / 2)
    p.reset()
    np.testing.assert_allclose(p.act(history)[0], first[0])  # same seed, no memory of the last episode
    with pytest.raises(ConfigError, match="n_action_steps = 1"):
        Policy.from_checkpoint(out, device="cpu", overrides=["n_action_steps=3", "action_ensemble=all"])
    with pytest.raises(ConfigError, match="off, gripper or all"):
        Policy.from_checkpoint(out, device="cpu", overrides=["n_action_steps=1", "action_ensemble=mean"])


def test_act_rejects_bad_observations(trained):
    out, eps = trained
    p = Policy.from_checkpoint(out, device="cpu")
    o = obs(eps[0], 0)
    with pytest.raises(EmptyCloudError):
        p.act([o | {"depth": np.zeros_like(o["depth"])}])
    bad = o["h"].copy()
    bad[1] = np.nan
    with pytest.raises(PolicyInputError, match="NaN"):
        p.act([o | {"h": bad}])
    with pytest.raises(PolicyInputError, match="lacks"):
        p.act([{"depth": o["depth"]}])
    with pytest.raises(PolicyInputError):
        p.act([])


def test_missing_partial_and_incompatible_checkpoints(trained, tmp_path):
    out, _ = trained
    with pytest.raises(CheckpointError, match="no checkpoint"):
        Policy.from_checkpoint(tmp_path / "none")
    import shutil

    part = tmp_path / "partial"
    shutil.copytree(out, part)
    (part / "ema.safetensors").unlink()
    with pytest.raises(CheckpointError, match="lacks ema"):
        Policy.from_checkpoint(part)
    (part / "manifest.json").unlink()
    with pytest.raises(CheckpointError, match="not a complete"):
        Policy.from_checkpoint(part)
    tampered = tmp_path / "tampered"
    shutil.copytree(out, tampered)
    (tampered / "config.json").write_text("{}")
    with pytest.raises(CheckpointError, match="wrong size"):
        Policy.from_checkpoint(tampered)
    old = edited_copy(out, tmp_path / "old", lambda c: c.update(format_version=0))
    with pytest.raises(CheckpointError, match="format_version"):
        Policy.from_checkpoint(old)
    wrong = edited_copy(out, tmp_path / "wrong", lambda c: c["model"].update(down_dims=[64, 128]))
    with pytest.raises(CheckpointError, match="do not match"):
        Policy.from_checkpoint(wrong)


def edited_copy(src, dst, edit):
    """A copy of a checkpoint whose config was edited consistently (manifest updated)."""
    import shutil

    shutil.copytree(src, dst)
    cfg = json.loads((dst / "config.json").read_text())
    edit(cfg)
    text = json.dumps(cfg)
    (dst / "config.json").write_text(text)
    manifest = json.loads((dst / "manifest.json").read_text())
    manifest["files"]["config.json"] = len(text.encode())
    if "sha256" in manifest:
        import hashlib

        manifest["sha256"]["config.json"] = hashlib.sha256(text.encode()).hexdigest()
    (dst / "manifest.json").write_text(json.dumps(manifest))
    return dst


def test_same_size_corruption_of_the_weights_is_refused_at_load(trained, tmp_path):
    """A flipped byte inside the EMA weights keeps the size; the manifest's sha256 catches it (the
    old loader took it, and every action came out NaN)."""
    import shutil

    out, _ = trained
    bad = tmp_path / "flipped"
    shutil.copytree(out, bad)
    path = bad / "ema.safetensors"
    data = bytearray(path.read_bytes())
    data[len(data) // 2] ^= 0xFF
    path.write_bytes(bytes(data))
    with pytest.raises(CheckpointError, match="sha256"):
        Policy.from_checkpoint(bad)
    Policy.from_checkpoint(out)  # the untouched original still loads


@pytest.mark.parametrize(("edit", "needle"), [
    (lambda c: c.update(horizon="4"), "horizon must be an int"),
    (lambda c: c["model"].update(down_dims=128), "down_dims must be a list of int"),
    (lambda c: c["sgp"].update(n_points=256.0), "n_points must be an int"),
    (lambda c: c["augment"].update(yaw="yes"), "yaw must be a bool"),
])
def test_config_with_wrong_types_is_one_clear_error(trained, tmp_path, edit, needle):
    out, _ = trained
    with pytest.raises(CheckpointError, match=needle):
        Policy.from_checkpoint(edited_copy(out, tmp_path / "typed", edit))


def test_no_pickle_in_checkpoints(trained):
    out, _ = trained
    names = sorted(p.name for p in out.iterdir())
    assert names == sorted(
        ["config.json", "ema.safetensors", "manifest.json", "model.safetensors", "normalizer.safetensors",
         "optimizer.safetensors", "trainer.json"]
    )
