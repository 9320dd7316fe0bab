"""Exact conversions between a site's local ENU frame, ITRS directions and latitude/longitude."""

from __future__ import annotations

import numpy as np

from ..units import ARCSEC


def enu_basis_itrs(lat_rad: float, lon_rad: float) -> np.ndarray:
    """Rows east, north, up of the local frame of ``(lat, lon)`` as ITRS unit vectors.

    ``enu = B @ v_itrs`` and ``v_itrs = enu @ B`` (B is orthonormal). The ERFA
    observed frame of :func:`dzc.astrometry.observed_enu` for a site is this
    frame (polar motion on), so directions move between trial sites exactly.
    """
    sl, cl = np.sin(lat_rad), np.cos(lat_rad)
    so, co = np.sin(lon_rad), np.cos(lon_rad)
    return np.array([
        [-so, co, 0.0],
        [-sl * co, -sl * so, cl],
        [cl * co, cl * so, sl],
    ])


def latlon_of_itrs(v_itrs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Latitude and longitude (radians) of ITRS directions (..., 3); longitude in (-pi, pi]."""
    v = np.asarray(v_itrs, float)
    lat = np.arctan2(v[..., 2], np.hypot(v[..., 0], v[..., 1]))
    lon = np.arctan2(v[..., 1], v[..., 0])
    return lat, lon


def tangent_to_latlon(d_rad: np.ndarray, basis: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Latitude and longitude (radians) of the directions whose standard coordinates about the
    zenith of the frame ``basis`` (rows east, north, up) are ``d_rad`` (..., 2) = (east, north)."""
    d = np.asarray(d_rad, float)
    enu = np.concatenate([d, np.ones(d.shape[:-1] + (1,))], axis=-1)
    enu /= np.linalg.norm(enu, axis=-1, keepdims=True)
    return latlon_of_itrs(enu @ basis)


def wrap_deg(angle_deg):
    """An angle difference in degrees wrapped to [-180, 180)."""
    return (np.asarray(angle_deg, float) + 180.0) % 360.0 - 180.0


def station_shift_arcsec(lat_deg: float, lon_deg: float, ref_lat_deg: float, ref_lon_deg: float) -> tuple[float, float]:
    """(north, east) arcsec from a reference position: ``dPhi`` and ``dLambda cos(ref Phi)``."""
    north = (lat_deg - ref_lat_deg) * 3600.0
    east = float(wrap_deg(lon_deg - ref_lon_deg)) * 3600.0 * np.cos(np.deg2rad(ref_lat_deg))
    return float(north), float(east)


def arcsec(rad):
    """Radians to arcseconds (scalars or arrays)."""
    return np.asarray(rad, float) / ARCSEC
