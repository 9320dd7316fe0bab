"""A command imports what it uses: ``dzc solve`` of star lists loads no plotting, no FITS, no Dask, and no
IERS text parser (Earth orientation comes from dzc's binary cache)."""

import json
import subprocess
import sys
from pathlib import Path

import dzc
from dzc import eop

DEMO = Path(dzc.__file__).parent / "data" / "demo-cycle"

_RUN = """
import json, sys
from dzc.cli import main
try:
    code = main(sys.argv[1:])
except SystemExit as exc:  # --help
    code = exc.code
print(json.dumps({"code": code, "modules": sorted(sys.modules)}))
"""

NOT_FOR_STAR_LISTS = ("matplotlib", "astropy.io.fits", "astropy.utils.iers", "astropy.time", "dask", "distributed", "jsonschema",
                      "scipy")


def _modules_after(*argv) -> tuple[int, list[str]]:
    out = subprocess.run([sys.executable, "-c", _RUN, *argv], capture_output=True, text=True, check=True)
    doc = json.loads(out.stdout.strip().splitlines()[-1])
    return doc["code"], doc["modules"]


def test_solving_star_lists_imports_no_matplotlib_fits_dask_or_iers_parser():
    eop.load_earth_orientation()  # the cache the subprocess reads (built here on a first run)
    code, modules = _modules_after("solve", str(DEMO), "--quiet")
    assert code == 0
    loaded = [m for m in modules if any(m == p or m.startswith(p + ".") for p in NOT_FOR_STAR_LISTS)]
    assert loaded == []
    assert "dzc.eop" in modules and "erfa" in modules


def test_solving_fits_frames_imports_no_scipy(tmp_path):
    """The detector, the catalog's cone search, the identification and the positioning of a cycle
    without a fitted lens do without scipy (its import is ~0.3 s of a ~1 s FITS cycle)."""
    from dzc.simulate import CycleSpec, simulate_cycle
    from dzc.simulate.images import ImageSpec, write_images

    sim = simulate_cycle(CycleSpec(n_frames=4, rotations_deg=(0.0, 90.0, 180.0, 270.0), seed=5))
    manifest = write_images(sim, tmp_path, ImageSpec(seed=5))
    eop.load_earth_orientation()
    code, modules = _modules_after("solve", str(manifest), "--quiet")
    assert code in (0, 3)
    assert [m for m in modules if m == "scipy" or m.startswith("scipy.")] == []
    assert "dzc.detection.detect" in modules and "dzc.identification.solve" in modules


def test_the_help_imports_no_astropy():
    code, modules = _modules_after("--help")
    assert [m for m in modules if m == "astropy" or m.startswith(("astropy.", "matplotlib"))] == []


# --------------------------------------------------------------------------- the manifest check without jsonschema
def _mutations(doc):
    """Every value of ``doc`` replaced by each of a set of values, every key deleted, an unknown key added."""
    import copy

    values = [None, True, False, 0, 1, -1, 1.0, 2.5, -1e9, 1e9, 10**400, float("nan"), "", "x", "2025-01-01", [], [1, 2],
              [1.0, 2.0, 3.0], {}, {"k1": 0.1}]

    def paths(node, prefix=()):
        items = node.items() if isinstance(node, dict) else enumerate(node) if isinstance(node, list) else ()
        for key, child in items:
            yield (*prefix, key), child
            yield from paths(child, (*prefix, key))

    def at(root, path):
        for key in path[:-1]:
            root = root[key]
        return root

    for path, child in list(paths(doc)):
        for value in values:
            out = copy.deepcopy(doc)
            at(out, path)[path[-1]] = value
            yield out
        out = copy.deepcopy(doc)
        del at(out, path)[path[-1]]
        yield out
        if isinstance(child, dict):
            out = copy.deepcopy(doc)
            at(out, path)[path[-1]]["unknown_key"] = 1
            yield out


def test_the_fast_manifest_check_never_passes_what_jsonschema_rejects():
    from dzc.io.schema import _validator, manifest_schema
    from dzc.io.schema_fast import verdict

    doc = json.loads((DEMO / "manifest.json").read_text())
    doc["frames"] = doc["frames"][:2]
    doc["camera"]["distortion"] = {"k1": 1e-9}
    schema, validator = manifest_schema(), _validator()
    assert verdict(schema, doc) is True and not list(validator.iter_errors(doc))
    n = proven = 0
    for mutated in _mutations(doc):
        n += 1
        if verdict(schema, mutated) is True:
            proven += 1
            assert not list(validator.iter_errors(mutated)), mutated
    assert n > 500 and proven > 20  # the shortcut is taken for valid variants, and only for them
