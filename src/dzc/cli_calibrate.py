"""``dzc calibrate MANIFEST... -o camera-distortion.json``: one lens distortion from a night's cycles.

Registered by :mod:`dzc.cli`; the work is :func:`dzc.calibration.calibrate_distortion`.
"""

from __future__ import annotations

import argparse
import sys

CALIBRATE_EPILOG = """\
examples:
  dzc calibrate night/cycle-*.json -o camera-distortion.json
  dzc calibrate night/*.json -o camera-distortion.toml      TOML instead of JSON
then in each manifest (or the instrument profile's [camera]):
  "camera": {..., "distortion": "camera-distortion.json"}   (relative to the manifest)
"""


def add_distortion_commands(sub, simulate) -> None:
    """The ``calibrate`` sub-command, and ``--distortion`` / ``--distortion-corner`` of ``simulate``."""
    simulate.add_argument("--distortion", type=float, nargs="+", metavar="K", default=(),
                          help="lens distortion K1 K2 [P1 P2] (Brown-Conrady, docs/conventions.md)")
    simulate.add_argument("--distortion-corner", type=float, default=0.0, metavar="PX",
                          help="or: a radial distortion moving the farthest corner by PX pixels (outward > 0)")
    c = sub.add_parser("calibrate", help="fit the lens distortion of a night's cycles and store it for later solves",
                       epilog=CALIBRATE_EPILOG, formatter_class=argparse.RawDescriptionHelpFormatter,
                       description="Identify every cycle, fit one Brown-Conrady distortion (k1, k2, p1, p2 about "
                                   "the principal point) to the stars of all their frames, keep the significant "
                                   "terms and write them with their sigmas.")
    c.add_argument("manifests", nargs="+", metavar="MANIFEST")
    c.add_argument("-o", "--output", metavar="FILE", default="camera-distortion.json",
                   help="where to write (.json, or .toml); default camera-distortion.json")


def run_calibrate(args) -> int:
    """Fit, print one summary line per term, write the file. 0 when written (a lens without significant
    distortion gets a file of zeros, and says so), 1 when no cycle could be used."""
    from .calibration import calibrate_distortion
    from .io.distortion import write_distortion_file

    cal = calibrate_distortion(args.manifests, progress=lambda note: print(note, file=sys.stderr))
    for manifest, why in cal.skipped:
        print(f"skipped {manifest}: {why}", file=sys.stderr)
    if not cal.used:
        print(f"dzc calibrate: no cycle could be used ({cal.fit.reason})", file=sys.stderr)
        return 1
    fit = cal.fit
    print(f"{len(cal.used)} cycle(s), {fit.n_frames} frames, {fit.n_stars} stars")
    print(fit.summary())
    for name in ("k1", "k2", "p1", "p2"):
        if name in fit.values:
            mark = "kept" if name in fit.kept else "not significant"
            print(f"  {name} = {fit.values[name]:+.6g} +- {fit.sigmas[name]:.3g}  ({mark})")
    path = write_distortion_file(args.output, cal.document())
    print(f"wrote {path}")
    return 0
