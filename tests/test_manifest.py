"""Cycle manifests: valid JSON/TOML load; every bad input is an InputError naming file and field."""

import copy
import json
import math

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from dzc.io.errors import InputError
from dzc.io.manifest import load_manifest
from dzc.units import DEG


def _doc(n_frames=3):
    return {
        "site": {"lat_deg": 34.25, "lon_deg": 108.95, "height_m": 420.0},
        "camera": {"focal_length_mm": 600.0, "pixel_size_um": 9.0, "width_px": 4096, "height_px": 4096,
                   "inclinometer_angle_deg": 15.0},
        "catalog": "hip2",
        "mag_limit": 10.5,
        "frames": [
            {"position": i + 1, "time_utc": f"2025-11-15T13:0{i}:00", "rotation_deg": 22.5 * i,
             "tilt_arcsec": [1.5, -2.0], "stars": f"frame_{i + 1:02d}.csv"}
            for i in range(n_frames)
        ],
        "anchors": [2, 1],
    }


def _write(tmp_path, doc, name="manifest.json"):
    path = tmp_path / name
    if isinstance(doc, (bytes, bytearray)):
        path.write_bytes(doc)
    elif isinstance(doc, str):
        path.write_text(doc, encoding="utf-8")
    else:
        path.write_text(json.dumps(doc), encoding="utf-8")
    return path


def _error(path):
    with pytest.raises(InputError) as err:
        load_manifest(path)
    msg = str(err.value)
    assert str(path) in msg, msg  # names the file
    assert "\n" not in msg, msg  # one line
    assert err.value.path == str(path)
    return err.value


# --------------------------------------------------------------------------- valid manifests
def test_valid_json_manifest(tmp_path):
    sub = tmp_path / "cycle"
    sub.mkdir()
    path = _write(sub, _doc())
    m = load_manifest(path)
    assert m.path == path
    assert m.site.lat_rad == pytest.approx(34.25 * DEG) and m.site.lon_rad == pytest.approx(108.95 * DEG)
    assert m.site.height_m == 420.0
    assert m.camera.focal_length_mm == 600.0 and m.camera.width_px == 4096 and m.camera.inclinometer_angle_deg == 15.0
    assert isinstance(m.camera.width_px, int)
    assert m.catalog == "hip2" and m.mag_limit == 10.5 and m.anchors == (2, 1)
    assert [f.position for f in m.frames] == [1, 2, 3]
    f = m.frames[1]
    assert f.time_utc == "2025-11-15T13:01:00" and f.rotation_deg == 22.5 and f.tilt_arcsec == (1.5, -2.0)
    # paths are relative to the manifest's folder
    assert f.stars_path == sub / "frame_02.csv" and f.image_path is None


def test_frames_sorted_by_position_and_defaults(tmp_path):
    doc = _doc()
    doc["frames"].reverse()
    del doc["anchors"], doc["mag_limit"], doc["catalog"], doc["site"]["height_m"]
    del doc["camera"]["inclinometer_angle_deg"]
    for fr in doc["frames"]:
        del fr["tilt_arcsec"]
    doc["tilt"] = "none"  # without it a frame without tilt is an error (test_manifest_schema.py)
    m = load_manifest(_write(tmp_path, doc))
    assert [f.position for f in m.frames] == [1, 2, 3]
    assert m.anchors is None and m.mag_limit is None and m.catalog == "hip2"
    assert m.site.height_m == 0.0 and m.camera.inclinometer_angle_deg == 0.0
    assert all(f.tilt_arcsec is None for f in m.frames)


def test_image_frames_and_principal_point(tmp_path):
    doc = _doc(2)
    doc["camera"]["principal_point_px"] = [2077.5, 2027]
    doc["frames"][0] = {"position": 1, "rotation_deg": 0.0, "tilt_arcsec": [0.5, 0.25], "image": "img/f1.fits",
                        "hdu": "SCI", "plane": 0}
    doc["catalog"] = "gaia-dr3"
    doc["anchors"] = [2]
    m = load_manifest(_write(tmp_path, doc))
    assert np.array_equal(m.camera.principal_px, [2077.5, 2027.0])
    f = m.frames[0]
    assert f.time_utc is None and f.image_path == tmp_path / "img" / "f1.fits" and f.stars_path is None
    assert f.image_hdu == "SCI" and f.image_plane == 0
    assert m.catalog == "gaia-dr3" and m.anchors == (2,)


def test_valid_toml_manifest(tmp_path):
    text = """
catalog = "hip2"
anchors = [9, 10]

[site]
lat_deg = -33.9
lon_deg = 18.4

[camera]
focal_length_mm = 600
pixel_size_um = 9.0
width_px = 640
height_px = 480

[[frames]]
position = 9
time_utc = "2025-11-15T13:00:00Z"
rotation_deg = 0
tilt_arcsec = [0, 0]
stars = "a.csv"

[[frames]]
position = 10
time_utc = 2025-11-15T21:00:50+08:00
rotation_deg = 22.5
tilt_arcsec = [0, 3]
stars = "b.csv"
"""
    path = _write(tmp_path, text, "cycle.toml")
    m = load_manifest(path)
    assert m.site.lat_rad == pytest.approx(-33.9 * DEG) and m.camera.center_px.tolist() == [319.5, 239.5]
    assert [f.position for f in m.frames] == [9, 10] and m.anchors == (9, 10)
    assert m.frames[0].stars_path == tmp_path / "a.csv"
    # a native TOML datetime with an offset is the same UTC instant
    assert m.frames[1].time_utc.startswith("2025-11-15T13:00:50")
    assert m.frames[1].tilt_arcsec == (0.0, 3.0)


def test_json_with_bom_loads(tmp_path):
    path = _write(tmp_path, b"\xef\xbb\xbf" + json.dumps(_doc()).encode())
    assert len(load_manifest(path).frames) == 3


def test_simulated_manifest_loads(tmp_path):
    from dzc.simulate import CycleSpec, simulate_cycle, write_cycle

    path = write_cycle(simulate_cycle(CycleSpec(seed=2)), tmp_path / "sim")
    m = load_manifest(path)
    assert len(m.frames) == 16 and all(f.stars_path.exists() for f in m.frames)


# --------------------------------------------------------------------------- bad input
def _mutated(tmp_path, mutate, name="manifest.json"):
    doc = _doc()
    mutate(doc)
    return _write(tmp_path, doc, name)


def test_missing_file(tmp_path):
    err = _error(tmp_path / "nope.json")
    assert "not found" in str(err)


def test_directory_instead_of_file(tmp_path):
    d = tmp_path / "dir.json"
    d.mkdir()
    _error(d)


@pytest.mark.parametrize("text", ['{"site": ', "", "not json at all", '{"a": 1,}', "\x00\x01", '{"a": NaN'])
def test_invalid_json(tmp_path, text):
    err = _error(_write(tmp_path, text))
    assert "JSON" in str(err)


def test_invalid_utf8(tmp_path):
    _error(_write(tmp_path, b'{"site": "\xff\xfe"}'))


def test_invalid_toml(tmp_path):
    err = _error(_write(tmp_path, "site = [\n", "m.toml"))
    assert "TOML" in str(err)


@pytest.mark.parametrize("top", [[], [1, 2], "a string", 3.5, None])
def test_top_level_not_an_object(tmp_path, top):
    err = _error(_write(tmp_path, top))
    assert "object" in str(err)


def test_deeply_nested_json(tmp_path):
    _error(_write(tmp_path, "[" * 100_000 + "]" * 100_000))


def test_huge_integer_literal(tmp_path):
    _error(_write(tmp_path, '{"site": {"lat_deg": ' + "9" * 5000 + "}}"))


# (mutation, field named in the message)
BAD_FIELDS = {
    "missing site": (lambda d: d.pop("site"), "site"),
    "site not an object": (lambda d: d.update(site=[34.0, 108.0]), "site"),
    "missing lat": (lambda d: d["site"].pop("lat_deg"), "site.lat_deg"),
    "missing lon": (lambda d: d["site"].pop("lon_deg"), "site.lon_deg"),
    "lat 95": (lambda d: d["site"].update(lat_deg=95), "site.lat_deg"),
    "lat -90": (lambda d: d["site"].update(lat_deg=-90.0), "site.lat_deg"),
    "lat NaN": (lambda d: d["site"].update(lat_deg=float("nan")), "site.lat_deg"),
    "lat Infinity": (lambda d: d["site"].update(lat_deg=float("inf")), "site.lat_deg"),
    "lat string": (lambda d: d["site"].update(lat_deg="34.25"), "site.lat_deg"),
    "lat bool": (lambda d: d["site"].update(lat_deg=True), "site.lat_deg"),
    "lat null": (lambda d: d["site"].update(lat_deg=None), "site.lat_deg"),
    "lat huge int": (lambda d: d["site"].update(lat_deg=10**400), "site.lat_deg"),
    "lon 400": (lambda d: d["site"].update(lon_deg=400.0), "site.lon_deg"),
    "height 1e6": (lambda d: d["site"].update(height_m=1e6), "site.height_m"),
    "missing camera": (lambda d: d.pop("camera"), "camera"),
    "focal 0": (lambda d: d["camera"].update(focal_length_mm=0), "focal_length_mm"),
    "focal negative": (lambda d: d["camera"].update(focal_length_mm=-600.0), "focal_length_mm"),
    "focal string": (lambda d: d["camera"].update(focal_length_mm="600"), "camera.focal_length_mm"),
    "pixel NaN": (lambda d: d["camera"].update(pixel_size_um=float("nan")), "camera.pixel_size_um"),
    "width 3.5": (lambda d: d["camera"].update(width_px=3.5), "camera.width_px"),
    "width 640.5": (lambda d: d["camera"].update(width_px=640.5), "camera.width_px"),
    "width 0": (lambda d: d["camera"].update(width_px=0), "width_px"),
    "missing height_px": (lambda d: d["camera"].pop("height_px"), "camera.height_px"),
    "principal point one number": (lambda d: d["camera"].update(principal_point_px=[1.0]), "principal_point_px"),
    "principal point strings": (lambda d: d["camera"].update(principal_point_px=["1", "2"]), "principal_point_px"),
    "principal point NaN": (lambda d: d["camera"].update(principal_point_px=[float("nan"), 2]), "principal_point_px"),
    "principal point huge": (lambda d: d["camera"].update(principal_point_px=[10**400, 2]), "principal_point_px"),
    "inclinometer angle string": (lambda d: d["camera"].update(inclinometer_angle_deg="x"), "inclinometer_angle_deg"),
    "unknown catalog": (lambda d: d.update(catalog="tycho2"), "catalog"),
    "catalog list": (lambda d: d.update(catalog=["hip2"]), "catalog"),
    "mag_limit string": (lambda d: d.update(mag_limit="bright"), "mag_limit"),
    "missing frames": (lambda d: d.pop("frames"), "frames"),
    "empty frames": (lambda d: d.update(frames=[]), "frames"),
    "frames object": (lambda d: d.update(frames={"1": {}}), "frames"),
    "frame not an object": (lambda d: d["frames"].append(7), "frames[3]"),
    "missing position": (lambda d: d["frames"][1].pop("position"), "frames[1].position"),
    "position float": (lambda d: d["frames"][1].update(position=2.0), "frames[1].position"),
    "position bool": (lambda d: d["frames"][1].update(position=True), "frames[1].position"),
    "duplicate position": (lambda d: d["frames"][2].update(position=1), "frames[2].position"),
    "bad time_utc": (lambda d: d["frames"][0].update(time_utc="yesterday"), "frames[0].time_utc"),
    "time_utc month 13": (lambda d: d["frames"][0].update(time_utc="2025-13-01T00:00:00"), "frames[0].time_utc"),
    "time_utc number": (lambda d: d["frames"][0].update(time_utc=20251115), "frames[0].time_utc"),
    "missing time_utc for a star list": (lambda d: d["frames"][0].pop("time_utc"), "frames[0].time_utc"),
    "missing rotation": (lambda d: d["frames"][0].pop("rotation_deg"), "frames[0].rotation_deg"),
    "rotation NaN": (lambda d: d["frames"][0].update(rotation_deg=float("nan")), "frames[0].rotation_deg"),
    "tilt not a pair": (lambda d: d["frames"][0].update(tilt_arcsec=[1.0]), "frames[0].tilt_arcsec"),
    "tilt scalar": (lambda d: d["frames"][0].update(tilt_arcsec=1.0), "frames[0].tilt_arcsec"),
    "tilt triple": (lambda d: d["frames"][0].update(tilt_arcsec=[1, 2, 3]), "frames[0].tilt_arcsec"),
    "tilt string": (lambda d: d["frames"][0].update(tilt_arcsec=["1", 2]), "frames[0].tilt_arcsec"),
    "tilt NaN": (lambda d: d["frames"][0].update(tilt_arcsec=[float("nan"), 2]), "frames[0].tilt_arcsec"),
    "tilt huge int": (lambda d: d["frames"][0].update(tilt_arcsec=[10**400, 2]), "frames[0].tilt_arcsec"),
    "tilt 2 deg": (lambda d: d["frames"][0].update(tilt_arcsec=[7200, 0]), "frames[0].tilt_arcsec"),
    "no stars and no image": (lambda d: d["frames"][0].pop("stars"), "frames[0]"),
    "stars not a string": (lambda d: d["frames"][0].update(stars=["a.csv"]), "frames[0].stars"),
    "stars empty string": (lambda d: d["frames"][0].update(stars=""), "frames[0].stars"),
    "stars with NUL": (lambda d: d["frames"][0].update(stars="a\x00.csv"), "frames[0].stars"),
    "image not a string": (lambda d: d["frames"][0].update(image=3), "frames[0].image"),
    "plane string": (lambda d: d["frames"][0].update(image="a.fits", plane="0"), "frames[0].plane"),
    "hdu object": (lambda d: d["frames"][0].update(image="a.fits", hdu={"x": 1}), "frames[0].hdu"),
    "anchors naming a missing position": (lambda d: d.update(anchors=[1, 99]), "anchors"),
    "anchors empty": (lambda d: d.update(anchors=[]), "anchors"),
    "anchors three": (lambda d: d.update(anchors=[1, 2, 3]), "anchors"),
    "anchors strings": (lambda d: d.update(anchors=["1"]), "anchors"),
    "anchors int": (lambda d: d.update(anchors=1), "anchors"),
}


@pytest.mark.parametrize("case", sorted(BAD_FIELDS))
def test_bad_field_names_file_and_field(tmp_path, case):
    mutate, field = BAD_FIELDS[case]
    err = _error(_mutated(tmp_path, mutate))
    assert field in str(err), str(err)
    assert err.field is not None


def test_nan_json_literal(tmp_path):
    text = json.dumps(_doc()).replace('"lat_deg": 34.25', '"lat_deg": NaN')
    assert "NaN" in text
    err = _error(_write(tmp_path, text))
    assert err.field == "site.lat_deg" and "finite" in str(err)
    text = json.dumps(_doc()).replace('"rotation_deg": 0.0', '"rotation_deg": -Infinity')
    err = _error(_write(tmp_path, text))
    assert err.field == "frames[0].rotation_deg"


def test_messages_read_well(tmp_path):
    err = _error(_mutated(tmp_path, lambda d: d["site"].update(lat_deg=95)))
    assert str(err) == f"{tmp_path / 'manifest.json'}: site.lat_deg: 95.0 is outside (-90, 90)"
    err = _error(_mutated(tmp_path, lambda d: d["camera"].update(focal_length_mm=0)))
    assert "focal_length_mm" in str(err) and "0" in str(err)
    err = _error(_mutated(tmp_path, lambda d: d.update(catalog="tycho2")))
    assert "'tycho2'" in str(err) and "hip2" in str(err)
    err = _error(_mutated(tmp_path, lambda d: d["frames"][0].update(time_utc="yesterday")))
    assert "'yesterday'" in str(err)


def test_toml_bad_values(tmp_path):
    base = """
[site]
lat_deg = {lat}
lon_deg = 10
[camera]
focal_length_mm = 600
pixel_size_um = 9
width_px = 640
height_px = 480
[[frames]]
position = 1
time_utc = {time}
rotation_deg = 0
stars = "a.csv"
"""
    err = _error(_write(tmp_path, base.format(lat="nan", time='"2025-01-01T00:00:00"'), "a.toml"))
    assert err.field == "site.lat_deg"
    err = _error(_write(tmp_path, base.format(lat="95", time='"2025-01-01T00:00:00"'), "b.toml"))
    assert err.field == "site.lat_deg"
    err = _error(_write(tmp_path, base.format(lat="10", time="2025-01-01"), "c.toml"))  # a TOML date, no time
    assert err.field == "frames[0].time_utc"
    err = _error(_write(tmp_path, base.format(lat="1" + "0" * 5000, time='"x"'), "d.toml"))


# --------------------------------------------------------------------------- fuzzing
json_values = st.recursive(
    st.none() | st.booleans() | st.integers() | st.floats(allow_nan=True, allow_infinity=True) | st.text(max_size=12),
    lambda children: st.lists(children, max_size=4) | st.dictionaries(st.text(max_size=8), children, max_size=4),
    max_leaves=12,
)

KEYS = ["site", "camera", "frames", "catalog", "mag_limit", "anchors", "lat_deg", "lon_deg", "height_m",
        "focal_length_mm", "pixel_size_um", "width_px", "height_px", "principal_point_px",
        "inclinometer_angle_deg", "position", "time_utc", "rotation_deg", "tilt_arcsec", "stars", "image",
        "hdu", "plane"]


def _paths(obj, prefix=()):
    yield prefix
    if isinstance(obj, dict):
        for k, v in obj.items():
            yield from _paths(v, prefix + (k,))
    elif isinstance(obj, list):
        for i, v in enumerate(obj):
            yield from _paths(v, prefix + (i,))


@st.composite
def mutated_docs(draw):
    """A valid manifest with a few of its values replaced, removed or added at random."""
    doc = copy.deepcopy(_doc())
    for _ in range(draw(st.integers(1, 3))):
        paths = [p for p in _paths(doc) if p]
        if not paths:
            break
        where = draw(st.sampled_from(paths))
        parent = doc
        for k in where[:-1]:
            parent = parent[k]
        action = draw(st.sampled_from(["replace", "delete", "add"]))
        if action == "replace":
            parent[where[-1]] = draw(json_values)
        elif action == "delete":
            del parent[where[-1]]
        elif isinstance(parent, dict):
            parent[draw(st.sampled_from(KEYS))] = draw(json_values)
        else:
            parent.append(draw(json_values))
    return doc


_FUZZ = settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture,
                                                                          HealthCheck.too_slow])


def _load_or_input_error(path):
    try:
        load_manifest(path)
    except InputError as exc:
        assert "\n" not in str(exc) and str(path) in str(exc)


@_FUZZ
@given(doc=mutated_docs())
def test_fuzz_mutated_manifests(tmp_path, doc):
    text = json.dumps(doc, allow_nan=True)
    _load_or_input_error(_write(tmp_path, text))


@_FUZZ
@given(doc=json_values)
def test_fuzz_random_json(tmp_path, doc):
    _load_or_input_error(_write(tmp_path, json.dumps(doc, allow_nan=True)))


@_FUZZ
@given(data=st.binary(max_size=300) | st.text(max_size=300).map(lambda t: t.encode("utf-8")),
       suffix=st.sampled_from([".json", ".toml", ""]))
def test_fuzz_random_bytes(tmp_path, data, suffix):
    _load_or_input_error(_write(tmp_path, bytes(data), "m" + suffix))


@_FUZZ
@given(doc=mutated_docs())
def test_fuzz_mutated_manifests_as_toml(tmp_path, doc):
    """The same mutations written as TOML (through a tiny writer; values TOML cannot hold are dropped)."""
    text = _to_toml(doc)
    if text is None:
        return
    _load_or_input_error(_write(tmp_path, text, "m.toml"))


def _toml_value(v):
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        return "nan" if math.isnan(v) else ("inf" if v > 0 else "-inf") if math.isinf(v) else repr(v)
    if isinstance(v, str):
        return json.dumps(v)
    if isinstance(v, list) and all(not isinstance(x, dict) and x is not None for x in v):
        vals = [_toml_value(x) for x in v]
        return None if None in vals else "[" + ", ".join(vals) + "]"
    if isinstance(v, dict) and all(isinstance(k, str) for k in v) and all(x is not None for x in v.values()):
        vals = {json.dumps(k): _toml_value(x) for k, x in v.items()}
        return None if None in vals.values() else "{" + ", ".join(f"{k} = {x}" for k, x in vals.items()) + "}"
    return None


def _to_toml(doc):
    lines = []
    for k, v in doc.items():
        if isinstance(v, list) and v and all(isinstance(x, dict) for x in v):
            vals = [_toml_value(x) for x in v]
            if None in vals:
                return None
            lines.append(f"{json.dumps(k)} = [" + ", ".join(vals) + "]")
        else:
            val = _toml_value(v)
            if val is None:
                return None
            lines.append(f"{json.dumps(k)} = {val}")
    return "\n".join(lines) + "\n"
