"""Measure MetaWorld's workspace in our adapter's base frame (the MetaWorld world frame).

    .venv-mw/bin/python scripts/metaworld_workspace.py [--tasks push,pick-place] [--seeds 4]
        [--expert-seeds 1] [--box X0,Y0,Z0,X1,Y1,Z1|none]

For each task: object bodies, goal markers and MetaWorld's goal (`_target_pos`) over reset seeds
at k = 1 and k = 4; the `corner2` cloud split into floor, table top, retaining walls, other scene
(table sides), the robot's arm and its hand + fingers, and task objects; the extent of the object
and robot points along whole scripted-expert episodes (objects are carried, the gripper travels);
and what fraction of each class (and of each object label) a box keeps: by default the task's
`sgdapp.sim.metaworld.workspace_crop`, whose evidence this is (the dp3-crop variant of
`benchmarks/metaworld_tables.py` trains with it).
"""

from __future__ import annotations

import argparse
import os

import numpy as np

os.environ.setdefault("MUJOCO_GL", "egl")

from sgdapp.policy.pointcloud import backproject
from sgdapp.sim.metaworld.env import ROBOT_LABEL, TASKS, MetaWorldConfig, MetaWorldEnv, workspace_crop

TABLE_TOP_TOL = 0.003  # m: |z - top| below this on the table's xy is "table top"
TABLE_XY = ((-0.7, 0.2), (0.7, 1.0))  # tablelink at y = 0.6, half-size 0.7 x 0.4
GRIPPER_LABEL = ROBOT_LABEL - 1  # this script's own label for the Sawyer's hand and fingers


def label_the_gripper(env: MetaWorldEnv) -> None:
    """Render the `hand` body's subtree (hand, fingers, pads) as GRIPPER_LABEL, the rest of the robot
    as ROBOT_LABEL, so the box's keep fraction of the gripper is measured, not guessed."""
    from sgdapp.sim.scene import subtree_bodies

    hand = subtree_bodies(env.model, env.model.body("hand").id)
    lut = env.label_of_geom.copy()
    for g in range(env.model.ngeom):
        if int(env.model.geom_bodyid[g]) in hand:
            lut[g] = GRIPPER_LABEL
    env.renderer.label_of_geom = lut


def table_top_z(env: MetaWorldEnv) -> float:
    """Height of the table top: the highest face of the `tablelink` box geoms (0, or 0.05 for
    the table with a hole that sweep-into and hand-insert use)."""
    m, d = env.model, env.data
    body = m.body("tablelink").id
    boxes = [g for g in range(m.ngeom) if m.geom_bodyid[g] == body and m.geom_type[g] == 6]  # mjGEOM_BOX
    return float(max(d.geom_xpos[g][2] + m.geom_size[g][2] for g in boxes))


def classify(pts: np.ndarray, lab: np.ndarray, top: float) -> dict[str, np.ndarray]:
    """Boolean masks per class of the back-projected points (`top`: the table top's z)."""
    bg = lab == 0
    x, y, z = pts[:, 0], pts[:, 1], pts[:, 2]
    on_table_xy = (x >= TABLE_XY[0][0]) & (x <= TABLE_XY[1][0]) & (y >= TABLE_XY[0][1]) & (y <= TABLE_XY[1][1])
    floor = bg & (z < -0.85)
    table = bg & on_table_xy & (np.abs(z - top) <= TABLE_TOP_TOL)
    # the retaining walls: 1 cm thick, 12 cm high, along the table's edges (not on the table with a hole)
    wall = (
        bg
        & on_table_xy
        & (z > top + TABLE_TOP_TOL)
        & (z <= 0.121)
        & ((np.abs(x) >= 0.679) | (y <= 0.221) | (y >= 0.979))
    )
    return {
        "floor": floor,
        "table": table,
        "wall": wall,
        "scene": bg & ~floor & ~table & ~wall,
        "arm": lab == ROBOT_LABEL,
        "gripper": lab == GRIPPER_LABEL,
        "objects": (lab > 0) & (lab < GRIPPER_LABEL),
    }


def cloud(env: MetaWorldEnv, obs) -> tuple[np.ndarray, np.ndarray]:
    return backproject(obs.depth, obs.K, obs.T_base_camera, obs.labels, 0.05, 3.0)


def inside(pts: np.ndarray, box: tuple[float, ...]) -> np.ndarray:
    lo, hi = np.array(box[:3], np.float32), np.array(box[3:], np.float32)
    return ((pts >= lo) & (pts <= hi)).all(axis=1)


def fmt(a) -> str:
    return "(" + ", ".join(f"{v:+.3f}" for v in np.asarray(a).reshape(-1)) + ")"


def measure(task: str, seeds: int, expert_seeds: int, box: tuple[float, ...] | None) -> None:
    spec = TASKS[task]
    print(f"== {task} ({spec.env_name}): objects {spec.objects}, goal sites {spec.goal_sites}")
    for k in (1.0, 4.0):
        env = MetaWorldEnv(task, MetaWorldConfig(region_scale=k))
        label_the_gripper(env)
        try:
            pos: dict[str, list] = {}
            frac: dict[str, list] = {}
            kept: dict[str, list] = {}
            table_z: list[np.ndarray] = []
            table_xy: list[np.ndarray] = []
            top = table_top_z(env)
            for seed in range(seeds):
                obs = env.reset(seed)
                for n, p in env.object_positions().items():
                    pos.setdefault(n, []).append(p)
                pos.setdefault("_target_pos", []).append(np.array(env.env._target_pos, np.float64))
                pos.setdefault("tcp0", []).append(obs.h[:3].copy())
                pts, lab = cloud(env, obs)
                cls = classify(pts, lab, top)
                table_z.append(pts[cls["table"], 2])
                table_xy.append(pts[cls["table"], :2])
                for c, m in cls.items():
                    frac.setdefault(c, []).append(m.mean())
                    if box is not None and m.any():
                        kept.setdefault(c, []).append(inside(pts[m], box).mean())
                for j in range(1, spec.n_labels + 1):
                    pj = pts[lab == j]
                    if box is not None and len(pj):
                        kept.setdefault(f"label {j}", []).append(inside(pj, box).mean())
                    if len(pj):
                        pos.setdefault(f"pts{j}_min", []).append(pj.min(axis=0))
                        pos.setdefault(f"pts{j}_max", []).append(pj.max(axis=0))
            print(f"  k={k:g}, {seeds} reset seeds:")
            for n, ps in pos.items():
                ps = np.array(ps)
                print(f"    {n:14s} min {fmt(ps.min(axis=0))} max {fmt(ps.max(axis=0))}")
            tz = np.concatenate(table_z)
            if len(tz):
                txy = np.concatenate(table_xy)
                print(
                    f"    table top z = {top:g}; its points: z {tz.min():+.5f} .. {tz.max():+.5f}, "
                    f"median {np.median(tz):+.2e}; xy in view {fmt(txy.min(axis=0))} .. "
                    f"{fmt(txy.max(axis=0))} (n={len(tz)})"
                )
            print("    fraction of points: " + ", ".join(f"{c} {100 * np.mean(v):.1f}%" for c, v in frac.items()))
            if kept:
                print("    kept by the box:    " + ", ".join(f"{c} {100 * np.mean(v):.1f}%" for c, v in kept.items()))
            if k == 1.0:
                expert_extent(env, expert_seeds, box)
        finally:
            env.close()


def expert_extent(env: MetaWorldEnv, seeds: int, box: tuple[float, ...] | None) -> None:
    """Object, robot and TCP extents over whole scripted-expert episodes (every 4th frame)."""
    lo = {c: np.full(3, np.inf) for c in ("objects", "gripper", "arm", "tcp", "fingertips")}
    hi = {c: np.full(3, -np.inf) for c in lo}
    kept: dict[str, list[float]] = {}
    successes = 0
    top = table_top_z(env)
    for seed in range(seeds):
        obs = env.reset(seed)
        while not env.done:
            if env.steps % 4 == 0:
                pts, lab = cloud(env, obs)
                cls = classify(pts, lab, top)
                for c in ("objects", "gripper", "arm"):
                    if cls[c].any():
                        lo[c] = np.minimum(lo[c], pts[cls[c]].min(axis=0))
                        hi[c] = np.maximum(hi[c], pts[cls[c]].max(axis=0))
                if box is not None:
                    for c, m in cls.items():
                        if m.any():
                            kept.setdefault(c, []).append(inside(pts[m], box).mean())
            for c, p in (("tcp", obs.h[None, :3]), ("fingertips", obs.h[3:].reshape(2, 3))):
                lo[c], hi[c] = np.minimum(lo[c], p.min(axis=0)), np.maximum(hi[c], p.max(axis=0))
            obs = env.step(env.expert_action())
        successes += env.success()
    print(f"  expert episodes (k=1, {seeds} seeds, {successes} successful, 200 steps):")
    for c in lo:
        print(f"    {c:14s} min {fmt(lo[c])} max {fmt(hi[c])}")
    if kept:
        print(
            "    kept by the box, mean (min) over frames: "
            + ", ".join(f"{c} {100 * np.mean(v):.1f}% ({100 * min(v):.1f}%)" for c, v in kept.items())
        )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--tasks", default=",".join(TASKS))
    ap.add_argument("--seeds", type=int, default=4)
    ap.add_argument("--expert-seeds", type=int, default=1)
    ap.add_argument(
        "--box",
        help="X0,Y0,Z0,X1,Y1,Z1: report what fraction of each class it keeps "
        "(default: each task's `workspace_crop`; 'none' for no box)",
    )
    args = ap.parse_args()
    for task in args.tasks.split(","):
        if args.box == "none":
            box = None
        else:
            box = tuple(float(v) for v in args.box.split(",")) if args.box else workspace_crop(task)
            print(f"box {box}")
        measure(task, args.seeds, args.expert_seeds, box)


if __name__ == "__main__":
    main()
