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
    from .fits import FitsError, read_fits_image

    t0 = time.perf_counter()
    try:
        img = read_fits_image(entry.image_path, hdu=entry.image_hdu, plane=entry.image_plane)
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
        det = detect_stars(img.data)
    except DetectionError as exc:
        return FrameInput(entry.position, time_utc, entry.rotation_deg, np.empty((0, 2)), np.empty(0),
                          entry.tilt_arcsec, failure=f"{entry.image_path}: {exc}"), (time.perf_counter() - t0) * 1000
    ms = (time.perf_counter() - t0) * 1000
    rel = det.reliable() if hasattr(det, "reliable") else det
    xy, flux = np.asarray(rel.xy_px, float), np.asarray(rel.flux, float)
    if len(xy) == 0:
        return FrameInput(entry.position, time_utc, entry.rotation_deg, xy.reshape(0, 2), flux, entry.tilt_arcsec,
                          failure=f"{entry.image_path}: no stars detected"), ms
    return FrameInput(entry.position, time_utc, entry.rotation_deg, xy, flux, entry.tilt_arcsec), ms


def load_cycle(path_or_manifest: str | Path | Manifest, progress=None) -> tuple[CycleInput, Manifest, dict]:
    """Read a manifest and its frames. Returns the cycle input, the manifest and I/O stats.

    ``progress``, if given, is called with a note after each frame is read.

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
                       manifest.mag_limit)
    return cycle, manifest, {"detect_ms": detect_ms, "n_images": sum(e.image_path is not None for e in manifest.frames)}
