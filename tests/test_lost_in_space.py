"""Lost-in-space (issue 13 item 4): frames identified with no prior, and what was wrong with the prior.

The default tests use a pattern index of a declination band of Hipparcos-2 (27-42 deg, the sky over
the simulated station at 34.25 deg: a few seconds to build); the whole-sky index is behind
``@pytest.mark.slow`` and in ``dzc bench lost``. Truth comes from the simulator (true ids, the true
station); the pattern geometry is checked against brute force and rotations/mirrors of the sphere.
"""

import itertools
import json
import subprocess
import sys

import numpy as np
import pytest
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from dzc.astrometry import instant_from_iso, zenith_icrs
from dzc.catalog import Catalog, load_catalog, radec_to_unit
from dzc.cycle import CycleInput, FrameInput, solve_cycle
from dzc.identification import lost
from dzc.io.results import validate_result
from dzc.identification.lost import LostOptions, build_index, identify_lost, pattern_geometry, pattern_index
from dzc.positioning import position_cycle
from dzc.positioning.diagnosis import clock_offset_s, describe_offset, format_duration
from dzc.simulate import CycleSpec, simulate_cycle
from dzc.simulate.cycle import _iso_plus
from dzc.units import ARCSEC

BAND_DEG = (27.0, 42.0)


@pytest.fixture(scope="module")
def band_catalog():
    """Hipparcos-2 stars of a declination band: the catalog the cycles are identified with."""
    hip = load_catalog("hip2")
    dec = np.rad2deg(np.asarray(hip.stars["dec_rad"]))
    stars = np.array(hip.stars[(dec >= BAND_DEG[0]) & (dec <= BAND_DEG[1])])
    tree = cKDTree(radec_to_unit(stars["ra_rad"], stars["dec_rad"]))
    return Catalog(name="hip2-band-27-42", stars=stars, epoch_jyear=hip.epoch_jyear, _tree=tree)


@pytest.fixture(scope="module")
def cache(tmp_path_factory):
    """A cache folder of this module's own (the index is built there once)."""
    with pytest.MonkeyPatch.context() as mp:
        folder = tmp_path_factory.mktemp("dzc-cache")
        mp.setenv("DZC_CACHE_DIR", str(folder))
        lost._MEMORY.clear()
        yield folder
        lost._MEMORY.clear()


def _cycle_input(sim, shift_s: float = 0.0) -> CycleInput:
    frames = tuple(FrameInput(f.position, _iso_plus(f.time_utc, shift_s) if shift_s else f.time_utc, f.rotation_deg,
                              f.xy_px, f.flux, f.tilt_arcsec) for f in sim.frames)
    return CycleInput(sim.manifest_site, sim.camera, frames, mag_limit=sim.spec.mag_limit)


# --------------------------------------------------------------------------- pattern geometry
def test_pattern_shape_is_the_same_under_rotations_and_mirrors_of_the_sky():
    rng = np.random.default_rng(3)
    centre = np.array([0.3, -0.2, 0.93])
    pts = centre / np.linalg.norm(centre) + rng.normal(0, 0.02, (200, 4, 3))
    pts /= np.linalg.norm(pts, axis=2, keepdims=True)
    turn = Rotation.random(random_state=4).as_matrix() @ np.diag([1.0, 1.0, -1.0])  # a mirror too
    r1, big1, small1, order1 = pattern_geometry(pts)
    r2, big2, small2, order2 = pattern_geometry(pts @ turn.T)
    assert np.allclose(r1, r2, atol=1e-9) and np.allclose(big1, big2, atol=1e-12)
    assert np.array_equal(order1, order2)
    # the separations are the great-circle angles (an independent formula)
    a, b = pts[:, 0], pts[:, 1]
    angle = np.arctan2(np.linalg.norm(np.cross(a, b), axis=1), np.einsum("ij,ij->i", a, b))
    assert np.all(big1 >= angle - 1e-12) and np.all(small1 <= angle + 1e-12)


def test_four_star_cliques_are_every_four_stars_within_the_span():
    rng = np.random.default_rng(5)
    vec = np.array([0.0, 0.0, 1.0]) + np.column_stack([rng.uniform(-0.04, 0.04, (40, 2)), np.zeros(40)])
    vec /= np.linalg.norm(vec, axis=1, keepdims=True)
    span, min_edge = 0.03, 0.004
    found = {tuple(q) for q in lost.four_star_cliques(vec, span, min_edge).tolist()}
    sep = np.arccos(np.clip(vec @ vec.T, -1, 1))
    brute = {q for q in itertools.combinations(range(len(vec)), 4)
             if all(min_edge <= sep[i, j] <= span for i, j in itertools.combinations(q, 2))}
    assert found == brute and len(brute) > 50


# --------------------------------------------------------------------------- single frames
def _frames_in_band(n: int, seed: int):
    rng = np.random.default_rng(seed)
    out = []
    for k in range(n):
        spec = CycleSpec(lat_deg=float(rng.uniform(BAND_DEG[0] + 3, BAND_DEG[1] - 3)),
                         lon_deg=float(rng.uniform(-180, 180)), start_utc=f"2025-0{k % 9 + 1}-1{k % 9}T{k % 24:02d}:10:00",
                         n_frames=1, rotations_deg=(float(rng.uniform(0, 360)),), false_fraction=0.15,
                         missing_fraction=0.1, parity=(1, -1)[k % 2], seed=40 + k)
        out.append(simulate_cycle(spec))
    return out


def _identify_lost_checked(fr, catalog, camera, index, mag_limit: float):
    """``identify_lost`` of one simulated frame; where it identifies, every id must be the true one."""
    sol = identify_lost(fr.xy_px, catalog, camera, index,
                        LostOptions(instant_from_iso(fr.time_utc).jyear, mag_limit, fr.flux))
    if sol:
        assert np.array_equal(sol.solution.ids, fr.true_id[sol.solution.det_index]), "a wrong id"
    return sol


def test_frames_anywhere_in_the_band_are_identified_with_no_prior(band_catalog, cache):
    sims = _frames_in_band(6, seed=11)
    index = pattern_index(band_catalog, sims[0].camera, 10.5)
    assert len(index) > 0 and index.nbytes < 200e6
    n_ok = 0
    for sim in sims:
        fr = sim.frames[0]
        inst = instant_from_iso(fr.time_utc)
        sol = _identify_lost_checked(fr, band_catalog, sim.camera, index, 10.5)
        if not sol:
            continue
        n_ok += 1
        assert sol.solution.transform.parity == sim.spec.parity
        # a level camera: the principal point sees the true zenith (ICRS, astrometric)
        sep = np.arccos(np.clip(sol.pointing_icrs @ zenith_icrs(inst, sim.true_site), -1, 1))
        assert sep < 5 * ARCSEC
    assert n_ok >= 5


def test_a_frame_of_sky_the_index_does_not_cover_is_not_identified(band_catalog, cache):
    """A frame from outside the band: the whole-sky search finds nothing, and says so (no wrong ids)."""
    index = pattern_index(band_catalog, simulate_cycle(CycleSpec(n_frames=1)).camera, 10.5)
    for seed, lat in ((1, -60.0), (2, 5.0)):
        sim = simulate_cycle(CycleSpec(lat_deg=lat, n_frames=1, false_fraction=0.15, seed=seed))
        fr = sim.frames[0]
        sol = identify_lost(fr.xy_px, band_catalog, sim.camera, index,
                            LostOptions(instant_from_iso(fr.time_utc).jyear, 10.5, fr.flux))
        assert not sol and "no pattern" in sol.reason


# --------------------------------------------------------------------------- cycles with a wrong prior
CASES = {
    "site 5 deg off": (dict(site_error_deg=5.0, seed=1), 0.0, "the site is 5.0 deg from the zenith seen"),
    "site 20 deg off": (dict(site_error_deg=20.0, seed=2), 0.0, "the site is 19.8 deg from the zenith seen"),
    "clock 8 h ahead": (dict(seed=3), 8 * 3600.0 + 2.0, "frame times are 8 h 00 min 02 s ahead of the sky"),
}


@pytest.mark.parametrize("case", list(CASES))
def test_a_cycle_whose_prior_is_wrong_is_identified_and_the_offset_named(band_catalog, cache, case):
    extra, shift_s, words = CASES[case]
    sim = simulate_cycle(CycleSpec(false_fraction=0.2, missing_fraction=0.1, **extra))
    cycle = _cycle_input(sim, shift_s)
    res = solve_cycle(cycle, catalog=band_catalog)
    assert res.prior is not None and len(res.prior.positions) >= 2
    n_ok = sum(r.status == "identified" for r in res.frames)
    wrong = sum(int(((r.ids != 0) & (r.ids != f.true_id)).sum()) for r, f in zip(res.frames, sim.frames))
    assert n_ok >= 15 and wrong == 0
    station = position_cycle(cycle, res, catalog=band_catalog)
    assert station.quality == "suspect" and station.warnings[0].gate == "prior"
    assert words in station.warnings[0].message
    if not shift_s:  # the station is from the sky: the true one (the manifest's site only was wrong)
        assert abs(station.lat_deg - sim.true_site.lat_deg) * 3600 < 0.05
        assert abs(station.lon_deg - sim.true_site.lon_deg) * 3600 * np.cos(sim.true_site.lat_rad) < 0.05


def test_a_cycle_of_sky_the_catalog_lacks_fails_and_says_the_sky_was_searched(band_catalog, cache):
    sim = simulate_cycle(CycleSpec(lat_deg=-30.0, n_frames=4, rotations_deg=(0.0, 90.0, 180.0, 270.0),
                                   site_error_deg=5.0, seed=7))
    res = solve_cycle(_cycle_input(sim), catalog=band_catalog)
    assert res.prior is None and res.stats["n_frames_identified"] == 0
    assert all("no frame could be identified without the prior either" in r.reason for r in res.frames)


def test_a_good_prior_does_not_start_the_lost_in_space_search(band_catalog, cache):
    sim = simulate_cycle(CycleSpec(n_frames=4, rotations_deg=(0.0, 90.0, 180.0, 270.0), seed=6))
    res = solve_cycle(_cycle_input(sim), catalog=band_catalog)
    assert res.prior is None and "lost_ms" not in res.stats


def test_the_api_solves_a_manifest_with_a_time_zone_slip_as_suspect(band_catalog, cache, tmp_path):
    import dzc
    from dzc.simulate import write_cycle

    manifest = write_cycle(simulate_cycle(CycleSpec(n_frames=6, seed=8)), tmp_path)
    doc = json.loads(manifest.read_text())
    for fr in doc["frames"]:
        fr["time_utc"] = _iso_plus(fr["time_utc"], -5.5 * 3600)  # half-hour zone, times behind
    manifest.write_text(json.dumps(doc))
    sol = dzc.solve(manifest, catalog=band_catalog)
    assert sol.result.stats["n_frames_identified"] == 6
    assert sol.station.quality == "suspect"
    doc = sol.to_dict()
    validate_result(doc)  # the result schema knows the "prior" member
    first = doc["station"]["warnings"][0]
    assert first["gate"] == "prior" and "frame times are 5 h 30 min 00 s behind the sky" in first["message"]
    assert "5 h 30 min" in doc["prior"]["message"] and len(doc["prior"]["frames"]) >= 2


# --------------------------------------------------------------------------- wording
def test_the_offset_is_worded_as_clock_or_site():
    lat = 34.25
    d_lon = -(8 * 3600 + 2) * 15.0410686 / 3600  # 8 h 00 min 02 s of Earth rotation
    assert abs(clock_offset_s(d_lon) - 28802.0) < 1e-6
    text = describe_offset(0.0001, d_lon, lat)
    assert text.startswith("frame times are 8 h 00 min 02 s ahead of the sky") and "site.lon_deg" in text
    text = describe_offset(5.0, 0.0, lat)
    assert text.startswith("the site is 5.0 deg from the zenith seen") and "frame times" not in text
    # 3 deg of longitude is not a whole number of half-hours: the site first, the clock as the alternative
    text = describe_offset(0.0, 3.0, lat)
    assert text.index("site.lon_deg") < text.index("frame times are 11 min 58 s behind the sky")
    assert format_duration(42.4) == "42 s" and format_duration(-3725) == "1 h 02 min 05 s"
    # 13 h ahead turns the sky by more than half a turn: seen as 10 h 56 min behind, worded as 13 h ahead
    d_lon = (-13 * 15.0410686 + 180) % 360 - 180
    assert describe_offset(0.0, d_lon, lat).startswith("frame times are 13 h 00 min 00 s ahead of the sky")


# --------------------------------------------------------------------------- the cache
def test_the_index_is_cached_on_disk_and_rebuilt_when_damaged(band_catalog, cache):
    camera = simulate_cycle(CycleSpec(n_frames=1, width_px=2048, height_px=1536, focal_length_mm=450.0)).camera
    lost._MEMORY.clear()
    built = pattern_index(band_catalog, camera, 9.0)
    path = lost.index_path(band_catalog, camera, 9.0)
    assert path.exists() and path.parent == cache
    lost._MEMORY.clear()
    again = pattern_index(band_catalog, camera, 9.0)
    assert np.array_equal(again.keys, built.keys) and np.array_equal(again.quads, built.quads)
    path.write_bytes(path.read_bytes()[:1000])  # truncated
    lost._MEMORY.clear()
    rebuilt = pattern_index(band_catalog, camera, 9.0)
    assert np.array_equal(rebuilt.keys, built.keys)


# --------------------------------------------------------------------------- whole sky (slow)
@pytest.mark.slow
def test_whole_sky_index_fits_its_budget_and_identifies_frames_anywhere(cache):
    hip = load_catalog("hip2")
    camera = simulate_cycle(CycleSpec(n_frames=1)).camera
    index = build_index(hip, camera, 10.5)
    assert index.nbytes < 200e6
    rng = np.random.default_rng(9)
    n_ok = 0
    for k in range(16):
        sim = simulate_cycle(CycleSpec(lat_deg=float(rng.uniform(-85, 85)), lon_deg=float(rng.uniform(-180, 180)),
                                       n_frames=1, rotations_deg=(float(rng.uniform(0, 360)),), false_fraction=0.15,
                                       missing_fraction=0.1, seed=200 + k))
        fr = sim.frames[0]
        n_ok += bool(_identify_lost_checked(fr, hip, sim.camera, index, 10.5))
    assert n_ok >= 15


@pytest.mark.slow
def test_dzc_solve_exits_3_naming_the_clock_offset(cache, tmp_path):
    from dzc.simulate import write_cycle

    manifest = write_cycle(simulate_cycle(CycleSpec(false_fraction=0.2, missing_fraction=0.1, seed=3)), tmp_path)
    doc = json.loads(manifest.read_text())
    for fr in doc["frames"]:
        fr["time_utc"] = _iso_plus(fr["time_utc"], 8 * 3600.0)
    manifest.write_text(json.dumps(doc))
    run = subprocess.run([sys.executable, "-m", "dzc.cli", "solve", str(manifest)], capture_output=True, text=True)
    assert run.returncode == 3
    assert "frame times are 8 h 00 min 00 s ahead of the sky" in run.stderr.splitlines()[0]


@pytest.mark.slow
def test_a_small_deep_field_is_identified_with_no_prior_from_a_band_catalog(cache, tmp_path):
    """A TZK2-D-like camera (1530 x 1020 px, 9 um, 1020 mm: 47' x 32', stars to G 14) over a synthetic
    Gaia band: the index covers the band (a field this small takes a band about the site's latitude)."""
    sys.path.insert(0, str(__import__("pathlib").Path(__file__).parent))
    from deep_catalog import write_synthetic_gaia

    from dzc.catalog import import_catalog

    import_catalog(write_synthetic_gaia(tmp_path / "band.csv", "csv", dec_band=(32.0, 36.5), g_max=14.0, seed=1),
                   "deepband")
    cat = load_catalog("deepband")
    n_ok, index = 0, None
    for k in range(8):
        rng = np.random.default_rng(k)
        sim = simulate_cycle(CycleSpec(lon_deg=float(rng.uniform(-180, 180)), n_frames=1, width_px=1530, height_px=1020,
                                       focal_length_mm=1020.0, mag_limit=14.0, catalog="deepband", false_fraction=0.1,
                                       missing_fraction=0.1, rotations_deg=(float(rng.uniform(0, 360)),), seed=k))
        index = index or pattern_index(cat, sim.camera, 14.0, 34.25)
        fr = sim.frames[0]
        n_ok += bool(_identify_lost_checked(fr, cat, sim.camera, index, 14.0))
    assert index.nbytes < 200e6 and n_ok >= 6
