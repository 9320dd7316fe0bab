"""Proper motions of an imported catalog (issue 13): the station with and without them.

The simulated sky is a synthetic Gaia file (Hipparcos-2 stars moved to 2016.0 with their own
motions, plus faint stars with a common field motion and scatter; tests/deep_catalog.py),
imported into a temporary cache; the simulator moves every star by its proper motion and
parallax to each frame's instant (``erfa.pmsafe``). Authorities: the simulated truth and
Hipparcos-2 itself (its positions and motions, independent of the synthetic file).
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from deep_catalog import write_synthetic_gaia
from dzc.astrometry import Site, instant_from_iso, zenith_icrs
from dzc.catalog import import_catalog, load_catalog
from dzc.cycle import CycleInput, FrameInput, solve_cycle
from dzc.positioning import PositioningConfig, position_cycle, station_shift_arcsec
from dzc.positioning.frames import fit_frames, observed_tangent, prepare_frames
from dzc.simulate.cycle import CycleSpec, simulate_cycle
from dzc.units import ARCSEC, MAS

#: a 3.5 deg DZC near Xi'an, 2025.9 (9.9 years after Gaia's epoch), stars to G 11, low centroid noise
SPEC = dict(tilt_max_arcsec=10.0, centroid_noise_px=0.03, mag_limit=11.0, seed=5)
#: field motion of the synthetic faint stars (mas/yr): 0.12" in 9.9 years
PM_MEAN = (-6.0, -10.0)


@pytest.fixture(scope="module")
def skies(tmp_path_factory):
    """Catalogs imported from one synthetic Gaia CSV: with proper motions, and with them ignored."""
    mp = pytest.MonkeyPatch()
    folder = tmp_path_factory.mktemp("pm")
    mp.setenv("DZC_CACHE_DIR", str(folder / "cache"))
    load_catalog.cache_clear()
    spec = CycleSpec(**SPEC)
    z = zenith_icrs(instant_from_iso("2025-11-15T13:06:40"), Site.from_deg(spec.lat_deg, spec.lon_deg))
    ra, dec = np.rad2deg(np.arctan2(z[1], z[0])) % 360, np.rad2deg(np.arcsin(z[2]))
    path = write_synthetic_gaia(folder / "field.csv", "csv", ra_deg=ra, dec_deg=dec, radius_deg=3.3, g_max=11.0,
                                seed=3, pm_mean_mas_yr=PM_MEAN, pm_sigma_mas_yr=6.0)
    import_catalog(path, "deep")
    import_catalog(path, "deep-nopm", ignore_pm=True)
    yield {name: load_catalog(name) for name in ("deep", "deep-nopm", "hip2")}
    load_catalog.cache_clear()  # nothing memory-mapped from tmp_path stays cached
    mp.undo()


@pytest.fixture(scope="module")
def solved(skies):
    """One simulated cycle on the pm-moved sky, solved with each catalog: name -> (station, cycle result)."""
    sim = simulate_cycle(CycleSpec(catalog="deep", **SPEC))
    frames = tuple(FrameInput(f.position, f.time_utc, f.rotation_deg, f.xy_px, f.flux, f.tilt_arcsec)
                   for f in sim.frames)
    out = {}
    for name, cat in skies.items():
        cycle = CycleInput(sim.manifest_site, sim.camera, frames, catalog=name, mag_limit=sim.spec.mag_limit)
        result = solve_cycle(cycle, "common", catalog=cat)
        out[name] = (position_cycle(cycle, result, catalog=cat), result, cycle)
    return sim, out


def _error(st, site):
    return np.array(station_shift_arcsec(st.lat_deg, st.lon_deg, site.lat_deg, site.lon_deg))


def test_stars_of_the_field_have_motions_and_some_are_flagged(skies):
    deep, nopm = skies["deep"], skies["deep-nopm"]
    assert deep.has_proper_motions and not nopm.has_proper_motions
    flagged = ~deep.pm_known(np.arange(deep.size))
    assert 0 < flagged.mean() < 0.05  # the archive's two-parameter solutions
    assert np.all(deep.stars["pm_ra_cosdec_mas_yr"][flagged] == 0)


def test_hipparcos_stars_at_2016_move_back_onto_hipparcos(skies):
    """A Hipparcos star written at 2016.0 and moved to 2025.9 lands where Hipparcos-2 moved to 2025.9 puts it."""
    from dzc.astrometry import propagate

    deep, hip = skies["deep"], skies["hip2"]
    rows = np.nonzero(np.asarray(deep.stars["id"]) < 200_000)[0][:50]
    assert len(rows) >= 20
    ra1, dec1, _ = propagate(deep.stars[rows], deep.epoch_jyear, 2025.9)
    ra2, dec2, _ = propagate(hip.stars[hip.index_of_id(deep.stars["id"][rows])], hip.epoch_jyear, 2025.9)
    sep_mas = np.hypot((ra1 - ra2) * np.cos(dec1), dec1 - dec2) / np.deg2rad(1 / 3.6e6)
    assert np.max(sep_mas) < 0.1


def test_station_with_proper_motions_within_20_mas_and_off_without(solved):
    sim, out = solved
    errors = {name: _error(st, sim.true_site) for name, (st, _r, _c) in out.items()}
    for name, (st, result, _c) in out.items():
        assert st, (name, st)
        assert all(f.status == "identified" for f in result.frames), name
    assert np.all(np.abs(errors["deep"]) < 0.02), errors["deep"]
    assert np.all(np.abs(errors["hip2"]) < 0.02), errors["hip2"]
    assert np.all(np.abs(errors["deep"] - errors["hip2"]) < 0.02)  # Gaia vs Hipparcos: the same station
    # without proper motions the station follows the field's motion of ~0.12" (north: pmdec < 0)
    assert np.hypot(*errors["deep-nopm"]) > 0.06, errors["deep-nopm"]


def test_stars_without_proper_motion_are_weighted_down(solved):
    """In a frame mixing stars with and without motions the latter get weights < 1 (equal otherwise)."""
    sim, out = solved
    st, result, cycle = out["deep"]
    config = PositioningConfig()
    prep, _skipped = prepare_frames(cycle, result, load_catalog("deep"), config)
    flagged = prep.valid & (prep.epoch_sigma_rad > 0)
    years = prep.instants[0].jyear - 2016.0
    assert flagged.any() and np.all(prep.epoch_sigma_rad[flagged] == pytest.approx(15.0 * years * MAS, rel=1e-3))
    f = sim.true_focal_length_px
    XY = observed_tangent(prep, sim.true_site, config.corrections, f)
    fits = fit_frames(XY, prep.xy_px, prep, sim.true_principal_px, f, config)
    assert fits.ok.all()
    # 15 mas/yr * 9.9 yr = 0.15" = 0.05 px at 3.1"/px against 0.03 px of noise: weight ~ 0.3
    prep_equal = dataclasses.replace(prep, epoch_sigma_rad=None)
    equal = fit_frames(XY, prep.xy_px, prep_equal, sim.true_principal_px, f, config)
    assert not np.allclose(fits.zenith_rad, equal.zenith_rad, rtol=0, atol=1e-12)
    assert np.all(np.abs(fits.zenith_rad - equal.zenith_rad) < 0.05 * ARCSEC)
