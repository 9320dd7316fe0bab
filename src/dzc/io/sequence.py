"""A folder of FITS frames + an instrument profile -> cycle manifests (``dzc manifest``).

Each frame's header gives, through the profile's keywords
(:mod:`dzc.io.instrument`), its exposure start and length (hence its
mid-exposure), turn angle, tilt (or the tilt log does), site and, if the
camera writes one, its position in the cycle.

Splitting a night's stream into cycles
--------------------------------------
Frames are taken in the order of their exposure start; a frame starts a new
cycle when, with respect to the frame before it,

1. the pause between the two exposure starts exceeds ``cycles.max_gap_s``;
2. ``keywords.position`` is set and the position does not increase (the
   camera's counter restarted);
3. ``cycles.turn_sequence_deg`` is set and the frame's turn angle is not the
   next angle of the sequence (within ``cycles.turn_tolerance_deg``): the
   sequence restarted, or was complete and repeats;
4. ``cycles.frames_per_cycle`` is set and the cycle already has that many frames.

A cycle's first frame takes the first place of the turn sequence its angle
matches (an angle in no place is an error).  Turns alone cannot end a cycle
cut short just before a place whose angle is also the first one (the seed's
schedule has 180 deg at places 1 and 10): there the pause, or a position
keyword, has to tell. Positions are the header's
position keyword, else the place in the turn sequence + 1, else the order
in the cycle (1, 2, ...).

A cycle's site is its first frame's header site (``keywords.site_*``), else the
profile's ``[site]``; its sensor size the profile's, else the first frame's
NAXIS1/NAXIS2.

Names: one cycle is written to ``OUT`` (default ``FITS_DIR/manifest.json``);
several to ``OUT``'s stem + ``-01``, ``-02``, ... (cycles in time order), e.g.
``manifest-01.json``. Image paths in a manifest are relative to its folder.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

from .errors import InputError
from .instrument import TILT_UNITS_ARCSEC, CycleRule, InstrumentProfile

__all__ = ["FrameRecord", "read_frame_records", "split_cycles", "build_manifests", "manifest_names"]


@dataclass(frozen=True)
class FrameRecord:
    """What the profile read from one frame's header."""

    path: Path
    start_utc: str  # exposure start (stamp + shutter delay), ISO UTC, microseconds
    mid_utc: str
    exposure_s: float
    t_s: float  # exposure start, SI seconds after the first frame's
    turn_deg: float
    tilt_arcsec: tuple[float, float] | None
    site: tuple[float, float, float] | None  # lat_deg, lon_deg, height_m from the header
    position: int | None
    size_px: tuple[int, int]  # NAXIS1, NAXIS2


def _header_number(header, key: str, name) -> float:
    if key not in header:
        raise InputError(name, f"missing header keyword {key}")
    value = header[key]
    if isinstance(value, str):
        try:
            value = float(value)
        except ValueError:
            pass
    if isinstance(value, bool) or not isinstance(value, (int, float)) or value != value or abs(value) == float("inf"):
        raise InputError(name, f"header keyword {key} = {str(value)[:40]!r} is not a number")
    return float(value)


def _record(path: Path, profile: InstrumentProfile, header) -> dict:
    """One frame's fields from its header (times as strings; t_s is filled in by the caller)."""
    from .fits import FitsHeaderError, exposure_time

    kw = profile.keywords
    try:
        exp = exposure_time(header, str(path), kw.date_obs, kw.time_obs, kw.exptime, profile.shutter_delay_s)
    except FitsHeaderError as exc:
        raise InputError(exc.path, exc.problem) from None
    turn = (kw.turn_sign * _header_number(header, kw.turn_deg, path) + kw.turn_offset_deg) % 360.0
    tilt = None
    if kw.tilt_m is not None:
        unit = TILT_UNITS_ARCSEC[kw.tilt_unit]
        tilt = (_header_number(header, kw.tilt_m, path) * unit, _header_number(header, kw.tilt_n, path) * unit)
    site = None
    if kw.site_lat_deg is not None:
        height = _header_number(header, kw.site_height_m, path) if kw.site_height_m else 0.0
        site = (_header_number(header, kw.site_lat_deg, path), _header_number(header, kw.site_lon_deg, path), height)
    position = None
    if kw.position is not None:
        value = _header_number(header, kw.position, path)
        if value != int(value):
            raise InputError(path, f"header keyword {kw.position} = {value} is not a whole number")
        position = int(value)
    size = (int(header.get("NAXIS1", 0)), int(header.get("NAXIS2", 0)))
    return dict(path=path, start_utc=exp.start_utc, mid_utc=exp.mid_utc, exposure_s=exp.exposure_s, turn_deg=turn,
                tilt_arcsec=tilt, site=site, position=position, size_px=size)


def frame_files(folder: Path, profile: InstrumentProfile) -> list[Path]:
    """The frames of ``folder`` (the profile's ``files.glob`` patterns), sorted by name."""
    found = set()
    for pattern in profile.globs:
        found.update(p for p in folder.glob(pattern) if p.is_file())
    return sorted(found)


def read_frame_records(folder: str | os.PathLike, profile: InstrumentProfile) -> list[FrameRecord]:
    """Read every frame's header and the tilt log; records sorted by exposure start.

    Raises
    ------
    InputError
        No frames, an unreadable or corrupt header, a missing keyword, two frames
        with the same exposure start, a frame outside the tilt log.
    """
    from astropy.time import Time

    from .fits import FitsError, FitsHeaderError, read_fits_header

    folder = Path(folder)
    files = frame_files(folder, profile)
    if not files:
        raise InputError(folder, f"no FITS frames ({', '.join(profile.globs)}) in this folder")
    raw = []
    for path in files:
        try:
            header = read_fits_header(path, hdu=profile.hdu)
        except FitsHeaderError as exc:
            raise InputError(exc.path, exc.problem) from None
        except FitsError as exc:
            raise InputError(path, str(exc).split(": ", 1)[-1]) from None
        raw.append(_record(path, profile, header))
    starts = Time([r["start_utc"] for r in raw], format="isot", scale="utc")
    t_s = (starts - starts.min()).sec
    order = sorted(range(len(raw)), key=lambda i: t_s[i])
    for a, b in zip(order, order[1:]):
        if t_s[b] - t_s[a] < 1e-6:
            raise InputError(raw[b]["path"], f"same exposure start {raw[b]['start_utc']} as {raw[a]['path'].name}")
    log = None
    if profile.tilt_log is not None:
        from .inclinometer import load_tilt_log

        log = load_tilt_log(profile.tilt_log, folder)
    records = []
    for i in order:
        r = dict(raw[i], t_s=float(t_s[i]))
        if log is not None:
            r["tilt_arcsec"] = log.at(r["mid_utc"], r["path"])
        records.append(FrameRecord(**r))
    return records


def _turn_matches(a_deg: float, b_deg: float, tol_deg: float) -> bool:
    return abs((a_deg - b_deg + 180.0) % 360.0 - 180.0) <= tol_deg


def _first_place(rec: FrameRecord, rule: CycleRule) -> int:
    for k, angle in enumerate(rule.turn_sequence_deg):
        if _turn_matches(rec.turn_deg, angle, rule.turn_tolerance_deg):
            return k
    raise InputError(rec.path, f"turn angle {rec.turn_deg:.3f} deg is not in the profile's turn sequence "
                     f"(cycles.turn_sequence_deg, tolerance {rule.turn_tolerance_deg:g} deg)")


def split_cycles(records: list[FrameRecord], rule: CycleRule) -> list[list[tuple[FrameRecord, int]]]:
    """Cycles of (record, position), by the rule of the module docstring; records in time order."""
    cycles: list[list[tuple[FrameRecord, int]]] = []
    current: list[tuple[FrameRecord, int]] = []
    place = -1  # place of the last frame in the turn sequence
    for rec in records:
        new = not current
        if current:
            prev = current[-1][0]
            seq = rule.turn_sequence_deg
            new = (rec.t_s - prev.t_s > rule.max_gap_s
                   or (rec.position is not None and prev.position is not None and rec.position <= prev.position)
                   or (seq is not None and (place + 1 >= len(seq)
                                            or not _turn_matches(rec.turn_deg, seq[place + 1], rule.turn_tolerance_deg)))
                   or (rule.frames_per_cycle is not None and len(current) >= rule.frames_per_cycle))
        if new:
            if current:
                cycles.append(current)
            current = []
            place = _first_place(rec, rule) if rule.turn_sequence_deg is not None else -1
        elif rule.turn_sequence_deg is not None:
            place += 1
        if rec.position is not None:
            position = rec.position
        elif rule.turn_sequence_deg is not None:
            position = place + 1
        else:
            position = len(current) + 1
        current.append((rec, position))
    if current:
        cycles.append(current)
    return cycles


def manifest_names(out: Path, n_cycles: int) -> list[Path]:
    """``out`` for one cycle; ``stem-01.suffix``, ``stem-02.suffix``, ... for several (time order)."""
    if n_cycles == 1:
        return [out]
    width = max(2, len(str(n_cycles)))
    return [out.with_name(f"{out.stem}-{k:0{width}d}{out.suffix}") for k in range(1, n_cycles + 1)]


def _cycle_document(cycle: list[tuple[FrameRecord, int]], profile: InstrumentProfile, manifest_path: Path) -> dict:
    first = cycle[0][0]
    if first.site is not None:
        lat, lon, height = first.site
        site = {"lat_deg": lat, "lon_deg": lon, "height_m": height}
    else:
        site = dict(profile.site)
    camera = dict(profile.camera)
    for key, index in (("width_px", 0), ("height_px", 1)):
        camera.setdefault(key, first.size_px[index])
    frames = []
    seen = {}
    for rec, position in cycle:
        if position in seen:
            raise InputError(rec.path, f"position {position} again in one cycle (also {seen[position].name})")
        seen[position] = rec.path
        entry = {"position": position, "time_utc": rec.mid_utc, "exposure_s": rec.exposure_s,
                 "rotation_deg": round(rec.turn_deg, 9)}
        if rec.tilt_arcsec is not None:
            entry["tilt_arcsec"] = [round(v, 6) for v in rec.tilt_arcsec]
        entry["image"] = Path(os.path.relpath(rec.path.resolve(), manifest_path.resolve().parent)).as_posix()
        if profile.hdu is not None:
            entry["hdu"] = profile.hdu
        frames.append(entry)
    doc = {"site": site, "camera": camera, "catalog": profile.catalog}
    if profile.detection_doc:
        doc["detection"] = dict(profile.detection_doc)
    if all(rec.tilt_arcsec is None for rec, _ in cycle):
        doc["tilt"] = "none"  # a camera without an inclinometer
    doc["frames"] = frames
    return doc


def build_manifests(folder: str | os.PathLike, profile: InstrumentProfile,
                    out: str | os.PathLike | None = None) -> list[tuple[Path, dict]]:
    """The manifests (path, document) of the cycles in ``folder``; nothing is written.

    ``out`` is the manifest path for one cycle (default ``folder/manifest.json``);
    several cycles are named by :func:`manifest_names`.
    """
    folder = Path(folder)
    out = Path(out) if out is not None else folder / "manifest.json"
    cycles = split_cycles(read_frame_records(folder, profile), profile.cycles)
    return [(path, _cycle_document(cycle, profile, path)) for path, cycle in zip(manifest_names(out, len(cycles)), cycles)]
