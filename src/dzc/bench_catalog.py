"""``dzc bench import``: import time, peak memory and cone-search time of large user catalogs.

Synthetic Gaia archive CSV files (``source_id, ra, dec, pmra, pmdec, parallax, ref_epoch,
phot_g_mean_mag``) of 10^6 and 10^7 stars in a 2 deg declination band (a station's zenith
band, the normal case) are written to a temporary folder (written in chunks), then imported
in a separate process each time (``dzc.catalog.import_catalog``; its wall time, peak RSS and peak
anonymous memory, i.e. without the pages of memory-mapped files),
loaded (memory map + CRC-32) and searched with cones of 0.5 deg (a 47' x 32' field) and
2.5 deg (a 3.5 deg field) at random places in the band.
``DZC_BENCH_IMPORT_SIZES`` (e.g. ``"1e5,1e6"``) changes the sizes.
"""

from __future__ import annotations

import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

BAND_DEG = (34.0, 36.0)
_IMPORT = """
import json, resource, sys, threading, time
peak = [0]
def anon():  # anonymous memory (RSS less memory-mapped file pages), MB
    for line in open("/proc/self/status"):
        if line.startswith("RssAnon"):
            return int(line.split()[1]) / 1024
    return 0.0
def watch():
    while True:
        peak[0] = max(peak[0], anon())
        time.sleep(0.01)
threading.Thread(target=watch, daemon=True).start()
from dzc.catalog import import_catalog
t = time.perf_counter()
import_catalog(sys.argv[1], sys.argv[2])
print(json.dumps([time.perf_counter() - t, resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, peak[0]]))
"""


def write_band_csv(path: Path, n: int, seed: int = 0, chunk: int = 1_000_000) -> Path:
    """A Gaia-archive-like CSV of ``n`` stars uniform in :data:`BAND_DEG`, written chunk by chunk."""
    import pyarrow as pa
    from pyarrow import csv

    rng = np.random.default_rng(seed)
    lo, hi = np.sin(np.deg2rad(BAND_DEG))
    names = ["source_id", "ra", "dec", "pmra", "pmdec", "parallax", "ref_epoch", "phot_g_mean_mag"]
    with csv.CSVWriter(path, pa.schema([(k, pa.int64() if k == "source_id" else pa.float64()) for k in names])) as w:
        for a in range(0, n, chunk):
            m = min(chunk, n - a)
            cols = [np.arange(a, a + m, dtype=np.int64) * 11 + 5, rng.uniform(0, 360, m),
                    np.rad2deg(np.arcsin(rng.uniform(lo, hi, m))), rng.normal(-3, 8, m), rng.normal(-6, 8, m),
                    rng.lognormal(0, 0.6, m), np.full(m, 2016.0), 21.0 - rng.exponential(1.5, m)]
            w.write_table(pa.table([pa.array(c) for c in cols], names=names))
    return path


def _fmt(samples, unit="s", scale=1.0) -> str:
    v = [s * scale for s in samples]
    return f"median {statistics.median(v):8.3f} {unit} (min {min(v):.3f}, max {max(v):.3f}, n={len(v)})"


def _cones(cat, radius_deg: float, n: int, rng) -> tuple[list[float], int]:
    from .catalog import radec_to_unit

    times, found = [], []
    for ra, dec in zip(rng.uniform(0, 360, n), rng.uniform(BAND_DEG[0] + 0.5, BAND_DEG[1] - 0.5, n)):
        u = radec_to_unit(np.deg2rad(ra), np.deg2rad(dec))
        t = time.perf_counter()
        found.append(len(cat.cone(u, np.deg2rad(radius_deg))))
        times.append(time.perf_counter() - t)
    return times, int(np.median(found))


def bench_import(repeats: int) -> None:
    """Print import, load and cone-search figures for each size (see the module docstring)."""
    from .catalog import cache_dir_at, load_catalog

    sizes = [int(float(s)) for s in os.environ.get("DZC_BENCH_IMPORT_SIZES", "1e6,1e7").split(",")]
    print(f"import: synthetic Gaia CSV in a {BAND_DEG[1] - BAND_DEG[0]:.0f} deg declination band; import in a "
          "fresh process (wall time, peak RSS), load = memory map + CRC-32, cones at random places")
    with tempfile.TemporaryDirectory(prefix="dzc-bench-import-") as tmp:
        env = {**os.environ, "DZC_CACHE_DIR": str(Path(tmp) / "cache")}
        with cache_dir_at(env["DZC_CACHE_DIR"]):
            for n in sizes:
                _bench_size(Path(tmp), n, repeats, env, load_catalog)


def _bench_size(tmp: Path, n: int, repeats: int, env: dict, load_catalog) -> None:
    t = time.perf_counter()
    path = write_band_csv(tmp / f"band-{n}.csv", n)
    size_mb = path.stat().st_size / 1e6
    print(f"  {n:.0e} stars: CSV {size_mb:.0f} MB written in {time.perf_counter() - t:.1f} s")
    runs = max(2, min(repeats, 3 if n <= 2_000_000 else 2))
    wall, rss, anon = [], [], []
    for _ in range(runs):
        out = subprocess.run([sys.executable, "-c", _IMPORT, str(path), f"band{n}"], env=env, check=True,
                             capture_output=True, text=True).stdout
        w, r, a = (float(v) for v in out.strip().strip("[]").split(","))
        wall.append(w)
        rss.append(r)
        anon.append(a)
    print(f"    import      {_fmt(wall)}; {n / statistics.median(wall) / 1e6:.2f} M stars/s")
    print(f"    peak memory RSS {statistics.median(rss):.0f} MB (min {min(rss):.0f}, max {max(rss):.0f}; with the "
          f"memory-mapped files), anonymous {statistics.median(anon):.0f} MB (min {min(anon):.0f}, max {max(anon):.0f})")
    loads = []
    for _ in range(runs):
        load_catalog.cache_clear()
        t = time.perf_counter()
        cat = load_catalog(f"band{n}")
        loads.append(time.perf_counter() - t)
    print(f"    load        {_fmt(loads)}")
    rng = np.random.default_rng(1)
    _cones(cat, 0.5, 5, rng)  # first touches of the memory map
    for radius in (0.5, 2.5):
        times, found = _cones(cat, radius, 50 if radius < 1 else 20, rng)
        print(f"    cone {radius:.1f} deg {_fmt(times, 'ms', 1e3)}; {found} stars (median)")
    path.unlink()
