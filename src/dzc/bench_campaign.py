"""``dzc bench campaign``: 32 cycles at --jobs 1 and 2, and the per-cycle overhead of the Dask path.

Each --jobs figure is the wall time of :func:`dzc.campaign.run_cycles` in a new process: once as ``dzc solve DIR``
pays it (the one-time costs included: modules, Earth orientation from dzc.eop's cache, catalog, worker start), once after
:func:`dzc.campaign.warm` has paid those (the cycles themselves, as in a long campaign). The Dask figure is
the same 32 cycles on a 2-worker ``LocalCluster`` whose start and warm-up are reported apart and not counted
(a campaign cluster is started once for many cycles), compared with the warm --jobs 2 figure. Results of
all engines are compared by a hash of their timing-free documents.
"""

from __future__ import annotations

import json
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

N_CYCLES = 32

_CODE = """
import hashlib, json, resource, sys, time
def cpu_s():
    return sum(r.ru_utime + r.ru_stime for r in (resource.getrusage(resource.RUSAGE_SELF),
                                                 resource.getrusage(resource.RUSAGE_CHILDREN)))
from dzc.campaign import comparable, run_cycles, warm
paths = json.load(open(sys.argv[1]))
t0 = time.perf_counter()
warm_s = warm(paths) if sys.argv[3] == "warm" else 0.0
c0 = cpu_s()
run = run_cycles(paths, jobs=int(sys.argv[2]))
cpu = cpu_s() - c0  # this process and its (joined) workers, during run_cycles
assert not run.failed, run.failed
print(time.perf_counter() - t0 - warm_s, warm_s, cpu,
      hashlib.sha256(json.dumps([comparable(d) for d in run.docs], sort_keys=True).encode()).hexdigest())
"""


def _write_cycles(folder: Path) -> list[str]:
    from .simulate import CycleSpec, simulate_cycle, write_cycle

    paths = []
    for k in range(N_CYCLES):  # two stations, one night each, a cycle every 15 minutes
        lat, lon, hour = ((34.25, 108.95, 12), (-33.9, 18.4, 19))[k % 2]
        minute = 15 * (k // 2)
        spec = CycleSpec(lat_deg=lat, lon_deg=lon, start_utc=f"2025-11-15T{hour + minute // 60:02d}:{minute % 60:02d}:00",
                         false_fraction=0.1, missing_fraction=0.1, tilt_max_arcsec=5.0, seed=k)
        paths.append(str(write_cycle(simulate_cycle(spec), folder / f"cycle-{k:02d}")))
    return paths


def _fmt_s(samples: list[float]) -> str:
    return f"median {statistics.median(samples):6.2f} s (min {min(samples):.2f}, max {max(samples):.2f}, n={len(samples)})"


def _warm_import() -> int:
    import os

    from dzc.campaign import warm

    warm([], catalogs=("hip2",))  # modules, IERS tables and hip2, as the forked --jobs workers inherit them
    return os.getpid()


def _spin(n: int) -> float:
    t = time.perf_counter()
    s = 0
    for i in range(n):
        s += i * i
    return time.perf_counter() - t


def _machine_speedup() -> float:
    """What two processes give on this machine now: a pure-Python loop in 2 processes against 1 (a shared or
    busy machine gives less than 2x to any program)."""
    import multiprocessing as mp

    n = 2_000_000
    t0 = time.perf_counter()
    for _ in range(4):
        _spin(n)
    one = time.perf_counter() - t0
    with mp.get_context("fork" if "fork" in mp.get_all_start_methods() else None).Pool(2) as pool:
        t0 = time.perf_counter()
        pool.map(_spin, [n] * 4)
        two = time.perf_counter() - t0
    return one / two


def _print_efficiency(times: dict, cpu: dict, machine: list[float]) -> None:
    """What the machine allowed: the 2-process speed-up of a pure-Python loop between the runs, and the CPU
    time of the cycles (all processes) at --jobs 1 and 2: equal CPU means no cost of running in parallel."""
    ratios = [a / b for a, b in zip(times[1, "warm"], times[2, "warm"])]
    print(f"    per repeat (after the one-time costs): --jobs 2 speed-up {', '.join(f'{r:.2f}x' for r in ratios)}; "
          f"machine check {', '.join(f'{m:.2f}x' for m in machine)}")
    eff = statistics.median(r / m for r, m in zip(ratios, machine))
    print(f"    --jobs 2 speed-up / machine check: median {eff:.2f} (1.0: all the machine gave)")
    c1, c2 = (statistics.median(cpu[j, "warm"]) / N_CYCLES * 1000 for j in (1, 2))
    print(f"    CPU time per cycle, all processes: --jobs 1 {c1:.0f} ms, --jobs 2 {c2:.0f} ms ({c2 / c1:.2f}x)")


def bench_campaign(repeats: int) -> None:
    """Print the figures (never asserted)."""
    import hashlib

    print(f"campaign: {N_CYCLES} star-list cycles (targets: --jobs 2 >= 1.7x --jobs 1 on 2 cores; "
          "Dask per-cycle overhead <= 10 % over --jobs 2)")
    n = max(2, min(repeats, 3))
    print(f"  machine check: a pure-Python loop runs {_machine_speedup():.2f}x faster in 2 processes than in 1")
    with tempfile.TemporaryDirectory() as tmp:
        paths = _write_cycles(Path(tmp))
        listing = Path(tmp) / "paths.json"
        listing.write_text(json.dumps(paths))
        times: dict[tuple, list[float]] = {(j, w): [] for j in (1, 2) for w in ("cold", "warm")}
        cpu: dict[tuple, list[float]] = {k: [] for k in times}
        warm_s, hashes, machine = [], set(), []
        for _ in range(n):
            for key in times:
                out = subprocess.run([sys.executable, "-c", _CODE, str(listing), str(key[0]), key[1]],
                                     capture_output=True, text=True, check=True)
                wall, warmed, cpu_s, digest = out.stdout.split()[-4:]
                times[key].append(float(wall))
                cpu[key].append(float(cpu_s))
                hashes.add(digest)
                if key[1] == "warm":
                    warm_s.append(float(warmed))
            machine.append(_machine_speedup())  # between the runs: what the machine gave them
        med = {k: statistics.median(v) for k, v in times.items()}
        print(f"  a new process, one-time costs included (modules, Earth orientation, catalog: median {statistics.median(warm_s):.2f} s):")
        print(f"    --jobs 1: {_fmt_s(times[1, 'cold'])}  ({med[1, 'cold'] / N_CYCLES * 1000:.0f} ms per cycle)")
        print(f"    --jobs 2: {_fmt_s(times[2, 'cold'])}  speed-up {med[1, 'cold'] / med[2, 'cold']:.2f}x")
        print("  after the one-time costs (the cycles themselves, as in a long campaign):")
        print(f"    --jobs 1: {_fmt_s(times[1, 'warm'])}  ({med[1, 'warm'] / N_CYCLES * 1000:.0f} ms per cycle)")
        print(f"    --jobs 2: {_fmt_s(times[2, 'warm'])}  speed-up {med[1, 'warm'] / med[2, 'warm']:.2f}x")
        _print_efficiency(times, cpu, machine)

        from dask.distributed import Client

        from .campaign import comparable, local_cluster, run_cycles

        t0 = time.perf_counter()
        with local_cluster(2) as cluster, Client(cluster) as client:
            start_s = time.perf_counter() - t0
            client.run(_warm_import)  # once per worker
            dask_s = []
            for _ in range(n):
                run = run_cycles(paths, scheduler=cluster.scheduler_address)
                assert not run.failed, run.failed
                dask_s.append(run.wall_s)
                hashes.add(hashlib.sha256(json.dumps([comparable(d) for d in run.docs], sort_keys=True)
                                          .encode()).hexdigest())
        t2 = med[2, "warm"]
        over = (statistics.median(dask_s) - t2) / N_CYCLES * 1000
        print(f"  dask LocalCluster, 2 workers: {_fmt_s(dask_s)}  (cluster start {start_s:.1f} s, not counted)")
        print(f"  dask overhead over --jobs 2 (both after the one-time costs): {over:+.1f} ms per cycle, "
              f"{100 * (statistics.median(dask_s) - t2) / t2:+.1f} %")
        print(f"  results identical across --jobs 1, --jobs 2 and dask: {'yes' if len(hashes) == 1 else 'NO'}")
        print(f"  machine check again: {_machine_speedup():.2f}x")
