"""Inputs that cannot hurt (issue 10, item 5): only regular files are read, up to a size limit; messages
quote at most a short printable excerpt of a file; a damaged catalog cache is detected and rebuilt; a frame
whose time is far off fails alone while the rest of the cycle goes on.

Cycles are written by ``dzc simulate``; the truth comes from its ``truth.json``.
"""

from __future__ import annotations

import json
import os
import re
import shutil
import subprocess
import sys
import threading
from pathlib import Path

import numpy as np
import pytest

import dzc.catalog as catmod
from dzc.catalog import load_catalog
from dzc.cli import main
from dzc.io.errors import InputError
from dzc.io.inputs import EXCERPT_CHARS, read_input_bytes
from dzc.io.starlist import read_star_csv

REPO = Path(__file__).resolve().parents[1]
MAX_MESSAGE_CHARS = 160  # beyond the file's name: a reason and a short excerpt at most


@pytest.fixture(scope="module")
def sim_cycle(tmp_path_factory):
    out = tmp_path_factory.mktemp("sim") / "cycle"
    assert main(["simulate", str(out), "--seed", "3"]) == 0
    return out


def _with_star_list(cycle: Path, tmp_path: Path, position: int, stars: str) -> Path:
    """A copy of the manifest with one frame's star list replaced by ``stars`` (absolute paths)."""
    doc = json.loads((cycle / "manifest.json").read_text())
    for f in doc["frames"]:
        f["stars"] = stars if f["position"] == position else str(cycle / f["stars"])
    path = tmp_path / "m.json"
    path.write_text(json.dumps(doc))
    return path


def _cli_error(capsys, argv) -> str:
    rc = main(argv)
    out, err = capsys.readouterr()
    assert rc == 2, (rc, err)
    lines = err.splitlines()
    assert len(lines) == 1 and lines[0].startswith("dzc: error: ") and "Traceback" not in err, err
    return lines[0]


def _short_and_printable(message: str, path) -> None:
    assert message.isprintable(), message
    assert len(message) - len(str(path)) <= MAX_MESSAGE_CHARS, message


def _in_thread(fn, timeout_s: float = 20.0):
    """Run ``fn`` in a thread; a call that blocks (a FIFO) fails the test instead of hanging it."""
    box = {}

    def run():
        try:
            box["value"] = fn()
        except BaseException as exc:  # noqa: BLE001 - handed to the test
            box["error"] = exc

    t = threading.Thread(target=run, daemon=True)
    t.start()
    t.join(timeout_s)
    assert not t.is_alive(), "the read blocked"
    return box


# --------------------------------------------------------------------------- only regular files
def _fifo(tmp_path: Path) -> Path:
    path = tmp_path / "stars.fifo"
    os.mkfifo(path)
    return path


@pytest.mark.parametrize("kind", ["/dev/zero", "/dev/urandom", "fifo", "directory"])
def test_star_list_must_be_a_regular_file(tmp_path, kind):
    path = {"fifo": lambda: _fifo(tmp_path), "directory": lambda: tmp_path}.get(kind, lambda: Path(kind))()
    box = _in_thread(lambda: read_star_csv(path))
    err = box.get("error")
    assert isinstance(err, InputError), box
    assert "not a regular file" in str(err) and str(path) in str(err)
    _short_and_printable(str(err), path)


@pytest.mark.parametrize("kind", ["/dev/zero", "fifo"])
def test_cli_star_list_device_or_fifo_is_one_line(sim_cycle, tmp_path, capsys, kind):
    stars = "/dev/zero" if kind == "/dev/zero" else str(_fifo(tmp_path))
    manifest = _with_star_list(sim_cycle, tmp_path, 5, stars)
    box = _in_thread(lambda: _cli_error(capsys, ["solve", str(manifest), "--quiet"]), timeout_s=120)
    assert "error" not in box, box.get("error")
    assert stars in box["value"] and "not a regular file" in box["value"]


@pytest.mark.parametrize("kind", ["/dev/zero", "fifo"])
def test_manifest_must_be_a_regular_file(tmp_path, capsys, kind):
    path = "/dev/zero" if kind == "/dev/zero" else str(_fifo(tmp_path))
    box = _in_thread(lambda: _cli_error(capsys, ["solve", path]))
    assert "error" not in box, box.get("error")
    assert path in box["value"] and "not a regular file" in box["value"]


# --------------------------------------------------------------------------- size limit
def test_size_limit_parameter_and_environment(sim_cycle, tmp_path, capsys, monkeypatch):
    csv = sim_cycle / "frame_05.csv"
    size = csv.stat().st_size
    xy, _flux = read_star_csv(csv)  # the default limit (64 MiB) takes a real star list
    assert len(xy) > 10
    with pytest.raises(InputError, match="over the .* MiB limit"):
        read_star_csv(csv, max_bytes=size - 1)
    assert len(read_star_csv(csv, max_bytes=size)[0]) == len(xy)
    monkeypatch.setenv("DZC_MAX_INPUT_MIB", str(size / 2 / 2**20))
    line = _cli_error(capsys, ["solve", str(sim_cycle / "manifest.json"), "--quiet"])
    assert "DZC_MAX_INPUT_MIB" in line and "limit" in line
    monkeypatch.setenv("DZC_MAX_INPUT_MIB", "lots")
    assert "DZC_MAX_INPUT_MIB" in _cli_error(capsys, ["solve", str(sim_cycle / "manifest.json"), "--quiet"])


def test_generated_file_without_a_size_is_read_only_up_to_the_limit():
    """/proc files report size 0: the read stops at the limit instead of trusting st_size."""
    maps = Path("/proc/self/maps")
    with pytest.raises(InputError, match="limit"):
        read_input_bytes(maps, "star list", max_bytes=64)
    assert len(read_input_bytes(maps, "star list")) > 64


# --------------------------------------------------------------------------- no content echoed
def _long_line_file(tmp_path: Path, first_line: bytes) -> Path:
    path = tmp_path / "secret.csv"
    path.write_bytes(first_line + b"\n1,2,3\n")
    return path


SECRET = "s3cr3t-value-never-printed"


@pytest.mark.parametrize("first_line", [
    ("HOME=/root,PATH=/usr/bin:/bin," + "PAD=" + "x" * 60 + ",TOKEN=" + SECRET).encode(),  # like an environment
    bytes(range(1, 256)) * 40,  # 10 kB of binary (not UTF-8)
    ("\x01\x02\x1b[31m" * 2000 + SECRET).encode(),  # control characters, valid UTF-8
    ("x,y,flux\n1,2," + "9" * 50 + "abc" + SECRET).encode(),  # a long non-number field
])
def test_messages_quote_at_most_a_short_printable_excerpt(tmp_path, first_line):
    path = _long_line_file(tmp_path, first_line)
    with pytest.raises(InputError) as err:
        read_star_csv(path)
    msg = str(err.value)
    _short_and_printable(msg, path)
    assert SECRET not in msg


def test_process_environment_as_star_list_is_not_echoed(sim_cycle, tmp_path):
    manifest = _with_star_list(sim_cycle, tmp_path, 3, "/proc/self/environ")
    env = {"DZC_TEST_PAD": "p" * 80, "DZC_TEST_TOKEN": SECRET, **os.environ}
    r = subprocess.run([sys.executable, "-m", "dzc.cli", "solve", str(manifest), "--quiet"], capture_output=True,
                       text=True, timeout=120, cwd=REPO, env=env)
    assert r.returncode == 2
    lines = r.stderr.splitlines()
    assert len(lines) == 1 and lines[0].startswith("dzc: error: /proc/self/environ"), r.stderr
    _short_and_printable(lines[0], "/proc/self/environ")
    assert SECRET not in r.stderr and "p" * EXCERPT_CHARS not in r.stderr


# --------------------------------------------------------------------------- damaged catalog cache
@pytest.mark.parametrize("damage", ["one bit in a position", "a zeroed block", "rows swapped", "last row"])
def test_damaged_cache_data_are_detected_and_rebuilt(fresh_cache, damage):
    """Damage inside the data (header intact, size unchanged) is found by the CRC and the cache rebuilt."""
    good = np.asarray(load_catalog("hip2").stars).copy()
    (cached,) = fresh_cache.glob("hip2-*.npy")
    raw = bytearray(cached.read_bytes())
    data_start = len(raw) - good.nbytes
    row = catmod.STAR_DTYPE.itemsize
    if damage == "one bit in a position":
        raw[data_start + 1000 * row + 8] ^= 0x01  # ra_rad of row 1000
    elif damage == "a zeroed block":
        raw[data_start + 4096: data_start + 8192] = bytes(4096)
    elif damage == "rows swapped":
        a, b = data_start + 10 * row, data_start + 20 * row
        raw[a:a + row], raw[b:b + row] = raw[b:b + row], raw[a:a + row]
    else:
        raw[-row:] = bytes(row)
    cached.write_bytes(bytes(raw))
    assert np.load(cached, mmap_mode="r").dtype == catmod.STAR_DTYPE  # still a valid .npy of the right type
    load_catalog.cache_clear()
    again = load_catalog("hip2")
    assert np.array_equal(np.asarray(again.stars), good)
    (rebuilt,) = fresh_cache.glob("hip2-*.npy")
    assert np.array_equal(np.load(rebuilt, mmap_mode="r"), good)
    assert not list(fresh_cache.glob(".*.tmp"))


def test_a_killed_cache_write_leaves_no_temporary_for_long(fresh_cache):
    load_catalog("hip2")
    (cached,) = fresh_cache.glob("hip2-*.npy")
    stale = fresh_cache / f".{cached.name}.abc123.tmp"  # what a write killed midway leaves
    stale.write_bytes(b"")
    fresh = fresh_cache / f".{cached.name}.def456.tmp"  # another process writing right now
    fresh.write_bytes(b"")
    os.utime(stale, (1e9, 1e9))
    cached.write_bytes(b"damaged")
    load_catalog.cache_clear()
    load_catalog("hip2")
    assert not stale.exists() and fresh.exists()


def test_intact_cache_is_used_without_parsing(fresh_cache, monkeypatch):
    load_catalog("hip2")
    load_catalog.cache_clear()

    def no_parse(path):
        raise AssertionError("an intact cache must not be parsed again")

    monkeypatch.setattr(catmod, "parse_hip2", no_parse)
    assert load_catalog("hip2").size > 100_000


# --------------------------------------------------------------------------- a frame far off in time
def _shift_time(iso: str, seconds: float) -> str:
    import datetime as dt

    t = dt.datetime.fromisoformat(iso) + dt.timedelta(seconds=seconds)
    return t.isoformat(timespec="milliseconds")


@pytest.mark.parametrize("shifts", [{6: 86400.0}, {6: -86400.0}, {2: 7200.0, 13: 3 * 86400.0}],
                         ids=["a day late", "a day early", "two frames, 2 h and 3 days"])
def test_frame_far_off_in_time_fails_alone(sim_cycle, tmp_path, capsys, shifts):
    cycle = tmp_path / "cycle"
    shutil.copytree(sim_cycle, cycle)
    path = cycle / "manifest.json"
    doc = json.loads(path.read_text())
    for f in doc["frames"]:
        if f["position"] in shifts:
            f["time_utc"] = _shift_time(f["time_utc"], shifts[f["position"]])
    path.write_text(json.dumps(doc))
    rc = main(["solve", str(path), "--json", "--quiet"])
    out, err = capsys.readouterr()
    assert rc == 1, err  # some frames failed; no error line, the cycle goes on
    result = json.loads(out)
    for fr in result["frames"]:
        if fr["position"] in shifts:
            assert fr["status"] == "failed" and "from the cycle's middle frame" in fr["reason"]
            # the offset from the middle frame: the shift, give or take the cycle's own 13 min
            said_h = float(re.search(r"is ([-+][0-9.]+) h from", fr["reason"]).group(1))
            assert abs(said_h - shifts[fr["position"]] / 3600) < 0.25, fr["reason"]
        else:
            assert fr["status"] == "identified", fr
    station = result["station"]
    truth = json.loads((cycle / "truth.json").read_text())["station"]
    assert station["status"] == "ok" and station["n_frames"] == 16 - len(shifts)
    assert abs(station["lat_deg"] - truth["lat_deg"]) * 3600 < 0.1
    dlon = (station["lon_deg"] - truth["lon_deg"]) * 3600 * np.cos(np.deg2rad(truth["lat_deg"]))
    assert abs(dlon) < 0.1
