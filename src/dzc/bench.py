"""Benchmarks behind ``dzc bench``: medians and spread of repeated runs, compared side by side.

Figures are printed, never asserted: the test suite checks correctness, this
measures speed and memory on the machine at hand (one core: numpy's BLAS
threads are limited to one by the caller's environment when set).
"""

from __future__ import annotations

import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

BENCHES = ("catalog", "identify", "cycle", "position", "render", "memory", "detect", "campaign", "import", "e2e", "lost")


def _fmt(samples_ms: list[float]) -> str:
    med = statistics.median(samples_ms)
    return f"median {med:8.2f} ms  (min {min(samples_ms):.2f}, max {max(samples_ms):.2f}, n={len(samples_ms)})"


def _subprocess_ms(code: str, env: dict | None = None) -> float:
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True,
                         env={**os.environ, **(env or {})})
    return float(out.stdout.strip().splitlines()[-1])


def bench_catalog(repeats: int) -> None:
    print("catalog: Hipparcos-2 load (targets: cold <= 1 s, warm <= 50 ms)")
    code = ("import time; from dzc.catalog import load_catalog; t=time.perf_counter(); c=load_catalog('hip2'); "
            "print((time.perf_counter()-t)*1000)")
    with tempfile.TemporaryDirectory() as tmp:
        parse = _subprocess_ms(code, {"DZC_CACHE_DIR": tmp})
    print(f"  first use, parsing hip2.dat and writing the cache: {parse:8.1f} ms")
    cold = [_subprocess_ms(code) for _ in range(max(3, repeats // 2))]
    print(f"  cold (new process, from the binary cache):          {_fmt(cold)}")
    from .catalog import load_catalog

    load_catalog("hip2")
    warm = []
    for _ in range(repeats):
        load_catalog.cache_clear()
        t = time.perf_counter()
        load_catalog("hip2")
        warm.append((time.perf_counter() - t) * 1000)
    print(f"  warm (same process, page cache hot, index rebuilt):  {_fmt(warm)}")


def _frames(n: int, seed: int = 0, max_abs_lat_deg: float = 60.0, first_seed: int = 0):
    """``n`` single-frame simulations (15 % false, 10 % missing detections) at random sites, dates and
    turns: ``(simulation, frame, instant)`` each."""
    from .astrometry import instant_from_iso
    from .simulate import CycleSpec, simulate_cycle

    rng = np.random.default_rng(seed)
    out = []
    for k in range(n):
        spec = CycleSpec(lat_deg=float(rng.uniform(-max_abs_lat_deg, max_abs_lat_deg)),
                         lon_deg=float(rng.uniform(-180, 180)),
                         start_utc=f"2025-{k % 12 + 1:02d}-1{k % 9}T{k % 24:02d}:30:00", n_frames=1,
                         rotations_deg=(float(rng.uniform(0, 360)),), false_fraction=0.15, missing_fraction=0.1,
                         seed=first_seed + k)
        sim = simulate_cycle(spec)
        fr = sim.frames[0]
        out.append((sim, fr, instant_from_iso(fr.time_utc)))
    return out


def bench_identify(repeats: int) -> None:
    from .catalog import load_catalog
    from .identification import field_stars, identify_frame

    cat = load_catalog("hip2")
    frames = _frames(20)
    n_det = [len(fr.xy_px) for _, fr, _ in frames]
    print(f"identify: one frame on its own, warm catalog (target <= 1 ms median, issue 14); "
          f"{len(frames)} frames of {min(n_det)}-{max(n_det)} detections (median {int(np.median(n_det))})")
    per_frame, id_only = [], []
    for _ in range(repeats):
        for sim, fr, inst in frames:
            t0 = time.perf_counter()
            fld = field_stars(cat, sim.camera, inst, sim.manifest_site, mag_limit=sim.spec.mag_limit)
            t1 = time.perf_counter()
            identify_frame(fr.xy_px, fld, (sim.camera.width_px, sim.camera.height_px), det_flux=fr.flux)
            t2 = time.perf_counter()
            per_frame.append((t2 - t0) * 1000)
            id_only.append((t2 - t1) * 1000)
    print(f"  field (cone + ERFA) + identification: {_fmt(per_frame)}")
    print(f"  identification alone:                 {_fmt(id_only)}")
    from .bench_deep import bench_identify_deep  # 30, 100, 300 detections per frame on a deep small field

    bench_identify_deep(repeats)


def _cycles(n: int):
    from .cycle import CycleInput, FrameInput
    from .simulate import CycleSpec, simulate_cycle

    out = []
    for seed in range(n):
        spec = CycleSpec(lat_deg=[34.25, -33.9, 60.2, 5.0][seed % 4], lon_deg=[108.95, 18.4, 24.9, -75.0][seed % 4],
                         start_utc=f"2025-0{seed % 9 + 1}-15T20:00:00", tilt_max_arcsec=8.0,
                         principal_offset_px=(30.0, -20.0), collimation_arcsec=(60.0, 0.0), false_fraction=0.2,
                         missing_fraction=0.1, rotation_error_deg=0.1, seed=seed)
        sim = simulate_cycle(spec)
        frames = tuple(FrameInput(f.position, f.time_utc, f.rotation_deg, f.xy_px, f.flux, f.tilt_arcsec)
                       for f in sim.frames)
        out.append(CycleInput(sim.manifest_site, sim.camera, frames, mag_limit=spec.mag_limit))
    return out


def bench_cycle(repeats: int) -> None:
    from .cycle import solve_cycle

    cycles = _cycles(4)
    print("cycle: identification stage of 16-frame cycles, --mode independent vs --mode common "
          "(targets: common <= 8 ms median (issue 14), >= 3x faster)")
    results = {}
    for mode in ("independent", "common"):
        solve_cycle(cycles[0], mode)
        ms, comps, built = [], [], []
        for _ in range(repeats):
            for cyc in cycles:
                t = time.perf_counter()
                res = solve_cycle(cyc, mode)
                ms.append((time.perf_counter() - t) * 1000)
                comps.append(res.stats["triangle_comparisons"])
                built.append(res.stats["triangles_built"])
        results[mode] = (ms, comps, built)
        print(f"  {mode:<11}: {_fmt(ms)}; triangles built {int(np.median(built))}, compared {int(np.median(comps))} "
              f"(per cycle, median)")
    ind, com = results["independent"], results["common"]
    print(f"  ratio independent/common: time {statistics.median(ind[0]) / statistics.median(com[0]):.2f}x, "
          f"triangle comparisons {np.median(ind[1]) / max(1, np.median(com[1])):.1f}x, "
          f"triangles built {np.median(ind[2]) / max(1, np.median(com[2])):.1f}x")


def bench_position(repeats: int) -> None:
    """Positioning of solved 16-frame cycles (the figure the test suite used to assert: < 200 ms)."""
    from .cycle import solve_cycle
    from .positioning import position_cycle

    cycles = _cycles(4)
    solved = [(cyc, solve_cycle(cyc, "common")) for cyc in cycles]
    position_cycle(*solved[0])
    ms = []
    for _ in range(repeats):
        for cyc, res in solved:
            t = time.perf_counter()
            position_cycle(cyc, res)
            ms.append((time.perf_counter() - t) * 1000)
    print("position: station of a solved 16-frame cycle (target <= 200 ms median)")
    print(f"  {_fmt(ms)}")


def bench_render(repeats: int) -> None:
    """Rendering one 4096x4096 frame with 60 stars, hot pixels and cosmic rays (target <= 2 s)."""
    from .simulate.render import magnitude_to_electrons, render_frame

    rng = np.random.default_rng(8)
    xy = rng.uniform(0, 4096, (60, 2))
    flux = magnitude_to_electrons(rng.uniform(4, 11, 60))
    render_frame(xy[:1], flux[:1], width_px=64, height_px=64, rng=rng)  # warm-up
    ms = []
    for _ in range(max(1, min(repeats, 3))):
        t = time.perf_counter()
        render_frame(xy, flux, hot_pixels=100, cosmic_rays=30, sky_gradient=(0.05, 0.02), rng=rng)
        ms.append((time.perf_counter() - t) * 1000)
    print("render: one 4096x4096 frame, 60 stars, 100 hot pixels, 30 cosmic rays (target <= 2000 ms)")
    print(f"  {_fmt(ms)}")


def bench_memory(repeats: int) -> None:
    from .simulate import CycleSpec, simulate_cycle, write_cycle

    print("memory: peak resident size of `dzc solve` on a 16-frame star-list cycle (target <= 300 MB)")
    with tempfile.TemporaryDirectory() as tmp:
        manifest = write_cycle(simulate_cycle(CycleSpec(false_fraction=0.2, missing_fraction=0.1, seed=3)), tmp)
        code = ("import resource, sys; from dzc.cli import main; "
                f"rc = main(['solve', {str(manifest)!r}, '--json']); "
                "print(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0, file=sys.stderr)")
        peaks = []
        for _ in range(max(1, min(3, repeats))):
            out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
            json.loads(out.stdout)
            peaks.append(float(out.stderr.strip().splitlines()[-1]))
    print(f"  peak RSS: median {statistics.median(peaks):.0f} MB (min {min(peaks):.0f}, max {max(peaks):.0f})")
    print("memory: peak resident size of `dzc solve` on a 16-frame cycle of 4096x4096 FITS frames (target <= 1.5 GB)")
    from .simulate.images import write_images

    with tempfile.TemporaryDirectory() as tmp:
        sim = simulate_cycle(CycleSpec(seed=3))
        manifest = write_images(sim, tmp)
        code = ("import resource, sys, json; from dzc.cli import main; "
                f"rc = main(['solve', {str(manifest)!r}, '--json', '--quiet']); "
                "print(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0, file=sys.stderr)")
        out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
        doc = json.loads(out.stdout)
        peak = float(out.stderr.strip().splitlines()[-1])
    print(f"  peak RSS: {peak:.0f} MB; detection {doc['stats']['detect_ms'] / 16:.0f} ms per frame, "
          f"{doc['stats']['n_frames_identified']}/16 frames identified")


def bench_detect(repeats: int) -> None:
    script = Path(__file__).resolve().parents[2] / "benchmarks" / "bench_detection.py"
    if not script.exists():
        print("detect: benchmarks/bench_detection.py is not in this installation (run from a source checkout)")
        return
    # every PSF family, ours vs sep.extract + sep.winpos (timings, completeness, centroid rms, ids)
    subprocess.run([sys.executable, str(script), "--repeats", str(max(3, min(repeats, 5)))], check=False)


def bench_campaign(repeats: int) -> None:
    from .bench_campaign import bench_campaign as run  # 32 cycles, --jobs 1 / 2, Dask overhead

    run(repeats)


def bench_import(repeats: int) -> None:
    from .bench_catalog import bench_import as run  # user catalogs of 1e6 and 1e7 stars: import, load, cones

    run(repeats)


def bench_e2e(repeats: int) -> None:
    from .bench_e2e import bench_e2e as run  # one cycle end to end: start-up, stages, floor (star lists, FITS)

    run(repeats)


def bench_lost(repeats: int) -> None:
    from .bench_lost import bench_lost as run  # lost-in-space: whole-sky index build and size, time per frame

    run(repeats)


def run_benchmarks(which: list[str], repeats: int = 7) -> int:
    """Run the named benchmarks (default: all but the slow image one) and print their figures."""
    unknown = [w for w in which if w not in BENCHES]
    if unknown:
        raise ValueError(f"unknown benchmark(s) {', '.join(unknown)}; choose from {', '.join(BENCHES)}")
    chosen = which or [b for b in BENCHES if b not in ("detect", "campaign", "import", "e2e", "lost")]
    print(f"dzc bench on {os.cpu_count()} cores, python {sys.version.split()[0]}, numpy {np.__version__}")
    for name in chosen:
        globals()[f"bench_{name}"](repeats)
        print()
    return 0
