"""Why an episode failed, read off the rollout's own state.

A success rate says how often a policy fails, not what to fix. Each failed episode is put in
one class from what the loop recorded at every step: the TCP position, the gripper command, the
gripper's measured opening and the task object's position. The classes follow the order in
which a manipulation goes wrong, so the first that applies is the one reported:

grasping tasks (the object must be carried: pick-place, shelf-place, MetaWorld pick tasks)
  error             the episode ended on a fault (the arm was stopped; see the episode's error)
  never_closed      the gripper was never commanded closed
  closed_on_nothing closed at least once, but the object never left the table
  set_down_held     lifted, then brought back down still in the closed hand, away from the goal
  dropped           lifted, then fell out of the hand while the gripper was still commanded closed
  placed_outside    lifted and released by the policy, but not where the task wanted it
  timed_out_moving  none of the above, and the TCP was still moving at the time limit
  stalled           none of the above, and the TCP had come to rest

non-grasping tasks (push, sweep-into, MetaWorld's contact tasks): error, never_touched (the object
never moved), left_behind (moved, then lay still to the end with the hand gone from it: pushed
short, or slid and lost on the way), timed_out_moving, stalled.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Protocol, runtime_checkable

import numpy as np

GRASP_CLASSES = ("error", "never_closed", "closed_on_nothing", "set_down_held", "dropped", "placed_outside",
                 "timed_out_moving", "stalled")
CONTACT_CLASSES = ("error", "never_touched", "left_behind", "timed_out_moving", "stalled")
FAILURE_CLASSES = tuple(dict.fromkeys(GRASP_CLASSES + CONTACT_CLASSES))


@runtime_checkable
class TaskState(Protocol):
    """An environment that knows where the task's object is (a simulator; a real cell does not)."""

    @property
    def grasping(self) -> bool: ...

    def object_pos(self) -> np.ndarray: ...


@runtime_checkable
class GoalState(Protocol):
    """An environment that also knows where the object should end up (the stand-in's tasks)."""

    def goal_pos(self) -> np.ndarray: ...


@dataclass(frozen=True)
class FailureThresholds:
    closed: float = 0.5  # a gripper command at or above this is "close"
    lifted: float = 0.02  # m the object must rise above where it started to count as carried
    moved: float = 0.01  # m the object must move (any direction) to count as touched
    moving: float = 0.002  # m per step of mean TCP speed over the last steps: still moving
    window: int = 10  # steps the "still moving" test looks at
    at_rest: float = 0.0005  # m per step below which the object counts as lying still
    apart: float = 0.06  # m between TCP and object beyond which the hand has left the object
    in_hand: float = 0.03  # m between TCP and object within which a closed hand still holds it


@dataclass
class EpisodeTrace:
    """What the loop saw at each step of one episode (append one row per step)."""

    tcp: list[np.ndarray] = field(default_factory=list)
    gripper_command: list[float] = field(default_factory=list)
    object_pos: list[np.ndarray] = field(default_factory=list)

    def add(self, tcp_xyz: np.ndarray, gripper_command: float, object_xyz: np.ndarray) -> None:
        self.tcp.append(np.asarray(tcp_xyz, dtype=np.float64).reshape(3).copy())
        self.gripper_command.append(float(gripper_command))
        self.object_pos.append(np.asarray(object_xyz, dtype=np.float64).reshape(3).copy())

    def __len__(self) -> int:
        return len(self.tcp)


def classify_failure(trace: EpisodeTrace, grasping: bool, error: str | None = None,
                     th: FailureThresholds = FailureThresholds()) -> str:
    """The failure class of a failed episode (see the module docstring)."""
    if error:
        return "error"
    if len(trace) == 0:
        return "stalled"
    tcp = np.stack(trace.tcp)
    obj = np.stack(trace.object_pos)
    closed = np.asarray(trace.gripper_command) >= th.closed
    moving = _still_moving(tcp, th)
    if not grasping:
        if np.linalg.norm(obj - obj[0], axis=1).max() < th.moved:
            return "never_touched"
        if _left_behind(tcp, obj, th):
            return "left_behind"
        return "timed_out_moving" if moving else "stalled"
    if not closed.any():
        return "never_closed"
    up = obj[:, 2] > obj[0, 2] + th.lifted
    if not up.any():
        return "closed_on_nothing"
    first_up = int(np.argmax(up))
    after = slice(first_up, None)
    fell = ~up[after]
    if fell.any():
        k = first_up + int(np.argmax(fell))  # the first step the carried object was back down
        # Released by the policy (opened within the step before it came down), lowered in the
        # hand (the TCP came down with it), or dropped (it fell away from the hand)?
        released = not closed[max(first_up, k - 1): k + 1].all()
        if released:
            return "placed_outside"
        return "set_down_held" if float(np.linalg.norm(tcp[k] - obj[k])) <= th.in_hand else "dropped"
    return "timed_out_moving" if moving else "stalled"


def _left_behind(tcp: np.ndarray, obj: np.ndarray, th: FailureThresholds) -> bool:
    """The object lay still over the last `window` steps and the TCP ended away from it."""
    tail = obj[-(th.window + 1):]
    if len(tail) < th.window + 1:
        return False
    resting = bool((np.linalg.norm(np.diff(tail, axis=0), axis=1) < th.at_rest).all())
    return resting and float(np.linalg.norm(tcp[-1] - obj[-1])) > th.apart


def _still_moving(tcp: np.ndarray, th: FailureThresholds) -> bool:
    tail = tcp[-(th.window + 1):]
    if len(tail) < 2:
        return False
    return float(np.linalg.norm(np.diff(tail, axis=0), axis=1).mean()) > th.moving


def episode_geometry(trace: EpisodeTrace, goal: np.ndarray | None = None) -> dict[str, float | list[float]] | None:
    """Where the object started and ended, and where the hand ended (metres, world frame); with
    the goal also how far from it (xy) the object started, ended and came closest.

    A failure class says what went wrong; these say where: a policy that fails only on the long
    pushes of a wide start region needs different work from one that misses close to home.
    """
    if len(trace) == 0:
        return None
    obj = np.stack(trace.object_pos)
    out: dict[str, float | list[float]] = {
        "object_start": _rounded(obj[0]), "object_end": _rounded(obj[-1]), "tcp_end": _rounded(trace.tcp[-1])}
    if goal is not None:
        g = np.asarray(goal, dtype=np.float64).reshape(-1)[:2]
        to_goal = np.linalg.norm(obj[:, :2] - g, axis=1)
        out |= {"goal": _rounded(g), "start_to_goal": round(float(to_goal[0]), 4),
                "end_to_goal": round(float(to_goal[-1]), 4), "closest_to_goal": round(float(to_goal.min()), 4)}
    return out


def _rounded(v: np.ndarray) -> list[float]:
    return [round(float(x), 4) for x in np.asarray(v).reshape(-1)]


def success_by_distance(episodes: Sequence[dict], width: float = 0.1) -> list[dict[str, float | int]]:
    """Successes per band of start-to-goal distance (`width` metres wide), from per-episode
    reports that carry `geometry`; empty when none does. Bands without episodes are left out."""
    bands: dict[int, list[int]] = {}
    for e in episodes:
        d = (e.get("geometry") or {}).get("start_to_goal")
        if d is None:
            continue
        b = bands.setdefault(int(d // width), [0, 0])
        b[0] += bool(e.get("success"))
        b[1] += 1
    return [{"from": round(i * width, 3), "to": round((i + 1) * width, 3), "successes": k, "episodes": n}
            for i, (k, n) in sorted(bands.items())]


def count_failures(classes: Sequence[str | None]) -> dict[str, int]:
    """Counts per failure class (successes, given as None, are left out), in the classes' order."""
    counts = {c: 0 for c in FAILURE_CLASSES}
    for c in classes:
        if c is not None:
            counts[c] += 1
    return {c: n for c, n in counts.items() if n}
