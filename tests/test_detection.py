"""Tests of star detection (dzc.detection) on rendered frames.

Pixel convention: 0-based, (0, 0) is the centre of the first pixel, x = column,
y = row (``img[y, x]``); ``Detections.xy_px[i] = (x, y)``.  Tolerances are
stated in pixels (PX); "rms" is the rms of the radial error.
"""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial import cKDTree

from dzc.detection import BLENDED, EDGE, SATURATED, DetectionError, Detections, detect_stars
from dzc.io.fits import read_fits_image, write_fits_image
from dzc.simulate.render import magnitude_to_electrons, render_frame
from dzc.units import PX


def _match(det, xy_true, radius_px=1.0 * PX):
    """Index of the true star nearest each detection (-1 beyond ``radius_px``) and the distance."""
    d, j = cKDTree(xy_true).query(det.xy_px)
    return np.where(d < radius_px, j, -1), d


@pytest.fixture(scope="module")
def busy_frame():
    """1024 x 768 frame: 60 stars (mag 4-10.5), gradient, 100 hot pixels, 60 cosmic rays."""
    rng = np.random.default_rng(2024)
    n = 60
    xy = np.column_stack([rng.uniform(6, 1018, n), rng.uniform(6, 762, n)])
    mag = rng.uniform(4.0, 10.5, n)
    fr = render_frame(
        xy, magnitude_to_electrons(mag), width_px=1024, height_px=768, sky_gradient=(0.3, -0.2), hot_pixels=100, cosmic_rays=60, rng=rng
    )
    return fr, xy, mag, detect_stars(fr.data_adu)


def test_pixel_convention_non_square():
    x_true, y_true = 300.37, 211.82
    fr = render_frame([[x_true, y_true]], [magnitude_to_electrons(6.0)], width_px=640, height_px=480, rng=1)
    det = detect_stars(fr.data_adu)
    assert len(det) == 1
    (x, y), snr = det.xy_px[0], det.snr[0]
    assert snr > 200
    assert abs(x - x_true) < 0.02 * PX and abs(y - y_true) < 0.02 * PX
    assert det.flags[0] == 0


def test_pixel_convention_survives_fits_round_trip(tmp_path):
    x_true, y_true = 500.61, 123.27
    fr = render_frame([[x_true, y_true]], [magnitude_to_electrons(6.5)], width_px=640, height_px=480, rng=2)
    path = tmp_path / "star.fits"
    write_fits_image(path, fr.data_adu, {"DATE-OBS": "2024-01-01T00:00:00", "EXPTIME": 1.0})
    frame = read_fits_image(path)
    assert frame.data.shape == (480, 640)
    det = detect_stars(frame.data)
    assert np.hypot(*(det.xy_px[0] - [x_true, y_true])) < 0.03 * PX


@settings(max_examples=12, deadline=None, derandomize=True)
@given(
    x=st.floats(20.0, 180.0),
    y=st.floats(15.0, 105.0),
    mag=st.floats(5.0, 8.0),
    seed=st.integers(0, 2**31),
)
def test_random_positions_recovered(x, y, mag, seed):
    fr = render_frame([[x, y]], [magnitude_to_electrons(mag)], width_px=200, height_px=120, rng=seed)
    det = detect_stars(fr.data_adu)
    assert len(det) == 1
    assert np.hypot(det.xy_px[0, 0] - x, det.xy_px[0, 1] - y) < 0.1 * PX


def test_centroid_accuracy_busy_frame(busy_frame):
    fr, xy, mag, det = busy_frame
    j, d = _match(det, xy)
    ok = (j >= 0) & (det.flags == 0)
    err = d[ok]
    snr = det.snr[ok]
    assert (j >= 0).sum() >= 57  # nearly all 60 stars found (a pair may blend)
    assert np.sqrt(np.mean(err[snr >= 50] ** 2)) <= 0.05 * PX
    assert np.sqrt(np.mean(err[snr >= 10] ** 2)) <= 0.1 * PX
    assert (snr >= 50).sum() >= 35
    # the reported errors are honest for background-limited stars
    faint = (snr >= 10) & (snr < 50)
    pred = np.hypot(*det.xy_err_px[ok][faint].T)
    assert 0.5 < np.sqrt(np.mean(err[faint] ** 2)) / np.sqrt(np.mean(pred**2)) < 2.0


def test_no_artefact_reported_as_star(busy_frame):
    fr, xy, mag, det = busy_frame
    artefacts = np.vstack([fr.hot_pixel_xy_px, fr.cosmic_ray_pixels_xy_px]).astype(float)
    d_art, _ = cKDTree(artefacts).query(det.xy_px)
    d_star, _ = cKDTree(xy).query(det.xy_px)
    on_artefact = (d_art < 2.0 * PX) & (d_star > 3.0 * PX)
    assert not on_artefact.any(), det.xy_px[on_artefact]
    assert np.all(d_star < 1.0 * PX)  # every detection is a real star
    assert det.n_rejected_sharp >= 50


def test_detections_api(busy_frame):
    det = busy_frame[3]
    assert isinstance(det, Detections)
    assert np.all(np.diff(det.flux) <= 0)  # brightest first
    x, y, flux = det.to_star_table()
    np.testing.assert_array_equal(np.column_stack([x, y]), det.xy_px)
    rel = det.reliable()
    assert np.all(rel.flags == 0) and len(rel) <= len(det)
    fr, _, _, _ = busy_frame
    ix, iy = np.rint(det.xy_px).astype(int).T
    saturated_peak = fr.data_adu[iy, ix] >= 65535
    assert saturated_peak.any()
    np.testing.assert_array_equal((det.flags & SATURATED) > 0, saturated_peak)
    assert 1700 < det.background_adu < 1800 and 35 < det.noise_adu < 50
    with pytest.raises(ValueError):
        det.xy_px[0, 0] = 1.0  # read-only
    top = detect_stars(_frame_for_api(), max_stars=3)
    assert len(top) == 3


def _frame_for_api():
    rng = np.random.default_rng(5)
    xy = rng.uniform(20, 180, (8, 2))
    return render_frame(xy, magnitude_to_electrons(np.linspace(6, 9, 8)), width_px=200, height_px=200, rng=rng).data_adu


def test_close_pair_is_deblended():
    pair = np.array([[200.3, 150.2], [204.3, 153.2]])  # 5.0 px apart
    others = np.array([[50.0, 50.0], [350.0, 60.0], [60.0, 250.0], [340.0, 240.0], [120.0, 200.0], [280.0, 120.0]])
    xy = np.vstack([pair, others])
    mags = np.r_[7.0, 7.5, np.full(6, 7.5)]
    fr = render_frame(xy, magnitude_to_electrons(mags), width_px=400, height_px=300, rng=3)
    det = detect_stars(fr.data_adu)
    d, j = cKDTree(det.xy_px).query(pair)
    assert j[0] != j[1]
    assert np.all(d < 0.15 * PX)
    assert np.all(det.flags[j] & BLENDED)


def test_saturated_star_flagged_and_centred():
    x_true, y_true = 320.4, 240.7
    fr = render_frame([[x_true, y_true]], [magnitude_to_electrons(3.0)], width_px=640, height_px=480, rng=4)
    assert (fr.data_adu == 65535).sum() > 10
    det = detect_stars(fr.data_adu)
    assert len(det) == 1
    assert det.flags[0] & SATURATED
    assert np.hypot(*(det.xy_px[0] - [x_true, y_true])) < 0.3 * PX
    assert len(det.reliable()) == 0


def test_star_at_edge_flagged():
    xy = np.array([[1.2, 100.3], [639.0, 300.0], [300.0, 0.4], [320.0, 240.0]])
    fr = render_frame(xy, magnitude_to_electrons(np.full(4, 7.0)), width_px=640, height_px=480, rng=5)
    det = detect_stars(fr.data_adu)
    j, d = _match(det, xy)
    assert set(j) == {0, 1, 2, 3}
    for i in range(3):
        k = np.flatnonzero(j == i)[0]
        assert det.flags[k] & EDGE
        assert d[k] < 0.3 * PX
    assert det.flags[np.flatnonzero(j == 3)[0]] == 0


def test_nan_pixels_and_dead_column():
    xy = np.array([[100.3, 100.2], [400.0, 300.0], [222.2, 240.0]])
    fr = render_frame(xy, magnitude_to_electrons(np.full(3, 8.0)), width_px=640, height_px=480, hot_pixels=20, rng=6)
    img = fr.data_adu.astype(np.float32)
    img[:, 220] = 0.0  # dead column through the third star's wing
    img[:, 500] = np.nan  # masked column
    img[50:60, 30:40] = np.nan
    img[300, 400] = np.nan  # one NaN in a star's core
    det = detect_stars(img)
    j, _ = _match(det, xy, radius_px=0.5 * PX)
    assert set(j) == {0, 1, 2}
    assert len(det) == 3  # nothing spurious along the dead / NaN columns or around the NaN block
    assert det.flags[np.flatnonzero(j == 1)[0]] & EDGE  # masked pixel in the core


def test_cloudy_and_empty_frames():
    rng = np.random.default_rng(7)
    xy = rng.uniform(10, 600, (50, 2))
    fr = render_frame(
        xy, magnitude_to_electrons(rng.uniform(4, 11, 50)), width_px=640, height_px=480, cloud_transmission=0.0, hot_pixels=20, cosmic_rays=10, rng=rng
    )
    det = detect_stars(fr.data_adu)
    assert len(det) <= 2
    noise_only = render_frame(np.zeros((0, 2)), [], width_px=640, height_px=480, sky_gradient=(0.5, 0.3), rng=8)
    assert len(detect_stars(noise_only.data_adu)) == 0


def test_bad_images_raise():
    with pytest.raises(DetectionError, match="all NaN"):
        detect_stars(np.full((64, 64), np.nan))
    with pytest.raises(DetectionError, match="constant"):
        detect_stars(np.full((64, 64), 100.0))
    with pytest.raises(DetectionError, match="2-D"):
        detect_stars(np.zeros((2, 64, 64)))
    with pytest.raises(DetectionError, match="threshold_sigma"):
        detect_stars(np.ones((64, 64)), threshold_sigma=0.0)
    assert issubclass(DetectionError, ValueError)


@pytest.mark.slow
def test_faster_than_sep_on_full_frame():
    sep = pytest.importorskip("sep")
    import time

    rng = np.random.default_rng(9)
    xy = rng.uniform(10, 4086, (40, 2))
    img = render_frame(xy, magnitude_to_electrons(rng.uniform(4, 11, 40)), hot_pixels=200, cosmic_rays=30, rng=rng).data_adu.astype(np.float32)
    ours, theirs = [], []
    for _ in range(3):
        t0 = time.perf_counter()
        detect_stars(img)
        t1 = time.perf_counter()
        bkg = sep.Background(img)
        sep.extract(img - bkg, 1.5, err=bkg.globalrms)
        t2 = time.perf_counter()
        ours.append(t1 - t0)
        theirs.append(t2 - t1)
    assert np.median(theirs) / np.median(ours) >= 2.0
