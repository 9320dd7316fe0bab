"""Instrument profiles, header times, tilt logs and cycle splitting (issue 9), on small synthetic frames.

Every expectation comes from a model independent of the code under test:
``datetime`` arithmetic for the times, a known leap second, astropy.time for
MJDs, a piecewise-linear log evaluated by hand, streams of cycles whose true
split is known by construction.
"""

from __future__ import annotations

import datetime as dt
import json
import shutil
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from dzc.cli import main
from dzc.io.errors import InputError
from dzc.io.fits import FitsHeaderError, exposure_time, write_fits_image
from dzc.io.instrument import CycleRule, TiltLogFormat, load_profile, resolve_profile, shipped_profiles
from dzc.io.manifest import load_manifest
from dzc.io.sequence import FrameRecord, split_cycles
from dzc.simulate import seed_schedule

SHIPPED = Path(__file__).parents[1] / "src" / "dzc" / "data" / "instruments"
US = 1e-6  # s


def _iso_us(t: dt.datetime) -> str:
    return t.isoformat(timespec="microseconds")


def _parse(text: str) -> dt.datetime:
    return dt.datetime.fromisoformat(text)


# ---------------------------------------------------------------- header times


@settings(max_examples=80)
@given(start_us=st.integers(0, 10 ** 6 * 86400 * 365), exptime_s=st.floats(0.0, 120.0),
       delay_s=st.floats(-0.5, 2.0))
def test_mid_exposure_is_start_plus_delay_plus_half_the_exposure_to_the_microsecond(start_us, exptime_s, delay_s):
    start = dt.datetime(2021, 1, 5) + dt.timedelta(microseconds=start_us)  # no leap second in 2021-2022
    header = {"DATE-OBS": _iso_us(start), "EXPTIME": exptime_s}
    got = exposure_time(header, "f.fits", shutter_delay_s=delay_s)
    want_mid = start + dt.timedelta(seconds=delay_s + exptime_s / 2)
    want_start = start + dt.timedelta(seconds=delay_s)
    assert abs((_parse(got.mid_utc) - want_mid).total_seconds()) <= 1 * US
    assert abs((_parse(got.start_utc) - want_start).total_seconds()) <= 1 * US
    assert got.exposure_s == exptime_s
    assert len(got.mid_utc.split(".")[1]) == 6  # six decimals: microseconds kept


def test_mid_exposure_across_a_leap_second_and_with_a_separate_time_keyword():
    # 2016-12-31 ended with 23:59:60 (IERS Bulletin C 52): 59.5 + 1.0 s is 23:59:60.5, not 00:00:00.5
    got = exposure_time({"DATE-OBS": "2016-12-31T23:59:59.5", "EXPTIME": 2.0}, "f.fits")
    assert got.mid_utc == "2016-12-31T23:59:60.500000"
    got = exposure_time({"DATE-OBS": "2025-03-01", "TIME-OBS": "01:02:03.000250", "EXPTIME": 0.5}, "f.fits",
                        time_key="TIME-OBS")
    assert got.mid_utc == "2025-03-01T01:02:03.250250"


@pytest.mark.parametrize("header, key", [({"EXPTIME": 1.0}, "DATE-OBS"), ({"DATE-OBS": "2025-01-01T00:00:00"}, "EXPTIME"),
                                         ({"DATE-OBS": "yesterday", "EXPTIME": 1.0}, "DATE-OBS"),
                                         ({"DATE-OBS": "2025-01-01T00:00:00", "EXPTIME": "long"}, "EXPTIME")])
def test_missing_or_bad_time_keywords_name_the_file_and_the_keyword(header, key):
    with pytest.raises(FitsHeaderError) as err:
        exposure_time(header, "cam/f7.fits")
    assert str(err.value).startswith("cam/f7.fits: ") and key in str(err.value) and "\n" not in str(err.value)


def test_wcs_time_cards_mjd_against_astropy():
    from astropy.time import Time

    from dzc.io.wcs import time_cards

    rng = np.random.default_rng(4)
    for _ in range(20):
        mid = dt.datetime(2024, 1, 1) + dt.timedelta(microseconds=int(rng.integers(0, 10 ** 6 * 86400 * 600)))
        cards = {k: v for k, v, _c in time_cards(_iso_us(mid), _iso_us(mid - dt.timedelta(seconds=1.5)), 3.0)}
        assert cards["DATE-OBS"] == _iso_us(mid - dt.timedelta(seconds=1.5)) and cards["EXPTIME"] == 3.0
        assert cards["DATE-AVG"] == _iso_us(mid)
        assert abs(cards["MJD-AVG"] - Time(_iso_us(mid), scale="utc").mjd) * 86400 < 1 * US
    cards = {k for k, _v, _c in time_cards("2025-01-01T00:00:00.5")}
    assert "DATE-OBS" not in cards and "EXPTIME" not in cards and {"DATE-AVG", "MJD-AVG"} <= cards


# ---------------------------------------------------------------- tilt log


def _log_format(**kw):
    return TiltLogFormat(**{"path": "tilt*.csv", "time_column": "t", "m_column": "m", "n_column": "n", **kw})


def test_tilt_log_is_interpolated_linearly_and_refuses_to_extrapolate(tmp_path):
    from dzc.io.inclinometer import load_tilt_log

    rng = np.random.default_rng(1)
    t0 = dt.datetime(2025, 6, 1, 22, 0, 0)
    steps = rng.uniform(0.5, 9.0, 40)
    times = np.concatenate([[0.0], np.cumsum(steps)])
    m, n = rng.normal(0, 5, len(times)), rng.normal(0, 5, len(times))
    half = len(times) // 2  # two files, merged in time order
    for name, sl in (("tilt-b.csv", slice(half, None)), ("tilt-a.csv", slice(0, half))):
        rows = [f"{_iso_us(t0 + dt.timedelta(seconds=float(s)))},{float(a)!r},{float(b)!r}" for s, a, b in zip(times[sl], m[sl], n[sl])]
        (tmp_path / name).write_text("t,m,n\n" + "\n".join(rows) + "\n")
    log = load_tilt_log(_log_format(max_step_s=10.0), tmp_path)
    for q in rng.uniform(0, times[-1], 50):
        k = np.searchsorted(times, q) - 1
        w = (q - times[k]) / (times[k + 1] - times[k])
        got = log.at(_iso_us(t0 + dt.timedelta(seconds=float(q))), "f.fits")
        # microsecond rounding of q moves the answer by at most slope * 1 us
        assert abs(got[0] - ((1 - w) * m[k] + w * m[k + 1])) < 1e-4
        assert abs(got[1] - ((1 - w) * n[k] + w * n[k + 1])) < 1e-4
    with pytest.raises(InputError, match="outside the tilt log"):
        log.at(_iso_us(t0 - dt.timedelta(seconds=0.1)), "f.fits")
    with pytest.raises(InputError, match="gap of the tilt log"):
        load_tilt_log(_log_format(max_step_s=1.0), tmp_path).at(_iso_us(t0 + dt.timedelta(seconds=float(
            times[int(np.argmax(steps))] + 0.01))), "f.fits")


@pytest.mark.parametrize("fmt, convert", [
    ("unix", lambda t: f"{(t - dt.datetime(1970, 1, 1)).total_seconds():.6f}"),
    ("mjd", lambda t: f"{(t - dt.datetime(1858, 11, 17)).total_seconds() / 86400:.12f}"),
    ("%d.%m.%Y %H:%M:%S.%f", lambda t: t.strftime("%d.%m.%Y %H:%M:%S.%f")),
])
def test_tilt_log_time_formats_and_units(tmp_path, fmt, convert):
    from dzc.io.inclinometer import load_tilt_log

    t0 = dt.datetime(2025, 6, 1, 22, 0, 0)
    rows = [f"{convert(t0 + dt.timedelta(seconds=10 * k))};{k * 0.001};{-k * 0.002}" for k in range(5)]
    (tmp_path / "tilt.csv").write_text("t;m;n\n" + "\n".join(rows) + "\n")
    log = load_tilt_log(_log_format(time_format=fmt, unit="mrad", delimiter=";"), tmp_path)
    m, n = log.at(_iso_us(t0 + dt.timedelta(seconds=25)), "f.fits")
    rad_to_arcsec = 180 / np.pi * 3600
    assert abs(m - 0.0025e-3 * rad_to_arcsec) < 1e-5 and abs(n + 0.005e-3 * rad_to_arcsec) < 1e-5


def test_tilt_log_errors_name_file_and_line(tmp_path):
    from dzc.io.inclinometer import load_tilt_log

    with pytest.raises(InputError, match="no tilt log matches"):
        load_tilt_log(_log_format(), tmp_path)
    (tmp_path / "tilt.csv").write_text("t,m\n2025-01-01T00:00:00,1\n")
    with pytest.raises(InputError, match="no column 'n'"):
        load_tilt_log(_log_format(), tmp_path)
    (tmp_path / "tilt.csv").write_text("t,m,n\n2025-01-01T00:00:00,1,2\n2025-01-01T00:00:01,x,2\n")
    with pytest.raises(InputError, match="line 3: 'x' is not a number") as err:
        load_tilt_log(_log_format(), tmp_path)
    assert str(err.value).startswith(str(tmp_path / "tilt.csv"))
    (tmp_path / "tilt.csv").write_text("t,m,n\n2025-01-01T00:00:00,1,2\nnoon,1,2\n")
    with pytest.raises(InputError, match="line 3: 'noon' is not a time"):
        load_tilt_log(_log_format(), tmp_path)


# ---------------------------------------------------------------- cycle splitting


def _records(turns, starts_s, positions=None):
    return [FrameRecord(Path(f"f{i:03d}.fits"), "", "", 1.0, float(t), float(a) % 360, None, None,
                        None if positions is None else positions[i], (64, 64))
            for i, (a, t) in enumerate(zip(turns, starts_s))]


@settings(max_examples=40)
@given(lengths=st.lists(st.integers(1, 16), min_size=1, max_size=6), pauses=st.lists(st.booleans(), min_size=6, max_size=6),
       jitter=st.floats(-0.3, 0.3))
def test_a_stream_of_seed_cycles_splits_where_it_was_made(lengths, pauses, jitter):
    """Cycles of the seed's schedule, each cut short at a random length, back to back or after a pause."""
    seq = seed_schedule(16)
    turns, starts, truth, t = [], [], [], 0.0
    for c, n in enumerate(lengths):
        # cut after place 9, the next place's angle (180) is also the first: only a pause tells them apart
        if c and (pauses[c] or (lengths[c - 1] < len(seq) and seq[lengths[c - 1]] == seq[0])):
            t += 3600.0
        for k in range(n):
            turns.append(seq[k] + jitter)
            starts.append(t)
            truth.append((c, k + 1))
            t += 50.0
    got = split_cycles(_records(turns, starts), CycleRule(max_gap_s=300.0, turn_sequence_deg=tuple(seq)))
    # a cut-short cycle followed at once by the next is split by the restart of the sequence
    assert [[(c, pos) for _r, pos in cyc] for c, cyc in enumerate(got)] == [
        [(c, pos) for cc, pos in truth if cc == c] for c in range(len(lengths))]


def test_splitting_by_position_counter_by_count_and_by_gaps():
    starts = [0, 50, 100, 150, 200, 250, 900, 950]
    turns = [0, 90, 180, 270, 0, 90, 180, 270]
    by_pos = split_cycles(_records(turns, starts, positions=[1, 2, 3, 4, 1, 2, 3, 4]), CycleRule(max_gap_s=600))
    assert [[p for _r, p in c] for c in by_pos] == [[1, 2, 3, 4], [1, 2], [3, 4]]  # counter restart, then a pause
    by_count = split_cycles(_records(turns, [50 * k for k in range(8)]), CycleRule(frames_per_cycle=3))
    assert [[p for _r, p in c] for c in by_count] == [[1, 2, 3], [1, 2, 3], [1, 2]]
    with pytest.raises(InputError, match="not in the profile's turn sequence"):
        split_cycles(_records([45.0], [0]), CycleRule(turn_sequence_deg=(0.0, 90.0)))


# ---------------------------------------------------------------- profiles and dzc manifest on tiny frames


def _frame(path, start, turn, extra=None, size=16):
    header = {"DATE-OBS": _iso_us(start), "EXPTIME": 2.0, "ROT": turn, "SITELAT": 47.1, "SITELON": 8.4, **(extra or {})}
    write_fits_image(path, np.full((size, size), 100, np.uint16), header)


PROFILE = """
[instrument]
name = "tiny"
shutter_delay_s = 0.125
[camera]
focal_length_mm = 200.0
pixel_size_um = 5.0
[detection]
threshold_sigma = 7.0
max_stars = 40
[keywords]
turn_deg = "ROT"
tilt_m = "INCX"
tilt_n = "INCY"
tilt_unit = "arcmin"
site_lat_deg = "SITELAT"
site_lon_deg = "SITELON"
[cycles]
max_gap_s = 120.0
frames_per_cycle = 4
"""


@pytest.fixture()
def tiny(tmp_path):
    t0 = dt.datetime(2025, 2, 3, 21, 0, 0, 250000)
    frames = tmp_path / "frames"
    frames.mkdir()
    for k in range(6):  # 4 + 2 after a pause
        start = t0 + dt.timedelta(seconds=30 * k + (600 if k >= 4 else 0))
        _frame(frames / f"img{k}.fits", start, 90.0 * k, {"INCX": 0.1 * k, "INCY": -0.05})
    profile = tmp_path / "tiny.toml"
    profile.write_text(PROFILE)
    return frames, profile, t0


def test_dzc_manifest_writes_one_manifest_per_cycle_named_in_time_order(tiny, capsys):
    frames, profile, t0 = tiny
    out = frames.parent / "out" / "night.json"
    out.parent.mkdir()
    assert main(["manifest", str(frames), "--instrument", str(profile), "-o", str(out)]) == 0
    assert sorted(p.name for p in out.parent.iterdir()) == ["night-01.json", "night-02.json"]
    first, second = (load_manifest(out.parent / f"night-0{k}.json") for k in (1, 2))
    assert [f.position for f in first.frames] == [1, 2, 3, 4] and [f.position for f in second.frames] == [1, 2]
    mid = t0 + dt.timedelta(seconds=0.125 + 1.0)
    assert first.frames[0].time_utc == _iso_us(mid) and first.frames[0].exposure_s == 2.0
    assert first.frames[2].tilt_arcsec == pytest.approx((0.2 * 60, -0.05 * 60), abs=1e-9)
    assert first.frames[1].rotation_deg == 90.0 and first.frames[0].image_path.resolve() == (frames / "img0.fits").resolve()
    assert (first.camera.width_px, first.camera.height_px) == (16, 16)  # from NAXIS1/NAXIS2
    assert first.detection.threshold_sigma == 7.0 and first.detection.max_stars == 40
    assert (first.site.lat_deg, first.site.lon_deg) == (47.1, 8.4)
    # again: refused without --force (never over a manifest written by hand), one line, exit 2
    capsys.readouterr()
    assert main(["manifest", str(frames), "--instrument", str(profile), "-o", str(out)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "night-01.json: exists" in err


def _cli_error(argv, capsys) -> str:
    capsys.readouterr()
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("dzc: error: ") and "Traceback" not in err, err
    return err


@pytest.mark.parametrize("edit, message", [
    (lambda p: p + "\n[optics]\nf = 1\n", "unknown section 'optics'"),
    (lambda p: p.replace('turn_deg = "ROT"', 'turn_deg = "ROT"\nturn = "X"'), "keywords: unknown key 'turn'"),
    (lambda p: p.replace('turn_deg = "ROT"\n', ""), "keywords.turn_deg: missing"),
    (lambda p: p.replace('tilt_unit = "arcmin"', 'tilt_unit = "furlong"'), "keywords.tilt_unit: unknown unit"),
    (lambda p: p.replace("threshold_sigma = 7.0", "threshold = 7.0"), "detection: unknown key 'threshold'"),
    (lambda p: p.replace("max_stars = 40", "max_stars = 0"), "detection.max_stars: must be a whole number >= 1"),
    (lambda p: p + '\n[tilt_log]\npath = "a.csv"\ntime_column = "t"\nm_column = "m"\nn_column = "n"\n', "not both"),
    (lambda p: p.replace("[cycles]", "[cycles]\nturn_sequence_deg = 5"), "cycles.turn_sequence_deg"),
    (lambda p: p.replace("= [", "= ").replace('name = "tiny"', 'name = "tiny'), "not valid TOML"),
])
def test_bad_profiles_are_one_line_naming_the_key(tiny, capsys, edit, message):
    frames, profile, _t0 = tiny
    profile.write_text(edit(PROFILE))
    err = _cli_error(["manifest", str(frames), "--instrument", str(profile)], capsys)
    assert str(profile) in err and message in err, err


def test_frame_failures_are_one_line_naming_the_frame(tiny, capsys):
    frames, profile, t0 = tiny
    _frame(frames / "img5.fits", t0 + dt.timedelta(seconds=800), 90.0, {"INCX": 0.0})  # no INCY
    err = _cli_error(["manifest", str(frames), "--instrument", str(profile)], capsys)
    assert "img5.fits: missing header keyword INCY" in err
    raw = bytearray((frames / "img4.fits").read_bytes())
    raw[raw.index(b"DATE-OBS") + 12] = 0  # a NUL inside the card's value
    (frames / "img4.fits").write_bytes(bytes(raw))
    err = _cli_error(["solve", str(frames), "--instrument", str(profile)], capsys)
    assert "img4.fits: corrupt FITS header" in err
    (frames / "img4.fits").unlink()
    (frames / "img5.fits").unlink()
    _frame(frames / "img9.fits", t0, 0.0, {"INCX": 0.0, "INCY": 0.0})  # the same start as img0
    err = _cli_error(["manifest", str(frames), "--instrument", str(profile)], capsys)
    assert "img9.fits: same exposure start" in err and "img0.fits" in err
    err = _cli_error(["manifest", str(frames), "--instrument", "no-such-camera"], capsys)
    assert "no shipped profile of that name" in err and "dzc-sim" in err
    shutil.rmtree(frames)
    frames.mkdir()
    err = _cli_error(["manifest", str(frames), "--instrument", str(profile)], capsys)
    assert "no FITS frames" in err


def test_tilt_log_not_covering_a_frame_is_one_line(tiny, capsys):
    frames, profile, t0 = tiny
    text = PROFILE.replace('tilt_m = "INCX"\ntilt_n = "INCY"\n', "")
    text += '[tilt_log]\npath = "incl.csv"\ntime_column = "utc"\nm_column = "x"\nn_column = "y"\n'
    profile.write_text(text)
    rows = [f"{_iso_us(t0 + dt.timedelta(seconds=s))},1.0,2.0" for s in range(-5, 200, 5)]  # ends before frame 5
    (frames / "incl.csv").write_text("utc,x,y\n" + "\n".join(rows) + "\n")
    err = _cli_error(["manifest", str(frames), "--instrument", str(profile)], capsys)
    assert "img4.fits: mid-exposure" in err and "outside the tilt log incl.csv" in err


def test_shipped_profiles_load_and_are_named_in_help(capsys):
    assert {"dzc-sim", "example-tilt-log"} <= set(shipped_profiles())
    for name in shipped_profiles():
        assert resolve_profile(name) == load_profile(SHIPPED / f"{name}.toml")
    with pytest.raises(SystemExit):
        main(["manifest", "--help"])
    assert "dzc-sim" in capsys.readouterr().out


# ---------------------------------------------------------------- detection settings in the manifest


def _manifest_doc(detection=None):
    doc = {"site": {"lat_deg": 34.0, "lon_deg": 108.0}, "camera": {"focal_length_mm": 600.0, "pixel_size_um": 9.0,
           "width_px": 64, "height_px": 48}, "frames": [{"position": 1, "time_utc": "2025-01-01T00:00:00.5",
           "rotation_deg": 0.0, "tilt_arcsec": [0.0, 0.0], "image": "f.fits"}]}
    if detection is not None:
        doc["detection"] = detection
    return doc


@pytest.mark.parametrize("section, field, text", [
    ({"treshold_sigma": 3}, "detection.treshold_sigma", "unknown key 'treshold_sigma' (did you mean 'threshold_sigma'?)"),
    ({"threshold_sigma": -1}, "detection.threshold_sigma", "must be > 0"),
    ({"saturation_adu": "high"}, "detection.saturation_adu", "must be > 0"),
    ({"border_px": 2.5}, "detection.border_px", "whole number"),
    ([1, 2], "detection", "expected an object"),
])
def test_bad_detection_sections_name_the_field(tmp_path, section, field, text):
    (tmp_path / "m.json").write_text(json.dumps(_manifest_doc(section)))
    with pytest.raises(InputError) as err:
        load_manifest(tmp_path / "m.json")
    assert err.value.field == field and text in str(err.value) and "\n" not in str(err.value)


def test_detection_settings_reach_the_detector_manifest_over_profile(tmp_path, monkeypatch):
    import dzc.detection

    from dzc.cli import _instrument_manifest
    from dzc.io.load import load_cycle

    write_fits_image(tmp_path / "f.fits", np.random.default_rng(0).integers(90, 110, (48, 64)).astype(np.uint16),
                     {"DATE-OBS": "2025-01-01T00:00:00", "EXPTIME": 1.0})
    (tmp_path / "m.json").write_text(json.dumps(_manifest_doc({"threshold_sigma": 9.5, "border_px": 0})))
    seen = []

    def recorder(image, **kwargs):
        seen.append(kwargs)
        raise dzc.detection.DetectionError("recorded")

    monkeypatch.setattr(dzc.detection, "detect_stars", recorder)
    _cycle, _m, io_stats = load_cycle(tmp_path / "m.json")
    assert seen[-1]["threshold_sigma"] == 9.5 and seen[-1]["saturation_adu"] == 65535.0
    # no exposure_s in the manifest: the image's EXPTIME gives the start (time_utc is mid-exposure)
    assert io_stats["frame_times"][1] == {"mid_utc": "2025-01-01T00:00:00.500000", "start_utc": "2025-01-01T00:00:00.000000",
                                          "exposure_s": 1.0}
    profile = tmp_path / "p.toml"
    profile.write_text(PROFILE)

    class Args:
        built_manifests = {}
        instrument_profile = load_profile(profile)

    manifest = _instrument_manifest(Args, tmp_path / "m.json")
    load_cycle(manifest)
    assert seen[-1]["threshold_sigma"] == 9.5 and seen[-1]["max_stars"] == 40  # manifest's key wins, profile's stays


def test_solve_on_a_corrupted_header_is_exit_2_and_one_line(tiny, capsys):
    frames, _profile, _t0 = tiny
    raw = bytearray((frames / "img1.fits").read_bytes())
    raw[raw.index(b"EXPTIME") + 15] = 0
    (frames / "img1.fits").write_bytes(bytes(raw))
    doc = _manifest_doc()
    doc["camera"].update(width_px=16, height_px=16)
    doc["frames"][0]["image"] = "img1.fits"
    (frames / "m.json").write_text(json.dumps(doc))
    err = _cli_error(["solve", str(frames / "m.json")], capsys)
    assert f"{frames / 'img1.fits'}: corrupt FITS header" in err


def test_the_readme_profile_example_loads():
    readme = (Path(__file__).parents[1] / "README.md").read_text()
    start = readme.index('```toml\n[instrument]\nname = "my-dzc"') + len("```toml\n")
    path = Path(__file__).parent / ".readme-profile.toml"
    try:
        path.write_text(readme[start:readme.index("```", start)])
        profile = load_profile(path)
    finally:
        path.unlink(missing_ok=True)
    assert profile.tilt_log is not None and len(profile.cycles.turn_sequence_deg) == 16
    assert profile.detection.gain_e_per_adu == 1.4 and profile.shutter_delay_s == 0.012


@pytest.mark.parametrize("ci, derandomized", [("true", True), (None, False)])
def test_hypothesis_draws_a_fixed_seed_in_ci(ci, derandomized):
    import os
    import subprocess
    import sys

    env = {k: v for k, v in os.environ.items() if k != "CI"}  # hypothesis treats any CI variable as CI
    if ci is not None:
        env["CI"] = ci
    code = "import conftest, hypothesis; print(hypothesis.settings.default.derandomize)"
    out = subprocess.run([sys.executable, "-c", code], cwd=Path(__file__).parent, env=env, capture_output=True,
                         text=True, check=True).stdout.strip()
    assert out == str(derandomized)
