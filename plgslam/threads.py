"""The threaded mode: the mapping thread, a daemon worker that runs jobs in order from a bounded
queue, and :class:`TrackingView`, what the caller's thread tracks against meanwhile.

The caller's thread puts jobs (blocking while the queue is full) and waits for the queue to
drain with :meth:`MappingThread.flush`. An exception in a job ends the worker; the next
``put``, ``check`` or ``flush`` in the caller's thread raises it as :class:`MappingThreadError`.
:meth:`MappingThread.stop` ends the worker after the job in hand and drops the queued ones.
"""
from __future__ import annotations

import collections
import copy
import threading
import weakref

import numpy as np
import torch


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
        self.thread = threading.Thread(target=self._loop, name=name, daemon=True)
        self.thread.start()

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
        if wait and threading.current_thread() is not self.thread:
            self.thread.join()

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


def frozen_copy(field):
    """A copy of ``field`` (a torch Module) that tracking may read while the mapper trains the
    original: its own tensors, no gradients."""
    params = list(field.parameters())
    grads = [p.grad for p in params]
    try:
        for p in params:                     # keep the gradients out of the copy
            p.grad = None
        with torch.no_grad():
            snap = copy.deepcopy(field)
    finally:
        for p, g in zip(params, grads):
            p.grad = g
    return snap.requires_grad_(False)


class TrackingView:
    """What the caller's thread tracks against in the threaded mode, guarded by :attr:`lock`: a
    frozen copy of the active field, the keyframe poses (K, 4, 4) as last mapped, the poses of the
    two newest mapped frames and the tracked pose of every frame still queued, and the
    :class:`MappingThread` (:attr:`worker`, None while no thread runs)."""

    def __init__(self):
        self.lock = threading.Lock()
        self.field = None
        self.kf_poses: torch.Tensor | None = None
        self.tail: dict[int, torch.Tensor] = {}        #: frame -> T_wc of the two newest mapped frames
        self.pending: dict[int, torch.Tensor] = {}     #: frame -> tracked T_wc, for every queued frame
        self.worker: MappingThread | None = None

    def start(self, owner, work, maxsize: int, field, kf_poses: torch.Tensor, refs) -> None:
        """Snapshot the map, then start the thread running ``work`` (stopped when ``owner`` is collected)."""
        self.refresh(field)
        with self.lock:
            self.publish(kf_poses, refs)
        self.worker = MappingThread(work, maxsize)
        weakref.finalize(owner, self.worker.stop, False)

    def refresh(self, field) -> None:
        snap = frozen_copy(field)
        with self.lock:
            self.field = snap

    def publish(self, kf_poses: torch.Tensor, refs, mapped: int | None = None) -> None:
        """(Holding the lock.) Frame ``mapped`` leaves the queue; the view takes the keyframe poses
        and the poses of the two newest mapped frames (``refs``: per frame (keyframe, T_kf^-1 T))."""
        self.pending.pop(mapped, None)
        self.kf_poses = kf_poses.clone()
        n = len(refs)
        self.tail = {j: self.kf_poses[k] @ rel for j, (k, rel) in enumerate(refs[-2:], start=max(0, n - 2))}

    def snapshot(self, index: int):
        """(field, poses T_wc of frames index-2 and index-1 as known now) for tracking frame ``index``."""
        with self.lock:
            field, known = self.field, {**self.tail, **self.pending}
        return field, [known[j] for j in range(max(0, index - 2), index)]

    def pose(self, index: int, refs, kf_poses: torch.Tensor) -> torch.Tensor:
        """T_wc (4, 4) of frame ``index`` as known now: over its keyframe's pose once mapped (``refs``
        and ``kf_poses`` as in :meth:`trajectory`), as tracked while queued."""
        with self.lock:
            if index in self.pending:
                return self.pending[index]
            k, rel = refs[index]
            return (kf_poses if self.worker is None else self.kf_poses)[k] @ rel

    def queue(self, index: int, frame, T: torch.Tensor) -> None:
        """Hand ``frame`` (tracked pose T) to the mapping thread (blocks while its queue is full)."""
        with self.lock:
            self.pending[index] = T
        self.worker.put(frame)

    def stop(self) -> None:
        """End the thread after the frame in hand; queued frames are dropped."""
        if self.worker is None:
            return
        self.worker.stop()
        self.worker = None
        with self.lock:
            self.pending.clear()

    def wait_idle(self) -> None:
        if self.worker is not None:
            self.worker.wait_idle()

    def flush(self) -> None:
        if self.worker is not None:
            self.worker.flush()

    def trajectory(self, refs, kf_poses: torch.Tensor | None):
        """(N, 4, 4) float64 numpy T_wc of the mapped frames (``refs``: (keyframe, T_kf^-1 T) each,
        over ``kf_poses``, or over the view's keyframe poses while the thread runs), then the
        tracked poses of the queued ones."""
        with self.lock:
            if not refs:
                return np.zeros((0, 4, 4))
            kf = kf_poses if self.worker is None else self.kf_poses
            poses = [kf[k] @ rel for k, rel in refs] + [self.pending[j] for j in sorted(self.pending)]
        return torch.stack(poses).cpu().numpy().astype(np.float64)
