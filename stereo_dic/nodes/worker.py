"""The background thread of a node, for the work that must not block its executor.

A node hands its heavy work (tracking a frame, matching the reference pair, a bundle
adjustment) to its ``Worker`` with ``submit(work, done)``. Live, ``work()`` runs on the worker's
thread while the executor keeps serving subscriptions, timers and services; ``done(result)``
then runs back on the executor's thread, woken by a guard condition, so the node's own state is
only ever touched there. ``work`` may publish (rclpy publishers are thread-safe), which is how
results leave without waiting for the executor.

On the offline bus (``node.bus`` set, see ``stereo_dic.nodes.offline``) ``work`` and ``done``
run at once in the caller's thread: the same code, in a deterministic order. On a parallel
offline bus ``work`` runs on the thread as live, and the bus calls ``settle`` when it waits for
the results (there is no executor to wake).

The thread inherits the scheduling of the thread that starts it (the first ``submit``), unless
``realtime_priority`` says otherwise: 0 the normal scheduler (a tracker node's full field,
whose executor is real-time beside the fast gauges), > 0 real-time at that priority
(``core.tracking.parallel.set_thread_realtime``: the fast gauges' own thread).

Jobs of one ``lane`` replace each other while they wait (latest wins; the replaced job's
``dropped`` callback is told, so the node can count it): a tracker that falls behind tracks the
newest frame, not a queue of stale ones. Jobs without a lane always run, in submission order.

An exception in ``work`` or ``done`` goes to ``node.job_failed(what, exc)``: expected input
errors are counted as rejected, anything else is logged with its traceback; then the job's
``failed(exc)`` callback, if any, runs on the executor's thread (the node gets out of whatever
state waited for the result).
"""
from __future__ import annotations

import threading
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from stereo_dic.core.tracking import parallel


@dataclass
class Job:
    what: str
    work: Callable[[], Any]
    done: Callable[[Any], None] | None = None
    lane: str | None = None
    dropped: Callable[[], None] | None = None
    failed: Callable[[Exception], None] | None = None


class Worker:
    """One background thread per node; inline on the offline bus."""

    def __init__(self, node, *, realtime_priority: int | None = None) -> None:
        self._node = node
        self.realtime_priority = realtime_priority  # applied when the thread starts
        self._jobs: deque[Job] = deque()
        self._finished: deque[tuple[Job, Any]] = deque()
        self._cv = threading.Condition()
        self._thread: threading.Thread | None = None
        self._running: Job | None = None
        self._stop = False
        # made with the first job: a node without jobs (the recorder) can then spin on an
        # executor that has no guard conditions (rclpy's EventsExecutor, nodes/main.py)
        self._guard = None

    @property
    def inline(self) -> bool:
        bus = self._node.bus
        return bus is not None and not bus.parallel

    def submit(self, what: str, work: Callable[[], Any], done: Callable[[Any], None] | None = None,
               *, lane: str | None = None, dropped: Callable[[], None] | None = None,
               failed: Callable[[Exception], None] | None = None) -> None:
        job = Job(what, work, done, lane, dropped, failed)
        if self.inline:
            self._execute(job)
            return
        replaced = []
        with self._cv:
            if lane is not None:
                replaced = [j for j in self._jobs if j.lane == lane]
                for j in replaced:
                    self._jobs.remove(j)
            self._jobs.append(job)
            if self._guard is None:
                self._guard = self._node.create_guard_condition(self._run_done)
            self._start()
            self._cv.notify_all()
        for j in replaced:
            if j.dropped is not None:
                j.dropped()

    def busy(self, what: str | None = None) -> int:
        """Jobs waiting or running (named ``what``, or all)."""
        with self._cv:
            jobs = [*self._jobs, *([self._running] if self._running else [])]
        return sum(1 for j in jobs if what is None or j.what == what)

    def settle(self) -> bool:
        """Wait until no job waits or runs, then run the finished jobs' ``done`` here; True
        when there was any (a parallel offline bus calls it in its own thread)."""
        with self._cv:
            while self._jobs or self._running is not None:
                self._cv.wait()
            finished = bool(self._finished)
        self._run_done()
        return finished

    def close(self, timeout: float = 1.0) -> None:
        with self._cv:
            self._stop = True
            self._jobs.clear()
            self._cv.notify()
        if self._thread is not None and self._thread is not threading.current_thread():
            self._thread.join(timeout)

    # ------------------------------------------------------------------ internals
    def _start(self) -> None:
        if self._thread is None:
            name = f"{self._node.get_name()}_worker"
            self._thread = threading.Thread(target=self._loop, name=name, daemon=True)
            self._thread.start()

    def _loop(self) -> None:
        if self.realtime_priority == 0:
            parallel.leave_realtime()
        elif self.realtime_priority is not None:
            parallel.set_thread_realtime(self.realtime_priority)
        while True:
            with self._cv:
                while not self._jobs and not self._stop:
                    self._cv.wait()
                if self._stop:
                    return
                job = self._running = self._jobs.popleft()
            try:
                result = job.work()
            except Exception as exc:  # noqa: BLE001 - handed to the node, which decides
                result = _Failure(exc)
            with self._cv:
                self._running = None
                self._finished.append((job, result))
                self._cv.notify_all()
            self._guard.trigger()

    def _run_done(self) -> None:
        """Executor thread: the ``done`` callbacks of finished jobs, in order."""
        while True:
            with self._cv:
                if not self._finished:
                    return
                job, result = self._finished.popleft()
            self._finish(job, result)

    def _execute(self, job: Job) -> None:
        try:
            result = job.work()
        except Exception as exc:  # noqa: BLE001 - handed to the node, which decides
            result = _Failure(exc)
        self._finish(job, result)

    def _finish(self, job: Job, result: Any) -> None:
        """The job's outcome, on the executor's thread (or inline)."""
        if isinstance(result, _Failure):
            self._fail(job, result.exc)
            return
        if job.done is not None:
            try:
                job.done(result)
            except Exception as exc:  # noqa: BLE001 - handed to the node, which decides
                self._fail(job, exc)

    def _fail(self, job: Job, exc: Exception) -> None:
        from stereo_dic.errors import StereoDicError
        if job.failed is None or not isinstance(exc, StereoDicError):
            self._node.job_failed(job.what, exc)  # an expected error the recovery reports
        if job.failed is not None:
            try:
                job.failed(exc)
            except Exception as again:  # noqa: BLE001 - reported, never raised into rclpy
                self._node.job_failed(f"{job.what} (recovery)", again)


@dataclass
class _Failure:
    exc: Exception
