"""User catalogs: imported once into dzc's cache, memory-mapped, searched by cells.

Layout: ``cache_dir()/catalogs/NAME/`` holds ``stars.npy`` (``STAR_DTYPE``, sorted by the
cells of :mod:`dzc.catalog.cells`), ``offsets.npy`` (first row of each cell), ``id_order.npy``
(rows sorted by id) and ``meta.json`` (source, epoch, counts, CRC-32 of ``stars.npy``'s data).
An import builds a hidden folder and renames it into place, so a catalog is either complete
or absent.

Import is chunked: rows are converted chunk by chunk and appended to a temporary file; the
final sorts need ~25 bytes a star (cell numbers, their order, the ids and theirs) besides the
memory-mapped files.
"""

from __future__ import annotations

import json
import os
import re
import shutil
import tempfile
import time
import warnings
import zlib
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..errors import CatalogError
from . import NO_PARALLAX, NO_PM  # noqa: F401  (the flags bits are defined with STAR_DTYPE)
from .cells import CellGrid, cell_offsets
from .readers import detect_format, integer_ids, parse_columns, read_chunks

STORE_FORMAT = 1
NAME_PATTERN = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._-]{0,63}$")


@dataclass(frozen=True)
class ImportResult:
    """What an import stored: the catalog's name and folder, its ``meta.json`` as a dict."""

    name: str
    folder: Path
    meta: dict


def store_dir() -> Path:
    from . import cache_dir

    return cache_dir() / "catalogs"


def check_name(name: str, bundled: tuple[str, ...]) -> str:
    if not isinstance(name, str) or not NAME_PATTERN.match(name):
        raise CatalogError(f"catalog name {name!r}: use letters, digits, '.', '_' or '-' (at most 64)")
    if name in bundled:
        raise CatalogError(f"catalog name {name!r} is a bundled catalog; choose another name")
    try:
        detect_format(Path(name))
    except CatalogError:
        return name
    raise CatalogError(f"catalog name {name!r} ends like a file name; a manifest would read it as a path")


def _epoch_of(chunk: dict, epoch_jyear: float | None, source: Path) -> float:
    """The catalog epoch: ``epoch_jyear`` if given, else the most common row epoch of the first chunk (of a
    tie, the latest)."""
    if epoch_jyear is not None:
        return float(epoch_jyear)
    ep = chunk.get("epoch")
    ep = ep[np.isfinite(ep)] if ep is not None else np.zeros(0)
    if len(ep) == 0:
        raise CatalogError(f"{source}: no epoch column (ref_epoch) and no --epoch given (e.g. --epoch 2000.0)")
    values, counts = np.unique(ep, return_counts=True)
    return float(values[counts == counts.max()].max())  # the most common; of a tie, the latest


def _move_to_epoch(ra_rad, dec_rad, pmra, pmdec, plx, from_jyear, to_jyear):
    """Rows at other epochs moved to the catalog epoch (``erfa.pmsafe``, radial velocity 0)."""
    import erfa

    mas = np.deg2rad(1.0 / 3.6e6)
    a1, b1 = erfa.epj2jd(from_jyear)
    a2, b2 = erfa.epj2jd(np.full_like(from_jyear, to_jyear))
    with np.errstate(all="ignore"), warnings.catch_warnings():
        warnings.simplefilter("ignore", erfa.ErfaWarning)
        ra2, dec2, pmr2, pmd2, px2, _rv = erfa.pmsafe(ra_rad, dec_rad, pmra * mas / np.cos(dec_rad), pmdec * mas,
                                                       np.clip(plx, 0, None) / 1000.0, 0.0, a1, b1, a2, b2)
    return ra2, dec2, pmr2 * np.cos(dec2) / mas, pmd2 / mas


def chunk_to_stars(chunk: dict, first_row: int, epoch_jyear: float, ignore_pm: bool = False):
    """One chunk of canonical columns -> (``STAR_DTYPE`` rows kept, counts of rows dropped by reason).

    Degrees -> radians; missing proper motions set to 0 and flagged ``NO_PM``, missing parallaxes to 0
    (``NO_PARALLAX``); rows at another epoch moved to ``epoch_jyear``; rows without a position or a
    magnitude dropped.
    """
    from . import STAR_DTYPE

    n = len(chunk["ra"])
    nan = np.full(n, np.nan)
    ra, dec, mag = (np.asarray(chunk[k], float) for k in ("ra", "dec", "mag"))
    pmra, pmdec = (nan if ignore_pm else np.asarray(chunk.get(k, nan), float) for k in ("pmra", "pmdec"))
    plx = np.asarray(chunk.get("parallax", nan), float)
    no_pm = ~(np.isfinite(pmra) & np.isfinite(pmdec))
    pmra, pmdec = np.where(no_pm, 0.0, pmra), np.where(no_pm, 0.0, pmdec)
    no_plx = ~np.isfinite(plx)
    plx = np.where(no_plx, 0.0, plx)
    ids = integer_ids(chunk["id"], first_row) if "id" in chunk else np.arange(first_row + 1, first_row + n + 1)
    good_pos = np.isfinite(ra) & np.isfinite(dec) & (np.abs(dec) <= 90.0)
    good = good_pos & np.isfinite(mag)
    ra_rad, dec_rad = np.deg2rad(np.mod(np.where(good, ra, 0.0), 360.0)), np.deg2rad(np.where(good, dec, 0.0))
    row_epoch = np.asarray(chunk.get("epoch", nan), float)
    move = good & ~no_pm & np.isfinite(row_epoch) & (np.abs(row_epoch - epoch_jyear) > 1e-6)
    if move.any():
        r2, d2, p1, p2 = _move_to_epoch(ra_rad[move], dec_rad[move], pmra[move], pmdec[move], plx[move],
                                        row_epoch[move], epoch_jyear)
        ra_rad[move], dec_rad[move], pmra[move], pmdec[move] = np.mod(r2, 2 * np.pi), d2, p1, p2
    out = np.zeros(int(good.sum()), dtype=STAR_DTYPE)
    out["id"], out["ra_rad"], out["dec_rad"] = ids[good], ra_rad[good], dec_rad[good]
    out["parallax_mas"], out["pm_ra_cosdec_mas_yr"], out["pm_dec_mas_yr"] = plx[good], pmra[good], pmdec[good]
    out["mag"] = mag[good]
    out["flags"] = np.where(no_pm[good], NO_PM, 0) | np.where(no_plx[good], NO_PARALLAX, 0)
    dropped = {"no_position": int((~good_pos).sum()), "no_magnitude": int((good_pos & ~np.isfinite(mag)).sum())}
    return out, dropped


def import_catalog(path, name: str, *, fmt: str | None = None, columns: str | dict | None = None,
                   epoch_jyear: float | None = None, mag_limit: float | None = None, ignore_pm: bool = False,
                   chunk_rows: int = 1_000_000) -> ImportResult:
    """Import a star table into dzc's catalog cache under ``name`` (replacing one of that name).

    Parameters
    ----------
    path : path-like
        A Gaia archive table (CSV, ECSV, FITS, VOTable; its column names as they are), any CSV with
        a column mapping, or Tycho-2's ``tyc2.dat``.
    name : str
        The name manifests and ``dzc catalog info`` use.
    fmt : {"csv", "ecsv", "fits", "votable", "tycho2"}, optional
        Default: from the file name.
    columns : str or dict, optional
        ``"id=ID,ra=RAJ2000,dec=DEJ2000,pmra=pmRA,pmdec=pmDE,mag=Vmag"`` (degrees, mas/yr with
        the cos(dec) factor, mas); keys not given take the Gaia archive's column names.
    epoch_jyear : float, optional
        Epoch of the positions where the file has no ``ref_epoch`` (e.g. 2000.0 for UCAC4, Tycho-2).
    mag_limit : float, optional
        Drop fainter stars.
    ignore_pm : bool
        Store no proper motions (every star flagged ``NO_PM``), e.g. to measure what they change.
    chunk_rows : int
        Rows converted at a time (memory bound of CSV, FITS and Tycho-2 imports).

    Returns
    -------
    ImportResult

    Raises
    ------
    CatalogError
        Unreadable file, missing columns, duplicate ids, bad name.
    """
    from . import CATALOG_NAMES

    source = Path(path)
    check_name(name, CATALOG_NAMES)
    if not source.is_file():
        raise CatalogError(f"{source}: no such catalog file")
    fmt = fmt or detect_format(source)
    mapping = parse_columns(columns) if not isinstance(columns, dict) else dict(columns)
    if fmt == "tycho2" and epoch_jyear is None:
        from .readers import TYCHO2_EPOCH_JYEAR

        epoch_jyear = TYCHO2_EPOCH_JYEAR
    t0 = time.perf_counter()
    store_dir().mkdir(parents=True, exist_ok=True)
    build = Path(tempfile.mkdtemp(dir=store_dir(), prefix=f".{name}."))
    try:
        meta = _build(source, fmt, mapping, build, epoch_jyear, mag_limit, ignore_pm, chunk_rows)
        meta.update(name=name, source=str(source.resolve()), source_size=source.stat().st_size,
                    source_mtime=int(source.stat().st_mtime), format=fmt, columns=mapping,
                    import_s=round(time.perf_counter() - t0, 3), created_utc=time.strftime("%Y-%m-%dT%H:%M:%SZ",
                                                                                           time.gmtime()))
        (build / "meta.json").write_text(json.dumps(meta, indent=1))
        final = store_dir() / name
        _replace_folder(build, final)
    except BaseException:
        shutil.rmtree(build, ignore_errors=True)
        raise
    return ImportResult(name, final, meta)


def _replace_folder(build: Path, final: Path) -> None:
    """Put ``build`` where ``final`` is, replacing it (the old one is renamed aside first, then removed)."""
    old = None
    if final.exists():
        old = final.with_name(f".{final.name}.old-{os.getpid()}-{time.time_ns()}")
        try:
            os.replace(final, old)
        except FileNotFoundError:  # another process moved it away meanwhile
            old = None
    try:
        os.replace(build, final)
    except OSError:  # another process put its (equal) import there in between: keep that one
        if not (final / "meta.json").is_file():
            raise
        shutil.rmtree(build, ignore_errors=True)
    if old is not None:
        shutil.rmtree(old, ignore_errors=True)


def _build(source, fmt, mapping, build: Path, epoch_jyear, mag_limit, ignore_pm, chunk_rows) -> dict:
    """Read, convert and append the chunks to a raw file, then sort it into the store files."""
    from . import STAR_DTYPE

    raw_path = build / "raw.bin"
    n_rows = n_stars = 0
    dropped = {"no_position": 0, "no_magnitude": 0, "fainter": 0}
    epoch = epoch_jyear
    with open(raw_path, "wb") as raw:
        for chunk in read_chunks(source, fmt, mapping, chunk_rows):
            if epoch is None:
                epoch = _epoch_of(chunk, None, source)
            stars, lost = chunk_to_stars(chunk, n_rows, epoch, ignore_pm)
            n_rows += len(chunk["ra"])
            for k, v in lost.items():
                dropped[k] += v
            if mag_limit is not None:
                bright = stars["mag"] <= mag_limit
                dropped["fainter"] += int((~bright).sum())
                stars = stars[bright]
            raw.write(stars.tobytes())
            n_stars += len(stars)
    if n_stars == 0:
        raise CatalogError(f"{source}: no stars with a position and a magnitude ({n_rows} rows read)")
    stars = np.memmap(raw_path, dtype=STAR_DTYPE, mode="r", shape=(n_stars,))
    meta = _write_sorted(stars, build)
    del stars
    raw_path.unlink()
    meta.update(format_version=STORE_FORMAT, epoch_jyear=float(epoch), n_rows_read=n_rows, dropped=dropped)
    return meta


def _write_sorted(stars: np.ndarray, build: Path) -> dict:
    """``stars.npy`` sorted by cell, ``offsets.npy``, ``id_order.npy``; returns the counts for ``meta.json``."""
    from . import STAR_DTYPE

    grid = CellGrid()
    n = len(stars)
    step = 1_000_000
    cells = np.empty(n, np.int32)  # 660,000 cells of 0.25 deg
    for a in range(0, n, step):
        cells[a:a + step] = grid.cell_of(stars["ra_rad"][a:a + step], stars["dec_rad"][a:a + step])
    order = np.argsort(cells, kind="stable")
    cells = cells[order]
    np.save(build / "offsets.npy", cell_offsets(cells, grid))
    del cells
    out = np.lib.format.open_memmap(build / "stars.npy", mode="w+", dtype=STAR_DTYPE, shape=(n,))
    crc = 0
    stats = {"n_no_pm": 0, "n_no_parallax": 0, "mag_min": np.inf, "mag_max": -np.inf,
             "dec_min_deg": np.inf, "dec_max_deg": -np.inf}
    for a in range(0, n, step):
        rows = order[a:a + step]
        perm = np.argsort(rows)
        part = np.empty(len(rows), STAR_DTYPE)
        part[perm] = stars[rows[perm]]  # read the raw file in ascending order
        out[a:a + step] = part
        crc = zlib.crc32(np.ascontiguousarray(part).view(np.uint8), crc)
        _accumulate(stats, part)
    out.flush()
    del order
    ids = np.asarray(out["id"])
    id_order = np.argsort(ids, kind="stable")
    sorted_ids = ids[id_order]
    dup = np.nonzero(sorted_ids[1:] == sorted_ids[:-1])[0]
    if len(dup):
        raise CatalogError(f"{len(dup)} duplicate ids (e.g. {int(sorted_ids[dup[0]])}); map a unique id column")
    np.save(build / "id_order.npy", id_order)
    del out
    return {"n_stars": n, "crc32": f"{crc:08x}", "zone_deg": grid.zone_deg, **stats}


def _accumulate(stats: dict, part: np.ndarray) -> None:
    stats["n_no_pm"] += int(np.count_nonzero(part["flags"] & NO_PM))
    stats["n_no_parallax"] += int(np.count_nonzero(part["flags"] & NO_PARALLAX))
    dec = np.rad2deg(part["dec_rad"])
    stats["mag_min"] = float(min(stats["mag_min"], part["mag"].min()))
    stats["mag_max"] = float(max(stats["mag_max"], part["mag"].max()))
    stats["dec_min_deg"] = float(min(stats["dec_min_deg"], dec.min()))
    stats["dec_max_deg"] = float(max(stats["dec_max_deg"], dec.max()))


def read_meta(name: str) -> dict:
    """``meta.json`` of an imported catalog."""
    path = store_dir() / name / "meta.json"
    try:
        meta = json.loads(path.read_text())
    except FileNotFoundError:
        raise CatalogError(f"no imported catalog {name!r} (dzc catalog list shows them)") from None
    except (OSError, ValueError) as exc:
        raise CatalogError(f"{path}: unreadable ({exc})") from None
    if meta.get("format_version") != STORE_FORMAT:
        raise CatalogError(f"{path}: catalog format {meta.get('format_version')!r}, this dzc reads "
                           f"{STORE_FORMAT}; import it again")
    return meta


def list_imported() -> list[dict]:
    """``meta.json`` of every imported catalog, by name."""
    folder = store_dir()
    if not folder.is_dir():
        return []
    out = []
    for sub in sorted(folder.iterdir()):
        if sub.is_dir() and not sub.name.startswith(".") and (sub / "meta.json").is_file():
            try:
                out.append(read_meta(sub.name))
            except CatalogError:
                continue
    return out


def is_imported(name: str) -> bool:
    return isinstance(name, str) and bool(NAME_PATTERN.match(name)) and (store_dir() / name / "meta.json").is_file()


def open_imported(name: str, verify: bool = True):
    """``(stars memmap, offsets, id_order memmap, meta)`` of an imported catalog (CRC-32 checked)."""
    from . import STAR_DTYPE

    meta = read_meta(name)
    folder = store_dir() / name
    try:
        stars = np.load(folder / "stars.npy", mmap_mode="r")
        offsets = np.load(folder / "offsets.npy")
        id_order = np.load(folder / "id_order.npy", mmap_mode="r")
    except (OSError, ValueError, EOFError) as exc:
        raise CatalogError(f"{folder}: damaged catalog ({exc}); import it again") from None
    grid = CellGrid(meta["zone_deg"])
    if (stars.dtype != STAR_DTYPE or len(stars) != meta["n_stars"] or len(offsets) != grid.n_cells + 1
            or len(id_order) != len(stars)):
        raise CatalogError(f"{folder}: damaged catalog (sizes do not match meta.json); import it again")
    if verify:
        crc = 0
        for a in range(0, len(stars), 1_000_000):
            crc = zlib.crc32(np.ascontiguousarray(stars[a:a + 1_000_000]).view(np.uint8), crc)
        if f"{crc:08x}" != meta["crc32"]:
            raise CatalogError(f"{folder}: damaged catalog (CRC-32 {crc:08x}, meta.json says {meta['crc32']}); "
                               f"import it again")
    return stars, offsets, id_order, meta


def remove_imported(name: str) -> None:
    folder = store_dir() / name
    if not (folder / "meta.json").is_file():
        raise CatalogError(f"no imported catalog {name!r}")
    shutil.rmtree(folder)
