"""Astrogeodetic positioning (issue 5): accuracy on simulated cycles, honest sigmas, signs of every correction."""

from __future__ import annotations

import dataclasses
import json
from functools import lru_cache

import erfa
import numpy as np
import pytest

from dzc.astrometry import Corrections, Site, instant_from_iso, observed_enu
from dzc.camera import tilt_to_inclinometer
from dzc.catalog import load_catalog
from dzc.cycle import CycleInput, FrameInput, solve_cycle
from dzc.positioning import (
    PositioningConfig,
    PositioningFailure,
    StationResult,
    enu_basis_itrs,
    latlon_of_itrs,
    position_cycle,
    station_shift_arcsec,
)
from dzc.simulate.cycle import CycleSpec, simulate_cycle
from dzc.units import ARCSEC, DEG, MAS

#: 8 pairs of opposite orientations
PAIRS = tuple(a for k in range(8) for a in (k * 22.5, k * 22.5 + 180.0))
#: a level-enough DZC: tilts up to 10" read exactly, centroid noise 0.08 px
BASE = dict(tilt_max_arcsec=10.0, centroid_noise_px=0.08)
#: what turns with the camera: principal point 30 px off, collimation 60", inclinometer zero offsets and noise
OFFSETS = dict(principal_offset_px=(30.0, -12.0), collimation_arcsec=(60.0, 0.0), inclinometer_zero_arcsec=(3.0, -3.0),
               inclinometer_noise_arcsec=0.05)

SITES = {
    "xian": dict(lat_deg=34.25, lon_deg=108.95),
    "cape-town-south": dict(lat_deg=-33.9, lon_deg=18.4, start_utc="2024-06-20T20:00:00",
                            deflection_arcsec=(-7.0, 2.5)),
    "north-70-pairs": dict(lat_deg=70.0, lon_deg=-20.0, start_utc="2023-01-10T02:00:00", rotations_deg=PAIRS),
    "south-70": dict(lat_deg=-70.0, lon_deg=-60.0, start_utc="2025-03-01T03:00:00", deflection_arcsec=(12.0, -9.0)),
    "mirrored-pairs": dict(lat_deg=52.4, lon_deg=9.7, rotations_deg=PAIRS, parity=-1, inclinometer_angle_deg=30.0,
                           azimuth0_deg=40.0),
    "equator-focal-error": dict(lat_deg=0.5, lon_deg=-78.5, start_utc="2024-10-05T04:00:00", focal_error_frac=0.01),
}


def inputs_from(sim, tilts=None) -> CycleInput:
    """A CycleInput as io.load builds one, optionally with other inclinometer readings."""
    frames = tuple(
        FrameInput(f.position, f.time_utc, f.rotation_deg, f.xy_px, f.flux,
                   f.tilt_arcsec if tilts is None else tilts[k])
        for k, f in enumerate(sim.frames))
    return CycleInput(sim.manifest_site, sim.camera, frames, mag_limit=sim.spec.mag_limit)


@lru_cache(maxsize=64)
def solved(spec: CycleSpec):
    sim = simulate_cycle(spec)
    cycle = inputs_from(sim)
    return sim, cycle, solve_cycle(cycle, "common")


def spec_of(**kw) -> CycleSpec:
    return CycleSpec(**{**BASE, **kw})


def error_arcsec(st: StationResult, site: Site) -> tuple[float, float]:
    """(north, east) error: dPhi and dLambda cos(Phi), arcsec."""
    return station_shift_arcsec(st.lat_deg, st.lon_deg, site.lat_deg, site.lon_deg)


def shift_arcsec(a: StationResult, b: StationResult) -> tuple[float, float]:
    """(north, east) of a minus b."""
    return station_shift_arcsec(a.lat_deg, a.lon_deg, b.lat_deg, b.lon_deg)


# --------------------------------------------------------------------------- geometry
def test_erfa_observed_frame_is_the_itrs_enu_frame():
    """Observed places at two sites are one ITRS direction seen in two ENU bases (to diurnal aberration)."""
    cat = load_catalog("hip2")
    inst = instant_from_iso("2025-11-15T13:00:00")
    s0 = Site.from_deg(34.25, 108.95, 420.0)
    s1 = Site(s0.lat_rad + 20 * ARCSEC, s0.lon_rad - 30 * ARCSEC, 420.0)
    stars = cat.stars[cat.cone(np.array([0.0, 0.0, 1.0]), 0.05)][:30]
    for corr in (Corrections(), Corrections(polar_motion=False)):
        e0 = observed_enu(stars, cat.epoch_jyear, inst, s0, corr)
        e1 = observed_enu(stars, cat.epoch_jyear, inst, s1, corr)
        moved = e0 @ enu_basis_itrs(s0.lat_rad, s0.lon_rad) @ enu_basis_itrs(s1.lat_rad, s1.lon_rad).T
        assert np.abs(moved - e1).max() < 0.05 * MAS  # diurnal aberration changes by ~0.02 mas over 30"
    lat, lon = latlon_of_itrs(enu_basis_itrs(s1.lat_rad, s1.lon_rad)[2])
    assert abs(lat - s1.lat_rad) < 1e-12 and abs(lon - s1.lon_rad) < 1e-12


# --------------------------------------------------------------------------- accuracy
@pytest.mark.parametrize("name", list(SITES))
def test_level_cycle_with_exact_tilts_within_50_mas(name):
    sim, cycle, result = solved(spec_of(**SITES[name], seed=11))
    st = position_cycle(cycle, result)
    assert st, st
    north, east = error_arcsec(st, sim.true_site)
    assert abs(north) <= 0.05 and abs(east) <= 0.05, (north, east, st.lat_sigma_arcsec)
    assert st.converged and st.iterations <= 5
    assert st.n_frames == 16 and not st.outliers
    assert st.offset.estimated and np.hypot(st.offset.x_px, st.offset.y_px) < 0.05
    xi, eta = sim.spec.deflection_arcsec
    assert abs(st.xi_arcsec - xi) <= 0.05 and abs(st.eta_arcsec - eta) <= 0.05
    assert 0.005 < st.lat_sigma_arcsec < 0.04 and 0.005 < st.east_sigma_arcsec < 0.04
    assert st.lon_sigma_arcsec == pytest.approx(st.east_sigma_arcsec / np.cos(np.deg2rad(st.lat_deg)))


@pytest.mark.parametrize("name", ["xian", "cape-town-south", "north-70-pairs", "mirrored-pairs"])
def test_rotating_offset_is_estimated_and_removed_within_100_mas(name):
    spec = spec_of(**SITES[name], **OFFSETS, seed=21)
    sim, cycle, result = solved(spec)
    st = position_cycle(cycle, result)
    assert st, st
    north, east = error_arcsec(st, sim.true_site)
    assert abs(north) <= 0.1 and abs(east) <= 0.1, (north, east)
    # b = principal-point offset + f * (zero offset of the CCD-axis elevations)
    t1, t2 = np.array(tilt_to_inclinometer(3.0 * ARCSEC, -3.0 * ARCSEC, spec.inclinometer_angle_deg)) * ARCSEC
    expected = np.array(spec.principal_offset_px) + sim.camera.focal_length_px * np.array([t1, t2])
    assert st.offset.estimated
    assert np.hypot(st.offset.x_px - expected[0], st.offset.y_px - expected[1]) < 0.1, (st.offset, expected)
    # each frame's raw zenith carries the offset (~95"), the corrected ones scatter by a few hundredths
    raw = [station_shift_arcsec(f.zenith_lat_deg, f.zenith_lon_deg, st.lat_deg, st.lon_deg) for f in st.frames]
    assert np.all(np.hypot(*np.array(raw).T) > 80.0)
    resid = np.array([[f.residual_east_arcsec, f.residual_north_arcsec] for f in st.frames])
    assert np.sqrt(np.mean(resid**2)) < 0.15
    for f in st.frames:
        c = station_shift_arcsec(f.corrected_lat_deg, f.corrected_lon_deg, st.lat_deg, st.lon_deg)
        assert c[0] == pytest.approx(f.residual_north_arcsec, abs=1e-4)
        assert c[1] == pytest.approx(f.residual_east_arcsec, abs=1e-4)


def test_no_systematic_error_left_by_the_instrument_model():
    """With almost no centroid noise, everything the model absorbs leaves less than 3 mas.

    Principal point 100 px off, collimation 300", inclinometer zero offsets, manifest focal length 1 % off,
    tilts up to 10" (levelled with the fitted focal length) and a mirrored readout.
    """
    for parity, seed in ((1, 61), (-1, 62)):
        spec = CycleSpec(lat_deg=-45.0, lon_deg=170.0, tilt_max_arcsec=10.0, centroid_noise_px=0.005,
                         principal_offset_px=(100.0, -60.0), collimation_arcsec=(300.0, -120.0),
                         inclinometer_zero_arcsec=(4.0, 2.0), focal_error_frac=0.01, parity=parity,
                         inclinometer_angle_deg=-20.0, seed=seed)
        sim, cycle, result = solved(spec)
        st = position_cycle(cycle, result)
        north, east = error_arcsec(st, sim.true_site)
        assert abs(north) < 0.003 and abs(east) < 0.003, (parity, north, east)
        assert st.stats["fitted_focal_length_px"] == pytest.approx(sim.true_focal_length_px, rel=1e-5)


def _normalised_errors(seeds) -> np.ndarray:
    z = []
    for seed in seeds:
        site = list(SITES.values())[seed % len(SITES)]
        extra = OFFSETS if seed % 2 else {}
        sim, cycle, result = solved(spec_of(**site, **extra, seed=100 + seed))
        st = position_cycle(cycle, result)
        north, east = error_arcsec(st, sim.true_site)
        z += [north / st.lat_sigma_arcsec, east / st.east_sigma_arcsec]
    return np.array(z)


def test_sigmas_are_honest_over_a_few_cycles():
    z = _normalised_errors(range(8))
    assert 0.5 <= np.sqrt(np.mean(z**2)) <= 2.0, z
    assert np.all(np.abs(z) < 4.5), z


@pytest.mark.slow
def test_sigmas_are_honest_over_many_cycles():
    z = _normalised_errors(range(30))
    assert 0.5 <= np.sqrt(np.mean(z**2)) <= 2.0, z
    assert abs(np.mean(z)) < 0.5


# --------------------------------------------------------------------------- signs of the corrections
@pytest.mark.parametrize("lat_deg, lon_deg", [(34.25, 108.95), (50.0, 20.0), (-40.0, -70.0)])
def test_polar_motion_sign_and_size(lat_deg, lon_deg):
    sim, cycle, result = solved(spec_of(lat_deg=lat_deg, lon_deg=lon_deg, seed=3))
    on = position_cycle(cycle, result)
    off = position_cycle(cycle, result, PositioningConfig(corrections=Corrections(polar_motion=False)))
    inst = instant_from_iso(sim.frames[8].time_utc)
    xp, yp = inst.xp_rad / ARCSEC, inst.yp_rad / ARCSEC
    phi, lam = np.deg2rad(on.lat_deg), np.deg2rad(on.lon_deg)
    # without polar motion the result is referred to the CIP:
    # Phi + x cos L - y sin L, Lambda + (x sin L + y cos L) tan Phi
    d_lat = xp * np.cos(lam) - yp * np.sin(lam)
    d_lon = (xp * np.sin(lam) + yp * np.cos(lam)) * np.tan(phi)
    # the same from ERFA's polar-motion matrix (V_ITRS = rpom V_TIRS)
    rpom = erfa.pom00(inst.xp_rad, inst.yp_rad, 0.0)
    la, lo = latlon_of_itrs(rpom.T @ enu_basis_itrs(phi, lam)[2])
    assert np.rad2deg(la - phi) * 3600 == pytest.approx(d_lat, rel=1e-3, abs=1e-4)
    assert np.rad2deg(lo - lam) * 3600 == pytest.approx(d_lon, rel=1e-3, abs=1e-4)
    north, east = shift_arcsec(off, on)
    assert north == pytest.approx(d_lat, rel=0.1, abs=1e-3)
    assert east == pytest.approx(d_lon * np.cos(phi), rel=0.1, abs=1e-3)
    assert np.sign(north) == np.sign(d_lat) and abs(north) > 0.02


def test_diurnal_aberration_sign_and_size():
    """The observer moves east at w r_axis; stars appear shifted toward east by w r_axis / c.

    Without it the computed places lie west of the seen ones, so the zenith tied to them
    lies west: Lambda cos(Phi) drops by ~0.32" cos(phi), Phi does not move.
    """
    sim, cycle, result = solved(spec_of(lat_deg=34.25, lon_deg=108.95, seed=3))
    on = position_cycle(cycle, result)
    off = position_cycle(cycle, result, PositioningConfig(corrections=Corrections(diurnal_aberration=False)))
    site = sim.manifest_site
    xyz = erfa.gd2gc(1, site.lon_rad, site.lat_rad, site.height_m)
    k_arcsec = 7.292115e-5 * np.hypot(xyz[0], xyz[1]) / erfa.CMPS / ARCSEC
    assert k_arcsec == pytest.approx(0.32 * np.cos(site.lat_rad), rel=0.01)
    north, east = shift_arcsec(off, on)
    assert east == pytest.approx(-k_arcsec, rel=0.1)
    assert abs(north) < 0.01


def test_dut1_sign_and_size():
    """Without UT1-UTC the Earth rotation angle lags by w dUT1: Lambda grows by 15.04" per second of dUT1."""
    sim, cycle, result = solved(spec_of(lat_deg=34.25, lon_deg=108.95, seed=3))
    on = position_cycle(cycle, result)
    off = position_cycle(cycle, result, PositioningConfig(corrections=Corrections(dut1=False)))
    dut1 = instant_from_iso(sim.frames[8].time_utc).dut1_s
    rate = 2 * np.pi * 1.00273781191135448 / 86400.0 / ARCSEC  # arcsec of ERA per second of UT1
    assert (off.lon_deg - on.lon_deg) * 3600 == pytest.approx(rate * dut1, rel=0.1)
    assert abs(dut1) > 0.01 and abs(off.lat_deg - on.lat_deg) * 3600 < 0.01


def _tilted_readings(sim, station: Site) -> list[tuple[float, float]]:
    """Inclinometer readings of a camera at ``station`` whose images are those simulated at ``sim.true_site``.

    A level camera at the simulated site sees what a camera at ``station`` tilted by the angle between
    the two plumb lines sees; its pixel axes, seen from ``station``, give the readings.
    """
    spec = sim.spec
    b_sim = enu_basis_itrs(sim.true_site.lat_rad, sim.true_site.lon_rad)
    b_st = enu_basis_itrs(station.lat_rad, station.lon_rad)
    out = []
    for fr in sim.frames:
        psi = (spec.azimuth0_deg - spec.parity * fr.rotation_deg) * DEG
        axes = np.array([[np.cos(psi), np.sin(psi), 0.0], [-np.sin(psi), np.cos(psi), 0.0]])
        seen = axes @ b_sim @ b_st.T  # pixel x and y axes in the station's ENU frame
        theta1, theta2 = np.arcsin(seen[0, 2]), np.arcsin(spec.parity * seen[1, 2])
        out.append(tilt_to_inclinometer(theta1, theta2, spec.inclinometer_angle_deg))
    return out


@pytest.mark.parametrize("north_arcsec, east_arcsec", [(10.0, 0.0), (0.0, -10.0)])
def test_constant_tilt_sign(north_arcsec, east_arcsec):
    """A camera tilted by a constant 10" (toward north, toward west) on a level station.

    With the tilt correction the result is the station; without it, the optical axis: the
    result moves by the tilt toward where the camera leans.
    """
    sim = simulate_cycle(CycleSpec(lat_deg=34.25, lon_deg=108.95, centroid_noise_px=0.08, seed=5))
    lat0 = sim.true_site.lat_deg - north_arcsec / 3600.0
    lon0 = sim.true_site.lon_deg - east_arcsec / 3600.0 / np.cos(np.deg2rad(lat0))
    station = Site.from_deg(lat0, lon0, sim.true_site.height_m)
    cycle = inputs_from(sim, _tilted_readings(sim, station))
    result = solve_cycle(cycle, "common")
    with_tilt = position_cycle(cycle, result)
    without = position_cycle(cycle, result, PositioningConfig(use_tilt=False))
    north, east = error_arcsec(with_tilt, station)
    assert abs(north) < 0.05 and abs(east) < 0.05
    assert all(f.tilt_arcsec is not None for f in with_tilt.frames)
    assert all(f.tilt_arcsec is None for f in without.frames)
    d_north, d_east = shift_arcsec(without, with_tilt)
    assert d_north == pytest.approx(north_arcsec, abs=0.01)
    assert d_east == pytest.approx(east_arcsec, abs=0.01)


def test_use_tilt_false_shifts_each_frame_by_its_own_tilt():
    sim, cycle, result = solved(spec_of(**SITES["xian"], seed=11))
    on = position_cycle(cycle, result)
    off = position_cycle(cycle, result, PositioningConfig(use_tilt=False))
    for f_on, f_off, sf in zip(on.frames, off.frames, sim.frames):
        moved = np.hypot(*station_shift_arcsec(f_off.zenith_lat_deg, f_off.zenith_lon_deg,
                                               f_on.zenith_lat_deg, f_on.zenith_lon_deg))
        tilt = np.hypot(*sf.theta_rad) / ARCSEC
        assert moved == pytest.approx(tilt, abs=0.02 + 0.01 * tilt)


# --------------------------------------------------------------------------- robustness and bad cases
def test_spoiled_frame_is_flagged_and_the_result_kept():
    sim = simulate_cycle(spec_of(**SITES["xian"], seed=31))
    tilts = [f.tilt_arcsec for f in sim.frames]
    tilts[4] = (tilts[4][0] + 30.0, tilts[4][1])  # frame 5: the inclinometer reading is 30" off
    cycle = inputs_from(sim, tilts)
    result = solve_cycle(cycle, "common")
    st = position_cycle(cycle, result)
    assert st.outliers == (5,)
    frame5 = st.frames[4]
    assert frame5.position == 5 and frame5.outlier and not frame5.used and "normalised residual" in frame5.reason
    assert np.hypot(frame5.residual_east_arcsec, frame5.residual_north_arcsec) > 20.0
    assert st.n_frames == 15 and sum(f.used for f in st.frames) == 15
    north, east = error_arcsec(st, sim.true_site)
    assert abs(north) <= 0.05 and abs(east) <= 0.05


def test_two_spoiled_frames_are_both_flagged():
    sim = simulate_cycle(spec_of(**SITES["xian"], seed=31))
    tilts = [f.tilt_arcsec for f in sim.frames]
    tilts[4] = (tilts[4][0] + 30.0, tilts[4][1])
    tilts[11] = (tilts[11][0], tilts[11][1] - 2.0)  # 2": ~40 sigma of a frame
    cycle = inputs_from(sim, tilts)
    st = position_cycle(cycle, solve_cycle(cycle, "common"))
    assert sorted(st.outliers) == [5, 12]
    assert [f.position for f in st.frames if f.outlier] == [5, 12]
    north, east = error_arcsec(st, sim.true_site)
    assert abs(north) <= 0.05 and abs(east) <= 0.05


def test_a_bad_star_is_clipped():
    sim, cycle, result = solved(spec_of(**SITES["xian"], seed=11))
    frame = cycle.frames[2]
    xy = frame.xy_px.copy()
    xy[np.nonzero(result.frames[2].ids)[0][5]] += (1.5, -1.0)  # a blend or a misidentification: 1.8 px off
    frames = cycle.frames[:2] + (dataclasses.replace(frame, xy_px=xy),) + cycle.frames[3:]
    st = position_cycle(dataclasses.replace(cycle, frames=frames), result)
    assert [f.n_clipped for f in st.frames][2] == 1
    assert st.frames[2].rms_px < 0.2
    north, east = error_arcsec(st, sim.true_site)
    assert abs(north) <= 0.05 and abs(east) <= 0.05


def test_one_identified_frame_is_a_failure():
    sim, cycle, result = solved(spec_of(**SITES["xian"], seed=11))
    frames = [dataclasses.replace(f, failure="unreadable") if f.position != 9 else f for f in cycle.frames]
    bad = dataclasses.replace(cycle, frames=tuple(frames))
    st = position_cycle(bad, solve_cycle(bad, "common"))
    assert isinstance(st, PositioningFailure) and not st
    assert "only 1 frames" in st.reason
    assert len(st.frames) == 16 and all(f.status == "skipped" for f in st.frames if f.position != 9)
    json.dumps(st.to_document(), allow_nan=False)


def test_frames_with_too_few_stars_are_skipped():
    sim, cycle, result = solved(spec_of(**SITES["xian"], seed=11))

    def thinned(keep_full):
        frames = []
        for fr in result.frames:
            ids = fr.ids.copy()
            if fr.position not in keep_full:
                ids[np.nonzero(ids)[0][3:]] = 0  # three stars left
            frames.append(dataclasses.replace(fr, ids=ids))
        return dataclasses.replace(result, frames=frames)

    st = position_cycle(cycle, thinned({1, 9}))  # frames 1 and 9 are opposite: enough
    assert st and st.n_frames == 2
    assert all("only 3 identified stars" in f.reason for f in st.frames if f.position not in (1, 9))
    north, east = error_arcsec(st, sim.true_site)
    assert abs(north) <= 0.15 and abs(east) <= 0.15
    fail = position_cycle(cycle, thinned({9}))
    assert not fail and isinstance(fail, PositioningFailure) and "only 1 frames" in fail.reason


def test_two_opposite_frames():
    sim, cycle, result = solved(spec_of(**SITES["xian"], n_frames=2, rotations_deg=(0.0, 180.0), seed=41))
    st = position_cycle(cycle, result)
    assert st and st.n_frames == 2 and st.offset.estimated and st.dof == 0
    assert "no degrees of freedom" in st.sigma_basis
    north, east = error_arcsec(st, sim.true_site)
    assert abs(north) <= 0.1 and abs(east) <= 0.1


def test_offset_not_estimated_when_all_frames_look_alike():
    sim, cycle, result = solved(spec_of(**SITES["xian"], rotations_deg=(0.0,) * 16, seed=51))
    st = position_cycle(cycle, result)
    assert st and not st.offset.estimated and "span" in st.offset.reason
    assert st.offset.rotation_spread < 0.01
    north, east = error_arcsec(st, sim.true_site)
    assert abs(north) <= 0.05 and abs(east) <= 0.05


# --------------------------------------------------------------------------- document, config, speed
def test_document_is_json_ready():
    sim, cycle, result = solved(spec_of(**SITES["xian"], seed=11))
    doc = position_cycle(cycle, result).to_document()
    text = json.dumps(doc, allow_nan=False)
    back = json.loads(text)
    for key in ("lat_deg", "lon_deg", "lat_sigma_arcsec", "lon_sigma_arcsec", "n_frames", "n_stars", "xi_arcsec",
                "eta_arcsec", "frames", "offset", "outliers", "iterations"):
        assert key in back
    assert {"position", "zenith_lat_deg", "zenith_lon_deg", "corrected_lat_deg", "n_stars", "rms_px",
            "residual_east_arcsec", "residual_north_arcsec", "used", "outlier"} <= set(back["frames"][0])
    assert len(back["frames"]) == 16
    # one encoding per quantity (format 1.0): the station's and the frames' sigmas under the same names
    assert back["east_sigma_arcsec"] > 0 and back["lat_sigma_arcsec"] > 0
    assert not {"sigma_east_arcsec", "sigma_north_arcsec", "cov_arcsec2"} & set(back)
    f0 = back["frames"][0]
    assert f0["east_sigma_arcsec"] > 0 and f0["north_sigma_arcsec"] > 0 and -1 < f0["east_north_correlation"] < 1
    assert not {"sigma_east_arcsec", "sigma_north_arcsec", "corr", "cov_arcsec2", "rotation_deg"} & set(f0)
    # the frame's tilt reading under the manifest's name, order and signs
    assert f0["tilt_arcsec"] == pytest.approx(list(cycle.frames[0].tilt_arcsec), abs=1e-6)


def test_config_is_checked():
    with pytest.raises(ValueError):
        PositioningConfig(min_stars=3)
    with pytest.raises(ValueError):
        PositioningConfig(max_iterations=0)


# the speed of positioning a 16-frame cycle is `dzc bench position`'s figure (no wall-clock asserts here)
