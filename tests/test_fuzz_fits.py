"""Fuzzing the FITS path (issue 6): garbage in gives FitsError or a failed frame, never a traceback."""

from __future__ import annotations

import json

import numpy as np
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st

from dzc.cli import main
from dzc.io.fits import FitsError, read_fits_image, write_fits_image


def _valid_fits_bytes(tmp_path) -> bytes:
    rng = np.random.default_rng(0)
    path = tmp_path / "ok.fits"
    write_fits_image(path, rng.integers(400, 800, (64, 80)).astype(np.uint16), {"DATE-OBS": "2025-01-01T00:00:00"})
    return path.read_bytes()


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(data=st.binary(max_size=4000))
def test_random_bytes_are_a_fits_error(tmp_path, data):
    path = tmp_path / "random.fits"
    path.write_bytes(data)
    try:
        read_fits_image(path)
    except FitsError as exc:
        assert str(path) in str(exc) and "\n" not in str(exc)


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(cut=st.integers(min_value=0, max_value=20000), flips=st.lists(st.tuples(st.integers(0, 19999), st.integers(0, 255)), max_size=8))
@example(cut=13120, flips=[(410, 0)])  # a NUL in the DATE-OBS card: astropy's VerifyError escaped (issue 9)
def test_truncated_or_corrupted_fits_is_a_fits_error_or_reads(tmp_path, cut, flips):
    raw = bytearray(_valid_fits_bytes(tmp_path))
    for pos, value in flips:
        if pos < len(raw):
            raw[pos] = value
    path = tmp_path / "bad.fits"
    path.write_bytes(bytes(raw[: min(cut, len(raw))] if cut < len(raw) else raw))
    try:
        frame = read_fits_image(path)
    except FitsError as exc:
        assert str(exc).startswith(str(path)) and "\n" not in str(exc)
    else:
        assert frame.data.ndim == 2


def test_cli_with_garbage_fits_frames_reports_failed_frames_not_tracebacks(tmp_path, capsys):
    assert main(["simulate", str(tmp_path), "--seed", "9", "--frames", "4"]) == 0
    capsys.readouterr()
    manifest = json.loads((tmp_path / "manifest.json").read_text())
    (tmp_path / "garbage.fits").write_bytes(b"SIMPLE  =  not really a fits file" + bytes(100))
    write_fits_image(tmp_path / "small.fits", np.zeros((16, 16), np.uint16))
    (tmp_path / "truncated.fits").write_bytes((tmp_path / "small.fits").read_bytes()[:1000])
    manifest["frames"][0].pop("stars")
    manifest["frames"][0]["image"] = "garbage.fits"
    manifest["frames"][1].pop("stars")
    manifest["frames"][1]["image"] = "truncated.fits"
    (tmp_path / "m.json").write_text(json.dumps(manifest))
    rc = main(["solve", str(tmp_path / "m.json"), "--json", "--quiet"])
    captured = capsys.readouterr()
    assert "Traceback" not in captured.err
    doc = json.loads(captured.out)
    assert rc == 1
    assert doc["frames"][0]["status"] == "failed" and "garbage.fits" in doc["frames"][0]["reason"]
    assert doc["frames"][1]["status"] == "failed" and "truncated.fits" in doc["frames"][1]["reason"]
