"""Issue 9, end to end: frames written by ``dzc simulate --images``, their headers and a shipped profile give
the same station as the hand-written manifest; so does the separate tilt log of ``example-tilt-log``.

The reference is the manifest ``dzc simulate`` writes from its own truth (times, turns, tilts, site),
not anything the profile code computes.  One rendering (16 frames of 4096 x 4096) serves every test.
"""

from __future__ import annotations

import json
import warnings

import numpy as np
import pytest

from dzc.cli import main

MAS_DEG = 1e-3 / 3600


@pytest.fixture(scope="module")
def night(tmp_path_factory):
    from dzc.simulate import CycleSpec, simulate_cycle
    from dzc.simulate.images import write_tilt_log

    sim_dir = tmp_path_factory.mktemp("frames")
    assert main(["simulate", str(sim_dir), "--images", "--seed", "3", "--tilt", "5"]) == 0
    truth = json.loads((sim_dir / "truth.json").read_text())
    spec = CycleSpec(**{k: tuple(v) if isinstance(v, list) else v for k, v in truth["spec"].items()})
    write_tilt_log(simulate_cycle(spec), sim_dir / "inclinometer.csv")  # the same cycle's readings, as a log
    return sim_dir


def _solve_json(argv, capsys) -> dict:
    capsys.readouterr()
    assert main(argv + ["--json", "--quiet"]) == 0
    return json.loads(capsys.readouterr().out)


@pytest.fixture(scope="module")
def hand_station(night):
    from dzc.cli import solve_manifest

    _c, _r, doc = solve_manifest(night / "manifest.json", "common")
    assert doc["station"]["status"] == "ok" and doc["stats"]["n_frames_identified"] == 16
    return doc["station"]


def _same_station(a: dict, b: dict) -> None:
    assert abs(a["lat_deg"] - b["lat_deg"]) < MAS_DEG
    assert abs(a["lon_deg"] - b["lon_deg"]) * np.cos(np.deg2rad(a["lat_deg"])) < MAS_DEG
    assert a["n_frames"] == b["n_frames"] and a["n_stars"] == b["n_stars"]


def _hand_frames(night) -> dict:
    return {f["position"]: f for f in json.loads((night / "manifest.json").read_text())["frames"]}


def test_dzc_manifest_then_solve_gives_the_hand_written_station(night, hand_station, capsys):
    from astropy.time import Time

    out = night / "from-headers.json"
    assert main(["manifest", str(night), "--instrument", "dzc-sim", "-o", str(out)]) == 0
    built, hand = json.loads(out.read_text()), json.loads((night / "manifest.json").read_text())
    assert built["site"] == hand["site"] and built["camera"].items() >= hand["camera"].items()
    for got, want in zip(built["frames"], hand["frames"]):
        assert got["position"] == want["position"] and got["rotation_deg"] == want["rotation_deg"]
        assert got["tilt_arcsec"] == want["tilt_arcsec"]
        assert abs((Time(got["time_utc"]) - Time(want["time_utc"])).sec) < 1e-6
    doc = _solve_json(["solve", str(out)], capsys)
    _same_station(doc["station"], hand_station)


def test_solve_a_folder_of_frames_with_the_profile_and_its_wcs_time_cards(night, hand_station, capsys, tmp_path):
    from astropy.io import fits
    from astropy.time import Time
    from astropy.wcs import WCS

    out = tmp_path / "result"
    doc = _solve_json(["solve", str(night), "--instrument", "dzc-sim", "--out", str(out), "--no-report"], capsys)
    _same_station(doc["station"], hand_station)
    hand = _hand_frames(night)
    for k in (1, 9, 16):
        frame_header = fits.getheader(night / f"frame_{k:02d}.fits")
        wcs = fits.getheader(out / "wcs" / f"frame_{k:02d}.wcs")
        # DATE-OBS is the exposure start: the frame's own stamp (no shutter delay in dzc-sim frames)
        assert Time(wcs["DATE-OBS"]) == Time(frame_header["DATE-OBS"]) and wcs["EXPTIME"] == frame_header["EXPTIME"]
        assert abs((Time(wcs["DATE-AVG"]) - Time(hand[k]["time_utc"])).sec) < 1e-6  # mid-exposure
        assert abs(wcs["MJD-AVG"] - Time(hand[k]["time_utc"], scale="utc").mjd) * 86400 < 1e-6
        for prefix in ("A", "B", "AP", "BP"):  # an order only with its coefficients
            if f"{prefix}_ORDER" in wcs:
                assert any(key.startswith(f"{prefix}_") and key[len(prefix) + 1].isdigit() for key in wcs)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            WCS(wcs)  # astropy reads it


def test_separate_tilt_log_profile_gives_the_same_station(night, hand_station, capsys):
    out = night / "from-log.json"
    assert main(["manifest", str(night), "--instrument", "example-tilt-log", "-o", str(out)]) == 0
    built = json.loads(out.read_text())
    hand = _hand_frames(night)
    assert [f["position"] for f in built["frames"]] == list(range(1, 17))  # numbered by the turn sequence
    for f in built["frames"]:  # interpolated at mid-exposure: the readings the frames had (log written to 1e-6")
        assert np.allclose(f["tilt_arcsec"], hand[f["position"]]["tilt_arcsec"], atol=2e-6)
    doc = _solve_json(["solve", str(out)], capsys)
    _same_station(doc["station"], hand_station)
