"""Observation encoders: the DP3-style point encoder with a label channel, and the MLP for h.

The per-point MLP is written as plain matmuls over (clouds, points, channels), which is the
fastest layout for torch on a CPU; the one-hot label feature of the first layer is an
embedding lookup added to the xyz projection (the same function as a linear layer over
[xyz, one-hot], without the one-hot matmul).

Training uses an exact shortcut for the max-pool: the pooled feature depends only on the
points that win at least one channel (typically under 10% of them), and the per-point MLP
has no interaction between points. So one pass over all points, outside autograd, computes
the pooled feature and keeps each layer's values for the winning points only; backward runs
the MLP's gradient on those rows alone (`_PooledMLP`). Output and gradients are those of the
full computation, with no second forward pass, and every tensor stays chunk-sized: at 256
clouds of 512 points a step's encoder went from 0.52 to ~0.3 s of CPU.
"""

from __future__ import annotations

import itertools
from typing import Any, cast

import torch
from torch import nn
from torch.autograd.function import once_differentiable

_aten = torch.ops.aten


def _rows(t: torch.Tensor, rows: torch.Tensor) -> torch.Tensor:
    """Rows `rows` of t's (cloud, point) grid, (c, N, ...) -> (R, ...)."""
    return t.flatten(0, 1).index_select(0, rows)


class _PooledMLP(torch.autograd.Function):
    """relu(max over points of the per-point MLP): (M, N, 3), (M, N) -> (M, C), backward through the winners only.

    Forward runs the MLP (`PointEncoder.layer_values`) chunk by chunk outside autograd and keeps,
    for the points that reach some channel's max, each layer's input to its norm, the norm's
    statistics and its output. Backward is those layers' own gradients on those rows: torch's
    LayerNorm and ReLU backward kernels, and matmuls for the linear layers. A channel's gradient
    goes to every point that ties at its max, split evenly, as the gradient of `amax` does.
    """

    @staticmethod
    def forward(ctx: Any, enc: PointEncoder, points: torch.Tensor, labels: torch.Tensor, *params: torch.Tensor):
        pooled, saved = [], []
        for s in range(0, labels.shape[0], enc.chunk):
            p, lab = points[s : s + enc.chunk], labels[s : s + enc.chunk]
            zs, stats, outs = enc.layer_values(p, lab)
            y = outs[-1]  # (c, N, C): the last layer before its ReLU
            mx = y.amax(dim=1)
            # A point wins a channel where it equals that channel's max (y - max is exactly 0
            # there): 15x cheaper than argmax over the point axis on a CPU, ties included.
            hits = (y - mx.unsqueeze(1)).amax(dim=2) == 0  # (c, N)
            rows = hits.flatten().nonzero().squeeze(1)  # the winners, in (cloud, point) order
            cloud = rows // hits.shape[1]
            win = _rows(y, rows) == mx[cloud]  # (R, C): the channels each winner holds
            ties = torch.zeros_like(mx).index_add_(0, cloud, win.to(mx.dtype))
            saved.append((
                s, _rows(p, rows), _rows(lab, rows), cloud, win, ties, mx,
                [_rows(z, rows) for z in zs],
                [None if st is None else (_rows(st[0], rows), _rows(st[1], rows)) for st in stats],
                [_rows(o, rows) for o in outs[:-1]],
            ))  # fmt: skip
            pooled.append(mx)
        ctx.enc, ctx.saved = enc, saved
        ctx.mark_non_differentiable(points, labels)
        return torch.relu(torch.cat(pooled))

    @staticmethod
    @once_differentiable
    def backward(ctx: Any, grad: torch.Tensor):
        enc: PointEncoder = ctx.enc
        linears = [enc.xyz, *enc.layers]
        g_w = [torch.zeros_like(lin.weight) for lin in linears]
        g_b = [torch.zeros_like(lin.bias) for lin in linears]
        g_norm = [[torch.zeros_like(q) for q in norm.parameters()] for norm in enc.norms]
        g_label = torch.zeros_like(enc.label.weight)
        for s, p, lab, cloud, win, ties, mx, zs, stats, outs in ctx.saved:
            share = torch.where(mx > 0, grad[s : s + len(mx)] / ties, 0.0)  # ReLU after the max: 0 where <= 0
            dy = win.to(grad.dtype) * share[cloud]
            for i in range(len(zs) - 1, -1, -1):
                norm, st = enc.norms[i], stats[i]
                if st is None:
                    dz = dy
                else:
                    dz, dgamma, dbeta = _aten.native_layer_norm_backward(
                        dy, zs[i], norm.normalized_shape, st[0], st[1], norm.weight, norm.bias, [True, True, True])
                    g_norm[i][0].add_(dgamma)
                    g_norm[i][1].add_(dbeta)
                g_w[i].addmm_(dz.t(), p if i == 0 else torch.relu(outs[i - 1]))
                g_b[i].add_(dz.sum(0))
                if i == 0:
                    g_label.index_add_(0, lab, dz)
                else:
                    dy = _aten.threshold_backward(dz @ linears[i].weight, outs[i - 1], 0)
        ctx.saved = None
        grads = [g_w[0], g_b[0], g_label]
        for i, gn in enumerate(g_norm):  # the order of PointEncoder.mlp_params
            grads += gn + ([g_w[i + 1], g_b[i + 1]] if i + 1 < len(linears) else [])
        return (None, None, None, *grads)


class PointEncoder(nn.Module):
    """Per-point MLP (with LayerNorm) -> max-pool over points -> linear -> LayerNorm."""

    def __init__(self, n_categories: int, dims: tuple[int, ...], out_dim: int, layernorm: bool = True,
                 point_scale: float = 1.0, point_radius: float = 0.0):
        super().__init__()
        self.point_scale = float(point_scale)
        self.point_radius = float(point_radius)
        self.xyz = nn.Linear(3, dims[0])
        self.label = nn.Embedding(n_categories, dims[0])
        nn.init.normal_(self.label.weight, std=0.5)
        self.norms = nn.ModuleList([nn.LayerNorm(d) if layernorm else nn.Identity() for d in dims])
        self.layers = nn.ModuleList([nn.Linear(a, b) for a, b in itertools.pairwise(dims)])
        self.project = nn.Linear(dims[-1], out_dim)
        self.out_norm = nn.LayerNorm(out_dim)

    chunk: int = 8
    """Clouds per chunk of the training pass: keeps activations in cache instead of RAM."""

    def per_point(self, points: torch.Tensor, labels: torch.Tensor, last_relu: bool = True) -> torch.Tensor:
        """The per-point MLP: (M, N, 3), (M, N) -> (M, N, C).

        ReLU is in place (LayerNorm saves its input, not its output, for backward). Without
        `last_relu` the result has the same argmax wherever the max is positive; where it is
        not, the pooled ReLU is 0 and its gradient 0 whichever point wins.
        """
        first = torch.addmm(self.label(labels).flatten(0, -2), points.flatten(0, -2), self.xyz.weight.t())
        x = torch.relu_(self.norms[0](first.add_(self.xyz.bias).view(*labels.shape, -1)))
        for i, (layer, norm) in enumerate(zip(self.layers, self.norms[1:], strict=True)):
            x = norm(layer(x))
            if last_relu or i < len(self.layers) - 1:
                x = torch.relu_(x)
        return x

    def layer_values(
        self, points: torch.Tensor, labels: torch.Tensor
    ) -> tuple[list[torch.Tensor], list[tuple[torch.Tensor, torch.Tensor] | None], list[torch.Tensor]]:
        """`per_point` without its last ReLU, keeping every layer's values: the norms' inputs,
        their (mean, rstd) (None without LayerNorm), and their outputs (before each ReLU)."""
        first = torch.addmm(self.label(labels).flatten(0, -2), points.flatten(0, -2), self.xyz.weight.t())
        z = first.add_(self.xyz.bias).view(*labels.shape, -1)
        zs: list[torch.Tensor] = []
        stats: list[tuple[torch.Tensor, torch.Tensor] | None] = []
        outs: list[torch.Tensor] = []
        for i, norm in enumerate(self.norms):
            if i > 0:
                layer = cast(nn.Linear, self.layers[i - 1])
                z = nn.functional.linear(torch.relu(outs[-1]), layer.weight, layer.bias)
            if isinstance(norm, nn.LayerNorm):
                y, mean, rstd = _aten.native_layer_norm(z, norm.normalized_shape, norm.weight, norm.bias, norm.eps)
                stats.append((mean, rstd))
            else:
                y = z
                stats.append(None)
            zs.append(z)
            outs.append(y)
        return zs, stats, outs

    def mlp_params(self) -> list[torch.Tensor]:
        """The per-point MLP's parameters in `_PooledMLP`'s gradient order."""
        out: list[torch.Tensor] = [self.xyz.weight, self.xyz.bias, self.label.weight]
        for i, norm in enumerate(self.norms):
            out += list(norm.parameters())
            if i < len(self.layers):
                layer = cast(nn.Linear, self.layers[i])
                out += [layer.weight, layer.bias]
        return out

    def scaled(self, points: torch.Tensor) -> torch.Tensor:
        """The points as the first layer sees them: x `point_scale`, and with a `point_radius` R
        the gain falls off with distance r from the origin as 1 / (1 + r / R), so a point far from
        the gripper enters at most `point_scale` x R from it, in the same direction (r' grows with r)."""
        if self.point_radius > 0:
            r = torch.linalg.vector_norm(points, dim=-1, keepdim=True)
            return points * (self.point_scale / (1.0 + r / self.point_radius))
        return points * self.point_scale if self.point_scale != 1.0 else points

    def forward(self, points: torch.Tensor, labels: torch.Tensor) -> torch.Tensor:
        """points (..., N, 3) float, labels (..., N) long -> (..., out_dim)."""
        lead, n = points.shape[:-2], points.shape[-2]
        p, lab = points.reshape(-1, n, 3), labels.reshape(-1, n)
        p = self.scaled(p)
        if torch.is_grad_enabled():
            x = _PooledMLP.apply(self, p, lab, *self.mlp_params())
        else:
            x = self.per_point(p, lab).amax(dim=1)
        return self.out_norm(self.project(x)).reshape(*lead, -1)


class HEncoder(nn.Module):
    """The MLP P for the 9-D gripper pose h (9-64-64 in the paper)."""

    def __init__(self, in_dim: int, dims: tuple[int, ...]):
        super().__init__()
        layers: list[nn.Module] = []
        prev = in_dim
        for i, d in enumerate(dims):
            layers.append(nn.Linear(prev, d))
            if i < len(dims) - 1:
                layers.append(nn.ReLU())
            prev = d
        self.net = nn.Sequential(*layers)

    def forward(self, h: torch.Tensor) -> torch.Tensor:
        return self.net(h)
