"""Lens distortion (issue 13 item 5): the Brown-Conrady model, its joint fit in ``dzc solve``, ``dzc calibrate``,
the SIP terms of the WCS files and the simulator's lens.

The model is checked against OpenCV's documented formula written out here (not dzc's code); the fit
against simulated cycles whose lens is known; the WCS against the catalog places of the simulated stars.
"""

from __future__ import annotations

import json
import warnings
from functools import lru_cache

import numpy as np
import pytest

import dzc
from dzc.astrometry import instant_from_iso, propagate
from dzc.camera import (
    CameraModel,
    Distortion,
    camera_ray,
    corner_displacement_px,
    distort_pixels,
    distortion_basis,
    project_camera,
    radial_k1_for_corner,
    undistort_pixels,
)
from dzc.catalog import load_catalog
from dzc.cli import main
from dzc.errors import InputError
from dzc.positioning import station_shift_arcsec
from dzc.simulate.cycle import CycleSpec, simulate_cycle, write_cycle

PX = 1.0
ARCSEC = 1.0
#: a level-enough DZC with 0.03 px centroids: station sigma ~0.005", so 0.02" is a real test
BASE = dict(tilt_max_arcsec=10.0, centroid_noise_px=0.03)


def opencv_distort(x, y, fx, fy, cx, cy, k1, k2, p1, p2):
    """OpenCV's camera model (calib3d docs, "Detailed Description"), written out literally:
    x' = (u - cx)/fx, y' = (v - cy)/fy, r^2 = x'^2 + y'^2,
    x'' = x' (1 + k1 r^2 + k2 r^4) + 2 p1 x' y' + p2 (r^2 + 2 x'^2),
    y'' = y' (1 + k1 r^2 + k2 r^4) + p1 (r^2 + 2 y'^2) + 2 p2 x' y',
    u = fx x'' + cx, v = fy y'' + cy."""
    xp, yp = (x - cx) / fx, (y - cy) / fy
    r2 = xp**2 + yp**2
    radial = 1 + k1 * r2 + k2 * r2**2
    xpp = xp * radial + 2 * p1 * xp * yp + p2 * (r2 + 2 * xp**2)
    ypp = yp * radial + p1 * (r2 + 2 * yp**2) + 2 * p2 * xp * yp
    return fx * xpp + cx, fy * ypp + cy


CAMERA = CameraModel(600.0, 9.0, 4096, 4096, principal_point_px=(2070.0, 2030.0))


def test_distortion_is_opencvs_formula_and_undistortion_inverts_it():
    rng = np.random.default_rng(3)
    xy = rng.uniform(0, 4095, (500, 2))
    f, (cx, cy) = CAMERA.focal_length_px, CAMERA.principal_px
    for coeffs in [(0.37, 0.0, 0.0, 0.0), (-0.5, 40.0, 3e-4, -2e-4), (0.0, 0.0, -1e-3, 5e-4)]:
        d = Distortion(*coeffs)
        got = distort_pixels(xy, d, f, CAMERA.principal_px)
        u, v = opencv_distort(xy[:, 0], xy[:, 1], f, f, cx, cy, *coeffs)
        assert np.max(np.abs(got - np.column_stack([u, v]))) < 1e-9 * PX
        # the basis is the same displacement, linear in the coefficients
        assert np.allclose(distortion_basis(xy, f, CAMERA.principal_px) @ d.coefficients, got - xy, atol=1e-9)
        back = undistort_pixels(got, d, f, CAMERA.principal_px)
        assert np.max(np.abs(back - xy)) < 1e-8 * PX


def test_sign_of_k1_pincushion_outward_and_the_corner_helper():
    k1 = radial_k1_for_corner(CameraModel(600.0, 9.0, 4096, 4096), 2.0)
    cam = CameraModel(600.0, 9.0, 4096, 4096, distortion=Distortion(k1=k1))
    corner = np.array([[4095.0, 4095.0]])
    moved = distort_pixels(corner, cam.distortion, cam.focal_length_px, cam.principal_px)
    r0 = np.hypot(*(corner - cam.principal_px).T)
    r1 = np.hypot(*(moved - cam.principal_px).T)
    assert k1 > 0 and r1 - r0 == pytest.approx(2.0, abs=1e-9)  # k1 > 0 pushes outward by the stated pixels
    assert corner_displacement_px(cam.distortion, cam) == pytest.approx(2.0, abs=1e-9)


def test_projection_with_distortion_round_trips_rays():
    rng = np.random.default_rng(5)
    d = Distortion(0.3, -20.0, 2e-4, 1e-4)
    rays = np.column_stack([rng.normal(0, 0.02, (200, 2)), np.ones(200)])
    rays /= np.linalg.norm(rays, axis=1, keepdims=True)
    f, pp = CAMERA.focal_length_px, CAMERA.principal_px
    xy = project_camera(rays, f, pp, d)
    ideal = project_camera(rays, f, pp)
    assert np.allclose(xy, distort_pixels(ideal, d, f, pp), atol=1e-9)
    assert np.allclose(camera_ray(xy, f, pp, d), rays, atol=1e-12)


def test_distortion_rejects_impossible_values():
    with pytest.raises(ValueError, match="k2"):
        Distortion(0.0, float("nan"))
    with pytest.raises(ValueError, match="distortion"):
        CameraModel(600.0, 9.0, 4096, 4096, distortion=(0.1, 0.0))


# --------------------------------------------------------------------------- the fit in dzc solve
@lru_cache(maxsize=16)
def solved(spec: CycleSpec, tmp: str):
    """``dzc.solve`` of the simulated cycle's manifest (the plain path of ``dzc solve``)."""
    from pathlib import Path

    sim = simulate_cycle(spec)
    folder = Path(tmp) / f"cycle-{abs(hash(spec))}"
    manifest = write_cycle(sim, folder)
    return sim, dzc.solve(manifest), manifest


def error_arcsec(sol, sim) -> float:
    st = sol.station
    return float(np.hypot(*station_shift_arcsec(st.lat_deg, st.lon_deg, sim.true_site.lat_deg, sim.true_site.lon_deg)))


def median_rms_px(sol) -> float:
    return float(np.median([f.rms_px for f in sol.station.frames if f.status == "used"]))


@pytest.fixture(scope="module")
def tmp(tmp_path_factory):
    return str(tmp_path_factory.mktemp("distortion"))


CASES = {
    # 2 px radial at the corners, a principal point 25 px off, tilts up to 10"
    "radial-offset": dict(seed=11, principal_offset_px=(25.0, -10.0), distortion_corner_px=2.0),
    # the same lens, tilted 60", other seed, other principal point
    "radial-tilted": dict(seed=12, tilt_max_arcsec=60.0, principal_offset_px=(-15.0, 30.0), distortion_corner_px=2.0),
}


@pytest.mark.parametrize("name", CASES)
def test_radial_distortion_of_2px_is_fitted_and_the_station_comes_back(name, tmp):
    kw = {**BASE, **CASES[name]}
    sim, sol, _m = solved(CycleSpec(**kw), tmp)
    ref_sim, ref, _ = solved(CycleSpec(**{**kw, "distortion_corner_px": 0.0}), tmp)
    lens = sol.station.distortion
    assert lens and lens.source == "fitted" and "k1" in lens.kept
    # the fitted k1 is the lens's (about the nominal principal point the difference is second order)
    assert abs(lens.values["k1"] - sim.true_distortion.k1) < 4 * lens.sigmas["k1"]
    assert lens.corner_px == pytest.approx(2.0, abs=0.1)
    # frame residuals back to the noise: as without distortion (2 px left unmodelled: ~0.14 px)
    assert lens.rms_before_px > 2 * lens.rms_after_px
    assert median_rms_px(sol) < 1.1 * median_rms_px(ref)
    star_rms = np.sqrt(np.nanmean(np.concatenate([np.asarray(f.stars["residual_px"]) for f in sol.frames]) ** 2))
    assert star_rms < 0.06 * PX  # the identification's own residuals too (undistorted pixels)
    assert error_arcsec(sol, sim) < 0.02 * ARCSEC
    assert ref.station.distortion is not None and not ref.station.distortion  # tested, none applied
    assert "distortion: fitted k1 = " in _summary(sol) and "distortion: none fitted" in _summary(ref)


def test_without_distortion_none_is_fitted(tmp):
    """No false calibration: three cycles of an ideal lens (different seeds, tilts, principal points)."""
    for seed, tilt, offset in [(11, 10.0, (25.0, -10.0)), (12, 60.0, (-15.0, 30.0)), (13, 10.0, (0.0, 0.0))]:
        _sim, sol, _m = solved(CycleSpec(**{**BASE, "seed": seed, "tilt_max_arcsec": tilt,
                                            "principal_offset_px": offset}), tmp)
        lens = sol.station.distortion
        assert lens.source == "none" and not lens.kept, lens.reason
        assert sol.to_dict()["station"]["distortion"]["applied"] is False


def test_decentering_distortion_is_fitted(tmp):
    kw = {**BASE, "seed": 14, "principal_offset_px": (-20.0, 10.0), "distortion": (0.2, 0.0, 3e-4, -2e-4)}
    sim, sol, _m = solved(CycleSpec(**kw), tmp)
    lens = sol.station.distortion
    assert set(lens.kept) >= {"k1", "p1", "p2"}
    for name in ("k1", "p1", "p2"):
        # the truth is about the true principal point; about the nominal one p picks up -k1 * offset / f
        truth = getattr(sim.true_distortion, name)
        if name != "k1":
            off = np.asarray(kw["principal_offset_px"]) / sim.camera.focal_length_px
            truth -= sim.true_distortion.k1 * (off[1] if name == "p1" else off[0])
        assert abs(lens.values[name] - truth) < 4 * lens.sigmas[name], name
    assert error_arcsec(sol, sim) < 0.02 * ARCSEC
    doc = sol.to_dict()["station"]["distortion"]
    assert doc["applied"] and doc["sigmas"]["p1"] > 0
    from dzc.io.results import validate_result

    validate_result(sol.to_dict())


def test_wcs_files_carry_the_distortion_as_sip(tmp, tmp_path):
    from astropy.io import fits
    from astropy.wcs import WCS

    kw = {**BASE, **CASES["radial-offset"]}
    sim, sol, _m = solved(CycleSpec(**kw), tmp)
    sol.write(tmp_path / "out", report=False)
    catalog = load_catalog("hip2")
    scale = sim.camera.scale_arcsec_per_px
    worst = []
    for fr in sim.frames[::5]:
        header = fits.getheader(tmp_path / "out" / "wcs" / f"frame_{fr.position:02d}.wcs")
        assert header["CTYPE1"].endswith("-SIP") and header["A_ORDER"] >= 3 and "A_3_0" in header
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # header-only file
            wcs = WCS(header)
        real = fr.true_id > 0
        stars = catalog.stars[catalog.index_of_id(fr.true_id[real])]
        ra, dec = propagate(stars, catalog.epoch_jyear, instant_from_iso(fr.time_utc).jyear)[:2]
        # the noise-free (distorted) pixels of the simulated stars, 1-based, against their true places
        px, py = wcs.all_world2pix(np.rad2deg(ra), np.rad2deg(dec), 1)
        miss = np.hypot(px - 1 - fr.true_xy_px[real, 0], py - 1 - fr.true_xy_px[real, 1])
        worst.append(np.sqrt(np.mean(miss**2)))
        # and the SIP polynomial reproduces the frame's own model far below 0.01 px
        from dzc.cycle import frame_tilt
        from dzc.io.wcs import pixels_to_icrs

        k = [f.position for f in sol.cycle.frames].index(fr.position)
        grid = np.random.default_rng(fr.position).uniform(0, 4095, (200, 2))
        ra_m, dec_m = pixels_to_icrs(grid, sol.result.frames[k].solution, sol.cycle.camera,
                                     frame_tilt(sol.cycle.frames[k], sol.cycle.camera),
                                     instant_from_iso(fr.time_utc), sol.cycle.site)
        gx, gy = wcs.all_world2pix(np.rad2deg(ra_m), np.rad2deg(dec_m), 1)
        assert np.max(np.hypot(gx - 1 - grid[:, 0], gy - 1 - grid[:, 1])) < 0.01 * PX
    # the true places land on the true pixels to the noise of the frame's fit (0.03 px centroids)
    assert max(worst) < 0.03 * PX, (worst, scale)


def test_calibrate_stores_a_distortion_and_solve_uses_it(tmp, tmp_path, capsys):
    kw = {**BASE, **CASES["radial-offset"]}
    sim_a, _sol, manifest_a = solved(CycleSpec(**kw), tmp)
    # a second cycle of the night, written by the command line with the same lens
    k1 = sim_a.true_distortion.k1
    assert main(["simulate", str(tmp_path / "b"), "--seed", "15", "--tilt", "10", "--noise", "0.03",
                 "--principal-offset", "25", "-10", "--start", "2025-11-15T14:00:00",
                 "--distortion", str(k1), "0"]) == 0
    out = tmp_path / "camera-distortion.toml"
    assert main(["calibrate", str(manifest_a), str(tmp_path / "b" / "manifest.json"), "-o", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "k1" in printed and "2 cycle(s)" in printed
    import tomllib

    doc = tomllib.loads(out.read_text())
    assert doc["format"] == "dzc-distortion" and doc["kept"][0] == "k1" and doc["n_cycles"] == 2
    assert abs(doc["k1"] - k1) < 4 * doc["sigmas"]["k1"]
    # a manifest naming the file: no fit, the calibration applied from the start
    m = json.loads((tmp_path / "b" / "manifest.json").read_text())
    m["camera"]["distortion"] = str(out)
    (tmp_path / "b" / "with-cal.json").write_text(json.dumps(m))
    sol = dzc.solve(tmp_path / "b" / "with-cal.json")
    assert sol.station.distortion.source == "calibration"
    assert sol.station.distortion.distortion.k1 == pytest.approx(doc["k1"])
    truth = json.loads((tmp_path / "b" / "truth.json").read_text())["station"]
    st = sol.station
    assert np.hypot(*station_shift_arcsec(st.lat_deg, st.lon_deg, truth["lat_deg"], truth["lon_deg"])) < 0.02
    assert "distortion: from the camera's calibration" in _summary(sol)
    from dzc.io.results import validate_result

    validate_result(sol.to_dict())


def _summary(sol) -> str:
    from dzc.cli import format_summary

    return format_summary(sol.to_dict())


def test_manifest_distortion_entries(tmp_path):
    from dzc.io.manifest import manifest_from_document

    base = {"site": {"lat_deg": 34.0, "lon_deg": 108.0}, "catalog": "hip2",
            "camera": {"focal_length_mm": 600, "pixel_size_um": 9, "width_px": 4096, "height_px": 4096},
            "tilt": "none",
            "frames": [{"position": 1, "time_utc": "2025-11-15T13:00:00", "rotation_deg": 0, "stars": "a.csv"}]}
    inline = json.loads(json.dumps(base))
    inline["camera"]["distortion"] = {"k1": 0.3, "p2": -1e-4}
    cam = manifest_from_document(inline, tmp_path / "m.json").camera
    assert cam.distortion == Distortion(k1=0.3, p2=-1e-4)
    for bad, match in [({"k1": "x"}, "k1"), ("missing.json", "not found"), ([1, 2], "distortion")]:
        doc = json.loads(json.dumps(base))
        doc["camera"]["distortion"] = bad
        with pytest.raises(InputError, match=match):
            manifest_from_document(doc, tmp_path / "m.json")
    other = tmp_path / "other.json"
    other.write_text(json.dumps({"format": "dzc-distortion", "format_version": 1, "k1": 0.1, "width_px": 1530}))
    doc = json.loads(json.dumps(base))
    doc["camera"]["distortion"] = "other.json"
    with pytest.raises(InputError, match="width_px"):
        manifest_from_document(doc, tmp_path / "m.json")


def test_instrument_profile_carries_a_distortion_into_its_manifests(tmp_path):
    from importlib import resources

    from dzc.io.instrument import load_profile

    text = (resources.files("dzc") / "data" / "instruments" / "dzc-sim.toml").read_text()
    (tmp_path / "cal.json").write_text(json.dumps({"format": "dzc-distortion", "format_version": 1, "k1": 0.25}))
    for entry, want in [('"cal.json"', str((tmp_path / "cal.json").resolve())), ("{ k1 = 0.1, p1 = 1e-4 }", None)]:
        profile = tmp_path / "p.toml"
        profile.write_text(text.replace("inclinometer_angle_deg = 0.0", f"inclinometer_angle_deg = 0.0\ndistortion = {entry}"))
        cam = load_profile(profile).camera
        assert cam["distortion"] == (want if want else {"k1": 0.1, "p1": 1e-4})
    profile.write_text(text.replace("inclinometer_angle_deg = 0.0", 'inclinometer_angle_deg = 0.0\ndistortion = "nope.json"'))
    with pytest.raises(InputError, match="not found"):
        load_profile(profile)


@pytest.mark.slow
@pytest.mark.parametrize("seed", range(20, 30))
def test_sweep_no_false_calibration_and_2px_recovered(seed, tmp):
    """Ten seeds with varied tilts and principal points: none fitted on an ideal lens; with 2 px at the corners
    the frame rms back to the ideal lens's and the station within 0.02" of the truth."""
    rng = np.random.default_rng(seed)
    kw = {**BASE, "seed": seed, "tilt_max_arcsec": float(rng.choice([10.0, 60.0, 120.0])),
          "principal_offset_px": tuple(float(v) for v in rng.uniform(-50, 50, 2))}
    _sim, ideal, _m = solved(CycleSpec(**kw), tmp)
    assert not ideal.station.distortion, ideal.station.distortion.reason
    sim, sol, _m = solved(CycleSpec(**{**kw, "distortion_corner_px": 2.0}), tmp)
    assert sol.station.distortion.kept[:1] == ("k1",)
    assert median_rms_px(sol) < 1.1 * median_rms_px(ideal)
    assert error_arcsec(sol, sim) < 0.02 * ARCSEC


# --------------------------------------------------------------------------- the fit's early exit
def _synthetic_stars(rng, distortion, n_frames=8, n_stars=40, noise_px=0.05):
    """``fit_distortion``'s inputs for frames of one lens turned about the principal point: tangent places
    (times f), their pixels through a per-frame rotation and shift, the lens, centroid noise."""
    f, pp = CAMERA.focal_length_px, np.asarray(CAMERA.principal_px)
    XY = rng.uniform(-1900.0, 1900.0, (n_frames, n_stars, 2))
    turn = np.deg2rad(rng.uniform(0, 360, n_frames))
    rot = np.stack([np.stack([np.cos(turn), -np.sin(turn)], -1), np.stack([np.sin(turn), np.cos(turn)], -1)], -2)
    ideal = pp + np.einsum("fij,fsj->fsi", rot, XY) + rng.normal(0, 5.0, (n_frames, 1, 2))
    xy = distort_pixels(ideal.reshape(-1, 2), distortion, f, pp).reshape(ideal.shape)
    xy = xy + rng.normal(0, noise_px, xy.shape)
    keep = rng.uniform(size=(n_frames, n_stars)) > 0.1
    return XY, xy, keep, (None,) * n_frames


def _elimination(D, XY, xy, keep, tilts):
    """``(rss0, rss, dof, z)`` of ``fit_distortion``'s clipped stars: the no-term and four-term fits, and the
    largest z of each step of the backward elimination (written out as the module runs it)."""
    config, f, pp = D.DistortionConfig(), CAMERA.focal_length_px, CAMERA.principal_px
    frame, slot = np.nonzero(keep)
    stars = D._Stars(xy[frame, slot], XY[frame, slot], frame, np.repeat(np.eye(3)[None], len(frame), 0), f, f, pp)
    use, _fit = D._clip(stars, config)
    rss0 = D._solve(stars, use, np.arange(0), config)[3]
    coef, cov, _r, rss, dof = D._solve(stars, use, np.arange(4), config)
    rss4, dof4, terms, zs = rss, dof, list(range(4)), []
    while terms:
        z = np.abs(coef[terms]) / np.sqrt(np.diag(cov))
        zs.append(float(z.max()))
        if z.min() >= config.min_significance:
            break
        terms.pop(int(np.argmin(z)))
        coef, cov, _r, rss, dof = D._solve(stars, use, np.array(terms, int), config)
    return rss0, rss4, dof4, zs


def test_early_exit_decides_as_the_elimination(monkeypatch):
    """Where the linear bound shows that no term can reach ``min_significance``, ``fit_distortion`` skips the
    backward elimination: the fit it returns is the one the elimination gives (lenses from none to a few
    sigma), and the bound is above every z the elimination meets."""
    from dzc.positioning import distortion as D

    rng = np.random.default_rng(5)
    sigma = np.array([2.2e-2, 14.0, 4.4e-5, 4.7e-5])  # about the sigmas of k1, k2, p1, p2 for these stars
    seen = {"early": 0, "full": 0}
    for _ in range(24):
        lens = Distortion(*(rng.normal(size=4) * sigma * rng.choice([0.0, 1.0, 2.0, 4.0])))
        args = _synthetic_stars(rng, lens)
        fast = D.fit_distortion(*args, CAMERA)
        with monkeypatch.context() as m:
            m.setattr(D, "_none_can_pass", lambda *a: False)
            full = D.fit_distortion(*args, CAMERA)
        assert fast.to_document() == full.to_document() and fast.distortion == full.distortion
        rss0, rss, dof, path_z = _elimination(D, *args)
        assert max(path_z) <= np.sqrt((rss0 - rss) * (dof + 3) / rss) * (1 + 1e-6)
        seen["early" if D._none_can_pass(rss0, rss, dof, D.DistortionConfig()) else "full"] += 1
    assert seen["early"] >= 3 and seen["full"] >= 3, seen  # both branches ran
