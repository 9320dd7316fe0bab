"""dzc.io.workers: images claimed one by one by forked workers (from the front) and the reading
process (from the back); results and errors in order; a worker that dies loses nothing."""

from __future__ import annotations

import os
import time

import pytest

from dzc.io.workers import ForkedReading, run_here

pytestmark = pytest.mark.skipif(not hasattr(os, "fork"), reason="no fork on this platform")


def _square(i: int) -> tuple[int, int]:
    time.sleep(0.005)
    return i * i, os.getpid()


@pytest.mark.parametrize("n_workers", [1, 2, 3])
@pytest.mark.parametrize("n", [0, 1, 2, 7, 20])
def test_every_image_once_in_order_workers_from_the_front(n, n_workers):
    reading = ForkedReading(_square, n, n_workers)
    time.sleep(0.02)  # the workers begin before this process joins
    done = []
    out = reading.outcomes(done.append)
    values = [f.result() for f in out]
    assert [v for v, _pid in values] == [i * i for i in range(n)]
    assert sorted(done) == list(range(n))
    here = [pid == os.getpid() for _v, pid in values]
    # this process took the images from the back: its images are a suffix, the workers' a prefix
    assert here == sorted(here)


def _fails_on_odd(i: int) -> int:
    if i % 2:
        raise ValueError(f"bad frame {i}")
    return i


def test_errors_come_back_in_their_turn():
    out = ForkedReading(_fails_on_odd, 6, 2).outcomes()
    for i, fut in enumerate(out):
        if i % 2:
            with pytest.raises(ValueError, match=f"bad frame {i}"):
                fut.result()
        else:
            assert fut.result() == i


class _Unpicklable(Exception):
    def __reduce__(self):
        raise TypeError("cannot pickle this")


def _unpicklable_in_workers(i: int):
    if os.getpid() != _PARENT[0]:
        raise _Unpicklable("x")
    return i


_PARENT = [os.getpid()]


def test_an_unpicklable_error_comes_back_as_its_text():
    _PARENT[0] = os.getpid()
    reading = ForkedReading(_unpicklable_in_workers, 4, 1)
    time.sleep(0.2)  # the worker claims every image before this process joins
    out = reading.outcomes()
    from_worker = [f for f in out if f.exception() is not None]
    assert from_worker
    for fut in from_worker:
        assert isinstance(fut.exception(), RuntimeError) and "_Unpicklable" in str(fut.exception())


def _dies_on_3(i: int) -> tuple[int, int]:
    if i == 3 and os.getpid() != _PARENT[0]:
        os._exit(7)  # killed mid-image (out of memory, a signal)
    time.sleep(0.002)
    return i, os.getpid()


def test_an_image_lost_with_a_dead_worker_is_read_here():
    _PARENT[0] = os.getpid()
    reading = ForkedReading(_dies_on_3, 8, 1)
    time.sleep(0.3)  # the worker reaches image 3 and dies there
    out = reading.outcomes()
    assert [f.result()[0] for f in out] == list(range(8))
    assert out[3].result()[1] == os.getpid()


def _slow(i: int) -> int:
    time.sleep(0.05)
    return i


def test_close_before_the_results_stops_the_workers_at_once():
    reading = ForkedReading(_slow, 200, 2)
    procs = list(reading._procs)
    t0 = time.perf_counter()
    reading.close()
    reading.close()  # idempotent
    assert all(not p.is_alive() for p in procs)
    assert time.perf_counter() - t0 < 5  # not the 200 images' 10 s (a hang guard, not a timing)


def test_run_here_gives_a_done_future():
    assert run_here(lambda i: i + 1, 4).result() == 5
    with pytest.raises(ValueError):
        run_here(_fails_on_odd, 1).result()


_ORPHANS = r"""
import os, sys, time
from dzc.io.workers import ForkedReading

def big(i):
    time.sleep(0.05)
    return b"x" * 200_000  # more than a pipe holds: a worker blocks on send until it is read

reading = ForkedReading(big, 50, 2)
print(" ".join(str(p.pid) for p in reading._procs), flush=True)
time.sleep(60)  # killed before it reads anything
"""


def _alive(pid: int) -> bool:
    try:
        with open(f"/proc/{pid}/status") as f:
            return "\nState:\tZ" not in f.read()
    except FileNotFoundError:
        return False


@pytest.mark.skipif(not os.path.isdir("/proc"), reason="reads /proc")
def test_workers_end_when_the_reading_process_is_killed():
    """A reading process killed (out of memory, kill -9) leaves no worker blocked on its pipe: the
    workers hold no receiving end, so their next send fails and they end."""
    import signal
    import subprocess
    import sys

    proc = subprocess.Popen([sys.executable, "-c", _ORPHANS], stdout=subprocess.PIPE, text=True)
    pids = [int(p) for p in proc.stdout.readline().split()]
    time.sleep(0.5)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    deadline = time.monotonic() + 20  # a hang guard: they end at their next send (~0.05 s)
    while any(_alive(p) for p in pids) and time.monotonic() < deadline:
        time.sleep(0.05)
    left = [p for p in pids if _alive(p)]
    for p in left:
        os.kill(p, signal.SIGKILL)
    assert left == []
