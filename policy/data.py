"""Episodes (arrays) -> per-frame SGP clouds -> training samples of the policy.

The per-frame clouds are the expensive part and depend only on the SGP settings, so they
are computed once and can be cached on disk (`save_frames`/`load_frames`, plain .npz without
pickle). Samples pair n_obs observation indices with a horizon of actions expressed in the
reference frame of the current observation.
"""

from __future__ import annotations

import hashlib
import json
import os
import tempfile
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch
from sgdapp.policy.augment import apply_transform, yaw_rotations
from sgdapp.policy.config import MEMORY_FIELDS, AugmentConfig, PolicyConfig, SGPConfig
from sgdapp.policy.errors import EmptyCloudError, PolicyInputError
from sgdapp.policy.normalizer import MinMax, Normalizer
from sgdapp.policy.sgp import observation_cloud, occlusion_memory

CACHE_VERSION = 2  # 2: Frames.origin

EPISODE_KEYS = ("depth", "K", "T_base_camera", "h", "action")
"""Required keys of one episode's arrays (the recorder's `load_arrays` contract); `labels`
and `delta_yaw` are optional."""


@dataclass
class Frames:
    """Per-frame SGP results of all episodes, concatenated in time order."""

    points: np.ndarray  # (F, N, 3) float32, reference frame
    labels: np.ndarray  # (F, N) uint8 category
    h: np.ndarray  # (F, 9) float32, reference frame
    rotation: np.ndarray  # (F, 3, 3) float32, base-from-reference
    origin: np.ndarray  # (F, 3) float32, the reference frame's origin in the base frame
    action: np.ndarray  # (F, D) float32, base frame: [dx, dy, dz, gripper, (dyaw)]
    episode_start: np.ndarray  # (E + 1,) int64 offsets into F

    @property
    def n_episodes(self) -> int:
        return len(self.episode_start) - 1


def _episode_actions(ep: Mapping[str, np.ndarray], use_delta_yaw: bool) -> np.ndarray:
    a = np.asarray(ep["action"], np.float32)
    if a.ndim != 2 or a.shape[1] != 4:
        raise PolicyInputError(f"action must be (T, 4) [dx, dy, dz, gripper], got {a.shape}")
    if use_delta_yaw:
        if ep.get("delta_yaw") is None:
            raise PolicyInputError("the config uses delta yaw but an episode has no delta_yaw array")
        a = np.concatenate([a, np.asarray(ep["delta_yaw"], np.float32).reshape(-1, 1)], axis=1)
    return a


def check_episode(ep: Mapping[str, np.ndarray], index: int) -> int:
    """Validate one episode's arrays; returns its length T."""
    missing = [k for k in EPISODE_KEYS if k not in ep or ep[k] is None]
    if missing:
        raise PolicyInputError(f"episode {index} lacks arrays {missing}")
    T = len(ep["h"])
    if T == 0:
        raise PolicyInputError(f"episode {index} has no frames")
    shapes = {"depth": np.shape(ep["depth"])[0], "T_base_camera": np.shape(ep["T_base_camera"])[0],
              "action": np.shape(ep["action"])[0]}
    if ep.get("labels") is not None:
        shapes["labels"] = np.shape(ep["labels"])[0]
    bad = {k: v for k, v in shapes.items() if v != T}
    if bad:
        raise PolicyInputError(f"episode {index}: arrays disagree on the number of frames ({T} h vs {bad})")
    for key in ("h", "action"):
        if not np.all(np.isfinite(ep[key])):
            raise PolicyInputError(f"episode {index}: {key} contains NaN or inf")
    return T


def build_frames(
    episodes: Iterable[Mapping[str, np.ndarray]],
    cfg: PolicyConfig,
    seed: int = 0,
    progress: Callable[[int, int], None] | None = None,
) -> Frames:
    """Run SGP on every frame of every episode (deterministic for a seed).

    `episodes` may be a lazy iterable, so a loader can decode one episode at a time; the
    progress callback gets (episodes done, frames done). With `augment.cloud_draws` = D each
    episode comes out D times in a row, each copy with its own draw of the point sample.
    """
    rng = np.random.default_rng(seed)
    pts, labs, hs, rots, origins, acts, starts = [], [], [], [], [], [], [0]
    for e, ep in enumerate(episodes):
        T = check_episode(ep, e)
        actions = _episode_actions(ep, cfg.use_delta_yaw)
        labels = ep.get("labels")
        K = np.asarray(ep["K"])
        for _ in range(cfg.augment.cloud_draws):  # each draw of the episode is an episode of its own
            acts.append(actions)
            memory = occlusion_memory(cfg.sgp)  # frames in time order, as a rollout sees them
            for t in range(T):
                try:
                    c = observation_cloud(
                        ep["depth"][t], None if labels is None else labels[t], K, ep["T_base_camera"][t],
                        ep["h"][t], cfg.sgp, rng, memory,
                    )
                except EmptyCloudError as exc:
                    raise EmptyCloudError(f"episode {e}, frame {t}: {exc}") from exc
                except PolicyInputError as exc:
                    raise PolicyInputError(f"episode {e}, frame {t}: {exc}") from exc
                pts.append(c.points)
                labs.append(c.labels.astype(np.uint8))
                hs.append(c.h)
                rots.append(c.rotation)
                origins.append(c.origin)
            starts.append(starts[-1] + T)
        if progress is not None:
            progress(e + 1, starts[-1])
    if len(starts) == 1:
        raise PolicyInputError("no episodes to train on")
    return Frames(
        np.stack(pts), np.stack(labs), np.stack(hs), np.stack(rots), np.stack(origins).astype(np.float32),
        np.concatenate(acts), np.asarray(starts, np.int64),
    )


@dataclass
class Samples:
    """Index tables of training samples: which frames are observed, which actions follow."""

    obs_index: np.ndarray  # (S, n_obs) frame indices, the current one last
    action: np.ndarray  # (S, H, D) float32 in the reference frame of the current observation


def make_samples(frames: Frames, cfg: PolicyConfig) -> Samples:
    """One sample per frame. Observations before the episode start repeat the first frame;
    actions past its end are zero motion holding the last gripper command."""
    obs, act = [], []
    for e in range(frames.n_episodes):
        s, end = int(frames.episode_start[e]), int(frames.episode_start[e + 1])
        a = frames.action[s:end]
        pad = np.zeros((cfg.horizon, a.shape[1]), np.float32)
        pad[:, 3] = a[-1, 3]
        a = np.concatenate([a, pad])
        for t in range(end - s):
            obs.append([s + max(t - k, 0) for k in reversed(range(cfg.n_obs_steps))])
            window = a[t : t + cfg.horizon].copy()
            R = frames.rotation[s + t]
            window[:, :3] = window[:, :3] @ R  # base -> reference frame: R^T a
            act.append(window)
    return Samples(np.asarray(obs, np.int64), np.stack(act).astype(np.float32))


def in_current_frame(
    points: torch.Tensor, h: torch.Tensor, rotation: torch.Tensor, origin: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """Re-express every observation step in the reference frame of the last (current) one.

    points (B, T, N, 3) and h (B, T, 9) are each in their own step's frame, given by rotation
    (B, T, 3, 3, base-from-reference) and origin (B, T, 3). The current step is left as it is.
    """
    if points.shape[1] < 2:
        return points, h
    R_c, o_c = rotation[:, -1:], origin[:, -1:]
    M = rotation[:, :-1].transpose(-1, -2) @ R_c  # (B, T-1, 3, 3): own reference -> current reference
    t = ((origin[:, :-1] - o_c).unsqueeze(-2) @ R_c)  # (B, T-1, 1, 3)
    old_p = points[:, :-1] @ M + t
    b, steps = h.shape[0], h.shape[1] - 1
    old_h = (h[:, :-1].reshape(b, steps, 3, 3) @ M + t).reshape(b, steps, 9)
    return torch.cat([old_p, points[:, -1:]], 1), torch.cat([old_h, h[:, -1:]], 1)


def fit_normalizer(frames: Frames, samples: Samples, aug: AugmentConfig, n_angles: int = 24,
                   history_frame: str = "own") -> Normalizer:
    """Min-max statistics of h and actions over the data *as augmented*.

    A yaw mixes x and y, so statistics of the raw data would squeeze a push along x into a
    tiny y range; sweeping the yaw range makes [-1, 1] cover what training really sees.
    """
    idx = samples.obs_index
    h = torch.from_numpy(frames.h[idx])  # (S, T, 9)
    if history_frame == "current":  # no clouds needed for statistics of h: an empty point set
        _, h = in_current_frame(torch.zeros(*h.shape[:2], 0, 3), h, torch.from_numpy(frames.rotation[idx]),
                                torch.from_numpy(frames.origin[idx]))
    a = torch.from_numpy(samples.action)
    if aug.yaw:
        lo, hi = aug.yaw_range
        angles = torch.linspace(lo, hi, n_angles)
    else:
        angles = torch.zeros(1)
    hs, acts = [], []
    empty = torch.zeros(h.shape[0], h.shape[1], 0, 3)
    for ang in angles:
        R = yaw_rotations(ang.expand(h.shape[0]))
        _, h2, a2 = apply_transform(empty, h, a, R, h[:, -1, :3])
        hs.append(h2.reshape(-1, 9))
        acts.append(a2.reshape(-1, a.shape[-1]))
    hn = MinMax.fit(torch.cat(hs).numpy())
    if aug.translate > 0:
        hn = MinMax(hn.low - aug.translate, hn.high + aug.translate)
    return Normalizer(hn, MinMax.fit(torch.cat(acts).numpy()))


def cache_key(sgp: SGPConfig, use_delta_yaw: bool, seed: int, episode_ids: Sequence[str], draws: int = 1) -> str:
    """A short hash of everything a cached Frames depends on."""
    sgp_fields = asdict(sgp)
    if not sgp.remember_occluded:  # keeps the keys of caches written before the memory existed
        for name in MEMORY_FIELDS:
            sgp_fields.pop(name)
    what = {"v": CACHE_VERSION, "sgp": sgp_fields, "yaw": use_delta_yaw, "seed": seed, "episodes": list(episode_ids)}
    if draws != 1:  # one draw keeps the keys of caches written before draws existed
        what["draws"] = draws
    blob = json.dumps(what, sort_keys=True)
    return hashlib.sha256(blob.encode()).hexdigest()[:16]


def save_frames(frames: Frames, path: Path) -> None:
    """Write atomically (a crash never leaves a half cache under the final name)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, suffix=".npz.tmp")
    os.close(fd)
    try:
        with open(tmp, "wb") as f:
            np.savez(f, **asdict(frames))
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)


def load_frames(path: Path) -> Frames | None:
    """The cached Frames, or None if missing or unreadable (then it is rebuilt)."""
    try:
        with np.load(path, allow_pickle=False) as z:
            return Frames(**{k: z[k] for k in Frames.__dataclass_fields__})
    except (OSError, KeyError, ValueError):
        return None
