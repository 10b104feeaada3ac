"""Inference: `Policy.from_checkpoint(dir)`, `reset()`, `act(history) -> action chunk`.

`act` runs the same SGP function as training on each observation, so a deployed policy
sees exactly what it was trained on. Any problem (bad shapes, NaN, an empty cloud, a
non-finite prediction) raises a PolicyError and no action is returned.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np
import torch
from sgdapp.policy import checkpoint as ckpt
from sgdapp.policy.config import MEMORY_FIELDS, ConfigError, PolicyConfig, apply_overrides
from sgdapp.policy.data import in_current_frame
from sgdapp.policy.errors import PolicyError, PolicyInputError
from sgdapp.policy.network.diffusion import PointCloudDiffusionNet, Sampler
from sgdapp.policy.normalizer import Normalizer
from sgdapp.policy.onnx_sampler import onnx_sampler
from sgdapp.policy.sgp import Cloud, observation_cloud, occlusion_memory
from sgdapp.policy.train import resolve_device

Observation = Mapping[str, np.ndarray]
"""One step: depth (H,W) metres, labels (H,W) int or None, K (3,3), T_base_camera (4,4), h (9,).
Treated as immutable: an observation passed again (the same object, as the older step of the
history is) reuses the cloud built for it at the previous call."""


INFERENCE_FIELDS = ("n_action_steps", "action_ensemble", "diffusion.inference_steps",
                    *(f"sgp.{name}" for name in MEMORY_FIELDS))
"""Config fields that only change how a trained network is used, not what it learned. The
occlusion memory's change what the policy sees, but only in frames where an object is hidden:
for demos in which none ever was, the trained network is the same with it on or off."""


class Policy:
    """A trained SGD policy. Not thread-safe; one instance per control loop."""

    def __init__(
        self,
        cfg: PolicyConfig,
        model: PointCloudDiffusionNet,
        normalizer: Normalizer,
        device: torch.device,
        seed: int = 0,
        fast_cpu: bool = True,
    ):
        self.cfg, self.model, self.normalizer, self.device = cfg, model.eval(), normalizer, device
        self.seed = seed
        # On a CPU the batch-1 DDIM chain (ten U-Net calls) runs in ONNX Runtime (see onnx_sampler.py).
        self.sampler: Sampler | None = None
        if fast_cpu and device.type == "cpu":
            self.sampler = onnx_sampler(model, torch.get_num_threads())
        self.reset()

    @classmethod
    def from_checkpoint(
        cls, directory: str | Path, device: str = "auto", ema: bool = True, seed: int = 0, threads: int | None = 1,
        overrides: Sequence[str] = (),
    ) -> Policy:
        """Load a checkpoint folder (EMA weights by default). Raises CheckpointError.

        On a CPU, `threads` sets torch's (process-wide) thread count: batch-1 inference is
        many small ops, where extra threads cost more than they save (benchmarks/policy.py
        measures it); None leaves it alone.
        """
        cfg = ckpt.load_config(directory)
        if overrides:
            bad = [o for o in overrides if o.partition("=")[0] not in INFERENCE_FIELDS]
            if bad:
                raise ConfigError(f"only {', '.join(INFERENCE_FIELDS)} can change after training, not {bad}")
            apply_overrides(cfg, list(overrides), sections=("diffusion", "sgp"))
            cfg.validate()
        dev = resolve_device(device)
        if dev.type == "cpu" and threads:
            torch.set_num_threads(threads)
        model = PointCloudDiffusionNet(cfg)
        ckpt.load_model_state(model, ckpt.load_weights(directory, ema=ema), str(directory))
        return cls(cfg, model.to(dev), ckpt.load_normalizer(directory, cfg), dev, seed)

    @property
    def action_names(self) -> tuple[str, ...]:
        return ("dx", "dy", "dz", "gripper", "dyaw")[: self.cfg.action_dim]

    def reset(self) -> None:
        """Start of an episode: the same seed gives the same actions for the same observations."""
        self.rng = np.random.default_rng(self.seed)
        self.gen = torch.Generator().manual_seed(self.seed)
        self._clouds: dict[int, tuple[Observation, Cloud]] = {}
        self.memory = occlusion_memory(self.cfg.sgp)
        """The episode's object permanence (None unless `sgp.remember_occluded`)."""
        self.last_clouds: list[Cloud] = []
        """The clouds of the last `clouds` call (oldest first): what the policy saw, for logs
        and viewers, without building them again."""
        self.last_horizon: np.ndarray | None = None
        """The whole horizon of the last `predict` (H, action_dim), base frame; `act` returns
        only its first n_action_steps, a viewer wants all of it."""
        self._recent: deque[np.ndarray] = deque(maxlen=self.cfg.horizon)
        """The horizons of the last calls, newest last (for `action_ensemble`)."""

    def clouds(self, history: Sequence[Observation]) -> list[Cloud]:
        """SGP clouds of the last n_obs observations, the oldest repeated to pad a short history."""
        if not history:
            raise PolicyInputError("act() needs at least one observation")
        hist = list(history)[-self.cfg.n_obs_steps :]
        hist = [hist[0]] * (self.cfg.n_obs_steps - len(hist)) + hist
        # Each observation's cloud is built once, as in training (one cloud per recorded frame):
        # the older step of the history is the object passed as the newest one at the last call.
        built: dict[int, tuple[Observation, Cloud]] = {}
        out = []
        for obs in hist:
            hit = built.get(id(obs)) or self._clouds.get(id(obs))
            if hit is None or hit[0] is not obs:
                missing = [k for k in ("depth", "K", "T_base_camera", "h") if obs.get(k) is None]
                if missing:
                    raise PolicyInputError(f"observation lacks {missing}")
                hit = (obs, observation_cloud(obs["depth"], obs.get("labels"), obs["K"], obs["T_base_camera"],
                                              obs["h"], self.cfg.sgp, self.rng, self.memory))
            built[id(obs)] = hit
            out.append(hit[1])
        self._clouds = built  # holds the observations, so their ids stay theirs
        self.last_clouds = out
        return out

    @torch.no_grad()
    def condition(self, history: Sequence[Observation]) -> torch.Tensor:
        """The vector the diffusion head is conditioned on (1, cond_dim), from the clouds of
        `history` (kept in `last_clouds`)."""
        clouds = self.clouds(history)
        dev = self.device
        pts = torch.from_numpy(np.stack([c.points for c in clouds]))[None]
        lab = torch.from_numpy(np.stack([c.labels for c in clouds]))[None].to(dev)
        h = torch.from_numpy(np.stack([c.h for c in clouds]))[None]
        if self.cfg.history_frame == "current":
            rot = torch.from_numpy(np.stack([c.rotation for c in clouds]).astype(np.float32))[None]
            org = torch.from_numpy(np.stack([c.origin for c in clouds]).astype(np.float32))[None]
            pts, h = in_current_frame(pts, h, rot, org)
        pts = pts.to(dev)
        h = self.normalizer.h.normalize(h.to(dev))
        return self.model.condition(pts, lab, h)

    @torch.no_grad()
    def predict(self, history: Sequence[Observation]) -> np.ndarray:
        """The whole predicted horizon (H, action_dim), base frame: [dx, dy, dz, gripper, (dyaw)]."""
        cond = self.condition(history)
        clouds = self.last_clouds
        act = self.normalizer.action.unnormalize(self.model.sample(cond, self.gen, self.sampler))[0].cpu().numpy()
        act = act.astype(np.float64)
        act[:, :3] = act[:, :3] @ clouds[-1].rotation.T.astype(np.float64)  # reference -> base frame
        if not np.all(np.isfinite(act)):
            raise PolicyError("the policy produced a non-finite action; refusing to act")
        act[:, 3] = np.clip(act[:, 3], 0.0, 1.0)
        self.last_horizon = act
        return act

    def act(self, history: Sequence[Observation]) -> np.ndarray:
        """The actions to execute now: the first n_action_steps of the horizon, (n, action_dim),
        or with `action_ensemble` the one action the recent chunks agree on for this step."""
        horizon = self.predict(history)
        if self.cfg.action_ensemble == "off":
            return horizon[: self.cfg.n_action_steps]
        self._recent.append(horizon)
        return ensemble_action(list(self._recent), self.cfg.action_ensemble)[None]


def ensemble_action(horizons: Sequence[np.ndarray], mode: str) -> np.ndarray:
    """The action for the current step from the horizons of consecutive calls (oldest first, one
    call per step): the call made `age` steps ago predicted this step at its row `age`."""
    newest = horizons[-1]
    rows = np.stack([h[len(horizons) - 1 - i] for i, h in enumerate(horizons)])
    out = newest[0].copy()
    if mode == "all":
        out = rows.mean(axis=0)
    elif mode == "gripper":
        out[3] = rows[:, 3].mean()
    else:
        raise PolicyError(f"unknown action_ensemble {mode!r}")
    return out
