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

from .special import erf

__all__ = ["GaussFitOptions", "PsfFit", "fit_gaussians"]

_SQRT2 = np.sqrt(2.0)
#: The pixel edges relative to its centre, upper then lower, along a leading axis (:func:`_profiles`).
_EDGES = np.array([0.5, -0.5])[:, None, None, None]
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


def _profiles(xs: np.ndarray, ys: np.ndarray, params: np.ndarray):
    """Pixel-integrated 1-D profiles and their derivatives along x and along y, shapes (B, K, W) and
    (B, K, H): ``((px, dpx_dc, dpx_ds), (py, dpy_dc, dpy_ds))``.

    Both axes and both pixel edges go through each operation together (columns then rows along
    the last axis, upper edges then lower edges along a leading one): the values of one profile at
    a time, in a quarter of the numpy calls."""
    w = xs.shape[1]
    s = params[:, :, 3, None]
    u = np.empty(params.shape[:2] + (w + ys.shape[1],))
    np.subtract(xs[:, None, :], params[:, :, 1, None], out=u[..., :w])
    np.subtract(ys[:, None, :], params[:, :, 2, None], out=u[..., w:])
    a = u + _EDGES  # (2, B, K, W + H): u + 0.5 and u - 0.5 (adding -0.5 is subtracting 0.5)
    e = erf(a * (1.0 / (_SQRT2 * s)))
    p = 0.5 * (e[0] - e[1])
    g = np.exp(-0.5 * (a / s) ** 2) * (_INV_SQRT2PI / s)
    dp_dc = g[1] - g[0]
    ag = a * g
    dp_ds = -(ag[0] - ag[1]) / s
    return (p[..., :w], dp_dc[..., :w], dp_ds[..., :w]), (p[..., w:], dp_dc[..., w:], dp_ds[..., w:])


def _jacobian(params, bkg, xs, ys):
    """Jacobian (B, P, H, W), total model (B, H, W) and unit profiles (B, K, H, W)."""
    b, k, _ = params.shape
    h, w = ys.shape[1], xs.shape[1]
    amp = params[:, :, 0]
    (px, dpx, dpxs), (py, dpy, dpys) = _profiles(xs, ys, params)
    px4, py4 = px[:, :, None, :], py[:, :, :, None]
    a4 = amp[:, :, None, None]
    jac = np.empty((b, NPAR_STAR * k + 1, h, w))
    pxy = np.multiply(py4, px4, out=jac[:, 0 : NPAR_STAR * k : NPAR_STAR])  # (B, K, H, W)
    np.multiply(a4 * py4, dpx[:, :, None, :], out=jac[:, 1 : NPAR_STAR * k : NPAR_STAR])
    np.multiply(a4 * dpy[:, :, :, None], px4, out=jac[:, 2 : NPAR_STAR * k : NPAR_STAR])
    np.multiply(a4, dpys[:, :, :, None] * px4 + py4 * dpxs[:, :, None, :], out=jac[:, 3 : NPAR_STAR * k : NPAR_STAR])
    jac[:, NPAR_STAR * k] = 1.0
    # one star: the sum over stars is that star's model (the reduction's first element, as it is)
    model = ((a4 * pxy)[:, 0] if k == 1 else (a4 * pxy).sum(axis=1)) + bkg[:, None, None]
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
    jac: np.ndarray  # (B, P, H, W), at params (so the final covariance reuses it)
    resid: np.ndarray  # (B, H, W) data - model at params
    chi2: np.ndarray  # (B,)
    done: np.ndarray  # (B,) bool


@dataclass(frozen=True)
class _Problem:
    """What every step of one :func:`fit_gaussians` call shares (computed once per call)."""

    data: np.ndarray  # (B, H, W)
    weight: np.ndarray  # (B, H, W)
    xs: np.ndarray  # (B, W) pixel columns
    ys: np.ndarray  # (B, H) pixel rows
    lo: np.ndarray  # (B, 1, 3) lowest centre x, y and sigma allowed
    hi: np.ndarray  # (B, 1, 3) highest centre x, y and sigma allowed
    frozen: np.ndarray  # (P,) bool, parameters kept fixed
    eye: np.ndarray  # (P, P)
    any_frozen: bool

    @property
    def frozen_eye(self) -> np.ndarray:
        return self.frozen * self.eye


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
    s_lo, s_hi = options.sigma_bounds_px
    lo = np.stack([xs[:, 0] - _CENTRE_MARGIN_PX, ys[:, 0] - _CENTRE_MARGIN_PX, np.full(nb, float(s_lo))], axis=1)
    hi = np.stack([xs[:, -1] + _CENTRE_MARGIN_PX, ys[:, -1] + _CENTRE_MARGIN_PX, np.full(nb, float(s_hi))], axis=1)
    prob = _Problem(data, weight, xs, ys, lo[:, None, :], hi[:, None, :], frozen, np.eye(npar), bool(frozen.any()))
    jac, model, _ = _jacobian(params, bkg, xs, ys)
    resid = data - model
    chi2 = np.einsum("bhw,bhw->b", weight * resid, resid)
    st = _LmState(params, bkg, np.full(nb, _LM_LAMBDA0), jac, resid, chi2, np.zeros(nb, dtype=bool))
    for _ in range(options.max_iter):
        if st.done.all():
            break
        _lm_step(st, prob, options)
    return _finish(st, prob)


def _normal_equations(jac, resid, weight, frozen):
    """``J W J^T`` and ``J W r`` of (B, P, H, W) Jacobians, with the frozen parameters' rows and
    columns zeroed (``frozen``: (P,) bool, or None when there are none)."""
    nb, npar = jac.shape[:2]
    jf = jac.reshape(nb, npar, -1)
    jw = jf * weight.reshape(nb, 1, -1)
    hess = jw @ jf.transpose(0, 2, 1)
    grad = None if resid is None else jw @ resid.reshape(nb, -1, 1)
    if frozen is not None:
        hess[:, frozen, :] = 0.0
        hess[:, :, frozen] = 0.0
        if grad is not None:
            grad[:, frozen] = 0.0
    return hess, grad


def _lm_step(st: _LmState, prob: _Problem, options: GaussFitOptions) -> None:
    """One damped Gauss-Newton step of every stamp not yet converged; updates ``st`` in place."""
    nb = prob.data.shape[0]
    k = st.params.shape[1]
    act = np.flatnonzero(~st.done)
    na = act.size
    # while every stamp is still active, its arrays are used as they are (no gathered copies)
    sel = slice(None) if na == nb else act
    weight = prob.weight[sel]
    hess, grad = _normal_equations(st.jac[sel], st.resid[sel], weight, prob.frozen if prob.any_frozen else None)
    lam = st.lam[sel]
    # the damped system: lam * diag added to the diagonal in place (a writable view of it), the
    # off-diagonal elements as they are (the former ``hess + lam dg I + frozen I`` added zeros there)
    diag = hess.reshape(na, -1)[:, :: hess.shape[1] + 1]
    diag += lam[:, None] * np.where(diag > 0, diag, 1.0)
    if prob.any_frozen:
        hess += prob.frozen_eye
    step = _solve_steps(hess, grad)
    step_star = step[:, : NPAR_STAR * k].reshape(na, k, NPAR_STAR)
    p_new = st.params[sel] + step_star
    # the centres kept on their stamps and the sigmas in their bounds: np.clip's values, in one
    # pair of calls without its wrapper's cost
    p_new[:, :, 1:4] = np.minimum(np.maximum(p_new[:, :, 1:4], prob.lo[sel]), prob.hi[sel])
    b_new = st.bkg[sel] + step[:, NPAR_STAR * k]
    jac_n, m_new, _ = _jacobian(p_new, b_new, prob.xs[sel], prob.ys[sel])
    r_new = prob.data[sel] - m_new
    chi2_new = np.einsum("bhw,bhw->b", weight * r_new, r_new)
    better = (chi2_new <= st.chi2[sel]) & np.isfinite(chi2_new)
    move = np.abs(step_star[:, :, 1:3]).max(axis=(1, 2))  # the largest step of a centre coordinate
    if na == nb and better.all():  # every stamp accepted: the new arrays are the state
        st.params, st.bkg, st.jac, st.resid, st.chi2 = p_new, b_new, jac_n, r_new, chi2_new
    else:
        acc = act[better]
        st.params[acc] = p_new[better]
        st.bkg[acc] = b_new[better]
        st.jac[acc] = jac_n[better]
        st.resid[acc] = r_new[better]
        st.chi2[acc] = chi2_new[better]
    lam = np.where(better, lam * _LM_DOWN, lam * _LM_UP)
    st.lam[act] = lam
    st.done[act] = (better & (move < options.tol_px)) | (lam > _LM_GIVE_UP)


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


def _finish(st: _LmState, prob: _Problem) -> PsfFit:
    """Covariance, models and residuals at the final parameters (the state's Jacobian and residual
    are those at its parameters)."""
    params, bkg, weight = st.params, st.bkg, prob.weight
    nb, k = params.shape[:2]
    npar = NPAR_STAR * k + 1
    eye = prob.eye
    ix = slice(1, NPAR_STAR * k, NPAR_STAR)
    iy = slice(2, NPAR_STAR * k, NPAR_STAR)
    pxy = st.jac[:, 0 : NPAR_STAR * k : NPAR_STAR]
    hess, _ = _normal_equations(st.jac, None, weight, prob.frozen if prob.any_frozen else None)
    hess = hess + prob.frozen_eye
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
        residual=weight * st.resid,
        ok=ok,
    )
