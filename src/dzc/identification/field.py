"""The catalog stars a frame can see: observed places and theoretical CCD coordinates."""

from __future__ import annotations

import math
from dataclasses import dataclass

import erfa
import numpy as np

from ..astrometry import (CONE_MARGIN_RAD, Corrections, Instant, Site, astrom_for, observed_enu_propagated, propagate,
                          zenith_icrs)
from ..camera import CameraModel, rotation_about, rotations_about
from ..catalog import Catalog, rows_of_ids
from ..units import DEG, EARTH_ROTATION_RAD_S
from .transform import frozen_instance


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

    def __getstate__(self) -> dict:
        # what identification keeps on a field (its catalog triangles) is rebuilt where needed, not shipped
        return {k: v for k, v in self.__dict__.items() if k != "_triangle_cache"}

    def index_of_id(self, ids) -> np.ndarray:
        """Indices of catalog ids in this field (``-1`` where not in it): :func:`dzc.catalog.rows_of_ids`."""
        order = np.argsort(self.ids, kind="stable")
        return rows_of_ids(order, self.ids[order], ids)

    def about(self, center_enu: np.ndarray) -> "FieldStars":
        """The same stars with their theoretical coordinates about another tangent point."""
        c = np.asarray(center_enu, float)
        c = c / math.sqrt(c.dot(c))  # np.linalg.norm's arithmetic, without its checks
        # (frozen_instance: a refinement re-centres once per frame; the triangles kept here are not carried)
        return frozen_instance(type(self), catalog_index=self.catalog_index, ids=self.ids, mag=self.mag, enu=self.enu,
                               center_enu=c, XY=tangent_about(self.enu, c) * self.focal_length_px,
                               focal_length_px=self.focal_length_px)


def tangent_basis(center_enu: np.ndarray) -> np.ndarray:
    """Rows east', north', centre: east' is ENU east made perpendicular to the centre."""
    c = np.asarray(center_enu, float)
    c0, c1, c2 = c.tolist()  # Python floats: the same operations, without a numpy scalar each
    east = np.array([1.0 - c0 * c0, 0.0 - c0 * c1, 0.0 - c0 * c2])
    east /= np.sqrt(np.dot(east, east))  # (np.dot: the same product as @, cheaper on small arrays)
    e0, e1, e2 = east.tolist()
    return np.array([[e0, e1, e2], [c1 * e2 - c2 * e1, c2 * e0 - c0 * e2, c0 * e1 - c1 * e0], [c0, c1, c2]])


def tangent_about(enu: np.ndarray, center_enu: np.ndarray) -> np.ndarray:
    """Gnomonic standard coordinates (N, 2) of unit vectors about ``center_enu``."""
    local = np.dot(np.asarray(enu, float), tangent_basis(center_enu).T)
    return local[:, :2] / local[:, 2:3]


@dataclass(frozen=True)
class SkyPatch:
    """Catalog stars around a site's zenith during a cycle, moved to the cycle's epoch once.

    Proper motion over a cycle (minutes) is far below a milliarcsecond, so the
    space motion is applied once; each frame then needs only the ERFA
    star-independent parameters and two vectorised calls (:meth:`field`).
    """

    catalog_index: np.ndarray
    ids: np.ndarray
    mag: np.ndarray
    ra_rad: np.ndarray
    dec_rad: np.ndarray
    parallax_arcsec: np.ndarray
    site: Site
    radius_rad: float
    corrections: Corrections
    astrom: np.ndarray  # ERFA star-independent parameters at the middle instant
    enu_mid: np.ndarray  # observed places (ENU unit vectors) at the middle instant

    def field(self, instant: Instant, camera: CameraModel, radius_rad: float | None = None) -> FieldStars:
        """The stars of this patch within ``radius_rad`` (default: the patch's) of the zenith at ``instant``.

        A frame whose pointing is already known (common stars) needs only the
        sensor's half-diagonal plus a small margin.

        The observed places are computed with ERFA once, at the patch's middle
        instant (``enu_mid``); a frame's places are those turned about the
        Earth's axis by the change of the Earth rotation angle (``erfa.aper13``
        gives it exactly). Over +-15 min the neglected changes (annual
        aberration, precession-nutation, diurnal aberration turning with the
        stars) stay below 10 mas, 0.003 px, far inside the identification
        tolerances. Positioning and the WCS recompute exact places per frame.
        """
        astrom = self.astrom.copy()
        ut1 = instant.utc2 + instant.dut1_s / 86400.0 if self.corrections.dut1 else instant.utc2
        turn = float(erfa.aper13(instant.utc1, ut1, astrom)["eral"] - self.astrom["eral"])
        # a fixed star's ENU direction turns by -turn about the axis (0, cos lat, sin lat)
        axis = np.array([0.0, np.cos(self.site.lat_rad), np.sin(self.site.lat_rad)])
        enu = self.enu_mid @ rotation_about(axis, -turn).T
        radius = self.radius_rad if radius_rad is None else min(radius_rad, self.radius_rad)
        keep = np.flatnonzero(enu[:, 2] >= np.cos(radius))
        enu = enu.take(keep, axis=0)  # (take: the rows, several times cheaper than enu[keep])
        f = camera.focal_length_px
        return FieldStars(
            catalog_index=self.catalog_index[keep],
            ids=self.ids[keep],
            mag=self.mag[keep],
            enu=enu,
            center_enu=np.array([0.0, 0.0, 1.0]),
            XY=enu[:, :2] / enu[:, 2:3] * f,
            focal_length_px=f,
        )

    def places(self, instants: list[Instant]) -> np.ndarray:
        """The patch's observed places (ENU unit vectors) at each of ``instants``, ``(K, M, 3)``: :meth:`field`'s
        turn about the Earth's axis, one ``erfa.aper13`` call and one matrix product for all of them."""
        utc1 = np.array([i.utc1 for i in instants])
        ut1 = np.array([i.utc2 + i.dut1_s / 86400.0 if self.corrections.dut1 else i.utc2 for i in instants])
        turn = erfa.aper13(utc1, ut1, self.astrom)["eral"] - self.astrom["eral"]
        axis = np.array([0.0, np.cos(self.site.lat_rad), np.sin(self.site.lat_rad)])
        return self.enu_mid @ np.swapaxes(rotations_about(axis, -turn), 1, 2)

    def fields(self, instants: list[Instant], camera: CameraModel, radius_rad: float | None = None,
               places: np.ndarray | None = None) -> list[FieldStars]:
        """:meth:`field` of many instants (a cycle's frames) at once, the same stars and places; ``places``:
        :meth:`places` of these instants when the caller has them (a cycle computes its frames' once)."""
        if not instants:
            return []
        enu_all = self.places(instants) if places is None else places
        radius = self.radius_rad if radius_rad is None else min(radius_rad, self.radius_rad)
        f = camera.focal_length_px
        # every frame's stars taken out of the (frames, stars) places at once; each field is its slice
        # (per frame, five fancy indexings and a division cost more than the rest of the call)
        keep = enu_all[:, :, 2] >= np.cos(radius)
        at = np.flatnonzero(keep)
        star = at % max(len(self.ids), 1)
        enu = enu_all.reshape(-1, 3).take(at, axis=0)
        XY = enu[:, :2] / enu[:, 2:3] * f
        rows, ids, mag = self.catalog_index.take(star), self.ids.take(star), self.mag.take(star)
        end = keep.sum(axis=1).cumsum().tolist()  # (sum, cumsum: count_nonzero's counts, without its Python layer)
        return [FieldStars(rows[a:b], ids[a:b], mag[a:b], enu[a:b], _ZENITH_ENU.copy(), XY[a:b], f)  # (each its own)
                for a, b in zip([0] + end[:-1], end)]


#: the tangent point of a field about the zenith (copied into each field: ``copy`` is cheaper than ``np.array``)
_ZENITH_ENU = np.array([0.0, 0.0, 1.0])

#: the written focal length may be this much too long (fraction): the patch is as wide as such a sensor sees
FOCAL_MARGIN = 0.1


def sky_patch(
    catalog: Catalog,
    camera: CameraModel,
    instants: list[Instant],
    site: Site,
    *,
    prior_error_rad: float = 0.5 * DEG,
    mag_limit: float | None = None,
    corrections: Corrections = Corrections(),
) -> SkyPatch:
    """Catalog stars that any frame of ``instants`` can see (pointing up to ``prior_error_rad`` off, the
    written focal length up to ``FOCAL_MARGIN`` too long)."""
    half_diag_px = 0.5 * np.hypot(camera.width_px, camera.height_px)
    radius = float(np.arctan(half_diag_px / (camera.focal_length_px * (1.0 - FOCAL_MARGIN)))) + prior_error_rad \
        + CONE_MARGIN_RAD
    # the zenith moves along a small circle at w cos(lat): the middle zenith and
    # half the duration bound the whole path
    ordered = sorted(instants, key=lambda i: i.utc1 + i.utc2)
    middle = ordered[len(ordered) // 2]
    astrom = astrom_for(middle, site, corrections)
    mid = zenith_icrs(middle, site, corrections, astrom)
    span_s = max(abs((i.utc1 - middle.utc1) + (i.utc2 - middle.utc2)) for i in ordered) * 86400.0
    spread = EARTH_ROTATION_RAD_S * 1.0028 * span_s * abs(np.cos(site.lat_rad)) + 1e-5
    idx = catalog.cone(mid, radius + spread, mag_limit=mag_limit)
    stars = catalog.stars[idx]
    # np.mean's numbers (its sum, then divided by the count) without its Python layers
    jyear = float(np.add.reduce(np.array([i.jyear for i in instants], float)) / len(instants))
    ra, dec, px = propagate(stars, catalog.epoch_jyear, jyear)
    enu_mid = observed_enu_propagated(ra, dec, px, middle, site, corrections, astrom)
    return SkyPatch(idx, np.asarray(stars["id"], np.int64), np.asarray(stars["mag"], float), ra, dec, px, site,
                    radius, corrections, astrom, enu_mid)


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
    """Catalog stars within the field of one frame pointed at the site's zenith (up to ``prior_error_rad`` off)."""
    patch = sky_patch(catalog, camera, [instant], site, prior_error_rad=prior_error_rad, mag_limit=mag_limit,
                      corrections=corrections)
    return patch.field(instant, camera)
