"""One mission's tracking, as pure computation: :class:`MissionRun`.

The service's control loop (:mod:`service.control`, on the system clock, fed by the HAL's
odometry) and the offline simulator (:func:`nav.tracking.simulate`, on a
:class:`~nav.clock.ManualClock`, fed by the kinematic model) both drive this very class, one
:meth:`MissionRun.tick` per control period, so they share every rule: reference sampling, the
controller, the phases, the checkers, the statistics and the result (:mod:`nav.mission.result`).

Phases: ``tracking`` (the reference runs; ends when the :class:`GoalChecker` says the robot
arrived), ``aligning`` (turn on the spot to the goal's heading, when one was asked), ``stopping``
(wheels at zero until the robot is still), then an :class:`Outcome`. During tracking the
:class:`ProgressChecker` fails the run when the errors diverge or the goal times out.

Inputs are plain values (:class:`RobotSample`: pose, velocity, stamp), time comes from the
:class:`~nav.clock.Clock` the run is given (or the ``now`` passed to a tick). Units: mm, mm/s,
rad, rad/s, s.
"""

from __future__ import annotations

import math
import time
from collections.abc import Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

from nav.clock import SYSTEM_CLOCK, Clock
from nav.kinematics import integrate_pose, unicycle_to_wheels, wrap_angle
from nav.mission.checkers import GoalChecker, ProgressChecker
from nav.robot import KHEPERA_IV, Robot
from nav.segments import Segment
from nav.tracking.base import Command, Controller, make_controller, step
from nav.tracking.reference import Reference, RefState

if TYPE_CHECKING:  # the dynamic-world parts (given at construction; None: the static pipeline)
    from nav.mission.replan import Replanner
    from nav.mission.safety import SafetyMonitor, SafetyVerdict
    from nav.perception import Perception

__all__ = ["MissionRun", "Outcome", "replan_job", "RobotSample", "RunConfig", "TickSample", "mission_controller",
           "mission_reference"]


@dataclass(frozen=True, slots=True)
class RobotSample:
    """One odometry sample, as the pipeline sees it.

    ``pose``: (x mm, y mm, theta rad); ``velocity``: (v mm/s, w rad/s) measured; ``stamp``: when
    the pose was true, on the run's monotonic clock (s); ``wheels``: the measured wheel speeds
    (vl, vr) in mm/s when the source has them (else derived from ``velocity``); ``seq``: the
    source's sample counter, if any (telemetry only).
    """

    pose: tuple[float, float, float]
    velocity: tuple[float, float] = (0.0, 0.0)
    stamp: float = 0.0
    wheels: tuple[float, float] | None = None
    seq: int | None = None

    def wheel_speeds(self, wheel_distance_mm: float) -> tuple[float, float]:
        if self.wheels is not None:
            return self.wheels
        return unicycle_to_wheels(self.velocity[0], self.velocity[1], wheel_distance_mm)


@dataclass(frozen=True)
class RunConfig:
    """Per-mission settings of the run that are not the checkers' (s, rad, rad/s).

    ``trace_period_s`` / ``state_period_s``: the cadence of trace rows and progress reports;
    ``predict``: move the sample forward to the tick's time by its age (at most
    ``predict_max_s``) with its own wheel speeds (latency compensation, equation (1));
    ``align_timeout_s`` / ``align_rate_rad_s``: the alignment phase's time limit and top rate;
    ``stop_wait_s``: the stopping phase ends when the robot is still or after this long.
    """

    trace_period_s: float = 0.1
    state_period_s: float = 0.2
    predict: bool = True
    predict_max_s: float = 0.1
    align_timeout_s: float = 10.0
    align_rate_rad_s: float = 1.5
    stop_wait_s: float = 1.0


@dataclass
class Outcome:
    """How a run ended: ``state`` succeeded/failed/canceled, an error code and message, and
    when (``mono``: the run clock's monotonic time; ``wall``: its UNIX time)."""

    state: str
    code: str | None = None
    message: str | None = None
    mono: float = 0.0
    wall: float = 0.0


@dataclass(slots=True)
class TickSample:
    """The last tick: the pose used (predicted), the reference, the errors of equation (4),
    the sliding surfaces and the wheel speeds sent (mm, rad, mm/s)."""

    pose: tuple[float, float, float] = (0.0, 0.0, 0.0)
    ref: tuple[float, float, float] = (0.0, 0.0, 0.0)
    errors: tuple[float, float, float] = (0.0, 0.0, 0.0)
    surfaces: tuple[float, float] = (0.0, 0.0)
    wheels: tuple[float, float] = (0.0, 0.0)
    refstate: RefState | None = None
    command: Command | None = None
    source: RobotSample | None = None
    now: float = 0.0


def mission_reference(segments: Sequence[Segment], start_pose: Sequence[float], speed_mm_s: float,
                      accel_mm_s2: float = 300.0, tolerance_mm: float = 20.0, robot: Robot = KHEPERA_IV,
                      back_out: Segment | None = None) -> Reference:
    """The reference a mission drives: the ``back_out`` move (when the start was within the
    margin of an obstacle, see :func:`nav.tracking.reference.plan_backing_out`) then the planned
    ``segments``, from ``start_pose`` (x, y mm, theta rad) at ``speed_mm_s``. A goal within
    ``tolerance_mm`` of the robot is already reached (no turn on the spot, up to 180 degrees, to
    drive a few millimetres)."""
    pieces = (back_out, *segments) if back_out is not None else tuple(segments)
    return Reference(pieces, cruise_speed_mm_s=speed_mm_s, accel_mm_s2=accel_mm_s2, robot=robot,
                     start_point=(float(start_pose[0]), float(start_pose[1])), heading=float(start_pose[2]),
                     skip_below_mm=tolerance_mm)


def mission_controller(name: "str | Controller", speed_mm_s: float, robot: Robot = KHEPERA_IV,
                       normalise_gains: bool = True) -> Controller:
    """The tracking controller of a mission. The SMC's arctan scaling k0 = 1 / (v_n l_n) is
    normalised to the mission's cruise speed (v_n = max(cruise, 200 mm/s), l_n = 100 mm, the
    paper's "v_r = 1 at cruise"): the default k0 is that for 200 mm/s, and at higher speeds its
    lateral gain k0 v_r^2 grows with v_r^2, which the robot's wheel acceleration limit and the
    loop's delays cannot follow (oscillation above ~450 mm/s with ~20 ms of delay)."""
    if name == "smc" and normalise_gains:
        from nav.tracking.smc import SMCParams, SlidingModeController

        k0 = SMCParams().k0 * 200.0 / max(float(speed_mm_s), 200.0)
        return SlidingModeController(robot=robot, k0=k0)
    return make_controller(name, robot)


def replan_job(replanner: "Replanner", start: tuple[float, float, float], sensed: tuple, speed_mm_s: float):
    """One replanning off the control tick (what :class:`MissionRun` submits to its
    ``replan_executor``; a module-level function, so that a process pool can run it on a copy of
    the replanner): the :class:`~nav.mission.replan.Replan` and, when it found a path, the conflict
    check's sampling of the new reference (:meth:`Replanner.prepare`), else None."""
    r = replanner.replan(start, sensed, speed_mm_s)
    poly = replanner.prepare(r.reference) if r.ok and r.reference is not None else None
    return r, poly


class MissionRun:
    """The tracking of one mission (pure computation; see the module docstring).

    ``goal`` (x, y mm) and ``goal_theta`` (rad, or None: any heading); ``goal_checker`` and
    ``progress_checker`` decide arrival and failure; ``world`` (a :class:`nav.world.Map`, for
    the driven clearance of the result) and ``back_out`` (the move out of contact the reference
    starts with, if any) are kept for :func:`nav.mission.result.mission_result`.
    """

    def __init__(
        self,
        mission_id: str,
        reference: Reference,
        controller: Controller,
        goal: tuple[float, float],
        goal_theta: float | None = None,
        *,
        goal_checker: GoalChecker | None = None,
        progress_checker: ProgressChecker | None = None,
        config: RunConfig = RunConfig(),
        robot: Robot = KHEPERA_IV,
        world: Any = None,
        clock: Clock = SYSTEM_CLOCK,
        back_out: Segment | None = None,
        perception: "Perception | None" = None,
        replanner: "Replanner | None" = None,
        safety: "SafetyMonitor | None" = None,
        block_timeout_s: float = 30.0,
        standoff_mm: float = 120.0,
        standoff_speed_mm_s: float = 60.0,
        contact_fault_mm_s: float = 1.0,
        replan_executor: Any = None,
        compute_clock=time.perf_counter,
        near_sensed_mm: float = 100.0,
        near_sensed_speed_mm_s: float = 80.0,
        evade_start_mm_s: float = 10.0,
        evade_speed_mm_s: float = 160.0,
        evade_back_speed_mm_s: float = 100.0,
        evade_max_mm: float = 300.0,
    ) -> None:
        self.mission_id = mission_id
        self.reference = reference
        self.controller = controller
        self.goal = (float(goal[0]), float(goal[1]))
        self.goal_theta = None if goal_theta is None else float(goal_theta)
        self.goal_checker = goal_checker if goal_checker is not None else GoalChecker()
        self.progress_checker = progress_checker if progress_checker is not None else ProgressChecker()
        self.cfg = config
        self.robot = robot
        self.world = world
        self.clock = clock
        self.back_out = back_out
        self.phase = "tracking"
        self.outcome: Outcome | None = None
        self.t0: float | None = None  # monotonic time of the first tick
        self.paused_since: float | None = None
        self.paused_total = 0.0
        self._phase_since = 0.0
        # statistics (tracking phase), the driven trajectory (every tick) and the trace cadence
        self.n = 0
        self.max_abs_ye = 0.0
        self.sum_ye2 = 0.0
        self.max_abs_xe = 0.0
        self.xy: list[tuple[float, float]] = []
        self.last = TickSample()
        self.progress_s = 0.0
        self._next_trace = 0.0
        self._next_state = 0.0
        self.saturated_ticks = 0
        # dynamic worlds (docs/perception.md): perception, replanning, safety, waiting
        if not (block_timeout_s > 0.0 and math.isfinite(block_timeout_s)):
            raise ValueError(f"block_timeout_s must be a positive finite number, got {block_timeout_s!r}")
        self.perception = perception
        self.replanner = replanner
        self.safety = safety
        self.block_timeout_s = float(block_timeout_s)
        #: while waiting, back away (straight, at ``standoff_speed_mm_s``) from a sensed obstacle
        #: closer than this to the robot's rim: a mover that yields to the robot can then pass
        self.standoff_mm = float(standoff_mm)
        self.standoff_speed_mm_s = float(standoff_speed_mm_s)
        #: a contact counts as the robot's fault when its speed toward the thing exceeds this
        #: (mm/s; the robot's residual creep while stopping is not driving into something)
        self.contact_fault_mm_s = float(contact_fault_mm_s)
        #: the clock (s) the replanning tick's compute is measured with for the latency: wall time
        #: by default (the service); the offline harness passes the thread's CPU time
        #: (``time.thread_time``: on a shared machine wall time counts other processes' slices)
        self.compute_clock = compute_clock
        #: the safety filter caps the translation at ``near_sensed_speed_mm_s`` within
        #: ``near_sensed_mm`` of a sensed obstacle ahead (see :meth:`_near_sensed_cap`)
        self.near_sensed_mm = float(near_sensed_mm)
        self.near_sensed_speed_mm_s = float(near_sensed_speed_mm_s)
        #: evasion (see :meth:`_evade_step`): mm/s, mm, s
        self.evade_start_mm_s = float(evade_start_mm_s)
        self.evade_speed_mm_s = float(evade_speed_mm_s)
        self.evade_back_speed_mm_s = float(evade_back_speed_mm_s)
        self.evade_min_speed_mm_s = 80.0
        self.evade_max_mm = float(evade_max_mm)
        self.evade_min_s = 0.5
        self.evade_linger_s = 0.3
        self._evading: dict | None = None
        self.evasions = 0
        self.backing = False
        self.replans = 0
        self.waiting = False
        self.blocked_s = 0.0
        self.contacts = 0
        self.contacts_total = 0
        #: replanning latencies (ms): from the stamp of the sensor reading that triggered it to the
        #: first command on the new path (the reading's age at the tick's start on the run's clock
        #: plus the tick's wall-clock compute)
        self.replan_latencies_ms: list[float] = []
        #: Path documents of the replans not yet taken by :meth:`pop_paths` (the service publishes them)
        self.new_paths: list[dict] = []
        self.safety_verdict: "SafetyVerdict | None" = None
        self._rate = 1.0  # reference time rate (the speed governor: safety slow-down and stops)
        self._ref_t = 0.0  # time on the current reference (s)
        self._last_t: float | None = None
        self._done_before = 0.0  # distance driven on the references before the current one (mm)
        self._last_try = -math.inf
        self._last_check = -math.inf
        self._seen_updates = -1
        self._seen_version = -1
        self._blocked_since: float | None = None
        self._block_reason = ""
        #: where replannings run: None, in the tick (deterministic: the offline runs); an executor
        #: (``submit(fn) -> Future``; the service's one replanning thread), off the tick: the
        #: tick goes on with the current reference (the safety layer still acts) and switches
        #: to the new one at the first tick after the planning ended
        self.replan_executor = replan_executor
        self._pending: tuple | None = None  # (future, trigger stamp, submitted at, hits, sensed)
        #: a path planned off the tick is taken only while the robot is within this of it (mm);
        #: else it is planned again from the robot's pose (counted in ``replans_discarded``)
        self.replan_reentry_mm = 50.0
        self.replans_discarded = 0
        #: a replanning that ran out of its budget (``too_complex``: no proof that no path exists)
        #: keeps the current path -- the safety layer acts on it -- and the next fresh reading tries
        #: again; only this many in a row, the next one waits as for no path. Counted in
        #: ``replans_over_budget``
        self.over_budget_retries = 2
        self.replans_over_budget = 0
        self._over_budget_run = 0
        #: the trigger of the first replanning of an over-budget run (the latency counts from it)
        self._over_budget_trigger: float | None = None
        self._ir_stamp: float | None = None
        self._us_stamp: float | None = None
        self._v_eff = 0.0
        self._sensor_stamp: float | None = None  # the newest IR / ultrasonic stamp fed (s)
        self._checked_stamp: float | None = None  # the newest one a replanning decision used
        self._latency_trigger: float | None = None
        self._tick_dt = 0.02  # the control period (s), as measured between ticks

    # -- clock ---------------------------------------------------------------------------------
    def mission_time(self, now: float | None = None) -> float:
        """Seconds of mission time at ``now`` (default: the clock's), paused time left out."""
        if self.t0 is None:
            return 0.0
        now = self.clock.monotonic() if now is None else now
        paused = self.paused_total + (now - self.paused_since if self.paused_since is not None else 0.0)
        return max(now - self.t0 - paused, 0.0)

    @property
    def paused(self) -> bool:
        return self.paused_since is not None

    def pause(self, now: float | None = None) -> None:
        if self.paused_since is None:
            self.paused_since = self.clock.monotonic() if now is None else now

    def resume(self, now: float | None = None) -> None:
        if self.paused_since is not None:
            now = self.clock.monotonic() if now is None else now
            self.paused_total += now - self.paused_since
            self.paused_since = None
            self.goal_checker.reset()
            self._phase_since = now

    # -- sensor readings and contacts (dynamic worlds) -------------------------------------------
    def feed_proximity(self, stamp: float, values) -> None:
        """The IR ring's 8 values (0..1023) sampled at ``stamp`` (s, the run's clock); the same
        reading handed twice (same stamp) counts once. Goes to the perception and the safety."""
        if values is None or stamp == self._ir_stamp:
            return
        self._ir_stamp = stamp
        self._sensor_stamp = stamp if self._sensor_stamp is None else max(self._sensor_stamp, stamp)
        if self.perception is not None:
            self.perception.add_proximity(stamp, values)
        if self.safety is not None:
            self.safety.add_proximity(stamp, values)

    def feed_ultrasonic(self, stamp: float, ranges_mm) -> None:
        """The 5 ultrasonic ranges (mm or None) sampled at ``stamp`` (s, the run's clock)."""
        if ranges_mm is None or stamp == self._us_stamp:
            return
        self._us_stamp = stamp
        self._sensor_stamp = stamp if self._sensor_stamp is None else max(self._sensor_stamp, stamp)
        if self.perception is not None:
            self.perception.add_ultrasonic(stamp, ranges_mm)
        if self.safety is not None:
            self.safety.add_ultrasonic(stamp, ranges_mm)

    def note_contact(self, robot_speed_toward_mm_s: float | None) -> None:
        """A contact the backend reported; robot-at-fault (speed toward it > 0) ones count in
        :attr:`contacts` (and make the run fail ``contact`` instead of succeeding)."""
        self.contacts_total += 1
        if robot_speed_toward_mm_s is not None and robot_speed_toward_mm_s > self.contact_fault_mm_s:
            self.contacts += 1

    def pop_paths(self) -> list[dict]:
        """The Path documents of the replans since the last call (oldest first)."""
        out, self.new_paths = self.new_paths, []
        return out

    def sensed(self, now: float | None = None) -> list:
        """The perception's obstacles now (:class:`nav.perception.SensedObstacle`; [] without one)."""
        if self.perception is None:
            return []
        return self.perception.obstacles(self.clock.monotonic() if now is None else now)

    def _replan_step(self, now: float, pose) -> None:
        """Replanning decisions, taken only on fresh sensor data: at a tick that got a new IR or
        ultrasonic reading (its stamp is the trigger of a replan: the latency runs from it).
        Tracking: replan when the rest of the path within the look-ahead conflicts
        (:meth:`Replanner.conflicts`; the path is kept while it stays valid). Waiting: try again
        when perception changed or every ``wait_period_s``."""
        per, rp = self.perception, self.replanner
        if per is None or rp is None:
            return
        if self._pending is not None:
            fut, trigger, submitted, hits, sensed = self._pending
            if not fut.done():
                return  # one replanning at a time; the current reference goes on meanwhile
            self._pending = None
            try:
                r, poly = fut.result()
            except Exception as exc:  # noqa: BLE001 - a planning that raised: no path this time
                self.waiting = True
                self._block_reason = f"the replanning failed: {type(exc).__name__}: {exc}"
            else:
                if poly is not None:
                    rp.adopt(r.reference, poly)  # the conflict check's sampling, made off the tick
                if r.ok and r.reference is not None and self._off_path(r.reference, pose, now - submitted):
                    # the robot drove on along the old path meanwhile and the new one leaves it: plan
                    # again from here (the latency still counts from the first trigger)
                    self.replans_discarded += 1
                    self._try_replan(now, pose, sensed, trigger, self._v_eff, hits)
                    return
                self._apply_replan(r, now, pose, trigger, hits, sensed, now - submitted)
            return
        stamp = self._sensor_stamp
        if stamp is None or stamp == self._checked_stamp:
            return
        self._checked_stamp = stamp
        changed = per.version != self._seen_version
        if self.waiting:
            if not changed and now - self._last_try < rp.wait_period_s:
                return
            self._seen_version = per.version
            self._try_replan(now, pose, per.obstacles(now), stamp, 0.0)
            return
        if now - self._last_try < rp.min_interval_s:
            return
        self._seen_version = per.version
        sensed = per.obstacles(now)
        s_from = self.last.refstate.s if self.last.refstate is not None and self.last.source is not None else 0.0
        hits = rp.conflicts(self.reference, s_from, pose, sensed)
        held = self._blocked_since is not None and now - self._blocked_since >= rp.stuck_replan_s
        if held and not hits and now - self._last_try >= rp.wait_period_s:
            # the safety layer has held the robot for a while on a path that looks valid: plan again
            # from where it stands (a way round, or a back-out move; no path: wait)
            self._try_replan(now, pose, sensed, stamp, 0.0)
        elif hits and (rp.urgent(hits, pose) or now - self._last_try >= rp.far_hold_s):
            # a far static conflict (a cluster still growing) waits for far_hold_s since the last
            # replanning; a near or moving one is answered at once
            self._try_replan(now, pose, sensed, stamp, self._v_eff, hits)

    def _try_replan(self, now: float, pose, sensed, trigger: float, speed: float, hits=()) -> None:
        rp = self.replanner
        assert rp is not None
        self._last_try = now
        if self.replan_executor is not None:
            start = (float(pose[0]), float(pose[1]), float(pose[2]))
            fut = self.replan_executor.submit(replan_job, rp, start, tuple(sensed), float(speed))
            self._pending = (fut, trigger, now, tuple(hits), tuple(sensed))
            return
        r = rp.replan(pose, sensed, speed)
        self._apply_replan(r, now, pose, trigger, hits, sensed, None)

    def _entry_s(self, reference: Reference, pose, elapsed: float) -> float:
        """Where the robot at ``pose`` is on ``reference``, a path planned off the tick from where
        the robot was ``elapsed`` s ago (arc length, mm): the nearest point on the stretch it can
        have driven of it meanwhile (the re-entry distance plus the path's cruise speed times
        ``elapsed``), not a later part that passes by (a path that starts with a back-out move and
        comes back past the start: entered on that pass, the back-out was skipped)."""
        reach = self.replan_reentry_mm + max(reference.cruise_speed, abs(self._v_eff)) * max(elapsed, 0.0)
        return reference.nearest_s(pose[0], pose[1], hint=0.0, window_mm=reach)

    def _off_path(self, reference: Reference, pose, elapsed: float) -> bool:
        """The robot at ``pose`` is farther than :attr:`replan_reentry_mm` from ``reference``
        (a path planned off the tick, from where the robot was ``elapsed`` s ago)."""
        x, y, _, _ = reference.pose_at_s(self._entry_s(reference, pose, elapsed))
        return math.hypot(x - pose[0], y - pose[1]) > self.replan_reentry_mm

    def _apply_replan(self, r, now: float, pose, trigger: float, hits, sensed, elapsed: float | None) -> None:
        """Take a replanning's result at ``now``. ``elapsed``: None when it was planned in this
        tick (the first command on it goes out after ``plan_time_ms``), else how long ago it was
        submitted (s): the new reference, which starts where the robot was then, is entered at the
        robot's place on it (the robot drove on meanwhile) and the latency is the sensor sample to
        this tick."""
        if (not r.ok and getattr(r, "over_budget", False) and not self.waiting
                and self._over_budget_run < self.over_budget_retries):
            # out of time, not out of ways: keep driving the current path (the safety layer slows or
            # stops the robot before what it conflicts with) and plan again at the next fresh
            # reading (min_interval_s later at the earliest)
            self._over_budget_run += 1
            self.replans_over_budget += 1
            if self._over_budget_trigger is None:
                self._over_budget_trigger = trigger
            return
        self._over_budget_run = 0
        if self._over_budget_trigger is not None:
            # the replannings that ran out of time answered this sample first: the latency counts
            # from it, not from the reading that finally got a path
            trigger = min(trigger, self._over_budget_trigger)
            self._over_budget_trigger = None
        if r.ok and r.reference is not None:
            self._done_before += self.reference.nearest_s(pose[0], pose[1], hint=self.progress_s)
            self.progress_s = 0.0
            self.reference = r.reference
            # off the tick: entered at the robot's place on it (it started where the robot was at
            # the submission; the robot drove on meanwhile)
            self._ref_t = 0.0 if elapsed is None else r.reference.time_at_s(
                self._entry_s(r.reference, pose, elapsed))
            self._rate = 1.0
            self.replans += 1
            self.waiting = False
            self.goal_checker.reset()
            self.new_paths.append(r.document)
            # completed at the end of the tick, when the first command on the new path is out (off
            # the tick: ``now`` is already the first tick on the new path, the planning's wall time is
            # inside now - trigger; in the tick: the tick's compute includes the planning)
            self._latency_trigger = trigger
        else:
            if not self.waiting:
                self.waiting = True
            ids = ", ".join(sorted({o.id for o in (hits or sensed)})) or "nothing sensed"
            where = "; ".join(f"{o.id} at ({o.center[0]:.0f}, {o.center[1]:.0f}) r {o.radius:.0f} mm"
                              for o in list(hits or sensed)[:3])
            self._block_reason = f"no path to the goal around the sensed obstacle(s) {ids} ({where}; {r.reason})"

    def _too_close(self, now: float, pose) -> bool:
        """Waiting with a sensed obstacle within ``standoff_mm`` of the rim ahead, and the back
        free (the safety layer, when there is one, allows reversing)."""
        if self.perception is None or self.standoff_mm <= 0.0:
            return False
        R = self.robot.radius_mm
        c, sn = math.cos(pose[2]), math.sin(pose[2])
        close = False
        for ob in self.perception.obstacles(now):
            dx, dy = ob.center[0] - pose[0], ob.center[1] - pose[1]
            if dx * c + dy * sn > 0.0 and math.hypot(dx, dy) - ob.radius - R < self.standoff_mm:
                close = True
                break
        if not close:
            return False
        if not self._map_allows(pose, -1.0):
            return False
        if self.safety is not None:
            return self.safety.check(now, -self.standoff_speed_mm_s, 0.0).zone == "free"
        return True

    def _map_allows(self, pose, sgn: float, look_mm: float = 60.0) -> bool:
        """A straight move forward (``sgn`` 1) or back (-1) by ``look_mm`` keeps the robot's disk
        20 mm off the known map's obstacles and bounds, or brings it no nearer (the sensors have
        blind spots: a wall corner between the IR axes behind the robot)."""
        world = self.world
        if world is None or not hasattr(world, "point_clearance"):
            return True
        x, y, th = pose
        try:
            here, _ = world.point_clearance((x, y), self.robot.radius_mm)
            there, _ = world.point_clearance((x + sgn * look_mm * math.cos(th), y + sgn * look_mm * math.sin(th)),
                                             self.robot.radius_mm)
        except Exception:  # noqa: BLE001 - a map that cannot answer: the sensors decide
            return True
        return there >= 20.0 or there >= here + 1.0

    def _govern(self, now: float, dt: float, pose) -> tuple[RefState, bool]:
        """The reference at this tick through the speed governor: the reference time runs at
        ``rate`` (0..1), lowered at once by a safety stop, by at most the robot's deceleration in a
        slow-down, raised by at most the mission's acceleration. Returns the (scaled) reference
        and whether the safety layer stops the robot now."""
        ref = self.reference
        if self.waiting:
            self._rate = 0.0
            raw = ref.sample(self._ref_t)
            self._v_eff = 0.0
            return RefState(raw.x, raw.y, raw.theta, 0.0, 0.0, 0.0, raw.s, raw.done), False
        ahead = ref.sample(self._ref_t + dt)
        stop = False
        target = 1.0
        if self.safety is not None:
            # the braking distance for the speed the robot drives at (the reference's scaled by the
            # governor) plus what it can gain before the next tick: a robot held by a stop must not
            # stay held by the braking distance of the cruise speed it does not drive at
            brake = abs(ahead.v) * self._rate + ref.accel * 2.0 * max(dt, self._tick_dt)
            v = self.safety.check(now, ahead.v, ahead.w, brake)
            self.safety_verdict = v
            if v.zone == "stop":
                stop, target = True, 0.0
            elif abs(ahead.v) > v.limit_mm_s:
                target = v.limit_mm_s / abs(ahead.v)
            cap = self._near_sensed_cap(now, ahead.v, pose)
            if not stop and abs(ahead.v) > cap:
                target = min(target, cap / abs(ahead.v))
        vmax = max(abs(ahead.v), 1.0)
        if stop:
            self._rate = 0.0
        elif target < self._rate:
            self._rate = max(target, self._rate - dt * self.robot.max_accel_mm_s2 / vmax)
        elif target > self._rate:
            self._rate = min(target, self._rate + dt * ref.accel / max(ref.cruise_speed, 1.0))
        self._ref_t += dt * self._rate
        raw = ref.sample(self._ref_t)
        r = self._rate
        self._v_eff = raw.v * r
        if r == 1.0:
            return raw, stop
        return RefState(raw.x, raw.y, raw.theta, raw.v * r, raw.w * r, raw.v_dot * r, raw.s, raw.done), stop

    def _filter_command(self, now: float, vl: float, vr: float, measured, pose) -> tuple[float, float, bool]:
        """The safety layer on the wheel command itself (after the controller): the translation
        the controller asks for (which is not the reference's: turning on the spot, the tracking
        controller still drives forward or back to catch up) and the robot's measured one (the
        wheels lag the command) are both checked. A stop zone hit returns (vl, vr, True) (the
        caller stops the robot); in a slowdown zone the translation is capped, the turn rate kept.
        (mm/s, rad/s)"""
        sm = self.safety
        assert sm is not None
        L = self.robot.wheel_distance_mm
        v, w = 0.5 * (vl + vr), (vr - vl) / L
        vm, wm = float(measured[0]), float(measured[1])
        # the braking distance for the speed the wheels can reach by the next tick or two
        reach = abs(vm) + 2.0 * self.robot.max_accel_mm_s2 * self._tick_dt
        verdict = sm.check(now, v, w, reach)
        # the measured motion too, whatever the command's sign: a robot still rolling toward
        # something while the command reverses is stopped at once (both wheels brake alike)
        if abs(vm) >= sm.moving_mm_s and verdict.zone != "stop":
            other = sm.check(now, vm, wm)
            if other.limit_mm_s < verdict.limit_mm_s:
                verdict = other
        if verdict.zone == "stop":
            self.safety_verdict = verdict
            return vl, vr, True
        # a creep (under ``moving_mm_s``, which the monitor lets pass as "still"), commanded or
        # still rolling on the wheels, toward something in the stop zone, or while something
        # closes in: no translation at all (a robot creeping at 1-4 mm/s while a person walks
        # into it is driving into them)
        for creep, turn in ((v, w), (vm, wm)):
            if creep != 0.0 and abs(creep) < sm.moving_mm_s:
                c = sm.creep_check(now, creep, turn)
                if c.zone == "stop" or sm.approaching(now):
                    if c.zone == "stop":
                        self.safety_verdict = c
                    return vl, vr, True
        limit = verdict.limit_mm_s
        cap = self._near_sensed_cap(now, v, pose)
        if cap < limit:
            limit = cap
            from nav.mission.safety import SafetyVerdict as _Verdict

            verdict = _Verdict(cap, "slow", verdict.distance_mm,
                                     f"a sensed obstacle within {self.near_sensed_mm:.0f} mm ahead")
        if abs(v) > limit:
            self.safety_verdict = verdict
            v = math.copysign(limit, v)
            vl, vr = unicycle_to_wheels(v, w, L)
        return vl, vr, False

    def _evade_step(self, now: float, pose, measured) -> tuple[float, float] | None:
        """Get out of the way of something walking into a still robot: the wheel speeds (mm/s)
        of a straight move away from it, or None.

        Starts when the robot translates slower than ``evade_start_mm_s`` and the IR ring sees a
        return closing in by itself while the robot stood still (:meth:`SafetyMonitor.threats`).
        The move is forward or back (forward first), with every IR return within ``evade_mm``
        behind it (:meth:`_evade_toward_near`: never a component toward anything near), only into
        a direction the safety layer finds free at the evasion speed (its stop zone with the
        braking distance and the slowdown cap, without the closing-in rule; the cap near sensed
        obstacles) and the known map allows (:meth:`_map_allows`), at the closing speed plus
        60 mm/s, at least 80 mm/s, at most ``evade_speed_mm_s`` forward and
        ``evade_back_speed_mm_s`` reversing (only the IR ring sees back there). It goes on
        while the ring sees something within ``evade_mm`` on the side the move leaves (at least
        0.5 s; ending 0.3 s after), at most ``evade_max_mm`` of driving, and ends at once when
        the way is no longer free. Then the mission plans again from where the robot stands
        (the reference waited meanwhile; the time counts in ``blocked_s``)."""
        sm = self.safety
        assert sm is not None
        v_meas = float(measured[0])
        ev = self._evading
        threats = sm.threats(now)
        if ev is None:
            if not threats or abs(v_meas) > self.evade_start_mm_s or self.evade_max_mm <= 0.0:
                return None
            b, d, c = max(threats, key=lambda t: t[2] / max(t[1], 1.0))
            for sgn in (1.0, -1.0):
                if self._evade_toward_near(now, sgn):
                    continue  # the move would translate toward something near (the threat or another)
                top = self.evade_speed_mm_s if sgn > 0 else self.evade_back_speed_mm_s
                speed = min(top, max(c + 60.0, self.evade_min_speed_mm_s))
                speed = self._evade_speed(now, pose, sgn, speed, v_meas)
                if speed > 0.0:
                    self._evading = ev = {"sign": sgn, "speed": speed, "since": now, "seen": now,
                                          "odo": sm._odo, "why": f"{d:.0f} mm, closing at {c:.0f} mm/s"}
                    self.evasions += 1
                    break
            if ev is None:
                return None
        sgn = ev["sign"]
        # going on while the thing is still near on the side the move leaves (the robot moves:
        # ``threats`` no longer sees it closing in)
        if any(math.cos(b) * sgn < 0.35 and d <= sm.evade_mm for b, d in sm.returns(now)):
            ev["seen"] = now
        speed = 0.0 if self._evade_toward_near(now, sgn) else self._evade_speed(now, pose, sgn, ev["speed"], v_meas)
        done = (speed <= 0.0 or sm._odo - ev["odo"] >= self.evade_max_mm
                or (now - ev["since"] >= self.evade_min_s and now - ev["seen"] > self.evade_linger_s))
        if done:
            self._evading = None
            self._after_evasion(now, pose)
            return None
        v = sgn * speed
        return v, v

    def _evade_toward_near(self, now: float, sgn: float) -> bool:
        """A straight move forward (``sgn`` 1) or back (-1) might translate toward an IR return
        within ``evade_mm``: anything near must be behind the move, on a sensor more than 120
        degrees off its direction (seen there, it is within ~67 degrees of straight behind: the
        move has no component toward it). A return on a side sensor (90 degrees) blocks both
        ways: the ring's 45-degree axes do not say on which side of abeam it is."""
        sm = self.safety
        assert sm is not None
        for b, d in sm.returns(now):
            if d > sm.evade_mm:
                continue
            if sgn * math.cos(b) > -0.5:
                return True  # ahead or beside
        return False

    def _evade_speed(self, now: float, pose, sgn: float, speed: float, v_meas: float) -> float:
        """The evasion's speed (mm/s) the safety layer allows straight ahead (``sgn`` 1) or back
        (-1): 0 when the stop zone has something at that speed's braking distance."""
        sm = self.safety
        assert sm is not None
        brake = max(abs(v_meas), speed)
        if not self._map_allows(pose, sgn):
            return 0.0
        verdict = sm.check(now, sgn * speed, 0.0, brake, closing=False)
        if verdict.zone == "stop":
            return 0.0
        speed = min(speed, verdict.limit_mm_s, self._near_sensed_cap(now, sgn * speed, pose))
        return speed if speed >= sm.moving_mm_s else 0.0

    def _after_evasion(self, now: float, pose) -> None:
        """An evasion ended off the path: plan again from where the robot stands."""
        if self.replanner is None or self.perception is None or self._pending is not None:
            return
        stamp = self._sensor_stamp if self._sensor_stamp is not None else now
        self._try_replan(now, pose, self.perception.obstacles(now), stamp, 0.0)

    def _near_sensed_cap(self, now: float, v: float, pose) -> float:
        """A speed cap (mm/s) near what perception remembers: within ``near_sensed_mm`` of the rim
        in the half of the plane the robot translates toward, at most ``near_sensed_speed_mm_s``.
        The raw sensors have blind spots (between the IR ring's axes, the ultrasonic sensors' 250
        mm dead zone): slow, the IR ring has time to see a corner before the rim gets there. Only a
        cap, never a stop (a cluster estimated over the robot does not hold it)."""
        if self.perception is None or abs(v) < 1e-9 or self.near_sensed_mm <= 0.0:
            return math.inf
        x, y, th = pose
        c, sn = math.cos(th), math.sin(th)
        sign = 1.0 if v > 0 else -1.0
        R = self.robot.radius_mm
        for ob in self.perception.obstacles(now):
            dx, dy = ob.center[0] - x, ob.center[1] - y
            d = math.hypot(dx, dy)
            if d - ob.radius - R < self.near_sensed_mm and sign * (dx * c + dy * sn) > 0.3 * d:
                return self.near_sensed_speed_mm_s
        return math.inf

    def _stop_turn(self, dt: float, u_mm_s: float, wheels) -> tuple[float, float]:
        """The wheel speeds (mm/s) of a stop that ends the translation first: a turn on the spot
        (-u, u). While the robot still translates (measured ``wheels``), ``u`` is its current turn
        part, so both wheels brake alike at the full acceleration limit (setting both to zero from
        a turn, or asking a new turn, brakes one wheel less: the robot goes on translating); once
        still, ``u`` moves from the last command's toward ``u_mm_s`` by at most the limit."""
        ml, mr = wheels
        if abs(0.5 * (ml + mr)) > 5.0:
            u = 0.5 * (mr - ml)
        else:
            # a creep: ramp the turn from the wheels' own turn part (not the last command's, which
            # they may be far from: both wheels then move toward it at the same rate and the creep
            # goes on until one gets there), leaving room in the tick's acceleration to end the creep
            creep = abs(0.5 * (ml + mr))
            u0 = 0.5 * (mr - ml)
            du = max(self.robot.max_accel_mm_s2 * max(dt, 0.0) - creep, 0.0)
            u = min(max(u_mm_s, u0 - du), u0 + du)
        return -u, u

    # -- one tick ------------------------------------------------------------------------------
    def tick(self, sample: RobotSample, now: float | None = None) -> tuple[float, float]:
        """The wheel speeds (vl, vr) in mm/s for this tick (``now``: default the clock's). May
        set :attr:`outcome` (the wheels are then zero); :meth:`telemetry` describes the tick."""
        now = self.clock.monotonic() if now is None else now
        wall0 = self.compute_clock()
        if self.t0 is None:
            self.t0 = now
            self._phase_since = now
        t = self.mission_time(now)
        dt = 0.0 if self._last_t is None else max(t - self._last_t, 0.0)
        self._last_t = t
        if dt > 0.0:
            self._tick_dt = min(dt, 0.1)
        x, y, th = sample.pose
        self.xy.append((x, y))
        cfg = self.cfg
        L = self.robot.wheel_distance_mm
        pose = (x, y, th)
        wheels = sample.wheel_speeds(L)
        if cfg.predict:
            # latency compensation: the sample is ``age`` s old (the odometry and control rates
            # are not synchronised); move it forward with its own wheel speeds (equation (1))
            age = min(max(now - sample.stamp, 0.0), cfg.predict_max_s)
            if age > 0.0:
                pose = integrate_pose(x, y, th, wheels[0], wheels[1], L, age)
        if self.perception is not None:
            self.perception.add_pose(sample.stamp, sample.pose)
            self.perception.update(now)
        held = False
        spin = False  # a safety stop: no translation, the controller's turn on the spot goes on
        evade = None
        if self.safety is not None:
            self.safety.advance(now, float(sample.velocity[0]), float(sample.velocity[1]))
        if self.phase == "tracking":
            self._replan_step(now, pose)
            if self.safety is not None:
                evade = self._evade_step(now, pose, sample.velocity)
            ref, held = self._govern(now, dt, pose)
            cmd = self.controller.compute_command(pose, sample.velocity, ref)
            spin = held
        else:
            self._ref_t += dt
            ref, cmd = step(self.controller, self.reference, self._ref_t, pose, sample.velocity)
        vl, vr = cmd.vl, cmd.vr
        if self.phase == "tracking" and not (self.waiting or held) and self.safety is not None:
            vl, vr, spin = self._filter_command(now, vl, vr, sample.velocity, pose)
            if spin and abs(ref.v) >= self.safety.moving_mm_s:
                self._rate = 0.0  # a reference that translates waits for the robot
                held = True
        if evade is not None:
            self._rate = 0.0
            held = True
        gc = self.goal_checker
        blocked = self.phase == "tracking" and (self.waiting or held)
        self.backing = False
        if spin or blocked:
            # a disk turning on the spot moves no rim point toward anything: the stop keeps the
            # controller's turn (none while waiting), both wheels changing alike
            vl, vr = self._stop_turn(dt, 0.5 * (vr - vl) if spin else 0.0, wheels)
        if blocked:
            if evade is not None:
                vl, vr = evade  # out of the way of something walking into the robot
            elif self.waiting and self._too_close(now, pose):
                vl = vr = -self.standoff_speed_mm_s
                self.backing = True
            self.blocked_s += dt
            if self._blocked_since is None:
                self._blocked_since = now
        else:
            self._blocked_since = None
        if self.phase == "tracking" and blocked:
            if now - self._blocked_since > self.block_timeout_s:
                why = self._block_reason if self.waiting else (
                    f"the safety layer stopped the robot: {self.safety_verdict.reason}" if self.safety_verdict else "")
                self._end("failed", "blocked", f"the way to the goal stayed blocked for {self.block_timeout_s:g} s: "
                          f"{why}", now)
        elif self.phase == "tracking":
            self.n += 1
            self.sum_ye2 += cmd.ye * cmd.ye
            self.max_abs_ye = max(self.max_abs_ye, abs(cmd.ye))
            self.max_abs_xe = max(self.max_abs_xe, abs(cmd.xe))
            self.saturated_ticks += bool(cmd.saturated)
            failure = self.progress_checker.check(self._ref_t, self.reference.duration_s, cmd.xe, cmd.ye,
                                                  gc.distance_mm(pose, self.goal), gc.is_reached(pose, self.goal))
            if failure is not None:
                self._end("failed", failure.code, failure.message, now)
                vl = vr = 0.0
            elif ref.done and gc.arrived(now, pose, self.goal, (vl, vr)):
                self._set_phase("aligning" if self.goal_theta is not None else "stopping", now)
                vl = vr = 0.0
        elif self.phase == "aligning":
            assert self.goal_theta is not None
            if gc.heading_reached(pose[2], self.goal_theta) or now - self._phase_since > cfg.align_timeout_s:
                self._set_phase("stopping", now)
                vl = vr = 0.0
            else:
                err = wrap_angle(self.goal_theta - pose[2])
                w = max(-cfg.align_rate_rad_s, min(cfg.align_rate_rad_s, 3.0 * err))
                if abs(w) < 0.08:
                    w = math.copysign(0.08, err)
                vl, vr = unicycle_to_wheels(0.0, w, L)
        if self.phase == "stopping":
            vl = vr = 0.0
            if gc.is_stopped(wheels) or now - self._phase_since >= cfg.stop_wait_s:
                self._end("succeeded", None, None, now)
        self.last = TickSample(pose, (ref.x, ref.y, ref.theta), (cmd.xe, cmd.ye, cmd.thetae), (cmd.s1, cmd.s2),
                               (vl, vr), ref, cmd, sample, now)
        if self._latency_trigger is not None:
            # replan latency: the triggering reading's age when this tick started (the run's clock)
            # plus this tick's compute up to the command on the new path (``compute_clock``:
            # perception, the conflict check, the planning, the controller)
            self.replan_latencies_ms.append(max(now - self._latency_trigger, 0.0) * 1e3
                                            + (self.compute_clock() - wall0) * 1e3)
            self._latency_trigger = None
        return vl, vr

    def telemetry(self) -> dict:
        """The telemetry fields of the last tick (the service's ``khepera/telemetry`` sample)."""
        s = self.last
        ref, cmd, src = s.refstate, s.command, s.source
        if ref is None or cmd is None or src is None:
            raise RuntimeError("no tick yet")
        vl, vr = s.wheels
        if vl == cmd.vl and vr == cmd.vr:
            v, w = cmd.v, cmd.w
        else:
            v, w = 0.5 * (vl + vr), (vr - vl) / self.robot.wheel_distance_mm
        pose = s.pose
        return {
            "mission_id": self.mission_id, "phase": self.phase, "t": self.mission_time(s.now),
            "x": pose[0], "y": pose[1], "theta": pose[2], "odom_seq": src.seq,
            "odom_age_ms": (s.now - src.stamp) * 1e3,
            "xr": ref.x, "yr": ref.y, "thetar": ref.theta, "v_ref": ref.v, "w_ref": ref.w, "s_ref": ref.s,
            "xe": cmd.xe, "ye": cmd.ye, "thetae": cmd.thetae, "s1": cmd.s1, "s2": cmd.s2,
            "v": v, "w": w, "vl": vl, "vr": vr, "saturated": bool(cmd.saturated),
            "replans": self.replans, "waiting": self.waiting,
            "safety": self.safety_verdict.zone if self.safety_verdict is not None else None,
        }

    def _set_phase(self, phase: str, now: float) -> None:
        self.phase = phase
        self._phase_since = now

    def _end(self, state: str, code: str | None, message: str | None, now: float) -> None:
        if self.outcome is None:
            wall = self.clock.time() - (self.clock.monotonic() - now)
            self.outcome = Outcome(state, code, message, now, wall)

    def end(self, state: str, code: str | None, message: str | None, now: float | None = None) -> Outcome:
        """End the run from outside (cancel, stop, robot lost); the first outcome wins."""
        self._end(state, code, message, self.clock.monotonic() if now is None else now)
        assert self.outcome is not None
        return self.outcome

    # -- trace and progress -----------------------------------------------------------------------
    def trace_due(self, now: float | None = None) -> tuple | None:
        """A trace row (the fields of ``service.store.TRACE_FIELDS``) when one is due."""
        t = self.mission_time(now)
        # 5 ms of slack for the tick jitter; the schedule is fixed (no drift)
        if t + 0.005 < self._next_trace and self.outcome is None:
            return None
        self._next_trace += self.cfg.trace_period_s
        if self._next_trace <= t:
            self._next_trace = t + self.cfg.trace_period_s
        return self.trace_row(t)

    def trace_row(self, t: float) -> tuple:
        s = self.last
        return (round(t, 4), *s.pose, *s.ref, *s.errors, *s.wheels, *s.surfaces)

    def state_due(self, now: float | None = None) -> bool:
        now = self.clock.monotonic() if now is None else now
        if now < self._next_state:
            return False
        self._next_state = now + self.cfg.state_period_s
        return True

    def progress(self, now: float | None = None) -> dict:
        x, y, th = self.last.pose
        self.progress_s = self.reference.nearest_s(x, y, hint=self.progress_s)
        total = self.reference.length_mm + self._done_before
        return {
            "distance_done_mm": round(self._done_before + self.progress_s, 1),
            "distance_remaining_mm": round(self.reference.distance_remaining(self.progress_s), 1),
            "path_length_mm": round(total, 1),
            "elapsed_s": round(self.mission_time(now), 3),
            "phase": self.phase,
            "pose": {"x": round(x, 2), "y": round(y, 2), "theta": round(th, 5)},
            "replans": self.replans,
            "waiting": self.waiting,
            "blocked_s": round(self.blocked_s, 3),
            "contacts": self.contacts,
            "replan_latency_ms": self.replan_latency_ms(),
            "safety": self.safety_verdict.zone if self.safety_verdict is not None else None,
        }

    def replan_latency_ms(self) -> dict | None:
        """p50 / p99 / max (ms) and count ``n`` of the replanning latencies so far (None before the
        first), with the counts of discarded off-tick results and over-budget replannings."""
        lat = self.replan_latencies_ms
        if not lat:
            return None
        q = sorted(lat)

        def pct(p: float) -> float:
            return round(q[min(len(q) - 1, max(0, math.ceil(p / 100.0 * len(q)) - 1))], 3)

        return {"p50": pct(50), "p99": pct(99), "max": round(q[-1], 3), "n": len(q),
                # off the tick: results the robot had driven away from (planned again, the latency
                # kept from the first trigger); replannings that ran out of their budget
                "discarded": self.replans_discarded, "over_budget": self.replans_over_budget}

    def summary(self) -> dict:
        """max / rms lateral error, max along-track error over the tracking phase (mm), and the
        fraction of its ticks whose wheel speeds were saturated."""
        rms = math.sqrt(self.sum_ye2 / self.n) if self.n else 0.0
        return {"max_lateral_error_mm": self.max_abs_ye, "rms_lateral_error_mm": rms,
                "max_along_track_error_mm": self.max_abs_xe,
                "saturated_fraction": self.saturated_ticks / self.n if self.n else 0.0}
