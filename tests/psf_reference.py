"""The (..., 2, 2) matrix forms of :mod:`dzc.detection.psf`'s closed forms on :func:`psf._sym` rows:
the references the detection tests compare against (the detector itself works on the rows)."""

import numpy as np

from dzc.detection import psf


def eig_clip(c, lo, hi):
    """Symmetric (..., 2, 2) matrices with eigenvalues clipped to [lo, hi]: :func:`psf._eig_clip_sym` on the rows."""
    return psf._mat(psf._eig_clip_sym(psf._sym(np.asarray(c, dtype=np.result_type(c, float))), lo, hi))


def inv2(m):
    """Inverse of (..., 2, 2) matrices in closed form."""
    a, b, c, d = m[..., 0, 0], m[..., 0, 1], m[..., 1, 0], m[..., 1, 1]
    det = a * d - b * c
    out = np.empty(m.shape, dtype=np.result_type(m, float))
    out[..., 0, 0], out[..., 0, 1], out[..., 1, 0], out[..., 1, 1] = d / det, -b / det, -c / det, a / det
    return out


def windowed(dg, xs, ys, xy, m):
    """One windowed-moment step with a (B, 2, 2) window ``m``: :func:`psf._windowed_sym` on the rows,
    the moments back as (B, 2, 2)."""
    s = psf._sym(np.asarray(m, float))
    wgt, wc, s0, new = psf._windowed_sym(dg, xs, ys, xy, s, psf._inv_sym(s))
    return wgt, psf._mat(wc), s0, new
