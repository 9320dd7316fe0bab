"""dzc.detection.neighbours against scipy.spatial.cKDTree (the outside authority it replaces in the detector
and the identification): the same pairs as ``query_pairs``, the same answers as ``query(...,
distance_upper_bound=r)`` and the same neighbours and distances as ``query(..., k, distance_upper_bound=r)``,
ties at exactly ``r`` included, on every path (all pairs tested, one strip, strips, chunked expansion)."""

import subprocess
import sys

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial import cKDTree

from dzc.detection import neighbours as nb


def _ref_pairs(xy, r) -> np.ndarray:
    """cKDTree's pairs as (i < j) rows in lexicographic order."""
    xy = np.asarray(xy, dtype=float).reshape(-1, 2)
    pairs = np.sort(cKDTree(xy).query_pairs(r, output_type="ndarray").reshape(-1, 2), axis=1)
    return pairs[np.lexsort((pairs[:, 1], pairs[:, 0]))]


def _ref_any(points, queries, r) -> np.ndarray:
    points = np.asarray(points, dtype=float).reshape(-1, 2)
    queries = np.asarray(queries, dtype=float).reshape(-1, 2)
    if len(points) == 0:
        return np.zeros(len(queries), dtype=bool)
    return np.isfinite(cKDTree(points).query(queries, distance_upper_bound=r)[0])


def _ref_between(points, queries, r):
    """cKDTree's neighbours strictly within ``r`` of each query, all of them: (query, point, distance)
    ordered by query and point."""
    points = np.asarray(points, dtype=float).reshape(-1, 2)
    queries = np.asarray(queries, dtype=float).reshape(-1, 2)
    empty = np.zeros(0, np.intp), np.zeros(0, np.intp), np.zeros(0)
    if len(points) == 0 or len(queries) == 0:
        return empty
    tree = cKDTree(points)
    # (k: enough for all; the ball's count is inclusive, a superset of the strict bound's)
    ball = 0 if np.isnan(r) else tree.query_ball_point(queries, abs(r), return_length=True)
    k = int(np.max(ball, initial=0))
    if k == 0:
        return empty
    dist, idx = tree.query(queries, k=k, distance_upper_bound=r)
    dist, idx = dist.reshape(len(queries), k), idx.reshape(len(queries), k)
    q, j = np.nonzero(np.isfinite(dist))
    order = np.lexsort((idx[q, j], q))
    return q[order], idx[q, j][order], dist[q, j][order]


def _check_between(points, queries, r):
    qi, pi, d2 = nb.pairs_between(points, queries, r)
    assert qi.dtype == np.intp and pi.dtype == np.intp and d2.dtype == np.float64
    assert np.all(np.diff(qi) >= 0)  # by ascending query
    order = np.lexsort((pi, qi))
    want_q, want_p, want_d = _ref_between(points, queries, r)
    np.testing.assert_array_equal(qi[order], want_q)
    np.testing.assert_array_equal(pi[order], want_p)
    # the tree's distances are the square roots of these, bit for bit
    assert np.sqrt(d2[order]).tobytes() == want_d.tobytes()


#: Every path: all pairs tested (default for small n), one strip, strips, and a tiny chunk size.
PATHS = {
    "default": {},
    "sweep": {"_BRUTE_PAIRS_MAX_N": 0, "_BRUTE_QUERY_MAX": 0},
    "strips": {"_BRUTE_PAIRS_MAX_N": 0, "_BRUTE_QUERY_MAX": 0, "_FLAT_CANDIDATES": 0.0},
    "chunked": {"_BRUTE_PAIRS_MAX_N": 0, "_BRUTE_QUERY_MAX": 0, "_FLAT_CANDIDATES": 0.0, "_CHUNK": 5},
    "flat-chunked": {"_BRUTE_PAIRS_MAX_N": 0, "_BRUTE_QUERY_MAX": 0, "_FLAT_CANDIDATES": 1e9, "_CHUNK": 3},
}


@pytest.fixture(params=sorted(PATHS))
def path(request, monkeypatch):
    for name, value in PATHS[request.param].items():
        monkeypatch.setattr(nb, name, value)
    return request.param


def _check(xy, r, queries=None):
    got = nb.pairs_within(xy, r)
    assert got.dtype == np.intp and got.ndim == 2 and got.shape[1] == 2
    assert np.all(got[:, 0] < got[:, 1])
    # the same pairs, each once (in any order)
    np.testing.assert_array_equal(got[np.lexsort((got[:, 1], got[:, 0]))], _ref_pairs(xy, r))
    if queries is not None:
        near = nb.any_within(xy, queries, r)
        assert near.dtype == bool
        np.testing.assert_array_equal(near, _ref_any(xy, queries, r))
        _check_between(xy, queries, r)


def _layouts(rng, n):
    yield "uniform", rng.uniform(0, 100, (n, 2))
    yield "clustered", np.concatenate([rng.normal(c, 0.7, (n // 4 + 1, 2)) for c in rng.uniform(0, 100, (4, 2))])[:n]
    yield "duplicates", np.repeat(rng.uniform(0, 20, (max(n // 5, 1), 2)), 5, axis=0)[:n]
    t = rng.uniform(0, 60, n)
    yield "collinear", np.column_stack([t, 0.5 * t + 3.0])
    yield "vertical", np.column_stack([np.full(n, 7.0), t])
    yield "integer grid", rng.integers(0, 15, (n, 2)).astype(float)
    yield "fine grid", rng.integers(0, 12, (n, 2)) * 0.5


@pytest.mark.parametrize("n", [0, 1, 2, 3, 17, 150, 500])
def test_layouts_and_radii_match_ckdtree(path, n):
    rng = np.random.default_rng(n)
    for _, xy in _layouts(rng, n):
        queries = np.concatenate([xy[:6] + rng.normal(0, 1.0, (min(n, 6), 2)), rng.uniform(-10, 110, (9, 2)), xy[:4]])
        for r in (0.0, 0.5, 1.0, 1.5, 2.0, 3.0, 5.0, 2.0 * 1.73, 250.0, 1e300, np.inf, -2.0, np.nan):
            _check(xy, r, queries)


def test_integer_ties_at_exactly_r_are_pairs_and_not_within_the_upper_bound(path):
    # 3-4-5 triangles, axis neighbours and diagonals on an integer grid: distances exactly r
    g = np.array([(i, j) for i in range(25) for j in range(25)], dtype=np.int64)
    for r in (1, 2, 5, 5.0, 10, np.sqrt(2.0), np.sqrt(8.0), 1.5):
        _check(g, r, g + np.array([3, 4]))
    assert [0, 1] in nb.pairs_within(np.array([[0, 0], [3, 4]]), 5.0).tolist()
    assert not nb.any_within(np.array([[0, 0]]), np.array([[3, 4]]), 5.0)[0]  # strict, as cKDTree's bound
    assert nb.any_within(np.array([[0, 0]]), np.array([[3, 4]]), np.nextafter(5.0, 6.0))[0]
    assert nb.pairs_between(np.array([[0, 0]]), np.array([[3, 4]]), 5.0)[0].size == 0
    assert nb.pairs_between(np.array([[0, 0]]), np.array([[3, 4]]), np.nextafter(5.0, 6.0))[2].tolist() == [25.0]


def test_float_ties_follow_the_squared_distance_as_ckdtree_does(path):
    # pairs r apart give or take a few units in the last place: where d <= r and d*d <= r*r disagree,
    # the answer must be cKDTree's (which compares dx*dx + dy*dy with r*r)
    rng = np.random.default_rng(5)
    for r in (1.0, 1.5, 2.0, 3.0, 2.0 * 1.7321, 0.7):
        base = rng.uniform(0, 200, (300, 2))
        ang = rng.uniform(0, 2 * np.pi, 300)
        other = base + r * np.column_stack([np.cos(ang), np.sin(ang)])
        other += rng.integers(-3, 4, other.shape) * np.spacing(other)
        _check(np.concatenate([base, other]), r, other)


def test_pairs_exactly_r_apart_in_x_survive_the_rounding_of_the_sort_keys(path):
    # x_b = fl(x_a + r) on one row: the sort keys (strip * width + x) round x_a and x_b apart by
    # other amounts than r; the windows' slack must keep every such pair a candidate
    rng = np.random.default_rng(8)
    for r in (0.1, 1.0, 1.5, 3.7):
        xa = rng.uniform(0, 2048, 1500)
        ya = rng.uniform(0, 2048, 1500)
        xy = np.concatenate([np.column_stack([xa, ya]), np.column_stack([xa + r, ya])])
        _check(xy, r, np.column_stack([xa + r, ya + 0.0]))


def test_large_n_and_huge_radius(path):
    rng = np.random.default_rng(11)
    xy = rng.uniform(0, 2048, (5000, 2))
    _check(xy, 20.0, rng.uniform(0, 2048, (50, 2)))
    _check(rng.uniform(0, 30, (400, 2)), 1e6)  # every pair
    assert nb.pairs_within(rng.uniform(0, 30, (400, 2)), np.inf).shape == (400 * 399 // 2, 2)


def test_identical_points_are_pairs_at_radius_zero(path):
    xy = np.zeros((200, 2)) + 3.25
    assert nb.pairs_within(xy, 0.0).shape == (200 * 199 // 2, 2)
    _check(xy, 0.0)
    assert not nb.any_within(xy, xy[:3], 0.0).any()  # nothing is strictly within 0


def test_far_coordinates_and_tiny_radii_keep_exact_answers(path):
    rng = np.random.default_rng(3)
    for offset in (0.0, -1e4, 1e6, 3e9):
        xy = offset + np.round(rng.uniform(0, 50, (300, 2)), 1)
        for r in (0.0, 1e-12, 0.1, 1.0):
            _check(xy, r, xy[:20] + 0.05)


def test_shapes_and_non_finite_input():
    assert nb.pairs_within(np.zeros((0, 2)), 1.0).shape == (0, 2)
    assert nb.pairs_within([], 1.0).shape == (0, 2)
    assert nb.any_within(np.zeros((0, 2)), np.zeros((3, 2)), 1.0).tolist() == [False] * 3
    assert nb.any_within(np.zeros((3, 2)), np.zeros((0, 2)), 1.0).shape == (0,)
    for bad in (np.array([[0.0, np.nan], [1.0, 1.0]]), np.array([[np.inf, 0.0], [1.0, 1.0]])):
        with pytest.raises(ValueError, match="finite"):  # as cKDTree
            nb.pairs_within(bad, 1.0)
        with pytest.raises(ValueError, match="finite"):
            nb.any_within(bad, np.zeros((1, 2)), 1.0)
        with pytest.raises(ValueError, match="finite"):
            nb.pairs_between(np.zeros((1, 2)), bad, 1.0)
    assert [a.shape for a in nb.pairs_between(np.zeros((0, 2)), np.zeros((3, 2)), 1.0)] == [(0,)] * 3
    assert [a.shape for a in nb.pairs_between(np.zeros((3, 2)), np.zeros((0, 2)), 1.0)] == [(0,)] * 3
    with pytest.raises(ValueError, match="shape"):
        nb.pairs_within(np.zeros((4, 3)), 1.0)


_coord = st.one_of(st.integers(-20, 20).map(float), st.floats(-30, 30, allow_nan=False, allow_infinity=False))


@settings(max_examples=150)
@given(xy=st.lists(st.tuples(_coord, _coord), max_size=60), r=st.one_of(st.sampled_from([0.0, 1.0, 1.5, 2.0, 5.0]),
       st.floats(0, 50)), brute=st.booleans(), flat=st.sampled_from([0.0, 4.0, 1e9]))
def test_random_point_sets_match_ckdtree(xy, r, brute, flat):
    old = nb._BRUTE_PAIRS_MAX_N, nb._BRUTE_QUERY_MAX, nb._FLAT_CANDIDATES
    nb._BRUTE_PAIRS_MAX_N, nb._BRUTE_QUERY_MAX, nb._FLAT_CANDIDATES = (128, 1 << 12, flat) if brute else (0, 0, flat)
    try:
        pts = np.array(xy, dtype=float).reshape(-1, 2)
        _check(pts, r, np.concatenate([pts[:5] + 0.5, [[0.0, 0.0], [3.0, 4.0]]]))
    finally:
        nb._BRUTE_PAIRS_MAX_N, nb._BRUTE_QUERY_MAX, nb._FLAT_CANDIDATES = old


def test_the_detector_imports_no_scipy_spatial():
    code = "import sys, dzc.detection.detect; print(sorted(m for m in sys.modules if m.startswith('scipy.spatial')))"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]"
