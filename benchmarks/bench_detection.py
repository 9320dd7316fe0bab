"""Benchmark: dzc.detection.detect_stars against sep on rendered 4096 x 4096 frames.

Run ``.venv/bin/python benchmarks/bench_detection.py`` (or call ``main(argv)``).

Both detectors get the same float32 frames; sep runs with its defaults as
``sep.Background(data)`` + ``sep.extract(data - bkg, 1.5, err=bkg.globalrms)``
and its ``x, y`` are used as centroids (0-based, pixel centres at integers: the
same convention as ours, x = column, y = row).  Timings are interleaved
(ours, sep, ours, sep, ...) so machine load affects both alike.  Centroid
errors are radial, against the rendered truth, for stars matched within 1 px;
the SNR >= 50 subset is chosen by the *true* PSF SNR of the rendered star
(the same stars for both detectors), saturated stars excluded.  Peak memory is
``ru_maxrss`` of a fresh child process that renders and detects 16 frames one
at a time.
"""

from __future__ import annotations

import argparse
import os
import resource
import subprocess
import sys
import time

import numpy as np

try:  # run from a checkout without installing
    import dzc  # noqa: F401
except ImportError:  # pragma: no cover
    sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "src"))

from scipy.spatial import cKDTree

from dzc.detection import detect_stars
from dzc.simulate.render import magnitude_to_electrons, render_frame

SKY_E = 1000.0
READ_NOISE_E = 10.0
PSF_SIGMA_PX = 1.7


def _make_frame(rng: np.random.Generator, size_px: int, n_stars: int, hot: int, cosmic: int):
    xy = rng.uniform(8, size_px - 8, (n_stars, 2))
    mag = rng.uniform(4.0, 11.0, n_stars)
    flux_e = magnitude_to_electrons(mag)
    grad = tuple(rng.uniform(-0.1, 0.1, 2))
    fr = render_frame(
        xy, flux_e, width_px=size_px, height_px=size_px, psf_sigma_px=PSF_SIGMA_PX, sky_e=SKY_E,
        read_noise_e=READ_NOISE_E, sky_gradient=grad, hot_pixels=hot, cosmic_rays=cosmic, rng=rng,
    )
    true_snr = flux_e / np.sqrt(flux_e + 4 * np.pi * PSF_SIGMA_PX**2 * (SKY_E + READ_NOISE_E**2))
    return fr.data_adu.astype(np.float32), xy, true_snr


def _sep_detect(data: np.ndarray):
    import sep

    bkg = sep.Background(data)
    return sep.extract(data - bkg, 1.5, err=bkg.globalrms)


def _match_errors(found_xy: np.ndarray, true_xy: np.ndarray, radius_px: float = 1.0):
    """Radial error per true star (NaN if unmatched) and number of unmatched detections."""
    err = np.full(len(true_xy), np.nan)
    if len(found_xy) == 0:
        return err, 0
    d, j = cKDTree(found_xy).query(true_xy)
    ok = d < radius_px
    err[ok] = d[ok]
    d2, _ = cKDTree(true_xy).query(found_xy)
    return err, int((d2 >= radius_px).sum())


def _rms(a: np.ndarray) -> float:
    a = a[np.isfinite(a)]
    return float(np.sqrt(np.mean(a**2))) if a.size else float("nan")


def _memory_child(n_frames: int, size_px: int, n_stars: int, hot: int, cosmic: int, seed: int) -> None:
    import tracemalloc

    rng = np.random.default_rng(seed)
    base_kib = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    n_det = 0
    det_peak_b = 0
    tracemalloc.start()
    for _ in range(n_frames):
        data, _, _ = _make_frame(rng, size_px, n_stars, hot, cosmic)
        tracemalloc.reset_peak()
        before_b = tracemalloc.get_traced_memory()[0]
        n_det += len(detect_stars(data))
        det_peak_b = max(det_peak_b, tracemalloc.get_traced_memory()[1] - before_b)
        del data
    tracemalloc.stop()
    peak_kib = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    print(f"MEMORY {base_kib} {peak_kib} {n_det} {det_peak_b}")


def _run_memory_child(args) -> str:
    """Peak RSS of a fresh child process (started before this process holds any frame,
    since Linux children inherit the parent's high-water mark)."""
    child = subprocess.run(
        [sys.executable, os.path.abspath(__file__), "--memory-child", "--memory-frames", str(args.memory_frames),
         "--size", str(args.size), "--stars", str(args.stars), "--hot", str(args.hot), "--cosmic", str(args.cosmic)],
        capture_output=True, text=True, check=False, env={**os.environ, "PYTHONPATH": os.pathsep.join(sys.path)},
    )
    line = [ln for ln in child.stdout.splitlines() if ln.startswith("MEMORY")]
    if not line:
        tail = child.stderr.strip().splitlines()[-1:] if child.stderr else [f"exit {child.returncode}"]
        return f"\nmemory child failed: {tail}"
    base_kib, peak_kib, n_det, det_b = (int(v) for v in line[0].split()[1:])
    frame_mib = args.size * args.size * 4 / 2**20
    return (
        f"\npeak memory (ru_maxrss), {args.memory_frames} frames rendered + detected one at a time: "
        f"{peak_kib / 1024:.0f} MiB (at start of the child {base_kib / 1024:.0f} MiB; one float32 frame = "
        f"{frame_mib:.0f} MiB; the renderer's temporaries dominate; {n_det} detections)\n"
        f"detect_stars working memory beyond its input frame (tracemalloc peak): {det_b / 2**20:.0f} MiB"
    )


def main(argv: list[str] | None = None) -> int:
    """Run the benchmark and print the figures; returns 0."""
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--frames", type=int, default=6)
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--size", type=int, default=4096, help="frame side in pixels")
    p.add_argument("--stars", type=int, default=40)
    p.add_argument("--hot", type=int, default=200, help="hot pixels per frame")
    p.add_argument("--cosmic", type=int, default=30, help="cosmic rays per frame")
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--memory-frames", type=int, default=16)
    p.add_argument("--memory-child", action="store_true", help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    if args.memory_child:
        _memory_child(args.memory_frames, args.size, args.stars, args.hot, args.cosmic, args.seed)
        return 0
    try:
        import sep  # noqa: F401
    except ImportError:
        print("sep is not installed (pip install sep); nothing to compare against")
        return 1

    memory_line = _run_memory_child(args) if args.memory_frames > 0 else ""
    rng = np.random.default_rng(args.seed)
    print(f"rendering {args.frames} frames {args.size}x{args.size}, {args.stars} stars (mag 4-11), "
          f"{args.hot} hot pixels, {args.cosmic} cosmic rays, sky gradient ...")
    frames = [_make_frame(rng, args.size, args.stars, args.hot, args.cosmic) for _ in range(args.frames)]
    detect_stars(frames[0][0])  # warm-up (imports, BLAS threads)
    _sep_detect(frames[0][0])

    t_ours, t_sep = [], []
    err_ours, err_sep, snr_true, sat_true = [], [], [], []
    n_false_ours = n_false_sep = n_det_ours = n_det_sep = 0
    print(f"\n{'frame':>5} | {'ours median [min, max] ms':>28} | {'sep median [min, max] ms':>28} | ratio | N ours / sep")
    for k, (data, xy, snr) in enumerate(frames):
        to, ts = [], []
        for _ in range(args.repeats):
            t0 = time.perf_counter()
            det = detect_stars(data)
            t1 = time.perf_counter()
            obj = _sep_detect(data)
            t2 = time.perf_counter()
            to.append(t1 - t0)
            ts.append(t2 - t1)
        to_ms, ts_ms = 1e3 * np.array(to), 1e3 * np.array(ts)
        t_ours.extend(to_ms)
        t_sep.extend(ts_ms)
        print(
            f"{k:>5} | {np.median(to_ms):8.1f} [{to_ms.min():7.1f}, {to_ms.max():7.1f}]    | "
            f"{np.median(ts_ms):8.1f} [{ts_ms.min():7.1f}, {ts_ms.max():7.1f}]    | "
            f"{np.median(ts_ms) / np.median(to_ms):5.2f} | {len(det)} / {len(obj)}"
        )
        e_o, f_o = _match_errors(det.xy_px, xy)
        e_s, f_s = _match_errors(np.column_stack([obj["x"], obj["y"]]), xy)
        # truth stars that saturate: the peak pixel of the rendered star is at the clip level
        ix = np.clip(np.rint(xy[:, 0]).astype(int), 0, args.size - 1)
        iy = np.clip(np.rint(xy[:, 1]).astype(int), 0, args.size - 1)
        sat_true.append(data[iy, ix] >= 65535)
        err_ours.append(e_o)
        err_sep.append(e_s)
        snr_true.append(snr)
        n_false_ours += f_o
        n_false_sep += f_s
        n_det_ours += len(det)
        n_det_sep += len(obj)
        del det

    t_ours, t_sep = np.array(t_ours), np.array(t_sep)
    print(
        f"\nall runs: ours median {np.median(t_ours):.1f} ms (min {t_ours.min():.1f}, max {t_ours.max():.1f}); "
        f"sep median {np.median(t_sep):.1f} ms (min {t_sep.min():.1f}, max {t_sep.max():.1f})"
    )
    print(f"speed ratio sep / ours (medians): {np.median(t_sep) / np.median(t_ours):.2f}x")

    e_o, e_s = np.concatenate(err_ours), np.concatenate(err_sep)
    snr, sat = np.concatenate(snr_true), np.concatenate(sat_true)
    n_true = len(snr)
    hi = (snr >= 50) & ~sat
    both = np.isfinite(e_o) & np.isfinite(e_s)
    print("\ncentroid error vs truth (radial rms, matched within 1 px):")
    print(f"  true SNR >= 50, unsaturated ({hi.sum()} stars): ours {_rms(e_o[hi]):.4f} px "
          f"(found {np.isfinite(e_o[hi]).sum()}), sep {_rms(e_s[hi]):.4f} px (found {np.isfinite(e_s[hi]).sum()})")
    print(f"  same stars found by both, SNR >= 50 unsat. ({(hi & both).sum()}): ours {_rms(e_o[hi & both]):.4f} px, "
          f"sep {_rms(e_s[hi & both]):.4f} px")
    print(f"  all matched stars: ours {_rms(e_o):.4f} px ({np.isfinite(e_o).sum()}/{n_true} found), "
          f"sep {_rms(e_s):.4f} px ({np.isfinite(e_s).sum()}/{n_true} found)")
    print(f"  same stars found by both ({both.sum()}): ours {_rms(e_o[both]):.4f} px, sep {_rms(e_s[both]):.4f} px")
    print(f"  detections not matching a star: ours {n_false_ours}/{n_det_ours}, sep {n_false_sep}/{n_det_sep} "
          "(sep keeps hot pixels and cosmic rays)")

    print(memory_line)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
