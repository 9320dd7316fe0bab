"""Forked processes and this one reading a cycle's images, each image claimed by one of them.

A pool's queue hands its workers images ahead of time (a process pool keeps up to two waiting per
worker, which no one else may take), so a process joining late waited ~0.15 s for the workers'
last images.  Here every image is claimed when its reading begins, from a shared pair of counters:
the workers take them from the front, the joining process from the back, until they meet.  The
workers are forked (they start in milliseconds with what this process has imported and loaded)
and send each image's result back on a pipe of their own.

Pure mechanism: what is done with an image is the ``work(i)`` callable the caller passes.
"""

from __future__ import annotations

import mmap
from collections.abc import Callable
from concurrent.futures import Future
from typing import Any

import numpy as np


class _Claims:
    """The next image from the front and the end of those unclaimed, shared across forks."""

    def __init__(self, ctx, n: int):
        self._map = mmap.mmap(-1, 16)  # anonymous and shared: the children see this process's writes
        self._ends = np.frombuffer(self._map, dtype=np.int64)
        self._ends[:] = (0, n)
        self._lock = ctx.Lock()

    def take(self, front: bool) -> int | None:
        """Claim the next image from the front (or the back); None when none is left."""
        with self._lock:
            lo, hi = int(self._ends[0]), int(self._ends[1])
            if lo >= hi:
                return None
            if front:
                self._ends[0] = lo + 1
                return lo
            self._ends[1] = hi - 1
            return hi - 1

    def front_taken(self) -> int:
        """The images claimed from the front (by the workers) so far."""
        with self._lock:
            return int(self._ends[0])

    def stop(self) -> None:
        """Leave nothing to claim (the images not begun are not read)."""
        with self._lock:
            self._ends[0] = self._ends[1]


def _worker(work: Callable[[int], Any], claims: _Claims, conn, inherited: list) -> None:
    """A forked worker: claim images from the front until none is left, sending ``(i, ok, value)``.

    ``inherited``: the receiving ends of the pipes (its own and the earlier workers'), closed here
    first: while a child holds none, a reading process that dies (killed, out of memory) breaks its
    pipe, and the child ends at its next send instead of blocking on a full pipe forever."""
    for end in inherited:
        end.close()
    try:
        while (i := claims.take(front=True)) is not None:
            try:
                msg = (i, True, work(i))
            except Exception as exc:  # the caller raises it in its turn
                msg = _error_message(i, exc)
            if not _send(conn, msg):
                return
    except KeyboardInterrupt:  # Ctrl-C reaches the whole process group: the reading process reports it
        return
    finally:
        conn.close()


def _send(conn, msg: tuple) -> bool:
    """Send ``msg``; False when the reading process no longer listens."""
    try:
        conn.send(msg)
        return True
    except OSError:  # the pipe's other end is closed: the reading was stopped
        return False
    except Exception as exc:  # an unpicklable result or error: its text goes back instead
        return _send(conn, _as_text(msg, exc))


def _as_text(msg: tuple, exc: BaseException) -> tuple:
    what = f"{type(msg[2]).__name__}: {msg[2]}"[:300]
    return msg[0], False, RuntimeError(f"image {msg[0]}: {what} (not sent back: {exc})")


def _error_message(i: int, exc: Exception) -> tuple:
    """``(i, False, exc)``, or its text where ``exc`` would not come back whole (an exception whose
    ``__init__`` takes other arguments than its ``args`` pickles but fails to unpickle)."""
    import pickle

    msg = (i, False, exc)
    try:
        pickle.loads(pickle.dumps(exc))
    except Exception as problem:
        return _as_text(msg, problem)
    return msg


class ForkedReading:
    """``work(0) ... work(n - 1)`` on ``n_workers`` forked processes, started at once, and on this one
    from :meth:`outcomes` on.

    Parameters
    ----------
    work : callable
        ``work(i)`` for image ``i``; what it returns (or raises) must pickle.  It runs in the workers
        with this process's state at the time of the fork.
    n : int
        The number of images.
    n_workers : int
        The processes forked (>= 1); the caller has checked that forking is safe here (no other
        thread runs).
    """

    def __init__(self, work: Callable[[int], Any], n: int, n_workers: int):
        import multiprocessing

        ctx = multiprocessing.get_context("fork")
        self._work, self._n = work, n
        self._claims = _Claims(ctx, n)
        self._conns, self._procs = [], []
        for _ in range(n_workers):
            receiving, sending = ctx.Pipe(duplex=False)
            proc = ctx.Process(target=_worker, args=(work, self._claims, sending, [*self._conns, receiving]),
                               daemon=True, name="dzc-detect")
            proc.start()
            sending.close()  # the child's end: closed here so that the child's exit ends the pipe
            self._conns.append(receiving)
            self._procs.append(proc)

    def outcomes(self, on_done: Callable[[int], Any] | None = None) -> list[Future]:
        """Every image's outcome as a done future, in order: the images left are read here, from the
        last back, and the workers' results collected; ``on_done(i)`` as each succeeds.  An image
        whose worker died before sending it is read here too."""
        out: list[Future | None] = [None] * self._n
        try:
            while (i := self._claims.take(front=False)) is not None:
                out[i] = run_here(self._work, i, on_done)
                self._receive(out, on_done, block=False)
            while self._conns:
                self._receive(out, on_done, block=True)
            for i in range(self._n):  # lost with a worker that died (killed, out of memory)
                if out[i] is None:
                    out[i] = run_here(self._work, i, on_done)
            return out
        finally:
            self.close()

    def _receive(self, out: list, on_done, block: bool) -> None:
        """Store the results the workers have sent (wait for one when ``block``); a worker whose pipe
        has ended is done."""
        from multiprocessing.connection import wait

        for conn in wait(self._conns, timeout=None if block else 0):
            try:
                i, ok, value = conn.recv()
            except (EOFError, OSError):
                self._conns.remove(conn)
                conn.close()
                continue
            fut = out[i] = Future()
            if ok:
                fut.set_result(value)
                if on_done is not None:
                    on_done(i)
            else:
                fut.set_exception(value)

    def close(self) -> None:
        """Stop the workers (at once when their results are still to come: they are not wanted);
        idempotent."""
        if not self._procs:
            return
        self._claims.stop()
        for proc in self._procs:
            if self._conns and proc.is_alive():
                proc.terminate()
        for conn in self._conns:
            conn.close()
        self._conns = []
        for proc in self._procs:
            proc.join()
        self._procs = []


def run_here(work, i: int, on_done=None) -> Future:
    """``work(i)`` here, as a done future; ``on_done(i)`` when it succeeds."""
    fut = Future()
    try:
        fut.set_result(work(i))
    except Exception as exc:  # raised in its turn by the caller
        fut.set_exception(exc)
    else:
        if on_done is not None:
            on_done(i)
    return fut
