"""Replanning off the control tick (issue 12, "everything runs inside the fixed-rate loop's
budget"): a :class:`nav.mission.MissionRun` given a ``replan_executor`` (the service's replanning
thread) submits the planning and keeps ticking on the current reference; the first tick after the
planning ended switches to the new path, entered where the robot has got to meanwhile, and counts
the latency from the triggering sensor sample to that tick. Without an executor (the offline
runs) it plans in the tick, as before. ManualClock; the executor is a gate the test opens."""

from __future__ import annotations

from concurrent.futures import Future, ThreadPoolExecutor

from nav.clock import ManualClock
from nav.mission import GoalChecker, MissionRun, Replanner, RobotSample, mission_controller
from nav.perception import Perception
from nav.segments import Line
from nav.tracking.reference import Reference
from nav.world import Bounds, Map

KNOWN = Map.build([], Bounds(-1000, -1500, 4000, 1500))
GOAL = (3000.0, 0.0)


class Gate:
    """An executor whose jobs run when the test says so (``release``)."""

    def __init__(self) -> None:
        self.jobs: list = []

    def submit(self, fn, *args) -> Future:
        f: Future = Future()
        self.jobs.append((lambda: fn(*args), f))
        return f

    def release(self) -> None:
        for fn, f in self.jobs:
            try:
                f.set_result(fn())
            except Exception as exc:  # noqa: BLE001
                f.set_exception(exc)
        self.jobs.clear()


def _run(executor=None):
    clock = ManualClock()
    ref = Reference([Line((0.0, 0.0), (3000.0, 0.0))], cruise_speed_mm_s=200.0, start_point=(0.0, 0.0), heading=0.0)
    per = Perception(KNOWN, static_timeout_s=100.0)
    # a generous planning budget: under load the 12 ms default can run out (then: no path, waiting)
    rp = Replanner(KNOWN, GOAL, margin_mm=20.0, budget_s=2.0)
    run = MissionRun("m", ref, mission_controller("smc", 200.0), GOAL, goal_checker=GoalChecker(), world=KNOWN,
                     clock=clock, perception=per, replanner=rp, replan_executor=executor)
    return run, clock


def _drive(run, clock, ticks, seen_at=None):
    """Ticks with the robot exactly on the reference; an ultrasonic return from a box 1 m ahead on
    the path at ``seen_at`` (s). Returns the commands."""
    out = []
    for _ in range(ticks):
        now = clock.monotonic()
        st = run.last.refstate or run.reference.sample(0.0)
        if seen_at is not None and abs(now - seen_at) < 1e-9:
            run.feed_ultrasonic(now, [None, None, 1000.0 - 70.4 - st.x, None, None])
        out.append(run.tick(RobotSample((st.x, st.y, st.theta), (st.v, st.w), now), now))
        clock.advance(0.02)
    return out


def test_in_the_tick_without_an_executor():
    run, clock = _run()
    _drive(run, clock, 30)
    _drive(run, clock, 1, seen_at=clock.monotonic())
    assert run.replans == 1 and len(run.new_paths) == 1
    # the latency counts the planning itself (the command on the new path left after it)
    assert run.replan_latencies_ms[0] > 0.0


def test_off_the_tick_the_old_reference_goes_on_then_the_new_one_is_taken():
    gate = Gate()
    run, clock = _run(gate)
    _drive(run, clock, 30)
    old = run.reference
    trigger = clock.monotonic()
    cmds = _drive(run, clock, 1, seen_at=trigger)
    assert len(gate.jobs) == 1 and run.replans == 0  # submitted, not waited for
    assert min(cmds[0]) > 50.0  # the robot drives on meanwhile (the box is 1 m away)
    cmds = _drive(run, clock, 4)  # the planning takes 4 ticks: no second one is started
    assert len(gate.jobs) == 1 and run.reference is old and min(min(c) for c in cmds) > 50.0
    gate.release()
    taken = clock.monotonic()
    x_before = run.last.pose[0]
    _drive(run, clock, 1)
    assert run.replans == 1 and run.reference is not old and len(run.new_paths) == 1
    assert run.new_paths[0]["source"] == "replan"
    # the latency: the triggering sample to the first command on the new path, this tick (the
    # run's clock from the sample to the tick, plus the compute of this tick up to the command)
    extra = run.replan_latency_ms()["max"] - (taken - trigger) * 1e3
    assert 0.0 <= extra < 500.0, extra
    # the new reference starts where the robot was at the submission; it is entered 5 ticks in,
    # where the robot has got to (no step back of the reference, no jump of the command)
    ref_x = run.last.ref[0]
    assert abs(ref_x - x_before) < 10.0, (ref_x, x_before)
    # and the conflict check's sampling of the new path was made in the planning's thread
    assert run.replanner._poly_ref is run.reference  # noqa: SLF001


def test_a_planning_that_raises_off_the_tick_makes_the_robot_wait():
    gate = Gate()
    run, clock = _run(gate)
    _drive(run, clock, 30)
    _drive(run, clock, 1, seen_at=clock.monotonic())

    def boom(*a, **kw):
        raise RuntimeError("planner exploded")

    run.replanner.replan = boom
    gate.release()
    cmds = _drive(run, clock, 2)
    assert run.waiting and run.replans == 0
    assert "planner exploded" in run._block_reason  # noqa: SLF001
    assert cmds[-1] == (0.0, 0.0)


def test_a_thread_pool_works_as_the_executor():
    with ThreadPoolExecutor(1) as pool:
        run, clock = _run(pool)
        _drive(run, clock, 30)
        _drive(run, clock, 1, seen_at=clock.monotonic())
        for _ in range(200):
            if run.replans:
                break
            _drive(run, clock, 1)
            import time

            time.sleep(0.005)
        assert run.replans == 1


def test_the_service_pool_plans_in_a_worker_process_the_same_path_as_in_the_tick():
    from service.replan_pool import ReplanPool

    sync, clock = _run()
    _drive(sync, clock, 30)
    _drive(sync, clock, 1, seen_at=clock.monotonic())
    assert sync.replans == 1
    pool = ReplanPool("process")
    try:
        pool.start()
        import time

        deadline = time.monotonic() + 60.0
        while not pool.warm and time.monotonic() < deadline:
            time.sleep(0.05)
        assert pool.warm
        run, clock = _run(pool)
        _drive(run, clock, 30)
        _drive(run, clock, 1, seen_at=clock.monotonic())
        deadline = time.monotonic() + 20.0
        while not run.replans and time.monotonic() < deadline:
            time.sleep(0.01)
            _drive(run, clock, 1)
        assert run.replans == 1 and pool.in_process == 1 and pool.in_thread == 0
        # the same planning (a copy of the replanner in the worker): the same new path, up to what
        # the planner's wall-clock budget let it refine
        a, b = run.new_paths[0]["polyline"], sync.new_paths[0]["polyline"]
        assert a[0] == b[0] and a[-1] == b[-1]
        assert abs(run.reference.length_mm - sync.reference.length_mm) < 0.02 * sync.reference.length_mm
        assert run.replanner._poly_ref is run.reference  # noqa: SLF001 - the sampling came back too
        assert len(run.replanner._poly) > 10  # noqa: SLF001
    finally:
        pool.shutdown()


def test_until_the_worker_process_is_warm_the_jobs_run_in_a_thread():
    from service.replan_pool import ReplanPool

    pool = ReplanPool("process")
    try:
        run, clock = _run(pool)
        _drive(run, clock, 30)
        _drive(run, clock, 1, seen_at=clock.monotonic())
        assert pool.in_thread == 1 and pool.in_process == 0  # the process was only just spawned
        import time

        deadline = time.monotonic() + 20.0
        while not run.replans and time.monotonic() < deadline:
            time.sleep(0.005)
            _drive(run, clock, 1)
        assert run.replans == 1
    finally:
        pool.shutdown()


def test_a_path_planned_off_the_tick_that_the_robot_has_left_is_planned_again():
    gate = Gate()
    run, clock = _run(gate)
    _drive(run, clock, 30)
    trigger = clock.monotonic()
    _drive(run, clock, 1, seen_at=trigger)
    assert len(gate.jobs) == 1
    gate.release()
    # meanwhile the robot is 60 mm away from where the new path starts (it drove on elsewhere)
    now = clock.monotonic()
    st = run.last.refstate
    run.tick(RobotSample((st.x + 40.0, st.y + 60.0, st.theta), (st.v, st.w), now), now)
    assert run.replans == 0 and run.replans_discarded == 1
    assert len(gate.jobs) == 1  # planned again from the robot's pose at once
    gate.release()
    clock.advance(0.02)
    now = clock.monotonic()
    run.tick(RobotSample((st.x + 40.0, st.y + 60.0, st.theta), (st.v, st.w), now), now)
    assert run.replans == 1
    # the latency still counts from the first triggering sample (plus this tick's compute)
    extra = run.replan_latency_ms()["max"] - (now - trigger) * 1e3
    assert 0.0 <= extra < 500.0, extra


def test_the_worker_process_goes_when_the_service_is_killed_outright():
    import os
    import signal
    import subprocess
    import sys
    import time

    from tests.support.procs import ROOT

    code = ("from service.replan_pool import ReplanPool; import os, time; p = ReplanPool(); p.start(); "
            "print(p._pool.submit(os.getpid).result(), flush=True); time.sleep(60)")
    proc = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True, cwd=str(ROOT))
    try:
        worker = int(proc.stdout.readline())
        os.kill(proc.pid, signal.SIGKILL)  # no shutdown of its pool
        proc.wait(10)
        deadline = time.monotonic() + 10.0
        gone = False
        while not gone and time.monotonic() < deadline:
            try:
                os.kill(worker, 0)
                time.sleep(0.1)
            except ProcessLookupError:
                gone = True
        if not gone:
            os.kill(worker, signal.SIGKILL)
        assert gone, f"the replanning worker {worker} outlived its service"
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()


def _fifo_allowed() -> bool:
    import os

    try:
        pol = os.sched_getscheduler(0)
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(1))
        os.sched_setscheduler(0, pol, os.sched_param(0))
        return True
    except (AttributeError, OSError):
        return False


def _in_a_fifo_thread(body, timeout_s: float) -> dict:
    """Run ``body(out)`` in a thread at SCHED_FIFO priority 10 (as the service's control thread) and
    return what it put in ``out``. Skips where SCHED_FIFO is not permitted (no CAP_SYS_NICE)."""
    import os
    import threading

    import pytest

    if not _fifo_allowed():
        pytest.skip("SCHED_FIFO not permitted here (needs CAP_SYS_NICE)")
    out: dict = {}

    def control_thread():
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(10))
        body(out)

    t = threading.Thread(target=control_thread)
    t.start()
    t.join(timeout_s)
    return out


def test_a_replanning_never_inherits_the_control_threads_real_time_priority():
    """The control thread runs SCHED_FIFO when it may (service/control.py); the pools' thread and
    worker process are created lazily, at a submission from it, and would inherit it: a planning at
    real-time priority starves the simulator and the threads that deliver the odometry."""
    import os
    import time

    from service.replan_pool import ReplanPool

    def body(out):
        pool = ReplanPool("thread")
        try:
            out["thread"] = pool.submit(os.sched_getscheduler, 0).result(10)
        finally:
            pool.shutdown()
        pool = ReplanPool("process")  # not started: the process is spawned from this thread
        try:
            out["before_warm"] = pool.submit(os.sched_getscheduler, 0).result(10)  # in the thread
            deadline = time.monotonic() + 60.0
            while not pool.warm and time.monotonic() < deadline:
                time.sleep(0.05)
            out["process"] = pool.submit(os.sched_getscheduler, 0).result(30) if pool.warm else None
        finally:
            pool.shutdown()

    out = _in_a_fifo_thread(body, 120)
    assert out == {"thread": os.SCHED_OTHER, "before_warm": os.SCHED_OTHER, "process": os.SCHED_OTHER}, out


def test_a_submission_from_a_real_time_thread_leaves_its_scheduling_as_it_was():
    import os

    from service.replan_pool import ReplanPool

    def body(out):
        pool = ReplanPool("thread")
        try:
            out["job"] = pool.submit(os.sched_getscheduler, 0).result(10)
        finally:
            pool.shutdown()
        out["after"] = (os.sched_getscheduler(0), os.sched_getparam(0).sched_priority)

    out = _in_a_fifo_thread(body, 60)
    assert out == {"job": os.SCHED_OTHER, "after": (os.SCHED_FIFO, 10)}, out


def test_a_path_planned_off_the_tick_is_entered_near_its_start_not_where_it_passes_by_later():
    """A replanning from a robot held close to something starts with a back-out move; the path
    after it may pass by the start again. The robot has crept 3 mm on meanwhile: the entry point is
    on the back-out (what the robot can have driven of the new path since the submission), not the
    later pass 1 mm from it (the back-out skipped: the reference drove it on toward the obstacle)."""
    from nav.mission.replan import Replan

    gate = Gate()
    run, clock = _run(gate)
    _drive(run, clock, 5)
    pieces = [Line((0.0, 0.0), (-150.0, 0.0)), Line((-150.0, 0.0), (-150.0, 100.0)),
              Line((-150.0, 100.0), (150.0, -100.0)), Line((150.0, -100.0), (3000.0, 0.0))]
    ref = Reference(pieces, cruise_speed_mm_s=200.0, start_point=(0.0, 0.0), heading=0.0)
    now = clock.monotonic()
    run._apply_replan(Replan(True, ref, {"source": "replan"}, 1.0, ()), now, (3.0, -1.0, 0.0), now - 0.1, (),  # noqa: SLF001
                      (), 0.1)
    assert run.reference is ref
    assert run._ref_t < 0.5, run._ref_t  # noqa: SLF001 - on the back-out, not 250+ mm along
