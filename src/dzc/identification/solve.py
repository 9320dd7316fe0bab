"""Single-frame star identification (seed section 2): triangles, affine fit, eq. 7, verification."""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

import numpy as np
from scipy.spatial import cKDTree

from .field import FieldStars, tangent_basis
from .matching import _BRUTE_FORCE_PAIRS, match_unique
from .transform import (AffineTransform, FitFailure, fit_affine, fit_affine_residuals, fit_similarity, rms_px,
                        similarity_batch_parities)
from .triangles import TriangleIndex, build_triangles
from .verify import log10_false_alarm


@dataclass(frozen=True)
class IdentifyConfig:
    """Tuning of the identification, fixed for all frames (no per-case tuning).

    Attributes
    ----------
    triangle_tiers : (detections, catalog stars, pointing margin in deg or None)
        used for triangles, brightest first; a frame that fails with one tier
        is tried with the next. The first tier trusts the prior pointing to
        0.1 deg and so needs few catalog stars, the second takes twice the
        detections there (a deep field: false detections among the brightest);
        the later ones search the whole field of ``field`` (prior off by up to
        0.5 deg) and reach deeper (false detections can be bright). The catalog
        counts grow where the search area is larger than the reference
        camera's relative to the sensor (:func:`_density_scaled`: small fields)
    focal_tolerance : fractional error of the written focal length accepted (10 % + margin): the
        triangles are compared by their shapes (side ratios) within this scale range, and the
        fitted scale gives the focal length (:attr:`FrameSolution.focal_length_px`)
    centroid_sigma_px : centroid noise assumed before a frame's own scatter is measured (1-sigma per
        axis), and the smallest one used
    max_centroid_sigma_px : largest centroid scatter a frame may show: each frame's eq. 7 radius is
        5 times its measured scatter (:func:`measured_sigma_px`), between those two
    min_side_px : shortest triangle side used (short sides carry little shape)
    min_matches : fewest matched stars accepted for a solution (the chance-match probability decides
        above it)
    max_log10_false_alarm : largest accepted log10 chance-match probability
    max_hypotheses : most triangle-pair hypotheses clustered per parity (best-fitting first)
    """

    triangle_tiers: tuple[tuple[int, int, float | None], ...] = (
        (12, 24, 0.1), (24, 36, 0.1), (12, 36, None), (20, 48, None), (32, 64, None))
    focal_tolerance: float = 0.105
    centroid_sigma_px: float = 0.3
    max_centroid_sigma_px: float = 1.5
    min_side_px: float = 120.0
    min_matches: int = 5
    max_log10_false_alarm: float = -6.0
    max_hypotheses: int = 600

    @property
    def match_radius_px(self) -> float:
        """eq. 7 tolerance before a frame's scatter is measured: 5 sigma per axis, at least 1 px."""
        return self.radius_for_sigma(self.centroid_sigma_px)

    def radius_for_sigma(self, sigma_px: float) -> float:
        """eq. 7 tolerance for a measured scatter: 5 sigma per axis, sigma clipped to
        [``centroid_sigma_px``, ``max_centroid_sigma_px``], at least 1 px."""
        sigma = min(max(float(sigma_px), self.centroid_sigma_px), self.max_centroid_sigma_px)
        return max(1.0, 5.0 * sigma)

    @property
    def log_scale_tolerance(self) -> float:
        """Largest |log(scale)| of the fitted transform: a written focal length ``f (1 +- tol)``
        scales the image by ``1 / (1 +- tol)``, at most ``-log(1 - tol)``."""
        return float(-np.log1p(-self.focal_tolerance))


@dataclass
class IdentifyStats:
    """Counters of one identification, for comparing methods."""

    triangles_built: int = 0
    triangle_comparisons: int = 0
    hypotheses: int = 0


@dataclass(frozen=True)
class FrameSolution:
    """A verified identification of one frame.

    Attributes
    ----------
    transform : affine map theoretical CCD coordinates (``field.XY``) -> pixels
    field : the catalog field, tangent point as used by ``transform``
    det_index, field_index : matched detections and field stars (same length)
    residual_px : (n, 2) measured minus predicted pixels of the matches
    n_predicted : field stars predicted inside the sensor
    log10_false_alarm : chance probability of a match this good (log10)
    stats : counters
    outlier_det_index, outlier_field_index : detections that match a field star unambiguously but lie
        too far off the fit to be used (a double star, a poor catalog motion): reported, not used
    outlier_residual_px : (m, 2) their measured minus predicted pixels
    sigma_px : the frame's centroid scatter (1-sigma per axis, robust) the eq. 7 radius was taken from
    match_radius_px : that eq. 7 radius
    """

    transform: AffineTransform
    field: FieldStars
    det_index: np.ndarray
    field_index: np.ndarray
    residual_px: np.ndarray
    n_predicted: int
    log10_false_alarm: float
    stats: IdentifyStats = field(default_factory=IdentifyStats)
    outlier_det_index: np.ndarray = field(default_factory=lambda: np.empty(0, np.intp))
    outlier_field_index: np.ndarray = field(default_factory=lambda: np.empty(0, np.intp))
    outlier_residual_px: np.ndarray = field(default_factory=lambda: np.empty((0, 2)))
    sigma_px: float = float("nan")
    match_radius_px: float = float("nan")

    def __bool__(self) -> bool:
        return True

    @property
    def focal_length_px(self) -> float:
        """The focal length the fit measures (pixels): the transform's mean scale times the nominal
        focal length of ``field.XY``."""
        return self.transform.scale * self.field.focal_length_px

    @property
    def ids(self) -> np.ndarray:
        return self.field.ids[self.field_index]

    @property
    def outlier_ids(self) -> np.ndarray:
        """Catalog ids of the outlier stars (``outlier_det_index``)."""
        return self.field.ids[self.outlier_field_index]

    @property
    def n_matched(self) -> int:
        return len(self.det_index)

    @property
    def rms_px(self) -> float:
        return rms_px(self.residual_px)

    @property
    def azimuth_deg(self) -> float:
        return float(np.rad2deg(self.transform.azimuth_rad))


@dataclass(frozen=True)
class IdentificationFailure:
    """Falsy: the frame was not identified, and why."""

    reason: str
    stats: IdentifyStats = field(default_factory=IdentifyStats)
    diagnostics: dict = field(default_factory=dict)

    def __bool__(self) -> bool:
        return False


def detection_box(det_xy: np.ndarray, shape_px: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    """The area the detections cover: the sensor, or their bounding box when they lie elsewhere
    (a star list measured from another origin)."""
    lo, hi = np.zeros(2), np.array([shape_px[0] - 1.0, shape_px[1] - 1.0])
    if len(det_xy) and (np.any(det_xy.min(axis=0) < -0.5) or np.any(det_xy.max(axis=0) > hi + 0.5)):
        lo, hi = det_xy.min(axis=0), det_xy.max(axis=0)
    return lo, hi


def _inside(xy: np.ndarray, box: tuple[np.ndarray, np.ndarray]) -> np.ndarray:
    lo, hi = box
    return (xy[:, 0] >= lo[0]) & (xy[:, 0] <= hi[0]) & (xy[:, 1] >= lo[1]) & (xy[:, 1] <= hi[1])


@dataclass(frozen=True)
class RefineOptions:
    """How :func:`refine_solution` proceeds from its rough transform.

    Attributes
    ----------
    coarse_radius_px : float or None
        A first match at this radius (a transform from triangles), before the eq. 7 radius.
    n_trials : int
        Hypotheses tried before this one (the false-alarm probability counts them).
    recenter : bool
        Move the tangent plane to the matched stars before the last refit (a prior pointing far off);
        without, one match-and-refit at the eq. 7 radius follows the given transform.
    box : (lo, hi) or None
        The frame's :func:`detection_box` when the caller has it.
    det_tree : scipy.spatial.cKDTree or None
        A tree of the detections, when the caller has one.
    det_err_px : (N, 2) array or None
        The detections' 1-sigma centroid errors per axis (:attr:`dzc.detection.Detections.xy_err_px`),
        when measured: each match is then screened against its own error as well as the frame's scatter.
    n_given : int
        Matches the hypothesis fixed by construction (a triangle's three stars): left out of the
        chance-match probability (:func:`dzc.identification.verify.log10_false_alarm`).
    principal_px : (2,) array or None
        Where the optical axis meets the detections' pixel frame (the camera's principal point, in
        level pixels). ``recenter`` puts the tangent plane on the sky seen there, which makes the
        affine fit exact (gnomonic about the optical axis); None: on the matched stars' mean pixel (star
        lists with an unknown origin), which leaves a projective error growing as (offset) * r^2 / f^2
        (0.6-0.8 px at the corners of an 8 deg field whose stars' mean is 150 px off the centre).
    """

    coarse_radius_px: float | None = None
    n_trials: int = 1
    recenter: bool = True
    box: tuple[np.ndarray, np.ndarray] | None = None
    det_tree: cKDTree | None = None
    det_err_px: np.ndarray | None = None
    n_given: int = 0
    principal_px: np.ndarray | None = None


#: the first match after the triangles: this many eq. 7 radii, at least MIN_COARSE_RADIUS_PX (a similarity
#: from three stars leaves the rest of the field a few pixels off)
COARSE_RADIUS_FACTOR = 4.0
MIN_COARSE_RADIUS_PX = 6.0
#: a start transform whose first eq. 7 match finds this many times its own stars is refitted and
#: matched once more
EXTRA_PASS_GROWTH = 2.0
#: the residual rms of a verified frame may be this many times the 2-D centroid noise
MAX_RMS_OVER_NOISE = 2.5


def verdict(n: int, rms: float, sigma_px: float, lfa: float, config: "IdentifyConfig", stats, diag: dict):
    """The verification of a refined match (one rule for every path): enough stars, a residual rms
    consistent with the centroid noise, a chance-match probability low enough; the failure, or None."""
    if n < config.min_matches:
        return IdentificationFailure(f"only {n} stars identified (need {config.min_matches})", stats, diag)
    if rms > MAX_RMS_OVER_NOISE * sigma_px * np.sqrt(2.0):
        return IdentificationFailure(f"residual rms {rms:.2f} px is inconsistent with centroid noise "
                                     f"{sigma_px:.2f} px", stats, diag)
    if lfa > config.max_log10_false_alarm:
        return IdentificationFailure(f"chance-match probability 10^{lfa:.1f} is too high", stats, diag)
    return None


def refine_solution(transform: AffineTransform, det_xy: np.ndarray, field: FieldStars, shape_px: tuple[int, int],
                    config: IdentifyConfig, options: RefineOptions = RefineOptions(), *,
                    stats: IdentifyStats | None = None,
                    det_flux: np.ndarray | None = None) -> FrameSolution | IdentificationFailure:
    """From a rough transform: predict every field star (eq. 7), match, refit, screen, verify.

    The eq. 7 radius is the frame's own: 5 times the centroid scatter its matches show
    (:func:`measured_sigma_px`, clipped to the config's range). The matches are screened star by
    star (:func:`screen_matches`) with that scatter and, given ``det_flux``, with the catalog
    magnitudes; then the frame is verified (enough stars, residuals at the noise, a small
    chance-match probability at that radius). ``options`` (:class:`RefineOptions`) says how to start.
    """
    stats = stats or IdentifyStats()
    det_xy = np.asarray(det_xy, float)
    if options.det_tree is None and len(field) * len(det_xy) > _BRUTE_FORCE_PAIRS:
        # every match of the passes queries a tree of the detections: one, built once
        options = replace(options, det_tree=cKDTree(det_xy))
    fitted = _match_and_refit(transform, det_xy, field, config, options, stats)
    if not isinstance(fitted, tuple):
        return fitted
    transform, current_field, pi, di, sigma, resid = fitted
    radius = config.radius_for_sigma(sigma)
    keep = screen_matches(resid, radius,
                          None if det_flux is None else np.asarray(det_flux, float)[di], current_field.mag[pi],
                          None if options.det_err_px is None else np.asarray(options.det_err_px, float)[di])
    if not keep.all() and keep.sum() >= 4:
        pi, di = pi[keep], di[keep]
        transform = fit_affine(current_field.XY[pi], det_xy[di]) or transform
    box = detection_box(det_xy, shape_px) if options.box is None else options.box
    return _verify(transform, current_field, det_xy, (pi, di, sigma), config, box, options, stats)


def measured_sigma_px(residual_px: np.ndarray, n_params: int = 6) -> float:
    """A frame's centroid scatter (1-sigma per axis) from the residuals of its fitted matches.

    Robust (1.4826 times the median absolute deviation over both axes) from 6 matches on, so
    that a few chance matches in a wide first match do not inflate it; below, the rms with the
    fit's degrees of freedom taken out. NaN for fewer than 4 matches.
    """
    r = np.asarray(residual_px, float).reshape(-1, 2)
    n = len(r)
    if n < 4:
        return float("nan")
    if n >= 6:
        # the median of |r| underestimates sigma when the fit takes out degrees of freedom
        dof = math.sqrt(n / max(n - n_params / 2, 1.0))
        return 1.4826 * float(_median(np.abs(r - _median(r)).ravel())) * dof
    return rms_px(r, n_params) / np.sqrt(2.0)


def _match_and_refit(transform, det_xy, field, config: IdentifyConfig, options: RefineOptions,
                     stats: IdentifyStats):
    """Match at the coarse radius (if any), then at eq. 7's, refitting each time (and re-centring the
    tangent plane before the last with ``recenter``); each eq. 7 radius comes from the scatter the
    previous fit shows (a start transform without a coarse radius: its own rms when it has one).
    Returns ``(transform, field, pi, di, sigma_px, residual_px)`` or a failure."""
    n_eq7 = 2 if options.recenter else 1
    # a start fitted elsewhere (common stars) carries its scatter; triangles' similarity does not
    sigma = float(transform.rms_px) / np.sqrt(2.0) if transform.n_points >= 6 else config.centroid_sigma_px
    if not np.isfinite(sigma):
        sigma = config.centroid_sigma_px
    # every eq. 7 match is taken at the scatter the fit before it measured (after a coarse match: there)
    steps = ([options.coarse_radius_px] if options.coarse_radius_px else []) + [None] * n_eq7
    current_field = field
    matches = None
    n_start = transform.n_points
    for step, r in enumerate(steps):
        r = config.radius_for_sigma(sigma) if r is None else r
        pred = transform.apply(current_field.XY)
        pi, di, _d = match_unique(pred, det_xy, r, options.det_tree)  # match_unique builds a tree for large sets
        if len(pi) < 4:
            return IdentificationFailure(
                f"only {len(pi)} stars match the predicted field within {r:.1f} px", stats,
                {"n_matched": int(len(pi))})
        fit, resid = fit_affine_residuals(current_field.XY[pi], det_xy[di])
        if not fit:
            return IdentificationFailure(fit.reason, stats)
        transform = fit
        matches = (pi, di)
        if options.recenter and step == len(steps) - 2:
            # re-centre the tangent plane on the optical axis: a prior pointing off by 0.5 deg
            # would otherwise leave ~0.5 px of projective error (on the matched stars' mean when the
            # principal point is not given: star lists with another origin work too)
            centre_xy = det_xy[di].mean(axis=0) if options.principal_px is None \
                else np.asarray(options.principal_px, float)
            c_tan = transform.inverse_apply(centre_xy[None])[0] / current_field.focal_length_px
            new_center = tangent_basis(current_field.center_enu).T @ np.array([c_tan[0], c_tan[1], 1.0])
            current_field = current_field.about(new_center)
            refit, refit_resid = fit_affine_residuals(current_field.XY[pi], det_xy[di])
            if refit:
                transform, resid = refit, refit_resid
            else:
                resid = det_xy[di] - transform.apply(current_field.XY[pi])
        measured = measured_sigma_px(resid)
        if np.isfinite(measured):
            sigma = measured
        if len(steps) == 1 and len(pi) >= EXTRA_PASS_GROWTH * max(n_start, 3):
            # a start from a few stars in one corner (common stars of a small field) extrapolates
            # poorly: the fit of the many stars it found predicts the rest once more
            steps.append(None)
    return (transform, current_field) + matches + (sigma, resid)


def _verify(transform, field, det_xy, matches, config: IdentifyConfig, box, options: RefineOptions,
            stats: IdentifyStats) -> FrameSolution | IdentificationFailure:
    """The frame's verdict: enough stars, an rms at the frame's centroid scatter (at most the
    config's largest), a small chance-match probability at the frame's eq. 7 radius."""
    pi, di, sigma = matches
    radius = config.radius_for_sigma(sigma)
    sigma_used = min(max(sigma, config.centroid_sigma_px), config.max_centroid_sigma_px)
    pred = transform.apply(field.XY)
    inside = _inside(pred, box)
    n_pred = int(inside.sum())
    residual = det_xy[di] - pred[pi]
    n = len(pi)
    area = float(np.prod(np.maximum(box[1] - box[0], 1.0)))
    lfa = log10_false_alarm(n, n_pred, len(det_xy), radius, area, options.n_trials, options.n_given)
    rms = rms_px(residual)
    diag = {"n_matched": n, "n_predicted": n_pred, "rms_px": rms, "log10_false_alarm": lfa,
            "sigma_px": sigma_used, "match_radius_px": radius}
    failure = verdict(n, rms, sigma_used, lfa, config, stats, diag)
    if failure is not None:
        return failure
    oi, od, ores = far_matches(pred, det_xy, pi, di, inside, OUTLIER_RADIUS_FACTOR * radius)
    return FrameSolution(transform, field, di, pi, residual, n_pred, lfa, stats, od, oi, ores, sigma_used, radius)


#: An outlier star may lie this many eq. 7 radii from its prediction (4.5 px at the default 0.3 px noise).
OUTLIER_RADIUS_FACTOR = 3.0


def far_matches(pred_xy: np.ndarray, det_xy: np.ndarray, pi: np.ndarray, di: np.ndarray, inside: np.ndarray,
                radius_px: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Predicted field stars left unmatched whose one detection within ``radius_px`` is unambiguous.

    A star of a double, or one whose catalog motion is poor, sits beyond the eq. 7 radius or the
    screen (a real frame: 2 px off while the rest fit at 0.2 px). When it is the only detection
    within ``radius_px`` of its prediction, that detection is near no other prediction, and it is
    not already matched, it is the star: reported (with its id) instead of dropped without a word,
    and kept out of the fits. Returns ``(field_index, det_index, residual_px)``.
    """
    empty = (np.empty(0, np.intp), np.empty(0, np.intp), np.empty((0, 2)))
    cand = np.nonzero(inside)[0]
    if len(cand) == 0 or len(det_xy) == 0:
        return empty
    # every prediction on the sensor takes part, so a detection near a matched star is ambiguous
    a, b, _d = match_unique(pred_xy[cand], det_xy, radius_px)
    matched_field = np.zeros(len(pred_xy), bool)
    matched_field[pi] = True
    matched_det = np.zeros(len(det_xy), bool)
    matched_det[di] = True
    ok = ~matched_field[cand[a]] & ~matched_det[b]
    fi, dj = cand[a][ok], b[ok]
    return fi, dj, det_xy[dj] - pred_xy[fi]


#: A true star lies beyond this many sigma (2-D Gaussian) with probability exp(-k^2/2) = 0.4 %.
SCREEN_SIGMAS = 3.3
#: Smallest screening radius: leaves room for optics beyond the affine model.
SCREEN_FLOOR_PX = 0.3
#: Largest accepted magnitude mismatch (mag) beyond 6 robust sigma of the frame's photometry.
SCREEN_MAG_FLOOR = 2.5


def _median(x: np.ndarray) -> np.ndarray:
    """Median along the first axis by sorting: for the few dozen values here, several times
    faster than ``np.median``'s general machinery."""
    s = np.sort(x, axis=0)
    n = len(s)
    return s[n // 2] if n % 2 else 0.5 * (s[n // 2 - 1] + s[n // 2])


def screen_matches(residual_px: np.ndarray, radius_px: float, flux: np.ndarray | None,
                   catalog_mag: np.ndarray, err_px: np.ndarray | None = None) -> np.ndarray:
    """Which matches to keep: the last guard against a false detection near a missing star.

    A catalog star that is not detected can still "match" a false detection
    (hot pixel, uncatalogued star) that happens to lie within the eq. 7 radius.
    True matches scatter like the centroid noise, which the fit measures
    (robust sigma per axis from the median absolute residual): a match farther
    than ``SCREEN_SIGMAS`` sigma (at least ``SCREEN_FLOOR_PX``) is dropped, which
    shrinks the area open to chance matches several times while losing <1 % of
    true stars. With fluxes, a match whose instrumental magnitude disagrees with
    the catalog by more than ``max(SCREEN_MAG_FLOOR, 6 sigma)`` is dropped too
    (generous: fluxes may be any brightness measure and bright stars saturate).
    With ``err_px`` (each detection's 1-sigma centroid error per axis, from its fit) a match may
    also lie ``SCREEN_SIGMAS`` of its own error away: on a broad PSF the faint stars scatter
    several times more than the bright ones that set the robust sigma.  The eq. 7 radius stays
    the bound.
    """
    r = np.asarray(residual_px, float)
    keep = np.ones(len(r), bool)
    if len(r) < 6:
        return keep
    sigma = 1.4826 * _median(np.abs(r - _median(r)).ravel())
    limit = np.full(len(r), max(SCREEN_FLOOR_PX, SCREEN_SIGMAS * sigma))
    if err_px is not None:
        own = SCREEN_SIGMAS * np.max(np.asarray(err_px, float).reshape(-1, 2), axis=1)
        limit = np.maximum(limit, np.where(np.isfinite(own), own, 0.0))
    limit = np.minimum(limit, radius_px)
    keep = r[:, 0] ** 2 + r[:, 1] ** 2 <= limit * limit
    if flux is not None:
        good = flux > 0
        if good.sum() >= 6:
            delta = np.asarray(catalog_mag, float)[good] + 2.5 * np.log10(flux[good])
            offset = delta - _median(delta)
            spread = 1.4826 * _median(np.abs(offset))
            keep[good] &= np.abs(offset) <= max(SCREEN_MAG_FLOOR, 6.0 * spread)
    return keep


def identify_frame(
    det_xy: np.ndarray,
    field: FieldStars,
    shape_px: tuple[int, int],
    config: IdentifyConfig = IdentifyConfig(),
    det_flux: np.ndarray | None = None,
    det_err_px: np.ndarray | None = None,
    principal_px: np.ndarray | None = None,
) -> FrameSolution | IdentificationFailure:
    """Identify the stars of one frame on its own (seed section 2).

    Parameters
    ----------
    det_xy : (N, 2) detections in pixels, brightest first (pixel convention of
        :mod:`dzc.camera`)
    field : catalog stars around the prior pointing, brightest first
    shape_px : (width, height) of the sensor
    config : tuning, the same for every frame
    det_flux : (N,) brightness of the detections (larger = brighter), optional:
        used to screen matches photometrically
    det_err_px : (N, 2) 1-sigma centroid errors per axis, optional (the detector's
        ``xy_err_px``): each match is screened against its own error too
    principal_px : (2,) the principal point in the detections' pixel frame, optional: the final
        tangent plane is put on the sky seen there (:attr:`RefineOptions.principal_px`; without it,
        on the matched stars' mean, which leaves a projective error on wide fields)

    Returns
    -------
    FrameSolution or a falsy IdentificationFailure with the reason
    """
    det_xy = np.asarray(det_xy, float)
    stats = IdentifyStats()
    if len(det_xy) < 3:
        return IdentificationFailure(f"{len(det_xy)} detections are too few to identify", stats)
    if len(field) < 3:
        return IdentificationFailure(f"{len(field)} catalog stars in the field are too few", stats)
    failure: IdentificationFailure | None = None
    # the sensor's half-diagonal on the sky, for a focal length up to focal_tolerance shorter than written
    half_diag_rad = float(np.arctan(0.5 * np.hypot(*shape_px) / field.focal_length_px * np.exp(config.log_scale_tolerance)))
    cos_off = field.enu @ field.center_enu
    sensor_sr = float(np.prod(shape_px)) / field.focal_length_px**2
    field_rad = float(np.arccos(np.clip(cos_off.min(), -1.0, 1.0)))
    for n_det, n_cat, margin_deg in config.triangle_tiers:
        radius = field_rad if margin_deg is None else half_diag_rad + np.deg2rad(margin_deg)
        n_cat = _density_scaled(n_cat, radius, sensor_sr)
        if margin_deg is None:
            candidates = np.arange(min(n_cat, len(field)))
        else:
            near = np.flatnonzero(cos_off >= np.cos(radius))
            candidates = near[:n_cat]
        result = _identify_with(det_xy, field, shape_px, config, (n_det, candidates), stats, det_flux,
                                RefineOptions(det_err_px=det_err_px, principal_px=principal_px))
        if result:
            return result
        failure = result
        if n_det >= len(det_xy) and n_cat >= len(field) and margin_deg is None:
            break
    return failure


#: the tiers' catalog counts are for a search area this many times the sensor's (a 3.5 deg DZC, prior
#: 0.5 deg): a smaller sensor in the same search area sees fewer of them, so it takes more
REFERENCE_AREA_RATIO = 2.75
#: the most a tier's catalog count is multiplied by, and the most catalog stars a scaled tier takes
#: (C(n, 3) triangles: a frame that fails every tier must still fail in well under a second)
MAX_DENSITY_FACTOR = 3.0
MAX_SCALED_CATALOG = 64


def _density_scaled(n_cat: int, radius_rad: float, sensor_sr: float) -> int:
    """A tier's catalog count for a search cap of ``radius_rad`` around a sensor of ``sensor_sr`` sr:
    as many catalog stars expected on the sensor as the tier has on the reference camera (within
    ``MAX_DENSITY_FACTOR`` and ``MAX_SCALED_CATALOG``)."""
    ratio = 2.0 * np.pi * (1.0 - np.cos(radius_rad)) / max(sensor_sr, 1e-12)
    scaled = int(round(n_cat * min(max(ratio / REFERENCE_AREA_RATIO, 1.0), MAX_DENSITY_FACTOR)))
    return min(scaled, max(n_cat, MAX_SCALED_CATALOG))


def _identify_with(det_xy, field, shape_px, config, tier, stats, det_flux=None, refine=RefineOptions()):
    """One attempt: triangles of the ``n_det`` brightest detections against those of the
    ``candidates`` field stars (``tier = (n_det, candidates)``), clustering of the similarity
    hypotheses, refinement (``refine`` gives its detection errors and principal point)."""
    n_det, candidates = tier
    eps = 2.0 * config.match_radius_px
    diag_px = float(np.hypot(*shape_px))
    obs = build_triangles(det_xy[:n_det], config.min_side_px, diag_px)
    cat_xy = field.XY[candidates]
    # the catalog's triangles in the nominal scale: the image may be up to exp(+-log_tol) larger
    log_tol = config.log_scale_tolerance
    cat = build_triangles(cat_xy, config.min_side_px * np.exp(-log_tol), diag_px * np.exp(log_tol))
    index = TriangleIndex.build(cat)
    stats.triangles_built += len(obs) + len(cat)
    oi, ci = index.candidates(obs, float(np.expm1(log_tol)), eps)
    stats.triangle_comparisons += len(oi)
    if len(oi) == 0:
        return IdentificationFailure("no catalog triangle matches the observed ones", stats)

    det_pts = det_xy[obs.vertices[oi]]
    cat_pts = cat_xy[cat.vertices[ci]]
    best = None
    for parity, (params, rms) in zip((1, -1), similarity_batch_parities(cat_pts, det_pts)):
        scale = np.hypot(params[:, 0], params[:, 1])
        # sqrt(2) eps: the 3-point rms has 1 degree of freedom (residual_rms); the test is the one it
        # always was, sum of squared residuals <= 2 eps^2
        ok = (rms <= np.sqrt(2.0) * eps) & (np.abs(np.log(np.maximum(scale, 1e-300))) <= log_tol)
        if not ok.any():
            continue
        idx = np.nonzero(ok)[0]
        if len(idx) > config.max_hypotheses:
            idx = idx[np.argsort(rms[idx])[: config.max_hypotheses]]
        votes, members = _cluster(params[idx], parity, shape_px)
        if best is None or votes > best[0]:
            best = (votes, parity, idx[members])
    if best is None:
        return IdentificationFailure("no triangle pair is consistent with a similarity transform", stats)
    votes, parity, members = best
    stats.hypotheses += votes
    det_ids = obs.vertices[oi[members]].ravel()
    cat_ids = cat.vertices[ci[members]].ravel()
    # the (detection, star) pairs in lexicographic order with their votes: one 1-D unique of a
    # combined key (np.unique with axis=0 costs several times more)
    keys, counts = np.unique(det_ids * len(cat_xy) + cat_ids, return_counts=True)
    pairs = np.column_stack(np.divmod(keys, len(cat_xy)))
    # keep, for each detection, its most voted catalog star, and one detection per star
    order = np.argsort(-counts, kind="stable")
    used_d, used_c, keep = set(), set(), []
    for k, (d, c) in zip(order.tolist(), pairs[order].tolist()):  # Python ints: no numpy scalar per pair
        if d not in used_d and c not in used_c:
            used_d.add(d)
            used_c.add(c)
            keep.append(k)
    pairs = pairs[keep]
    start = fit_similarity(cat_xy[pairs[:, 1]], det_xy[pairs[:, 0]], parity)
    if not start:
        return IdentificationFailure(start.reason, stats)
    coarse = max(COARSE_RADIUS_FACTOR * config.match_radius_px, MIN_COARSE_RADIUS_PX)
    return refine_solution(start, det_xy, field, shape_px, config,
                           replace(refine, coarse_radius_px=coarse, n_trials=max(1, stats.triangle_comparisons),
                                   n_given=3),
                           stats=stats, det_flux=det_flux)


def _cluster(params: np.ndarray, parity: int, shape_px: tuple[int, int]) -> tuple[int, np.ndarray]:
    """Largest group of mutually consistent similarity hypotheses.

    Each hypothesis is represented by where it sends three reference points
    spread over the field; two agree when those land within 15 px.
    """
    w, h = shape_px
    ref = np.array([[0.0, 0.0], [0.5 * w, 0.0], [0.0, 0.5 * h]])
    a, b, tx, ty = params.T
    yref = parity * ref[:, 1]
    px = a[:, None] * ref[None, :, 0] - b[:, None] * yref[None, :] + tx[:, None]
    py = b[:, None] * ref[None, :, 0] + a[:, None] * yref[None, :] + ty[:, None]
    feats = np.concatenate([px, py], axis=1)
    n = len(feats)
    if np.ptp(feats, axis=0).max() <= CLUSTER_RADIUS_PX:
        return n, np.arange(n)  # all agree (the usual case: every surviving hypothesis is the true one)
    if n <= CLUSTER_BRUTE_MAX:
        within = np.ones((n, n), bool)
        for col in feats.T:
            within &= np.abs(col[:, None] - col[None, :]) <= CLUSTER_RADIUS_PX
        counts = np.count_nonzero(within, axis=1)
        best = int(np.argmax(counts))
        return int(counts[best]), np.flatnonzero(within[best])
    row, col = _pairs_within(feats, CLUSTER_RADIUS_PX)
    counts = np.bincount(row, minlength=n)
    best = int(np.argmax(counts))
    return int(counts[best]), col[row == best]


#: two similarity hypotheses agree when they send each reference point within this of each other (px)
CLUSTER_RADIUS_PX = 15.0
#: up to this many hypotheses their agreement is one n x n table; beyond, sorted windows
CLUSTER_BRUTE_MAX = 256


def _pairs_within(feats: np.ndarray, radius: float) -> tuple[np.ndarray, np.ndarray]:
    """All ordered pairs (i, j), i = j included, of rows within ``radius`` in every column (Chebyshev).

    Sorted on the first column, each row's candidates are one ``searchsorted`` window, tested
    exactly on all columns: the pairs a k-d tree's ball query finds, without a Python list per row.
    """
    n = len(feats)
    order = np.argsort(feats[:, 0], kind="stable")
    f = feats[order]
    lo = np.searchsorted(f[:, 0], f[:, 0] - radius, "left")
    counts = np.searchsorted(f[:, 0], f[:, 0] + radius, "right") - lo
    row = np.repeat(np.arange(n), counts)
    col = np.arange(int(counts.sum())) + np.repeat(lo - (np.cumsum(counts) - counts), counts)
    close = np.abs(f[row] - f[col]).max(axis=1) <= radius
    return order[row[close]], order[col[close]]


__all__ = [
    "FitFailure",
    "FrameSolution",
    "IdentificationFailure",
    "IdentifyConfig",
    "IdentifyStats",
    "identify_frame",
    "refine_solution",
]
