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
