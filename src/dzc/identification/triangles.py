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

from dataclasses import dataclass
from functools import lru_cache
from itertools import combinations

import numpy as np


@lru_cache(maxsize=64)
def triple_indices(n: int) -> np.ndarray:
    """All index triples i < j < k of ``n`` points, (C(n, 3), 3)."""
    if n < 3:
        return np.empty((0, 3), np.intp)
    return np.array(list(combinations(range(n), 3)), dtype=np.intp)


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


def _exchange(a, b, va, vb):
    """One compare-exchange of a sorting network: (min, max) of the sides, their vertices alongside."""
    swap = a > b
    return np.where(swap, b, a), np.where(swap, a, b), np.where(swap, vb, va), np.where(swap, va, vb)


def build_triangles(xy: np.ndarray, min_side: float, max_side: float) -> Triangles:
    """All triangles of the points whose sides lie within [min_side, max_side]."""
    xy = np.asarray(xy, float)
    tri = triple_indices(len(xy))
    if len(tri) == 0:
        return Triangles(np.empty((0, 3)), np.empty((0, 3), np.intp))
    d = xy[:, None, :] - xy[None, :, :]
    dist = np.sqrt(np.einsum("ijk,ijk->ij", d, d)).ravel()
    # side opposite vertex i is j-k, opposite j is i-k, opposite k is i-j
    a, b, c = dist[_side_indices(len(xy))]
    keep = np.flatnonzero((np.minimum(np.minimum(a, b), c) >= min_side)
                          & (np.maximum(np.maximum(a, b), c) <= max_side))
    a, b, c = a[keep], b[keep], c[keep]
    va, vb, vc = tri[keep].T
    # three compare-exchanges sort the sides (stable, as the argsort they replace)
    a, b, va, vb = _exchange(a, b, va, vb)
    b, c, vb, vc = _exchange(b, c, vb, vc)
    a, b, va, vb = _exchange(a, b, va, vb)
    return Triangles(np.column_stack([a, b, c]), np.column_stack([va, vb, vc]))


#: the key of :meth:`TriangleIndex.candidates`: bin of one shape coordinate times this plus the other
#: (both are logs of side ratios, in [-40, 0] for any lengths a double can hold: bins never overlap)
_KEY_STRIDE = 256.0
#: widening of the key ranges (the exact test on all three sides follows)
_KEY_SLACK = 1e-9


@dataclass(frozen=True)
class TriangleIndex:
    """Catalog triangles and the logarithms of their sides (the search space of eq. 5)."""

    triangles: Triangles
    log_sides: np.ndarray

    @classmethod
    def build(cls, triangles: Triangles) -> "TriangleIndex":
        if not len(triangles):
            return cls(triangles, np.empty((0, 3)))
        with np.errstate(divide="ignore"):  # a zero side (coincident points): log -inf, never matched
            return cls(triangles, np.log(triangles.sides))

    def candidates(self, observed: Triangles, scale_tolerance: float, eps: float) -> tuple[np.ndarray, np.ndarray]:
        """Pairs (observed, catalog) of triangles satisfying eq. 5 up to a common scale.

        ``scale_tolerance`` is the allowed fractional scale error (focal length),
        ``eps`` the measurement uncertainty of a side (same unit as the sides).
        Returns two index arrays; their length is the number of comparisons made.
        """
        empty = (np.empty(0, np.intp), np.empty(0, np.intp))
        if len(observed) == 0 or len(self.triangles) == 0:
            return empty
        sides, rows = observed.sides, None
        if not sides[:, 0].min() > 0:  # a zero side (coincident points) has no shape: matches nothing
            rows = np.flatnonzero(sides[:, 0] > 0)
            sides = sides[rows]
            if len(rows) == 0:
                return empty
        log_obs = np.log(sides)
        radius = np.log1p(scale_tolerance) + eps / sides[:, 0]
        spread_max = 2.0 * eps / sides[:, 0] + 1e-12
        obs_idx, cat_idx = self._near(log_obs, radius, spread_max)
        if len(obs_idx) == 0:
            return empty
        # eq. 5 with the common scale taken out: the three side ratios must agree
        ratio = sides[obs_idx] / self.triangles.sides[cat_idx]
        spread = ratio.max(axis=1) - ratio.min(axis=1)
        ok = spread <= spread_max[obs_idx]
        return (obs_idx[ok] if rows is None else rows[obs_idx[ok]]), cat_idx[ok]

    def _near(self, log_obs: np.ndarray, radius: np.ndarray, spread_max: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Pairs whose log sides differ by at most ``radius`` (per observed triangle) on every side,
        among those whose shapes can pass the ratio test of :meth:`candidates`.

        Side ratios ``rho_k`` (observed / catalog) of at least ``exp(-radius)`` that differ by at most
        ``spread_max`` differ in log by at most ``g = log(1 + spread_max exp(radius))``, so the shapes
        ``(log s0 - log s2, log s1 - log s2)`` lie within ``g`` of each other: a small box, whatever
        the scale tolerance. Catalog triangles are sorted by (bin of the first shape coordinate, the
        second) with bins ``2 median(g)`` wide, so most boxes meet one or two bins; each (triangle, bin)
        is one range of the sorted keys (``searchsorted``), and the pairs in it are tested exactly.
        """
        cat = self.log_sides
        cu, cv = cat[:, 0] - cat[:, 2], cat[:, 1] - cat[:, 2]
        ou, ov = log_obs[:, 0] - log_obs[:, 2], log_obs[:, 1] - log_obs[:, 2]
        g = np.log1p(spread_max * np.exp(radius)) + _KEY_SLACK
        width = 2.0 * float(np.median(g)) + 4.0 * _KEY_SLACK
        with np.errstate(invalid="ignore"):
            key = np.floor(cu / width) * _KEY_STRIDE + cv
        key[~np.isfinite(key)] = np.inf  # degenerate catalog triangles: beyond every range
        order = np.argsort(key)
        key = key[order]
        first = np.floor((ou - g) / width)
        n_bins = (np.floor((ou + g) / width) - first).astype(np.intp) + 1
        row = np.repeat(np.arange(len(log_obs)), n_bins)  # one (observed triangle, bin) per row
        bins = first[row] + (np.arange(len(row)) - np.repeat(np.cumsum(n_bins) - n_bins, n_bins))
        mid = ov[row] + bins * _KEY_STRIDE
        lo = np.searchsorted(key, mid - g[row], "left")
        counts = np.searchsorted(key, mid + g[row], "right") - lo
        total = int(counts.sum())
        if total == 0:
            return np.empty(0, np.intp), np.empty(0, np.intp)
        obs_idx = np.repeat(row, counts)
        cat_idx = order[np.arange(total) + np.repeat(lo - (np.cumsum(counts) - counts), counts)]
        near = np.abs(log_obs[obs_idx] - cat[cat_idx]).max(axis=1) <= radius[obs_idx]
        return obs_idx[near], cat_idx[near]
