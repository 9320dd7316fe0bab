"""The public API: ``dzc.solve`` -> ``Solution`` (issue 11).

Checked against the simulation's own truth (``truth.json``: the catalog id of every detection), the
command line's JSON (the same document), and geometry the code under test does not compute (the
zenith from the sidereal time).
"""

import json
import math
import subprocess
import sys
from pathlib import Path

import erfa
import numpy as np
import pytest

import dzc
from dzc.cli import main

DEMO = Path(dzc.__file__).parent / "data" / "demo-cycle"
MANIFEST = DEMO / "manifest.json"
TRUTH = json.loads((DEMO / "truth.json").read_text())


def _untimed(doc):
    """The document without the wall-clock figures (``*_ms``), which differ between two runs."""
    if isinstance(doc, dict):
        return {k: _untimed(v) for k, v in doc.items() if not k.endswith("_ms")}
    if isinstance(doc, list):
        return [_untimed(v) for v in doc]
    return doc


@pytest.fixture(scope="module")
def sol():
    return dzc.solve(MANIFEST)


def test_import_is_light_and_solve_draws_nothing():
    code = ("import sys, dzc; heavy = [m for m in ('numpy', 'astropy', 'scipy', 'matplotlib') if m in sys.modules]; "
            "print(heavy, dzc.__version__); dzc.solve; sol = dzc.solve(sys.argv[1]); "
            "print('matplotlib' in sys.modules, sol.station.quality)")
    out = subprocess.run([sys.executable, "-c", code, str(MANIFEST)], capture_output=True, text=True, check=True)
    first, second = out.stdout.splitlines()
    assert first == "[] 0.1.0"
    assert second == "False ok"


def test_version_matches_the_package_metadata():
    from importlib.metadata import version

    assert dzc.__version__ == version("dzc")


def test_to_dict_is_the_cli_json(sol, capsys):
    assert main(["solve", str(MANIFEST), "--json", "--quiet"]) == 0
    cli = json.loads(capsys.readouterr().out)
    assert _untimed(sol.to_dict()) == _untimed(cli)
    assert sol.to_dict()["manifest"] == str(MANIFEST)


def test_identified_ids_are_the_simulated_stars(sol):
    n_right = n_wrong = n_truth = 0
    for frame, truth in zip(sol.frames, TRUTH["frames"]):
        assert frame.position == truth["position"]
        ids = np.asarray(frame.stars["id"])
        true = np.array([t or 0 for t in truth["ids"]])
        got = ids != 0
        n_right += int((ids[got] == true[got]).sum())
        n_wrong += int((ids[got] != true[got]).sum())
        n_truth += int((true != 0).sum())
    assert n_wrong == 0
    assert n_right >= 0.9 * n_truth


def test_stars_table_has_units_and_catalog_places(sol):
    frame = sol.frames[0]
    t = frame.stars
    assert t.colnames[:8] == ["x", "y", "flux", "id", "method", "residual_px", "ra_deg", "dec_deg"]
    assert str(t["x"].unit) == "pix" and str(t["ra_deg"].unit) == "deg"
    got = np.asarray(t["id"]) != 0
    assert got.sum() == frame.n_identified > 10
    assert np.isnan(np.asarray(t["ra_deg"])[~got]).all()
    assert set(np.asarray(t["method"])[got]) <= {"anchor", "common", "new", "independent"}
    # every identified star lies within the field about the frame's zenith (dec = latitude, ra = local
    # sidereal time), the catalog epoch's places against the date's zenith: precession < 0.5 deg
    site = TRUTH["station"]
    utc1, utc2 = erfa.dtf2d("UTC", *[int(v) for v in frame.time_utc[:10].split("-")],
                            int(frame.time_utc[11:13]), int(frame.time_utc[14:16]), float(frame.time_utc[17:]))
    lst = erfa.gmst06(utc1, utc2, utc1, utc2) + math.radians(site["lon_deg"])
    ra, dec = np.radians(np.asarray(t["ra_deg"])[got]), np.radians(np.asarray(t["dec_deg"])[got])
    sep = np.degrees(np.arccos(np.clip(np.sin(dec) * math.sin(math.radians(site["lat_deg"])) + np.cos(dec)
                                       * math.cos(math.radians(site["lat_deg"])) * np.cos(ra - lst), -1, 1)))
    cam = TRUTH["spec"]
    half_diag_deg = math.degrees(math.hypot(cam["width_px"], cam["height_px"]) / 2 * cam["pixel_size_um"] * 1e-3
                                 / cam["focal_length_mm"])
    assert sep.max() < half_diag_deg + 0.5


def test_station_is_the_simulated_one(sol):
    st = sol.station
    assert st.status == "ok" and st.quality == "ok" and st.warnings == ()
    xi, eta = TRUTH["deflection_arcsec"]
    assert abs(st.xi_arcsec - xi) < 5 * st.xi_sigma_arcsec + 0.05
    assert abs(st.eta_arcsec - eta) < 5 * st.eta_sigma_arcsec + 0.05
    for name in ("lat_deg", "lon_deg", "lat_sigma_arcsec", "lon_sigma_arcsec", "xi_arcsec", "eta_arcsec",
                 "xi_sigma_arcsec", "eta_sigma_arcsec"):
        assert math.isfinite(getattr(st, name)), name
    assert [f.positioning.status for f in sol.frames] == ["used"] * 16


def test_reprs_fit_on_a_screen(sol):
    text = repr(sol)
    assert len(text.splitlines()) <= 25 and max(len(line) for line in text.splitlines()) <= 160
    assert "16/16 frames identified" in text and "quality ok" in text
    assert len(repr(sol.station)) < 400 and len(repr(sol.frames[0])) < 200
    assert len(repr(sol.station.frames[0])) < 200
    # the lower layers' objects too (a cycle's repr was 230 kB)
    for obj in (sol.cycle, sol.result, sol.cycle.frames[0], sol.result.frames[0]):
        assert len(repr(obj)) < 200, type(obj)
    assert str(sol) == text


def test_dict_manifest_with_base_dir_and_loaded_manifest(sol):
    from dzc.io.manifest import load_manifest

    doc = json.loads(MANIFEST.read_text())
    from_dict = dzc.solve(doc, base_dir=DEMO)
    from_loaded = dzc.solve(load_manifest(MANIFEST))
    want = _untimed(sol.to_dict())
    for other in (from_dict, from_loaded):
        got = _untimed(other.to_dict())
        assert got.pop("manifest") and want.get("manifest")
        assert got == {k: v for k, v in want.items() if k != "manifest"}
    with pytest.raises(dzc.InputError, match="frames-that-are-not-there/frame_01.csv"):  # relative to base_dir
        dzc.solve(doc, base_dir=DEMO / "frames-that-are-not-there")
    with pytest.raises(TypeError):
        dzc.solve(MANIFEST, base_dir=DEMO)


def test_the_catalog_is_passed_in_not_loaded_by_name(sol, monkeypatch):
    import dzc.cycle
    import dzc.positioning.solve
    from dzc.catalog import load_catalog

    catalog = load_catalog("hip2")

    def refuse(name="hip2"):
        raise AssertionError("the core loaded a catalog by name")

    monkeypatch.setattr(dzc.cycle, "load_catalog", refuse)
    monkeypatch.setattr(dzc.positioning.solve, "load_catalog", refuse)
    again = dzc.solve(MANIFEST, catalog=catalog)
    assert again.catalog is catalog
    assert [list(f.stars["id"]) for f in again.frames] == [list(f.stars["id"]) for f in sol.frames]


def test_catalog_id_lookup_against_a_dictionary():
    from dzc.catalog import load_catalog

    cat = load_catalog("hip2")
    ids = np.asarray(cat.stars["id"])
    rng = np.random.default_rng(3)
    pick = rng.choice(len(ids), 500, replace=False)
    wanted = np.concatenate([ids[pick], [0, -5, ids.max() + 1]])
    row_of = {int(i): k for k, i in enumerate(ids)}
    expect = [row_of.get(int(i), -1) for i in wanted]
    assert cat.index_of_id(wanted).tolist() == expect


def test_errors_form_one_hierarchy():
    from dzc.astrometry import TimeError
    from dzc.camera import CameraError
    from dzc.catalog import CatalogError
    from dzc.io.errors import InputError, OutputError
    from dzc.io.fits import FitsError

    for cls in (InputError, CatalogError, OutputError, TimeError, CameraError, FitsError, dzc.SolveError):
        assert issubclass(cls, dzc.DzcError), cls
    assert InputError is dzc.InputError and CatalogError is dzc.CatalogError
    assert not issubclass(dzc.SolveError, ValueError)
    with pytest.raises(dzc.CatalogError):
        dzc.solve(MANIFEST, catalog="tycho")


@pytest.mark.parametrize("where", ["dzc.cycle.solve_cycle", "dzc.positioning.position_cycle"])
def test_an_internal_failure_is_not_called_bad_input(where, monkeypatch, capsys):
    import importlib

    module_name, name = where.rsplit(".", 1)

    def broken(*args, **kwargs):
        raise np.linalg.LinAlgError("Singular matrix")  # a ValueError

    monkeypatch.setattr(importlib.import_module(module_name), name, broken)
    with pytest.raises(dzc.SolveError, match="LinAlgError: Singular matrix"):
        dzc.solve(MANIFEST)
    assert main(["solve", str(MANIFEST), "--quiet"]) == 4
    err = capsys.readouterr().err
    assert "internal error" in err and "not of the input" in err and "Singular matrix" in err


def test_bad_input_is_still_exit_2(tmp_path, capsys):
    doc = json.loads(MANIFEST.read_text())
    doc["site"]["lat_deg"] = 95.0
    bad = tmp_path / "manifest.json"
    bad.write_text(json.dumps(doc))
    with pytest.raises(dzc.InputError, match="site.lat_deg"):
        dzc.solve(bad)
    assert main(["solve", str(bad), "--quiet"]) == 2
    assert "internal" not in capsys.readouterr().err


def test_astropy_settings_are_left_as_the_caller_set_them():
    from astropy.utils import iers

    from dzc.astrometry import instant_from_iso

    with iers.conf.set_temp("auto_download", True), iers.conf.set_temp("auto_max_age", 30.0):
        inst = instant_from_iso("2024-03-01T01:02:03.456789")  # a time no other test asks for (lru_cache)
        assert iers.conf.auto_download is True and iers.conf.auto_max_age == 30.0
    assert math.isfinite(inst.dut1_s) and abs(inst.dut1_s) < 0.9


def test_no_module_level_caches_of_catalog_ids():
    import dzc.positioning.frames as frames
    import dzc.positioning.solve as psolve

    for module in (frames, psolve):
        caches = [k for k, v in vars(module).items() if isinstance(v, dict) and k.isupper()]
        assert caches == [], (module.__name__, caches)


def test_the_cli_imports_nothing_private_from_the_core():
    import ast

    import dzc.cli

    tree = ast.parse(Path(dzc.cli.__file__).read_text())
    private = [f"{node.module}.{alias.name}" for node in ast.walk(tree) if isinstance(node, ast.ImportFrom)
               for alias in node.names if alias.name.startswith("_") and alias.name != "__future__"]
    private += [f"{node.value.id}.{node.attr}" for node in ast.walk(tree) if isinstance(node, ast.Attribute)
                and isinstance(node.value, ast.Name) and node.attr.startswith("_") and not node.attr.startswith("__")
                and node.value.id not in ("self", "args", "state", "exc", "sys", "os")]
    assert private == []


def test_solution_writes_the_folder_dzc_solve_out_writes(sol, tmp_path):
    from dzc.io.results import validate_result

    path = sol.write(tmp_path / "out", report=False)
    written = json.loads(path.read_text())
    validate_result(written)
    assert written == sol.to_dict()
    station = json.loads((tmp_path / "out" / "station.json").read_text())
    assert station.pop("format_version") == "1.0" and station == written["station"]
    assert sorted(p.name for p in (tmp_path / "out" / "frames").iterdir())[:2] == ["frame_01.csv", "frame_02.csv"]
