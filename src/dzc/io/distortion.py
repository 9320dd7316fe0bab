"""Lens-distortion files (``dzc calibrate -o camera-distortion.json``) and the manifest's ``camera.distortion``.

A distortion file (JSON, or TOML by its suffix) holds::

    format = "dzc-distortion", format_version = 1, model = "brown-conrady"
    k1, k2, p1, p2                     the coefficients (dzc.camera.Distortion, docs/conventions.md)
    sigmas = {k1, k2, p1, p2}          their 1-sigma (of the calibration fit), optional
    focal_length_mm, pixel_size_um, width_px, height_px, principal_point_px
                                       the camera they are normalised by (checked against the manifest's)
    kept, reason, rms_before_px, rms_after_px, corner_px, n_cycles, n_frames, n_stars, manifests

In a manifest (or an instrument profile's ``[camera]``), ``camera.distortion`` is either such a
file's path (relative to the manifest / profile) or an inline table ``{k1, k2, p1, p2}``.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

from ..camera import CameraError, Distortion
from .errors import InputError
from .inputs import read_input_bytes

FORMAT = "dzc-distortion"
FORMAT_VERSION = 1
#: the camera fields a distortion file states and a manifest must agree with
GEOMETRY_KEYS = ("focal_length_mm", "pixel_size_um", "width_px", "height_px")


def _coefficients(path, table: dict, field: str) -> Distortion:
    """The :class:`Distortion` of a table with (some of) ``k1, k2, p1, p2``; InputError naming the field."""
    if not isinstance(table, dict):
        raise InputError(path, f"{table!r} must be a file name or a table of k1, k2, p1, p2", field)
    values = {}
    for name in Distortion.NAMES:
        v = table.get(name, 0.0)
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(float(v)):
            raise InputError(path, f"{v!r} is not a finite number", f"{field}.{name}")
        values[name] = float(v)
    try:
        return Distortion(**values)
    except CameraError as exc:
        raise InputError(path, str(exc), field) from None


def read_distortion_file(path: str | Path) -> tuple[Distortion, dict]:
    """The distortion of a file written by ``dzc calibrate`` and the whole document."""
    path = Path(path)
    raw = read_input_bytes(path, "distortion file")
    try:
        if path.suffix.lower() == ".toml":
            import tomllib

            doc = tomllib.loads(raw.decode("utf-8-sig"))
        else:
            doc = json.loads(raw.decode("utf-8-sig"))
    except ValueError as exc:
        raise InputError(path, f"not a valid distortion file ({str(exc).splitlines()[0]})") from None
    if not isinstance(doc, dict) or doc.get("format") != FORMAT:
        raise InputError(path, f"not a dzc distortion file (expected format = \"{FORMAT}\")", "format")
    if doc.get("format_version") != FORMAT_VERSION:
        raise InputError(path, f"format_version {doc.get('format_version')!r} is not {FORMAT_VERSION}",
                         "format_version")
    return _coefficients(path, doc, "coefficients"), doc


def distortion_entry(path: str | Path, entry, camera_doc: dict | None = None) -> Distortion:
    """The manifest's ``camera.distortion``: a file (relative to ``path``'s folder) or an inline table.

    ``camera_doc`` (the manifest's camera section) is checked against the geometry a file states.
    """
    if isinstance(entry, str):
        file = Path(entry).expanduser()
        file = file if file.is_absolute() else Path(path).parent / file
        if not file.is_file():
            raise InputError(path, f"distortion file {entry!r} not found", "camera.distortion")
        dist, doc = read_distortion_file(file)
        for key in GEOMETRY_KEYS:
            if camera_doc and key in doc and key in camera_doc and not math.isclose(
                    float(doc[key]), float(camera_doc[key]), rel_tol=1e-9):
                raise InputError(path, f"the distortion file {entry!r} is for {key} = {doc[key]}, the camera has "
                                       f"{camera_doc[key]}", "camera.distortion")
        return dist
    return _coefficients(path, entry, "camera.distortion")


def distortion_document(fit, camera, manifests: list[str], n_cycles: int) -> dict:
    """The document of a distortion file from a :class:`dzc.positioning.distortion.DistortionFit`."""
    coeffs = fit.distortion.to_document() if fit.distortion else {n: 0.0 for n in Distortion.NAMES}
    fitted = fit.to_document()
    return {
        "format": FORMAT, "format_version": FORMAT_VERSION, "model": "brown-conrady",
        **coeffs,
        "sigmas": {k: v for k, v in fitted["sigmas"].items() if v is not None},
        "kept": fitted["kept"], "reason": fit.reason,
        "focal_length_mm": camera.focal_length_mm, "pixel_size_um": camera.pixel_size_um,
        "width_px": camera.width_px, "height_px": camera.height_px,
        "principal_point_px": [float(v) for v in camera.principal_px],
        "rms_before_px": fitted["rms_before_px"], "rms_after_px": fitted["rms_after_px"],
        "corner_px": fitted["corner_px"], "p_value": fitted["p_value"],
        "n_cycles": int(n_cycles), "n_frames": int(fit.n_frames), "n_stars": int(fit.n_stars),
        "manifests": [str(m) for m in manifests],
    }


def write_distortion_file(path: str | Path, doc: dict) -> Path:
    """Write a distortion document as JSON, or TOML when ``path`` ends in ``.toml``."""
    from ..atomic import atomic_write_text

    path = Path(path)
    if path.suffix.lower() == ".toml":
        return atomic_write_text(path, _toml(doc))
    return atomic_write_text(path, json.dumps(doc, indent=1) + "\n")


def _toml(doc: dict) -> str:
    """The flat distortion document as TOML (scalars, lists of scalars, one table of sigmas)."""
    def value(v):
        if isinstance(v, bool):
            return "true" if v else "false"
        if isinstance(v, (int, float)):
            return repr(float(v)) if isinstance(v, float) else str(v)
        if isinstance(v, list):
            return "[" + ", ".join(value(x) for x in v) + "]"
        if v is None:
            return '"none"'
        return json.dumps(str(v))  # a JSON string is a valid TOML basic string

    lines = [f"{k} = {value(v)}" for k, v in doc.items() if not isinstance(v, dict) and v is not None]
    for k, v in doc.items():
        if isinstance(v, dict):
            lines += ["", f"[{k}]"] + [f"{kk} = {value(vv)}" for kk, vv in v.items() if vv is not None]
    return "\n".join(lines) + "\n"
