"""The control loop: one dedicated thread on a monotonic deadline schedule at ``control_hz``.

The mission itself is :class:`nav.mission.MissionRun` (pure computation: reference sampling,
controller, phases, goal and progress checkers, statistics; the offline simulator drives the same
class). This module keeps what is the service's own: the fixed-rate thread and its timing
statistics (:class:`LoopStats`), the adaptation of hal's :class:`~hal.base.RobotState` to the
pipeline's :class:`~nav.mission.RobotSample` (:func:`robot_sample`), the HAL writes and the
hand-overs. Every tick it reads the HAL state and, while a mission runs, hands the sample to the
run, writes the wheel speeds it returns and publishes one telemetry sample. Time comes from the
:class:`~nav.clock.Clock` the loop is given (default the system's); :meth:`ControlLoop.tick`
runs one tick without the thread.

Safety rules: the wheels are zeroed whenever a mission ends, is canceled, paused or stopped;
odometry older than ``stale_s`` stops the wheels and fails the mission with ``robot_lost``; a
failing HAL write fails it the same way. While a mission is active the loop writes a command
every tick (the simulator's deadman is 250 ms). Idle, it holds the wheels: a zero command every
``hold_period_s`` (0.1 s, well within the deadman), so the service stays the one controller the
robot obeys (docs/security.md, "One controller at a time") and a stray publisher is refused.

Robustness: a state whose numbers are unusable, or a tick that raises on it, is skipped (the
previous command stays in force, counted in ``tick_errors``); the mission fails ``robot_lost``
only when no usable state arrived for ``stale_s``. Each tick also feeds the alarms
(:mod:`service.alarms`): motion the service did not command, and odometry that names another
controller as the wheels' owner; a mission fails ``command_refused`` when the odometry says
another controller has driven the wheels for more than ``FOREIGN_OWNER_S`` (0.5 s).

I/O: only the HAL write, Zenoh puts (non-blocking) and queue puts; everything else (trace
persistence, the end of a mission's bookkeeping) is handed over through callbacks that enqueue.

Threads: :meth:`ControlLoop.abort`, :meth:`pause`, :meth:`resume`, :meth:`emergency_stop` may be
called from any thread; they take the loop's lock, so a tick never writes a command after a
stop. Units: mm, mm/s, rad, rad/s, s.
"""

from __future__ import annotations

import logging
import math
import threading
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from hal.abilities import Arbitrated, ProximitySensor, UltrasonicSensor
from hal.base import HalError, RobotInterface, RobotState, WheelCommand
from nav.clock import SYSTEM_CLOCK, Clock
from nav.mission import MissionRun, Outcome, RobotSample, RunConfig
from service.alarms import AlarmBoard, MotionWatch
from service.replan_pool import ReplanPool

# MissionRun, Outcome and RunConfig live in nav.mission (re-exported for the service's modules)
__all__ = ["ControlLoop", "LoopCallbacks", "LoopStats", "MissionRun", "Outcome", "RunConfig", "robot_sample"]

log = logging.getLogger(__name__)

#: a mission fails ``command_refused`` when another controller drives the wheels this long (s)
FOREIGN_OWNER_S = 0.5


# -- loop statistics --------------------------------------------------------------------------------
class LoopStats:
    """Tick periods and work times in a ring buffer (the newest ``capacity`` ticks) plus totals.

    A tick is an *overrun* when its period exceeded 1.5 times the nominal period (a deadline was
    missed); missed deadlines are skipped, not bunched.
    """

    def __init__(self, nominal_s: float, capacity: int = 1 << 16, clock: Clock = SYSTEM_CLOCK) -> None:
        self.nominal_s = nominal_s
        self.clock = clock
        self.capacity = capacity
        self._lock = threading.Lock()
        self._t = np.zeros(capacity)  # monotonic start of the tick
        self._period = np.zeros(capacity)
        self._work = np.zeros(capacity)
        self._n = 0
        self.ticks = 0
        self.overruns = 0
        self.missed_deadlines = 0
        self.max_period_s = 0.0
        self.max_work_s = 0.0
        self.started = clock.monotonic()

    def add(self, t: float, period: float, work: float) -> bool:
        over = period > 1.5 * self.nominal_s
        with self._lock:
            i = self._n % self.capacity
            self._t[i], self._period[i], self._work[i] = t, period, work
            self._n += 1
            self.ticks += 1
            if over:
                self.overruns += 1
            if period > self.max_period_s:
                self.max_period_s = period
            if work > self.max_work_s:
                self.max_work_s = work
        return over

    def summary(self, window_s: float | None = None) -> dict:
        """p50/p99/max of the period and work time (ms) over the last ``window_s`` seconds (all
        buffered ticks when None), the tick and overrun counts in that window and in total."""
        with self._lock:
            n = min(self._n, self.capacity)
            t, period, work = self._t[:n].copy(), self._period[:n].copy(), self._work[:n].copy()
            totals = {"ticks_total": self.ticks, "overruns_total": self.overruns,
                      "missed_deadlines_total": self.missed_deadlines,
                      "max_period_ms_total": self.max_period_s * 1e3, "max_work_ms_total": self.max_work_s * 1e3}
        if window_s is not None and n:
            keep = t >= self.clock.monotonic() - window_s
            period, work = period[keep], work[keep]
        out: dict[str, Any] = {"nominal_period_ms": self.nominal_s * 1e3, "hz": 1.0 / self.nominal_s,
                               "window_s": window_s, "ticks": int(len(period))}
        if len(period):
            p = period * 1e3
            w = work * 1e3
            out.update(
                period_ms={"p50": _r(np.percentile(p, 50)), "p99": _r(np.percentile(p, 99)), "max": _r(p.max()),
                           "mean": _r(p.mean()), "min": _r(p.min())},
                work_ms={"p50": _r(np.percentile(w, 50)), "p99": _r(np.percentile(w, 99)), "max": _r(w.max())},
                overruns=int(np.count_nonzero(period > 1.5 * self.nominal_s)),
                jitter_ms={"p99_abs": _r(np.percentile(np.abs(p - self.nominal_s * 1e3), 99)),
                           "max_abs": _r(np.abs(p - self.nominal_s * 1e3).max())},
            )
        else:
            out.update(period_ms=None, work_ms=None, overruns=0, jitter_ms=None)
        out.update(totals)
        return out


def _r(x: float) -> float:
    return round(float(x), 4)


# -- the adaptation from the HAL to the pipeline ------------------------------------------------------
def robot_sample(state: RobotState) -> RobotSample:
    """hal's :class:`RobotState` as the pipeline's plain :class:`nav.mission.RobotSample` (the
    stamp is the local monotonic time of reception, the clock the loop runs on)."""
    return RobotSample((state.x, state.y, state.theta), (state.v, state.w), state.monotonic,
                       (state.vl, state.vr), state.seq)


# -- the loop --------------------------------------------------------------------------------------------
@dataclass
class LoopCallbacks:
    """What the loop hands over (each must only enqueue or do cheap in-memory work)."""

    telemetry: Callable[[dict], None] = lambda doc: None
    trace: Callable[[str, tuple], None] = lambda mission_id, row: None
    progress: Callable[[MissionRun, float], None] = lambda run, now: None
    ended: Callable[[MissionRun], None] = lambda run: None
    #: a replan's new Path document (publish on ``mission/path``)
    path: Callable[[dict], None] = lambda doc: None
    #: the ``perception/obstacles`` document, every ``perception_period_s``
    perception: Callable[[dict], None] = lambda doc: None


class ControlLoop:
    """The control thread. ``start()`` / ``stop()``; ``start_run(run)`` hands it a mission."""

    def __init__(
        self,
        hal: RobotInterface,
        control_hz: float = 50.0,
        stale_s: float = 0.3,
        callbacks: LoopCallbacks | None = None,
        rt_priority: int = 0,
        manage_gc: bool = False,
        alarms: AlarmBoard | None = None,
        hold_period_s: float | None = 0.1,
        clock: Clock = SYSTEM_CLOCK,
        replan_in: str = "process",
    ) -> None:
        if not (0.0 < control_hz <= 1000.0):
            raise ValueError(f"control_hz must be in (0, 1000], got {control_hz!r}")
        self.hal = hal
        self.hz = float(control_hz)
        self.period = 1.0 / self.hz
        self.stale_s = float(stale_s)
        self.cb = callbacks or LoopCallbacks()
        self.clock = clock
        self._wall_to_mono = clock.monotonic() - clock.time()
        self.stats = LoopStats(self.period, clock=clock)
        self._lock = threading.RLock()
        self._run: MissionRun | None = None
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._seq = 0
        self.last_command: dict | None = None
        self.last_error: str | None = None
        self.rt_priority = int(rt_priority)
        self.scheduling = "default"
        #: run Python's cyclic garbage collector from this thread, between ticks (see _collect)
        self.manage_gc = bool(manage_gc)
        self.gc_max_ms = 0.0
        self._gc_ticks = 0
        self._gc_full_at = 0.0
        self.alarms = alarms
        self.motion = MotionWatch()
        #: idle: a zero command this often (None: write nothing while idle)
        self.hold_period_s = hold_period_s
        self._next_hold = 0.0
        self.tick_errors = 0
        self._last_ok_tick = 0.0
        self._foreign_since: float | None = None
        self._last_good = 0.0
        self._last_tick_error_log = -math.inf
        #: the perception document's period (s): 5 Hz
        self.perception_period_s = 0.2
        self._next_perception = 0.0
        self._map_obstacles: tuple[int, list] | None = None
        self.contacts_seen = 0
        #: the replannings of the runs (issue 12) run off the control tick, in one worker process
        #: (service.replan_pool: a planning around tens of sensed circles takes 5-30 ms, more
        #: than a 50 Hz period); None: in the tick (``replan_in="tick"``)
        if replan_in not in ("process", "thread", "tick"):
            raise ValueError(f"replan_in must be 'process', 'thread' or 'tick', got {replan_in!r}")
        self.replan_executor = ReplanPool(replan_in) if replan_in != "tick" else None

    # -- lifecycle ---------------------------------------------------------------------------------
    def start(self) -> None:
        if self.replan_executor is not None:
            # the replanning worker process is spawned and warmed up now, while no mission runs
            # (its start takes a core for about a second: during a mission that would cost ticks)
            self.replan_executor.start()
        if self._thread is None:
            self._thread = threading.Thread(target=self._main, name="control-loop", daemon=True)
            self._thread.start()

    def stop(self) -> None:
        """Stop the thread (wheels zeroed if a run was active; the run is returned by
        :meth:`abort` to the caller beforehand)."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(2.0)
            self._thread = None
        if self.replan_executor is not None:
            self.replan_executor.shutdown(wait=False)

    @property
    def alive(self) -> bool:
        return self._thread is not None and self._thread.is_alive()

    # -- commands from other threads ------------------------------------------------------------------
    def start_run(self, run: MissionRun) -> None:
        with self._lock:
            if self._run is not None:
                raise RuntimeError(f"mission {self._run.mission_id} is already running")
            self._run = run
            self._last_ok_tick = self.clock.monotonic()
            self._foreign_since = None

    @property
    def run(self) -> MissionRun | None:
        return self._run

    def abort(self, mission_id: str | None, state: str, code: str | None, message: str | None) -> MissionRun | None:
        """End the active run (``mission_id`` None: whichever) with the given outcome, zero the
        wheels at once, and return it (None if no such run). The caller finalises it."""
        with self._lock:
            run = self._run
            if run is None or (mission_id is not None and run.mission_id != mission_id):
                return None
            self._run = None
            run.end(state, code, message)
            self._zero()
            self._push_last(run)
            return run

    def emergency_stop(self) -> MissionRun | None:
        """Zero the wheels now; the active run (if any) ends failed ``emergency_stop``."""
        with self._lock:
            run = self._run
            self._run = None
            self._zero()
            if run is not None:
                run.end("failed", "emergency_stop", "emergency stop requested (POST /robot/stop)")
                self._push_last(run)
            return run

    def pause(self, mission_id: str) -> bool:
        with self._lock:
            run = self._run
            if run is None or run.mission_id != mission_id:
                return False
            run.pause(self.clock.monotonic())
            self._zero()
            return True

    def resume(self, mission_id: str) -> bool:
        with self._lock:
            run = self._run
            if run is None or run.mission_id != mission_id:
                return False
            run.resume(self.clock.monotonic())
            return True

    def note_contact(self, doc: dict) -> None:
        """A ``sim/contact`` message (from the bus's thread): counted on the active run."""
        self.contacts_seen += 1
        run = self._run
        if run is None:
            return
        speed = doc.get("robot_speed_toward_mm_s")
        if isinstance(speed, bool) or not isinstance(speed, (int, float)) or not math.isfinite(speed):
            speed = None
        run.note_contact(speed)

    def _feed(self, run: MissionRun) -> None:
        """Hand the backend's newest sensor readings to the run (it ignores repeats)."""
        hal = self.hal
        # the backends stamp readings on the wall clock; the pipeline runs on the loop's
        # (monotonic) clock, as the odometry samples do: shift by the two clocks' offset (taken
        # once, so one reading keeps one stamp and is fed once)
        offset = self._wall_to_mono
        if isinstance(hal, ProximitySensor):
            got = hal.proximity_reading()
            if got is not None:
                run.feed_proximity(got[1] + offset, got[0])
        if isinstance(hal, UltrasonicSensor):
            got = hal.ultrasonic_reading()
            if got is not None:
                run.feed_ultrasonic(got[1] + offset, got[0])

    def perception_doc(self, run: MissionRun | None, now: float) -> dict:
        """The ``perception/obstacles`` document: the run's map obstacles (``source: "map"``) and
        sensed ones (``"sensed"``); stamps on the wall clock."""
        offset = self.clock.time() - now
        obstacles: list = []
        if run is not None:
            if run.world is not None:
                if self._map_obstacles is None or self._map_obstacles[0] != id(run.world):
                    docs = []
                    for ob in run.world.obstacles:
                        d = ob.to_dict()
                        d.update(velocity=None, source="map", last_seen=None)
                        docs.append(d)
                    self._map_obstacles = (id(run.world), docs)
                obstacles.extend(self._map_obstacles[1])
            for ob in run.sensed(now):
                d = ob.to_dict()
                d["last_seen"] = round(ob.last_seen + offset, 3)
                obstacles.append(d)
        return {"stamp": self.clock.time(), "mission_id": run.mission_id if run is not None else None,
                "replans": run.replans if run is not None else 0,
                "waiting": run.waiting if run is not None else False, "obstacles": obstacles}

    def _publish_perception(self, run: MissionRun | None, now: float) -> None:
        if now < self._next_perception:
            return
        self._next_perception = now + self.perception_period_s
        try:
            self.cb.perception(self.perception_doc(run, now))
        except Exception:  # noqa: BLE001 - never lose the loop to a publication
            log.debug("perception publication failed", exc_info=True)

    # -- the thread -----------------------------------------------------------------------------------
    def _zero(self) -> None:
        try:
            self.hal.write(WheelCommand(0.0, 0.0))
            self._note_command(0.0, 0.0)
        except HalError as exc:
            self.last_error = f"stop failed: {exc}"

    def _note_command(self, vl: float, vr: float) -> None:
        self.last_command = {"vl": vl, "vr": vr, "stamp": self.clock.time(), "monotonic": self.clock.monotonic()}

    def _push_last(self, run: MissionRun) -> None:
        """The final trace row of a run that ends."""
        try:
            self.cb.trace(run.mission_id, run.trace_row(run.mission_time(self.clock.monotonic())))
        except Exception:  # noqa: BLE001
            log.exception("trace callback failed")

    def _raise_priority(self) -> None:
        """Best effort: real-time scheduling (SCHED_FIFO) for this thread, else a lower nice
        value, so that the control thread gets a CPU promptly when the machine is busy (it only
        runs for well under a millisecond a tick). Needs CAP_SYS_NICE; silently skipped without."""
        self.scheduling = "default"
        if self.rt_priority <= 0:
            return
        import os

        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(self.rt_priority))  # 0: this thread
            self.scheduling = f"SCHED_FIFO {self.rt_priority}"
            return
        except (AttributeError, OSError):
            pass
        try:
            os.setpriority(os.PRIO_PROCESS, threading.get_native_id(), -10)
            self.scheduling = "nice -10"
        except (AttributeError, OSError):
            pass

    def _collect(self, now: float) -> int:
        """Python's automatic garbage collection runs whenever an allocation crosses a threshold, in
        whichever thread, and a collection of the older generations holds the GIL for tens of
        milliseconds: measured, that delayed ticks by 15-50 ms under request load. With
        ``manage_gc`` the automatic collection is off and this thread collects right after a
        tick, in its slack: the young generation every tick (about a millisecond), the middle
        one every 10 ticks, a full collection only while no mission runs (every 5 s; the idle
        period it lengthens is left out of the statistics). Returns the generation collected."""
        import gc

        self._gc_ticks += 1
        gen = 1 if self._gc_ticks % 10 == 0 else 0
        if self._run is None and now - self._gc_full_at >= 5.0:
            gen, self._gc_full_at = 2, now
        t = self.clock.monotonic()
        gc.collect(gen)
        if gen < 2:
            self.gc_max_ms = max(self.gc_max_ms, 1e3 * (self.clock.monotonic() - t))
        return gen

    def _main(self) -> None:
        self._raise_priority()
        if self.manage_gc:
            import gc

            gc.disable()
        try:
            self._loop()
        finally:
            if self.manage_gc:
                import gc

                gc.enable()

    def _loop(self) -> None:
        period = self.period
        clock = self.clock
        next_deadline = clock.monotonic()
        last_start: float | None = None
        while not self._stop.is_set():
            start = clock.monotonic()
            try:
                self._tick(start, period if last_start is None else start - last_start)
            except Exception:  # noqa: BLE001 - the loop must survive anything
                log.exception("control tick failed")
                with self._lock:
                    run, self._run = self._run, None
                    self._zero()
                if run is not None:
                    run.end("failed", "internal_error", "the control loop failed (see the service log)")
                    self.cb.ended(run)
            end = clock.monotonic()
            if last_start is not None:
                self.stats.add(start, start - last_start, end - start)
            last_start = start
            if self.manage_gc:
                try:
                    if self._collect(end) == 2:
                        last_start = None  # idle: the next period is not a control period
                except Exception:  # noqa: BLE001 - never lose the loop to the collector
                    log.exception("garbage collection failed")
            next_deadline += period
            if next_deadline <= end:  # missed: skip to the next deadline in the future
                missed = int((end - next_deadline) // period) + 1
                self.stats.missed_deadlines += missed
                next_deadline += missed * period
            self._stop.wait(next_deadline - clock.monotonic())
        with self._lock:
            if self._run is not None:
                self._zero()

    def _watch(self, state: RobotState | None, now: float) -> None:
        """The alarms fed by the odometry: uncommanded motion, another owner of the wheels."""
        alarms = self.alarms
        if alarms is None:
            return
        last = self.last_command
        commanding = (self._run is not None and not self._run.paused and last is not None
                      and (last["vl"] != 0.0 or last["vr"] != 0.0))
        fresh = state is not None and now - state.monotonic <= self.stale_s
        msg = self.motion.update(state if fresh else None, commanding, now)
        if msg is not None:
            alarms.raise_("uncommanded_motion", msg, now)
        ours = self.hal.controller_id if isinstance(self.hal, Arbitrated) else None
        if fresh and ours is not None and state.controller is not None and state.controller != ours:
            alarms.raise_("foreign_command", f"the robot says controller {state.controller!r} drives the wheels "
                          f"(this service is {ours!r})", now)
            if self._foreign_since is None:
                self._foreign_since = now
        elif fresh:
            self._foreign_since = None
        alarms.poll(now)

    def _foreign_owner(self, state: RobotState | None, now: float) -> str | None:
        """During a run: the other controller that has been driving the wheels for more than
        :data:`FOREIGN_OWNER_S` (the robot refuses our commands), else None."""
        if self._foreign_since is None or state is None or now - self._foreign_since <= FOREIGN_OWNER_S:
            return None
        return state.controller

    def _idle(self, now: float) -> None:
        """No mission: hold the wheels at zero now and then (and watch the odometry)."""
        try:
            state = self.hal.read()
        except Exception:  # noqa: BLE001 - a backend closing under us
            state = None
        if self.hold_period_s is not None and now >= self._next_hold:
            self._next_hold = now + self.hold_period_s
            try:
                self.hal.write(WheelCommand(0.0, 0.0))
                self._note_command(0.0, 0.0)
            except HalError:
                pass  # not connected yet: nothing to hold
        self._watch(state, now)

    @staticmethod
    def _usable(state: RobotState) -> bool:
        return all(math.isfinite(v) and abs(v) < 1e12 for v in
                   (state.x, state.y, state.theta, state.v, state.w, state.vl, state.vr, state.monotonic))

    def tick(self, period_s: float | None = None) -> None:
        """One control tick at the clock's time, outside the thread (do not call while the
        thread runs): unit tests drive the loop this way on a :class:`nav.clock.ManualClock`,
        advancing time instead of sleeping."""
        self._tick(self.clock.monotonic(), self.period if period_s is None else period_s)

    def _tick_error(self, what: str, now: float) -> None:
        self.tick_errors += 1
        if now - self._last_tick_error_log >= 5.0:
            self._last_tick_error_log = now
            log.warning("control tick skipped: %s (%d so far)", what, self.tick_errors)

    def _tick(self, now: float, period: float) -> None:
        ended: MissionRun | None = None
        telemetry: dict | None = None
        trace_row = None
        progress_due = False
        with self._lock:
            run = self._run
            if run is None:
                self._idle(now)
                self._publish_perception(None, now)
                return
            state = self.hal.read()
            usable = state is not None and self._usable(state)
            if usable:
                self._last_good = max(self._last_good, state.monotonic)
            if state is None or now - state.monotonic > self.stale_s or (
                    not usable and now - self._last_good > self.stale_s):
                if state is None:
                    age = "no odometry"
                elif not usable:
                    age = "no usable odometry"
                else:
                    age = f"odometry {1e3 * (now - state.monotonic):.0f} ms old"
                run.end("failed", "robot_lost", f"{age} (limit {self.stale_s * 1e3:.0f} ms)", now)
                self._run = None
                self._zero()
                ended = run
            elif not usable:
                self._tick_error("unusable odometry numbers", now)
            elif (other := self._foreign_owner(state, now)) is not None:
                run.end("failed", "command_refused", f"the robot obeys another controller ({other!r}) and refuses "
                        f"this service's commands", now)
                self._run = None
                self._zero()
                ended = run
            elif run.paused:
                self._zero()
            else:
                try:
                    self._feed(run)
                    vl, vr = run.tick(robot_sample(state), now)
                    telemetry = run.telemetry()
                    if not (math.isfinite(vl) and math.isfinite(vr)):
                        raise ArithmeticError(f"non-finite command ({vl!r}, {vr!r})")
                except (ArithmeticError, ValueError) as exc:
                    # this sample cannot be driven on: skip it, the previous command stays
                    self._tick_error(f"{type(exc).__name__}: {exc}", now)
                    telemetry = None
                    if now - self._last_ok_tick > self.stale_s:
                        run.end("failed", "robot_lost", f"no odometry sample could be driven on for "
                                f"{self.stale_s * 1e3:.0f} ms ({type(exc).__name__})", now)
                        self._zero()
                else:
                    self._last_ok_tick = now
                    if run.outcome is not None:
                        vl = vr = 0.0
                    try:
                        self.hal.write(WheelCommand(vl, vr))
                        self._note_command(vl, vr)
                    except HalError as exc:
                        run.end("failed", "robot_lost", f"wheel command failed: {exc}", now)
                        self._zero()
                if run.outcome is not None:
                    self._run = None
                    ended = run
                trace_row = run.trace_due(now)
                progress_due = run.state_due(now)
            self._watch(state, now)
        # outside the lock: cheap hand-overs only
        for doc in run.pop_paths():
            try:
                self.cb.path(doc)
            except Exception:  # noqa: BLE001
                log.debug("path publication failed", exc_info=True)
        self._publish_perception(run, now)
        if telemetry is not None:
            self._seq += 1
            telemetry["seq"] = self._seq
            telemetry["stamp"] = self.clock.time()
            telemetry["period_ms"] = period * 1e3
            telemetry["overrun"] = period > 1.5 * self.period
            self.cb.telemetry(telemetry)
        if trace_row is not None:
            self.cb.trace(run.mission_id, trace_row)
        if progress_due and ended is None:
            self.cb.progress(run, now)
        if ended is not None:
            if trace_row is None:
                self._push_last(ended)
            self.cb.ended(ended)
