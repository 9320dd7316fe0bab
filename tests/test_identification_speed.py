"""The fast paths of identification (issue 14 item 5) give what the direct computations give.

Each vectorised piece is checked against an independent, plainly written reference on varied
inputs (fixed seeds): the triangle index against the all-pairs definition of eq. 5, the
hypothesis clustering against an all-pairs count, the batched predictions and catalog fields
against the per-frame ones, and a whole cycle with the batched steps against the same cycle
solved frame by frame (ids, methods, station).
"""

from __future__ import annotations

from itertools import combinations

import numpy as np
import pytest

from dzc.astrometry import instant_from_iso
from dzc.catalog import load_catalog
from dzc.cycle import CycleInput, FrameInput, _CycleSolver, solve_cycle
from dzc.identification import TriangleIndex, build_triangles, fit_affine, fit_similarity
from dzc.identification.field import sky_patch
from dzc.identification.matching import (distance_table, match_in_pairs, match_in_table, match_unique, near_pairs,
                                         pairs_moved)
from dzc.identification.solve import CLUSTER_BRUTE_MAX, _cluster
from dzc.identification.transform import (similarity_batch, similarity_from_params, similarity_rows_passing_bound,
                                          similarity_rows_rms, similarity_rows_shared, similarity_rows_shifts,
                                          solve_2x2)
from dzc.identification.triangles import triangle_sides
from dzc.positioning import position_cycle
from dzc.reduction import ReductionModel, common_stars_direct_many, match_common_stars
from dzc.simulate import CycleSpec, simulate_cycle
from dzc.units import PX


def _sides_reference(xy: np.ndarray, min_side: float, max_side: float):
    """Triangles by a loop over index triples and a plain sort (the definition)."""
    sides, verts = [], []
    for tri in combinations(range(len(xy)), 3):
        opp = [np.hypot(*(xy[tri[(k + 1) % 3]] - xy[tri[(k + 2) % 3]])) for k in range(3)]
        if min(opp) >= min_side and max(opp) <= max_side:
            order = sorted(range(3), key=lambda k: opp[k])
            sides.append([opp[k] for k in order])
            verts.append([tri[k] for k in order])
    return np.array(sides).reshape(-1, 3), np.array(verts, int).reshape(-1, 3)


@pytest.mark.parametrize("seed", range(4))
def test_triangles_are_those_of_the_definition(seed):
    rng = np.random.default_rng(seed)
    xy = rng.uniform(0, 4096, (int(rng.integers(3, 16)), 2))
    tri = build_triangles(xy, 150.0, 5000.0)
    sides, verts = _sides_reference(xy, 150.0, 5000.0)
    assert np.allclose(tri.sides, sides, rtol=0, atol=1e-9 * PX)
    assert np.array_equal(tri.vertices, verts)


def _candidates_reference(obs, cat, scale_tolerance, eps):
    """Eq. 5 over all (observed, catalog) pairs: every log side within the ball, side ratios agreeing."""
    lo, lc = np.log(obs.sides), np.log(cat.sides)
    radius = np.log1p(scale_tolerance) + eps / obs.sides[:, 0]
    near = np.abs(lo[:, None, :] - lc[None, :, :]).max(axis=2) <= radius[:, None]
    ratio = obs.sides[:, None, :] / cat.sides[None, :, :]
    spread = ratio.max(axis=2) - ratio.min(axis=2)
    ok = near & (spread <= 2.0 * eps / obs.sides[:, :1] + 1e-12)
    return set(zip(*map(list, np.nonzero(ok))))


@pytest.mark.parametrize("seed", range(6))
@pytest.mark.parametrize("scale_tolerance, eps", [(0.015, 3.0), (0.105, 3.0), (0.105, 15.0)])
def test_triangle_index_finds_exactly_the_pairs_of_eq5(seed, scale_tolerance, eps):
    """A field of 12-30 stars, a frame showing some of them turned, scaled and noisy plus false ones."""
    rng = np.random.default_rng(100 + seed)
    cat_xy = rng.uniform(-2500, 2500, (int(rng.integers(12, 31)), 2))
    theta, scale = rng.uniform(0, 2 * np.pi), 1.0 + rng.uniform(-scale_tolerance, scale_tolerance)
    rot = scale * np.array([[np.cos(theta), -np.sin(theta)], [np.sin(theta), np.cos(theta)]])
    seen = rng.permutation(len(cat_xy))[:10]
    obs_xy = np.vstack([cat_xy[seen] @ rot.T + 2048 + rng.normal(0, 0.4, (10, 2)),
                        rng.uniform(0, 4096, (3, 2))])
    cat = build_triangles(cat_xy, 120.0 / (1 + scale_tolerance), 5800.0 * (1 + scale_tolerance))
    obs = build_triangles(obs_xy, 120.0, 5800.0)
    oi, ci = TriangleIndex.build(cat).candidates(obs, scale_tolerance, eps)
    got = set(zip(oi.tolist(), ci.tolist()))
    assert len(got) == len(oi)  # no pair twice
    assert got == _candidates_reference(obs, cat, scale_tolerance, eps)


def test_triangles_of_coincident_points_match_nothing():
    """With no shortest side (``min_side`` 0) a repeated point makes zero sides: those triangles have
    no shape and are never candidates; the others are found as eq. 5 says."""
    rng = np.random.default_rng(7)
    cat_xy = rng.uniform(0, 4000, (15, 2))
    cat_xy[3] = cat_xy[4]
    obs_xy = cat_xy[:10] + rng.normal(0, 0.2, (10, 2))
    obs_xy[6] = obs_xy[7]
    cat, obs = build_triangles(cat_xy, 0.0, 6000.0), build_triangles(obs_xy, 0.0, 6000.0)
    oi, ci = TriangleIndex.build(cat).candidates(obs, 0.015, 3.0)
    assert len(oi) > 0 and np.all(obs.sides[oi, 0] > 0) and np.all(cat.sides[ci, 0] > 0)
    with np.errstate(divide="ignore", invalid="ignore"):
        ref = {(o, c) for o, c in _candidates_reference(obs, cat, 0.015, 3.0)
               if obs.sides[o, 0] > 0 and cat.sides[c, 0] > 0}  # (eq. 5's tolerance eps / 0 would admit all)
    assert set(zip(oi.tolist(), ci.tolist())) == ref


def _cluster_reference(params, parity, shape_px):
    """Votes and members of the largest group by an all-pairs loop (first maximum wins, as argmax)."""
    w, h = shape_px
    ref = np.array([[0.0, 0.0], [0.5 * w, 0.0], [0.0, 0.5 * h]])
    feats = []
    for a, b, tx, ty in params:
        pts = [(a * x - b * parity * y + tx, b * x + a * parity * y + ty) for x, y in ref]
        feats.append([p[0] for p in pts] + [p[1] for p in pts])
    feats = np.array(feats)
    members = [np.flatnonzero(np.abs(feats - f).max(axis=1) <= 15.0) for f in feats]
    best = int(np.argmax([len(m) for m in members]))
    return len(members[best]), members[best]


@pytest.mark.parametrize("n, n_true", [(1, 1), (40, 40), (60, 25), (120, 117), (200, 160),
                                        (CLUSTER_BRUTE_MAX + 90, 70)])
def test_hypothesis_clustering_matches_an_all_pairs_count(n, n_true):
    rng = np.random.default_rng(n)
    true = np.array([0.93, 0.36, 1500.0, -800.0])
    params = np.column_stack([rng.uniform(-1, 1, (n, 2)), rng.uniform(-5000, 5000, (n, 2))])
    params[:n_true] = true + rng.normal(0, [1e-4, 1e-4, 2.0, 2.0], (n_true, 4))
    params = params[rng.permutation(n)]
    for parity in (1, -1):
        votes, members = _cluster(params, parity, (4096, 4096))
        ref_votes, ref_members = _cluster_reference(params, parity, (4096, 4096))
        assert votes == ref_votes
        assert np.array_equal(np.sort(members), ref_members)


@pytest.mark.parametrize("seed", range(4))
def test_deferred_vertices_and_logs_are_those_of_the_sorted_triangles(seed):
    """triangle_sides sorts the sides alone and the vertices on demand: the triangles, vertices (ties
    included: points on a grid) and logarithms of the sides are those of the definition."""
    rng = np.random.default_rng(40 + seed)
    xy = rng.uniform(0, 4096, (int(rng.integers(3, 25)), 2))
    if seed % 2:
        xy = np.round(xy / 512) * 512  # equal sides
    sides, verts = _sides_reference(xy, 150.0, 5000.0)
    tri = triangle_sides(xy, 150.0, 5000.0, logs=True)
    assert np.allclose(tri.sides, sides, rtol=0, atol=1e-9 * PX)
    assert np.array_equal(tri.vertices(), verts)
    rows = rng.integers(0, len(verts), 30)
    assert np.array_equal(tri.vertices(rows), verts[rows])
    assert np.array_equal(tri.log_sides, np.log(tri.sides))


@pytest.mark.parametrize("seed", range(6))
def test_matching_on_a_distance_table_equals_match_unique(seed):
    """One distance table gives match_unique's pairs on both sides of its brute-force limit (a
    matrix, or the k-d tree's rule: a radius it excludes, ambiguity from nearest detections only)."""
    rng = np.random.default_rng(60 + seed)
    for n_pred, n_det in [(30, 40), (150, 60), (200, 120)]:
        det = rng.uniform(0, 1000, (n_det, 2))
        pred = np.vstack([det[rng.integers(0, n_det, n_pred // 2)] + rng.normal(0, 1.5, (n_pred // 2, 2)),
                          rng.uniform(0, 1000, (n_pred - n_pred // 2, 2))])
        for radius in (1.5, 4.5, 6.0):
            want = match_unique(pred, det, radius)
            got = match_in_table(distance_table(pred, det), radius)
            assert np.array_equal(got[0], want[0]) and np.array_equal(got[1], want[1])


@pytest.mark.parametrize("parity", (1, -1))
def test_the_closed_form_bound_counts_every_set_the_rms_test_passes(parity):
    """similarity_rows_passing_bound never undercounts: each set whose rms passes (near the limit
    too) passes the bound."""
    rng = np.random.default_rng(80 + parity)
    k, eps = 3000, 3.0
    XY = rng.uniform(-2000, 2000, (2, 3, k))
    scale, turn = rng.uniform(0.9, 1.1, k), rng.uniform(0, 2 * np.pi, k)
    c, s = scale * np.cos(turn), scale * np.sin(turn)
    Y = parity * XY[1]
    xy = np.stack([c * XY[0] - s * Y, s * XY[0] + c * Y]) + rng.uniform(-1000, 1000, (2, 1, k))
    xy += rng.normal(0, 1, xy.shape) * rng.uniform(0, 2 * eps, k)  # from exact to well beyond the limit
    shared = similarity_rows_shared(XY, xy)
    rms = similarity_rows_rms(shared, parity)[2]
    limit = np.sqrt(2.0) * eps
    assert 0 < np.count_nonzero(rms <= limit) < k
    for j in range(0, k, 7):  # set by set: a bound per set
        one = similarity_rows_shared(XY[:, :, j:j + 1], xy[:, :, j:j + 1])
        assert similarity_rows_passing_bound(one, parity, limit) >= int(rms[j] <= limit)
    assert similarity_rows_passing_bound(shared, parity, limit) >= np.count_nonzero(rms <= limit)


def test_both_ways_to_the_side_logarithms_agree(monkeypatch):
    """Few points take the logarithms of the sorted sides, more those of the distances: the same numbers."""
    import dzc.identification.triangles as triangles

    rng = np.random.default_rng(70)
    for n in (4, 9, 12, 16):
        xy = rng.uniform(0, 4096, (n, 2))
        xy[1] = xy[0] + (100.0, 0.0)  # a side below the range: some triangles left out
        few = triangle_sides(xy, 200.0, 5000.0, logs=True)
        monkeypatch.setattr(triangles, "FEW_POINTS_FOR_SIDE_LOGS", 0)
        many = triangle_sides(xy, 200.0, 5000.0, logs=True)
        monkeypatch.undo()
        for name in ("sides", "triples", "opposite", "log_sides"):
            assert np.array_equal(getattr(few, name), getattr(many, name))


@pytest.mark.parametrize("seed", range(4))
def test_matching_on_near_pairs_equals_the_table(seed):
    """The pairs a refinement keeps from its first table give that table's matches after the
    predictions moved less than the margin (both sides of the brute-force limit, a subset of the
    predictions, exact ties), and decline when they moved farther."""
    rng = np.random.default_rng(90 + seed)
    for n_pred, n_det in [(30, 40), (150, 60), (200, 120)]:
        det = rng.uniform(0, 300, (n_det, 2))
        pred0 = np.vstack([det[rng.integers(0, n_det, n_pred // 2)] + rng.normal(0, 2.0, (n_pred // 2, 2)),
                           rng.uniform(0, 300, (n_pred - n_pred // 2, 2))])
        pred0[:4], det[:4] = np.round(pred0[:4]), np.round(det[:4])  # equal distances
        near = near_pairs(distance_table(pred0, det), pred0, 9.0)
        inside = rng.random(n_pred) < 0.6
        for move_px in (0.0, 0.3, 1.0):
            pred = pred0 + rng.normal(0, move_px / 3, pred0.shape).clip(-move_px / 2, move_px / 2)
            moved = pairs_moved(near, pred, det)
            table = distance_table(pred, det)
            for radius in (1.5, 4.5, 6.0):
                assert radius <= moved.reach_px
                want = match_in_table(table, radius)
                got = match_in_pairs(moved, radius)
                assert np.array_equal(got[0], want[0]) and np.array_equal(got[1], want[1])
                cand = inside.nonzero()[0]
                want_a, want_b = match_in_table(table.take(cand, axis=0), radius)
                got_a, got_b = match_in_pairs(moved, radius, inside)
                assert np.array_equal(got_a, cand[want_a]) and np.array_equal(got_b, want_b)
        assert pairs_moved(near, pred0 + 9.5, det) is None


def test_two_by_two_solve_equals_numpys():
    rng = np.random.default_rng(8)
    for _ in range(2000):
        m = rng.normal(0, 1, (2, 2)) * 10 ** rng.uniform(-4, 4)
        v = rng.normal(0, 1, 2) * 10 ** rng.uniform(-4, 4)
        assert solve_2x2(m, v) == np.linalg.solve(m, v[:, None])[:, 0].tolist()


@pytest.mark.parametrize("seed", range(3))
def test_single_set_fits_equal_the_batch_fits(seed):
    rng = np.random.default_rng(seed)
    for n in (3, 4, 9, 40):
        XY = rng.uniform(-2000, 2000, (n, 2))
        xy = XY @ rng.normal(0, 1, (2, 2)).T + rng.uniform(-100, 100, 2) + rng.normal(0, 0.3, (n, 2))
        fast, batch = fit_affine(XY, xy), fit_affine(XY, xy, np.ones(n))  # weighted: the batch path
        assert np.allclose(fast.apply(XY), batch.apply(XY), rtol=0, atol=1e-9 * PX)
        assert fast.rms_px == pytest.approx(batch.rms_px, abs=1e-9)
        for parity in (1, -1):
            sim = fit_similarity(XY, xy, parity)
            params, rms = similarity_batch(XY[None], xy[None], parity)
            if n == 3:  # the triangles' fits, by rows (as _vote runs them): the same numbers
                shared = similarity_rows_shared(XY.T[:, :, None].copy(), xy.T[:, :, None].copy())
                a, b, rows_rms = similarity_rows_rms(shared, parity)
                shifts = similarity_rows_shifts(shared, parity, a, b, np.arange(1), np.empty((2, 1)))
                assert np.array_equal(np.column_stack([a, b, shifts[0], shifts[1]]), params)
                assert np.array_equal(rows_rms, rms)
            ref = similarity_from_params(params[0], parity)
            assert np.allclose(sim.apply(XY), ref.apply(XY), rtol=0, atol=1e-9 * PX)
            assert sim.rms_px == pytest.approx(float(rms[0]), abs=1e-9)


def test_batched_prediction_equals_one_frame_at_a_time():
    rng = np.random.default_rng(3)
    for parity in (1, -1):
        model = ReductionModel(9100.0, np.array([2010.0, 2075.0]), 0.61, parity)
        xy = rng.uniform(0, 4096, (25, 2))
        dt, turn = rng.uniform(-500, 500, 7), rng.uniform(-360, 360, 7)
        many = model.predict_sources([xy], np.array([0.4]), dt[:, None], turn[:, None])[:, 0]
        for k in range(7):
            assert np.allclose(many[k], model.predict(xy, 0.4, dt[k], turn[k]), rtol=0, atol=1e-9 * PX)


@pytest.mark.parametrize("seed", range(3))
def test_batched_common_star_test_equals_the_frame_by_frame_one(seed):
    """Where eq. 25 passes on the prediction as it stands, the batched test returns what
    match_common_stars returns; a prediction at the noise level always passes it."""
    rng = np.random.default_rng(seed)
    preds, dets, boxes, kinds = [], [], [], []
    for k in range(8):
        true = rng.uniform(0, 4096, (30, 2))
        error = [0.3, 0.3, 2.0, 40.0][k % 4]  # noise level, noise level, 2 px off, far off
        det = np.vstack([true[5:] + rng.normal(0, error, (25, 2)), rng.uniform(0, 4096, (int(rng.integers(0, 9)), 2))])
        det = det[rng.permutation(len(det))]
        preds.append(true)
        dets.append(det)
        boxes.append((np.zeros(2), np.full(2, 4095.0)))
        kinds.append(error)
    direct = common_stars_direct_many(np.array(preds), dets, boxes, common_radius_px=3.0, min_common=5)
    for pred, det, box, kind, fast in zip(preds, dets, boxes, kinds, direct):
        full = match_common_stars(pred, det, (4096, 4096), common_radius_px=3.0, min_common=5, box=box)
        if kind < 1.0:
            assert fast is not None
        if fast is not None:
            assert np.array_equal(fast[0], full[0]) and np.array_equal(fast[1], full[1])


def test_batched_catalog_fields_equal_one_frame_at_a_time():
    sim = simulate_cycle(CycleSpec(lat_deg=-33.9, lon_deg=18.4, seed=2))
    instants = [instant_from_iso(f.time_utc) for f in sim.frames]
    patch = sky_patch(load_catalog("hip2"), sim.camera, instants, sim.manifest_site, mag_limit=sim.spec.mag_limit)
    for radius in (None, 0.02):
        for inst, fld in zip(instants, patch.fields(instants, sim.camera, radius)):
            one = patch.field(inst, sim.camera, radius)
            assert np.array_equal(fld.ids, one.ids)
            assert np.allclose(fld.XY, one.XY, rtol=0, atol=1e-9 * PX)


def _cycle_input(sim) -> CycleInput:
    frames = tuple(FrameInput(f.position, f.time_utc, f.rotation_deg, f.xy_px, f.flux, f.tilt_arcsec)
                   for f in sim.frames)
    return CycleInput(sim.manifest_site, sim.camera, frames, mag_limit=sim.spec.mag_limit)


CYCLES = [
    dict(seed=31, tilt_max_arcsec=8.0, principal_offset_px=(30.0, -20.0), false_fraction=0.2, missing_fraction=0.1),
    dict(seed=32, parity=-1, lat_deg=-45.0, lon_deg=10.0, rotation_error_deg=0.3, false_fraction=0.3),
    dict(seed=33, lat_deg=62.0, principal_offset_px=(90.0, 60.0), collimation_arcsec=(60.0, -30.0),
         rotations_deg=tuple(float(x) for x in np.linspace(0.0, 337.5, 16))),
]


@pytest.mark.parametrize("spec", CYCLES, ids=["tilted", "mirrored-south", "far-axis-even-turns"])
def test_batched_cycle_gives_the_ids_and_station_of_the_frame_by_frame_cycle(spec, monkeypatch):
    """Predictions and catalog fields computed for all frames at once change nothing: the same cycle
    solved with them computed frame by frame has the same ids, methods and station."""
    sim = simulate_cycle(CycleSpec(**spec))
    cycle = _cycle_input(sim)
    fast = solve_cycle(cycle, "common")
    monkeypatch.setattr(_CycleSolver, "_predict_all", lambda self, frames: None)
    monkeypatch.setattr(_CycleSolver, "_prefetch_fields", lambda self, positions, narrow: None)
    monkeypatch.setattr(_CycleSolver, "_by_common_stars_many",  # refine_solution frame by frame
                        lambda self, frames: [self.results.__setitem__(f.position, self.by_common_stars(f))
                                              for f in frames])
    slow = solve_cycle(cycle, "common")
    assert fast.anchors == slow.anchors
    for a, b, fr in zip(fast.frames, slow.frames, sim.frames):
        assert np.array_equal(a.ids, b.ids)
        assert list(a.methods) == list(b.methods)
        got = a.ids != 0
        assert np.array_equal(a.ids[got], fr.true_id[got])  # and no wrong id
    st_fast, st_slow = position_cycle(cycle, fast), position_cycle(cycle, slow)
    assert st_fast.lat_deg == pytest.approx(st_slow.lat_deg, abs=1e-6 / 3600)
    assert st_fast.lon_deg == pytest.approx(st_slow.lon_deg, abs=1e-6 / 3600)


@pytest.mark.parametrize("seed", range(2))
def test_batched_refit_of_common_stars_equals_match_common_stars(seed):
    """Predictions a few pixels off (a rotation-axis pixel or angle slightly wrong: a similarity) take
    the refit of match_common_stars; the batched refit returns what it returns."""
    rng = np.random.default_rng(10 + seed)
    preds, dets, boxes = [], [], []
    for k in range(8):
        true = rng.uniform(200, 3900, (30, 2))
        ang, shift = rng.normal(0, 1e-3), rng.normal(0, 1.5, 2)  # up to ~4 px over the field
        rot = np.array([[np.cos(ang), -np.sin(ang)], [np.sin(ang), np.cos(ang)]])
        seen = (true - 2048.0) @ rot.T + 2048.0 + shift
        det = np.vstack([seen[4:] + rng.normal(0, 0.3, (26, 2)), rng.uniform(0, 4096, (int(rng.integers(0, 9)), 2))])
        preds.append(true)
        dets.append(det[rng.permutation(len(det))])
        boxes.append((np.zeros(2), np.full(2, 4095.0)))
    fast = common_stars_direct_many(np.array(preds), dets, boxes, common_radius_px=3.0, min_common=5, refit=True)
    assert sum(f is not None for f in fast) >= 4
    for pred, det, box, got in zip(preds, dets, boxes, fast):
        full = match_common_stars(pred, det, (4096, 4096), common_radius_px=3.0, min_common=5, box=box)
        if got is not None:
            assert np.array_equal(got[0], full[0]) and np.array_equal(got[1], full[1])


def test_batched_refinement_equals_refine_solution_frame_by_frame(monkeypatch):
    """refine_many gives, frame by frame, what refine_solution gives: the same matches, outliers,
    scatter and chance probability, or the same failure (starts shifted, detections replaced)."""
    import dzc.cycle as cycle_module
    from dzc.identification import IdentifyStats, RefineOptions, refine_solution
    from dzc.identification.batch import refine_many
    from dzc.identification.transform import AffineTransform

    calls = []
    monkeypatch.setattr(cycle_module, "refine_many", lambda *a: calls.append(a) or refine_many(*a))
    solve_cycle(_cycle_input(simulate_cycle(CycleSpec(**CYCLES[0]))), "common")
    starts, dets, fields, shape, config, boxes, fluxes, errs = calls[0]
    rng = np.random.default_rng(3)
    starts = [AffineTransform(s.matrix, s.offset + (rng.normal(0, 1.0, 2) if k % 3 == 0 else 0.0), s.rms_px,
                              s.n_points) for k, s in enumerate(starts)]
    dets = [np.where(np.arange(len(d))[:, None] % 4 == 0, rng.uniform(0, 4096, d.shape), d) if k % 4 == 1 else d
            for k, d in enumerate(dets)]
    errs = [np.full((len(d), 2), 0.25) if k % 2 else e for k, (d, e) in enumerate(zip(dets, errs))]
    many = refine_many(starts, dets, fields, shape, config, boxes, fluxes, errs)
    assert 0 < sum(not g for g in many) < len(many)  # both verdicts are compared
    for k, got in enumerate(many):
        ref = refine_solution(starts[k], dets[k], fields[k], shape, config,
                              RefineOptions(n_trials=1, recenter=False, box=boxes[k], det_err_px=errs[k]),
                              stats=IdentifyStats(), det_flux=fluxes[k])
        assert bool(got) == bool(ref)
        if not ref:
            assert got.reason == ref.reason
            continue
        for name in ("det_index", "field_index", "outlier_det_index", "outlier_field_index"):
            assert np.array_equal(getattr(got, name), getattr(ref, name)), name
        assert got.n_predicted == ref.n_predicted
        assert got.sigma_px == pytest.approx(ref.sigma_px, rel=1e-9)
        assert got.log10_false_alarm == pytest.approx(ref.log10_false_alarm, rel=1e-9, abs=1e-9)
        assert np.allclose(got.residual_px, ref.residual_px, rtol=0, atol=1e-9 * PX)


def test_triple_indices_are_itertools_combinations_in_order():
    from dzc.identification.triangles import triple_indices

    for n in (0, 1, 2, 3, 4, 7, 24, 41):
        ref = np.array(list(combinations(range(n), 3)), dtype=np.intp).reshape(-1, 3)
        got = triple_indices(n)
        assert got.dtype == np.intp and got.shape == ref.shape
        np.testing.assert_array_equal(got, ref)


@pytest.mark.parametrize("seed", range(4))
@pytest.mark.parametrize("n_cat", [12, 24, 30])
def test_catalog_triangles_left_in_place_give_the_same_candidates(seed, n_cat):
    """An index of uncompacted catalog triangles (``compact=False``: those outside the side range stay
    in the arrays, without a shape) finds the same candidate triangles, in the same order, as one of
    the compacted triangles; the two passes of vertices at once give those of one pass each."""
    from dzc.identification.triangles import paired_vertices

    rng = np.random.default_rng(300 + seed)
    cat_xy = rng.uniform(-2500, 2500, (n_cat, 2))
    cat_xy[1] = cat_xy[0] + rng.normal(0, 30.0, 2)  # short sides: some triangles outside the range
    theta = rng.uniform(0, 2 * np.pi)
    rot = 1.03 * np.array([[np.cos(theta), -np.sin(theta)], [np.sin(theta), np.cos(theta)]])
    obs_xy = np.vstack([cat_xy[:10] @ rot.T + 2048 + rng.normal(0, 0.4, (10, 2)), rng.uniform(0, 4096, (2, 2))])
    compact = triangle_sides(cat_xy, 108.0, 6400.0, logs=True)
    loose = triangle_sides(cat_xy, 108.0, 6400.0, logs=True, compact=False)
    assert len(loose.excluded) > 0 and len(loose) == len(compact)
    assert np.array_equal(loose.triangles().sides, compact.triangles().sides)
    assert np.array_equal(loose.triangles().vertices, compact.triangles().vertices)
    obs = triangle_sides(obs_xy, 120.0, 5800.0, logs=True)
    oi, ci = TriangleIndex.build(compact).candidates(obs, 0.105, 3.0)
    oj, cj = TriangleIndex.build(loose).candidates(obs, 0.105, 3.0)
    assert len(oi) > 0
    assert np.array_equal(oi, oj)
    assert np.array_equal(compact.vertices(ci), loose.vertices(cj))
    assert np.array_equal(compact.sides[ci], loose.sides[cj])
    first, second = paired_vertices(obs, oj, loose, cj)
    assert np.array_equal(first, obs.vertices(oj)) and np.array_equal(second, loose.vertices(cj))


@pytest.mark.parametrize("seed", range(5))
def test_a_match_decided_as_the_one_before_is_its_match(seed):
    """match_in_pairs_since gives match_in_pairs' pairs; a later match of the same pairs at moved
    predictions takes the earlier result only when the same pairs lie within its radius, and that
    result is what matching afresh gives."""
    from dzc.identification.matching import match_in_pairs_since

    rng = np.random.default_rng(400 + seed)
    det = rng.uniform(0, 2000, (int(rng.integers(20, 60)), 2))
    pred0 = np.vstack([det[: len(det) // 2] + rng.normal(0, 0.5, (len(det) // 2, 2)), rng.uniform(0, 2000, (30, 2))])
    near = near_pairs(distance_table(pred0, det), pred0, 9.0)
    pi, di, decision = match_in_pairs_since(near, 6.0)
    ref = match_in_pairs(near, 6.0)
    assert np.array_equal(pi, ref[0]) and np.array_equal(di, ref[1])
    for shift_px, radius in [(0.01, 1.5), (0.01, 6.0), (2.0, 1.5), (0.3, 3.0)]:
        moved = pairs_moved(near, pred0 + rng.normal(0, shift_px, pred0.shape), det)
        pj, dj, again = match_in_pairs_since(moved, radius, decision)
        fresh = match_in_pairs(moved, radius)
        assert np.array_equal(pj, fresh[0]) and np.array_equal(dj, fresh[1])
        assert (again is decision) == ((moved.d2 <= radius**2).tobytes() == (near.d2 <= 36.0).tobytes())


@pytest.mark.parametrize("seed", range(4))
def test_sorted_keys_are_those_of_the_argsort(seed):
    """The integer sort of the triangle index's keys orders the finite ones as argsort does (their
    order is unique), the +inf ones last; equal or nearly equal keys fall back to the argsort."""
    from dzc.identification.triangles import _sorted_keys

    rng = np.random.default_rng(500 + seed)
    n = int(rng.integers(3, 5000))
    key = np.floor(rng.uniform(-40, 0, n) / 0.01) * 256.0 + rng.uniform(-40, 0, n)
    key[rng.random(n) < 0.05] = np.inf
    key[:2] = [0.0, 1e-300]  # zero and a tiny positive key among the negative ones
    cases = [key, key.copy(), key.copy()]
    cases[1][5] = cases[1][9]  # a tie: the argsort's own order
    cases[2][7] = np.nextafter(cases[2][3], np.inf)  # neighbours no packed key resolves
    for k in cases:
        order, sorted_key = _sorted_keys(k)
        ref = k.argsort()
        assert np.array_equal(sorted_key, k[ref])
        finite = np.isfinite(sorted_key)
        assert np.array_equal(order[finite], ref[finite])
        assert np.array_equal(np.sort(order), np.arange(n))


def test_frozen_instance_is_the_dataclass_constructor():
    """The hot paths' construction of frozen dataclasses (one dict update) gives what ``__init__`` gives:
    equal instances with the same fields, still frozen, for every class built that way."""
    import dataclasses

    from dzc.identification.field import FieldStars
    from dzc.identification.solve import FrameSolution, IdentifyStats, RefineOptions
    from dzc.identification.transform import AffineTransform, frozen_instance
    from dzc.identification.triangles import TriangleIndex, TriangleSides

    rng = np.random.default_rng(600)
    fit = AffineTransform(rng.normal(size=(2, 2)), rng.normal(size=2), 0.25, 7)
    fld = FieldStars(np.arange(4), np.arange(4) + 10, rng.uniform(2, 6, 4), rng.normal(size=(4, 3)),
                     np.array([0.0, 0.0, 1.0]), rng.normal(size=(4, 2)), 5000.0)
    sides = triangle_sides(rng.uniform(0, 1000, (6, 2)), 1.0, 2000.0, logs=True)
    values = {
        AffineTransform: dataclasses.asdict(fit),
        RefineOptions: dict(coarse_radius_px=6.0, n_trials=12, recenter=False, box=None, det_tree=None,
                            det_err_px=None, n_given=3, principal_px=np.array([1.0, 2.0])),
        FrameSolution: dict(transform=fit, field=fld, det_index=np.arange(3), field_index=np.arange(3) + 1,
                            residual_px=np.zeros((3, 2)), n_predicted=4, log10_false_alarm=-9.5,
                            stats=IdentifyStats(1, 2, 3), outlier_det_index=np.empty(0, np.intp),
                            outlier_field_index=np.empty(0, np.intp), outlier_residual_px=np.empty((0, 2)),
                            sigma_px=0.3, match_radius_px=1.5),
        FieldStars: {f.name: getattr(fld, f.name) for f in dataclasses.fields(FieldStars)},
        TriangleSides: {f.name: getattr(sides, f.name) for f in dataclasses.fields(TriangleSides)},
        TriangleIndex: {f.name: getattr(TriangleIndex.build(sides), f.name) for f in dataclasses.fields(TriangleIndex)},
    }
    for cls, kw in values.items():
        assert set(kw) == {f.name for f in dataclasses.fields(cls)}
        made, ref = frozen_instance(cls, **kw), cls(**kw)
        assert type(made) is cls and made.__dict__.keys() == ref.__dict__.keys()
        assert all(getattr(made, k) is getattr(ref, k) for k in kw)
        with pytest.raises(dataclasses.FrozenInstanceError):
            made.__setattr__(next(iter(kw)), None)


@pytest.mark.parametrize("seed", range(3))
def test_recentring_about_the_zenith_is_the_general_rotation(seed):
    """A field about the zenith is re-centred without its (identity) tangent basis: the same new centre,
    theoretical coordinates and refit, to the bit, as the general rotation gives."""
    from dzc.identification.field import FieldStars, tangent_basis
    from dzc.identification.solve import _recentre

    rng = np.random.default_rng(700 + seed)
    enu = rng.normal([0, 0, 1], 0.03, (40, 3))
    enu /= np.linalg.norm(enu, axis=1)[:, None]
    f = 4000.0
    zen = FieldStars(np.arange(40), np.arange(40), np.zeros(40), enu, np.array([0.0, 0.0, 1.0]),
                     enu[:, :2] / enu[:, 2:3] * f, f)
    # the same field with a centre whose bytes differ (-0.0): the general path, the same rotation
    other = FieldStars(zen.catalog_index, zen.ids, zen.mag, enu, np.array([-0.0, 0.0, 1.0]), zen.XY, f)
    assert np.array_equal(tangent_basis(other.center_enu), np.eye(3))
    start = fit_similarity(zen.XY[:6], zen.XY[:6] * 0.98 + [2048.0, 2048.0], 1)
    det = zen.XY * 0.98 + [2048.0, 2048.0] + rng.normal(0, 0.2, zen.XY.shape)
    pairs = (np.arange(5, 35), np.arange(5, 35))
    for principal in (None, np.array([2000.0, 2100.0])):
        a = _recentre(start, zen, det, pairs, principal)
        b = _recentre(start, other, det, pairs, principal)
        assert a[0].center_enu.tobytes() == b[0].center_enu.tobytes() and a[0].XY.tobytes() == b[0].XY.tobytes()
        assert a[1].matrix.tobytes() == b[1].matrix.tobytes() and a[2].tobytes() == b[2].tobytes()


@pytest.mark.parametrize("seed", range(3))
def test_triangle_sides_know_whether_every_side_is_positive(seed):
    """``TriangleSides.positive`` is the test the index and its search would make (a zero side among
    coincident points), and the candidates found with it are those found without."""
    from dataclasses import replace

    rng = np.random.default_rng(800 + seed)
    xy = rng.uniform(0, 1000, (12, 2))
    if seed:
        xy[3] = xy[7]  # coincident points: zero sides
    obs = triangle_sides(xy, 0.0 if seed else 50.0, 2000.0, logs=True)
    assert obs.positive == bool(obs.sides[:, 0].min() > 0)
    cat = triangle_sides(xy * 1.01, 0.0, 3000.0, logs=True, compact=False)
    with np.errstate(divide="ignore", invalid="ignore"):
        index = TriangleIndex.build(cat)
        unknown = TriangleIndex.build(replace(cat, positive=None))
    assert index.shape.tobytes() == unknown.shape.tobytes()
    got = index.candidates(obs, 0.105, 0.6)
    ref = unknown.candidates(replace(obs, positive=None), 0.105, 0.6)
    assert all(np.array_equal(g, r) for g, r in zip(got, ref)) and len(got[0]) > 0


def test_the_median_of_the_triangle_search_is_numpys():
    from dzc.identification.triangles import _median

    rng = np.random.default_rng(900)
    for n in (1, 2, 3, 10, 11, 120, 121, 600, 601, 1140, 1141):
        x = rng.normal(size=n)
        assert _median(x) == float(np.median(x))


@pytest.mark.parametrize("n", [3, 560, 1500, 1501, 2024])
def test_sorted_keys_either_way_are_the_argsorts(n):
    """Both ways of :func:`_sorted_keys` (the argsort up to ``ARGSORT_MAX_KEYS``, the integer sort beyond)
    give the argsort's sorted keys and its order of the finite ones."""
    from dzc.identification.triangles import ARGSORT_MAX_KEYS, _sorted_keys

    rng = np.random.default_rng(1000 + n)
    key = np.floor(rng.uniform(-3, 0, n) / 0.02) * 256.0 + rng.uniform(-3, 0, n)
    key[rng.random(n) < 0.05] = np.inf
    order, sorted_key = _sorted_keys(key)
    ref = key.argsort()
    finite = np.isfinite(sorted_key)
    assert np.array_equal(sorted_key, key[ref]) and np.array_equal(order[finite], ref[finite])
    assert (n <= ARGSORT_MAX_KEYS) == (n in (3, 560, 1500))
