"""Does the policy see the object it is about to grasp? Sensitivity of a checkpoint at the grasp.

    .venv-mw/bin/python scripts/metaworld_sensitivity.py --ckpt CKPT --task pick-place-wall [--episodes 6]

For each evaluation seed (the scenes of `sgdapp metaworld eval --seed S`), MetaWorld's scripted
expert drives the hand to where a grasp begins: within 1.5 cm of the object sideways and less than
`--above` metres over it. There the object is moved sideways by 1 and 2 cm, in x and in y, in the
previous frame and the current one alike (so the observed motion stays the expert's), and the
script prints, per scene:

- `shift1` / `shift2`: how far the policy's conditioning vector (point encoder + h) moves when the
  object moves 1 / 2 cm (mean over x and y);
- `resample`: how far it moves for the same two frames when only the draw of SGP's point sample
  changes (another `Policy` seed). A policy cannot correct an offset whose signal is below this;
- `step`: how far it moves over one expert step;
- `gain` and `expert_gain`: the slope of the first predicted sideways action against the object's
  offset (m of action per m of offset). MetaWorld's expert is a P-controller (0.1 at action scale
  0.01); a policy whose gain is a small fraction of that will not correct a grasp that starts off
  centre, and drops or misses the object however well it approaches.
"""

from __future__ import annotations

import argparse
import dataclasses
from collections.abc import Sequence

import numpy as np
from sgdapp.app.provenance import trained_view
from sgdapp.app.seeds import eval_seeds
from sgdapp.policy.inference import Policy
from sgdapp.sim.metaworld.env import MetaWorldEnv, view_config

OFFSETS = (-0.02, -0.01, 0.0, 0.01, 0.02)


@dataclasses.dataclass
class SimState:
    qpos: np.ndarray
    qvel: np.ndarray


def save(env: MetaWorldEnv) -> SimState:
    return SimState(env.data.qpos.copy(), env.data.qvel.copy())


def restore(env: MetaWorldEnv, s: SimState) -> None:
    import mujoco

    env.data.qpos[:], env.data.qvel[:] = s.qpos, s.qvel
    mujoco.mj_forward(env.model, env.data)
    env._raw_obs = env.env._get_obs()  # the expert reads MetaWorld's own observation


def grasp_start(env: MetaWorldEnv, seed: int, above: float) -> tuple[SimState, SimState] | None:
    """The states one expert step before and at the first step where the hand is within 1.5 cm of
    the object sideways and less than `above` over it; None if the expert never gets there."""
    env.reset(seed)
    cur = save(env)
    while not env.done:
        prev = cur
        env.step(env.expert_action())
        cur = save(env)
        tcp, obj = env.tcp()[:3, 3], env.object_pos()
        if np.linalg.norm(tcp[:2] - obj[:2]) < 0.015 and tcp[2] - obj[2] < above:
            return prev, cur
    return None


def observation(env: MetaWorldEnv, state: SimState, offset: np.ndarray) -> dict:
    """The observation at `state` with the object moved by `offset` (world frame)."""
    import mujoco

    restore(env, state)
    if np.any(offset):
        env.env._set_obj_xyz(env.object_pos() + offset)
        mujoco.mj_forward(env.model, env.data)
        env._raw_obs = env.env._get_obs()
    o = env.observe()
    return {"depth": o.depth, "labels": o.labels, "K": o.K, "T_base_camera": o.T_base_camera, "h": o.h}


def conditioning(policy: Policy, history: Sequence[dict], seed: int = 0) -> np.ndarray:
    """The vector the diffusion head is conditioned on, for a fresh draw of the point sample."""
    policy.seed = seed
    policy.reset()
    return policy.condition(history)[0].cpu().numpy().ravel()


def first_action(policy: Policy, history: Sequence[dict]) -> np.ndarray:
    policy.seed = 0
    policy.reset()
    return policy.predict(history)[0, :3]


def probe_scene(env: MetaWorldEnv, policy: Policy, seed: int, above: float) -> dict | None:
    """One scene's figures (see the module docstring)."""
    states = grasp_start(env, seed, above)
    if states is None:
        return None
    prev, cur = states
    nominal = [observation(env, prev, np.zeros(3)), observation(env, cur, np.zeros(3))]
    c0 = conditioning(policy, nominal)
    out: dict[str, float] = {"resample": float(np.linalg.norm(conditioning(policy, nominal, seed=1) - c0))}
    restore(env, cur)
    env.step(env.expert_action())
    after = save(env)
    stepped = [observation(env, cur, np.zeros(3)), observation(env, after, np.zeros(3))]
    out["step"] = float(np.linalg.norm(conditioning(policy, stepped) - c0))
    moved: dict[float, list[float]] = {0.01: [], 0.02: []}
    gains, expert_gains = [], []
    for axis in (0, 1):
        acts, expert = [], []
        for dx in OFFSETS:
            offset = np.zeros(3)
            offset[axis] = dx
            history = [observation(env, prev, offset), observation(env, cur, offset)]
            expert.append(env.expert_action().delta_xyz[axis])  # the state is the shifted current one
            acts.append(first_action(policy, history)[axis])
            if dx > 0:
                moved[dx].append(float(np.linalg.norm(conditioning(policy, history) - c0)))
        gains.append(np.polyfit(OFFSETS, acts, 1)[0])
        expert_gains.append(np.polyfit(OFFSETS, expert, 1)[0])
    out |= {"shift1": float(np.mean(moved[0.01])), "shift2": float(np.mean(moved[0.02])),
            "gain": float(np.mean(gains)), "expert_gain": float(np.mean(expert_gains))}
    return out


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--ckpt", required=True)
    ap.add_argument("--task", required=True)
    ap.add_argument("--episodes", type=int, default=6)
    ap.add_argument("--seed", type=int, default=99, help="evaluation seed (default: the diagnostic one)")
    ap.add_argument("--view", default=None, help="camera set-up (default: the checkpoint's)")
    ap.add_argument("--above", type=float, default=0.05, help="height over the object where the probe is made (m)")
    args = ap.parse_args(argv)
    view = args.view or trained_view(args.ckpt) or "corner2"
    env = MetaWorldEnv(args.task, view_config(view, args.task))
    policy = Policy.from_checkpoint(args.ckpt, device="cpu")
    rows = []
    try:
        print(f"{'seed':>8} {'shift1':>7} {'shift2':>7} {'resample':>8} {'step':>6} {'gain':>7} {'expert':>7}")
        for seed in eval_seeds(args.seed, args.episodes):
            r = probe_scene(env, policy, seed, args.above)
            if r is None:
                print(f"{seed:>8} the expert never reached the grasp")
                continue
            rows.append(r)
            print(f"{seed:>8} {r['shift1']:7.3f} {r['shift2']:7.3f} {r['resample']:8.3f} {r['step']:6.3f} "
                  f"{r['gain']:7.3f} {r['expert_gain']:7.3f}", flush=True)
    finally:
        env.close()
    if rows:
        mean = {k: float(np.mean([r[k] for r in rows])) for k in rows[0]}
        print(f"{'mean':>8} {mean['shift1']:7.3f} {mean['shift2']:7.3f} {mean['resample']:8.3f} {mean['step']:6.3f} "
              f"{mean['gain']:7.3f} {mean['expert_gain']:7.3f}")
        print(f"view {view}; a 2 cm shift moves the conditioning {mean['shift2'] / max(mean['resample'], 1e-9):.2f}x "
              f"as far as a new point sample; the policy corrects with {mean['gain'] / mean['expert_gain']:.0%} of "
              "the expert's gain")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
