"""Camera model, gnomonic projection and tilt correction.

Pixel convention: 0-based, (0, 0) is the centre of the first pixel, x = column,
y = row (``img[y, x]``); the sensor centre is ((width-1)/2, (height-1)/2).

Camera frame: z points to the sky along the optical axis; the vector from the
projection centre to an image point is (x - x0, y - y0, -f), so the image is
inverted: a star of camera-frame direction s lands at
``(x0, y0) - f * (s_x, s_y) / s_z``.

Tangent-plane ("theoretical CCD") coordinates: standard coordinates
``xi`` (east), ``eta`` (north) about the trial zenith, times the focal length
in pixels (seed eq. 2, corrected).
"""

from __future__ import annotations

from dataclasses import dataclass
from itertools import accumulate

import numpy as np

from .errors import DzcError
from .units import ARCSEC


class CameraError(DzcError, ValueError):
    """Impossible camera parameters."""


@dataclass(frozen=True)
class CameraModel:
    """Nominal camera geometry.

    Attributes
    ----------
    focal_length_mm, pixel_size_um : float
    width_px, height_px : int
    principal_point_px : (float, float) or None
        Where the optical axis meets the sensor; the sensor centre when None.
    inclinometer_angle_deg : float
        phi of seed eq. 8, the angle of the inclinometer m axis from the CCD x axis.
    distortion : Distortion or None
        The lens distortion (:class:`Distortion`) about the principal point; measured pixels are
        undistorted with it before anything else (None: an ideal lens, or one dzc is to fit).
    """

    focal_length_mm: float
    pixel_size_um: float
    width_px: int
    height_px: int
    principal_point_px: tuple[float, float] | None = None
    inclinometer_angle_deg: float = 0.0
    distortion: "Distortion | None" = None  # lens distortion about the principal point (None: none known)

    def __post_init__(self) -> None:
        checks = {
            "focal_length_mm": (self.focal_length_mm, 1.0, 1e5),
            "pixel_size_um": (self.pixel_size_um, 0.1, 1e3),
            "width_px": (self.width_px, 16, 1e6),
            "height_px": (self.height_px, 16, 1e6),
        }
        for name, (value, lo, hi) in checks.items():
            if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)) \
                    or not np.isfinite(value) or not lo <= value <= hi:
                raise CameraError(f"camera {name} = {value!r} is impossible (expected {lo:g} to {hi:g})")
            if name.endswith("_px") and value != int(value):
                raise CameraError(f"camera {name} = {value!r} is not a whole number of pixels")
        if self.principal_point_px is not None:
            pp = np.asarray(self.principal_point_px, float)
            if pp.shape != (2,) or not np.all(np.isfinite(pp)):
                raise CameraError(f"camera principal_point_px = {self.principal_point_px!r} must be two finite numbers")
        angle = self.inclinometer_angle_deg
        if isinstance(angle, bool) or not isinstance(angle, (int, float, np.integer, np.floating)) or not np.isfinite(angle):
            raise CameraError(f"camera inclinometer_angle_deg = {self.inclinometer_angle_deg!r} must be finite")
        if self.distortion is not None and not isinstance(self.distortion, Distortion):
            raise CameraError(f"camera distortion = {self.distortion!r} must be a dzc.camera.Distortion")

    @property
    def focal_length_px(self) -> float:
        return self.focal_length_mm * 1000.0 / self.pixel_size_um

    @property
    def center_px(self) -> np.ndarray:
        return np.array([(self.width_px - 1) / 2.0, (self.height_px - 1) / 2.0])

    @property
    def principal_px(self) -> np.ndarray:
        if self.principal_point_px is None:
            return self.center_px
        return np.asarray(self.principal_point_px, float)

    @property
    def half_diagonal_rad(self) -> float:
        return float(np.arctan(0.5 * np.hypot(self.width_px, self.height_px) / self.focal_length_px))

    @property
    def scale_arcsec_per_px(self) -> float:
        return 1.0 / self.focal_length_px / ARCSEC


# --------------------------------------------------------------------------- projection
def gnomonic(ra_rad, dec_rad, ra0_rad: float, dec0_rad: float) -> tuple[np.ndarray, np.ndarray]:
    """Standard coordinates (xi, eta) of (ra, dec) about the tangent point (ra0, dec0).

    The seed's eq. 1 is garbled; this is the standard gnomonic (TAN) projection::

        D   = sin d0 sin d + cos d0 cos d cos(a - a0)
        xi  = cos d sin(a - a0) / D
        eta = (cos d0 sin d - sin d0 cos d cos(a - a0)) / D
    """
    ra = np.asarray(ra_rad, float)
    dec = np.asarray(dec_rad, float)
    dra = ra - ra0_rad
    cd, sd = np.cos(dec), np.sin(dec)
    denom = np.sin(dec0_rad) * sd + np.cos(dec0_rad) * cd * np.cos(dra)
    xi = cd * np.sin(dra) / denom
    eta = (np.cos(dec0_rad) * sd - np.sin(dec0_rad) * cd * np.cos(dra)) / denom
    return xi, eta


def tangent_from_enu(enu: np.ndarray) -> np.ndarray:
    """Standard coordinates (N, 2) = (east, north) / up of ENU vectors about the zenith."""
    enu = np.asarray(enu, float)
    return enu[..., :2] / enu[..., 2:3]


def enu_from_tangent(xi_eta: np.ndarray) -> np.ndarray:
    """ENU unit vectors of standard coordinates about the zenith."""
    xi_eta = np.asarray(xi_eta, float)
    v = np.concatenate([xi_eta, np.ones(xi_eta.shape[:-1] + (1,))], axis=-1)
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def project_camera(direction_cam: np.ndarray, focal_length_px: float, principal_px,
                   distortion: "Distortion | None" = None) -> np.ndarray:
    """Pixel positions (N, 2) of camera-frame directions (inverted image: ``p0 - f (s_x, s_y) / s_z``).

    With a ``distortion`` (:class:`Distortion`) the ideal pixels are then distorted as the lens does.
    """
    d = np.asarray(direction_cam, float)
    xy = np.asarray(principal_px, float) - focal_length_px * d[..., :2] / d[..., 2:3]
    if distortion:
        xy = distort_pixels(xy, distortion, focal_length_px, principal_px).reshape(xy.shape)
    return xy


def camera_ray(xy_px: np.ndarray, focal_length_px: float, principal_px,
               distortion: "Distortion | None" = None) -> np.ndarray:
    """Unit sky directions (camera frame) of pixel positions: the inverse of :func:`project_camera`."""
    xy = np.asarray(xy_px, float)
    if distortion:
        xy = undistort_pixels(xy, distortion, focal_length_px, principal_px).reshape(xy.shape)
    d = xy - np.asarray(principal_px, float)
    v = np.concatenate([-d, np.full(d.shape[:-1] + (1,), focal_length_px)], axis=-1)
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


# --------------------------------------------------------------------------- rotations
def rotation_about(axis: np.ndarray, angle_rad: float) -> np.ndarray:
    """Right-handed rotation matrix (Rodrigues) turning vectors by ``angle_rad`` about ``axis``."""
    x, y, z = np.asarray(axis, float) / np.sqrt(np.dot(axis, axis))
    c, s = np.cos(angle_rad), np.sin(angle_rad)
    t = 1.0 - c
    return np.array([
        [c + x * x * t, x * y * t - z * s, x * z * t + y * s],
        [y * x * t + z * s, c + y * y * t, y * z * t - x * s],
        [z * x * t - y * s, z * y * t + x * s, c + z * z * t],
    ])


def rotations_about(axis: np.ndarray, angle_rad: np.ndarray) -> np.ndarray:
    """:func:`rotation_about` for one axis and many angles at once, ``(K, 3, 3)`` (the same formula)."""
    x, y, z = np.asarray(axis, float) / np.sqrt(np.dot(axis, axis))
    angle_rad = np.asarray(angle_rad, float)
    c, s = np.cos(angle_rad), np.sin(angle_rad)
    t = 1.0 - c
    out = np.empty((len(c), 3, 3))
    out[:, 0, 0], out[:, 0, 1], out[:, 0, 2] = c + x * x * t, x * y * t - z * s, x * z * t + y * s
    out[:, 1, 0], out[:, 1, 1], out[:, 1, 2] = y * x * t + z * s, c + y * y * t, y * z * t - x * s
    out[:, 2, 0], out[:, 2, 1], out[:, 2, 2] = z * x * t - y * s, z * y * t + x * s, c + z * z * t
    return out


def rot2(angle_rad: float) -> np.ndarray:
    """2-D counterclockwise rotation (from +x toward +y)."""
    c, s = np.cos(angle_rad), np.sin(angle_rad)
    return np.array([[c, -s], [s, c]])


# --------------------------------------------------------------------------- tilt
def inclinometer_to_tilt(m_arcsec, n_arcsec, inclinometer_angle_deg: float) -> tuple[float, float]:
    """CCD axis elevations (theta1, theta2) in radians from inclinometer outputs (seed eq. 8).

    ``theta1 = m cos(phi) + n sin(phi)``, ``theta2 = m sin(phi) - n cos(phi)``.
    """
    theta1, theta2 = inclinometer_to_tilt_many(m_arcsec, n_arcsec, inclinometer_angle_deg)
    return float(theta1), float(theta2)


def inclinometer_to_tilt_many(m_arcsec, n_arcsec, inclinometer_angle_deg: float) -> tuple:
    """:func:`inclinometer_to_tilt` of arrays of inclinometer outputs (numpy arrays or scalars, the same
    shape), element by element: ``(theta1, theta2)`` arrays in radians."""
    phi = np.deg2rad(inclinometer_angle_deg)
    theta1 = m_arcsec * np.cos(phi) + n_arcsec * np.sin(phi)
    theta2 = m_arcsec * np.sin(phi) - n_arcsec * np.cos(phi)
    return theta1 * ARCSEC, theta2 * ARCSEC


def tilt_to_inclinometer(theta1_rad: float, theta2_rad: float, inclinometer_angle_deg: float) -> tuple[float, float]:
    """Inverse of :func:`inclinometer_to_tilt` (the matrix of eq. 8 is its own inverse); arcsec."""
    phi = np.deg2rad(inclinometer_angle_deg)
    t1, t2 = theta1_rad / ARCSEC, theta2_rad / ARCSEC
    return float(t1 * np.cos(phi) + t2 * np.sin(phi)), float(t1 * np.sin(phi) - t2 * np.cos(phi))


def leveling_rotation(theta1_rad: float, theta2_rad: float) -> np.ndarray:
    """Rotation taking camera-frame vectors of a tilted CCD to those of the level CCD.

    ``theta1``, ``theta2`` are the elevations of the CCD +x and +y axes above the
    horizontal plane (positive raised). The vertical seen from the tilted camera
    is ``u = (sin theta1, sin theta2, cos theta)`` with
    ``sin theta = sqrt(sin^2 theta1 + sin^2 theta2)`` (seed eq. 9, errata of eq. 10).
    The level frame is reached by the smallest rotation, about the line where the
    CCD plane meets the horizontal plane (seed's y_F axis, eqs. 11-12), that
    carries ``u`` to +z.
    """
    s1, s2 = np.sin(theta1_rad), np.sin(theta2_rad)
    sin_theta = np.hypot(s1, s2)
    if sin_theta < 1e-15:  # below any real tilt; the axis would underflow
        return np.eye(3)
    if sin_theta >= 1.0:
        raise CameraError(f"tilt of {np.rad2deg(np.arcsin(min(sin_theta, 1)))} deg is impossible")
    # axis = up_cam x z = (s2, -s1, 0)
    return rotation_about(np.array([s2, -s1, 0.0]), float(np.arcsin(sin_theta)))


def level_pixels(xy_px: np.ndarray, theta1_rad: float, theta2_rad: float, focal_length_px: float, principal_px) -> np.ndarray:
    """Tilt correction (seed eq. 14, corrected): measured pixels -> pixels of the level CCD.

    Turns each ray about the projection centre with :func:`leveling_rotation`.
    """
    xy = np.asarray(xy_px, float)
    if theta1_rad == 0.0 and theta2_rad == 0.0:
        return xy.copy()
    return _turn_rays(xy, leveling_rotation(theta1_rad, theta2_rad), focal_length_px, principal_px)


def _turn_rays(xy: np.ndarray, rotation: np.ndarray, f: float, principal_px) -> np.ndarray:
    """Pixels of the rays of ``xy`` (..., 2) turned by ``rotation`` (..., 3, 3, broadcast against
    ``xy``'s leading axes) about the projection centre (unnormalised rays)."""
    pp = np.asarray(principal_px, float)
    dx, dy = pp[0] - xy[..., 0], pp[1] - xy[..., 1]  # ray = (-(x - x0), -(y - y0), f)
    r = rotation
    rx = r[..., 0, 0] * dx + r[..., 0, 1] * dy + r[..., 0, 2] * f
    ry = r[..., 1, 0] * dx + r[..., 1, 1] * dy + r[..., 1, 2] * f
    rz = r[..., 2, 0] * dx + r[..., 2, 1] * dy + r[..., 2, 2] * f
    return np.stack([pp[0] - f * rx / rz, pp[1] - f * ry / rz], axis=-1)


def level_pixels_frames(xy_px: np.ndarray, tilts_rad, focal_length_px: float, principal_px) -> np.ndarray:
    """:func:`level_pixels` of the padded rows of several tilted frames at once (a zero tilt is level_pixels' exact
    copy, not this): ``xy_px`` (F, S, 2), ``tilts_rad``
    (theta1, theta2) per frame; :func:`leveling_rotation` and :func:`_turn_rays` broadcast over the frames,
    so the pixels are those of the frame-by-frame calls to the bit (:func:`level_pixels_many` is another
    rotation formula, to 1e-9 px)."""
    xy = np.asarray(xy_px, float)
    rotations = np.stack([leveling_rotation(t1, t2) for t1, t2 in tilts_rad]) if len(xy) else np.zeros((0, 3, 3))
    return _turn_rays(xy, rotations[:, None], focal_length_px, principal_px)  # (F, 1, 3, 3): one per frame


def unlevel_pixels(xy_px: np.ndarray, theta1_rad: float, theta2_rad: float, focal_length_px: float, principal_px) -> np.ndarray:
    """Inverse of :func:`level_pixels`: level-CCD pixels -> pixels of the tilted CCD."""
    xy = np.asarray(xy_px, float)
    if theta1_rad == 0.0 and theta2_rad == 0.0:
        return xy.copy()
    return _turn_rays(xy, leveling_rotation(theta1_rad, theta2_rad).T, focal_length_px, principal_px)


def seed_tilt_correction(xy_px: np.ndarray, theta1_rad: float, theta2_rad: float, focal_length_px: float, principal_px) -> np.ndarray:
    """Seed eqs. 9-14 as printed, with the errata fixed (eq. 10 denominator, eq. 14 y_S, atan2).

    Kept as an independent formula to test :func:`level_pixels` against.
    ``alpha`` is the angle from the CCD x axis to the steepest-ascent axis x_F.
    """
    xy = np.asarray(xy_px, float) - np.asarray(principal_px, float)
    s1, s2 = np.sin(theta1_rad), np.sin(theta2_rad)
    sin_theta = np.hypot(s1, s2)
    if sin_theta == 0.0:
        return np.asarray(xy_px, float).copy()
    theta = np.arcsin(sin_theta)
    alpha = np.arctan2(s2, s1)  # steepest ascent direction in the CCD plane
    ca, sa = np.cos(alpha), np.sin(alpha)
    x_f = ca * xy[:, 0] + sa * xy[:, 1]  # eq. 11
    y_f = -sa * xy[:, 0] + ca * xy[:, 1]
    f = focal_length_px
    # The steepest-ascent axis is raised by theta: the level frame sees the image
    # vector (x_F, y_F, -f) turned down about y_F (eqs. 12-14).
    denom = x_f * np.sin(theta) - f * np.cos(theta)
    x_s = -f * (x_f * np.cos(theta) + f * np.sin(theta)) / denom
    y_s = -f * y_f / denom
    out = np.stack([ca * x_s - sa * y_s, sa * x_s + ca * y_s], axis=-1)
    return out + np.asarray(principal_px, float)


def level_pixels_many(xy_list: list[np.ndarray], tilts_rad: list[tuple[float, float]], focal_length_px: float,
                      principal_px) -> list[np.ndarray]:
    """:func:`level_pixels` for many frames at once (one vectorised pass over all their pixels)."""
    if not xy_list:
        return []
    t = np.asarray(tilts_rad, float).reshape(-1, 2)
    s1, s2 = np.sin(t[:, 0]), np.sin(t[:, 1])
    sin_theta = np.hypot(s1, s2)
    if (sin_theta >= 1.0).any():
        raise CameraError(f"tilt of {np.rad2deg(np.arcsin(min(sin_theta.max(), 1)))} deg is impossible")
    level = sin_theta >= 1e-15
    # Rodrigues about the unit axis (s2, -s1, 0) / sin(theta) by theta (see leveling_rotation)
    ax = np.where(level, s2 / np.where(level, sin_theta, 1.0), 0.0)
    ay = np.where(level, -s1 / np.where(level, sin_theta, 1.0), 0.0)
    c = np.sqrt(1.0 - sin_theta**2)
    s, k = sin_theta, 1.0 - np.sqrt(1.0 - sin_theta**2)
    # the nine matrix elements one row each (row 3 i + j: element i, j), repeated for each frame's pixels:
    # every product below then runs along a contiguous row
    rot = np.empty((9, len(t)))
    rot[0] = c + ax * ax * k
    rot[1] = ax * ay * k
    rot[2] = ay * s
    rot[3] = ax * ay * k
    rot[4] = c + ay * ay * k
    rot[5] = -ax * s
    rot[6] = -ay * s
    rot[7] = ax * s
    rot[8] = c
    counts = [len(x) for x in xy_list]
    xy = np.concatenate([np.asarray(x, float).reshape(-1, 2) for x in xy_list])
    r = rot.repeat(counts, axis=1)
    pp = np.asarray(principal_px, float)
    f = focal_length_px
    dx, dy = pp[0] - xy[:, 0], pp[1] - xy[:, 1]
    rx = r[0] * dx + r[1] * dy + r[2] * f
    ry = r[3] * dx + r[4] * dy + r[5] * f
    rz = r[6] * dx + r[7] * dy + r[8] * f
    out = np.empty((len(xy), 2))  # (column_stack's array, written column by column)
    out[:, 0], out[:, 1] = pp[0] - f * rx / rz, pp[1] - f * ry / rz
    end = list(accumulate(counts))  # each frame's rows a view, as np.split gives them (slices: cheaper)
    return [out[a:b] for a, b in zip([0] + end[:-1], end)]


# --------------------------------------------------------------------------- distortion
@dataclass(frozen=True)
class Distortion:
    """Brown-Conrady lens distortion (radial k1, k2; decentering p1, p2), fixed to the camera.

    Defined on the ideal (distortion-free) pixel ``(x, y)`` about the principal point
    ``(x0, y0)``, normalised by the focal length in pixels ``f``: ``u = (x - x0) / f``,
    ``v = (y - y0) / f``, ``r2 = u^2 + v^2``. The measured pixel is ``(x0, y0) + f (u', v')``::

        u' = u (1 + k1 r2 + k2 r2^2) + 2 p1 u v + p2 (r2 + 2 u^2)
        v' = v (1 + k1 r2 + k2 r2^2) + p1 (r2 + 2 v^2) + 2 p2 u v

    (OpenCV's formula with its ``x' = (x - cx) / fx`` read as dzc's pixel offsets). ``k1 > 0`` pushes
    stars outward (pincushion), ``k1 < 0`` inward (barrel). All coefficients are dimensionless.
    """

    k1: float = 0.0
    k2: float = 0.0
    p1: float = 0.0
    p2: float = 0.0

    NAMES = ("k1", "k2", "p1", "p2")

    def __post_init__(self) -> None:
        for name in self.NAMES:
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)) \
                    or not np.isfinite(value) or abs(value) > 1e12:
                raise CameraError(f"distortion {name} = {value!r} must be a finite number")

    @property
    def coefficients(self) -> np.ndarray:
        """``(k1, k2, p1, p2)``."""
        return np.array([self.k1, self.k2, self.p1, self.p2], float)

    @classmethod
    def from_coefficients(cls, values) -> "Distortion":
        """From ``(k1, k2[, p1, p2])`` (missing ones zero)."""
        v = [float(x) for x in values] + [0.0] * (4 - len(values))
        if len(v) != 4:
            raise CameraError(f"distortion needs 1 to 4 coefficients (k1 k2 p1 p2), got {len(values)}")
        return cls(*v)

    def __bool__(self) -> bool:
        return bool(np.any(self.coefficients != 0.0))

    def to_document(self) -> dict:
        return {name: float(getattr(self, name)) for name in self.NAMES}


def distortion_basis(xy_px: np.ndarray, focal_length_px: float, principal_px) -> np.ndarray:
    """Pixel displacements (N, 2, 4) per unit of (k1, k2, p1, p2) at ideal pixels ``xy_px``.

    The displacement of :class:`Distortion` is linear in its coefficients:
    ``measured - ideal = distortion_basis(ideal) @ coefficients``.
    """
    f = float(focal_length_px)
    d = (np.asarray(xy_px, float).reshape(-1, 2) - np.asarray(principal_px, float)) / f
    u, v = d[:, 0], d[:, 1]
    r2 = u * u + v * v
    out = np.empty((len(d), 2, 4))
    out[:, 0] = np.column_stack([u * r2, u * r2 * r2, 2 * u * v, r2 + 2 * u * u])
    out[:, 1] = np.column_stack([v * r2, v * r2 * r2, r2 + 2 * v * v, 2 * u * v])
    return out * f


def distort_pixels(xy_px: np.ndarray, distortion: Distortion | None, focal_length_px: float, principal_px) -> np.ndarray:
    """Measured pixels of ideal pixels (N, 2): the lens's distortion applied."""
    xy = np.asarray(xy_px, float).reshape(-1, 2)
    if not distortion:
        return xy.copy()
    return xy + distortion_basis(xy, focal_length_px, principal_px) @ distortion.coefficients


#: undistortion stops when the ideal pixel moves by less than this (pixels)
UNDISTORT_TOL_PX = 1e-9


def undistort_pixels(xy_px: np.ndarray, distortion: Distortion | None, focal_length_px: float, principal_px,
                     max_iterations: int = 50) -> np.ndarray:
    """Ideal pixels of measured pixels (N, 2): the inverse of :func:`distort_pixels`.

    Newton iterations on ``distort(ideal) = measured`` (numerical Jacobian-free: the
    displacement's Jacobian is written out), converging to :data:`UNDISTORT_TOL_PX`
    for any distortion a real lens has (a few percent at the corners).
    """
    xy = np.asarray(xy_px, float).reshape(-1, 2)
    if not distortion or len(xy) == 0:
        return xy.copy()
    f = float(focal_length_px)
    pp = np.asarray(principal_px, float)
    k1, k2, p1, p2 = distortion.coefficients
    ideal = xy.copy()
    for _ in range(max_iterations):
        resid = distort_pixels(ideal, distortion, f, pp) - xy
        u, v = ((ideal - pp) / f).T
        r2 = u * u + v * v
        radial = 1 + k1 * r2 + k2 * r2 * r2
        dradial = 2 * k1 + 4 * k2 * r2  # d(radial)/d(r2) * 2
        j00 = radial + u * u * dradial + 2 * p1 * v + 6 * p2 * u
        j01 = u * v * dradial + 2 * p1 * u + 2 * p2 * v
        j10 = u * v * dradial + 2 * p1 * u + 2 * p2 * v
        j11 = radial + v * v * dradial + 6 * p1 * v + 2 * p2 * u
        det = j00 * j11 - j01 * j10
        step = np.column_stack([(j11 * resid[:, 0] - j01 * resid[:, 1]) / det,
                                (-j10 * resid[:, 0] + j00 * resid[:, 1]) / det])
        ideal -= step
        if np.max(np.abs(step)) < UNDISTORT_TOL_PX:
            break
    return ideal


def corner_radius_px(camera: CameraModel, principal_px=None) -> float:
    """Distance (pixels) from the principal point to the farthest sensor corner."""
    pp = camera.principal_px if principal_px is None else np.asarray(principal_px, float)
    corners = np.array([[0, 0], [camera.width_px - 1, 0], [0, camera.height_px - 1],
                        [camera.width_px - 1, camera.height_px - 1]], float)
    return float(np.max(np.hypot(*(corners - pp).T)))


def radial_k1_for_corner(camera: CameraModel, corner_px: float, focal_length_px: float | None = None) -> float:
    """``k1`` of a pure radial distortion that moves the farthest corner by ``corner_px`` pixels (outward > 0)."""
    f = camera.focal_length_px if focal_length_px is None else float(focal_length_px)
    r = corner_radius_px(camera)
    return float(corner_px / (r * (r / f) ** 2))


def corner_displacement_px(distortion: Distortion | None, camera: CameraModel,
                           focal_length_px: float | None = None) -> float:
    """Largest displacement (pixels) the distortion gives at the sensor's four corners."""
    if not distortion:
        return 0.0
    f = camera.focal_length_px if focal_length_px is None else float(focal_length_px)
    corners = np.array([[0, 0], [camera.width_px - 1, 0], [0, camera.height_px - 1],
                        [camera.width_px - 1, camera.height_px - 1]], float)
    shift = distortion_basis(corners, f, camera.principal_px) @ distortion.coefficients
    return float(np.max(np.hypot(*shift.T)))
