"""Perception: IR and ultrasonic readings -> sensed obstacles (circles), pure computation.

Feed it, in any order, the odometry poses (:meth:`Perception.add_pose`) and the sensor readings
(:meth:`Perception.add_proximity`, :meth:`Perception.add_ultrasonic`), each with its stamp on
one clock (s); a reading is placed with the pose at its stamp (interpolated in the pose
history, or the ``pose`` given). Read :meth:`Perception.obstacles` (the sensed circles at a
time, movers moved to where their velocity puts them) and :attr:`Perception.version` (bumped
when an obstacle appears or is forgotten, or a kept one grows or moves notably).

Model (docs/perception.md):

* **Returns to points.** IR: value ``v`` of 0..1023 -> distance ``d = ir_range_mm (1 -
  sqrt(v / 1023))`` from the sensor on the robot's rim along its axis (the inverse of the
  simulator's model, docs/khepera-iv.md); below ``ir_min_value`` nothing. Ultrasonic: a range in
  ``us_min_mm..us_max_mm`` on the sensor axis (null: nothing in that interval). A return whose
  echo may come from a known map obstacle or the bounds (any direction of the beam's cone at
  that range within ``map_tolerance_mm`` of it) is ignored: the map is what the robot knows.
* **Points to clusters.** A point joins the nearest track whose (predicted) circle is within
  ``associate_mm`` of it, else starts a track. A track is a circle around its recent points
  (the last ``point_window_s``, moved by the track's velocity to the current time), padded by
  ``pad_mm`` (a return marks the near surface of something that extends behind it).
* **Velocity.** An alpha-beta filter on the centre of each update's points; reported (else
  None) once the track is older than ``min_age_for_velocity_s`` and its speed exceeds
  ``min_speed_mm_s``; with ``static_hypothesis`` (off by default: measured worse over the bench's
  120 worlds, docs/perception.md) also only while it has *motion evidence* at most
  ``motion_hold_s`` older than its newest return. The static hypothesis comes first (a robot passing a box sees another part of it each
  reading: the centre drifts though nothing moves). Each return is kept with its beam: "something
  on this arc, nothing nearer in the cone". Evidence: every place on a new return's arc lies in
  the free space of an earlier beam of the track, or every place on an earlier return's arc lies
  in the free space of a new beam (:meth:`Perception._static_consistent`,
  :meth:`Perception._seen_free`; free space: in the cone, beyond its minimum range, nearer than
  the range less ``us_range_tol_mm + us_range_tol_rel * d`` (IR: ``ir_range_tol_mm``)).
* **Forgetting.** A beam that passes through a track's centre (free space up to its range or to
  the end of its interval) counts a miss; ``forget_misses`` misses in a row forget it. A track not
  seen for ``static_timeout_s`` (``moving_timeout_s`` when it moves) is forgotten too.

Units: mm, mm/s, rad, s. No I/O, no threads: the caller owns locking.
"""

from __future__ import annotations

import bisect
import math
from collections import deque
from dataclasses import dataclass, field

import numpy as np

from nav.robot import KHEPERA_IV, Robot

__all__ = ["IR_BEARINGS_RAD", "US_BEARINGS_RAD", "Perception", "SensedObstacle", "ir_distance_mm"]

#: IR ring bearings (rad, CCW from the heading; docs/khepera-iv.md order: back-left, left,
#: front-left, front, front-right, right, back-right, back)
IR_BEARINGS_RAD: tuple[float, ...] = tuple(math.radians(d) for d in (135.0, 90.0, 45.0, 0.0, -45.0, -90.0, -135.0, 180.0))
#: ultrasonic bearings (rad): left 90, left 45, front, right 45, right 90 degrees
US_BEARINGS_RAD: tuple[float, ...] = tuple(math.radians(d) for d in (90.0, 45.0, 0.0, -45.0, -90.0))
IR_MAX_VALUE = 1023


def ir_distance_mm(value: float, ir_range_mm: float = 120.0) -> float:
    """Distance (mm) from an IR sensor to what it sees, for a ring value 0..1023 (the inverse of
    ``value = 1023 (1 - d / range)^2``); ``ir_range_mm`` for 0."""
    v = min(max(float(value), 0.0), IR_MAX_VALUE)
    return ir_range_mm * (1.0 - math.sqrt(v / IR_MAX_VALUE))


@dataclass(frozen=True, slots=True)
class SensedObstacle:
    """A sensed obstacle at one time: ``center`` (mm), ``radius`` (mm), ``velocity`` (mm/s, or
    None when static), ``last_seen`` (stamp of the newest return, s), ``stamp`` (the newest
    sample that changed it, s), ``hits`` (returns so far)."""

    id: str
    center: tuple[float, float]
    radius: float
    velocity: tuple[float, float] | None
    last_seen: float
    first_seen: float
    hits: int

    def to_dict(self) -> dict:
        return {"id": self.id, "kind": "circle", "center": [round(self.center[0], 1), round(self.center[1], 1)],
                "radius": round(self.radius, 1),
                "velocity": None if self.velocity is None else [round(self.velocity[0], 1), round(self.velocity[1], 1)],
                "source": "sensed", "last_seen": self.last_seen}


@dataclass
class _Track:
    id: str
    points: deque = field(default_factory=lambda: deque(maxlen=64))  # (stamp, x, y)
    cx: float = 0.0  # filtered centre of the points (mm) at time ``t``
    cy: float = 0.0
    vx: float = 0.0
    vy: float = 0.0
    t: float = 0.0
    first_seen: float = 0.0
    last_seen: float = 0.0
    hits: int = 0
    misses: int = 0
    radius: float = 0.0
    center: tuple[float, float] = (0.0, 0.0)
    #: the returns' beams (stamp, origin x, origin y, axis, half width, range, min range) of the
    #: last ``point_window_s``: the static hypothesis is tested against them
    arcs: deque = field(default_factory=lambda: deque(maxlen=96))
    #: stamp of the newest motion evidence (a return where the track's earlier beams saw free
    #: space, or an earlier return inside a new beam's free space); -inf: none
    moved_at: float = -math.inf
    evidence: int = 0
    ev_stamps: deque = field(default_factory=lambda: deque(maxlen=16))


class Perception:
    """Sensed obstacles from IR and ultrasonic readings (see the module docstring).

    ``world``: the known map (:class:`nav.world.Map`, or None: the robot knows nothing); returns
    on it or beyond its bounds are ignored. Parameters at construction (mm, s, rad)."""

    def __init__(
        self,
        world=None,
        robot: Robot = KHEPERA_IV,
        *,
        ir_range_mm: float = 120.0,
        ir_min_value: int = 8,
        us_min_mm: float = 250.0,
        us_max_mm: float = 2500.0,
        us_half_width_rad: float = math.radians(15.0),
        us_use_max_mm: float = 1500.0,
        map_tolerance_mm: float = 60.0,
        associate_mm: float = 150.0,
        pad_mm: float = 60.0,
        min_radius_mm: float = 50.0,
        max_radius_mm: float = 400.0,
        point_window_s: float = 1.5,
        alpha: float = 0.3,
        beta: float = 0.05,
        min_speed_mm_s: float = 60.0,
        min_age_for_velocity_s: float = 0.8,
        static_hypothesis: bool = False,
        motion_hold_s: float = 1.0,
        us_range_tol_mm: float = 30.0,
        us_range_tol_rel: float = 0.06,
        ir_range_tol_mm: float = 10.0,
        beam_side_mm: float = 8.0,
        arc_fraction: float = 1.0,
        free_fraction: float = 1.0,
        motion_evidence_min: int = 1,
        forget_misses: int = 3,
        static_timeout_s: float = 10.0,
        moving_timeout_s: float = 2.0,
        pose_history_s: float = 2.0,
        max_tracks: int = 200,
    ) -> None:
        for name, v in (("ir_range_mm", ir_range_mm), ("us_max_mm", us_max_mm), ("associate_mm", associate_mm),
                        ("point_window_s", point_window_s), ("static_timeout_s", static_timeout_s),
                        ("moving_timeout_s", moving_timeout_s), ("max_radius_mm", max_radius_mm)):
            if not (v > 0.0 and math.isfinite(v)):
                raise ValueError(f"Perception: {name} must be a positive finite number, got {v!r}")
        if forget_misses < 1 or max_tracks < 1:
            raise ValueError("Perception: forget_misses and max_tracks must be >= 1")
        self.world = world
        self.robot = robot
        self.ir_range_mm = float(ir_range_mm)
        self.ir_min_value = int(ir_min_value)
        self.us_min_mm = float(us_min_mm)
        self.us_max_mm = float(us_max_mm)
        self.us_half_width_rad = float(us_half_width_rad)
        self.us_use_max_mm = float(us_use_max_mm)
        self.map_tolerance_mm = float(map_tolerance_mm)
        self.associate_mm = float(associate_mm)
        self.pad_mm = float(pad_mm)
        self.min_radius_mm = float(min_radius_mm)
        self.max_radius_mm = float(max_radius_mm)
        self.point_window_s = float(point_window_s)
        self.alpha = float(alpha)
        self.beta = float(beta)
        self.min_speed_mm_s = float(min_speed_mm_s)
        self.min_age_for_velocity_s = float(min_age_for_velocity_s)
        #: velocity only with motion evidence (the static hypothesis first); False: the filter's
        #: velocity as it is (the behaviour before issue 12's second round)
        self.static_hypothesis = bool(static_hypothesis)
        self.motion_hold_s = float(motion_hold_s)
        self.us_range_tol_mm = float(us_range_tol_mm)
        self.us_range_tol_rel = float(us_range_tol_rel)
        self.ir_range_tol_mm = float(ir_range_tol_mm)
        self.beam_side_mm = float(beam_side_mm)
        self.arc_fraction = float(arc_fraction)
        self.free_fraction = float(free_fraction)
        self.motion_evidence_min = int(motion_evidence_min)
        #: updates that found motion evidence / that were consistent with a static thing
        self.motion_evidence = 0
        self.forget_misses = int(forget_misses)
        self.static_timeout_s = float(static_timeout_s)
        self.moving_timeout_s = float(moving_timeout_s)
        self.pose_history_s = float(pose_history_s)
        self.max_tracks = int(max_tracks)
        self._tracks: dict[str, _Track] = {}
        self._next_id = 1
        self._poses: list[tuple[float, float, float, float]] = []  # (stamp, x, y, theta), by stamp
        #: bumped when an obstacle appears, is forgotten, or grows/moves by more than 30 mm
        self.version = 0
        #: the stamp of the reading that last bumped :attr:`version`
        self.version_stamp = 0.0
        self.readings = 0
        #: bumped whenever a track takes new returns (the replan check runs on each)
        self.updates = 0
        self.points_ignored_map = 0
        self._us_none = [False] * len(US_BEARINGS_RAD)  # the last ultrasonic reading's missing echoes

    # -- poses -------------------------------------------------------------------------------------
    def add_pose(self, stamp: float, pose) -> None:
        """An odometry pose (x mm, y mm, theta rad) true at ``stamp`` (s)."""
        s = float(stamp)
        p = self._poses
        if p and s <= p[-1][0]:
            if s == p[-1][0]:
                return
            i = bisect.bisect_left(p, (s,))
            p.insert(i, (s, float(pose[0]), float(pose[1]), float(pose[2])))
        else:
            p.append((s, float(pose[0]), float(pose[1]), float(pose[2])))
        while len(p) > 2 and p[0][0] < p[-1][0] - self.pose_history_s:
            del p[0]

    def pose_at(self, stamp: float) -> tuple[float, float, float] | None:
        """The pose at ``stamp``: interpolated in the history, the nearest end outside it (None
        without any pose)."""
        p = self._poses
        if not p:
            return None
        if stamp <= p[0][0]:
            return p[0][1:]
        if stamp >= p[-1][0]:
            return p[-1][1:]
        i = bisect.bisect_right(p, (stamp, math.inf))
        a, b = p[i - 1], p[i]
        f = (stamp - a[0]) / (b[0] - a[0]) if b[0] > a[0] else 0.0
        dth = math.atan2(math.sin(b[3] - a[3]), math.cos(b[3] - a[3]))
        return (a[1] + f * (b[1] - a[1]), a[2] + f * (b[2] - a[2]), a[3] + f * dth)

    # -- readings ----------------------------------------------------------------------------------
    def add_proximity(self, stamp: float, values, pose=None) -> int:
        """The 8 IR ring values at ``stamp`` (s), placed with ``pose`` (default: the pose history
        at the stamp). Returns the number of new obstacle points (0 without a pose)."""
        pose = self.pose_at(stamp) if pose is None else pose
        if pose is None or values is None or len(values) != len(IR_BEARINGS_RAD):
            return 0
        beams = []
        for v, b in zip(values, IR_BEARINGS_RAD):
            try:
                v = float(v)
            except (TypeError, ValueError):
                continue
            if not math.isfinite(v):
                continue
            hit = v >= self.ir_min_value
            d = ir_distance_mm(v, self.ir_range_mm) if hit else self.ir_range_mm
            beams.append((b, d, hit, 0.0, 0.0, True))
        return self._beams(float(stamp), pose, beams)

    def add_ultrasonic(self, stamp: float, ranges_mm, pose=None) -> int:
        """The 5 ultrasonic ranges (mm or None) at ``stamp`` (s), placed with ``pose`` (default:
        the pose history at the stamp). Returns the number of new obstacle points."""
        pose = self.pose_at(stamp) if pose is None else pose
        if pose is None or ranges_mm is None or len(ranges_mm) != len(US_BEARINGS_RAD):
            return 0
        beams = []
        prev = self._us_none
        self._us_none = [r is None for r in ranges_mm]
        for i, (r, b) in enumerate(zip(ranges_mm, US_BEARINGS_RAD)):
            if r is None:
                # nothing, or a dropout: free space for forgetting; evidence of motion only when the
                # sensor's previous reading had no echo either (two dropouts in a row are rare)
                beams.append((b, self.us_use_max_mm, False, self.us_half_width_rad, self.us_min_mm, prev[i]))
                continue
            try:
                r = float(r)
            except (TypeError, ValueError):
                continue
            if not (math.isfinite(r) and self.us_min_mm <= r <= self.us_max_mm):
                continue
            if r > self.us_use_max_mm:  # far echoes are too vague to place: free space up to there
                beams.append((b, self.us_use_max_mm, False, self.us_half_width_rad, self.us_min_mm, True))
            else:
                beams.append((b, r, True, self.us_half_width_rad, self.us_min_mm, True))
        return self._beams(float(stamp), pose, beams)

    def _known(self, x: float, y: float) -> bool:
        """The point lies on (within the tolerance of) a known obstacle or beyond the bounds."""
        w = self.world
        if w is None:
            return False
        tol = self.map_tolerance_mm
        b = w.bounds
        if b is not None and not (b.xmin + tol < x < b.xmax - tol and b.ymin + tol < y < b.ymax - tol):
            return True
        if not w.obstacles:
            return False
        c, _ = w.point_clearance((x, y), 0.0)
        return c < tol

    def _beams(self, stamp: float, pose, beams) -> int:
        self.readings += 1
        x, y, th = float(pose[0]), float(pose[1]), float(pose[2])
        R = self.robot.radius_mm
        points = []
        # the tracks' predicted centres at this stamp, once per reading (those within reach only)
        reach = max((bm[1] for bm in beams), default=0.0) + R + self.max_radius_mm
        near = []
        for tr in self._tracks.values():
            if tr.last_seen >= stamp:
                continue
            cx, cy = self._predict(tr, stamp)
            if (cx - x) ** 2 + (cy - y) ** 2 <= reach * reach:
                near.append((tr, cx, cy))
        if near:  # as arrays: each beam tests them all at once (numpy)
            near = (near, np.array([(c[1], c[2], c[0].radius) for c in near], dtype=float).T)
        seen_free = []
        for b, d, hit, half, dmin, sure in beams:
            a = th + b
            ca, sa = math.cos(a), math.sin(a)
            ox, oy = x + R * ca, y + R * sa
            if sure:
                seen_free.append((stamp, ox, oy, a, half, d, dmin))
            # free space along the beam: tracks whose centre lies inside it before the range
            if near:
                self._free(near, ox, oy, a, half, dmin, d - (0.0 if not hit else self.pad_mm))
            if not hit:
                continue
            offs = (0.0,) if half == 0.0 else tuple(half * k / 3.0 for k in range(-3, 4))
            if any(self._known(ox + d * math.cos(a + o), oy + d * math.sin(a + o)) for o in offs):
                self.points_ignored_map += 1
                continue
            points.append((ox + d * ca, oy + d * sa, (stamp, ox, oy, a, half, d, dmin)))
        if near and seen_free and self.static_hypothesis:
            self._seen_free(near[0], np.array(seen_free, dtype=float), stamp)
        if points:
            self._associate(stamp, points)
        return len(points)

    def _seen_free(self, near, free: np.ndarray, stamp: float) -> None:
        """Motion evidence for the tracks of ``near`` one of whose earlier returns this reading's
        beams (``free``: their rows as in :meth:`_in_free`; no dropouts) now see through: the
        place it was seen at is free (a thing that is still seen elsewhere moved)."""
        for tr, _, _ in near:
            old = [a for a in tr.arcs if a[0] < stamp]
            if not old:
                continue
            old = np.array(old, dtype=float)
            qx, qy = self._samples(old)
            m = self._in_free(qx.ravel(), qy.ravel(), free).reshape(len(old), qx.shape[1], len(free))
            if m.any(axis=2).all(axis=1).any():
                self._evidence(tr, stamp)

    def _free(self, near, ox, oy, a, half, dmin, dmax) -> None:
        """A miss for each track of ``near`` ((tracks, array of their predicted centres and radii))
        whose centre the beam from (ox, oy) along ``a`` passes through before ``dmax``."""
        if dmax <= dmin:
            return
        half_eff = max(half * 0.7, math.radians(5.0))
        tracks, (cx, cy, r) = near
        dx, dy = cx - ox, cy - oy
        dist = np.hypot(dx, dy)
        inside = (dmin <= dist) & (dist <= dmax - r * 0.5)
        if not inside.any():
            return
        off = np.arctan2(dy, dx) - a
        off = np.arctan2(np.sin(off), np.cos(off))
        for i in np.flatnonzero(inside & (np.abs(off) <= half_eff)):
            tracks[i][0].misses += 1

    def _predict(self, tr: _Track, t: float) -> tuple[float, float]:
        dt = t - tr.t
        moving = self._velocity(tr) is not None
        if not moving or dt <= 0.0:
            return tr.center
        return (tr.center[0] + tr.vx * dt, tr.center[1] + tr.vy * dt)

    def _velocity(self, tr: _Track) -> tuple[float, float] | None:
        if tr.last_seen - tr.first_seen < self.min_age_for_velocity_s:
            return None
        if self.static_hypothesis and tr.last_seen - tr.moved_at > self.motion_hold_s:
            return None  # no motion evidence lately: a static thing seen from another side
        if math.hypot(tr.vx, tr.vy) < self.min_speed_mm_s:
            return None
        return (tr.vx, tr.vy)

    def _associate(self, stamp: float, points) -> None:
        groups: dict[str, list] = {}
        fresh: list[list] = []
        tracks = list(self._tracks.values())
        if tracks:  # the tracks' predicted circles, once for all the points (numpy)
            pred = np.array([(*self._predict(tr, stamp), tr.radius) for tr in tracks], dtype=float)
        for pt in points:
            px, py = pt[0], pt[1]
            if tracks:
                dist = np.hypot(px - pred[:, 0], py - pred[:, 1]) - pred[:, 2]
                i = int(np.argmin(dist))
                if dist[i] <= self.associate_mm:
                    groups.setdefault(tracks[i].id, []).append(pt)
                    continue
            for g in fresh:  # points of this reading close together: one new track
                if math.hypot(px - g[0][0], py - g[0][1]) <= 2 * self.associate_mm:
                    g.append(pt)
                    break
            else:
                fresh.append([pt])
        for tid, pts in groups.items():
            self._update(self._tracks[tid], stamp, pts)
        for pts in fresh:
            if len(self._tracks) >= self.max_tracks:
                oldest = min(self._tracks.values(), key=lambda t: t.last_seen)
                del self._tracks[oldest.id]
            tr = _Track(id=f"s{self._next_id}", first_seen=stamp, t=stamp)
            self._next_id += 1
            mx = sum(p[0] for p in pts) / len(pts)
            my = sum(p[1] for p in pts) / len(pts)
            tr.cx, tr.cy = mx, my
            self._tracks[tr.id] = tr
            self._update(tr, stamp, pts, new=True)

    def _update(self, tr: _Track, stamp: float, pts, new: bool = False) -> None:
        mx = sum(p[0] for p in pts) / len(pts)
        my = sum(p[1] for p in pts) / len(pts)
        arcs = [p[2] for p in pts if len(p) > 2]
        while tr.arcs and tr.arcs[0][0] < stamp - self.point_window_s:
            tr.arcs.popleft()
        if not new and arcs and tr.arcs and self.static_hypothesis and not self._static_consistent(tr, arcs, stamp):
            self._evidence(tr, stamp)
        tr.arcs.extend(arcs)
        if not new:
            dt = stamp - tr.t
            if dt > 0.0:
                px, py = tr.cx + tr.vx * dt, tr.cy + tr.vy * dt
                rx, ry = mx - px, my - py
                tr.cx, tr.cy = px + self.alpha * rx, py + self.alpha * ry
                tr.vx += self.beta * rx / dt
                tr.vy += self.beta * ry / dt
                tr.t = stamp
            else:
                tr.cx += self.alpha * (mx - tr.cx)
                tr.cy += self.alpha * (my - tr.cy)
        for p in pts:
            tr.points.append((stamp, p[0], p[1]))
        tr.last_seen = max(tr.last_seen, stamp)
        tr.hits += len(pts)
        tr.misses = 0
        self.updates += 1
        old_c, old_r = tr.center, tr.radius
        self._fit(tr, stamp)
        if new or math.hypot(tr.center[0] - old_c[0], tr.center[1] - old_c[1]) > 30.0 or tr.radius - old_r > 30.0:
            self._bump(stamp)

    def _evidence(self, tr: _Track, stamp: float) -> None:
        tr.evidence += 1
        self.motion_evidence += 1
        tr.ev_stamps.append(stamp)
        while tr.ev_stamps and tr.ev_stamps[0] < stamp - self.motion_hold_s:
            tr.ev_stamps.popleft()
        if len(tr.ev_stamps) >= self.motion_evidence_min:
            tr.moved_at = max(tr.moved_at, stamp)

    def _tol(self, d, half):
        """How much nearer than its range (mm) a point must be for a beam to have seen it free."""
        return np.where(half > 0.0, self.us_range_tol_mm + self.us_range_tol_rel * d, self.ir_range_tol_mm)

    def _in_free(self, qx, qy, arcs: np.ndarray) -> np.ndarray:
        """``[i, k]``: point i (arrays ``qx``, ``qy``) lies in the free space of beam k (rows of
        ``arcs``: stamp, ox, oy, axis, half width, range, min range): within its cone (narrowed
        to 90 %, at least ``beam_side_mm`` to either side of the axis), beyond its minimum range
        and nearer than its range less the tolerance."""
        _, ox, oy, a, half, d, dmin = (arcs[:, j][None, :] for j in range(7))
        dx, dy = qx[:, None] - ox, qy[:, None] - oy
        ca, sa = np.cos(a), np.sin(a)
        along = dx * ca + dy * sa
        side = np.abs(-dx * sa + dy * ca)
        r = np.hypot(dx, dy)
        return ((along > 0.0) & (r >= dmin) & (r <= d - self._tol(d, half))
                & (side <= np.maximum(along * np.tan(self.free_fraction * half), self.beam_side_mm)))

    def _samples(self, arcs: np.ndarray, k: int = 9) -> tuple[np.ndarray, np.ndarray]:
        """Where each beam's return may be (``k`` points across 80 % of its cone at its range, one on
        the axis for a ray; inside the free space's 90 % cone, else an arc's edges would always
        escape it): arrays of shape (len(arcs), k)."""
        f = np.linspace(-self.arc_fraction, self.arc_fraction, k)[None, :]
        ang = arcs[:, 3:4] + arcs[:, 4:5] * f
        return arcs[:, 1:2] + arcs[:, 5:6] * np.cos(ang), arcs[:, 2:3] + arcs[:, 5:6] * np.sin(ang)

    def _static_consistent(self, tr: _Track, arcs, stamp: float) -> bool:
        """Could the new returns (``arcs``) and the track's earlier ones come from one thing that
        has not moved? A return says "something on this arc (the beam's cone at the range), and
        nothing nearer in the cone". The static hypothesis fails when every place on a new arc is
        inside an earlier beam's free space (the thing is where it was seen free), or every place
        on an earlier arc is inside a new beam's free space (it was where it is now seen free)."""
        old = np.array([a for a in tr.arcs if a[0] < stamp], dtype=float)
        if len(old) == 0:
            return True
        new = np.array(arcs, dtype=float)
        nx, ny = self._samples(new)
        m = self._in_free(nx.ravel(), ny.ravel(), old).reshape(len(new), nx.shape[1], len(old))
        if m.any(axis=2).all(axis=1).any():
            return False
        ox_, oy_ = self._samples(old)
        m2 = self._in_free(ox_.ravel(), oy_.ravel(), new).reshape(len(old), ox_.shape[1], len(new))
        return not m2.any(axis=2).all(axis=1).any()

    def _fit(self, tr: _Track, t: float) -> None:
        """The track's circle at time ``t``: around its recent points moved by its velocity."""
        while tr.points and tr.points[0][0] < t - self.point_window_s:
            tr.points.popleft()
        vel = self._velocity(tr)
        vx, vy = vel if vel is not None else (0.0, 0.0)
        pts = [(px + vx * (t - s), py + vy * (t - s)) for s, px, py in tr.points]
        if not pts:
            return
        xs = [p[0] for p in pts]
        ys = [p[1] for p in pts]
        cx, cy = 0.5 * (min(xs) + max(xs)), 0.5 * (min(ys) + max(ys))
        r = max(math.hypot(p[0] - cx, p[1] - cy) for p in pts) + self.pad_mm
        tr.center = (cx, cy)
        tr.radius = min(max(r, self.min_radius_mm), self.max_radius_mm)
        tr.t = t if tr.t < t else tr.t

    def _bump(self, stamp: float) -> None:
        self.version += 1
        self.version_stamp = max(self.version_stamp, stamp)

    # -- maintenance and output ----------------------------------------------------------------------
    def update(self, now: float) -> None:
        """Forget what the beams saw through and what was not seen for too long (call once per
        tick or per reading batch)."""
        gone = []
        for tid, tr in self._tracks.items():
            moving = self._velocity(tr) is not None
            timeout = self.moving_timeout_s if moving else self.static_timeout_s
            if tr.misses >= self.forget_misses or now - tr.last_seen > timeout:
                gone.append(tid)
        for tid in gone:
            del self._tracks[tid]
        if gone:
            self._bump(now)

    def clear(self) -> None:
        self._tracks.clear()
        self._bump(0.0)

    def __len__(self) -> int:
        return len(self._tracks)

    def obstacles(self, now: float | None = None) -> list[SensedObstacle]:
        """The sensed obstacles (moving ones at their predicted place at ``now``, default their
        last update)."""
        out = []
        for tr in self._tracks.values():
            vel = self._velocity(tr)
            c = tr.center if now is None else self._predict(tr, now)
            out.append(SensedObstacle(tr.id, c, tr.radius, vel, tr.last_seen, tr.first_seen, tr.hits))
        return out
