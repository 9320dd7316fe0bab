"""Star triangles and their index (seed eqs. 3-5).

A triangle is described by its three side lengths sorted ascending; vertex k
is the one opposite side k, so two triangles matched by their sides also match
vertex by vertex. Catalog triangles are indexed in a k-d tree over the
logarithms of their sides: a focal length off by a fraction ``df`` shifts all
three by ``log(1 + df)``, and a centroid error ``eps`` moves each by at most
``eps / side``, so one Chebyshev ball per observed triangle finds every
candidate that can satisfy eq. 5.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache
from itertools import combinations

import numpy as np
from scipy.spatial import cKDTree


@lru_cache(maxsize=64)
def triple_indices(n: int) -> np.ndarray:
    """All index triples i < j < k of ``n`` points, (C(n, 3), 3)."""
    if n < 3:
        return np.empty((0, 3), np.intp)
    return np.array(list(combinations(range(n), 3)), dtype=np.intp)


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


def build_triangles(xy: np.ndarray, min_side: float, max_side: float) -> Triangles:
    """All triangles of the points whose sides lie within [min_side, max_side]."""
    xy = np.asarray(xy, float)
    tri = triple_indices(len(xy))
    if len(tri) == 0:
        return Triangles(np.empty((0, 3)), np.empty((0, 3), np.intp))
    dist = np.sqrt(((xy[:, None, :] - xy[None, :, :]) ** 2).sum(-1))
    i, j, k = tri.T
    # side opposite vertex i is j-k, opposite j is i-k, opposite k is i-j
    sides = np.column_stack([dist[j, k], dist[i, k], dist[i, j]])
    keep = (sides.min(axis=1) >= min_side) & (sides.max(axis=1) <= max_side)
    sides, tri = sides[keep], tri[keep]
    order = np.argsort(sides, axis=1)
    return Triangles(np.take_along_axis(sides, order, 1), np.take_along_axis(tri, order, 1))


@dataclass(frozen=True)
class TriangleIndex:
    """k-d tree over log side lengths of catalog triangles."""

    triangles: Triangles
    tree: cKDTree

    @classmethod
    def build(cls, triangles: Triangles) -> "TriangleIndex":
        data = np.log(triangles.sides) if len(triangles) else np.zeros((1, 3)) + 1e9
        # an unbalanced tree builds twice as fast and queries as fast for these sizes
        return cls(triangles, cKDTree(data, leafsize=32, balanced_tree=False, compact_nodes=False))

    def candidates(self, observed: Triangles, scale_tolerance: float, eps: float) -> tuple[np.ndarray, np.ndarray]:
        """Pairs (observed, catalog) of triangles satisfying eq. 5 up to a common scale.

        ``scale_tolerance`` is the allowed fractional scale error (focal length),
        ``eps`` the measurement uncertainty of a side (same unit as the sides).
        Returns two index arrays; their length is the number of comparisons made.
        """
        if len(observed) == 0 or len(self.triangles) == 0:
            return np.empty(0, np.intp), np.empty(0, np.intp)
        log_obs = np.log(observed.sides)
        radius = np.log1p(scale_tolerance) + eps / observed.sides[:, 0]
        hits = self.tree.query_ball_point(log_obs, radius, p=np.inf, return_sorted=False)
        counts = np.fromiter((len(h) for h in hits), dtype=np.intp, count=len(hits))
        if counts.sum() == 0:
            return np.empty(0, np.intp), np.empty(0, np.intp)
        obs_idx = np.repeat(np.arange(len(observed)), counts)
        cat_idx = np.concatenate([np.asarray(h, np.intp) for h in hits if h])
        # eq. 5 with the common scale taken out: the three side ratios must agree
        ratio = observed.sides[obs_idx] / self.triangles.sides[cat_idx]
        spread = ratio.max(axis=1) - ratio.min(axis=1)
        ok = spread <= 2.0 * eps / observed.sides[obs_idx, 0] + 1e-12
        return obs_idx[ok], cat_idx[ok]
