"""Tests of the frame renderer (dzc.simulate.render).

Pixel convention: 0-based, (0, 0) is the centre of the first pixel, x = column,
y = row, ``data_adu[y, x]``.  Tolerances are stated in pixels (PX).
"""


import numpy as np
import pytest

from dzc.simulate.render import (
    ZERO_POINT_MAG,
    RenderError,
    magnitude_to_electrons,
    pixel_integrated_gaussian_1d,
    render_frame,
)
from dzc.units import PX

SIGMA_PX = 1.7


def _psf_snr(flux_e, sky_e=1000.0, read_noise_e=10.0, sigma_px=SIGMA_PX):
    """PSF-photometry SNR of a Gaussian star (noise area 4 pi sigma^2)."""
    return flux_e / np.sqrt(flux_e + 4 * np.pi * sigma_px**2 * (sky_e + read_noise_e**2))


def test_magnitude_zero_point_gives_realistic_snr():
    assert magnitude_to_electrons(ZERO_POINT_MAG) == pytest.approx(1.0)
    assert magnitude_to_electrons(ZERO_POINT_MAG, exposure_s=2.0) == pytest.approx(2.0)
    assert 8.0 < _psf_snr(magnitude_to_electrons(11.0)) < 12.5
    np.testing.assert_allclose(magnitude_to_electrons(np.array([10.0, 12.5])), [10 ** (0.4 * 9.3), 10 ** (0.4 * 6.8)])
    with pytest.raises(RenderError, match="exposure_s"):
        magnitude_to_electrons(5.0, exposure_s=0.0)


def test_mag4_saturates_mag5_does_not():
    bright = render_frame([[60.3, 40.6]], [magnitude_to_electrons(4.0)], width_px=120, height_px=80, rng=1)
    fainter = render_frame([[60.3, 40.6]], [magnitude_to_electrons(5.0)], width_px=120, height_px=80, rng=1)
    assert bright.data_adu.max() == 65535
    assert fainter.data_adu.max() < 65535


def test_pixel_integrated_profile_sums_to_one_and_is_centred():
    p = pixel_integrated_gaussian_1d(10.3, 0, 21, SIGMA_PX)
    assert p.sum() == pytest.approx(1.0, abs=1e-6)
    centre = (p * np.arange(21)).sum()
    assert abs(centre - 10.3) < 1e-4 * PX
    q = pixel_integrated_gaussian_1d(10.0, 0, 21, SIGMA_PX)
    np.testing.assert_allclose(q[:10], q[11:][::-1], atol=1e-12)


def test_star_lands_at_data_y_x_on_non_square_frame():
    x_true, y_true = 300.37, 211.82
    fr = render_frame(
        [[x_true, y_true]], [2e6], width_px=640, height_px=480, sky_e=0.0, read_noise_e=0.0, bias_adu=0.0, gain_e_per_adu=100.0, rng=3
    )
    img = fr.data_adu.astype(float)
    assert img.shape == (480, 640)
    assert fr.data_adu.dtype == np.uint16
    iy, ix = np.unravel_index(np.argmax(img), img.shape)
    assert (ix, iy) == (300, 212)
    yy, xx = np.mgrid[iy - 8 : iy + 9, ix - 8 : ix + 9]
    stamp = img[iy - 8 : iy + 9, ix - 8 : ix + 9]
    assert abs((stamp * xx).sum() / stamp.sum() - x_true) < 0.02 * PX
    assert abs((stamp * yy).sum() / stamp.sum() - y_true) < 0.02 * PX


def test_flux_is_conserved_and_noise_is_poisson():
    flux_e = 5e5
    fr = render_frame([[50.0, 50.0]], [flux_e], width_px=100, height_px=100, sky_e=0.0, read_noise_e=0.0, bias_adu=0.0, gain_e_per_adu=1.0, rng=4)
    assert abs(fr.data_adu.astype(float).sum() - flux_e) < 5 * np.sqrt(flux_e)
    sky = render_frame(np.zeros((0, 2)), [], width_px=400, height_px=300, sky_e=900.0, read_noise_e=0.0, bias_adu=100.0, gain_e_per_adu=1.0, rng=5)
    d = sky.data_adu.astype(float)
    assert d.mean() == pytest.approx(1000.0, abs=1.0)
    assert d.std() == pytest.approx(30.0, rel=0.03)


def test_sky_gradient_and_bias():
    fr = render_frame(
        np.zeros((0, 2)), [], width_px=500, height_px=200, sky_e=1000.0, sky_gradient=(0.4, -1.0), gain_e_per_adu=1.0, bias_adu=0.0, rng=6
    )
    d = fr.data_adu.astype(float)
    assert d[:, -10:].mean() - d[:, :10].mean() == pytest.approx(0.4 * 490, rel=0.05)
    assert d[-10:, :].mean() - d[:10, :].mean() == pytest.approx(-1.0 * 190, rel=0.05)


def test_hot_pixels_and_cosmic_rays_truth():
    fr = render_frame(np.zeros((0, 2)), [], width_px=300, height_px=200, hot_pixels=20, cosmic_rays=10, rng=7)
    assert fr.hot_pixel_xy_px.shape == (20, 2)
    assert fr.cosmic_ray_xy_px.shape == (10, 2)
    hx, hy = fr.hot_pixel_xy_px.T
    assert np.all((hx >= 0) & (hx < 300) & (hy >= 0) & (hy < 200))
    background = np.median(fr.data_adu)
    assert np.all(fr.data_adu[hy, hx] > background + 300)  # >= 500 e at 0.8 e/ADU, noise ~41 ADU
    cx, cy = fr.cosmic_ray_pixels_xy_px.T
    assert len(cx) >= 10
    assert np.median(fr.data_adu[cy, cx]) > background + 300


def test_clouds_remove_stars_and_rng_is_reproducible():
    xy = [[100.0, 80.0], [40.5, 20.5]]
    f = magnitude_to_electrons(np.array([5.0, 6.0]))
    clear_a = render_frame(xy, f, width_px=160, height_px=120, rng=11).data_adu
    clear_b = render_frame(xy, f, width_px=160, height_px=120, rng=11).data_adu
    np.testing.assert_array_equal(clear_a, clear_b)
    cloudy = render_frame(xy, f, width_px=160, height_px=120, cloud_transmission=0.0, rng=11)
    assert cloudy.data_adu.max() < np.median(cloudy.data_adu) + 8 * 41
    assert np.all(cloudy.star_flux_e == 0)
    assert clear_a[80, 100] > cloudy.data_adu[80, 100] + 1000


def test_bad_inputs_raise():
    with pytest.raises(RenderError, match="flux_e has 1"):
        render_frame([[1.0, 2.0], [3.0, 4.0]], [1.0])
    with pytest.raises(RenderError, match="flux_e"):
        render_frame([[1.0, 2.0]], [-1.0], width_px=10, height_px=10)
    with pytest.raises(RenderError, match="cloud_transmission"):
        render_frame([[1.0, 2.0]], [1.0], width_px=10, height_px=10, cloud_transmission=1.5)
    with pytest.raises(RenderError, match="width_px"):
        render_frame([[1.0, 2.0]], [1.0], width_px=0, height_px=10)


def test_full_frame_renders_at_full_size():
    # its speed is `dzc bench render`'s figure (no wall-clock asserts in the suite)
    rng = np.random.default_rng(8)
    xy = rng.uniform(0, 4096, (60, 2))
    f = magnitude_to_electrons(rng.uniform(4, 11, 60))
    fr = render_frame(xy, f, hot_pixels=100, cosmic_rays=30, sky_gradient=(0.05, 0.02), rng=rng)
    assert fr.data_adu.shape == (4096, 4096) and fr.data_adu.dtype == np.uint16
    assert len(fr.hot_pixel_xy_px) == 100
