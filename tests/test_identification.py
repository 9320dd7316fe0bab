"""Single-frame identification (issue 2): stress sweep, never a wrong id, the pieces."""

from __future__ import annotations

import numpy as np
import pytest

from dzc.astrometry import instant_from_iso
from dzc.catalog import load_catalog
from dzc.identification import (
    AffineTransform,
    IdentifyConfig,
    TriangleIndex,
    build_triangles,
    field_stars,
    fit_affine,
    fit_similarity,
    identify_frame,
    log10_false_alarm,
    match_unique,
)
from dzc.simulate import CycleSpec, simulate_cycle
from dzc.units import PX

SHAPE = (4096, 4096)


def stress_spec(rng: np.random.Generator, seed: int, **overrides) -> CycleSpec:
    """A random frame under all stress conditions of issue 2 at once."""
    month, day, hour = rng.integers(1, 13), rng.integers(1, 29), rng.integers(0, 24)
    kw = dict(
        lat_deg=float(rng.uniform(-70, 70)),
        lon_deg=float(rng.uniform(-180, 180)),
        start_utc=f"2024-{month:02d}-{day:02d}T{hour:02d}:{rng.integers(0, 60):02d}:00",
        n_frames=1,
        rotations_deg=(float(rng.uniform(0, 360)),),
        azimuth0_deg=float(rng.uniform(0, 360)),
        parity=int(rng.choice([1, -1])),
        focal_error_frac=float(rng.uniform(-0.01, 0.01)),
        site_error_deg=0.5,
        false_fraction=0.4,
        missing_fraction=0.25,
        centroid_noise_px=0.3,
        tilt_max_arcsec=10.0,
        seed=seed,
    )
    kw.update(overrides)
    return CycleSpec(**kw)


def identify_sim(sim, config=IdentifyConfig()):
    fr = sim.frames[0]
    cat = load_catalog(sim.spec.catalog)
    fld = field_stars(cat, sim.camera, instant_from_iso(fr.time_utc), sim.manifest_site, mag_limit=sim.spec.mag_limit)
    return fr, identify_frame(fr.xy_px, fld, SHAPE, config, fr.flux)


def sweep(n_frames: int, seed: int):
    rng = np.random.default_rng(seed)
    identified = wrong = n_true = n_correct = 0
    failures = []
    for k in range(n_frames):
        sim = simulate_cycle(stress_spec(rng, seed * 100000 + k))
        fr, sol = identify_sim(sim)
        if not sol:
            failures.append(sol.reason)
            continue
        identified += 1
        truth = fr.true_id[sol.det_index]
        wrong += int(np.sum(sol.ids != truth))
        n_true += int(np.sum(fr.true_id > 0))
        n_correct += int(np.sum(sol.ids == truth))
    return identified, wrong, n_true, n_correct, failures


def test_stress_sweep_identifies_frames_and_never_a_wrong_star():
    n = 1000
    identified, wrong, n_true, n_correct, failures = sweep(n, seed=11)
    assert wrong == 0
    assert identified >= 0.99 * n, failures
    assert n_correct >= 0.95 * n_true


@pytest.mark.slow
def test_stress_sweep_large():
    n = 5000
    identified, wrong, n_true, n_correct, failures = sweep(n, seed=12)
    assert wrong == 0
    assert identified >= 0.99 * n, failures
    assert n_correct >= 0.95 * n_true


def test_random_detections_are_never_identified():
    """Pure noise (uniform detections) must fail, not produce ids."""
    rng = np.random.default_rng(5)
    cat = load_catalog("hip2")
    sim = simulate_cycle(CycleSpec(n_frames=1, rotations_deg=(0.0,), seed=5))
    fld = field_stars(cat, sim.camera, instant_from_iso(sim.frames[0].time_utc), sim.manifest_site, mag_limit=10.5)
    for _ in range(40):
        det = rng.uniform(0, 4095, (int(rng.integers(10, 60)), 2))
        sol = identify_frame(det, fld, SHAPE)
        assert not sol
        assert sol.reason


def test_a_frame_of_another_sky_region_is_not_identified():
    rng = np.random.default_rng(8)
    for k in range(10):
        sim = simulate_cycle(stress_spec(rng, 900 + k, site_error_deg=0.0))
        other = simulate_cycle(stress_spec(rng, 950 + k, site_error_deg=0.0, lat_deg=sim.spec.lat_deg + 20.0))
        fr = other.frames[0]
        cat = load_catalog("hip2")
        fld = field_stars(cat, sim.camera, instant_from_iso(sim.frames[0].time_utc), sim.manifest_site, mag_limit=10.5)
        assert not identify_frame(fr.xy_px, fld, SHAPE)


@pytest.mark.parametrize("seed", [3, 4])
def test_frame_with_few_stars_fails_cleanly_and_with_enough_succeeds(seed):
    """The same frame cut to its k brightest catalog stars: below ``min_matches`` it cannot be
    identified (and says why); with 15 it must be, with every id right."""
    sim = simulate_cycle(CycleSpec(n_frames=1, rotations_deg=(0.0,), seed=seed))
    fr = sim.frames[0]
    cat = load_catalog("hip2")
    fld = field_stars(cat, sim.camera, instant_from_iso(fr.time_utc), sim.manifest_site, mag_limit=10.5)
    true = np.nonzero(fr.true_id > 0)[0]  # brightest first
    need = IdentifyConfig().min_matches
    assert len(true) >= 15
    for k in (3, need - 1):
        keep = true[:k]
        sol = identify_frame(fr.xy_px[keep], fld, SHAPE, IdentifyConfig(), fr.flux[keep])
        assert not sol, k
        assert any(word in sol.reason for word in ("star", "triangle", "detection")), sol.reason
    keep = true[:15]
    sol = identify_frame(fr.xy_px[keep], fld, SHAPE, IdentifyConfig(), fr.flux[keep])
    assert sol and sol.n_matched >= need
    assert np.array_equal(sol.ids, fr.true_id[keep][sol.det_index])


def test_solution_reports_chance_probability_and_counts():
    sim = simulate_cycle(CycleSpec(n_frames=1, rotations_deg=(10.0,), false_fraction=0.2, seed=2))
    fr, sol = identify_sim(sim)
    assert sol
    assert sol.log10_false_alarm < -6
    assert sol.stats.triangles_built > 0
    assert 0 < sol.stats.triangle_comparisons < sol.stats.triangles_built
    assert sol.rms_px < 0.3 * PX


def test_azimuth_of_ccd_x_axis_from_affine():
    """Inverted image: a camera whose +x axis points to azimuth A has a1 = -f sin A, b1 = -f cos A."""
    f = 66666.7
    for az_deg in (0.0, 30.0, 90.0, 200.0):
        a = np.deg2rad(az_deg)
        x_axis = np.array([np.sin(a), np.cos(a)])  # (east, north) components
        y_axis = np.array([-np.cos(a), np.sin(a)])  # right-handed with z up
        matrix = -f * np.array([x_axis, y_axis])
        t = AffineTransform(matrix, np.zeros(2))
        assert np.isclose(np.rad2deg(t.azimuth_rad), az_deg % 360, atol=1e-9)
        assert t.parity == 1


def test_fit_affine_and_similarity_recover_known_transforms():
    rng = np.random.default_rng(0)
    XY = rng.uniform(-2000, 2000, (30, 2))
    matrix = np.array([[0.99, -0.12], [0.11, 1.01]])
    offset = np.array([2047.5, 2001.25])
    xy = XY @ matrix.T + offset
    fit = fit_affine(XY, xy)
    assert np.allclose(fit.matrix, matrix, atol=1e-12) and np.allclose(fit.offset, offset, atol=1e-8)
    assert not fit_affine(XY[:2], xy[:2])
    assert not fit_affine(np.column_stack([XY[:, 0], 2 * XY[:, 0]]), xy)  # collinear
    for parity in (1, -1):
        theta = 0.7
        m = np.array([[np.cos(theta), -np.sin(theta)], [np.sin(theta), np.cos(theta)]]) @ np.diag([1.0, parity]) * 1.005
        sim = fit_similarity(XY, XY @ m.T + offset, parity)
        assert np.allclose(sim.matrix, m, atol=1e-12)
        assert sim.parity == parity


def test_triangle_index_finds_a_scaled_rotated_copy():
    rng = np.random.default_rng(1)
    cat = rng.uniform(-2000, 2000, (25, 2))
    theta, scale = 1.1, 1.008
    rot = np.array([[np.cos(theta), -np.sin(theta)], [np.sin(theta), np.cos(theta)]]) * scale
    obs = (cat[[3, 7, 11, 19]] @ rot.T) + 500.0 + rng.normal(0, 0.3, (4, 2))
    index = TriangleIndex.build(build_triangles(cat, 100.0, 6000.0))
    tri_obs = build_triangles(obs, 100.0, 6000.0)
    oi, ci = index.candidates(tri_obs, 0.015, 3.0)
    found = {tuple(sorted(index.triangles.vertices[c])) for c in ci}
    expected = {tuple(sorted(np.array([3, 7, 11, 19])[t])) for t in tri_obs.vertices}
    assert expected <= found
    assert len(oi) < len(index.triangles) * len(tri_obs)  # the index prunes


def test_match_unique_refuses_ambiguous_pairs():
    pred = np.array([[100.0, 100.0], [200.0, 200.0], [300.0, 300.0]])
    det = np.array([[100.5, 100.0], [200.4, 200.0], [200.0, 200.6], [500.0, 500.0]])
    pi, di, d = match_unique(pred, det, 1.5)
    assert list(pi) == [0] and list(di) == [0]  # star 1 has two detections: left alone
    # a detection claimed by two predictions is ambiguous
    pi, di, _ = match_unique(np.array([[10.0, 10.0], [11.0, 10.0]]), np.array([[10.5, 10.0]]), 1.0)
    assert len(pi) == 0


def test_false_alarm_probability_behaves():
    area = 4096.0**2
    weak = log10_false_alarm(3, 30, 40, 1.5, area, 1000)
    strong = log10_false_alarm(15, 30, 40, 1.5, area, 1000)
    assert strong < -30 < weak <= 0
    assert log10_false_alarm(15, 30, 40, 1.5, area, 10) < strong  # fewer trials, smaller


def test_star_lists_with_another_origin_and_y_up_are_identified():
    """A star list measured from the sensor centre with y pointing up (another lab's convention)."""
    cat = load_catalog("hip2")
    for k in range(8):
        sim = simulate_cycle(CycleSpec(n_frames=1, rotations_deg=(k * 37.0,), seed=k, site_error_deg=0.3,
                                       false_fraction=0.2))
        fr = sim.frames[0]
        xy = fr.xy_px - 2047.5
        xy[:, 1] *= -1
        fld = field_stars(cat, sim.camera, instant_from_iso(fr.time_utc), sim.manifest_site)
        sol = identify_frame(xy, fld, SHAPE, det_flux=fr.flux)
        assert sol and sol.transform.parity == -1
        assert np.all(sol.ids == fr.true_id[sol.det_index])
        assert sol.n_matched >= 0.95 * np.sum(fr.true_id > 0)


def test_screen_matches_takes_each_detections_own_error():
    """A faint star of a broad PSF scatters more than the bright ones that set the robust sigma:
    with its measured error it stays; without, or beyond the eq. 7 radius, it goes."""
    from dzc.identification.solve import screen_matches

    rng = np.random.default_rng(4)
    r = rng.normal(0.0, 0.03, (20, 2))
    r[7] = (0.45, -0.3)  # 0.54 px off: within 3.3 sigma of a 0.18 px error, far beyond the bright stars' scatter
    r[11] = (1.7, 0.2)  # beyond the eq. 7 radius whatever its error
    err = np.full((20, 2), 0.03)
    err[7] = (0.18, 0.15)
    err[11] = (2.0, 2.0)
    mag = np.linspace(5, 9, 20)
    plain = screen_matches(r, 1.5, None, mag)
    own = screen_matches(r, 1.5, None, mag, err)
    assert not plain[7] and own[7]
    assert not plain[11] and not own[11]
    assert plain[np.r_[0:7, 8:11, 12:20]].all() and own[np.r_[0:7, 8:11, 12:20]].all()
    assert np.array_equal(screen_matches(r, 1.5, None, mag, np.full((20, 2), np.nan)), plain)  # unknown errors


def test_quick_first_tier_gives_the_ids_of_the_tiers_after_it(monkeypatch):
    """The first tier (10 detections, 16 catalog stars) identifies most frames with fewer triangles, and
    every frame gets the ids the remaining tiers give without it (15 % false, 10 % missing detections);
    a first-tier hypothesis that only one triangle pair supports is left to the next tier."""
    from dataclasses import replace

    import dzc.identification.solve as solve
    from dzc.bench import _frames

    config = IdentifyConfig()
    without = replace(config, triangle_tiers=config.triangle_tiers[1:])
    cat = load_catalog("hip2")
    quick = 0
    for sim, fr, inst in _frames(40, seed=11, first_seed=500):
        fld = field_stars(cat, sim.camera, inst, sim.manifest_site, mag_limit=sim.spec.mag_limit)
        shape = (sim.camera.width_px, sim.camera.height_px)
        a = identify_frame(fr.xy_px, fld, shape, config, det_flux=fr.flux)
        b = identify_frame(fr.xy_px, fld, shape, without, det_flux=fr.flux)
        assert a and b
        assert np.array_equal(a.det_index, b.det_index) and np.array_equal(a.ids, b.ids)
        assert np.all(a.ids == fr.true_id[a.det_index])
        quick += a.stats.triangles_built < b.stats.triangles_built
    assert quick >= 34  # ~99 % of such frames are identified by the first tier
    # a lone triangle's coincidence in the first tier is not refined: the next tier identifies the frame
    sim, fr, inst = _frames(1, seed=11, first_seed=500)[0]
    fld = field_stars(cat, sim.camera, inst, sim.manifest_site, mag_limit=sim.spec.mag_limit)
    vote, seen = solve._vote, []

    def one_vote_first(*args):
        best = vote(*args)
        if not seen:
            best = (1,) + tuple(best[1:])
        seen.append(best[0])
        return best

    attempts = []
    with_ = solve._identify_with
    monkeypatch.setattr(solve, "_vote", one_vote_first)
    monkeypatch.setattr(solve, "_identify_with", lambda *a, **k: attempts.append(with_(*a, **k)) or attempts[-1])
    sol = identify_frame(fr.xy_px, fld, (sim.camera.width_px, sim.camera.height_px), config, det_flux=fr.flux)
    assert sol and len(attempts) == 2 and seen[0] == 1
    assert not attempts[0] and "only 1 triangle pairs agree" in attempts[0].reason
    assert np.all(sol.ids == fr.true_id[sol.det_index])
