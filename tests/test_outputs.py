"""The output folder of ``dzc solve --out`` (issue 6): files read back, WCS round trip, atomic writes, exit codes."""

from __future__ import annotations

import csv
import json
import signal
import subprocess
import sys
import time
import warnings
from pathlib import Path

import numpy as np
import pytest

from dzc.astrometry import instant_from_iso, observed_enu_propagated
from dzc.camera import unlevel_pixels
from dzc.cli import main
from dzc.cycle import frame_tilt, solve_cycle
from dzc.identification import tangent_about
from dzc.io.load import load_cycle
from dzc.io.output import write_outputs
from dzc.io.results import cycle_document
from dzc.positioning import position_cycle
from dzc.units import PX


@pytest.fixture(scope="module")
def solved(tmp_path_factory):
    sim_dir = tmp_path_factory.mktemp("sim")
    assert main(["simulate", str(sim_dir), "--seed", "5", "--tilt", "8", "--false", "0.2", "--parity", "-1"]) == 0
    cycle, _m, _io = load_cycle(sim_dir / "manifest.json")
    result = solve_cycle(cycle, "common")
    out = tmp_path_factory.mktemp("out")
    station = position_cycle(cycle, result).to_document()
    doc = cycle_document(cycle, result)
    doc["station"] = station
    write_outputs(out, cycle, result, doc, station_doc=station)
    return sim_dir, cycle, result, out


def test_result_json_station_json_and_frame_csvs_read_back(solved):
    from dzc.catalog import load_catalog

    catalog = load_catalog("hip2")
    sim_dir, cycle, result, out = solved
    doc = json.loads((out / "result.json").read_text())
    assert len(doc["frames"]) == len(cycle.frames) == 16
    station = json.loads((out / "station.json").read_text())
    assert station.pop("format_version") == doc["format_version"] == "1.0"
    assert station == doc["station"] and station["status"] == "ok" and station["n_frames"] == 16
    truth = json.loads((sim_dir / "truth.json").read_text())["station"]
    assert abs(station["lat_deg"] - truth["lat_deg"]) * 3600 < 0.2
    assert len(station["frames"]) == 16 and all("zenith_lat_deg" in f for f in station["frames"])
    for fin, fres in zip(cycle.frames, result.frames):
        rows = list(csv.DictReader((out / "frames" / f"frame_{fin.position:02d}.csv").open()))
        assert len(rows) == len(fin.xy_px)
        assert list(rows[0]) == ["position", "x_px", "y_px", "flux", "hip", "mag", "method", "residual_px",
                                 "ra_deg", "dec_deg"]
        ids = [int(r["hip"]) if r["hip"] else 0 for r in rows]
        assert ids == fres.ids.tolist()
        for r in rows:
            if r["hip"]:
                assert r["method"] in ("anchor", "common", "new", "independent") and float(r["mag"]) < 13
                # the Hipparcos number's place, read from the catalog here
                row = catalog.index_of_id([int(r["hip"])])[0]
                assert float(r["ra_deg"]) == pytest.approx(np.rad2deg(catalog.stars["ra_rad"][row]), abs=1e-8)
                assert float(r["dec_deg"]) == pytest.approx(np.rad2deg(catalog.stars["dec_rad"][row]), abs=1e-8)
            else:
                assert r["ra_deg"] == r["dec_deg"] == r["mag"] == ""
        assert np.allclose([float(r["x_px"]) for r in rows], fin.xy_px[:, 0], atol=1e-4)


def test_wcs_round_trips_pixel_sky_pixel_against_the_frame_transform(solved):
    from astropy.io import fits
    from astropy.wcs import WCS

    _sim, cycle, result, out = solved
    rng = np.random.default_rng(0)
    for fin, fres in list(zip(cycle.frames, result.frames))[::5]:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # header-only file: "more axes than the image"
            wcs = WCS(fits.getheader(out / "wcs" / f"frame_{fin.position:02d}.wcs"))
        xy = rng.uniform(0, 4095, (50, 2))
        ra_deg, dec_deg = wcs.all_pix2world(xy[:, 0] + 1, xy[:, 1] + 1, 1)  # FITS pixels are 1-based
        # back to pixels through the frame's own model: observed place -> tangent plane -> affine -> tilt
        sol = fres.solution
        instant = instant_from_iso(fin.time_utc)
        enu = observed_enu_propagated(np.deg2rad(ra_deg), np.deg2rad(dec_deg), np.zeros(50), instant, cycle.site)
        level = sol.transform.apply(tangent_about(enu, sol.field.center_enu) * sol.field.focal_length_px)
        t1, t2 = frame_tilt(fin, cycle.camera)
        back = unlevel_pixels(level, t1, t2, cycle.camera.focal_length_px, cycle.camera.principal_px)
        assert np.max(np.hypot(*(back - xy).T)) < 0.01 * PX


def test_exit_status_zero_when_all_identified_one_when_a_frame_failed(solved, tmp_path, capsys):
    sim_dir, *_ = solved
    assert main(["solve", str(sim_dir / "manifest.json"), "--quiet"]) == 0
    manifest = json.loads((sim_dir / "manifest.json").read_text())
    bad = tmp_path / "bad.csv"
    bad.write_text("x,y,flux\n" + "\n".join(f"{x},{y},1" for x, y in np.random.default_rng(1).uniform(0, 4095, (30, 2))))
    manifest["frames"][3]["stars"] = str(bad)
    for f in manifest["frames"]:
        if f["stars"] != str(bad):
            f["stars"] = str(sim_dir / f["stars"])
    (tmp_path / "m.json").write_text(json.dumps(manifest))
    assert main(["solve", str(tmp_path / "m.json"), "--quiet"]) == 1
    assert "failed" in capsys.readouterr().out


def _complete_or_absent(out: Path) -> None:
    """Every file under its final name is complete: JSON parses, CSVs have their header, FITS opens."""
    from astropy.io import fits

    for path in out.rglob("*"):
        if not path.is_file() or path.name.startswith("."):
            continue  # temporary files are hidden and never look final
        if path.suffix == ".json":
            json.loads(path.read_text())
        elif path.suffix == ".csv":
            assert path.read_text().startswith("position,x_px,y_px,flux,hip,mag,method,residual_px,ra_deg,dec_deg\n")
            assert path.read_text().endswith("\n")
        elif path.suffix == ".wcs":
            fits.getheader(path)
        elif path.suffix == ".png":
            assert path.read_bytes().startswith(b"\x89PNG\r\n\x1a\n")
        elif path.suffix == ".html":
            assert path.read_text().rstrip().endswith("</html>")


@pytest.mark.parametrize("delay_s", [1.0, 2.0, 3.5])
def test_killed_run_leaves_nothing_half_written(solved, tmp_path, delay_s):
    sim_dir, *_ = solved
    out = tmp_path / "out"
    proc = subprocess.Popen([sys.executable, "-m", "dzc.cli", "solve", str(sim_dir / "manifest.json"), "--out", str(out),
                             "--quiet", "--report", "full"], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    time.sleep(delay_s)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    if out.exists():
        _complete_or_absent(out)
        if (out / "result.json").exists():  # result.json is written after the frames and WCS files
            assert len(list((out / "frames").glob("frame_*.csv"))) == 16


def test_dzc_report_rebuilds_the_report_from_result_json(solved, capsys):
    _sim, _cycle, _result, out = solved
    assert main(["report", str(out)]) == 0
    html = (out / "report.html").read_text()
    assert html.rstrip().endswith("</html>") and "plots/" in html
    assert main(["report", str(out / "nowhere")]) == 2
    assert "no result.json" in capsys.readouterr().err


@pytest.mark.parametrize("ra0_deg, dec0_deg", [(120.0, 34.25), (359.9, -33.9), (0.05, -71.0), (200.0, 0.0)])
def test_linear_tan_fit_matches_astropy_fit_wcs_from_points(ra0_deg, dec0_deg):
    """The linear TAN fit of io/wcs (standard coordinates about the sensor centre) against astropy's
    iterative ``fit_wcs_from_points`` on the same pixel/sky pairs: south, across RA 0 and the equator."""
    import astropy.units as u
    import erfa
    from astropy.coordinates import SkyCoord
    from astropy.wcs.utils import fit_wcs_from_points

    from dzc.io.wcs import _tan_wcs

    rng = np.random.default_rng(3)
    w, h, scale_rad = 4096, 3000, np.deg2rad(3.1 / 3600)
    gx, gy = np.meshgrid(np.linspace(0, w - 1, 12), np.linspace(0, h - 1, 12))
    xy = np.column_stack([gx.ravel(), gy.ravel()])
    angle = rng.uniform(0, 2 * np.pi)
    rot = np.array([[np.cos(angle), -np.sin(angle)], [np.sin(angle), np.cos(angle)]])
    std = (xy - [w / 2 - 0.5, h / 2 - 0.5]) @ rot.T * scale_rad * [1, -1]  # a mirrored camera
    tangent = (np.deg2rad(ra0_deg), np.deg2rad(dec0_deg))
    ra, dec = erfa.tpsts(std[:, 0], std[:, 1], *tangent)
    ours = _tan_wcs(xy, ra, dec, tangent).to_astropy()  # as a reader of the WCS file gets it
    world = SkyCoord(ra * u.rad, dec * u.rad, frame="icrs")
    theirs = fit_wcs_from_points((xy[:, 0], xy[:, 1]), world, projection="TAN",
                                 proj_point=SkyCoord(tangent[0] * u.rad, tangent[1] * u.rad, frame="icrs"))
    probe = rng.uniform([0, 0], [w - 1, h - 1], size=(50, 2))
    a = SkyCoord(*ours.wcs_pix2world(probe[:, 0] + 1, probe[:, 1] + 1, 1), unit="deg")
    b = SkyCoord(*theirs.wcs_pix2world(probe[:, 0] + 1, probe[:, 1] + 1, 1), unit="deg")
    assert np.max(a.separation(b).to_value(u.arcsec)) < 0.001 * 3.1  # 1 mpx
    back = np.column_stack(ours.wcs_world2pix(np.rad2deg(ra), np.rad2deg(dec), 0))
    assert np.max(np.abs(back - xy)) < 1e-6


def _astropy_wcs_the_old_way(w):
    """The astropy.wcs WCS of ``w`` built from its numbers (as dzc wrote its WCS files before its own cards:
    ``to_header(relax=True)`` then astropy.io.fits), read back from those bytes."""
    import io

    from astropy.io import fits
    from astropy.wcs import WCS, Sip

    a = WCS(naxis=2)
    a.wcs.ctype = ["RA---TAN-SIP", "DEC--TAN-SIP"] if w.sip_a is not None else ["RA---TAN", "DEC--TAN"]
    a.wcs.cunit = ["deg", "deg"]
    a.wcs.radesys = "ICRS"
    a.wcs.crval, a.wcs.cd, a.wcs.crpix = w.crval_deg, w.cd_deg, w.crpix
    a.wcs.set()
    if w.sip_a is not None:
        a.sip = Sip(w.sip_a, w.sip_b, None, None, np.array(w.crpix, float))
    buf = io.BytesIO()
    fits.PrimaryHDU(header=a.to_header(relax=True)).writeto(buf)
    return WCS(fits.Header.fromstring(buf.getvalue().decode("ascii"))), fits.Header.fromstring(buf.getvalue().decode())


@pytest.mark.parametrize("ra0_deg, dec0_deg, order", [(358.9, 34.1, 2), (0.05, -71.0, 5), (200.0, 0.0, 0),
                                                      (120.0, 89.5, 3)])
def test_own_wcs_cards_read_by_astropy_as_astropys_own_header(ra0_deg, dec0_deg, order):
    """dzc writes the WCS files' cards itself (no astropy import): astropy.wcs reads them to the same
    pixel -> sky as the header astropy writes for the same numbers (1e-9 deg; round-off in fact), with the
    same keywords; and dzc's own TAN(-SIP) arithmetic agrees with astropy's both ways."""
    from astropy.io import fits

    from dzc.io.wcs import TanSipWcs, wcs_header_bytes

    rng = np.random.default_rng(order)
    angle = rng.uniform(0, 2 * np.pi)
    cd = 8.6e-4 * np.array([[np.cos(angle), -np.sin(angle)], [np.sin(angle), np.cos(angle)]]) @ np.diag([1, -1])
    sip = None
    if order:
        sip = [np.zeros((order + 1, order + 1)) for _ in range(2)]
        for c in sip:
            for p in range(order + 1):
                for q in range(order + 1 - p):
                    c[p, q] = rng.normal(0, 2.0 / 2048 ** (p + q - 1)) if p + q >= 2 else 0.0
    w = TanSipWcs(np.array([2048.5, 2048.5]) + rng.normal(0, 20, 2), cd, np.array([ra0_deg, dec0_deg]),
                  *(sip or (None, None)))
    raw = wcs_header_bytes(w, [("DZC-POS", 3), ("TIMESYS", "UTC", "time scale"), ("MJD-AVG", 60994.541666666664)])
    assert len(raw) % 2880 == 0 and raw.isascii()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # header-only file: "more axes than the image"
        theirs, their_header = _astropy_wcs_the_old_way(w)
        ours = w.to_astropy()
    ours_header = fits.Header.fromstring(raw.decode("ascii"))
    assert [k for k in ours_header if k not in ("DZC-POS", "TIMESYS", "MJD-AVG")] == list(their_header)
    assert ours_header["DZC-POS"] == 3 and ours_header["MJD-AVG"] == 60994.541666666664
    xy = rng.uniform(0, 4095, (400, 2)) + 1
    ra_a, dec_a = theirs.all_pix2world(xy[:, 0], xy[:, 1], 1)
    ra_b, dec_b = ours.all_pix2world(xy[:, 0], xy[:, 1], 1)
    ra_c, dec_c = w.pix2world(xy[:, 0], xy[:, 1], 1)
    for ra, dec in ((ra_b, dec_b), (ra_c, dec_c)):
        d_deg = np.hypot(((ra - ra_a + 180) % 360 - 180) * np.cos(np.deg2rad(dec_a)), dec - dec_a)
        assert np.max(d_deg) < 1e-9
    if not order:  # the TAN inverse dzc fits with, against astropy's
        back = np.column_stack(w.world2pix_tan(ra_a, dec_a, 1))
        assert np.max(np.abs(back - np.column_stack(theirs.wcs_world2pix(ra_a, dec_a, 1)))) < 1e-8


@pytest.mark.parametrize("key, value, comment", [
    ("CRPIX1", 2048.4999999673337, "Pixel coordinate of reference point"), ("PC1_2", -3.6502936633906123e-07, ""),
    ("A_0_2", 6.03635732132228e-11, "SIP distortion coefficient"), ("CDELT1", 1.0, "[deg] increment"),
    ("LONPOLE", 180, "an int"), ("MJD-AVG", 60994.541666666664, "[d] MJD (UTC) at mid-exposure"),
    ("CRVAL2", -1e-300, ""), ("X", 1e16, ""), ("SIMPLE", True, "conforms"), ("EXTEND", False, ""),
    ("CTYPE1", "RA---TAN-SIP", "TAN (gnomonic) projection + SIP distortions"), ("RADESYS", "ICRS", ""),
    ("DATE-AVG", "2025-11-15T13:00:00.000000", "UTC at mid-exposure"), ("OBJECT", "it's", "a quote"),
    ("LONG", "x" * 60, "a comment cut at the card's end")])
@pytest.mark.filterwarnings("ignore:Card is too long, comment will be truncated")  # astropy cuts it too
def test_fits_cards_are_those_astropy_writes(key, value, comment):
    from astropy.io import fits

    from dzc.io.wcs import fits_card

    assert fits_card(key, value, comment) == fits.Card(key, value, comment).image
    back = fits.Card.fromstring(fits_card(key, value, comment)).value
    assert back == (pytest.approx(value, rel=1e-13) if isinstance(value, float) else value)  # 20 characters


def test_quiet_prints_the_quality_and_the_station_only(solved, capsys):
    """Quiet means quiet (issue 12): one cycle gives its quality, its frame count and its station, no table."""
    sim_dir = solved[0]
    capsys.readouterr()
    assert main(["solve", str(Path(sim_dir) / "manifest.json"), "--quiet"]) in (0, 3)
    lines = capsys.readouterr().out.splitlines()
    assert lines[0].startswith("quality: ")
    assert lines[1].endswith("identified 16/16 frames")
    assert lines[2].startswith("station: Phi = ")
    assert len(lines) <= 5 and not any(line.lstrip().startswith("pos ") for line in lines)
