"""Command line: ``dzc solve``, ``dzc simulate``, ``dzc demo``, ``dzc bench``.

Thin: parses arguments, calls the library, prints. Errors are one line on
stderr and exit status 2.
"""

from __future__ import annotations

import argparse
import functools
import gc
import json
import os
import sys
from pathlib import Path

import numpy as np

from .cli_calibrate import add_distortion_commands
from .cli_catalog import add_parser as _add_catalog_parser
from .errors import DzcError, SolveError
from .io.errors import OutputError

EXIT_BAD_INPUT = 2
EXIT_INTERNAL = 4
EXIT_SOME_FAILED = 1
EXIT_SUSPECT = 3

EXIT_STATUS_HELP = """exit status:
  0  every cycle solved, every station passed the quality gates
  1  some frames or manifests failed (the other results are good)
  2  bad input (manifest, star list, image) or output that could not be written
  3  some station is suspect: a quality gate fired (reduced chi-square, outlying or second group of
     frames, an offset the turns cannot separate, a deflection beyond the plausible bound, clock
     drift or stuck clock, tilt readings inconsistent, mirrored star lists, a catalog without proper
     motions, a site or clock so far off that the frames were identified without the prior); the first
     line on stderr names the probable cause; --accept-suspect returns 0/1 instead
  4  internal error: dzc itself failed (not the input); the line on stderr says where
"""

TOP_EPILOG = """examples:
  dzc demo                                       solve a bundled simulated cycle, print the result
  dzc simulate sim/ && dzc solve sim/manifest.json
  dzc solve night/ --out results/                every manifest in night/, with a report each
  dzc bench                                      speed and memory figures
run 'dzc COMMAND --help' for the options of each command

""" + EXIT_STATUS_HELP

SOLVE_EPILOG = """examples:
  dzc solve cycle/manifest.json                 readable summary, common-star mode
  dzc solve cycle/manifest.json --json > r.json one JSON document on stdout
  dzc solve cycle/manifest.json --mode independent
  dzc solve cycle/manifest.json --out results/
  dzc solve frames/ --instrument dzc-sim        a folder of FITS frames, cycles found from their headers
  dzc solve night/ --jobs 4 --out results/      several cycles in 4 processes; one result per station-night
  dzc solve archive/*/ --scheduler tcp://head:8786   the cycles on a Dask cluster (see README 'Nights and campaigns')
  dzc solve cycle/manifest.json --accept-suspect  a suspect station does not change the exit status

""" + EXIT_STATUS_HELP

MANIFEST_EPILOG = """examples:
  dzc simulate sim/ --images && dzc manifest sim/ --instrument dzc-sim -o sim/from-headers.json
  dzc manifest night/ --instrument my-camera.toml -o night/cycle.json   cycle-01.json, cycle-02.json, ...
a new cycle starts after a pause longer than the profile's cycles.max_gap_s, when the header's
position does not increase (keywords.position), when the turn angle is not the next of
cycles.turn_sequence_deg, or after cycles.frames_per_cycle frames; see README 'Instrument profiles'
"""

SIMULATE_EPILOG = """examples:
  dzc simulate sim/                              a level 16-frame cycle near Xi'an
  dzc simulate sim/ --lat -33.9 --lon 18.4 --tilt 10 --false 0.3 --missing 0.2
  dzc simulate sim/ --principal-offset 30 -20 --collimation 60 0 --seed 7
  dzc simulate sim/ --distortion-corner 2       a lens distorting by 2 px at the corners
"""

REPORT_EPILOG = """examples:
  dzc solve cycle/manifest.json --out results/ --no-report
  dzc solve cycle/manifest.json --out results/ --report full  the report with every frame's figures
  dzc solve night/ --out results/ --report full  every cycle's report with its per-frame figures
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
    _report_options(s)
    s.add_argument("--quiet", action="store_true", help="no progress output and no frame table: the quality and "
                                                       "station lines of one cycle, the table and nights of several")
    s.add_argument("--verbose", action="store_true", help="log each frame to stderr")
    _campaign_options(s)
    s.add_argument("--accept-suspect", action="store_true",
                   help="exit 0 (or 1) even when a station is suspect (its warnings are still printed and written)")
    s.add_argument("--instrument", metavar="PROFILE", help="instrument profile (TOML, or a shipped name: "
                   f"{_shipped_profile_names()}): MANIFEST may then be a folder of FITS frames, solved cycle by cycle; "
                   "the profile's detection settings underlie a manifest's own")

    mf = sub.add_parser("manifest", help="write cycle manifests from a folder of FITS frames and an instrument profile",
                        epilog=MANIFEST_EPILOG, formatter_class=argparse.RawDescriptionHelpFormatter,
                        description="Read the frames' headers through an instrument profile (time, exposure, turn "
                                    "angle, tilt or a tilt log, site), split the stream into cycles and write one "
                                    "manifest per cycle.")
    mf.add_argument("folder", metavar="FITS_DIR")
    mf.add_argument("--instrument", metavar="PROFILE", required=True,
                    help=f"instrument profile: a TOML file, or a shipped name ({_shipped_profile_names()})")
    mf.add_argument("-o", "--output", metavar="MANIFEST.json", help="where to write (default FITS_DIR/manifest.json); "
                    "several cycles: STEM-01.json, STEM-02.json, ... in time order")
    mf.add_argument("--force", action="store_true", help="overwrite existing manifests of those names")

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
    m.add_argument("--catalog", default="hip2", help="hip2 (default), gaia-dr3 or an imported catalog (dzc catalog list)")
    m.add_argument("--seed", type=int, default=0)
    m.add_argument("--images", action="store_true", help="also render 16-bit FITS frames and point the manifest at them")

    r = sub.add_parser("report", help="(re)build DIR/report.html from DIR/result.json", epilog=REPORT_EPILOG,
                       formatter_class=argparse.RawDescriptionHelpFormatter,
                       description="Draw the plots (level full: every frame's figures too) and write report.html "
                                   "of a solved cycle's output folder.")
    r.add_argument("folder", metavar="DIR", help="a folder written by 'dzc solve --out DIR'")

    sub.add_parser("demo", help="solve a bundled simulated cycle (star lists, then rendered FITS frames), "
                                "print the results and write reports into demo-out/")

    _add_catalog_parser(sub)  # dzc catalog import|list|info|remove (dzc.cli_catalog)
    add_distortion_commands(sub, m)  # dzc calibrate, dzc simulate --distortion (dzc.cli_calibrate)

    _add_bench_parser(sub)
    return p


def _add_bench_parser(sub) -> None:
    """``dzc bench [NAME ...] [--repeats N] [--no-images]``."""
    b = sub.add_parser("bench", help="measure speed and memory", epilog=BENCH_EPILOG,
                       formatter_class=argparse.RawDescriptionHelpFormatter)
    b.add_argument("which", nargs="*", default=[], help="catalog, identify, cycle, position, render, memory, detect, campaign, import, e2e, lost (default: all but detect, campaign, import, e2e and lost)")
    b.add_argument("--repeats", type=int, default=7)
    b.add_argument("--no-images", action="store_true", help="e2e: the star-list cycle only (no 16-frame FITS cycle)")


def _campaign_options(s: argparse.ArgumentParser) -> None:
    """``solve --jobs`` and ``--scheduler`` (issue 12: several manifests, :mod:`dzc.campaign`)."""
    s.add_argument("--jobs", type=int, metavar="N", help="several manifests: solve them in N processes (default: "
                   "this machine's cores); the results are identical to --jobs 1")
    s.add_argument("--scheduler", metavar="ADDRESS", help="several manifests: solve them on the Dask cluster of the "
                   "scheduler at ADDRESS (tcp://host:8786), or 'local': a LocalCluster of --jobs workers on 127.0.0.1")


def run() -> None:
    """The ``dzc`` console script: :func:`main`, then a quick exit.

    By the time ``main`` returns every output is written and closed (outputs are written whole, by
    atomic renames) and the image workers are joined; the interpreter's teardown that would follow,
    freeing numpy's, the catalog's and the detector's objects one by one, took ~40-90 ms of a ~0.9 s
    cycle.  Where another thread or a child process is still alive (a Dask cluster closing), the
    usual exit runs instead.
    """
    code = main()
    try:
        sys.stdout.flush()
        sys.stderr.flush()
    except BrokenPipeError:  # stdout closed early (| head): nothing more to say
        pass
    except OSError as exc:  # a full disk under `> out.json`: the output is cut short, not a success
        os.write(2, f"dzc: error: cannot write the output ({exc.strerror or exc})\n".encode())
        code = EXIT_BAD_INPUT
    if _nothing_left_running():
        os._exit(code)
    sys.exit(code)


def _nothing_left_running() -> bool:
    import threading

    mp = sys.modules.get("multiprocessing")
    return threading.active_count() == 1 and (mp is None or not mp.active_children())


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
        if args.command == "manifest":
            return _manifest(args)
        if args.command == "demo":
            return _demo()
        if args.command == "report":
            return _report(args)
        if args.command == "calibrate":
            from .cli_calibrate import run_calibrate

            return run_calibrate(args)
        if args.command == "catalog":
            from .cli_catalog import run as _run_catalog

            return _run_catalog(args)
        if args.command == "bench":
            from .bench import run_benchmarks

            if args.no_images:
                os.environ["DZC_BENCH_E2E_IMAGES"] = "0"  # read by dzc.bench_e2e
            return run_benchmarks(args.which, repeats=args.repeats)
    except CliError as exc:
        print(f"dzc: error: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except SolveError as exc:  # dzc's own failure: said so, never blamed on the input
        return _internal_error(exc)
    except (DzcError, ValueError) as exc:  # InputError, CatalogError, OutputError; argument checks of the commands
        # (a ValueError from inside the solver reaches here as a SolveError, above: dzc.solve wraps it)
        print(f"dzc: error: {_first_line(exc)}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except BrokenPipeError:  # stdout closed early (| head): not an error of ours
        sys.stderr.close()
        return 0
    except OutputError as exc:  # an output folder that cannot be written (busy, a file, read-only, full)
        print(f"dzc: error: {_first_line(exc)}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except OSError as exc:  # any other write failure: one line, not a traceback
        where = f"{exc.filename}: " if exc.filename else ""
        print(f"dzc: error: {where}{exc.strerror or _first_line(exc)}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except KeyboardInterrupt:
        print("dzc: interrupted", file=sys.stderr)
        return 130
    except Exception as exc:  # a bug of ours (AttributeError, IndexError, ...): not the user's input
        return _internal_error(exc)
    parser.error(f"unknown command {args.command}")
    return EXIT_BAD_INPUT


def _internal_error(exc: BaseException) -> int:
    """One line saying dzc failed (exit status 4); ``DZC_TRACEBACK=1`` re-raises for the traceback."""
    if os.environ.get("DZC_TRACEBACK"):
        raise exc
    what = _first_line(exc) if isinstance(exc, SolveError) else f"{exc.__class__.__name__}: {_first_line(exc)}"
    print(f"dzc: internal error (a bug of dzc, not of the input; DZC_TRACEBACK=1 shows where): {what}",
          file=sys.stderr)
    return EXIT_INTERNAL


def _first_line(exc: BaseException) -> str:
    text = str(exc)
    return text.splitlines()[0] if text.strip() else exc.__class__.__name__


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


@functools.lru_cache(maxsize=1)
def _shipped_profile_names() -> str:
    """The shipped profiles' names for the help texts (dzc.io.profiles: without importing dzc.io.instrument)."""
    from .io.profiles import shipped_profiles

    return ", ".join(sorted(shipped_profiles())) or "none"


def _instrument_paths(args) -> list[Path]:
    """``solve --instrument``: folders of FITS frames become their cycles' manifests (built in memory,
    named as ``dzc manifest`` would write them); manifests and folders of manifests stay as they are."""
    from .io.instrument import resolve_profile
    from .io.sequence import build_manifests, frame_files

    profile = resolve_profile(args.instrument)
    args.instrument_profile, args.built_manifests = profile, {}
    paths = []
    for item in args.manifests:
        folder = Path(item)
        if folder.is_dir() and frame_files(folder, profile):
            for path, doc in build_manifests(folder, profile):
                args.built_manifests[path] = doc
                paths.append(path)
        else:
            paths.extend(_manifest_paths([item]))
    return paths


def _instrument_manifest(args, path: Path):
    """The manifest of ``path`` under ``--instrument``: built from headers, or read with the profile's
    detection settings under the manifest's own ``detection`` keys."""
    import dataclasses

    from .io.manifest import load_manifest, manifest_from_document

    if path in args.built_manifests:
        return manifest_from_document(args.built_manifests[path], path)
    manifest = load_manifest(path)
    return dataclasses.replace(manifest, detection=args.instrument_profile.detection.merged(manifest.detection_doc))


def _manifest(args) -> int:
    """``dzc manifest FITS_DIR --instrument PROFILE [-o OUT]``: one manifest per cycle found."""
    import json as _json

    from .atomic import atomic_write_text
    from .io.instrument import resolve_profile
    from .io.manifest import manifest_from_document
    from .io.sequence import build_manifests

    folder = Path(args.folder)
    if not folder.is_dir():
        raise CliError(f"{folder}: not a folder of FITS frames")
    out = Path(args.output) if args.output else None
    if out is not None and out.suffix.lower() != ".json":
        raise CliError(f"{out}: the manifest is written as JSON (name it *.json)")
    built = build_manifests(folder, resolve_profile(args.instrument), out)
    for path, doc in built:
        manifest_from_document(doc, path)  # what solve will read: checked before anything is written
        if path.exists() and not args.force:
            raise CliError(f"{path}: exists (a hand-written manifest?); choose another -o or pass --force")
    for path, doc in built:
        atomic_write_text(path, _json.dumps(doc, indent=1) + "\n")
        frames = doc["frames"]
        print(f"wrote {path} ({len(frames)} frames, {frames[0]['time_utc']} .. {frames[-1]['time_utc']})")
    return 0


def solve_manifest(path, mode: str, compare: bool = False, progress=None):
    """Load and solve one manifest through the public API; returns (cycle, result, document).

    ``path`` is a manifest file or a loaded manifest; with ``compare`` the cycle is also solved in
    the other mode and its counts stored under ``doc["comparison"]`` (the report's side-by-side table).
    """
    from .api import solve

    sol = solve(path, mode=mode, compare=compare, progress=progress)
    return sol.cycle, sol.result, sol.to_dict()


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
    """``dzc solve``. With ``--out`` the output folder is locked for the whole run (a second run on it is
    refused at once, before any work) and written whole or not at all: one cycle's folder when it is
    solved, the folder of several cycles once all are. An output failure is one line on stderr and exit
    status 2; the results are still solved and printed."""
    paths = _instrument_paths(args) if getattr(args, "instrument", None) else _manifest_paths(args.manifests)
    state = _OutputState(multi=len(paths) > 1)
    if args.out:
        from .io.errors import OutputBusy
        from .io.output import OutputFolder

        try:  # one cycle: the folder itself; several: the folder of their subfolders
            state.lock = OutputFolder(args.out, inputs=paths).acquire()
            state.lock.check_replaceable(nested=state.multi)  # said before the work; the work still runs
        except OutputBusy:
            raise
        except OutputError as exc:  # a file, read-only, holding inputs or foreign files
            state.fail(exc)
    try:
        rc = _solve_cycles(args, paths, state)
        if state.staging is not None and not state.failed:
            try:
                state.lock.commit(state.staging, nested=True)
            except OutputError as exc:
                state.fail(exc)
            else:
                from .io.output import emit_warnings

                emit_warnings(state.held)
    finally:
        if state.staging is not None and state.staging.exists():
            import shutil

            shutil.rmtree(state.staging, ignore_errors=True)
        if state.lock is not None:
            state.lock.release()
    if args.out and not state.failed and not args.json and not args.quiet:
        print(f"wrote {args.out}")
    return EXIT_BAD_INPUT if state.failed else rc


class _OutputState:
    """The output folder's lock, the staging folder of several cycles, and whether the output failed."""

    def __init__(self, multi: bool):
        self.multi = multi
        self.lock = None
        self.staging: Path | None = None
        self.held: list = []
        self.failed = False

    def fail(self, exc: BaseException) -> None:
        print(f"dzc: error: {_first_line(exc)}; results not written", file=sys.stderr)
        self.failed = True


def _report_options(s) -> None:
    """``dzc solve --report LEVEL`` and its alias ``--no-report`` (dzc.report.draw)."""
    rep = s.add_mutually_exclusive_group()
    rep.add_argument("--report", choices=("none", "summary", "full"), default=None,
                     help="with --out: the report drawn: summary (tables, station and residual figures; the "
                          "default), full (also every frame's figures, as 'dzc report DIR' draws them), none")
    rep.add_argument("--no-report", action="store_true", help="with --out: skip report.html and its plots "
                                                              "(--report none)")


def _report_level(args) -> str:
    """``--report`` (``--no-report``: none); by default summary, for one manifest as for several: the
    per-frame figures (most of the report's cost) are drawn on demand, ``--report full`` or ``dzc report DIR``."""
    if args.no_report:
        return "none"
    return args.report or "summary"


def _write_cycle_output(args, out: Path, cycle, result, doc: dict, manifest, state: _OutputState):
    """Write one cycle's folder (report included, never over its inputs); after a failure nothing more."""
    from .io.output import write_cycle_folder, write_outputs

    if state.failed:  # said once; the folder stays as it was
        return
    inputs = [manifest.path] + [e.stars_path or e.image_path for e in manifest.frames
                                if (e.stars_path or e.image_path) is not None]
    try:
        if not state.multi:
            write_outputs(out, cycle, result, doc, station_doc=doc.get("station"), report=_report_level(args),
                          inputs=inputs, folder=state.lock)
            return
        state.lock.add_inputs(inputs)  # checked again when the folder is swapped in
        if state.staging is None:
            state.staging = state.lock.stage()
        state.held += write_cycle_folder(state.staging / out.name, cycle, result, doc, doc.get("station"),
                                         report=_report_level(args))
    except OutputError as exc:
        state.fail(exc)
    except OSError as exc:
        state.fail(OutputError(f"{out}: cannot write the output ({exc.strerror or exc})"))


def _solve_cycles(args, paths: list[Path], state: _OutputState) -> int:
    from . import api  # noqa: F401  (imported before the freeze below)
    from .io import load  # noqa: F401
    from .progress import Progress

    # numpy's and dzc's module objects are never garbage: a full collection during the
    # solve would walk them all (~15-30 ms per run); they go back to the collector afterwards.  One
    # cycle's own garbage is small: its solve runs without the collector, which would otherwise walk
    # the identification's modules as they are imported while the images are read (~20-40 ms)
    gc.freeze()
    collecting = gc.isenabled()
    if len(paths) == 1:
        gc.disable()
    try:
        return _solve_cycles_frozen(args, paths, state, Progress)
    finally:
        if collecting:
            gc.enable()
        gc.unfreeze()


def _solve_cycles_frozen(args, paths: list[Path], state: _OutputState, Progress) -> int:
    if len(paths) > 1 and not getattr(args, "instrument", None):
        return _solve_campaign(args, paths, state)
    docs, failures = [], []
    show = None if not args.quiet else False
    for path, folder_name in zip(paths, _cycle_folder_names(paths)):
        bar = Progress(1, f"{path.parent.name or path.name}", enabled=show)
        try:
            from .io.manifest import load_manifest

            manifest = _instrument_manifest(args, path) if getattr(args, "instrument", None) else load_manifest(path)
            bar = Progress(len(manifest.frames), f"{path.parent.name or path.name}", enabled=show)
            cycle, result, doc = solve_manifest(manifest, args.mode, compare=bool(args.out), progress=bar.advance)
            doc["manifest"] = str(path)
        except Exception as exc:  # one cycle's failure (bad input, or a bug of ours) must not stop the others
            bar.close()
            if len(paths) == 1:
                raise
            if isinstance(exc, DzcError) and not isinstance(exc, SolveError):
                msg = _first_line(exc)
            else:
                what = _first_line(exc) if isinstance(exc, SolveError) else f"{exc.__class__.__name__}: {_first_line(exc)}"
                msg = f"{path}: internal error: {what}"
            print(f"dzc: error: {msg}", file=sys.stderr)
            failures.append((path, msg))
            continue
        bar.close()
        docs.append(doc)
        if args.verbose:
            _log_frames(doc)
        if args.out:
            out = Path(args.out) if len(paths) == 1 else Path(args.out) / folder_name
            _write_cycle_output(args, out, cycle, result, doc, manifest, state)
        if not args.json:
            print(format_brief(doc) if args.quiet else format_summary(doc, cycle))
            if len(paths) > 1:
                print()
    if args.json:
        from .io.results import FORMAT_VERSION

        print(json.dumps(docs[0] if len(paths) == 1 else {"format_version": FORMAT_VERSION, "cycles": docs, "failed": [
            {"manifest": str(p), "error": m} for p, m in failures]}, indent=1))
    elif len(paths) > 1:
        print(format_cycles_table(docs, failures))
    return _exit_status(args, docs, failures)


def _solve_campaign(args, paths: list[Path], state: _OutputState) -> int:
    """Several manifests (issue 12): solved by :mod:`dzc.campaign` (``--jobs`` processes or a Dask
    ``--scheduler``), handled in input order as one by one; then one result per station-night (console,
    ``--json``'s ``nights``, and with ``--out`` the campaign folder: night pages, tables, deflection map)."""
    from .campaign import cli_run, write_night_outputs
    from .nights import format_night, nights_from_documents

    if args.jobs is not None and args.jobs < 1:
        raise CliError(f"--jobs must be at least 1, got {args.jobs}")
    folders = _cycle_folder_names(paths)
    outputs = None
    if args.out and state.lock is not None and not state.failed:  # the workers write the cycles' folders
        try:
            state.staging = state.lock.stage()
        except OutputError as exc:
            state.fail(exc)
        else:
            outputs = [(str(state.staging / f), str(Path(args.out) / f), _report_level(args))
                       for f in folders]
    run = cli_run(args, paths, outputs)
    docs, failures = [], []
    for path, outcome in zip(paths, run.outcomes):
        if not outcome:
            print(f"dzc: error: {outcome.error}", file=sys.stderr)
            failures.append((path, outcome.error))
            continue
        doc = outcome.doc
        docs.append(doc)
        if args.verbose:
            _log_frames(doc)
        if outputs is not None and not state.failed:
            state.lock.add_inputs(outcome.inputs)  # checked again when the folder is swapped in
            if outcome.write_error:
                state.fail(OutputError(outcome.write_error))
            state.held += outcome.warnings()
        if not args.json and not args.quiet:  # quiet: the table and the nights only
            print(format_summary(doc))
            print()
    if outputs is not None and not docs and state.staging is not None:  # nothing solved: the folder stays as it was
        import shutil

        shutil.rmtree(state.staging, ignore_errors=True)
        state.staging = None
    nights = nights_from_documents(docs)
    if args.out and _report_level(args) != "none" and state.staging is not None and not state.failed:
        try:
            write_night_outputs(state.staging, docs, nights, dict(zip(map(str, paths), folders)))
        except OutputError as exc:
            state.fail(exc)
        except OSError as exc:
            state.fail(OutputError(f"{args.out}: cannot write the campaign folder ({exc.strerror or exc})"))
    if args.json:
        from .io.results import FORMAT_VERSION

        print(json.dumps({"format_version": FORMAT_VERSION, "cycles": docs, "failed": [
            {"manifest": str(p), "error": m} for p, m in failures], "nights": [n.to_document() for n in nights]},
            indent=1))
    else:
        print(format_cycles_table(docs, failures))
        for n in nights:
            print(format_night(n.to_document()))
    return _exit_status(args, docs, failures)


def _exit_status(args, docs: list[dict], failures: list) -> int:
    """3 when some station is suspect (unless --accept-suspect; its cause printed first on stderr), 1 when some
    frame or manifest failed, else 0."""
    suspect = [d for d in docs if (d.get("station") or {}).get("quality") == "suspect"]
    for d in suspect:
        warnings = d["station"].get("warnings") or [{"message": "a quality gate fired"}]
        print(f"dzc: suspect: {d.get('manifest', 'cycle')}: {warnings[0]['message']}", file=sys.stderr)
    if suspect and not getattr(args, "accept_suspect", False):
        return EXIT_SUSPECT
    n_failed_frames = sum(f["status"] != "identified" for d in docs for f in d["frames"])
    return EXIT_SOME_FAILED if failures or n_failed_frames else 0


def _cycle_folder_names(paths: list[Path]) -> list[str]:
    """A distinct output subfolder name per manifest, in order.

    Each manifest gets its folder name; where names repeat (compared case-insensitively, for
    case-insensitive file systems), the colliding ones take their file stem, then more of their
    path (``night1-c1``, ``night1-c1-manifest``, ...), and a manifest given twice a ``-2`` suffix.
    """

    def candidates(path: Path) -> list[str]:
        full = Path(os.path.abspath(path))
        dirs = [d for d in full.parent.parts if d not in (full.anchor, "")]
        out = [dirs[-1] if dirs else full.stem, full.stem]
        for k in range(2, len(dirs) + 1):
            out += ["-".join(dirs[-k:]), "-".join(dirs[-k:] + [full.stem])]
        out.append("-".join(dirs + [full.name]))
        # a leading dot would hide the folder (and collide with the hidden staging folders)
        return [c.lstrip(".") or "cycle" for c in out]

    cands = [candidates(p) for p in paths]
    where = [os.path.abspath(p) for p in paths]
    level = [0] * len(paths)
    for _round in range(max((len(c) for c in cands), default=0)):
        names = [c[min(k, len(c) - 1)] for c, k in zip(cands, level)]
        keys = [n.casefold() for n in names]
        # a clash is a name shared with another manifest (the same manifest twice is suffixed below)
        clash = [i for i, k in enumerate(keys) if level[i] < len(cands[i]) - 1
                 and any(keys[j] == k and where[j] != where[i] for j in range(len(keys)))]
        if not clash:
            break
        for i in clash:
            level[i] += 1
    names = [c[min(k, len(c) - 1)] for c, k in zip(cands, level)]
    taken = {n.casefold() for n in names}
    unique: list[str] = []
    for n in names:  # the same manifest twice: still two folders
        name, count = n, 1
        while name.casefold() in {u.casefold() for u in unique}:
            count += 1
            name = f"{n}-{count}"
            while name.casefold() in taken:
                count += 1
                name = f"{n}-{count}"
        unique.append(name)
    return unique


def format_cycles_table(docs: list[dict], failures: list[tuple[Path, str]]) -> str:
    """Summary of several cycles, one line each; failed manifests with their error."""
    lines = [f"{'cycle':<40} {'frames':>7} {'stars':>6} {'common':>6} {'new':>5} {'ms':>7}  status"]
    for d in docs:
        st = d["stats"]
        ok = st["n_frames_identified"] == st["n_frames"]
        lines.append(f"{d['manifest'][-40:]:<40} {st['n_frames_identified']:>3}/{st['n_frames']:<3} "
                     f"{st['n_identified_stars']:>6} {st['n_common']:>6} {st['n_new']:>5} {st['identify_ms']:>7.1f}  "
                     f"{'ok' if ok else 'some frames failed'}"
                     f"{'; station SUSPECT' if (d.get('station') or {}).get('quality') == 'suspect' else ''}")
    for p, msg in failures:
        lines.append(f"{str(p)[-40:]:<40} {'-':>7} {'-':>6} {'-':>6} {'-':>5} {'-':>7}  failed: {msg}")
    lines.append(f"{len(docs)} cycle(s) solved, {len(failures)} failed")
    return "\n".join(lines)


def format_summary(doc: dict, cycle=None) -> str:
    """A readable summary of a solved cycle: the station's quality first, then the frames and the station."""
    st = doc["stats"]
    lines = _quality_lines(doc.get("station"))
    lines += [f"{doc.get('manifest', 'cycle')}: mode {doc['mode']}, anchors {doc['anchors']}"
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
        if fr.get("outlier_stars"):  # matched unambiguously, far off the fit: reported, not used
            note = "; ".join(filter(None, [note, "outlier stars " + ", ".join(
                f"{o['id']} ({o['residual_px']:.2f} px)" for o in fr["outlier_stars"])]))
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
    return "\n".join(lines + station_lines(doc.get("station")))


def format_brief(doc: dict) -> str:
    """What ``--quiet`` prints for a solved cycle: the quality, the frame count, the frames that failed and the station."""
    st = doc["stats"]
    lines = _quality_lines(doc.get("station"))
    lines.append(f"{doc.get('manifest', 'cycle')}: identified {st['n_frames_identified']}/{st['n_frames']} frames")
    lines += [f"frame {fr['position']} {fr['status']}: {fr.get('reason', '')}" for fr in doc["frames"]
              if fr["status"] != "identified"]
    return "\n".join(lines + station_lines(doc.get("station")))


def station_lines(station: dict | None) -> list[str]:
    """The station of a cycle's document: Phi, Lambda, the deflection, outlying frames, the lens."""
    if not station:
        return []
    if station.get("status") != "ok":
        return [f"station: not determined: {station.get('reason')}"]
    lines = [
        f"station: Phi = {_dms(station['lat_deg'])} +- {station['lat_sigma_arcsec']:.3f}\", "
        f"Lambda = {_dms(station['lon_deg'])} +- {station['lon_sigma_arcsec']:.3f}\" "
        f"({station['n_frames']} frames, {station['n_stars']} stars); "
        f"deflection xi = {station['xi_arcsec']:+.3f}\"{_pm(station.get('xi_sigma_arcsec'))}, "
        f"eta = {station['eta_arcsec']:+.3f}\"{_pm(station.get('eta_sigma_arcsec'))}"
        + (f" (corr {station['xi_eta_correlation']:+.2f})" if station.get("xi_eta_correlation") is not None else "")]
    if station.get("outliers"):
        lines.append(f"station: outlying frames {station['outliers']} left out of the fit")
    return lines + _distortion_lines(station.get("distortion"))


def _distortion_lines(doc) -> list[str]:
    """The lens distortion of the station's result (dzc.positioning.distortion), one line."""
    if not doc:
        return []
    if doc["source"] == "calibration":
        c = doc["coefficients"]
        return [f"distortion: from the camera's calibration (k1 {c['k1']:.4g}, k2 {c['k2']:.4g}, p1 {c['p1']:.3g}, "
                f"p2 {c['p2']:.3g}; {doc['corner_px']:.2f} px at the corners)"]
    if not doc["applied"]:
        return [f"distortion: none fitted ({doc['reason']})"]
    terms = ", ".join(f"{n} = {doc['fitted'][n]:.4g} +- {doc['sigmas'][n]:.2g}" for n in doc["kept"])
    return [f"distortion: fitted {terms} ({doc['corner_px']:.2f} px at the corners; star rms "
            f"{doc['rms_before_px']:.3f} -> {doc['rms_after_px']:.3f} px)"]


def _quality_lines(station) -> list[str]:
    """The station's quality, for the top of the summary: one line, and one per warning when suspect."""
    if not station or station.get("status") != "ok" or "quality" not in station:
        return []
    warnings = station.get("warnings") or []
    if station["quality"] == "ok":
        return ["quality: ok (every quality gate passed)"]
    return ([f"quality: SUSPECT: {warnings[0]['message'] if warnings else 'a quality gate fired'}"]
            + [f"  also: {w['message']}" for w in warnings[1:]])


def _pm(sigma) -> str:
    return f" +- {sigma:.3f}\"" if isinstance(sigma, (int, float)) else ""


def _dms(deg: float) -> str:
    """Degrees as +DDdMM'SS.sss" (the one formatter of :mod:`dzc.angles`: right at every carry)."""
    from .angles import format_dms

    return format_dms(deg, 3)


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
        distortion=tuple(args.distortion), distortion_corner_px=args.distortion_corner,
    )
    if len(args.distortion) not in (0, 2, 4):
        raise CliError("--distortion takes K1 K2 or K1 K2 P1 P2")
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
    """``dzc report DIR``: the report is drawn into a copy of DIR that is swapped in whole (DIR locked)."""
    from .io.output import rebuild_report

    folder = Path(args.folder)
    if not (folder / "result.json").is_file():
        raise CliError(f"{folder}: no result.json (run 'dzc solve MANIFEST --out {folder}' first)")
    try:
        path = rebuild_report(folder)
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
