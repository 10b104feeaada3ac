"""Min-max normalisation of h and actions to [-1, 1] (points stay in metres, as in DP3)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

RANGE_EPS = 1e-4
"""A dimension whose range is below this is only centred (e.g. the TCP in its own frame)."""


@dataclass
class MinMax:
    """Per-dimension affine map x -> (x - offset) * scale, fitted so the data spans [-1, 1]."""

    low: np.ndarray
    high: np.ndarray

    @classmethod
    def fit(cls, x: np.ndarray) -> MinMax:
        x = np.asarray(x, np.float64).reshape(-1, np.shape(x)[-1])
        if len(x) == 0:
            raise ValueError("cannot fit a normaliser on no data")
        if not np.all(np.isfinite(x)):
            raise ValueError("data for the normaliser contains NaN or inf")
        return cls(x.min(axis=0).astype(np.float32), x.max(axis=0).astype(np.float32))

    def _affine(self) -> tuple[np.ndarray, np.ndarray]:
        rng = self.high - self.low
        flat = rng < RANGE_EPS
        scale = np.where(flat, 1.0, 2.0 / np.where(flat, 1.0, rng)).astype(np.float32)
        offset = ((self.high + self.low) / 2).astype(np.float32)
        return scale, offset

    def normalize(self, x):
        scale, offset = self._affine()
        if isinstance(x, torch.Tensor):
            return (x - torch.as_tensor(offset, device=x.device)) * torch.as_tensor(scale, device=x.device)
        return (np.asarray(x, np.float32) - offset) * scale

    def unnormalize(self, y):
        scale, offset = self._affine()
        if isinstance(y, torch.Tensor):
            return y / torch.as_tensor(scale, device=y.device) + torch.as_tensor(offset, device=y.device)
        return np.asarray(y, np.float32) / scale + offset


@dataclass
class Normalizer:
    """The normalisers of a policy: h (9) and actions (action_dim)."""

    h: MinMax
    action: MinMax

    def state(self) -> dict[str, np.ndarray]:
        h, a = self.h, self.action
        return {"h.low": h.low, "h.high": h.high, "action.low": a.low, "action.high": a.high}

    @classmethod
    def from_state(cls, state: dict[str, np.ndarray], h_dim: int, action_dim: int) -> Normalizer:
        try:
            h = MinMax(np.asarray(state["h.low"], np.float32), np.asarray(state["h.high"], np.float32))
            a = MinMax(np.asarray(state["action.low"], np.float32), np.asarray(state["action.high"], np.float32))
        except KeyError as exc:
            raise ValueError(f"normaliser statistics lack {exc}") from exc
        if h.low.shape != (h_dim,) or a.low.shape != (action_dim,) or h.high.shape != h.low.shape:
            raise ValueError(
                f"normaliser statistics have shapes h {h.low.shape}, action {a.low.shape}; "
                f"the config expects ({h_dim},) and ({action_dim},)"
            )
        return cls(h, a)
