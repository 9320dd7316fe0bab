"""Campaign engines: --jobs 1, worker processes, a Dask cluster (a real scheduler and two workers on
127.0.0.1) give identical results, report a bad cycle while the others go on, load a catalog once per
worker and count progress over the real work."""

from __future__ import annotations

import json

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


def test_local_scheduler_matches_serial(campaign):
    paths, bad = campaign
    serial = run_cycles(paths[:3], jobs=1)
    local = run_cycles(paths[:3], scheduler="local", jobs=2)
    assert local.engine.startswith("dask LocalCluster")
    _check_run(local, serial, bad, 3)


def test_unreachable_scheduler_is_one_line():
    with pytest.raises(ValueError, match="cannot reach the Dask scheduler"):
        run_cycles(["x.json"], scheduler="tcp://127.0.0.1:9")
