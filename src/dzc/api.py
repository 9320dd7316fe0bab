"""The public API of dzc: :func:`solve` one cycle's manifest, get a :class:`Solution`.

``sol = dzc.solve("manifest.json")``; ``sol.station.lat_deg``, ``sol.station.xi_arcsec``;
``sol.frames[0].stars`` (an astropy Table); ``sol.to_dict()`` is what ``dzc solve manifest.json
--json`` prints. Worked examples: ``docs/api.md`` (run by ``make test``).

The layers underneath (``docs/api.md``): :func:`dzc.io.manifest.load_manifest`,
:func:`dzc.io.load.load_cycle`, :func:`dzc.catalog.load_catalog`,
:func:`dzc.detection.detect_stars`, :func:`dzc.identification.identify_frame`,
:func:`dzc.cycle.solve_cycle`, :func:`dzc.positioning.position_cycle`.
This module is the edge of the core: it times the steps (``stats``) and prints nothing.
"""

from __future__ import annotations

import json
import os
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field, replace
from functools import cached_property, partial
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from .errors import CatalogError, DzcError, SolveError

if TYPE_CHECKING:  # the heavy layers load when solve() runs, not on ``import dzc``
    from astropy.table import Table

    from .catalog import Catalog
    from .cycle import CycleInput, CycleResult, FrameInput, FrameResult
    from .io.manifest import Manifest
    from .positioning import FramePosition, PositioningFailure, StationResult

__all__ = ["Frame", "Solution", "solve"]

#: the name a manifest given as a dict has in error messages (its files are relative to ``base_dir``)
DICT_MANIFEST_NAME = "<manifest>"


@dataclass(frozen=True, repr=False)
class Frame:
    """One frame of a solved cycle.

    Attributes
    ----------
    position : int
        The frame's position in the cycle (the manifest's ``position``).
    status : str
        ``"identified"`` or ``"failed"`` (then ``reason`` says why).
    reason : str or None
    time_utc : str
        Mid-exposure, ISO 8601 UTC.
    rotation_deg : float
        The turn angle of the manifest.
    anchor : int or None
        The anchor frame its common stars came from (common mode), None for an anchor or on its own.
    azimuth_deg : float or None
        Azimuth of the frame's y axis from its fit.
    stars : astropy.table.Table
        Every detection, brightest first: ``x``, ``y`` (pixels, the convention of
        ``docs/conventions.md``), ``flux``, ``id`` (the catalog's id: a HIP number for ``hip2``, a Gaia
        source id for ``gaia-dr3``; 0 where unidentified), ``method`` (``anchor``, ``common``, ``new``,
        ``independent``; ``""`` where unidentified), ``residual_px`` (measured minus fitted, NaN where
        unidentified), ``ra_deg``, ``dec_deg`` and ``mag`` of the catalog star (ICRS, catalog epoch; NaN
        where unidentified).
    positioning : dzc.positioning.FramePosition or None
        The frame's part in the station fit (its zenith, residual, status there).
    stats : dict
        Counters of the identification (triangles, common and new stars, rms).
    """

    position: int
    status: str
    reason: str | None
    time_utc: str
    rotation_deg: float
    anchor: int | None
    azimuth_deg: float | None
    positioning: "FramePosition | None"
    stats: dict
    _stars_of: "Callable[[], Table]" = field(repr=False, compare=False)

    @cached_property
    def stars(self) -> "Table":
        """The detections as an astropy Table (built on first use: astropy.table is not imported before)."""
        return self._stars_of()

    @property
    def focal_length_px(self) -> float | None:
        """The focal length this frame's fit measures (pixels; None where it was not identified)."""
        return self.stats.get("focal_length_px")

    @property
    def n_identified(self) -> int:
        """Detections with a catalog id."""
        return int((np.asarray(self.stars["id"]) != 0).sum())

    def __repr__(self) -> str:
        counts = {m: int((np.asarray(self.stars["method"]) == m).sum()) for m in ("common", "new")}
        how = (f", {counts['common']} common + {counts['new']} new from frame {self.anchor}" if self.anchor else "")
        tail = f": {self.reason}" if self.reason else ""
        return (f"Frame({self.position}, {self.status}, {self.n_identified}/{len(self.stars)} stars identified"
                f"{how}, {self.time_utc}{tail})")


@dataclass(frozen=True, repr=False)
class Solution:
    """A solved cycle: the station and every frame's stars.

    Attributes
    ----------
    mode : str
        ``"common"`` or ``"independent"``.
    station : dzc.positioning.StationResult or dzc.positioning.PositioningFailure
        ``lat_deg``, ``lon_deg``, ``lat_sigma_arcsec``, ``lon_sigma_arcsec``, ``xi_arcsec``,
        ``eta_arcsec``, ``xi_sigma_arcsec``, ``eta_sigma_arcsec``, ``quality`` (``"ok"`` /
        ``"suspect"``), ``warnings``, ...; a falsy ``PositioningFailure`` (``.reason``) when no station
        could be determined. ``station.status`` is ``"ok"`` or ``"failed"``.
    frames : tuple of Frame
        In the manifest's order.
    manifest : dzc.io.manifest.Manifest
    cycle : dzc.cycle.CycleInput
        The measurements (what :func:`dzc.io.load.load_cycle` read).
    result : dzc.cycle.CycleResult
        The identification (what :func:`dzc.cycle.solve_cycle` returned).
    catalog : dzc.catalog.Catalog
    """

    mode: str
    station: "StationResult | PositioningFailure"
    frames: tuple[Frame, ...]
    manifest: "Manifest"
    cycle: "CycleInput"
    result: "CycleResult"
    catalog: "Catalog"
    document: dict

    @property
    def focal_length_mm(self) -> float | None:
        """The cycle's fitted focal length (mm): the median of its identified frames' fits (the written
        one may be up to 10 % off); None when no frame was identified."""
        f_px = self.result.stats.get("focal_length_px")
        if f_px is None or not np.isfinite(f_px):
            return None
        return float(f_px) * self.cycle.camera.pixel_size_um / 1000.0

    def to_dict(self) -> dict:
        """The JSON document of the cycle: what ``dzc solve MANIFEST --json`` prints (a fresh copy).

        Its format is ``docs/outputs.md`` (``result.json``), versioned by ``format_version`` and
        described by the JSON Schema ``dzc/data/result.schema.json``.
        """
        return _json_copy(self.document)

    def write(self, out_dir: str | os.PathLike, *, report: bool = True) -> Path:
        """Write the output folder of ``dzc solve --out`` (``docs/outputs.md``); returns ``result.json``'s path."""
        from .io.output import write_outputs

        doc = self.to_dict()
        return write_outputs(out_dir, self.cycle, self.result, doc, station_doc=doc.get("station"), report=report)

    def __repr__(self) -> str:
        st = self.result.stats
        head = (f"Solution({self.mode} mode, {self.document.get('manifest', 'cycle')}: "
                f"{st['n_frames_identified']}/{st['n_frames']} frames identified, {st['n_identified_stars']} stars "
                f"({st['n_common']} common, {st['n_new']} new), anchors {list(self.result.anchors)})")
        station = repr(self.station) if self.station else f"station not determined: {self.station.reason}"
        lines = [head, station] + [f"  {f!r}" for f in self.frames]
        return "\n".join(lines)


def _json_copy(obj):
    """``json.loads(json.dumps(obj))`` at a third of its cost: dicts, lists and plain scalars copied as they are
    (what a dzc document holds); anything else (tuples, numpy scalars, keys that are not strings) as json
    turns it."""
    kind = type(obj)
    if kind is dict:
        return {k if type(k) is str else _json_key(k): _json_copy(v) for k, v in obj.items()}
    if kind is list:
        return [_json_copy(v) for v in obj]
    if kind is str or kind is float or kind is int or kind is bool or obj is None:
        return obj
    return json.loads(json.dumps(obj))


def _json_key(key) -> str:
    return next(iter(json.loads(json.dumps({key: None}))))


def solve(manifest: "str | os.PathLike | Mapping | Manifest", *, mode: str = "common",
          base_dir: str | os.PathLike | None = None, catalog: "str | Catalog | None" = None,
          progress: Callable[[str], Any] | None = None, compare: bool = False) -> Solution:
    """Identify every star of one positioning cycle and compute the station.

    Parameters
    ----------
    manifest : path-like, dict or dzc.io.manifest.Manifest
        A manifest file (JSON or TOML), a manifest document already parsed, or a loaded manifest
        (:func:`dzc.io.manifest.load_manifest`).
    mode : {"common", "independent"}
        ``"common"``: anchors on their own, the other frames by their common stars (the paper's
        method); ``"independent"``: every frame on its own.
    base_dir : path-like, optional
        For a dict: the folder its star lists and images are relative to (default: the current
        folder). A file's own folder is its base; giving both is an error.
    catalog : str or dzc.catalog.Catalog, optional
        The catalog to identify with: the manifest's (``"hip2"``, ``"gaia-dr3"``, an imported
        catalog's name or a catalog file's path) when not given.
    progress : callable, optional
        Called with a note after each frame is read.
    compare : bool
        Also solve in the other mode and add its counters under ``"comparison"`` (the report's table).

    Returns
    -------
    Solution

    Raises
    ------
    dzc.InputError
        A malformed manifest, star list or image (one line naming file and field).
    dzc.CatalogError
        The catalog cannot be found or read.
    dzc.SolveError
        An internal failure of dzc (not the input's fault).
    """
    from .io.load import ImageReading, load_cycle

    if mode not in ("common", "independent"):
        raise ValueError(f"mode must be 'common' or 'independent', got {mode!r}")
    t0 = time.perf_counter()
    loaded = _manifest(manifest, base_dir)
    # the images are read on worker processes meanwhile: the catalog and the identification's modules
    # load while they work, then this process reads the images left
    reading = ImageReading(loaded)
    try:
        cat = _catalog(catalog, loaded.catalog)
        from . import cycle as _cycle, positioning as _positioning  # noqa: F401
    except BaseException:
        reading.close()
        raise
    cycle, loaded, io_stats = load_cycle(loaded, progress=progress, reading=reading)
    if cat.name != cycle.catalog:
        cycle = replace(cycle, catalog=cat.name)
    extra = {"load_ms": (time.perf_counter() - t0) * 1000}
    if io_stats.get("n_images"):
        extra["detect_ms"] = io_stats["detect_ms"]
    cycle, result, station, extra["position_ms"], other = _run_core(cycle, mode, cat, compare)
    doc = _document(cycle, result, station, extra, io_stats, str(manifest if _is_path(manifest) else loaded.path))
    if other is not None:
        doc["comparison"] = {other.mode: other.stats}
    frames = _frames(cycle, result, station, cat, doc)
    return Solution(mode, station, frames, loaded, cycle, result, cat, doc)


def _is_path(obj) -> bool:
    return isinstance(obj, (str, os.PathLike))


def _manifest(manifest, base_dir) -> "Manifest":
    """A loaded manifest from a path, a dict or a Manifest."""
    from .io.manifest import Manifest, load_manifest, manifest_from_document

    if isinstance(manifest, Manifest):
        if base_dir is not None:
            raise TypeError("dzc.solve: base_dir is for a manifest given as a dict (a loaded one has its paths)")
        return manifest
    if isinstance(manifest, Mapping):
        return manifest_from_document(dict(manifest), Path(base_dir or ".") / DICT_MANIFEST_NAME)
    if _is_path(manifest):
        if base_dir is not None:
            raise TypeError("dzc.solve: base_dir is for a manifest given as a dict (a file's base is its folder)")
        return load_manifest(manifest)
    raise TypeError(f"dzc.solve: manifest must be a path, a dict or a Manifest, not {type(manifest).__name__}")


def _catalog(catalog, name: str) -> "Catalog":
    from .catalog import CATALOG_NAMES, Catalog, known_catalog, load_catalog

    if isinstance(catalog, Catalog):
        return catalog
    if catalog is not None and not known_catalog(catalog):
        raise CatalogError(f"dzc.solve: unknown catalog {catalog!r}; choose one of {', '.join(CATALOG_NAMES)} "
                           f"or pass a dzc.catalog.Catalog")
    return load_catalog(catalog or name)


def _run_core(cycle, mode: str, catalog, compare: bool):
    """Identification and positioning; an exception that is not a :class:`DzcError` is an internal failure."""
    from .cycle import solve_cycle
    from .positioning import position_cycle

    step = "identification"
    try:
        result = solve_cycle(cycle, mode, catalog=catalog)
        step = "positioning"
        t1 = time.perf_counter()
        station = position_cycle(cycle, result, catalog=catalog)
        lens = getattr(station, "distortion", None)
        if lens and lens.source == "fitted":  # the lens fitted: identify and position again with it
            cycle, result, station = _with_distortion(cycle, mode, catalog, lens)
        position_ms = (time.perf_counter() - t1) * 1000
        step = "the comparison run"
        other = solve_cycle(cycle, "independent" if mode == "common" else "common", catalog=catalog) if compare else None
    except DzcError:
        raise
    except Exception as exc:  # a singular matrix inside a fit is dzc's failure, not bad input
        text = str(exc).splitlines()[0] if str(exc).strip() else ""
        raise SolveError(f"internal failure in {step}: {exc.__class__.__name__}: {text}") from exc
    return cycle, result, station, position_ms, other


def _with_distortion(cycle, mode: str, catalog, lens):
    """The cycle identified and positioned again with the fitted lens distortion ``lens`` in its camera.

    The residuals of every frame and the station then come from undistorted pixels; the station
    reports the fit (coefficients, sigmas, test) that put the distortion there.
    """
    from .cycle import solve_cycle
    from .positioning import position_cycle

    cycle = replace(cycle, camera=replace(cycle.camera, distortion=lens.distortion))
    result = solve_cycle(cycle, mode, catalog=catalog)
    station = position_cycle(cycle, result, catalog=catalog)
    return cycle, result, replace(station, distortion=lens) if station else station


def _document(cycle, result, station, extra: dict, io_stats: dict, name: str) -> dict:
    """The JSON document of ``dzc solve --json`` (``docs/outputs.md``)."""
    from .io.results import cycle_document

    doc = cycle_document(cycle, result, extra)
    doc["station"] = station.to_document()  # {"status": "failed", "reason": ...} when it failed
    if getattr(result, "prior", None) is not None:  # the prior failed: the zenith seen (dzc.positioning.diagnosis)
        doc["prior"] = result.prior.to_document()
    doc["manifest"] = name
    for fr in doc["frames"]:  # exposure start / mid-exposure per frame: result.json and the WCS files' time cards
        fr.update(io_stats.get("frame_times", {}).get(fr["position"], {}))
    return doc


def _frames(cycle, result, station, catalog, doc: dict) -> tuple[Frame, ...]:
    positions = {fp.position: fp for fp in getattr(station, "frames", ())}
    out = []
    for fin, fres, fdoc in zip(cycle.frames, result.frames, doc["frames"]):
        out.append(Frame(position=fin.position, status=fres.status, reason=fres.reason, time_utc=fin.time_utc,
                         rotation_deg=fin.rotation_deg, anchor=fres.anchor, azimuth_deg=fres.azimuth_deg,
                         positioning=positions.get(fin.position), stats=fdoc["stats"],
                         _stars_of=partial(stars_table, fin, fres, catalog)))
    return tuple(out)


def stars_table(frame_input: "FrameInput", frame_result: "FrameResult", catalog: "Catalog") -> "Table":
    """One frame's detections with their identification and catalog places, as an astropy Table.

    Columns: ``x``, ``y`` (pix), ``flux``, ``id`` (0: unidentified), ``method``, ``residual_px`` (pix),
    ``ra_deg``, ``dec_deg`` (deg, ICRS at the catalog epoch), ``mag``; NaN where unidentified.
    """
    from astropy.table import Table

    from .io.results import star_columns

    columns = star_columns(frame_input, frame_result, catalog)
    table = Table(columns, meta={"position": int(frame_input.position), "catalog": catalog.name,
                                 "catalog_epoch_jyear": catalog.epoch_jyear})
    for name, unit in (("x", "pix"), ("y", "pix"), ("residual_px", "pix"), ("ra_deg", "deg"), ("dec_deg", "deg"),
                       ("mag", "mag")):
        table[name].unit = unit
    return table
