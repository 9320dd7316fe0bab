"""Robust priors (issue 13 item 3): a written focal length up to 10 % off, the match radius from each
frame's own scatter, sparse fields decided by the chance-match probability.

The truth is the simulator's (true focal length, true catalog id of every detection); the checks are
in physical units (fraction of the focal length, stars kept, arcseconds of the station).
"""

from __future__ import annotations

import numpy as np
import pytest

from dzc.cycle import CycleInput, FrameInput, solve_cycle
from dzc.identification import IdentifyConfig
from dzc.identification.verify import log10_false_alarm
from dzc.positioning import position_cycle, station_shift_arcsec
from dzc.simulate import CycleSpec, simulate_cycle


def _solve(mode: str = "common", **spec_kw):
    sim = simulate_cycle(CycleSpec(**spec_kw))
    frames = tuple(FrameInput(f.position, f.time_utc, f.rotation_deg, f.xy_px, f.flux, f.tilt_arcsec)
                   for f in sim.frames)
    cycle = CycleInput(sim.manifest_site, sim.camera, frames, mag_limit=sim.spec.mag_limit)
    return sim, cycle, solve_cycle(cycle, mode)


def _counts(sim, result):
    """(frames identified, wrong ids, right ids, true stars detected) over the cycle."""
    wrong = right = n_true = 0
    for fr, res in zip(sim.frames, result.frames):
        got = res.ids != 0
        wrong += int(np.sum(got & (res.ids != fr.true_id)))
        right += int(np.sum(got & (res.ids == fr.true_id)))
        n_true += int(np.sum(fr.true_id > 0))
    return sum(r.status == "identified" for r in result.frames), wrong, right, n_true


@pytest.mark.parametrize("focal_error, seed", [(0.02, 1), (-0.05, 2), (0.10, 3)])
def test_focal_length_written_off_is_fitted(focal_error, seed):
    """Written 2 %, 5 %, 10 % off: every frame identified, none wrong, the fitted focal length (each
    frame's, the cycle's and the reduction model's) within 0.1 % of the truth."""
    sim, _cycle, result = _solve(focal_error_frac=focal_error, false_fraction=0.2, missing_fraction=0.1,
                                 tilt_max_arcsec=8.0, seed=seed)
    identified, wrong, right, n_true = _counts(sim, result)
    assert identified == 16 and wrong == 0
    assert right >= 0.95 * n_true
    f_true = sim.true_focal_length_px
    per_frame = np.array([r.stats["focal_length_px"] for r in result.frames])
    assert np.all(np.abs(per_frame / f_true - 1) < 1e-3), per_frame / f_true - 1
    assert abs(result.stats["focal_length_px"] / f_true - 1) < 1e-3
    assert abs(result.model.focal_length_px / f_true - 1) < 1e-3


def test_focal_length_10_percent_short_station_unchanged():
    """The focal length written 10 % short: the station as with the right one (the common-star path and
    the positioning use the fitted scale)."""
    spec = dict(false_fraction=0.1, tilt_max_arcsec=8.0, centroid_noise_px=0.05, seed=4)
    out = {}
    for err in (0.0, -0.10):
        sim, cycle, result = _solve(focal_error_frac=err, **spec)
        assert _counts(sim, result)[:2] == (16, 0)
        st = position_cycle(cycle, result)
        assert st
        out[err] = np.array(station_shift_arcsec(st.lat_deg, st.lon_deg, sim.true_site.lat_deg,
                                                 sim.true_site.lon_deg))
    assert np.all(np.abs(out[-0.10]) < 0.05), out
    assert np.all(np.abs(out[-0.10] - out[0.0]) < 0.01), out


@pytest.mark.parametrize("noise_px, seed", [(0.8, 5)])
def test_match_radius_follows_the_measured_scatter(noise_px, seed):
    """Centroid noise 0.8 px per axis (the eq. 7 radius of 0.3 px noise would keep 83 %): >= 95 % of the
    stars kept, none wrong; each frame reports the scatter it measured (from 20-40 stars: within 40 % of
    the truth, their median within 10 %)."""
    sim, _cycle, result = _solve(centroid_noise_px=noise_px, false_fraction=0.1, seed=seed)
    identified, wrong, right, n_true = _counts(sim, result)
    assert identified == 16 and wrong == 0
    assert right >= 0.95 * n_true, right / n_true
    sigma = np.array([r.stats["sigma_px"] for r in result.frames])
    assert np.all(np.abs(sigma / noise_px - 1) < 0.4), sigma
    assert abs(np.median(sigma) / noise_px - 1) < 0.1, sigma


@pytest.mark.slow
@pytest.mark.parametrize("noise_px", [0.5, 0.8, 1.2])
def test_match_radius_sweep(noise_px):
    for seed in range(6):
        sim, _cycle, result = _solve(centroid_noise_px=noise_px, false_fraction=0.2, missing_fraction=0.1,
                                     tilt_max_arcsec=8.0, seed=100 + seed)
        identified, wrong, right, n_true = _counts(sim, result)
        assert identified == 16 and wrong == 0
        assert right >= 0.95 * n_true


def test_sparse_field_solves_where_the_chance_probability_allows():
    """A mag <= 7.5 cycle (4-12 stars per frame): frames of 5 or more stars are identified, none wrong;
    a frame of fewer fails with the reason."""
    sim, _cycle, result = _solve(mag_limit=7.5, seed=6)
    identified, wrong, _right, _n = _counts(sim, result)
    assert wrong == 0
    n_true = np.array([int(np.sum(f.true_id > 0)) for f in sim.frames])
    ok = np.array([r.status == "identified" for r in result.frames])
    assert np.all(ok[n_true >= IdentifyConfig().min_matches + 1]), (n_true, ok)
    assert identified >= 12
    for r in result.frames:
        if r.status != "identified":
            assert r.reason


def test_chance_probability_leaves_out_the_hypothesis_stars():
    """The three stars of a triangle hypothesis match by construction: the probability with them left
    out equals the plain one for three fewer matches and predictions."""
    area = 4096.0**2
    assert log10_false_alarm(8, 30, 40, 1.5, area, 100, n_given=3) == pytest.approx(
        log10_false_alarm(5, 27, 40, 1.5, area, 100))
    assert log10_false_alarm(3, 30, 40, 1.5, area, 100, n_given=3) == 0.0


def test_fitted_focal_length_in_the_solution_and_the_result_document(tmp_path):
    """``dzc.solve`` on a manifest whose focal length is written 5 % long: the Solution and every frame
    report the fitted focal length (0.1 % of the truth), and the result document validates."""
    import dzc
    from dzc.io.results import validate_result
    from dzc.simulate import write_cycle

    sim = simulate_cycle(CycleSpec(focal_error_frac=0.05, false_fraction=0.1, seed=7))
    sol = dzc.solve(write_cycle(sim, tmp_path))
    true_mm = sim.spec.focal_length_mm
    assert abs(sol.focal_length_mm / true_mm - 1) < 1e-3
    assert all(abs(fr.focal_length_px / sim.true_focal_length_px - 1) < 1e-3 for fr in sol.frames)
    validate_result(sol.to_dict())


def _stress_sweep(n_frames: int, seed: int):
    """Single frames under every stress of issue 2 at once, plus a focal length written up to 10 % off
    and 0.1-1.0 px of centroid noise: (identified, wrong ids, right ids, true stars detected)."""
    from test_identification import identify_sim, stress_spec

    rng = np.random.default_rng(seed)
    identified = wrong = right = n_true = 0
    for k in range(n_frames):
        sim = simulate_cycle(stress_spec(rng, seed * 100000 + k, focal_error_frac=float(rng.uniform(-0.1, 0.1)),
                                         centroid_noise_px=float(rng.uniform(0.1, 1.0))))
        fr, sol = identify_sim(sim)
        n_true += int(np.sum(fr.true_id > 0))
        if sol:
            identified += 1
            truth = fr.true_id[sol.det_index]
            wrong += int(np.sum(sol.ids != truth))
            right += int(np.sum(sol.ids == truth))
    return identified, wrong, right, n_true


def test_stress_frames_with_scale_and_noise_never_give_a_wrong_star():
    identified, wrong, right, n_true = _stress_sweep(40, seed=21)
    assert wrong == 0 and identified >= 39
    assert right >= 0.95 * n_true


@pytest.mark.slow
def test_stress_frames_with_scale_and_noise_large():
    identified, wrong, right, n_true = _stress_sweep(1000, seed=22)
    assert wrong == 0 and identified >= 990
    assert right >= 0.95 * n_true
