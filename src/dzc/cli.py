"""Command line: ``dzc solve``, ``dzc simulate``, ``dzc demo``, ``dzc bench``.

Thin: parses arguments, calls the library, prints. Errors are one line on
stderr and exit status 2.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

EXIT_BAD_INPUT = 2
EXIT_SOME_FAILED = 1

TOP_EPILOG = """examples:
  dzc demo                                       solve a bundled simulated cycle, print the result
  dzc simulate sim/ && dzc solve sim/manifest.json
  dzc solve night/ --out results/                every manifest in night/, with a report each
  dzc bench                                      speed and memory figures
run 'dzc COMMAND --help' for the options of each command
"""

SOLVE_EPILOG = """examples:
  dzc solve cycle/manifest.json                 readable summary, common-star mode
  dzc solve cycle/manifest.json --json > r.json one JSON document on stdout
  dzc solve cycle/manifest.json --mode independent
  dzc solve cycle/manifest.json --out results/
"""

SIMULATE_EPILOG = """examples:
  dzc simulate sim/                              a level 16-frame cycle near Xi'an
  dzc simulate sim/ --lat -33.9 --lon 18.4 --tilt 10 --false 0.3 --missing 0.2
  dzc simulate sim/ --principal-offset 30 -20 --collimation 60 0 --seed 7
"""

REPORT_EPILOG = """examples:
  dzc solve cycle/manifest.json --out results/ --no-report
  dzc report results/              writes results/report.html and results/plots/*.png
"""

BENCH_EPILOG = """examples:
  dzc bench                 all benchmarks (catalog, identify, cycle, memory)
  dzc bench identify cycle  only those
"""


class CliError(Exception):
    """An error to print as one line and exit with status 2."""


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="dzc", description="Processing toolkit for digital zenith cameras (DZC).",
                                epilog=TOP_EPILOG, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = p.add_subparsers(dest="command", metavar="COMMAND")

    s = sub.add_parser("solve", help="identify the stars of one or more cycles", epilog=SOLVE_EPILOG,
                       formatter_class=argparse.RawDescriptionHelpFormatter,
                       description="Identify every star of a positioning cycle given by a manifest, and compute the "
                                   "station: astronomical latitude and longitude, deflection of the vertical.")
    s.add_argument("manifests", nargs="+", metavar="MANIFEST", help="cycle manifest (JSON or TOML) or a folder of them")
    s.add_argument("--json", action="store_true", help="print one JSON document on stdout")
    s.add_argument("--mode", choices=("common", "independent"), default="common",
                   help="common: anchors + common-star prediction (default); independent: every frame on its own")
    s.add_argument("--out", metavar="DIR", help="write result.json, station.json, frames/*.csv, wcs/*.wcs and "
                                                "report.html into DIR (one subfolder per cycle for several)")
    s.add_argument("--no-report", action="store_true", help="with --out: skip report.html and its plots")
    s.add_argument("--quiet", action="store_true", help="no progress output")
    s.add_argument("--verbose", action="store_true", help="log each frame to stderr")

    m = sub.add_parser("simulate", help="write a synthetic cycle (manifest, star lists, truth)",
                       epilog=SIMULATE_EPILOG, formatter_class=argparse.RawDescriptionHelpFormatter,
                       description="Simulate a 16-frame DZC cycle with known truth.")
    m.add_argument("out", metavar="DIR")
    m.add_argument("--lat", type=float, default=34.25, help="astronomical latitude, deg (default 34.25)")
    m.add_argument("--lon", type=float, default=108.95, help="astronomical longitude, deg east (default 108.95)")
    m.add_argument("--height", type=float, default=420.0, help="height, m")
    m.add_argument("--start", default="2025-11-15T13:00:00", help="UTC of the first frame (ISO 8601)")
    m.add_argument("--frames", type=int, default=16)
    m.add_argument("--interval", type=float, default=50.0, help="seconds between frames")
    m.add_argument("--deflection", type=float, nargs=2, default=(3.0, -5.0), metavar=("XI", "ETA"),
                   help="deflection of the vertical, arcsec")
    m.add_argument("--tilt", type=float, default=0.0, help="levelling error of each frame up to this, arcsec")
    m.add_argument("--principal-offset", type=float, nargs=2, default=(0.0, 0.0), metavar=("DX", "DY"))
    m.add_argument("--collimation", type=float, nargs=2, default=(0.0, 0.0), metavar=("CX", "CY"), help="arcsec")
    m.add_argument("--incl-zero", type=float, nargs=2, default=(0.0, 0.0), metavar=("M0", "N0"), help="arcsec")
    m.add_argument("--incl-noise", type=float, default=0.0, help="inclinometer reading noise, arcsec")
    m.add_argument("--noise", type=float, default=0.1, help="centroid noise, px")
    m.add_argument("--false", type=float, default=0.0, help="fraction of false detections")
    m.add_argument("--missing", type=float, default=0.0, help="fraction of catalog stars not detected")
    m.add_argument("--focal-error", type=float, default=0.0, help="fractional error of the written focal length")
    m.add_argument("--rotation-error", type=float, default=0.0, help="max error of written rotation angles, deg")
    m.add_argument("--parity", type=int, choices=(1, -1), default=1)
    m.add_argument("--mag-limit", type=float, default=10.5)
    m.add_argument("--catalog", default="hip2", choices=("hip2", "gaia-dr3"))
    m.add_argument("--seed", type=int, default=0)
    m.add_argument("--images", action="store_true", help="also render 16-bit FITS frames and point the manifest at them")

    r = sub.add_parser("report", help="(re)build DIR/report.html from DIR/result.json", epilog=REPORT_EPILOG,
                       formatter_class=argparse.RawDescriptionHelpFormatter,
                       description="Draw the plots and write report.html of a solved cycle's output folder.")
    r.add_argument("folder", metavar="DIR", help="a folder written by 'dzc solve --out DIR'")

    sub.add_parser("demo", help="solve a bundled simulated cycle (star lists, then rendered FITS frames), "
                                "print the results and write reports into demo-out/")

    b = sub.add_parser("bench", help="measure speed and memory", epilog=BENCH_EPILOG,
                       formatter_class=argparse.RawDescriptionHelpFormatter)
    b.add_argument("which", nargs="*", default=[], help="catalog, identify, cycle, memory, detect (default: all but detect)")
    b.add_argument("--repeats", type=int, default=7)
    return p


def main(argv: list[str] | None = None) -> int:
    parser = _parser()
    args = parser.parse_args(argv)
    if args.command is None:
        parser.print_help()
        return EXIT_BAD_INPUT
    try:
        if args.command == "solve":
            return _solve(args)
        if args.command == "simulate":
            return _simulate(args)
        if args.command == "demo":
            return _demo()
        if args.command == "report":
            return _report(args)
        if args.command == "bench":
            from .bench import run_benchmarks

            return run_benchmarks(args.which, repeats=args.repeats)
    except CliError as exc:
        print(f"dzc: error: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except ValueError as exc:  # InputError and the library's own ValueError subclasses
        print(f"dzc: error: {str(exc).splitlines()[0] if str(exc) else exc.__class__.__name__}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except BrokenPipeError:  # stdout closed early (| head): not an error of ours
        sys.stderr.close()
        return 0
    except KeyboardInterrupt:
        print("dzc: interrupted", file=sys.stderr)
        return 130
    parser.error(f"unknown command {args.command}")
    return EXIT_BAD_INPUT


def _manifest_paths(items: list[str]) -> list[Path]:
    out = []
    for item in items:
        p = Path(item)
        if p.is_dir():
            found = sorted(list(p.glob("*/manifest.json")) + list(p.glob("*.json")) + list(p.glob("*.toml")))
            found = [f for f in found if f.name not in ("truth.json", "result.json")]
            if not found:
                raise CliError(f"{p}: folder holds no manifest")
            out.extend(found)
        else:
            out.append(p)
    return out


def solve_manifest(path: Path, mode: str, compare: bool = False, progress=None):
    """Load and solve one manifest; returns (cycle, result, document).

    With ``compare`` the cycle is also solved in the other mode and its counts
    stored under ``doc["comparison"]`` (for the report's side-by-side table).
    """
    from .catalog import load_catalog
    from .cycle import solve_cycle
    from .io.load import load_cycle
    from .io.results import cycle_document
    from .positioning import position_cycle

    t0 = time.perf_counter()
    cycle, _manifest, io_stats = load_cycle(path, progress=progress)
    load_catalog(cycle.catalog)  # warm: catalog loading is not identification time
    load_ms = (time.perf_counter() - t0) * 1000
    result = solve_cycle(cycle, mode)
    extra = {"load_ms": load_ms}
    if io_stats.get("n_images"):
        extra["detect_ms"] = io_stats["detect_ms"]
    t1 = time.perf_counter()
    station = position_cycle(cycle, result)
    extra["position_ms"] = (time.perf_counter() - t1) * 1000
    doc = cycle_document(cycle, result, extra)
    doc["station"] = station.to_document()  # {"status": "failed", "reason": ...} when it failed
    doc["manifest"] = str(getattr(path, "path", path))
    if compare:
        other = "independent" if mode == "common" else "common"
        doc["comparison"] = {other: solve_cycle(cycle, other).stats}
    return cycle, result, doc


def _log_frames(doc: dict) -> None:
    for fr in doc["frames"]:
        s = fr["stats"]
        n_id = sum(1 for x in fr["stars"] if x["id"] is not None)
        what = (f"{n_id} stars ({s.get('n_common', 0)} common, {s.get('n_new', 0)} new, from frame {fr['anchor']})"
                if fr.get("anchor") else f"{n_id} stars on its own")
        note = fr.get("reason") or s.get("fallback_reason")
        print(f"dzc: {Path(doc['manifest']).name} frame {fr['position']}: {fr['status']}, {what}"
              f"{'; ' + note if note else ''}", file=sys.stderr)


def _solve(args) -> int:
    from .io.errors import InputError
    from .progress import Progress

    paths = _manifest_paths(args.manifests)
    docs, failures = [], []
    show = None if not args.quiet else False
    for path in paths:
        bar = Progress(1, f"{path.parent.name or path.name}", enabled=show)
        try:
            from .io.manifest import load_manifest

            manifest = load_manifest(path)
            bar = Progress(len(manifest.frames), f"{path.parent.name or path.name}", enabled=show)
            cycle, result, doc = solve_manifest(manifest, args.mode, compare=bool(args.out), progress=bar.advance)
            doc["manifest"] = str(path)
        except (InputError, ValueError) as exc:
            bar.close()
            if len(paths) == 1:
                raise
            msg = str(exc).splitlines()[0]
            print(f"dzc: error: {msg}", file=sys.stderr)
            failures.append((path, msg))
            continue
        except Exception as exc:  # a bug of ours: one cycle must not stop the night's others
            bar.close()
            if len(paths) == 1:
                raise
            msg = f"{path}: internal error {exc.__class__.__name__}: {str(exc).splitlines()[0] if str(exc) else ''}"
            print(f"dzc: error: {msg}", file=sys.stderr)
            failures.append((path, msg))
            continue
        bar.close()
        docs.append(doc)
        if args.verbose:
            _log_frames(doc)
        if args.out:
            from .io.output import write_outputs

            out = Path(args.out) if len(paths) == 1 else Path(args.out) / _cycle_folder_name(path, paths)
            write_outputs(out, cycle, result, doc, station_doc=doc.get("station"))
            if not args.no_report:
                from .report import write_report

                write_report(out, doc)
        if not args.json:
            print(format_summary(doc, cycle))
            if len(paths) > 1:
                print()
    if args.json:
        print(json.dumps(docs[0] if len(paths) == 1 else {"cycles": docs, "failed": [
            {"manifest": str(p), "error": m} for p, m in failures]}, indent=1))
    elif len(paths) > 1:
        print(format_cycles_table(docs, failures))
    n_failed_frames = sum(f["status"] != "identified" for d in docs for f in d["frames"])
    return EXIT_SOME_FAILED if failures or n_failed_frames else 0


def _cycle_folder_name(path: Path, paths: list[Path]) -> str:
    """A distinct output folder per manifest: its folder name, or its file stem when folders repeat."""
    parents = [p.parent.name for p in paths]
    return path.parent.name if parents.count(path.parent.name) == 1 and path.parent.name else path.stem


def format_cycles_table(docs: list[dict], failures: list[tuple[Path, str]]) -> str:
    """Summary of several cycles, one line each; failed manifests with their error."""
    lines = [f"{'cycle':<40} {'frames':>7} {'stars':>6} {'common':>6} {'new':>5} {'ms':>7}  status"]
    for d in docs:
        st = d["stats"]
        ok = st["n_frames_identified"] == st["n_frames"]
        lines.append(f"{d['manifest'][-40:]:<40} {st['n_frames_identified']:>3}/{st['n_frames']:<3} "
                     f"{st['n_identified_stars']:>6} {st['n_common']:>6} {st['n_new']:>5} {st['identify_ms']:>7.1f}  "
                     f"{'ok' if ok else 'some frames failed'}")
    for p, msg in failures:
        lines.append(f"{str(p)[-40:]:<40} {'-':>7} {'-':>6} {'-':>6} {'-':>5} {'-':>7}  failed: {msg}")
    lines.append(f"{len(docs)} cycle(s) solved, {len(failures)} failed")
    return "\n".join(lines)


def format_summary(doc: dict, cycle=None) -> str:
    """A readable summary of a solved cycle."""
    st = doc["stats"]
    lines = [f"{doc.get('manifest', 'cycle')}: mode {doc['mode']}, anchors {doc['anchors']}"
             f"{' (chosen)' if doc.get('anchors_chosen') else ''}",
             f"{'pos':>3} {'status':<10} {'det':>4} {'id':>4} {'common':>6} {'new':>4} {'from':>4} "
             f"{'res.max':>7} {'rms':>5} {'azimuth':>9} {'tri.cmp':>7}  note"]
    for fr in doc["frames"]:
        s = fr["stats"]
        n_det = len(fr["stars"])
        n_id = sum(1 for x in fr["stars"] if x["id"] is not None)
        common = s.get("n_common", "")
        new = s.get("n_new", "")
        if fr.get("anchor") is None and fr["status"] == "identified" and doc["mode"] == "common" and "fallback_reason" not in s:
            common, new = "anchor", ""
        res = s.get("common_residual_max_px")
        note = fr.get("reason") or s.get("fallback_reason") or s.get("note") or ""
        az = fr.get("azimuth_deg")
        lines.append(
            f"{fr['position']:>3} {fr['status']:<10} {n_det:>4} {n_id:>4} {str(common):>6} {str(new):>4} "
            f"{str(fr.get('anchor') or ''):>4} {'' if res is None else f'{res:.2f}':>7} "
            f"{'' if s.get('rms_px') is None else format(s['rms_px'], '.2f'):>5} "
            f"{'' if az is None else f'{az:.3f}':>9} {s.get('triangle_comparisons', 0):>7}  {note}")
    lines.append(
        f"identified {st['n_frames_identified']}/{st['n_frames']} frames, {st['n_identified_stars']} stars "
        f"({st['n_common']} common, {st['n_new']} new); triangles built {st['triangles_built']}, "
        f"compared {st['triangle_comparisons']}; identification {st['identify_ms']:.1f} ms")
    station = doc.get("station")
    if station and station.get("status") == "ok":
        lines.append(
            f"station: Phi = {_dms(station['lat_deg'])} +- {station['lat_sigma_arcsec']:.3f}\", "
            f"Lambda = {_dms(station['lon_deg'])} +- {station['lon_sigma_arcsec']:.3f}\" "
            f"({station['n_frames']} frames, {station['n_stars']} stars); "
            f"deflection xi = {station['xi_arcsec']:+.3f}\", eta = {station['eta_arcsec']:+.3f}\"")
        if station.get("outliers"):
            lines.append(f"station: outlying frames {station['outliers']} left out of the fit")
    elif station:
        lines.append(f"station: not determined: {station.get('reason')}")
    return "\n".join(lines)


def _dms(deg: float) -> str:
    sign = "-" if deg < 0 else "+"
    a = abs(deg) * 3600.0
    d, rem = divmod(a, 3600.0)
    m, sec = divmod(rem, 60.0)
    return f"{sign}{int(d)}d{int(m):02d}'{sec:06.3f}\""


def _simulate(args) -> int:
    from .simulate import CycleSpec, simulate_cycle, write_cycle

    spec = CycleSpec(
        lat_deg=args.lat, lon_deg=args.lon, height_m=args.height, deflection_arcsec=tuple(args.deflection),
        start_utc=args.start, n_frames=args.frames, interval_s=args.interval, tilt_max_arcsec=args.tilt,
        principal_offset_px=tuple(args.principal_offset), collimation_arcsec=tuple(args.collimation),
        inclinometer_zero_arcsec=tuple(args.incl_zero), inclinometer_noise_arcsec=args.incl_noise,
        centroid_noise_px=args.noise, false_fraction=args.false, missing_fraction=args.missing,
        focal_error_frac=args.focal_error, rotation_error_deg=args.rotation_error, parity=args.parity,
        mag_limit=args.mag_limit, catalog=args.catalog, seed=args.seed,
    )
    if not 0 <= args.false < 1 or not 0 <= args.missing < 1:
        raise CliError("--false and --missing must be fractions in [0, 1)")
    sim = simulate_cycle(spec)
    manifest = write_cycle(sim, args.out)
    if args.images:
        from .progress import Progress
        from .simulate.images import write_images

        bar = Progress(len(sim.frames), "rendering")
        (Path(args.out) / "manifest.json").rename(Path(args.out) / "manifest-stars.json")
        manifest = write_images(sim, args.out, progress=bar.advance)
        bar.close()
        print(f"wrote {len(sim.frames)} FITS frames; the star lists stay in {Path(args.out) / 'manifest-stars.json'}")
    print(f"wrote {manifest} ({len(sim.frames)} frames, truth in {Path(args.out) / 'truth.json'})")
    return 0


def _report(args) -> int:
    from .report import report_from_dir

    folder = Path(args.folder)
    if not (folder / "result.json").is_file():
        raise CliError(f"{folder}: no result.json (run 'dzc solve MANIFEST --out {folder}' first)")
    try:
        path = report_from_dir(folder)
    except (json.JSONDecodeError, KeyError, TypeError) as exc:
        raise CliError(f"{folder / 'result.json'}: not a dzc result ({exc.__class__.__name__}: {exc})") from None
    print(f"wrote {path}")
    return 0


def _demo(out_dir: str = "demo-out", images: bool = True) -> int:
    """Solve the bundled cycle in both modes, then the same sky rendered as FITS frames; write a report."""
    from .io.output import write_outputs
    from .report import write_report

    bundled = Path(__file__).parent / "data" / "demo-cycle"
    manifest = bundled / "manifest.json"
    truth = json.loads((bundled / "truth.json").read_text())
    print(f"demo: the bundled simulated cycle {manifest}")
    solve_manifest(manifest, "independent")  # warm-up: first calls pay for lazy imports
    docs = {}
    for mode in ("independent", "common"):
        cycle, result, doc = solve_manifest(manifest, mode)
        docs[mode] = doc
        print()
        print(format_summary(doc, cycle))
    indep, common = docs["independent"]["stats"], docs["common"]["stats"]
    print()
    print("common stars per frame (like the seed's Table 4):")
    row = [(f["position"], f["stats"].get("n_common")) for f in docs["common"]["frames"]
           if f["stats"].get("n_common") is not None]
    print("  frame  " + " ".join(f"{p:>3}" for p, _ in row))
    print("  common " + " ".join(f"{c:>3}" for _, c in row))
    from .cycle import solve_cycle

    medians = {}
    for mode in ("independent", "common"):  # a fair time: the median of repeated runs
        medians[mode] = float(np.median([solve_cycle(cycle, mode).stats["identify_ms"] for _ in range(7)]))
    print(f"triangle comparisons: independent {indep['triangle_comparisons']}, common {common['triangle_comparisons']} "
          f"({indep['triangle_comparisons'] / max(1, common['triangle_comparisons']):.1f}x fewer); identification "
          f"time (median of 7 runs): independent {medians['independent']:.1f} ms, common {medians['common']:.1f} ms "
          f"({medians['independent'] / max(1e-9, medians['common']):.1f}x faster)")
    station = docs["common"]["station"]
    if station.get("status") == "ok":
        t = truth["station"]
        d_n = (station["lat_deg"] - t["lat_deg"]) * 3600
        d_e = (station["lon_deg"] - t["lon_deg"]) * 3600 * np.cos(np.deg2rad(t["lat_deg"]))
        print(f"station minus the simulation's truth: north {d_n:+.3f}\", east {d_e:+.3f}\" "
              f"(sigmas {station['lat_sigma_arcsec']:.3f}\", {station['east_sigma_arcsec']:.3f}\")")
    out = Path(out_dir)
    doc = docs["common"]
    doc["comparison"] = {"independent": indep}
    write_outputs(out / "star-lists", cycle, result, doc, station_doc=station)
    report = write_report(out / "star-lists", doc)
    print(f"\nreport: {report}")
    if images:
        from .progress import Progress
        from .simulate import CycleSpec, simulate_cycle
        from .simulate.images import ImageSpec, write_images

        spec = CycleSpec(**{k: tuple(v) if isinstance(v, list) else v for k, v in truth["spec"].items()})
        sim = simulate_cycle(spec)
        img_dir = out / "images"
        bar = Progress(len(sim.frames), "demo: rendering 4096x4096 FITS frames")
        img_manifest = write_images(sim, img_dir, ImageSpec(hot_pixels=30, cosmic_rays=8, seed=1), progress=bar.advance)
        bar.close()
        bar = Progress(len(sim.frames), "demo: detecting stars")
        cycle, result, doc = solve_manifest(img_manifest, "common", compare=True, progress=bar.advance)
        bar.close()
        print()
        print(f"demo: the same sky as 16 FITS frames in {img_dir} (hot pixels, cosmic rays, sky gradient)")
        print(format_summary(doc, cycle))
        print(f"detection: {doc['stats']['detect_ms'] / len(cycle.frames):.0f} ms per frame")
        write_outputs(out / "images-result", cycle, result, doc, station_doc=doc.get("station"))
        print(f"report: {write_report(out / 'images-result', doc)}")
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
