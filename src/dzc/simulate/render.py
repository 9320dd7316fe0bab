"""Render realistic DZC star frames (uint16 ADU) from pixel positions and fluxes.

Pixel convention: 0-based, (0, 0) is the centre of the first pixel, x = column,
y = row, so a star at ``(x, y)`` lands in ``data_adu[y, x]``.  Pixel ``(i, j)``
covers ``[i - 0.5, i + 0.5] x [j - 0.5, j + 0.5]``.

The frame model, in electrons per pixel, is

``sky_e + gx (x - xc) + gy (y - yc)`` (linear gradient about the frame centre)
+ stars (pixel-integrated circular Gaussian PSF, Poisson noise)
+ hot pixels + cosmic rays, plus Gaussian read noise; then
``ADU = electrons / gain + bias``, rounded and clipped to ``[0, saturation]``.

Sky shot noise uses the normal approximation ``N(sky, sky)`` when the sky
is at least :data:`SKY_NORMAL_MIN_E` electrons per pixel (exact Poisson below),
star photons are drawn exactly with Poisson on each star's stamp.

Photometric defaults (see :func:`magnitude_to_electrons`): zero point
``ZERO_POINT_MAG = 19.3`` (1 e/s at magnitude 19.3), 1 s exposure, sky
1000 e/px, read noise 10 e, gain 0.8 e/ADU, bias 500 ADU and PSF sigma
1.7 px.  With these a magnitude 11 star gives ~2100 e and a PSF-photometry
SNR of ~10, and a magnitude 4 star (1.3e6 e, ~7e4 e in its central pixel)
saturates at 65535 ADU; stars brighter than about magnitude 4.3 saturate.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.special import erf

from ..errors import DzcError

__all__ = [
    "ZERO_POINT_MAG",
    "SKY_NORMAL_MIN_E",
    "RenderError",
    "RenderedFrame",
    "magnitude_to_electrons",
    "pixel_integrated_gaussian_1d",
    "render_frame",
]

#: Magnitude that yields 1 electron per second of exposure (default zero point).
ZERO_POINT_MAG = 19.3
#: Sky level (e/px) from which the sky shot noise is drawn as a normal variate.
SKY_NORMAL_MIN_E = 20.0
_UINT16_MAX = 65535
_ROW_BLOCK = 256  # rows per block of sky noise (bounds the temporaries)


class RenderError(DzcError, ValueError):
    """Invalid input to the frame renderer (the message names the value)."""


@dataclass(frozen=True)
class RenderedFrame:
    """A rendered frame and the truth of its artefacts.

    Attributes
    ----------
    data_adu : numpy.ndarray
        ``(height_px, width_px)`` uint16 image, ``data_adu[y, x]``.
    hot_pixel_xy_px : numpy.ndarray
        ``(H, 2)`` integer (x, y) positions of the hot pixels.
    cosmic_ray_xy_px : numpy.ndarray
        ``(C, 2)`` (x, y) centre of each cosmic-ray hit or streak.
    cosmic_ray_pixels_xy_px : numpy.ndarray
        ``(M, 2)`` integer (x, y) of every pixel touched by a cosmic ray.
    star_xy_px : numpy.ndarray
        ``(N, 2)`` the star positions that were rendered (input, float).
    star_flux_e : numpy.ndarray
        ``(N,)`` expected electrons per star after cloud transmission.
    """

    data_adu: np.ndarray
    hot_pixel_xy_px: np.ndarray
    cosmic_ray_xy_px: np.ndarray
    cosmic_ray_pixels_xy_px: np.ndarray
    star_xy_px: np.ndarray
    star_flux_e: np.ndarray


def magnitude_to_electrons(
    mag: float | np.ndarray,
    zero_point_mag: float = ZERO_POINT_MAG,
    exposure_s: float = 1.0,
) -> float | np.ndarray:
    """Expected photo-electrons of a star of magnitude ``mag``.

    ``flux_e = exposure_s * 10 ** (-0.4 * (mag - zero_point_mag))``.  With the
    default zero point (19.3) and the renderer's default sky and noise, a
    magnitude 11 star has SNR ~10 and magnitude 4 saturates.

    Parameters
    ----------
    mag : float or array_like
        Instrumental magnitude(s).
    zero_point_mag : float
        Magnitude giving 1 e/s.
    exposure_s : float
        Exposure time in seconds, > 0.

    Returns
    -------
    float or numpy.ndarray
        Electrons, same shape as ``mag``.
    """
    if not exposure_s > 0:
        raise RenderError(f"exposure_s must be > 0, got {exposure_s!r}")
    out = exposure_s * 10.0 ** (-0.4 * (np.asarray(mag, dtype=float) - zero_point_mag))
    return float(out) if np.ndim(out) == 0 else out


def pixel_integrated_gaussian_1d(centre_px: float, first_px: int, n_px: int, sigma_px: float) -> np.ndarray:
    """Fraction of a unit 1-D Gaussian falling in each of ``n_px`` pixels.

    Pixel ``i`` (starting at ``first_px``) covers ``[i - 0.5, i + 0.5]``; the
    value is ``0.5 * (erf((i + 0.5 - c) / (sqrt2 s)) - erf((i - 0.5 - c) / (sqrt2 s)))``.
    """
    edges = np.arange(first_px, first_px + n_px + 1, dtype=float) - 0.5 - centre_px
    cdf = 0.5 * erf(edges / (np.sqrt(2.0) * sigma_px))
    return np.diff(cdf)


def _check_positive(name: str, value: float, allow_zero: bool = False) -> None:
    ok = value >= 0 if allow_zero else value > 0
    if not (np.isfinite(value) and ok):
        raise RenderError(f"{name} must be {'>= 0' if allow_zero else '> 0'} and finite, got {value!r}")


def render_frame(
    xy_px: np.ndarray,
    flux_e: np.ndarray,
    *,
    width_px: int = 4096,
    height_px: int = 4096,
    psf_sigma_px: float = 1.7,
    sky_e: float = 1000.0,
    sky_gradient: tuple[float, float] = (0.0, 0.0),
    read_noise_e: float = 10.0,
    gain_e_per_adu: float = 0.8,
    bias_adu: float = 500.0,
    saturation_adu: float = 65535.0,
    hot_pixels: int = 0,
    cosmic_rays: int = 0,
    cloud_transmission: float = 1.0,
    rng: np.random.Generator | int | None = None,
) -> RenderedFrame:
    """Render one frame with stars, sky gradient, noise and artefacts.

    Size exemption: fifteen parameters, thirteen of them keyword-only physical settings of the
    frame, each with a default and documented below (numpy's style); a settings object would only
    move them; the body is the four stages of the image in the order of their random draws.

    Pixel convention: 0-based, (0, 0) is the centre of the first pixel,
    x = column, y = row; the star ``(x, y)`` is centred at ``data_adu[y, x]``.

    Parameters
    ----------
    xy_px : array_like, shape (N, 2)
        Star centres (x, y) in pixels; stars off the frame are clipped.
    flux_e : array_like, shape (N,)
        Expected electrons per star above the atmosphere/clouds (>= 0).
    width_px, height_px : int
        Frame size (columns, rows).
    psf_sigma_px : float
        Sigma of the circular Gaussian PSF, integrated exactly over each
        pixel on a stamp of +-6 sigma.
    sky_e : float
        Sky level at the frame centre, electrons per pixel.
    sky_gradient : (float, float)
        Sky slope (d sky/dx, d sky/dy) in electrons per pixel per pixel,
        about the frame centre ((width-1)/2, (height-1)/2); the sky is
        floored at 0.
    read_noise_e : float
        Gaussian read noise, electrons rms.
    gain_e_per_adu : float
        Electrons per ADU.
    bias_adu : float
        Offset added to every pixel, ADU.
    saturation_adu : float
        Output clip level, at most 65535.
    hot_pixels : int
        Number of hot pixels (single pixels with 500 to 1e5 extra e,
        log-uniform, some saturate).
    cosmic_rays : int
        Number of cosmic rays: half compact hits of 1-3 adjacent pixels,
        half thin streaks 4-15 px long; 800 to 2e4 e per pixel.
    cloud_transmission : float
        Factor in [0, 1] applied to the star fluxes (0: no stars).
    rng : numpy.random.Generator or int or None
        Random generator or seed.

    Returns
    -------
    RenderedFrame
    """
    rng = np.random.default_rng(rng)
    xy = np.asarray(xy_px, dtype=float).reshape(-1, 2)
    flux = np.asarray(flux_e, dtype=float).reshape(-1)
    if flux.shape[0] != xy.shape[0]:
        raise RenderError(f"xy_px has {xy.shape[0]} stars but flux_e has {flux.shape[0]}")
    if not np.all(np.isfinite(xy)):
        raise RenderError("xy_px contains non-finite positions")
    if not np.all(np.isfinite(flux) & (flux >= 0)):
        raise RenderError(f"flux_e must be finite and >= 0, got min {flux.min() if flux.size else None!r}")
    for name, value in (("width_px", width_px), ("height_px", height_px)):
        if int(value) != value or value < 1:
            raise RenderError(f"{name} must be a positive integer, got {value!r}")
    width_px, height_px = int(width_px), int(height_px)
    _check_positive("psf_sigma_px", psf_sigma_px)
    _check_positive("sky_e", sky_e, allow_zero=True)
    _check_positive("read_noise_e", read_noise_e, allow_zero=True)
    _check_positive("gain_e_per_adu", gain_e_per_adu)
    _check_positive("saturation_adu", saturation_adu)
    if not 0.0 <= cloud_transmission <= 1.0:
        raise RenderError(f"cloud_transmission must be in [0, 1], got {cloud_transmission!r}")
    if hot_pixels < 0 or cosmic_rays < 0:
        raise RenderError(f"hot_pixels and cosmic_rays must be >= 0, got {hot_pixels!r}, {cosmic_rays!r}")
    gx, gy = (float(v) for v in sky_gradient)

    # --- sky (+ shot noise + read noise), float32 electrons, in row blocks ---
    xs = (np.arange(width_px, dtype=np.float32) - np.float32((width_px - 1) / 2)) * np.float32(gx)
    ys = (np.arange(height_px, dtype=np.float32) - np.float32((height_px - 1) / 2)) * np.float32(gy)
    sky_row = np.float32(sky_e) + xs
    img = np.empty((height_px, width_px), dtype=np.float32)
    rn2 = np.float32(read_noise_e**2)
    for r0 in range(0, height_px, _ROW_BLOCK):
        r1 = min(r0 + _ROW_BLOCK, height_px)
        sky = ys[r0:r1, None] + sky_row[None, :]
        np.maximum(sky, 0.0, out=sky)
        block = img[r0:r1]
        if sky_e >= SKY_NORMAL_MIN_E:
            rng.standard_normal(out=block, dtype=np.float32)
            block *= np.sqrt(sky + rn2)
            block += sky
        else:
            block[...] = rng.poisson(sky)
            if read_noise_e > 0:
                block += np.float32(read_noise_e) * rng.standard_normal(sky.shape, dtype=np.float32)

    # --- stars: exact Poisson on +-6 sigma pixel-integrated stamps ------------
    half = int(np.ceil(6.0 * psf_sigma_px))
    flux = flux * float(cloud_transmission)
    for (x, y), f in zip(xy, flux):
        if f <= 0:
            continue
        ix, iy = int(np.floor(x + 0.5)), int(np.floor(y + 0.5))
        x0, x1 = max(ix - half, 0), min(ix + half + 1, width_px)
        y0, y1 = max(iy - half, 0), min(iy + half + 1, height_px)
        if x0 >= x1 or y0 >= y1:
            continue
        px = pixel_integrated_gaussian_1d(x, x0, x1 - x0, psf_sigma_px)
        py = pixel_integrated_gaussian_1d(y, y0, y1 - y0, psf_sigma_px)
        lam = f * np.outer(py, px)
        img[y0:y1, x0:x1] += rng.poisson(lam).astype(np.float32)

    # --- hot pixels ---------------------------------------------------------
    hot_xy = np.column_stack(
        [rng.integers(0, width_px, hot_pixels), rng.integers(0, height_px, hot_pixels)]
    ).astype(np.int64)
    if hot_pixels:
        hot_e = np.exp(rng.uniform(np.log(500.0), np.log(1e5), hot_pixels)).astype(np.float32)
        np.add.at(img, (hot_xy[:, 1], hot_xy[:, 0]), hot_e)

    # --- cosmic rays ----------------------------------------------------------
    cr_centres, cr_pixels = _cosmic_rays(img, cosmic_rays, rng)

    # --- electrons -> ADU, quantise, clip -------------------------------------
    img *= np.float32(1.0 / gain_e_per_adu)
    img += np.float32(bias_adu)
    np.rint(img, out=img)
    np.clip(img, 0.0, min(float(saturation_adu), _UINT16_MAX), out=img)
    data = img.astype(np.uint16)
    return RenderedFrame(
        data_adu=data,
        hot_pixel_xy_px=hot_xy,
        cosmic_ray_xy_px=cr_centres,
        cosmic_ray_pixels_xy_px=cr_pixels,
        star_xy_px=xy,
        star_flux_e=flux,
    )


_HIT_SHAPES = (
    np.array([[0, 0]]),
    np.array([[0, 0], [1, 0]]),
    np.array([[0, 0], [0, 1]]),
    np.array([[0, 0], [1, 0], [0, 1]]),
    np.array([[0, 0], [1, 0], [2, 0]]),
    np.array([[0, 0], [1, 1], [2, 2]]),
)


def _cosmic_rays(img: np.ndarray, n: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Add ``n`` cosmic rays to ``img`` (electrons, in place); returns truth arrays."""
    height_px, width_px = img.shape
    centres = np.empty((n, 2), dtype=float)
    pixels: list[np.ndarray] = []
    for k in range(n):
        cx, cy = rng.uniform(8, width_px - 8), rng.uniform(8, height_px - 8)
        if k % 2 == 0:  # compact hit, 1-3 pixels
            shape = _HIT_SHAPES[rng.integers(len(_HIT_SHAPES))]
            pix = np.floor(np.array([cx, cy]) + 0.5).astype(np.int64) + shape
        else:  # thin streak
            length = rng.uniform(4.0, 15.0)
            ang = rng.uniform(0, np.pi)
            t = np.linspace(-length / 2, length / 2, int(np.ceil(length * 2)) + 1)
            pts = np.column_stack([cx + t * np.cos(ang), cy + t * np.sin(ang)])
            pix = np.unique(np.floor(pts + 0.5).astype(np.int64), axis=0)
        pix[:, 0] = np.clip(pix[:, 0], 0, width_px - 1)
        pix[:, 1] = np.clip(pix[:, 1], 0, height_px - 1)
        pix = np.unique(pix, axis=0)
        energy = np.exp(rng.uniform(np.log(800.0), np.log(2e4), len(pix))).astype(np.float32)
        np.add.at(img, (pix[:, 1], pix[:, 0]), energy)
        centres[k] = pix.mean(axis=0)
        pixels.append(pix)
    allpix = np.concatenate(pixels) if pixels else np.empty((0, 2), dtype=np.int64)
    return centres, allpix
