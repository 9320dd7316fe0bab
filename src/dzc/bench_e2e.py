"""``dzc bench e2e``: where the time of one cycle goes, end to end, beside the floor measured in the same run.

Two cycles: the bundled star-list demo cycle (``dzc/data/demo-cycle``) and 16 simulated 4096 x 4096 FITS
frames (``dzc simulate --images`` into a temporary folder; ``dzc bench e2e --no-images`` or
``DZC_BENCH_E2E_IMAGES=0`` skips them: simulating them takes ~15-35 s here). Every figure is the median and
the spread (min-max) of several runs, each run a new process, the runs of all variants interleaved so that
a busy machine slows them alike. The processes cache their bytecode (``PYTHONPYCACHEPREFIX`` in a temporary
folder, ``PYTHONDONTWRITEBYTECODE`` dropped) as an installed package has it; where the caller's environment
sets ``PYTHONDONTWRITEBYTECODE`` the ``dzc solve`` without that cache is shown beside (every start then
compiles dzc's modules).

Start-up: the wall time of a bare ``python -c "import numpy, scipy.spatial, erfa"``, of ``dzc --help`` and
of the whole ``dzc solve`` of the star-list cycle (target: within 1.5x of the bare imports), with and
without ``--out`` (its extra time: files and report).

Breakdown (one new process per run, as ``dzc solve`` pays it): dzc's modules, catalog, Earth orientation
(:mod:`dzc.eop`), reading (manifest and star lists; for images the FITS reader and the detector, summed over
the reading workers (forked processes), and their wall time together), identification, positioning,
outputs (the cycle's files, then its report). The floor for the images: reading their bytes (page cache) and one numpy pass over the
pixels; and sep's ``Background`` + ``extract`` on the same frames where sep is installed.  Where a frame's
time goes: the CPU time per frame of the FITS reader (and of its header parse) and of each stage of the
detector, in this process on one thread.  And the schedule of a real ``dzc solve`` of the FITS cycle, where
those stages overlap: when the image workers are forked (after numpy, the manifest and the detector), when
the solving process, having imported the identification and loaded the catalog meanwhile, joins
them, when the last frame is read and when the solve ends.
"""

from __future__ import annotations

import json
import os
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

IMAGES_ENV = "DZC_BENCH_E2E_IMAGES"
_DZC = "from dzc.cli import run; run()"  # what the dzc console script runs


def _fmt_ms(samples: list[float]) -> str:
    return (f"median {statistics.median(samples):8.1f} ms  (min {min(samples):.1f}, max {max(samples):.1f}, "
            f"n={len(samples)})")


#: the subprocesses' environment: bytecode cached (in a temporary folder), as an installed package has it
_ENV: dict[str, str] | None = None


def _bytecode_env(folder: str) -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if k != "PYTHONDONTWRITEBYTECODE"}
    env["PYTHONPYCACHEPREFIX"] = folder
    return env


def _wall_s(argv: list[str], env: dict[str, str] | None = None) -> float:
    import time

    t0 = time.perf_counter()
    subprocess.run(argv, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, check=True, env=env or _ENV)
    return time.perf_counter() - t0


def _demo_cycle() -> Path:
    return Path(__file__).resolve().parent / "data" / "demo-cycle" / "manifest.json"


# --------------------------------------------------------------------------- the breakdown worker
def _io_stats(load_module, totals: dict, key: str) -> None:
    """Wrap ``load_cycle`` so that the reading and detection time its workers report (``detect_ms``,
    summed over the images) is added to ``totals[key]``."""
    inner = load_module.load_cycle

    def wrapper(*args, **kwargs):
        out = inner(*args, **kwargs)
        totals[key] = totals.get(key, 0.0) + float(out[2].get("detect_ms", 0.0))
        return out

    load_module.load_cycle = wrapper


def _timed(module, name: str, totals: dict, key: str) -> None:
    """Wrap ``module.name`` so that its calls add their wall time (ms) to ``totals[key]``."""
    import threading
    import time

    inner = getattr(module, name)
    lock = threading.Lock()

    def wrapper(*args, **kwargs):
        t0 = time.perf_counter()
        try:
            return inner(*args, **kwargs)
        finally:
            with lock:
                totals[key] = totals.get(key, 0.0) + (time.perf_counter() - t0) * 1000

    setattr(module, name, wrapper)


def stages(manifest_path: str) -> dict:
    """One cycle's stages in this (new) process, in ms: what ``dzc bench e2e`` runs in each subprocess."""
    import importlib
    import time

    document = json.loads(Path(manifest_path).read_text())
    images = any(isinstance(f, dict) and f.get("image") for f in document.get("frames", []))
    t0 = time.perf_counter()
    import dzc.api
    import dzc.cli  # noqa: F401  (what `dzc solve` imports)
    import dzc.cycle
    import dzc.io.load
    import dzc.positioning
    from dzc.catalog import load_catalog
    from dzc.eop import earth_orientation

    out = {"modules": (time.perf_counter() - t0) * 1000}
    if images:  # the FITS reader and the detector: imported when the images are read
        t0 = time.perf_counter()
        importlib.import_module("dzc.io.fits")
        detection = importlib.import_module("dzc.detection")
        detection.detect_stars  # noqa: B018  (loads the detector)
        out["modules: FITS reader, detector"] = (time.perf_counter() - t0) * 1000
    name = document.get("catalog", "hip2")
    t0 = time.perf_counter()
    catalog = load_catalog(name)
    out["catalog"] = (time.perf_counter() - t0) * 1000
    t0 = time.perf_counter()
    earth_orientation()
    out["earth orientation"] = (time.perf_counter() - t0) * 1000
    totals: dict[str, float] = {}
    if images:  # the workers are forked processes: their reading and detection time comes back in the stats
        _io_stats(dzc.io.load, totals, "read: FITS reader + detector (summed over the workers)")
    _timed(dzc.io.load, "load_cycle", totals, "read (wall)")
    _timed(dzc.cycle, "solve_cycle", totals, "identify")
    _timed(dzc.positioning, "position_cycle", totals, "position")
    t0 = time.perf_counter()
    sol = dzc.api.solve(manifest_path, catalog=catalog)
    solve_ms = (time.perf_counter() - t0) * 1000
    out.update(totals)
    out["other (manifest, documents)"] = solve_ms - sum(totals.get(k, 0.0) for k in ("read (wall)", "identify", "position"))
    from dzc.io.output import write_cycle_folder

    doc = sol.to_dict()
    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        write_cycle_folder(Path(tmp) / "files", sol.cycle, sol.result, doc, doc.get("station"), report=False)
        out["outputs: files"] = (time.perf_counter() - t0) * 1000
        t0 = time.perf_counter()
        write_cycle_folder(Path(tmp) / "summary", sol.cycle, sol.result, doc, doc.get("station"), report="summary")
        out["outputs: files + summary report (--out)"] = (time.perf_counter() - t0) * 1000
        t0 = time.perf_counter()
        write_cycle_folder(Path(tmp) / "full", sol.cycle, sol.result, doc, doc.get("station"), report="full")
        out["outputs: files + full report (matplotlib loaded)"] = (time.perf_counter() - t0) * 1000
    out["n_identified"] = int(doc["stats"].get("n_identified_stars", 0))
    return out


#: the moments of ``dzc solve``'s schedule of a FITS cycle (:func:`schedule`), in their order
SCHEDULE = ("workers forked (numpy, manifest, detector loaded)", "this process joins the reading "
            "(identification, catalog loaded)", "all frames read", "end (identified, positioned, printed)")


def schedule(manifest_path: str) -> dict:
    """``dzc solve MANIFEST --quiet`` in this (new) process: the moments (ms since its start) at which the
    image workers are forked, this process joins the reading, all frames are read, and the solve ends;
    and the images this process read itself."""
    import contextlib
    import io
    import time

    t0 = time.perf_counter()
    import dzc.io.workers as workers
    from dzc.cli import main

    marks: dict = {}
    init, outcomes = workers.ForkedReading.__init__, workers.ForkedReading.outcomes

    def timed_init(self, work, n, n_workers):
        marks[SCHEDULE[0]] = (time.perf_counter() - t0) * 1000
        init(self, work, n, n_workers)

    def timed_outcomes(self, on_done=None):
        marks[SCHEDULE[1]] = (time.perf_counter() - t0) * 1000
        try:
            out = outcomes(self, on_done)
        finally:
            marks[SCHEDULE[2]] = (time.perf_counter() - t0) * 1000
        # the workers claim from the front: what is left at the back when they are done was read here
        marks["images read by this process"] = self._n - int(self._claims.front_taken())
        return out

    workers.ForkedReading.__init__, workers.ForkedReading.outcomes = timed_init, timed_outcomes
    with contextlib.redirect_stdout(io.StringIO()):
        main(["solve", manifest_path, "--quiet"])
    marks[SCHEDULE[3]] = (time.perf_counter() - t0) * 1000
    return marks


def _stage_runs(manifest: Path, n: int, what: str = "stages") -> list[dict]:
    """``n`` runs of this module's ``what`` (:func:`stages` or :func:`schedule`), each in a new process."""
    code = f"import json; from dzc.bench_e2e import {what}; print(json.dumps({what}({str(manifest)!r})))"
    runs = []
    for _ in range(n):
        res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True, env=_ENV)
        runs.append(json.loads(res.stdout.strip().splitlines()[-1]))
    return runs


def _print_stages(runs: list[dict]) -> None:
    keys = [k for k in runs[0] if k != "n_identified"]
    for key in keys:
        print(f"    {key:40s} {_fmt_ms([r.get(key, 0.0) for r in runs])}")
    print(f"    ({runs[0]['n_identified']} stars identified)")


# --------------------------------------------------------------------------- floor for the images
def _floor(paths: list[Path], n: int) -> dict[str, list[float]]:
    """Reading the bytes of the frames (page cache) and one numpy pass over their pixels, in ms."""
    import time

    import numpy as np

    sizes = [p.stat().st_size for p in paths]
    buf = bytearray(max(sizes))
    out: dict[str, list[float]] = {"read the bytes": [], "one numpy pass (max of the uint16 pixels)": []}
    for _ in range(n):
        t0 = time.perf_counter()
        for p, size in zip(paths, sizes):
            with open(p, "rb", buffering=0) as fh:
                fh.readinto(memoryview(buf)[:size])
        out["read the bytes"].append((time.perf_counter() - t0) * 1000)
        pass_s = 0.0
        for p, size in zip(paths, sizes):
            with open(p, "rb", buffering=0) as fh:
                fh.readinto(memoryview(buf)[:size])
            t0 = time.perf_counter()
            np.frombuffer(buf, dtype=np.uint16, count=size // 2).max()
            pass_s += time.perf_counter() - t0
        out["one numpy pass (max of the uint16 pixels)"].append(pass_s * 1000)
    return out


#: The detector's stages timed by :func:`_detector_stages`: (function of dzc.detection.detect, label).
_DETECTOR_STAGES = (
    ("_as_frame", "2x2 binning (the full-frame pass)"),
    ("estimate_background", "background and noise mesh"),
    ("smooth_and_threshold", "smoothing + threshold (binned)"),
    ("label_regions", "connected regions"),
    ("find_candidates", "peaks of the regions (2 passes)"),
    ("measure_psf", "the frame's PSF (adaptive moments)"),
    ("_screen_artefacts", "hot pixels / cosmic rays"),
    ("_measure_round", "PSF fits (round PSF)"),
    ("_measure_elongated", "windowed centroids (trailed PSF)"),
    ("_select", "selection, flags"),
)


def _detector_stages(paths: list[Path], n: int) -> dict[str, list[float]]:
    """CPU ms per frame of ``detect_stars`` and of each of its stages (one thread, this process):
    per stage the median over the frames of each of ``n`` rounds."""
    import time

    from .detection import detect as det
    from .io.fits import read_fits_image

    spent: dict[str, float] = {}

    def timed(name, inner):
        def wrapper(*args, **kwargs):
            t0 = time.process_time()
            try:
                return inner(*args, **kwargs)
            finally:
                spent[name] = spent.get(name, 0.0) + (time.process_time() - t0) * 1000

        return wrapper

    originals = {name: getattr(det, name) for name, _ in _DETECTOR_STAGES}
    frames = [read_fits_image(p, keep_integers=True).data.copy() for p in paths]  # as dzc solve reads them
    out: dict[str, list[float]] = {"detect_stars (all of it)": [], **{label: [] for _, label in _DETECTOR_STAGES}}
    try:
        for name, inner in originals.items():
            setattr(det, name, timed(name, inner))
        for _ in range(n):
            per_frame: dict[str, list[float]] = {k: [] for k in out}
            for data in frames:
                spent.clear()
                t0 = time.process_time()
                det.detect_stars(data)
                per_frame["detect_stars (all of it)"].append((time.process_time() - t0) * 1000)
                for name, label in _DETECTOR_STAGES:
                    per_frame[label].append(spent.get(name, 0.0))
            for key, values in per_frame.items():
                out[key].append(statistics.median(values))
    finally:
        for name, inner in originals.items():
            setattr(det, name, inner)
    return out


def _reader_parts(paths: list[Path], n: int) -> dict[str, list[float]]:
    """CPU ms per frame of ``read_fits_image`` (into a reused buffer, as ``dzc solve`` reads) and of
    its header parse alone, medians over the frames of each of ``n`` rounds."""
    import time

    import numpy as np

    from .io import fits

    buf: list[np.ndarray] = []

    def reuse(shape, dtype):
        if not buf or buf[0].shape != tuple(shape) or buf[0].dtype != dtype:
            buf[:] = [np.empty(shape, dtype=dtype)]
        return buf[0]

    out: dict[str, list[float]] = {"read_fits_image (header, pixels, time)": [],
                                   "of which the header (read_fits_header)": []}
    for _ in range(n):
        whole, header = [], []
        for p in paths:
            t0 = time.process_time()
            fits.read_fits_image(p, out=reuse, keep_integers=True)
            t1 = time.process_time()
            fits.read_fits_header(p)
            t2 = time.process_time()
            whole.append((t1 - t0) * 1000)
            header.append((t2 - t1) * 1000)
        out["read_fits_image (header, pixels, time)"].append(statistics.median(whole))
        out["of which the header (read_fits_header)"].append(statistics.median(header))
    return out


def _sep_ms(paths: list[Path], n: int) -> list[float] | None:
    """sep.Background + sep.extract (1.5 sigma) on each frame (float32, as read), summed, in ms."""
    try:
        import sep
    except ImportError:
        return None
    import time

    from .io.fits import read_fits_image

    frames = [read_fits_image(p).data for p in paths]
    out = []
    for _ in range(n):
        t0 = time.perf_counter()
        for data in frames:
            data = data if data.dtype.isnative and data.flags.c_contiguous else data.astype(data.dtype.newbyteorder("="))
            bkg = sep.Background(data)
            sep.extract(data - bkg, 1.5, err=bkg.globalrms)
        out.append((time.perf_counter() - t0) * 1000)
    return out


# --------------------------------------------------------------------------- the benchmark
def _startup(lists: Path, n: int) -> dict[str, list[float]]:
    py = sys.executable
    variants = {
        "bare python -c 'import numpy, scipy.spatial, erfa'": [py, "-c", "import numpy, scipy.spatial, erfa"],
        "dzc --help": [py, "-c", _DZC, "--help"],
        "dzc solve (star lists)": [py, "-c", _DZC, "solve", str(lists), "--quiet"],
    }
    out: dict[str, list[float]] = {k: [] for k in variants}
    out["dzc solve --out (star lists)"] = []
    no_pyc = "dzc solve (star lists), no bytecode cache" if os.environ.get("PYTHONDONTWRITEBYTECODE") else None
    if no_pyc:
        out[no_pyc] = []
    with tempfile.TemporaryDirectory() as tmp:
        for argv in variants.values():  # warm-up, not counted: page cache, bytecode written
            _wall_s(argv)
        for i in range(n):
            for key, argv in variants.items():
                out[key].append(_wall_s(argv) * 1000)
            if no_pyc:
                out[no_pyc].append(_wall_s(variants["dzc solve (star lists)"], dict(os.environ)) * 1000)
            out["dzc solve --out (star lists)"].append(
                _wall_s([py, "-c", _DZC, "solve", str(lists), "--quiet", "--out", str(Path(tmp) / f"o{i}")]) * 1000)
    return out


def _images_part(n: int) -> None:
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp) / "cycle"
        print("  16 FITS frames 4096 x 4096 (dzc simulate --images; simulating them is not counted):")
        subprocess.run([sys.executable, "-c", _DZC, "simulate", "--images", str(folder)],
                       stdout=subprocess.DEVNULL, check=True)
        manifest = folder / "manifest.json"
        frames = sorted(folder.glob("*.fits"))
        size_mb = sum(p.stat().st_size for p in frames) / 1e6
        print(f"    ({len(frames)} frames, {size_mb:.0f} MB; dzc reads them on up to "
              f"{min(len(frames), os.cpu_count() or 1)} forked processes)")
        runs = _stage_runs(manifest, n)
        _print_stages(runs)
        walls = [_wall_s([sys.executable, "-c", _DZC, "solve", str(manifest), "--quiet"]) * 1000 for _ in range(n)]
        print(f"    {'dzc solve wall (new process)':40s} {_fmt_ms(walls)}")
        sched = _stage_runs(manifest, n, "schedule")
        if all(SCHEDULE[0] in r for r in sched):  # forked workers (not on every platform)
            print("    dzc solve's schedule, ms since its start (the stages above overlap in it):")
            for key in (*SCHEDULE, "images read by this process"):
                print(f"      {key:72s} {_fmt_ms([r[key] for r in sched])}")
        print("    floor, the same frames in this process:")
        for key, samples in _floor(frames, max(3, n)).items():
            print(f"      {key:44s} {_fmt_ms(samples)}")
        print("    per frame, CPU, one thread in this process (medians over the frames):")
        for key, samples in {**_reader_parts(frames, n), **_detector_stages(frames, n)}.items():
            print(f"      {key:44s} {_fmt_ms(samples)}")
        sep_ms = _sep_ms(frames, n)
        if sep_ms is None:
            print("      sep is not installed: no sep reference")
        else:
            print(f"      {'sep Background + extract, 16 frames':44s} {_fmt_ms(sep_ms)}")
            print(f"    dzc solve / sep: {statistics.median(walls) / statistics.median(sep_ms):.2f}x (target <= 0.2x)")


def bench_e2e(repeats: int) -> None:
    """Print the figures (never asserted)."""
    global _ENV
    with tempfile.TemporaryDirectory() as pycache:
        _ENV = _bytecode_env(pycache)
        try:
            _bench(repeats)
        finally:
            _ENV = None


def _bench(repeats: int) -> None:
    n = max(3, min(repeats, 5))
    lists = _demo_cycle()
    print("e2e: one cycle end to end (targets: dzc solve of star lists within 1.5x of the bare imports; "
          "--out adds <= 1.5 s)")
    print("  each run a new process, bytecode cached as an installed package has it (PYTHONPYCACHEPREFIX in a "
          "temporary folder)")
    start = _startup(lists, n)
    for key, samples in start.items():
        print(f"  {key:52s} {_fmt_ms(samples)}")
    med = {k: statistics.median(v) for k, v in start.items()}
    bare = med["bare python -c 'import numpy, scipy.spatial, erfa'"]
    print(f"  dzc solve / bare imports: {med['dzc solve (star lists)'] / bare:.2f}x (target <= 1.5x); "
          f"--out adds {med['dzc solve --out (star lists)'] - med['dzc solve (star lists)']:.0f} ms")
    print(f"  star-list demo cycle ({lists.parent.name}), stages in a new process:")
    _print_stages(_stage_runs(lists, n))
    if os.environ.get(IMAGES_ENV, "1").strip() in ("0", "no", "false"):
        print("  16-frame FITS cycle skipped (--no-images)")
        return
    _images_part(max(2, min(repeats, 3)))
