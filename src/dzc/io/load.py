"""From a manifest on disk to a :class:`dzc.cycle.CycleInput` (star lists read, images detected)."""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from ..cycle import CycleInput, FrameInput
from .errors import InputError
from .manifest import FrameEntry, Manifest, load_manifest
from .starlist import read_star_csv


def _image_frame(entry: FrameEntry, manifest: Manifest) -> tuple[FrameInput, float]:
    """Detect the stars of a FITS frame; a frame that cannot be read or has no stars is a failed frame."""
    from ..detection import DetectionError, detect_stars
    from .fits import FitsError, FitsHeaderError, read_fits_image

    t0 = time.perf_counter()
    try:
        img = read_fits_image(entry.image_path, hdu=entry.image_hdu, plane=entry.image_plane)
    except FitsHeaderError as exc:  # a corrupt header is bad input (exit 2), not a cloudy frame
        raise InputError(exc.path, exc.problem) from None
    except FitsError as exc:
        return FrameInput(entry.position, entry.time_utc or "", entry.rotation_deg, np.empty((0, 2)), np.empty(0),
                          entry.tilt_arcsec, failure=str(exc)), (time.perf_counter() - t0) * 1000
    time_utc = entry.time_utc or img.time_utc
    if time_utc is None:
        raise InputError(manifest.path, f"no time_utc and no DATE-OBS in {entry.image_path}",
                         f"frames[position={entry.position}].time_utc")
    if img.data.shape != (manifest.camera.height_px, manifest.camera.width_px):
        raise InputError(entry.image_path, f"image is {img.data.shape[1]}x{img.data.shape[0]} px but the camera is "
                         f"{manifest.camera.width_px}x{manifest.camera.height_px}")
    try:
        det = detect_stars(img.data, **manifest.detection.detect_kwargs())
    except DetectionError as exc:
        return FrameInput(entry.position, time_utc, entry.rotation_deg, np.empty((0, 2)), np.empty(0),
                          entry.tilt_arcsec, failure=f"{entry.image_path}: {exc}"), (time.perf_counter() - t0) * 1000
    ms = (time.perf_counter() - t0) * 1000
    rel = det.reliable() if hasattr(det, "reliable") else det
    xy, flux = np.asarray(rel.xy_px, float), np.asarray(rel.flux, float)
    if len(xy) == 0:
        return FrameInput(entry.position, time_utc, entry.rotation_deg, xy.reshape(0, 2), flux, entry.tilt_arcsec,
                          failure=f"{entry.image_path}: no stars detected"), ms
    return FrameInput(entry.position, time_utc, entry.rotation_deg, xy, flux, entry.tilt_arcsec,
                      xy_err_px=np.asarray(rel.xy_err_px, float)), ms


def _exposure_s(entry: FrameEntry) -> float | None:
    """The exposure length: the manifest's, else the image header's EXPTIME (or EXPOSURE)."""
    if entry.exposure_s is not None or entry.image_path is None:
        return entry.exposure_s
    from .fits import FitsError, read_fits_header

    try:
        header = read_fits_header(entry.image_path, hdu=entry.image_hdu)
    except FitsError:  # the frame itself has already failed (or will) with its own reason
        return None
    for key in ("EXPTIME", "EXPOSURE"):
        value = header.get(key)
        if isinstance(value, (int, float)) and not isinstance(value, bool) and 0 <= value <= 86400:
            return float(value)
    return None


def frame_times(cycle: CycleInput, manifest: Manifest) -> dict:
    """Per frame: mid-exposure (``time_utc``) and, where the exposure is known, its start and length.

    Returns ``{position: {"mid_utc", "start_utc"?, "exposure_s"?}}`` (ISO 8601 UTC, microseconds).
    """
    from astropy.time import Time, TimeDelta

    entries = {e.position: e for e in manifest.frames}
    out = {}
    for frame in cycle.frames:
        if not frame.time_utc:
            continue
        mid = Time(frame.time_utc.replace("Z", ""), format="isot", scale="utc")
        mid.precision = 6
        doc = {"mid_utc": mid.isot}
        exposure_s = _exposure_s(entries[frame.position]) if frame.position in entries else None
        if exposure_s is not None:
            start = mid - TimeDelta(exposure_s / 2, format="sec")
            start.precision = 6
            doc.update(start_utc=start.isot, exposure_s=exposure_s)
        out[frame.position] = doc
    return out


def load_cycle(path_or_manifest: str | Path | Manifest, progress=None) -> tuple[CycleInput, Manifest, dict]:
    """Read a manifest and its frames: star lists read, the stars of images detected.

    Parameters
    ----------
    path_or_manifest : path-like or dzc.io.manifest.Manifest
        A manifest file (JSON or TOML) or one already loaded.
    progress : callable, optional
        Called with a note after each frame is read.

    Returns
    -------
    cycle : dzc.cycle.CycleInput
        The measurements (a frame that could not be read or has no stars carries its ``failure``).
    manifest : dzc.io.manifest.Manifest
    io_stats : dict
        ``detect_ms`` (detection time), ``n_images``, ``frame_times`` (per position: ``mid_utc``,
        ``start_utc``, ``exposure_s`` where known).

    Raises
    ------
    InputError
        For a malformed manifest or star list (one line, naming file and field).
    """
    manifest = path_or_manifest if isinstance(path_or_manifest, Manifest) else load_manifest(path_or_manifest)
    frames = []
    detect_ms = 0.0
    for entry in manifest.frames:
        if entry.stars_path is not None:
            xy, flux = read_star_csv(entry.stars_path)
            frames.append(FrameInput(entry.position, entry.time_utc, entry.rotation_deg, xy, flux, entry.tilt_arcsec))
        else:
            frame, ms = _image_frame(entry, manifest)
            detect_ms += ms
            frames.append(frame)
        if progress is not None:
            progress(f"frame {entry.position}")
    cycle = CycleInput(manifest.site, manifest.camera, tuple(frames), manifest.catalog, manifest.anchors,
                       manifest.mag_limit, tilt_mode=manifest.tilt_mode,
                       inclinometer_sigma_arcsec=manifest.inclinometer_sigma_arcsec, parity=manifest.parity,
                       quality=manifest.quality)
    return cycle, manifest, {"detect_ms": detect_ms, "n_images": sum(e.image_path is not None for e in manifest.frames),
                             "frame_times": frame_times(cycle, manifest)}
