"""The faster paths of positioning give the former results to the bit.

Frozen copies of the replaced code (the distortion fit's Gauss-Newton solve without the shared start,
``prepare_frames``' frame-by-frame space motion) are compared with the new code on varied inputs, and the
groups gate's consistent set, now taken over from the cycle fit's robust start, with the one it computed.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from dzc.astrometry import instant_from_iso, propagate
from dzc.camera import Distortion, distort_pixels, distortion_basis, leveling_rotation
from dzc.catalog import load_catalog
from dzc.cycle import CycleInput, FrameInput, solve_cycle
from dzc.positioning import PositioningConfig
from dzc.positioning import distortion as D
from dzc.positioning import frames as FR
from dzc.positioning import quality as Q
from dzc.positioning import solve as S
from dzc.simulate.cycle import CycleSpec, _iso_plus, simulate_cycle
from dzc.units import ARCSEC, MAS

F_PX, PP = 600.0 / 9e-3, np.array([2070.0, 2030.0])


# --------------------------------------------------------------------------- the distortion fit
def _former_solve(stars, use, terms, config):
    """``distortion._solve`` before the shared start (frozen copy)."""
    coef = np.zeros(4)
    sub = D._subset(stars, use)
    project = D._Projector.of(sub)
    n_frames = project.q.shape[0]
    cov = np.zeros((len(terms), len(terms)))
    level, ideal = D._level(sub, coef)
    for _ in range(max(1, config.iterations) if len(terms) else 0):
        A = project(distortion_basis(ideal, sub.focal_length_px, sub.principal_px)[:, :, terms]).reshape(-1, len(terms))
        norm = np.maximum(np.linalg.norm(A, axis=0), 1e-300)
        normal = (A / norm).T @ (A / norm)
        step = np.linalg.solve(normal, (A / norm).T @ project(level).reshape(-1)) / norm
        coef[terms] += step
        level, ideal = D._level(sub, coef)
        cov = np.linalg.inv(normal) / np.outer(norm, norm)
        if np.all(np.abs(step) < 1e-6 * np.sqrt(np.diag(cov)) * np.sqrt(np.mean(project(level) ** 2))):
            break
    resid = project(level)
    rss = float(np.sum(resid**2))
    dof = 2 * len(sub.xy) - 6 * n_frames - len(terms)
    cov = cov * rss / max(dof, 1)
    full = np.full((len(stars.xy), 2), np.nan)
    full[use] = resid
    return coef, cov, full, rss, dof


def _stars(rng, lens: Distortion, n_frames=8, n_stars=50, tilt_arcsec=30.0):
    XY = rng.uniform(-1900.0, 1900.0, (n_frames, n_stars, 2))
    turn = np.deg2rad(rng.uniform(0, 360, n_frames))
    rot = np.stack([np.stack([np.cos(turn), -np.sin(turn)], -1), np.stack([np.sin(turn), np.cos(turn)], -1)], -2)
    ideal = PP + np.einsum("fij,fsj->fsi", rot, XY) + rng.normal(0, 5.0, (n_frames, 1, 2))
    xy = distort_pixels(ideal.reshape(-1, 2), lens, F_PX, PP).reshape(ideal.shape) + rng.normal(0, 0.05, ideal.shape)
    keep = rng.uniform(size=(n_frames, n_stars)) > 0.1
    frame, slot = np.nonzero(keep)
    tilts = rng.uniform(-tilt_arcsec, tilt_arcsec, (n_frames, 2)) * ARCSEC
    rotations = np.stack([leveling_rotation(t1, t2) for t1, t2 in tilts])
    return D._Stars(xy[frame, slot], XY[frame, slot], frame, rotations[frame], F_PX, F_PX * 1.001, PP)


@pytest.mark.parametrize("seed", range(4))
def test_distortion_solves_sharing_their_start_are_the_former_ones(seed):
    rng = np.random.default_rng(seed)
    lens = Distortion(*(rng.normal(size=4) * np.array([2e-2, 14.0, 4e-5, 4e-5]) * rng.choice([0.0, 3.0, 30.0])))
    stars, config = _stars(rng, lens), D.DistortionConfig()
    memo: dict = {}
    sets = [np.ones(len(stars.xy), bool), rng.uniform(size=len(stars.xy)) > 0.05]
    for use in sets + sets[::-1]:  # each set twice: its second fits come from the memo
        for terms in ([0, 1, 2, 3], [], [0, 2, 3], [0, 3], [0]):
            new = D._solve(stars, use, np.array(terms, int), config, memo)
            old = _former_solve(stars, use, np.array(terms, int), config)
            for a, b in zip(new, old):
                np.testing.assert_array_equal(a, b)
    assert len(memo) == 2


# --------------------------------------------------------------------------- prepare_frames
def _former_rows(cycle, result, catalog, config):
    """``prepare_frames``' arrays frame by frame (frozen copy of its former loop, the frames it keeps)."""
    by_pos = {fr.position: fr for fr in result.frames}
    rows = []
    for frame in cycle.frames:
        fr = by_pos.get(frame.position)
        if fr is None or frame.failure is not None or fr.status != "identified":
            continue
        ids = np.asarray(fr.ids, np.int64)
        det = np.nonzero(ids)[0]
        cat = catalog.index_of_id(ids[det])
        det, cat = det[cat >= 0], cat[cat >= 0]
        if len(det) < config.min_stars:
            continue
        instant = instant_from_iso(frame.time_utc)
        ra, dec, px = propagate(catalog.stars[cat], catalog.epoch_jyear, instant.jyear)
        years = abs(instant.jyear - catalog.epoch_jyear)
        ep_sig = np.where(catalog.pm_known(cat), 0.0, config.quality.pm_sigma_mas_yr * years * MAS)
        rows.append((np.asarray(frame.xy_px, float)[det], ra, dec, px, ids[det], ep_sig))
    return rows


def _cycle(spec: CycleSpec) -> CycleInput:
    sim = simulate_cycle(spec)
    frames = tuple(FrameInput(f.position, f.time_utc, f.rotation_deg, f.xy_px, f.flux, f.tilt_arcsec)
                   for f in sim.frames)
    return CycleInput(sim.manifest_site, sim.camera, frames, mag_limit=sim.spec.mag_limit)


@pytest.mark.parametrize("catalog_name", ["hip2", "gaia-dr3"])
def test_prepared_frames_are_the_former_frame_by_frame_ones(catalog_name):
    catalog = load_catalog(catalog_name)
    cycle = _cycle(CycleSpec(tilt_max_arcsec=10.0, centroid_noise_px=0.08, seed=3, catalog=catalog_name))
    result = solve_cycle(cycle, "common", catalog=catalog)
    frames = list(result.frames)
    frames[3] = dataclasses.replace(frames[3], ids=np.where(np.arange(len(frames[3].ids)) < 8, frames[3].ids, 0))
    frames[5] = dataclasses.replace(frames[5], ids=np.zeros_like(frames[5].ids))  # too few: skipped
    result = dataclasses.replace(result, frames=frames)
    config = PositioningConfig()
    prep, skipped = FR.prepare_frames(cycle, result, catalog, config)
    rows = _former_rows(cycle, result, catalog, config)
    assert 6 in skipped and len(prep) == len(rows) == len(cycle.frames) - 1
    for k, row in enumerate(rows):
        n = len(row[0])
        assert prep.valid[k].sum() == n and prep.valid[k, :n].all()
        for got, want in zip((prep.xy_px, prep.ra_rad, prep.dec_rad, prep.parallax_arcsec, prep.ids,
                              prep.epoch_sigma_rad), row):
            np.testing.assert_array_equal(got[k, :n], want)
            assert not np.any(got[k, n:])  # padding stays zero
    if catalog_name == "gaia-dr3":  # stars without a proper motion: their epoch sigma is filled in too
        assert np.any(prep.epoch_sigma_rad > 0)


# --------------------------------------------------------------------------- the groups gate's consistent set
@pytest.mark.parametrize("n_bad", [0, 4, 8])
def test_groups_gate_takes_over_the_robust_starts_consistent_set(n_bad):
    spec = CycleSpec(tilt_max_arcsec=10.0, centroid_noise_px=0.08, seed=3)
    base = _cycle(spec)
    other = _cycle(dataclasses.replace(spec, start_utc=_iso_plus(spec.start_utc, 86164.1 + 20.0), seed=4))
    frames = tuple(dataclasses.replace(f, xy_px=o.xy_px, flux=o.flux) if 1 <= f.position <= n_bad else f
                   for f, o in zip(base.frames, other.frames))
    cycle = dataclasses.replace(base, frames=frames)
    result = solve_cycle(cycle, "common")
    config, catalog = PositioningConfig(), load_catalog("hip2")
    prep, _skipped = FR.prepare_frames(cycle, result, catalog, config)
    f, pp = cycle.camera.focal_length_px, cycle.camera.principal_px
    fits, cfit, XY, _run = S._converge(cycle, prep, cycle.site, f, config)
    diag = S._diagnostics(prep, fits, cfit, FR.fit_frames(XY, prep.xy_px, prep, pp, f, config), f, config)
    assert diag.consensus  # taken over
    fresh = Q.consistent_set(dataclasses.replace(diag, consensus=()))
    np.testing.assert_array_equal(diag.consensus[0][0], fresh[0])
    assert diag.consensus[0][1] == fresh[1]
    limits = config.quality
    assert Q._gate_groups(diag, limits) == Q._gate_groups(dataclasses.replace(diag, consensus=()), limits)


# --------------------------------------------------------------------------- the frames of the StationResult
def _former_frames(cycle, prep, fits, cfit, basis) -> dict:
    """``_station``'s former frame-by-frame loop (frozen copy)."""
    from dzc.positioning.geometry import tangent_to_latlon, wrap_deg
    from dzc.positioning.results import FramePosition

    geo = cycle.site
    raw = fits.zenith_rad
    corr = raw.copy()
    if cfit.offset.estimated:
        corr = raw - np.einsum("kij,j->ki", np.nan_to_num(cfit.design[:, :, 2:]), cfit.x[2:]) * ARCSEC
    raw_lat, raw_lon = tangent_to_latlon(raw, basis)
    cor_lat, cor_lon = tangent_to_latlon(corr, basis)
    rejected = dict(cfit.rejected)
    det = np.linalg.det(fits.matrix)
    readings = {fr.position: tuple(fr.tilt_arcsec) if fr.tilt_arcsec is not None else None for fr in cycle.frames}
    frames = {}
    for k, pos in enumerate(prep.positions):
        pos = int(pos)
        if not fits.ok[k]:
            frames[pos] = FramePosition(pos, "skipped", fits.reason[k])
            continue
        m = fits.matrix[k] @ np.diag([1.0, float(np.sign(det[k]))])
        sig = np.sqrt(np.diag(fits.cov_rad2[k])) / ARCSEC
        n_valid = int(prep.valid[k].sum())
        n_keep = int(fits.keep[k].sum())
        frames[pos] = FramePosition(
            position=pos, status="used" if cfit.used[k] else "outlier", reason=rejected.get(k),
            n_stars=n_keep, n_clipped=n_valid - n_keep, rms_px=float(fits.rms_px[k]),
            zenith_lat_deg=float(np.rad2deg(raw_lat[k])),
            zenith_lon_deg=geo.lon_deg + float(wrap_deg(np.rad2deg(raw_lon[k]) - geo.lon_deg)),
            corrected_lat_deg=float(np.rad2deg(cor_lat[k])),
            corrected_lon_deg=geo.lon_deg + float(wrap_deg(np.rad2deg(cor_lon[k]) - geo.lon_deg)),
            east_sigma_arcsec=float(sig[0]), north_sigma_arcsec=float(sig[1]),
            east_north_correlation=float(fits.cov_rad2[k, 0, 1] / ARCSEC**2 / (sig[0] * sig[1])),
            residual_east_arcsec=float(cfit.residual[k, 0]), residual_north_arcsec=float(cfit.residual[k, 1]),
            normalised_residual=float(cfit.normalised[k]),
            tilt_arcsec=readings[pos] if prep.tilt_arcsec[k] is not None else None,
            ccd_tilt_arcsec=prep.tilt_arcsec[k],
            affine_rotation_deg=float(np.rad2deg(np.arctan2(m[1, 0] - m[0, 1], m[0, 0] + m[1, 1]))),
            clipped_ids=tuple(int(i) for i in prep.ids[k][prep.valid[k] & ~fits.keep[k]]))
    return frames


def _same(a, b) -> bool:
    """Equal to the bit (NaN equal to NaN, the sign of zero counted)."""
    if isinstance(a, float) and isinstance(b, float):
        return np.float64(a).tobytes() == np.float64(b).tobytes()
    return a == b


@pytest.mark.parametrize("case", ["mixed", "few-stars", "pairs-mirrored"])
def test_frame_positions_are_the_former_loops(case):
    """Frames used, rejected (a spoiled tilt) and not fitted (too few stars after clipping), a mirrored camera."""
    config = PositioningConfig(min_stars=12) if case == "few-stars" else PositioningConfig()
    spec = CycleSpec(tilt_max_arcsec=10.0, centroid_noise_px=0.08, seed=3)
    if case == "pairs-mirrored":
        spec = dataclasses.replace(spec, parity=-1, principal_offset_px=(30.0, -12.0), inclinometer_angle_deg=30.0,
                                   rotations_deg=tuple(a for k in range(8) for a in (k * 22.5, k * 22.5 + 180.0)))
    cycle = _cycle(spec)
    frames = list(cycle.frames)
    if case == "mixed":
        frames[4] = dataclasses.replace(frames[4], tilt_arcsec=(frames[4].tilt_arcsec[0] + 30.0,
                                                                frames[4].tilt_arcsec[1]))
        frames[7] = dataclasses.replace(frames[7], tilt_arcsec=None)
    cycle = dataclasses.replace(cycle, frames=tuple(frames))
    result = solve_cycle(cycle, "common")
    if case == "few-stars":  # 12 stars a frame, one of frame 3 off by 1.8 px: clipped, 11 left, not fitted
        rows = [dataclasses.replace(fr, ids=np.where(np.cumsum(fr.ids != 0) <= 12, fr.ids, 0)) for fr in result.frames]
        star = np.nonzero(rows[2].ids)[0][4]
        xy = cycle.frames[2].xy_px.copy()
        xy[star] += (1.5, -1.0)
        cycle = dataclasses.replace(cycle, frames=cycle.frames[:2] + (dataclasses.replace(cycle.frames[2], xy_px=xy),)
                                    + cycle.frames[3:])
        result = dataclasses.replace(result, frames=rows)
    catalog = load_catalog("hip2")
    prep, _skipped = FR.prepare_frames(cycle, result, catalog, config)
    fits, cfit, _XY, run = S._converge(cycle, prep, cycle.site, cycle.camera.focal_length_px, config)
    new, old = S._frame_positions(cycle, prep, fits, cfit, run.basis), _former_frames(cycle, prep, fits, cfit, run.basis)
    assert new.keys() == old.keys()
    for pos in old:
        for field in dataclasses.fields(old[pos]):
            assert _same(getattr(new[pos], field.name), getattr(old[pos], field.name)), (pos, field.name)
    status = {f.status for f in new.values()}
    assert "used" in status and (case != "mixed" or "outlier" in status) and (case != "few-stars" or "skipped" in status)


def _former_gate_drift(diag, mask, max_reduced_chi2=np.inf):
    """``quality._gate_drift`` before the drift test was shared (frozen copy)."""
    t = diag.times_s - np.mean(diag.times_s[mask]) if mask.any() else diag.times_s
    span = float(np.ptp(diag.times_s[mask])) if mask.sum() >= 2 else 0.0
    if span <= 0:
        return []
    test = Q._extension_test(diag, t[:, None, None] * np.eye(2)[None], mask)
    if test is None or test[0] <= 1.0 or test[3] > max_reduced_chi2:
        return []
    v = test[1]
    speed = float(np.hypot(*v))
    return [Q.QualityWarning(
        "drift", f"the zenith drifts by {speed:.3g}\"/s across the cycle (east {v[0]:+.3g}, north {v[1]:+.3g} "
                 f"\"/s, {speed * span:.2f}\" over {span:.0f} s) against the Earth's rotation: the frame times "
                 "run at a wrong rate (a drifting or stuck clock) or the instrument moved", speed * span, None)]


def _former_model_gates(diag, limits, tilt_mode):
    explained = _former_gate_drift(diag, np.ones(len(diag.y), bool), limits.max_reduced_chi2)
    out = explained or _former_gate_drift(diag, diag.used)
    if tilt_mode != "none":
        out += Q._gate_tilt(diag)
    return out + ([] if explained else Q._gate_groups(diag, limits))


@pytest.mark.parametrize("seed", range(3))
def test_model_gates_with_one_drift_test_are_the_former_ones(seed):
    """With every frame used the drift test of the used frames is the all-frames one: made once. Drifts that
    explain every frame, that only the used frames show, none; with and without frames left out."""
    rng = np.random.default_rng(seed)
    limits = Q.QualityLimits()
    fired = set()
    for n, used_all, drift, scatter in [(10, True, 0.0, 0.02), (10, True, 0.002, 0.02), (10, False, 0.0, 0.02),
                                        (12, True, 1e-3, 0.2), (12, False, 2e-3, 0.02), (9, True, 0.01, 0.02)]:
        t = np.sort(rng.uniform(0, 300, n))
        turn = np.deg2rad(np.arange(n) * 360.0 / n)
        M = np.stack([np.stack([np.cos(turn), -np.sin(turn)], -1), np.stack([np.sin(turn), np.cos(turn)], -1)], -2)
        y = rng.normal(0, scatter, (n, 2)) + drift * (t - t.mean())[:, None]
        used = np.ones(n, bool) if used_all else np.arange(n) % 4 != 1
        diag = Q.CycleDiagnostics(positions=np.arange(1, n + 1), y=y, C=np.repeat(np.eye(2)[None] * 4e-4, n, 0),
                                  G=-np.linalg.inv(M), used=used, times_s=t, u=rng.normal(0, 1.0, (n, 2)),
                                  with_offset=True, offset_prior=np.eye(2))
        for mode in ("inclinometer", "none"):
            new = Q.model_gates(diag, limits, mode)
            assert new == _former_model_gates(diag, limits, mode)
            fired |= {w.gate for w in new}
    assert "drift" in fired


def _former_robust_sigma2(r2, use):
    """``frames._robust_sigma2`` with np.count_nonzero, np.nan_to_num and np.clip (frozen copy)."""
    a = np.where(use, r2, np.nan)
    n_med = np.count_nonzero(~np.isnan(a), axis=1)
    if a.shape[1] == 0:
        med = np.full(len(a), np.nan)
    else:
        s = np.sort(a, axis=1)
        h, rows = n_med // 2, np.arange(len(a))
        low = s[rows, np.where(n_med % 2 == 1, h, np.maximum(h - 1, 0))]
        high = s[rows, np.minimum(h, a.shape[1] - 1)]
        med = np.where(n_med > 0, (low + high) / 2.0, np.nan)
    n = use.sum(axis=1)
    sig2 = np.nan_to_num(med) / FR._LN4 / np.clip(1.0 - 3.0 / np.maximum(n, 4), 0.25, 1.0)
    return np.maximum(sig2, FR._MIN_SIGMA_PX**2)


def test_robust_scale_is_the_former_one():
    rng = np.random.default_rng(2)
    for shape in [(16, 40), (3, 5), (4, 0), (1, 1)]:
        r2 = rng.exponential(0.01, shape) * rng.choice([1.0, 1e-9, 1e3], shape)
        use = rng.uniform(size=shape) > rng.uniform(0, 1, (shape[0], 1))  # some rows empty, some full
        if shape[0] > 2 and shape[1]:
            r2[1, 0], use[1, 0] = np.inf, True  # an infinite residual: np.nan_to_num's largest float
            r2[2, :] = np.nan
        with np.errstate(over="ignore"):  # the largest float over 0.25 ln 4 (both)
            got, want = FR._robust_sigma2(r2, use), _former_robust_sigma2(r2, use)
        assert got.tobytes() == want.tobytes()


@pytest.mark.parametrize("tilts", ["none", "zero", "one"])
def test_untilted_frames_reuse_their_fits_as_the_raw_ones(tilts):
    """Where no frame has a tilt to correct, the fit without tilt correction (the tilt gate's) is the station's."""
    cycle = _cycle(CycleSpec(tilt_max_arcsec=10.0, centroid_noise_px=0.08, seed=3))
    new_tilt = {"none": lambda k, t: None, "zero": lambda k, t: (0.0, 0.0), "one": lambda k, t: t if k == 5 else None}
    cycle = dataclasses.replace(cycle, frames=tuple(dataclasses.replace(fr, tilt_arcsec=new_tilt[tilts](k, fr.tilt_arcsec))
                                                    for k, fr in enumerate(cycle.frames)))
    config, catalog = PositioningConfig(), load_catalog("hip2")
    prep, _skipped = FR.prepare_frames(cycle, solve_cycle(cycle, "common"), catalog, config)
    assert prep.is_level == (tilts != "one")
    f, pp = cycle.camera.focal_length_px, cycle.camera.principal_px
    fits, _cfit, XY, run = S._converge(cycle, prep, cycle.site, f, config)
    raw = FR.fit_frames(XY, prep.xy_px, prep, pp, f, config)
    same = all(np.array_equal(getattr(raw, n.name), getattr(fits, n.name), equal_nan=n.name != "reason")
               for n in dataclasses.fields(raw))
    assert same == prep.is_level
