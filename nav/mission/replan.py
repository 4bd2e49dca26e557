"""Replanning around sensed obstacles: :class:`Replanner`.

:meth:`Replanner.conflicts` answers "does the rest of the current path come within the safety
margin of a sensed obstacle?", for a moving obstacle anywhere it will be over the next
``horizon_s`` seconds (the swept capsule from its place now to its predicted place then).
:meth:`Replanner.replan` plans again from the current pose to the mission's goal with the
mission's planner on the known map plus the sensed obstacles as circles (a moving one as a row
of circles along its predicted sweep), within a :class:`~nav.planners.base.Budget` of
``budget_s`` (well under a control period: the paper's strategies take about a millisecond;
``auto`` falls back to the exact planner). A circle that would overlap the robot's own disk is
cut to its far side (the robot cannot be inside something: the estimate is too big there, but the
thing is on that side).

The new reference starts at the robot's pose and at the current reference speed
(:class:`~nav.tracking.reference.Reference` ``start_speed_mm_s``), so the commanded speed does
not jump. Units: mm, mm/s, s.
"""

from __future__ import annotations

import math
import time
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from nav.perception import SensedObstacle
from nav.planners.base import Budget
from nav.robot import KHEPERA_IV, Robot
from nav.segments import Segment
from nav.tracking.reference import Reference, plan_backing_out
from nav.world import CircleObstacle, Map

__all__ = ["DynamicParts", "Replan", "Replanner", "dynamic_parts"]


@dataclass(frozen=True)
class Replan:
    """One replanning: ``ok`` (a path was found), the ``reference`` to drive (None when not ok),
    the Path ``document`` (``source: "replan"``), the planner's ``plan_time_ms`` (wall time), the
    obstacles planned around (``circles``), and ``reason`` when not ok."""

    ok: bool
    reference: Reference | None
    document: dict
    plan_time_ms: float
    circles: tuple[CircleObstacle, ...]
    reason: str | None = None
    back_out: Segment | None = None

    @property
    def over_budget(self) -> bool:
        """No path because the planning ran out of its time or memory budget (``too_complex``):
        not a proof that none exists (:class:`~nav.mission.MissionRun` keeps its current path
        and tries again)."""
        return not self.ok and (self.reason or "").endswith(": too_complex")


class Replanner:
    """Parameters at construction (mm, mm/s, mm/s^2, s).

    ``world``: the known map (None: nothing known; bounds then come from nowhere); ``goal``
    (x, y mm); ``planner``/``margin_mm``: the mission's; ``speed_mm_s``/``accel_mm_s2``/
    ``tolerance_mm``: the reference's; ``horizon_s``/``sweep_step_s``: how far ahead a moving
    obstacle is predicted and the spacing of its predicted circles; ``budget_s``: the planning's
    time limit; ``min_interval_s``: at most one replanning this often on a conflict;
    ``wait_period_s``: while waiting (no path), try again this often (and whenever perception
    changes); ``check_step_mm``: the path's sampling for the conflict check; ``inflate_mm``: the
    circles planned around are this much larger than the sensed ones (a cluster grows as more of
    the thing is seen: the new path then still keeps the margin, no replanning at each growth);
    ``plan_radius_mm``: only sensed obstacles within this of the robot are planned around (the
    others are met again by the conflict check when nearer: the planning stays small);
    ``check_period_s``: unused (kept for callers; the conflict check runs at each new sensor
    reading, see :meth:`nav.mission.MissionRun.feed_proximity`); ``lookahead_mm``: only the
    stretch of the rest of the path this long is checked (hysteresis: the current path is kept
    while it stays valid); ``time_slack_s``: a moving obstacle is checked against a path point
    at the times the robot may be there (see :meth:`conflicts`); ``inside_tolerance_mm``: with
    the robot already within the margin of an obstacle, a path only conflicts with it where it
    goes this much deeper; ``stuck_replan_s``: a robot held this long by the safety layer on a
    path without conflict plans again from where it stands (every ``wait_period_s``);
    ``window_factor``/``window_slack_mm``/``window_pad_mm``: the replanning plans first around the
    sensed circles within an ellipse about the robot and the goal only, and around all of them
    when the path found is longer than the ellipse's bound (see :meth:`_window`; None: always
    around all); ``far_hold_mm``/``far_hold_s``: a conflict only with static obstacles farther
    than this from the robot's rim replans at most this often (see :meth:`urgent`; 0 s, the
    default: off -- measured worse on the bench worlds, docs/perception.md)."""

    def __init__(
        self,
        world: Map | None,
        goal: tuple[float, float],
        planner: str = "auto",
        robot: Robot = KHEPERA_IV,
        margin_mm: float = 10.0,
        *,
        speed_mm_s: float = 200.0,
        accel_mm_s2: float = 300.0,
        tolerance_mm: float = 20.0,
        safety_margin_mm: float | None = None,
        horizon_s: float = 3.0,
        sweep_step_s: float = 0.5,
        budget_s: float = 0.012,
        min_interval_s: float = 0.1,
        wait_period_s: float = 0.5,
        check_step_mm: float = 20.0,
        inflate_mm: float = 40.0,
        plan_radius_mm: float = 3000.0,
        check_period_s: float = 0.1,
        lookahead_mm: float = 1500.0,
        time_slack_s: float = 1.0,
        inside_tolerance_mm: float = 30.0,
        stuck_replan_s: float = 1.0,
        window_factor: float | None = 1.5,
        window_slack_mm: float = 1000.0,
        window_pad_mm: float = 5.0,
        far_hold_mm: float = 700.0,
        far_hold_s: float = 0.0,
    ) -> None:
        if not (budget_s > 0 and horizon_s >= 0 and sweep_step_s > 0 and check_step_mm > 0):
            raise ValueError("Replanner: budget_s, sweep_step_s, check_step_mm must be > 0 and horizon_s >= 0")
        self.world = world
        self.goal = (float(goal[0]), float(goal[1]))
        self.planner = planner
        self.robot = robot
        self.margin_mm = float(margin_mm)
        #: the clearance the rest of the path must keep from sensed obstacles (default: the margin)
        self.safety_margin_mm = self.margin_mm if safety_margin_mm is None else float(safety_margin_mm)
        self.speed_mm_s = float(speed_mm_s)
        self.accel_mm_s2 = float(accel_mm_s2)
        self.tolerance_mm = float(tolerance_mm)
        self.horizon_s = float(horizon_s)
        self.sweep_step_s = float(sweep_step_s)
        self.budget_s = float(budget_s)
        self.min_interval_s = float(min_interval_s)
        self.wait_period_s = float(wait_period_s)
        self.check_step_mm = float(check_step_mm)
        self.inflate_mm = float(inflate_mm)
        self.plan_radius_mm = float(plan_radius_mm)
        self.check_period_s = float(check_period_s)
        self.lookahead_mm = float(lookahead_mm)
        self.time_slack_s = float(time_slack_s)
        self.inside_tolerance_mm = float(inside_tolerance_mm)
        self.stuck_replan_s = float(stuck_replan_s)
        if not (far_hold_mm >= 0.0 and far_hold_s >= 0.0):
            raise ValueError("Replanner: far_hold_mm and far_hold_s must be >= 0")
        self.far_hold_mm = float(far_hold_mm)
        self.far_hold_s = float(far_hold_s)
        if window_factor is not None and not (window_factor >= 1.0 and window_slack_mm >= 0.0 and window_pad_mm >= 0.0):
            raise ValueError("Replanner: window_factor must be >= 1, window_slack_mm and window_pad_mm >= 0")
        self.window_factor = None if window_factor is None else float(window_factor)
        self.window_slack_mm = float(window_slack_mm)
        self.window_pad_mm = float(window_pad_mm)
        #: replannings planned within the window first, and those of them planned again around all
        self.windowed = 0
        self.window_misses = 0
        # the planners are imported on first use: import them now, not in the first replanning
        import nav.planners.free_segments  # noqa: F401
        import nav.planners.optimal  # noqa: F401
        import nav.planners.turning_point  # noqa: F401

        _warm_up(planner, robot)
        self._poly_ref: Reference | None = None
        self._poly = np.zeros((0, 3))

    # -- the conflict check ------------------------------------------------------------------------
    def _polyline(self, reference: Reference) -> np.ndarray:
        """(s, x, y) rows every ``check_step_mm`` along ``reference`` (cached for the last one)."""
        if reference is not self._poly_ref:
            L = reference.length_mm
            n = max(int(math.ceil(L / self.check_step_mm)), 1)
            rows = []
            for s in np.linspace(0.0, L, n + 1):
                x, y, _, _ = reference.pose_at_s(float(s))
                rows.append((float(s), x, y))
            self._poly = np.asarray(rows, dtype=float)
            self._poly_ref = reference
        return self._poly

    def __getstate__(self) -> dict:
        # a copy for another process (a replanning off the tick) leaves the sampling cache out
        state = dict(self.__dict__)
        state["_poly_ref"], state["_poly"] = None, np.zeros((0, 3))
        return state

    def prepare(self, reference: Reference) -> np.ndarray:
        """The (s, x, y) sampling of ``reference`` that :meth:`conflicts` uses, made now (a
        replanning off the control tick makes it in its own thread or process)."""
        return self._polyline(reference)

    def adopt(self, reference: Reference, poly: np.ndarray) -> None:
        """Take the sampling of ``reference`` made by :meth:`prepare` elsewhere (a copy of this
        replanner in another process): the first conflict check on it costs the tick nothing."""
        self._poly_ref, self._poly = reference, np.asarray(poly, dtype=float)

    def sweep(self, ob: SensedObstacle) -> tuple[tuple[float, float], tuple[float, float]]:
        """The obstacle's centre now and at the end of the horizon (equal when static)."""
        c = ob.center
        if ob.velocity is None:
            return c, c
        return c, (c[0] + ob.velocity[0] * self.horizon_s, c[1] + ob.velocity[1] * self.horizon_s)

    def conflicts(self, reference: Reference, s_from: float, pose, sensed: Sequence[SensedObstacle]) -> list[SensedObstacle]:
        """The sensed obstacles the rest of ``reference`` within the look-ahead (from arc length
        ``s_from`` mm to ``s_from + lookahead_mm``) comes within the safety margin of, the robot
        being at ``pose``. The current path is kept while that stretch stays valid (hysteresis:
        what lies further along is checked again when the robot gets there).

        A static obstacle conflicts where the stretch comes within the margin of its circle. A
        moving one is checked against *when* the robot gets there: the path point ``t`` s ahead
        (at the cruise speed) against the obstacle's predicted centres over ``[t - time_slack_s,
        1.5 t + time_slack_s]`` (the robot may be slower than the cruise speed), within the
        horizon (beyond it the prediction says nothing; checked again later). An obstacle the
        robot is already closer to than the margin only conflicts where the path comes closer
        still (the path leads away from it)."""
        if not sensed:
            return []
        poly = self._polyline(reference)
        sel = (poly[:, 0] >= s_from - 1e-9) & (poly[:, 0] <= s_from + self.lookahead_mm)
        rows = poly[sel]
        if len(rows) == 0:
            rows = poly[-1:]
        rest = rows[:, 1:]
        t_at = np.maximum(rows[:, 0] - s_from, 0.0) / max(self.speed_mm_s, 1.0)
        R = self.robot.radius_mm
        m = self.safety_margin_mm
        px, py = float(pose[0]), float(pose[1])
        lo, hi = rest.min(axis=0), rest.max(axis=0)
        out = []
        for ob in sensed:
            a, b = self.sweep(ob)
            reach = ob.radius + R + m
            # cheap rejection: the sweep's box away from the rest's box by more than the reach
            if (min(a[0], b[0]) - reach > hi[0] or max(a[0], b[0]) + reach < lo[0]
                    or min(a[1], b[1]) - reach > hi[1] or max(a[1], b[1]) + reach < lo[1]):
                continue
            here = float(_dist_to_segment(np.array([[px, py]]), a, a)[0]) - ob.radius - R
            # already within the margin (a cluster grown over the robot, something that came
            # close): only a path going deeper by more than inside_tolerance_mm conflicts (the
            # path leads away from it; the safety layer guards the rest)
            need = m if here >= m else here - self.inside_tolerance_mm
            if ob.velocity is None:
                d = _dist_to_segment(rest, a, b) - ob.radius - R
            else:
                t0 = np.maximum(t_at - self.time_slack_s, 0.0)
                t1 = np.minimum(1.5 * t_at + self.time_slack_s, self.horizon_s)
                ok = t0 <= self.horizon_s
                if not ok.any():
                    continue
                vx, vy = ob.velocity
                d = _dist_to_moving(rest[ok], a, (vx, vy), t0[ok], np.maximum(t1[ok], t0[ok])) - ob.radius - R
            if float(d.min()) < need:
                out.append(ob)
        return out

    def urgent(self, hits: Sequence[SensedObstacle], pose) -> bool:
        """A conflict that must be answered now: some obstacle of ``hits`` moves, or its circle
        is within ``far_hold_mm`` of the robot's rim at ``pose``. The others (static and farther:
        a cluster still growing as more of it is seen, seconds away at the cruise speed) are
        answered at most every ``far_hold_s`` (hysteresis: each growth of a far cluster used to
        flip the path from side to side)."""
        R = self.robot.radius_mm
        for ob in hits:
            if ob.velocity is not None:
                return True
            if math.hypot(ob.center[0] - pose[0], ob.center[1] - pose[1]) - ob.radius - R < self.far_hold_mm:
                return True
        return False

    # -- planning ----------------------------------------------------------------------------------
    def circles(self, sensed: Sequence[SensedObstacle], start: tuple[float, float]) -> list[CircleObstacle]:
        """The sensed obstacles as circles for the planner: one per static obstacle, a row along
        the sweep of a moving one; one over the robot's disk at ``start`` is cut to its far side
        (the circle between the robot's rim and the far edge; dropped when too small)."""
        R = self.robot.radius_mm
        out = []
        for ob in sensed:
            a, b = self.sweep(ob)
            n = 0 if a == b else max(int(math.ceil(self.horizon_s / self.sweep_step_s)), 1)
            for k in range(n + 1):
                f = k / n if n else 0.0
                c = (a[0] + f * (b[0] - a[0]), a[1] + f * (b[1] - a[1]))
                r = ob.radius + self.inflate_mm
                d = math.hypot(c[0] - start[0], c[1] - start[1])
                if d - r < R + 1.0:
                    # over the robot's disk: keep the far side (where the thing is), drop the part
                    # over the robot -- a circle shrunk about its own centre would vanish and the
                    # planner would route the robot straight through what stops it
                    if d < 1e-6:
                        continue
                    r = 0.5 * (d + r - R - 1.0)
                    ux, uy = (c[0] - start[0]) / d, (c[1] - start[1]) / d
                    c = (start[0] + ux * (R + 1.0 + r), start[1] + uy * (R + 1.0 + r))
                if r >= 10.0:
                    out.append(CircleObstacle(ob.id if n == 0 else f"{ob.id}@{k}", c, r))
        return out

    def _window(self, circles: list[CircleObstacle], start: tuple[float, float]):
        """``(kept circles, bound mm)`` when some of ``circles`` lie outside the window (else None).

        The window is the ellipse of the points ``p`` with |p - start| + |p - goal| at most the
        bound (``window_factor`` times the straight distance plus ``window_slack_mm``): a path from
        ``start`` to the goal no longer than the bound lies inside it. A circle is left out when
        every point within its radius + the robot's radius + the margin + ``window_pad_mm`` lies
        outside (its centre's sum less twice that reach is beyond the bound): such a path then
        keeps the margin from it."""
        if self.window_factor is None or not circles:
            return None
        gx, gy = self.goal
        sx, sy = start
        bound = self.window_factor * math.hypot(gx - sx, gy - sy) + self.window_slack_mm
        reach = self.robot.radius_mm + self.margin_mm + self.window_pad_mm
        kept = [c for c in circles
                if math.hypot(c.center[0] - sx, c.center[1] - sy) + math.hypot(c.center[0] - gx, c.center[1] - gy)
                - 2.0 * (c.radius + reach) <= bound]
        if len(kept) == len(circles):
            return None
        return kept, bound

    def _plan(self, circles: Sequence[CircleObstacle], start: tuple[float, float], budget: Budget):
        base = self.world
        obstacles = (*(base.obstacles if base is not None else ()), *circles)
        world = Map.build(obstacles, base.bounds if base is not None else None,
                          name=(base.name if base is not None else "map") + "+sensed")
        return plan_backing_out(world, start, self.goal, self.planner, self.robot, self.margin_mm, budget=budget)

    def replan(self, pose, sensed: Sequence[SensedObstacle], start_speed_mm_s: float = 0.0) -> Replan:
        """Plan from ``pose`` (x, y mm, theta rad) to the goal around the map and ``sensed``."""
        t0 = time.perf_counter()
        start = (float(pose[0]), float(pose[1]))
        near = [ob for ob in sensed if math.hypot(ob.center[0] - start[0], ob.center[1] - start[1]) - ob.radius
                <= self.plan_radius_mm + (0.0 if ob.velocity is None else math.hypot(*ob.velocity) * self.horizon_s)]
        circles = self.circles(near, start)
        budget = Budget(self.budget_s)
        move, res, doc = None, None, None
        window = self._window(circles, start)
        if window is not None:
            # first around the circles within the window only (the planning's cost grows fast with
            # the circles): kept when no path exists (none then exists around more obstacles
            # either) or when the path is no longer than the window's bound (then it lies inside
            # the window, where the circles left out cannot reach: it keeps the margin from them)
            kept, bound = window
            move, res, doc = self._plan(kept, start, budget)
            self.windowed += 1
            if res.ok and (move.length if move is not None else 0.0) + float(res.length_mm or 0.0) > bound:
                move, res, doc = None, None, None  # longer than the window: plan around everything
                self.window_misses += 1
        if res is None:
            move, res, doc = self._plan(circles, start, budget)
        doc["source"] = "replan"
        doc["sensed"] = [c.to_dict() for c in circles]
        reference = None
        if res.ok:
            pieces = (move, *res.segments) if move is not None else tuple(res.segments)
            reference = Reference(pieces, cruise_speed_mm_s=self.speed_mm_s, accel_mm_s2=self.accel_mm_s2,
                                  robot=self.robot, start_point=start, heading=float(pose[2]),
                                  skip_below_mm=self.tolerance_mm,
                                  start_speed_mm_s=start_speed_mm_s if move is None else 0.0)
        ms = (time.perf_counter() - t0) * 1e3
        return Replan(res.ok, reference, doc, ms, tuple(circles), None if res.ok else f"{res.status}: {res.reason}",
                      move)


_WARM: set = set()


def _warm_up(planner: str, robot: Robot) -> None:
    """Plan once around a small map (first plannings in a process pay one-off costs of tens of
    milliseconds: imports, caches), so the first replanning fits its budget."""
    if planner in _WARM:
        return
    from nav.planning import plan

    w = Map.build([CircleObstacle("a", (500.0, 50.0), 100.0), CircleObstacle("b", (500.0, -150.0), 100.0)],
                  name="warm-up")
    try:
        plan(w, (0.0, 0.0), (1000.0, 0.0), planner, robot, 10.0)
    except Exception:  # noqa: BLE001 - an unknown planner fails later, where it is handled
        return
    _WARM.add(planner)


def _dist_to_moving(pts: np.ndarray, c, v, t0: np.ndarray, t1: np.ndarray) -> np.ndarray:
    """Distances (mm) from each row of ``pts`` to the segment its own times ``t0``..``t1`` (s)
    cut out of the straight track ``c + v t`` (mm, mm/s)."""
    vx, vy = v
    ax, ay = c[0] + vx * t0, c[1] + vy * t0
    dx, dy = vx * (t1 - t0), vy * (t1 - t0)
    L2 = dx * dx + dy * dy
    rx, ry = pts[:, 0] - ax, pts[:, 1] - ay
    with np.errstate(invalid="ignore", divide="ignore"):
        t = np.where(L2 > 0.0, np.clip((rx * dx + ry * dy) / np.where(L2 > 0.0, L2, 1.0), 0.0, 1.0), 0.0)
    return np.hypot(rx - t * dx, ry - t * dy)


def _dist_to_segment(pts: np.ndarray, a, b) -> np.ndarray:
    """Distances (mm) from the rows of ``pts`` to the segment a-b."""
    ax, ay = a
    dx, dy = b[0] - ax, b[1] - ay
    L2 = dx * dx + dy * dy
    rx, ry = pts[:, 0] - ax, pts[:, 1] - ay
    if L2 <= 0.0:
        return np.hypot(rx, ry)
    t = np.clip((rx * dx + ry * dy) / L2, 0.0, 1.0)
    return np.hypot(rx - t * dx, ry - t * dy)


@dataclass
class DynamicParts:
    """The three dynamic-world parts of a :class:`~nav.mission.MissionRun` (keyword arguments
    ``perception``, ``replanner``, ``safety``): ``MissionRun(..., **parts.kwargs())``."""

    perception: object | None
    replanner: Replanner | None
    safety: object | None

    def kwargs(self) -> dict:
        return {"perception": self.perception, "replanner": self.replanner, "safety": self.safety}


def dynamic_parts(world: Map | None, goal: tuple[float, float], planner: str = "auto", robot: Robot = KHEPERA_IV,
                  margin_mm: float = 10.0, speed_mm_s: float = 200.0, accel_mm_s2: float = 300.0,
                  tolerance_mm: float = 20.0, *, perception: bool = True, safety: bool = True,
                  replan: bool = True) -> DynamicParts:
    """The perception, replanner and safety monitor of one mission, with the defaults the
    service and the offline simulator share (docs/perception.md). ``perception``/``replan``/
    ``safety`` False leave a part out (``replan`` needs ``perception``)."""
    from nav.mission.safety import SafetyMonitor
    from nav.perception import Perception

    per = Perception(world, robot) if perception else None
    rp = (Replanner(world, goal, planner, robot, margin_mm, speed_mm_s=speed_mm_s, accel_mm_s2=accel_mm_s2,
                    tolerance_mm=tolerance_mm) if replan and per is not None else None)
    # the swept corridor stays inside the planning margin: a path the planner made to pass a
    # known obstacle at the margin must not be stopped by the safety layer beside it
    sm = (SafetyMonitor(robot, max_speed_mm_s=max(speed_mm_s, 1.0), corridor_margin_mm=min(30.0, 0.5 * margin_mm))
          if safety else None)
    return DynamicParts(per, rp, sm)
