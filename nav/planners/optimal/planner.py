"""The exact planner itself: :class:`OptimalPlanner`, the margin it plans with, and the path it
builds from the search's chain of arcs.

It picks the margin (never below the chord allowance ``m_min``; smaller when start or goal lie
within it), the grown radius, and the variant (:mod:`~nav.planners.optimal.small` for small maps
of circles, :mod:`~nav.planners.optimal.search` otherwise); the map's structures come from
:mod:`~nav.planners.optimal.cache`. Touches only the map's cache. Units: mm, rad.
"""

from __future__ import annotations

import math

import numpy as np

from nav.errors import GoalInObstacle, NoPath, PlanningTooComplex, StartInCollision
from nav.planners.base import DangerCircle, Planner, RawPlan
from nav.planners.optimal import cache
from nav.planners.optimal.search import ChainArc, race
from nav.planners.optimal.small import _is_tiny, tiny_clearance, tiny_search
from nav.segments import Arc, Line

Point = tuple[float, float]
#: longest chord of the validated polyline (nav.planning samples every <= 5 mm)
_CHORD_MM = 5.0


def min_margin(robot_radius: float) -> float:
    """``m_min`` (mm): the smallest margin the planner uses, so that the chords of the sampled
    polyline (at most ``_CHORD_MM``) never cut into an obstacle."""
    return math.sqrt(robot_radius * robot_radius + (_CHORD_MM / 2) ** 2) - robot_radius + 1e-4


class OptimalPlanner(Planner):
    """Exact shortest path for the disk robot with safety margin (docs/algorithms.md, "The
    exact planner").

    Margin used (``RawPlan.notes["margin_mm"]``): delta, or ``min(delta, clearance(start),
    clearance(goal))`` when start or goal lies within delta of an obstacle or the bounds (but
    not in collision); never below ``m_min`` (~0.045 mm, what keeps the 5 mm polyline's chords
    off the obstacles): a start or goal closer than that first steps straight out to it.
    Maps of at most ``_TINY_MAX`` circles (no polygons) run the same search in plain Python.
    """

    name = "optimal"

    def effective_margin(self, start: Point, goal: Point) -> tuple[float, Point, Point]:
        """The margin to plan with and the points to plan between (see the class docstring)."""
        m, s0, g0, _ = self.plan_radius(start, goal)
        return m, s0, g0

    def plan_radius(self, start: Point, goal: Point) -> tuple[float, Point, Point, float]:
        """The margin to plan with, the points to plan between and the grown radius R of the
        obstacles. When start and goal keep the margin m plus the chord allowance, R =
        sqrt((R_r + m)^2 + 2.5^2): the 5 mm chords of the sampled polyline around a corner then
        keep m itself (the exact arcs keep m + 0.045 mm); otherwise R = R_r + m."""
        m, s0, g0 = self._effective_margin(start, goal)
        R_r = self.robot.radius_mm
        R = R_r + m
        Rc = math.sqrt(R * R + (_CHORD_MM / 2) ** 2)
        m_min = min_margin(R_r)
        if self._endpoint_clearance(s0, g0) >= m + m_min:
            R = Rc
        return m, s0, g0, R

    def _clearance(self, p: Point, robot_radius: float) -> tuple[float, tuple[float, float]]:
        """Clearance (mm) of the robot's disk at ``p`` and the way out, kept for this planner's
        life (the margin and the grown radius ask it of the same start and goal again)."""
        memo = self.__dict__.setdefault("_clearances", {})
        key = (p[0], p[1], robot_radius)
        found = memo.get(key)
        if found is None:
            if _is_tiny(self.world):
                found = tiny_clearance(self.world, p, robot_radius)
            else:
                found = cache.geometry(self.world).clearance(p, robot_radius)
            memo[key] = found
        return found

    def _endpoint_clearance(self, start: Point, goal: Point) -> float:
        R_r = self.robot.radius_mm
        return min(self._clearance(p, R_r)[0] for p in (start, goal))

    def _effective_margin(self, start: Point, goal: Point) -> tuple[float, Point, Point]:
        R_r = self.robot.radius_mm
        m_min = min_margin(R_r)
        m = max(self.margin_mm, m_min)
        clearance = self._clearance
        cs, us = clearance(start, R_r)
        if cs < -1e-9:
            raise StartInCollision(f"start ({start[0]:g}, {start[1]:g}) overlaps an obstacle by {-cs:.3g} mm")
        cg, ug = clearance(goal, R_r)
        if cg < -1e-9:
            raise GoalInObstacle(f"goal ({goal[0]:g}, {goal[1]:g}) overlaps an obstacle by {-cg:.3g} mm")
        lim = min(cs, cg)
        if lim >= m:
            return m, start, goal
        m = lim - 1e-7 * (1.0 + lim)
        if m >= m_min:
            return m, start, goal
        # closer than m_min to an obstacle: step straight away from it to clearance m_min
        m = m_min
        ends = []
        for p, c, u in ((start, cs, us), (goal, cg, ug)):
            if c < m:
                step = m - c + 1e-6
                q = (p[0] + step * u[0], p[1] + step * u[1])
                if clearance(q, R_r)[0] < m:  # pinched: plan with what there is
                    return max(lim - 1e-7 * (1.0 + lim), 0.0), start, goal
                p = q
            ends.append(p)
        return m, ends[0], ends[1]

    def compute(self, start: Point, goal: Point) -> RawPlan:
        start = (float(start[0]), float(start[1]))
        goal = (float(goal[0]), float(goal[1]))
        self.budget.check("exact planner")
        margin, s0, g0, R = self.plan_radius(start, goal)
        notes = {"margin_mm": margin, "grown_radius_mm": R}
        if start == goal:
            return RawPlan(segments=(), notes=notes)
        try:
            raw = self._plan(s0, g0, R, notes)
        except PlanningTooComplex:
            # what was built for this map is too big to keep: the next query starts afresh
            cache.forget(self.world, R)
            raise
        if s0 == start and g0 == goal:
            return raw
        segs = list(raw.segments)
        if s0 != start:
            segs.insert(0, Line(start, s0))
        if g0 != goal:
            segs.append(Line(g0, goal))
        return RawPlan(segments=tuple(segs), turning_points=raw.turning_points,
                       danger_circles=raw.danger_circles, free_segments=(), notes=notes)

    def _plan(self, start: Point, goal: Point, R: float, notes: dict) -> RawPlan:
        if start == goal:
            return RawPlan(segments=(), notes=notes)
        if _is_tiny(self.world):
            tp = cache.tiny(self.world, R)
            if tp.segment_free(start[0], start[1], goal[0], goal[1]):
                return RawPlan(segments=(Line(start, goal),), notes=notes)
            if not tp.circles:
                raise NoPath("no way around the obstacles", reason="unreachable")
            cx, cy, rho = zip(*tp.circles)
            return build_plan((cx, cy, rho), start, goal, tiny_search(tp, start, goal, self.budget), notes)
        prep = cache.prep(self.world, R)
        sx, sy = start
        gx, gy = goal
        if prep.segments_free(np.array([sx]), np.array([sy]), np.array([gx]), np.array([gy]))[0]:
            return RawPlan(segments=(Line(start, goal),), notes=notes)
        if prep.n == 0:
            raise NoPath("no way around the obstacles", reason="unreachable")
        return build_plan((prep.cx, prep.cy, prep.rho), start, goal, race(prep, start, goal, self.budget), notes)


def build_plan(circles, start: Point, goal: Point, arcs: list[ChainArc], notes: dict) -> RawPlan:
    """Turn a chain of arcs on ``circles = (cx, cy, rho)`` (mm) into Line/Arc pieces joined end
    to end, with the circles as turning points and danger circles."""
    segs: list = []
    cur = start
    turning, danger = [], []
    ccx, ccy, crho = circles
    for step in arcs:
        ci, a0, sw = step.circle, step.start, step.sweep
        c = (float(ccx[ci]), float(ccy[ci]))
        r = float(crho[ci])
        arc = Arc(c, r, a0, sw)
        p = arc.start_point
        if math.hypot(p[0] - cur[0], p[1] - cur[1]) > 1e-9:
            segs.append(Line(cur, p))
            cur = p
        if abs(sw) * r > 1e-9:
            segs.append(arc)
            cur = arc.end_point
        turning.append(c)
        danger.append(DangerCircle(c, r))
    if math.hypot(goal[0] - cur[0], goal[1] - cur[1]) > 1e-9 or not segs:
        segs.append(Line(cur, goal))
    elif isinstance(segs[-1], Line):
        segs[-1] = Line(segs[-1].start, goal)
    return RawPlan(
        segments=tuple(segs), turning_points=tuple(turning), danger_circles=tuple(danger), free_segments=(), notes=notes
    )
