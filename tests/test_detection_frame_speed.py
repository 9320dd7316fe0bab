"""The detector's cheaper whole-frame passes give the very values of the ones they replace.

The threshold found from the pair sums of the smoothing (only the pixels beside a high one summed), the
clipped statistics iterating only the boxes still moving, the cached interpolation weights, the
brightest pixels of all regions at once, the binning of integer frames without the finiteness
test: each against the computation it stands for, on frames made to reach its fallbacks too.
"""

from __future__ import annotations

import numpy as np
import pytest

from dzc.detection import background, detect_stars, segment


def _threshold_mask_reference(sm, mesh, thr_mesh, k16):
    """``sm > threshold`` as segment._threshold_mask computed it on its own (frozen here): the block
    thresholds at the blocks' centres, the outer rows and columns compared exactly."""
    hb, wb = sm.shape
    b = segment.THRESHOLD_BLOCK
    if hb % b or wb % b or hb < 2 * b or wb < 2 * b:
        thr = mesh.map_binned(thr_mesh)
        segment._raise_border_threshold(thr, mesh, k16)
        return np.greater(sm, thr)
    thr_c = background.bilinear_map(thr_mesh, np.arange(hb // b) * b + 0.5 * (b - 1), mesh.centres_v,
                                    np.arange(wb // b) * b + 0.5 * (b - 1), mesh.centres_u).astype(np.float32)
    mask = np.greater(sm.reshape(hb // b, b, wb), np.repeat(thr_c, b, axis=1)[:, None, :]).reshape(hb, wb)
    ends_y, ends_x = np.array([0, hb - 1]), np.array([0, wb - 1])
    rows = background.bilinear_map(thr_mesh, ends_y, mesh.centres_v, np.arange(wb), mesh.centres_u)  # (2, wb)
    cols = background.bilinear_map(thr_mesh, np.arange(hb), mesh.centres_v, ends_x, mesh.centres_u)  # (hb, 2)
    extra_rows, extra_cols = segment._border_extras(mesh, hb, wb, k16)
    mask[[0, -1], :] = sm[[0, -1], :] > rows + extra_rows
    mask[1:-1, [0, -1]] = sm[1:-1][:, [0, -1]] > (cols + extra_cols)[1:-1]
    return mask


def _whole_image_above(binned, mesh, threshold_sigma):
    """The flat indices of the fully smoothed image above the threshold (the reference), checking
    segment._threshold_mask (through segment._BorderThresholds) against the frozen reference."""
    sm = segment.smooth121(binned, normalise=False)
    thr_mesh = 16.0 * (mesh.level_binned + threshold_sigma * segment.SMOOTH_NOISE_FACTOR * mesh.sigma_binned)
    k16 = 16.0 * threshold_sigma * segment.SMOOTH_NOISE_FACTOR
    expected = _threshold_mask_reference(sm, mesh, thr_mesh, k16)
    np.testing.assert_array_equal(segment._threshold_mask(sm, mesh, thr_mesh, k16), expected)
    return np.flatnonzero(expected)


def _sky(rng, shape, gradient=0.0, integer=False):
    h, w = shape
    yy, xx = np.mgrid[0:h, 0:w]
    img = 400.0 + gradient * (xx - 0.3 * yy) + rng.normal(0.0, 6.0, shape)
    for _ in range(max(1, h * w // 4000)):  # stars of all brightness, some on the borders
        y, x = rng.integers(0, h), rng.integers(0, w)
        img += rng.uniform(20, 3000) * np.exp(-((yy - y) ** 2 + (xx - x) ** 2) / (2 * rng.uniform(0.8, 3.0) ** 2))
    return np.round(img).astype(np.float32) if integer else img.astype(np.float32)


@pytest.mark.parametrize("shape", [(256, 256), (200, 136), (520, 264), (72, 1000), (8, 8), (12, 20)])
@pytest.mark.parametrize("gradient", [0.0, 0.05, -3.0])
def test_threshold_from_the_vertical_pass_is_the_whole_image_one(shape, gradient, monkeypatch):
    rng = np.random.default_rng(shape[0] * 7 + shape[1])
    sparse = []
    beside = segment._smoothed_beside
    monkeypatch.setattr(segment, "_smoothed_beside", lambda *a: sparse.append(1) or beside(*a))
    for integer in (False, True):
        binned = _sky(rng, shape, gradient, integer)
        mesh = background.estimate_background(binned, box_px=32)
        for threshold_sigma in (0.3, 1.5, 5.0):  # 0.3: most pixels near the threshold (the dense fallback)
            above = segment.smooth_and_threshold(binned, mesh, threshold_sigma)
            np.testing.assert_array_equal(above, _whole_image_above(binned, mesh, threshold_sigma))
            assert above.dtype == np.int64
    if gradient != -3.0 and min(shape) >= 64:  # the sparse path was taken (a steep sky: blocks smoothed whole)
        assert sparse


def test_threshold_from_the_vertical_pass_with_odd_values():
    rng = np.random.default_rng(11)
    binned = _sky(rng, (256, 192), 0.5)
    mesh = background.estimate_background(binned, box_px=32)
    binned[40:43, 0:5] = np.nan  # NaN pixels (never above), a huge one, a negative patch, infinities
    binned[100, 191] = 3e38
    binned[200:210, 50:70] = -1e6
    binned[0, 10] = np.inf
    binned[255, 0] = -np.inf
    binned[130, 0] = np.inf
    with np.errstate(over="ignore", invalid="ignore"):  # the sums of the infinities, as in the reference
        for threshold_sigma in (1.0, 5.0):
            above = segment.smooth_and_threshold(binned, mesh, threshold_sigma)
            np.testing.assert_array_equal(above, _whole_image_above(binned, mesh, threshold_sigma))
        # a mesh with an infinite threshold box: its rows are smoothed whole
        sigma = mesh.sigma_binned.copy()
        sigma[1, 2] = np.inf
        odd = background.BackgroundMesh(mesh.level_binned, sigma, mesh.centres_u, mesh.centres_v, mesh.shape_binned)
        above = segment.smooth_and_threshold(binned, odd, 5.0)
        np.testing.assert_array_equal(above, _whole_image_above(binned, odd, 5.0))


def _horizontal_reference(v):
    """The horizontal [1,2,1] pass on 2-D slices, as it was: (pair sums (h, w + 1), smoothed)."""
    h, w = v.shape
    u = np.empty((h, w + 1), np.float32)
    np.add(v[:, :-1], v[:, 1:], out=u[:, 1:-1])
    np.multiply(v[:, 0], 2.0, out=u[:, 0])
    np.multiply(v[:, -1], 2.0, out=u[:, -1])
    return u, u[:, :-1] + u[:, 1:]


def test_horizontal_pass_on_flattened_rows_and_the_pixels_beside_high_pairs():
    rng = np.random.default_rng(12)
    for _ in range(40):
        h, w = int(rng.integers(1, 6)), int(rng.integers(2, 40))
        v = rng.normal(0, 100, (h, w)).astype(np.float32)
        u_ref, smoothed = _horizontal_reference(v)
        store = np.empty((h, w + 1), np.float32)
        pairs, last = segment._horizontal_pairs(v, store)
        assert pairs.tobytes() == np.ascontiguousarray(u_ref[:, :-1]).tobytes()
        assert last.tobytes() == np.ascontiguousarray(u_ref[:, -1]).tobytes()
        full = v.copy()
        segment._smooth_horizontal(full, np.empty((h, w + 1), np.float32))
        assert full.tobytes() == smoothed.tobytes()
        wide = np.zeros((h, w + 3), np.float32)  # not contiguous: the 2-D slices
        wide[:, :w] = v
        segment._smooth_horizontal(wide[:, :w], np.empty((h, w + 1), np.float32))
        assert np.ascontiguousarray(wide[:, :w]).tobytes() == smoothed.tobytes()
        hot = np.flatnonzero(rng.random(h * w) < 0.3)
        three = np.clip(hot[:, None] + np.arange(-1, 2), 0, h * w - 1)
        cand, sm = segment._smoothed_beside(hot, pairs.reshape(-1)[three], last[hot // w], w)
        y, j = np.divmod(hot, w)
        expect = np.unique(np.concatenate([(y * w + j - 1)[j >= 1], y * w + j]))
        np.testing.assert_array_equal(cand, expect)
        assert sm.tobytes() == smoothed.reshape(-1)[expect].tobytes()


def _clipped_stats_reference(samples, n_iter=5, clip_sigma=3.0):
    """The loop of :func:`background._clipped_stats` over every row each round (as it was)."""
    s = np.sort(samples, axis=1)
    nrow, ncol = s.shape
    rows = np.arange(nrow)
    n_fin = np.count_nonzero(np.isfinite(s), axis=1).astype(np.int64)
    lo, hi = np.zeros(nrow, dtype=np.int64), n_fin.copy()

    def stats(lo, hi):
        n = np.maximum(hi - lo, 1)
        med = s[rows, np.minimum(lo + n // 2, ncol - 1)].astype(float)
        q1, q3 = s[rows, np.minimum(lo + n // 4, ncol - 1)], s[rows, np.minimum(lo + (3 * n) // 4, ncol - 1)]
        return med, ((q3 - q1) * background._IQR_TO_SIGMA).astype(float)

    for _ in range(n_iter):
        med, sig = stats(lo, hi)
        new_lo = background._row_search(s, n_fin, med - clip_sigma * sig, right=False)
        new_hi = background._row_search(s, n_fin, med + clip_sigma * sig, right=True)
        if np.array_equal(new_lo, lo) and np.array_equal(new_hi, hi):
            break
        lo, hi = new_lo, new_hi
    med, sig = stats(lo, hi)
    n = hi - lo
    zero = (sig <= 0) & (n >= background._MIN_SAMPLES)
    for r in np.flatnonzero(zero):
        sig[r] = s[r, lo[r] : hi[r]].astype(float).std()
    bad = n < background._MIN_SAMPLES
    med[bad] = np.nan
    sig[bad] = np.nan
    return med, sig


@pytest.mark.parametrize("n_iter", [1, 2, 5, 12])
def test_clipped_stats_iterating_the_moving_rows_only(n_iter):
    rng = np.random.default_rng(13)
    for trial in range(20):
        nrow, ncol = int(rng.integers(1, 300)), int(rng.integers(1, 300))
        x = rng.normal(50, 4, (nrow, ncol))
        x[rng.random(x.shape) < 0.05] += rng.uniform(10, 500)  # stars: clipped tails that move
        if trial % 3 == 0:
            x = np.round(x)  # ties, and zero IQR rows
            x[: nrow // 4] = 7.0
        if trial % 4 == 1:
            x[rng.random(x.shape) < 0.2] = np.nan
        if trial % 5 == 2:  # infinities (the search's entries can start with -inf)
            x[rng.random(x.shape) < 0.02] = -np.inf
            x[rng.random(x.shape) < 0.02] = np.inf
        x = x.astype(np.float32)
        ours, ref = background._clipped_stats(x, n_iter), _clipped_stats_reference(x, n_iter)
        assert ours[0].tobytes() == ref[0].tobytes() and ours[1].tobytes() == ref[1].tobytes()


def _bilinear_rows_reference(mesh, coord_v, centres_v, coord_u, centres_u):
    """:meth:`background.BilinearRows.of` as it was (every column, nothing kept): its slab of all rows."""
    iy, fy = background._interpolation_weights(coord_v, centres_v)
    ix, fx = background._interpolation_weights(coord_u, centres_u)
    m = np.asarray(mesh, dtype=float)
    iy1, ix1 = np.minimum(iy + 1, m.shape[0] - 1), np.minimum(ix + 1, m.shape[1] - 1)
    rows = m[iy] * (1.0 - fy)[:, None] + m[iy1] * fy[:, None]
    return rows[:, ix] * (1.0 - fx) + rows[:, ix1] * fx


def test_bilinear_maps_with_the_kept_geometry_are_the_computed_ones():
    rng = np.random.default_rng(10)
    for ny, nx, hb, wb in ((16, 16, 1024, 1024), (3, 5, 200, 136), (1, 4, 64, 256), (6, 1, 100, 30)):
        centres_v, centres_u = np.arange(ny) * (hb / ny) + 0.5 * (hb / ny - 1), np.arange(nx) * (wb / nx) + 0.5 * (wb / nx - 1)
        for coord_v, coord_u in ((np.arange(hb), np.arange(wb)), (np.array([0, hb - 1]), np.arange(wb)),
                                 (np.arange(hb), np.array([0, wb - 1])), (np.arange(hb // 4) * 4 + 1.5, np.arange(wb // 4) * 4 + 1.5)):
            for _ in range(2):  # computed, then kept
                mesh = rng.normal(100.0, 10.0, (ny, nx))
                got = background.bilinear_map(mesh, coord_v, centres_v, coord_u, centres_u)
                want = _bilinear_rows_reference(mesh, coord_v, centres_v, coord_u, centres_u)
                assert got.tobytes() == want.tobytes()
    kept = background._bilinear_geometry(np.arange(8.0), np.array([1.5, 5.5]), np.arange(8.0), np.array([3.5]), (2, 1))
    assert not kept[0].flags.writeable and kept[4] is None


def _regions_of(rng, image_shape):
    hb, wb = image_shape[0] // 2, image_shape[1] // 2
    mask = rng.random((hb, wb)) < 0.08
    return segment.label_regions(np.where(mask, 100.0, 0.0).astype(np.float32),
                                 background.BackgroundMesh(np.zeros((1, 1)), np.ones((1, 1)),
                                                           np.array([wb / 2]), np.array([hb / 2]), (hb, wb)),
                                 threshold_sigma=1.0, noise_factor=1.0)


def _brightest_pixel_reference(image, reg):
    """[(x, y)] of the region's brightest finite raw pixel (empty if none); one region at a time (the
    reference of segment._brightest_pixels, frozen here)."""
    height, width = image.shape
    sl, sub_mask = reg.slices, reg.mask
    y0, x0 = 2 * sl[0].start, 2 * sl[1].start
    raw = image[y0 : min(2 * sl[0].stop, height), x0 : min(2 * sl[1].stop, width)]
    up = np.repeat(np.repeat(sub_mask, 2, axis=0), 2, axis=1)[: raw.shape[0], : raw.shape[1]]
    with np.errstate(invalid="ignore"):
        vals = np.where(up & np.isfinite(raw), raw, -np.inf)
    y, x = np.unravel_index(int(np.argmax(vals)), vals.shape)
    return [(x + x0, y + y0)] if np.isfinite(vals[y, x]) else []


@pytest.mark.parametrize("dtype", [np.float32, np.uint16, np.float64])
def test_brightest_pixels_at_once_are_each_regions_own(dtype):
    rng = np.random.default_rng(14)
    for shape in ((64, 64), (61, 47), (40, 90)):
        img = rng.integers(0, 6, shape).astype(dtype)  # many ties
        if dtype != np.uint16:
            img[rng.random(shape) < 0.1] = np.nan
            img[:8, :8] = np.nan  # regions with no finite pixel
            img[rng.random(shape) < 0.01] = np.inf
        regions = _regions_of(rng, shape)
        assert regions
        pairs = list(enumerate(regions))
        ours = segment._brightest_pixels(img, pairs)
        expected = {i: p[0] for i, r in pairs for p in [_brightest_pixel_reference(img, r)] if p}
        assert ours == expected
    assert segment._brightest_pixels(img, []) == {}


@pytest.mark.parametrize("dtype", [np.uint16, np.int32, np.uint8])
def test_binning_integer_frames_is_the_float_binning(dtype):
    rng = np.random.default_rng(15)
    img = rng.integers(0, np.iinfo(dtype).max if dtype != np.int32 else 70000, (66, 51)).astype(dtype)
    binned, finite = background.bin2x2_checked(img)
    assert finite
    assert binned.tobytes() == background.bin2x2_checked(img.astype(np.float32))[0].tobytes()


def test_detections_of_uint16_and_float32_frames_are_identical():
    rng = np.random.default_rng(16)
    frame = np.clip(_sky(rng, (512, 512), 0.3, integer=True), 0, 65535)
    a = detect_stars(frame)
    b = detect_stars(frame.astype(np.uint16))
    assert len(a) > 5
    for name in ("xy_px", "flux", "snr", "flags", "xy_err_px", "sigma_px"):
        assert getattr(a, name).tobytes() == getattr(b, name).tobytes()
    assert (a.n_rejected_sharp, a.n_rejected_streak, a.n_rejected_broad, a.background_adu, a.noise_adu) == (
        b.n_rejected_sharp, b.n_rejected_streak, b.n_rejected_broad, b.background_adu, b.noise_adu)


def test_median_of_nine_is_np_median():
    rng = np.random.default_rng(17)
    for trial in range(200):
        shape = (int(rng.integers(1, 9)), int(rng.integers(1, 9)))
        values = [rng.normal(0, 1, shape) for _ in range(9)]
        if trial % 2:
            values = [np.round(v) for v in values]  # ties
        np.testing.assert_array_equal(background._median9(values), np.median(np.stack(values), axis=0))


def _diff_sigma_reference(diffs):
    """:func:`background._diff_sigma` as it was: the finiteness looked at first, over every difference."""
    if not np.isfinite(diffs).all():
        return background._clipped_stats(diffs)[1] / np.sqrt(2.0)
    if diffs.shape[1] < background._MIN_SAMPLES:
        return np.full(diffs.shape[0], np.nan)
    k = diffs.shape[1] // 2
    a = np.partition(np.abs(diffs), k, axis=1)
    sig = a[:, k].astype(float) * (2.0 * background._IQR_TO_SIGMA / np.sqrt(2.0))
    zero = sig <= 0
    sig[zero] = diffs[zero].astype(float).std(axis=1) / np.sqrt(2.0)
    return sig


@pytest.mark.parametrize("odd", [None, np.nan, np.inf, -np.inf])
def test_noise_of_differences_with_non_finite_ones(odd):
    rng = np.random.default_rng(18)
    for ncol in (3, 16, 40, 301):
        d = rng.normal(0, 5, (50, ncol)).astype(np.float32)
        d[:5] = np.round(d[:5] / 20)  # zero IQR rows
        if odd is not None:
            d[rng.integers(0, 50, 3), rng.integers(0, ncol, 3)] = odd
        expected = _diff_sigma_reference(d.copy())
        assert background._diff_sigma(d.copy()).tobytes() == expected.tobytes()
        mine = d.copy()
        assert background._diff_sigma(mine, lambda: d.copy()).tobytes() == expected.tobytes()


def test_threshold_of_a_frame_with_nothing_near_it():
    rng = np.random.default_rng(19)
    binned = rng.normal(1000.0, 1.0, (256, 256)).astype(np.float32)
    mesh = background.estimate_background(binned, box_px=32)
    for threshold_sigma in (50.0, 5.0):
        above = segment.smooth_and_threshold(binned, mesh, threshold_sigma)
        np.testing.assert_array_equal(above, _whole_image_above(binned, mesh, threshold_sigma))
    assert segment.smooth_and_threshold(binned, mesh, 50.0).size == 0


def _crowded_frame(rng, shape, integer):
    """A sky of blended pairs and groups of stars (some on the borders, some saturated flat tops, a
    few wide bright ones), NaN pixels when not an integer frame."""
    h, w = shape
    yy, xx = np.mgrid[0:h, 0:w]
    img = 300.0 + rng.normal(0.0, 5.0, shape)
    for _ in range(max(2, h * w // 2500)):
        y, x = rng.uniform(-3, h + 3), rng.uniform(-3, w + 3)
        for _ in range(rng.integers(1, 4)):  # a group: each star a few pixels from the first
            dy, dx = rng.uniform(-7, 7, 2)
            s = rng.uniform(0.8, 2.5) if rng.random() < 0.9 else rng.uniform(8.0, 14.0)
            img += rng.uniform(30, 6000) * np.exp(-((yy - y - dy) ** 2 + (xx - x - dx) ** 2) / (2 * s * s))
    img = np.minimum(img, 4000.0)  # flat tops: ties among the maxima
    if integer:
        return np.round(img).astype(np.uint16)
    img = np.round(img).astype(np.float32)
    img[rng.random(shape) < 0.002] = np.nan
    return img


@pytest.mark.parametrize("integer", [True, False])
def test_peaks_of_regions_together_are_each_regions_own(integer):
    """The stacked search (the stamps smoothed and their local maxima found on one canvas) gives each
    region's peaks as :func:`segment._region_peaks` does, in its order, stacked or not (wide stamps)."""
    rng = np.random.default_rng(17 + integer)
    searches = [segment.PeakSearch(), segment.PeakSearch(max_peaks_per_region=3, min_separation_px=1.0),
                segment.PeakSearch(max_peaks_per_region=0), segment.PeakSearch(dip_sigma=0.0, dip_fraction=0.0),
                segment.PeakSearch(max_peaks_per_region=20, dip_sigma=0.5, min_separation_px=6.0)]
    n_multi = n_stacked = n_wide = 0
    for shape in ((384, 384), (301, 257), (130, 410)):
        img = _crowded_frame(rng, shape, integer)
        binned = background.bin2x2(np.where(np.isfinite(img), img, 300.0))
        mesh = background.estimate_background(binned, box_px=32)
        grid = mesh.full_resolution(*img.shape)
        for threshold_sigma in (1.0, 3.0, 8.0):
            regions = segment.label_regions(segment.smooth121(binned, normalise=False), mesh, threshold_sigma)
            pairs = [(i, r) for i, r in enumerate(regions) if r.area > 9]
            assert pairs
            for search in searches:
                ours = segment._search_peaks(img, pairs, grid, threshold_sigma, search)
                expected = {i: segment._region_peaks(img, r, grid, threshold_sigma, search) for i, r in pairs}
                assert ours == expected
                n_multi += sum(len(p) > 1 for p in expected.values())
            widths = [min(2 * r.slices[1].stop + 2, shape[1]) - max(2 * r.slices[1].start - 2, 0) for _, r in pairs]
            n_wide += sum(w > segment._STACK_WIDTH_PX for w in widths)
            n_stacked += sum(w <= segment._STACK_WIDTH_PX for w in widths)
    assert n_multi > 20 and n_stacked > 50 and n_wide > 0  # deblended regions, both paths


def test_peaks_of_regions_together_with_overflowing_sums():
    """Stamps whose smoothing overflows float32 (infinities, NaN where they meet): the same first
    peaks (np.argmax's NaN first) and maxima as one region at a time."""
    rng = np.random.default_rng(19)
    img = _crowded_frame(rng, (256, 256), integer=False)
    binned = background.bin2x2(np.where(np.isfinite(img), img, 300.0))
    mesh = background.estimate_background(binned, box_px=32)
    grid = mesh.full_resolution(*img.shape)
    regions = segment.label_regions(segment.smooth121(binned, normalise=False), mesh, 3.0)
    pairs = [(i, r) for i, r in enumerate(regions) if r.area > 9]
    for n, (_, reg) in enumerate(pairs[:6]):  # huge values of both signs under some of the regions
        y, x = 2 * reg.slices[0].start + 2, 2 * reg.slices[1].start + 2
        img[y : y + 2, x] = 3e38  # sums of +inf, and of -inf beside them when n is odd (NaN where they meet)
        img[y : y + 2, x + 1] = -3e38 if n % 2 else 1e3
    for search in (segment.PeakSearch(), segment.PeakSearch(min_separation_px=0.0, dip_sigma=0.0)):
        with np.errstate(over="ignore", invalid="ignore"):
            ours = segment._search_peaks(img, pairs, grid, 3.0, search)
            assert ours == {i: segment._region_peaks(img, r, grid, 3.0, search) for i, r in pairs}
    with np.errstate(over="ignore", invalid="ignore"):  # the case is reached: NaN and infinities on the stamps
        st = segment._StampStack.of([r for _, r in pairs], *img.shape)
        ds = segment._smooth_stack(segment._stacked_stamps(img, grid, st))
    assert np.isnan(ds).any() and np.isinf(ds).any()
