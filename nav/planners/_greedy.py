"""The loop the paper's two strategies share (sections 3.1 and 3.2, docs/paper-reading.md).

From the current point P (the start, then the point where the path leaves the last dangerous
circle): if the robot's disk can sweep the segment P -> G, stop. Otherwise take the first
obstacle the segment hits, the *group* to go around (the obstacle itself for the turning point
algorithm; its block of obstacles joined by dangerous free segments for the free segments
algorithm), the group's two endpoints seen from P, and as turning point E the endpoint that
minimises |PE| + |EG|. A dangerous circle of radius R_D = R_r + delta is fixed at E, passed on
the side away from the group, and the path follows the tangents. The finished chain of tangents
is returned as exact lines and arcs; :func:`nav.planning.plan` validates it against every
obstacle (the paper's Fig. 9 shows why that is needed).

Reading choices (documented in docs/algorithms.md):
- a group's endpoints are vertices of its convex hull; a circle contributes the vertices of a
  circumscribed regular polygon at most delta/2 (0.5 mm when delta = 0) outside it (exact
  tangent points are what these vertices tend to). Seen from P, the endpoint bearings are those of the tangents to the
  dangerous circles, so the straight leg to the chosen circle keeps R_D from the endpoint.
- when the segment from the point where the path leaves a dangerous circle still hits the same
  group, the next turning point is the next hull vertex on the same side (the path wraps the
  group in small turns, each with its dangerous circle, as the paper's Fig. 12 shows five of
  them); the side chosen for a group is kept, so the path never oscillates around it.
- "free" uses the robot radius plus the whole margin (``HIT_MARGIN_FRACTION``; it was half of
  it until issue 9): a tangent grazing the group just wrapped closer than the margin triggers
  the next turning point on the same side, so the path keeps the margin far more often; when it
  does not (a leg between two turning points cutting a corner of the group),
  :func:`nav.planning.plan` reports the path ``unsafe`` and ``auto`` falls back to the exact
  planner.
- the loop stops after a bounded number of turning points with ``NoPath("no_progress")``; a
  caller may bound it tighter (``max_turning_points``: ``auto`` does, since it falls back to the
  exact planner anyway and a greedy loop wrapping a large block vertex by vertex costs ~0.1 ms a
  turning point).
Units: mm.
"""

from __future__ import annotations


import numpy as np  # noqa: F401  (hull arrays)

from nav.errors import NoPath
from nav.geometry import OrientedCircle, dist, exit_point, first_hit, group_hull, silhouette, taut_chain
from nav.planners.base import DangerCircle, FreeSegment, Planner, RawPlan

Point = tuple[float, float]
#: "free" means clear by R_r + this fraction of delta
HIT_MARGIN_FRACTION = 1.0
#: a circle's hull vertices lie at most this fraction of delta (at least 0.5 mm) outside it
HULL_SAGITTA_FRACTION = 0.5


class GreedyTangentPlanner(Planner):
    """Base of the turning point and free segments planners; subclasses choose the group.

    ``max_turning_points`` (keyword, None: only the loop's own bound): give up with
    ``NoPath("no_progress")`` once the path has this many turning points and the goal is still
    not in sight."""

    def __init__(self, *args, max_turning_points: int | None = None, **kwargs):
        super().__init__(*args, **kwargs)
        if max_turning_points is not None and not (isinstance(max_turning_points, int) and max_turning_points >= 1):
            raise ValueError(f"max_turning_points must be an int >= 1 or None, got {max_turning_points!r}")
        self.max_turning_points = max_turning_points
        self.hull_sagitta_mm = max(HULL_SAGITTA_FRACTION * self.margin_mm, 0.5)
        self._hulls: dict[tuple[int, ...], np.ndarray] = self.world.cache.setdefault(
            ("greedy_hulls", self.hull_sagitta_mm), {}
        )

    def group_of(self, index: int) -> tuple[int, ...]:
        """Obstacle indices to go around when the segment hits obstacle ``index``."""
        return (index,)

    def annotate(self, start: Point, goal: Point) -> tuple[FreeSegment, ...]:
        return ()

    def hull(self, group: tuple[int, ...]) -> np.ndarray:
        h = self._hulls.get(group)
        if h is None:
            h = group_hull([self.world.obstacles[i] for i in group], self.hull_sagitta_mm)
            self._hulls[group] = h
        return h

    def compute(self, start: Point, goal: Point) -> RawPlan:
        world = self.world
        R_D = self.danger_radius
        hit_radius = self.robot.radius_mm + HIT_MARGIN_FRACTION * self.margin_mm - 1e-6
        circles: list[OrientedCircle] = []
        sides: dict[tuple[int, ...], int] = {}
        last: tuple[tuple[int, ...], int] | None = None  # (group, hull vertex index) of the last circle
        max_iter = 16 + 8 * len(world.obstacles) + sum(len(h) for h in self._hulls.values())
        it = 0
        check = self.budget.check
        while True:
            it += 1
            check(self.name)
            if it > max_iter + sum(len(h) for h in self._hulls.values()):
                raise NoPath(f"no free line of sight to the goal after {len(circles)} turning points",
                             reason="no_progress")
            p = exit_point(circles[-1] if circles else None, start, goal)
            if p is None:
                raise NoPath("the goal lies inside a dangerous circle", reason="no_tangent")
            hit = first_hit(world, p, goal, hit_radius)
            check(self.name)
            if hit is None:
                break
            if self.max_turning_points is not None and len(circles) >= self.max_turning_points:
                raise NoPath(f"no free line of sight to the goal after {len(circles)} turning points "
                             "(the most allowed)", reason="no_progress")
            group = self.group_of(hit)
            hull = self.hull(group)
            if last is not None and last[0] == group:
                # keep wrapping the same group: next hull vertex on the chosen side
                sigma = sides[group]
                k = (last[1] + sigma) % len(hull)
            else:
                sil = silhouette(hull, p, R_D)
                if sil is None:
                    raise NoPath(
                        f"obstacle {world.obstacles[hit].id!r} (with its block) surrounds the robot's position",
                        reason="no_progress",
                    )
                # the group lies left of the ray p -> lowest-bearing endpoint: pass it counter-clockwise
                options = {+1: sil[0], -1: sil[1]}
                sigma = sides.get(group)
                if sigma is None:
                    sigma = min(options, key=lambda sg: dist(p, options[sg][1]) + dist(options[sg][1], goal))
                    sides[group] = sigma
                k = options[sigma][0]
            e = (float(hull[k, 0]), float(hull[k, 1]))
            if circles and dist(circles[-1].center, e) < 1e-6:
                raise NoPath(f"no progress around obstacle {world.obstacles[hit].id!r}", reason="no_progress")
            circles.append(OrientedCircle(e, R_D, sigma))
            last = (group, k)
        built = taut_chain(start, circles, goal)
        if built is None:
            raise NoPath("a tangent to a dangerous circle does not exist (start or goal too close)",
                         reason="no_tangent")
        segs, circles = built
        return RawPlan(
            segments=tuple(segs),
            turning_points=tuple(c.center for c in circles),
            danger_circles=tuple(DangerCircle(c.center, c.radius) for c in circles),
            free_segments=self.annotate(start, goal),
        )


