"""The training fast paths compute the same function as the plain torch reference, and old checkpoints
still load and predict what they did.

- `Conv1d` / `ConvTranspose1d` (policy/network/unet.py): a matmul over windows without the taps that
  only meet zero padding, against torch's own convolutions, forward and gradients.
- `PointEncoder`'s training pass (`_PooledMLP`): the max-pooled MLP's gradient through the winning
  points only, against autograd through every point.
- tests/data/ckpt_before_live_taps: a tiny 3-level kernel-5 policy (lengths 4, 2 and 1 at horizon
  4) written by the code before these fast paths (main at b0b9cb6, by the folder's make_fixture.py),
  with the condition, DDIM chain and loss gradients that code computed.
"""

from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file
from sgdapp.policy import checkpoint as ckpt
from sgdapp.policy.config import ModelConfig
from sgdapp.policy.inference import Policy
from sgdapp.policy.network.diffusion import PointCloudDiffusionNet
from sgdapp.policy.network.unet import Conv1d, ConvTranspose1d, live_taps
from sgdapp.policy.presets import make_config
from torch import nn

OLD_CKPT = Path(__file__).parent / "data" / "ckpt_before_live_taps"
"""Written by main at b0b9cb6: 3 training steps of `sgd` on two synthetic reach episodes (seed 0),
ModelConfig(encoder_dims=(8, 16), encoder_out=8, h_dims=(8, 8), down_dims=(8, 8, 8), kernel_size=5,
n_groups=4, step_embed_dim=8), 64 points; reference.safetensors holds inputs (generator seed 5),
the model's (not EMA) condition, `ddim` chain, `loss` (generator seed 7) and its gradients."""


pytestmark = pytest.mark.usefixtures("one_torch_thread")


def _grads(out: torch.Tensor, inputs: list[torch.Tensor], seed: int = 0) -> tuple[torch.Tensor, ...]:
    g = torch.randn(out.shape, generator=torch.Generator().manual_seed(seed), dtype=out.dtype)
    return torch.autograd.grad(out, inputs, g)


def test_live_taps_are_the_taps_that_meet_the_input():
    assert live_taps(1, 5, 1, 2) == (2, 2)  # length 1: the centre tap only
    assert live_taps(2, 5, 1, 2) == (1, 3)
    assert live_taps(4, 5, 1, 2) == (0, 4)
    assert live_taps(2, 3, 2, 1) == (1, 2)  # the stride-2 downsampling from length 2
    for length in range(1, 9):
        for k, s, p in [(5, 1, 2), (3, 1, 1), (3, 2, 1), (1, 1, 0), (5, 2, 2)]:
            n_out = (length + 2 * p - k) // s + 1
            used = {j * s - p + t for j in range(n_out) for t in range(k)}
            reach = [t for t in range(k) if any(0 <= j * s - p + t < length for j in range(n_out))]
            lo, hi = live_taps(length, k, s, p)
            assert (lo, hi) == (min(reach), max(reach)), (length, k, s, p, used)


@pytest.mark.parametrize("kernel,stride,padding", [(5, 1, 2), (3, 1, 1), (1, 1, 0), (3, 2, 1), (5, 2, 2), (2, 1, 0)])
@pytest.mark.parametrize("grad", [True, False])
def test_conv1d_is_torchs_conv(kernel, stride, padding, grad):
    torch.manual_seed(0)
    for length in range(1, 10):
        if length + 2 * padding < kernel:
            continue
        ref = nn.Conv1d(6, 7, kernel, stride=stride, padding=padding).double()
        new = Conv1d(6, 7, kernel, stride=stride, padding=padding).double()
        new.load_state_dict(ref.state_dict())
        x = torch.randn(3, 6, length, dtype=torch.float64, requires_grad=True)
        with torch.set_grad_enabled(grad):
            want, got = ref(x), new(x)
        torch.testing.assert_close(got, want, rtol=1e-12, atol=1e-12)
        if grad:
            fast, plain = _grads(got, [x, new.weight, new.bias]), _grads(want, [x, ref.weight, ref.bias])
            for a, b in zip(fast, plain, strict=True):
                torch.testing.assert_close(a, b, rtol=1e-12, atol=1e-12)


def test_conv1d_no_grad_cache_follows_weight_updates():
    conv = Conv1d(4, 4, 5, padding=2)
    x = torch.randn(1, 4, 1)
    with torch.no_grad():
        before = conv(x)
        conv.weight.add_(1.0)  # an optimiser step bumps the version counter
        after = conv(x)
        torch.testing.assert_close(after, nn.functional.conv1d(x, conv.weight, conv.bias, padding=2))
    assert not torch.allclose(before, after)


@pytest.mark.parametrize("kernel,stride,padding", [(4, 2, 1), (3, 2, 1), (2, 2, 0), (5, 1, 2)])
def test_conv_transpose1d_is_torchs(kernel, stride, padding):
    torch.manual_seed(0)
    for length in range(1, 7):
        ref = nn.ConvTranspose1d(6, 5, kernel, stride=stride, padding=padding).double()
        new = ConvTranspose1d(6, 5, kernel, stride=stride, padding=padding).double()
        new.load_state_dict(ref.state_dict())
        x = torch.randn(3, 6, length, dtype=torch.float64, requires_grad=True)
        want, got = ref(x), new(x)
        torch.testing.assert_close(got, want, rtol=1e-12, atol=1e-12)
        fast, plain = _grads(got, [x, new.weight, new.bias]), _grads(want, [x, ref.weight, ref.bias])
        for a, b in zip(fast, plain, strict=True):
            torch.testing.assert_close(a, b, rtol=1e-12, atol=1e-12)


def _torch_convs(monkeypatch):
    """Make the U-Net's convolutions torch's own (the reference the fast paths must match)."""
    monkeypatch.setattr(Conv1d, "forward", nn.Conv1d.forward)
    monkeypatch.setattr(ConvTranspose1d, "forward", nn.ConvTranspose1d.forward)


def _full_encoder(monkeypatch):
    """Make the point encoder's training pass plain autograd through every point."""
    from sgdapp.policy.network.encoder import PointEncoder

    def forward(self, points, labels):
        lead, n = points.shape[:-2], points.shape[-2]
        x = self.per_point(self.scaled(points.reshape(-1, n, 3)), labels.reshape(-1, n)).amax(dim=1)
        return self.out_norm(self.project(x)).reshape(*lead, -1)

    monkeypatch.setattr(PointEncoder, "forward", forward)


def _dp3_like(horizon: int = 4, kernel: int = 5, layernorm: bool = True):
    """DP3's U-Net shape (three levels, kernel 5) with narrow channels: lengths 4, 2, 1 at horizon 4."""
    cfg = make_config("sgd", horizon=horizon, n_action_steps=min(3, horizon))
    cfg.sgp.n_points, cfg.sgp.n_objects = 48, 2
    cfg.model = ModelConfig(encoder_dims=(16, 32, 24), encoder_out=16, h_dims=(16, 16), down_dims=(16, 32, 64),
                            kernel_size=kernel, encoder_layernorm=layernorm, step_embed_dim=16)
    return cfg.validate()


@pytest.mark.parametrize("horizon,kernel,layernorm", [(4, 5, True), (4, 3, True), (16, 5, True), (4, 5, False)])
def test_training_loss_and_gradients_are_the_reference(monkeypatch, horizon, kernel, layernorm):
    """The whole model's loss and every parameter's gradient, fast paths against the plain ones."""
    torch.manual_seed(0)
    model = PointCloudDiffusionNet(_dp3_like(horizon, kernel, layernorm)).double()
    with torch.no_grad():
        for p in model.parameters():  # away from the init, so a wrong tap or a lost gradient shows
            p.add_(torch.randn_like(p) * 0.1)
    g = torch.Generator().manual_seed(1)
    pts = torch.randn(6, 2, 48, 3, generator=g, dtype=torch.float64) * 0.2
    pts[:, :, 24:] = pts[:, :, :24]  # repeated points, as SGP's sampling makes: ties at the max
    lab = torch.randint(0, 3, (6, 2, 48), generator=g)
    lab[:, :, 24:] = lab[:, :, :24]
    h = torch.randn(6, 2, 9, generator=g, dtype=torch.float64)
    act = torch.rand(6, horizon, 4, generator=g, dtype=torch.float64) * 2 - 1

    def loss_and_grads():
        model.zero_grad()
        steps = torch.randint(0, 100, (6,), generator=torch.Generator().manual_seed(2))
        noise = torch.randn(act.shape, generator=torch.Generator().manual_seed(3), dtype=torch.float64)
        cond = model.condition(pts, lab, h)
        loss = ((model.unet(act + noise, steps, cond) - act) ** 2).mean()
        loss.backward()
        return loss.detach(), {n: p.grad.clone() for n, p in model.named_parameters()}

    model.points.chunk = 4  # chunk boundaries inside the batch of 12 clouds
    fast_loss, fast = loss_and_grads()
    _torch_convs(monkeypatch)
    _full_encoder(monkeypatch)
    ref_loss, ref = loss_and_grads()
    torch.testing.assert_close(fast_loss, ref_loss, rtol=1e-12, atol=1e-12)
    for name, grad in ref.items():
        torch.testing.assert_close(fast[name], grad, rtol=1e-9, atol=1e-12, msg=name)


def test_sampling_chain_is_the_reference(monkeypatch):
    torch.manual_seed(0)
    model = PointCloudDiffusionNet(_dp3_like()).eval()
    cond, noise = torch.randn(3, model.cond_dim), torch.randn(3, 4, 4)
    fast = model.ddim(noise, cond)
    _torch_convs(monkeypatch)
    torch.testing.assert_close(fast, model.ddim(noise, cond), rtol=1e-5, atol=1e-6)


def test_checkpoint_from_before_loads_and_predicts_what_it_did():
    cfg = ckpt.load_config(OLD_CKPT)
    ref = load_file(str(OLD_CKPT / "reference.safetensors"))
    model = PointCloudDiffusionNet(cfg)
    ckpt.load_model_state(model, ckpt.load_weights(OLD_CKPT, ema=False), str(OLD_CKPT))
    with torch.no_grad():
        cond = model.condition(ref["points"], ref["labels"], ref["h"])
        torch.testing.assert_close(cond, ref["cond"], rtol=1e-5, atol=1e-5)
        torch.testing.assert_close(model.ddim(ref["noise"], ref["cond"]), ref["ddim"], rtol=1e-5, atol=1e-5)
    loss = model.loss(ref["points"], ref["labels"], ref["h"], ref["action"], torch.Generator().manual_seed(7))
    loss.backward()
    torch.testing.assert_close(loss.detach().reshape(1), ref["loss"], rtol=1e-5, atol=1e-6)
    for name, p in model.named_parameters():
        torch.testing.assert_close(p.grad, ref["grad." + name], rtol=1e-4, atol=1e-6, msg=name)
    policy = Policy.from_checkpoint(OLD_CKPT, device="cpu")  # the EMA weights, as deploy loads them
    assert policy.cfg.model.down_dims == (8, 8, 8)


def test_onnx_sampler_of_the_old_checkpoint_is_its_torch_chain():
    pytest.importorskip("onnxruntime")
    from sgdapp.policy.onnx_sampler import OnnxSampler

    cfg = ckpt.load_config(OLD_CKPT)
    model = PointCloudDiffusionNet(cfg).eval()
    ckpt.load_model_state(model, ckpt.load_weights(OLD_CKPT), str(OLD_CKPT))
    fast = OnnxSampler(model)
    ref = load_file(str(OLD_CKPT / "reference.safetensors"))
    noise, cond = ref["noise"][:1], ref["cond"][:1]
    torch.testing.assert_close(fast(noise, cond), model.ddim(noise, cond), rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("grad", [True, False])
def test_point_scale_is_the_same_encoder_on_scaled_points(grad):
    """`point_scale` multiplies the points before the first layer, in the training pass (the
    fast path) and the inference pass alike: the same weights on points x s give the same code."""
    from sgdapp.policy.network.encoder import PointEncoder

    torch.manual_seed(0)
    scaled = PointEncoder(3, (16, 32), 8, point_scale=10.0).double()
    plain = PointEncoder(3, (16, 32), 8).double()
    plain.load_state_dict(scaled.state_dict())
    g = torch.Generator().manual_seed(2)
    pts = torch.randn(4, 32, 3, generator=g, dtype=torch.float64) * 0.05
    lab = torch.randint(0, 3, (4, 32), generator=g)
    with torch.set_grad_enabled(grad):
        a, b = scaled(pts, lab), plain(pts * 10.0, lab)
        assert torch.allclose(a, b, atol=1e-12)
        assert not torch.allclose(a, plain(pts, lab), atol=1e-3)  # the scale is not a no-op


@pytest.mark.parametrize("grad", [True, False])
def test_point_radius_compresses_far_points_and_keeps_the_near_gain(grad):
    """With `point_radius` R the encoder sees p * s / (1 + |p| / R): about x s at the grasp, the same
    direction everywhere, distances in the same order, and nothing farther than s * R; training
    and inference passes see the same transformed points."""
    from sgdapp.policy.network.encoder import PointEncoder

    torch.manual_seed(0)
    enc = PointEncoder(3, (16, 32), 8, point_scale=10.0, point_radius=0.1).double()
    plain = PointEncoder(3, (16, 32), 8).double()
    plain.load_state_dict(enc.state_dict())
    f64 = torch.float64
    near, far = torch.tensor([[0.001, 0.0, 0.0]], dtype=f64), torch.tensor([[3.0, 4.0, 0.0]], dtype=f64)
    assert torch.allclose(enc.scaled(near), near * 10.0 / 1.01)
    assert torch.allclose(enc.scaled(far), far / 5.0 * (10.0 * 5.0 / 51.0))  # |p| = 5 m -> 50/51 of s * R
    ray = torch.linspace(0, 5, 200, dtype=f64)[:, None] * torch.tensor([[0.6, 0.0, 0.8]], dtype=f64)
    radii = torch.linalg.vector_norm(enc.scaled(ray), dim=-1)
    assert torch.all(radii.diff() > 0) and radii.max() < 10.0 * 0.1
    g = torch.Generator().manual_seed(2)
    pts = torch.randn(4, 32, 3, generator=g, dtype=torch.float64) * 0.3
    lab = torch.randint(0, 3, (4, 32), generator=g)
    with torch.set_grad_enabled(grad):
        assert torch.allclose(enc(pts, lab), plain(enc.scaled(pts), lab), atol=1e-12)
    assert torch.equal(PointEncoder(3, (16, 32), 8, point_scale=10.0).scaled(pts), pts * 10.0)  # R = 0: one gain
