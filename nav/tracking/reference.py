"""The time-parameterised reference of the paper's section 4 (docs/paper-reading.md, "Trajectory and
tracking").

A path made of :class:`~nav.segments.Line` and :class:`~nav.segments.Arc` pieces becomes a
reference trajectory ``(x_r, y_r, theta_r, v_r, w_r)``: the reference point moves along the path
with a speed profile ``v_r(s)`` over the arc length ``s`` and ``w_r = kappa(s) v_r``, i.e.
``+-v_r / R`` on arcs (sign of the sweep) and 0 on lines.

Speed profile
-------------
The reference speed is the largest one that satisfies, everywhere along the path,

* ``v_r <= v_c``, the cruise speed;
* on an arc of radius R, the wheel speeds of equation (5) of the reference motion,
  ``v_r +- L w_r / 2 = v_r (1 +- L / (2 R))``, stay within ``headroom * max_wheel_speed``
  (the headroom leaves the controller room to correct errors), and optionally ``|w_r| <= w_max``;
* ``|d(v_r^2)/ds| <= 2 a_max`` (acceleration and braking limited by ``a_max``), with
  ``v_r = 0`` at the start, at the end and at any corner (a joint where the heading jumps).

That is the trapezoidal profile of a straight path, with extra slow-downs before and on tight
arcs. It is computed exactly on a fine grid of arc length: the envelope
``v^2(s) = min_k (lim_k^2 + 2 a_max |s - s_k|)`` is evaluated with two running minima (forward
and backward), and between grid nodes ``v^2`` is linear in ``s`` (constant acceleration), which
gives the time of each interval in closed form, ``dt = 2 ds / (v_0 + v_1)``.

At a corner the reference stops and then turns on the spot at ``corner_turn_rate`` (a short
dwell), so that even a path with corners has a well defined reference. The planners' paths are
tangent-joined and have no corners. The heading ``theta_r`` is continuous (it is not wrapped to
(-pi, pi]) along tangent-joined pieces; controllers wrap the heading error.

Units: mm, mm/s, mm/s^2, rad, rad/s, s.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Sequence

import numpy as np

from nav.kinematics import wrap_angle
from nav.robot import KHEPERA_IV, Robot
from nav.segments import Arc, Line, Segment

#: pieces shorter than this (mm) are dropped
MIN_PIECE_MM = 1e-9
#: a heading jump larger than this (rad) at a joint makes it a corner (stop and turn)
CORNER_RAD = 1e-3


@dataclass(frozen=True, slots=True)
class RefState:
    """The reference at one instant.

    x, y (mm), theta (rad, continuous), v (mm/s), w (rad/s), v_dot (mm/s^2), s (mm, arc length
    from the path start) and ``done`` (the reference has reached the path's end and stays there).
    """

    x: float
    y: float
    theta: float
    v: float
    w: float
    v_dot: float
    s: float
    done: bool


class Reference:
    """A time-parameterised reference built from a list of Line/Arc pieces.

    Parameters: ``segments`` (tangent-joined pieces, zero-length pieces are ignored),
    ``cruise_speed_mm_s`` (v_c), ``accel_mm_s2`` (a_max, capped at the robot's acceleration
    limit), ``robot`` (wheel distance L and wheel speed limit), ``wheel_headroom`` (fraction of
    the wheel speed limit the reference may use, 0 < headroom <= 1), ``max_w_rad_s`` (optional
    limit on |w_r|), ``corner_turn_rate_rad_s`` (turning rate on the spot at corners),
    ``start_point`` and ``heading`` (for a path that is a single point: where it is and which
    heading the reference holds; default the first piece's start and heading 0). ``heading`` is
    also the robot's heading at the start: when it differs from the path's first heading by more
    than ``start_turn_min_rad`` (default pi/2: the robot faces away from the path), the reference
    first turns on the spot, as at a corner, instead of asking the controller to swing round.
    ``skip_below_mm``: a path shorter than this in all is not driven (the reference is the start
    point, holding ``heading``): a goal already within the goal tolerance of the robot must not
    make it turn on the spot, up to 180 degrees, to drive a few millimetres (pass the goal
    tolerance; default 0: every path is driven). ``start_speed_mm_s``: the speed at the start
    (default 0; a replanned reference starts at the robot's speed, so that the commanded speed
    does not jump; capped by the first piece's limit, 0 when the reference turns on the spot first).
    """

    def __init__(
        self,
        segments: Sequence[Segment],
        cruise_speed_mm_s: float = 200.0,
        accel_mm_s2: float = 300.0,
        robot: Robot = KHEPERA_IV,
        wheel_headroom: float = 0.8,
        max_w_rad_s: float | None = None,
        corner_turn_rate_rad_s: float = 1.5,
        start_turn_min_rad: float = math.pi / 2,
        start_point: tuple[float, float] | None = None,
        heading: float | None = None,
        grid_step_mm: float = 2.0,
        max_grid_nodes: int = 60_000,
        skip_below_mm: float = 0.0,
        start_speed_mm_s: float = 0.0,
    ) -> None:
        for name, value in (
            ("cruise_speed_mm_s", cruise_speed_mm_s),
            ("accel_mm_s2", accel_mm_s2),
            ("corner_turn_rate_rad_s", corner_turn_rate_rad_s),
            ("grid_step_mm", grid_step_mm),
        ):
            if not (value > 0.0 and math.isfinite(value)):
                raise ValueError(f"{name} must be a positive finite number, got {value!r}")
        if not (0.0 < wheel_headroom <= 1.0):
            raise ValueError(f"wheel_headroom must be in (0, 1], got {wheel_headroom!r}")
        if max_w_rad_s is not None and not (max_w_rad_s > 0.0):
            raise ValueError(f"max_w_rad_s must be > 0, got {max_w_rad_s!r}")
        self.robot = robot
        self.wheel_limit = wheel_headroom * robot.max_wheel_speed_mm_s
        self.cruise_speed = min(float(cruise_speed_mm_s), self.wheel_limit)
        self.accel = min(float(accel_mm_s2), robot.max_accel_mm_s2)
        self.max_w = max_w_rad_s
        self.turn_rate = float(corner_turn_rate_rad_s)
        #: the speed the reference starts at (a replanned reference takes over at the robot's speed)
        self.start_speed = max(float(start_speed_mm_s), 0.0) if math.isfinite(start_speed_mm_s) else 0.0

        pieces = [p for p in segments if p.length > MIN_PIECE_MM]
        if pieces and sum(p.length for p in pieces) < skip_below_mm:
            # already there: hold the start (where the robot is), never turn round for it
            start_point = tuple(map(float, pieces[0].start_point)) if start_point is None else start_point
            pieces = []
        self.pieces: tuple[Segment, ...] = tuple(pieces)
        if pieces:
            self.start_point = tuple(map(float, pieces[0].start_point))
        elif start_point is not None:
            self.start_point = (float(start_point[0]), float(start_point[1]))
        elif segments:
            self.start_point = tuple(map(float, segments[0].start_point))
        else:
            raise ValueError("a reference needs at least one piece or a start_point")
        lengths = np.array([p.length for p in pieces], dtype=float)
        self._s0 = np.concatenate([[0.0], np.cumsum(lengths)])  # piece k spans [_s0[k], _s0[k+1]]
        self.length_mm = float(self._s0[-1])

        # continuous heading: a 2 pi offset per piece so that it joins the previous piece's end
        offsets: list[float] = []
        corner_turn: list[float] = []  # heading change at the start of piece k (0 for tangent)
        prev_end: float | None = heading if heading is not None else None
        for p in pieces:
            h0 = p.heading_at(0.0)
            if prev_end is None:
                off = 0.0
                turn = 0.0
            else:
                off = 2.0 * math.pi * round((prev_end - h0) / (2.0 * math.pi))
                turn = (h0 + off) - prev_end
                if abs(turn) > math.pi:  # take the short way round
                    off -= math.copysign(2.0 * math.pi, turn)
                    turn = (h0 + off) - prev_end
            offsets.append(off)
            if len(offsets) == 1:
                # the robot's own heading (``heading``) vs the path's: turn on the spot first
                # when the robot faces away from the path by more than ``start_turn_min_rad``
                corner_turn.append(turn if heading is not None and abs(turn) > start_turn_min_rad else 0.0)
            else:
                corner_turn.append(turn if abs(turn) > CORNER_RAD else 0.0)
            prev_end = p.heading_at(p.length) + off
        self._offsets = offsets
        if pieces:
            self.start_heading = float(pieces[0].heading_at(0.0) + offsets[0])
            self.final_heading = float(prev_end)
            self.end_point = tuple(map(float, pieces[-1].end_point))
        else:
            self.start_heading = self.final_heading = float(heading) if heading is not None else 0.0
            self.end_point = self.start_point
        self._build_profile(lengths, corner_turn, grid_step_mm, max_grid_nodes)

    # -- speed profile --------------------------------------------------------------------
    def speed_limit(self, piece: Segment) -> float:
        """The steady speed limit (mm/s) on one piece: cruise speed, and on arcs the wheel speed
        (and optional |w_r|) limit of the reference motion."""
        lim = self.cruise_speed
        k = abs(piece.curvature())
        if k > 0.0:
            lim = min(lim, self.wheel_limit / (1.0 + 0.5 * self.robot.wheel_distance_mm * k))
            if self.max_w is not None:
                lim = min(lim, self.max_w / k)
        return lim

    def _build_profile(self, lengths: np.ndarray, corner_turn: list[float], step: float, max_nodes: int) -> None:
        n_pieces = len(lengths)
        if n_pieces == 0:
            self._s = np.zeros(1)
            self._v = np.zeros(1)
            self._t = np.zeros(1)
            self._acc = np.zeros(0)
            self._dwell = np.zeros(0, dtype=bool)
            self._dwell_turn = np.zeros(0)
            self._piece_of = np.zeros(0, dtype=int)
            self.duration_s = 0.0
            return
        step = max(step, self.length_mm / max_nodes)
        s_parts, lim_parts, piece_parts = [], [], []
        for k, p in enumerate(self.pieces):
            n = max(1, int(math.ceil(lengths[k] / step)))
            s_parts.append(self._s0[k] + np.linspace(0.0, lengths[k], n + 1)[:-1])
            lim_parts.append(np.full(n, self.speed_limit(p)))
            piece_parts.append(np.full(n, k))
        s = np.concatenate(s_parts + [[self.length_mm]])
        piece_of = np.concatenate(piece_parts)  # piece of interval i = [s_i, s_i+1]
        lim_iv = np.concatenate(lim_parts)  # limit on interval i
        # node limit: the smaller of the two intervals it joins; 0 at both ends and corners
        lim = np.empty(len(s))
        lim[0] = min(self.start_speed, lim_iv[0]) if corner_turn[0] == 0.0 else 0.0
        lim[-1] = 0.0
        lim[1:-1] = np.minimum(lim_iv[:-1], lim_iv[1:])
        starts = np.searchsorted(s, self._s0[1:-1])  # node index of each interior joint
        for k in range(1, n_pieces):
            if corner_turn[k] != 0.0:
                lim[starts[k - 1]] = 0.0
        # v^2(s) = min_j (lim_j^2 + 2 a |s - s_j|): forward and backward running minima
        a2 = 2.0 * self.accel
        l2 = lim * lim
        fwd = a2 * s + np.minimum.accumulate(l2 - a2 * s)
        bwd = -a2 * s + np.minimum.accumulate((l2 + a2 * s)[::-1])[::-1]
        v2 = np.maximum(np.minimum(fwd, bwd), 0.0)
        v = np.sqrt(v2)
        ds = np.diff(s)
        vsum = v[:-1] + v[1:]
        with np.errstate(divide="ignore", invalid="ignore"):
            dt = np.where(vsum > 0.0, 2.0 * ds / vsum, 0.0)
            acc = np.where(ds > 0.0, (v2[1:] - v2[:-1]) / (2.0 * ds), 0.0)
        # corners: insert a dwell interval (s fixed, v = 0) turning on the spot
        dwell = np.zeros(len(ds), dtype=bool)
        dwell_turn = np.zeros(len(ds))
        if any(corner_turn):
            corner_at = {int(starts[k - 1]): corner_turn[k] for k in range(1, n_pieces) if corner_turn[k] != 0.0}
            if corner_turn[0] != 0.0:
                corner_at[0] = corner_turn[0]
            # a dwell node (s fixed, v = 0) before interval i for each corner at i (numpy inserts:
            # the same arrays as the node-by-node loop, without the Python loop over ~L/2 nodes)
            at = np.array(sorted(corner_at), dtype=np.intp)
            turns = np.array([corner_at[int(i)] for i in at], dtype=float)
            s = np.concatenate([s[:1], np.insert(s[1:], at, s[at])])
            v = np.concatenate([v[:1], np.insert(v[1:], at, 0.0)])
            dt = np.insert(dt, at, np.abs(turns) / self.turn_rate)
            acc = np.insert(acc, at, 0.0)
            piece_of = np.insert(piece_of, at, piece_of[at]).astype(int)
            dwell = np.insert(dwell, at, True)
            dwell_turn = np.insert(dwell_turn, at, turns)
        self._s = s
        self._v = v
        self._t = np.concatenate([[0.0], np.cumsum(dt)])
        self._acc = acc
        self._dwell = dwell
        self._dwell_turn = dwell_turn
        self._piece_of = piece_of
        self.duration_s = float(self._t[-1])

    # -- queries --------------------------------------------------------------------------
    def _piece_index(self, s: float) -> int:
        k = int(np.searchsorted(self._s0, s, side="right")) - 1
        return min(max(k, 0), len(self.pieces) - 1)

    def pose_at_s(self, s: float, piece: int | None = None) -> tuple[float, float, float, float]:
        """(x, y, theta, curvature) of the path at arc length ``s`` (clamped to the path)."""
        if not self.pieces:
            return self.start_point[0], self.start_point[1], self.start_heading, 0.0
        s = min(max(s, 0.0), self.length_mm)
        k = self._piece_index(s) if piece is None else piece
        p = self.pieces[k]
        u = s - self._s0[k]
        x, y = p.point_at(u)
        return float(x), float(y), float(p.heading_at(u) + self._offsets[k]), p.curvature()

    def speed_at_s(self, s: float) -> float:
        """The profile's speed v_r (mm/s) at arc length ``s``."""
        if self.length_mm <= 0.0:
            return 0.0
        return float(np.interp(s, self._s, self._v))

    def time_at_s(self, s: float) -> float:
        """The time (s) at which the reference passes arc length ``s`` (the first time, before a
        corner's dwell); for resuming a paused mission from the robot's progress."""
        if self.length_mm <= 0.0:
            return 0.0
        s = min(max(s, 0.0), self.length_mm)
        i = int(np.searchsorted(self._s, s, side="left"))
        if i <= 0:
            return 0.0
        i = min(i, len(self._s) - 1)
        s0, s1 = float(self._s[i - 1]), float(self._s[i])
        t0, t1 = float(self._t[i - 1]), float(self._t[i])
        if s1 <= s0:
            return t0
        v0, v1 = float(self._v[i - 1]), float(self._v[i])
        a = (v1 * v1 - v0 * v0) / (2.0 * (s1 - s0))
        d = s - s0
        if abs(a) < 1e-12:
            return t0 + (d / v0 if v0 > 0 else 0.0)
        vs = math.sqrt(max(v0 * v0 + 2.0 * a * d, 0.0))
        return min(t0 + (vs - v0) / a, t1)

    def sample(self, t: float) -> RefState:
        """The reference at time ``t`` (s since its start). Before 0 it waits at the start; from
        ``duration_s`` on it stays at the end with ``v = w = 0`` and ``done`` set."""
        if t >= self.duration_s or len(self._t) < 2:
            x, y, th, _ = self.pose_at_s(self.length_mm)
            return RefState(x, y, self.final_heading, 0.0, 0.0, 0.0, self.length_mm, True)
        if t <= 0.0:
            x, y, th, curv = self.pose_at_s(0.0)
            v0 = float(self._v[0])
            return RefState(x, y, th, v0, v0 * curv, 0.0, 0.0, False)
        i = int(np.searchsorted(self._t, t, side="right")) - 1
        i = min(max(i, 0), len(self._t) - 2)
        tau = float(t - self._t[i])
        k = int(self._piece_of[i])
        if self._dwell[i]:
            s = float(self._s[i])
            x, y, th, _ = self.pose_at_s(s, k)
            span = float(self._t[i + 1] - self._t[i])
            turn = float(self._dwell_turn[i])
            frac = tau / span if span > 0 else 1.0
            w = turn / span if span > 0 else 0.0
            return RefState(x, y, th - turn * (1.0 - frac), 0.0, w, 0.0, s, False)
        a = float(self._acc[i])
        v0 = float(self._v[i])
        v = max(v0 + a * float(tau), 0.0)
        s = float(self._s[i] + v0 * tau + 0.5 * a * tau * tau)
        s = min(max(s, float(self._s[i])), float(self._s[i + 1]))
        x, y, th, kappa = self.pose_at_s(s, k)
        return RefState(x, y, th, v, kappa * v, a, s, False)

    def nearest_s(self, x: float, y: float, hint: float | None = None, window_mm: float = 1000.0) -> float:
        """Arc length (mm) of the path point nearest to (x, y).

        With ``hint`` (a previous progress value) only the pieces within ``window_mm`` of it are
        searched, so that a path that passes twice near the same place is not mistaken for
        progress; without it the whole path is searched. Ties go to the point nearest the hint.
        """
        if not self.pieces:
            return 0.0
        lo, hi = 0, len(self.pieces)
        if hint is not None:
            lo = self._piece_index(max(hint - window_mm, 0.0))
            hi = self._piece_index(min(hint + window_mm, self.length_mm)) + 1
        best_d, best_s = math.inf, 0.0
        for k in range(lo, hi):
            u = _project(self.pieces[k], x, y)
            px, py = self.pieces[k].point_at(u)
            d = math.hypot(px - x, py - y)
            s = float(self._s0[k] + u)
            if d < best_d - 1e-9 or (
                abs(d - best_d) <= 1e-9 and hint is not None and abs(s - hint) < abs(best_s - hint)
            ):
                best_d, best_s = d, s
        return best_s

    def distance_remaining(self, s: float) -> float:
        """Path length (mm) left from arc length ``s`` to the end."""
        return max(self.length_mm - s, 0.0)


def _project(p: Segment, x: float, y: float) -> float:
    """Arc length along piece ``p`` of the point nearest to (x, y)."""
    if isinstance(p, Line):
        dx, dy = p.end[0] - p.start[0], p.end[1] - p.start[1]
        L2 = dx * dx + dy * dy
        if L2 <= 0.0:
            return 0.0
        t = ((x - p.start[0]) * dx + (y - p.start[1]) * dy) / L2
        return min(max(t, 0.0), 1.0) * math.sqrt(L2)
    assert isinstance(p, Arc)
    ang = math.atan2(y - p.center[1], x - p.center[0])
    rel = wrap_angle(ang - p.start_angle) * (1.0 if p.sweep >= 0 else -1.0)
    if rel < 0.0:
        rel += 2.0 * math.pi
    span = abs(p.sweep)
    if rel <= span:
        return rel * p.radius
    # outside the arc's span: the nearer end
    ex0, ey0 = p.start_point
    ex1, ey1 = p.end_point
    return 0.0 if math.hypot(ex0 - x, ey0 - y) <= math.hypot(ex1 - x, ey1 - y) else p.length


#: a back-out move ends this far beyond the margin (mm), so that the planner's own margin check
#: at the new start never fails on rounding
BACK_OUT_EXTRA_MM = 1.0


def back_out(world, robot: Robot, start: tuple[float, float], margin_mm: float) -> Line | None:
    """The short straight move a robot whose disk is within ``margin_mm`` of an obstacle or a
    bound (e.g. touching it) drives before its planned path: along the escape direction (away
    from what is nearest) until the clearance is ``margin_mm`` (+ 1 mm); turning on the spot
    first is safe for a round robot. None when the start keeps the margin, or when no straight
    escape exists (then the mission's result tells of any contact). Plan from the move's end and
    drive ``[move, *path]``. ``world`` is a :class:`nav.world.Map`. Units: mm."""
    want = float(margin_mm) + BACK_OUT_EXTRA_MM
    c0, _ = world.point_clearance(start, robot.radius_mm)
    if c0 >= float(margin_mm):
        return None
    esc = world.escape(start, robot.radius_mm, want, max_mm=max(want - min(c0, 0.0), 0.0) + 100.0)
    if esc is None:
        return None
    return Line((float(start[0]), float(start[1])), (float(esc[0][0]), float(esc[0][1])))


def plan_backing_out(world, start: tuple[float, float], goal: tuple[float, float], planner: str = "auto",
                     robot: Robot = KHEPERA_IV, margin_mm: float = 10.0, budget=None):
    """:func:`nav.planning.plan` from where the robot will be after :func:`back_out` (or from
    ``start`` when it keeps the margin): ``(move or None, PlanResult, Path document)``; the Path
    document then carries ``back_out: {"from", "to", "length_mm"}``. Drive ``[move, *segments]``.
    ``budget`` (:class:`nav.planners.base.Budget`) bounds the planning's time and memory.
    The mission (service), ``POST /plan`` and ``khepera-nav simulate`` all plan this way."""
    from nav.planning import plan

    move = back_out(world, robot, start, margin_mm)
    res = plan(world, move.end if move else start, goal, planner, robot, margin_mm, budget=budget)
    doc = res.to_dict()
    if move is not None:
        doc["back_out"] = {"from": list(move.start), "to": list(move.end), "length_mm": round(move.length, 3)}
    return move, res, doc
