"""Render a simulated cycle as 16-bit FITS frames and point its manifest at them."""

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
    seed: int = 0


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


def write_images(sim: SimCycle, out_dir: str | os.PathLike, spec: ImageSpec = ImageSpec(), progress=None) -> Path:
    """Write ``frame_NN.fits`` for every frame and a manifest ``manifest.json`` that uses them.

    DATE-OBS is the exposure start and EXPTIME its length (the reader adds half of it);
    the manifest also carries ``time_utc`` (mid-exposure). Returns the manifest path.
    """
    from astropy.time import Time, TimeDelta

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    artefacts = []
    for k, fr in enumerate(sim.frames):
        rendered = render_sim_frame(sim, k, spec)
        start = (Time(fr.time_utc, format="isot", scale="utc") - TimeDelta(spec.exposure_s / 2, format="sec")).isot
        write_fits_image(out / f"frame_{fr.position:02d}.fits", rendered.data_adu, {
            "DATE-OBS": (start, "UTC at exposure start"), "EXPTIME": (spec.exposure_s, "s"),
            "DZC-POS": fr.position, "DZC-ROT": (fr.rotation_deg, "rotation, deg"),
        })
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
    return path
