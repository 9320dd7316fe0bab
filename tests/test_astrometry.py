"""Observed places, time and Earth orientation, checked against astropy (an independent chain).

astropy is run fully offline: its bundled IERS tables, ``auto_download = False``.
"""

import math
import warnings

import numpy as np
import pytest
from astropy.utils import iers

iers.conf.auto_download = False
iers.conf.auto_max_age = None

import astropy.units as u  # noqa: E402
from astropy.coordinates import AltAz, EarthLocation, SkyCoord  # noqa: E402
from astropy.time import Time  # noqa: E402
from hypothesis import given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402

from dzc import astrometry as A  # noqa: E402
from dzc.catalog import load_catalog  # noqa: E402
from dzc.units import ARCSEC, DEG, MAS  # noqa: E402

# (lat, lon, height, UTC): both hemispheres, |lat| < 70, dates across the bundled IERS range
CASES = [
    (34.25, 108.95, 420.0, "2025-11-15T13:00:00"),
    (-33.93, 18.42, 20.0, "2010-03-01T22:10:00"),
    (65.0, -20.0, 0.0, "2000-06-21T01:00:00"),
    (-60.5, 150.0, 1500.0, "2019-01-01T00:00:00"),
    (0.3, -78.5, 2800.0, "1995-09-30T04:45:30"),
    (48.0, 2.3, 100.0, "2016-12-31T23:59:59"),
]


@pytest.fixture(scope="module")
def hip2():
    return load_catalog("hip2")


def _sep(a, b):
    return np.arctan2(np.linalg.norm(np.cross(a, b), axis=-1), np.sum(a * b, axis=-1))


def _zenith_stars(cat, instant, site, n=50):
    z = A.zenith_icrs(instant, site)
    idx = cat.cone(z, 5 * DEG)[:n]
    assert len(idx) == n
    return cat.stars[idx]


def _astropy_enu(stars, lat, lon, height, iso, epoch_jyear=1991.25):
    px = np.asarray(stars["parallax_mas"], float)
    px = np.where(px > 0, px, 1e-6)  # a star "at infinity"
    c = SkyCoord(
        ra=np.asarray(stars["ra_rad"]) * u.rad,
        dec=np.asarray(stars["dec_rad"]) * u.rad,
        distance=(1000.0 / px) * u.pc,
        pm_ra_cosdec=np.asarray(stars["pm_ra_cosdec_mas_yr"], float) * u.mas / u.yr,
        pm_dec=np.asarray(stars["pm_dec_mas_yr"], float) * u.mas / u.yr,
        radial_velocity=0 * u.km / u.s,
        obstime=Time(epoch_jyear, format="jyear", scale="tt"),
        frame="icrs",
    )
    t = Time(iso, scale="utc")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        moved = c.apply_space_motion(new_obstime=t)
        loc = EarthLocation.from_geodetic(lon * u.deg, lat * u.deg, height * u.m)
        aa = moved.transform_to(AltAz(obstime=t, location=loc, pressure=0 * u.hPa))
    alt, az = aa.alt.rad, aa.az.rad
    return np.stack([np.cos(alt) * np.sin(az), np.cos(alt) * np.cos(az), np.sin(alt)], axis=-1)


# --------------------------------------------------------------------------- observed places
@pytest.mark.parametrize("lat,lon,height,iso", CASES)
def test_observed_places_match_astropy_altaz(hip2, lat, lon, height, iso):
    site = A.Site.from_deg(lat, lon, height)
    inst = A.instant_from_iso(iso)
    stars = _zenith_stars(hip2, inst, site)
    enu = A.observed_enu(stars, hip2.epoch_jyear, inst, site)
    ref = _astropy_enu(stars, lat, lon, height, iso)
    assert np.allclose(np.linalg.norm(enu, axis=1), 1.0, atol=1e-14)
    assert np.max(_sep(enu, ref)) < 1 * MAS
    # the same in azimuth / zenith distance
    az, zd = A.enu_to_azzd(enu)
    az_ref, zd_ref = A.enu_to_azzd(ref)
    assert np.max(np.abs(zd - zd_ref)) < 1 * MAS
    daz = np.angle(np.exp(1j * (az - az_ref)))
    assert np.max(np.abs(daz * np.sin(zd))) < 1 * MAS
    assert np.all(zd < 5.1 * DEG)


def test_enu_to_azzd_literal_directions():
    enu = np.array([[0, 1, 0], [1, 0, 0], [0, -1, 0], [-1, 0, 0], [0, 0, 1], [0, 0, -1], [1, 1, np.sqrt(2)]], float)
    az, zd = A.enu_to_azzd(enu)
    assert np.allclose(az[:4], [0, np.pi / 2, np.pi, 3 * np.pi / 2], atol=1e-15)  # N, E, S, W
    assert np.allclose(zd, [np.pi / 2] * 4 + [0, np.pi, np.pi / 4], atol=1e-15)
    assert az[6] == pytest.approx(np.pi / 4)


@settings(deadline=None)
@given(az=st.floats(0, 2 * np.pi, exclude_max=True), zd=st.floats(1e-6, np.pi - 1e-6))
def test_enu_to_azzd_round_trip(az, zd):
    v = np.array([np.sin(zd) * np.sin(az), np.sin(zd) * np.cos(az), np.cos(zd)])
    az2, zd2 = A.enu_to_azzd(v)
    assert abs(zd2 - zd) < 1e-12
    assert abs(np.angle(np.exp(1j * (az2 - az)))) * np.sin(zd) < 1e-12


@pytest.mark.parametrize("lat,lon,height,iso", CASES)
def test_zenith_icrs_is_at_the_zenith(hip2, lat, lon, height, iso):
    site = A.Site.from_deg(lat, lon, height)
    inst = A.instant_from_iso(iso)
    z = A.zenith_icrs(inst, site)
    assert abs(np.linalg.norm(z) - 1) < 1e-14
    row = np.zeros(1, dtype=hip2.stars.dtype)
    row["ra_rad"] = np.mod(np.arctan2(z[1], z[0]), 2 * np.pi)
    row["dec_rad"] = np.arcsin(z[2])
    epoch = inst.jyear  # the zenith place is of the date; no space motion
    _az, zd = A.enu_to_azzd(A.observed_enu(row, epoch, inst, site))
    assert zd[0] < 1 * MAS
    # independently: astropy puts that ICRS direction at altitude 90 deg too
    ref = _astropy_enu(row, lat, lon, height, iso, epoch_jyear=epoch)
    assert _sep(ref[0], np.array([0.0, 0.0, 1.0])) < 1 * MAS


def test_zenith_moves_with_sidereal_rate():
    """In 60 s the zenith slides 60 s x 1.0027378 x 15"/s along its diurnal circle (radius cos(lat)).

    (The ICRS right ascension alone grows a little slower, because the ICRS pole is not the
    pole of date; the arc length along the circle is frame independent.)
    """
    site = A.Site.from_deg(34.25, 108.95)
    z1 = A.zenith_icrs(A.instant_from_iso("2025-11-15T13:00:00"), site)
    z2 = A.zenith_icrs(A.instant_from_iso("2025-11-15T13:01:00"), site)
    arc = _sep(z1, z2) / ARCSEC
    assert arc == pytest.approx(60 * 1.00273781191 * 15.0 * math.cos(site.lat_rad), abs=0.1)
    # eastward: the later zenith has the larger right ascension
    dra = np.angle(np.exp(1j * (np.arctan2(z2[1], z2[0]) - np.arctan2(z1[1], z1[0]))))
    assert dra > 0


# --------------------------------------------------------------------------- time and EOP
@pytest.mark.parametrize("bad", [
    "yesterday", "", "2025-13-01T00:00:00", "2025-02-30T00:00:00", "2025-11-15T25:00:00",
    "2025/11/15 13:00", "J2000", "nan", "2025-11-15T13:00:00+08:00",
])
def test_instant_from_iso_rejects_bad_strings(bad):
    with pytest.raises(A.TimeError) as err:
        A.instant_from_iso(bad)
    assert repr(bad) in str(err.value)
    assert isinstance(err.value, ValueError)


@pytest.mark.parametrize("outside", ["1950-01-01T00:00:00", "2090-01-01T00:00:00"])
def test_instant_outside_iers_tables_is_time_error(outside):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        with pytest.raises(A.TimeError):
            A.instant_from_iso(outside)


def test_time_error_message_is_one_line():
    with pytest.raises(A.TimeError) as err:
        A.instant_from_iso("yesterday")
    assert "\n" not in str(err.value)


def test_z_suffix_and_fractional_seconds():
    a = A.instant_from_iso("2025-11-15T13:00:00Z")
    b = A.instant_from_iso("2025-11-15T13:00:00")
    assert (a.utc1, a.utc2) == (b.utc1, b.utc2)
    c = A.instant_from_iso("2025-11-15T13:00:00.250")
    assert ((c.utc1 - b.utc1) + (c.utc2 - b.utc2)) * 86400 == pytest.approx(0.25, abs=1e-6)
    # jyear is the TT Julian epoch: J2000.0 is 2000-01-01T12:00:00 TT = 11:58:55.816 UTC
    j2000 = A.instant_from_iso("2000-01-01T11:58:55.816")
    assert j2000.jyear == pytest.approx(2000.0, abs=1e-9)


@pytest.mark.parametrize("iso", ["1990-05-05T05:05:05", "2005-01-01T00:00:00", "2016-12-31T23:59:59.5",
                                 "2021-07-04T18:30:00", "2025-11-15T13:00:00", "2026-06-01T00:00:00"])
def test_dut1_and_polar_motion_match_iers_table(iso):
    inst = A.instant_from_iso(iso)
    t = Time(iso, scale="utc")
    # astropy's own UT1-UTC for the Time object
    assert inst.dut1_s == pytest.approx(float(t.get_delta_ut1_utc().to_value(u.s)), abs=1e-6)
    # polar motion by hand: linear interpolation in the table's daily values
    table = iers.earth_orientation_table.get()
    mjd = np.asarray(table["MJD"].to_value(u.d))
    xp = np.interp(t.utc.mjd, mjd, np.asarray(table["PM_x"].to_value(u.arcsec)))
    yp = np.interp(t.utc.mjd, mjd, np.asarray(table["PM_y"].to_value(u.arcsec)))
    assert inst.xp_rad / ARCSEC == pytest.approx(xp, abs=1e-5)
    assert inst.yp_rad / ARCSEC == pytest.approx(yp, abs=1e-5)
    assert abs(inst.dut1_s) < 0.9 and abs(xp) < 0.7 and abs(yp) < 0.7


def test_switches_zero_dut1_and_polar_motion():
    on = A.instant_from_iso("2025-11-15T13:00:00")
    off = A.instant_from_iso("2025-11-15T13:00:00", use_polar_motion=False, use_dut1=False)
    assert off.dut1_s == 0.0 and off.xp_rad == 0.0 and off.yp_rad == 0.0
    assert on.dut1_s != 0.0 and on.xp_rad != 0.0 and on.yp_rad != 0.0
    assert (on.utc1, on.utc2, on.jyear) == (off.utc1, off.utc2, off.jyear)


@pytest.mark.parametrize("a,b,expected", [
    ("2016-12-31T23:59:59", "2017-01-01T00:00:01", 3.0),  # the leap second 2016-12-31T23:59:60
    ("2016-12-31T23:59:59", "2016-12-31T23:59:60", 1.0),
    ("2015-06-30T23:59:59", "2015-07-01T00:00:00", 2.0),
    ("2017-01-01T00:00:01", "2016-12-31T23:59:59", -3.0),
    ("2025-11-15T13:00:00", "2025-11-15T13:12:30.5", 750.5),
    ("2025-11-15T13:00:00", "2025-11-16T13:00:00", 86400.0),
])
def test_seconds_between(a, b, expected):
    assert A.seconds_between(a, b) == pytest.approx(expected, abs=1e-6)
    # and astropy agrees
    assert (Time(b, scale="utc") - Time(a, scale="utc")).to_value(u.s) == pytest.approx(expected, abs=1e-6)


def test_jyear_across_a_year():
    a = A.instant_from_iso("2025-01-01T00:00:00")
    b = A.instant_from_iso("2026-01-01T00:00:00")
    assert b.jyear - a.jyear == pytest.approx(365 / 365.25, abs=1e-9)


# --------------------------------------------------------------------------- correction switches
def _zenith_field(hip2, lat, lon, iso):
    site = A.Site.from_deg(lat, lon)
    inst = A.instant_from_iso(iso)
    stars = _zenith_stars(hip2, inst, site)
    return site, inst, stars


@pytest.mark.parametrize("lat,lon,iso", [(34.25, 108.95, "2025-11-15T13:00:00"), (-60.5, 150.0, "2019-01-01T00:00:00"),
                                         (0.0, 0.0, "2019-01-01T00:00:00")])
def test_diurnal_aberration_pushes_stars_toward_the_east_point(hip2, lat, lon, iso):
    site, inst, stars = _zenith_field(hip2, lat, lon, iso)
    on = A.observed_enu(stars, hip2.epoch_jyear, inst, site)
    off = A.observed_enu(stars, hip2.epoch_jyear, inst, site, A.Corrections(diurnal_aberration=False))
    d = (on - off) / ARCSEC
    # v/c of the Earth's rotation at the equator is 465.1 m/s / c = 0.3200"; it points east.
    expected_east = 0.3200 * math.cos(lat * DEG)
    assert np.all(d[:, 0] > 0), "aberration must move stars toward the east point"
    assert np.allclose(d[:, 0], expected_east, rtol=0.02, atol=0.002)
    assert np.max(np.abs(d[:, 1])) < 0.005


def _rotvec_matrix(w):
    """Rotation matrix of a rotation vector (scipy, independent of dzc.camera.rotation_about)."""
    from scipy.spatial.transform import Rotation

    return Rotation.from_rotvec(np.asarray(w, float)).as_matrix()


def _itrs_to_enu(lat_rad, lon_rad):
    """Rows: east, north, up of a site as ITRS unit vectors (literal formulae)."""
    sl, cl, sp, cp = math.sin(lon_rad), math.cos(lon_rad), math.sin(lat_rad), math.cos(lat_rad)
    return np.array([[-sl, cl, 0.0], [-sp * cl, -sp * sl, cp], [cp * cl, cp * sl, sp]])


@pytest.mark.parametrize("lat,lon,iso", [(34.25, 108.95, "2025-11-15T13:00:00"), (-33.9, 18.4, "2010-03-01T22:00:00"),
                                         (65.0, -120.0, "2000-06-21T01:00:00"), (-60.0, 150.0, "2019-01-01T00:00:00")])
def test_polar_motion_is_the_rotation_carrying_the_pole_to_the_cip(hip2, lat, lon, iso):
    """Polar motion ON vs OFF: the sky turns by the small rotation that carries the conventional
    pole (ITRS z) to the CIP at ITRS (xp, -yp, 1): rotation vector z x (xp, -yp, 0) = (yp, xp, 0).

    Its ENU components give the classical variations of latitude and longitude:
    east component dphi = xp cos(lon) - yp sin(lon) (stars move south by dphi), and
    north component -(xp sin(lon) + yp cos(lon)) sin(lat) = -dlambda cos(lat).
    """
    site, inst, stars = _zenith_field(hip2, lat, lon, iso)
    on = A.observed_enu(stars, hip2.epoch_jyear, inst, site)
    off = A.observed_enu(stars, hip2.epoch_jyear, inst, site, A.Corrections(polar_motion=False))
    xp, yp = inst.xp_rad, inst.yp_rad
    assert 0.01 * ARCSEC < math.hypot(xp, yp) < 0.7 * ARCSEC  # the IERS values are of the usual size
    w_enu = _itrs_to_enu(site.lat_rad, site.lon_rad) @ np.array([yp, xp, 0.0])
    predicted = off @ _rotvec_matrix(w_enu).T
    assert np.max(_sep(on, predicted)) < 1 * MAS
    # the effect is real and of the size of the pole offset
    assert 0.5 * math.hypot(xp, yp) < np.max(_sep(on, off)) <= math.hypot(xp, yp) + 1 * MAS

    L, P = lon * DEG, lat * DEG
    dphi = (xp * math.cos(L) - yp * math.sin(L)) / ARCSEC
    dlam_cos = (xp * math.sin(L) + yp * math.cos(L)) * math.sin(P) / ARCSEC
    _, zd_on = A.enu_to_azzd(on)
    _, zd_off = A.enu_to_azzd(off)
    assert np.max(np.abs(zd_on - zd_off)) / ARCSEC <= math.hypot(dphi, dlam_cos) + 0.001
    # the zenith itself moves on the sky by sqrt(dphi^2 + (dlambda cos phi)^2)
    z_on = A.zenith_icrs(inst, site)
    z_off = A.zenith_icrs(inst, site, A.Corrections(polar_motion=False))
    assert _sep(z_on, z_off) / ARCSEC == pytest.approx(math.hypot(dphi, dlam_cos), abs=0.001)
    # a star exactly at the OFF zenith is seen ON at E = -dlambda cos(phi), N = -dphi
    row = np.zeros(1, dtype=hip2.stars.dtype)
    row["ra_rad"], row["dec_rad"] = np.arctan2(z_off[1], z_off[0]) % (2 * np.pi), np.arcsin(z_off[2])
    e, n, _ = A.observed_enu(row, inst.jyear, inst, site)[0] / ARCSEC
    assert e == pytest.approx(-dlam_cos, abs=0.001) and n == pytest.approx(-dphi, abs=0.001)


def test_dut1_switch_turns_the_sky_about_the_pole(hip2):
    """UT1-UTC = d s ON vs OFF: the Earth has turned d x 15.041"/s further, so the sky turns by
    -d x omega about the celestial pole, ENU (0, cos(lat), sin(lat))."""
    for lat, lon, iso in [(34.25, 108.95, "2025-11-15T13:00:00"), (-33.9, 18.4, "2010-03-01T22:00:00")]:
        site, inst, stars = _zenith_field(hip2, lat, lon, iso)
        on = A.observed_enu(stars, hip2.epoch_jyear, inst, site)
        off = A.observed_enu(stars, hip2.epoch_jyear, inst, site, A.Corrections(dut1=False))
        omega = 1.00273781191135448 * 2 * math.pi / 86400.0  # rad per UT1 second
        pole = np.array([0.0, math.cos(site.lat_rad), math.sin(site.lat_rad)])
        predicted = off @ _rotvec_matrix(-inst.dut1_s * omega * pole).T
        assert np.max(_sep(on, predicted)) < 1 * MAS
        # stars in the ON places lie west of the OFF places when UT1 > UTC
        shift_e = (on - off)[:, 0]
        assert np.all(np.sign(shift_e) == -np.sign(inst.dut1_s))
