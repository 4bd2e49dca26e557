"""A safety layer independent of perception and planning (Nav2's collision monitor in spirit):
:class:`SafetyMonitor`.

It looks only at the freshest raw sensor readings (the 8 IR ring values, the 5 ultrasonic
ranges) and at its own short memory of IR returns (the last ``memory_s``, moved by the robot's
measured motion: a corner between two of the ring's axes was seen by one of them on the way),
never at the perception's obstacles or the path: whatever the planner believes, a
return inside the **stop zone** in the direction of motion stops the robot, one inside the
**slowdown zone** caps its speed. A return counts when it lies in the corridor the robot's
circular footprint sweeps along the motion direction (half width radius + ``corridor_margin_mm``,
within ``fov_rad`` of the direction, which turns with the angular speed: the chord of the next
``turn_lookahead_s``); its distance is how far the rim may move before reaching it. Forward
motion uses the IR ring and the ultrasonic cones (sampled across their width), reversing the IR
ring's back sensors (no ultrasonic sensor faces back). Turning on the spot moves no point of a
circular footprint outward, so it is never stopped.

The stop zone grows with the braking distance ``v^2 / (2 decel)``. Ultrasonic sensors are blind
below 250 mm: a sensor that saw something closer than ``near_memory_mm`` keeps it (brought
closer by the distance driven since) for ``near_memory_s`` after it goes silent.

Plain values in: readings with stamps (s), the velocity (v mm/s, w rad/s), the time. Out: a
:class:`SafetyVerdict` (``limit_mm_s``: the speed cap, 0 = stop; ``reason``). Units: mm, mm/s,
rad, s.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from nav.perception import IR_BEARINGS_RAD, US_BEARINGS_RAD, ir_distance_mm
from nav.robot import KHEPERA_IV, Robot

__all__ = ["SafetyMonitor", "SafetyVerdict"]

_IR_NAMES = ("IR back-left", "IR left", "IR front-left", "IR front", "IR front-right", "IR right",
             "IR back-right", "IR back")
_US_NAMES = ("US left 90", "US left 45", "US front", "US right 45", "US right 90")


@dataclass(frozen=True, slots=True)
class SafetyVerdict:
    """``limit_mm_s``: the speed (mm/s, along the motion) the robot may drive at now (inf: no
    limit, 0: stop); ``zone``: ``free`` / ``slow`` / ``stop``; ``distance_mm``: the nearest
    return facing the motion (from the rim); ``reason``: which sensor, for people."""

    limit_mm_s: float
    zone: str
    distance_mm: float
    reason: str | None = None


FREE = SafetyVerdict(math.inf, "free", math.inf)


#: the most the swept corridor turns toward the rotation (rad)
MAX_TURN_RAD = math.radians(20.0)

class SafetyMonitor:
    """See the module docstring. Parameters at construction (mm, mm/s, mm/s^2, rad, s).

    ``stop_mm``: the stop zone's depth beyond the rim at rest (plus the braking distance at the
    current speed with ``decel_mm_s2``); ``slow_mm``: the slowdown zone's depth, where the cap
    falls linearly from ``max_speed_mm_s`` at its edge to ``slow_min_mm_s`` at the stop zone;
    ``stale_s``: readings older than this are not used; ``enabled``: False makes it a no-op."""

    def __init__(
        self,
        robot: Robot = KHEPERA_IV,
        *,
        stop_mm: float = 40.0,
        slow_mm: float = 350.0,
        slow_min_mm_s: float = 40.0,
        max_speed_mm_s: float = 1000.0,
        decel_mm_s2: float = 600.0,
        fov_rad: float = math.radians(70.0),
        corridor_margin_mm: float = 30.0,
        us_half_width_rad: float = math.radians(15.0),
        turn_lookahead_s: float = 0.5,
        moving_mm_s: float = 5.0,
        ir_range_mm: float = 120.0,
        ir_min_value: int = 30,
        us_min_mm: float = 250.0,
        near_memory_mm: float = 450.0,
        near_memory_s: float = 1.0,
        stale_s: float = 0.5,
        approach_mm: float = 90.0,
        approach_min_mm_s: float = 30.0,
        approach_ttc_s: float = 0.6,
        evade_mm: float = 110.0,
        evade_min_mm_s: float = 20.0,
        evade_ttc_s: float = 3.0,
        evade_window_s: float = 0.35,
        evade_still_mm: float = 4.0,
        evade_still_rad: float = 0.15,
        arc_check_mm: float = 60.0,
        memory_s: float = 1.0,
        memory_clear_rad: float = math.radians(12.0),
        enabled: bool = True,
    ) -> None:
        for name, v in (("stop_mm", stop_mm), ("slow_mm", slow_mm), ("decel_mm_s2", decel_mm_s2)):
            if not (v >= 0.0 and math.isfinite(v)):
                raise ValueError(f"SafetyMonitor: {name} must be a finite number >= 0, got {v!r}")
        if slow_mm < stop_mm:
            raise ValueError("SafetyMonitor: slow_mm must be >= stop_mm")
        self.robot = robot
        self.stop_mm = float(stop_mm)
        self.slow_mm = float(slow_mm)
        self.slow_min_mm_s = float(slow_min_mm_s)
        self.max_speed_mm_s = float(max_speed_mm_s)
        self.decel = float(decel_mm_s2) if decel_mm_s2 > 0 else math.inf
        self.fov = float(fov_rad)
        self.corridor_margin_mm = float(corridor_margin_mm)
        self.us_half_width_rad = float(us_half_width_rad)
        self.turn_lookahead_s = float(turn_lookahead_s)
        self.moving_mm_s = float(moving_mm_s)
        self.ir_range_mm = float(ir_range_mm)
        self.ir_min_value = int(ir_min_value)
        self.us_min_mm = float(us_min_mm)
        self.near_memory_mm = float(near_memory_mm)
        self.near_memory_s = float(near_memory_s)
        self.stale_s = float(stale_s)
        self.approach_mm = float(approach_mm)
        self.approach_min_mm_s = float(approach_min_mm_s)
        self.approach_ttc_s = float(approach_ttc_s)
        self.evade_mm = float(evade_mm)
        self.evade_min_mm_s = float(evade_min_mm_s)
        self.evade_ttc_s = float(evade_ttc_s)
        self.evade_window_s = float(evade_window_s)
        self.evade_still_mm = float(evade_still_mm)
        self.evade_still_rad = float(evade_still_rad)
        self.arc_check_mm = float(arc_check_mm)
        self.memory_s = float(memory_s)
        self.memory_clear_rad = float(memory_clear_rad)
        self.enabled = bool(enabled)
        # the IR returns of the last ``memory_s``, placed in a local frame that the motion
        # integrated by :meth:`advance` moves the robot in: (stamp, x mm, y mm); the ring's 8 axes
        # are 45 degrees apart, so a box corner or a wall met at a shallow angle passes between
        # two of them, seen on one axis as the robot came and no longer when it is nearest
        self._mem: list[tuple[float, float, float]] = []
        self._lx = self._ly = self._lth = 0.0
        #: :meth:`remembered`'s answer for (now, local pose), reset when the memory changes
        self._mem_seen: tuple | None = None
        self._ir: tuple[float, tuple] | None = None
        self._ir_prev: tuple[float, tuple] | None = None
        # the IR readings of the last ``evade_window_s`` with the distance driven at each (mm):
        # (stamp, values, odometry distance along the heading, signed)
        self._ir_hist: list[tuple[float, tuple, float]] = []
        self._odo_signed = 0.0
        self._turned = 0.0  # heading change integrated (rad)
        self._us: tuple[float, tuple] | None = None
        # per ultrasonic sensor: (stamp, range mm, odometry distance at the stamp) of its last close echo
        self._near: list[tuple[float, float, float] | None] = [None] * len(US_BEARINGS_RAD)
        self._odo = 0.0  # distance driven (mm, |v| integrated)
        self._odo_t: float | None = None
        self.last = FREE
        self.stops = 0

    # -- inputs ------------------------------------------------------------------------------------
    def add_proximity(self, stamp: float, values) -> None:
        if values is not None and len(values) == len(IR_BEARINGS_RAD):
            if self._ir is None or stamp > self._ir[0]:
                self._ir_prev = self._ir
                self._ir = (float(stamp), tuple(values))
                self._remember(float(stamp), values)
                self._ir_hist.append((float(stamp), tuple(values), self._odo_signed, self._turned))
                while self._ir_hist and self._ir_hist[0][0] < stamp - self.evade_window_s - 1e-9:
                    self._ir_hist.pop(0)
            elif stamp == self._ir[0]:
                self._ir = (float(stamp), tuple(values))

    def add_ultrasonic(self, stamp: float, ranges_mm) -> None:
        if ranges_mm is None or len(ranges_mm) != len(US_BEARINGS_RAD):
            return
        if self._us is not None and stamp < self._us[0]:
            return
        self._us = (float(stamp), tuple(ranges_mm))
        for k, r in enumerate(ranges_mm):
            if isinstance(r, (int, float)) and math.isfinite(r) and r <= self.near_memory_mm:
                self._near[k] = (float(stamp), float(r), self._odo)

    def advance(self, now: float, v_mm_s: float, w_rad_s: float = 0.0) -> None:
        """The motion up to ``now`` at ``v_mm_s`` (mm/s along the heading) and ``w_rad_s`` (the
        robot's measured motion when the caller has it) since the last call."""
        if self._odo_t is not None and now > self._odo_t:
            dt = now - self._odo_t
            self._odo += abs(v_mm_s) * dt
            self._odo_signed += v_mm_s * dt
            self._turned += w_rad_s * dt
            mid = self._lth + 0.5 * w_rad_s * dt
            self._lx += v_mm_s * dt * math.cos(mid)
            self._ly += v_mm_s * dt * math.sin(mid)
            self._lth += w_rad_s * dt
        self._odo_t = now if self._odo_t is None else max(self._odo_t, now)

    def _remember(self, stamp: float, values) -> None:
        """Keep this reading's returns as points in the local frame; forget the remembered ones
        older than ``memory_s`` and those an axis of this reading now sees through (within
        ``memory_clear_rad`` of it, its return farther or none: the thing moved away)."""
        R = self.robot.radius_mm
        c, s_ = math.cos(self._lth), math.sin(self._lth)
        seen = [math.inf if (d := self._ir_mm(val)) is None else d for val in values]
        kept = []
        for t, x, y in self._mem:
            if t < stamp - self.memory_s:
                continue
            rho, b = self._local(x, y)
            d = rho - R
            cleared = False
            for k, bk in enumerate(IR_BEARINGS_RAD):
                off = abs(math.atan2(math.sin(b - bk), math.cos(b - bk)))
                if off <= self.memory_clear_rad and d < self.ir_range_mm and seen[k] > d + 10.0:
                    cleared = True
                    break
            if not cleared:
                kept.append((t, x, y))
        for d, b in zip(seen, IR_BEARINGS_RAD):
            if math.isfinite(d):
                rho = R + d
                px, py = rho * math.cos(b), rho * math.sin(b)
                kept.append((stamp, self._lx + c * px - s_ * py, self._ly + s_ * px + c * py))
        self._mem = kept[-64:]
        self._mem_seen = None

    def _local(self, x: float, y: float) -> tuple[float, float]:
        """A remembered point seen from the robot now: (distance from the centre mm, bearing rad)."""
        dx, dy = x - self._lx, y - self._ly
        c, s_ = math.cos(self._lth), math.sin(self._lth)
        rx, ry = c * dx + s_ * dy, -s_ * dx + c * dy
        return math.hypot(rx, ry), math.atan2(ry, rx)

    def remembered(self, now: float) -> list[tuple[float, float]]:
        """The remembered IR returns of earlier readings (not the newest one's): (bearing rad,
        distance mm from the rim) as seen from the robot now, within the IR range."""
        if not self.enabled or self._ir is None:
            return []
        key = (now, self._lx, self._ly, self._lth)
        if self._mem_seen is not None and self._mem_seen[0] == key:
            return self._mem_seen[1]  # the tick's several checks see the same points
        newest, R = self._ir[0], self.robot.radius_mm
        out = []
        for t, x, y in self._mem:
            if t >= newest or now - t > self.memory_s:
                continue
            rho, b = self._local(x, y)
            if rho - R <= self.ir_range_mm:
                out.append((b, max(rho - R, 0.0)))
        self._mem_seen = (key, out)
        return out

    def _ir_mm(self, value) -> float | None:
        """One IR value's return: its distance from the sensor (mm), None when there is none (a
        value below ``ir_min_value``, or not a finite number)."""
        if isinstance(value, (int, float)) and math.isfinite(value) and value >= self.ir_min_value:
            return ir_distance_mm(value, self.ir_range_mm)
        return None

    def returns(self, now: float) -> list[tuple[float, float]]:
        """The newest IR reading's returns: (bearing rad, distance mm from the sensor)."""
        if not self.enabled or self._ir is None or now - self._ir[0] > self.stale_s:
            return []
        return [(b, d) for v, b in zip(self._ir[1], IR_BEARINGS_RAD) if (d := self._ir_mm(v)) is not None]

    def threats(self, now: float) -> list[tuple[float, float, float]]:
        """Things walking into a still robot, seen by the IR ring: (bearing rad, distance mm from
        the sensor, closing speed mm/s) for each sensor whose return came nearer over the last
        ``evade_window_s`` (at least three readings, each with a return, none farther than the
        one before) at ``evade_min_mm_s`` or more, now within ``evade_mm`` and reaching the
        sensor within ``evade_ttc_s`` -- only while the robot itself stood still over the
        window (under ``evade_still_mm`` of translation and ``evade_still_rad`` of turn: a
        turning or driving robot sees a static wall's returns change as well)."""
        h = self._ir_hist
        if not self.enabled or len(h) < 3 or now - h[-1][0] > self.stale_s:
            return []
        t0, t1 = h[0][0], h[-1][0]
        dt = t1 - t0
        if not 0.0 < dt <= self.evade_window_s + 0.15:
            return []
        if (abs(h[-1][2] - h[0][2]) > self.evade_still_mm or abs(h[-1][3] - h[0][3]) > self.evade_still_rad):
            return []
        out = []
        for k, b in enumerate(IR_BEARINGS_RAD):
            ds = []
            for _, vals, _, _ in h:
                d = self._ir_mm(vals[k])
                if d is None:
                    break
                ds.append(d)
            if len(ds) != len(h) or any(b1 > a1 + 0.5 for a1, b1 in zip(ds, ds[1:])):
                continue
            d0, d1 = ds[0], ds[-1]
            c = (d0 - d1) / dt
            if d1 <= self.evade_mm and c >= self.evade_min_mm_s and d1 <= c * self.evade_ttc_s:
                out.append((b, d1, c))
        return out

    # -- the verdict -------------------------------------------------------------------------------
    def check(self, now: float, v_mm_s: float, w_rad_s: float, brake_speed_mm_s: float | None = None,
              closing: bool = True) -> SafetyVerdict:
        """The verdict for driving at (``v_mm_s``, ``w_rad_s``) now (the commanded or reference
        velocity: the motion about to happen). ``brake_speed_mm_s``: the speed the braking
        distance is computed for (default ``|v_mm_s|``; the command's speed may be far from what
        the wheels can reach before the next tick: a tracking controller catching up asks for
        more than the robot drives). ``closing`` False: leave out the returns closing in from the
        side (:meth:`approaching`; an evasion moves away from them)."""
        self.advance(now, v_mm_s)
        if not self.enabled or abs(v_mm_s) < self.moving_mm_s:
            self.last = FREE
            return FREE
        # the chord of the next turn_lookahead_s, turned at most MAX_TURN_RAD: a disk robot turning
        # tightly mostly rotates in place (which sweeps nothing new), so a sharp turn must not
        # swing the corridor onto what is beside the robot
        turn = max(-MAX_TURN_RAD, min(MAX_TURN_RAD, 0.5 * w_rad_s * self.turn_lookahead_s))
        turn *= 1.0 if v_mm_s >= 0 else -1.0
        base = math.pi if v_mm_s < 0 else 0.0
        nearest, who = math.inf, None
        R = self.robot.radius_mm
        # the IR returns: the newest reading's (when fresh), then the remembered ones
        ir_fresh = self._ir is not None and now - self._ir[0] <= self.stale_s
        ir_points = [(b, d, _IR_NAMES[k]) for k, (val, b) in enumerate(zip(self._ir[1], IR_BEARINGS_RAD))
                     if (d := self._ir_mm(val)) is not None] if ir_fresh else []
        ir_points += [(b, d, "IR (remembered return)") for b, d in self.remembered(now)]
        for b, d, name in ir_points:
            gap = self._turned_gap(R + d, (b,), base, turn, v_mm_s)
            if gap < nearest:
                nearest, who = gap, name
        if v_mm_s > 0:
            us = self._us if self._us is not None and now - self._us[0] <= self.stale_s else None
            for k, b in enumerate(US_BEARINGS_RAD):
                r = us[1][k] if us is not None else None
                if isinstance(r, (int, float)) and math.isfinite(r):
                    d = float(r)
                else:
                    mem = self._near[k]
                    if mem is None or now - mem[0] > self.near_memory_s:
                        continue
                    d = max(mem[1] - (self._odo - mem[2]), 0.0)  # blind below 250 mm: remembered
                cone = tuple(b + self.us_half_width_rad * j / 3.0 for j in range(-3, 4))
                gap = self._turned_gap(R + d, cone, base, turn, v_mm_s)
                if gap < nearest:
                    nearest, who = gap, _US_NAMES[k]
        # a return close beside the robot: the corridor (a straight band, turned at most 20 degrees)
        # misses what a turning rim sweeps into; follow the arc of (v, w) over the braking time
        if ir_fresh:
            T = min(0.8, abs(v_mm_s) / self.decel + 0.25)
            for b, d, name in ir_points:
                if d > self.arc_check_mm:
                    continue
                t_hit = self._arc_hit(R + d, b, v_mm_s, w_rad_s, T)
                if t_hit is not None and abs(v_mm_s) * t_hit < nearest:
                    nearest, who = abs(v_mm_s) * t_hit, f"{name} (swept by the turn)"
        # something closing in from ahead or the side (up to ~100 degrees off the motion: a mover
        # from the side is outside the swept corridor, but where it touches is not known and the
        # robot must be still when it arrives)
        for b, d, c in (self.approaching(now) if closing else ()):
            if math.cos(b - base) > -0.2 and d < nearest:
                nearest, who = 0.0, f"{_IR_NAMES[IR_BEARINGS_RAD.index(b)]} (closing in at {c:.0f} mm/s, {d:.0f} mm)"
        speed = abs(v_mm_s) if brake_speed_mm_s is None else min(abs(v_mm_s), abs(float(brake_speed_mm_s)))
        stop_at = self.stop_mm + speed * speed / (2.0 * self.decel)
        if nearest <= stop_at:
            self.stops += self.last.zone != "stop"
            self.last = SafetyVerdict(0.0, "stop", nearest, f"{who} sees something {nearest:.0f} mm ahead "
                                      f"(stop zone {stop_at:.0f} mm)")
        elif nearest <= self.slow_mm + stop_at - self.stop_mm:
            f = (nearest - stop_at) / max(self.slow_mm - self.stop_mm, 1e-9)
            cap = self.slow_min_mm_s + f * (self.max_speed_mm_s - self.slow_min_mm_s)
            self.last = SafetyVerdict(cap, "slow", nearest, f"{who} sees something {nearest:.0f} mm ahead")
        else:
            self.last = SafetyVerdict(math.inf, "free", nearest)
        return self.last

    def _arc_hit(self, rho: float, b: float, v: float, w: float, horizon_s: float) -> float | None:
        """When (s) the rim of the robot driving the arc (``v`` mm/s, ``w`` rad/s) from here comes
        within 3 mm of a still point ``rho`` mm from the centre at bearing ``b``; None: not within
        ``horizon_s`` (or the gap only grows at first: it is behind the motion)."""
        R = self.robot.radius_mm
        px, py = rho * math.cos(b), rho * math.sin(b)
        g0 = math.hypot(px, py) - R
        n = 12
        for i in range(1, n + 1):
            t = horizon_s * i / n
            if abs(w) < 1e-6:
                cx, cy = v * t, 0.0
            else:
                cx, cy = v / w * math.sin(w * t), v / w * (1.0 - math.cos(w * t))
            g = math.hypot(px - cx, py - cy) - R
            if g <= min(3.0, g0):
                return t
        return None

    def creep_check(self, now: float, v_mm_s: float, w_rad_s: float = 0.0) -> SafetyVerdict:
        """The verdict for a creep of translation (``0 < |v_mm_s| < moving_mm_s``, which
        :meth:`check` treats as still): checked as the motion at ``moving_mm_s`` in its direction,
        at rest (no braking distance): ``stop`` when a return lies in the stop zone that way."""
        if not self.enabled or v_mm_s == 0.0:
            return FREE
        last, stops = self.last, self.stops
        verdict = self.check(now, math.copysign(max(abs(v_mm_s), self.moving_mm_s), v_mm_s), w_rad_s, 0.0)
        self.last, self.stops = last, stops
        return verdict

    def approaching(self, now: float) -> list[tuple[float, float, float]]:
        """The IR returns closing in on the robot: (bearing rad, distance mm from the sensor,
        closing speed mm/s) for each sensor with a return in both of the last two readings that
        came nearer than ``approach_mm`` at ``approach_min_mm_s`` or more, contact within
        ``approach_ttc_s`` (whatever moves: the robot or the thing)."""
        cur, prev = self._ir, self._ir_prev
        if not self.enabled or cur is None or prev is None or now - cur[0] > self.stale_s:
            return []
        dt = cur[0] - prev[0]
        if not 0.0 < dt <= 0.3:
            return []
        out = []
        for v1, v0, b in zip(cur[1], prev[1], IR_BEARINGS_RAD):
            d1, d0 = self._ir_mm(v1), self._ir_mm(v0)
            if d1 is None or d0 is None:
                continue
            c = (d0 - d1) / dt
            if d1 <= self.approach_mm and c >= self.approach_min_mm_s and d1 <= c * self.approach_ttc_s:
                out.append((b, d1, c))
        return out

    def _turned_gap(self, rho: float, bearings, base: float, turn: float, v_mm_s: float) -> float:
        """:meth:`_gap` along the motion direction turned by as much of ``turn`` as the robot
        turns before its rim gets there (the time to drive the gap, over ``turn_lookahead_s``): a
        thing 2 mm beside the robot is reached within millimetres of driving, before the heading
        turns toward it, so a turn toward it does not make it "ahead"."""
        g = self._gap(rho, bearings, base + turn)
        if turn == 0.0 or not math.isfinite(g):
            return min(g, self._gap(rho, bearings, base)) if turn != 0.0 else g
        frac = min(1.0, g / max(abs(v_mm_s), 1e-9) / max(self.turn_lookahead_s, 1e-9))
        return self._gap(rho, bearings, base + turn * frac)

    def _gap(self, rho: float, bearings, direction: float) -> float:
        """How far (mm) the rim may move along ``direction`` before it reaches a return at
        ``rho`` mm from the centre on one of ``bearings`` (inf: none is in the swept corridor, of
        half width radius + ``corridor_margin_mm``, within ``fov_rad`` of the motion)."""
        R = self.robot.radius_mm
        half = R + self.corridor_margin_mm
        best = math.inf
        for b in bearings:
            off = math.atan2(math.sin(b - direction), math.cos(b - direction))
            if abs(off) > self.fov:
                continue
            lat = rho * math.sin(off)
            if abs(lat) > half:
                continue
            rim = math.sqrt(max(R * R - lat * lat, 0.0))
            best = min(best, max(rho * math.cos(off) - rim, 0.0))
        return best
