"""The free segments algorithm, paper section 3.2 (Figs. 4-5, equations (2) and (3)).

A free segment joins the facing endpoints of two obstacles successive in bearing seen from the
robot; its width S_P is the gap between the two obstacles. It is *safe* when S_P >= D_r (the
robot's diameter) and *dangerous* otherwise. The robot never passes a dangerous free segment:
obstacles joined by dangerous gaps form one block, and the turning points are the block's
endpoints. Among them the one minimising |PE| + |EG| is chosen, a dangerous circle of radius
R_D = R_r + delta is fixed there and the path follows its tangents, as in the turning point
algorithm (:mod:`nav.planners._greedy`).

Reading choices: S_P is the true distance between the two obstacles (for circles: centre
distance minus both radii), which equation (2)'s endpoint distance bounds from above; blocks are
the connected groups of obstacles closer than D_r to each other (any pair, not only pairs
successive in bearing, so a block hidden behind another obstacle is still one block). Units: mm.
"""

from __future__ import annotations

import math

import numpy as np
import shapely

from nav.geometry import representative_point, silhouette
from nav.planners._greedy import GreedyTangentPlanner
from nav.planners.base import FreeSegment
from nav.world import CircleObstacle

Point = tuple[float, float]


class FreeSegmentsPlanner(GreedyTangentPlanner):
    name = "free_segments"

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        self._blocks: dict[int, tuple[int, ...]] | None = self.world.cache.get(("blocks", self.robot.diameter_mm))

    def gap(self, i: int, j: int) -> float:
        """S_P between obstacles i and j (mm): their true distance (negative when overlapping
        circles)."""
        a, b = self.world.obstacles[i], self.world.obstacles[j]
        if isinstance(a, CircleObstacle) and isinstance(b, CircleObstacle):
            return math.dist(a.center, b.center) - a.radius - b.radius
        return self.world.obstacle_distance(i, self.world.geoms[j]) - (
            b.radius if isinstance(b, CircleObstacle) else 0.0
        )

    def blocks(self) -> dict[int, tuple[int, ...]]:
        """Obstacle index -> its block (indices joined by dangerous gaps S_P < D_r)."""
        if self._blocks is None:
            w = self.world
            n = len(w.obstacles)
            parent = list(range(n))

            def find(a: int) -> int:
                while parent[a] != a:
                    parent[a] = parent[parent[a]]
                    a = parent[a]
                return a

            D_r = self.robot.diameter_mm
            check = self.budget.check
            radii = w._radii
            for i in range(n):
                check("free_segments (blocks)")
                cand = np.asarray(w.candidates(w.geoms[i], D_r + radii[i]), dtype=np.intp)
                cand = cand[cand > i]
                if len(cand) == 0:
                    continue
                # S_P to every candidate at once (only S_P < D_r matters: the depth of an overlap
                # is not needed, as gap() gives it)
                gaps = shapely.distance(w.geoms[i], w._geom_arr[cand]) - radii[i] - radii[cand]
                for j in cand[gaps < D_r]:
                    parent[find(i)] = find(int(j))
            groups: dict[int, list[int]] = {}
            for i in range(n):
                groups.setdefault(find(i), []).append(i)
            self._blocks = {i: tuple(groups[find(i)]) for i in range(n)}
            self.world.cache[("blocks", self.robot.diameter_mm)] = self._blocks
        return self._blocks

    def group_of(self, index: int) -> tuple[int, ...]:
        return self.blocks()[index]

    def annotate(self, start: Point, goal: Point) -> tuple[FreeSegment, ...]:
        """The free segments seen from the start: between obstacles successive in bearing
        (relative to the direction of the goal), with their widths and safe flags."""
        w = self.world
        ref = math.atan2(goal[1] - start[1], goal[0] - start[0])
        order = []
        check = self.budget.check
        for i, ob in enumerate(w.obstacles):
            check("free_segments (annotations)")
            ends = _endpoints(ob, start) if isinstance(ob, CircleObstacle) else None
            if ends is None:
                sil = silhouette(self.hull((i,)), start)
                if sil is None:
                    continue
                ends = (sil[0][1], sil[1][1])
            c = representative_point(ob)
            b = (math.atan2(c[1] - start[1], c[0] - start[0]) - ref + math.pi) % (2 * math.pi) - math.pi
            if abs(b) < math.pi / 2:  # ahead of the robot
                order.append((b, i, ends))
        order.sort()
        out = []
        D_r = self.robot.diameter_mm
        for (_, i, ends_i), (_, j, ends_j) in zip(order, order[1:]):
            width = max(self.gap(i, j), 0.0)
            # i's endpoint of larger bearing faces j's endpoint of smaller bearing
            out.append(FreeSegment(ends_i[1], ends_j[0], round(width, 3), width >= D_r,
                                   (w.obstacles[i].id, w.obstacles[j].id)))
        return tuple(out)


def _endpoints(ob: CircleObstacle, p: Point) -> tuple[Point, Point] | None:
    """The two tangent points of a circle seen from ``p`` (smaller bearing first)."""
    dx, dy = ob.center[0] - p[0], ob.center[1] - p[1]
    d = math.hypot(dx, dy)
    if d <= ob.radius:
        return None
    beta, alpha = math.atan2(dy, dx), math.asin(ob.radius / d)
    tl = math.sqrt(d * d - ob.radius * ob.radius)
    return tuple((p[0] + tl * math.cos(a), p[1] + tl * math.sin(a)) for a in (beta - alpha, beta + alpha))
