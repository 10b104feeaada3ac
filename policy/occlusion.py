"""Object permanence for SGP: an object the arm hides is kept where it was last seen.

With one camera the arm comes between the lens and the object it works on: on the stand-in at
k = 6, pushing away from the camera hides the puck and often the target behind the gripper, and
every failed push traced on the diagnostic seed had a task object drop out of the cloud
completely, while no frame of any demo did. Category-balanced sampling then hands the object's
share to the other categories, and the policy acts on a scene with no object in it.

`OcclusionMemory` keeps, per object category, the base-frame points of the last frame in which it
was visible. When a category has fewer than `hidden_below` points, its remembered points stand in
for it: where it was last seen, or, if it was then within `carry_radius` of the TCP (being pushed
or held), shifted by the TCP's motion since. Objects far from the hand do not move on their own
in these tasks; one at the hand moves with it. Demos without occlusion never trigger it, so a
policy trained on them sees the same clouds with it on or off until something is hidden.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass
class _Sighting:
    points: np.ndarray  # (M, 3) base frame
    tcp: np.ndarray  # (3,) base-frame TCP when they were seen
    at_hand: bool


class OcclusionMemory:
    """Per-episode memory of the object categories 1..n_objects (reset it at every episode start)."""

    def __init__(self, n_objects: int, hidden_below: int, carry_radius: float) -> None:
        if hidden_below < 1:
            raise ValueError("hidden_below must be at least 1")
        if carry_radius < 0:
            raise ValueError("carry_radius must be >= 0")
        self.n_objects, self.hidden_below, self.carry_radius = n_objects, hidden_below, carry_radius
        self._seen: dict[int, _Sighting] = {}
        self.filled: tuple[int, ...] = ()
        """The categories the last `fill` stood in for (for logs and tests)."""

    def reset(self) -> None:
        self._seen.clear()
        self.filled = ()

    def fill(self, points: np.ndarray, cats: np.ndarray, tcp: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """`points` (N, 3) in the base frame with their categories; `tcp` the base-frame TCP now.

        Returns the points and categories with every hidden object's remembered points added (its
        few visible points are kept too). Categories never seen stay absent.
        """
        tcp = np.asarray(tcp, np.float64).reshape(3)
        extra_p, extra_c, filled = [], [], []
        for c in range(1, self.n_objects + 1):
            mine = cats == c
            n = int(mine.sum())
            if n >= self.hidden_below:
                seen = points[mine].astype(np.float64)
                near = float(np.linalg.norm(seen.mean(axis=0) - tcp)) <= self.carry_radius
                self._seen[c] = _Sighting(seen, tcp.copy(), near)
                continue
            last = self._seen.get(c)
            if last is None:
                continue
            shift = tcp - last.tcp if last.at_hand else np.zeros(3)
            extra_p.append((last.points + shift).astype(points.dtype))
            extra_c.append(np.full(len(last.points), c, cats.dtype))
            filled.append(c)
        self.filled = tuple(filled)
        if not extra_p:
            return points, cats
        return np.concatenate([points, *extra_p]), np.concatenate([cats, *extra_c])
