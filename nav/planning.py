"""Planning front door: pick a planner by name, run it, validate, and build the Path document.

:func:`plan` is what the CLI and the service call. It checks the start and goal, runs the
planner, samples the exact geometry every <= 5 mm, validates the sampled path against the true
obstacle geometry and the bounds, and returns a :class:`PlanResult` whose ``status`` is
``ok`` only when the path keeps the margin asked for (docs/contract.md, Path document): its
clearance (robot disk to every obstacle and the bounds) is at least :func:`required_clearance`,
which is the margin delta itself unless the start or the goal is closer than that to an
obstacle. A path that collides, leaves the bounds or keeps less than that is ``unsafe``, with a
``reason`` naming the obstacle and the clearance against the margin.

A :class:`~nav.planners.base.Budget` bounds the time and memory of a planning and lets it be
canceled: past it the result is ``no_path`` with reason ``too_complex`` (or ``canceled``).
Units: mm, ms.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
import numpy as np

import shapely

from nav.errors import (GoalInObstacle, OutOfBounds, PlanningError, StartInCollision,
                        UnknownPlanner)
from nav.planners.base import Budget, DangerCircle, FreeSegment, Planner, RawPlan
from nav.robot import KHEPERA_IV, Robot
from nav.segments import Segment, path_length, sample
from nav.world import Map, polyline_geometry

Point = tuple[float, float]
POLYLINE_STEP_MM = 5.0
#: share of the time budget ``auto`` gives its paper strategy before the exact planner
AUTO_FIRST_SHARE = 0.25
#: the most turning points ``auto``'s paper strategy may place before it gives up (``no_progress``)
#: and the exact planner answers: a greedy loop that wraps a large block vertex by vertex (a wall
#: with sensed things beside it) took up to ~140 turning points and 15 ms to fail; the paths it
#: does find have a handful (at most 17 over the dynamic-worlds bench's replannings)
AUTO_FIRST_MAX_TURNS = 32
#: tolerance (mm) of the margin check: a path keeping margin - 1e-6 mm is ``ok``
MARGIN_TOL_MM = 1e-6


def chord_allowance_mm(robot: Robot = KHEPERA_IV) -> float:
    """How far (mm) a 5 mm chord of the sampled polyline cuts inside an arc of radius R_r (the
    tightest arc a planner draws around an obstacle corner), plus 1e-4 mm: about 0.045 mm for
    the Khepera IV."""
    r = robot.radius_mm
    return math.sqrt(r * r + (POLYLINE_STEP_MM / 2) ** 2) - r + 1e-4


def required_clearance(world: Map, robot: Robot, start: Point, goal: Point, margin_mm: float) -> float:
    """The clearance (mm) a path must keep to be ``ok``: the margin ``margin_mm`` when the start
    and the goal keep it (with the chord allowance to spare); when one of them is closer to an
    obstacle or the bounds than that, the path cannot keep more than what that endpoint has, and
    it must keep that clearance less the chord allowance (never below 0)."""
    a = chord_allowance_mm(robot)
    lim = min(path_clearance(world, robot, np.array([start], dtype=float))[0],
              path_clearance(world, robot, np.array([goal], dtype=float))[0])
    if lim >= margin_mm + a:
        return float(margin_mm)
    return max(min(margin_mm, lim) - a, 0.0)


@dataclass(frozen=True)
class Validation:
    """Result of checking a sampled path: clearance (mm) and, when negative, the culprit."""

    min_clearance_mm: float
    culprit: str | None
    ok: bool


@dataclass(frozen=True)
class PlanResult:
    """The Path document as a plain object (``to_dict`` gives docs/contract.md's JSON)."""

    planner: str
    status: str  # "ok" | "unsafe" | "no_path"
    reason: str | None
    start: Point
    goal: Point
    length_mm: float | None = None
    min_clearance_mm: float | None = None
    plan_time_ms: float = 0.0
    turning_points: tuple[Point, ...] = ()
    danger_circles: tuple[DangerCircle, ...] = ()
    free_segments: tuple[FreeSegment, ...] = ()
    segments: tuple[Segment, ...] = ()
    polyline: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))
    strategy: str | None = None  # for "auto": which planner produced the path

    @property
    def ok(self) -> bool:
        return self.status == "ok"

    def to_dict(self) -> dict:
        d = {
            "planner": self.planner,
            "status": self.status,
            "reason": self.reason,
            "start": [self.start[0], self.start[1]],
            "goal": [self.goal[0], self.goal[1]],
            "length_mm": _round(self.length_mm),
            "min_clearance_mm": _round(self.min_clearance_mm),
            "plan_time_ms": round(self.plan_time_ms, 4),
            "turning_points": [[p[0], p[1]] for p in self.turning_points],
            "danger_circles": [c.to_dict() for c in self.danger_circles],
            "free_segments": [f.to_dict() for f in self.free_segments],
            "segments": [s.to_dict() for s in self.segments],
            "polyline": np.round(self.polyline, 3).tolist(),
        }
        if self.strategy is not None:
            d["strategy"] = self.strategy
        return d


def _round(x: float | None) -> float | None:
    if x is None or not math.isfinite(x):
        return None if x is None else (1e12 if x > 0 else -1e12)
    return round(float(x), 3)


def path_clearance(world: Map, robot: Robot, polyline: np.ndarray) -> tuple[float, str | None]:
    """Smallest clearance (mm) of the robot's disk swept along ``polyline`` to every obstacle and
    the bounds, and the id of the obstacle (or ``"bounds"``) where it is reached. One vectorised
    distance computation over all obstacles (same figures as :meth:`Map.clearance`)."""
    geom = polyline_geometry(polyline)
    c, culprit = math.inf, None
    if world.obstacles:
        # only the obstacles near the path (STRtree), the reach growing until the nearest one
        # is found: an obstacle of clearance <= reach is always among the candidates
        geoms = np.asarray(world.geoms, dtype=object)
        reach = robot.radius_mm + 200.0
        while True:
            idx = world.candidates(geom, reach) if len(world.obstacles) > 64 else np.arange(len(world.obstacles))
            if len(idx):
                d = shapely.distance(geoms[idx], geom) - world._radii[idx] - robot.radius_mm
                k = int(np.argmin(d))
                if d[k] <= reach - robot.radius_mm or len(idx) == len(world.obstacles):
                    c, culprit = float(d[k]), world.obstacles[int(idx[k])].id
                    break
            reach *= 4.0
    bc = world.bounds_clearance(np.asarray(polyline, dtype=float), robot.radius_mm)
    if bc < c:
        c, culprit = bc, "bounds"
    return c, culprit


def validate(world: Map, robot: Robot, polyline: np.ndarray, required_mm: float = 0.0) -> Validation:
    """Clearance of the robot's disk swept along ``polyline`` against every obstacle and the
    bounds. ``ok`` is clearance >= ``required_mm`` (less :data:`MARGIN_TOL_MM`); with 0, touching
    is allowed and overlap is a collision. ``culprit`` names the nearest obstacle (or
    ``"bounds"``) when the check fails."""
    c, culprit = path_clearance(world, robot, polyline)
    ok = c >= required_mm - MARGIN_TOL_MM if required_mm > 0 else c >= -1e-9
    return Validation(c, None if ok else culprit, ok)


def check_endpoints(world: Map, robot: Robot, start: Point, goal: Point, margin_mm: float = 0.0) -> None:
    """Raise StartInCollision / GoalInObstacle / OutOfBounds for unusable endpoints. The goal's
    disk must also keep ``margin_mm`` from the bounds: a goal whose disk touches a bound cannot be
    reached without touching it (the last millimetres of tracking overshoot)."""
    for label, p in (("start", start), ("goal", goal)):
        if not all(math.isfinite(v) for v in p):
            raise PlanningError(f"{label} must be finite numbers", reason=f"invalid_{label}")
    if world.bounds is not None:
        for label, p in (("start", start), ("goal", goal)):
            if not world.bounds.contains_disk(p, robot.radius_mm):
                raise OutOfBounds(
                    f"{label} ({p[0]:g}, {p[1]:g}): the robot's disk does not fit inside the bounds",
                    reason=f"{label}_out_of_bounds",
                )
        gap = world.bounds_clearance(np.array([goal], dtype=float), robot.radius_mm)
        if gap < margin_mm or gap <= 1e-6:  # touching (to rounding) is refused even without a margin
            raise OutOfBounds(
                f"goal ({goal[0]:g}, {goal[1]:g}): the robot's disk comes within {gap:.1f} mm of the bounds, "
                f"less than the margin of {margin_mm:g} mm (keep the goal at least radius + margin = "
                f"{robot.radius_mm + margin_mm:g} mm from every bound)",
                reason="goal_out_of_bounds",
            )
    c, oid = world.point_clearance(start, robot.radius_mm)
    if c < 0:
        raise StartInCollision(f"start ({start[0]:g}, {start[1]:g}) overlaps obstacle {oid!r} by {-c:.1f} mm")
    c, oid = world.point_clearance(goal, robot.radius_mm)
    if c < 0:
        raise GoalInObstacle(f"goal ({goal[0]:g}, {goal[1]:g}) overlaps obstacle {oid!r} by {-c:.1f} mm")


# -- registry -------------------------------------------------------------------------
#: planner name -> "module:Class" (imported on first use)
_REGISTRY = {
    "turning_point": "nav.planners.turning_point:TurningPointPlanner",
    "free_segments": "nav.planners.free_segments:FreeSegmentsPlanner",
    "optimal": "nav.planners.optimal:OptimalPlanner",
}
PLANNERS = ("auto", *_REGISTRY)


def make_planner(name: str, world: Map, robot: Robot = KHEPERA_IV, margin_mm: float = 10.0,
                 budget: Budget | None = None, **options) -> Planner:
    """Instantiate a planner by name (``auto`` is not a planner class: use :func:`plan`);
    ``options``: the planner class's own keyword parameters (e.g. ``max_turning_points``)."""
    import importlib

    if name not in _REGISTRY:
        raise UnknownPlanner(f"unknown planner {name!r}; known: {', '.join(PLANNERS)}")
    module, cls = _REGISTRY[name].split(":")
    return getattr(importlib.import_module(module), cls)(world, robot=robot, margin_mm=margin_mm, budget=budget,
                                                                     **options)


def is_simple(world: Map, start: Point, goal: Point, robot: Robot = KHEPERA_IV) -> bool:
    """The paper's split (section 3): a "simple" environment is one the turning point algorithm
    suits: few obstacles and no two of them closer than the robot's diameter (no dangerous free
    segment)."""
    n = len(world.obstacles)
    if n > 3:
        return False
    for i in range(n):
        for j in range(i + 1, n):
            if world.obstacle_distance(i, world.geoms[j]) < robot.diameter_mm:
                return False
    return True


def _finish(world: Map, robot: Robot, name: str, start: Point, goal: Point, raw: RawPlan, t0: float,
            margin_mm: float = 0.0) -> PlanResult:
    segs = tuple(raw.segments)
    poly = sample(segs, POLYLINE_STEP_MM) if segs else np.array([start, goal], dtype=float)
    if len(poly) == 0:
        poly = np.array([start], dtype=float)
    # pin the ends exactly where asked
    poly[0] = start
    poly[-1] = goal
    required = required_clearance(world, robot, start, goal, margin_mm) if margin_mm > 0 else 0.0
    v = validate(world, robot, poly, required)
    status, reason = "ok", None
    if not v.ok:
        status = "unsafe"
        c = v.min_clearance_mm
        if c < -1e-9:
            reason = (
                f"leaves the bounds by {-c:.1f} mm"
                if v.culprit == "bounds"
                else f"collides with obstacle {v.culprit!r} ({-c:.1f} mm overlap)"
            )
        else:
            where = "the bounds" if v.culprit == "bounds" else f"obstacle {v.culprit!r}"
            asked = f"the margin of {margin_mm:g} mm asked" if required == margin_mm else \
                f"the {required:.3f} mm required (margin {margin_mm:g} mm, start or goal closer)"
            reason = f"breaks the margin: passes {c:.3f} mm from {where}, less than {asked}"
    return PlanResult(
        planner=name,
        status=status,
        reason=reason,
        start=start,
        goal=goal,
        length_mm=path_length(segs) if segs else 0.0,
        min_clearance_mm=v.min_clearance_mm,
        plan_time_ms=(time.perf_counter() - t0) * 1e3,
        turning_points=tuple(raw.turning_points),
        danger_circles=tuple(raw.danger_circles),
        free_segments=tuple(raw.free_segments),
        segments=segs,
        polyline=poly,
    )


def plan(
    world: Map,
    start: Point,
    goal: Point,
    planner: str = "auto",
    robot: Robot = KHEPERA_IV,
    margin_mm: float = 10.0,
    budget: Budget | None = None,
) -> PlanResult:
    """Plan with the named planner and return the validated Path document.

    ``auto`` runs the paper's strategy that fits the map (turning point when simple, free
    segments otherwise) and falls back to the exact planner when that strategy fails or is
    unsafe (collides or breaks the margin), so it finds a path whenever one exists within the
    budget. The paper strategy gets a quarter of the budget's time and at most
    :data:`AUTO_FIRST_MAX_TURNS` turning points. Raises :class:`UnknownPlanner` for a bad name; every planning failure becomes a
    ``no_path`` result with its ``reason`` (``too_complex`` past the ``budget``'s time or
    memory, ``canceled`` when it was canceled).
    """
    start = (float(start[0]), float(start[1]))
    goal = (float(goal[0]), float(goal[1]))
    if planner not in PLANNERS:
        raise UnknownPlanner(f"unknown planner {planner!r}; known: {', '.join(PLANNERS)}")
    t0 = time.perf_counter()
    try:
        check_endpoints(world, robot, start, goal, margin_mm)
    except PlanningError as e:
        return PlanResult(planner, "no_path", e.reason, start, goal, plan_time_ms=(time.perf_counter() - t0) * 1e3,
                          strategy=None)
    if planner == "auto":
        first = "turning_point" if is_simple(world, start, goal, robot) else "free_segments"
        # the paper strategy gets a quarter of the time: the exact planner keeps the rest
        res = _run(world, robot, first, start, goal, margin_mm, t0,
                   budget.share(AUTO_FIRST_SHARE) if budget is not None else None,
                   max_turning_points=AUTO_FIRST_MAX_TURNS)
        if not res.ok and res.reason not in ("canceled",):
            res = _run(world, robot, "optimal", start, goal, margin_mm, t0, budget)
        return _relabel(res, "auto", t0)
    return _run(world, robot, planner, start, goal, margin_mm, t0, budget)


def _run(world: Map, robot: Robot, name: str, start: Point, goal: Point, margin_mm: float, t0: float,
         budget: Budget | None = None, **options) -> PlanResult:
    p = make_planner(name, world, robot, margin_mm, budget, **options)
    try:
        raw = p.compute(start, goal)
        if budget is not None:
            budget.check(name)
    except PlanningError as e:
        return PlanResult(name, "no_path", e.reason, start, goal, plan_time_ms=(time.perf_counter() - t0) * 1e3)
    except MemoryError:  # the interpreter's own limit: the map is too complex for this machine
        return PlanResult(name, "no_path", "too_complex", start, goal,
                          plan_time_ms=(time.perf_counter() - t0) * 1e3)
    return _finish(world, robot, name, start, goal, raw, t0, margin_mm)


def _relabel(res: PlanResult, name: str, t0: float) -> PlanResult:
    from dataclasses import replace

    return replace(res, planner=name, strategy=res.planner, plan_time_ms=(time.perf_counter() - t0) * 1e3)
