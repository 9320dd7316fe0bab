"""Results that cannot be lost or mixed (issue 10, item 5): ``dzc solve --out`` writes its folder whole or
not at all, one folder per manifest, never over its inputs; a second run on a folder is refused; every
output failure is one line and exit status 2 with the results still printed.

The cycles are written by ``dzc simulate``; two different ones (16 frames near Xi'an, 12 frames near Cape
Town) make a folder holding files of both runs recognisable.
"""

from __future__ import annotations

import errno
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from dzc.cli import main
from dzc.io.output import OutputFolder

REPO = Path(__file__).resolve().parents[1]
FRAME_CSV_HEADER = "position,x_px,y_px,flux,hip,mag,method,residual_px,ra_deg,dec_deg\n"


@pytest.fixture(scope="module")
def cycles(tmp_path_factory):
    """Two simulated cycles in folders of the same name with manifests of the same stem: a/c and b/c."""
    root = tmp_path_factory.mktemp("night")
    assert main(["simulate", str(root / "a" / "c"), "--seed", "3"]) == 0
    assert main(["simulate", str(root / "b" / "c"), "--seed", "4", "--frames", "12", "--lat", "-33.9",
                 "--lon", "18.4"]) == 0
    return root / "a" / "c" / "manifest.json", root / "b" / "c" / "manifest.json"


@pytest.fixture(scope="module")
def a_solved(cycles, tmp_path_factory):
    """The output folder of the first cycle, full report included (copied by each test that needs a previous run)."""
    out = tmp_path_factory.mktemp("a-solved") / "out"
    assert main(["solve", str(cycles[0]), "--out", str(out), "--quiet", "--report", "full"]) == 0
    return out


@pytest.fixture
def previous(a_solved, tmp_path):
    """``tmp_path/out``: a folder a previous run of the first cycle wrote."""
    out = tmp_path / "out"
    shutil.copytree(a_solved, out)
    return out


def _snapshot(folder: Path) -> dict[str, bytes]:
    return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


def _one_error_line(err: str, *must_contain: str) -> str:
    lines = err.splitlines()
    assert len(lines) == 1 and lines[0].startswith("dzc: error: "), err
    assert "Traceback" not in err
    for s in must_contain:
        assert s in lines[0], (s, lines[0])
    return lines[0]


def _truth(manifest: Path) -> dict:
    return json.loads((manifest.parent / "truth.json").read_text())


def assert_whole(out: Path, manifest: Path, report: bool) -> None:
    """``out`` holds exactly one run's files for ``manifest``: every file complete, nothing of another run."""
    truth = _truth(manifest)
    n_frames = len(truth["frames"])
    doc = json.loads((out / "result.json").read_text())
    assert Path(doc["manifest"]).resolve() == manifest.resolve()
    assert len(doc["frames"]) == n_frames
    station = json.loads((out / "station.json").read_text())
    assert station.pop("format_version") == doc["format_version"]
    assert station == doc["station"]
    assert abs(station["lat_deg"] - truth["station"]["lat_deg"]) * 3600 < 0.2  # this cycle's station
    csvs = sorted(p.name for p in (out / "frames").iterdir())
    assert csvs == [f"frame_{f['position']:02d}.csv" for f in doc["frames"]]
    for name in csvs:
        text = (out / "frames" / name).read_text()
        assert text.startswith(FRAME_CSV_HEADER) and text.endswith("\n")
    assert len(list((out / "wcs").iterdir())) == n_frames
    expected = {"result.json", "station.json", "frames", "wcs"} | ({"report.html", "plots"} if report else set())
    assert {p.name for p in out.iterdir()} == expected
    if report:
        assert (out / "report.html").read_text().rstrip().endswith("</html>")
        assert {p.name for p in (out / "plots").iterdir()} >= {f"frame_{f['position']:02d}.png" for f in doc["frames"]}
    assert not [p for p in out.rglob("*") if p.name.startswith(".") or p.name.endswith(".tmp")]


def assert_no_leftovers(parent: Path) -> None:
    """No staging folders, no temporary files anywhere under ``parent``."""
    stray = [p for p in parent.rglob("*") if ".dzc-" in p.name or p.name.endswith(".tmp")]
    assert not stray, stray


# --------------------------------------------------------------------------- distinct folders
def test_same_folder_name_and_stem_get_distinct_folders(cycles, tmp_path, capsys):
    a, b = cycles
    out = tmp_path / "results"
    rc = main(["solve", str(a), str(b), "--out", str(out), "--no-report", "--quiet"])
    captured = capsys.readouterr()
    assert rc == 0, captured.err
    assert "2 cycle(s) solved, 0 failed" in captured.out
    subs = sorted(p for p in out.iterdir())
    assert len(subs) == 2
    by_manifest = {Path(json.loads((s / "result.json").read_text())["manifest"]).resolve(): s for s in subs}
    assert set(by_manifest) == {a.resolve(), b.resolve()}
    for manifest, sub in by_manifest.items():
        assert_whole(sub, manifest, report=False)
    assert_no_leftovers(tmp_path)


def test_the_same_manifest_twice_gets_two_folders(cycles, tmp_path, capsys):
    a, _b = cycles
    out = tmp_path / "results"
    assert main(["solve", str(a), str(a), "--out", str(out), "--no-report", "--quiet"]) == 0
    subs = sorted(out.iterdir())
    assert len(subs) == 2 and len({s.name.casefold() for s in subs}) == 2
    for sub in subs:
        assert_whole(sub, a, report=False)


# --------------------------------------------------------------------------- re-runs replace whole
@pytest.mark.parametrize("exchange", [True, False], ids=["renameat2 exchange", "two renames"])
def test_rerun_replaces_the_whole_folder(cycles, previous, tmp_path, capsys, monkeypatch, exchange):
    import dzc.io.output as output

    if not exchange:  # a system or file system without renameat2(RENAME_EXCHANGE)
        monkeypatch.setattr(output, "_exchange", lambda a, b: False)
    a, b = cycles
    out = previous
    assert_whole(out, a, report=True)
    # the second run has fewer frames and no report: nothing of the first may remain
    assert main(["solve", str(b), "--out", str(out), "--quiet", "--no-report"]) == 0
    assert_whole(out, b, report=False)
    assert_no_leftovers(tmp_path)


def test_dzc_report_swaps_in_a_whole_folder(cycles, previous, tmp_path, capsys):
    a, _b = cycles
    out = previous
    shutil.rmtree(out / "plots")
    (out / "report.html").unlink()
    before = _snapshot(out)
    assert main(["report", str(out)]) == 0
    assert_whole(out, a, report=True)
    after = _snapshot(out)
    assert {k: v for k, v in after.items() if not (k == "report.html" or k.startswith("plots"))} == before
    assert_no_leftovers(tmp_path)


# --------------------------------------------------------------------------- never over the inputs
@pytest.mark.parametrize("where", ["input folder", "its parent"])
def test_out_holding_the_inputs_is_refused(cycles, tmp_path, capsys, where):
    a, _b = cycles
    night = tmp_path / "night"
    shutil.copytree(a.parent, night / "c")
    manifest = night / "c" / "manifest.json"
    before = _snapshot(night)
    out = night / "c" if where == "input folder" else night
    rc = main(["solve", str(manifest), "--out", str(out), "--json", "--quiet"])
    captured = capsys.readouterr()
    assert rc == 2
    _one_error_line(captured.err, str(out), "input", "not written")
    assert len(json.loads(captured.out)["frames"]) == 16  # the result is still printed
    assert _snapshot(night) == before  # not one input byte changed, nothing added
    assert_no_leftovers(tmp_path)


def test_night_folder_as_out_is_refused(cycles, tmp_path, capsys):
    a, b = cycles
    night = tmp_path / "night"
    shutil.copytree(a.parent, night / "c1")
    shutil.copytree(b.parent, night / "c2")
    before = _snapshot(night)
    rc = main(["solve", str(night), "--out", str(night), "--quiet", "--json", "--no-report"])
    captured = capsys.readouterr()
    assert rc == 2
    _one_error_line(captured.err, str(night), "input", "not written")
    assert len(json.loads(captured.out)["cycles"]) == 2  # both still solved and printed
    assert _snapshot(night) == before
    assert_no_leftovers(tmp_path)


def test_folder_with_foreign_files_is_not_replaced(cycles, tmp_path, capsys):
    a, _b = cycles
    out = tmp_path / "out"
    out.mkdir()
    (out / "notes.txt").write_text("field notes of the night\n")
    rc = main(["solve", str(a), "--out", str(out), "--quiet", "--no-report"])
    captured = capsys.readouterr()
    assert rc == 2
    _one_error_line(captured.err, "notes.txt", "did not write")
    assert _snapshot(out) == {"notes.txt": b"field notes of the night\n"}


# --------------------------------------------------------------------------- output failures: one line, exit 2
def _out_paths(tmp_path: Path) -> dict[str, tuple[Path, str]]:
    a_file = tmp_path / "a-file"
    a_file.write_text("not a folder\n")
    return {"a file": (a_file, "is a file"), "under a file": (a_file / "out", "is a file"),
            "under /proc": (Path("/proc/dzc-no-such/out"), "cannot create")}


@pytest.mark.parametrize("case", ["a file", "under a file", "under /proc"])
def test_unwritable_out_is_one_line_with_the_json_printed(cycles, tmp_path, capsys, case):
    a, _b = cycles
    out, why = _out_paths(tmp_path)[case]
    rc = main(["solve", str(a), "--out", str(out), "--json", "--quiet"])
    captured = capsys.readouterr()
    assert rc == 2
    _one_error_line(captured.err, str(out), why)
    doc = json.loads(captured.out)
    assert doc["station"]["status"] == "ok" and len(doc["frames"]) == 16
    assert (tmp_path / "a-file").read_text() == "not a folder\n"


def _failing(monkeypatch, module, name: str, err: int, when) -> None:
    real = getattr(module, name)

    def fail(*args, **kw):
        if when(*args):
            raise OSError(err, os.strerror(err), str(args[-1]) if args else None)
        return real(*args, **kw)

    monkeypatch.setattr(module, name, fail)


@pytest.mark.parametrize("failing_file", ["frame_07.csv", "frame_03.wcs", "result.json", "frame_01.png"])
def test_full_disk_leaves_the_previous_folder_whole(cycles, previous, tmp_path, capsys, monkeypatch, failing_file):
    """ENOSPC at one file of the second run (a plot included): the first run's folder stays whole, the JSON
    is printed."""
    a, b = cycles
    out = previous
    before = _snapshot(out)
    capsys.readouterr()
    _failing(monkeypatch, os, "replace", errno.ENOSPC, lambda src, dst, *r: Path(dst).name == failing_file)
    rc = main(["solve", str(b), "--out", str(out), "--quiet", "--json", "--report", "full"])  # frame plots too
    captured = capsys.readouterr()
    assert rc == 2
    _one_error_line(captured.err, str(out), "No space left on device", "not written")
    assert len(json.loads(captured.out)["frames"]) == 12
    assert _snapshot(out) == before
    assert_whole(out, a, report=True)
    assert_no_leftovers(tmp_path)


def test_read_only_file_system_is_one_line(cycles, previous, tmp_path, capsys, monkeypatch):
    """EROFS where the staging folder is made (root ignores chmod, so the failure is injected)."""
    import tempfile

    a, b = cycles
    out = previous
    before = _snapshot(out)
    capsys.readouterr()
    _failing(monkeypatch, tempfile, "mkdtemp", errno.EROFS, lambda *a, **k: True)
    rc = main(["solve", str(b), "--out", str(out), "--quiet"])
    captured = capsys.readouterr()
    assert rc == 2
    _one_error_line(captured.err, "Read-only file system")
    assert "station:" in captured.out  # the summary is still printed
    assert _snapshot(out) == before


def _night_run(cycles, out: Path) -> None:
    """``out`` as a first run of both cycles left it (results/a-c, results/b-c)."""
    assert main(["solve", *map(str, cycles), "--out", str(out), "--quiet", "--no-report"]) == 0


def test_several_cycles_are_swapped_in_together(cycles, tmp_path, capsys, monkeypatch):
    """A full disk at the second cycle: the folder of the night stays as the previous run left it."""
    a, b = cycles
    out = tmp_path / "results"
    _night_run(cycles, out)
    before = _snapshot(out)
    capsys.readouterr()
    _failing(monkeypatch, os, "replace", errno.ENOSPC,
             lambda src, dst, *r: Path(dst).name == "result.json" and Path(dst).parent.name == "b-c")
    rc = main(["solve", str(a), str(b), "--out", str(out), "--quiet", "--no-report", "--json"])
    captured = capsys.readouterr()
    assert rc == 2
    _one_error_line(captured.err, "b-c", "No space left", "not written")
    assert len(json.loads(captured.out)["cycles"]) == 2
    assert _snapshot(out) == before
    assert_no_leftovers(tmp_path)


def test_rerun_of_fewer_cycles_leaves_no_cycle_of_the_previous_run(cycles, tmp_path, capsys):
    a, b = cycles
    out = tmp_path / "results"
    _night_run(cycles, out)
    c = tmp_path / "c" / "manifest.json"  # a third cycle, the first one's data in another folder
    shutil.copytree(a.parent, c.parent)
    assert main(["solve", str(c), str(a), "--out", str(out), "--quiet", "--no-report"]) == 0
    names = sorted(p.name for p in out.iterdir())
    assert len(names) == 2 and "b-c" not in names, names
    for sub in out.iterdir():
        manifest = Path(json.loads((sub / "result.json").read_text())["manifest"])
        assert manifest.resolve() in (a.resolve(), c.resolve())
        assert_whole(sub, manifest, report=False)
    assert_no_leftovers(tmp_path)


def test_folder_of_cycles_holding_a_file_is_refused(cycles, tmp_path, capsys):
    out = tmp_path / "results"
    _night_run(cycles, out)
    (out / "result.json").write_text("{}")  # a one-cycle output mixed in: not a folder of cycles
    before = _snapshot(out)
    capsys.readouterr()
    rc = main(["solve", *map(str, cycles), "--out", str(out), "--quiet", "--no-report"])
    captured = capsys.readouterr()
    assert rc == 2
    _one_error_line(captured.err, "result.json", "did not write")
    assert _snapshot(out) == before


# --------------------------------------------------------------------------- concurrent runs
def test_a_second_run_on_a_locked_folder_is_refused_at_once(cycles, previous, tmp_path, capsys):
    a, b = cycles
    out = previous
    before = _snapshot(out)
    capsys.readouterr()
    with OutputFolder(out):  # what a running 'dzc solve --out out' holds
        rc = main(["solve", str(b), "--out", str(out), "--quiet", "--json"])
    captured = capsys.readouterr()
    assert rc == 2
    _one_error_line(captured.err, str(out), "another dzc run")
    assert captured.out == ""  # refused before any work
    assert _snapshot(out) == before


def _cmd(*args: str) -> list[str]:
    return [sys.executable, "-m", "dzc.cli", *args]


def test_two_concurrent_processes_never_mix(cycles, tmp_path):
    a, b = cycles
    out = tmp_path / "out"
    procs = [subprocess.Popen(_cmd("solve", str(m), "--out", str(out), "--quiet", "--no-report"),
                              stdout=subprocess.DEVNULL,
                              stderr=subprocess.PIPE, text=True, cwd=REPO) for m in (a, b)]
    results = [(p.wait(timeout=300), p.stderr.read()) for p in procs]
    for p in procs:
        p.stderr.close()
    assert any(rc == 0 for rc, _ in results), results
    for rc, err in results:
        assert rc in (0, 2), (rc, err)
        if rc == 2:
            _one_error_line(err, "another dzc run")
    winner = json.loads((out / "result.json").read_text())["manifest"]
    assert_whole(out, Path(winner), report=False)
    assert_no_leftovers(tmp_path)


# --------------------------------------------------------------------------- kill -9 at any moment
_KILLER = """
import os, signal, sys
import dzc.io.output as output
k = int(sys.argv[1])
count = [0]
real_replace, real_exchange = os.replace, output._exchange
def replace(src, dst, *a, **kw):
    count[0] += 1
    if count[0] == k:
        os.kill(os.getpid(), signal.SIGKILL)
    return real_replace(src, dst, *a, **kw)
def exchange(x, y):
    if k < 0:
        os.kill(os.getpid(), signal.SIGKILL)
    done = real_exchange(x, y)
    if k == 0:
        os.kill(os.getpid(), signal.SIGKILL)
    return done
os.replace, output._exchange = replace, exchange
from dzc.cli import main
sys.exit(main(sys.argv[2:]))
"""


@pytest.mark.parametrize("kill_at,report", [
    pytest.param(1, False, marks=pytest.mark.slow), (17, False), pytest.param(30, True, marks=pytest.mark.slow),
    (-1, False), (0, False)], ids=["first file", "17th file", "a plot", "before the swap", "after the swap"])
def test_kill_9_leaves_one_whole_run_and_the_next_run_cleans_up(cycles, previous, tmp_path, kill_at, report):
    """SIGKILL at the k-th file of the second run, or around the swap: the folder is wholly one run's."""
    a, b = cycles
    out = previous
    r = subprocess.run([sys.executable, "-c", _KILLER, str(kill_at), "solve", str(b), "--out", str(out), "--quiet",
                        *(["--report", "full"] if report else ["--no-report"])], capture_output=True, text=True,
                       timeout=300, cwd=REPO)
    assert r.returncode == -9, r.stderr
    winner = Path(json.loads((out / "result.json").read_text())["manifest"])
    assert winner == (b if kill_at == 0 else a)
    assert_whole(out, winner, report=winner == a or report)
    assert not [p for p in out.rglob("*") if p.name.endswith(".tmp")]  # the folder itself never holds one
    # the next run on the folder finds the killed run's staging folder and removes it
    assert main(["solve", str(b), "--out", str(out), "--quiet", "--no-report"]) == 0
    assert_whole(out, b, report=False)
    assert_no_leftovers(tmp_path)
