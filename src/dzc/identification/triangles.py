"""Star triangles and their index (seed eqs. 3-5).

A triangle is described by its three side lengths sorted ascending; vertex k
is the one opposite side k, so two triangles matched by their sides also match
vertex by vertex. Catalog triangles are indexed by the logarithms of their
sides: a focal length off by a fraction ``df`` shifts all three by
``log(1 + df)``, and a centroid error ``eps`` moves each by at most
``eps / side``, so one Chebyshev ball per observed triangle finds every
candidate that can satisfy eq. 5. The search runs in shape space (side ratios,
which the scale does not change): two sorted-array look-ups
(``np.searchsorted``), then one vectorised test of all three sides; no
per-triangle Python work (a k-d tree query returned one Python list per
observed triangle, the single largest cost of identifying a frame).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import lru_cache

import numpy as np

from .transform import frozen_instance


@lru_cache(maxsize=64)
def triple_indices(n: int) -> np.ndarray:
    """All index triples i < j < k of ``n`` points, (C(n, 3), 3)."""
    if n < 3:
        return np.empty((0, 3), np.intp)
    i, j = np.triu_indices(n, 1)  # the pairs i < j in lexicographic order, then k from j + 1 to n - 1
    count = n - 1 - j
    k = np.arange(count.sum()) - np.repeat(np.cumsum(count) - count, count) + np.repeat(j, count) + 1
    return np.stack([np.repeat(i, count), np.repeat(j, count), k], axis=1).astype(np.intp)


@lru_cache(maxsize=64)
def _side_indices(n: int) -> np.ndarray:
    """(3, C(n, 3)) indices into the flattened n x n distance matrix of the sides opposite vertices i, j, k."""
    i, j, k = triple_indices(n).T
    return np.stack([j * n + k, i * n + k, i * n + j])


@dataclass(frozen=True)
class Triangles:
    """Triangles of a point set.

    Attributes
    ----------
    sides : (T, 3) sorted side lengths (same unit as the points)
    vertices : (T, 3) point indices; vertex k is opposite ``sides[:, k]``
    """

    sides: np.ndarray
    vertices: np.ndarray

    def __len__(self) -> int:
        return len(self.sides)


#: the stable ascending order of the sides (a, b, c) opposite a triple's vertices i, j, k, by the code
#: ``4 (a > b) + 2 (b > c) + (a > c)`` (codes 1 and 6 cannot occur): what a stable sort of the sides gives
_STABLE_ORDER = np.array([[0, 1, 2], [0, 1, 2], [0, 2, 1], [2, 0, 1], [1, 0, 2], [1, 2, 0], [2, 1, 0], [2, 1, 0]],
                         np.intp)


@dataclass(frozen=True)
class TriangleSides:
    """Triangles of a point set, their vertices put in side order only where asked (:meth:`vertices`).

    Sorting the sides alone is a few ``minimum``/``maximum`` calls; carrying the vertices along is a
    dozen ``where`` calls over every triangle, while a frame needs them for a hundred candidates.

    Attributes
    ----------
    sides : (T, 3) sorted side lengths
    triples : (T, 3) point indices i < j < k
    opposite : (3, T) the sides opposite i, j and k
    log_sides : (T, 3) ``log(sides)`` (the logarithms of the point distances, sorted the same way:
        a twentieth of the logarithms), or None when not asked for
    excluded : rows of the triangles outside the side range, left in the arrays (:func:`triangle_sides`
        with ``compact=False``: no copies of the others), or None; not counted by ``len``, and never
        a candidate of a :class:`TriangleIndex` (which gives them no shape)
    positive : ``sides[:, 0].min() > 0`` (no zero side: every triangle has a shape) when known, else None
        (:func:`triangle_sides` tests it; the index and its search need not test it again)
    """

    sides: np.ndarray
    triples: np.ndarray
    opposite: np.ndarray
    log_sides: np.ndarray | None = None
    excluded: np.ndarray | None = None
    positive: bool | None = None

    def __len__(self) -> int:
        return len(self.sides) - (0 if self.excluded is None else len(self.excluded))

    def vertices(self, rows: np.ndarray | None = None) -> np.ndarray:
        """(len(rows), 3) point indices of triangles ``rows`` (all by default), vertex k opposite
        ``sides[:, k]`` (ties in the order of the triple, as a stable sort leaves them)."""
        if rows is None:
            return _in_side_order(self.opposite, self.triples)
        return _in_side_order(self.opposite.take(rows, axis=1), self.triples.take(rows, axis=0))

    def triangles(self) -> Triangles:
        if self.excluded is not None and len(self.excluded):
            keep = np.ones(len(self.sides), bool)
            keep[self.excluded] = False
            keep = keep.nonzero()[0]
            return Triangles(self.sides.take(keep, axis=0), self.vertices(keep))
        return Triangles(self.sides, self.vertices())


def paired_vertices(first: TriangleSides, first_rows: np.ndarray, second: TriangleSides,
                    second_rows: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(first.vertices(first_rows), second.vertices(second_rows))`` in one pass over both (the
    observed and catalog triangles of the candidate pairs): the same numbers, in half the calls."""
    k = len(first_rows)
    vertices = _in_side_order(
        np.concatenate((first.opposite.take(first_rows, axis=1), second.opposite.take(second_rows, axis=1)), axis=1),
        np.concatenate((first.triples.take(first_rows, axis=0), second.triples.take(second_rows, axis=0))))
    return vertices[:k], vertices[k:]


def _in_side_order(opposite: np.ndarray, triples: np.ndarray) -> np.ndarray:
    """The (n, 3) point indices of ``triples`` reordered so that vertex k is opposite side k (the
    ``opposite`` (3, n) sides of each), ties in the order of the triple, as a stable sort leaves them."""
    a, b, c = opposite
    order = _STABLE_ORDER.take((a > b) * 4 + (b > c) * 2 + (a > c), axis=0)
    order += _row_offsets(len(triples))  # (take_along_axis, without its Python layers)
    return triples.take(order)


@lru_cache(maxsize=64)
def _row_offsets(n: int) -> np.ndarray:
    """``3 * arange(n)[:, None]`` (read-only, kept): the flat offsets of the rows of an (n, 3) array."""
    offsets = 3 * np.arange(n)[:, None]
    offsets.flags.writeable = False
    return offsets


def _sorted3(a: np.ndarray, b: np.ndarray, c: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(sides, (shortest, longest))``: the three values of each column sorted, (T, 3).

    ``sides`` is the transpose of a C-ordered (3, T) array: each sorted side is written as one
    contiguous row (writing the strided columns of a C-ordered (T, 3) array costs half as much
    again); :func:`_side_rows` reads rows of triangles back along that layout."""
    lo, hi = np.minimum(a, b), np.maximum(a, b)
    out = np.empty((3, len(a)))
    shortest, longest = np.minimum(lo, c, out=out[0]), np.maximum(hi, c, out=out[2])
    np.maximum(lo, np.minimum(hi, c), out=out[1])
    return out.T, (shortest, longest)


def _side_rows(sides: np.ndarray, rows: np.ndarray) -> np.ndarray:
    """``sides[rows].T``, (3, len(rows)), of a (T, 3) array of sides: one take along the contiguous
    axis of :func:`_sorted3`'s layout (a row take of that transposed array costs several times more)."""
    return sides.T.take(rows, axis=1)


#: up to this many points :func:`triangle_sides` takes the logarithms of the sides (3 C(n, 3) of them),
#: beyond, of the n^2 distances (fewer)
FEW_POINTS_FOR_SIDE_LOGS = 16


def triangle_sides(xy: np.ndarray, min_side: float, max_side: float, logs: bool = False,
                   compact: bool = True) -> TriangleSides:
    """All triangles of the points whose sides lie within [min_side, max_side] (:func:`build_triangles`
    with the vertex order deferred); ``logs``: with :attr:`TriangleSides.log_sides`. Without
    ``compact`` the others stay in the arrays, listed in :attr:`TriangleSides.excluded` (an index's
    catalog triangles: four takes of every triangle saved, the same candidates)."""
    xy = np.asarray(xy, float)
    tri = triple_indices(len(xy))
    if len(tri) == 0:
        return TriangleSides(np.empty((0, 3)), np.empty((0, 3), np.intp), np.empty((3, 0)),
                             np.empty((0, 3)) if logs else None)
    # per coordinate (a broadcast over a short last axis and einsum cost several times more; the same
    # numbers: dx^2 + dy^2)
    x, y = xy[:, 0], xy[:, 1]
    dist = x[:, None] - x
    dy = y[:, None] - y
    dist *= dist
    dy *= dy
    dist += dy
    dist = np.sqrt(dist, out=dist).ravel()
    # side opposite vertex i is j-k, opposite j is i-k, opposite k is i-j
    index = _side_indices(len(xy))
    opposite = dist.take(index)
    sides, (shortest, longest) = _sorted3(*opposite)
    inside = (shortest >= min_side) & (longest <= max_side)
    # (often all: the takes cost more than the test; a count, all() without its Python layer)
    keep = None if np.count_nonzero(inside) == len(inside) else inside.nonzero()[0]
    excluded = None
    if keep is not None and not compact:
        keep, excluded = None, (~inside).nonzero()[0]
    log_sides = None
    if logs and len(xy) <= FEW_POINTS_FOR_SIDE_LOGS:
        # few points (a frame's brightest detections): the logarithms of the sorted sides themselves,
        # one call instead of a take and a sort (the same numbers: log is monotonic, so the sorted
        # logarithms of the distances are the logarithms of the sorted sides)
        if keep is not None:
            sides, tri, opposite = _side_rows(sides, keep).T, tri.take(keep, axis=0), opposite.take(keep, axis=1)
        if not len(sides):
            return TriangleSides(sides, tri, opposite, np.log(sides), excluded)
        s0 = sides[:, 0]
        # every triangle left passed shortest >= min_side: positive when that is (a frame's, compact); else
        # the smallest side by argmin (the reduction's value, cheaper than min())
        if (excluded is None and min_side > 0) or s0[s0.argmin()] > 0:
            return _sides(sides, tri, opposite, np.log(sides), excluded, True)
        with np.errstate(divide="ignore"):  # a zero side (coincident points): log -inf
            return _sides(sides, tri, opposite, np.log(sides), excluded, False)
    if logs:
        with np.errstate(divide="ignore"):  # the zero diagonal; a zero side (coincident points): log -inf
            log_dist = np.log(dist)
        # log is monotonic: the sorted logarithms of the distances are those of the sorted sides
        log_sides = _sorted3(*log_dist.take(index))[0]
    if keep is None:
        return TriangleSides(sides, tri, opposite, log_sides, excluded)
    return TriangleSides(_side_rows(sides, keep).T, tri.take(keep, axis=0), opposite.take(keep, axis=1),
                         None if log_sides is None else _side_rows(log_sides, keep).T)


def _sides(sides, triples, opposite, log_sides, excluded, positive) -> TriangleSides:
    """``TriangleSides(...)`` given every field (:func:`dzc.identification.transform.frozen_instance`: two a frame)."""
    return frozen_instance(TriangleSides, sides=sides, triples=triples, opposite=opposite, log_sides=log_sides,
                           excluded=excluded, positive=positive)


def build_triangles(xy: np.ndarray, min_side: float, max_side: float) -> Triangles:
    """All triangles of the points whose sides lie within [min_side, max_side]."""
    return triangle_sides(xy, min_side, max_side).triangles()


#: the key of :meth:`TriangleIndex.candidates`: bin of one shape coordinate times this plus the other
#: (both are logs of side ratios, in [-40, 0] for any lengths a double can hold: bins never overlap)
_KEY_STRIDE = 256.0
#: widening of the key ranges (the exact test on all three sides follows)
_KEY_SLACK = 1e-9


@dataclass(frozen=True)
class TriangleIndex:
    """Catalog triangles and the logarithms of their sides (the search space of eq. 5).

    ``shape`` holds each triangle's shape coordinates ``(log s0 - log s2, log s1 - log s2)``, +inf
    for a degenerate one (a zero side) or one :attr:`TriangleSides.excluded` (never in a search range).
    """

    triangles: Triangles | TriangleSides
    log_sides: np.ndarray
    shape: np.ndarray = field(default_factory=lambda: np.empty((2, 0)))

    @classmethod
    def build(cls, triangles: Triangles | TriangleSides) -> "TriangleIndex":
        if not len(triangles):
            return cls(triangles, np.empty((0, 3)))
        log_sides = getattr(triangles, "log_sides", None)
        if log_sides is None:
            with np.errstate(divide="ignore"):  # a zero side (coincident points): log -inf
                log_sides = np.log(triangles.sides)
        positive = getattr(triangles, "positive", None)  # (known: not tested again)
        if positive if positive is not None else triangles.sides[:, 0].min() > 0:
            shape = np.empty((2, len(log_sides)))  # (row by row: np.stack's Python layers cost more)
            longest = log_sides[:, 2]
            np.subtract(log_sides[:, 0], longest, out=shape[0])
            np.subtract(log_sides[:, 1], longest, out=shape[1])
        else:
            with np.errstate(invalid="ignore"):  # -inf - -inf
                shape = np.stack([log_sides[:, 0] - log_sides[:, 2], log_sides[:, 1] - log_sides[:, 2]])
            shape[:, ~(np.isfinite(shape[0]) & np.isfinite(shape[1]))] = np.inf
        excluded = getattr(triangles, "excluded", None)
        if excluded is not None and len(excluded):
            shape[:, excluded] = np.inf  # (left in place: beyond every search range, like a degenerate one)
        return frozen_instance(cls, triangles=triangles, log_sides=log_sides, shape=shape)

    def candidates(self, observed: Triangles | TriangleSides, scale_tolerance: float,
                   eps: float) -> tuple[np.ndarray, np.ndarray]:
        """Pairs (observed, catalog) of triangles satisfying eq. 5 up to a common scale.

        ``scale_tolerance`` is the allowed fractional scale error (focal length),
        ``eps`` the measurement uncertainty of a side (same unit as the sides).
        Returns two index arrays; their length is the number of comparisons made.
        """
        empty = (np.empty(0, np.intp), np.empty(0, np.intp))
        if len(observed) == 0 or len(self.triangles) == 0:
            return empty
        sides, rows, log_obs = observed.sides, None, getattr(observed, "log_sides", None)
        positive = getattr(observed, "positive", None)  # (known: not tested again)
        if not (positive if positive is not None else sides[:, 0].min() > 0):  # a zero side has no shape: no match
            rows = np.flatnonzero(sides[:, 0] > 0)
            sides = sides[rows]
            log_obs = None if log_obs is None else log_obs[rows]
            if len(rows) == 0:
                return empty
        if log_obs is None:
            log_obs = np.log(sides)
        rel = eps / sides[:, 0]
        radius = np.log1p(scale_tolerance) + rel
        spread_max = 2.0 * rel + 1e-12  # (2 eps / s0: the doubling is exact, the same numbers)
        obs_idx, cat_idx = self._near(log_obs, radius, spread_max)
        if len(obs_idx) == 0:
            return empty
        # every log side within the ball (eq. 5's scale range) and, the common scale taken out,
        # the three side ratios agreeing: both tests on the pairs in the shape boxes
        # (``take`` and side-wise maxima: fancy row indexing and reductions along a short axis cost several
        # times more; the pairs' sides as (3, pairs) rows, :func:`_side_rows`)
        diff = np.abs(_side_rows(log_obs, obs_idx) - _side_rows(self.log_sides, cat_idx))
        near = np.maximum(np.maximum(diff[0], diff[1]), diff[2]) <= radius.take(obs_idx)
        r0, r1, r2 = _side_rows(sides, obs_idx) / _side_rows(self.triangles.sides, cat_idx)
        spread = np.maximum(np.maximum(r0, r1), r2) - np.minimum(np.minimum(r0, r1), r2)
        ok = (near & (spread <= spread_max.take(obs_idx))).nonzero()[0]
        obs_idx = obs_idx.take(ok)
        return (obs_idx if rows is None else rows.take(obs_idx)), cat_idx.take(ok)

    def _near(self, log_obs: np.ndarray, radius: np.ndarray, spread_max: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Pairs whose shapes lie close enough to pass the tests of :meth:`candidates`, ordered by
        observed triangle, then by catalog key.

        Side ratios ``rho_k`` (observed / catalog) of at least ``exp(-radius)`` that differ by at most
        ``spread_max`` differ in log by at most ``g = log(1 + spread_max exp(radius))``, so the shapes
        ``(log s0 - log s2, log s1 - log s2)`` lie within ``g`` of each other: a small box, whatever
        the scale tolerance. Catalog triangles are sorted by (bin of the first shape coordinate, the
        second) with bins ``2 median(g)`` wide, so most boxes meet one or two bins; each (triangle, bin)
        is one range of the sorted keys (``searchsorted``).
        """
        cu, cv = self.shape
        ou, ov = log_obs[:, 0] - log_obs[:, 2], log_obs[:, 1] - log_obs[:, 2]
        g = np.log1p(spread_max * np.exp(radius)) + _KEY_SLACK
        width = 2.0 * _median(g) + 4.0 * _KEY_SLACK
        key = np.floor(cu / width) * _KEY_STRIDE + cv  # degenerate triangles: +inf, beyond every range
        order, key = _sorted_keys(key)
        first = np.floor((ou - g) / width)
        n_bins = (np.floor((ou + g) / width) - first).astype(np.intp) + 1
        row = np.arange(len(log_obs)).repeat(n_bins)  # one (observed triangle, bin) per row
        # first bin + k for the k-th row of a triangle: integers in floats, the same numbers in one call fewer
        bins = np.arange(len(row)) - ((n_bins.cumsum() - n_bins) - first).repeat(n_bins)
        mid = ov.take(row) + bins * _KEY_STRIDE
        g_row = g.take(row)
        lo = key.searchsorted(mid - g_row, "left")
        counts = key.searchsorted(mid + g_row, "right") - lo
        total = int(counts.sum())
        if total == 0:
            return np.empty(0, np.intp), np.empty(0, np.intp)
        obs_idx = row.repeat(counts)
        cat_idx = order.take(np.arange(total) + (lo - (counts.cumsum() - counts)).repeat(counts))
        return obs_idx, cat_idx


#: up to this many keys :func:`_sorted_keys` is numpy's argsort (a first tier's 560 triangles; at a second
#: tier's 2024 the two cost about the same), beyond, the integer sort
ARGSORT_MAX_KEYS = 1500
#: the 63 value bits of a float64 seen as an int64: flipped for a negative number, its order as an integer
_VALUE_BITS = np.int64(0x7FFFFFFFFFFFFFFF)


def _sorted_keys(key: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(order, key[order])`` with ``order = key.argsort()``: the same numbers where the finite keys
    differ (their sorting order is unique; the +inf ones, last in any order, lie beyond every search
    range); beyond ``ARGSORT_MAX_KEYS`` keys by a sort of integers instead of an index sort (twice
    cheaper at 40 000 keys; up to a thousand or so numpy's vectorised argsort is the cheaper).

    Each key's order-preserving int64 image carries its index in its lowest ``bits``; the keys in
    that order are checked to rise strictly up to the +inf ones, and where two finite keys are equal
    or closer than the dropped bits resolve (a few 1e-12 relative), the argsort itself is taken.
    """
    n = len(key)
    if n <= ARGSORT_MAX_KEYS:
        order = key.argsort()
        return order, key.take(order)
    bits = max(1, (n - 1).bit_length())
    packed = key.view(np.int64)
    packed = packed ^ ((packed >> 63) & _VALUE_BITS)  # (IEEE order read as integers: negatives mirrored)
    packed >>= bits
    packed <<= bits
    packed |= np.arange(n)
    packed.sort()
    order = packed & ((1 << bits) - 1)
    sorted_key = key.take(order)
    flat = (sorted_key[1:] <= sorted_key[:-1]).nonzero()[0]
    if len(flat) and not (sorted_key.take(flat) == np.inf).all():
        order = key.argsort()
        sorted_key = key.take(order)
    return order, sorted_key


#: up to this many values :func:`_median` sorts a copy (a first tier's 120 triangles: half the cost of a
#: partition), beyond, one partition
MEDIAN_SORT_MAX = 600


def _median(x: np.ndarray) -> float:
    """``np.median`` of a 1-D array by a sort of a copy or one partition (its general machinery costs
    several times more); the same middle values either way, averaged in Python floats."""
    n = len(x)
    k = n // 2
    if n <= MEDIAN_SORT_MAX:
        s = x.copy()
        s.sort()
        if n % 2:
            return float(s[k])
        lo, hi = s[k - 1:k + 1].tolist()
        return (lo + hi) / 2.0
    if n % 2:
        return float(np.partition(x, k)[k])
    part = np.partition(x, (k - 1, k))
    return float((part[k - 1] + part[k]) / 2.0)
