"""Render a simulated cycle as 16-bit FITS frames and point its manifest at them.

The frames carry the headers of an instrument (the shipped profile ``dzc-sim``
reads them): ``DATE-OBS`` the exposure start as stamped by the camera (the
shutter opens ``ImageSpec.shutter_delay_s`` later), ``EXPTIME``, ``DZC-POS``
(position in the cycle), ``DZC-ROT`` (turn angle, deg), ``DZC-INCM`` /
``DZC-INCN`` (inclinometer readings m, n, arcsec) and the manifest's site as
``OBSGEO-B`` / ``OBSGEO-L`` / ``OBSGEO-H`` (deg, deg, m).  With ``tilt_log``
the readings go to a CSV file instead, in the format of the shipped profile
``example-tilt-log``.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..io.fits import write_fits_image
from .cycle import SimCycle
from .render import magnitude_to_electrons, render_frame


@dataclass(frozen=True)
class ImageSpec:
    """How the frames look: photometry, artefacts and weather (defaults: a clear night)."""

    exposure_s: float = 1.0
    psf_sigma_px: float = 1.7
    sky_e: float = 1000.0
    sky_gradient_e_per_px: tuple[float, float] = (0.02, -0.015)
    hot_pixels: int = 25
    cosmic_rays: int = 6
    cloudy_positions: tuple[int, ...] = ()  # frames behind clouds (transmission 0)
    shutter_delay_s: float = 0.0  # the shutter opens this long after the DATE-OBS stamp
    seed: int = 0


# the tilt log of the shipped profile 'example-tilt-log' (src/dzc/data/instruments/example-tilt-log.toml)
TILT_LOG_COLUMNS = ("utc", "incl_x_arcsec", "incl_y_arcsec")
TILT_LOG_TIME_FORMAT = "%Y-%m-%d %H:%M:%S.%f"
TILT_LOG_STEP_S = 4.0
TILT_LOG_DRIFT_ARCSEC_S = 0.05


def render_sim_frame(sim: SimCycle, k: int, spec: ImageSpec = ImageSpec()):
    """Render frame ``k`` of ``sim`` from the noise-free positions of its catalog stars."""
    fr = sim.frames[k]
    real = fr.true_id > 0
    flux_e = magnitude_to_electrons(fr.true_mag[real], exposure_s=spec.exposure_s)
    return render_frame(
        fr.true_xy_px[real], np.atleast_1d(flux_e),
        width_px=sim.camera.width_px, height_px=sim.camera.height_px,
        psf_sigma_px=spec.psf_sigma_px, sky_e=spec.sky_e, sky_gradient=spec.sky_gradient_e_per_px,
        hot_pixels=spec.hot_pixels, cosmic_rays=spec.cosmic_rays,
        cloud_transmission=0.0 if fr.position in spec.cloudy_positions else 1.0,
        rng=np.random.default_rng([spec.seed, fr.position]),
    )


def frame_header(sim: SimCycle, k: int, spec: ImageSpec = ImageSpec(), tilt_in_header: bool = True) -> dict:
    """The instrument header of frame ``k`` (keyword -> (value, comment)); see the module docstring."""
    from astropy.time import Time, TimeDelta

    fr = sim.frames[k]
    stamp = (Time(fr.time_utc, format="isot", scale="utc")
             - TimeDelta(spec.exposure_s / 2 + spec.shutter_delay_s, format="sec"))
    stamp.precision = 6
    site = sim.manifest_site
    header = {
        "DATE-OBS": (stamp.isot, "UTC at exposure start (camera stamp)"), "EXPTIME": (spec.exposure_s, "[s]"),
        "DZC-POS": (fr.position, "position in the cycle"), "DZC-ROT": (fr.rotation_deg, "[deg] turn angle"),
        "OBSGEO-B": (site.lat_deg, "[deg] geodetic latitude"), "OBSGEO-L": (site.lon_deg, "[deg] east longitude"),
        "OBSGEO-H": (site.height_m, "[m] height"),
    }
    if tilt_in_header and fr.tilt_arcsec is not None:
        header["DZC-INCM"] = (fr.tilt_arcsec[0], "[arcsec] inclinometer m")
        header["DZC-INCN"] = (fr.tilt_arcsec[1], "[arcsec] inclinometer n")
    return header


def write_tilt_log(sim: SimCycle, path: str | os.PathLike, spec: ImageSpec = ImageSpec()) -> Path:
    """The inclinometer readings as a CSV log sampled every 4 s, not at the frames' times.

    Each reading drifts linearly (0.05"/s) through the frame's value, which it
    takes at mid-exposure; a sample belongs to the nearest frame, so linear
    interpolation at mid-exposure gives the frame's reading back exactly.
    """
    from astropy.time import Time, TimeDelta

    mids = Time([fr.time_utc for fr in sim.frames], format="isot", scale="utc")
    t0 = mids[0] - TimeDelta(spec.exposure_s + 7.3, format="sec")  # grid not aligned with the frames
    span_s = (mids[-1] - t0).sec + spec.exposure_s + 7.3
    offsets_s = np.arange(0.0, span_s + TILT_LOG_STEP_S, TILT_LOG_STEP_S)
    times = t0 + TimeDelta(offsets_s, format="sec")
    from_mid_s = (times[:, None] - mids[None, :]).sec  # (samples, frames)
    nearest = np.argmin(np.abs(from_mid_s), axis=1)
    lines = [",".join(TILT_LOG_COLUMNS)]
    for i, t in enumerate(times):
        fr = sim.frames[nearest[i]]
        if fr.tilt_arcsec is None:
            continue
        drift = TILT_LOG_DRIFT_ARCSEC_S * from_mid_s[i, nearest[i]]
        stamp = t.to_datetime().strftime(TILT_LOG_TIME_FORMAT)
        lines.append(f"{stamp},{fr.tilt_arcsec[0] + drift:.6f},{fr.tilt_arcsec[1] - drift:.6f}")
    out = Path(path)
    out.write_text("\n".join(lines) + "\n")
    return out


def write_images(sim: SimCycle, out_dir: str | os.PathLike, spec: ImageSpec = ImageSpec(), progress=None,
                 tilt_log: str | None = None) -> Path:
    """Write ``frame_NN.fits`` for every frame and a manifest ``manifest.json`` that uses them.

    DATE-OBS is the exposure start and EXPTIME its length (the reader adds half of it);
    the manifest also carries ``time_utc`` (mid-exposure). With ``tilt_log`` (a file
    name) the inclinometer readings go to that CSV (:func:`write_tilt_log`) instead of
    the headers. Returns the manifest path.
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    artefacts = []
    for k, fr in enumerate(sim.frames):
        rendered = render_sim_frame(sim, k, spec)
        write_fits_image(out / f"frame_{fr.position:02d}.fits", rendered.data_adu,
                         frame_header(sim, k, spec, tilt_in_header=tilt_log is None))
        artefacts.append({"position": fr.position, "hot_pixels": rendered.hot_pixel_xy_px.tolist(),
                          "cosmic_rays": rendered.cosmic_ray_xy_px.tolist()})
        if progress is not None:
            progress(f"frame {fr.position}")
    manifest = sim.manifest()
    for entry in manifest["frames"]:
        entry.pop("stars", None)
        entry["image"] = f"frame_{entry['position']:02d}.fits"
    path = out / "manifest.json"
    path.write_text(json.dumps(manifest, indent=1))
    (out / "artefacts.json").write_text(json.dumps(artefacts))
    if tilt_log is not None:
        write_tilt_log(sim, out / tilt_log, spec)
    return path
