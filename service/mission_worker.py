"""The mission worker: one thread that plans a queued mission from the robot's pose, starts its
run in the control loop, and finishes ended runs (their result); plus the planning budgets and
cancel events shared with ``POST /plan``.

The planning of a mission is stopped by its cancel event (cancel, preemption, emergency stop)
and by the service's shutdown (:attr:`MissionWorker.closing_event`), each within milliseconds:
the planners check their :class:`nav.planners.base.Budget` as they go.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor

from nav.mission import (GoalChecker, MissionRun, ProgressChecker, RunConfig, dynamic_parts, mission_controller,
                         mission_reference,
                         mission_result)
from nav.planners.base import Budget
from nav.robot import KHEPERA_IV
from nav.tracking.reference import plan_backing_out
from service.errors import DomainError
from service.mission_records import MissionRecord, MissionRecords
from service.mission_result import num, path_summary, result_doc
from service.mission_state import TERMINAL_STATES, MissionState
from service.settings import Settings

__all__ = ["MissionWorker"]

log = logging.getLogger(__name__)

_S = MissionState



def replan_budget_s(budget_ms: float | None, off_tick: bool) -> float:
    """One replanning's time budget (s): ``budget_ms`` when set, else 40 ms off the control tick
    (a worker process or thread: the tick goes on with the current path meanwhile) and 12 ms in
    the tick (it must fit in a 20 ms period with the rest of the tick)."""
    if budget_ms is not None:
        return float(budget_ms) / 1e3
    return 0.040 if off_tick else 0.012

class MissionWorker:
    """Plans, starts and finishes missions in one background thread."""

    def __init__(self, settings: Settings, records: MissionRecords, loop, read_state: Callable,
                 fresh_state: Callable, robot=KHEPERA_IV) -> None:
        self.settings = settings
        self.records = records
        self.loop = loop
        #: the HAL's newest state or None (no check)
        self.read_state = read_state
        #: the robot's fresh state, or :class:`service.errors.RobotOffline`
        self.fresh_state = fresh_state
        self.robot = robot
        self.closing = False
        #: set at shutdown: every planning under way (missions, POST /plan) stops at once
        self.closing_event = threading.Event()
        #: mission id -> its planning's cancel event (while queued or planning)
        self.cancels: dict[str, threading.Event] = {}
        #: POST /plan requests planning at once (each bounded by the budget): bounds the memory
        self.plan_slots = threading.BoundedSemaphore(2)
        self._pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="mission-worker")

    def budget(self, cancel: threading.Event | None = None) -> Budget:
        """The time / memory budget of one planning (settings ``plan_timeout_s``,
        ``plan_memory_mb``), stopped by ``cancel`` and by the service's shutdown."""
        s = self.settings
        events = (self.closing_event,) if cancel is None else (cancel, self.closing_event)
        return Budget(deadline_s=s.plan_timeout_s, memory_mb=s.plan_memory_mb, cancel=events)

    # -- planning and starting -----------------------------------------------------------------
    def submit(self, mid: str, goal: tuple[float, float], goal_theta: float | None,
               block_timeout_s: float = 30.0) -> None:
        """Plan and start mission ``mid`` (queued; its cancel event registered with
        :meth:`new_cancel`) in the worker thread."""
        self._pool.submit(self._plan_and_start, mid, goal, goal_theta, block_timeout_s)

    def new_cancel(self, mid: str) -> None:
        """Register the cancel event of a new mission's planning (lock held)."""
        self.cancels[mid] = threading.Event()

    def cancel_planning(self, mid: str) -> None:
        """Stop a mission's planning at its next check (milliseconds)."""
        ev = self.cancels.get(mid)
        if ev is not None:
            ev.set()

    def _fail(self, mid: str, code: str, message: str) -> None:
        recs = self.records
        with recs.lock:
            rec = recs.live.get(mid)
            if rec is not None and rec.state in (_S.QUEUED, _S.PLANNING):
                recs.fail_locked(rec, code, message)

    def _plan_and_start(self, mid: str, goal: tuple[float, float], goal_theta: float | None,
                        block_timeout_s: float = 30.0) -> None:
        try:
            self._plan_and_start_inner(mid, goal, goal_theta, block_timeout_s)
        except Exception as exc:  # noqa: BLE001 - a mission must never hang in planning
            log.exception("mission %s: planning failed", mid)
            self._fail(mid, "planning_error", f"planning failed: {type(exc).__name__}: {exc}")
        finally:
            with self.records.lock:
                self.cancels.pop(mid, None)

    def _plan_and_start_inner(self, mid: str, goal: tuple[float, float], goal_theta: float | None,
                              block_timeout_s: float = 30.0) -> None:
        s, recs = self.settings, self.records
        with recs.lock:
            rec = recs.live.get(mid)
            if rec is None or rec.state != _S.QUEUED:
                return
            if self.closing:
                recs.fail_locked(rec, "interrupted", "the service shut down before the mission started")
                return
            rec.state = _S.PLANNING
            recs.commit_locked(rec)
            world = recs.worlds[mid]
            planner, margin, speed = rec.planner, rec.margin_mm, rec.speed_mm_s
            controller_name, tolerance = rec.controller, rec.tolerance_mm
            cancel = self.cancels.get(mid) or threading.Event()
        try:
            state = self.fresh_state()
        except DomainError as exc:
            self._fail(mid, "robot_lost", exc.message)
            return
        start = (state.x, state.y)
        # a start within the margin of an obstacle or a bound (touching it): a short straight
        # move out first, then the path planned from its end (docs/reliability.md, "Contact")
        move, res, path_doc = plan_backing_out(world, start, goal, planner, self.robot, margin,
                                               budget=self.budget(cancel))
        if res.reason == "canceled":
            return  # canceled or shutting down: the mission's document is already final
        reference = None
        if res.ok:
            reference = mission_reference(res.segments, (state.x, state.y, state.theta), speed, s.accel_mm_s2,
                                          tolerance, self.robot, back_out=move)
        with recs.lock:
            rec = recs.live.get(mid)
            if rec is None or rec.state != _S.PLANNING:
                return
            rec.start = {"x": state.x, "y": state.y, "theta": state.theta}
            rec.path_doc = path_doc
            rec.path = path_summary(path_doc, reference, speed)
            recs.writer.path(mid, path_doc)
            if reference is None:
                why = f"({res.status}: {res.reason})"
                if res.reason == "too_complex":
                    why = (f"(no_path: too_complex: the map needs more than the planning limits of "
                           f"{s.plan_timeout_s:g} s / {s.plan_memory_mb:g} MiB)")
                recs.fail_locked(rec, "no_path", f"the planner found no collision-free path {why}")
                return
            if self.closing:
                recs.fail_locked(rec, "interrupted", "the service shut down before the mission started")
                return
            parts = dynamic_parts(world, goal, planner, self.robot, margin, speed, s.accel_mm_s2, tolerance)
            if parts.replanner is not None:
                parts.replanner.budget_s = replan_budget_s(s.replan_budget_ms, self.loop.replan_executor is not None)
            run = MissionRun(
                mid, reference, mission_controller(controller_name, speed, self.robot, s.normalise_gains),
                goal, goal_theta,
                goal_checker=GoalChecker(tolerance_mm=tolerance),
                progress_checker=ProgressChecker(diverge_mm=s.diverge_mm, goal_timeout_s=s.goal_timeout_s),
                config=RunConfig(trace_period_s=1.0 / s.trace_hz, state_period_s=1.0 / s.state_hz,
                                 predict=s.latency_compensation),
                robot=self.robot, world=world, clock=self.loop.clock, back_out=move,
                # dynamic worlds: perception, replanning, the safety monitor, waiting / blocked
                block_timeout_s=block_timeout_s, replan_executor=self.loop.replan_executor,
                **parts.kwargs(),
            )
            rec.state = _S.RUNNING
            rec.started_at = time.time()
            rec.progress = {**rec.progress, "distance_remaining_mm": num(reference.length_mm, 1),
                            "path_length_mm": num(reference.length_mm, 1)}
            recs.bus.path(path_doc)
            self.loop.start_run(run)
            recs.commit_locked(rec)

    # -- finishing -----------------------------------------------------------------------------
    def finish_later(self, run: MissionRun, rec: MissionRecord) -> None:
        """Finish an ended run in the worker thread (here if the worker is shut down)."""
        try:
            self._pool.submit(self.finish, run, rec)
        except RuntimeError:  # the worker is shut down: finish here
            self.finish(run, rec)

    def finish(self, run: MissionRun | None, rec: MissionRecord) -> dict:
        """Compute the result of an ended run and store the final document."""
        recs = self.records
        if run is None:
            with recs.lock:
                return rec.doc()
        state = self.read_state()
        res = mission_result(run, (state.x, state.y, state.theta) if state is not None else None)
        outcome = res.outcome
        result = result_doc(res)
        progress = run.progress(outcome.mono)
        with recs.lock:
            if rec.state in TERMINAL_STATES:
                return rec.doc()
            rec.state = MissionState(outcome.state)
            rec.ended_at = outcome.wall
            rec.error = {"code": outcome.code, "message": outcome.message} if outcome.code else None
            rec.result = result
            rec.progress = progress
            if recs.active == rec.id:
                recs.active = None
            return recs.commit_locked(rec)

    def shutdown(self) -> None:
        """Stop every planning now; drain the thread."""
        self.closing = True
        self.closing_event.set()

    def drain(self) -> None:
        self._pool.shutdown(wait=True, cancel_futures=False)
