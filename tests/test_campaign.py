"""Campaign engines: --jobs 1, worker processes, a Dask cluster (a real scheduler and two workers on
127.0.0.1, and ``--scheduler local``) give identical results, report a bad cycle while the others go on,
load a catalog once per worker and count progress over the real work; ``dzc solve`` of several manifests
prints and writes the station-nights."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from dzc.campaign import comparable, run_cycles

from night_sim import simulate_night

distributed = pytest.importorskip("distributed")


@pytest.fixture(scope="module")
def campaign(tmp_path_factory):
    root = tmp_path_factory.mktemp("campaign")
    a = simulate_night(root, "PILLAR-A", 34.25, 108.95, (3.0, -5.0), "2025-11-15T12:00:00", 3, scatter_arcsec=0.3, seed=1)
    b = simulate_night(root, None, -33.9, 18.4, (-2.0, 7.5), "2025-11-15T19:00:00", 3, scatter_arcsec=0.3, seed=2)
    bad = root / "broken" / "manifest.json"  # a star list missing: bad input of one cycle among several
    bad.parent.mkdir()
    doc = json.loads(a["manifests"][0].read_text())
    doc["frames"][3]["stars"] = "no-such-file.csv"
    bad.write_text(json.dumps(doc))
    paths = a["manifests"][:2] + [bad] + a["manifests"][2:] + b["manifests"]
    return paths, bad


def _check_run(run, reference, bad, n_paths):
    assert [o.manifest for o in run.outcomes] == [o.manifest for o in reference.outcomes]  # input order
    assert [comparable(d) for d in run.docs] == [comparable(d) for d in reference.docs]
    assert len(run.docs) == n_paths - 1
    assert [f["manifest"] for f in run.failed] == [str(bad)]
    assert "star list not found" in run.failed[0]["error"]
    loads = {}
    for o in run.outcomes:
        loads[o.worker] = max(loads.get(o.worker, 0), o.catalog_loads)
    assert set(loads.values()) == {1}, loads  # one catalog, loaded once by each worker


def test_engines_give_identical_results(campaign):
    paths, bad = campaign
    seen = []
    serial = run_cycles(paths, jobs=1, progress=lambda done, total, p: seen.append((done, total)))
    assert seen == [(k, len(paths)) for k in range(1, len(paths) + 1)]
    _check_run(serial, serial, bad, len(paths))
    procs = run_cycles(paths, jobs=2)
    _check_run(procs, serial, bad, len(paths))
    assert len({o.worker for o in procs.outcomes}) == 2

    from dask.distributed import LocalCluster

    # an existing cluster, reached by its address: a real scheduler and two worker processes on loopback
    with LocalCluster(n_workers=2, threads_per_worker=1, processes=True, host="127.0.0.1", dashboard_address="127.0.0.1:0",
                      scheduler_port=0) as cluster:
        assert cluster.scheduler_address.startswith("tcp://127.0.0.1:")
        with distributed.Client(cluster) as client:  # loopback only: every worker too
            workers = list(client.scheduler_info()["workers"])
        assert len(workers) == 2 and all(w.startswith("tcp://127.0.0.1:") for w in workers)
        seen.clear()
        remote = run_cycles(paths, scheduler=cluster.scheduler_address,
                            progress=lambda done, total, p: seen.append((done, total)))
    assert sorted(seen) == [(k, len(paths)) for k in range(1, len(paths) + 1)]
    _check_run(remote, serial, bad, len(paths))
    assert all(o.worker not in {s.worker for s in serial.outcomes} for o in remote.outcomes)


def test_unreachable_scheduler_is_one_line():
    with pytest.raises(ValueError, match="cannot reach the Dask scheduler"):
        run_cycles(["x.json"], scheduler="tcp://127.0.0.1:9", connect_timeout_s=1.0)


# ------------------------------------------------------------------------------------------ the command line
def _cli(capsys, *argv):
    from dzc.cli import main

    rc = main(["solve", *map(str, argv)])
    out = capsys.readouterr()
    return rc, out.out, out.err


def test_cli_jobs_and_scheduler_give_identical_json(campaign, capsys):
    """``dzc solve DIR --json``: --jobs 1, --jobs 2 and --scheduler local print the same cycles, failures and nights."""
    paths, bad = campaign
    runs = {}
    for opts in (["--jobs", "1"], ["--jobs", "2"], ["--scheduler", "local", "--jobs", "2"]):
        rc, out, err = _cli(capsys, *paths, "--json", "--quiet", *opts)
        assert rc == 1, err  # one manifest failed, the others solved
        runs[opts[1]] = json.loads(out)
    ref = runs["1"]
    from dzc.io.results import validate_result

    validate_result(ref)  # the result format's schema: site.name, nights
    for doc in runs.values():
        assert comparable(doc) == comparable(ref)
    assert [f["manifest"] for f in ref["failed"]] == [str(bad)]
    assert [(n["station"], n["n_cycles"]) for n in ref["nights"]] == [("33.9000S 18.4000E", 3), ("PILLAR-A", 3)]
    for n in ref["nights"]:
        assert {"station", "night", "n_cycles", "lat_deg", "lon_deg", "lat_sigma_arcsec", "lon_sigma_arcsec",
                "xi_arcsec", "eta_arcsec", "xi_sigma_arcsec", "eta_sigma_arcsec", "rejected_cycles", "first_utc",
                "last_utc"} <= set(n)


def test_cli_console_out_and_quiet(campaign, tmp_path, capsys):
    """The console ends with one line per station-night; --out writes the cycles, the campaign folder and says
    so; --quiet drops the per-cycle summaries and the 'wrote' line."""
    paths, _bad = campaign
    good = [paths[0], paths[1], paths[4], paths[5]]  # two cycles at each station
    out_dir = tmp_path / "results"
    rc, out, err = _cli(capsys, *good, "--out", out_dir, "--jobs", "2")
    assert rc == 0, err
    lines = out.splitlines()
    assert lines[-1] == f"wrote {out_dir}"
    assert lines[-3].startswith("night 2025-11-15 33.9000S 18.4000E: 2 cycles")
    assert lines[-2].startswith("night 2025-11-15 PILLAR-A: 2 cycles")
    assert out.count("identified 16/16 frames") == 4  # each cycle's summary
    assert (out_dir / "campaign" / "report.html").is_file()
    assert {p.name for p in (out_dir / "campaign" / "tables").iterdir()} >= {"nights.csv", "nights.parquet"}
    assert len(list((out_dir / "campaign" / "nights").glob("*.html"))) == 2
    assert sum((p / "report.html").is_file() for p in out_dir.iterdir()) == 5  # 4 cycles and the campaign
    # a re-run on the folder (its campaign folder is dzc's own) replaces it whole
    rc, quiet, err = _cli(capsys, *good, "--out", out_dir, "--quiet", "--jobs", "1", "--no-report")
    assert rc == 0, err
    assert "identified 16/16" not in quiet and "wrote" not in quiet and err == ""
    assert quiet.splitlines()[-1].startswith("night 2025-11-15 PILLAR-A")
    assert sorted(p.name for p in out_dir.iterdir()) == sorted(Path(p).parent.name for p in good)


@pytest.mark.parametrize("n, workers", [(1, 2), (7, 2), (32, 2), (33, 3), (5, 8), (100, 1)])
def test_dask_batches_cover_every_cycle_once_in_order(n, workers):
    """Cycles go to Dask in consecutive batches, about TASKS_PER_WORKER per worker, none lost or repeated."""
    from dzc.campaign import TASKS_PER_WORKER, _batches

    batches = _batches(n, workers)
    assert [i for b in batches for i in b] == list(range(n))
    assert all(batches) and len(batches) <= max(1, TASKS_PER_WORKER * workers)
    assert len(batches) >= min(n, TASKS_PER_WORKER * workers) // 2


def test_campaign_workers_share_the_cores_for_detection(monkeypatch):
    """A campaign worker detects its images on cores // jobs workers unless the user set the number."""
    import os

    from dzc.campaign import _share_cores
    from dzc.io.load import WORKERS_ENV, detect_workers

    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
    monkeypatch.delenv(WORKERS_ENV, raising=False)
    _share_cores(2)
    assert os.environ[WORKERS_ENV] == str(max(1, cores // 2))
    assert detect_workers(16) == max(1, cores // 2)
    monkeypatch.setenv(WORKERS_ENV, "3")
    _share_cores(2)
    assert os.environ[WORKERS_ENV] == "3"
