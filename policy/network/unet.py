"""FiLM-conditioned 1-D temporal U-Net over the action sequence (the DP3/Diffusion Policy shape).

Its depth is len(down_dims): each level but the last halves the horizon, so a horizon of 4
with two levels runs at lengths 4 and 2. Three levels would reach length 1, where torch's CPU
convolutions are slow and a kernel sees almost only padding.
"""

from __future__ import annotations

import itertools
import math

import torch
from torch import nn


class Conv1d(nn.Conv1d):
    """nn.Conv1d whose no-grad forward is one matmul over stacked shifted inputs.

    At batch 1 (inference) torch's CPU conv falls back to a slow generic kernel that costs
    ~0.3 ms per call on these tiny lengths; the matmul form is several times faster. Training
    keeps the regular conv (as fast or faster with a batch). Same weights, same function.
    """

    _mm: tuple[int, int, torch.Tensor] | None = None

    def _matrix(self) -> torch.Tensor:
        """The weight as (out, k*in), cached until the weight changes (its version counter)."""
        key = (self.weight._version, self.weight.data_ptr())
        if self._mm is None or self._mm[:2] != key:
            w = self.weight.detach().permute(0, 2, 1).reshape(self.out_channels, -1).contiguous()
            self._mm = (*key, w)
        return self._mm[2]

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if torch.is_grad_enabled() or torch.onnx.is_in_onnx_export():  # an exported graph keeps the Conv op
            return super().forward(x)
        k, s, p = self.kernel_size[0], self.stride[0], self.padding[0]
        b, n_out = x.shape[0], (x.shape[-1] + 2 * p - k) // s + 1
        xp = nn.functional.pad(x, (p, p)) if p else x
        cols = torch.cat([xp[..., i : i + (n_out - 1) * s + 1 : s] for i in range(k)], dim=1)
        rows = cols.transpose(1, 2).reshape(b * n_out, -1)
        w = self._matrix()
        out = torch.addmm(self.bias, rows, w.t()) if self.bias is not None else rows @ w.t()
        return out.view(b, n_out, -1).transpose(1, 2)


class StepEmbedding(nn.Module):
    """Sinusoidal diffusion-step embedding followed by a small MLP."""

    def __init__(self, dim: int):
        super().__init__()
        self.dim = dim
        self.mlp = nn.Sequential(nn.Linear(dim, dim * 4), nn.Mish(), nn.Linear(dim * 4, dim))

    def forward(self, t: torch.Tensor) -> torch.Tensor:
        half = self.dim // 2
        freqs = torch.exp(torch.arange(half, device=t.device, dtype=torch.float32) * (-math.log(10000.0) / (half - 1)))
        args = t.float()[:, None] * freqs[None, :]
        return self.mlp(torch.cat([args.sin(), args.cos()], dim=-1))


class ConvBlock(nn.Module):
    """Conv1d -> GroupNorm -> Mish."""

    def __init__(self, cin: int, cout: int, kernel: int, groups: int):
        super().__init__()
        self.conv = Conv1d(cin, cout, kernel, padding=kernel // 2)
        self.norm = nn.GroupNorm(groups, cout)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return nn.functional.mish(self.norm(self.conv(x)))


class FiLMResBlock(nn.Module):
    """Two conv blocks; the condition sets a per-channel scale and bias after the first."""

    def __init__(self, cin: int, cout: int, cond_dim: int, kernel: int, groups: int):
        super().__init__()
        self.block1 = ConvBlock(cin, cout, kernel, groups)
        self.block2 = ConvBlock(cout, cout, kernel, groups)
        self.film = nn.Sequential(nn.Mish(), nn.Linear(cond_dim, cout * 2))
        self.skip = Conv1d(cin, cout, 1) if cin != cout else nn.Identity()
        self.cout = cout

    def forward(self, x: torch.Tensor, film: torch.Tensor) -> torch.Tensor:
        """`film` is this block's `self.film(condition)`, (B, 2 * cout): see TemporalUNet.films."""
        y = self.block1(x)
        scale, bias = film.unsqueeze(-1).chunk(2, dim=1)
        y = self.block2(y * scale + bias)
        return y + self.skip(x)


class TemporalUNet(nn.Module):
    """Denoiser: noisy action sequence (B, H, D), step (B,), condition (B, C) -> (B, H, D)."""

    def __init__(
        self,
        action_dim: int,
        cond_dim: int,
        down_dims: tuple[int, ...],
        kernel: int = 3,
        groups: int = 8,
        step_dim: int = 128,
    ):
        super().__init__()
        self.step = StepEmbedding(step_dim)
        cdim = cond_dim + step_dim
        dims = (action_dim, *down_dims)
        pairs = list(itertools.pairwise(dims))
        self.down = nn.ModuleList()
        for i, (a, b) in enumerate(pairs):
            last = i == len(pairs) - 1
            self.down.append(
                nn.ModuleList(
                    [
                        FiLMResBlock(a, b, cdim, kernel, groups),
                        FiLMResBlock(b, b, cdim, kernel, groups),
                        nn.Identity() if last else Conv1d(b, b, 3, stride=2, padding=1),
                    ]
                )
            )
        mid = down_dims[-1]
        self.mid = nn.ModuleList([FiLMResBlock(mid, mid, cdim, kernel, groups) for _ in range(2)])
        self.up = nn.ModuleList()
        for a, b in reversed(pairs[1:]):
            self.up.append(
                nn.ModuleList(
                    [
                        FiLMResBlock(b * 2, a, cdim, kernel, groups),
                        FiLMResBlock(a, a, cdim, kernel, groups),
                        nn.ConvTranspose1d(a, a, 4, stride=2, padding=1),
                    ]
                )
            )
        d0 = down_dims[0]
        self.final = nn.Sequential(ConvBlock(d0, d0, kernel, groups), Conv1d(d0, action_dim, 1))

    def res_blocks(self) -> list[FiLMResBlock]:
        """Every FiLM block in the order `denoise` runs them."""
        blocks: list[FiLMResBlock] = []
        for res1, res2, _ in self.down:
            blocks += [res1, res2]
        blocks += list(self.mid)
        for res1, res2, _ in self.up:
            blocks += [res1, res2]
        return blocks

    def films(self, t: torch.Tensor, cond: torch.Tensor) -> list[torch.Tensor]:
        """Each block's FiLM scale and bias for diffusion steps t (B,) and condition (B, C)."""
        c = torch.cat([self.step(t), cond], dim=-1)
        return [block.film(c) for block in self.res_blocks()]

    def film_table(self, timesteps: torch.Tensor, cond: torch.Tensor) -> list[list[torch.Tensor]]:
        """`films(t, cond)` for every t of a sampler's schedule (S,) and one condition (B, C).

        The FiLM input is Mish of [step embedding, condition], and Mish is elementwise, so each
        block's linear layer splits into a step part and a condition part: one small matmul per
        block for all S steps instead of S full ones. At batch 1 these weights are about a third
        of what a denoising call reads from memory, so the sampling loop gets that much cheaper.
        """
        s = nn.functional.mish(self.step(timesteps))  # (S, step_dim)
        mc = nn.functional.mish(cond)  # (B, C)
        d = s.shape[-1]
        per_block = []
        for block in self.res_blocks():
            lin = block.film[1]
            step_part = s @ lin.weight[:, :d].t()  # (S, 2 cout)
            cond_part = torch.addmm(lin.bias, mc, lin.weight[:, d:].t())  # (B, 2 cout)
            per_block.append(step_part[:, None, :] + cond_part[None])
        return [[f[i] for f in per_block] for i in range(len(timesteps))]

    def denoise(self, x: torch.Tensor, films: list[torch.Tensor]) -> torch.Tensor:
        """The U-Net on (B, H, D) with precomputed FiLM parameters (from `films` or `film_table`)."""
        f = iter(films)
        x = x.transpose(1, 2)
        skips = []
        for res1, res2, down in self.down:
            x = res2(res1(x, next(f)), next(f))
            skips.append(x)
            x = down(x)
        for block in self.mid:
            x = block(x, next(f))
        for res1, res2, up in self.up:
            x = torch.cat([x, skips.pop()], dim=1)
            x = up(res2(res1(x, next(f)), next(f)))
        return self.final(x).transpose(1, 2)

    def forward(self, x: torch.Tensor, t: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
        return self.denoise(x, self.films(t, cond))
