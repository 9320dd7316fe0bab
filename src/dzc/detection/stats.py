"""Medians and percentiles equal to numpy's, without the imports numpy's own make on first use.

``np.median`` checks its result for NaN through ``np.lib._utils_impl._median_nancheck``, which
touches ``np.ma.isMaskedArray``: the first median of a process imports ``numpy.ma`` (~15-30 ms,
once per detection worker, on its first frame).  These functions follow numpy's code step by step
(the same ``np.partition`` kth lists, the same arithmetic in the same dtype), so they return the
same values bit for bit, and the same results and RuntimeWarnings for NaN, all-NaN and empty inputs:

* :func:`median` as ``np.median`` (``_median`` of ``numpy/lib/_function_base_impl.py``): the
  middle value(s) are averaged as ``np.mean`` does, a sum from +0 (so -0 gives +0) in the input's
  float dtype (float64 for integers, float32 for float16) halved; any NaN gives NaN.
* :func:`nanmedian` as ``np.nanmedian`` without ``axis`` (``_nanmedian1d``): NaNs dropped the
  way ``_remove_nan_1d`` drops them; all-NaN gives NaN and "All-NaN slice encountered".
* :func:`nanpercentile` as ``np.nanpercentile(a, q)`` with a Python ``q`` and the default
  'linear' method (``_quantile``, ``_get_indexes``, ``_lerp``).

An empty input is passed to ``np.mean`` / ``np.nanmean``, which is what numpy ends in.
"""

from __future__ import annotations

import warnings

import numpy as np

__all__ = ["median", "nanmedian", "nanpercentile", "row_runs", "unique"]


def _mean_dtype(dtype: np.dtype) -> tuple[np.dtype, bool]:
    """``np.mean``'s accumulator dtype for ``dtype`` and whether the result is cast back (float16)."""
    if dtype.kind in "biu":
        return np.dtype(np.float64), False
    if dtype == np.float16:
        return np.dtype(np.float32), True
    return dtype, False


def _middle_mean(lo, hi, dtype: np.dtype):
    """``np.mean`` of the middle value(s) ``lo`` (and ``hi`` when not None), scalars or arrays:
    numpy's sum starts from +0 (``0 + -0`` is +0), then divides by the count exactly."""
    acc, back = _mean_dtype(dtype)
    if acc != dtype:
        lo = np.asarray(lo).astype(acc)
        hi = None if hi is None else np.asarray(hi).astype(acc)
    zero = acc.type(0)
    # halving is exact (one rounding where subnormal), as numpy's division of the sum by 2
    mid = lo + zero if hi is None else ((zero + lo) + hi) * acc.type(0.5)
    if back:
        mid = mid.astype(dtype)
    return mid[()] if isinstance(mid, np.ndarray) and mid.ndim == 0 else mid


def median(a, axis: int | None = None):
    """``np.median(a, axis=axis)``, the same values and dtype, without importing ``numpy.ma``.

    Parameters
    ----------
    a : array_like
        Real (float or integer) values.
    axis : int, optional
        Axis along which the median is taken; None: of the flattened array.

    Returns
    -------
    numpy scalar or numpy.ndarray
        As ``np.median``: NaN where a slice holds a NaN; an empty input gives ``np.mean``'s NaN
        (with its RuntimeWarning).
    """
    a = np.asarray(a)
    if a.size == 0:
        return np.mean(a, axis=axis)  # numpy's median of an empty slice is the mean of its empty middle
    axis_ = 0 if axis is None else axis
    n = a.size if axis is None else a.shape[axis]
    kth = [n // 2 - 1, n // 2] if n % 2 == 0 else [(n - 1) // 2]
    has_nan = a.dtype.kind in "fc"
    if has_nan:
        kth.append(-1)  # NaNs sort last: the last element tells whether the slice has one
    part = np.partition(a, kth, axis=axis)  # axis None: of the flattened copy, as numpy's
    if n % 2:
        mid = _middle_mean(part.take(n // 2, axis_), None, a.dtype)
    else:
        mid = _middle_mean(part.take(n // 2 - 1, axis_), part.take(n // 2, axis_), a.dtype)
    if not has_nan:
        return mid
    last = part.take(-1, axis_)
    nan = np.isnan(last)
    if np.ndim(mid) == 0:
        return last if nan else mid
    if nan.any():
        np.copyto(mid, last, where=nan)
    return mid


def _without_nans(flat: np.ndarray) -> np.ndarray | None:
    """``flat`` (1-D) with its NaNs removed as numpy's ``_remove_nan_1d`` does (the order matters
    only for which of -0 and +0 a percentile picks); None (with numpy's warning) when all are NaN."""
    c = np.isnan(flat)
    s = np.flatnonzero(c)
    if s.size == flat.size:
        warnings.warn("All-NaN slice encountered", RuntimeWarning, stacklevel=3)
        return None
    if s.size == 0:
        return flat
    flat = flat.copy()
    enonan = flat[-s.size :][~c[-s.size :]]
    flat[s[: enonan.size]] = enonan
    return flat[: -s.size]


def nanmedian(a):
    """``np.nanmedian(a)`` (flattened), the same value and dtype, without importing ``numpy.ma``.

    Parameters
    ----------
    a : array_like
        Real values; NaNs are ignored.

    Returns
    -------
    numpy scalar
        The median of the non-NaN values; NaN with "All-NaN slice encountered" (RuntimeWarning)
        when every value is NaN; ``np.nanmean``'s NaN (and warning) for an empty input.
    """
    a = np.asarray(a)
    if a.size == 0:
        return np.nanmean(a)
    flat = a.ravel()
    kept = _without_nans(flat)
    return flat[-1] if kept is None else median(kept)


def nanpercentile(a, q: float):
    """``np.nanpercentile(a, q)`` (flattened, 'linear' method, a Python number ``q``), the same
    value and dtype, without numpy's ``_ureduce`` machinery.

    Parameters
    ----------
    a : array_like
        Real values; NaNs are ignored.
    q : float
        Percentile in [0, 100].

    Returns
    -------
    numpy scalar
        In ``a``'s dtype for floats (float64 for integers); NaN (with numpy's RuntimeWarning) when
        all values are NaN; ``np.nanmean``'s NaN for an empty input.
    """
    a = np.asarray(a)
    qf = float(np.true_divide(q, 100))
    if not 0.0 <= qf <= 1.0:
        raise ValueError("Percentiles must be in the range [0, 100]")
    if a.size == 0:
        return np.nanmean(a)
    kept = _without_nans(a.ravel())
    if kept is None:
        return a.dtype.type(np.nan)
    n = kept.size
    v = (n - 1) * qf  # numpy's 'linear' virtual index, (n - 1) * q
    prev = int(np.floor(v))
    nxt = prev + 1
    if v >= n - 1:  # numpy takes the last value for both (and the fraction stays v - (-1))
        prev = nxt = -1
    part = np.partition(kept, sorted({0, -1, prev, nxt}))  # numpy's kth list: np.unique([0, -1, prev, next])
    lo, hi = part[prev], part[nxt]
    t = v - prev
    # numpy's _lerp: from below under half way, from above beyond (monotone, exact at the ends);
    # both terms are evaluated, as there, so the same operations warn
    diff = hi - lo
    below, above_term = lo + diff * t, diff * (1 - t)
    return hi - above_term if t >= 0.5 else below


def unique(a, axis: int | None = None) -> np.ndarray:
    """``np.unique(a)`` (sorted distinct values) or ``np.unique(a, axis=0)`` (sorted distinct rows of
    a 2-D array, :func:`row_runs`) of integers (NaNs would not be merged into one), without the
    ``numpy.ma`` import a plain ``np.unique`` makes in numpy 2.4 (~16 ms on a worker's first frame)."""
    a = np.asarray(a)
    if axis is None:
        s = np.sort(a, axis=None)
        keep = np.ones(s.shape, dtype=bool)
        np.not_equal(s[1:], s[:-1], out=keep[1:])
        return s[keep]
    if axis != 0 or a.ndim != 2:
        raise ValueError(f"unique: axis=0 of a 2-D array only, got axis={axis!r} of {a.ndim}-D")
    order, new = row_runs(a)
    return a[order][new]


def row_runs(a: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(order, first)`` of the rows of a 2-D array: ``order`` sorts them lexicographically (first
    column first; stable: equal rows keep their order), ``first`` marks the first row of each run of
    equal rows in ``a[order]``."""
    order = np.lexsort(a.T[::-1]) if len(a) else np.arange(0)
    rows = a[order]
    first = np.ones(len(rows), dtype=bool)
    if len(rows) > 1:
        first[1:] = (rows[1:] != rows[:-1]).any(axis=1)
    return order, first
