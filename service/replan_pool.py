"""Where the service's replannings run: :class:`ReplanPool`, one worker *process*.

A replanning around tens of sensed circles takes 5-30 ms of pure Python, more than a 50 Hz
control period, so the control tick does not wait for it (:class:`nav.mission.MissionRun` with a
``replan_executor``). In a thread of the service it would still hold the GIL the control thread
needs: measured, a busy Python thread beside the control thread delays its wake-ups by up to
10-40 ms (p99 ~9 ms) on the 2-core machine, whatever the threads' scheduling. In a process of its
own it shares nothing with the control thread but the CPU (where the control thread's SCHED_FIFO
priority wins). The job (:func:`nav.mission.run.replan_job`) gets a pickled copy of the mission's
replanner, the sensed obstacles and the start; the result (the new reference, its Path document,
the conflict check's sampling) comes back pickled (~0.5 ms each way, in the pool's own threads).

The service starts the process with its control loop (spawned, never forked from the
multi-threaded service) and warms it up (imports, a first planning): its start takes a core for
about a second, which during a mission would cost ticks. Until it is warm (or when :meth:`start`
was not called: it then starts at the first replanning) the jobs run in a thread, so a
replanning never waits for it. If it dies, the next submission starts a new one; a job submitted in between fails (the
run then waits and tries again, as after a planning with no path). ``mode="thread"`` runs every
job in the thread (``--replan-in thread``; ``tick`` leaves replanning in the tick, the offline
behaviour).
"""

from __future__ import annotations

import contextlib
import logging
import multiprocessing
import os
import threading
from concurrent.futures import Future, ProcessPoolExecutor, ThreadPoolExecutor
from concurrent.futures.process import BrokenProcessPool

log = logging.getLogger(__name__)

__all__ = ["ReplanPool", "ordinary_scheduling", "warm_up"]


def ordinary_scheduling() -> None:
    """In a replanning thread or worker process (the pools' initializer): ordinary time-sharing
    scheduling (SCHED_OTHER, nice 0 or above). A thread or a process inherits the scheduling of
    the thread that creates it, and the pools create theirs lazily, at a submission, which comes
    from the control thread: SCHED_FIFO (or nice -10) there. A planning of 5-30 ms of CPU (a
    back-to-back series after a discarded path; the worker's warm-up after a restart: about a
    second) at real-time priority preempts everything else on its core but other real-time
    threads: the simulator, the Zenoh threads that deliver the odometry (measured: a replanning
    thread created by a SCHED_FIFO thread runs SCHED_FIFO)."""
    try:
        if os.sched_getscheduler(0) != os.SCHED_OTHER:
            os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
    except (AttributeError, OSError):
        pass
    try:
        tid = threading.get_native_id()
        if os.getpriority(os.PRIO_PROCESS, tid) < 0:
            os.setpriority(os.PRIO_PROCESS, tid, 0)
    except (AttributeError, OSError):
        pass


@contextlib.contextmanager
def _ordinary_while():
    """The calling thread at ordinary scheduling for the block, restored after: what the pools
    create meanwhile (the worker process, whose interpreter start and imports run before any
    initializer; the executor's manager thread; the fallback thread) starts ordinary. A no-op in
    a thread that is ordinary already (the service's main thread at :meth:`ReplanPool.start`)."""
    saved = None
    try:
        tid = threading.get_native_id()
        pol, prio = os.sched_getscheduler(0), os.sched_getparam(0).sched_priority
        nice = os.getpriority(os.PRIO_PROCESS, tid)
        if pol != os.SCHED_OTHER or nice < 0:
            saved = (pol, prio, nice)
            ordinary_scheduling()
    except (AttributeError, OSError):
        saved = None
    try:
        yield
    finally:
        if saved is not None:
            pol, prio, nice = saved
            try:
                if nice < 0:
                    os.setpriority(os.PRIO_PROCESS, threading.get_native_id(), nice)
                if pol != os.SCHED_OTHER:
                    os.sched_setscheduler(0, pol, os.sched_param(prio))
            except OSError:
                log.warning("could not restore the control thread's scheduling after a replanning submission")


def _watch_parent(parent_pid: int) -> None:
    """In the worker (the pool's initializer): ordinary scheduling (:func:`ordinary_scheduling`),
    and exit as soon as the service that spawned it is gone (a service killed outright does not
    shut its pool down: the worker would be left behind)."""
    import os
    import time

    ordinary_scheduling()

    def watch() -> None:
        while os.getppid() == parent_pid:
            time.sleep(0.5)
        os._exit(0)

    threading.Thread(target=watch, name="parent-watch", daemon=True).start()


def warm_up() -> bool:
    """In the worker: import the planners and plan once (the first planning in a process pays
    one-off costs of tens of milliseconds)."""
    from nav.mission.replan import _warm_up
    from nav.robot import KHEPERA_IV

    for planner in ("auto", "turning_point", "free_segments", "optimal"):
        _warm_up(planner, KHEPERA_IV)
    return True


class ReplanPool:
    """An executor (``submit(fn, *args) -> Future``) for the replannings; see the module docstring."""

    def __init__(self, mode: str = "process") -> None:
        if mode not in ("process", "thread"):
            raise ValueError(f"ReplanPool: mode must be 'process' or 'thread', got {mode!r}")
        self.mode = mode
        self._lock = threading.Lock()
        self._pool: ProcessPoolExecutor | None = None
        self._warm: Future | None = None
        self._thread: ThreadPoolExecutor | None = None
        self.restarts = 0
        self.in_thread = 0  # jobs run in the thread (thread mode, or the process not warm yet)
        self.in_process = 0
        self.closed = False

    def _start_locked(self) -> None:
        if self.mode == "process" and self._pool is None:
            self._pool = ProcessPoolExecutor(1, mp_context=multiprocessing.get_context("spawn"),
                                             initializer=_watch_parent, initargs=(os.getpid(),))
            self._warm = self._pool.submit(warm_up)

    def start(self) -> None:
        """Start (and warm up) the worker process now rather than at the first replanning."""
        with self._lock:
            if not self.closed:
                self._start_locked()

    @property
    def warm(self) -> bool:
        w = self._warm
        return w is not None and w.done() and not w.cancelled() and w.exception() is None

    def submit(self, fn, *args) -> Future:
        # called from the control thread (SCHED_FIFO when it may be): what is created here inherits
        # the creating thread's scheduling
        with self._lock, _ordinary_while():
            if self.closed:
                raise RuntimeError("the replanning pool is shut down")
            self._start_locked()
            if self.mode == "process" and self.warm:
                try:
                    fut = self._pool.submit(fn, *args)  # type: ignore[union-attr]
                    self.in_process += 1
                    return fut
                except (BrokenProcessPool, RuntimeError) as exc:
                    log.warning("replanning worker lost (%s): starting a new one", exc)
                    self.restarts += 1
                    self._pool.shutdown(wait=False, cancel_futures=True)  # type: ignore[union-attr]
                    self._pool = None
                    self._start_locked()
            elif self.mode == "process" and self._warm is not None and self._warm.done():
                # the warm-up failed (the worker died starting): try a new one
                self.restarts += 1
                self._pool.shutdown(wait=False, cancel_futures=True)  # type: ignore[union-attr]
                self._pool = None
                self._start_locked()
            if self._thread is None:
                self._thread = ThreadPoolExecutor(1, thread_name_prefix="replan", initializer=ordinary_scheduling)
            self.in_thread += 1
            return self._thread.submit(fn, *args)

    def shutdown(self, wait: bool = False) -> None:
        with self._lock:
            self.closed = True
            pool, self._pool = self._pool, None
            thread, self._thread = self._thread, None
        for p in (pool, thread):
            if p is not None:
                p.shutdown(wait=wait, cancel_futures=True)
