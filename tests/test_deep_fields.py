"""Deep and small fields (issue 13 item 2): a TZK2-D-like camera on a synthetic Gaia catalog to G 16.

The catalog is built by ``tests/deep_catalog.py`` (Hipparcos-2 stars plus synthetic faint stars with
proper motions, written as the Gaia archive writes CSV) and imported with :func:`dzc.catalog.import_catalog`;
the simulator sees the same sky, moved to the date by the proper motions. Truth: the true catalog id
of every detection and the astronomical station of the simulation.
"""

from __future__ import annotations

import numpy as np
import pytest
from deep_catalog import write_synthetic_gaia

from dzc.astrometry import Site, instant_from_iso, zenith_icrs
from dzc.catalog import import_catalog, load_catalog
from dzc.cycle import CycleInput, FrameInput, solve_cycle
from dzc.positioning import position_cycle, station_shift_arcsec
from dzc.simulate import CycleSpec, simulate_cycle

#: TZK2-D: 1530 x 1020 px of 9 um behind 1020 mm (1.82"/px, 46' x 31'), stars detected to G 14
TZK2D = dict(width_px=1530, height_px=1020, pixel_size_um=9.0, focal_length_mm=1020.0, mag_limit=14.0,
             catalog="deep13", centroid_noise_px=0.1, interval_s=20.0)
START_UTC = "2025-11-15T13:00:00"


@pytest.fixture(scope="module")
def deep_sky(tmp_path_factory):
    """A synthetic Gaia catalog to G 16 around the cycle's zenith path (1.4 deg: the zenith moves
    0.5 deg either side during a cycle of 16 frames 20 s apart), imported under a temporary cache."""
    mp = pytest.MonkeyPatch()
    folder = tmp_path_factory.mktemp("deep13")
    mp.setenv("DZC_CACHE_DIR", str(folder / "cache"))
    load_catalog.cache_clear()
    spec = CycleSpec(**TZK2D)
    mid = instant_from_iso("2025-11-15T13:02:30")
    z = zenith_icrs(mid, Site.from_deg(spec.lat_deg, spec.lon_deg))
    ra, dec = np.rad2deg(np.arctan2(z[1], z[0])) % 360, np.rad2deg(np.arcsin(z[2]))
    path = write_synthetic_gaia(folder / "field.csv", "csv", ra_deg=ra, dec_deg=dec, radius_deg=1.4, g_max=16.0,
                                seed=13)
    import_catalog(path, "deep13")
    yield load_catalog("deep13")
    load_catalog.cache_clear()
    mp.undo()


def _solve(catalog, mode="common", cycle_mag_limit="spec", **kw):
    sim = simulate_cycle(CycleSpec(**{**TZK2D, "start_utc": START_UTC, **kw}))
    frames = tuple(FrameInput(f.position, f.time_utc, f.rotation_deg, f.xy_px, f.flux, f.tilt_arcsec)
                   for f in sim.frames)
    mag = sim.spec.mag_limit if cycle_mag_limit == "spec" else cycle_mag_limit
    cycle = CycleInput(sim.manifest_site, sim.camera, frames, catalog=sim.spec.catalog, mag_limit=mag)
    return sim, cycle, solve_cycle(cycle, mode, catalog=catalog)


def _check_ids(sim, result, min_kept=0.95, min_detections=100):
    n_det = [len(f.xy_px) for f in sim.frames]
    assert min(n_det) >= min_detections, n_det  # a deep field: every frame holds 100-250 detections
    for fr, res in zip(sim.frames, result.frames):
        assert res.status == "identified", (fr.position, res.reason)
        got = res.ids != 0
        assert np.all(res.ids[got] == fr.true_id[got]), fr.position
        assert got.sum() >= min_kept * np.sum(fr.true_id > 0), (fr.position, got.sum())


def test_tzk2d_cycle_identified_and_station_within_50_mas(deep_sky):
    """Every frame identified (common-star cycle), none wrong, the station within 0.05" of the truth."""
    sim, cycle, result = _solve(deep_sky, tilt_max_arcsec=5.0, false_fraction=0.05, missing_fraction=0.05, seed=1)
    _check_ids(sim, result)
    st = position_cycle(cycle, result, catalog=deep_sky)
    assert st, st
    err = station_shift_arcsec(st.lat_deg, st.lon_deg, sim.true_site.lat_deg, sim.true_site.lon_deg)
    assert np.all(np.abs(err) < 0.05), err


def test_tzk2d_frames_identified_on_their_own_with_the_whole_catalog(deep_sky):
    """Independent frames against the catalog to G 16 (no magnitude limit written): four times more
    catalog stars than detections, all frames identified, none wrong."""
    sim, _cycle, result = _solve(deep_sky, "independent", cycle_mag_limit=None, seed=2,
                                 n_frames=4, rotations_deg=(0.0, 90.0, 180.0, 270.0))
    _check_ids(sim, result, min_kept=0.9)


@pytest.mark.slow
@pytest.mark.parametrize("seed", [3, 4, 5])
def test_tzk2d_stress(deep_sky, seed):
    """False detections (10 %, as bright as any star), missed stars, tilts, 0.3 px noise, focal 5 % off."""
    sim, _cycle, result = _solve(deep_sky, tilt_max_arcsec=8.0, false_fraction=0.1, missing_fraction=0.1,
                                 centroid_noise_px=0.3, focal_error_frac=0.05, seed=seed)
    _check_ids(sim, result, min_kept=0.9)


def test_random_detections_on_a_deep_field_are_never_identified(deep_sky):
    """Hundreds of uniformly scattered detections against the catalog to G 16: the chance-match
    probability at the frame's density refuses every one (no ids)."""
    from dzc.identification import field_stars, identify_frame

    sim = simulate_cycle(CycleSpec(**{**TZK2D, "start_utc": START_UTC, "n_frames": 1, "rotations_deg": (0.0,)}))
    fld = field_stars(deep_sky, sim.camera, instant_from_iso(sim.frames[0].time_utc), sim.manifest_site)
    rng = np.random.default_rng(13)
    for n in (30, 150, 500):
        det = rng.uniform((0, 0), (1529, 1019), (n, 2))
        flux = 10 ** rng.uniform(2, 6, n)
        sol = identify_frame(det[np.argsort(-flux)], fld, (1530, 1020), det_flux=np.sort(flux)[::-1])
        assert not sol and sol.reason, n


def test_small_square_field_of_0_3_deg(deep_sky):
    """1024 x 1024 px behind 1770 mm (0.3 deg, 30-55 stars to G 14): the sky leaves the field within
    four frames, so most frames share few stars with an anchor; every frame identified, none wrong."""
    sim, _cycle, result = _solve(deep_sky, width_px=1024, height_px=1024, focal_length_mm=1770.0, seed=6)
    _check_ids(sim, result, min_detections=20)


def test_large_rectangular_field_of_8_deg():
    """4096 x 2732 px behind 264 mm (8 x 5.3 deg) on Hipparcos-2 to mag 9, focal length written 7 %
    long: every frame identified, none wrong, >= 99 % of the stars kept, the fitted focal length
    within 0.1 %. The frame model is exact out to the corners (tangent plane on the optical axis):
    a star is dropped only for its own centroid noise, never one less than 2 sigma (0.2 px) off."""
    sim = simulate_cycle(CycleSpec(width_px=4096, height_px=2732, focal_length_mm=264.0, mag_limit=9.0,
                                   focal_error_frac=0.07, false_fraction=0.1, tilt_max_arcsec=8.0, seed=8))
    frames = tuple(FrameInput(f.position, f.time_utc, f.rotation_deg, f.xy_px, f.flux, f.tilt_arcsec)
                   for f in sim.frames)
    result = solve_cycle(CycleInput(sim.manifest_site, sim.camera, frames, mag_limit=9.0), "common")
    _check_ids(sim, result, min_kept=0.9, min_detections=40)
    stars = [fr.true_id > 0 for fr in sim.frames]
    kept = [res.ids != 0 for res in result.frames]
    assert sum(k.sum() for k in kept) >= 0.99 * sum(s.sum() for s in stars)
    for fr, s, k in zip(sim.frames, stars, kept):
        noise_px = np.hypot(*(fr.xy_px - fr.true_xy_px)[s & ~k].T)  # the dropped stars' own centroid errors
        assert np.all(noise_px > 2.0 * sim.spec.centroid_noise_px), (fr.position, noise_px)
    assert abs(result.stats["focal_length_px"] / sim.true_focal_length_px - 1) < 1e-3


def test_large_field_frame_model_is_exact_to_the_corners():
    """A noise-free 8 x 5.3 deg frame identified on its own: with the tangent plane on the optical axis
    the affine fit reproduces the simulator's pixels (an exact gnomonic projection of the observed
    places) to < 0.005 px out to the corners, and keeps every star. On the matched stars' mean
    (the fallback without a principal point, 150 px off the centre here) it left 0.6 px there."""
    from dzc.identification import field_stars, identify_frame

    sim = simulate_cycle(CycleSpec(width_px=4096, height_px=2732, focal_length_mm=264.0, mag_limit=9.0,
                                   centroid_noise_px=0.0, n_frames=1, rotations_deg=(0.0,), seed=8))
    fr, cam = sim.frames[0], sim.camera
    fld = field_stars(load_catalog("hip2"), cam, instant_from_iso(fr.time_utc), sim.manifest_site, mag_limit=9.0)
    sol = identify_frame(fr.xy_px, fld, (cam.width_px, cam.height_px), det_flux=fr.flux, principal_px=cam.principal_px)
    assert sol and np.all(sol.ids == fr.true_id[sol.det_index])
    assert sol.n_matched == np.sum(fr.true_id > 0)
    pred = sol.transform.apply(sol.field.XY[sol.field_index])
    err_px = np.hypot(*(pred - fr.true_xy_px[sol.det_index]).T)
    corner = np.hypot(*(fr.true_xy_px[sol.det_index] - cam.center_px).T) > 2000.0  # 4.0-4.8 deg off the axis
    assert corner.sum() >= 3 and err_px.max() < 0.005, (corner.sum(), err_px.max())
