"""Where the milliseconds of an image cycle go: FITS reading and each stage of detection, per frame,
beside sep's Background + extract on the same frames, in one run.

Run ``.venv/bin/python benchmarks/profile_cycle.py [CYCLE_DIR] [--repeats N]``; without a folder a
16-frame 4096 x 4096 cycle is simulated into a temporary one (``dzc simulate --images``).

Stages (CPU ms per frame, one thread, median [min-max] over frames x repeats; each stage is timed by
wrapping the function :func:`dzc.detection.detect_stars` calls for it):

* read: ``read_fits_image`` (memory-mapped, float32 conversion with BZERO/BSCALE fused);
* bin: the 2x2 binning and the frame checks (``_as_frame``);
* background: the sky and noise mesh (``estimate_background``);
* filter: the 3x3 binomial smoothing of the binned frame (``smooth121``);
* segmentation: threshold, regions, peaks, the frame's PSF (``_segment`` less the above);
* artefacts: hot pixel / cosmic-ray screening (``_screen_artefacts``);
* centroids: the PSF fits / trail fits and shape tests (``_measure_round`` / ``_measure_elongated``);
* rest: the remainder of ``detect_stars`` (selection, flags).

Then the whole cycle through :func:`dzc.io.load.load_cycle` (wall-clock, 1 thread and the default
number, median [min-max]) and sep (``sep.Background(data)`` + ``sep.extract(data - bkg, 1.5,
err=bkg.globalrms)``, one thread, on the same float32 frames, already in memory).  The cycle's ratio
is load_cycle's wall time (reading included) over sep's (reading excluded).
"""

from __future__ import annotations

import argparse
import glob
import os
import sys
import tempfile
import time

import numpy as np

_HERE = os.path.dirname(os.path.abspath(__file__))
try:  # run from a checkout without installing
    import dzc  # noqa: F401
except ImportError:  # pragma: no cover
    sys.path.insert(0, os.path.join(_HERE, "..", "src"))

STAGES = ("read", "bin", "background", "filter", "segmentation", "artefacts", "centroids", "rest")


class _StageClock:
    """CPU time per stage, by wrapping the detection's stage functions (restored by :meth:`restore`)."""

    def __init__(self):
        from dzc.detection import detect as det_mod
        from dzc.io import fits as fits_mod

        self.ms = {s: 0.0 for s in STAGES}
        self._saved = []
        self._wrap(fits_mod, "read_fits_image", "read")
        self._wrap(det_mod, "_as_frame", "bin")
        self._wrap(det_mod, "estimate_background", "background")
        self._wrap(det_mod, "smooth121", "filter")
        self._wrap(det_mod, "_segment", "segmentation")
        self._wrap(det_mod, "_screen_artefacts", "artefacts")
        self._wrap(det_mod, "_measure_round", "centroids")
        self._wrap(det_mod, "_measure_elongated", "centroids")
        self._wrap(det_mod, "detect_stars", "rest", total=True)

    def _wrap(self, mod, name, stage, total=False):
        fn = getattr(mod, name)
        self._saved.append((mod, name, fn))

        def timed(*a, **k):
            before = sum(self.ms.values())
            t0 = time.process_time()
            try:
                return fn(*a, **k)
            finally:
                dt = 1e3 * (time.process_time() - t0)
                # the total's own share is what its stages did not take
                self.ms[stage] += dt - (sum(self.ms.values()) - before if total else 0.0)

        setattr(mod, name, timed)

    def restore(self):
        for mod, name, fn in reversed(self._saved):
            setattr(mod, name, fn)


def _fmt(values) -> str:
    v = np.asarray(values, float)
    return f"{np.median(v):7.1f} [{v.min():6.1f}-{v.max():6.1f}]"


def stage_table(files, repeats: int) -> dict:
    """Per stage, the CPU ms of each frame and repeat."""
    from dzc.detection import detect as det_mod
    from dzc.io import fits as fits_mod
    from dzc.io.load import _frame_buffer  # the reused frame buffer, as load_cycle reads

    out = {s: [] for s in STAGES}
    clock = _StageClock()
    try:
        for _ in range(repeats):
            for f in files:
                clock.ms = {s: 0.0 for s in STAGES}
                det_mod.detect_stars(fits_mod.read_fits_image(f, out=_frame_buffer, keep_integers=True).data)
                for s in STAGES:
                    out[s].append(clock.ms[s])
    finally:
        clock.restore()
    return out


def cycle_times(manifest: str, repeats: int, workers: list[int]) -> tuple[dict, dict]:
    """Wall-clock and CPU ms (all threads) of load_cycle (read + detect of every frame) per number of
    threads, interleaved."""
    from dzc.io.load import WORKERS_ENV, load_cycle

    saved = os.environ.get(WORKERS_ENV)
    out = {w: [] for w in workers}
    cpu = {w: [] for w in workers}
    try:
        for _ in range(repeats):
            for w in workers:
                os.environ[WORKERS_ENV] = str(w)
                t0, c0 = time.perf_counter(), time.process_time()
                load_cycle(manifest)
                out[w].append(1e3 * (time.perf_counter() - t0))
                cpu[w].append(1e3 * (time.process_time() - c0))
    finally:
        if saved is None:
            os.environ.pop(WORKERS_ENV, None)
        else:
            os.environ[WORKERS_ENV] = saved
    return out, cpu


def sep_times(files, repeats: int) -> tuple[list[float], list[float]]:
    """Wall-clock and CPU ms of sep's Background + extract over all frames (already in memory), per repeat."""
    import sep

    from dzc.io.fits import read_fits_image

    frames = [np.ascontiguousarray(read_fits_image(f).data) for f in files]
    out, cpu = [], []
    for _ in range(repeats):
        t0, c0 = time.perf_counter(), time.process_time()
        for d in frames:
            bkg = sep.Background(d)
            sep.extract(d - bkg, 1.5, err=bkg.globalrms)
        out.append(1e3 * (time.perf_counter() - t0))
        cpu.append(1e3 * (time.process_time() - c0))
    return out, cpu


def main(argv: list[str] | None = None) -> int:
    """Print the stage table, the cycle times and sep's; returns 0."""
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("cycle", nargs="?", help="folder with manifest.json and its FITS frames (default: simulate one)")
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--no-sep", action="store_true", help="skip sep")
    args = p.parse_args(argv)
    tmp = None
    folder = args.cycle
    if folder is None:
        from dzc.cli import main as cli_main

        tmp = tempfile.TemporaryDirectory(prefix="dzc-profile-")
        folder = tmp.name
        cli_main(["simulate", folder, "--images", "--seed", "3"])
    files = sorted(glob.glob(os.path.join(folder, "*.fits")))
    manifest = os.path.join(folder, "manifest.json")
    from dzc.io.load import detect_workers

    n_auto = detect_workers(len(files))
    cycle_times(manifest, 1, [1])  # imports, page cache
    print(f"cycle: {len(files)} frames in {folder}; {os.cpu_count()} cores, default threads {n_auto}")
    table = stage_table(files, args.repeats)
    total = np.sum([table[s] for s in STAGES], axis=0)
    print("stage          CPU ms per frame, median [min-max]")
    for s in STAGES:
        print(f"  {s:<12} {_fmt(table[s])}")
    print(f"  {'total':<12} {_fmt(total)}")
    workers = sorted({1, n_auto})
    ct, cc = cycle_times(manifest, args.repeats, workers)
    for w in workers:
        print(f"load_cycle, {w} thread{'s' if w > 1 else ' '}: {_fmt(ct[w])} ms wall, {_fmt(cc[w])} ms CPU per cycle "
              "(read + detect)")
    if not args.no_sep:
        try:
            st, sc = sep_times(files, args.repeats)
        except ImportError:
            print("sep is not installed: no comparison")
        else:
            print(f"sep Background + extract:  {_fmt(st)} ms wall, {_fmt(sc)} ms CPU per cycle (frames in memory)")
            print(f"ratio ours / sep, wall (medians): 1 thread {np.median(ct[1]) / np.median(st):.2f}, "
                  f"{n_auto} threads {np.median(ct[n_auto]) / np.median(st):.2f} (target <= 0.2); "
                  f"CPU: {np.median(cc[n_auto]) / np.median(sc):.2f} (the wall ratio on {n_auto} idle cores "
                  f"with perfect scaling would be {np.median(cc[n_auto]) / np.median(sc) / n_auto:.2f})")
    if tmp is not None:
        tmp.cleanup()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
