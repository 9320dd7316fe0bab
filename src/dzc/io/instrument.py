"""Instrument profiles: a camera described once, in TOML, so that its FITS headers make the manifest.

::

    [instrument]  name, description, catalog = "hip2", shutter_delay_s = 0.0
    [camera]      focal_length_mm, pixel_size_um, width_px?, height_px? (default: the frames'
                  NAXIS1/NAXIS2), inclinometer_angle_deg?, principal_point_px?
    [detection]   the manifest's detection settings (DetectionSettings fields)
    [keywords]    date_obs = "DATE-OBS" (the exposure start), time_obs? (when date_obs holds only
                  the date), exptime = "EXPTIME", turn_deg (required), turn_sign = 1, turn_offset_deg = 0,
                  tilt_m?, tilt_n? (inclinometer readings), tilt_unit = "arcsec",
                  site_lat_deg?, site_lon_deg?, site_height_m?, position? (the frame's place in its cycle)
    [site]        lat_deg, lon_deg, height_m: a fixed station when the headers have no site
    [tilt_log]    path (glob relative to the frames' folder), time_column, time_format
                  ("iso", "mjd", "unix" or a strptime pattern), m_column, n_column, unit = "arcsec",
                  delimiter = ",", max_step_s = 60
    [cycles]      max_gap_s = 300, turn_sequence_deg?, frames_per_cycle?, turn_tolerance_deg = 0.5
    [files]       glob = ["*.fits", "*.fit", "*.fts"], hdu?

Time: ``mid-exposure = header[date_obs] + shutter_delay_s + header[exptime] / 2`` (the FITS
standard's DATE-OBS is the exposure start; the shutter opens ``shutter_delay_s`` after the
camera's stamp). Tilt comes from the header keywords or from the log, read at mid-exposure by
linear interpolation (:mod:`dzc.io.inclinometer`), never both. Splitting a folder into
cycles: :mod:`dzc.io.sequence`.

Shipped profiles (``dzc/data/instruments/*.toml``) can be named without a path:
:func:`resolve_profile` (``--instrument dzc-sim``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

from ..camera import CameraError, CameraModel
from ..catalog import CATALOG_NAMES
from ..detection.settings import DetectionSettings
from .errors import InputError
from .profiles import shipped_profiles
from .manifest import _load_document, _short, detection_section

__all__ = ["InstrumentProfile", "HeaderKeywords", "TiltLogFormat", "CycleRule", "load_profile", "resolve_profile",
           "shipped_profiles", "TILT_UNITS_ARCSEC"]

TILT_UNITS_ARCSEC = {"arcsec": 1.0, "deg": 3600.0, "arcmin": 60.0, "mrad": 180 / math.pi * 3.6,
                     "urad": 180 / math.pi * 3.6e-3, "mas": 1e-3}

_SECTIONS = ("instrument", "camera", "detection", "keywords", "site", "tilt_log", "cycles", "files")
_KEYS = {
    "instrument": ("name", "description", "catalog", "shutter_delay_s"),
    "camera": ("focal_length_mm", "pixel_size_um", "width_px", "height_px", "inclinometer_angle_deg",
               "principal_point_px", "distortion"),
    "keywords": ("date_obs", "time_obs", "exptime", "turn_deg", "turn_sign", "turn_offset_deg", "tilt_m", "tilt_n",
                 "tilt_unit", "site_lat_deg", "site_lon_deg", "site_height_m", "position"),
    "site": ("lat_deg", "lon_deg", "height_m"),
    "tilt_log": ("path", "time_column", "time_format", "m_column", "n_column", "unit", "delimiter", "max_step_s"),
    "cycles": ("max_gap_s", "turn_sequence_deg", "frames_per_cycle", "turn_tolerance_deg"),
    "files": ("glob", "hdu"),
}


@dataclass(frozen=True)
class HeaderKeywords:
    """Which FITS keywords hold what (``None``: the headers do not have it)."""

    date_obs: str = "DATE-OBS"
    time_obs: str | None = None
    exptime: str = "EXPTIME"
    turn_deg: str = "DZC-ROT"
    turn_sign: int = 1
    turn_offset_deg: float = 0.0
    tilt_m: str | None = None
    tilt_n: str | None = None
    tilt_unit: str = "arcsec"
    site_lat_deg: str | None = None
    site_lon_deg: str | None = None
    site_height_m: str | None = None
    position: str | None = None


@dataclass(frozen=True)
class TiltLogFormat:
    """A separate inclinometer log (CSV): where it is and how to read it."""

    path: str
    time_column: str
    m_column: str
    n_column: str
    time_format: str = "iso"
    unit: str = "arcsec"
    delimiter: str = ","
    max_step_s: float = 60.0  # two samples farther apart than this around a frame: the log has a gap there


@dataclass(frozen=True)
class CycleRule:
    """How a night's stream of frames splits into cycles (see :mod:`dzc.io.sequence`)."""

    max_gap_s: float = 300.0
    turn_sequence_deg: tuple[float, ...] | None = None
    frames_per_cycle: int | None = None
    turn_tolerance_deg: float = 0.5


@dataclass(frozen=True)
class InstrumentProfile:
    """A parsed, validated instrument profile."""

    path: Path
    name: str
    description: str
    catalog: str
    shutter_delay_s: float
    camera: dict  # manifest camera keys; width_px/height_px may be missing (taken from NAXIS1/NAXIS2)
    detection: DetectionSettings
    detection_doc: dict
    keywords: HeaderKeywords
    site: dict | None
    tilt_log: TiltLogFormat | None
    cycles: CycleRule
    globs: tuple[str, ...] = ("*.fits", "*.fit", "*.fts")
    hdu: int | str | None = None


def resolve_profile(name_or_path: str | Path) -> InstrumentProfile:
    """Load a profile given as a path, or by the name of a shipped one (``dzc-sim``).

    Raises
    ------
    InputError
        Neither a file nor a shipped name (the message lists the shipped names), or a bad profile.
    """
    path = Path(name_or_path)
    if path.is_file() or path.suffix.lower() == ".toml" or len(path.parts) > 1:
        return load_profile(path)
    shipped = shipped_profiles()
    if str(name_or_path) in shipped:
        return load_profile(shipped[str(name_or_path)])
    raise InputError(path, f"no such profile file and no shipped profile of that name (shipped: "
                     f"{', '.join(sorted(shipped))})")


def _keys(path, doc: dict, section: str) -> dict:
    value = doc.get(section, {})
    if not isinstance(value, dict):
        raise InputError(path, f"expected a table, got {type(value).__name__}", section)
    for key in value:
        if key not in _KEYS[section]:
            raise InputError(path, f"unknown key {_short(key)} (known: {', '.join(_KEYS[section])})", section)
    return value


def _text(path, sec: dict, key: str, where: str, default=None, required=False) -> str | None:
    if key not in sec:
        if required:
            raise InputError(path, "missing", f"{where}.{key}")
        return default
    value = sec[key]
    if not isinstance(value, str) or not value.strip() or "\x00" in value:
        raise InputError(path, f"{_short(value)} is not a non-empty string", f"{where}.{key}")
    return value.strip()


def _real(path, sec: dict, key: str, where: str, default=None, low=-math.inf, high=math.inf, required=False):
    if key not in sec:
        if required:
            raise InputError(path, "missing", f"{where}.{key}")
        return default
    value = sec[key]
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise InputError(path, f"{_short(value)} is not a finite number", f"{where}.{key}")
    if not low <= value <= high:
        raise InputError(path, f"{value} is outside [{low:g}, {high:g}]", f"{where}.{key}")
    return float(value)


def _keywords(path, sec: dict) -> HeaderKeywords:
    w = "keywords"
    kw = {k: _text(path, sec, k, w) for k in ("date_obs", "time_obs", "exptime", "turn_deg", "tilt_m", "tilt_n",
                                              "site_lat_deg", "site_lon_deg", "site_height_m", "position")}
    kw = {k: v for k, v in kw.items() if v is not None}
    if "turn_deg" not in kw:
        raise InputError(path, "missing (the keyword of the turn angle)", "keywords.turn_deg")
    kw = {k: v.upper() for k, v in kw.items()}  # FITS keywords are case-insensitive, stored upper case
    if ("tilt_m" in kw) != ("tilt_n" in kw):
        raise InputError(path, "tilt_m and tilt_n go together (both keywords or neither)", "keywords")
    if ("site_lat_deg" in kw) != ("site_lon_deg" in kw):
        raise InputError(path, "site_lat_deg and site_lon_deg go together", "keywords")
    sign = sec.get("turn_sign", 1)
    if sign not in (1, -1) or isinstance(sign, bool):
        raise InputError(path, f"{_short(sign)} must be 1 or -1", "keywords.turn_sign")
    unit = _text(path, sec, "tilt_unit", w, "arcsec")
    if unit not in TILT_UNITS_ARCSEC:
        raise InputError(path, f"unknown unit {unit!r} (choose {', '.join(TILT_UNITS_ARCSEC)})", "keywords.tilt_unit")
    return HeaderKeywords(**kw, turn_sign=int(sign), turn_offset_deg=_real(path, sec, "turn_offset_deg", w, 0.0),
                          tilt_unit=unit)


def _tilt_log(path, sec: dict) -> TiltLogFormat | None:
    if not sec:
        return None
    w = "tilt_log"
    fmt = TiltLogFormat(
        path=_text(path, sec, "path", w, required=True),
        time_column=_text(path, sec, "time_column", w, required=True),
        m_column=_text(path, sec, "m_column", w, required=True),
        n_column=_text(path, sec, "n_column", w, required=True),
        time_format=_text(path, sec, "time_format", w, "iso"),
        unit=_text(path, sec, "unit", w, "arcsec"),
        delimiter=sec.get("delimiter", ","),
        max_step_s=_real(path, sec, "max_step_s", w, 60.0, low=1e-3),
    )
    if fmt.unit not in TILT_UNITS_ARCSEC:
        raise InputError(path, f"unknown unit {fmt.unit!r} (choose {', '.join(TILT_UNITS_ARCSEC)})", "tilt_log.unit")
    if fmt.time_format not in ("iso", "mjd", "unix") and "%" not in fmt.time_format:
        raise InputError(path, f"{fmt.time_format!r} is not iso, mjd, unix or a strptime pattern", "tilt_log.time_format")
    if not (isinstance(fmt.delimiter, str) and len(fmt.delimiter) == 1):
        raise InputError(path, f"{_short(fmt.delimiter)} must be one character", "tilt_log.delimiter")
    return fmt


def _cycles(path, sec: dict) -> CycleRule:
    w = "cycles"
    seq = sec.get("turn_sequence_deg")
    if seq is not None:
        if not (isinstance(seq, list) and len(seq) >= 2):
            raise InputError(path, f"{_short(seq)} must be a list of two or more angles", "cycles.turn_sequence_deg")
        seq = tuple(_real(path, {"a": a}, "a", "cycles.turn_sequence_deg") for a in seq)
    per = sec.get("frames_per_cycle")
    if per is not None and (isinstance(per, bool) or not isinstance(per, int) or per < 2):
        raise InputError(path, f"{_short(per)} must be a whole number >= 2", "cycles.frames_per_cycle")
    return CycleRule(max_gap_s=_real(path, sec, "max_gap_s", w, 300.0, low=1e-3),
                     turn_sequence_deg=seq, frames_per_cycle=per,
                     turn_tolerance_deg=_real(path, sec, "turn_tolerance_deg", w, 0.5, low=0.0, high=90.0))


def _camera(path, sec: dict) -> dict:
    for key in ("focal_length_mm", "pixel_size_um"):
        if key not in sec:
            raise InputError(path, "missing", f"camera.{key}")
    cam = {}
    for key in ("focal_length_mm", "pixel_size_um", "width_px", "height_px", "inclinometer_angle_deg"):
        if key in sec:
            cam[key] = _real(path, sec, key, "camera")
    for key in ("width_px", "height_px"):
        if key in cam:
            if cam[key] != int(cam[key]) or cam[key] < 8:
                raise InputError(path, f"{cam[key]} is not a whole number of pixels >= 8", f"camera.{key}")
            cam[key] = int(cam[key])
    if "principal_point_px" in sec:
        pp = sec["principal_point_px"]
        if not (isinstance(pp, list) and len(pp) == 2):
            raise InputError(path, f"{_short(pp)} must be [x, y]", "camera.principal_point_px")
        cam["principal_point_px"] = [_real(path, {"v": v}, "v", "camera.principal_point_px") for v in pp]
    if sec.get("distortion") is not None:  # a calibration file (made absolute: manifests live elsewhere) or a table
        from .distortion import distortion_entry

        entry = sec["distortion"]
        distortion_entry(path, entry, cam)
        cam["distortion"] = str((Path(path).parent / Path(entry).expanduser()).resolve()) if isinstance(entry, str) \
            else dict(entry)
    try:  # the geometry once, here, so that a bad profile is named (sensor size: a placeholder if not given)
        CameraModel(focal_length_mm=cam["focal_length_mm"], pixel_size_um=cam["pixel_size_um"],
                    width_px=int(cam.get("width_px", 4096)), height_px=int(cam.get("height_px", 4096)),
                    inclinometer_angle_deg=cam.get("inclinometer_angle_deg", 0.0))
    except CameraError as exc:
        raise InputError(path, str(exc).replace("camera ", "", 1), "camera") from None
    return cam


def load_profile(path: str | Path) -> InstrumentProfile:
    """Read and validate an instrument profile (TOML).

    Raises
    ------
    InputError
        One line naming the profile, the key and the problem: unknown sections or keys,
        missing required keys, bad values, a tilt given both by keywords and by a log.
    """
    path = Path(path)
    if path.suffix.lower() != ".toml":
        raise InputError(path, "an instrument profile is a TOML file (.toml)")
    if not path.is_file():
        raise InputError(path, "instrument profile not found")
    doc = _load_document(path)
    for key in doc:
        if key not in _SECTIONS:
            raise InputError(path, f"unknown section {_short(key)} (known: {', '.join(_SECTIONS)})")
    secs = {name: _keys(path, doc, name) for name in _KEYS}
    inst = secs["instrument"]
    catalog = _text(path, inst, "catalog", "instrument", "hip2")
    if catalog not in CATALOG_NAMES:
        raise InputError(path, f"unknown catalog {catalog!r} (choose {', '.join(CATALOG_NAMES)})", "instrument.catalog")
    detection, detection_doc = detection_section(path, doc.get("detection"))
    keywords = _keywords(path, secs["keywords"])
    tilt_log = _tilt_log(path, secs["tilt_log"])
    if tilt_log is not None and keywords.tilt_m is not None:
        raise InputError(path, "the tilt comes from the headers (keywords.tilt_m/tilt_n) or from a log, not both",
                         "tilt_log")
    site = None
    if secs["site"]:
        site = {k: _real(path, secs["site"], k, "site", required=k != "height_m") for k in _KEYS["site"]
                if k in secs["site"] or k != "height_m"}
    if site is None and keywords.site_lat_deg is None:
        raise InputError(path, "no site: give [site] lat_deg, lon_deg or keywords.site_lat_deg/site_lon_deg", "site")
    files = secs["files"]
    globs = files.get("glob", ["*.fits", "*.fit", "*.fts"])
    if isinstance(globs, str):
        globs = [globs]
    if not (isinstance(globs, list) and globs and all(isinstance(g, str) and g.strip() for g in globs)):
        raise InputError(path, f"{_short(globs)} must be a file pattern or a list of them", "files.glob")
    hdu = files.get("hdu")
    if hdu is not None and (isinstance(hdu, bool) or not isinstance(hdu, (int, str))):
        raise InputError(path, f"{_short(hdu)} is not an HDU index or name", "files.hdu")
    return InstrumentProfile(
        path=path, name=_text(path, inst, "name", "instrument", path.stem),
        description=_text(path, inst, "description", "instrument", ""), catalog=catalog,
        shutter_delay_s=_real(path, inst, "shutter_delay_s", "instrument", 0.0, low=-10.0, high=10.0),
        camera=_camera(path, secs["camera"]), detection=detection, detection_doc=detection_doc,
        keywords=keywords, site=site, tilt_log=tilt_log, cycles=_cycles(path, secs["cycles"]),
        globs=tuple(globs), hdu=hdu,
    )
