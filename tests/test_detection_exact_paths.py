"""The detector's faster paths give the very values of the ones they replace (issue 14).

Connected components without scipy.sparse.csgraph, the 3x3 median of the background mesh and the
saturated cores without scipy.ndimage, the blocked smoothing and its fused threshold, the row search
of the clipped statistics: each against the scipy call or the whole-image computation it stands for.
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy import ndimage
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components

from dzc.detection import background, segment, shapes


def test_connected_labels_number_components_as_scipy_does():
    rng = np.random.default_rng(0)
    for trial in range(200):
        n = int(rng.integers(1, 200))
        if trial % 4 == 0:  # a long winding path: past the rounds, scipy takes over
            order = rng.permutation(n)
            rows, cols = order[:-1], order[1:]
        else:
            e = int(rng.integers(0, 2 * n))
            rows, cols = rng.integers(0, n, e), rng.integers(0, n, e)
        count, labels = connected_components(coo_matrix((np.ones(rows.size), (rows, cols)), shape=(n, n)), directed=False)
        ours = segment.connected_labels(n, rows, cols)
        assert ours[0] == count
        np.testing.assert_array_equal(ours[1], labels)


def test_connected_component_and_dilation_match_ndimage():
    rng = np.random.default_rng(1)
    eight = np.ones((3, 3), dtype=bool)
    for _ in range(100):
        mask = rng.random((int(rng.integers(1, 30)), int(rng.integers(1, 30)))) < rng.uniform(0.1, 0.7)
        np.testing.assert_array_equal(shapes._dilate3x3(mask), ndimage.binary_dilation(mask, structure=eight))
        labels, _ = ndimage.label(mask, structure=eight)
        for y, x in np.argwhere(mask)[:4]:
            np.testing.assert_array_equal(segment.connected_component(mask, (int(y), int(x))), labels == labels[y, x])


@pytest.mark.parametrize("size", [1, 3, 5])
def test_mesh_median_matches_ndimage(size):
    rng = np.random.default_rng(2)
    for trial in range(50):
        mesh = rng.normal(100.0, 3.0, (int(rng.integers(1, 12)), int(rng.integers(1, 12))))
        if trial % 3 == 0:
            mesh = np.round(mesh)  # ties
        np.testing.assert_array_equal(background._median_window(mesh, size),
                                      ndimage.median_filter(mesh, size=size, mode="nearest"))


def _bisect_rows(s, n_valid, values, right):
    """Per row, the count of the sorted prefix's entries below (at or below) the value: its
    ``searchsorted``, and 0 for a NaN value (no entry compares below NaN)."""
    return np.array([np.count_nonzero(row[:n] <= v if right else row[:n] < v)
                     for row, n, v in zip(s, n_valid, values)], dtype=np.int64)


def test_row_search_is_searchsorted_on_the_finite_prefix():
    rng = np.random.default_rng(3)
    for trial in range(100):
        x = rng.normal(0.0, 10.0, (int(rng.integers(1, 30)), int(rng.integers(1, 60)))).astype(np.float32)
        if trial % 2:
            x = np.round(x)
        u = rng.random(x.shape)
        x[u < 0.05], x[(u > 0.05) & (u < 0.08)], x[(u > 0.08) & (u < 0.1)] = np.nan, np.inf, -np.inf
        s = np.sort(x, axis=1)
        n_valid = np.count_nonzero(np.isfinite(s), axis=1)
        picks = s[np.arange(s.shape[0]), rng.integers(0, s.shape[1], s.shape[0])].astype(float)
        for values in (rng.normal(0.0, 10.0, s.shape[0]), picks, np.full(s.shape[0], np.nan), np.full(s.shape[0], np.inf)):
            for right in (False, True):
                np.testing.assert_array_equal(background._row_search(s, n_valid, values, right),
                                              _bisect_rows(s, n_valid, values, right))


def _smooth_whole(a):
    """The unnormalised [1,2,1] x [1,2,1] smoothing in whole-image passes (the former implementation)."""
    a = np.asarray(a, dtype=np.float32)
    t = np.empty((a.shape[0] + 1, a.shape[1]), dtype=np.float32)
    np.add(a[:-1], a[1:], out=t[1:-1])
    t[0], t[-1] = a[0] * np.float32(2.0), a[-1] * np.float32(2.0)
    v = t[:-1] + t[1:]
    u = np.empty((a.shape[0], a.shape[1] + 1), dtype=np.float32)
    np.add(v[:, :-1], v[:, 1:], out=u[:, 1:-1])
    u[:, 0], u[:, -1] = v[:, 0] * np.float32(2.0), v[:, -1] * np.float32(2.0)
    return u[:, :-1] + u[:, 1:]


@pytest.mark.parametrize("shape", [(2, 2), (3, 7), (31, 5), (32, 33), (33, 40), (100, 64), (130, 96)])
def test_blocked_smoothing_and_fused_threshold_are_the_whole_image_ones(shape):
    rng = np.random.default_rng(4)
    img = rng.normal(100.0, 5.0, shape).astype(np.float32)
    img[rng.integers(0, shape[0], 10), rng.integers(0, shape[1], 10)] += 300.0
    assert segment.smooth121(img, normalise=False).tobytes() == _smooth_whole(img).tobytes()
    if min(shape) < 8:
        return
    mesh = background.estimate_background(img, box_px=16)
    smoothed = segment.smooth121(img, normalise=False)
    for threshold_sigma in (1.0, 3.0):
        expected = segment.label_regions(smoothed, mesh, threshold_sigma)
        above = segment.smooth_and_threshold(img, mesh, threshold_sigma)
        regions = segment.label_regions(img, mesh, threshold_sigma, above=above)
        assert [r.slices for r in regions] == [r.slices for r in expected]
        assert all(np.array_equal(a.mask, b.mask) for a, b in zip(regions, expected))
