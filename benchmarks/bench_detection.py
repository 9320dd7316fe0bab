"""Benchmark: dzc.detection.detect_stars against sep.extract + sep.winpos on every PSF family.

Run ``.venv/bin/python benchmarks/bench_detection.py`` (or ``dzc bench detect``).

Frames: 4096 x 4096 uint16 from the independent renderer ``tests/psf_families.py``
(analytic Gaussian / Moffat / elliptical / comatic profiles on an oversampled
grid, Earth-rotation trails, saturated cores, 2x2 binning; sky gradient,
Poisson + read noise, hot pixels, cosmic rays, a bright star with a halo) at
the star positions of a simulated cycle frame, so each frame can also be
identified against the catalog.

sep, as its users run it: ``sep.Background(data)``, ``sep.extract(data - bkg,
1.5, err=bkg.globalrms)``, ``sep.flux_radius`` (half-light radius) and
``sep.winpos(data - bkg, x, y, 2 / 2.35 * r_half)``; sep's coordinates are
0-based with pixel centres at integers, like ours.  Ours: ``detect_stars(data)``
with its defaults (``saturation_adu`` where the frame saturates below 65535).
Both get the same float32 frame; timings are interleaved (ours, sep, ours,
...) so machine load affects both alike.

Accuracy (per family, over all its frames): completeness = true stars with a
detection within the match radius (1 px, or the PSF sigma for wide Gaussian
PSFs); centroid rms = radial rms over the unsaturated stars of true SNR >= 50
(the same stars for both; comatic frames after removing each frame's mean
offset, which the plate fit absorbs: the truth is the PSF's light barycentre);
CRLB = the Cramer-Rao bound of those stars (the best any centroider can do);
ids = stars identified by ``identify_frame`` from our detections, right / wrong.
"""

from __future__ import annotations

import argparse
import os
import sys
import time

# one thread for numpy's BLAS, as sep runs on one core (set before numpy is imported)
for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import numpy as np  # noqa: E402

_HERE = os.path.dirname(os.path.abspath(__file__))
try:  # run from a checkout without installing
    import dzc  # noqa: F401
except ImportError:  # pragma: no cover
    sys.path.insert(0, os.path.join(_HERE, "..", "src"))
sys.path.insert(0, os.path.join(_HERE, "..", "tests"))

from scipy.spatial import cKDTree  # noqa: E402

from dzc.detection import detect_stars  # noqa: E402
from psf_families import sep_winpos  # noqa: E402

SHAPE = (4096, 4096)


def _errors(xy_found, fr, radius_px, remove_mean):
    err = np.full(fr.true_xy_px.shape, np.nan)
    if len(xy_found):
        d, j = cKDTree(xy_found).query(fr.true_xy_px)
        ok = d < radius_px
        err[ok] = xy_found[j[ok]] - fr.true_xy_px[ok]
        if remove_mean:
            err -= np.nanmean(err[(fr.true_snr >= 50) & ok], axis=0)
    return err


def _identify(sim, det):
    """(right, wrong, n_true) ids from our detections of a simulated frame."""
    from dzc.astrometry import instant_from_iso
    from dzc.catalog import load_catalog
    from dzc.identification import field_stars, identify_frame

    frame = sim.frames[0]
    fld = field_stars(load_catalog(sim.spec.catalog), sim.camera, instant_from_iso(frame.time_utc), sim.manifest_site,
                      mag_limit=sim.spec.mag_limit)
    real = frame.true_id > 0
    truth = {int(i): xy for i, xy in zip(frame.true_id[real], frame.true_xy_px[real])}
    sol = identify_frame(det.xy_px, fld, SHAPE, det_flux=det.flux, det_err_px=det.xy_err_px)
    if not sol:
        return 0, 0, len(truth)
    ok = [int(i) in truth and np.hypot(*(xy - truth[int(i)])) < 2.0 for i, xy in zip(sol.ids, det.xy_px[sol.det_index])]
    return int(np.sum(ok)), int(len(ok) - np.sum(ok)), len(truth)


def _time_pair(data, kw, repeats, clock):
    """Interleaved runs of ours and sep on one frame; (det, sep_xy, our ms, sep ms)."""
    to, ts = [], []
    det = sxy = None
    for _ in range(repeats):
        t0 = clock()
        det = detect_stars(data, **kw)
        t1 = clock()
        sxy = sep_winpos(data)
        t2 = clock()
        to.append(1e3 * (t1 - t0))
        ts.append(1e3 * (t2 - t1))
    return det, sxy, to, ts


def run_family(fam, n_frames: int, repeats: int, seed: int, clock=time.process_time) -> dict:
    """Render, time and score ``n_frames`` frames of one family."""
    from psf_families import family_truth, render_family_frame

    kw = {} if fam.saturation_adu == 65535.0 else {"saturation_adu": fam.saturation_adu}
    radius = max(1.0, fam.sigma_px) if fam.profile == "gauss" else 1.0
    acc = dict(to=[], ts=[], eo=[], es=[], hi=[], crlb=[], right=0, wrong=0, n_true=0, false_o=0, n_o=0, n_s=0)
    for k in range(n_frames):
        sim, xy, mag, trail = family_truth(fam, seed + k)
        fr = render_family_frame(fam, xy, mag, trail, SHAPE, seed + k)
        data = fr.data_adu.astype(np.float32)
        det, sxy, to, ts = _time_pair(data, kw, repeats, clock)
        acc["to"] += to
        acc["ts"] += ts
        acc["eo"].append(_errors(det.xy_px, fr, radius, fam.profile == "coma"))
        acc["es"].append(_errors(sxy, fr, radius, fam.profile == "coma"))
        acc["hi"].append((fr.true_snr >= 50) & ~fr.saturated)
        acc["crlb"].append(fr.crlb_px)
        right, wrong, n_true = _identify(sim, det)
        acc["right"] += right
        acc["wrong"] += wrong
        acc["n_true"] += n_true
        d_star = cKDTree(fr.true_xy_px).query(det.xy_px)[0] if len(det) else np.zeros(0)
        d_halo = np.hypot(*(det.xy_px - fr.halo_xy_px[0]).T) if len(det) else np.zeros(0)
        acc["false_o"] += int(np.sum((d_star > 2 * radius) & (d_halo > 2.0)))
        acc["n_o"] += len(det)
        acc["n_s"] += len(sxy)
    return acc


def _rms(err, mask):
    e = err[mask & np.isfinite(err[:, 0])]
    return float(np.sqrt(np.mean(np.sum(e**2, axis=1)))) if len(e) else float("nan")


def _row(name, acc) -> str:
    eo, es = np.vstack(acc["eo"]), np.vstack(acc["es"])
    hi, crlb = np.concatenate(acc["hi"]), np.concatenate(acc["crlb"])
    to, ts = np.array(acc["to"]), np.array(acc["ts"])
    comp_o, comp_s = np.isfinite(eo[:, 0]).mean(), np.isfinite(es[:, 0]).mean()
    bound = float(np.sqrt(np.nanmean(crlb[hi] ** 2)))
    return (f"{name:<11} {np.median(to):6.0f} [{to.min():4.0f}-{to.max():4.0f}] {np.median(ts):6.0f} [{ts.min():4.0f}-{ts.max():4.0f}]"
            f" {np.median(ts) / np.median(to):5.2f}x | {comp_o:5.3f} {comp_s:5.3f} | {_rms(eo, hi):6.4f} {_rms(es, hi):6.4f}"
            f" {bound:6.4f} | {acc['right']:3d}/{acc['n_true']:<3d} {acc['wrong']:2d} | {acc['false_o']:3d}/{acc['n_o']:<4d} {acc['n_s']:5d}")


def main(argv: list[str] | None = None) -> int:
    """Run the benchmark and print the figures; returns 0 (1 when sep is missing)."""
    from psf_families import FAMILIES

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--frames", type=int, default=2, help="frames per family")
    p.add_argument("--repeats", type=int, default=3, help="timed runs per frame")
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--families", nargs="*", default=None, help="subset of: " + " ".join(f.name for f in FAMILIES))
    p.add_argument("--wall", action="store_true", help="wall-clock times (default: CPU time of this process, "
                   "robust to other jobs on a shared machine; both run on one thread)")
    args = p.parse_args(argv)
    try:
        import sep  # noqa: F401
    except ImportError:
        print("sep is not installed (pip install sep); nothing to compare against")
        return 1
    fams = [f for f in FAMILIES if args.families is None or f.name in args.families]
    clock = time.perf_counter if args.wall else time.process_time
    print(f"detect: {len(fams)} PSF families, {args.frames} frames each of {SHAPE[1]}x{SHAPE[0]}, {args.repeats} timed runs "
          f"per frame; BLAS threads {os.environ.get('OMP_NUM_THREADS')}, {os.cpu_count()} cores")
    print(f"time: {'wall-clock' if args.wall else 'CPU'} ms per frame, median [min-max]; ratio = sep/ours (medians); "
          "completeness; centroid rms (px) at true SNR >= 50 "
          "unsaturated, CRLB = Cramer-Rao bound; ids right/true and wrong (ours); false = our detections on no star "
          "(bright halo star excluded) / all; sep N (sep keeps hot pixels and cosmic rays)")
    print(f"{'family':<11} {'ours ms':>17} {'sep+winpos ms':>17} {'ratio':>6} | {'compl':>5} {'sep':>5} | "
          f"{'rms':>6} {'sep':>6} {'CRLB':>6} | {'ids':>7} {'wr':>2} | {'false':>8} {'sep N':>5}")
    detect_stars(np.random.default_rng(0).normal(100, 5, (512, 512)).astype(np.float32))  # warm-up
    for fam in fams:
        print(_row(fam.name, run_family(fam, args.frames, args.repeats, args.seed, clock)), flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
