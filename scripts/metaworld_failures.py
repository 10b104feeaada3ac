"""Where MetaWorld episodes fail: the policy and the scripted expert on the same evaluation scenes.

    .venv-mw/bin/python scripts/metaworld_failures.py --ckpt CKPT --task pick-place-wall [--episodes 8]

For each evaluation seed (the same ones `sgdapp metaworld eval --seed S` uses) it runs the
checkpoint and then MetaWorld's scripted expert, and prints per episode: success and steps, whether
the hand came near the object (`near_object`), whether it lifted it (`grasp_success`), the closest
the object came to the goal (`obj_to_target`, success is <= 7 cm) and where the object ended. A
policy that never grasps fails differently from one that grasps and misses the goal, and a scene
the expert also fails says the task, not the policy, is the limit there.
"""

from __future__ import annotations

import argparse
from collections import deque
from dataclasses import dataclass

import numpy as np
from sgdapp.app.provenance import trained_view
from sgdapp.app.rollout import ChunkPolicy, EpisodeSettings, OracleLabeler, RolloutResult, load_policy, run_episode
from sgdapp.app.seeds import eval_seeds
from sgdapp.drivers.interfaces import Action, Observation
from sgdapp.sim.metaworld.env import MetaWorldEnv, view_config
from sgdapp.sim.metaworld.expert import ExpertPolicy


@dataclass
class Trace:
    """What one episode did, from MetaWorld's per-step info."""

    near_step: int | None = None
    grasp_step: int | None = None
    min_obj_to_target: float = float("inf")
    obj_end: np.ndarray | None = None
    max_tcp_z: float = -float("inf")
    goal: np.ndarray | None = None
    max_closure: float = 0.0

    def __call__(self, env: MetaWorldEnv) -> None:
        info = env.last_info
        if info.get("near_object") and self.near_step is None:
            self.near_step = env.steps
        if info.get("grasp_success") and self.grasp_step is None:
            self.grasp_step = env.steps
        if "obj_to_target" in info:
            self.min_obj_to_target = min(self.min_obj_to_target, float(info["obj_to_target"]))
        self.obj_end = next(iter(env.object_positions().values())).copy()
        self.goal = np.asarray(env.env._target_pos, float).copy()
        self.max_tcp_z = max(self.max_tcp_z, float(env.tcp()[2, 3]))
        self.max_closure = max(self.max_closure, env.gripper_opening())


class Traced:
    """The env with `trace` called after every step (MetaWorld's info is `env.last_info` then)."""

    def __init__(self, env: MetaWorldEnv, trace: Trace) -> None:
        self.env, self.trace = env, trace
        self.max_steps = env.max_steps

    def reset(self, seed: int) -> Observation:
        return self.env.reset(seed)

    def step(self, action: Action) -> Observation:
        obs = self.env.step(action)
        self.trace(self.env)
        return obs

    def success(self) -> bool:
        return self.env.success()

    def end_episode(self, fault: BaseException | None = None) -> None:
        self.env.end_episode(fault)


def rollout(env: MetaWorldEnv, policy: ChunkPolicy, seed: int, trace: Trace) -> RolloutResult:
    """One episode through the evaluation's loop (`sgdapp metaworld eval`), traced."""
    traced = Traced(env, trace)
    return run_episode(traced, policy, OracleLabeler(), traced.reset(seed), EpisodeSettings(gripper_threshold=None))


def describe(name: str, ep: RolloutResult, tr: Trace) -> str:
    fmt = lambda v: "-" if v is None else f"{v:>3d}"  # noqa: E731
    end = "" if tr.obj_end is None else " ".join(f"{v:+.3f}" for v in tr.obj_end)
    goal = "" if tr.goal is None else " ".join(f"{v:+.3f}" for v in tr.goal)
    return (f"  {name:7s} {'ok  ' if ep.success else 'FAIL'} {ep.steps:3d} steps | near {fmt(tr.near_step)} "
            f"grasp {fmt(tr.grasp_step)} | min obj-goal {100 * tr.min_obj_to_target:5.1f} cm | "
            f"max tcp z {tr.max_tcp_z:.3f} | obj end [{end}] goal [{goal}] | max closure {tr.max_closure:.2f}")


def angle_deg(u: np.ndarray, v: np.ndarray) -> float:
    """The angle between two xy motions, in degrees."""
    cos = u @ v / max(np.linalg.norm(u) * np.linalg.norm(v), 1e-12)
    return float(np.degrees(np.arccos(np.clip(cos, -1.0, 1.0))))


def heading_error_deg(policy: ChunkPolicy, env: MetaWorldEnv, seed: int, n: int) -> float:
    """Angle between the policy's and the expert's xy motion over the first `n` steps of a scene."""
    obs = env.reset(seed)
    policy.reset()
    ours = sum((a.delta_xyz[:2] for a in policy.act([obs] * policy.n_obs_steps)[:n]), np.zeros(2))
    theirs = np.zeros(2)
    for _ in range(n):
        a = env.expert_action()
        theirs += a.delta_xyz[:2]
        env.step(a)
    return angle_deg(ours, theirs)


def along_expert(policy: ChunkPolicy, env: MetaWorldEnv, seed: int, every: int = 3) -> list[tuple[int, float, float]]:
    """(step, heading error in degrees, gripper command difference) of the policy's next action
    against the expert's, queried on the expert's own trajectory every `every` steps while the
    expert moves more than 3 mm in xy: where along the task the policy stops acting like it."""
    obs = env.reset(seed)
    policy.reset()
    hist: deque[Observation] = deque(maxlen=policy.n_obs_steps)
    out = []
    while not env.done and not env.success():
        hist.append(obs)
        a = env.expert_action()
        if env.steps % every == 0 and np.linalg.norm(a.delta_xyz[:2]) > 3e-3:
            hist_padded = [hist[0]] * (policy.n_obs_steps - len(hist)) + list(hist)
            ours = policy.act(hist_padded)[0]
            out.append((env.steps, angle_deg(ours.delta_xyz[:2], a.delta_xyz[:2]), abs(ours.gripper - a.gripper)))
        obs = env.step(a)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--ckpt", required=True)
    ap.add_argument("--task", required=True)
    ap.add_argument("--episodes", type=int, default=8)
    ap.add_argument("--seed", type=int, default=0, help="evaluation seed, as `sgdapp metaworld eval --seed`")
    ap.add_argument("--region-scale", type=float, default=1.0)
    ap.add_argument("--first-actions", type=int, default=0, metavar="N",
                    help="only compare the first N actions' heading with the expert's, per scene")
    ap.add_argument("--along-expert", action="store_true",
                    help="only query the policy along the expert's trajectory and print where it disagrees")
    ap.add_argument("--view", choices=("corner2", "near"), default=None,
                    help="camera set-up (default: the one the checkpoint's demos were recorded in)")
    args = ap.parse_args()

    policy = load_policy(args.ckpt, seed=args.seed, threads=1)
    view = args.view or trained_view(args.ckpt) or "corner2"
    env = MetaWorldEnv(args.task, view_config(view, args.task, region_scale=args.region_scale))
    if args.along_expert:
        rows: list[tuple[int, float, float]] = []
        try:
            for s in eval_seeds(args.seed, args.episodes):
                rows += along_expert(policy, env, s)
        finally:
            env.close()
        steps = np.array([r[0] for r in rows])
        for lo in range(0, int(steps.max()) + 1, 20):
            sel = [r for r in rows if lo <= r[0] < lo + 20]
            if sel:
                err = np.array([r[1] for r in sel])
                grip = np.mean([r[2] for r in sel])
                print(f"steps {lo:3d}-{lo + 19:3d}: {len(sel):3d} queries, heading error median {np.median(err):3.0f} "
                      f"deg, over 45 deg {np.mean(err > 45):4.0%}, gripper difference {grip:.2f}")
        return
    if args.first_actions:
        try:
            errors = [heading_error_deg(policy, env, s, args.first_actions)
                      for s in eval_seeds(args.seed, args.episodes)]
        finally:
            env.close()
        print(f"{args.task} k={args.region_scale:g}: heading error over the first {args.first_actions} actions, "
              f"median {np.median(errors):.0f} deg, over 30 deg in {np.mean(np.array(errors) > 30):.0%} of "
              f"{len(errors)} scenes ({', '.join(f'{e:.0f}' for e in errors)})")
        return
    expert = ExpertPolicy(env)
    wins = {"policy": 0, "expert": 0}
    pol: ChunkPolicy
    try:
        for s in eval_seeds(args.seed, args.episodes):
            print(f"seed {s}")
            for name, pol in (("policy", policy), ("expert", expert)):
                tr = Trace()
                ep = rollout(env, pol, s, tr)
                wins[name] += ep.success
                print(describe(name, ep, tr), flush=True)
    finally:
        env.close()
    print(f"{args.task}: policy {wins['policy']}/{args.episodes}, expert {wins['expert']}/{args.episodes}")


if __name__ == "__main__":
    main()
