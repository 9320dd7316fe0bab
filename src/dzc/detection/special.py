"""The error function in pure numpy, value for value that of ``scipy.special.erf`` (the Cephes
``erf``/``erfc`` of scipy's xsf library), so that the detector imports without scipy.

Why not scipy: ``dzc solve`` forks its detection workers right after ``import numpy``; importing
``scipy.special`` first would delay them by about as long again.

Cephes (``ndtr.h``), for ``x >= 0`` (``erf(-x) = -erf(x)``)::

    x <= 1:       erf(x) = x * T(x^2) / U(x^2)              (T: degree 4, U: monic, degree 5)
    1 < x < 8:    erf(x) = 1 - exp(-x^2) * P(x) / Q(x)      (P: degree 8, Q: monic, degree 8)
    x >= 8:       erf(x) = 1 - exp(-x^2) * R(x) / S(x), or 1 - 0 once exp(-x^2) underflows

each polynomial by Horner's rule from the highest coefficient (``polevl``; ``p1evl`` starts from
``x + c[0]``).  The same operations in the same order on IEEE doubles give the same bits; the one
outside part is ``exp``: scalars take ``math.exp`` (the C library's, as Cephes), arrays numpy's,
which is the C library's on x86-64 AVX2 hosts (checked to the bit); a numpy build with its own
SIMD ``exp`` (AVX-512) may differ from it by a unit in the last place, which reaches erf rarely
and by one unit at most.  From ``x = 6`` on, ``erfc(x) < 2.2e-17`` is below half a unit in the
last place of 1.0 (``2**-54 = 5.6e-17``; Cephes' relative error is below 1e-13), so
``1 - erfc`` rounds to 1.0 in Cephes whichever branch gives the erfc: the arguments are clipped to [-6, 6],
where the P/Q branch gives that 1.0 (this also keeps ``x^2`` and the polynomials finite, so that
no branch warns of an overflow), and the R/S branch is never needed.
"""

from __future__ import annotations

import functools
import math

import sys

import numpy as np

__all__ = ["erf", "numpy_erf"]

#: Cephes ndtr.h: erf(x) = x T(x^2) / U(x^2) for |x| <= 1 (U monic, its leading 1 not stored).
_T = (9.60497373987051638749e0, 9.00260197203842689217e1, 2.23200534594684319226e3, 7.00332514112805075473e3,
      5.55923013010394962768e4)
_U = (3.35617141647503099647e1, 5.21357949780152679795e2, 4.59432382970980127987e3, 2.26290000613890934246e4,
      4.92673942608635921086e4)
#: erfc(x) = exp(-x^2) P(x) / Q(x) for 1 <= x < 8 (Q monic).
_P = (2.46196981473530512524e-10, 5.64189564831068821977e-1, 7.46321056442269912687e0, 4.86371970985681366614e1,
      1.96520832956077098242e2, 5.26445194995477358631e2, 9.34528527171957607540e2, 1.02755188689515710272e3,
      5.57535335369399327526e2)
_Q = (1.32281951154744992508e1, 8.67072140885989742329e1, 3.54937778887819891062e2, 9.75708501743205489753e2,
      1.82390916687909736289e3, 2.24633760818710981792e3, 1.65666309194161350182e3, 5.57535340817727675546e2)
#: From this |x| on, erf is exactly +-1.0 (module docstring): the arguments are clipped to it.
_CLIP = 6.0


@functools.lru_cache(maxsize=16)
def _row_constants(n: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Horner coefficients of [P, T, Q, U] from the highest, each repeated ``n`` times, shape
    (9, 4, n), and rows of ``_CLIP`` and of 1.0, shape (n,), all read-only.

    The shorter rows are led by zeros and the monic ones by their 1: ``0 * v + 0`` stays 0 and
    ``0 * v + c`` is ``c`` (v finite), ``1 * v + c`` is ``v + c``, so each row repeats polevl /
    p1evl exactly.  Repeated along n so that every operation of :func:`_erf_all` is on same-shape
    contiguous arrays, numpy's quickest path (a broadcast column or a Python float costs more per
    call than the arithmetic of the fits' small stamps)."""
    rows = [_P, (0.0,) * 4 + _T, (1.0,) + _Q, (0.0,) * 3 + (1.0,) + _U]
    coef = np.repeat(np.array(rows).T[:, :, None], n, axis=2)
    consts = (coef, np.full(n, _CLIP), np.ones(n))
    for c in consts:
        c.flags.writeable = False
    return consts


#: [T, U] (T led by a zero) and [P, Q] from the highest, shapes (6, 2, 1) and (9, 2, 1).
_COEF_TU = np.array([(0.0,) + _T, (1.0,) + _U]).T[:, :, None].copy()
_COEF_PQ = np.array([_P, (1.0,) + _Q]).T[:, :, None].copy()
#: Arrays up to this size take :func:`_erf_all`, larger ones :func:`_erf_masked`: about where their
#: times cross on the fits' arguments (3000-4000; with most of them beyond |x| = 6, as the trail
#: fits' are, much earlier), and it bounds the cache of :func:`_row_constants` to 16 x 1.3 MB (a
#: frame's fits use 5-15 sizes; a miss costs about one call).
_ALL_BRANCHES_MAX = 4096


def _horner(coef: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Rows of polynomials (``coef`` from the highest, along axis 0) at ``v``, each by Horner's rule."""
    mul, add = np.multiply, np.add
    acc = mul(coef[0], v)
    add(acc, coef[1], acc)
    for c in coef[2:]:
        mul(acc, v, acc)
        add(acc, c, acc)
    return acc


def _erf_all(x: np.ndarray) -> np.ndarray:
    """Cephes erf of a small 1-D float64 array: both branches on every element in one Horner pass
    over the rows [P, T, Q, U] at [|x|, x^2, |x|, x^2], then the right one kept (fewer numpy calls
    than selecting each branch's elements: on small arrays the calls cost more than the work)."""
    coef, clip, one = _row_constants(x.shape[0])
    w = np.empty((3, x.shape[0]))  # exp(-x^2), |x|, x^2
    a = np.minimum(np.abs(x, w[1]), clip, out=w[1])  # NaN stays NaN
    z = np.multiply(a, a, w[2])
    np.exp(np.negative(z, w[0]), w[0])
    acc = _horner(coef, np.concatenate((w[1:], w[1:])))
    # (exp(-x^2) P) / Q and (|x| T) / U, each in Cephes' order
    ratio = np.multiply(w[:2], acc[:2])
    np.divide(ratio, acc[2:], ratio)
    np.subtract(one, ratio[0], ratio[0])
    out = ratio[1]
    np.copyto(out, ratio[0], where=np.greater(a, one))
    return np.copysign(out, x, out)


def _erf_masked(x: np.ndarray) -> np.ndarray:
    """Cephes erf of a 1-D float64 array, each branch on its own elements only (and none on those
    beyond ``_CLIP``, exactly +-1): less arithmetic than :func:`_erf_all`, more numpy calls."""
    ax = np.abs(x)
    beyond1 = ax > 1.0
    out = np.ones(x.shape)
    i = np.flatnonzero(~beyond1)  # NaN included: it propagates
    a = ax[i]
    tu = _horner(_COEF_TU, a * a)
    out[i] = a * tu[0] / tu[1]
    j = np.flatnonzero(beyond1 & (ax < _CLIP))
    a = ax[j]
    pq = _horner(_COEF_PQ, a)
    out[j] = 1.0 - np.exp(-(a * a)) * pq[0] / pq[1]
    return np.copysign(out, x, out=out)


def _polevl(v: float, coef: tuple) -> float:
    """Cephes polevl (coefficients from the highest; p1evl is ``_polevl(v, (1.0,) + coef)``)."""
    acc = coef[0]
    for c in coef[1:]:
        acc = acc * v + c
    return acc


def _erf_float(x: float) -> float:
    """Cephes erf of one Python float (what a scalar argument needs: no array overhead)."""
    if x != x:
        return x
    a = min(abs(x), _CLIP)
    z = a * a
    if a > 1.0:
        y = 1.0 - math.exp(-z) * _polevl(a, _P) / _polevl(a, (1.0,) + _Q)
        return math.copysign(y, x)
    return x * _polevl(z, _T) / _polevl(z, (1.0,) + _U)


def erf(x) -> np.ndarray:
    """:func:`numpy_erf`, or scipy's ufunc where this process has imported ``scipy.special`` already
    (the solving process, once its identification is loaded: ~10x faster on the fits' arrays of
    64-256 values); the same values, the same parameters (module docstring)."""
    loaded = sys.modules.get("scipy.special")
    if loaded is not None:
        return loaded.erf(x, dtype=np.float64)
    return numpy_erf(x)


def numpy_erf(x) -> np.ndarray:
    """Error function, the values of ``scipy.special.erf`` on float64 (module docstring), in numpy.

    Parameters
    ----------
    x : array_like
        Real arguments (float32 or integers are converted to float64).

    Returns
    -------
    numpy.ndarray or numpy.float64
        ``erf(x)``, float64 of ``x``'s shape (a numpy scalar for a scalar or 0-d ``x``, as a
        ufunc returns); NaN for NaN, +-1 for +-inf, the sign of zero kept.
    """
    a = np.asarray(x, dtype=np.float64)
    if a.ndim == 0:
        return np.float64(_erf_float(float(a)))
    flat = a.reshape(-1)
    out = _erf_all(flat) if flat.shape[0] <= _ALL_BRANCHES_MAX else _erf_masked(flat)
    return out.reshape(a.shape)
