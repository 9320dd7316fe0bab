"""The fast paths of detection give what the plain formulas give (issue 14: same stars as before).

Each shortcut is checked against an independent way of computing the same thing: the blockwise
2x2 binning against a reshape-and-sum, the gather form of the bilinear mesh map against the product
of the interpolation matrices, the batched trail-length scan against fitting the models one by one,
and the per-thread scratch buffers against fresh arrays (no state carried from frame to frame).
Pixel convention: 0-based, (0, 0) is the centre of the first pixel, x = column, y = row.
"""

from dataclasses import replace

import numpy as np
import pytest

from dzc.detection import detect_stars
from dzc.detection import trail as trail_mod
from dzc.detection.background import bilinear_map, bin2x2, interpolation_matrix

from psf_families import family, render_stamp


def _add_star(image, fam, xy, flux_adu, trail_px=(0.0, 0.0)):
    """Add a star of the family's profile (tests/psf_families, its own oversampled renderer)."""
    stamp, x0, y0 = render_stamp(fam, float(xy[0]), float(xy[1]), np.asarray(trail_px, float))
    n = stamp.shape[0]
    ys, xs = slice(max(y0, 0), min(y0 + n, image.shape[0])), slice(max(x0, 0), min(x0 + n, image.shape[1]))
    image[ys, xs] += flux_adu * stamp[ys.start - y0 : ys.stop - y0, xs.start - x0 : xs.stop - x0]


@pytest.mark.parametrize("shape", [(64, 64), (67, 131), (8, 9), (2, 3), (130, 40)])
@pytest.mark.parametrize("dtype", [np.float32, np.uint16, np.float64])
def test_blockwise_binning_is_the_sum_of_each_2x2_block(shape, dtype):
    rng = np.random.default_rng(7)
    image = (rng.random(shape) * 5000).astype(dtype)
    h2, w2 = shape[0] // 2, shape[1] // 2
    blocks = image[: 2 * h2, : 2 * w2].astype(float).reshape(h2, 2, w2, 2).sum(axis=(1, 3))
    binned = bin2x2(image)
    assert binned.dtype == np.float32 and binned.shape == (h2, w2)
    np.testing.assert_allclose(binned, blocks, rtol=3e-7, atol=1e-3)  # float32 sums of 4 values
    out = np.full((h2, w2), -1.0, dtype=np.float32)
    assert bin2x2(image, out=out) is out
    np.testing.assert_array_equal(out, binned)


@pytest.mark.parametrize("mesh_shape", [(1, 1), (1, 4), (5, 1), (3, 7), (32, 32)])
def test_bilinear_map_equals_the_interpolation_matrix_products(mesh_shape):
    rng = np.random.default_rng(11)
    mesh = rng.normal(100.0, 10.0, mesh_shape)
    cv = np.arange(mesh_shape[0]) * 64 + 31.5
    cu = np.arange(mesh_shape[1]) * 48 + 23.5
    yv = np.arange(-2.0, mesh_shape[0] * 64 + 3, 2.5)  # beyond the outer centres too
    xu = np.arange(0.0, mesh_shape[1] * 48, 3.0)
    expected = interpolation_matrix(yv, cv) @ mesh @ interpolation_matrix(xu, cu).T
    np.testing.assert_allclose(bilinear_map(mesh, yv, cv, xu, cu), expected, rtol=1e-12, atol=1e-9)


def test_batched_trail_scan_equals_fitting_each_model_alone():
    """chi^2 of every scanned trail length and elliptical core, all fitted in two batches, against a
    loop of single-model fits (trailed Gaussian stars rendered by tests/psf_families)."""
    fam = replace(family("trail-20"), halo_star=False, hot_pixels=0, cosmic_rays=0)
    rng = np.random.default_rng(5)
    size, n = 41, 6
    rows = []
    for _ in range(n):
        xy_true = np.array([20.0, 20.0]) + rng.uniform(-0.5, 0.5, 2)
        stamp = np.zeros((size, size))
        _add_star(stamp, fam, xy_true, 2e5, trail_px=(12.0, 0.0))
        stamp += rng.normal(0.0, 5.0, stamp.shape)
        rows.append((stamp.ravel(), xy_true))
    d = np.stack([r[0] for r in rows])
    gy, gx = np.mgrid[0:size, 0:size]
    xs = np.broadcast_to(gx.ravel().astype(float), d.shape).copy()
    ys = np.broadcast_to(gy.ravel().astype(float), d.shape).copy()
    wt = np.ones_like(d)
    xy0 = np.stack([r[1] for r in rows]) + 0.3
    core, theta = 1.0, 0.0
    lengths, alongs = trail_mod.LENGTH_GRID * 12.0, trail_mod.ALONG_GRID * 3.6
    batched = trail_mod._scan_chi2(core, theta, lengths, alongs, (d, xs, ys, wt, xy0))
    models = [trail_mod.TrailModel(core, float(L), theta) for L in lengths]
    models += [trail_mod.TrailModel(core, 0.0, theta, float(a)) for a in alongs]
    alone = [trail_mod.fit_trails(d, xs, ys, wt, xy0, m, trail_mod.SCAN_ITERATIONS)[3].sum() for m in models]
    np.testing.assert_allclose(batched, alone, rtol=1e-10)
    assert int(np.argmin(batched[: len(lengths)])) == int(np.argmin(alone[: len(lengths)]))


def test_scratch_buffers_carry_nothing_from_frame_to_frame():
    """Detections of a frame are the same before and after another frame of the same shape went
    through the same thread's buffers."""
    fam = replace(family("gauss-1.7"), hot_pixels=0, cosmic_rays=0, halo_star=False)
    rng = np.random.default_rng(3)

    def frame():
        img = rng.normal(300.0, 8.0, (256, 256)).astype(np.float32)
        for xy in rng.uniform(20, 236, (12, 2)):
            _add_star(img, fam, xy, 3e4)
        return img

    a, b = frame(), frame()
    first = detect_stars(a)
    detect_stars(b)
    again = detect_stars(a)
    assert len(first) >= 10
    np.testing.assert_array_equal(first.xy_px, again.xy_px)
    np.testing.assert_array_equal(first.flux, again.flux)
