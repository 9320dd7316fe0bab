"""The command line: bad input is one 'dzc: error:' line and exit status 2; help shows examples;
a simulated cycle solves end to end."""

import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from dzc.cli import main
from dzc.io.starlist import read_star_csv

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def sim_cycle(tmp_path_factory):
    """One simulated cycle on disk (dzc simulate DIR --seed 3), shared read-only by the tests."""
    out = tmp_path_factory.mktemp("sim") / "cycle"
    assert main(["simulate", str(out), "--seed", "3"]) == 0
    return out


@pytest.fixture
def cycle_copy(sim_cycle, tmp_path):
    dst = tmp_path / "cycle"
    shutil.copytree(sim_cycle, dst)
    return dst


def _one_error_line(capsys, rc, *must_contain):
    out, err = capsys.readouterr()
    assert rc == 2, (rc, out, err)
    lines = err.splitlines()
    assert len(lines) == 1, err
    assert lines[0].startswith("dzc: error: "), err
    assert "Traceback" not in err and "Traceback" not in out
    for s in must_contain:
        assert str(s) in lines[0], (s, lines[0])
    return lines[0]


# --------------------------------------------------------------------------- error exits, in process
def test_missing_manifest(tmp_path, capsys):
    path = tmp_path / "nope.json"
    line = _one_error_line(capsys, main(["solve", str(path)]), path)
    assert "not found" in line


@pytest.mark.parametrize("text", ['{"site": ', "[1, 2]", '{"site": {"lat_deg": NaN, "lon_deg": 0}}'])
def test_malformed_manifest(tmp_path, capsys, text):
    path = tmp_path / "m.json"
    path.write_text(text)
    _one_error_line(capsys, main(["solve", str(path)]), path)


def test_missing_csv(cycle_copy, capsys):
    (cycle_copy / "frame_05.csv").unlink()
    line = _one_error_line(capsys, main(["solve", str(cycle_copy / "manifest.json")]), cycle_copy / "frame_05.csv")
    assert "not found" in line


def test_empty_csv(cycle_copy, capsys):
    (cycle_copy / "frame_03.csv").write_text("")
    _one_error_line(capsys, main(["solve", str(cycle_copy / "manifest.json")]), cycle_copy / "frame_03.csv", "empty")


def test_star_list_without_stars(cycle_copy, capsys):
    (cycle_copy / "frame_02.csv").write_text("x,y,flux\n")
    _one_error_line(capsys, main(["solve", str(cycle_copy / "manifest.json")]), cycle_copy / "frame_02.csv",
                    "no stars")


def test_non_numeric_csv_value(cycle_copy, capsys):
    csv = cycle_copy / "frame_07.csv"
    lines = csv.read_text().splitlines()
    lines[3] = "12.5,abc,100"
    csv.write_text("\n".join(lines) + "\n")
    _one_error_line(capsys, main(["solve", str(cycle_copy / "manifest.json")]), csv, "line 4")


def test_unknown_catalog(cycle_copy, capsys):
    path = cycle_copy / "manifest.json"
    doc = json.loads(path.read_text())
    doc["catalog"] = "tycho2"
    path.write_text(json.dumps(doc))
    _one_error_line(capsys, main(["solve", str(path)]), path, "catalog", "tycho2")


def test_bad_time_is_one_line(cycle_copy, capsys):
    path = cycle_copy / "manifest.json"
    doc = json.loads(path.read_text())
    doc["frames"][4]["time_utc"] = "2025-11-15 13:00"
    path.write_text(json.dumps(doc))
    _one_error_line(capsys, main(["solve", str(path)]), path, "frames[4].time_utc")


def test_folder_without_manifest(tmp_path, capsys):
    _one_error_line(capsys, main(["solve", str(tmp_path)]), tmp_path, "no manifest")


def test_simulate_rejects_bad_fraction(tmp_path, capsys):
    _one_error_line(capsys, main(["simulate", str(tmp_path / "s"), "--false", "1.5"]), "--false")


# --------------------------------------------------------------------------- help
@pytest.mark.parametrize("argv", [["solve", "--help"], ["simulate", "--help"]])
def test_subcommand_help_shows_examples(capsys, argv):
    with pytest.raises(SystemExit) as exc:
        main(argv)
    assert exc.value.code == 0
    out = capsys.readouterr().out
    assert "examples" in out and f"dzc {argv[0]}" in out


def test_top_level_help_shows_examples(capsys):
    with pytest.raises(SystemExit) as exc:
        main(["--help"])
    assert exc.value.code == 0
    assert "examples" in capsys.readouterr().out


def test_top_level_help_exits_zero(capsys):
    with pytest.raises(SystemExit) as exc:
        main(["--help"])
    assert exc.value.code == 0
    out = capsys.readouterr().out
    assert "solve" in out and "simulate" in out


# --------------------------------------------------------------------------- happy path
def test_simulate_then_solve_json(sim_cycle, capsys):
    capsys.readouterr()
    rc = main(["solve", str(sim_cycle / "manifest.json"), "--json", "--quiet"])
    out, err = capsys.readouterr()
    assert rc == 0, err
    assert "Traceback" not in err
    doc = json.loads(out)
    manifest = json.loads((sim_cycle / "manifest.json").read_text())
    assert len(doc["frames"]) == 16 == len(manifest["frames"])
    by_pos = {f["position"]: f for f in manifest["frames"]}
    for fr in doc["frames"]:
        xy, flux = read_star_csv(sim_cycle / by_pos[fr["position"]]["stars"])
        got = np.array([[s["x"], s["y"]] for s in fr["stars"]], float).reshape(-1, 2)
        assert len(got) == len(xy), fr["position"]
        # every detection of the CSV is present in its frame's stars (same coordinates)
        for p in xy:
            assert np.min(np.hypot(*(got - p).T)) < 1e-3, (fr["position"], p)
        for s in fr["stars"]:
            assert s["id"] is None or (isinstance(s["id"], int) and not isinstance(s["id"], bool))
        assert fr["status"] == "identified"
        assert sum(s["id"] is not None for s in fr["stars"]) >= 0.8 * len(fr["stars"])
    # identified ids agree with the simulator's truth (truth.json: ids in the CSV's row order)
    import csv

    truth = {f["position"]: f["ids"] for f in json.loads((sim_cycle / "truth.json").read_text())["frames"]}
    for fr in doc["frames"]:
        with open(sim_cycle / by_pos[fr["position"]]["stars"], newline="") as fh:
            rows = np.array([[float(r["x"]), float(r["y"])] for r in csv.DictReader(fh)])
        assert len(rows) == len(truth[fr["position"]])
        for s in fr["stars"]:
            if s["id"] is None:
                continue
            row = int(np.argmin(np.hypot(rows[:, 0] - s["x"], rows[:, 1] - s["y"])))
            assert s["id"] == truth[fr["position"]][row], (fr["position"], s)


def test_subprocess_error_and_help(tmp_path):
    """Through a real process: the console script (or python -m dzc.cli) behaves the same."""
    exe = Path(sys.executable).with_name("dzc")
    cmd = [str(exe)] if exe.exists() else [sys.executable, "-m", "dzc.cli"]
    missing = tmp_path / "missing.json"
    r = subprocess.run(cmd + ["solve", str(missing)], capture_output=True, text=True, timeout=120, cwd=REPO)
    assert r.returncode == 2
    assert r.stderr.count("\n") == 1 and r.stderr.startswith("dzc: error: ") and str(missing) in r.stderr
    assert "Traceback" not in r.stderr + r.stdout
    r = subprocess.run([sys.executable, "-m", "dzc.cli", "simulate", "--help"], capture_output=True, text=True,
                       timeout=120, cwd=REPO)
    assert r.returncode == 0 and "examples" in r.stdout and r.stderr == ""


@pytest.mark.parametrize("argv, code", [(["solve", "{demo}", "--json"], 0), (["solve", "{missing}"], 2), ([], 2)])
def test_the_console_script_exits_quickly_with_everything_written(tmp_path, argv, code):
    """``dzc`` (``dzc.cli.run``) ends with os._exit after main: the exit status is main's and what
    was printed reaches a file whole (flushed first)."""
    import dzc

    demo = Path(dzc.__file__).parent / "data" / "demo-cycle"
    argv = [a.format(demo=demo, missing=tmp_path / "none.json") for a in argv]
    out = tmp_path / "out.txt"
    with open(out, "w") as f:
        proc = subprocess.run([sys.executable, "-c", "from dzc.cli import run; run()", *argv], stdout=f,
                              stderr=subprocess.PIPE, text=True)
    assert proc.returncode == code
    if code == 0:
        doc = json.loads(out.read_text())
        assert doc["station"]["lat_deg"] and len(doc["frames"]) == 16
    else:  # one line on stderr, or the help on stdout
        assert proc.stderr.strip() or out.read_text().startswith("usage")


@pytest.mark.skipif(not Path("/dev/full").exists(), reason="needs /dev/full")
@pytest.mark.parametrize("flag, said", [("--json", "dzc: error: No space left"), ("--quiet", "dzc: error: No space left")])
def test_the_console_script_reports_a_full_disk_under_its_output(flag, said):
    """`dzc solve > out` on a full disk: exit status 2 and one line, not 0."""
    import dzc

    demo = Path(dzc.__file__).parent / "data" / "demo-cycle"
    with open("/dev/full", "w") as full:
        proc = subprocess.run([sys.executable, "-c", "from dzc.cli import run; run()", "solve", str(demo), flag],
                              stdout=full, stderr=subprocess.PIPE, text=True)
    assert proc.returncode == 2
    assert proc.stderr.strip().splitlines()[-1].startswith(said)


def test_the_console_scripts_last_flush_failing_is_exit_status_2(monkeypatch, capfd):
    """What ``main`` printed into the buffer and could not be written at the console script's last
    flush (a full disk) is an error, exit status 2; a closed pipe (``| head``) is not."""
    import errno
    import io

    import dzc.cli as cli

    class Full(io.StringIO):
        def __init__(self, exc):
            super().__init__()
            self.exc = exc

        def flush(self):
            raise self.exc

    class Exited(Exception):
        pass

    def exit_now(code):
        raise Exited(code)

    monkeypatch.setattr(cli, "main", lambda: 0)
    monkeypatch.setattr(cli, "_nothing_left_running", lambda: True)
    monkeypatch.setattr(cli.os, "_exit", exit_now)
    for exc, code in ((OSError(errno.ENOSPC, "No space left on device"), 2), (BrokenPipeError(), 0)):
        monkeypatch.setattr(cli.sys, "stdout", Full(exc))
        with pytest.raises(Exited) as out:
            cli.run()
        assert out.value.args == (code,)
    assert "cannot write the output (No space left on device)" in capfd.readouterr().err
