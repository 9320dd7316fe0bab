"""The cycle fit (frame zeniths + the offset that turns with the camera) and :func:`position_cycle`."""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from ..astrometry import Site
from ..catalog import load_catalog
from ..units import ARCSEC, MAS
from .frames import FrameFits, fit_frames, observed_tangent, prepare_frames
from .geometry import enu_basis_itrs, tangent_to_latlon, wrap_deg
from .results import FramePosition, OffsetEstimate, PositioningConfig, PositioningFailure, StationResult

if TYPE_CHECKING:  # positioning sits below cycle in the import order: duck-typed at run time
    from ..cycle import CycleInput, CycleResult

_LN4 = 2.0 * np.log(2.0)  # median of a chi-square with 2 degrees of freedom


@dataclass(frozen=True)
class CycleFit:
    """Weighted least squares of the frame zeniths (everything in arcsec).

    ``x = (d_east, d_north[, beta_x, beta_y])`` with ``d`` the station in the trial
    tangent plane and ``beta = b / f`` the offset; ``design[k] = [I, G_k]`` with
    ``G_k = -M_k^-1``; ``cov`` already scaled by ``scale2``.
    """

    x: np.ndarray
    cov: np.ndarray
    design: np.ndarray  # (F, 2, p) for every fitted frame
    residual: np.ndarray  # (F, 2) observed minus model
    normalised: np.ndarray  # (F,)
    used: np.ndarray  # (F,) bool
    rejected: tuple  # ((frame index, reason), ...) in order of rejection
    chi2: float
    dof: int
    scale2: float
    sigma_basis: str
    offset: OffsetEstimate


def _spread(G: np.ndarray) -> float:
    """Smallest eigenvalue of the spread of the frames' (unit-scale) orientation matrices, in [0, 1]."""
    g = G / np.sqrt(np.abs(np.linalg.det(G)))[:, None, None]
    dev = g - g.mean(axis=0)
    s = np.einsum("kji,kjl->il", dev, dev) / len(g)
    return float(np.clip(np.linalg.eigvalsh(s)[0], 0.0, 1.0))


def _solve(y, W, C, G, used, with_offset):
    """One weighted solve; returns x, N^-1, design, residuals, squared normalised residuals, chi2, dof."""
    n = len(y)
    eye = np.broadcast_to(np.eye(2), (n, 2, 2))
    design = np.concatenate([eye, G], axis=2) if with_offset else np.array(eye)
    A, Wu, yu = design[used], W[used], y[used]
    normal = np.einsum("kji,kjl,klm->im", A, Wu, A)
    rhs = np.einsum("kji,kjl,kl->i", A, Wu, yu)
    inv_normal = np.linalg.inv(normal)
    x = inv_normal @ rhs
    resid = y - design @ x
    chi2 = float(np.einsum("ki,kij,kj->", resid[used], Wu, resid[used]))
    dof = 2 * int(used.sum()) - design.shape[2]
    # residual covariance: C - A N^-1 A^T for frames in the fit, C + A N^-1 A^T for the others
    lever = design @ inv_normal @ np.transpose(design, (0, 2, 1))
    V = np.where(used[:, None, None], C - lever, C + lever)
    detV, detC = np.linalg.det(V), np.linalg.det(C)
    testable = detV > 1e-6 * detC
    Vs = np.where(testable[:, None, None], V, np.eye(2))
    z2 = np.einsum("ki,kij,kj->k", resid, np.linalg.inv(Vs), resid)
    z2[~testable] = np.nan
    return x, inv_normal, normal, design, resid, z2, chi2, dof


def combine_frames(fits: FrameFits, focal_length_px: float, config: PositioningConfig) -> CycleFit:
    """Weighted least squares of the fitted frames' zeniths with the rotating offset, robust to bad frames."""
    idx = np.nonzero(fits.ok)[0]
    y = fits.zenith_rad[idx] / ARCSEC
    C = fits.cov_rad2[idx] / ARCSEC**2
    W = np.linalg.inv(C)
    G = -np.linalg.inv(fits.matrix[idx])  # d_k = d - M_k^-1 b / f, beta = b / f
    n = len(idx)
    used = np.ones(n, bool)
    rejected = []
    while True:
        spread = _spread(G[used]) if used.sum() >= 2 else 0.0
        reason = None
        if not config.estimate_offset:
            reason = "not requested (estimate_offset=False)"
        elif used.sum() < 2 or spread < config.min_rotation_spread:
            reason = (f"the frames' orientations span too little (spread {spread:.3f} < "
                      f"{config.min_rotation_spread}): the offset is not separated from the station "
                      "and is in the result")
        with_offset = reason is None
        x, inv_normal, normal, design, resid, z2, chi2, dof = _solve(y, W, C, G, used, with_offset)
        finite = used & np.isfinite(z2)
        s_rob = max(1.0, float(np.median(z2[finite])) / _LN4) if finite.sum() >= 3 and dof > 0 else 1.0
        nz = np.sqrt(z2 / s_rob)
        need = 3 if with_offset else 2
        cand = np.where(finite, nz, -np.inf)
        worst = int(np.argmax(cand))
        if dof > 0 and used.sum() - 1 >= need and cand[worst] > config.outlier_sigma:
            used[worst] = False
            rejected.append((int(idx[worst]), f"normalised residual {nz[worst]:.1f} > {config.outlier_sigma:g}"))
            continue
        break
    if dof > 0:
        red = chi2 / dof
        scale2 = max(1.0, red)
        basis = (f"formal covariance scaled by the reduced chi-square {red:.3g}" if red > 1 else
                 f"formal covariance (reduced chi-square {red:.3g} <= 1, not scaled down)")
    else:
        scale2, basis = 1.0, "formal covariance only (no degrees of freedom left)"
    cov = inv_normal * scale2
    d = np.sqrt(np.diag(normal))
    cond = float(np.linalg.cond(normal / np.outer(d, d)))
    if with_offset:
        beta, sb = x[2:], np.sqrt(np.diag(cov)[2:])
        scale = ARCSEC * focal_length_px  # pixels per arcsec
        offset = OffsetEstimate(True, None, float(beta[0] * scale), float(beta[1] * scale), float(sb[0] * scale),
                                float(sb[1] * scale), float(beta[0]), float(beta[1]), spread, cond)
    else:
        offset = OffsetEstimate(False, reason, rotation_spread=spread, condition_number=cond)

    def full(values, fill):
        return _scatter(values, idx, len(fits.ok), fill)

    return CycleFit(x=x, cov=cov, design=full(design, np.nan), residual=full(resid, np.nan),
                    normalised=full(nz, np.nan), used=full(used, False), rejected=tuple(rejected), chi2=chi2,
                    dof=dof, scale2=scale2, sigma_basis=basis, offset=offset)


def _scatter(values: np.ndarray, idx: np.ndarray, n: int, fill) -> np.ndarray:
    out = np.full((n,) + values.shape[1:], fill, dtype=values.dtype)
    out[idx] = values
    return out


def position_cycle(cycle: "CycleInput", result: "CycleResult",
                   config: PositioningConfig = PositioningConfig()) -> StationResult | PositioningFailure:
    """Astronomical latitude and longitude of the station from a solved cycle.

    Parameters
    ----------
    cycle : dzc.cycle.CycleInput
        The cycle's measurements: site (GNSS, geodetic, also the first trial
        station), camera, frames with their pixels, times and tilts.
    result : dzc.cycle.CycleResult
        The identification: per frame, catalog ids per detection (0 = none).
    config : PositioningConfig

    Returns
    -------
    StationResult
        Phi, Lambda (degrees), their sigmas, the deflection of the vertical, the
        per-frame zeniths and residuals, the estimated offset and the outliers.
    PositioningFailure
        Falsy, with the reason, when fewer than ``config.min_frames`` frames
        give a zenith.
    """
    t_start = time.perf_counter()
    camera = cycle.camera
    f, pp = camera.focal_length_px, camera.principal_px
    catalog = load_catalog(cycle.catalog)
    prep, skipped = prepare_frames(cycle, result, catalog, config)

    def failure(reason: str, extra: dict | None = None) -> PositioningFailure:
        known = {**skipped, **(extra or {})}
        return PositioningFailure(reason, tuple(known.get(fr.position, FramePosition(fr.position, "skipped", reason))
                                                for fr in cycle.frames))

    if len(prep) < config.min_frames:
        return failure(f"only {len(prep)} frames with identified stars (need {config.min_frames})")
    trial = cycle.site
    f_level = f  # focal length of the tilt correction: the fitted one after the first pass
    converged, change_mas, iterations = False, float("nan"), 0
    for iterations in range(1, config.max_iterations + 1):
        basis = enu_basis_itrs(trial.lat_rad, trial.lon_rad)
        XY = observed_tangent(prep, trial, config.corrections, f)
        fits = fit_frames(XY, prep.level_px(f_level, pp), prep, pp, f, config)
        if fits.ok.sum() < config.min_frames:
            bad = {int(p): FramePosition(int(p), "skipped", r) for p, r, o in
                   zip(prep.positions, fits.reason, fits.ok) if not o}
            return failure(f"only {int(fits.ok.sum())} frames could be fitted (need {config.min_frames})", bad)
        cfit = combine_frames(fits, f, config)
        f_level = f * float(np.median(np.sqrt(np.abs(np.linalg.det(fits.matrix[fits.ok])))))
        d_rad = cfit.x[:2] * ARCSEC
        lat, lon = tangent_to_latlon(d_rad, basis)
        change_mas = float(np.hypot(*d_rad) / MAS)
        fit_basis, trial = basis, Site(float(lat), float(lon), cycle.site.height_m)
        if change_mas < config.convergence_mas:
            converged = True
            break
    return _station(cycle, config, prep, skipped, fits, cfit, fit_basis, trial, iterations, converged, change_mas,
                    f_level, (time.perf_counter() - t_start) * 1000)


def _station(cycle, config, prep, skipped, fits, cfit, basis, station, iterations, converged, change_mas, f_fit, ms):
    f = cycle.camera.focal_length_px
    geo = cycle.site
    lat_deg = station.lat_deg
    lon_deg = geo.lon_deg + float(wrap_deg(station.lon_deg - geo.lon_deg))
    cov = cfit.cov[:2, :2]
    east_sigma, north_sigma = np.sqrt(np.diag(cov))
    cos_lat = np.cos(station.lat_rad)
    # the frames: raw zeniths, and corrected ones with the fitted offset taken out
    raw = fits.zenith_rad
    corr = raw.copy()
    if cfit.offset.estimated:
        corr = raw - np.einsum("kij,j->ki", np.nan_to_num(cfit.design[:, :, 2:]), cfit.x[2:]) * ARCSEC
    raw_lat, raw_lon = tangent_to_latlon(raw, basis)
    cor_lat, cor_lon = tangent_to_latlon(corr, basis)
    rejected = dict(cfit.rejected)
    det = np.linalg.det(fits.matrix)
    frames = {}
    for k, pos in enumerate(prep.positions):
        pos = int(pos)
        if not fits.ok[k]:
            frames[pos] = FramePosition(pos, "skipped", fits.reason[k])
            continue
        m = fits.matrix[k] @ np.diag([1.0, float(np.sign(det[k]))])
        sig = np.sqrt(np.diag(fits.cov_rad2[k])) / ARCSEC
        n_valid = int(prep.valid[k].sum())
        n_keep = int(fits.keep[k].sum())
        frames[pos] = FramePosition(
            position=pos, status="used" if cfit.used[k] else "outlier", reason=rejected.get(k),
            n_stars=n_keep, n_clipped=n_valid - n_keep, rms_px=float(fits.rms_px[k]),
            zenith_lat_deg=float(np.rad2deg(raw_lat[k])),
            zenith_lon_deg=geo.lon_deg + float(wrap_deg(np.rad2deg(raw_lon[k]) - geo.lon_deg)),
            corrected_lat_deg=float(np.rad2deg(cor_lat[k])),
            corrected_lon_deg=geo.lon_deg + float(wrap_deg(np.rad2deg(cor_lon[k]) - geo.lon_deg)),
            sigma_east_arcsec=float(sig[0]), sigma_north_arcsec=float(sig[1]),
            corr=float(fits.cov_rad2[k, 0, 1] / ARCSEC**2 / (sig[0] * sig[1])),
            residual_east_arcsec=float(cfit.residual[k, 0]), residual_north_arcsec=float(cfit.residual[k, 1]),
            normalised_residual=float(cfit.normalised[k]), tilt_arcsec=prep.tilt_arcsec[k],
            rotation_deg=float(np.rad2deg(np.arctan2(m[1, 0] - m[0, 1], m[0, 0] + m[1, 1]))))
    frames.update(skipped)
    ordered = tuple(frames[fr.position] for fr in cycle.frames if fr.position in frames)
    used = cfit.used & fits.ok
    stats = {
        "position_ms": ms,
        "n_frames_fitted": int(fits.ok.sum()),
        "n_stars_clipped": int((prep.valid & ~fits.keep)[fits.ok].sum()),
        "nominal_focal_length_px": float(f),
        "fitted_focal_length_px": float(f_fit),
    }
    return StationResult(
        lat_deg=lat_deg, lon_deg=lon_deg,
        lat_sigma_arcsec=float(north_sigma), lon_sigma_arcsec=float(east_sigma / cos_lat),
        east_sigma_arcsec=float(east_sigma), east_north_correlation=float(cov[0, 1] / (east_sigma * north_sigma)),
        n_frames=int(used.sum()), n_stars=int(fits.keep[used].sum()),
        xi_arcsec=(lat_deg - geo.lat_deg) * 3600.0,
        eta_arcsec=float(wrap_deg(lon_deg - geo.lon_deg)) * 3600.0 * float(np.cos(geo.lat_rad)),
        geodetic_lat_deg=geo.lat_deg, geodetic_lon_deg=geo.lon_deg, height_m=geo.height_m,
        frames=ordered, offset=cfit.offset,
        outliers=tuple(int(prep.positions[k]) for k, _r in cfit.rejected),
        iterations=iterations, converged=converged, last_change_mas=change_mas,
        chi2=cfit.chi2, dof=cfit.dof, sigma_scale=float(np.sqrt(cfit.scale2)), sigma_basis=cfit.sigma_basis,
        corrections=config.corrections, use_tilt=config.use_tilt, stats=stats)
