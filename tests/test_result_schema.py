"""The result format (issue 11): result.json, station.json and ``--json`` validate against the shipped
JSON Schema, carry ``format_version``, and docs/outputs.md describes every key."""

import csv
import json
import shutil
from pathlib import Path

import jsonschema
import numpy as np
import pytest

import dzc
from dzc.cli import main
from dzc.io.results import FORMAT_VERSION, result_schema, validate_result

DEMO = Path(dzc.__file__).parent / "data" / "demo-cycle"
DOCS = Path(__file__).resolve().parents[1] / "docs"


@pytest.fixture(scope="module")
def out(tmp_path_factory):
    folder = tmp_path_factory.mktemp("out") / "result"
    assert main(["solve", str(DEMO / "manifest.json"), "--out", str(folder), "--no-report", "--quiet"]) == 0
    return folder


def test_the_schema_is_a_valid_draft_2020_12_schema():
    jsonschema.Draft202012Validator.check_schema(result_schema())


def test_result_and_station_files_validate(out):
    doc = json.loads((out / "result.json").read_text())
    station = json.loads((out / "station.json").read_text())
    validate_result(doc)
    validate_result(station)
    assert doc["format_version"] == station["format_version"] == FORMAT_VERSION
    assert doc["station"]["status"] == "ok" and len(doc["frames"]) == 16


def test_every_csv_says_its_units_and_ids(out):
    for path in sorted((out / "frames").glob("*.csv")):
        rows = list(csv.DictReader(path.open()))
        assert list(rows[0]) == ["position", "x_px", "y_px", "flux", "hip", "mag", "method", "residual_px",
                                 "ra_deg", "dec_deg"]
        assert any(r["hip"] for r in rows)


def _copy_demo(tmp_path: Path) -> Path:
    folder = tmp_path / "cycle"
    shutil.copytree(DEMO, folder)
    return folder


def test_failed_frames_failed_stations_and_several_cycles_validate(tmp_path, capsys):
    folder = _copy_demo(tmp_path)
    rng = np.random.default_rng(5)  # one frame of random points: it fails with a reason
    (folder / "frame_04.csv").write_text("x,y,flux\n" + "\n".join(
        f"{x:.3f},{y:.3f},{f:.1f}" for (x, y), f in zip(rng.uniform(0, 4095, (30, 2)), rng.uniform(1e3, 1e5, 30))))
    manifest = json.loads((folder / "manifest.json").read_text())
    single = dict(manifest, frames=manifest["frames"][:1])  # one frame: no station
    (folder / "one-frame.json").write_text(json.dumps(single))
    main(["solve", str(folder / "manifest.json"), str(folder / "one-frame.json"), "--json", "--quiet"])
    several = json.loads(capsys.readouterr().out)
    validate_result(several)
    one, other = several["cycles"]
    assert [f["status"] for f in one["frames"]].count("failed") == 1
    assert next(f for f in one["frames"] if f["position"] == 4)["reason"]
    assert other["station"]["status"] == "failed" and other["station"]["reason"]
    validate_result(other["station"])


@pytest.mark.parametrize("break_it", [
    lambda d: d.pop("format_version"),
    lambda d: d.update(format_version="2.0"),
    lambda d: d["station"].update(sigma_north_arcsec=0.1),  # the duplicate sigma of the old format
    lambda d: d["station"]["frames"][0].update(corr=0.0),
    lambda d: d["station"]["frames"][0].update(rotation_deg=0.0),
    lambda d: d["frames"][0]["stars"][0].update(method="guessed"),
    lambda d: d["frames"][0].pop("stars"),
    lambda d: d["station"].pop("xi_arcsec"),
])
def test_the_schema_rejects_what_format_1_does_not_allow(out, break_it):
    doc = json.loads((out / "result.json").read_text())
    break_it(doc)
    with pytest.raises(jsonschema.ValidationError):
        validate_result(doc)


def _property_names(node, found=None) -> set[str]:
    found = set() if found is None else found
    if isinstance(node, dict):
        for key, value in (node.get("properties") or {}).items():
            found.add(key)
            _property_names(value, found)
        for key, value in node.items():
            if key != "properties":
                _property_names(value, found)
    elif isinstance(node, list):
        for value in node:
            _property_names(value, found)
    return found


def test_docs_outputs_md_describes_every_key_of_the_schema():
    text = (DOCS / "outputs.md").read_text()
    missing = sorted(k for k in _property_names(result_schema()) if f"`{k}`" not in text)
    assert missing == []
    for name in ("result.json", "station.json", "frames/frame_NN.csv", "wcs/frame_NN.wcs", "report.html", "plots/"):
        assert name in text


def test_dzc_report_refuses_a_newer_major_format_and_reads_this_one(out, tmp_path, capsys):
    folder = tmp_path / "copy"
    shutil.copytree(out, folder)
    assert main(["report", str(folder)]) == 0
    assert (folder / "report.html").is_file()
    doc = json.loads((folder / "result.json").read_text())
    doc["format_version"] = "2.0"
    (folder / "result.json").write_text(json.dumps(doc))
    assert main(["report", str(folder)]) == 2
    assert "format_version" in capsys.readouterr().err
