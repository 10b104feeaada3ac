"""Observation encoders: the DP3-style point encoder with a label channel, and the MLP for h.

The per-point MLP is written as plain matmuls over (clouds, points, channels), which is the
fastest layout for torch on a CPU; the one-hot label feature of the first layer is an
embedding lookup added to the xyz projection (the same function as a linear layer over
[xyz, one-hot], without the one-hot matmul).

Training uses an exact shortcut for the max-pool: the pooled feature depends only on the
points that win at least one channel (typically under 10% of them), and the per-point MLP
has no interaction between points. So a no-grad pass over all points finds the winners, and
only those are run again with autograd. Output and gradients are those of the full
computation; backward, which was most of a step, becomes almost free.
"""

from __future__ import annotations

import itertools

import torch
from torch import nn


class PointEncoder(nn.Module):
    """Per-point MLP (with LayerNorm) -> max-pool over points -> linear -> LayerNorm."""

    def __init__(self, n_categories: int, dims: tuple[int, ...], out_dim: int, layernorm: bool = True):
        super().__init__()
        self.xyz = nn.Linear(3, dims[0])
        self.label = nn.Embedding(n_categories, dims[0])
        nn.init.normal_(self.label.weight, std=0.5)
        self.norms = nn.ModuleList([nn.LayerNorm(d) if layernorm else nn.Identity() for d in dims])
        self.layers = nn.ModuleList([nn.Linear(a, b) for a, b in itertools.pairwise(dims)])
        self.project = nn.Linear(dims[-1], out_dim)
        self.out_norm = nn.LayerNorm(out_dim)

    chunk: int = 8
    """Clouds per chunk in the no-grad pass: keeps activations in cache instead of RAM."""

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

    @torch.no_grad()
    def winners(self, points: torch.Tensor, labels: torch.Tensor) -> torch.Tensor:
        """Indices (M, K) of points that reach the max of some channel, padded with other points."""
        m, n = labels.shape
        hits = torch.zeros(m, n, dtype=torch.bool, device=points.device)
        for s in range(0, m, self.chunk):
            x = self.per_point(points[s : s + self.chunk], labels[s : s + self.chunk], False)
            # A point wins a channel where it equals that channel's max (x - max is exactly 0
            # there): 15x cheaper than argmax over the point axis on a CPU, ties included.
            hits[s : s + self.chunk] = (x - x.amax(dim=1, keepdim=True)).amax(dim=2) == 0
        k = int(hits.sum(dim=1).max())
        # Stable sort puts winners first (in index order), so the selection is deterministic.
        return torch.sort(hits.to(torch.uint8), dim=1, descending=True, stable=True).indices[:, :k]

    def forward(self, points: torch.Tensor, labels: torch.Tensor) -> torch.Tensor:
        """points (..., N, 3) float, labels (..., N) long -> (..., out_dim)."""
        lead, n = points.shape[:-2], points.shape[-2]
        p, lab = points.reshape(-1, n, 3), labels.reshape(-1, n)
        if torch.is_grad_enabled():
            idx = self.winners(p, lab)
            p = torch.gather(p, 1, idx.unsqueeze(-1).expand(-1, -1, 3))
            lab = torch.gather(lab, 1, idx)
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
