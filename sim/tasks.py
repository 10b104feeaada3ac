"""The paper's task shapes on the UR5e stand-in.

Each task owns its objects, an object start region and a goal region, a time limit and a
success predicate. `reset(seed)` is deterministic. The region scale `k` multiplies a region's
*area* by k (its sides by sqrt(k)), as in the paper's 1x/2x/4x/6x experiments; the scaled
regions stay inside the arm's comfortable reach. Labels: objects are numbered 1..N in the
order of `labelled_bodies`, which is also the click order a user follows in `sgdapp mask`.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass
from typing import ClassVar

import mujoco
import numpy as np
from sgdapp.sim.scene import Hole, add_table

CUBE_HALF = 0.02


@dataclass(frozen=True)
class Region:
    """An axis-aligned rectangle on the table, (x, y) in the base frame."""

    centre: tuple[float, float]
    half: tuple[float, float]

    def scaled(self, k: float) -> Region:
        if not np.isfinite(k) or k <= 0:
            raise ValueError(f"region scale must be > 0, got {k}")
        s = float(np.sqrt(k))
        return Region(self.centre, (self.half[0] * s, self.half[1] * s))

    @property
    def low(self) -> np.ndarray:
        return np.array(self.centre) - np.array(self.half)

    @property
    def high(self) -> np.ndarray:
        return np.array(self.centre) + np.array(self.half)

    def sample(self, rng: np.random.Generator) -> np.ndarray:
        return rng.uniform(self.low, self.high)

    def contains(self, xy: np.ndarray, tol: float = 1e-9) -> bool:
        xy = np.asarray(xy)[:2]
        return bool(np.all(xy >= self.low - tol) and np.all(xy <= self.high + tol))


def _free_body(spec, name, pos, geom_type, size, mass, rgba, friction=(0.9, 0.005, 0.0001), condim=4):
    body = spec.worldbody.add_body(name=name, pos=list(pos))
    body.add_freejoint(name=f"{name}_joint")
    g = body.add_geom(name=f"{name}_geom")
    g.type = geom_type
    g.size = list(size) + [0.0] * (3 - len(size))
    g.mass = mass
    g.rgba = rgba
    g.friction = list(friction)
    g.condim = condim
    return body


def _marker(spec, name, radius, rgba):
    """A flat goal disc lying on the table: seen by the camera, felt by nothing."""
    body = spec.worldbody.add_body(name=name, mocap=True, pos=[0, 0, 0])
    g = body.add_geom(name=f"{name}_geom")
    g.type = mujoco.mjtGeom.mjGEOM_CYLINDER
    g.size = [radius, 0.001, 0]
    g.pos = [0, 0, 0.001]
    g.rgba = rgba
    g.contype = 0
    g.conaffinity = 0
    return body


RED = [0.85, 0.15, 0.12, 1]
BLUE = [0.15, 0.35, 0.85, 1]
GREEN = [0.15, 0.70, 0.25, 1]
ORANGE = [0.95, 0.55, 0.10, 1]


class Task(ABC):
    """One task of the stand-in. An instance belongs to one compiled model."""

    name: ClassVar[str]
    description: ClassVar[str]
    labelled_bodies: ClassVar[tuple[str, ...]]
    object_region: ClassVar[Region]
    goal_region: ClassVar[Region | None]  # None: a fixed goal (k scales the start region only)
    time_limit_s: ClassVar[float] = 20.0
    min_separation: ClassVar[float] = 0.12  # object start to goal, metres (xy)
    grasping: ClassVar[bool] = False  # the object must be carried (for the failure classes of an episode)

    def __init__(self) -> None:
        self.goal = np.zeros(3)
        self.region_scale = 1.0
        self._model: mujoco.MjModel | None = None

    # --- building -------------------------------------------------------------------
    def hole(self) -> Hole | None:
        return None

    def build(self, spec: mujoco.MjSpec) -> None:
        add_table(spec, self.hole())
        self.add_objects(spec)

    @abstractmethod
    def add_objects(self, spec: mujoco.MjSpec) -> None: ...

    def bind(self, model: mujoco.MjModel) -> None:
        self._model = model

    # --- episode --------------------------------------------------------------------
    def regions(self, k: float) -> tuple[Region, Region | None]:
        goal = self.goal_region.scaled(k) if self.goal_region is not None else None
        return self.object_region.scaled(k), goal

    def reset(self, model: mujoco.MjModel, data: mujoco.MjData, rng: np.random.Generator, k: float) -> None:
        """Place the objects and the goal for one episode (data is already at the home pose)."""
        obj_region, goal_region = self.regions(k)
        self.region_scale = k
        for _ in range(1000):
            start = obj_region.sample(rng)
            goal_xy = goal_region.sample(rng) if goal_region is not None else np.array(self.fixed_goal())
            if np.linalg.norm(start - goal_xy) >= self.min_separation:
                break
        else:  # pragma: no cover - the regions are built to be separable
            raise RuntimeError(f"{self.name}: cannot separate start and goal")
        self.place(model, data, start, goal_xy)

    def fixed_goal(self) -> tuple[float, float]:
        raise NotImplementedError

    @abstractmethod
    def place(self, model: mujoco.MjModel, data: mujoco.MjData, start: np.ndarray, goal_xy: np.ndarray) -> None: ...

    @abstractmethod
    def success(self, model: mujoco.MjModel, data: mujoco.MjData) -> bool: ...

    # --- privileged state for experts and tests -------------------------------------
    def object_pos(self, model: mujoco.MjModel, data: mujoco.MjData) -> np.ndarray:
        return data.xpos[model.body(self.labelled_bodies[0]).id].copy()

    def _set_free(self, model, data, body: str, xyz) -> None:
        j = model.body(body).jntadr[0]
        adr = model.jnt_qposadr[j]
        data.qpos[adr:adr + 3] = xyz
        data.qpos[adr + 3:adr + 7] = [1, 0, 0, 0]
        data.qvel[model.jnt_dofadr[j]:model.jnt_dofadr[j] + 6] = 0

    def _set_mocap(self, model, data, body: str, xyz) -> None:
        data.mocap_pos[model.body(body).mocapid[0]] = xyz


class PickPlace(Task):
    name = "pick-place"
    description = "Pick the red cube and place it on the green target."
    grasping = True
    labelled_bodies = ("cube", "target")
    object_region = Region((0.46, -0.15), (0.05, 0.05))
    goal_region = Region((0.46, 0.15), (0.05, 0.05))
    tolerance = 0.04

    def add_objects(self, spec):
        _free_body(spec, "cube", (0.5, 0, CUBE_HALF), mujoco.mjtGeom.mjGEOM_BOX, [CUBE_HALF] * 3, 0.15, RED)
        _marker(spec, "target", 0.04, GREEN)

    def place(self, model, data, start, goal_xy):
        self._set_free(model, data, "cube", [start[0], start[1], CUBE_HALF])
        self.goal = np.array([goal_xy[0], goal_xy[1], 0.0])
        self._set_mocap(model, data, "target", self.goal)

    def success(self, model, data):
        p = self.object_pos(model, data)
        return bool(np.linalg.norm(p[:2] - self.goal[:2]) < self.tolerance and p[2] < CUBE_HALF + 0.01)


class Push(Task):
    name = "push"
    description = "Push the blue puck onto the green target."
    labelled_bodies = ("puck", "target")
    object_region = Region((0.44, -0.10), (0.05, 0.05))
    goal_region = Region((0.50, 0.14), (0.05, 0.05))
    puck_radius = 0.03
    puck_half_height = 0.02
    tolerance = 0.05

    def add_objects(self, spec):
        _free_body(spec, "puck", (0.5, 0, self.puck_half_height), mujoco.mjtGeom.mjGEOM_CYLINDER,
                   [self.puck_radius, self.puck_half_height], 0.15, BLUE, friction=(0.5, 0.005, 0.0001),
                   condim=6)
        _marker(spec, "target", 0.05, GREEN)

    def place(self, model, data, start, goal_xy):
        self._set_free(model, data, "puck", [start[0], start[1], self.puck_half_height])
        self.goal = np.array([goal_xy[0], goal_xy[1], 0.0])
        self._set_mocap(model, data, "target", self.goal)

    def success(self, model, data):
        p = self.object_pos(model, data)
        return bool(np.linalg.norm(p[:2] - self.goal[:2]) < self.tolerance)


class SweepInto(Task):
    """The hole is fixed, as in MetaWorld's sweep-into; k scales the start region."""

    name = "sweep-into"
    description = "Sweep the orange cube into the hole in the table."
    labelled_bodies = ("cube", "hole")
    object_region = Region((0.45, -0.06), (0.05, 0.05))
    goal_region = None
    hole_centre = (0.50, 0.20)
    hole_half = 0.05

    def hole(self) -> Hole:
        return Hole(self.hole_centre, self.hole_half)

    def fixed_goal(self):
        return self.hole_centre

    def add_objects(self, spec):
        _free_body(spec, "cube", (0.45, 0, CUBE_HALF), mujoco.mjtGeom.mjGEOM_BOX, [CUBE_HALF] * 3, 0.1, ORANGE,
                   friction=(0.5, 0.005, 0.0001))
        # A catch tray under the opening, so a swept cube comes to rest where the camera sees it.
        (ox, oy), h = self.hole_centre, self.hole_half
        tray = spec.worldbody.add_body(name="hole", pos=[ox, oy, -0.06])
        dark = [0.25, 0.22, 0.20, 1]
        for name, half, pos in (
            ("hole_floor", [h, h, 0.005], [0, 0, -0.005]),
            ("hole_wall_n", [h, 0.005, 0.03], [0, h + 0.005, 0.03]),
            ("hole_wall_s", [h, 0.005, 0.03], [0, -h - 0.005, 0.03]),
            ("hole_wall_e", [0.005, h + 0.01, 0.03], [h + 0.005, 0, 0.03]),
            ("hole_wall_w", [0.005, h + 0.01, 0.03], [-h - 0.005, 0, 0.03]),
        ):
            g = tray.add_geom(name=name)
            g.type = mujoco.mjtGeom.mjGEOM_BOX
            g.size = half
            g.pos = pos
            g.rgba = dark

    def place(self, model, data, start, goal_xy):
        self._set_free(model, data, "cube", [start[0], start[1], CUBE_HALF])
        self.goal = np.array([goal_xy[0], goal_xy[1], 0.0])

    def success(self, model, data):
        p = self.object_pos(model, data)
        inside = np.all(np.abs(p[:2] - self.goal[:2]) < self.hole_half)
        return bool(inside and p[2] < -0.02)


class ShelfPlace(Task):
    name = "shelf-place"
    description = "Pick the red cube and place it on top of the grey shelf."
    grasping = True
    labelled_bodies = ("cube", "shelf")
    object_region = Region((0.44, -0.14), (0.05, 0.05))
    goal_region = Region((0.52, 0.16), (0.04, 0.04))
    shelf_half = (0.06, 0.06, 0.04)
    min_separation = 0.16

    @property
    def shelf_top(self) -> float:
        return 2 * self.shelf_half[2]

    def add_objects(self, spec):
        _free_body(spec, "cube", (0.5, 0, CUBE_HALF), mujoco.mjtGeom.mjGEOM_BOX, [CUBE_HALF] * 3, 0.15, RED)
        shelf = spec.worldbody.add_body(name="shelf", mocap=True, pos=[0.5, 0.2, 0])
        g = shelf.add_geom(name="shelf_geom")
        g.type = mujoco.mjtGeom.mjGEOM_BOX
        g.size = list(self.shelf_half)
        g.pos = [0, 0, self.shelf_half[2]]
        g.rgba = [0.55, 0.57, 0.60, 1]

    def place(self, model, data, start, goal_xy):
        self._set_free(model, data, "cube", [start[0], start[1], CUBE_HALF])
        self.goal = np.array([goal_xy[0], goal_xy[1], self.shelf_top])
        self._set_mocap(model, data, "shelf", [goal_xy[0], goal_xy[1], 0.0])

    def success(self, model, data):
        p = self.object_pos(model, data)
        on_top = np.all(np.abs(p[:2] - self.goal[:2]) < self.shelf_half[0] - 0.01)
        resting = self.shelf_top + CUBE_HALF - 0.005 < p[2] < self.shelf_top + CUBE_HALF + 0.01
        return bool(on_top and resting)


TASKS: dict[str, type[Task]] = {t.name: t for t in (PickPlace, Push, SweepInto, ShelfPlace)}


def make_task(name: str) -> Task:
    try:
        return TASKS[name]()
    except KeyError:
        raise ValueError(f"unknown task {name!r}; known tasks: {', '.join(TASKS)}") from None
