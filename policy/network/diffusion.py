"""SGD: observation encoders + FiLM temporal U-Net, trained as a sample-predicting generative head.

Two heads share the network. `ddim` (the paper's): the noise schedules come from `diffusers`
(DDPM for training, DDIM for inference) and this module only wires them to the network.
`flow`: rectified flow matching, whose one-step sampler is a single U-Net call (see
`DiffusionConfig`).
"""

from __future__ import annotations

from collections.abc import Callable

import torch
from diffusers import DDIMScheduler, DDPMScheduler
from sgdapp.policy.config import PolicyConfig
from sgdapp.policy.network.encoder import HEncoder, PointEncoder
from sgdapp.policy.network.unet import TemporalUNet
from torch import nn

Sampler = Callable[[torch.Tensor, torch.Tensor], torch.Tensor]
"""(initial noise (B, H, D), condition (B, C)) -> normalised actions (B, H, D): `PointCloudDiffusionNet.chain`."""


def flow_times(steps: int) -> torch.Tensor:
    """The Euler grid of the flow sampler: t_i = i / steps, i = 0..steps-1 (t = 0 is pure noise)."""
    return torch.arange(steps, dtype=torch.float32) / steps


def _scheduler_kwargs(cfg: PolicyConfig) -> dict:
    d = cfg.diffusion
    return {
        "num_train_timesteps": d.train_steps,
        "beta_schedule": d.beta_schedule,
        "clip_sample": d.clip_sample,
        "prediction_type": d.prediction_type,
    }


class PointCloudDiffusionNet(nn.Module):
    """Point cloud + h history -> condition; condition + noisy actions -> denoised actions.

    All tensors here are normalised: h and actions in [-1, 1], points in reference-frame metres.
    """

    def __init__(self, cfg: PolicyConfig):
        super().__init__()
        cfg.validate()
        self.cfg = cfg
        m = cfg.model
        self.points = PointEncoder(cfg.sgp.n_categories, m.encoder_dims, m.encoder_out, m.encoder_layernorm,
                                   m.point_scale, m.point_radius)
        self.h = HEncoder(cfg.h_dim, m.h_dims)
        self.cond_dim = cfg.n_obs_steps * (m.encoder_out + m.h_dims[-1])
        self.unet = TemporalUNet(
            cfg.action_dim, self.cond_dim, m.down_dims, m.kernel_size, m.n_groups, m.step_embed_dim
        )
        self.train_scheduler = DDPMScheduler(**_scheduler_kwargs(cfg))
        self.infer_scheduler = DDIMScheduler(**_scheduler_kwargs(cfg), set_alpha_to_one=True)

    def condition(self, points: torch.Tensor, labels: torch.Tensor, h: torch.Tensor) -> torch.Tensor:
        """points (B,T,N,3), labels (B,T,N), h (B,T,9) -> (B, T*(enc_out+h_out))."""
        b = points.shape[0]
        feat = torch.cat([self.points(points, labels), self.h(h)], dim=-1)
        return feat.reshape(b, -1)

    def flow_embedding_step(self, t: torch.Tensor) -> torch.Tensor:
        """Flow time t in [0, 1] -> the value fed to the step embedding: the noise level
        (1 - t) on the DDPM step scale, so 'more noise' reads the same way for both heads."""
        return (1.0 - t) * self.cfg.diffusion.train_steps

    def loss(
        self,
        points: torch.Tensor,
        labels: torch.Tensor,
        h: torch.Tensor,
        action: torch.Tensor,
        generator: torch.Generator,
        unet_dtype: torch.dtype | None = None,
    ) -> torch.Tensor:
        """The head's training loss on a normalised batch: MSE on the predicted clean chunk (or,
        for `ddim` with prediction_type=epsilon, on the noise). `unet_dtype` runs the U-Net under
        autocast in that dtype (see TrainConfig.unet_precision); None keeps float32."""
        b, dev = action.shape[0], action.device

        def unet(x: torch.Tensor, t: torch.Tensor, c: torch.Tensor) -> torch.Tensor:
            if unet_dtype is None:
                return self.unet(x, t, c)
            with torch.autocast(dev.type, dtype=unet_dtype):
                return self.unet(x, t, c).float()

        cond = self.condition(points, labels, h)
        noise = torch.randn(action.shape, generator=generator, device=generator.device).to(dev)
        if self.cfg.diffusion.head == "flow":
            t = torch.rand(b, generator=generator, device=generator.device).to(dev)
            tb = t[:, None, None]
            noisy = (1.0 - tb) * noise + tb * action
            pred = unet(noisy, self.flow_embedding_step(t), cond)
            return torch.mean((pred - action) ** 2)
        steps = torch.randint(0, self.cfg.diffusion.train_steps, (b,), generator=generator, device=generator.device)
        steps = steps.to(dev)
        noisy = self.train_scheduler.add_noise(action, noise, steps)
        pred = unet(noisy, steps, cond)
        target = action if self.cfg.diffusion.prediction_type == "sample" else noise
        return torch.mean((pred - target) ** 2)

    @torch.no_grad()
    def sample(self, cond: torch.Tensor, generator: torch.Generator, sampler: Sampler | None = None) -> torch.Tensor:
        """Sampling from noise (drawn from `generator`) -> normalised actions (B, H, D).

        `sampler` replaces `self.chain` (same function; e.g. policy/onnx_sampler.py's faster one).
        """
        shape = (cond.shape[0], self.cfg.horizon, self.cfg.action_dim)
        noise = torch.randn(shape, generator=generator, device=generator.device).to(cond.device)
        return (sampler or self.chain)(noise, cond)

    @torch.no_grad()
    def chain(self, noise: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
        """The configured head's sampling chain from given noise (`ddim` or `flow`)."""
        return self.flow(noise, cond) if self.cfg.diffusion.head == "flow" else self.ddim(noise, cond)

    @torch.no_grad()
    def ddim(self, noise: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
        """The DDIM chain (eta = 0) from given noise: a pure function of its inputs, so it exports whole."""
        sched = self.infer_scheduler
        sched.set_timesteps(self.cfg.diffusion.inference_steps)
        films = self.unet.film_table(sched.timesteps.to(cond.device), cond)
        x = noise
        for t, film in zip(sched.timesteps, films, strict=True):
            x = sched.step(self.unet.denoise(x, film), t, x).prev_sample
        return x

    @torch.no_grad()
    def flow(self, noise: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
        """Euler integration of the flow from noise (t = 0) to the chunk (t = 1). Each step moves
        x toward the predicted (clipped) chunk p by dt / (1 - t), so the last step lands on p."""
        steps = self.cfg.diffusion.inference_steps
        times = flow_times(steps)
        films = self.unet.film_table(self.flow_embedding_step(times).to(cond.device), cond)
        x = noise
        for t, film in zip(times.tolist(), films, strict=True):
            pred = self.unet.denoise(x, film)
            if self.cfg.diffusion.clip_sample:
                pred = pred.clamp(-1.0, 1.0)
            w = (1.0 / steps) / (1.0 - t)
            x = x + w * (pred - x)
        return x


def count_parameters(model: nn.Module) -> int:
    return sum(p.numel() for p in model.parameters())
