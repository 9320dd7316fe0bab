"""Cycle manifests (JSON or TOML); paths inside are relative to the manifest.

::

    {"site": {"lat_deg", "lon_deg", "height_m"},
     "camera": {"focal_length_mm", "pixel_size_um", "width_px", "height_px",
                "inclinometer_angle_deg"?, "principal_point_px"?,
                "distortion"?: "camera-distortion.json" (dzc calibrate) | {"k1", "k2", "p1", "p2"}},
     "catalog": "hip2" | "gaia-dr3" | NAME (imported: dzc catalog import) | "file.csv" (a catalog file),
     "mag_limit"?: float,
     "detection"?: {DetectionSettings fields},
     "frames": [{"position", "time_utc", "rotation_deg", "tilt_arcsec"?: [m, n], "exposure_s"?,
                 "stars": "file.csv" | "image": "file.fits", "hdu"?, "plane"?}],
     "anchors"?: [positions]}
"""

from __future__ import annotations

import datetime as _dt
import json
import math
from dataclasses import dataclass, field
from pathlib import Path

from ..astrometry import Site, TimeError, instant_from_iso
from ..camera import CameraError, CameraModel
from .distortion import distortion_entry
from ..catalog import CATALOG_NAMES, known_catalog, looks_like_path, resolve_catalog
from ..detection.settings import DetectionSettings
from .errors import InputError
from .schema import check_consistency, check_schema, check_unknown_keys
from .inputs import read_input_bytes


@dataclass(frozen=True)
class FrameEntry:
    """One frame of a manifest."""

    position: int
    time_utc: str | None
    rotation_deg: float
    tilt_arcsec: tuple[float, float] | None
    stars_path: Path | None
    image_path: Path | None
    image_hdu: str | int | None = None
    image_plane: int | None = None
    exposure_s: float | None = None  # exposure length; the WCS's DATE-OBS is time_utc - exposure_s / 2


@dataclass(frozen=True)
class Manifest:
    """A parsed, validated cycle manifest."""

    path: Path
    site: Site
    camera: CameraModel
    catalog: str
    frames: tuple[FrameEntry, ...]
    anchors: tuple[int, ...] | None
    mag_limit: float | None = None
    detection: DetectionSettings = DetectionSettings()
    detection_doc: dict = field(default_factory=dict)  # the keys the manifest set (they win over a profile's)
    tilt_mode: str = "inclinometer"  # "none": a camera without inclinometer (see _tilt_settings)
    inclinometer_sigma_arcsec: float | None = None
    parity: int = 1  # the image parity the camera description implies (camera.parity)
    quality: object | None = None  # dzc.positioning.QualityLimits from the "quality" section, None: defaults


def _number(path, obj: dict, key: str, where: str, required: bool = True, default=None) -> float | None:
    if key not in obj:
        if required:
            raise InputError(path, "missing", f"{where}.{key}")
        return default
    return _finite(path, obj[key], f"{where}.{key}")


def _finite(path, value, field: str) -> float:
    """``value`` as a finite float, else InputError (bools, strings, NaN, inf, ints beyond float range)."""
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise InputError(path, f"{_short(value)} is not a number", field)
    try:
        number = float(value)
    except OverflowError:
        raise InputError(path, f"{_short(value)} is too large", field) from None
    if not math.isfinite(number):
        raise InputError(path, f"{value!r} is not finite", field)
    return number


def _short(value, limit: int = 60) -> str:
    """``repr`` of a manifest value, cut to ``limit`` characters (a huge int or a long string)."""
    if isinstance(value, int) and not isinstance(value, bool) and value.bit_length() > 200:
        return "a huge integer"
    text = repr(value)
    return text if len(text) <= limit else text[: limit - 3] + "..."


def _file_name(path, value, field: str) -> str | None:
    if value is None:
        return None
    if not isinstance(value, str) or not value.strip() or "\x00" in value:
        raise InputError(path, f"{_short(value)} is not a file name", field)
    return value


def _time_string(value):
    """TOML has native datetimes: turn one into the ISO 8601 UTC string the manifest expects."""
    if isinstance(value, _dt.datetime):
        if value.tzinfo is not None:
            value = value.astimezone(_dt.timezone.utc).replace(tzinfo=None)
        return value.isoformat()
    return value


def _load_document(path: Path) -> dict:
    raw = read_input_bytes(path, "manifest")  # a regular file, within the size limit (not /dev/zero, a FIFO)
    if path.suffix.lower() == ".toml":
        import tomllib

        kind, parse = "TOML", tomllib.loads
    else:
        kind, parse = "JSON", lambda text: json.loads(text, parse_constant=lambda c: float("nan"))
    try:
        doc = parse(raw.decode("utf-8-sig"))
    except RecursionError:
        raise InputError(path, f"not valid {kind} (nested too deeply)") from None
    except ValueError as exc:  # syntax and decoding errors, integer literals beyond Python's digit limit
        raise InputError(path, f"not valid {kind} ({str(exc).splitlines()[0]})") from None
    if not isinstance(doc, dict):
        raise InputError(path, f"expected a JSON object at the top, got {type(doc).__name__}")
    return doc


def _section(path, doc: dict, key: str) -> dict:
    if key not in doc:
        raise InputError(path, "missing", key)
    if not isinstance(doc[key], dict):
        raise InputError(path, f"expected an object, got {type(doc[key]).__name__}", key)
    return doc[key]


def detection_section(path, section, where: str = "detection") -> tuple[DetectionSettings, dict]:
    """Validate a ``detection`` section (of a manifest or a profile): the settings and the keys it set.

    Raises
    ------
    InputError
        An unknown key, or a bad value, naming the field.
    """
    if section is None:
        return DetectionSettings(), {}
    if not isinstance(section, dict):
        raise InputError(path, f"expected an object, got {type(section).__name__}", where)
    known = DetectionSettings.field_names()
    for key in section:
        if key not in known:
            raise InputError(path, f"unknown key {_short(key)} (known: {', '.join(known)})", where)
    try:
        return DetectionSettings().merged(section), dict(section)
    except ValueError as exc:  # DetectionError: "detection.<name> must be ..., got ..."
        name, _, problem = str(exc).partition(" ")
        key = name.partition(".")[2]
        raise InputError(path, problem, f"{where}.{key}" if key in known else where) from None


def load_manifest(path: str | Path) -> Manifest:
    """Read and validate a manifest.

    Parameters
    ----------
    path : path-like
        A JSON or TOML manifest (``README.md``, schema ``dzc/data/manifest.schema.json``); the files
        it names are relative to its folder.

    Returns
    -------
    Manifest

    Raises
    ------
    InputError
        With the file, the field and the problem, for anything malformed.
    """
    path = Path(path)
    return manifest_from_document(_load_document(path), path)


def manifest_from_document(doc: dict, path: str | Path) -> Manifest:
    """Validate a manifest already parsed (``dzc manifest`` builds them in memory).

    ``path`` names the document in errors; relative file names are relative to its folder.
    Unknown keys are reported first (a typo before the missing value it causes), the
    schema last (:mod:`dzc.io.schema`).
    """
    path = Path(path)
    check_unknown_keys(path, doc)
    site = _site(path, doc)
    camera = _camera(path, doc)
    catalog = _catalog(path, doc.get("catalog", "hip2"))
    mag_limit = _number(path, doc, "mag_limit", "manifest", required=False)
    detection, detection_doc = detection_section(path, doc.get("detection"))
    frames = _frames(path, doc)
    anchors = _anchors(path, doc, {f.position for f in frames})
    check_consistency(path, doc, camera.width_px, camera.height_px)
    check_schema(path, doc)
    return Manifest(path, site, camera, catalog, tuple(sorted(frames, key=lambda f: f.position)), anchors, mag_limit,
                    detection, detection_doc, **_tilt_settings(path, doc), **_quality_settings(path, doc))


def _catalog(path: Path, catalog) -> str:
    """A bundled or imported catalog's name, or a catalog file's path (relative to the manifest) made absolute."""
    if isinstance(catalog, str) and catalog not in CATALOG_NAMES and looks_like_path(catalog):
        file = resolve_catalog(catalog, path.parent)
        if not Path(file).is_file():
            raise InputError(path, f"catalog file {_short(catalog)} not found", "catalog")
        return file
    if not known_catalog(catalog):
        raise InputError(path, f"unknown catalog {_short(catalog)} (choose {', '.join(CATALOG_NAMES)}, "
                               f"an imported one (dzc catalog list) or a catalog file)", "catalog")
    return catalog


def _site(path: Path, doc: dict) -> Site:
    s = _section(path, doc, "site")
    lat = _number(path, s, "lat_deg", "site")
    lon = _number(path, s, "lon_deg", "site")
    height = _number(path, s, "height_m", "site", required=False, default=0.0)
    if not -90 < lat < 90:
        raise InputError(path, f"{lat} is outside (-90, 90)", "site.lat_deg")
    if not -360 <= lon <= 360:
        raise InputError(path, f"{lon} is outside [-360, 360]", "site.lon_deg")
    if not -1000 <= height <= 10000:
        raise InputError(path, f"{height} m is impossible", "site.height_m")
    return Site.from_deg(lat, lon, height)


def _camera(path: Path, doc: dict) -> CameraModel:
    c = _section(path, doc, "camera")
    pp = c.get("principal_point_px")
    if pp is not None:
        if not (isinstance(pp, list) and len(pp) == 2):
            raise InputError(path, f"{_short(pp)} must be [x, y]", "camera.principal_point_px")
        pp = tuple(_finite(path, v, "camera.principal_point_px") for v in pp)
    width = _number(path, c, "width_px", "camera")
    height_px = _number(path, c, "height_px", "camera")
    for key, val in (("width_px", width), ("height_px", height_px)):
        if val != int(val):
            raise InputError(path, f"{val} is not a whole number of pixels", f"camera.{key}")
    try:
        return CameraModel(
            focal_length_mm=_number(path, c, "focal_length_mm", "camera"),
            pixel_size_um=_number(path, c, "pixel_size_um", "camera"),
            width_px=int(width),
            height_px=int(height_px),
            principal_point_px=pp,
            inclinometer_angle_deg=_number(path, c, "inclinometer_angle_deg", "camera", required=False, default=0.0),
            distortion=distortion_entry(path, c["distortion"], c) if c.get("distortion") is not None else None,
        )
    except CameraError as exc:
        raise InputError(path, str(exc).replace("camera ", "", 1), "camera") from None


def _frames(path: Path, doc: dict) -> list[FrameEntry]:
    frames_doc = doc.get("frames")
    if not isinstance(frames_doc, list) or not frames_doc:
        raise InputError(path, "expected a non-empty list of frames", "frames")
    frames = []
    seen = set()
    for i, fd in enumerate(frames_doc):
        frame = _frame(path, fd, f"frames[{i}]")
        if frame.position in seen:
            raise InputError(path, f"position {frame.position} appears twice", f"frames[{i}].position")
        seen.add(frame.position)
        frames.append(frame)
    return frames


def _frame(path: Path, fd, where: str) -> FrameEntry:
    """One entry of ``frames``; ``where`` (``frames[i]``) names it in errors."""
    if not isinstance(fd, dict):
        raise InputError(path, f"expected an object, got {type(fd).__name__}", where)
    pos = fd.get("position")
    if isinstance(pos, bool) or not isinstance(pos, int):
        raise InputError(path, f"{_short(pos)} is not an integer", f"{where}.position")
    time_utc = _time_string(fd.get("time_utc"))
    if time_utc is not None:
        if not isinstance(time_utc, str):
            raise InputError(path, f"{_short(time_utc)} is not an ISO 8601 string", f"{where}.time_utc")
        try:
            instant_from_iso(time_utc)
        except TimeError as exc:
            raise InputError(path, str(exc), f"{where}.time_utc") from None
    rot = _number(path, fd, "rotation_deg", where)
    exposure_s = _number(path, fd, "exposure_s", where, required=False)
    if exposure_s is not None and not 0 <= exposure_s <= 86400:
        raise InputError(path, f"{exposure_s} s is not an exposure length", f"{where}.exposure_s")
    tilt = _tilt_reading(path, fd.get("tilt_arcsec"), f"{where}.tilt_arcsec")
    stars = _file_name(path, fd.get("stars"), f"{where}.stars")
    image = _file_name(path, fd.get("image"), f"{where}.image")
    if stars is None and image is None:
        raise InputError(path, "needs \"stars\" (CSV) or \"image\" (FITS)", where)
    if time_utc is None and image is None:
        raise InputError(path, "missing (needed for a star list)", f"{where}.time_utc")
    plane = fd.get("plane")
    if plane is not None and (isinstance(plane, bool) or not isinstance(plane, int)):
        raise InputError(path, f"{_short(plane)} is not an integer", f"{where}.plane")
    hdu = fd.get("hdu")
    if hdu is not None and (isinstance(hdu, bool) or not isinstance(hdu, (int, str))):
        raise InputError(path, f"{_short(hdu)} is not an HDU index or name", f"{where}.hdu")
    base = path.parent
    return FrameEntry(
        position=pos,
        time_utc=time_utc,
        rotation_deg=rot,
        tilt_arcsec=tilt,
        stars_path=(base / stars) if stars is not None else None,
        image_path=(base / image) if image is not None else None,
        image_hdu=hdu,
        image_plane=plane,
        exposure_s=exposure_s,
    )


def _tilt_reading(path: Path, tilt, field: str) -> tuple[float, float] | None:
    if tilt is None:
        return None
    if not (isinstance(tilt, list) and len(tilt) == 2):
        raise InputError(path, f"{_short(tilt)} must be [m, n] in arcsec", field)
    tilt = tuple(_finite(path, v, field) for v in tilt)
    for v in tilt:
        if abs(v) > 3600:
            raise InputError(path, f"{v} arcsec is beyond an inclinometer's range", field)
    return tilt


def _anchors(path: Path, doc: dict, positions: set[int]) -> tuple[int, ...] | None:
    anchors = doc.get("anchors")
    if anchors is None:
        return None
    if not (isinstance(anchors, list) and 1 <= len(anchors) <= 2
            and all(isinstance(a, int) and not isinstance(a, bool) for a in anchors)):
        raise InputError(path, f"{_short(anchors)} must be a list of one or two frame positions", "anchors")
    unknown = [a for a in anchors if a not in positions]
    if unknown:
        raise InputError(path, f"position(s) {unknown} are not frames of this manifest", "anchors")
    return tuple(anchors)


def _tilt_settings(path, doc: dict) -> dict:
    """``"tilt"`` ("inclinometer" | "none"), ``inclinometer.sigma_arcsec`` and ``camera.parity`` (+1 | -1)."""
    mode = doc.get("tilt", "inclinometer")
    if mode not in ("inclinometer", "none"):
        raise InputError(path, f"{_short(mode)} must be \"inclinometer\" or \"none\" (a camera without one)", "tilt")
    out = {"tilt_mode": mode}
    incl = doc.get("inclinometer")
    if incl is not None:
        if not isinstance(incl, dict):
            raise InputError(path, f"expected an object, got {type(incl).__name__}", "inclinometer")
        sigma = _number(path, incl, "sigma_arcsec", "inclinometer", required=False)
        if sigma is not None:
            if not 0 <= sigma <= 3600:
                raise InputError(path, f"{sigma} arcsec is not a reading noise", "inclinometer.sigma_arcsec")
            out["inclinometer_sigma_arcsec"] = sigma
    camera = doc.get("camera") if isinstance(doc.get("camera"), dict) else {}
    parity = camera.get("parity", 1)
    if isinstance(parity, bool) or parity not in (1, -1):
        raise InputError(path, f"{_short(parity)} must be 1 or -1 (-1: a mirrored readout)", "camera.parity")
    out["parity"] = int(parity)
    return out


def _quality_settings(path, doc: dict) -> dict:
    """The ``quality`` section (limits of the quality gates, :class:`dzc.positioning.QualityLimits`)."""
    section = doc.get("quality")
    if section is None:
        return {}
    from ..positioning.quality import QualityLimits

    if not isinstance(section, dict):
        raise InputError(path, f"expected an object, got {type(section).__name__}", "quality")
    known = set(QualityLimits.__dataclass_fields__)
    for key in section:
        if key not in known:
            raise InputError(path, f"unknown setting (known: {', '.join(sorted(known))})", f"quality.{key}")
    values = {key: _number(path, section, key, "quality") for key in section}
    try:
        return {"quality": QualityLimits(**values)}
    except ValueError as exc:
        raise InputError(path, str(exc).split(": ", 1)[-1], "quality") from None
