"""The common-star cycle (issue 3): reduction model signs, robustness, counts, fallbacks."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from dzc.astrometry import instant_from_iso, seconds_between
from dzc.catalog import load_catalog
from dzc.cycle import CycleConfig, CycleInput, FrameInput, solve_cycle
from dzc.identification import IdentifyConfig, field_stars, identify_frame
from dzc.reduction import ReductionModel, psi_from_matrix
from dzc.simulate import CycleSpec, seed_schedule, simulate_cycle
from dzc.units import DEG, PX

HARD = dict(tilt_max_arcsec=10.0, principal_offset_px=(60.0, -70.0), collimation_arcsec=(60.0, -30.0),
            rotation_error_deg=0.3, focal_error_frac=0.01, false_fraction=0.2, missing_fraction=0.1)


def cycle_input(sim, **kw) -> CycleInput:
    frames = tuple(FrameInput(f.position, f.time_utc, f.rotation_deg, f.xy_px, f.flux, f.tilt_arcsec) for f in sim.frames)
    return CycleInput(sim.manifest_site, sim.camera, frames, mag_limit=sim.spec.mag_limit, **kw)


def score(sim, result):
    """(wrong ids, fraction of catalog stars identified); frames cut short in a test keep their first truths."""
    wrong = n_true = n_correct = 0
    for fr, res in zip(sim.frames, result.frames):
        got = res.ids != 0
        if len(res.ids) != len(fr.true_id):
            if len(res.ids) > len(fr.true_id) or np.any(got):  # replaced detections must stay unidentified
                wrong += int(np.sum(got))
            continue
        wrong += int(np.sum(res.ids[got] != fr.true_id[got]))
        n_true += int(np.sum(fr.true_id > 0))
        n_correct += int(np.sum(res.ids[got] == fr.true_id[got]))
    return wrong, n_correct / max(1, n_true)


@pytest.mark.parametrize("parity", [1, -1])
def test_reduction_model_lands_where_apparent_places_put_the_star(parity):
    """Pins the sign of the Earth rotation (eqs. 18-19) and of the instrument turn (eq. 24)."""
    sim = simulate_cycle(CycleSpec(parity=parity, centroid_noise_px=0.0, principal_offset_px=(40.0, -25.0),
                                   collimation_arcsec=(30.0, -20.0), azimuth0_deg=33.0, seed=4))
    a = sim.frames[8]
    fld = field_stars(load_catalog("hip2"), sim.camera, instant_from_iso(a.time_utc), sim.manifest_site, mag_limit=10.5)
    sol = identify_frame(a.xy_px, fld, (4096, 4096))
    model = ReductionModel(sim.true_focal_length_px, a.rotation_pixel_px, sim.manifest_site.lat_rad, parity)
    psi = psi_from_matrix(sol.transform.matrix, parity)
    for k in (0, 7, 9, 15):  # 400 s back to 350 s ahead, rotations 0 to 180 deg apart
        b = sim.frames[k]
        pred = model.predict(a.xy_px, psi, seconds_between(a.time_utc, b.time_utc), b.rotation_deg - a.rotation_deg)
        common, ia, ib = np.intersect1d(a.true_id, b.true_id, return_indices=True)
        keep = common > 0
        assert keep.sum() >= 8
        assert np.max(np.abs(pred[ia[keep]] - b.xy_px[ib[keep]])) < 0.1 * PX
        # the opposite Earth-rotation sign would be off by far more
        wrong = model.predict(a.xy_px, psi, -seconds_between(a.time_utc, b.time_utc), b.rotation_deg - a.rotation_deg)
        if abs(seconds_between(a.time_utc, b.time_utc)) > 100:
            assert np.max(np.abs(wrong[ia[keep]] - b.xy_px[ib[keep]])) > 50 * PX


@pytest.fixture(scope="module")
def hard_cycle():
    sim = simulate_cycle(CycleSpec(seed=21, **HARD))
    return sim, solve_cycle(cycle_input(sim), "common"), solve_cycle(cycle_input(sim), "independent")


def test_common_mode_identifies_every_frame_without_a_wrong_star(hard_cycle):
    sim, common, independent = hard_cycle
    for result in (common, independent):
        assert all(r.status == "identified" for r in result.frames)
        wrong, frac = score(sim, result)
        assert wrong == 0
        assert frac >= 0.95
    assert common.anchors == (9, 10)
    assert common.stats["n_fallbacks"] == 0


def test_most_stars_of_non_anchor_frames_are_common(hard_cycle):
    sim, common, _ = hard_cycle
    for r in common.frames:
        if r.position in (9, 10):
            assert set(r.methods[r.ids != 0]) == {"anchor"}
            continue
        n_id = int((r.ids != 0).sum())
        assert r.stats["n_common"] + r.stats["n_new"] == n_id
        assert r.stats["n_common"] > 0.4 * n_id
        assert r.stats["triangle_comparisons"] == 0
    total_common = common.stats["n_common"]
    total_new = common.stats["n_new"]
    assert total_common > total_new


def test_common_residuals_after_refit_stay_within_3_px(hard_cycle):
    _, common, _ = hard_cycle
    for r in common.frames:
        if r.common_residual_px is not None:
            assert r.stats["common_residual_max_px"] <= 3.0 * PX
            assert np.max(np.abs(r.common_residual_px)) <= 0.6 * PX  # 0.1 px noise: ~6 sigma at most


def test_common_mode_needs_far_fewer_triangle_comparisons(hard_cycle):
    _, common, independent = hard_cycle
    assert common.stats["triangle_comparisons"] * 3 < independent.stats["triangle_comparisons"]
    assert common.stats["triangles_built"] * 3 < independent.stats["triangles_built"]


def test_rotation_pixel_found_from_opposite_anchors(hard_cycle):
    sim, common, _ = hard_cycle
    z = common.model.rotation_pixel_px
    # in tilt-corrected pixels the vertical, and so the turn, is at the true principal point
    truth = sim.true_principal_px
    assert np.hypot(*(z - truth)) < 3.0 * PX
    assert abs(common.model.focal_length_px / sim.true_focal_length_px - 1) < 1e-4


def test_rotation_pixel_is_where_both_anchors_see_the_same_direction(hard_cycle):
    """The rotation pixel (solved forwards, Gauss-Newton on the vertical's tangent coordinates) against an
    independent inverse solution: the pixel whose two anchors' inverse affine + inverse gnomonic
    projection give the same ENU direction, by scipy's least squares."""
    from scipy.optimize import least_squares

    from dzc.identification.field import tangent_basis
    from dzc.reduction import rotation_pixel_from_anchors

    sim, common, _ = hard_cycle
    by_pos = {fr.position: fr for fr in common.frames}
    a, b = (by_pos[k].solution for k in common.anchors)
    f_px = sim.camera.focal_length_px

    def direction(sol, z_px):
        e, n, c = tangent_basis(sol.field.center_enu)
        X, Y = np.linalg.solve(sol.transform.matrix, np.asarray(z_px) - sol.transform.offset) / f_px
        d = X * e + Y * n + c
        return d / np.linalg.norm(d)

    z = rotation_pixel_from_anchors(a.transform, a.field.center_enu, b.transform, b.field.center_enu, f_px)
    ref = least_squares(lambda zz: (direction(a, zz) - direction(b, zz)) * f_px, x0=np.array([2048.0, 2048.0]),
                        xtol=1e-15, ftol=1e-15, gtol=1e-15).x
    assert np.hypot(*(z - ref)) < 1e-6 * PX


def test_rotation_pixel_unknown_by_100_px_with_close_anchors():
    """Anchors 5 and 6 turn by 22.5 deg only: the rotation pixel cannot be solved, coarse voting copes."""
    sim = simulate_cycle(CycleSpec(seed=22, **{**HARD, "principal_offset_px": (70.0, 70.0)}))
    result = solve_cycle(cycle_input(sim, anchors=(5, 6)), "common")
    assert all(r.status == "identified" for r in result.frames)
    assert score(sim, result)[0] == 0
    assert result.stats["n_fallbacks"] == 0
    assert result.stats["n_common"] > result.stats["n_new"]


def test_wrong_rotation_sign_falls_back_and_says_why():
    sim = simulate_cycle(CycleSpec(seed=23, tilt_max_arcsec=5.0))
    frames = list(cycle_input(sim).frames)
    frames[2] = replace(frames[2], rotation_deg=-frames[2].rotation_deg + 17.0)  # a bad manifest entry
    cyc = replace(cycle_input(sim), frames=tuple(frames))
    result = solve_cycle(cyc, "common")
    bad = result.frames[2]
    assert bad.status == "identified"
    assert "fallback_reason" in bad.stats and "did not fit" in bad.stats["fallback_reason"]
    assert score(sim, result)[0] == 0


def test_bad_time_falls_back_or_is_absorbed_without_wrong_ids():
    sim = simulate_cycle(CycleSpec(seed=24))
    frames = list(cycle_input(sim).frames)
    from astropy.time import Time, TimeDelta

    frames[0] = replace(frames[0], time_utc=(Time(frames[0].time_utc) + TimeDelta(900, format="sec")).isot)
    result = solve_cycle(replace(cycle_input(sim), frames=tuple(frames)), "common")
    wrong, _ = score(sim, result)
    assert wrong == 0
    # 900 s is 3 deg of sky: the prediction from the anchors cannot fit; the frame says so and is
    # identified on its own, in the part of its field the wrong time still overlaps, every id right
    bad = result.frames[0]
    assert "did not fit" in bad.stats["fallback_reason"] and bad.anchor is None
    assert bad.status == "identified" and (bad.ids != 0).sum() >= IdentifyConfig().min_matches
    assert result.stats["n_fallbacks"] == 1  # the other frames are not affected


def test_frames_with_few_stars_and_a_failed_frame_do_not_stop_the_cycle():
    sim = simulate_cycle(CycleSpec(seed=25, **HARD))
    frames = list(cycle_input(sim).frames)
    frames[0] = replace(frames[0], xy_px=frames[0].xy_px[:4], flux=frames[0].flux[:4])  # clouds
    frames[1] = replace(frames[1], xy_px=np.empty((0, 2)), flux=np.empty(0), failure="no stars detected")
    result = solve_cycle(replace(cycle_input(sim), frames=tuple(frames)), "common")
    assert result.frames[1].status == "failed" and result.frames[1].reason == "no stars detected"
    assert score(sim, result)[0] == 0
    assert sum(r.status == "identified" for r in result.frames) >= 14


def test_anchors_are_chosen_when_9_and_10_are_absent():
    spec = CycleSpec(seed=26, n_frames=8, rotations_deg=tuple(seed_schedule(8)), **HARD)
    sim = simulate_cycle(spec)
    result = solve_cycle(cycle_input(sim), "common")
    assert result.anchors_chosen and len(result.anchors) == 2
    assert all(r.status == "identified" for r in result.frames)
    assert score(sim, result)[0] == 0


def test_failed_anchor_is_replaced():
    sim = simulate_cycle(CycleSpec(seed=27))
    frames = list(cycle_input(sim).frames)
    rng = np.random.default_rng(0)
    frames[8] = replace(frames[8], xy_px=rng.uniform(0, 4095, (30, 2)), flux=np.ones(30))  # anchor 9 is garbage
    result = solve_cycle(replace(cycle_input(sim), frames=tuple(frames)), "common")
    assert result.frames[8].status == "failed"
    assert 9 not in result.anchors and len(result.anchors) == 2
    assert sum(r.status == "identified" for r in result.frames) == 15
    assert score(sim, result)[0] == 0


def test_latitude_from_anchor_common_stars_when_site_is_not_trusted():
    sim = simulate_cycle(CycleSpec(seed=28, lat_deg=45.0, tilt_max_arcsec=3.0, anchors=(1, 16)))
    site = replace(sim.manifest_site, lat_rad=sim.manifest_site.lat_rad + 2.0 * DEG)
    cyc = replace(cycle_input(sim, anchors=(1, 16)), site=site)
    result = solve_cycle(cyc, "common", CycleConfig(trust_site_latitude=False))
    assert abs(result.model.lat_rad - sim.true_site.lat_rad) < 0.2 * DEG
    assert all(r.status == "identified" for r in result.frames)
    assert score(sim, result)[0] == 0


def test_star_lists_from_the_centre_with_y_up_turn_the_other_way_and_still_solve():
    """Another lab's star lists: origin at the sensor centre, y up. The image then turns against
    the manifest's rotation sense; every frame is still found by common stars, with a note."""
    sim = simulate_cycle(CycleSpec(seed=3, **HARD))
    frames = []
    for f in sim.frames:
        xy = f.xy_px - 2047.5
        xy[:, 1] *= -1
        frames.append(FrameInput(f.position, f.time_utc, f.rotation_deg, xy, f.flux, None))
    result = solve_cycle(CycleInput(sim.manifest_site, sim.camera, tuple(frames), mag_limit=10.5), "common")
    assert all(r.status == "identified" for r in result.frames)
    wrong, frac = score(sim, result)
    assert wrong == 0 and frac >= 0.95
    assert result.stats["n_fallbacks"] == 0 and result.stats["n_common"] > result.stats["n_new"]
    noted = [r for r in result.frames if "note" in r.stats]
    assert noted and all("reversed" in r.stats["note"] for r in noted)


def test_gaia_dr3_catalog_through_the_same_pipeline():
    sim = simulate_cycle(CycleSpec(seed=6, n_frames=4, rotations_deg=(0.0, 90.0, 180.0, 270.0), catalog="gaia-dr3",
                                   mag_limit=9.5, false_fraction=0.2))
    result = solve_cycle(cycle_input(sim, catalog="gaia-dr3"), "common")
    assert all(r.status == "identified" for r in result.frames)
    wrong, frac = score(sim, result)
    assert wrong == 0 and frac >= 0.95
    ids = np.concatenate([r.ids[r.ids != 0] for r in result.frames])
    assert np.all(np.abs(ids) > 0) and np.any(ids > 10**9)  # Gaia source_ids (and -HIP for the brightest)


# --------------------------------------------------------------------------- the batched common-star stage (issue 14)
def _table_pairs(px, py, det, frames, radius, use):
    """The full (rows, predictions, detections) distance table: what SortedDetections.pairs must find."""
    with np.errstate(invalid="ignore"):  # a detection at infinity
        dx = px[:, :, None] - det[frames][:, None, :, 0]
        dy = py[:, :, None] - det[frames][:, None, :, 1]
        within = (dx * dx + dy * dy <= (radius * radius)[:, None, None]) & use[:, :, None]
    return set(zip(*(a.tolist() for a in np.nonzero(within))))


@pytest.mark.parametrize("seed", range(4))
def test_sorted_detections_find_the_pairs_of_the_full_distance_table(seed):
    from dzc.identification.batch import SortedDetections, slots

    rng = np.random.default_rng(seed)
    n_det = rng.integers(0, 40, 7)
    n_det[0], n_det[1] = 40, max(n_det[1], 5)
    span = [4096.0, 3.0, 1e5, 0.0][seed]  # a sensor, a clump narrower than the radius, a wide field, one column
    dets = [rng.uniform(-0.5 * span, span, (n, 2)) for n in n_det]
    dets[1][:5] = dets[1][0] + rng.normal(0, 0.5, (5, 2))  # a tight group: several detections per prediction
    dets[0][7], dets[0][8] = np.nan, (np.inf, 1.0)  # detections nowhere
    det = np.full((len(dets), 40, 2), np.nan)
    rows, cols = slots(n_det)
    flat = np.concatenate(dets)
    det[rows, cols] = flat
    index = SortedDetections(flat, rows, cols, 40)
    frames = np.array([0, 1, 3, 6, 1])  # any frames, one twice
    pred = det[frames, :30] + rng.normal(0, 2.0, (len(frames), 30, 2))
    pred[:, 25:] = rng.uniform(-3 * span - 10, 3 * span + 10, (len(frames), 5, 2))  # far off the detections
    pred[2, 20] = np.nan
    radius = rng.uniform(0.5, 6.0, len(frames))
    if seed == 1:
        radius[:] = 50.0  # wider than the frames' band: windows reach the neighbours
    use = rng.random(pred.shape[:2]) < 0.8
    for u in (None, use):
        got = index.pairs(pred[..., 0], pred[..., 1], frames, radius, u)
        everyone = np.ones(use.shape, bool) if u is None else u
        want = _table_pairs(pred[..., 0], pred[..., 1], det, frames, radius, everyone)
        assert set(zip(*(a.tolist() for a in got))) == want
        assert len(got[0]) == len(want)  # each pair once


def test_detection_boxes_of_a_cycle_equal_detection_box_frame_by_frame():
    from dzc.cycle import _detection_boxes
    from dzc.identification.solve import detection_box

    rng = np.random.default_rng(5)
    levels = {1: rng.uniform(0, 4095, (30, 2)), 2: np.empty((0, 2)), 3: rng.uniform(-2048, 2047, (25, 2)),
              4: rng.uniform(10, 4000, (1, 2)), 5: rng.uniform(0, 5000, (12, 2))}
    boxes = _detection_boxes(levels, (4096, 4096))
    for pos, xy in levels.items():
        lo, hi = detection_box(xy, (4096, 4096))
        assert np.array_equal(boxes[pos][0], lo) and np.array_equal(boxes[pos][1], hi)


@pytest.mark.parametrize("parity", [1, -1])
def test_prediction_of_several_anchors_at_once_equals_one_anchor_at_a_time(parity):
    rng = np.random.default_rng(6)
    model = ReductionModel(9100.0, np.array([2010.0, 2075.0]), 0.61, parity)
    src = [rng.uniform(0, 4096, (25, 2)), rng.uniform(0, 4096, (9, 2))]
    psi = np.array([0.4, -2.1])
    dt, turn = rng.uniform(-500, 500, (7, 2)), rng.uniform(-360, 360, (7, 2))
    many = model.predict_sources(src, psi, dt, turn)
    assert many.shape == (7, 2, 25, 2) and np.all(np.isnan(many[:, 1, 9:]))
    for k in range(7):
        for a in range(2):
            one = model.predict(src[a], psi[a], dt[k, a], turn[k, a])
            assert np.allclose(many[k, a, :len(src[a])], one, rtol=0, atol=1e-9 * PX)


def test_batched_affine_fits_equal_fit_affine():
    from dzc.identification.batch import fit_affine_many
    from dzc.identification.transform import fit_affine

    rng = np.random.default_rng(7)
    n = [3, 9, 40, 2, 5]
    XY, xy, mask = np.zeros((5, 40, 2)), np.zeros((5, 40, 2)), np.zeros((5, 40), bool)
    for k, m in enumerate(n):
        XY[k, :m] = rng.uniform(-2000, 2000, (m, 2))
        xy[k, :m] = XY[k, :m] @ rng.normal(0, 1, (2, 2)).T + rng.uniform(-100, 100, 2) + rng.normal(0, 0.3, (m, 2))
        mask[k, :m] = True
    XY[4, :5, 1] = 3.0 * XY[4, :5, 0]  # collinear
    fits = fit_affine_many(XY, xy, mask)
    for k, m in enumerate(n):
        one = fit_affine(XY[k, :m], xy[k, :m])
        assert (fits[k] is None) == (not one)
        if one:
            assert np.allclose(fits[k].apply(XY[k, :m]), one.apply(XY[k, :m]), rtol=0, atol=1e-9 * PX)
            assert fits[k].rms_px == pytest.approx(one.rms_px, abs=1e-9) and fits[k].n_points == m


def test_batched_common_stars_give_the_frame_by_frame_results(monkeypatch):
    """Every frame's common stars, residuals and counts from the batched stage equal those of the
    frame-by-frame path (by_common_stars), on a cycle with a frame that falls back."""
    from dzc.cycle import _CycleSolver

    sim = simulate_cycle(CycleSpec(seed=23, tilt_max_arcsec=5.0))
    frames = list(cycle_input(sim).frames)
    frames[2] = replace(frames[2], rotation_deg=-frames[2].rotation_deg + 17.0)  # one frame falls back
    cyc = replace(cycle_input(sim), frames=tuple(frames))
    fast = solve_cycle(cyc, "common")
    monkeypatch.setattr(_CycleSolver, "_by_common_stars_many", lambda self, todo: [
        self.results.__setitem__(f.position, self.by_common_stars(f)) for f in todo])
    slow = solve_cycle(cyc, "common")
    assert fast.stats["n_fallbacks"] == slow.stats["n_fallbacks"] == 1
    for a, b in zip(fast.frames, slow.frames):
        assert (a.status, a.reason, a.anchor) == (b.status, b.reason, b.anchor)
        assert np.array_equal(a.ids, b.ids) and list(a.methods) == list(b.methods)
        assert np.allclose(a.residual_px, b.residual_px, rtol=0, atol=1e-9 * PX, equal_nan=True)
        assert np.array_equal(a.outlier_ids, b.outlier_ids)
        for name in ("n_common", "n_new", "n_outlier_stars", "fallback_reason"):
            assert a.stats.get(name) == b.stats.get(name), name
        for name in ("common_residual_max_px", "common_residual_rms_px", "prediction_max_px", "prediction_rms_px"):
            assert a.stats.get(name, 0.0) == pytest.approx(b.stats.get(name, 0.0), abs=1e-9), name
        if a.common_det_index is not None:
            assert np.array_equal(a.common_det_index, b.common_det_index)
            assert np.allclose(a.common_residual_px, b.common_residual_px, rtol=0, atol=1e-9 * PX)
            assert np.allclose(a.common_predicted_xy_px, b.common_predicted_xy_px, rtol=0, atol=1e-9 * PX)


def test_a_start_fit_the_batch_finds_degenerate_is_made_by_fit_affine(monkeypatch):
    """Where the batched fit of a frame's common stars is degenerate, fit_affine of that frame decides (and
    says why it fails): with every batched fit called degenerate the cycle comes out the same."""
    import dzc.cycle as cycle_module

    sim = simulate_cycle(CycleSpec(seed=24, tilt_max_arcsec=5.0))
    fast = solve_cycle(cycle_input(sim), "common")
    monkeypatch.setattr(cycle_module, "fit_affine_many", lambda XY, xy, mask: [None] * len(XY))
    slow = solve_cycle(cycle_input(sim), "common")
    assert fast.stats["n_common"] == slow.stats["n_common"] > 0
    for a, b in zip(fast.frames, slow.frames):
        assert np.array_equal(a.ids, b.ids) and list(a.methods) == list(b.methods)
        assert a.stats.get("fallback_reason") == b.stats.get("fallback_reason")


def test_second_pass_with_the_first_pass_matches_keeps_its_fit(monkeypatch):
    """Where the second eq. 7 pass finds the first pass's matches again (the usual case), the batch keeps
    the first pass's fit instead of refitting: the solutions are refine_solution's, frame by frame."""
    import dzc.cycle as cycle_module
    import dzc.identification.batch as batch
    from dzc.identification import IdentifyStats, RefineOptions, refine_solution

    calls = []
    monkeypatch.setattr(cycle_module, "refine_many", lambda *a: calls.append(a) or batch.refine_many(*a))
    sim = simulate_cycle(CycleSpec(seed=1, lat_deg=-33.9, lon_deg=18.4, start_utc="2025-02-15T20:00:00",
                                   tilt_max_arcsec=8.0, principal_offset_px=(30.0, -20.0),
                                   collimation_arcsec=(60.0, 0.0), false_fraction=0.2, missing_fraction=0.1,
                                   rotation_error_deg=0.1))
    solve_cycle(cycle_input(sim), "common")
    starts, dets, fields, shape, config, boxes, fluxes, errs = calls[0]
    sigmas, matches = [], []
    robust, unique = batch._robust_sigma, batch.SortedDetections.unique
    monkeypatch.setattr(batch, "_robust_sigma", lambda *a: sigmas.append(1) or robust(*a))
    monkeypatch.setattr(batch.SortedDetections, "unique", lambda *a, **k: matches.append(1) or unique(*a, **k))
    many = batch.refine_many(starts, dets, fields, shape, config, boxes, fluxes, errs)
    assert len(matches) == 3 and len(sigmas) == 1  # two passes and the verification matched, one fitted
    for k, got in enumerate(many):
        ref = refine_solution(starts[k], dets[k], fields[k], shape, config,
                              RefineOptions(n_trials=1, recenter=False, box=boxes[k], det_err_px=errs[k]),
                              stats=IdentifyStats(), det_flux=fluxes[k])
        assert bool(got) == bool(ref)
        for name in ("det_index", "field_index", "outlier_det_index", "outlier_field_index"):
            assert np.array_equal(getattr(got, name), getattr(ref, name)), name
        assert got.sigma_px == pytest.approx(ref.sigma_px, rel=1e-9)
        assert np.allclose(got.transform.matrix, ref.transform.matrix, rtol=0, atol=1e-12)
        assert np.allclose(got.residual_px, ref.residual_px, rtol=0, atol=1e-9 * PX)
    # the cycle hands over its FrameDetections (shared with the common-star test); plain arrays give the same
    assert isinstance(dets, batch.FrameDetections)
    plain = batch.refine_many(starts, [np.array(d) for d in dets], fields, shape, config, boxes, fluxes, errs)
    for got, ref in zip(many, plain, strict=True):
        assert bool(got) == bool(ref)
        for name in ("det_index", "field_index", "outlier_det_index", "outlier_field_index", "residual_px"):
            assert np.array_equal(getattr(got, name), getattr(ref, name)), name
        assert np.array_equal(got.transform.matrix, ref.transform.matrix) and got.sigma_px == ref.sigma_px


def test_fields_of_many_instants_equal_field_one_by_one():
    """SkyPatch.fields (every frame's stars taken out at once) gives field's stars and places, bit for bit."""
    from dzc.identification.field import sky_patch

    sim = simulate_cycle(CycleSpec(seed=5, n_frames=6))
    cat = load_catalog("hip2")
    instants = [instant_from_iso(f.time_utc) for f in sim.frames]
    patch = sky_patch(cat, sim.camera, instants, sim.manifest_site, mag_limit=sim.spec.mag_limit)
    for radius in (None, 0.02):
        for one, many in zip((patch.field(i, sim.camera, radius) for i in instants),
                             patch.fields(instants, sim.camera, radius)):
            assert len(one) == len(many) > 0
            for name in ("catalog_index", "ids", "mag", "enu", "center_enu", "XY"):
                assert np.array_equal(getattr(one, name), getattr(many, name)), name
            assert one.focal_length_px == many.focal_length_px


def test_row_pick_is_fancy_indexing_row_by_row():
    from dzc.identification.batch import row_pick

    rng = np.random.default_rng(0)
    a = rng.normal(size=(5, 7))
    index = rng.integers(0, 7, size=(5, 4))
    assert np.array_equal(row_pick(a, index), a[np.arange(5)[:, None], index])
    assert row_pick(np.zeros((0, 3)), np.zeros((0, 2), np.intp)).shape == (0, 2)


def test_patch_propagation_is_propagate_bit_for_bit():
    """astrometry.propagate (erfa.ufunc.pmsafe's status read by dzc) gives erfa.pmsafe's own numbers, parallax-0
    stars included."""
    import warnings

    import erfa

    from dzc.astrometry import propagate
    from dzc.units import MAS

    cat = load_catalog("hip2")
    stars = cat.stars[cat.cone(np.array([0.0, 0.6, 0.8]), 0.1)]
    assert np.any(stars["parallax_mas"] <= 0)
    dec = np.asarray(stars["dec_rad"], float)
    with np.errstate(all="ignore"), warnings.catch_warnings():
        warnings.simplefilter("ignore", erfa.ErfaWarning)
        ra2, dec2, _pmr2, _pmd2, px2, _rv2 = erfa.pmsafe(
            np.asarray(stars["ra_rad"], float), dec,
            np.asarray(stars["pm_ra_cosdec_mas_yr"], float) * MAS / np.cos(dec),
            np.asarray(stars["pm_dec_mas_yr"], float) * MAS,
            np.clip(np.asarray(stars["parallax_mas"], float), 0.0, None) / 1000.0, 0.0,
            *erfa.epj2jd(cat.epoch_jyear), *erfa.epj2jd(2025.7))
    for got, ref in zip(propagate(stars, cat.epoch_jyear, 2025.7), (ra2, dec2, px2)):
        assert np.array_equal(got, ref)
