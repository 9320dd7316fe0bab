"""Camera model, gnomonic projection, rotations and tilt correction.

Every rotation and sign is checked against a literal matrix or an independent
computation (astropy.wcs for TAN, a 3-D tilted camera for the tilt correction).
"""

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from dzc.camera import (
    CameraError,
    CameraModel,
    camera_ray,
    enu_from_tangent,
    gnomonic,
    inclinometer_to_tilt,
    level_pixels,
    leveling_rotation,
    project_camera,
    rot2,
    rotation_about,
    seed_tilt_correction,
    tangent_from_enu,
    tilt_to_inclinometer,
    unlevel_pixels,
)
from dzc.units import ARCSEC, DEG, PX

F_PX = 600.0e3 / 9.0  # the simulator's camera: 600 mm, 9 um pixels
P0 = np.array([2047.5 + 30.0, 2047.5 - 20.0])


# --------------------------------------------------------------------------- gnomonic vs FITS TAN
def _tan_wcs(ra0_deg, dec0_deg):
    from astropy.wcs import WCS

    w = WCS(naxis=2)
    w.wcs.ctype = ["RA---TAN", "DEC--TAN"]
    w.wcs.crval = [ra0_deg, dec0_deg]
    w.wcs.crpix = [1.0, 1.0]
    w.wcs.cdelt = [1.0, 1.0]  # degrees: intermediate world coordinates = pixel offsets
    w.wcs.set()
    return w


@pytest.mark.parametrize("dec0_deg", [0.0, 34.25, -33.9, 60.0, -75.0, 89.0, 89.99, -89.999])
def test_gnomonic_matches_astropy_wcs_tan(dec0_deg):
    ra0_deg = 123.456
    w = _tan_wcs(ra0_deg, dec0_deg)
    rng = np.random.default_rng(int(1000 * abs(dec0_deg)))
    # (xi, eta) in the FITS sense: degrees, xi toward east (growing RA), eta toward north
    xy = rng.uniform(-3.0, 3.0, size=(400, 2))
    world = w.wcs_pix2world(xy + 1.0, 1)
    xi, eta = gnomonic(np.deg2rad(world[:, 0]), np.deg2rad(world[:, 1]), np.deg2rad(ra0_deg), np.deg2rad(dec0_deg))
    assert np.max(np.abs(xi - np.deg2rad(xy[:, 0]))) < 1e-9
    assert np.max(np.abs(eta - np.deg2rad(xy[:, 1]))) < 1e-9
    # and the forward direction through wcslib's s2p ("imgcrd" = intermediate world coordinates)
    img = w.wcs.s2p(world, 1)["imgcrd"]
    assert np.max(np.abs(np.column_stack([xi, eta]) - np.deg2rad(img))) < 1e-9


def test_gnomonic_literal_points():
    # tangent point -> (0, 0); a star 1 deg east along the equator -> xi = tan(1 deg), eta = 0
    assert np.allclose(gnomonic(0.3, 0.2, 0.3, 0.2), (0.0, 0.0), atol=1e-15)
    xi, eta = gnomonic(np.deg2rad(1.0), 0.0, 0.0, 0.0)
    assert xi == pytest.approx(math.tan(np.deg2rad(1.0)), abs=1e-15) and abs(eta) < 1e-15
    # 1 deg north of the tangent point -> eta = tan(1 deg)
    xi, eta = gnomonic(1.0, np.deg2rad(41.0), 1.0, np.deg2rad(40.0))
    assert abs(xi) < 1e-15 and eta == pytest.approx(math.tan(np.deg2rad(1.0)), abs=1e-15)


# --------------------------------------------------------------------------- tangent plane <-> ENU
unit_upper = st.tuples(st.floats(-0.3, 0.3), st.floats(-0.3, 0.3))


@settings(deadline=None)
@given(unit_upper)
def test_tangent_enu_round_trip(xe):
    xi_eta = np.array([xe])
    enu = enu_from_tangent(xi_eta)
    assert abs(np.linalg.norm(enu) - 1.0) < 1e-15
    assert enu[0, 2] > 0
    assert np.allclose(tangent_from_enu(enu), xi_eta, atol=1e-15, rtol=1e-13)
    # and the other way round: ENU -> tangent -> ENU
    assert np.allclose(enu_from_tangent(tangent_from_enu(enu)), enu, atol=1e-15)


def test_tangent_plane_is_gnomonic_about_the_zenith():
    # ENU of a star at azimuth A, zenith distance z: tangent = tan z (sin A, cos A) = (east, north)
    A, z = np.deg2rad(30.0), np.deg2rad(2.0)
    enu = np.array([[math.sin(z) * math.sin(A), math.sin(z) * math.cos(A), math.cos(z)]])
    assert np.allclose(tangent_from_enu(enu)[0], math.tan(z) * np.array([math.sin(A), math.cos(A)]), atol=1e-15)


# --------------------------------------------------------------------------- projection
def test_project_camera_literal_and_inverted_image():
    f, p0 = 1000.0, np.array([319.5, 239.5])
    # optical axis -> principal point
    assert np.allclose(project_camera(np.array([[0.0, 0.0, 1.0]]), f, p0), [p0])
    # a star toward the camera's +x images at x < x0 (inverted image), y unchanged
    xy = project_camera(np.array([[0.01, 0.0, 1.0]]), f, p0)[0]
    assert xy[0] == pytest.approx(p0[0] - 10.0) and xy[1] == pytest.approx(p0[1])
    xy = project_camera(np.array([[0.0, -0.02, 1.0]]), f, p0)[0]
    assert xy[0] == pytest.approx(p0[0]) and xy[1] == pytest.approx(p0[1] + 20.0)
    # the vector from the projection centre to the image point is (x - x0, y - y0, -f): antiparallel
    s = np.array([0.003, -0.004, 1.0])
    xy = project_camera(s[None], f, p0)[0]
    img_vec = np.array([xy[0] - p0[0], xy[1] - p0[1], -f])
    assert np.allclose(np.cross(img_vec, s), 0.0, atol=1e-9) and img_vec @ s < 0


@settings(max_examples=200, deadline=None)
@given(st.floats(-0.1, 0.1), st.floats(-0.1, 0.1), st.floats(100.0, 1e5), st.floats(-500, 5000), st.floats(-500, 5000))
def test_project_camera_ray_round_trip(sx, sy, f, x0, y0):
    p0 = np.array([x0, y0])
    s = np.array([[sx, sy, 1.0]])
    s /= np.linalg.norm(s)
    xy = project_camera(s, f, p0)
    ray = camera_ray(xy, f, p0)
    assert np.allclose(ray, s, atol=1e-13)
    assert np.allclose(project_camera(ray, f, p0), xy, atol=1e-9 * max(1.0, f))


# --------------------------------------------------------------------------- rotations
def test_rotation_about_literal_matrices():
    assert np.allclose(rotation_about([0, 0, 1], np.pi / 2), [[0, -1, 0], [1, 0, 0], [0, 0, 1]], atol=1e-15)
    assert np.allclose(rotation_about([0, 0, 1], np.pi / 2) @ [1, 0, 0], [0, 1, 0], atol=1e-15)  # x -> y
    assert np.allclose(rotation_about([1, 0, 0], np.pi / 2) @ [0, 1, 0], [0, 0, 1], atol=1e-15)  # y -> z
    assert np.allclose(rotation_about([0, 1, 0], np.pi / 2) @ [0, 0, 1], [1, 0, 0], atol=1e-15)  # z -> x
    a = 0.3
    c, s = math.cos(a), math.sin(a)
    assert np.allclose(rotation_about([0, 0, 5.0], a), [[c, -s, 0], [s, c, 0], [0, 0, 1]], atol=1e-15)
    assert np.allclose(rotation_about([1, 0, 0], a), [[1, 0, 0], [0, c, -s], [0, s, c]], atol=1e-15)
    assert np.allclose(rotation_about([0, 1, 0], a), [[c, 0, s], [0, 1, 0], [-s, 0, c]], atol=1e-15)
    # 120 deg about (1,1,1) cycles the axes x -> y -> z
    assert np.allclose(rotation_about([1, 1, 1], 2 * np.pi / 3), [[0, 0, 1], [1, 0, 0], [0, 1, 0]], atol=1e-15)


@settings(deadline=None)
@given(st.tuples(st.floats(-1, 1), st.floats(-1, 1), st.floats(-1, 1)).filter(lambda v: np.linalg.norm(v) > 1e-3),
       st.floats(-np.pi, np.pi))
def test_rotation_about_is_orthogonal_and_matches_scipy(axis, angle):
    from scipy.spatial.transform import Rotation

    R = rotation_about(axis, angle)
    assert np.allclose(R @ R.T, np.eye(3), atol=1e-14) and np.linalg.det(R) == pytest.approx(1.0)
    k = np.asarray(axis) / np.linalg.norm(axis)
    assert np.allclose(R, Rotation.from_rotvec(angle * k).as_matrix(), atol=1e-14)
    assert np.allclose(R @ k, k, atol=1e-14)


def test_rot2_literal():
    assert np.allclose(rot2(np.pi / 2), [[0, -1], [1, 0]], atol=1e-15)
    assert np.allclose(rot2(np.pi / 2) @ [1, 0], [0, 1], atol=1e-15)  # +x toward +y: counterclockwise
    assert np.allclose(rot2(np.deg2rad(30)) @ [1, 0], [math.sqrt(3) / 2, 0.5], atol=1e-15)
    assert np.allclose(rot2(0.7) @ rot2(-0.7), np.eye(2), atol=1e-15)
    assert np.allclose(rot2(0.4), rotation_about([0, 0, 1], 0.4)[:2, :2], atol=1e-15)


# --------------------------------------------------------------------------- inclinometer (seed eq. 8)
def test_inclinometer_to_tilt_literal():
    t1, t2 = inclinometer_to_tilt(10.0, 4.0, 0.0)
    assert t1 == pytest.approx(10.0 * ARCSEC) and t2 == pytest.approx(-4.0 * ARCSEC)
    t1, t2 = inclinometer_to_tilt(10.0, 4.0, 90.0)  # theta1 = n, theta2 = m
    assert t1 == pytest.approx(4.0 * ARCSEC) and t2 == pytest.approx(10.0 * ARCSEC)
    t1, t2 = inclinometer_to_tilt(10.0, 4.0, 180.0)  # theta1 = -m, theta2 = n
    assert t1 == pytest.approx(-10.0 * ARCSEC) and t2 == pytest.approx(4.0 * ARCSEC)
    c = math.cos(np.deg2rad(30.0))
    t1, t2 = inclinometer_to_tilt(2.0, 0.0, 30.0)
    assert t1 == pytest.approx(2 * c * ARCSEC) and t2 == pytest.approx(1.0 * ARCSEC)


@settings(deadline=None)
@given(st.floats(-3600, 3600), st.floats(-3600, 3600), st.floats(-360, 360))
def test_tilt_to_inclinometer_inverts(m, n, phi):
    t1, t2 = inclinometer_to_tilt(m, n, phi)
    m2, n2 = tilt_to_inclinometer(t1, t2, phi)
    assert m2 == pytest.approx(m, abs=1e-9) and n2 == pytest.approx(n, abs=1e-9)
    # the total tilt is independent of phi (the matrix of eq. 8 is orthogonal)
    assert math.hypot(t1, t2) == pytest.approx(math.hypot(m, n) * ARCSEC, rel=1e-12, abs=1e-18)


# --------------------------------------------------------------------------- the 3-D tilt test
def _random_sky(rng, n=300, half_fov=0.03):
    v = np.column_stack([rng.uniform(-half_fov, half_fov, n), rng.uniform(-half_fov, half_fov, n), np.ones(n)])
    return v / np.linalg.norm(v, axis=1, keepdims=True)


def _tilted_camera(azimuth_rad, axis_azimuth_rad, tilt_rad):
    """Level camera axes (columns: camera x, y, z in ENU) and the same camera tilted about a horizontal axis."""
    level = rotation_about([0, 0, 1], azimuth_rad)  # camera x, y turned by the azimuth; z = up
    h = np.array([math.cos(axis_azimuth_rad), math.sin(axis_azimuth_rad), 0.0])
    tilted = rotation_about(h, tilt_rad) @ level
    theta1 = math.asin(tilted[2, 0])  # elevation of the tilted camera's +x axis
    theta2 = math.asin(tilted[2, 1])  # elevation of its +y axis
    return level, tilted, theta1, theta2


@settings(max_examples=60, deadline=None)
@given(
    azimuth=st.floats(0, 2 * np.pi),
    axis_azimuth=st.floats(0, 2 * np.pi),
    tilt_arcsec=st.floats(1.0, 60.0),
    sign=st.sampled_from([-1.0, 1.0]),
    seed=st.integers(0, 2**31),
)
def test_3d_tilt_correction_recovers_the_level_camera(azimuth, axis_azimuth, tilt_arcsec, sign, seed):
    rng = np.random.default_rng(seed)
    level, tilted, theta1, theta2 = _tilted_camera(azimuth, axis_azimuth, sign * tilt_arcsec * ARCSEC)
    enu = _random_sky(rng)
    level_px = project_camera(enu @ level, F_PX, P0)  # ENU -> camera frame: s_cam = axes^T s
    tilted_px = project_camera(enu @ tilted, F_PX, P0)
    assert np.max(np.abs(tilted_px - level_px)) > 0.1 * F_PX * tilt_arcsec * ARCSEC  # the tilt is visible
    corrected = level_pixels(tilted_px, theta1, theta2, F_PX, P0)
    assert np.max(np.abs(corrected - level_px)) < 1e-6 * PX
    seed_corr = seed_tilt_correction(tilted_px, theta1, theta2, F_PX, P0)
    assert np.max(np.abs(seed_corr - level_px)) < 1e-6 * PX
    back = unlevel_pixels(level_px, theta1, theta2, F_PX, P0)
    assert np.max(np.abs(back - tilted_px)) < 1e-6 * PX


@pytest.mark.parametrize("tilt_deg", [0.5, 2.0, 10.0])
def test_3d_tilt_correction_large_tilts(tilt_deg):
    """The rotation model is exact (not small-angle): it also holds for degrees of tilt."""
    rng = np.random.default_rng(7)
    level, tilted, theta1, theta2 = _tilted_camera(1.1, 0.4, tilt_deg * DEG)
    enu = _random_sky(rng, half_fov=0.02)
    enu = enu @ rotation_about([0.4, -0.9, 0], tilt_deg * DEG).T  # keep the stars in the tilted field
    level_px = project_camera(enu @ level, F_PX, P0)
    tilted_px = project_camera(enu @ tilted, F_PX, P0)
    assert np.max(np.abs(level_pixels(tilted_px, theta1, theta2, F_PX, P0) - level_px)) < 1e-6 * PX
    assert np.max(np.abs(seed_tilt_correction(tilted_px, theta1, theta2, F_PX, P0) - level_px)) < 1e-6 * PX


# inclinometer readings: exactly 0 or at least a micro-arcsecond (see the tiny-tilt test below)
tilt_arcsec = st.one_of(st.just(0.0), st.floats(1e-6, 60.0), st.floats(-60.0, -1e-6))


@settings(deadline=None)
@given(tilt_arcsec, tilt_arcsec, st.floats(-3000, 3000), st.floats(-3000, 3000))
def test_unlevel_inverts_level(t1_arcsec, t2_arcsec, dx, dy):
    xy = np.array([[P0[0] + dx, P0[1] + dy]])
    t1, t2 = t1_arcsec * ARCSEC, t2_arcsec * ARCSEC
    there = level_pixels(xy, t1, t2, F_PX, P0)
    assert np.allclose(unlevel_pixels(there, t1, t2, F_PX, P0), xy, atol=1e-7)
    assert np.allclose(seed_tilt_correction(xy, t1, t2, F_PX, P0), there, atol=1e-7)


def test_tiny_tilt_is_no_tilt():
    xy = np.array([[P0[0] + 100.0, P0[1] - 50.0]])
    with np.errstate(all="ignore"):
        out = level_pixels(xy, 0.0, 1e-200, F_PX, P0)
    assert np.allclose(out, xy, atol=1e-9)


def test_tilt_sign_raising_x_moves_corrected_points_toward_plus_x():
    """theta1 > 0 (the +x end raised): the zenith images at x0 - f theta1; correcting moves every
    point by about +f theta1 in x (and nothing in y)."""
    theta1 = 20.0 * ARCSEC
    xy = P0 + np.array([[0.0, 0.0], [1500.0, 0.0], [-1500.0, 800.0], [300.0, -1900.0]])
    corr = level_pixels(xy, theta1, 0.0, F_PX, P0)
    shift = corr - xy
    assert np.all(shift[:, 0] > 0)
    assert shift[0, 0] == pytest.approx(F_PX * math.tan(theta1), rel=1e-9)  # 6.4636 px
    assert F_PX * theta1 == pytest.approx(6.4636, abs=1e-3)
    assert np.allclose(shift[:, 0], F_PX * theta1, rtol=0.01)
    assert abs(shift[0, 1]) < 1e-9
    # theta2 > 0: the same toward +y
    corr = level_pixels(xy, 0.0, theta1, F_PX, P0)
    assert np.all(corr[:, 1] - xy[:, 1] > 0) and (corr - xy)[0, 1] == pytest.approx(F_PX * math.tan(theta1), rel=1e-9)
    # and the zenith of a camera raised at +x is imaged at x0 - f tan(theta1) (inverted image)
    _, tilted, t1, t2 = _tilted_camera(0.0, -np.pi / 2, theta1)  # about -y (south): raises +x (east)
    assert t1 == pytest.approx(theta1, rel=1e-12) and abs(t2) < 1e-15
    zen_px = project_camera(np.array([[0.0, 0.0, 1.0]]) @ tilted, F_PX, P0)[0]
    assert zen_px[0] == pytest.approx(P0[0] - F_PX * math.tan(theta1), rel=1e-12)
    assert np.allclose(level_pixels(zen_px[None], t1, t2, F_PX, P0), [P0], atol=1e-9)


def test_leveling_rotation_literal():
    assert np.array_equal(leveling_rotation(0.0, 0.0), np.eye(3))
    t = 1e-4
    R = leveling_rotation(t, 0.0)
    # the vertical seen by a camera raised at +x is (sin t, 0, cos t); it must go to +z
    assert np.allclose(R @ [math.sin(t), 0, math.cos(t)], [0, 0, 1], atol=1e-15)
    assert np.allclose(R, rotation_about([0, 1, 0], -t), atol=1e-15)  # about the CCD y axis
    with pytest.raises(CameraError):
        leveling_rotation(np.pi / 2, np.pi / 4)


def test_zero_tilt_is_identity_copy():
    xy = np.array([[1.0, 2.0], [3.0, 4.0]])
    out = level_pixels(xy, 0.0, 0.0, F_PX, P0)
    assert np.array_equal(out, xy) and out is not xy
    assert np.array_equal(seed_tilt_correction(xy, 0.0, 0.0, F_PX, P0), xy)


# --------------------------------------------------------------------------- CameraModel
def _cam(**kw):
    args = dict(focal_length_mm=600.0, pixel_size_um=9.0, width_px=640, height_px=480)
    args.update(kw)
    return CameraModel(**args)


def test_camera_model_derived_values():
    cam = _cam()
    assert np.array_equal(cam.center_px, [319.5, 239.5])
    assert np.array_equal(cam.principal_px, [319.5, 239.5])
    assert cam.focal_length_px == pytest.approx(600e3 / 9.0)
    assert cam.scale_arcsec_per_px == pytest.approx(9e-6 / 0.6 / ARCSEC)  # 3.094"/px
    assert cam.scale_arcsec_per_px == pytest.approx(3.0940, abs=1e-4)
    assert cam.half_diagonal_rad == pytest.approx(math.atan(400.0 / (600e3 / 9.0)))
    cam = _cam(principal_point_px=(330.0, 200.0))
    assert np.array_equal(cam.principal_px, [330.0, 200.0]) and np.array_equal(cam.center_px, [319.5, 239.5])
    assert np.array_equal(_cam(width_px=4096, height_px=4096).center_px, [2047.5, 2047.5])


@pytest.mark.parametrize("field,value", [
    ("focal_length_mm", -600.0), ("focal_length_mm", 0.0), ("focal_length_mm", float("nan")),
    ("focal_length_mm", float("inf")), ("focal_length_mm", "600"), ("pixel_size_um", 0.0),
    ("pixel_size_um", float("nan")), ("width_px", 0), ("width_px", -640), ("height_px", 0),
    ("width_px", 3.5), ("width_px", None), ("height_px", float("nan")),
])
def test_camera_model_rejects_impossible_values(field, value):
    with pytest.raises(CameraError) as err:
        _cam(**{field: value})
    msg = str(err.value)
    assert field in msg and repr(value) in msg
    assert isinstance(err.value, ValueError)


@pytest.mark.parametrize("pp", [(float("nan"), 1.0), (1.0,), (1.0, 2.0, 3.0), (float("inf"), 0.0)])
def test_camera_model_rejects_bad_principal_point(pp):
    with pytest.raises(CameraError, match="principal_point_px"):
        _cam(principal_point_px=pp)


def test_camera_model_rejects_nan_inclinometer_angle():
    with pytest.raises(CameraError, match="inclinometer_angle_deg"):
        _cam(inclinometer_angle_deg=float("nan"))


def test_camera_model_rejects_fractional_width():
    with pytest.raises(CameraError, match="width_px"):
        _cam(width_px=640.5)


def test_camera_model_accepts_numpy_integers():
    cam = _cam(width_px=np.int64(640), height_px=np.int32(480))
    assert np.array_equal(cam.center_px, [319.5, 239.5])


def test_camera_model_rejects_non_numeric_inclinometer_angle():
    with pytest.raises(CameraError, match="inclinometer_angle_deg"):
        _cam(inclinometer_angle_deg=None)
