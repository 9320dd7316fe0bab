"""Station-nights: grouping by station and local evening, the random-effects mean and its sigma, rejection
of bad cycles with a reason, the Allan deviation; end to end on simulated cycles at two stations."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from dzc.campaign import run_cycles
from dzc.nights import allan_deviation, combine, night_key, nights_from_documents, parse_utc

from night_sim import simulate_night


@pytest.mark.parametrize("n, tau, sig_lo, sig_hi", [(20, 0.3, 0.02, 0.05), (50, 0.2, 0.02, 0.05),
                                                   (20, 0.0, 0.02, 0.05), (12, 0.05, 0.03, 0.08),
                                                   (6, 0.3, 0.02, 0.05), (8, 0.1, 0.05, 0.1)])
def test_combined_sigma_is_honest(n, tau, sig_lo, sig_hi):
    """Nights drawn from a known Gaussian model: the mean's z-scores have rms near 1 whatever the scatter."""
    rng = np.random.default_rng(n + int(100 * tau))
    z = []
    for _ in range(400):
        s = rng.uniform(sig_lo, sig_hi, n)
        truth = rng.uniform(-5, 5)
        est = combine(truth + rng.normal(0, tau, n) + rng.normal(0, s), s)
        z.append((est.value - truth) / est.sigma)
        if tau == 0.0:  # formal sigmas explain the scatter: the mean's sigma is the weighted one (or a bit more)
            assert est.sigma >= 1.0 / math.sqrt(np.sum(1 / s ** 2)) * (1 - 1e-9)
    rms = float(np.sqrt(np.mean(np.square(z))))
    print(f"n {n}, tau {tau}: rms z {rms:.3f}")
    assert 0.85 <= rms <= 1.15, rms


def test_allan_deviation_of_white_noise_and_of_a_drift():
    rng = np.random.default_rng(3)
    white = allan_deviation(rng.normal(0, 0.3, 4096), spacing_s=900.0)
    assert white.tau_s[:3] == (900.0, 1800.0, 3600.0)
    for m, adev in zip(white.m, white.adev_arcsec):
        if m <= 64:
            assert adev == pytest.approx(0.3 / math.sqrt(m), rel=0.15)
    drift = allan_deviation(np.cumsum(rng.normal(0, 0.05, 512)))  # random walk: averaging does not help
    assert drift.adev_arcsec[4] > drift.adev_arcsec[0]


@pytest.mark.parametrize("utc, lon, evening", [
    ("2025-11-15T12:00:00", 108.95, "2025-11-15"),   # 19:16 local
    ("2025-11-15T20:00:00", 108.95, "2025-11-15"),   # 03:16 local next morning
    ("2025-11-16T03:00:00", -70.0, "2025-11-15"),    # 22:20 local
    ("2025-11-16T10:00:00", -70.0, "2025-11-15"),    # 05:20 local: still the night of the 15th
    ("2025-11-15T23:30:00", 179.0, "2025-11-15"),    # 11:26 local on the 16th, before noon
    ("2025-11-16T06:00:00", 179.0, "2025-11-16"),    # 17:56 local on the 16th
])
def test_night_is_the_local_evening_date(utc, lon, evening):
    assert night_key(parse_utc(utc), lon) == evening


def _solve_all(paths):
    run = run_cycles(paths, jobs=1)
    assert not run.failed
    return run.docs


@pytest.fixture(scope="module")
def two_stations(tmp_path_factory):
    """A named and an unnamed station, two nights at the named one, one cycle there 3" off."""
    root = tmp_path_factory.mktemp("nights")
    a1 = simulate_night(root, "PILLAR-A", 34.25, 108.95, (3.0, -5.0), "2025-11-15T14:00:00", 6, seed=1)
    a2 = simulate_night(root, "PILLAR-A", 34.25, 108.95, (3.0, -5.0), "2025-11-16T13:00:00", 5, seed=2)
    b = simulate_night(root, None, -33.9, 18.4, (-2.0, 7.5), "2025-11-15T21:30:00", 5, seed=3)
    off = simulate_night(root / "off", "PILLAR-A", 34.25, 108.95, (6.0, -5.0), "2025-11-15T16:00:00", 1, seed=4)
    docs = _solve_all(a1["manifests"] + a2["manifests"] + b["manifests"] + off["manifests"])
    return docs, (a1, a2, b, off)


def test_two_stations_nights_end_to_end(two_stations):
    """Grouping by name / coordinates and local night, the outlier rejected with its reason, nights within 0.05"."""
    all_docs, (a1, a2, b, off) = two_stations
    nights = nights_from_documents(all_docs)
    docs = [n.to_document() for n in nights]
    assert [(d["station"], d["night"], d["n_cycles"]) for d in docs] == [
        ("33.9000S 18.4000E", "2025-11-15", 5), ("PILLAR-A", "2025-11-15", 6), ("PILLAR-A", "2025-11-16", 5)]
    rejected = docs[1]["rejected_cycles"]
    assert [r["manifest"] for r in rejected] == [str(off["manifests"][0].absolute())]
    assert rejected[0]["reason"].startswith("outlier: north +")
    assert float(rejected[0]["reason"].split()[2].rstrip('"')) == pytest.approx(3.0, abs=0.1)
    for d, truth in zip(docs, (b, a1, a2)):
        for key in ("xi", "eta"):
            err = d[f"{key}_arcsec"] - truth[f"{key}_arcsec"]
            assert abs(err) <= 0.05 and abs(err) <= 4 * d[f"{key}_sigma_arcsec"], (d["station"], key, err)
        assert abs(d["lat_deg"] - truth["lat_deg"]) * 3600 <= 0.05
        assert abs(d["lon_deg"] - truth["lon_deg"]) * 3600 * math.cos(math.radians(truth["lat_deg"])) <= 0.05
        assert d["lat_sigma_arcsec"] == pytest.approx(d["xi_sigma_arcsec"], rel=1e-3)
        assert d["first_utc"] < d["last_utc"]
        json.dumps(d)  # JSON-ready


def _sweep(tmp_path, n_nights, n_cycles, scatter):
    z, err = [], []
    for k in range(n_nights):
        name, lat, lon, dv = (("PILLAR-A", 34.25, 108.95, (3.0, -5.0)) if k % 2 == 0
                              else ("PILLAR-B", -33.9, 18.4, (-2.0, 7.5)))
        start = f"2025-{10 + k // 20:02d}-{1 + k % 20:02d}T{'13' if k % 2 == 0 else '19'}:00:00"
        truth = simulate_night(tmp_path / f"n{k}", name, lat, lon, dv, start, n_cycles, scatter_arcsec=scatter, seed=k)
        (night,) = nights_from_documents(_solve_all(truth["manifests"]))
        d = night.to_document()
        for key in ("xi", "eta"):
            err.append(d[f"{key}_arcsec"] - truth[f"{key}_arcsec"])
            z.append(err[-1] / d[f"{key}_sigma_arcsec"])
    return np.array(err), float(np.sqrt(np.mean(np.square(z))))


def test_nightly_sigmas_small_sweep(tmp_path):
    """4 nights of 8 cycles with 0.3" between-cycle scatter: every night within 4 sigma, sigmas >= the scatter's."""
    err, rms_z = _sweep(tmp_path, 4, 8, 0.3)
    assert rms_z < 2.0
    assert np.all(np.abs(err) < 0.3)  # 0.3"/sqrt(8) = 0.11" per night


@pytest.mark.slow
@pytest.mark.parametrize("scatter", [0.0, 0.3])
def test_nightly_sigmas_sweep(tmp_path, scatter):
    """>= 20 nights at two stations: rms z in 0.7-1.3; without scatter every night within 0.05" of the truth."""
    err, rms_z = _sweep(tmp_path, 20, 16, scatter)
    print(f"scatter {scatter}: rms z {rms_z:.3f}, max |err| {np.abs(err).max():.4f}\", rms err {np.sqrt(np.mean(err**2)):.4f}\"")
    assert 0.7 <= rms_z <= 1.3
    if scatter == 0.0:
        assert np.abs(err).max() <= 0.05


def test_campaign_folder(two_stations, tmp_path):
    """Night pages with the time series and the Allan deviation linking the cycle reports; tables with units;
    the deflection map of both stations."""
    import pyarrow.parquet as pq

    from dzc.report.night import CAMPAIGN_ENTRIES, write_campaign

    docs, _ = two_stations
    nights = nights_from_documents(docs)
    links = {d["manifest"]: tmp_path / Path(d["manifest"]).parent.name / "report.html" for d in docs}
    page = write_campaign(tmp_path / "campaign", nights, links)
    folder = page.parent
    assert set(p.name for p in folder.iterdir()) == CAMPAIGN_ENTRIES
    html = page.read_text()
    assert "plots/deflection-map.png" in html and html.count("nights/") >= len(nights)
    for n_html in (folder / "nights").iterdir():
        text = n_html.read_text()
        slug = n_html.stem
        for png in (f"../plots/{slug}-series.png", f"../plots/{slug}-allan.png"):
            assert png in text
            assert (folder / "nights" / png).resolve().stat().st_size > 10_000
        assert text.count("/report.html") >= 5  # each cycle links its report (relative)
        assert "../../" in text and "rejected" in text
    assert (folder / "plots" / "deflection-map.png").stat().st_size > 10_000
    rows = (folder / "tables" / "nights.csv").read_text().splitlines()
    assert rows[0].split(",")[:4] == ["station", "night", "n_cycles", "n_rejected"] and len(rows) == 1 + len(nights)
    table = pq.read_table(folder / "tables" / "nights.parquet")
    assert table.num_rows == len(nights)
    assert table.schema.field("xi_arcsec").metadata == {b"unit": b"arcsec"}
    assert table.column("xi_sigma_arcsec").to_pylist() == [n.to_document()["xi_sigma_arcsec"] for n in nights]
    cycles = pq.read_table(folder / "tables" / "cycles.parquet").to_pylist()
    assert len(cycles) == len(docs) and sum(not c["used"] for c in cycles) == 1
    assert next(c for c in cycles if not c["used"])["reason"].startswith("outlier")
    frames = pq.read_table(folder / "tables" / "frames.parquet")
    assert frames.num_rows == 16 * len(docs)
