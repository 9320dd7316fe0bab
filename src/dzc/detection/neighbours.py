"""Fixed-radius neighbours of 2-D points in pure numpy (what the detector used ``scipy.spatial.cKDTree`` for).

The detector only asks two questions of its candidates and detections (a few to several thousand
pixel positions): which pairs lie within ``r`` of each other (:func:`pairs_within`, as
``cKDTree.query_pairs``), and whether any point lies within ``r`` of each query
(:func:`any_within`, as ``cKDTree.query(..., distance_upper_bound=r)``); the identification asks a
third, which points lie within ``r`` of each query and how far (:func:`pairs_between`, what
``cKDTree.query(..., k, distance_upper_bound=r)`` finds).  Importing scipy.spatial
(with scipy) costs a few tenths of a second, which ``dzc solve`` would pay before it can fork its
detection workers; this module needs numpy only.

Method: the points are sorted by x, or, when a window of ``r`` in x would hold many of them, cut
into horizontal strips at least ``r`` high and sorted by the key ``strip * W + x`` (``W`` wider
than the frame), so that each strip is one run of the sorted keys ordered by x.  A point's
neighbours lie in its own strip or the next one, within ``r`` in x: ``searchsorted`` windows give
the candidate pairs, about 3 r^2 of area per point (a 3x3 grid of cells of side r would give
4.5 r^2).  The windows are padded by a tolerance far above rounding and far below a pixel, and
every candidate is then tested exactly as cKDTree tests it: ``dx * dx + dy * dy`` (differences of
the float64 coordinates) against ``r * r``, with ``<=`` for pairs and ``<`` for the upper bound
of a query.  Up to ``_BRUTE_PAIRS_MAX_N`` points (or ``_BRUTE_QUERY_MAX`` point-query
combinations) all pairs are tested instead: cheaper than the sort and searches.  Candidates are
expanded in chunks of about ``_CHUNK`` pairs, so clustered or identical points need memory in
proportion to the pairs found, not a temporary of all candidates at once.
"""

from __future__ import annotations

import functools
from collections.abc import Iterator

import numpy as np

__all__ = ["any_within", "pairs_between", "pairs_within"]

#: Most candidate pairs expanded at once: arrays of 0.5 MB, small enough to reuse freed memory (fresh
#: pages of larger temporaries cost more than the arithmetic: 2-3x slower for a million candidates).
_CHUNK = 1 << 16
#: Up to this many points, every pair is tested (cheaper than the sort and searches).
_BRUTE_PAIRS_MAX_N = 128
#: Up to this many point-query combinations, every one is tested.
_BRUTE_QUERY_MAX = 1 << 12
#: One strip (a plain sweep in x) while it gives at most this many candidates per point on average.
_FLAT_CANDIDATES = 4.0
#: Most strips either side of y = 0 (so that the keys keep ~2^-33 of the coordinate scale as resolution).
_MAX_STRIPS = 1 << 16
#: Window slack as a fraction of the coordinate scale: far above float64 rounding of the keys
#: (~2^-33 of it), far below any distance between distinct pixel positions.
_TOL = 2.0**-28


def _points(xy, name: str) -> np.ndarray:
    """An (n, 2) array of x, y as float64 (as cKDTree copies it), finite (as cKDTree requires)."""
    a = np.asarray(xy, dtype=np.float64)
    if a.size == 0:
        a = a.reshape(0, 2)
    if a.ndim != 2 or a.shape[1] != 2:
        raise ValueError(f"{name} must be an (n, 2) array of x, y, not of shape {a.shape}")
    if not np.isfinite(a).all():
        raise ValueError(f"{name} must be finite, check for nan or inf values")
    return a


def _span(*columns: np.ndarray) -> tuple[float, float]:
    """Smallest and largest value over the (non-empty) arrays ``columns``."""
    # (one array: two reductions instead of two per array, each ~1.5 us of overhead for a few hundred values)
    c = columns[0] if len(columns) == 1 else np.concatenate(columns)
    return float(c.min()), float(c.max())


@functools.lru_cache(maxsize=16)
def _all_pairs(n: int) -> tuple[np.ndarray, np.ndarray]:
    """``np.triu_indices(n, 1)`` (cached, at most ~2 MB: it costs more than testing the pairs)."""
    i, j = np.triu_indices(n, 1)
    return i.astype(np.intp), j.astype(np.intp)


class _Strips:
    """The layout of the sorted keys for the points ``x``, ``y`` (tuples of the columns of every
    point that will be keyed: points and queries), radius ``r`` and ``n`` points to sort: the
    half-width ``half`` of the windows in x, and whether one strip will do (``flat``: a plain sweep
    in x, when a window would hold few of the points anyway); else strip height and key width.

    A pair within ``r`` lies in one strip or two adjacent ones (``height >= half > |r|``), and a
    window of half-width ``half`` around a key never reaches beyond its strip's run of keys
    (``width > span_x + 2 half``).
    """

    def __init__(self, x: tuple[np.ndarray, ...], y: tuple[np.ndarray, ...], r: float, n: int):
        x_lo, x_hi = _span(*x)
        span_x = x_hi - x_lo
        scale = max(abs(x_lo), abs(x_hi), span_x, 1.0)
        # beyond the whole extent, a larger radius changes no window (and keeps the keys finite)
        self.half = min(abs(r), span_x) + 2.0 * _TOL * scale
        self.flat = n * self.half <= _FLAT_CANDIDATES * span_x
        if self.flat:  # y is not needed (the usual case: it saves the pass over y)
            return
        y_lo, y_hi = _span(*y)
        span_y = y_hi - y_lo
        scale = max(scale, abs(y_lo), abs(y_hi), span_y)
        self.half = min(abs(r), span_x + span_y) + 2.0 * _TOL * scale
        self.flat = self.half >= span_y
        self.height = max(self.half, scale / _MAX_STRIPS)
        self.width = span_x + 2.0 * self.half + 1.0

    def keys(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """Key ``strip * width + x`` of each point (``x`` when flat)."""
        if self.flat:
            return x
        key = np.floor(y * (1.0 / self.height))
        key *= self.width
        key += x
        return key


def _segments(starts: np.ndarray, lens: np.ndarray) -> Iterator[tuple[np.ndarray, np.ndarray]]:
    """For runs ``starts[k] .. starts[k] + lens[k] - 1``: (k, position) of every element, in chunks of
    about ``_CHUNK`` elements (one run is never split, so a chunk may hold one longer run)."""
    ends = lens.cumsum()
    shift = starts + lens - ends  # position = index in the concatenation of all runs + shift of its run
    if ends.size and ends[-1] <= _CHUNK:  # the usual case: one chunk
        owner = np.arange(lens.size).repeat(lens)
        yield owner, np.arange(ends[-1]) + shift[owner]
        return
    first = 0
    while first < lens.size:
        base = int(ends[first - 1]) if first else 0
        last = max(int(ends.searchsorted(base + _CHUNK, side="right")), first + 1)
        total = int(ends[last - 1]) - base
        if total:
            owner = np.arange(first, last).repeat(lens[first:last])
            yield owner, np.arange(base, base + total) + shift[owner]
        first = last


def _close(x: np.ndarray, y: np.ndarray, a: np.ndarray, b: np.ndarray, r2: float) -> np.ndarray:
    """``dx * dx + dy * dy <= r2`` for the points ``a`` and ``b`` (cKDTree's arithmetic, in place)."""
    dx = x[a]
    dx -= x[b]
    dx *= dx
    dy = y[a]
    dy -= y[b]
    dy *= dy
    dx += dy
    return dx <= r2


def pairs_within(xy, r: float) -> np.ndarray:
    """Index pairs ``i < j`` of points at most ``r`` apart: the pairs of
    ``scipy.spatial.cKDTree(xy).query_pairs(r, output_type="ndarray")``, each once.

    Parameters
    ----------
    xy : array_like, shape (n, 2)
        Point coordinates (finite; integers are taken as float64, as cKDTree does).
    r : float
        Radius: a pair is kept when ``dx * dx + dy * dy <= r * r`` (cKDTree's test, so a negative
        ``r`` acts as ``|r|`` and a NaN keeps nothing).

    Returns
    -------
    numpy.ndarray of intp, shape (m, 2)
        The pairs, in no particular order (as cKDTree's; the detector uses them as a set, and
        sorting them would cost more than finding them when there are many).
    """
    pts = _points(xy, "xy")
    n = pts.shape[0]
    r2 = float(r) * float(r)
    if n < 2 or not r2 >= 0.0:
        return np.zeros((0, 2), dtype=np.intp)
    x, y = pts[:, 0], pts[:, 1]
    if n <= _BRUTE_PAIRS_MAX_N:
        i, j = _all_pairs(n)
        dx = x[i] - x[j]
        dx *= dx
        near = np.flatnonzero(dx <= r2)  # y of the few pairs close in x only
        i, j = i[near], j[near]
        dy = y[i] - y[j]
        keep = dx[near] + dy * dy <= r2
        return np.column_stack([i[keep], j[keep]])
    lay = _Strips((x,), (y,), float(r), n)
    key = lay.keys(x, y)
    order = key.argsort()
    xs, ys = x[order], y[order]
    ks = xs if lay.flat else key[order]
    # own strip: the points after each one, up to `half` further in x; next strip: those within `half` in x
    starts = np.arange(1, n + 1)
    lens = ks.searchsorted(ks + lay.half, side="right") - starts
    if not lay.flat:  # windows 2a and 2a + 1 of point a
        lo = ks.searchsorted(ks + (lay.width - lay.half), side="left")
        hi = ks.searchsorted(ks + (lay.width + lay.half), side="right")
        starts, lens = np.column_stack([starts, lo]).ravel(), np.column_stack([lens, hi - lo]).ravel()
    found = []
    for owner, b in _segments(starts, lens):
        a = owner if lay.flat else owner >> 1
        keep = _close(xs, ys, a, b, r2)
        ia, ib = order[a[keep]], order[b[keep]]  # a < b in sorted order, either way round in xy
        pairs = np.empty((ia.size, 2), dtype=np.intp)
        np.minimum(ia, ib, out=pairs[:, 0])
        np.maximum(ia, ib, out=pairs[:, 1])
        found.append(pairs)
    if not found:
        return np.zeros((0, 2), dtype=np.intp)
    return np.concatenate(found) if len(found) > 1 else found[0]


def any_within(points, queries, r: float) -> np.ndarray:
    """Whether some point lies within ``r`` of each query:
    ``np.isfinite(scipy.spatial.cKDTree(points).query(queries, distance_upper_bound=r)[0])``.

    Parameters
    ----------
    points : array_like, shape (n, 2)
        Point coordinates (finite).
    queries : array_like, shape (q, 2)
        Query coordinates (finite).
    r : float
        Upper bound, strict as cKDTree's: a point counts when ``dx * dx + dy * dy < r * r``.

    Returns
    -------
    numpy.ndarray of bool, shape (q,)
    """
    p, q = _points(points, "points"), _points(queries, "queries")
    r2 = float(r) * float(r)
    out = np.zeros(q.shape[0], dtype=bool)
    if p.size == 0 or q.size == 0 or not r2 > 0.0:
        return out
    px, py, qx, qy = p[:, 0], p[:, 1], q[:, 0], q[:, 1]
    if px.size * qx.size <= _BRUTE_QUERY_MAX:
        dx, dy = qx[:, None] - px, qy[:, None] - py
        return (dx * dx + dy * dy < r2).any(axis=1)
    _order, xs, ys, starts, lens, per = _query_windows(p, q, float(r))
    for owner, pos in _segments(starts, lens):
        qi = owner // per
        dx, dy = qx[qi] - xs[pos], qy[qi] - ys[pos]
        out[qi[dx * dx + dy * dy < r2]] = True
    return out


def _query_windows(p: np.ndarray, q: np.ndarray, r: float):
    """The sorted points and the candidate windows of the queries: ``(order, xs, ys, starts, lens, per)``,
    query ``k``'s windows ``k * per .. k * per + per - 1`` (its strip and, unless flat, the strips
    above and below, each within ``half`` in x), in query order."""
    px, py, qx, qy = p[:, 0], p[:, 1], q[:, 0], q[:, 1]
    # sorted by x first: the usual layout (flat) needs no other key, and the ends give the points' span in x
    order = px.argsort()
    xs = px.take(order)
    lay = _Strips((xs[:1], xs[-1:], qx), (py, qy), r, px.size)
    if lay.flat:
        ks, centres, per = xs, qx, 1
    else:
        key = lay.keys(px, py)
        order = key.argsort()
        ks, xs = key.take(order), px.take(order)
        centres = (lay.keys(qx, qy)[:, None] + np.array([-lay.width, 0.0, lay.width])).ravel()
        per = 3
    lo = ks.searchsorted(centres - lay.half, side="left")
    hi = ks.searchsorted(centres + lay.half, side="right")
    return order, xs, py.take(order), lo, hi - lo, per


def pairs_between(points, queries, r: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Every (query, point) pair strictly within ``r``, with its squared distance: the points that
    ``scipy.spatial.cKDTree(points).query(queries, k, distance_upper_bound=r)`` can return (all of
    them, not the ``k`` nearest), at the distances it computes before its square root.

    Parameters
    ----------
    points : array_like, shape (n, 2)
        Point coordinates (finite).
    queries : array_like, shape (q, 2)
        Query coordinates (finite).
    r : float
        Upper bound, strict as cKDTree's: a pair counts when ``dx * dx + dy * dy < r * r``.

    Returns
    -------
    query_index, point_index : numpy.ndarray of intp, shape (m,)
        The pairs, by ascending query (the points of one query in no particular order).
    d2 : numpy.ndarray of float64, shape (m,)
        ``dx * dx + dy * dy`` of each pair (``dx`` the difference of the float64 x: cKDTree's numbers).
    """
    p, q = _points(points, "points"), _points(queries, "queries")
    r2 = float(r) * float(r)
    if p.size == 0 or q.size == 0 or not r2 > 0.0:
        return np.zeros(0, np.intp), np.zeros(0, np.intp), np.zeros(0)
    qx, qy = q[:, 0], q[:, 1]
    if p.shape[0] * q.shape[0] <= _BRUTE_QUERY_MAX:
        dx, dy = qx[:, None] - p[:, 0], qy[:, None] - p[:, 1]
        d2 = (dx * dx + dy * dy).ravel()
        flat = np.flatnonzero(d2 < r2)
        qi, pi = np.divmod(flat, p.shape[0])
        return qi, pi, d2.take(flat)
    order, xs, ys, starts, lens, per = _query_windows(p, q, float(r))
    found = []
    for owner, pos in _segments(starts, lens):
        qi = owner // per if per > 1 else owner
        dx = qx.take(qi)
        dx -= xs.take(pos)
        dx *= dx
        dy = qy.take(qi)
        dy -= ys.take(pos)
        dy *= dy
        dx += dy
        keep = np.flatnonzero(dx < r2)
        found.append((qi.take(keep), order.take(pos.take(keep)), dx.take(keep)))
    if len(found) == 1:
        return found[0]
    if not found:
        return np.zeros(0, np.intp), np.zeros(0, np.intp), np.zeros(0)
    return tuple(np.concatenate(c) for c in zip(*found))
