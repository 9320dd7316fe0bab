"""Plane transforms between tangent-plane coordinates and pixels (seed eq. 6).

``x = a1 X + b1 Y + c1``, ``y = a2 X + b2 Y + c2`` with (X, Y) the theoretical
CCD coordinates (tangent-plane east, north times the nominal focal length in px)
and (x, y) pixels. A fit returns an :class:`AffineTransform` or a falsy
:class:`FitFailure` with the reason.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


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
        return np.asarray(XY, float) @ self.matrix.T + self.offset

    def inverse_apply(self, xy: np.ndarray) -> np.ndarray:
        return np.linalg.solve(self.matrix, (np.asarray(xy, float) - self.offset).T).T

    @property
    def scale(self) -> float:
        """Mean scale, pixels per tangent-plane unit (sqrt |det|)."""
        return float(np.sqrt(abs(np.linalg.det(self.matrix))))

    @property
    def parity(self) -> int:
        """+1 for a proper (rotation) map, -1 for a mirrored readout."""
        return 1 if np.linalg.det(self.matrix) > 0 else -1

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


def fit_affine(XY: np.ndarray, xy: np.ndarray, weights: np.ndarray | None = None) -> AffineTransform | FitFailure:
    """Least-squares affine transform (6 parameters) from >= 3 point pairs (seed eq. 6)."""
    XY = np.asarray(XY, float)
    xy = np.asarray(xy, float)
    n = len(XY)
    if n < 3:
        return FitFailure(f"an affine fit needs 3 stars, got {n}", n)
    w = np.ones(n) if weights is None else np.asarray(weights, float)
    sw = w.sum()
    center = (w @ XY) / sw
    P = XY - center
    wP = P * w[:, None]
    # normal equations on centred coordinates: the offset decouples, leaving a 2x2 system
    sxx, sxy, syy = wP[:, 0] @ P[:, 0], wP[:, 0] @ P[:, 1], wP[:, 1] @ P[:, 1]
    det = sxx * syy - sxy * sxy
    if det <= 1e-9 * (sxx + syy) ** 2:
        return FitFailure("the stars of the affine fit are collinear", n)
    rhs = wP.T @ xy  # (2, 2): rows X, Y; columns x, y
    inv = np.array([[syy, -sxy], [-sxy, sxx]]) / det
    coef2 = inv @ rhs  # rows: coefficients of P_x, P_y; columns: x, y
    mean_xy = (w @ xy) / sw
    coef = np.vstack([coef2, mean_xy])
    matrix = coef[:2].T
    offset = coef[2] - matrix @ center
    resid = xy - (XY @ matrix.T + offset)
    # 2-D rms per star with the 6 fitted parameters taken out (2n - 6 degrees of freedom)
    rms = float(np.sqrt(np.sum(resid**2) / (n - 3))) if n > 3 else 0.0
    return AffineTransform(matrix, offset, rms, n)


def fit_similarity(XY: np.ndarray, xy: np.ndarray, parity: int) -> AffineTransform | FitFailure:
    """Least-squares similarity (rotation, scale, shift) with the given parity (+1 or -1)."""
    XY = np.asarray(XY, float)
    xy = np.asarray(xy, float)
    n = len(XY)
    if n < 2:
        return FitFailure(f"a similarity fit needs 2 stars, got {n}", n)
    X, Y = XY[:, 0], XY[:, 1] * parity
    mX, mY = X.sum() / n, Y.sum() / n
    mx, my = xy[:, 0].sum() / n, xy[:, 1].sum() / n
    P, Q, p, q = X - mX, Y - mY, xy[:, 0] - mx, xy[:, 1] - my
    denom = P @ P + Q @ Q
    if denom == 0:
        return FitFailure("the stars of the similarity fit coincide", n)
    a = (P @ p + Q @ q) / denom
    b = (P @ q - Q @ p) / denom
    matrix = np.array([[a, -b * parity], [b, a * parity]])
    offset = np.array([mx - (a * mX - b * mY), my - (b * mX + a * mY)])
    if n > 2:
        rx, ry = p - (a * P - b * Q), q - (b * P + a * Q)
        rms = float(np.sqrt((rx @ rx + ry @ ry) / (n - 2)))
    else:
        rms = 0.0
    return AffineTransform(matrix, offset, rms, n)


def similarity_batch(XY: np.ndarray, xy: np.ndarray, parity: int) -> tuple[np.ndarray, np.ndarray]:
    """Similarity fits of many 3-point correspondences at once.

    Parameters
    ----------
    XY, xy : (K, 3, 2) arrays
    parity : +1 or -1

    Returns
    -------
    params : (K, 4) array ``[a, b, tx, ty]`` with ``x = a X - b Y' + tx``,
        ``y = b X + a Y' + ty`` and ``Y' = parity * Y``
    rms_px : (K,) residual rms per correspondence
    """
    XY = np.asarray(XY, float).copy()
    XY[..., 1] *= parity
    mX = XY.mean(axis=1, keepdims=True)
    mx = xy.mean(axis=1, keepdims=True)
    P, p = XY - mX, xy - mx
    denom = np.sum(P**2, axis=(1, 2))
    a = np.sum(P[..., 0] * p[..., 0] + P[..., 1] * p[..., 1], axis=1) / denom
    b = np.sum(P[..., 0] * p[..., 1] - P[..., 1] * p[..., 0], axis=1) / denom
    px = a[:, None] * P[..., 0] - b[:, None] * P[..., 1]
    py = b[:, None] * P[..., 0] + a[:, None] * P[..., 1]
    rms = np.sqrt(np.sum((px - p[..., 0]) ** 2 + (py - p[..., 1]) ** 2, axis=1) / 2.0)
    tx = mx[:, 0, 0] - (a * mX[:, 0, 0] - b * mX[:, 0, 1])
    ty = mx[:, 0, 1] - (b * mX[:, 0, 0] + a * mX[:, 0, 1])
    return np.column_stack([a, b, tx, ty]), rms


def similarity_from_params(params: np.ndarray, parity: int) -> AffineTransform:
    a, b, tx, ty = params
    return AffineTransform(np.array([[a, -b], [b, a]]) @ np.diag([1.0, float(parity)]), np.array([tx, ty]))
