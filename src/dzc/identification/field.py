"""The catalog stars a frame can see: observed places and theoretical CCD coordinates."""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from ..astrometry import CONE_MARGIN_RAD, Corrections, Instant, Site, observed_enu, zenith_icrs
from ..camera import CameraModel
from ..catalog import Catalog
from ..units import DEG


@dataclass(frozen=True)
class FieldStars:
    """Catalog stars around a frame's prior pointing, brightest first.

    Attributes
    ----------
    catalog_index : (M,) rows of ``catalog.stars``
    ids : (M,) catalog ids (HIP number or Gaia source_id)
    mag : (M,) magnitudes
    enu : (M, 3) observed places (unit vectors, trial site ENU frame)
    center_enu : (3,) tangent point of ``XY``
    XY : (M, 2) theoretical CCD coordinates: tangent-plane (east', north') about
        ``center_enu`` times ``focal_length_px`` (seed eq. 2)
    focal_length_px : float
        Nominal focal length used for ``XY``.
    """

    catalog_index: np.ndarray
    ids: np.ndarray
    mag: np.ndarray
    enu: np.ndarray
    center_enu: np.ndarray
    XY: np.ndarray
    focal_length_px: float

    def __len__(self) -> int:
        return len(self.ids)

    def about(self, center_enu: np.ndarray) -> "FieldStars":
        """The same stars with their theoretical coordinates about another tangent point."""
        c = np.asarray(center_enu, float)
        c = c / np.linalg.norm(c)
        return replace(self, center_enu=c, XY=tangent_about(self.enu, c) * self.focal_length_px)


def tangent_basis(center_enu: np.ndarray) -> np.ndarray:
    """Rows east', north', centre: east' is ENU east made perpendicular to the centre."""
    c = np.asarray(center_enu, float)
    east = np.array([1.0, 0.0, 0.0]) - c[0] * c
    east /= np.linalg.norm(east)
    return np.vstack([east, np.cross(c, east), c])


def tangent_about(enu: np.ndarray, center_enu: np.ndarray) -> np.ndarray:
    """Gnomonic standard coordinates (N, 2) of unit vectors about ``center_enu``."""
    local = np.asarray(enu, float) @ tangent_basis(center_enu).T
    return local[:, :2] / local[:, 2:3]


def field_stars(
    catalog: Catalog,
    camera: CameraModel,
    instant: Instant,
    site: Site,
    *,
    prior_error_rad: float = 0.5 * DEG,
    mag_limit: float | None = None,
    corrections: Corrections = Corrections(),
) -> FieldStars:
    """Catalog stars within the field of a frame pointed at the site's zenith (up to ``prior_error_rad`` off)."""
    radius = camera.half_diagonal_rad + prior_error_rad + CONE_MARGIN_RAD
    idx = catalog.cone(zenith_icrs(instant, site, corrections), radius, mag_limit=mag_limit)
    stars = catalog.stars[idx]
    enu = observed_enu(stars, catalog.epoch_jyear, instant, site, corrections)
    zenith = np.array([0.0, 0.0, 1.0])
    f = camera.focal_length_px
    return FieldStars(
        catalog_index=idx,
        ids=np.asarray(stars["id"], np.int64),
        mag=np.asarray(stars["mag"], float),
        enu=enu,
        center_enu=zenith,
        XY=enu[:, :2] / enu[:, 2:3] * f,
        focal_length_px=f,
    )
