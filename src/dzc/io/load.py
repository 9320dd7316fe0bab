"""From a manifest on disk to a :class:`dzc.cycle.CycleInput` (star lists read, images detected)."""

from __future__ import annotations

import os
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from .errors import InputError
from .manifest import FrameEntry, Manifest, load_manifest
from .starlist import read_star_csv

if TYPE_CHECKING:  # dzc.cycle loads after the images' workers have started
    from ..cycle import CycleInput, FrameInput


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


def _thread_pool(n_workers: int):
    """Threads that read and detect a cycle's images where no process can be forked.

    Threads share the GIL, which the detector's per-region Python work holds: on 2 cores 16 frames of
    4096 x 4096 took 1.23-1.33 s on two threads vs 1.46-1.51 s serial, 0.75-0.80 s on two forked
    processes (:class:`ImageReading`).
    """
    from concurrent.futures import ThreadPoolExecutor

    return ThreadPoolExecutor(max_workers=n_workers, thread_name_prefix="dzc-detect")


@dataclass(frozen=True)
class DetectedImage:
    """One image read and detected: plain arrays and strings, what a worker process sends back.

    ``time_utc``: the manifest's time, else the header's DATE-OBS ("" when the file could not be
    read); ``failure``: why the frame has no stars (None when it has); ``ms``: the milliseconds of
    reading and detection; ``header``: the image's header (None when it could not be read).
    """

    time_utc: str
    xy_px: np.ndarray
    flux: np.ndarray
    xy_err_px: np.ndarray | None
    failure: str | None
    ms: float
    header: Any

    def frame(self, entry: FrameEntry) -> "FrameInput":
        """The frame of the cycle (:class:`dzc.cycle.FrameInput`) at ``entry``."""
        from ..cycle import FrameInput

        if self.failure is not None:
            return FrameInput(entry.position, self.time_utc, entry.rotation_deg, np.empty((0, 2)), np.empty(0),
                              entry.tilt_arcsec, failure=self.failure)
        return FrameInput(entry.position, self.time_utc, entry.rotation_deg, self.xy_px, self.flux,
                          entry.tilt_arcsec, xy_err_px=self.xy_err_px)


def _failed(time_utc: str, failure: str, t0: float, header) -> DetectedImage:
    return DetectedImage(time_utc, np.empty((0, 2)), np.empty(0), None, failure, (time.perf_counter() - t0) * 1000,
                         header)


def detect_image(entry: FrameEntry, manifest: Manifest) -> DetectedImage:
    """Read a FITS frame and detect its stars; a frame that cannot be read or has no stars is a failed
    frame.  The pixels go into this thread's reused frame buffer; nothing returned refers to them.

    Raises
    ------
    InputError
        A corrupt header, no time (neither the manifest's nor DATE-OBS), or an image whose size is
        not the camera's.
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
        return _failed(entry.time_utc or "", str(exc), t0, None)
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
        return _failed(time_utc, f"{entry.image_path}: {exc}", t0, img.header)
    ms = (time.perf_counter() - t0) * 1000
    rel = det.reliable() if hasattr(det, "reliable") else det
    xy, flux = np.asarray(rel.xy_px, float), np.asarray(rel.flux, float)
    if len(xy) == 0:
        return DetectedImage(time_utc, xy.reshape(0, 2), flux, None, f"{entry.image_path}: no stars detected", ms,
                             img.header)
    return DetectedImage(time_utc, xy, flux, np.asarray(rel.xy_err_px, float), None, ms, img.header)


class ImageReading:
    """The images of a manifest being read and detected, started at once and collected by :meth:`outcomes`.

    Where worker processes can be forked, ``detect_workers - 1`` of them start on the images from
    the first on while this process goes on with other work (``dzc solve`` imports the identification
    and loads the catalog meanwhile, ~65 ms); :meth:`outcomes` then reads the images no worker has
    begun, from the last one back, in this process (:mod:`dzc.io.workers`).
    Elsewhere (threads, one worker) the images are read when :meth:`outcomes` is called.  Either way
    the results are those of the serial loop, in order.

    Parameters
    ----------
    manifest : dzc.io.manifest.Manifest
    """

    def __init__(self, manifest: Manifest):
        self.manifest = manifest
        self.images = [e for e in manifest.frames if e.image_path is not None]
        self.n_workers = detect_workers(len(self.images))
        self._t0 = time.perf_counter()
        self._forked = self._threads = None
        if self.n_workers > 1 and _can_fork():
            from ..detection import detect_stars  # noqa: F401  (imported before the fork, not in every worker)
            from .fits import read_fits_image  # noqa: F401
            from .workers import ForkedReading

            # this process is one of the workers, once it has done its other work
            self._forked = ForkedReading(self._read, len(self.images), self.n_workers - 1)
        elif self.n_workers > 1:
            self._threads = _thread_pool(self.n_workers)

    def _read(self, i: int) -> DetectedImage:
        return detect_image(self.images[i], self.manifest)

    def outcomes(self, progress=None) -> list:
        """Every image's outcome, in the manifest's order: done futures whose ``result()`` gives its
        :class:`DetectedImage` or raises its error; the workers are stopped after."""
        from concurrent.futures import wait

        from .workers import run_here

        def done(i: int) -> None:
            if progress is not None:
                progress(f"frame {self.images[i].position}")

        try:
            if self._forked is not None:
                return self._forked.outcomes(done)
            if self._threads is not None:
                futures = [self._threads.submit(self._read, i) for i in range(len(self.images))]
            else:
                futures = [run_here(self._read, i) for i in range(len(self.images))]
            for i, fut in enumerate(futures):
                wait([fut])
                if fut.exception() is None:
                    done(i)
            return futures
        finally:
            self.close()

    @property
    def wall_ms(self) -> float:
        """Milliseconds since the reading started."""
        return (time.perf_counter() - self._t0) * 1000

    def close(self) -> None:
        """Stop the workers (images not begun are not read); idempotent."""
        if self._forked is not None:
            self._forked.close()
            self._forked = None
        if self._threads is not None:
            self._threads.shutdown(wait=True, cancel_futures=True)
            self._threads = None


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


def load_cycle(path_or_manifest: str | Path | Manifest, progress=None,
               reading: ImageReading | None = None) -> tuple["CycleInput", Manifest, dict]:
    """Read a manifest and its frames: star lists read, the stars of images detected.

    Parameters
    ----------
    path_or_manifest : path-like or dzc.io.manifest.Manifest
        A manifest file (JSON or TOML) or one already loaded.
    progress : callable, optional
        Called with a note after each frame is read.
    reading : ImageReading, optional
        The images' reading, already started for this manifest (loaded);
        by default it starts here.

    Returns
    -------
    cycle : dzc.cycle.CycleInput
        The measurements (a frame that could not be read or has no stars carries its ``failure``).
    manifest : dzc.io.manifest.Manifest
    io_stats : dict
        ``detect_ms`` (reading and detection, summed over the images), ``frames_ms`` (the wall time from the
        start of the images' reading to all frames read, the images on ``detect_workers`` processes or
        threads, this process one of them where they are forked), ``n_images``, ``frame_times``
        (per position: ``mid_utc``, ``start_utc``, ``exposure_s`` where known).

    Raises
    ------
    InputError
        For a malformed manifest or star list (one line, naming file and field).
    """
    manifest = path_or_manifest if isinstance(path_or_manifest, Manifest) else load_manifest(path_or_manifest)
    if reading is None:
        reading = ImageReading(manifest)
    elif reading.manifest is not manifest:
        reading.close()
        raise ValueError("load_cycle: reading was started for another manifest")
    frames, headers = [], {}
    detect_ms = 0.0
    try:
        from ..cycle import CycleInput, FrameInput

        detected = iter(reading.outcomes(progress))
        for entry in manifest.frames:
            if entry.stars_path is not None:
                xy, flux = read_star_csv(entry.stars_path)
                frames.append(FrameInput(entry.position, entry.time_utc, entry.rotation_deg, xy, flux, entry.tilt_arcsec))
                if progress is not None:
                    progress(f"frame {entry.position}")
            else:
                det = next(detected).result()  # the first error in the manifest's order is raised
                detect_ms += det.ms
                headers[entry.position] = det.header
                frames.append(det.frame(entry))
    finally:
        reading.close()
    cycle = CycleInput(manifest.site, manifest.camera, tuple(frames), manifest.catalog, manifest.anchors,
                       manifest.mag_limit, tilt_mode=manifest.tilt_mode,
                       inclinometer_sigma_arcsec=manifest.inclinometer_sigma_arcsec, parity=manifest.parity,
                       quality=manifest.quality)
    return cycle, manifest, {"detect_ms": detect_ms, "frames_ms": reading.wall_ms, "detect_workers": reading.n_workers,
                             "n_images": len(reading.images), "frame_times": frame_times(cycle, manifest, headers)}
