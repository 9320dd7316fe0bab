"""Writing a solved cycle to a folder, whole or not at all.

Layout of ``DIR``::

    result.json             everything ``dzc solve --json`` prints
    station.json            the station result (when positioning ran)
    frames/frame_NN.csv     identified stars per frame
    wcs/frame_NN.wcs        FITS header-only file with the frame's TAN(-SIP) WCS
    report.html, plots/     the report (``dzc report DIR`` rebuilds it)

Guarantees (:class:`OutputFolder`): the files are written into a hidden staging folder
beside ``DIR`` (``.DIR.dzc-new-*``, same file system), which is then swapped in with one
atomic rename (``renameat2(RENAME_EXCHANGE)`` on Linux, two renames elsewhere), so
``DIR`` never holds files of two runs, nor half-written ones. While a run works on
``DIR`` it holds an ``flock`` on it: a second run on the same folder is refused with one
line. A folder is replaced only if it holds nothing but what dzc writes and none of the
run's inputs; a staging folder left by a killed run is removed by the next run on ``DIR``.
Every failure is an :class:`OutputError` (one line, naming the folder). ``dzc solve`` of several
manifests stages their folders (``DIR/NAME/``) together and swaps ``DIR`` in once all are written.
"""

from __future__ import annotations

import ctypes
import errno
import fcntl
import json
import os
import shutil
import tempfile
import warnings
from collections.abc import Callable, Iterable
from pathlib import Path

import numpy as np

from ..astrometry import instant_from_iso
from ..catalog import load_catalog
from ..atomic import atomic_write_bytes, atomic_write_text
from .errors import OutputBusy, OutputError
from .inputs import excerpt

__all__ = ["OUTPUT_ENTRIES", "OutputBusy", "OutputError", "OutputFolder", "emit_warnings", "frame_csv",
           "rebuild_report", "write_cycle_folder", "write_outputs"]

#: What a dzc output folder may hold; a folder holding anything else is never replaced.
OUTPUT_ENTRIES = frozenset({"result.json", "station.json", "frames", "wcs", "report.html", "plots",
                            "nights", "tables"})  # the last two: a campaign folder (dzc.report.night)
#: Processes drawing one cycle's report figures (dzc.report.draw: a second one only while a core is idle).
REPORT_JOBS = 2
_STAGE_TAG = ".dzc-new-"
_OLD_TAG = ".dzc-old-"


def _one_line(exc: BaseException) -> str:
    if isinstance(exc, OSError):
        what = exc.strerror or exc.__class__.__name__
        return f"{exc.filename}: {what}" if exc.filename else what
    return str(exc).splitlines()[0] if str(exc) else exc.__class__.__name__


def _inside(path: str, folder: str) -> bool:
    return path == folder or path.startswith(folder.rstrip(os.sep) + os.sep)


def _remove_tree(path: Path) -> None:
    """Remove a folder of ours; another process removing it at the same time is no error."""
    def ignore_missing(_func, _path, exc_info):
        if not isinstance(exc_info[1], FileNotFoundError):
            raise exc_info[1]

    if os.path.isdir(path) and not os.path.islink(path):
        shutil.rmtree(path, onerror=ignore_missing)


def _fsync_dir(path: Path) -> None:
    try:
        fd = os.open(path, os.O_RDONLY | os.O_DIRECTORY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


_RENAME_EXCHANGE = 2
_AT_FDCWD = -100


def _exchange(a: Path, b: Path) -> bool:
    """Swap two folders atomically (Linux ``renameat2``); False where the system cannot."""
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        renameat2 = libc.renameat2
    except (OSError, AttributeError):
        return False
    renameat2.argtypes = [ctypes.c_int, ctypes.c_char_p, ctypes.c_int, ctypes.c_char_p, ctypes.c_uint]
    if renameat2(_AT_FDCWD, os.fsencode(a), _AT_FDCWD, os.fsencode(b), _RENAME_EXCHANGE) == 0:
        return True
    err = ctypes.get_errno()
    if err in (errno.ENOSYS, errno.EINVAL, errno.ENOTSUP, errno.EOPNOTSUPP):
        return False
    raise OSError(err, os.strerror(err), str(b))


class OutputFolder:
    """Exclusive use of one output folder: lock it, build its new content beside it, swap it in.

    ``with OutputFolder(path) as out: stage = out.stage(); ...write into stage...; out.commit(stage)``.

    Parameters
    ----------
    path : path-like
        The folder (created, empty, when missing; removed again if the run ends without a commit).
    inputs : iterable of path-like
        The run's input files: a folder holding one of them is never replaced.
    """

    def __init__(self, path: str | os.PathLike, inputs: Iterable[str | os.PathLike] = ()):
        self.given = Path(path)
        self.path = Path(os.path.realpath(path))  # a symlinked folder: its target is swapped, the link stays
        self.inputs: list[str] = []
        self.add_inputs(inputs)
        self._fd: int | None = None
        self._created = False
        self._committed = False

    def add_inputs(self, inputs: Iterable[str | os.PathLike]) -> None:
        """More input files the folder must not hold (by their path as given and as resolved)."""
        for p in inputs:
            self.inputs += [os.path.abspath(p), os.path.realpath(p)]

    # ------------------------------------------------------------------ lock
    def acquire(self) -> OutputFolder:
        """Create the folder if missing and lock it (``flock``, non-blocking).

        Raises
        ------
        OutputBusy
            Another run holds the lock.
        OutputError
            The path names a file, lies under a file, or cannot be created (read-only, full, denied).
        """
        path = self.path
        if path.exists() and not path.is_dir():
            raise OutputError(f"{self.given}: is a file, not a folder (--out names the folder to write into)")
        for up in path.parents:  # a file on the way: say so (mkdir would say "File exists")
            if up.exists():
                if not up.is_dir():
                    raise OutputError(f"{self.given}: {up} is a file, not a folder")
                break
        for _attempt in range(5):
            try:
                path.parent.mkdir(parents=True, exist_ok=True)
                try:
                    path.mkdir()
                    self._created = True
                except FileExistsError:
                    pass
                fd = os.open(path, os.O_RDONLY | os.O_DIRECTORY | getattr(os, "O_CLOEXEC", 0))
            except OSError as exc:
                raise OutputError(f"{self.given}: cannot create the output folder ({_one_line(exc)})") from None
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                os.close(fd)
                raise OutputBusy(f"{self.given}: another dzc run is writing this folder; wait for it to end "
                                 f"or choose another --out") from None
            except OSError:
                pass  # a file system without flock: work unlocked, the swap still keeps the folder whole
            try:
                same = os.stat(path).st_ino == os.fstat(fd).st_ino
            except OSError:
                same = False
            if same:
                self._fd = fd
                self._remove_stale()
                return self
            os.close(fd)  # another run swapped the folder between our open and our lock: lock the new one
        raise OutputBusy(f"{self.given}: the folder keeps changing under this run (another dzc run?)")

    def release(self) -> None:
        """Unlock; a folder this run created and never filled is removed again."""
        if self._fd is None:
            return
        if self._created and not self._committed:
            try:
                self.path.rmdir()
            except OSError:
                pass
        os.close(self._fd)  # closing the descriptor releases the flock
        self._fd = None

    def __enter__(self) -> OutputFolder:
        return self.acquire()

    def __exit__(self, *exc) -> None:
        self.release()

    def _remove_stale(self) -> None:
        """Staging folders of killed runs on this folder (under our lock nobody else owns them)."""
        prefix = f".{self.path.name}"
        try:
            siblings = list(self.path.parent.iterdir())
        except OSError:
            return
        for p in siblings:
            name = p.name
            if name.startswith(prefix) and (name.startswith(prefix + _STAGE_TAG) or name.startswith(prefix + _OLD_TAG)):
                try:
                    _remove_tree(p)
                except OSError:
                    pass

    # ------------------------------------------------------------------ content
    def check_replaceable(self, nested: bool = False) -> None:
        """Refuse to replace a folder holding the run's inputs or files dzc did not write.

        ``nested``: the folder of several cycles, which may hold only cycle folders (earlier runs').
        """
        here = str(self.path)
        for inp in self.inputs:
            if _inside(inp, here):
                raise OutputError(f"{self.given}: holds the input {inp}; dzc never writes into its inputs: "
                                  f"choose another --out")
        try:
            entries = sorted(os.listdir(self.path))
        except OSError as exc:
            raise OutputError(f"{self.given}: cannot read the output folder ({_one_line(exc)})") from None
        if nested:
            foreign = [e for e in entries if e.startswith(".") or not (self.path / e).is_dir()
                       or (self.path / e).is_symlink() or not set(os.listdir(self.path / e)) <= OUTPUT_ENTRIES]
        else:
            foreign = [e for e in entries if e not in OUTPUT_ENTRIES]
        if foreign:
            more = f" and {len(foreign) - 1} more" if len(foreign) > 1 else ""
            raise OutputError(f"{self.given}: holds {excerpt(foreign[0])}{more}, which dzc did not write; "
                              f"choose an empty or new folder for --out")

    def stage(self) -> Path:
        """A new, empty, hidden staging folder beside the output folder."""
        try:
            staging = Path(tempfile.mkdtemp(dir=self.path.parent, prefix=f".{self.path.name}{_STAGE_TAG}"))
            mask = os.umask(0o022)
            os.umask(mask)
            os.chmod(staging, 0o777 & ~mask)  # the permissions of a plain mkdir, not mkdtemp's 0700
            return staging
        except OSError as exc:
            raise OutputError(f"{self.given}: cannot write beside the output folder ({_one_line(exc)})") from None

    def commit(self, staging: Path, check: bool = True, nested: bool = False) -> None:
        """Swap ``staging`` in as the output folder; the previous content is removed."""
        if check:
            self.check_replaceable(nested)
        _fsync_dir(staging)
        try:
            if _exchange(staging, self.path):
                old = staging  # after the exchange the previous content lives at the staging name
            else:
                old = self.path.parent / staging.name.replace(_STAGE_TAG, _OLD_TAG)
                os.rename(self.path, old)
                try:
                    os.rename(staging, self.path)
                except OSError:
                    os.rename(old, self.path)  # put the previous content back
                    raise
        except OSError as exc:
            raise OutputError(f"{self.given}: cannot move the new output in place ({_one_line(exc)})") from None
        self._committed = True
        _fsync_dir(self.path.parent)
        try:
            _remove_tree(old)
        except OSError:
            pass  # left for the next run on this folder to remove

    def write(self, fill: Callable[[Path], object], carry: Iterable[str] = (), check: bool = True):
        """Stage, ``fill(staging)``, commit; returns what ``fill`` returned.

        ``carry`` names entries of the current folder to keep (hard links, else copies):
        ``dzc report DIR`` carries everything but the report.
        """
        staging = self.stage()
        try:
            for name in carry:
                src = self.path / name
                if src.is_dir() and not src.is_symlink():
                    shutil.copytree(src, staging / name, symlinks=True, copy_function=_link_or_copy)
                elif src.exists() or src.is_symlink():
                    _link_or_copy(src, staging / name)
            value = fill(staging)
            self.commit(staging, check=check)
            return value
        except OutputError:
            raise
        except OSError as exc:
            raise OutputError(f"{self.given}: cannot write the output ({_one_line(exc)})") from None
        finally:
            try:
                _remove_tree(staging)  # gone after a commit; a failed run's partial files
            except OSError:
                pass


def _link_or_copy(src, dst) -> None:
    if os.path.islink(src):
        os.symlink(os.readlink(src), dst)
        return
    try:
        os.link(src, dst)
    except OSError:
        shutil.copy2(src, dst)


# ---------------------------------------------------------------------- content of a cycle's folder
def frame_csv(position: int, frame_input, frame_result, catalog) -> str:
    """CSV of one frame's detections with their identification (every detection; id and what follows empty if none).

    Columns (format 1.0, ``docs/outputs.md``): ``position, x_px, y_px, flux, <id>, mag, method, residual_px,
    ra_deg, dec_deg``; ``<id>`` names the catalog's ids (``hip`` for Hipparcos-2, ``gaia_dr3_source_id``),
    RA/Dec are the catalog star's (ICRS, catalog epoch).
    """
    from .results import csv_id_column, star_columns

    c = star_columns(frame_input, frame_result, catalog)
    lines = [f"position,x_px,y_px,flux,{csv_id_column(catalog.name)},mag,method,residual_px,ra_deg,dec_deg"]
    for i in range(len(c["x"])):
        sid = int(c["id"][i])
        known = sid and np.isfinite(c["ra_deg"][i])
        lines.append(",".join([
            str(position), f"{c['x'][i]:.4f}", f"{c['y'][i]:.4f}", f"{c['flux'][i]:.4f}",
            str(sid) if sid else "",
            f"{c['mag'][i]:.3f}" if known else "",
            c["method"][i] if sid else "",
            f"{c['residual_px'][i]:.4f}" if sid else "",
            f"{c['ra_deg'][i]:.8f}" if known else "",
            f"{c['dec_deg'][i]:.8f}" if known else "",
        ]))
    return "\n".join(lines) + "\n"


def _write_files(out_dir: Path, cycle, result, doc: dict, station_doc: dict | None = None,
                 write_wcs: bool = True) -> Path:
    """The files of a solved cycle into the folder ``out_dir`` (``result.json`` last); returns its path."""
    from ..cycle import frame_tilt  # the same tilt the cycle used
    from .wcs import frame_wcs, time_cards, wcs_header_bytes

    out = Path(out_dir)
    catalog = load_catalog(cycle.catalog)
    times = {f.get("position"): f for f in doc.get("frames", ())}  # start_utc / exposure_s where known
    for fin, fres in zip(cycle.frames, result.frames):
        atomic_write_text(out / "frames" / f"frame_{fin.position:02d}.csv", frame_csv(fin.position, fin, fres, catalog))
        if write_wcs and fres.solution:
            # cards written by dzc.io.wcs itself: astropy.io.fits and astropy.wcs cost ~0.4 s to import
            wcs = frame_wcs(fres.solution, cycle.camera, frame_tilt(fin, cycle.camera), instant_from_iso(fin.time_utc),
                            getattr(getattr(result, "prior", None), "site", None) or cycle.site)  # its field's site
            known = times.get(fin.position, {})
            extra = [("DZC-POS", fin.position), ("IMAGEW", cycle.camera.width_px), ("IMAGEH", cycle.camera.height_px),
                     *time_cards(fin.time_utc, known.get("start_utc"), known.get("exposure_s"))]
            atomic_write_bytes(out / "wcs" / f"frame_{fin.position:02d}.wcs", wcs_header_bytes(wcs, extra))
    if station_doc is not None:
        from .results import FORMAT_VERSION

        atomic_write_text(out / "station.json", json.dumps({"format_version": FORMAT_VERSION, **station_doc}, indent=1))
    return atomic_write_text(out / "result.json", json.dumps(doc, indent=1))


def write_outputs(out_dir: str | os.PathLike, cycle, result, doc: dict, station_doc: dict | None = None,
                  write_wcs: bool = True, *, report: bool = False, inputs: Iterable[str | os.PathLike] = (),
                  folder: OutputFolder | None = None) -> Path:
    """Write a solved cycle into ``out_dir``, whole or not at all; returns the path of ``result.json``.

    Size exemption: nine parameters, the solved cycle's three pieces and its document, then options
    that are keyword-only with defaults (a caller sets one or two); bundling them would only rename them.

    Parameters
    ----------
    report : bool or str
        Also draw the report (``report.html``, ``plots/``) before the folder is swapped in: a level of
        :mod:`dzc.report.draw` (``none``, ``summary``, ``full``; True is ``full``), its per-frame
        figures in up to two processes.
    inputs : iterable of path-like
        The cycle's input files (manifest, star lists, images): a folder holding one is refused.
    folder : OutputFolder, optional
        The folder's lock when the caller already holds it (``dzc solve`` locks before solving).

    Raises
    ------
    OutputError
        One line: the folder is busy, names a file, holds inputs or foreign files, or a write
        failed (read-only, full disk); the previous content of ``out_dir`` is then unchanged.
    """
    held: list = []

    def fill(staging: Path) -> None:
        held.extend(write_cycle_folder(staging, cycle, result, doc, station_doc, write_wcs, report=report,
                                       report_jobs=REPORT_JOBS))

    own = folder is None
    target = OutputFolder(out_dir, inputs) if own else folder
    if not own and inputs:
        target.add_inputs(inputs)
    if own:
        target.acquire()
    try:
        target.check_replaceable()  # before the work: a refused folder costs nothing
        target.write(fill)
    finally:
        if own:
            target.release()
    emit_warnings(held)
    return Path(out_dir) / "result.json"


def write_cycle_folder(folder: Path, cycle, result, doc: dict, station_doc: dict | None = None,
                       write_wcs: bool = True, report: bool | str = False, report_jobs: int = 1) -> list:
    """The files of one cycle (and its report) into ``folder``, a part of a staging folder.

    ``report``: the report level (``none``, ``summary``, ``full``; True is ``full``, False ``none``);
    ``report_jobs``: processes drawing its per-frame figures. Returns the warnings of plots that
    could not be drawn, held (:func:`emit_warnings`) until the folder is in place, so that a failed
    write (full disk: every plot fails) stays one line.
    """
    _write_files(Path(folder), cycle, result, doc, station_doc, write_wcs)
    level = "full" if report is True else (report or "none")
    if level == "none":
        return []  # matplotlib is never imported then
    from ..report import write_report

    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        write_report(folder, doc, strict_io=True, level=level, jobs=report_jobs)
    return list(caught)


def emit_warnings(held: list) -> None:
    """Issue warnings :func:`write_cycle_folder` held."""
    for w in held:
        warnings.warn_explicit(w.message, w.category, w.filename, w.lineno)


def rebuild_report(out_dir: str | os.PathLike) -> Path:
    """Redraw ``out_dir``'s report from its ``result.json`` and swap the folder in whole; returns report.html."""
    from ..report import REPORT_NAME, load_result, write_report

    with OutputFolder(out_dir) as target:
        keep = [e for e in os.listdir(target.path) if e not in (REPORT_NAME, "plots")]
        target.write(lambda staging: write_report(staging, load_result(staging), strict_io=True, jobs=REPORT_JOBS),
                     carry=keep, check=False)
    return Path(out_dir) / REPORT_NAME
