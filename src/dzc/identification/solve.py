"""Single-frame star identification (seed section 2): triangles, affine fit, eq. 7, verification."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from functools import cached_property, lru_cache

import numpy as np

from .field import FieldStars, tangent_basis
from .matching import (TABLE_MAX_PAIRS, NearPairs, distance_table, match_in_pairs, match_in_pairs_since,
                       match_in_table, match_unique, near_pairs, pairs_moved)
from .transform import (AffineTransform, FitFailure, fit_affine, fit_affine_residuals, fit_similarity,
                        frozen_instance, rms_px, similarity_rows_passing_bound, similarity_rows_rms,
                        similarity_rows_shared, similarity_rows_shifts, solve_2x2)
from .triangles import TriangleIndex, paired_vertices, triangle_sides
from .verify import log10_false_alarm


@dataclass(frozen=True)
class IdentifyConfig:
    """Tuning of the identification, fixed for all frames (no per-case tuning).

    Attributes
    ----------
    triangle_tiers : (detections, catalog stars, pointing margin in deg or None)
        used for triangles, brightest first; a frame that fails with one tier
        is tried with the next. The first two tiers trust the prior pointing to
        0.1 deg and so need few catalog stars: the first, the fewest (10
        detections, 16 stars: 120 and 560 triangles, against 220 and 2024 for
        the second; ~99 % of the stress frames are identified there, the rest
        by the next tiers; see ``first_tier_min_votes``), the second more of both
        (12 and 24), the third twice the detections there (a deep field: false detections among the brightest);
        the later ones search the whole field of ``field`` (prior off by up to
        0.5 deg) and reach deeper (false detections can be bright). The catalog
        counts grow where the search area is larger than the reference
        camera's relative to the sensor (:func:`_density_scaled`: small fields)
    first_tier_min_votes : the first of several tiers refines its best hypothesis only when at least
        this many triangle pairs agree on it (4: four stars); a lone triangle's coincidence is left to
        the next tier, which builds more triangles to confirm or reject it (refining a chance
        coincidence against hundreds of detections costs more than the first tier saves: deep fields)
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
        (10, 16, 0.1), (12, 24, 0.1), (24, 36, 0.1), (12, 36, None), (20, 48, None), (32, 64, None))
    first_tier_min_votes: int = 4
    focal_tolerance: float = 0.105
    centroid_sigma_px: float = 0.3
    max_centroid_sigma_px: float = 1.5
    min_side_px: float = 120.0
    min_matches: int = 5
    max_log10_false_alarm: float = -6.0
    max_hypotheses: int = 600

    @cached_property  # (the config is frozen: asked several times per frame, computed once)
    def match_radius_px(self) -> float:
        """eq. 7 tolerance before a frame's scatter is measured: 5 sigma per axis, at least 1 px."""
        return self.radius_for_sigma(self.centroid_sigma_px)

    def radius_for_sigma(self, sigma_px: float) -> float:
        """eq. 7 tolerance for a measured scatter: 5 sigma per axis, sigma clipped to
        [``centroid_sigma_px``, ``max_centroid_sigma_px``], at least 1 px."""
        sigma = min(max(float(sigma_px), self.centroid_sigma_px), self.max_centroid_sigma_px)
        return max(1.0, 5.0 * sigma)

    @cached_property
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
    w1, h1 = shape_px[0] - 1.0, shape_px[1] - 1.0
    if len(det_xy):
        # per column (a reduction along the short axis costs several times more), each extreme the element
        # its argmin / argmax points at (the reduction's value, NaN included, for a third of the cost)
        x, y = det_xy[:, 0], det_xy[:, 1]
        (x0, x1), (y0, y1) = (x[x.argmin()], x[x.argmax()]), (y[y.argmin()], y[y.argmax()])
        if x0 < -0.5 or y0 < -0.5 or x1 > w1 + 0.5 or y1 > h1 + 0.5:
            return np.array([x0, y0]), np.array([x1, y1])
    return np.zeros(2), np.array([w1, h1])


def _inside(xy: np.ndarray, box: tuple[np.ndarray, np.ndarray]) -> np.ndarray:
    within = (xy >= box[0]) & (xy <= box[1])
    return within[:, 0] & within[:, 1]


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
    det_tree : object or None
        Ignored (was a scipy.spatial.cKDTree of the detections; the matching now searches its neighbours
        in numpy, :func:`dzc.detection.neighbours.pairs_between`): kept so callers that pass one still work.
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
    det_tree: object | None = None
    det_err_px: np.ndarray | None = None
    n_given: int = 0
    principal_px: np.ndarray | None = None


#: the options of a refinement given nothing (:func:`identify_frame` without errors or principal point)
_NO_OPTIONS = RefineOptions()


#: the first match after the triangles: this many eq. 7 radii, at least MIN_COARSE_RADIUS_PX (a similarity
#: from three stars leaves the rest of the field a few pixels off)
COARSE_RADIUS_FACTOR = 4.0
MIN_COARSE_RADIUS_PX = 6.0
#: a start transform whose first eq. 7 match finds this many times its own stars is refitted and
#: matched once more
EXTRA_PASS_GROWTH = 2.0
#: the residual rms of a verified frame may be this many times the 2-D centroid noise
MAX_RMS_OVER_NOISE = 2.5
#: a field's tangent point before any re-centring (:func:`dzc.identification.field.sky_patch`'s fields)
_ZENITH_BYTES = np.array([0.0, 0.0, 1.0]).tobytes()  # (bytes: a -0.0 there gives the basis other zeros)
#: sqrt(2) as a Python float (np.sqrt(2.0)'s value, without a numpy call where it only scales a bound)
_SQRT2 = math.sqrt(2.0)


def verdict(n: int, rms: float, sigma_px: float, lfa: float, config: "IdentifyConfig", stats, diag: dict):
    """The verification of a refined match (one rule for every path): enough stars, a residual rms
    consistent with the centroid noise, a chance-match probability low enough; the failure, or None."""
    if n < config.min_matches:
        return IdentificationFailure(f"only {n} stars identified (need {config.min_matches})", stats, diag)
    if rms > MAX_RMS_OVER_NOISE * sigma_px * _SQRT2:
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
    fitted = _match_and_refit(transform, det_xy, field, config, options, stats)
    if not isinstance(fitted, tuple):
        return fitted
    transform, current_field, pi, di, sigma, (resid, robust), prediction = fitted
    radius = config.radius_for_sigma(sigma)
    flux = None if det_flux is None else np.asarray(det_flux, float).take(di)
    err = None if options.det_err_px is None else np.asarray(options.det_err_px, float).take(di, axis=0)
    keep = screen_matches(resid, radius, flux, current_field.mag.take(pi), err, robust)
    n_kept = np.count_nonzero(keep)  # (all() and sum() in one count, without their Python layers)
    if n_kept < len(keep) and n_kept >= 4:
        pi, di = pi[keep], di[keep]
        transform = fit_affine(current_field.XY.take(pi, axis=0), det_xy.take(di, axis=0)) or transform
    box = detection_box(det_xy, shape_px) if options.box is None else options.box
    return _verify(transform, current_field, det_xy, (pi, di, sigma, prediction), config, box, options, stats)


def measured_sigma_px(residual_px: np.ndarray, n_params: int = 6) -> float:
    """A frame's centroid scatter (1-sigma per axis) from the residuals of its fitted matches.

    Robust (1.4826 times the median absolute deviation over both axes) from 6 matches on, so
    that a few chance matches in a wide first match do not inflate it; below, the rms with the
    fit's degrees of freedom taken out. NaN for fewer than 4 matches.
    """
    return _scatter_px(residual_px, n_params)[0]


def _scatter_px(residual_px: np.ndarray, n_params: int = 6) -> tuple[float, float | None]:
    """``(measured_sigma_px(residual_px), robust)``: ``robust`` the :func:`_robust_sigma_px` it scales
    (None below 6 matches), which :func:`screen_matches` takes too."""
    r = np.asarray(residual_px, float).reshape(-1, 2)
    n = len(r)
    if n < 4:
        return float("nan"), None
    if n >= 6:
        # the median of |r| underestimates sigma when the fit takes out degrees of freedom
        dof = math.sqrt(n / max(n - n_params / 2, 1.0))
        robust = _robust_sigma_px(r)
        return robust * dof, robust
    return rms_px(r, n_params) / np.sqrt(2.0), None


def _match_pass(transform: AffineTransform, XY: np.ndarray, det_xy: np.ndarray, radius_px: float,
                near: NearPairs | None = None, last: tuple | None = None):
    """One match of the predicted field: ``(pred_xy, table, pred_index, det_index, decision)``, the
    pairs of :func:`match_unique`; ``table`` the :class:`NearPairs` of its :func:`distance_table` (None
    beyond ``TABLE_MAX_PAIRS``: :func:`match_unique`'s neighbour search). ``near``: those of an earlier
    match of the same stars at a wider radius: when the predictions moved less than the difference, the pairs are among them (the
    same decision, on a few pairs instead of the table). ``last``: the previous pass's ``decision``
    (:func:`match_in_pairs_since`: the same pairs within the radius give its pairs unchanged)."""
    pred = transform.apply(XY)
    if len(pred) * len(det_xy) > TABLE_MAX_PAIRS:
        pi, di, _d = match_unique(pred, det_xy, radius_px)
        return pred, None, pi, di, None
    if near is not None:
        moved = pairs_moved(near, pred, det_xy)
        if moved is not None and radius_px <= moved.reach_px:
            return (pred, moved) + match_in_pairs_since(moved, radius_px, last)
    # the pairs kept reach beyond this radius: the later matches and the outliers' (three eq. 7 radii) use them
    table = near_pairs(distance_table(pred, det_xy), pred, NEAR_SELECT_FACTOR * radius_px)
    return (pred, table) + match_in_pairs_since(table, radius_px)


#: :func:`_match_pass` keeps the pairs of its table within this many times its radius
NEAR_SELECT_FACTOR = 1.5


def _same_pairs(pairs, pi: np.ndarray, di: np.ndarray) -> bool:
    """``pairs == (pi, di)`` (np.array_equal's test, without its conversions): their bytes, for index
    arrays of one dtype (another dtype reads as different: a refit of the same pairs, the same numbers).
    The very arrays (a match decided as the one before, :func:`match_in_pairs_since`) need no bytes."""
    if pairs is not None and pairs[0] is pi and pairs[1] is di:
        return True
    return (pairs is not None and pairs[0].shape == pi.shape and pairs[1].shape == di.shape
            and pairs[0].dtype == pi.dtype and pairs[1].dtype == di.dtype
            and pairs[0].tobytes() == pi.tobytes() and pairs[1].tobytes() == di.tobytes())


def _match_and_refit(transform, det_xy, field, config: IdentifyConfig, options: RefineOptions,
                     stats: IdentifyStats):
    """Match at the coarse radius (if any), then at eq. 7's, refitting each time (and re-centring the
    tangent plane before the last with ``recenter``); each eq. 7 radius comes from the scatter the
    previous fit shows (a start transform without a coarse radius: its own rms when it has one).
    Returns ``(transform, field, pi, di, sigma_px, (residual_px, robust), prediction)`` or a failure
    (``robust``: :func:`_scatter_px`'s);
    ``prediction`` is ``(transform, pred_xy, table)`` of the last match when its transform is the
    result (:func:`_match_pass`), for the verification to use, else ``(None, None, table)`` with the
    first match's table."""
    n_eq7 = 2 if options.recenter else 1
    # a start fitted elsewhere (common stars) carries its scatter; triangles' similarity does not
    sigma = float(transform.rms_px) / np.sqrt(2.0) if transform.n_points >= 6 else config.centroid_sigma_px
    if not math.isfinite(sigma):  # (a Python float: math, not a numpy call)
        sigma = config.centroid_sigma_px
    # every eq. 7 match is taken at the scatter the fit before it measured (after a coarse match: there)
    steps = ([options.coarse_radius_px] if options.coarse_radius_px else []) + [None] * n_eq7
    current_field = field
    fitted = None  # the pairs whose fit on current_field is `transform`
    n_start = transform.n_points
    first = None  # the pairs near the first match's predictions (the later ones move little from there)
    decided = None  # what decided the last match's pairs (_match_pass)
    for step, r in enumerate(steps):
        r = config.radius_for_sigma(sigma) if r is None else r
        pred, table, pi, di, decided = _match_pass(transform, current_field.XY, det_xy, r, first,
                                                   decided)
        if first is None:
            first = table
        if len(pi) < 4:
            return IdentificationFailure(
                f"only {len(pi)} stars match the predicted field within {r:.1f} px", stats,
                {"n_matched": int(len(pi))})
        refitted = not _same_pairs(fitted, pi, di)
        if refitted:  # (the same pairs on the same plane: the fit they give is `transform`, its residuals `resid`)
            fit, resid = fit_affine_residuals(current_field.XY.take(pi, axis=0), det_xy.take(di, axis=0))
            if not fit:
                return IdentificationFailure(fit.reason, stats)
            transform, fitted = fit, (pi, di)
        if options.recenter and step == len(steps) - 2:
            current_field, transform, resid, fitted = _recentre(transform, current_field, det_xy, (pi, di),
                                                                options.principal_px)
            refitted = True
        if refitted:
            measured, robust = _scatter_px(resid)
            if math.isfinite(measured):
                sigma = measured
        if len(steps) == 1 and len(pi) >= EXTRA_PASS_GROWTH * max(n_start, 3):
            # a start from a few stars in one corner (common stars of a small field) extrapolates
            # poorly: the fit of the many stars it found predicts the rest once more
            steps.append(None)
    # (refitted: the first match's pairs, which the verification's predictions move little from)
    prediction = (None, None, first) if refitted else (transform, pred, table)
    return transform, current_field, pi, di, sigma, (resid, robust), prediction


def _recentre(transform, field, det_xy, pairs, principal_px):
    """Re-centre the tangent plane on the optical axis and refit ``pairs`` there: a prior pointing off
    by 0.5 deg would otherwise leave ~0.5 px of projective error (on the matched stars' mean when the
    principal point is not given: star lists with another origin work too). Returns ``(field,
    transform, residual_px, fitted)``; ``fitted`` the pairs when ``transform`` is their fit on the new
    plane, None when that refit failed (the old transform is kept)."""
    pi, di = pairs
    det_m = det_xy.take(di, axis=0)
    centre_xy = np.add.reduce(det_m, axis=0) / len(det_m) if principal_px is None \
        else np.asarray(principal_px, float)  # (the mean, without np.mean's Python layers)
    # transform.inverse_apply of one point: the same numbers (solve_2x2), in Python floats
    (cx, cy), (ox, oy), f = centre_xy.tolist(), transform.offset.tolist(), field.focal_length_px
    u, v = solve_2x2(transform.matrix, (cx - ox, cy - oy))
    if field.center_enu.tobytes() == _ZENITH_BYTES:
        # about the zenith the basis is the identity: its product adds +0.0 terms to (u / f, v / f, 1), the
        # same numbers (+ 0.0: a -0.0 turns +0.0 there too) without the basis and the product
        new_center = np.array([u / f + 0.0, v / f + 0.0, 1.0])
    else:
        new_center = np.dot(tangent_basis(field.center_enu).T, np.array([u / f, v / f, 1.0]))  # (np.dot: cheaper @)
    field = field.about(new_center)
    XY_m = field.XY.take(pi, axis=0)
    refit, refit_resid = fit_affine_residuals(XY_m, det_m)
    if refit:
        return field, refit, refit_resid, pairs
    return field, transform, det_m - transform.apply(XY_m), None


def _verify(transform, field, det_xy, matches, config: IdentifyConfig, box, options: RefineOptions,
            stats: IdentifyStats) -> FrameSolution | IdentificationFailure:
    """The frame's verdict: enough stars, an rms at the frame's centroid scatter (at most the
    config's largest), a small chance-match probability at the frame's eq. 7 radius.
    ``matches = (pi, di, sigma_px, prediction)``: ``prediction`` as :func:`_match_and_refit` returns it."""
    pi, di, sigma, prediction = matches
    radius = config.radius_for_sigma(sigma)
    sigma_used = min(max(sigma, config.centroid_sigma_px), config.max_centroid_sigma_px)
    if prediction is not None and prediction[0] is transform:  # the last match's prediction: the same numbers
        pred, table = prediction[1], prediction[2]
    else:
        pred, table = transform.apply(field.XY), None
        if prediction is not None and isinstance(prediction[2], NearPairs):
            table = pairs_moved(prediction[2], pred, det_xy)
    inside = _inside(pred, box)
    n_pred = int(np.count_nonzero(inside))
    residual = det_xy.take(di, axis=0) - pred.take(pi, axis=0)
    n = len(pi)
    (x0, y0), (x1, y1) = box[0].tolist(), box[1].tolist()
    area = max(x1 - x0, 1.0) * max(y1 - y0, 1.0)  # (np.maximum's numbers in Python floats; NaN stays NaN)
    lfa = log10_false_alarm(n, n_pred, len(det_xy), radius, area, options.n_trials, options.n_given)
    rms = rms_px(residual)
    diag = {"n_matched": n, "n_predicted": n_pred, "rms_px": rms, "log10_false_alarm": lfa,
            "sigma_px": sigma_used, "match_radius_px": radius}
    failure = verdict(n, rms, sigma_used, lfa, config, stats, diag)
    if failure is not None:
        return failure
    oi, od, ores = far_matches(pred, det_xy, pi, di, inside, OUTLIER_RADIUS_FACTOR * radius, table)
    return frozen_instance(FrameSolution, transform=transform, field=field, det_index=di, field_index=pi,
                           residual_px=residual, n_predicted=n_pred, log10_false_alarm=lfa, stats=stats,
                           outlier_det_index=od, outlier_field_index=oi, outlier_residual_px=ores,
                           sigma_px=sigma_used, match_radius_px=radius)


#: An outlier star may lie this many eq. 7 radii from its prediction (4.5 px at the default 0.3 px noise).
OUTLIER_RADIUS_FACTOR = 3.0


def far_matches(pred_xy: np.ndarray, det_xy: np.ndarray, pi: np.ndarray, di: np.ndarray, inside: np.ndarray,
                radius_px: float, table: NearPairs | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Predicted field stars left unmatched whose one detection within ``radius_px`` is unambiguous.

    A star of a double, or one whose catalog motion is poor, sits beyond the eq. 7 radius or the
    screen (a real frame: 2 px off while the rest fit at 0.2 px). When it is the only detection
    within ``radius_px`` of its prediction, that detection is near no other prediction, and it is
    not already matched, it is the star: reported (with its id) instead of dropped without a word,
    and kept out of the fits. ``table``: the :class:`~dzc.identification.matching.NearPairs` of
    ``pred_xy`` when the caller has them. Returns ``(field_index, det_index, residual_px)``.
    """
    cand = inside.nonzero()[0]
    if len(cand) == 0 or len(det_xy) == 0:
        return np.empty(0, np.intp), np.empty(0, np.intp), np.empty((0, 2))
    # every prediction on the sensor takes part, so a detection near a matched star is ambiguous
    if table is not None and radius_px <= table.reach_px:
        fa, b = match_in_pairs(table, radius_px, inside)  # (the table's field indices)
    else:
        if table is None:
            a, b, _d = match_unique(pred_xy.take(cand, axis=0), det_xy, radius_px)
        else:  # the pairs do not reach that far: the table of the predictions on the sensor
            a, b = match_in_table(distance_table(pred_xy.take(cand, axis=0), det_xy), radius_px)
        fa = cand[a]
    matched_field = np.zeros(len(pred_xy), bool)
    matched_field[pi] = True
    matched_det = np.zeros(len(det_xy), bool)
    matched_det[di] = True
    ok = ~(matched_field.take(fa) | matched_det.take(b))  # (De Morgan: one call fewer)
    fi, dj = fa[ok], b[ok]
    return fi, dj, det_xy.take(dj, axis=0) - pred_xy.take(fi, axis=0)


#: A true star lies beyond this many sigma (2-D Gaussian) with probability exp(-k^2/2) = 0.4 %.
SCREEN_SIGMAS = 3.3
#: Smallest screening radius: leaves room for optics beyond the affine model.
SCREEN_FLOOR_PX = 0.3
#: Largest accepted magnitude mismatch (mag) beyond 6 robust sigma of the frame's photometry.
SCREEN_MAG_FLOOR = 2.5


def _median(x: np.ndarray, overwrite: bool = False) -> np.ndarray:
    """Median along the first axis by sorting: for the few dozen values here, several times
    faster than ``np.median``'s general machinery. ``overwrite``: ``x`` is a temporary, sorted in place."""
    s = x if overwrite else x.copy()
    s.sort(axis=0)  # (np.sort's copy and sort without its Python wrapper)
    n = len(s)
    return s[n // 2] if n % 2 else 0.5 * (s[n // 2 - 1] + s[n // 2])


def screen_matches(residual_px: np.ndarray, radius_px: float, flux: np.ndarray | None,
                   catalog_mag: np.ndarray, err_px: np.ndarray | None = None,
                   robust_sigma_px: float | None = None) -> np.ndarray:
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
    the bound. ``robust_sigma_px``: that robust sigma when the caller has it (:func:`_robust_sigma_px`).
    """
    r = np.asarray(residual_px, float)
    if len(r) < 6:
        return np.ones(len(r), bool)
    sigma = _robust_sigma_px(r) if robust_sigma_px is None else robust_sigma_px
    limit = max(SCREEN_FLOOR_PX, SCREEN_SIGMAS * sigma)
    if err_px is not None:
        own = SCREEN_SIGMAS * np.max(np.asarray(err_px, float).reshape(-1, 2), axis=1)
        limit = np.minimum(np.maximum(limit, np.where(np.isfinite(own), own, 0.0)), radius_px)
    else:
        limit = min(limit, radius_px)  # (Python floats: both finite, np.minimum's number)
    r0, r1 = r[:, 0], r[:, 1]
    keep = r0 * r0 + r1 * r1 <= limit * limit
    if flux is not None:
        good = flux > 0
        if np.count_nonzero(good) == len(good):  # (the usual case: no indexing; all() without its layer)
            keep &= _magnitude_agrees(np.asarray(catalog_mag, float) + 2.5 * np.log10(flux))
        elif good.sum() >= 6:
            keep[good] &= _magnitude_agrees(np.asarray(catalog_mag, float)[good] + 2.5 * np.log10(flux[good]))
    return keep


def _magnitude_agrees(delta: np.ndarray) -> np.ndarray:
    """Catalog minus instrumental magnitudes within ``max(SCREEN_MAG_FLOOR, 6 sigma)`` of their median."""
    dev = np.abs(delta - _median(delta))  # (|offset| once: its median and the test)
    spread = 1.4826 * _median(dev)
    return dev <= max(SCREEN_MAG_FLOOR, 6.0 * spread)


def _robust_sigma_px(r: np.ndarray) -> float:
    """1.4826 times the median absolute deviation of (n, 2) residuals over both axes."""
    dev = r - _median(r)
    np.abs(dev, out=dev)
    return 1.4826 * float(_median(dev.ravel(), overwrite=True))  # (a temporary: sorted where it is)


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
    cos_off = np.dot(field.enu, field.center_enu)  # (np.dot: the same product as @, cheaper)
    sensor_sr = float(shape_px[0]) * float(shape_px[1]) / field.focal_length_px**2
    field_rad = None  # the whole field's radius, for the tiers that search it (taken when first needed)
    refine = _NO_OPTIONS if det_err_px is None and principal_px is None \
        else RefineOptions(det_err_px=det_err_px, principal_px=principal_px)  # (frozen: one for all tiers)
    for k, (n_det, n_cat, margin_deg) in enumerate(config.triangle_tiers):
        if margin_deg is None:
            if field_rad is None:
                field_rad = float(np.arccos(min(max(float(cos_off.min()), -1.0), 1.0)))
            n_cat = _density_scaled(n_cat, field_rad, sensor_sr)
            candidates = np.arange(min(n_cat, len(field)))
        else:
            n_cat, cos_radius = _kept(_tier_search, (shape_px[0], shape_px[1]), field.focal_length_px, config,
                                      n_cat, margin_deg)
            candidates = (cos_off >= cos_radius).nonzero()[0][:n_cat]
        min_votes = config.first_tier_min_votes if k == 0 and len(config.triangle_tiers) > 1 else 1
        result = _identify_with(det_xy, field, shape_px, config, (n_det, candidates, min_votes), stats, det_flux,
                                refine)
        if result:
            return result
        failure = result
        if n_det >= len(det_xy) and n_cat >= len(field) and margin_deg is None:
            break
    return failure


def _kept(function, *args):
    """``function(*args)`` of an :func:`functools.lru_cache` function of scalars and the config, from
    its cache; computed afresh when an argument cannot be hashed (a config holding lists)."""
    try:
        return function(*args)
    except TypeError:
        return function.__wrapped__(*args)


@lru_cache(maxsize=256)
def _tier_search(shape_px: tuple, focal_length_px: float, config: IdentifyConfig, n_cat: int,
                 margin_deg: float) -> tuple[int, float]:
    """A tier's ``(catalog count, cos(search radius))`` around the prior pointing: the sensor's
    half-diagonal on the sky (for a focal length up to ``focal_tolerance`` shorter than written) plus
    ``margin_deg``. Scalars of the camera and the config only: kept (the same for every frame)."""
    half_diag_rad = float(np.arctan(0.5 * np.hypot(*shape_px) / focal_length_px * np.exp(config.log_scale_tolerance)))
    radius = half_diag_rad + np.deg2rad(margin_deg)
    sensor_sr = float(shape_px[0]) * float(shape_px[1]) / focal_length_px**2
    return _density_scaled(n_cat, radius, sensor_sr), np.cos(radius)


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
    scaled = int(round(float(n_cat * min(max(ratio / REFERENCE_AREA_RATIO, 1.0), MAX_DENSITY_FACTOR))))
    return min(scaled, max(n_cat, MAX_SCALED_CATALOG))


def _identify_with(det_xy, field, shape_px, config, tier, stats, det_flux=None, refine=RefineOptions()):
    """One attempt: triangles of the ``n_det`` brightest detections against those of the
    ``candidates`` field stars (``tier = (n_det, candidates, min_votes)``), clustering of the similarity
    hypotheses, refinement of the best one when at least ``min_votes`` triangle pairs agree on it
    (``refine`` gives its detection errors and principal point)."""
    n_det, candidates, min_votes = tier
    eps, diag_px, cat_sides, scale_tol = _kept(_triangle_limits, (shape_px[0], shape_px[1]), config)
    obs = triangle_sides(det_xy[:n_det], config.min_side_px, diag_px, logs=True)
    cat_xy = field.XY.take(candidates, axis=0)
    cat, index = _catalog_triangles(field, candidates, *cat_sides, cat_xy)
    stats.triangles_built += len(obs) + len(cat)
    oi, ci = index.candidates(obs, scale_tol, eps)
    stats.triangle_comparisons += len(oi)
    if len(oi) == 0:
        return IdentificationFailure("no catalog triangle matches the observed ones", stats)

    # the vertices in side order, of the candidates only
    obs_vertices, cat_vertices = paired_vertices(obs, oi, cat, ci)
    # laid out (coordinate, vertex, pair): the fits run on rows of all pairs
    det_pts = det_xy.T.take(obs_vertices.T, axis=1)
    cat_pts = cat_xy.T.take(cat_vertices.T, axis=1)
    best = _vote(similarity_rows_shared(cat_pts, det_pts), config, shape_px)
    if best is None:
        return IdentificationFailure("no triangle pair is consistent with a similarity transform", stats)
    votes, parity, members = best
    if votes < min_votes:
        return IdentificationFailure(f"only {votes} triangle pairs agree (this tier needs {min_votes})", stats)
    stats.hypotheses += votes
    det_ids = obs_vertices.take(members, axis=0).ravel()
    cat_ids = cat_vertices.take(members, axis=0).ravel()
    pair_det, pair_cat = _voted_pairs(det_ids, cat_ids, len(cat_xy))
    # (its rms unused: the coarse match's refit measures the scatter)
    start = fit_similarity(cat_xy.take(pair_cat, axis=0), det_xy.take(pair_det, axis=0), parity, with_rms=False)
    if not start:
        return IdentificationFailure(start.reason, stats)
    coarse = max(COARSE_RADIUS_FACTOR * config.match_radius_px, MIN_COARSE_RADIUS_PX)
    # (RefineOptions written out: dataclasses.replace's generic machinery costs several times more)
    options = frozen_instance(RefineOptions, coarse_radius_px=coarse, n_trials=max(1, stats.triangle_comparisons),
                              recenter=refine.recenter, box=refine.box, det_tree=None,
                              det_err_px=refine.det_err_px, n_given=3, principal_px=refine.principal_px)
    return refine_solution(start, det_xy, field, shape_px, config, options, stats=stats, det_flux=det_flux)


@lru_cache(maxsize=64)
def _triangle_limits(shape_px: tuple, config: IdentifyConfig) -> tuple:
    """``(eps, diag_px, (min_side, max_side), scale_tolerance)`` of :func:`_identify_with`: the side
    error, the sensor's diagonal, the catalog triangles' side range in the nominal scale (the image
    may be up to ``exp(+-log_scale_tolerance)`` larger) and the fractional scale tolerance. Scalars
    of the camera and the config only: kept."""
    diag_px = float(np.hypot(*shape_px))
    log_tol = config.log_scale_tolerance
    cat_sides = (config.min_side_px * np.exp(-log_tol), diag_px * np.exp(log_tol))
    return 2.0 * config.match_radius_px, diag_px, cat_sides, float(np.expm1(log_tol))


#: catalog triangle indexes kept on one field (the tiers and side ranges of a few cameras)
CATALOG_CACHE_SIZE = 8


def _catalog_triangles(field: FieldStars, candidates: np.ndarray, min_side: float, max_side: float,
                       cat_xy: np.ndarray | None = None):
    """The triangles of the ``candidates`` field stars and their :class:`TriangleIndex`, kept on the
    field: a field identified again (another star list of the same pointing) does not rebuild them.
    The field is frozen (its stars never change), so the key is what selects: stars and side range.
    ``cat_xy``: ``field.XY[candidates]`` when the caller has it."""
    cache = field.__dict__.setdefault("_triangle_cache", {})  # (a frozen dataclass: no setattr)
    key = (candidates.tobytes(), float(min_side), float(max_side))
    found = cache.get(key)
    if found is None:
        cat = triangle_sides(field.XY.take(candidates, axis=0) if cat_xy is None else cat_xy, min_side, max_side,
                             logs=True, compact=False)  # (indexed at once: the excluded ones get no shape)
        found = (cat, TriangleIndex.build(cat))
        if len(cache) >= CATALOG_CACHE_SIZE:
            cache.pop(next(iter(cache)))
        cache[key] = found
    return found


def _vote(shared: tuple, config: IdentifyConfig, shape_px: tuple[int, int]):
    """The parity and the largest group of consistent triangle-pair hypotheses: ``(votes, parity,
    members)`` or None. ``shared``: :func:`similarity_rows_shared` of the pairs. Parity +1 first; the
    other is fitted and clustered only when it could gather more votes (ties go to the first)."""
    eps, log_tol = 2.0 * config.match_radius_px, config.log_scale_tolerance
    n_pairs = len(shared[4])
    best = None
    for parity in (1, -1):
        if best is not None and n_pairs <= best[0]:
            break  # no more hypotheses than that (votes must exceed the best to win)
        if best is not None and similarity_rows_passing_bound(shared, parity, _SQRT2 * eps) <= best[0]:
            continue  # (the mirrored parity: fewer could pass the rms test below than the best has votes)
        a, b, rms = similarity_rows_rms(shared, parity)
        # sqrt(2) eps: the 3-point rms has 1 degree of freedom (residual_rms); the test is the one it
        # always was, sum of squared residuals <= 2 eps^2; the scale tested on those that pass it
        # (the mirrored parity: few), the shifts computed for the survivors only
        idx = (rms <= _SQRT2 * eps).nonzero()[0]
        if len(idx) == 0 or (best is not None and len(idx) <= best[0]):
            continue
        a, b = a.take(idx), b.take(idx)
        scale_ok = (np.abs(np.log(np.maximum(np.hypot(a, b), 1e-300))) <= log_tol).nonzero()[0]
        if len(scale_ok) < len(idx):
            idx, a, b = idx.take(scale_ok), a.take(scale_ok), b.take(scale_ok)
        if len(idx) == 0 or (best is not None and len(idx) <= best[0]):
            continue
        if len(idx) > config.max_hypotheses:
            keep = np.argsort(rms.take(idx))[: config.max_hypotheses]
            idx, a, b = idx.take(keep), a.take(keep), b.take(keep)
        # the hypotheses' shifts written straight into the clustering's table (rows 0 and 3)
        feats = np.empty((6, len(idx)))
        similarity_rows_shifts(shared, parity, a, b, idx, feats[::3])
        votes, members = _cluster_table(a, b, feats, parity, shape_px)
        if best is None or votes > best[0]:
            best = (votes, parity, idx[members])
    return best


def _voted_pairs(det_ids: np.ndarray, cat_ids: np.ndarray, n_cat: int) -> tuple[np.ndarray, np.ndarray]:
    """(detection, star) pairs of the winning hypotheses' vertices: for each detection its most voted
    catalog star, one detection per star, most votes first (ties in lexicographic order). Returns
    ``(det_index, cat_index)``."""
    # the pairs in lexicographic order with their votes: one 1-D unique of a combined key (np.unique
    # with axis=0 costs several times more), written out (np.unique's own layers cost more still)
    keys = det_ids * n_cat + cat_ids
    keys.sort()
    first = np.empty(len(keys), bool)
    first[:1] = True
    np.not_equal(keys[1:], keys[:-1], out=first[1:])
    starts = first.nonzero()[0]
    ends = np.empty_like(starts)
    ends[:-1] = starts[1:]
    ends[-1:] = len(keys)
    det, cat = np.divmod(keys.take(starts), n_cat)
    order = (starts - ends).argsort(kind="stable")  # most votes first
    # (each detection and star once: as many of them as pairs; counts, cheaper than the bincounts' maxima)
    if np.count_nonzero(np.bincount(det)) == len(det) and np.count_nonzero(np.bincount(cat)) == len(cat):
        return det.take(order), cat.take(order)  # one star per detection already (all hypotheses agree): all kept
    used_d, used_c, keep = set(), set(), []
    for k, d, c in zip(order.tolist(), det.take(order).tolist(), cat.take(order).tolist()):  # Python ints
        if d not in used_d and c not in used_c:
            used_d.add(d)
            used_c.add(c)
            keep.append(k)
    return det.take(keep), cat.take(keep)


def _cluster(params: np.ndarray, parity: int, shape_px: tuple[int, int]) -> tuple[int, np.ndarray]:
    """Largest group of mutually consistent similarity hypotheses.

    Each hypothesis is represented by where it sends three reference points
    spread over the field; two agree when those land within 15 px.
    """
    a, b, tx, ty = params.T
    feats = np.empty((6, len(a)))  # (written row by row: np.stack's Python layers cost more than the arithmetic)
    feats[0], feats[3] = tx, ty
    return _cluster_table(a, b, feats, parity, shape_px)


def _cluster_table(a: np.ndarray, b: np.ndarray, feats: np.ndarray, parity: int,
                   shape_px: tuple[int, int]) -> tuple[int, np.ndarray]:
    """:func:`_cluster` of the hypotheses ``a, b`` whose shifts ``tx, ty`` are rows 0 and 3 of the
    (6, n) ``feats``: its other rows are filled in here."""
    w, h = shape_px
    # the images of (0, 0), (w / 2, 0) and (0, h / 2), x then y, one row each (the terms that vanish
    # at a zero coordinate left out: the same numbers)
    x1, y2 = 0.5 * w, parity * (0.5 * h)
    tx, ty = feats[0], feats[3]
    n = len(a)
    np.add(a * x1, tx, out=feats[1])
    np.subtract(tx, b * y2, out=feats[2])
    np.add(b * x1, ty, out=feats[4])
    np.add(a * y2, ty, out=feats[5])
    extent = np.maximum.reduce(feats, axis=1) - np.minimum.reduce(feats, axis=1)
    if extent[extent.argmax()] <= CLUSTER_RADIUS_PX:  # (the largest by argmax: cheaper than a reduction)
        return n, np.arange(n)  # all agree (the usual case: every surviving hypothesis is the true one)
    found = _cluster_about_core(feats) if CLUSTER_CORE_MIN < n <= CLUSTER_BRUTE_MAX else None
    if found is not None:
        return found
    if n <= CLUSTER_BRUTE_MAX:
        within = np.ones((n, n), bool)
        for col in feats:
            within &= np.abs(col[:, None] - col[None, :]) <= CLUSTER_RADIUS_PX
        counts = np.count_nonzero(within, axis=1)
        best = int(np.argmax(counts))
        return int(counts[best]), np.flatnonzero(within[best])
    row, col = _pairs_within(feats.T, CLUSTER_RADIUS_PX)
    counts = np.bincount(row, minlength=n)
    best = int(np.argmax(counts))
    return int(counts[best]), col[row == best]


def _cluster_about_core(feats: np.ndarray) -> tuple[int, np.ndarray] | None:
    """:func:`_cluster`'s count when most hypotheses agree and a few do not (a false triangle pair or two).

    The hypotheses within ``0.49 CLUSTER_RADIUS_PX`` of the median on every feature (``feats``: one
    row per feature) all agree with one another (triangle inequality, with room for rounding); only
    the others are compared with everyone, a few rows instead of the n x n table, for the same counts
    and members. None when that core holds fewer than ``1 - CLUSTER_MAX_OUTSIDE`` of them.
    """
    n = feats.shape[1]
    centre = np.partition(feats, n // 2, axis=1)[:, n // 2]
    core = np.maximum.reduce(np.abs(feats - centre[:, None]), axis=0) <= 0.49 * CLUSTER_RADIUS_PX
    out = (~core).nonzero()[0]
    if len(out) > CLUSTER_MAX_OUTSIDE * n:
        return None
    # each outside hypothesis against all: who agrees with it (the relation is symmetric), all features
    # in one (feature, outside, all) table (a loop over the features costs five calls each)
    close = np.abs(feats.take(out, axis=1)[:, :, None] - feats[:, None, :]) <= CLUSTER_RADIUS_PX
    within = np.logical_and.reduce(close, axis=0)
    # a core hypothesis agrees with the whole core and with the outside ones whose row says so; an
    # outside one with those of its row (integers: the same counts, without selecting the core's columns)
    counts = np.add.reduce(within, axis=0) + (n - len(out))
    counts[out] = np.add.reduce(within, axis=1)
    best = int(counts.argmax())
    if core[best]:
        members = core.copy()
        members[out] = within[:, best]
    else:
        members = within[int(np.searchsorted(out, best))]
    return int(counts[best]), members.nonzero()[0]


#: two similarity hypotheses agree when they send each reference point within this of each other (px)
CLUSTER_RADIUS_PX = 15.0
#: above this many hypotheses, those close to the median are counted as a whole (:func:`_cluster_about_core`)
CLUSTER_CORE_MIN = 8
#: the largest fraction of hypotheses outside that core for it to be worth it
CLUSTER_MAX_OUTSIDE = 0.25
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
