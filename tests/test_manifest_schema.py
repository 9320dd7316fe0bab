"""The shipped manifest schema: unknown keys named with the closest known one, rules beyond the schema."""

import copy
import json

import jsonschema
import pytest
from hypothesis import given
from hypothesis import strategies as st

from dzc.io.errors import InputError
from dzc.io.manifest import load_manifest
from dzc.io.schema import manifest_schema
from dzc.simulate import CycleSpec, simulate_cycle

from test_manifest import _doc, _error, _write


def _load(tmp_path, doc, name="manifest.json"):
    return load_manifest(_write(tmp_path, doc, name))


def test_the_schema_is_a_valid_draft_2020_12_schema():
    jsonschema.Draft202012Validator.check_schema(manifest_schema())


def test_manifests_dzc_writes_validate_against_the_schema():
    validator = jsonschema.Draft202012Validator(manifest_schema())
    for spec in (CycleSpec(seed=3), CycleSpec(seed=4, write_tilts=False, anchors=(9,))):
        validator.validate(simulate_cycle(spec).manifest())
    import importlib.resources as res

    demo = json.loads(res.files("dzc").joinpath("data/demo-cycle/manifest.json").read_text())
    validator.validate(demo)
    validator.validate(_doc())


@pytest.mark.parametrize(
    "where, typo, meant",
    [
        (lambda d: d["frames"][1], "tilt_arcsecs", "tilt_arcsec"),
        (lambda d: d["frames"][0], "rotation", "rotation_deg"),
        (lambda d: d["site"], "lat", "lat_deg"),
        (lambda d: d["camera"], "focal_length", "focal_length_mm"),
        (lambda d: d, "anchor", "anchors"),
        (lambda d: d.setdefault("detection", {}), "threshold", "threshold_sigma"),
    ],
)
def test_an_unknown_key_is_named_with_the_closest_known_one(tmp_path, where, typo, meant):
    doc = _doc()
    where(doc)[typo] = 1
    err = _error(_write(tmp_path, doc))
    assert f"unknown key '{typo}'" in str(err) and f"did you mean '{meant}'" in str(err), str(err)


def test_a_typo_is_reported_before_the_missing_value_it_causes(tmp_path):
    doc = _doc()
    doc["frames"][2]["tilt_arcsecs"] = doc["frames"][2].pop("tilt_arcsec")
    err = _error(_write(tmp_path, doc))
    assert err.field == "frames[2].tilt_arcsecs" and "tilt_arcsec'" in str(err)


def test_unknown_keys_in_toml_too(tmp_path):
    text = """
catalog = "hip2"
[site]
lat_deg = 34.25
lon_deg = 108.95
[camera]
focal_length_mm = 600
pixel_size_um = 9
width_px = 4096
height_px = 4096
principle_point_px = [2047.5, 2047.5]
[[frames]]
position = 1
time_utc = 2025-11-15T13:00:00
rotation_deg = 0
tilt_arcsec = [0, 0]
stars = "a.csv"
"""
    err = _error(_write(tmp_path, text, "m.toml"))
    assert err.field == "camera.principle_point_px" and "did you mean 'principal_point_px'" in str(err)


_KNOWN = set(manifest_schema()["properties"])


@given(st.text(st.characters(codec="utf-8"), min_size=1, max_size=30).filter(lambda k: k not in _KNOWN))
def test_any_unknown_top_level_key_is_an_error_with_a_printable_excerpt(key):
    import tempfile
    from pathlib import Path

    doc = _doc()
    doc[key] = 0
    with tempfile.TemporaryDirectory() as tmp:
        with pytest.raises(InputError) as err:
            load_manifest(_write(Path(tmp), doc))
    msg = str(err.value)
    assert "unknown key" in msg and "\n" not in msg and msg.isprintable()


def test_the_principal_point_must_lie_on_the_sensor(tmp_path):
    doc = _doc()
    doc["camera"]["principal_point_px"] = [1e7, -1e7]
    err = _error(_write(tmp_path, doc))
    assert err.field == "camera.principal_point_px" and "off the 4096 x 4096 px sensor" in str(err)
    doc["camera"]["principal_point_px"] = [4095.5, -0.5]  # the outer edges of the corner pixel are on it
    assert _load(tmp_path, doc).camera.principal_point_px == (4095.5, -0.5)


def test_a_frame_given_twice_is_an_error(tmp_path):
    doc = _doc()
    doc["frames"][2]["stars"] = doc["frames"][0]["stars"]
    err = _error(_write(tmp_path, doc))
    assert err.field == "frames[2].stars" and "frame given twice" in str(err)


def test_two_frames_at_one_instant_point_at_a_stuck_clock(tmp_path):
    doc = _doc()
    for fd in doc["frames"]:
        fd["time_utc"] = "2025-11-15T13:00:00"
    err = _error(_write(tmp_path, doc))
    assert err.field == "frames[1].time_utc" and "stuck clock" in str(err)


def test_a_frame_without_tilt_is_an_error_unless_the_camera_has_no_inclinometer(tmp_path):
    doc = _doc()
    del doc["frames"][1]["tilt_arcsec"]
    err = _error(_write(tmp_path, doc))
    assert err.field == "frames[1].tilt_arcsec" and '"tilt": "none"' in str(err)
    for fd in doc["frames"]:
        fd.pop("tilt_arcsec", None)
    doc["tilt"] = "none"
    assert all(f.tilt_arcsec is None for f in _load(tmp_path, doc).frames)
    contradicting = copy.deepcopy(doc)
    contradicting["frames"][0]["tilt_arcsec"] = [1.0, 2.0]
    err = _error(_write(tmp_path, contradicting))
    assert err.field == "frames[0].tilt_arcsec"


def test_an_unknown_tilt_mode_is_an_error(tmp_path):
    doc = _doc()
    doc["tilt"] = "off"
    err = _error(_write(tmp_path, doc))
    assert err.field == "tilt"


def test_the_schema_knows_every_setting_the_code_takes():
    from dzc.detection.settings import DetectionSettings
    from dzc.positioning.quality import QualityLimits

    props = manifest_schema()["properties"]
    assert set(props["detection"]["properties"]) == set(DetectionSettings.field_names())
    assert set(props["quality"]["properties"]) == set(QualityLimits.__dataclass_fields__)


# --------------------------------------------------------------------------- the mistakes of issue 10, end to end
@pytest.fixture(scope="module")
def sim_cycle(tmp_path_factory):
    from dzc.simulate.cycle import write_cycle

    out = tmp_path_factory.mktemp("schema") / "cycle"
    write_cycle(simulate_cycle(CycleSpec(seed=5, tilt_max_arcsec=10.0)), out)
    return out


def _typo(d):
    d["frames"][3]["tilt_arcsecs"] = d["frames"][3].pop("tilt_arcsec")


def _duplicated(d):
    d["frames"].append({**d["frames"][0], "position": 99, "time_utc": "2025-11-15T13:20:00"})


@pytest.mark.parametrize("edit, first_line_words", [
    (_typo, ["frames[3].tilt_arcsecs", "unknown key", "did you mean 'tilt_arcsec'"]),
    (lambda d: d["frames"][7].pop("tilt_arcsec"), ["frames[7].tilt_arcsec", "missing", '"tilt": "none"']),
    (lambda d: d["camera"].update(principal_point_px=[1e7, -1e7]), ["camera.principal_point_px", "off the"]),
    (_duplicated, ["frames[16].stars", "frame given twice"]),
    (lambda d: d["site"].update(lat=34.0), ["site.lat", "did you mean 'lat_deg'"]),
])
def test_manifest_mistakes_on_a_simulated_cycle_exit_2_naming_the_cause(sim_cycle, capsys, edit, first_line_words):
    from dzc.cli import main

    doc = json.loads((sim_cycle / "manifest.json").read_text())
    edit(doc)
    path = sim_cycle / "mistake.json"
    path.write_text(json.dumps(doc))
    assert main(["solve", str(path), "--quiet"]) == 2
    out, err = capsys.readouterr()
    first = err.strip().splitlines()[0]
    assert str(path) in first and all(w in first for w in first_line_words), first
    assert out == ""
