"""User catalogs (issue 13): Gaia archive tables, generic CSV, Tycho-2, the store, cone search, manifest, CLI.

Authorities: the columns the test writes (values compared after the unit conversion written out
here), brute-force angular separations, the linear motion of a star over half a year, and
literal Tycho-2 lines in the CDS I/259 layout.
"""

from __future__ import annotations

import json

import numpy as np
import pytest

from deep_catalog import synthetic_gaia_table, write_gaia_table
from dzc.catalog import (
    NO_PARALLAX,
    NO_PM,
    CatalogError,
    import_catalog,
    known_catalog,
    list_catalogs,
    load_catalog,
    radec_to_unit,
)
from dzc.catalog.cells import CellGrid

MAS_RAD = np.deg2rad(1 / 3.6e6)


@pytest.fixture
def cache(tmp_path, monkeypatch):
    monkeypatch.setenv("DZC_CACHE_DIR", str(tmp_path / "cache"))
    load_catalog.cache_clear()
    yield tmp_path / "cache"
    load_catalog.cache_clear()


@pytest.fixture(scope="module")
def table():
    """A small synthetic Gaia field (no Hipparcos stars: no catalog load needed) with some nulls."""
    return synthetic_gaia_table(120.0, 45.0, 0.6, g_max=13.0, seed=2, no_pm_fraction=0.1, with_hipparcos=False)


def _by_id(cat):
    s = np.asarray(cat.stars)
    return s[np.argsort(s["id"])]


@pytest.mark.parametrize("fmt", ["csv", "ecsv", "fits", "votable"])
def test_gaia_archive_formats_give_the_written_stars(cache, tmp_path, table, fmt):
    path = write_gaia_table(tmp_path / f"field.{fmt}", fmt, table)
    res = import_catalog(path, f"f-{fmt}")
    cat = load_catalog(f"f-{fmt}")
    assert res.meta["n_stars"] == cat.size == len(table["ra"]) and cat.epoch_jyear == 2016.0
    s = _by_id(cat)
    order = np.argsort(table["source_id"])
    assert np.array_equal(s["id"], table["source_id"][order])
    assert np.allclose(s["ra_rad"], np.deg2rad(table["ra"][order]), rtol=0, atol=1e-15)
    assert np.allclose(s["dec_rad"], np.deg2rad(table["dec"][order]), rtol=0, atol=1e-15)
    nulls = np.isnan(table["pmra"][order])
    assert np.array_equal((s["flags"] & NO_PM) > 0, nulls) and np.array_equal((s["flags"] & NO_PARALLAX) > 0, nulls)
    assert np.all(s["pm_ra_cosdec_mas_yr"][nulls] == 0) and np.all(s["parallax_mas"][nulls] == 0)
    assert np.allclose(s["pm_dec_mas_yr"][~nulls], table["pmdec"][order][~nulls], rtol=1e-6)
    assert np.allclose(s["mag"], table["phot_g_mean_mag"][order], rtol=1e-6)
    assert res.meta["n_no_pm"] == nulls.sum() and cat.has_proper_motions


def test_chunked_import_equals_one_chunk_and_memory_maps(cache, tmp_path, table):
    path = write_gaia_table(tmp_path / "field.csv", "csv", table)
    import_catalog(path, "one")
    import_catalog(path, "many", chunk_rows=37)
    a, b = load_catalog("one"), load_catalog("many")
    assert np.array_equal(np.asarray(a.stars), np.asarray(b.stars))
    assert isinstance(a.stars, np.memmap) or isinstance(a.stars.base, np.memmap)
    assert a.index_of_id(b.stars["id"][[5, 3]]).tolist() == [5, 3]
    assert a.index_of_id(np.array([12345])).tolist() == [-1]
    import gzip

    (tmp_path / "field.csv.gz").write_bytes(gzip.compress(path.read_bytes()))
    import_catalog(tmp_path / "field.csv.gz", "gz", chunk_rows=100)
    assert np.array_equal(np.asarray(load_catalog("gz").stars), np.asarray(a.stars))


def _brute(cat, u, radius_rad):
    allu = radec_to_unit(np.asarray(cat.stars["ra_rad"]), np.asarray(cat.stars["dec_rad"]))
    return set(np.nonzero(np.linalg.norm(allu - u, axis=1) <= 2 * np.sin(radius_rad / 2))[0].tolist())


def test_cone_search_equals_brute_force_everywhere(cache, tmp_path):
    """Random stars over the whole sky (generic CSV): every cone, at the poles and across ra = 0."""
    rng = np.random.default_rng(4)
    n = 40_000
    ra, dec = rng.uniform(0, 360, n), np.rad2deg(np.arcsin(rng.uniform(-1, 1, n)))
    ra[:50], dec[:50] = rng.uniform(-1e-9, 1e-9, 50) % 360, 89.99 + rng.uniform(0, 0.01, 50)
    rows = "\n".join(f"{i},{a:.12f},{d:.12f},{m:.3f}" for i, (a, d, m) in enumerate(zip(ra, dec, rng.uniform(5, 15, n))))
    (tmp_path / "sky.csv").write_text("ID,RAJ2000,DEJ2000,Vmag\n" + rows + "\n")
    import_catalog(tmp_path / "sky.csv", "sky", columns="id=ID,ra=RAJ2000,dec=DEJ2000,mag=Vmag", epoch_jyear=2000.0)
    cat = load_catalog("sky")
    centers = [(0.0, 0.0), (359.99, 10.0), (0.01, -45.0), (180.0, 89.5), (10.0, -89.9), (77.0, 88.0), (200.0, 30.0)]
    centers += [(float(a), float(d)) for a, d in zip(rng.uniform(0, 360, 20), rng.uniform(-90, 90, 20))]
    for (a, d), r_deg in zip(centers, np.resize([0.1, 0.5, 2.0, 4.0, 10.0], len(centers))):
        u = radec_to_unit(np.deg2rad(a), np.deg2rad(d))
        got = cat.cone(u, np.deg2rad(r_deg))
        assert set(got.tolist()) == _brute(cat, u, np.deg2rad(r_deg)), (a, d, r_deg)
        assert np.all(np.diff(cat.stars["mag"][got]) >= 0)


def test_bundled_catalogs_flags():
    """Hipparcos-2: every star has a proper motion; the bundled Gaia extract: none usable (all flagged)."""
    hip, gaia = load_catalog("hip2"), load_catalog("gaia-dr3")
    assert np.all(hip.stars["flags"] == 0) and hip.has_proper_motions
    assert np.all(gaia.stars["flags"] == NO_PM | NO_PARALLAX) and not gaia.has_proper_motions


def test_cell_grid_covers_the_sphere_once():
    g = CellGrid(0.25)
    assert g.n_zones == 720 and g.first_cell[-1] == g.n_cells
    assert 600_000 < g.n_cells < 700_000  # ~41253 deg^2 / 0.0625
    c = g.cell_of(np.deg2rad([0.0, 359.9999, 180.0, 10.0]), np.deg2rad([-90.0, 0.0, 90.0, 45.0]))
    assert c.min() >= 0 and c.max() < g.n_cells


def test_generic_csv_ids_epoch_and_errors(cache, tmp_path):
    (tmp_path / "u.csv").write_text("UCAC4,RAJ2000,DEJ2000,pmRA,pmDE,f.mag\n"
                                    "123-456789,10.0,20.0,5.0,-3.0,12.5\n"
                                    "123-000001,10.1,20.1,,,13.0\n"
                                    "123-000002,10.2,,1.0,1.0,13.0\n")
    cols = "id=UCAC4,ra=RAJ2000,dec=DEJ2000,pmra=pmRA,pmdec=pmDE,mag=f.mag"
    with pytest.raises(CatalogError, match="no epoch column"):
        import_catalog(tmp_path / "u.csv", "ucac4", columns=cols)
    with pytest.raises(CatalogError, match="no column 'nope'"):
        import_catalog(tmp_path / "u.csv", "ucac4", columns="ra=nope", epoch_jyear=2000.0)
    res = import_catalog(tmp_path / "u.csv", "ucac4", columns=cols, epoch_jyear=2000.0)
    s = _by_id(load_catalog("ucac4"))
    assert s["id"].tolist() == [123000001, 123456789]  # the zone and number joined, 6 digits each
    assert res.meta["dropped"]["no_position"] == 1 and res.meta["epoch_jyear"] == 2000.0
    assert s["flags"][0] & NO_PM and not s["flags"][1] & NO_PM
    assert s["pm_ra_cosdec_mas_yr"][1] == pytest.approx(5.0)
    with pytest.raises(CatalogError, match="bundled"):
        import_catalog(tmp_path / "u.csv", "hip2", columns=cols, epoch_jyear=2000.0)
    for bad in ("../x", "x.csv", ""):
        with pytest.raises(CatalogError, match="catalog name"):
            import_catalog(tmp_path / "u.csv", bad, columns=cols, epoch_jyear=2000.0)


def test_duplicate_ids_are_refused(cache, tmp_path):
    (tmp_path / "d.csv").write_text("source_id,ra,dec,phot_g_mean_mag,ref_epoch\n7,1.0,1.0,9.0,2016.0\n"
                                    "7,2.0,1.0,9.0,2016.0\n")
    with pytest.raises(CatalogError, match="duplicate ids"):
        import_catalog(tmp_path / "d.csv", "dup")
    assert not known_catalog("dup")


def test_rows_at_another_epoch_are_moved_to_the_catalog_epoch(cache, tmp_path):
    """A star at 2015.5 moving 100 mas/yr north lands 50 mas north at 2016.0 (linear motion)."""
    (tmp_path / "e.csv").write_text("source_id,ra,dec,pmra,pmdec,parallax,ref_epoch,phot_g_mean_mag\n"
                                    "1,30.0,10.0,0.0,0.0,1.0,2016.0,9.0\n"
                                    "2,30.0,10.0,40.0,100.0,1.0,2015.5,9.0\n"
                                    "3,30.0,10.0,,,,2015.5,9.0\n"
                                    "4,31.0,10.0,1.0,1.0,1.0,2016.0,9.0\n")
    import_catalog(tmp_path / "e.csv", "ep")
    s = _by_id(load_catalog("ep"))
    assert load_catalog("ep").epoch_jyear == 2016.0
    assert (s["dec_rad"][1] - np.deg2rad(10.0)) / MAS_RAD == pytest.approx(50.0, abs=0.01)
    assert (s["ra_rad"][1] - np.deg2rad(30.0)) * np.cos(np.deg2rad(10.0)) / MAS_RAD == pytest.approx(20.0, abs=0.01)
    assert s["dec_rad"][2] == np.deg2rad(10.0)  # no motion known: left where it was


def _tycho_line(tyc, pflag, mra, mde, pmra, pmde, bt, vt, ra, de):
    """A tyc2.dat line in the CDS I/259 byte layout (206 bytes, '|' separated)."""
    f = [tyc, pflag, mra, mde, pmra, pmde, "  5", "  5", " 1.2", " 1.3", "1990.00", "1990.00", " 5", "1.0", "1.0",
         "1.0", "1.0", bt, "0.050", vt, "0.060", "999", "T", "      ", ra, de, "1.64", "1.63", " 12.0", " 13.0", "Y", ""]
    return "|".join(f)


def test_tycho2_reader(cache, tmp_path):
    lines = [_tycho_line("0001 00008 1", " ", "  2.31750494", "  2.23184345", "  -16.3", "   -9.0", "12.146",
                         "12.146", "  2.31754222", "  2.23186444"),
             _tycho_line("0001 00013 1", "X", "            ", "            ", "       ", "       ", "10.488",
                         " 8.670", "  1.12558209", "  2.26739400")]
    (tmp_path / "tyc2.dat").write_text("\n".join(lines) + "\n")
    res = import_catalog(tmp_path / "tyc2.dat", "tyc")
    s = _by_id(load_catalog("tyc"))
    assert res.meta["format"] == "tycho2" and res.meta["epoch_jyear"] == 2000.0
    assert s["id"].tolist() == [1000008000001, 1000013000001]
    assert np.rad2deg(s["ra_rad"][0]) == pytest.approx(2.31750494, abs=1e-9)
    assert s["pm_ra_cosdec_mas_yr"][0] == pytest.approx(-16.3) and s["mag"][0] == pytest.approx(12.146)
    assert s["flags"][1] & NO_PM and np.rad2deg(s["dec_rad"][1]) == pytest.approx(2.267394, abs=1e-9)
    assert s["mag"][1] == pytest.approx(8.670)  # VT


def test_damaged_store_is_refused_and_reimport_replaces(cache, tmp_path, table):
    path = write_gaia_table(tmp_path / "field.fits", "fits", table)
    import_catalog(path, "dmg")
    stars = cache / "catalogs" / "dmg" / "stars.npy"
    raw = bytearray(stars.read_bytes())
    raw[-5] ^= 0xFF
    stars.write_bytes(bytes(raw))
    with pytest.raises(CatalogError, match="CRC-32"):
        load_catalog("dmg")
    import_catalog(path, "dmg")
    assert load_catalog("dmg").size == len(table["ra"])
    assert [m["name"] for m in list_catalogs()] == ["hip2", "gaia-dr3", "dmg"]


def test_manifest_names_an_imported_catalog_or_a_file(cache, tmp_path, table):
    from dzc.io.errors import InputError
    from dzc.io.manifest import manifest_from_document

    (tmp_path / "cat").mkdir()
    write_gaia_table(tmp_path / "cat" / "field.fits", "fits", table)
    doc = {"site": {"lat_deg": 45.0, "lon_deg": 10.0}, "catalog": "cat/field.fits",
           "camera": {"focal_length_mm": 1020.0, "pixel_size_um": 9.0, "width_px": 1530, "height_px": 1020},
           "tilt": "none",
           "frames": [{"position": 1, "time_utc": "2025-01-01T20:00:00", "rotation_deg": 0.0, "stars": "f.csv"}]}
    (tmp_path / "f.csv").write_text("x,y,flux\n1,2,3\n")
    m = manifest_from_document(doc, tmp_path / "manifest.json")
    assert m.catalog == str((tmp_path / "cat" / "field.fits").resolve())
    cat = load_catalog(m.catalog)  # imported on first use, then reused
    assert cat.size == len(table["ra"]) and load_catalog(m.catalog) is cat
    assert any(r["name"].startswith("file-field.fits-") for r in list_catalogs())
    with pytest.raises(InputError, match="catalog file 'cat/none.csv' not found"):
        manifest_from_document({**doc, "catalog": "cat/none.csv"}, tmp_path / "manifest.json")
    with pytest.raises(InputError, match="unknown catalog 'tycho'"):
        manifest_from_document({**doc, "catalog": "tycho"}, tmp_path / "manifest.json")
    import_catalog(tmp_path / "cat" / "field.fits", "tycho")
    assert manifest_from_document({**doc, "catalog": "tycho"}, tmp_path / "manifest.json").catalog == "tycho"


def test_cli_import_list_info(cache, tmp_path, table, capsys):
    from dzc.cli import main

    path = write_gaia_table(tmp_path / "field.vot", "votable", table)
    assert main(["catalog", "import", str(path), "--name", "band", "--mag-limit", "12"]) == 0
    out = capsys.readouterr().out
    assert out.startswith("band: ") and "without proper motion" in out
    assert main(["catalog", "list"]) == 0
    assert "band" in capsys.readouterr().out
    assert main(["catalog", "info", "band", "--json"]) == 0
    meta = json.loads(capsys.readouterr().out)
    assert meta["mag_max"] <= 12 and meta["dropped"]["fainter"] == int((table["phot_g_mean_mag"] > 12).sum())
    assert main(["catalog", "info", "nothing"]) == 2
    assert "no imported catalog 'nothing'" in capsys.readouterr().err
