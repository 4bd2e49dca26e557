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

The process is started on first use (spawned, never forked from the multi-threaded service) and
warmed up (imports, a first planning) before any mission's replanning. If it dies, the next
submission starts a new one; a job submitted in between fails (the run then waits and tries
again, as after a planning with no path). ``mode="thread"`` runs the jobs in one thread instead
(``--replan-in thread``; ``tick`` leaves replanning in the tick, the offline behaviour).
"""

from __future__ import annotations

import logging
import multiprocessing
import threading
from concurrent.futures import Executor, Future, ProcessPoolExecutor, ThreadPoolExecutor
from concurrent.futures.process import BrokenProcessPool

log = logging.getLogger(__name__)

__all__ = ["ReplanPool", "warm_up"]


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
        self._pool: Executor | None = None
        self.restarts = 0
        self.closed = False

    def _make(self) -> Executor:
        if self.mode == "thread":
            return ThreadPoolExecutor(1, thread_name_prefix="replan")
        pool = ProcessPoolExecutor(1, mp_context=multiprocessing.get_context("spawn"))
        pool.submit(warm_up)
        return pool

    def start(self) -> None:
        """Start the worker now (a mission is starting: its first replanning must not wait)."""
        with self._lock:
            if self._pool is None and not self.closed:
                self._pool = self._make()

    def submit(self, fn, *args) -> Future:
        with self._lock:
            if self.closed:
                raise RuntimeError("the replanning pool is shut down")
            if self._pool is None:
                self._pool = self._make()
            try:
                return self._pool.submit(fn, *args)
            except (BrokenProcessPool, RuntimeError) as exc:
                log.warning("replanning worker lost (%s): starting a new one", exc)
                self.restarts += 1
                self._pool.shutdown(wait=False, cancel_futures=True)
                self._pool = self._make()
                return self._pool.submit(fn, *args)

    def shutdown(self, wait: bool = False) -> None:
        with self._lock:
            self.closed = True
            pool, self._pool = self._pool, None
        if pool is not None:
            pool.shutdown(wait=wait, cancel_futures=True)
