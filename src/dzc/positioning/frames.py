"""Per-frame part of positioning: level pixels, exact observed places, affine fits, the frame zeniths.

All frames of a cycle are handled at once on padded (frames, stars) arrays.
"""

from __future__ import annotations

from dataclasses import dataclass

import erfa
import numpy as np

from ..astrometry import Corrections, Instant, Site, TimeError, astrom_for, instant_from_iso, propagate
from ..camera import inclinometer_to_tilt, level_pixels_frames
from ..catalog import Catalog
from ..identification.transform import AFFINE_PARAMS, affine_batch, residual_rms
from ..units import ARCSEC, MAS
from .results import FramePosition, PositioningConfig

_LN4 = 2.0 * np.log(2.0)  # median of a chi-square with 2 degrees of freedom
_MIN_SIGMA_PX = 1e-3  # floor of the robust clipping scale: noise-free data are not clipped on rounding
_MAX_FLOAT = float(np.finfo(float).max)  # where np.nan_to_num puts an infinity


@dataclass(frozen=True)
class PreparedFrames:
    """The identified stars of the usable frames, padded to ``(F, S)``.

    Attributes
    ----------
    positions : (F,) frame positions
    instants : per frame
    valid : (F, S) bool, real stars
    xy_px : (F, S, 2) measured pixels
    ra_rad, dec_rad, parallax_arcsec : (F, S) ICRS places moved to each frame's instant
    tilt_arcsec : per frame (theta1, theta2) used for the tilt correction (arcsec), or None
    star_frame, star_slot : frame and slot of each valid star (flat order)
    """

    positions: np.ndarray
    instants: tuple[Instant, ...]
    valid: np.ndarray
    xy_px: np.ndarray
    ra_rad: np.ndarray
    dec_rad: np.ndarray
    parallax_arcsec: np.ndarray
    tilt_arcsec: tuple
    star_frame: np.ndarray
    star_slot: np.ndarray
    ids: np.ndarray | None = None  # (F, S) catalog ids (0 where padded)
    #: (F, S) per-axis position error (rad) of stars without a known proper motion at the frame's epoch
    #: (``pm_sigma_mas_yr`` times the years from the catalog epoch), 0 for the others
    epoch_sigma_rad: np.ndarray | None = None

    def __len__(self) -> int:
        return len(self.positions)

    def _tilted(self) -> list:
        """``(frame, theta1, theta2)`` (radians) of the frames with a nonzero tilt (a zero tilt: the pixels as
        they are)."""
        tilts = [(k, t[0] * ARCSEC, t[1] * ARCSEC) for k, t in enumerate(self.tilt_arcsec) if t is not None]
        return [(k, t1, t2) for k, t1, t2 in tilts if t1 != 0.0 or t2 != 0.0]

    @property
    def is_level(self) -> bool:
        """Whether no frame has a tilt to correct: :meth:`level_px` is then a copy of ``xy_px``."""
        return not self._tilted()

    def level_px(self, focal_length_px: float, principal_px: np.ndarray) -> np.ndarray:
        """Level pixels (F, S, 2): :func:`dzc.camera.level_pixels` with each frame's tilt.

        The focal length is the one the affine fits measure (after the first pass):
        the image of a tilt of theta moves by ``f theta``, so a 1 % error of the
        nominal focal length would leave 1 % of each frame's tilt in its zenith.
        """
        out = self.xy_px.copy()
        tilted = self._tilted()
        if tilted:  # all frames at once (a frame's stars are the first valid[k].sum() of its row)
            rows = np.array([k for k, _t1, _t2 in tilted])
            level = level_pixels_frames(self.xy_px[rows], [(t1, t2) for _k, t1, t2 in tilted], focal_length_px,
                                      principal_px)
            stars = np.arange(out.shape[1]) < self.valid[rows].sum(axis=1)[:, None]
            sub = out[rows]
            sub[stars] = level[stars]
            out[rows] = sub
        return out


def prepare_frames(cycle, result, catalog: Catalog, config: PositioningConfig):
    """Measured pixels, tilts and catalog places (moved to each frame's instant) of each identified frame.

    Returns ``(PreparedFrames, skipped)``; ``skipped`` maps position -> FramePosition of frames
    that cannot give a zenith.
    """
    camera = cycle.camera
    by_pos = {fr.position: fr for fr in result.frames}
    skipped: dict[int, FramePosition] = {}
    rows = []
    for frame in cycle.frames:
        fr = by_pos.get(frame.position)

        def skip(reason: str) -> None:
            skipped[frame.position] = FramePosition(frame.position, "skipped", reason)

        if fr is None:
            skip("not in the cycle result")
            continue
        if frame.failure is not None or fr.status != "identified":
            skip(f"not identified: {fr.reason or frame.failure}")
            continue
        ids = np.asarray(fr.ids, np.int64)
        det = np.nonzero(ids)[0]
        cat = catalog.index_of_id(ids[det])
        det, cat = det[cat >= 0], cat[cat >= 0]
        if len(det) < config.min_stars:
            skip(f"only {len(det)} identified stars (need {config.min_stars})")
            continue
        try:
            instant = instant_from_iso(frame.time_utc)
        except TimeError as exc:
            skip(str(exc))
            continue
        xy = np.asarray(frame.xy_px, float)[det]
        tilt = None
        if config.use_tilt and frame.tilt_arcsec is not None:
            t1, t2 = inclinometer_to_tilt(frame.tilt_arcsec[0], frame.tilt_arcsec[1], camera.inclinometer_angle_deg)
            tilt = (t1 / ARCSEC, t2 / ARCSEC)
        rows.append((frame.position, instant, xy, tilt, ids[det], cat))
    return _padded(rows, catalog, config), skipped


def _padded(rows: list, catalog: Catalog, config: PositioningConfig) -> PreparedFrames:
    """The :class:`PreparedFrames` of the frames' ``(position, instant, xy, tilt, ids, catalog rows)``.

    The space motion of every frame's stars is one call (each star to its frame's instant:
    :func:`dzc.astrometry.propagate` is element-wise and broadcasts the epoch), not one per frame: the
    same numbers.
    """
    n_frames = len(rows)
    counts = np.array([len(r[2]) for r in rows], int)
    n_max = int(counts.max()) if n_frames else 0
    valid = np.arange(n_max) < counts[:, None]
    xy_px = np.zeros((n_frames, n_max, 2))
    ra = np.zeros((n_frames, n_max))
    dec = np.zeros((n_frames, n_max))
    px = np.zeros((n_frames, n_max))
    star_ids = np.zeros((n_frames, n_max), np.int64)
    ep_sigma = np.zeros((n_frames, n_max))
    if n_frames:
        cat = np.concatenate([r[5] for r in rows])
        jyear = np.repeat(np.array([r[1].jyear for r in rows], float), counts)
        ra[valid], dec[valid], px[valid] = propagate(catalog.stars[cat], catalog.epoch_jyear, jyear)
        years = np.abs(jyear - catalog.epoch_jyear)
        ep_sigma[valid] = np.where(catalog.pm_known(cat), 0.0, config.quality.pm_sigma_mas_yr * years * MAS)
        xy_px[valid] = np.concatenate([r[2] for r in rows])
        star_ids[valid] = np.concatenate([r[4] for r in rows])
    star_frame, star_slot = np.nonzero(valid)
    return PreparedFrames(
        positions=np.array([r[0] for r in rows], int), instants=tuple(r[1] for r in rows), valid=valid,
        xy_px=xy_px, ra_rad=ra, dec_rad=dec, parallax_arcsec=px, tilt_arcsec=tuple(r[3] for r in rows),
        star_frame=star_frame, star_slot=star_slot, ids=star_ids, epoch_sigma_rad=ep_sigma)


def observed_tangent(prep: PreparedFrames, trial: Site, corrections: Corrections, focal_length_px: float) -> np.ndarray:
    """Tangent-plane coordinates (F, S, 2) about the trial zenith of every star, times the focal length."""
    astroms = None
    for k, instant in enumerate(prep.instants):  # filled in place: np.stack of structured scalars costs 0.3 ms
        one = astrom_for(instant, trial, corrections)
        if astroms is None:
            astroms = np.empty(len(prep.instants), one.dtype)
        astroms[k] = one
    per_star = astroms[prep.star_frame]
    ra = prep.ra_rad[prep.star_frame, prep.star_slot]
    dec = prep.dec_rad[prep.star_frame, prep.star_slot]
    px = prep.parallax_arcsec[prep.star_frame, prep.star_slot]
    zeros = np.zeros_like(ra)
    ri, di = erfa.atciq(ra, dec, zeros, zeros, px, zeros, per_star)
    az, zd, _ha, _dec, _ra = erfa.atioq(ri, di, per_star)
    tz = np.tan(zd)  # e/u, n/u of the ENU vector (sin zd sin az, sin zd cos az, cos zd)
    out = np.zeros(prep.valid.shape + (2,))
    out[prep.star_frame, prep.star_slot, 0] = tz * np.sin(az) * focal_length_px
    out[prep.star_frame, prep.star_slot, 1] = tz * np.cos(az) * focal_length_px
    return out


@dataclass(frozen=True)
class FrameFits:
    """Affine fits ``xy = M XY + c`` of every prepared frame and the zeniths they give.

    Attributes
    ----------
    ok : (F,) bool, the fit could be made with at least ``min_stars`` stars
    reason : per frame, why not ok (None when ok)
    matrix : (F, 2, 2) ``M`` (pixels per tangent-plane unit times the focal length)
    offset : (F, 2) ``c``
    keep : (F, S) stars kept after clipping
    rms_px : (F,) 2-D residual rms per star
    zenith_rad : (F, 2) the nominal principal point in the trial tangent plane (east, north)
    cov_rad2 : (F, 2, 2) its covariance
    """

    ok: np.ndarray
    reason: tuple
    matrix: np.ndarray
    offset: np.ndarray
    keep: np.ndarray
    rms_px: np.ndarray
    zenith_rad: np.ndarray
    cov_rad2: np.ndarray


def _epoch_variance_px2(prep: PreparedFrames, focal_length_px: float) -> np.ndarray | None:
    """(F, S) pixel variance of the unknown motion of stars without proper motion, in frames that mix
    them with stars that have one (0 elsewhere); None when no frame mixes them."""
    if prep.epoch_sigma_rad is None:
        return None
    unknown = prep.valid & (prep.epoch_sigma_rad > 0)
    known = prep.valid & ~unknown
    mixed = unknown.any(axis=1) & (known.sum(axis=1) >= 4)
    if not mixed.any():
        return None
    return np.where(mixed[:, None] & unknown, (prep.epoch_sigma_rad * focal_length_px) ** 2, 0.0)


def _row_nanmedian(a: np.ndarray) -> np.ndarray:
    """``np.nanmedian(a, axis=1)`` of a 2-D array (NaN for a row of NaNs), without the masked arrays numpy takes
    for small arrays (~10 times slower): the same values, the mean of the two middle ones of an even count."""
    n = (~np.isnan(a)).sum(axis=1)  # (np.count_nonzero with an axis is this sum, with Python around it)
    if a.shape[1] == 0:
        return np.full(len(a), np.nan)
    s = np.sort(a, axis=1)  # NaNs last
    h, rows = n // 2, np.arange(len(a))
    low = s[rows, np.where(n % 2 == 1, h, np.maximum(h - 1, 0))]
    high = s[rows, np.minimum(h, a.shape[1] - 1)]
    return np.where(n > 0, (low + high) / 2.0, np.nan)


def _robust_sigma2(r2: np.ndarray, use: np.ndarray) -> np.ndarray:
    """Per-axis residual variance of each frame on a robust scale, from the stars ``use`` (F, S)."""
    n = use.sum(axis=1)
    med = _row_nanmedian(np.where(use, r2, np.nan))  # a frame with no star kept: NaN, handled below
    # residuals of kept stars shrink by 1 - 3/n on average
    # np.nan_to_num and np.clip written as the ufuncs they come to (each several times the cost for 16 frames)
    med = np.where(np.isnan(med), 0.0, np.minimum(np.maximum(med, -_MAX_FLOAT), _MAX_FLOAT))
    sig2 = med / _LN4 / np.minimum(np.maximum(1.0 - 3.0 / np.maximum(n, 4), 0.25), 1.0)
    return np.maximum(sig2, _MIN_SIGMA_PX**2)


def fit_frames(XY: np.ndarray, xy: np.ndarray, prep: PreparedFrames, principal_px: np.ndarray,
               focal_length_px: float, config: PositioningConfig) -> FrameFits:
    """Affine fit of each frame (tangent-plane ``XY`` -> level pixels ``xy``, both (F, S, 2)) with
    iterative clipping of stars on a robust scale, then the zenith.

    In a frame that mixes stars with and without known proper motions, the latter carry the
    variance of their unknown motion (``prep.epoch_sigma_rad``) besides the frame's centroid
    scatter: they are weighted down by ``sigma^2 / (sigma^2 + epoch^2)`` and clipped on that
    wider scale. Frames of one kind are fitted with equal weights.
    """
    valid = prep.valid
    keep = valid.copy()
    extra = _epoch_variance_px2(prep, focal_length_px)
    weight = keep.astype(float)
    for _round in range(config.max_clip_rounds):
        coef, inv_normal, center, good, design = affine_batch(XY, xy, weight)
        resid = xy - design @ coef
        r2 = np.sum(resid**2, axis=-1)
        sig2 = _robust_sigma2(r2, keep & (extra == 0) if extra is not None else keep)
        total = sig2[:, None] if extra is None else sig2[:, None] + extra
        new = valid & (r2 <= config.star_clip_sigma**2 * total)
        new_weight = new * (sig2[:, None] / total)
        if np.array_equal(new, keep) and np.allclose(new_weight, weight, rtol=1e-3, atol=0.0):
            break
        keep, weight = new, new_weight
    else:
        coef, inv_normal, center, good, design = affine_batch(XY, xy, weight)
        resid = xy - design @ coef
        r2 = np.sum(resid**2, axis=-1)
    n = keep.sum(axis=1)
    matrix = np.transpose(coef[:, :2, :], (0, 2, 1))
    offset = coef[:, 2, :] - np.einsum("fki,fi->fk", matrix, center)
    det = np.linalg.det(matrix)
    ok = good & (n >= config.min_stars) & (np.abs(det) > 0)
    reasons = tuple(None if o else (f"only {m} stars left after clipping" if m < config.min_stars else
                                    "the affine fit is degenerate") for o, m in zip(ok, n))
    matrix_safe = np.where(ok[:, None, None], matrix, np.eye(2))
    minv = np.linalg.inv(matrix_safe)
    zen_XY = np.einsum("fij,fj->fi", minv, principal_px[None, :] - offset)
    sum_r2 = np.sum(np.where(keep, r2, 0.0), axis=1)
    dof = np.maximum(2 * n - 6, 1)
    sigma2 = np.sum(weight * r2, axis=1) / dof  # per-axis variance of a star's pixel of weight 1
    rms = residual_rms(sum_r2, n, AFFINE_PARAMS)
    a = np.concatenate([zen_XY - center, np.ones((len(n), 1))], axis=1)
    q = np.einsum("fi,fij,fj->f", a, inv_normal, a)  # variance factor of the fitted pixel at the zenith
    cov_XY = (sigma2 * q)[:, None, None] * (minv @ np.transpose(minv, (0, 2, 1)))
    cov = cov_XY / focal_length_px**2
    if config.inclinometer_sigma_arcsec > 0:
        cov = cov + (config.inclinometer_sigma_arcsec * ARCSEC) ** 2 * np.eye(2)
    return FrameFits(ok=ok, reason=reasons, matrix=matrix, offset=offset, keep=keep, rms_px=rms,
                     zenith_rad=zen_XY / focal_length_px, cov_rad2=cov)
