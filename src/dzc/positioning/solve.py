"""The cycle fit (frame zeniths + the offset that turns with the camera) and :func:`position_cycle`."""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import TYPE_CHECKING

import erfa
import numpy as np

from ..astrometry import Site
from ..catalog import Catalog, load_catalog
from ..units import ARCSEC, MAS
from .distortion import calibration_fit, fit_distortion, undistort_prepared
from .frames import FrameFits, fit_frames, observed_tangent, prepare_frames
from .geometry import enu_basis_itrs, tangent_to_latlon, wrap_deg
from . import quality as Q
from .quality import CycleDiagnostics
from .results import FramePosition, OffsetEstimate, PositioningConfig, PositioningFailure, StationResult

if TYPE_CHECKING:  # positioning sits below cycle in the import order: duck-typed at run time
    from ..cycle import CycleInput, CycleResult

_LN4 = 2.0 * np.log(2.0)  # median of a chi-square with 2 degrees of freedom
_START_REASON = "outside the largest consistent set of frames"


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
    #: ``(with_offset, consistent_set)`` of the robust start (None where it was not looked for): the groups
    #: gate asks the same of the same frames
    consensus: tuple | None = None


def _spread(G: np.ndarray) -> float:
    """Smallest eigenvalue of the spread of the frames' (unit-scale) orientation matrices, in [0, 1]."""
    g = G / np.sqrt(np.abs(np.linalg.det(G)))[:, None, None]
    dev = g - g.mean(axis=0)
    s = np.einsum("kji,kjl->il", dev, dev) / len(g)
    return float(np.clip(np.linalg.eigvalsh(s)[0], 0.0, 1.0))


def _solve(y, W, C, G, used, with_offset, prior_arcsec2=None):
    """One weighted solve; returns x, N^-1, design, residuals, squared normalised residuals, chi2, dof.

    ``prior_arcsec2`` is the offset's prior precision (2x2, mean 0), added to the normal matrix.
    """
    n = len(y)
    eye = np.broadcast_to(np.eye(2), (n, 2, 2))
    design = np.concatenate([eye, G], axis=2) if with_offset else np.array(eye)
    A, Wu, yu = design[used], W[used], y[used]
    normal = np.einsum("kji,kjl,klm->im", A, Wu, A)
    if with_offset and prior_arcsec2 is not None:
        normal[2:, 2:] += prior_arcsec2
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
    prior = offset_prior_precision(focal_length_px, config)
    # a robust start: with more than a quarter of the frames bad (frames of another night) the
    # least-squares fit is pulled so far that no single frame stands out; start from the largest
    # consistent set instead and let the frames outside it back in where they fit after all
    consensus = _robust_start(y, C, G, config, prior)
    start = _start_set(consensus, len(y))
    if start is not None:
        for k in np.nonzero(~start)[0]:
            used[k] = False
            rejected.append((int(idx[k]), _START_REASON))
    readmitted = start is None
    while True:
        spread = _spread(G[used]) if used.sum() >= 2 else 0.0
        reason = None
        if not config.estimate_offset:
            reason = "not requested (estimate_offset=False)"
        elif used.sum() < 2 or spread < config.min_rotation_spread:
            reason = (f"the frames' orientations span too little (spread {spread:.3f} < "
                      f"{config.min_rotation_spread}): the offset is not separated from the station "
                      f"and is in the result (its stated prior, {config.offset_prior_px:g} px, is in the sigmas)")
        with_offset = reason is None
        x, inv_normal, normal, design, resid, z2, chi2, dof = _solve(y, W, C, G, used, with_offset, prior)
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
        back = ~used & np.isfinite(nz) & (nz <= config.outlier_sigma)
        if not readmitted and back.any():  # once: frames the robust start left out that fit after all
            readmitted = True
            used |= back
            rejected = [(k, r) for k, r in rejected if not back[np.searchsorted(idx, k)]]
            continue
        break
    rejected = [(k, f"normalised residual {nz[np.searchsorted(idx, k)]:.1f} > {config.outlier_sigma:g} ({r})"
                 if r == _START_REASON else r) for k, r in rejected]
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
                    dof=dof, scale2=scale2, sigma_basis=basis, offset=offset, consensus=consensus)


def _robust_start(y, C, G, config: PositioningConfig, prior) -> tuple | None:
    """``(with_offset, consistent_set)`` of the frames (least median of squares over pairs), or None."""
    if len(y) < 4 or not config.estimate_offset:
        return None
    with_offset = _spread(G) >= config.min_rotation_spread
    diag = CycleDiagnostics(positions=np.arange(len(y)), y=y, C=C, G=G, used=np.ones(len(y), bool),
                            times_s=np.zeros(len(y)), u=np.zeros((len(y), 2)), with_offset=with_offset,
                            offset_prior=prior if with_offset else np.zeros((2, 2)))
    return with_offset, Q.consistent_set(diag)


def _start_set(consensus: tuple | None, n: int) -> np.ndarray | None:
    """The frames the fit starts from: the largest consistent set where it leaves some out, else None."""
    found = None if consensus is None else consensus[1]
    if found is None or found[0].all() or found[0].sum() < max(2, n // 2):
        return None
    return found[0]


def offset_prior_precision(focal_length_px: float, config: PositioningConfig) -> np.ndarray:
    """Prior precision (arcsec^-2, 2x2) of the offset ``beta = b / f`` from ``config.offset_prior_px``."""
    sigma_arcsec = config.offset_prior_px / (ARCSEC * focal_length_px)
    return np.eye(2) / sigma_arcsec**2


def _scatter(values: np.ndarray, idx: np.ndarray, n: int, fill) -> np.ndarray:
    out = np.full((n,) + values.shape[1:], fill, dtype=values.dtype)
    out[idx] = values
    return out


def position_cycle(cycle: "CycleInput", result: "CycleResult", config: PositioningConfig = PositioningConfig(), *,
                   catalog: Catalog | None = None) -> StationResult | PositioningFailure:
    """Astronomical latitude and longitude of the station from a solved cycle.

    Parameters
    ----------
    cycle : dzc.cycle.CycleInput
        The cycle's measurements: site (GNSS, geodetic, also the first trial
        station), camera, frames with their pixels, times and tilts.
    result : dzc.cycle.CycleResult
        The identification: per frame, catalog ids per detection (0 = none).
    config : PositioningConfig
    catalog : dzc.catalog.Catalog, optional
        The catalog the cycle was identified with (:func:`dzc.catalog.load_catalog` of
        ``cycle.catalog`` when not given).

    Returns
    -------
    StationResult
        Phi, Lambda (degrees), their sigmas, the deflection of the vertical, the
        per-frame zeniths and residuals, the estimated offset and the outliers.
        ``quality`` ("ok" / "suspect") and ``warnings``: the gates of
        :mod:`dzc.positioning.quality` with the likely cause of each.
        ``distortion``: the lens distortion (:mod:`dzc.positioning.distortion`): the camera's stored
        one, applied first, or (``config.fit_distortion``) the one fitted to the converged frames'
        stars, applied with the iteration rerun where significant.
    PositioningFailure
        Falsy, with the reason, when fewer than ``config.min_frames`` frames
        give a zenith.
    """
    config = _cycle_config(cycle, config)
    camera = cycle.camera
    f, pp = camera.focal_length_px, camera.principal_px
    if catalog is None:
        catalog = load_catalog(cycle.catalog)
    prep, skipped = prepare_frames(cycle, result, catalog, config)

    def failure(reason: str, extra: dict | None = None) -> PositioningFailure:
        known = {**skipped, **(extra or {})}
        return PositioningFailure(reason, tuple(known.get(fr.position, FramePosition(fr.position, "skipped", reason))
                                                for fr in cycle.frames))

    if len(prep) < config.min_frames:
        return failure(f"only {len(prep)} frames with identified stars (need {config.min_frames})")
    lens = None
    if camera.distortion:  # a stored calibration: the measured pixels are undistorted first
        prep, lens = undistort_prepared(prep, camera.distortion, camera), calibration_fit(camera)
    # the first trial station: the manifest's site, or the zenith seen when the prior failed (diagnosis.py)
    done = _converge(cycle, prep, getattr(getattr(result, "prior", None), "site", None) or cycle.site, f, config)
    if isinstance(done, dict):
        return failure(f"only {len(prep) - len(done)} frames could be fitted (need {config.min_frames})", done)
    if lens is None and config.fit_distortion:  # the lens, fitted from the converged frames' stars
        fits, XY, run = done[0], done[2], done[3]
        # every identified star: the frames' clipping saw the distortion as noise and would bias it
        lens = fit_distortion(XY, prep.xy_px, prep.valid & fits.ok[:, None], prep.tilt_arcsec, camera, run.f_fit)
        if lens:
            prep = undistort_prepared(prep, lens.distortion, camera)
            done = _converge(cycle, prep, run.station, f, config, run.f_fit)
            if isinstance(done, dict):
                return failure(f"only {len(prep) - len(done)} frames could be fitted (need {config.min_frames})",
                               done)
    fits, cfit, XY, run = done
    # the frames fitted without their tilt correction; where no frame has one, the fits already made are those
    raw = fits if prep.is_level else fit_frames(XY, prep.xy_px, prep, pp, f, config)
    diag = _diagnostics(prep, fits, cfit, raw, f, config)
    cov_offset, cov_epoch, extra_warnings = _extra_covariance(cycle, catalog, prep, diag, f, config)
    station = _station(cycle, config, prep, skipped, fits, cfit, run, cov_offset + cov_epoch)
    station = replace(station, distortion=lens)
    return _assess(cycle, result, station, cfit, diag, config, cov_offset, extra_warnings)


def _converge(cycle, prep, trial: Site, f: float, config: PositioningConfig, f_level: float | None = None):
    """The trial-station iteration: ``(fits, cycle fit, XY, _Iteration)``, or the frames that could not be fitted.

    ``f_level`` is the focal length of the tilt correction (default the nominal ``f``: the fitted one
    after the first pass).
    """
    pp = cycle.camera.principal_px
    f_level = f if f_level is None else f_level
    converged, change_mas, iterations = False, float("nan"), 0
    for iterations in range(1, config.max_iterations + 1):
        basis = enu_basis_itrs(trial.lat_rad, trial.lon_rad)
        XY = observed_tangent(prep, trial, config.corrections, f)
        fits = fit_frames(XY, prep.level_px(f_level, pp), prep, pp, f, config)
        if fits.ok.sum() < config.min_frames:
            return {int(p): FramePosition(int(p), "skipped", r) for p, r, o in
                    zip(prep.positions, fits.reason, fits.ok) if not o}
        cfit = combine_frames(fits, f, config)
        f_level = f * float(np.median(np.sqrt(np.abs(np.linalg.det(fits.matrix[fits.ok])))))
        d_rad = cfit.x[:2] * ARCSEC
        lat, lon = tangent_to_latlon(d_rad, basis)
        change_mas = float(np.hypot(*d_rad) / MAS)
        fit_basis, trial = basis, Site(float(lat), float(lon), cycle.site.height_m)
        if change_mas < config.convergence_mas:
            converged = True
            break
    return fits, cfit, XY, _Iteration(fit_basis, trial, iterations, converged, change_mas, f_level)


def _cycle_config(cycle, config: PositioningConfig) -> PositioningConfig:
    """The settings with what the cycle's manifest states (inclinometer noise, quality limits, no inclinometer)."""
    changes = {}
    sigma = getattr(cycle, "inclinometer_sigma_arcsec", None)
    if sigma is not None:
        changes["inclinometer_sigma_arcsec"] = float(sigma)
    if getattr(cycle, "quality", None) is not None:
        changes["quality"] = cycle.quality
    if getattr(cycle, "tilt_mode", "inclinometer") == "none":
        changes["use_tilt"] = False
    return replace(config, **changes) if changes else config


def _elapsed_s(instants) -> np.ndarray:
    """SI seconds of each instant since the first (leap seconds honoured)."""
    if not instants:
        return np.zeros(0)
    tai1, tai2 = erfa.utctai(np.array([i.utc1 for i in instants]), np.array([i.utc2 for i in instants]))
    return ((tai1 - tai1[0]) + (tai2 - tai2[0])) * 86400.0


def _diagnostics(prep, fits: FrameFits, cfit: CycleFit, raw: FrameFits, f: float,
                 config: PositioningConfig) -> CycleDiagnostics:
    """The fitted frames' zeniths, orientations, times and applied tilt corrections, for the quality gates."""
    idx = np.nonzero(fits.ok)[0]
    M = fits.matrix[idx]
    delta = np.where((raw.ok[idx])[:, None], (fits.zenith_rad[idx] - raw.zenith_rad[idx]) / ARCSEC, 0.0)
    prior = offset_prior_precision(f, config) if cfit.offset.estimated else np.zeros((2, 2))
    # consistent_set reads y, C, G and with_offset alone: the robust start's answer where with_offset agrees
    same = cfit.consensus is not None and cfit.consensus[0] == cfit.offset.estimated
    return CycleDiagnostics(
        positions=prep.positions[idx], y=fits.zenith_rad[idx] / ARCSEC, C=fits.cov_rad2[idx] / ARCSEC**2,
        G=-np.linalg.inv(M), used=cfit.used[idx], times_s=_elapsed_s(prep.instants)[idx],
        u=np.einsum("kij,kj->ki", M, delta), with_offset=cfit.offset.estimated, offset_prior=prior,
        consensus=(cfit.consensus[1],) if same else ())


def _epoch_sigma_arcsec(catalog, prep, limits) -> tuple[float, float]:
    """(sigma, years): the field's unknown mean motion for a catalog without proper motions, else (0, 0)."""
    if catalog.has_proper_motions:
        return 0.0, 0.0
    years = abs(float(np.mean([i.jyear for i in prep.instants])) - catalog.epoch_jyear)
    return limits.pm_sigma_mas_yr * years / 1000.0, years


def _extra_covariance(cycle, catalog, prep, diag: CycleDiagnostics, f: float, config: PositioningConfig):
    """Station covariances (east, north; arcsec^2) the cycle fit does not see: ``(offset, epoch, warnings)``.

    The offset left in the station when the turns cannot separate it (its stated prior), and the
    epoch error of a catalog without proper motions (with its warning).
    """
    cov_offset = np.zeros((2, 2))
    if not diag.with_offset and config.estimate_offset and diag.used.any():
        g = diag.G[diag.used].mean(axis=0)
        sigma_b = config.offset_prior_px / (ARCSEC * f)
        cov_offset = sigma_b**2 * g @ g.T
    sigma_ep, years = _epoch_sigma_arcsec(catalog, prep, config.quality)
    warnings = Q.catalog_gate(cycle.catalog, sigma_ep, years) if sigma_ep > 0 else []
    return cov_offset, sigma_ep**2 * np.eye(2), warnings


def _assess(cycle, result, station: StationResult, cfit: CycleFit, diag: CycleDiagnostics,
            config: PositioningConfig, cov_offset: np.ndarray, warnings: list) -> StationResult:
    """The station with its quality: every gate of :mod:`dzc.positioning.quality`."""
    limits = config.quality
    parity = result.model.parity if getattr(result, "model", None) is not None else None
    warnings = list(warnings) + Q.station_gates(cycle, station, parity, limits)
    warnings += Q.model_gates(diag, limits, getattr(cycle, "tilt_mode", "inclinometer"))
    if getattr(result, "prior", None) is not None:  # a prior that failed: site or clock
        from .diagnosis import prior_warnings  # (loaded only then: a cycle with a good prior does without it)

        warnings += prior_warnings(result.prior, station)
    used = diag.used
    if used.any():  # the offset's part of the station sigma: the same frames with the offset known
        known = np.linalg.inv(np.linalg.inv(diag.C[used]).sum(axis=0)) * cfit.scale2
        with_offset = cfit.cov[:2, :2] + cov_offset
        warnings += Q.offset_gate(float(np.sqrt(np.trace(with_offset) / 2)), float(np.sqrt(np.trace(known) / 2)),
                                   cfit.offset.rotation_spread, cfit.offset.estimated, config.offset_prior_px, limits)
    ordered = Q.sort_warnings(warnings)
    return replace(station, quality="suspect" if ordered else "ok", warnings=ordered)


@dataclass(frozen=True, eq=False, repr=False)  # private, never compared or shown: half the methods to make at import
class _Iteration:
    """Where the trial-station iteration ended: the last fit's ENU basis, the station, the counters."""

    basis: np.ndarray
    station: Site
    iterations: int
    converged: bool
    change_mas: float
    f_fit: float


def _frame_positions(cycle, prep, fits: FrameFits, cfit: CycleFit, basis: np.ndarray) -> dict:
    """Position -> FramePosition of the prepared frames: the numbers of all frames at once, then one object each.

    Raw zeniths, and corrected ones with the fitted offset taken out; the arithmetic of each number is
    the former frame-by-frame one (the affine rotation's ``arctan2`` is still taken per frame).
    """
    geo = cycle.site
    raw = fits.zenith_rad
    corr = raw.copy()
    if cfit.offset.estimated:
        corr = raw - np.einsum("kij,j->ki", np.nan_to_num(cfit.design[:, :, 2:]), cfit.x[2:]) * ARCSEC
    raw_lat, raw_lon = tangent_to_latlon(raw, basis)
    cor_lat, cor_lon = tangent_to_latlon(corr, basis)
    rejected = dict(cfit.rejected)
    ok = fits.ok
    # the fitted frames' matrices with the y column times the sign of the determinant (M @ diag(1, sign))
    m = fits.matrix[ok] * np.stack([np.ones(int(ok.sum())), np.sign(np.linalg.det(fits.matrix[ok]))], -1)[:, None]
    turn_y, turn_x = (m[:, 1, 0] - m[:, 0, 1]), (m[:, 0, 0] + m[:, 1, 1])
    sig = np.sqrt(np.diagonal(fits.cov_rad2[ok], axis1=1, axis2=2)) / ARCSEC
    corr_en = fits.cov_rad2[ok, 0, 1] / ARCSEC**2 / (sig[:, 0] * sig[:, 1])
    n_valid, n_keep = prep.valid.sum(axis=1).tolist(), fits.keep.sum(axis=1).tolist()
    rows = zip(sig[:, 0].tolist(), sig[:, 1].tolist(), corr_en.tolist(), fits.rms_px[ok].tolist(),
               np.rad2deg(raw_lat[ok]).tolist(),
               (geo.lon_deg + wrap_deg(np.rad2deg(raw_lon[ok]) - geo.lon_deg)).tolist(),
               np.rad2deg(cor_lat[ok]).tolist(),
               (geo.lon_deg + wrap_deg(np.rad2deg(cor_lon[ok]) - geo.lon_deg)).tolist(),
               cfit.residual[ok, 0].tolist(), cfit.residual[ok, 1].tolist(), cfit.normalised[ok].tolist(),
               turn_y, turn_x)
    readings = {fr.position: tuple(fr.tilt_arcsec) if fr.tilt_arcsec is not None else None for fr in cycle.frames}
    frames = {}
    for k, pos in enumerate(prep.positions.tolist()):
        if not ok[k]:
            frames[pos] = FramePosition(pos, "skipped", fits.reason[k])
            continue
        s_east, s_north, r_en, rms, z_lat, z_lon, c_lat, c_lon, res_e, res_n, nz, t_y, t_x = next(rows)
        frames[pos] = FramePosition(
            position=pos, status="used" if cfit.used[k] else "outlier", reason=rejected.get(k),
            n_stars=n_keep[k], n_clipped=n_valid[k] - n_keep[k], rms_px=rms, zenith_lat_deg=z_lat,
            zenith_lon_deg=z_lon, corrected_lat_deg=c_lat, corrected_lon_deg=c_lon, east_sigma_arcsec=s_east,
            north_sigma_arcsec=s_north, east_north_correlation=r_en, residual_east_arcsec=res_e,
            residual_north_arcsec=res_n, normalised_residual=nz,
            tilt_arcsec=readings[pos] if prep.tilt_arcsec[k] is not None else None,
            ccd_tilt_arcsec=prep.tilt_arcsec[k],
            affine_rotation_deg=float(np.rad2deg(np.arctan2(t_y, t_x))),
            clipped_ids=tuple(prep.ids[k][prep.valid[k] & ~fits.keep[k]].tolist()))
    return frames


def _station(cycle, config, prep, skipped, fits, cfit, run: _Iteration, cov_extra) -> StationResult:
    """The StationResult of the converged fit (``cov_extra``: east-north covariance the fit does not see)."""
    basis, station = run.basis, run.station
    f = cycle.camera.focal_length_px
    geo = cycle.site
    lat_deg = station.lat_deg
    lon_deg = geo.lon_deg + float(wrap_deg(station.lon_deg - geo.lon_deg))
    cov = cfit.cov[:2, :2] + cov_extra
    east_sigma, north_sigma = np.sqrt(np.diag(cov))
    cos_lat = np.cos(station.lat_rad)
    frames = _frame_positions(cycle, prep, fits, cfit, basis)
    frames.update(skipped)
    ordered = tuple(frames[fr.position] for fr in cycle.frames if fr.position in frames)
    used = cfit.used & fits.ok
    stats = {
        "n_frames_fitted": int(fits.ok.sum()),
        "n_stars_clipped": int((prep.valid & ~fits.keep)[fits.ok].sum()),
        "nominal_focal_length_px": float(f),
        "fitted_focal_length_px": float(run.f_fit),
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
        iterations=run.iterations, converged=run.converged, last_change_mas=run.change_mas,
        chi2=cfit.chi2, dof=cfit.dof, sigma_scale=float(np.sqrt(cfit.scale2)), sigma_basis=cfit.sigma_basis,
        corrections=config.corrections, use_tilt=config.use_tilt, stats=stats,
        # the GNSS site is exact: xi, eta carry the uncertainty of Phi and of Lambda cos(phi)
        xi_sigma_arcsec=float(north_sigma),
        eta_sigma_arcsec=float(east_sigma / cos_lat * np.cos(geo.lat_rad)),
        xi_eta_correlation=float(cov[0, 1] / (east_sigma * north_sigma)))
