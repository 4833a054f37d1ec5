"""The mapping thread of the threaded mode: a daemon worker that runs jobs in order from a bounded queue.

The caller's thread puts jobs (blocking while the queue is full) and waits for the queue to
drain with :meth:`MappingThread.flush`. An exception in a job ends the worker; the next
``put``, ``check`` or ``flush`` in the caller's thread raises it as :class:`MappingThreadError`.
:meth:`MappingThread.stop` ends the worker after the job in hand and drops the queued ones.
"""
from __future__ import annotations

import collections
import threading
import weakref


class MappingThreadError(RuntimeError):
    """The mapping thread stopped on an exception (the original is the ``__cause__``)."""


class MappingThread:
    """Runs ``work(job)`` on a daemon thread for every job put, in order.

    Args:
        work: a bound method, held weakly: once its object is collected the thread ends.
        maxsize: jobs queued at most, the one in hand included; ``put`` blocks beyond that.
    """

    def __init__(self, work, maxsize: int, name: str = "plgslam-mapping"):
        if maxsize < 1:
            raise ValueError(f"maxsize must be >= 1, got {maxsize}")
        self._work = weakref.WeakMethod(work)
        self.maxsize = maxsize
        self._jobs: collections.deque = collections.deque()   # the first one is in hand while busy
        self._cond = threading.Condition()
        self._error: tuple | None = None                      # (job, exception) that ended the thread
        self._stopping = False
        self._thread = threading.Thread(target=self._loop, name=name, daemon=True)
        self._thread.start()

    # ---- caller's side ---------------------------------------------------------------------
    def put(self, job) -> None:
        """Queue ``job``; blocks while ``maxsize`` jobs are queued."""
        with self._cond:
            while len(self._jobs) >= self.maxsize and not self._stopping:
                self._cond.wait()
            self.check()
            if self._stopping:
                raise RuntimeError("the mapping thread was stopped; it takes no more jobs")
            self._jobs.append(job)
            self._cond.notify_all()

    def check(self) -> None:
        """Raise :class:`MappingThreadError` if a job failed."""
        if self._error is not None:
            job, e = self._error
            raise MappingThreadError(f"the mapping thread failed on {job}: {type(e).__name__}: {e}") from e

    def wait_idle(self) -> None:
        """Block until every queued job is done or the thread has ended (never raises the job's error)."""
        with self._cond:
            while self._jobs:
                self._cond.wait()

    def flush(self) -> None:
        """Block until every queued job is done, then :meth:`check`."""
        self.wait_idle()
        self.check()

    def stop(self, wait: bool = True) -> None:
        """End the thread after the job in hand (queued jobs are dropped); ``wait``: join it."""
        with self._cond:
            self._stopping = True
            self._cond.notify_all()
        if wait and threading.current_thread() is not self._thread:
            self._thread.join()

    @property
    def pending(self) -> int:
        """Jobs queued, the one in hand included."""
        with self._cond:
            return len(self._jobs)

    # ---- worker's side ---------------------------------------------------------------------
    def _loop(self) -> None:
        try:
            while self._run_next():
                pass
        finally:
            with self._cond:
                self._stopping = True
                self._jobs.clear()
                self._cond.notify_all()

    def _run_next(self) -> bool:
        """Run the next job; False once the thread should end."""
        with self._cond:
            while not self._jobs and not self._stopping:
                self._cond.wait()
            if self._stopping:
                return False
            job = self._jobs[0]
        work = self._work()
        if work is None:                     # the owner was collected
            return False
        try:
            work(job)
        except BaseException as e:  # noqa: BLE001 - every failure must reach the caller
            with self._cond:
                self._error = (job, e)
            return False
        with self._cond:
            self._jobs.popleft()
            self._cond.notify_all()
        return True
