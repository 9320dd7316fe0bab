"""Trust (issue 10): every everyday mistake gives the right station or a suspect one (exit 3) naming its cause.

Each mistake is applied to a cycle written by ``dzc simulate`` (the manifest or the star lists edited
as a careless user would), then solved by ``dzc solve``. The truth comes from the simulator's
``truth.json``; the expected causes are the issue's list.
"""

from __future__ import annotations

import dataclasses
import json
import shutil
from pathlib import Path

import numpy as np
import pytest
from astropy.coordinates import Angle

from dzc.angles import UNICODE, format_dms
from dzc.cli import _dms, main
from dzc.cycle import CycleInput, FrameInput, solve_cycle
from dzc.positioning import position_cycle, station_shift_arcsec
from dzc.report.html import dms as report_dms
from dzc.simulate.cycle import CycleSpec, _iso_plus, simulate_cycle, write_cycle

#: a level-enough DZC whose inclinometer reads tilts up to 10" (so tilt mistakes matter)
BASE = dict(tilt_max_arcsec=10.0, centroid_noise_px=0.08)


@pytest.fixture(scope="module")
def cycle_dir(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("quality") / "good"
    write_cycle(simulate_cycle(CycleSpec(**BASE, seed=3)), out)
    return out


def _edit(folder: Path, name: str, edit) -> Path:
    """A copy of the cycle's manifest with ``edit(manifest_dict)`` applied, in the same folder."""
    doc = json.loads((folder / "manifest.json").read_text())
    edit(doc)
    path = folder / f"{name}.json"
    path.write_text(json.dumps(doc))
    return path


def _solve(capsys, path: Path, *extra: str):
    rc = main(["solve", str(path), "--json", "--quiet", *extra])
    out, err = capsys.readouterr()
    return rc, json.loads(out), err


def _error_arcsec(station: dict, folder: Path) -> tuple[float, float]:
    truth = json.loads((folder / "truth.json").read_text())["station"]
    return station_shift_arcsec(station["lat_deg"], station["lon_deg"], truth["lat_deg"], truth["lon_deg"])


def _assert_suspect(rc, doc, err, gate: str, *words: str):
    st = doc["station"]
    assert rc == 3, (rc, st.get("warnings"))
    assert st["quality"] == "suspect" and st["warnings"][0]["gate"] == gate, st["warnings"]
    first = err.strip().splitlines()[0]
    assert first.startswith("dzc: suspect:") and all(w in first for w in words), first


def _tilts(doc, fn):
    for f in doc["frames"]:
        f["tilt_arcsec"] = fn(f["tilt_arcsec"])


# --------------------------------------------------------------------------- no false alarms
def test_good_cycle_is_ok_exit_0_with_deflection_sigmas(capsys, cycle_dir):
    rc, doc, err = _solve(capsys, cycle_dir / "manifest.json")
    st = doc["station"]
    assert rc == 0 and st["quality"] == "ok" and st["warnings"] == [], err
    north, east = _error_arcsec(st, cycle_dir)
    assert abs(north) < 3 * st["lat_sigma_arcsec"] + 0.01 and abs(east) < 3 * st["east_sigma_arcsec"] + 0.01
    assert st["xi_sigma_arcsec"] == pytest.approx(st["lat_sigma_arcsec"], rel=1e-6)
    assert st["eta_sigma_arcsec"] == pytest.approx(st["east_sigma_arcsec"], rel=1e-3)
    assert -1 <= st["xi_eta_correlation"] <= 1


def test_the_demo_cycle_is_ok(capsys):
    demo = Path(__file__).parents[1] / "src" / "dzc" / "data" / "demo-cycle" / "manifest.json"
    rc = main(["solve", str(demo), "--quiet"])
    out, _err = capsys.readouterr()
    assert rc == 0 and out.splitlines()[0].startswith("quality: ok")


def test_the_positioning_tests_cycles_raise_no_alarm():
    """The simulated cycles of tests/test_positioning.py (sites, offsets, mirrored readout, focal error)."""
    from test_positioning import OFFSETS, SITES, inputs_from, spec_of

    for seed in range(6):
        site = list(SITES.values())[seed % len(SITES)]
        for extra in ({}, OFFSETS):
            sim = simulate_cycle(spec_of(**site, **extra, seed=100 + seed))
            cycle = dataclasses.replace(inputs_from(sim), parity=sim.spec.parity)
            st = position_cycle(cycle, solve_cycle(cycle, "common"))
            assert st.quality == "ok", (seed, [w.message for w in st.warnings])


# --------------------------------------------------------------------------- tilt mistakes
@pytest.mark.parametrize("name, edit, words", [
    ("sign", lambda d: _tilts(d, lambda t: [-t[0], -t[1]]), ("signs", "flipped")),
    ("swap", lambda d: _tilts(d, lambda t: [t[1], t[0]]), ("swapped",)),
    ("degrees", lambda d: _tilts(d, lambda t: [t[0] / 3600, t[1] / 3600]), ("unit", "degrees")),
    ("angle", lambda d: d["camera"].update(inclinometer_angle_deg=90.0), ("inclinometer angle", "90")),
])
def test_tilt_mistakes_are_suspect_and_named(capsys, cycle_dir, name, edit, words):
    rc, doc, err = _solve(capsys, _edit(cycle_dir, f"tilt-{name}", edit))
    _assert_suspect(rc, doc, err, "tilt", *words)
    assert any(w["gate"] == "chi2" for w in doc["station"]["warnings"])  # shown, not only written


def test_frame_without_tilt_and_no_tilt_at_all_are_suspect():
    sim = simulate_cycle(CycleSpec(**BASE, seed=3))
    frames = tuple(FrameInput(f.position, f.time_utc, f.rotation_deg, f.xy_px, f.flux, f.tilt_arcsec) for f in sim.frames)
    base = CycleInput(sim.manifest_site, sim.camera, frames, mag_limit=10.5)
    one = dataclasses.replace(base, frames=tuple(dataclasses.replace(f, tilt_arcsec=None) if f.position == 5 else f
                                                 for f in frames))
    st = position_cycle(one, solve_cycle(one, "common"))
    assert st.quality == "suspect" and st.warnings[0].gate == "tilt_missing" and "[5]" in st.warnings[0].message
    none = dataclasses.replace(base, frames=tuple(dataclasses.replace(f, tilt_arcsec=None) for f in frames))
    st = position_cycle(none, solve_cycle(none, "common"))
    assert st.quality == "suspect" and st.warnings[0].gate == "tilt_missing"
    assert any(w.gate == "chi2" and w.value > 100 for w in st.warnings)
    # a camera without inclinometer, said so: the sigmas carry the unknown tilt, no alarm
    declared = dataclasses.replace(none, tilt_mode="none")
    st = position_cycle(declared, solve_cycle(declared, "common"))
    north, east = station_shift_arcsec(st.lat_deg, st.lon_deg, sim.true_site.lat_deg, sim.true_site.lon_deg)
    assert st.quality == "ok" and abs(north) < 3 * st.lat_sigma_arcsec and abs(east) < 3 * st.east_sigma_arcsec


# --------------------------------------------------------------------------- star lists
@pytest.mark.parametrize("name, change", [
    ("transposed", lambda xy: xy[:, ::-1]),
    ("mirrored", lambda xy: np.column_stack([4095.0 - xy[:, 0], xy[:, 1]])),
])
def test_transposed_or_mirrored_star_lists_are_suspect(capsys, cycle_dir, name, change):
    folder = cycle_dir.parent / name
    shutil.copytree(cycle_dir, folder)
    for csv in folder.glob("frame_*.csv"):
        rows = np.loadtxt(csv, delimiter=",", skiprows=1)
        xy = change(rows[:, :2])
        csv.write_text("x,y,flux\n" + "\n".join(f"{x:.4f},{y:.4f},{f:.2f}" for (x, y), f in zip(xy, rows[:, 2])) + "\n")
    rc, doc, err = _solve(capsys, folder / "manifest.json")
    _assert_suspect(rc, doc, err, "parity", "mirrored", "transposed")


# --------------------------------------------------------------------------- site and clock
@pytest.mark.parametrize("name, edit, words", [
    ("lon-1deg", lambda d: d["site"].update(lon_deg=d["site"]["lon_deg"] + 1.0), ("site", "clock")),
    ("lat-half-deg", lambda d: d["site"].update(lat_deg=d["site"]["lat_deg"] - 0.5), ("site", "lat_deg")),
    ("clock-60s-late", lambda d: [f.update(time_utc=_iso_plus(f["time_utc"], 60.0)) for f in d["frames"]],
     ("60.", "s late")),
])
def test_site_or_clock_off_is_an_implausible_deflection(capsys, cycle_dir, name, edit, words):
    rc, doc, err = _solve(capsys, _edit(cycle_dir, name, edit))
    _assert_suspect(rc, doc, err, "deflection", *words)
    assert doc["station"]["warnings"][0]["value"] > 90


def test_deflection_bound_is_settable(capsys, cycle_dir):
    def edit(d):
        d["site"]["lon_deg"] += 30.0 / 3600 / np.cos(np.deg2rad(d["site"]["lat_deg"]))  # eta -35": plausible
        d["quality"] = {"max_deflection_arcsec": 20.0}
    rc, doc, err = _solve(capsys, _edit(cycle_dir, "bound", edit))
    _assert_suspect(rc, doc, err, "deflection")
    assert doc["station"]["warnings"][0]["limit"] == 20.0
    assert main(["solve", str(cycle_dir / "bound.json"), "--quiet", "--accept-suspect"]) == 0
    capsys.readouterr()


def test_stuck_clock_is_named(capsys, cycle_dir):
    def edit(d):
        for f in d["frames"]:
            f["time_utc"] = d["frames"][0]["time_utc"]
    rc = main(["solve", str(_edit(cycle_dir, "stuck", edit)), "--quiet"])
    err = capsys.readouterr().err
    assert rc in (2, 3) and "stuck clock" in err.strip().splitlines()[0], (rc, err)  # 2: the manifest schema's
    # the gate itself, for cycles that do not come from a manifest
    sim = simulate_cycle(CycleSpec(**BASE, seed=3))
    t0 = sim.frames[0].time_utc
    frames = tuple(FrameInput(f.position, t0, f.rotation_deg, f.xy_px, f.flux, f.tilt_arcsec) for f in sim.frames)
    cycle = CycleInput(sim.manifest_site, sim.camera, frames, mag_limit=10.5)
    st = position_cycle(cycle, solve_cycle(cycle, "common"))
    assert st.quality == "suspect" and st.warnings[0].gate == "clock" and "stuck clock" in st.warnings[0].message


def test_clock_running_at_a_wrong_rate_is_a_drift(capsys, cycle_dir):
    def edit(d):  # 0.2 % fast: 1.5 s over the cycle, a drift but a plausible deflection
        t0 = d["frames"][0]["time_utc"]
        for k, f in enumerate(d["frames"]):
            f["time_utc"] = _iso_plus(t0, 50.0 * k * 1.002)
    rc, doc, err = _solve(capsys, _edit(cycle_dir, "drift", edit))
    _assert_suspect(rc, doc, err, "drift", "clock")


# --------------------------------------------------------------------------- frames of another night
@pytest.fixture(scope="module")
def two_nights(tmp_path_factory):
    """Tonight's cycle, and the star lists of a night 1 sidereal day + 20 s later (the sky 4' east)."""
    folder = tmp_path_factory.mktemp("nights")
    spec = CycleSpec(**BASE, seed=3)
    write_cycle(simulate_cycle(spec), folder / "tonight")
    later = dataclasses.replace(spec, start_utc=_iso_plus(spec.start_utc, 86164.1 + 20.0), seed=4)
    write_cycle(simulate_cycle(later), folder / "other")
    return folder


@pytest.mark.parametrize("n_bad", [4, 8, 12])
def test_frames_from_another_night_are_a_warning_not_an_average(capsys, two_nights, n_bad):
    folder = two_nights / f"mixed-{n_bad}"
    shutil.copytree(two_nights / "tonight", folder)
    for k in range(1, n_bad + 1):
        shutil.copy(two_nights / "other" / f"frame_{k:02d}.csv", folder / f"frame_{k:02d}.csv")
    rc, doc, err = _solve(capsys, folder / "manifest.json")
    _assert_suspect(rc, doc, err, "groups", "another night")
    st = doc["station"]
    if n_bad < 8:  # the majority is tonight's: its station, the others left out
        north, east = _error_arcsec(st, folder)
        assert abs(north) < 0.1 and abs(east) < 0.1 and st["outliers"] == list(range(1, n_bad + 1))


# --------------------------------------------------------------------------- offsets the turns cannot separate
HALF = dict(**BASE, n_frames=8, rotations_deg=tuple(np.linspace(45.0, 0.0, 8)), principal_offset_px=(30.0, -12.0))


def test_half_cycle_with_principal_point_offset_is_honest_and_suspect(capsys, tmp_path):
    write_cycle(simulate_cycle(CycleSpec(**HALF, seed=1)), tmp_path)
    rc, doc, err = _solve(capsys, tmp_path / "manifest.json")
    _assert_suspect(rc, doc, err, "offset", "offset", "spread")
    st = doc["station"]
    north, east = _error_arcsec(st, tmp_path)
    assert st["offset"]["estimated"]
    assert abs(north) < 3 * st["lat_sigma_arcsec"] and abs(east) < 3 * st["east_sigma_arcsec"]
    assert abs(north) < 0.5 and abs(east) < 0.5  # was 70-108" with the offset left in


def _z(spec, **cycle_kw):
    sim = simulate_cycle(spec)
    frames = tuple(FrameInput(f.position, f.time_utc, f.rotation_deg, f.xy_px, f.flux, f.tilt_arcsec) for f in sim.frames)
    cycle = CycleInput(sim.manifest_site, sim.camera, frames, mag_limit=10.5, **cycle_kw)
    st = position_cycle(cycle, solve_cycle(cycle, "common"))
    north, east = station_shift_arcsec(st.lat_deg, st.lon_deg, sim.true_site.lat_deg, sim.true_site.lon_deg)
    return [north / st.lat_sigma_arcsec, east / st.east_sigma_arcsec]


def _sweep(n_seeds: int, make, **cycle_kw) -> np.ndarray:
    return np.array([z for seed in range(n_seeds) for z in _z(make(seed), **cycle_kw)])


def _half(seed):
    return CycleSpec(**HALF, seed=200 + seed)


def _noisy(seed):
    return CycleSpec(**BASE, inclinometer_noise_arcsec=0.3, seed=300 + seed)


@pytest.mark.parametrize("make, kw", [(_half, {}), (_noisy, {"inclinometer_sigma_arcsec": 0.3})])
def test_sigmas_honest_over_40_seeds(make, kw):
    """Half a cycle (turns 45..0 deg) with a 30 px principal-point offset, and a 0.3" noisy inclinometer
    that the manifest states: the errors over their sigmas (north and east, 80 values) have rms ~1."""
    z = _sweep(40, make, **kw)
    assert 0.7 <= np.sqrt(np.mean(z**2)) <= 1.3, z
    assert np.all(np.abs(z) < 4.5), z


def test_unstated_inclinometer_noise_shows_in_the_chi_square_stated_does_not(capsys, tmp_path):
    write_cycle(simulate_cycle(CycleSpec(**BASE, inclinometer_noise_arcsec=0.3, seed=7)), tmp_path)
    rc, doc, err = _solve(capsys, tmp_path / "manifest.json")  # the simulator writes inclinometer.sigma_arcsec
    assert rc == 0 and doc["station"]["quality"] == "ok", err
    unstated = _edit(tmp_path, "unstated", lambda d: d.pop("inclinometer"))
    rc, doc, err = _solve(capsys, unstated)
    _assert_suspect(rc, doc, err, "chi2", "inclinometer")


# --------------------------------------------------------------------------- catalog without proper motions
def test_gaia_catalog_without_proper_motions_is_honest_and_suspect(capsys, cycle_dir):
    rc, doc, err = _solve(capsys, _edit(cycle_dir, "gaia", lambda d: d.update(catalog="gaia-dr3", mag_limit=9.5)))
    _assert_suspect(rc, doc, err, "catalog", "proper motions")
    st = doc["station"]
    north, east = _error_arcsec(st, cycle_dir)
    assert st["lat_sigma_arcsec"] >= 0.1  # the epoch error is in the sigmas
    assert abs(north) < 3 * st["lat_sigma_arcsec"] and abs(east) < 3 * st["east_sigma_arcsec"]


# --------------------------------------------------------------------------- anchors
@pytest.mark.parametrize("anchors", [[9], [3], [9, 1]])
def test_requested_anchors_are_honoured_and_one_is_enough(capsys, cycle_dir, anchors):
    rc, doc, _err = _solve(capsys, _edit(cycle_dir, f"anchors-{len(anchors)}-{anchors[0]}",
                                         lambda d: d.update(anchors=anchors)))
    assert rc == 0 and doc["anchors"] == anchors and not doc["anchors_chosen"]
    assert all(f["status"] == "identified" for f in doc["frames"])
    assert sum(f["stats"].get("n_common", 0) for f in doc["frames"]) > 200
    north, east = _error_arcsec(doc["station"], cycle_dir)
    assert abs(north) < 0.1 and abs(east) < 0.1


# --------------------------------------------------------------------------- one angle formatter
def test_angle_formatter_matches_astropy_at_every_carry():
    rng = np.random.default_rng(5)
    exact = np.array([34.25, -34.25, 108.95, 0.0, 59.0 / 60, -(1 + 59.9996 / 3600), 2 + 59.9994 / 3600])
    values = np.concatenate([exact, exact + 1e-12, exact - 1e-12, exact + 4.9e-7 / 3600, rng.uniform(-180, 180, 500),
                             np.round(rng.uniform(-90, 90, 300) * 3600) / 3600 - 4e-4 / 3600])
    for v in values:
        ours = format_dms(float(v), 3)
        ref = Angle(float(v), "deg").to_string(sep=("d", "'", '"'), precision=3, alwayssign=True, pad=True)
        unsigned = ref[1:].lstrip("0")
        assert ours[1:] == (unsigned if not unsigned.startswith("d") else "0" + unsigned), (v, ours, ref)
        assert ours[0] == ref[0] or ours[1:] == "0d00'00.000\"", (v, ours, ref)  # no "-0" for a zero angle
        assert "60.000" not in ours and "-0.000" not in ours[1:]
        assert _dms(float(v)) == ours
        assert report_dms(float(v)) == format_dms(float(v), 3, "+-", UNICODE)
    assert _dms(34.25 - 1e-12) == "+34d15'00.000\"" and report_dms(34.25 - 1e-12, 3, "NS") == "N34°15′00.000″"


# --------------------------------------------------------------------------- outlier stars (item 7)
def test_a_star_far_off_the_fit_is_reported_with_its_id_and_left_out(capsys, cycle_dir, tmp_path):
    """A double star or a poor catalog motion: one star 2 px off while the rest fit at 0.1 px."""
    folder = tmp_path / "double"
    shutil.copytree(cycle_dir, folder)
    truth = json.loads((folder / "truth.json").read_text())["frames"][4]["ids"]
    csv = folder / "frame_05.csv"
    rows = np.loadtxt(csv, delimiter=",", skiprows=1)
    j = next(k for k, sid in enumerate(truth) if sid)  # the brightest catalog star of frame 5
    rows[j, :2] += (1.6, -1.2)
    csv.write_text("x,y,flux\n" + "\n".join(f"{x:.4f},{y:.4f},{f:.2f}" for x, y, f in rows) + "\n")
    rc, doc, err = _solve(capsys, folder / "manifest.json")
    frame = doc["frames"][4]
    star = frame["stars"][j]
    assert star["id"] is None and star["outlier"]["id"] == truth[j], star
    assert star["outlier"]["residual_px"] == pytest.approx(2.0, abs=0.3)
    assert {"id": truth[j]}.items() <= frame["outlier_stars"][0].items()
    # flagged only where a true star really is off: every other outlier star of the cycle is a true match
    for fr, ids in zip(doc["frames"], json.loads((folder / "truth.json").read_text())["frames"]):
        for k, s in enumerate(fr["stars"]):
            if "outlier" in s:
                assert s["outlier"]["id"] == ids["ids"][k]
    assert rc == 0 and doc["station"]["quality"] == "ok", err
    north, east = _error_arcsec(doc["station"], folder)
    assert abs(north) < 0.1 and abs(east) < 0.1
    main(["solve", str(folder / "manifest.json")])  # the frame table names it (not --quiet's brief)
    assert f"outlier stars {truth[j]}" in capsys.readouterr().out


# --------------------------------------------------------------------------- where the quality is shown
def test_quality_heads_the_report_summary_and_help(capsys, cycle_dir):
    from dzc.report.html import render_html

    path = _edit(cycle_dir, "late", lambda d: [f.update(time_utc=_iso_plus(f["time_utc"], 60.0)) for f in d["frames"]])
    rc, doc, _err = _solve(capsys, path)
    html = render_html(doc, {})
    assert rc == 3 and html.index('id="quality"') < html.index('id="station"') and "SUSPECT" in html
    assert "s late" in html[html.index('id="quality"'):html.index('id="station"')]
    assert main(["solve", str(path), str(cycle_dir / "manifest.json")]) == 3  # not --quiet: the summaries
    out = capsys.readouterr().out
    assert out.splitlines()[0].startswith("quality: SUSPECT: deflection") and "station SUSPECT" in out
    with pytest.raises(SystemExit):
        main(["solve", "--help"])
    text = capsys.readouterr().out
    assert all(f"  {k}  " in text for k in "0123") and "--accept-suspect" in text


@pytest.mark.parametrize("site", ["cape-town-south", "mirrored-pairs"])
def test_tilt_mistakes_are_named_across_sites_parities_and_inclinometer_angles(site):
    """The same mistakes on other sites, a mirrored readout, an inclinometer at 30 deg, rotating offsets."""
    from test_positioning import OFFSETS, SITES, inputs_from, spec_of

    sim = simulate_cycle(spec_of(**SITES[site], **OFFSETS, seed=7))
    good = dataclasses.replace(inputs_from(sim), parity=sim.spec.parity)

    def tilts(fn):
        return dataclasses.replace(good, frames=tuple(dataclasses.replace(f, tilt_arcsec=fn(f.tilt_arcsec))
                                                      for f in good.frames))

    angle = good.camera.inclinometer_angle_deg
    cases = [(tilts(lambda t: (-t[0], -t[1])), "flipped"), (tilts(lambda t: (t[1], t[0])), "swapped"),
             (tilts(lambda t: (t[0] / 3600, t[1] / 3600)), "unit"),
             (dataclasses.replace(good, camera=dataclasses.replace(good.camera, inclinometer_angle_deg=angle + 90)),
              "90 deg off"),
             (dataclasses.replace(good, camera=dataclasses.replace(good.camera, inclinometer_angle_deg=angle - 90)),
              "90 deg off")]
    for cycle, word in cases:
        st = position_cycle(cycle, solve_cycle(cycle, "common"))
        assert st.quality == "suspect" and st.warnings[0].gate == "tilt" and word in st.warnings[0].message, (
            word, [w.message for w in st.warnings])


def test_quality_and_instrument_settings_are_checked(tmp_path, cycle_dir):
    from dzc.io.errors import InputError
    from dzc.io.manifest import load_manifest

    bad = [({"quality": {"max_deflection": 10}}, "quality.max_deflection"),
           ({"quality": {"max_deflection_arcsec": -1}}, "quality"),
           ({"inclinometer": {"sigma_arcsec": -0.1}}, "inclinometer.sigma_arcsec"),
           ({"tilt": "nope"}, "tilt")]
    for extra, field in bad:
        with pytest.raises(InputError) as err:
            load_manifest(_edit(cycle_dir, "bad-setting", lambda d: d.update(extra)))
        assert field in str(err.value), (extra, str(err.value))
    m = load_manifest(_edit(cycle_dir, "settings", lambda d: d.update(
        quality={"max_deflection_arcsec": 20}, inclinometer={"sigma_arcsec": 0.2})))
    assert m.quality.max_deflection_arcsec == 20 and m.inclinometer_sigma_arcsec == 0.2 and m.parity == 1


def _consistent_set_loop(diag):
    """The least-median consensus written as a plain loop over frame pairs (the reference)."""
    from itertools import combinations

    n = len(diag.y)
    base = np.concatenate([np.broadcast_to(np.eye(2), (n, 2, 2)), diag.G], 2) if diag.with_offset else \
        np.broadcast_to(np.eye(2), (n, 2, 2))
    W = np.linalg.inv(diag.C)
    h = (n - 1) // 2
    if diag.with_offset:
        sols = []
        for i, j in combinations(range(n), 2):
            A = np.block([[np.eye(2), diag.G[i]], [np.eye(2), diag.G[j]]])
            if abs(np.linalg.det(A)) > 0.05:
                sols.append(np.linalg.solve(A, np.concatenate([diag.y[i], diag.y[j]])))
    else:
        sols = list(diag.y)
    best = None
    for x in sols:
        r = diag.y - base @ x
        z2 = np.array([rk @ Wk @ rk for rk, Wk in zip(r, W)])
        med = float(np.sort(z2)[h])
        if best is None or med < best[0]:
            best = (med, z2)
    med, z2 = best
    s2 = max(1.0, med / (2.0 * np.log(2.0)))
    return z2 / s2 <= 25.0, s2


@pytest.mark.parametrize("seed", range(6))
@pytest.mark.parametrize("with_offset", [True, False])
def test_consistent_set_equals_the_pairwise_loop(seed, with_offset):
    """The vectorised consensus of the `groups` gate against the plain loop, with some frames far off."""
    from dzc.positioning.quality import CycleDiagnostics, consistent_set

    rng = np.random.default_rng(seed)
    n = int(rng.integers(5, 17))
    az = np.deg2rad(np.sort(rng.uniform(0, 360, n)))
    G = -np.stack([[[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]] for a in az])
    x = np.array([0.3, -0.2, 1.5, -0.7])
    y = np.einsum("nij,j->ni", np.concatenate([np.broadcast_to(np.eye(2), (n, 2, 2)), G], 2), x)
    sig = rng.uniform(0.02, 0.08, n)
    C = sig[:, None, None] ** 2 * np.eye(2)
    y = y + rng.normal(size=(n, 2)) * sig[:, None]
    y[rng.choice(n, size=n // 4, replace=False)] += rng.normal(0, 3, size=(n // 4, 2))
    diag = CycleDiagnostics(positions=np.arange(1, n + 1), y=y, C=C, G=G, used=np.ones(n, bool),
                            times_s=np.arange(n) * 50.0, u=np.zeros((n, 2)), with_offset=with_offset,
                            offset_prior=np.zeros((2, 2)))
    mask, s2 = consistent_set(diag)
    ref_mask, ref_s2 = _consistent_set_loop(diag)
    assert np.array_equal(mask, ref_mask)
    assert s2 == pytest.approx(ref_s2, rel=1e-9)


@pytest.mark.parametrize("dof", [2, 4, 6, 8])
def test_chi_square_quantile_is_scipys_without_importing_it(dof):
    """The extension tests' chi-square quantile, from the closed form of the tail (no scipy.special
    at start-up), against scipy.special.chdtri: to 1e-15 relative (the same bits at the gates' 5 sigma
    for 2 and 4 degrees of freedom, measured)."""
    from scipy.special import chdtri

    from dzc.positioning.quality import _P_ALARM, _chdtri

    for p in (_P_ALARM, 1e-300, 1e-15, 1e-6, 1e-3, 0.05, 0.5, 0.9, 0.999999):  # (above 0.5: scipy's)
        assert _chdtri(dof, p) == pytest.approx(float(chdtri(dof, p)), rel=1e-15, abs=0)
    assert _chdtri(3, 0.01) == float(chdtri(3, 0.01))  # odd: scipy's own


def test_positioning_imports_no_scipy():
    import subprocess
    import sys

    code = ("import sys, dzc.positioning, dzc.positioning.quality, dzc.positioning.distortion; "
            "print([m for m in sys.modules if m.startswith('scipy')])")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]"
