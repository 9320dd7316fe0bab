"""``dzc bench lost``: lost-in-space identification (issue 13 item 4).

The whole-sky pattern index of Hipparcos-2 for the default camera (4096 x 4096 px, 9 um, 600 mm:
a 3.52 deg field, stars to mag 10.5): its build time and size (targets <= 60 s, <= 200 MB) and its
load from the disk cache; the time to identify one frame with no prior (target <= 50 ms median) on
frames anywhere on the sky (15 % false detections, 10 % of the stars missed), with the count of
frames identified and of wrong ids; and 16-frame cycles whose manifest is 5 / 20 deg off or whose
clock is 8 h off, solved end to end (identification stage).
"""

from __future__ import annotations

import os
import statistics
import tempfile
import time


def _fmt(samples: list[float], unit: str = "ms") -> str:
    return (f"median {statistics.median(samples):8.2f} {unit}  (min {min(samples):.2f}, max {max(samples):.2f}, "
            f"n={len(samples)})")


def _index_figures(repeats: int, camera, catalog) -> None:
    from .identification import lost

    builds, loads = [], []
    with tempfile.TemporaryDirectory() as tmp:
        old = os.environ.get("DZC_CACHE_DIR")
        os.environ["DZC_CACHE_DIR"] = tmp
        try:
            for _ in range(max(1, min(3, repeats // 2))):
                t = time.perf_counter()
                index = lost.build_index(catalog, camera, 10.5)
                builds.append(time.perf_counter() - t)
            path = lost.index_path(catalog, camera, 10.5)
            lost._save(path, index)
            size_mb = path.stat().st_size / 1e6
            for _ in range(max(3, repeats)):
                t = time.perf_counter()
                lost._load(path, catalog.name)
                loads.append((time.perf_counter() - t) * 1000)
        finally:
            if old is None:
                os.environ.pop("DZC_CACHE_DIR", None)
            else:
                os.environ["DZC_CACHE_DIR"] = old
    print(f"  index: {len(index.rows)} pattern stars, {len(index)} patterns")
    print(f"  build (whole sky, hip2, mag <= 10.5): {_fmt(builds, 's')}")
    print(f"  size on disk {size_mb:.1f} MB, in memory {index.nbytes / 1e6:.1f} MB")
    print(f"  load from the disk cache:             {_fmt(loads)}")


def _frame_figures(repeats: int, catalog) -> None:
    from .bench import _frames
    from .identification.lost import LostOptions, identify_lost, pattern_index

    frames = _frames(20, max_abs_lat_deg=80.0, first_seed=100)  # anywhere but the poles' caps
    index = pattern_index(catalog, frames[0][0].camera, 10.5)
    ms, solved, wrong = [], set(), 0
    for rep in range(max(1, repeats // 2)):
        for k, (sim, fr, inst) in enumerate(frames):
            t = time.perf_counter()
            sol = identify_lost(fr.xy_px, catalog, sim.camera, index, LostOptions(inst.jyear, 10.5, fr.flux))
            ms.append((time.perf_counter() - t) * 1000)
            if sol and rep == 0:
                solved.add(k)
                got = sol.solution.ids
                wrong += int((got != fr.true_id[sol.solution.det_index]).sum())
    n_det = [len(fr.xy_px) for _s, fr, _i in frames]
    print(f"  one frame, no prior ({len(frames)} frames anywhere on the sky, {min(n_det)}-{max(n_det)} detections, "
          f"15 % false): {_fmt(ms)}")
    print(f"  identified {len(solved)}/{len(frames)} frames, {wrong} wrong ids")


def _cycle_figures(repeats: int) -> None:
    from .cycle import CycleInput, FrameInput, solve_cycle
    from .simulate import CycleSpec, simulate_cycle
    from .simulate.cycle import _iso_plus

    cases = [("site 5 deg off", CycleSpec(site_error_deg=5.0, false_fraction=0.2, missing_fraction=0.1, seed=1), 0.0),
             ("site 20 deg off", CycleSpec(site_error_deg=20.0, false_fraction=0.2, missing_fraction=0.1, seed=2), 0.0),
             ("clock 8 h ahead", CycleSpec(false_fraction=0.2, missing_fraction=0.1, seed=3), 8 * 3600.0)]
    for name, spec, shift in cases:
        sim = simulate_cycle(spec)
        frames = tuple(FrameInput(f.position, _iso_plus(f.time_utc, shift) if shift else f.time_utc, f.rotation_deg,
                                  f.xy_px, f.flux, f.tilt_arcsec) for f in sim.frames)
        cycle = CycleInput(sim.manifest_site, sim.camera, frames, mag_limit=spec.mag_limit)
        total, lost_ms = [], []
        for _ in range(max(1, min(3, repeats // 2))):
            t = time.perf_counter()
            res = solve_cycle(cycle)
            total.append((time.perf_counter() - t) * 1000)
            lost_ms.append(res.stats.get("lost_ms", float("nan")))
        wrong = sum(int(((r.ids != 0) & (r.ids != f.true_id)).sum()) for r, f in zip(res.frames, sim.frames))
        print(f"  cycle, {name}: {res.stats['n_frames_identified']}/16 frames, {wrong} wrong ids; "
              f"identification {_fmt(total)}; of it lost-in-space {_fmt(lost_ms)}")


def bench_lost(repeats: int) -> None:
    """Print the figures of lost-in-space identification (see the module docstring)."""
    from .catalog import load_catalog
    from .simulate import CycleSpec, simulate_cycle

    catalog = load_catalog("hip2")
    camera = simulate_cycle(CycleSpec(n_frames=1)).camera
    print("lost: identification with no prior (targets: <= 50 ms per frame on a 3.5 deg field, index build <= 60 s, "
          "index <= 200 MB)")
    _index_figures(repeats, camera, catalog)
    _frame_figures(repeats, catalog)
    _cycle_figures(repeats)
