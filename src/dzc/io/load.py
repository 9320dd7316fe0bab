"""From a manifest on disk to a :class:`dzc.cycle.CycleInput` (star lists read, images detected)."""

from __future__ import annotations

import functools
import os
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np

from ..cycle import CycleInput, FrameInput
from .errors import InputError
from .manifest import FrameEntry, Manifest, load_manifest
from .starlist import read_star_csv


#: Environment variable: the number of threads that read and detect the images of a cycle (default: the cores).
WORKERS_ENV = "DZC_DETECT_WORKERS"
#: Environment variable: ``1`` reads and detects the images on threads instead of forked processes.
THREADS_ENV = "DZC_DETECT_THREADS"

_buffers = threading.local()


def _frame_buffer(shape: tuple[int, ...], dtype=np.float32) -> np.ndarray:
    """This thread's frame buffer of ``shape`` and ``dtype``, reused from frame to frame: a fresh array
    of 32-64 MB costs more in page faults than reading and converting the frame into it."""
    buf = getattr(_buffers, "frame", None)
    if buf is None or buf.shape != tuple(shape) or buf.dtype != dtype:
        buf = _buffers.frame = None  # the old buffer goes before the new one is allocated
        buf = _buffers.frame = np.empty(shape, dtype=dtype)
    return buf


def detect_workers(n_images: int) -> int:
    """Workers (processes or threads) for the images of a cycle: ``$DZC_DETECT_WORKERS``, else the usable cores, at most one per image."""
    env = os.environ.get(WORKERS_ENV, "").strip()
    if env.isdigit() and int(env) >= 1:
        n = int(env)
    else:
        n = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
    return max(1, min(n, n_images))


def _can_fork() -> bool:
    """Whether worker processes may be forked here: the platform forks, this process is no daemon
    (a Dask or multiprocessing worker may have no children) and no other thread runs (a fork copies
    the locks other threads hold); ``$DZC_DETECT_THREADS=1`` asks for threads."""
    import multiprocessing

    return ("fork" in multiprocessing.get_all_start_methods() and not multiprocessing.current_process().daemon
            and threading.active_count() == 1 and os.environ.get(THREADS_ENV, "") != "1")


def _detection_pool(n_workers: int):
    """The pool that reads and detects a cycle's images: forked processes where possible, else threads.

    Threads share the GIL, which the detector's per-region Python work holds: on 2 cores 16 frames of
    4096 x 4096 took 1.23-1.33 s on two threads vs 1.46-1.51 s serial, 0.75-0.80 s on two forked
    processes. A forked worker starts in milliseconds with everything already imported; only each
    frame's star list (and header) comes back.
    """
    if _can_fork():
        import multiprocessing
        from concurrent.futures import ProcessPoolExecutor

        from ..detection import detect_stars  # noqa: F401  (imported once here, not in every worker)
        from .fits import read_fits_image  # noqa: F401

        return ProcessPoolExecutor(max_workers=n_workers, mp_context=multiprocessing.get_context("fork"))
    from concurrent.futures import ThreadPoolExecutor

    return ThreadPoolExecutor(max_workers=n_workers, thread_name_prefix="dzc-detect")


def _image_frame(entry: FrameEntry, manifest: Manifest) -> tuple[FrameInput, float, Any]:
    """Detect the stars of a FITS frame; a frame that cannot be read or has no stars is a failed frame.

    Returns the frame, the milliseconds of reading and detection, and the image's header (None when
    the file could not be read).  The pixels go into this thread's reused frame buffer; nothing
    returned refers to them.
    """
    from ..detection import DetectionError, detect_stars
    from .fits import FitsError, FitsHeaderError, read_fits_image

    t0 = time.perf_counter()
    try:
        # integer frames stay integers (the detector's results are the same; half the bytes of float32)
        img = read_fits_image(entry.image_path, hdu=entry.image_hdu, plane=entry.image_plane, out=_frame_buffer,
                              keep_integers=True)
    except FitsHeaderError as exc:  # a corrupt header is bad input (exit 2), not a cloudy frame
        raise InputError(exc.path, exc.problem) from None
    except FitsError as exc:
        return FrameInput(entry.position, entry.time_utc or "", entry.rotation_deg, np.empty((0, 2)), np.empty(0),
                          entry.tilt_arcsec, failure=str(exc)), (time.perf_counter() - t0) * 1000, None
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
                          entry.tilt_arcsec, failure=f"{entry.image_path}: {exc}"), (time.perf_counter() - t0) * 1000, \
            img.header
    ms = (time.perf_counter() - t0) * 1000
    rel = det.reliable() if hasattr(det, "reliable") else det
    xy, flux = np.asarray(rel.xy_px, float), np.asarray(rel.flux, float)
    if len(xy) == 0:
        return FrameInput(entry.position, time_utc, entry.rotation_deg, xy.reshape(0, 2), flux, entry.tilt_arcsec,
                          failure=f"{entry.image_path}: no stars detected"), ms, img.header
    return FrameInput(entry.position, time_utc, entry.rotation_deg, xy, flux, entry.tilt_arcsec,
                      xy_err_px=np.asarray(rel.xy_err_px, float)), ms, img.header


def _exposure_s(entry: FrameEntry, header=None) -> float | None:
    """The exposure length: the manifest's, else the image header's EXPTIME (or EXPOSURE); ``header``:
    the image's header when already read."""
    if entry.exposure_s is not None or entry.image_path is None:
        return entry.exposure_s
    from .fits import FitsError, read_fits_header

    try:
        header = read_fits_header(entry.image_path, hdu=entry.image_hdu) if header is None else header
    except FitsError:  # the frame itself has already failed (or will) with its own reason
        return None
    for key in ("EXPTIME", "EXPOSURE"):
        value = header.get(key)
        if isinstance(value, (int, float)) and not isinstance(value, bool) and 0 <= value <= 86400:
            return float(value)
    return None


def frame_times(cycle: CycleInput, manifest: Manifest, headers: dict | None = None) -> dict:
    """Per frame: mid-exposure (``time_utc``) and, where the exposure is known, its start and length.

    ``headers``: ``{position: FITS header}`` of the images already read (the others are read here).
    Returns ``{position: {"mid_utc", "start_utc"?, "exposure_s"?}}`` (ISO 8601 UTC, microseconds).
    """
    from ..astrometry import utc_jd
    from ..eop import utc_add_seconds, utc_isot  # astropy.time's results without its ~0.3 s import

    headers = headers or {}

    entries = {e.position: e for e in manifest.frames}
    out = {}
    for frame in cycle.frames:
        if not frame.time_utc:
            continue
        mid = utc_jd(frame.time_utc)
        doc = {"mid_utc": utc_isot(*mid)}
        entry = entries.get(frame.position)
        exposure_s = _exposure_s(entry, headers.get(frame.position)) if entry is not None else None
        if exposure_s is not None:
            doc.update(start_utc=utc_isot(*utc_add_seconds(*mid, -exposure_s / 2)), exposure_s=exposure_s)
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
        ``detect_ms`` (reading and detection, summed over the images), ``frames_ms`` (the wall time of
        reading all frames, the images on ``detect_workers`` processes or threads), ``n_images``, ``frame_times``
        (per position: ``mid_utc``, ``start_utc``, ``exposure_s`` where known).

    Raises
    ------
    InputError
        For a malformed manifest or star list (one line, naming file and field).
    """
    manifest = path_or_manifest if isinstance(path_or_manifest, Manifest) else load_manifest(path_or_manifest)
    t0 = time.perf_counter()
    images = [e for e in manifest.frames if e.image_path is not None]
    n_workers = detect_workers(len(images))
    frames, headers = [], {}
    detect_ms = 0.0
    # images only: a star list's cycle does without the pool's import
    pool = _detection_pool(n_workers) if n_workers > 1 else None
    # the frames are read and detected concurrently, each on its own; the results are those of the
    # serial loop, in order
    detected = (pool.map if pool is not None else map)(functools.partial(_image_frame, manifest=manifest), images)
    try:
        for entry in manifest.frames:
            if entry.stars_path is not None:
                xy, flux = read_star_csv(entry.stars_path)
                frames.append(FrameInput(entry.position, entry.time_utc, entry.rotation_deg, xy, flux, entry.tilt_arcsec))
            else:
                frame, ms, headers[entry.position] = next(detected)
                detect_ms += ms
                frames.append(frame)
            if progress is not None:
                progress(f"frame {entry.position}")
    finally:
        if pool is not None:
            pool.shutdown(wait=True, cancel_futures=True)
    images_ms = (time.perf_counter() - t0) * 1000
    cycle = CycleInput(manifest.site, manifest.camera, tuple(frames), manifest.catalog, manifest.anchors,
                       manifest.mag_limit, tilt_mode=manifest.tilt_mode,
                       inclinometer_sigma_arcsec=manifest.inclinometer_sigma_arcsec, parity=manifest.parity,
                       quality=manifest.quality)
    return cycle, manifest, {"detect_ms": detect_ms, "frames_ms": images_ms, "detect_workers": n_workers,
                             "n_images": len(images), "frame_times": frame_times(cycle, manifest, headers)}
