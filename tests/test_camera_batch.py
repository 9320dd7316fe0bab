"""The vectorised tilt correction of a whole cycle agrees with the per-frame one."""

import numpy as np

from dzc.camera import level_pixels, level_pixels_many
from dzc.units import ARCSEC, PX


def test_level_pixels_many_matches_level_pixels():
    rng = np.random.default_rng(3)
    f, pp = 66666.7, np.array([2047.5, 2040.25])
    xy_list = [rng.uniform(0, 4095, (int(rng.integers(0, 40)), 2)) for _ in range(16)]
    tilts = [(float(rng.uniform(-60, 60)) * ARCSEC, float(rng.uniform(-60, 60)) * ARCSEC) for _ in range(15)] + [(0.0, 0.0)]
    batch = level_pixels_many(xy_list, tilts, f, pp)
    assert len(batch) == 16
    for xy, tilt, got in zip(xy_list, tilts, batch):
        assert got.shape == xy.shape
        if len(xy):
            assert np.max(np.abs(got - level_pixels(xy, tilt[0], tilt[1], f, pp))) < 1e-9 * PX


def test_level_pixels_frames_is_level_pixels_frame_by_frame_to_the_bit():
    from dzc.camera import level_pixels, level_pixels_frames

    rng = np.random.default_rng(7)
    xy = rng.uniform(0.0, 4000.0, (5, 30, 2))
    tilts = [tuple(t) for t in rng.normal(0.0, 1e-4, (5, 2))]
    # (a zero tilt is level_pixels' exact copy; the callers pass only the tilted frames)
    got = level_pixels_frames(xy, tilts, 9000.0, (2000.5, 1500.25))
    want = np.stack([level_pixels(xy[k], *tilts[k], 9000.0, (2000.5, 1500.25)) for k in range(5)])
    np.testing.assert_array_equal(got, want)
    assert level_pixels_frames(np.zeros((0, 4, 2)), [], 9000.0, (0.0, 0.0)).shape == (0, 4, 2)
