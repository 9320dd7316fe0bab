"""Plane transforms between tangent-plane coordinates and pixels (seed eq. 6).

``x = a1 X + b1 Y + c1``, ``y = a2 X + b2 Y + c2`` with (X, Y) the theoretical
CCD coordinates (tangent-plane east, north times the nominal focal length in px)
and (x, y) pixels. A fit returns an :class:`AffineTransform` or a falsy
:class:`FitFailure` with the reason.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

try:  # np.einsum's kernel itself: its Python wrapper costs as much again on these small arrays
    from numpy._core._multiarray_umath import c_einsum as _einsum
except ImportError:  # pragma: no cover (another numpy layout: the wrapper)
    _einsum = np.einsum


@dataclass(frozen=True)
class FitFailure:
    """A fit that could not be made; falsy, with the reason."""

    reason: str
    n_points: int = 0

    def __bool__(self) -> bool:
        return False


@dataclass(frozen=True)
class AffineTransform:
    """``xy = matrix @ XY + offset``.

    Attributes
    ----------
    matrix : (2, 2) array, ``[[a1, b1], [a2, b2]]``
    offset : (2,) array, ``[c1, c2]`` (pixels)
    rms_px : float
        Residual rms (2-D, per star) of the fit, NaN if not fitted.
    n_points : int
    """

    matrix: np.ndarray
    offset: np.ndarray
    rms_px: float = float("nan")
    n_points: int = 0

    def apply(self, XY: np.ndarray) -> np.ndarray:
        # (np.dot: the same product as @, without the matmul ufunc's overhead on these small arrays)
        return np.dot(np.asarray(XY, float), self.matrix.T) + self.offset

    def inverse_apply(self, xy: np.ndarray) -> np.ndarray:
        return np.linalg.solve(self.matrix, (np.asarray(xy, float) - self.offset).T).T

    @property
    def det(self) -> float:
        """Determinant of ``matrix`` (closed form: several times cheaper than ``np.linalg.det`` on a 2 x 2)."""
        (a1, b1), (a2, b2) = self.matrix.tolist()
        return a1 * b2 - b1 * a2

    @property
    def scale(self) -> float:
        """Mean scale, pixels per tangent-plane unit (sqrt |det|)."""
        return float(np.sqrt(abs(self.det)))

    @property
    def parity(self) -> int:
        """+1 for a proper (rotation) map, -1 for a mirrored readout."""
        return 1 if self.det > 0 else -1

    @property
    def azimuth_rad(self) -> float:
        """Azimuth of the CCD +x axis, from north through east (radians, [0, 2 pi)).

        For the inverted image, ``a1 = -f sin(A)``, ``b1 = -f cos(A)`` with (X, Y)
        = (east, north); the seed's eq. 17 with atan2 instead of arctan.
        """
        a1, b1 = self.matrix[0]
        return float(np.mod(np.arctan2(-a1, -b1), 2 * np.pi))

    @property
    def rotation_rad(self) -> float:
        """Angle of the map's rotation part (counterclockwise in pixels), parity removed."""
        m = self.matrix @ np.diag([1.0, float(self.parity)])
        return float(np.arctan2(m[1, 0] - m[0, 1], m[0, 0] + m[1, 1]))


def solve_2x2(matrix: np.ndarray, vector) -> list[float]:
    """``np.linalg.solve(matrix, vector)`` of a 2 x 2 system, in Python floats: LAPACK's partial
    pivoting and its operations (the multiplier by the pivot's reciprocal), the same numbers without
    the general machinery (a few microseconds instead of tens). Tiny or zero pivots go to LAPACK."""
    (a, b), (c, d) = matrix.tolist()
    x, y = vector.tolist() if isinstance(vector, np.ndarray) else vector
    if abs(c) > abs(a):
        a, b, c, d, x, y = c, d, a, b, y, x
    if abs(a) >= _SAFE_MIN:
        l = c * (1.0 / a)
        u = d - l * b
        if abs(u) >= _SAFE_MIN:
            x2 = (y - l * x) / u
            return [(x - x2 * b) / a, x2]
    return np.linalg.solve(np.asarray(matrix, float), np.asarray(vector, float)[:, None])[:, 0].tolist()


#: LAPACK's safe minimum (dlamch('S')): below, it divides by a pivot instead of multiplying by its reciprocal
_SAFE_MIN = float(np.finfo(float).tiny)


#: parameters of the two fits: the degrees of freedom :func:`residual_rms` takes out
AFFINE_PARAMS = 6
SIMILARITY_PARAMS = 4
#: a fit whose points' spread (determinant of the centred normal matrix) is below this fraction of
#: its squared trace is degenerate (collinear points)
COLLINEAR_TOLERANCE = 1e-9


def frozen_instance(cls, **values):
    """``cls(**values)`` of a frozen dataclass given every one of its fields (by name): what its
    ``__init__`` does (one ``object.__setattr__`` per field; no ``__post_init__``), by one update of the
    new instance's dict, a third of the cost. For the few built on every frame (fits, options, results)."""
    obj = object.__new__(cls)
    obj.__dict__.update(values)
    return obj


def _affine(matrix: np.ndarray, offset: np.ndarray, rms: float, n: int) -> AffineTransform:
    """``AffineTransform(matrix, offset, rms, n)`` (:func:`frozen_instance`: the fits, several a frame)."""
    return frozen_instance(AffineTransform, matrix=matrix, offset=offset, rms_px=rms, n_points=n)


def residual_rms(sum_sq, n, n_params: int = 0):
    """The one residual rms of dzc: 2-D rms per star, the fitted parameters' degrees of freedom taken out.

    ``sqrt(sum_sq / (n - n_params / 2))`` for ``n`` stars whose squared 2-D residuals sum to
    ``sum_sq`` (each star has 2 coordinates, so a fit of ``p`` parameters takes ``p / 2`` stars'
    worth); ``n_params = 0`` for residuals against a transform fitted elsewhere. Works on arrays
    (batches of fits); the denominator is at least 1 (an exact fit has rms 0).
    """
    return np.sqrt(np.asarray(sum_sq, float) / np.maximum(np.asarray(n, float) - n_params / 2, 1.0))


def rms_px(residual: np.ndarray, n_params: int = 0) -> float:
    """:func:`residual_rms` of an ``(n, 2)`` array of residuals (pixels); NaN for none."""
    r = np.asarray(residual, float).reshape(-1, 2)
    if len(r) == 0:
        return float("nan")
    # residual_rms of one scalar, in Python floats (the same IEEE operations, a fifth of the cost)
    return math.sqrt(float(_einsum("ij,ij->", r, r)) / max(len(r) - n_params / 2, 1.0))


def affine_batch(XY: np.ndarray, xy: np.ndarray, w: np.ndarray):
    """Weighted affine least squares of many point sets at once (seed eq. 6).

    Parameters
    ----------
    XY, xy : (F, S, 2) arrays
        Tangent-plane and pixel coordinates, padded to ``S`` points per set.
    w : (F, S) array
        Weights (0 for padding).

    Returns
    -------
    coef : (F, 3, 2)
        Rows: coefficients of the centred ``X``, ``Y`` and the constant; columns ``x``, ``y``.
    inv_normal : (F, 3, 3)
        Inverse normal matrix (identity where degenerate).
    center : (F, 2)
        The weighted mean ``XY`` the design is centred on.
    good : (F,) bool
        At least 3 points, not collinear.
    design : (F, S, 3)
    """
    n = (w > 0).sum(axis=1)
    sw = np.maximum(w.sum(axis=1), 1e-300)
    wXY = w[..., None] * XY
    center = wXY.sum(axis=1) / sw[:, None]
    P = XY - center[:, None, :]
    wP = w[..., None] * P
    # centred design [P, 1]: the normal matrix is block-diagonal, [[Sxx, Sxy, 0], [Sxy, Syy, 0], [0, 0, sw]],
    # so it is inverted in closed form (several times faster than a batched LAPACK call for these sizes)
    sxx = np.sum(wP[..., 0] * P[..., 0], axis=1)
    sxy = np.sum(wP[..., 0] * P[..., 1], axis=1)
    syy = np.sum(wP[..., 1] * P[..., 1], axis=1)
    spread = sxx * syy - sxy * sxy
    good = (n >= 3) & (spread > COLLINEAR_TOLERANCE * (sxx + syy) ** 2)
    det = np.where(good, spread, 1.0)
    inv_normal = np.zeros((len(w), 3, 3))
    inv_normal[:, 0, 0] = np.where(good, syy / det, 1.0)
    inv_normal[:, 1, 1] = np.where(good, sxx / det, 1.0)
    inv_normal[:, 0, 1] = inv_normal[:, 1, 0] = np.where(good, -sxy / det, 0.0)
    inv_normal[:, 2, 2] = np.where(good, 1.0 / sw, 1.0)
    coef = np.empty((len(w), 3, 2))
    coef[:, :2] = inv_normal[:, :2, :2] @ (wP.transpose(0, 2, 1) @ xy)
    coef[:, 2] = inv_normal[:, 2, 2][:, None] * np.sum(w[..., None] * xy, axis=1)
    design = np.concatenate([P, np.ones(w.shape + (1,))], axis=-1)
    return coef, inv_normal, center, good, design


def fit_affine(XY: np.ndarray, xy: np.ndarray, weights: np.ndarray | None = None) -> AffineTransform | FitFailure:
    """Least-squares affine transform (6 parameters) from >= 3 point pairs (seed eq. 6).

    One point set of :func:`affine_batch`; ``rms_px`` is :func:`residual_rms` with the 6 parameters.
    """
    XY = np.asarray(XY, float)
    xy = np.asarray(xy, float)
    n = len(XY)
    if n < 3:
        return FitFailure(f"an affine fit needs 3 stars, got {n}", n)
    if weights is None:
        return _fit_affine_unweighted(XY, xy)
    w = np.asarray(weights, float)
    coef, _inv, center, good, _design = affine_batch(XY[None], xy[None], w[None])
    if not good[0]:
        return FitFailure("the stars of the affine fit are collinear", n)
    matrix = coef[0, :2].T
    offset = coef[0, 2] - matrix @ center[0]
    resid = xy - (XY @ matrix.T + offset)
    return AffineTransform(matrix, offset, rms_px(resid, AFFINE_PARAMS), n)


def _fit_affine_unweighted(XY: np.ndarray, xy: np.ndarray) -> AffineTransform | FitFailure:
    """:func:`fit_affine` of one unweighted set (the common case, called several times per frame):
    the same centred closed form as :func:`affine_batch`, in a dozen numpy calls instead of forty."""
    fit, _resid = fit_affine_residuals(XY, xy)
    return fit


def fit_affine_residuals(XY: np.ndarray, xy: np.ndarray) -> tuple[AffineTransform | FitFailure, np.ndarray | None]:
    """Unweighted :func:`fit_affine` of ``(n, 2)`` float arrays and its residuals ``xy - fit.apply(XY)``
    (the refinement measures the scatter from them: no second prediction); ``(failure, None)`` when
    the points are collinear or fewer than 3."""
    n = len(XY)
    if n < 3:
        return FitFailure(f"an affine fit needs 3 stars, got {n}", n), None
    center = np.add.reduce(XY, axis=0) / n  # (XY.sum(axis=0) without its Python wrapper)
    P = XY - center
    # (np.dot: the same products as @, cheaper on these small arrays)
    (sxx, sxy), (_syx, syy) = np.dot(P.T, P).tolist()
    spread = sxx * syy - sxy * sxy
    if not spread > COLLINEAR_TOLERANCE * (sxx + syy) ** 2:
        return FitFailure("the stars of the affine fit are collinear", n), None
    matrix = np.dot(np.array([[syy, -sxy], [-sxy, sxx]]), np.dot(P.T, xy)).T / spread
    offset = np.add.reduce(xy, axis=0) / n - np.dot(matrix, center)
    resid = xy - (np.dot(XY, matrix.T) + offset)
    # residual_rms in Python floats (the same IEEE operations)
    rms = math.sqrt(float(_einsum("ij,ij->", resid, resid)) / max(n - AFFINE_PARAMS / 2, 1.0))
    return _affine(matrix, offset, rms, n), resid


def fit_similarity(XY: np.ndarray, xy: np.ndarray, parity: int, with_rms: bool = True) -> AffineTransform | FitFailure:
    """Least-squares similarity (rotation, scale, shift) with the given parity (+1 or -1).

    One point set of :func:`similarity_batch`; ``rms_px`` is :func:`residual_rms` with the 4 parameters
    (NaN without ``with_rms``: a caller that refits at once skips the residuals).
    """
    XY = np.asarray(XY, float)
    xy = np.asarray(xy, float)
    n = len(XY)
    if n < 2:
        return FitFailure(f"a similarity fit needs 2 stars, got {n}", n)
    if not np.count_nonzero(XY != XY[0]):  # (count_nonzero: any() without its Python layer)
        return FitFailure("the stars of the similarity fit coincide", n)
    # :func:`similarity_batch` of one set, written out (a third of the numpy calls)
    if parity != 1:  # (times 1: the same numbers, skipped)
        XY = XY * np.array([1.0, float(parity)])
    mX, mx = np.add.reduce(XY, axis=0) / n, np.add.reduce(xy, axis=0) / n
    P, p = XY - mX, xy - mx
    denom = float(np.add.reduce(P * P, axis=None))
    (pp_xx, pp_xy), (pp_yx, pp_yy) = np.dot(P.T, p).tolist()  # sums of P_i p_j
    a, b = (pp_xx + pp_yy) / denom, (pp_xy - pp_yx) / denom
    rot = np.array([[a, -b], [b, a]])
    rms = float("nan")
    if with_rms:
        resid = np.dot(P, rot.T) - p  # (np.dot: the same product as @, cheaper here)
        # residual_rms in Python floats (the same IEEE operations)
        rms = math.sqrt(float(np.add.reduce(resid * resid, axis=None)) / max(n - SIMILARITY_PARAMS / 2, 1.0)) \
            if n > 2 else 0.0
    tx, ty = (mx - np.dot(rot, mX)).tolist()
    matrix = rot if parity == 1 else rot * np.array([1.0, float(parity)])
    return _affine(matrix, np.array([tx, ty]), rms, n)


def similarity_batch(XY: np.ndarray, xy: np.ndarray, parity: int) -> tuple[np.ndarray, np.ndarray]:
    """Similarity fits of many point correspondences at once (triangles: 3 points each).

    Parameters
    ----------
    XY, xy : (K, N, 2) arrays
    parity : +1 or -1

    Returns
    -------
    params : (K, 4) array ``[a, b, tx, ty]`` with ``x = a X - b Y' + tx``,
        ``y = b X + a Y' + ty`` and ``Y' = parity * Y``
    rms_px : (K,) :func:`residual_rms` of each fit (4 parameters)
    """
    XY = np.asarray(XY, float).copy()
    xy = np.asarray(xy, float)
    XY[..., 1] *= parity
    mX = XY.mean(axis=1, keepdims=True)
    mx = xy.mean(axis=1, keepdims=True)
    P, p = XY - mX, xy - mx
    denom = np.sum(P**2, axis=(1, 2))
    a = np.sum(P[..., 0] * p[..., 0] + P[..., 1] * p[..., 1], axis=1) / denom
    b = np.sum(P[..., 0] * p[..., 1] - P[..., 1] * p[..., 0], axis=1) / denom
    px = a[:, None] * P[..., 0] - b[:, None] * P[..., 1]
    py = b[:, None] * P[..., 0] + a[:, None] * P[..., 1]
    rms = residual_rms(np.sum((px - p[..., 0]) ** 2 + (py - p[..., 1]) ** 2, axis=1), XY.shape[1], SIMILARITY_PARAMS)
    tx = mx[:, 0, 0] - (a * mX[:, 0, 0] - b * mX[:, 0, 1])
    ty = mx[:, 0, 1] - (b * mX[:, 0, 0] + a * mX[:, 0, 1])
    return np.column_stack([a, b, tx, ty]), rms


def similarity_rows_shared(XY: np.ndarray, xy: np.ndarray) -> tuple:
    """What the two parities' similarity fits of point sets laid out ``(2, N, K)`` (coordinate, point,
    set) share: means, centred points, their products (for :func:`similarity_rows_rms`).

    Every operation runs on rows of the ``K`` sets: numpy's reductions along a short last axis (the
    3 points of a triangle) cost several times more than the arithmetic. The sums are taken point by
    point, x before y: for up to 3 points the order numpy's reductions take (the same numbers as
    :func:`similarity_batch`); for more, numpy may pair the terms otherwise (the same to rounding).
    """
    n = XY.shape[1]
    mX = np.add.reduce(XY, axis=1) / n
    mx = np.add.reduce(xy, axis=1) / n
    P, p = XY - mX[:, None], xy - mx[:, None]
    Q = P * P
    denom = Q[0, 0] + Q[1, 0]
    for j in range(1, n):
        denom = denom + Q[0, j] + Q[1, j]
    (Px, Py), (px, py) = P, p
    return (mX, mx, P, p, denom, (Px * px, Py * py, Px * py, Py * px))


def similarity_rows_rms(shared: tuple, parity: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(a, b, rms_px)`` of one parity's similarity fits from :func:`similarity_rows_shared`: the
    rotation-scale and the residual rms of every set, without the shifts (a caller that keeps few of
    the sets asks them of those only, :func:`similarity_rows_shifts`)."""
    mX, mx, (Px, Py), (px, py), denom, (xx, yy, xy_, yx) = shared
    dof = max(Px.shape[0] - SIMILARITY_PARAMS / 2, 1.0)
    P1 = Py if parity == 1 else -Py
    a = np.add.reduce(xx + yy if parity == 1 else xx - yy, axis=0) / denom
    b = np.add.reduce(xy_ - yx if parity == 1 else xy_ + yx, axis=0) / denom
    ex = a * Px - b * P1 - px
    ey = b * Px + a * P1 - py
    return a, b, np.sqrt(np.add.reduce(ex * ex + ey * ey, axis=0) / dof)


def similarity_rows_passing_bound(shared: tuple, parity: int, rms_max: float) -> int:
    """At least as many sets as :func:`similarity_rows_rms` finds with an rms up to ``rms_max``, in
    fewer operations: the least-squares residual in closed form, ``sum |p|^2 - (A^2 + B^2) / denom``
    (``A``, ``B`` the sums that give ``a``, ``b``), with room for its rounding (the two differ by
    ~1e-15 of ``sum |p|^2``; the room is 1e-9 of it). A caller skips the parity when even this is few."""
    (px, py), denom, (xx, yy, xy_, yx) = shared[3], shared[4], shared[5]
    dof = max(px.shape[0] - SIMILARITY_PARAMS / 2, 1.0)
    p2 = np.add.reduce(px * px + py * py, axis=0)
    A = np.add.reduce(xx + yy if parity == 1 else xx - yy, axis=0)
    B = np.add.reduce(xy_ - yx if parity == 1 else xy_ + yx, axis=0)
    ss = p2 - (A * A + B * B) / denom
    return int(np.count_nonzero(ss <= rms_max * rms_max * dof * (1.0 + 1e-9) + 1e-9 * p2))


def similarity_rows_shifts(shared: tuple, parity: int, a: np.ndarray, b: np.ndarray, rows: np.ndarray,
                           out: np.ndarray) -> np.ndarray:
    """The shifts ``tx, ty`` of the sets ``rows`` (``a``, ``b`` of those rows, from
    :func:`similarity_rows_rms`; :func:`similarity_batch`'s ``tx, ty``), written into the two rows of
    ``out`` (a caller laying out its own table: no (k, 4) params)."""
    mX, mx = shared[0].take(rows, axis=1), shared[1].take(rows, axis=1)
    mY = mX[1] if parity == 1 else -mX[1]
    np.subtract(mx[0], a * mX[0] - b * mY, out=out[0])
    np.subtract(mx[1], b * mX[0] + a * mY, out=out[1])
    return out


def similarity_from_params(params: np.ndarray, parity: int) -> AffineTransform:
    """The :class:`AffineTransform` of one row of :func:`similarity_batch`'s ``params``."""
    a, b, tx, ty = params
    return AffineTransform(np.array([[a, -b], [b, a]]) @ np.diag([1.0, float(parity)]), np.array([tx, ty]))
