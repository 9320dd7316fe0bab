"""Sub-pixel centroids: batched Levenberg-Marquardt fit of pixel-integrated Gaussians.

Pixel convention: 0-based, (0, 0) is the centre of the first pixel, x = column,
y = row (``img[y, x]``); pixel i covers [i - 0.5, i + 0.5].

Model of a stamp holding K stars (K >= 1, fitted jointly for blends)::

    m(x, y) = B + sum_k A_k * Px_k(x) * Py_k(y)
    Px_k(x) = 0.5 * (erf((x + 0.5 - x_k) / (sqrt2 s_k)) - erf((x - 0.5 - x_k) / (sqrt2 s_k)))

i.e. circular Gaussians of sigma ``s_k`` integrated exactly over each pixel,
so ``A_k`` is the star's total flux.  Parameters per stamp: (A_k, x_k, y_k,
s_k) for each star (each has its own sigma, so that a hot pixel fitted next
to a star does not sharpen the star) and B.  Pixels of weight 0 (NaN,
saturated, dead or outside the image) do not enter the fit, so saturated stars
are centred on their wings.  All stamps of one batch share K and the stamp
shape and are solved together with numpy (no Python loop over stamps).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.special import erf

__all__ = ["GaussFitOptions", "PsfFit", "fit_gaussians"]

_SQRT2 = np.sqrt(2.0)
_INV_SQRT2PI = 1.0 / np.sqrt(2.0 * np.pi)


@dataclass(frozen=True)
class PsfFit:
    """Result of :func:`fit_gaussians` for a batch of B stamps with K stars each.

    Attributes
    ----------
    flux : (B, K) fitted total fluxes A_k.
    x_px, y_px : (B, K) fitted centres, absolute pixel coordinates.
    sigma_px : (B, K) fitted PSF sigmas.
    background : (B,) fitted constant background offset.
    var_unit : (B, P) diagonal of the covariance for unit pixel noise, parameter
        order [A_1, x_1, y_1, s_1, ..., A_K, x_K, y_K, s_K, B].
    sum_p2 : (B, K) ``sum(weight * (Px Py)^2)``: the fixed-shape flux variance is
        ``noise^2 / sum_p2``.
    model : (B, K, H, W) each star's fitted model (without background).
    residual : (B, H, W) ``weight * (data - model_total)``.
    ok : (B, K) per star: finite values and positive centroid variances.
    """

    flux: np.ndarray
    x_px: np.ndarray
    y_px: np.ndarray
    sigma_px: np.ndarray
    background: np.ndarray
    var_unit: np.ndarray
    sum_p2: np.ndarray
    model: np.ndarray
    residual: np.ndarray
    ok: np.ndarray


#: parameters per star in the packed vector (A, x, y, s)
NPAR_STAR = 4


def _profiles(coord: np.ndarray, centre: np.ndarray, sigma: np.ndarray):
    """Pixel-integrated 1-D profile and its derivatives; shapes (B, K, n); sigma (B, K)."""
    s = sigma[:, :, None]
    u = coord[:, None, :] - centre[:, :, None]
    a_hi = u + 0.5
    a_lo = u - 0.5
    inv = 1.0 / (_SQRT2 * s)
    p = 0.5 * (erf(a_hi * inv) - erf(a_lo * inv))
    g_hi = np.exp(-0.5 * (a_hi / s) ** 2) * (_INV_SQRT2PI / s)
    g_lo = np.exp(-0.5 * (a_lo / s) ** 2) * (_INV_SQRT2PI / s)
    dp_dc = g_lo - g_hi
    dp_ds = -(a_hi * g_hi - a_lo * g_lo) / s
    return p, dp_dc, dp_ds


def _jacobian(params, bkg, xs, ys):
    """Jacobian (B, P, H, W), total model (B, H, W) and unit profiles (B, K, H, W)."""
    b, k, _ = params.shape
    h, w = ys.shape[1], xs.shape[1]
    amp, sig = params[:, :, 0], params[:, :, 3]
    px, dpx, dpxs = _profiles(xs, params[:, :, 1], sig)
    py, dpy, dpys = _profiles(ys, params[:, :, 2], sig)
    pxy = py[:, :, :, None] * px[:, :, None, :]  # (B, K, H, W)
    a4 = amp[:, :, None, None]
    jac = np.empty((b, NPAR_STAR * k + 1, h, w))
    jac[:, 0 : NPAR_STAR * k : NPAR_STAR] = pxy
    jac[:, 1 : NPAR_STAR * k : NPAR_STAR] = a4 * py[:, :, :, None] * dpx[:, :, None, :]
    jac[:, 2 : NPAR_STAR * k : NPAR_STAR] = a4 * dpy[:, :, :, None] * px[:, :, None, :]
    jac[:, 3 : NPAR_STAR * k : NPAR_STAR] = a4 * (dpys[:, :, :, None] * px[:, :, None, :] + py[:, :, :, None] * dpxs[:, :, None, :])
    jac[:, NPAR_STAR * k] = 1.0
    model = (a4 * pxy).sum(axis=1) + bkg[:, None, None]
    return jac, model, pxy


@dataclass(frozen=True)
class GaussFitOptions:
    """Settings of :func:`fit_gaussians`.

    Attributes
    ----------
    fit_sigma : bool
        Fit the sigmas (else keep the initial ones).
    sigma_bounds_px : (float, float)
        Sigmas are clamped to this range.
    max_iter : int
        Levenberg-Marquardt iterations at most.
    tol_px : float
        Converged when every centre moves less than this in an accepted step.
    """

    fit_sigma: bool = True
    sigma_bounds_px: tuple[float, float] = (0.3, 12.0)
    max_iter: int = 30
    tol_px: float = 1e-4


#: Initial Levenberg-Marquardt damping; accepted steps multiply it by _LM_DOWN, rejected ones by
#: _LM_UP; a stamp whose damping exceeds _LM_GIVE_UP has stopped moving.
_LM_LAMBDA0 = 1e-3
_LM_DOWN = 0.3
_LM_UP = 5.0
_LM_GIVE_UP = 1e8
#: A fitted centre may leave its stamp by at most this (px).
_CENTRE_MARGIN_PX = 1.0
#: Ridge added to the correlation matrix before inversion: keeps one degenerate star from
#: spoiling its neighbours' errors.
_COV_RIDGE = 1e-10


@dataclass
class _LmState:
    """Mutable state of the batched Levenberg-Marquardt iteration (one row per stamp)."""

    params: np.ndarray  # (B, K, NPAR_STAR)
    bkg: np.ndarray  # (B,)
    lam: np.ndarray  # (B,)
    jac: np.ndarray  # (B, P, H, W)
    resid: np.ndarray  # (B, H, W)
    chi2: np.ndarray  # (B,)
    done: np.ndarray  # (B,) bool


def fit_gaussians(
    data: np.ndarray,
    weight: np.ndarray,
    origin_xy_px: np.ndarray,
    init_flux: np.ndarray,
    init_xy_px: np.ndarray,
    init_sigma_px: np.ndarray,
    options: GaussFitOptions = GaussFitOptions(),
) -> PsfFit:
    """Jointly fit K pixel-integrated Gaussians plus a constant to each stamp.

    Parameters
    ----------
    data : (B, H, W) array
        Background-subtracted stamps (values at weight-0 pixels are ignored).
    weight : (B, H, W) array
        0/1 pixel weights.
    origin_xy_px : (B, 2) int array
        Absolute (x, y) of stamp pixel [0, 0].
    init_flux : (B, K) array
    init_xy_px : (B, K, 2) array
        Initial centres, absolute pixel coordinates.
    init_sigma_px : (B,) or (B, K) array
    options : GaussFitOptions
        Sigma fitting and bounds, iterations, tolerance.

    Returns
    -------
    PsfFit
    """
    data = np.asarray(data, dtype=float)
    weight = np.asarray(weight, dtype=float)
    nb, h, w = data.shape
    k = init_flux.shape[1]
    npar = NPAR_STAR * k + 1
    xs = origin_xy_px[:, 0:1].astype(float) + np.arange(w)[None, :]
    ys = origin_xy_px[:, 1:2].astype(float) + np.arange(h)[None, :]
    params = np.empty((nb, k, NPAR_STAR))
    params[:, :, 0] = init_flux
    params[:, :, 1:3] = init_xy_px
    sig0 = np.asarray(init_sigma_px, dtype=float)
    params[:, :, 3] = np.clip(sig0[:, None] if sig0.ndim == 1 else sig0, *options.sigma_bounds_px)
    bkg = np.zeros(nb)
    frozen = np.zeros(npar, dtype=bool)
    if not options.fit_sigma:
        frozen[3 : NPAR_STAR * k : NPAR_STAR] = True
    jac, model, _ = _jacobian(params, bkg, xs, ys)
    resid = data - model
    chi2 = np.einsum("bhw,bhw->b", weight * resid, resid)
    st = _LmState(params, bkg, np.full(nb, _LM_LAMBDA0), jac, resid, chi2, np.zeros(nb, dtype=bool))
    for _ in range(options.max_iter):
        if st.done.all():
            break
        _lm_step(st, data, weight, xs, ys, frozen, options)
    return _finish(st.params, st.bkg, data, weight, xs, ys, frozen)


def _lm_step(st: _LmState, data, weight, xs, ys, frozen, options: GaussFitOptions) -> None:
    """One damped Gauss-Newton step of every stamp not yet converged; updates ``st`` in place."""
    nb, h, w = data.shape
    k = st.params.shape[1]
    npar = NPAR_STAR * k + 1
    eye = np.eye(npar)
    ix = slice(1, NPAR_STAR * k, NPAR_STAR)
    iy = slice(2, NPAR_STAR * k, NPAR_STAR)
    lo_xy = np.stack([xs[:, 0] - _CENTRE_MARGIN_PX, ys[:, 0] - _CENTRE_MARGIN_PX], axis=1)[:, None, :]
    hi_xy = np.stack([xs[:, -1] + _CENTRE_MARGIN_PX, ys[:, -1] + _CENTRE_MARGIN_PX], axis=1)[:, None, :]
    wflat = weight.reshape(nb, 1, h * w)
    act = np.flatnonzero(~st.done)
    na = act.size
    # while every stamp is still active, its arrays are used as they are (no gathered copies)
    sel = slice(None) if na == nb else act
    jf = st.jac[sel].reshape(na, npar, h * w)
    jw = jf * wflat[sel]
    hess = jw @ jf.transpose(0, 2, 1)
    grad = jw @ st.resid[sel].reshape(na, h * w, 1)
    hess[:, frozen, :] = 0.0
    hess[:, :, frozen] = 0.0
    grad[:, frozen] = 0.0
    dg = np.diagonal(hess, axis1=1, axis2=2).copy()
    dg = np.where(dg > 0, dg, 1.0)
    a = hess + (st.lam[act, None] * dg)[:, :, None] * eye + frozen * eye
    step = _solve_steps(a, grad)
    p_new = st.params[act] + step[:, : NPAR_STAR * k].reshape(na, k, NPAR_STAR)
    p_new[:, :, 1:3] = np.clip(p_new[:, :, 1:3], lo_xy[act], hi_xy[act])
    p_new[:, :, 3] = np.clip(p_new[:, :, 3], *options.sigma_bounds_px)
    b_new = st.bkg[act] + step[:, NPAR_STAR * k]
    jac_n, m_new, _ = _jacobian(p_new, b_new, xs[sel], ys[sel])
    r_new = data[sel] - m_new
    chi2_new = np.einsum("bhw,bhw->b", weight[sel] * r_new, r_new)
    better = (chi2_new <= st.chi2[act]) & np.isfinite(chi2_new)
    move = np.maximum(np.abs(step[:, ix]).max(axis=1), np.abs(step[:, iy]).max(axis=1))
    acc = act[better]
    st.params[acc] = p_new[better]
    st.bkg[acc] = b_new[better]
    st.jac[acc] = jac_n[better]
    st.resid[acc] = r_new[better]
    st.chi2[acc] = chi2_new[better]
    st.lam[act] = np.where(better, st.lam[act] * _LM_DOWN, st.lam[act] * _LM_UP)
    st.done[act] = (better & (move < options.tol_px)) | (st.lam[act] > _LM_GIVE_UP)


def _solve_steps(a: np.ndarray, grad: np.ndarray) -> np.ndarray:
    """Steps ``a^-1 grad`` (batched); stamp by stamp by least squares when one system is singular."""
    na, npar = grad.shape[0], grad.shape[1]
    try:
        return np.linalg.solve(a, grad)[:, :, 0]
    except np.linalg.LinAlgError:
        step = np.zeros((na, npar))
        for i in range(na):
            try:
                step[i] = np.linalg.lstsq(a[i], grad[i, :, 0], rcond=None)[0]
            except np.linalg.LinAlgError:
                pass
        return step


def _finish(params, bkg, data, weight, xs, ys, frozen) -> PsfFit:
    """Covariance, models and residuals at the final parameters."""
    nb, h, w = data.shape
    k = params.shape[1]
    npar = NPAR_STAR * k + 1
    eye = np.eye(npar)
    ix = slice(1, NPAR_STAR * k, NPAR_STAR)
    iy = slice(2, NPAR_STAR * k, NPAR_STAR)
    jac, model, pxy = _jacobian(params, bkg, xs, ys)
    jf = jac.reshape(nb, npar, h * w)
    jw = jf * weight.reshape(nb, 1, h * w)
    hess = jw @ jf.transpose(0, 2, 1)
    hess[:, frozen, :] = 0.0
    hess[:, :, frozen] = 0.0
    hess = hess + frozen * eye
    ok = np.all(np.isfinite(params.reshape(nb, -1)), axis=1) & np.isfinite(bkg)
    var_unit = np.full((nb, npar), np.nan)
    # condition of the scale-free (correlation) form: fluxes ~1e7 and positions ~1 mix
    dgn = np.sqrt(np.abs(np.diagonal(hess, axis1=1, axis2=2)))
    dgn = np.where(dgn > 0, dgn, 1.0)
    corr = hess / (dgn[:, :, None] * dgn[:, None, :])
    good = ok & np.all(np.isfinite(corr), axis=(1, 2))
    if good.any():
        inv = np.linalg.inv(corr[good] + _COV_RIDGE * eye) / (dgn[good][:, :, None] * dgn[good][:, None, :])
        var_unit[good] = np.diagonal(inv, axis1=1, axis2=2)
    with np.errstate(invalid="ignore"):
        ok = good[:, None] & (var_unit[:, ix] > 0) & (var_unit[:, iy] > 0) & np.isfinite(params).all(axis=2)
    comps = params[:, :, 0][:, :, None, None] * pxy
    sum_p2 = np.einsum("bkhw,bhw->bk", pxy * pxy, weight)
    return PsfFit(
        flux=params[:, :, 0].copy(),
        x_px=params[:, :, 1].copy(),
        y_px=params[:, :, 2].copy(),
        sigma_px=params[:, :, 3].copy(),
        background=bkg,
        var_unit=var_unit,
        sum_p2=sum_p2,
        model=comps,
        residual=weight * (data - model),
        ok=ok,
    )
