"""Centroids of trailed stars: a fit of the Gaussian-convolved trail segment.

Pixel convention: 0-based, (0, 0) is the centre of the first pixel, x = column,
y = row (``img[y, x]``).

A star that drifts during the exposure (a zenith camera does not track) draws
a segment of length ``L`` along the unit vector ``u``; with a round Gaussian
core of sigma ``s`` its profile, in coordinates ``w`` along and ``v`` across
the trail from the segment's midpoint, is::

    f(w, v) = phi(v / s) / s * [Phi((L/2 - w) / s) - Phi((-L/2 - w) / s)] / L

(``phi``/``Phi``: standard normal density / distribution), symmetric about the
midpoint: the fitted centre is the star at mid-exposure.  Per frame ``s``
comes from the PSF's minor axis and ``L`` from a chi^2 scan over the brightest
clean stars; per star the fit has flux, centre and a constant (local sky),
solved by Gauss-Newton on the stamp (``image[y, x]`` sampled at pixel centres,
with ``SUBSAMPLE`` x ``SUBSAMPLE`` points per pixel when the core is sharp).
An elliptical PSF without a trail is fitted as an elliptical Gaussian
(``L = 0``, its own sigma along the major axis) when that fits the bright stars
better; either model is symmetric, so the centre stays unbiased.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .special import erf

__all__ = ["TrailModel", "fit_trails", "trail_model_for"]

_SQRT2 = np.sqrt(2.0)
_INV_SQRT2PI = 1.0 / np.sqrt(2.0 * np.pi)
GN_ITERATIONS = 5
#: Cores sharper than this (px) are sampled on a SUBSAMPLE x SUBSAMPLE grid per pixel.
SHARP_CORE_PX = 0.8
SUBSAMPLE = 3
#: Trail lengths scanned, as fractions of the moment estimate, and stars used.
LENGTH_GRID = np.linspace(0.0, 1.2, 7)
#: Major-axis sigmas of the elliptical alternative, as fractions of the moment estimate.
ALONG_GRID = np.linspace(0.8, 1.2, 5)
LENGTH_STARS = 10
SCAN_ITERATIONS = 3
_MIN_LENGTH_PX = 0.05


@dataclass(frozen=True)
class TrailModel:
    """Gaussian core sigma (across the trail, and along it when ``along_sigma_px`` is set: an
    elliptical core), trail length and direction (px, rad from +x toward +y)."""

    core_sigma_px: float
    length_px: float
    theta_rad: float
    along_sigma_px: float | None = None


def _profile(dx, dy, m: TrailModel):
    """Unit-flux profile and its derivatives with respect to the centre (x, y)."""
    c, s_ = np.cos(m.theta_rad), np.sin(m.theta_rad)
    w = dx * c + dy * s_
    v = -dx * s_ + dy * c
    s = m.core_sigma_px
    g = np.exp(-0.5 * (v / s) ** 2) * (_INV_SQRT2PI / s)
    dg_dv = -v / (s * s) * g
    s = s if m.along_sigma_px is None else m.along_sigma_px
    if np.max(m.length_px) < _MIN_LENGTH_PX:  # (the scan passes (B, 1) lengths, all on one side)
        h = np.exp(-0.5 * (w / s) ** 2) * (_INV_SQRT2PI / s)
        dh_dw = -w / (s * s) * h
    else:
        lo, hi = (-0.5 * m.length_px - w) / s, (0.5 * m.length_px - w) / s
        h = 0.5 * (erf(hi / _SQRT2) - erf(lo / _SQRT2)) / m.length_px
        dh_dw = (np.exp(-0.5 * lo * lo) - np.exp(-0.5 * hi * hi)) * (_INV_SQRT2PI / (s * m.length_px))
    f = g * h
    df_dw, df_dv = g * dh_dw, dg_dv * h
    # d/dx_centre = -d/d(dx)
    return f, -(df_dw * c - df_dv * s_), -(df_dw * s_ + df_dv * c)


def _sampled(dx, dy, m: TrailModel):
    """Profile (and derivatives) averaged over sub-pixel points when the core is sharp."""
    if m.core_sigma_px >= SHARP_CORE_PX:
        return _profile(dx, dy, m)
    offs = (np.arange(SUBSAMPLE) + 0.5) / SUBSAMPLE - 0.5
    acc = None
    for ox in offs:
        for oy in offs:
            part = _profile(dx + ox, dy + oy, m)
            acc = part if acc is None else tuple(a + b for a, b in zip(acc, part))
    n = SUBSAMPLE * SUBSAMPLE
    return tuple(a / n for a in acc)


def fit_trails(d, xs, ys, wt, xy0, m: TrailModel, n_iter: int = GN_ITERATIONS):
    """Gauss-Newton fit of (flux, x, y, sky) per star with the fixed trail model.

    ``d``, ``xs``, ``ys``, ``wt`` are (B, N) pixel values, absolute pixel
    coordinates and 0/1 weights (each star's pixels as a flat list, padded
    with weight 0).  Returns (xy, flux, var_xy_unit, chi2_unit): centres,
    fluxes, the x/y variances for unit pixel noise and the residual sum of
    squares per star.
    """
    b = d.shape[0]
    xy = np.asarray(xy0, float).copy()
    flux = np.maximum((d * wt).sum(axis=1), 1e-9)
    sky = np.zeros(b)
    eye = np.eye(4)
    for _ in range(n_iter):
        jac, resid = _system(d, wt, xs, ys, xy, flux, sky, m)
        jw = jac * wt[:, None]
        hess = jw @ jac.transpose(0, 2, 1)
        grad = (jw @ resid[:, :, None])[:, :, 0]
        try:
            step = np.linalg.solve(hess + 1e-9 * eye, grad[:, :, None])[:, :, 0]
        except np.linalg.LinAlgError:
            break
        step[:, 1:3] = np.clip(step[:, 1:3], -2.0, 2.0)
        flux, xy, sky = flux + step[:, 0], xy + step[:, 1:3], sky + step[:, 3]
    jac, resid = _system(d, wt, xs, ys, xy, flux, sky, m)
    jw = jac * wt[:, None]
    hess = jw @ jac.transpose(0, 2, 1)
    with np.errstate(invalid="ignore"):
        try:
            cov = np.linalg.inv(hess + 1e-12 * eye)
            var_xy = np.stack([cov[:, 1, 1], cov[:, 2, 2]], axis=1)
        except np.linalg.LinAlgError:
            var_xy = np.full((b, 2), np.nan)
    return xy, flux, var_xy, (resid**2 * wt).sum(axis=1)


def _system(d, wt, xs, ys, xy, flux, sky, m):
    """Jacobian (B, 4, N) in (flux, x, y, sky) and weighted residual (B, N)."""
    f, fx, fy = _sampled(xs - xy[:, 0:1], ys - xy[:, 1:2], m)
    a = flux[:, None]
    jac = np.stack([f, a * fx, a * fy, np.ones_like(f)], axis=1)
    resid = (d - a * f - sky[:, None]) * wt
    return jac, resid


def trail_model_for(psf, d, xs, ys, wt, xy0) -> TrailModel:
    """The trail model of the frame, by chi^2 over the given (brightest clean) stars' pixels (as for
    :func:`fit_trails`): a round core (from the PSF's minor axis) with the trail length scanned, or an
    elliptical Gaussian (no trail) with its major axis scanned, whichever fits better."""
    box = 1.0 / 12.0 if psf.minor_px >= SHARP_CORE_PX else 0.0
    core = float(np.sqrt(max(psf.minor_px**2 - box, 0.09)))
    guess = max(psf.trail_px, float(np.sqrt(max(12.0 * (psf.major_px**2 - psf.minor_px**2), 0.0))))
    if len(xy0) == 0 or guess < _MIN_LENGTH_PX:
        return TrailModel(core, guess, psf.theta_rad)
    major = float(np.sqrt(max(psf.major_px**2 - box, 0.09)))
    lengths = LENGTH_GRID * guess
    alongs = ALONG_GRID * major
    chi = _scan_chi2(core, psf.theta_rad, lengths, alongs, (d, xs, ys, wt, xy0))
    nt = len(lengths)
    if min(chi[nt:]) < min(chi[:nt]):
        k = int(np.argmin(chi[nt:]))
        return TrailModel(core, 0.0, psf.theta_rad, _parabola_min(ALONG_GRID * major, chi[nt:], k))
    k = int(np.argmin(chi[:nt]))
    return TrailModel(core, _parabola_min(LENGTH_GRID * guess, chi[:nt], k), psf.theta_rad)


def _scan_chi2(core: float, theta: float, lengths: np.ndarray, alongs: np.ndarray, stars) -> list[float]:
    """chi^2 over ``stars`` = (d, xs, ys, wt, xy0) of each trail length (round core ``core``) and
    then of each elliptical core's major sigma (no trail), as :func:`fit_trails` with
    ``SCAN_ITERATIONS`` gives it model by model; the models are fitted together, stacked along the
    star axis, in two batches (trail segments; Gaussians: no trail and the ellipses)."""
    k = len(stars[0])
    segment = [i for i, L in enumerate(lengths) if L >= _MIN_LENGTH_PX]
    gauss = [i for i, L in enumerate(lengths) if L < _MIN_LENGTH_PX]
    # the Gaussians: a trail of length 0 has the round core along the trail too
    sig = [core] * len(gauss) + [float(a) for a in alongs]
    chi = np.zeros(len(lengths) + len(alongs))
    for idx, lens, along in ((segment, [float(lengths[i]) for i in segment], None),
                             (gauss + [len(lengths) + j for j in range(len(alongs))], [0.0] * len(sig), sig)):
        if not idx:
            continue
        rows = lambda v: np.repeat(np.asarray(v, float), k)[:, None]  # noqa: E731  (one row per model and star)
        m = TrailModel(core, rows(lens), theta, None if along is None else rows(along))
        tiled = [np.tile(a, (len(idx), 1)) for a in stars]
        chi2 = fit_trails(*tiled, m, SCAN_ITERATIONS)[3]
        chi[idx] = chi2.reshape(len(idx), k).sum(axis=1)
    return chi.tolist()


def _parabola_min(grid: np.ndarray, chi: list, k: int) -> float:
    """Minimum of the parabola through the scan's minimum ``k`` and its neighbours (evenly spaced grid)."""
    best = float(grid[k])
    if 0 < k < len(grid) - 1:
        c0, c1, c2 = chi[k - 1], chi[k], chi[k + 1]
        den = c0 - 2 * c1 + c2
        if den > 0:
            best += 0.5 * (c0 - c2) / den * float(grid[1] - grid[0])
    return max(best, 0.0)
