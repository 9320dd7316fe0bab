"""Earth orientation and leap seconds from dzc's binary cache (dzc.eop) against astropy itself.

The reference is astropy's own lookup (``astropy.utils.iers.IERS_Auto`` offline, the bundled
astropy-iers-data) and ``astropy.time.Time``; tolerances in physical units: 1 ns of UT1-UTC, 1 uas of
polar motion, 1 ns of TAI-UTC and of elapsed time.
"""

import warnings
from datetime import datetime

import erfa
import numpy as np
import pytest
from astropy import units as u
from astropy.time import Time, TimeDelta
from astropy.utils import iers

from dzc import eop
from dzc.astrometry import instant_from_iso
from dzc.units import ARCSEC

UAS = 1e-6  # arcsec

# dates across the tables: IERS-B years, the IERS-A rapid values, predictions; leap-second edges
DATES = ["1973-06-01T06:00:00", "1990-05-05T05:05:05", "2005-12-31T23:59:59.5", "2006-01-01T00:00:00.25",
         "2012-06-30T23:59:59.999", "2012-07-01T00:00:00.001", "2015-06-30T23:59:60.5", "2016-12-31T23:59:59",
         "2016-12-31T23:59:60.75", "2017-01-01T00:00:00", "2021-07-04T18:30:00", "2025-11-15T13:00:00",
         "2026-06-01T00:00:00", "2027-06-01T12:00:00"]


@pytest.fixture(scope="module")
def astropy_table():
    with iers.conf.set_temp("auto_download", False), iers.conf.set_temp("auto_max_age", None):
        yield iers.IERS_Auto.open()


def _utc(iso):
    t = Time(iso, format="isot", scale="utc")
    return t, float(t.utc.jd1), float(t.utc.jd2)


@pytest.mark.parametrize("iso", DATES)
def test_ut1_utc_and_polar_motion_are_astropys(iso, astropy_table):
    t, jd1, jd2 = _utc(iso)
    table = eop.earth_orientation()
    with iers.conf.set_temp("auto_download", False), iers.conf.set_temp("auto_max_age", None):
        dut1_ref, st_ref = astropy_table.ut1_utc(t, return_status=True)
        xp_ref, yp_ref, pst_ref = astropy_table.pm_xy(t, return_status=True)
    dut1, st = table.ut1_utc(jd1, jd2)
    xp, yp, pst = table.pm_xy(jd1, jd2)
    assert abs(dut1[0] - dut1_ref.to_value(u.s)) < 1e-9
    assert abs(xp[0] - xp_ref.to_value(u.arcsec)) < UAS and abs(yp[0] - yp_ref.to_value(u.arcsec)) < UAS
    assert (int(st[0]), int(pst[0])) == (int(st_ref), int(pst_ref))
    # what the ERFA code of dzc uses, against the UT1-UTC of astropy's Time (a different code path)
    inst = instant_from_iso(iso)
    assert abs(inst.dut1_s - t.get_delta_ut1_utc().to_value(u.s)) < 1e-9
    assert abs(inst.xp_rad / ARCSEC - xp_ref.to_value(u.arcsec)) < UAS


def test_outside_the_tables_has_astropys_status(astropy_table):
    table = eop.earth_orientation()
    for iso, status in (("1962-01-01T00:00:00", eop.TIME_BEFORE_IERS_RANGE),
                        ("2095-01-01T00:00:00", eop.TIME_BEYOND_IERS_RANGE)):
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # ERFA: dubious year
            t, jd1, jd2 = _utc(iso)
            _ref, st_ref = astropy_table.ut1_utc(t, return_status=True)
        assert int(table.ut1_utc(jd1, jd2)[1][0]) == status == int(st_ref)
        assert int(table.pm_xy(jd1, jd2)[2][0]) == status


@pytest.mark.parametrize("iso,published_s", [
    ("1972-06-30T23:59:59.5", 10), ("1972-06-30T23:59:60.5", 10), ("1972-07-01T00:00:00.5", 11),
    ("2008-12-31T23:59:60", 33), ("2009-01-01T00:00:00", 34), ("2016-12-31T23:59:60.999", 36),
    ("2017-01-01T00:00:00", 37), ("2025-11-15T13:00:00", 37)])
def test_tai_minus_utc_is_bulletin_c_and_astropys(iso, published_s):
    """TAI-UTC against the values IERS Bulletin C publishes, and astropy's TAI of the same UTC."""
    t, jd1, jd2 = _utc(iso)
    assert eop.tai_minus_utc_s(jd1, jd2) == published_s
    if ":60" not in iso:  # astropy's TAI clock reading minus the UTC one (datetime knows no leap seconds)
        t.precision = 6
        ref = (datetime.fromisoformat(t.tai.isot) - datetime.fromisoformat(iso)).total_seconds()
        assert abs(eop.tai_minus_utc_s(jd1, jd2) - ref) < 1e-6


def test_leap_second_table_agrees_with_erfa():
    leap = eop.earth_orientation().leap_seconds
    erfa_table = erfa.leap_seconds.get()
    since_1972 = erfa_table[erfa_table["year"] >= 1972]
    assert len(leap) == len(since_1972)
    assert np.array_equal(leap["year"], since_1972["year"]) and np.array_equal(leap["month"], since_1972["month"])
    assert np.array_equal(leap["tai_utc"], since_1972["tai_utc"])


@pytest.mark.parametrize("iso,seconds", [("2016-12-31T23:59:59.25", 1.5), ("2017-01-01T00:00:00.5", -1.0),
                                         ("2025-11-15T13:00:00.123456", -15.0), ("2025-11-15T13:00:00", 0.0005)])
def test_utc_strings_and_shifts_are_astropys(iso, seconds):
    t, jd1, jd2 = _utc(iso)
    shifted = t + TimeDelta(seconds, format="sec")
    t.precision = shifted.precision = 6
    assert eop.utc_isot(jd1, jd2) == t.isot
    assert eop.utc_isot(*eop.utc_add_seconds(jd1, jd2, seconds)) == shifted.isot


# --------------------------------------------------------------------------- the cache file
@pytest.fixture
def fresh_cache(tmp_path, monkeypatch):
    """An empty cache folder; astropy's parse replaced by a copy of the tables (counted)."""
    monkeypatch.setenv("DZC_CACHE_DIR", str(tmp_path))
    tables, calls = eop.earth_orientation(), []

    def parse():
        calls.append(1)
        return tables

    monkeypatch.setattr(eop, "read_astropy_tables", parse)
    return tmp_path, calls


def test_cache_is_written_once_then_read(fresh_cache):
    folder, calls = fresh_cache
    first = eop.load_earth_orientation()
    files = list(folder.glob("eop-*.npz"))
    assert len(files) == 1 and calls == [1]
    again = eop.load_earth_orientation()
    assert calls == [1]
    for key in ("mjd", "ut1_utc_s", "pm_x_arcsec", "pm_y_arcsec", "ut1_status", "pm_status", "leap_seconds"):
        assert np.array_equal(getattr(again, key), getattr(first, key))


def test_a_damaged_cache_is_rebuilt(fresh_cache):
    folder, calls = fresh_cache
    eop.load_earth_orientation()
    (path,) = folder.glob("eop-*.npz")
    raw = bytearray(path.read_bytes())
    raw[len(raw) // 2] ^= 0xFF
    path.write_bytes(bytes(raw))
    eop.load_earth_orientation()
    assert calls == [1, 1] and len(list(folder.glob("eop-*.npz"))) == 1
    path.write_bytes(b"")
    eop.load_earth_orientation()
    assert calls == [1, 1, 1]


def test_new_iers_data_invalidates_the_cache(fresh_cache, monkeypatch, tmp_path_factory):
    folder, calls = fresh_cache
    fake = tmp_path_factory.mktemp("iers") / "finals2000A.all"
    fake.write_text("one version")
    sources = eop._source_files()
    monkeypatch.setattr(eop, "_source_files", lambda: [fake, *sources[1:]])
    eop.load_earth_orientation()
    (old,) = folder.glob("eop-*.npz")
    fake.write_text("a newer version")  # another astropy-iers-data: other size
    eop.load_earth_orientation()
    assert calls == [1, 1] and len(list(folder.glob("eop-*.npz"))) == 2  # the old key's file stays
    eop.load_earth_orientation()
    assert calls == [1, 1]


def test_a_read_only_cache_folder_still_works(fresh_cache, monkeypatch):
    folder, calls = fresh_cache
    monkeypatch.setattr(eop, "_write_cache", lambda path, tables: None)  # as if the write failed
    tables = eop.load_earth_orientation()
    assert len(tables.mjd) > 10000 and list(folder.glob("eop-*.npz")) == []


def test_a_table_the_caller_set_in_astropy_is_used():
    """``iers.earth_orientation_table.set(...)`` by the caller: dzc asks astropy, not its cache."""
    iers_b = iers.IERS_B.open()
    iso = "2010-03-04T05:06:07"
    t = Time(iso, format="isot", scale="utc")
    with iers.earth_orientation_table.set(iers_b):
        inst = instant_from_iso.__wrapped__(iso)  # past the lru_cache
    assert abs(inst.dut1_s - iers_b.ut1_utc(t).to_value(u.s)) < 1e-9
    assert abs(inst.dut1_s - instant_from_iso.__wrapped__(iso).dut1_s) < 1e-3  # B and the combined A+B agree
