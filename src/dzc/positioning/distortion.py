"""Lens distortion fixed to the camera, fitted jointly over all frames of a cycle.

The lens model is :class:`dzc.camera.Distortion` (Brown-Conrady radial ``k1, k2`` and
decentering ``p1, p2`` about the nominal principal point, normalised by the nominal focal
length). Each frame's identified stars give pairs of tangent-plane places ``XY`` (exact
observed places about the trial zenith) and measured pixels ``m``. The model of a star of
frame ``k`` is::

    level_k(undistort(m; c)) = A_k XY + t_k

with a free affine map per frame (6 parameters, what the station fit uses) and the
distortion coefficients ``c`` shared by all frames. Undistortion is linearised about the
current ``c`` (``undistort(m; c + dc) ~ undistort(m; c) - J dc`` with ``J`` the basis of
:func:`dzc.camera.distortion_basis`) and iterated (Gauss-Newton, exact undistortion and
levelling every pass). The frames' affine parameters are eliminated by projecting each
frame's equations onto the complement of its affine design, so the normal matrix is 4 x 4.
A distortion fixed to the camera is non-affine and turns with the frames while the sky does
not, so it separates from the sky; an error of the principal point is absorbed (to first
order) by the decentering terms.

Which terms are kept: all four are fitted, then the least significant is dropped while any
coefficient is below ``min_significance`` sigmas (backward elimination); what is left is kept
only when it passes the F-test against no distortion (``p < max_p_value``) and lowers the
residual rms by at least ``min_rms_drop`` (a fraction). Sigmas are the formal ones times the
residual scatter (``rss / dof``).
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np

from ..camera import Distortion, _turn_rays, distortion_basis, leveling_rotation, undistort_pixels
from ..units import ARCSEC

NAMES = Distortion.NAMES


@dataclass(frozen=True)
class DistortionConfig:
    """Settings of :func:`fit_distortion`.

    Attributes
    ----------
    min_significance : float
        A coefficient is kept only when ``|value| / sigma`` exceeds this.
    max_p_value : float
        The kept set must pass the F-test against no distortion at this false-alarm probability.
    min_rms_drop : float
        ... and lower the rms of the star residuals by at least this fraction.
    min_stars : int
        Fewest stars (all frames) a fit needs.
    iterations : int
        Gauss-Newton passes per candidate set.
    clip_sigma : float
        Stars whose 2-D residual exceeds this many per-axis robust sigmas are left out.
    """

    min_significance: float = 3.0
    max_p_value: float = 1e-4
    min_rms_drop: float = 0.01
    min_stars: int = 30
    iterations: int = 4
    clip_sigma: float = 4.0


@dataclass(frozen=True)
class DistortionFit:
    """The lens distortion of a cycle: fitted (with sigmas and the test that kept it) or given by a calibration.

    Attributes
    ----------
    distortion : Distortion or None
        The coefficients applied (significant ones; the others zero); None when none is applied.
    source : str
        ``"fitted"`` (this cycle's stars), ``"calibration"`` (the camera's stored one), ``"none"``.
    kept : tuple of str
        Names of the coefficients applied.
    values, sigmas : dict
        Per coefficient (``k1, k2, p1, p2``): the value and 1-sigma of the full four-term fit
        (for a kept coefficient: of the final fit with the kept terms only).
    reason : str
        Why the distortion was or was not applied, in words.
    rms_before_px, rms_after_px : float
        Per-axis rms of the star residuals (all frames, per-frame affine) without and with it.
    p_value : float
        F-test probability that the residual drop is chance (NaN when nothing was tested).
    corner_px : float
        Largest displacement of the applied distortion at the sensor's corners (pixels).
    n_stars, n_frames : int
    """

    distortion: Distortion | None
    source: str
    kept: tuple[str, ...] = ()
    values: dict = field(default_factory=dict)
    sigmas: dict = field(default_factory=dict)
    reason: str = ""
    rms_before_px: float = float("nan")
    rms_after_px: float = float("nan")
    p_value: float = float("nan")
    corner_px: float = 0.0
    n_stars: int = 0
    n_frames: int = 0

    def __bool__(self) -> bool:
        return bool(self.distortion)

    def to_document(self) -> dict:
        """JSON-ready: ``applied``, ``source``, ``kept``, per coefficient value and sigma, the test."""
        def num(v, digits=None):
            v = float(v)
            return None if not np.isfinite(v) else (round(v, digits) if digits else v)

        coeffs = self.distortion.to_document() if self.distortion else {n: 0.0 for n in NAMES}
        return {
            "applied": bool(self.distortion),
            "source": self.source,
            "kept": list(self.kept),
            "coefficients": coeffs,
            "fitted": {n: num(self.values[n]) for n in NAMES if n in self.values},
            "sigmas": {n: num(self.sigmas[n]) for n in NAMES if n in self.sigmas},
            "reason": self.reason,
            "rms_before_px": num(self.rms_before_px, 5),
            "rms_after_px": num(self.rms_after_px, 5),
            "p_value": num(self.p_value),
            "corner_px": num(self.corner_px, 4),
            "n_stars": int(self.n_stars),
            "n_frames": int(self.n_frames),
        }

    def summary(self) -> str:
        """One line for the console."""
        if self.source == "calibration":
            d = self.distortion
            return (f"distortion: from the calibration, k1 {d.k1:.4g}, k2 {d.k2:.4g}, p1 {d.p1:.3g}, p2 {d.p2:.3g} "
                    f"({self.corner_px:.2f} px at the corners)")
        if not self.distortion:
            return f"distortion: none applied ({self.reason})"
        terms = ", ".join(f"{n} {self.values[n]:.4g} +- {self.sigmas[n]:.2g}" for n in self.kept)
        return (f"distortion: fitted {terms}; {self.corner_px:.2f} px at the corners, star rms "
                f"{self.rms_before_px:.3f} -> {self.rms_after_px:.3f} px")


@dataclass(frozen=True, eq=False, repr=False)  # private, never compared or shown: half the methods to make at import
class _Stars:
    """The stars of the fit, flat: measured pixels, tangent places, frame of each, levelling rotation of each."""

    xy: np.ndarray  # (N, 2) measured pixels
    XY: np.ndarray  # (N, 2) tangent-plane places times f
    frame: np.ndarray  # (N,) frame index
    rotation: np.ndarray  # (N, 3, 3) the levelling rotation of each star's frame (identity without tilt)
    focal_length_px: float  # nominal: the distortion's normalisation
    level_focal_px: float  # the tilt correction's (fitted) focal length
    principal_px: np.ndarray


def _level(stars: _Stars, coef: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(level pixels, ideal pixels)`` of the stars undistorted with ``coef`` (:func:`dzc.camera.level_pixels`,
    all frames at once)."""
    ideal = undistort_pixels(stars.xy, Distortion(*coef), stars.focal_length_px, stars.principal_px)
    return _turn_rays(ideal, stars.rotation, stars.level_focal_px, stars.principal_px), ideal


@dataclass(frozen=True, eq=False, repr=False)  # private, never compared or shown: half the methods to make at import
class _Projector:
    """Removes each frame's least-squares affine part (in ``XY``) from per-star arrays, all frames at once.

    The frames' orthonormal affine bases ``Q`` (padded to (F, S, 3), zero rows for padding) are computed once
    for a set of stars.
    """

    q: np.ndarray  # (F, S, 3)
    frame: np.ndarray  # (N,) padded row of each star
    slot: np.ndarray  # (N,)

    @classmethod
    def of(cls, stars: _Stars) -> "_Projector":
        frames, frame = np.unique(stars.frame, return_inverse=True)
        counts = np.bincount(frame, minlength=len(frames))
        order = np.argsort(frame, kind="stable")
        slot = np.empty(len(frame), int)
        slot[order] = np.arange(len(frame)) - np.repeat(np.cumsum(counts) - counts, counts)
        design = np.zeros((len(frames), counts.max(), 3))
        mean = np.zeros((len(frames), 2))
        np.add.at(mean, frame, stars.XY)
        mean /= counts[:, None]
        design[frame, slot, :2] = stars.XY - mean[frame]
        design[frame, slot, 2] = 1.0
        q, _r = np.linalg.qr(design)
        q[np.abs(design).sum(axis=2) == 0] = 0.0  # padding rows carry nothing
        return cls(q, frame, slot)

    def __call__(self, values: np.ndarray) -> np.ndarray:
        """``values`` (N, ...) minus their per-frame affine least-squares fit."""
        pad = np.zeros(self.q.shape[:2] + values.shape[1:])
        pad[self.frame, self.slot] = values
        coef = np.einsum("fsi,fs...->fi...", self.q, pad)
        return values - np.einsum("fsi,fi...->fs...", self.q, coef)[self.frame, self.slot]


@dataclass(frozen=True, eq=False, repr=False)  # private, never compared or shown: half the methods to make at import
class _Start:
    """What every fit of one set of stars starts from (no distortion): the same for every set of terms.

    The no-term fit's residuals are the first Gauss-Newton step's right-hand side, so a set's fits share
    the subset, its projector, and the distortion basis and projected residuals of the levelled pixels at
    zero distortion.
    """

    sub: _Stars
    project: _Projector
    basis: np.ndarray  # (n, 2, 4) distortion_basis of the pixels (coef 0: as measured)
    resid: np.ndarray  # (n, 2) project(level pixels)


def _start(stars: _Stars, use: np.ndarray, memo: dict | None) -> _Start:
    """The :class:`_Start` of the stars ``use``, made once per set when ``memo`` (a dict) is given."""
    key = use.tobytes()
    if memo is not None and key in memo:
        return memo[key]
    sub = _subset(stars, use)
    project = _Projector.of(sub)
    level, ideal = _level(sub, np.zeros(4))
    start = _Start(sub, project, distortion_basis(ideal, sub.focal_length_px, sub.principal_px), project(level))
    if memo is not None:
        memo[key] = start
    return start


def _solve(stars: _Stars, use: np.ndarray, terms: np.ndarray, config: DistortionConfig, memo: dict | None = None):
    """Gauss-Newton fit of the coefficients ``terms`` (indices into NAMES) on the stars ``use``.

    Returns ``(coef (4,), cov (p, p), residual (N, 2) of every star, rss, dof)``. ``memo`` (a dict, one per
    :func:`fit_distortion` call) shares each set's :class:`_Start` between its fits.
    """
    coef = np.zeros(4)
    start = _start(stars, use, memo)
    sub, project = start.sub, start.project
    n_frames = project.q.shape[0]
    cov = np.zeros((len(terms), len(terms)))
    ideal, resid = None, start.resid  # resid: project(level), the right-hand side and the residuals
    for _ in range(max(1, config.iterations) if len(terms) else 0):
        basis = start.basis if ideal is None else distortion_basis(ideal, sub.focal_length_px, sub.principal_px)
        A = project(basis[:, :, terms]).reshape(-1, len(terms))
        norm = np.maximum(np.linalg.norm(A, axis=0), 1e-300)  # columns scaled to 1: k1 and k2 differ by r^2
        An = A / norm
        normal = An.T @ (A / norm)  # two buffers: numpy's matmul takes X.T @ X of one buffer to syrk (other rounding)
        step = np.linalg.solve(normal, An.T @ resid.reshape(-1)) / norm
        coef[terms] += step
        level, ideal = _level(sub, coef)
        resid = project(level)
        cov = np.linalg.inv(normal) / np.outer(norm, norm)
        if np.all(np.abs(step) < 1e-6 * np.sqrt(np.diag(cov)) * np.sqrt(np.mean(resid ** 2))):
            break  # steps far below the sigma: converged
    rss = float(np.sum(resid**2))
    dof = 2 * len(sub.xy) - 6 * n_frames - len(terms)
    cov = cov * rss / max(dof, 1)
    full = np.full((len(stars.xy), 2), np.nan)
    full[use] = resid
    return coef, cov, full, rss, dof


def _subset(stars: _Stars, use: np.ndarray) -> _Stars:
    return replace(stars, xy=stars.xy[use], XY=stars.XY[use], frame=stars.frame[use], rotation=stars.rotation[use])


def _clip(stars: _Stars, config: DistortionConfig, memo: dict | None = None):
    """Stars kept after clipping on the full four-term fit (two rounds, robust per-axis scale), and that fit on
    them where the last round made it (None where the second round still changed the set)."""
    use = np.ones(len(stars.xy), bool)
    for _ in range(2):
        fit = _solve(stars, use, np.arange(4), config, memo)
        r2 = np.sum(fit[2]**2, axis=1)
        sig2 = float(np.median(r2[use])) / (2.0 * np.log(2.0))
        new = r2 <= config.clip_sigma**2 * max(sig2, 1e-8)
        if np.array_equal(new, use):
            return use, fit  # the fit of the stars kept: fit_distortion's four-term fit, not made twice
        use = new
    return use, None


#: :func:`_none_can_pass` asks the linear bound to stay below this fraction of ``min_significance``
_BOUND_MARGIN = 0.9


def _none_can_pass(rss0: float, rss: float, dof: int, config: DistortionConfig) -> bool:
    """Whether no coefficient of any subset of the four terms can reach ``min_significance``: backward
    elimination would drop them all, so its fits need not be made.

    For linear least squares the z of term ``j`` in a set ``S`` is exactly
    ``z^2 = (rss(S - j) - rss(S)) dof(S) / rss(S)``; for nested sets ``rss(S - j) <= rss0`` (no term) and
    ``rss(S) >= rss`` (all four), and ``dof(S) <= dof + 3`` (one term), so every z of the elimination is at
    most ``sqrt((rss0 - rss) (dof + 3) / rss)``. The fit is linear up to the undistortion's dependence on
    the coefficients (relative ~``k r^2``, 1e-3 for a lens at a few pixels in the corners) and Gauss-Newton's
    last step: :data:`_BOUND_MARGIN` leaves a hundredfold room for them.
    """
    if not rss > 0 or dof < 1:
        return False
    return max(rss0 - rss, 0.0) * (dof + 3) / rss < (_BOUND_MARGIN * config.min_significance) ** 2


def _eliminate(stars: _Stars, use: np.ndarray, fit, config: DistortionConfig, memo: dict | None = None):
    """Backward elimination from the four-term ``fit``: ``(terms left, coef, cov, rss, dof)`` of the last fit."""
    coef, cov, _r, rss, dof = fit
    terms = list(range(4))
    while terms:
        z = np.abs(coef[terms]) / np.sqrt(np.diag(cov))
        if z.min() >= config.min_significance:
            break
        terms.pop(int(np.argmin(z)))
        coef, cov, _r, rss, dof = _solve(stars, use, np.array(terms, int), config, memo)
    return terms, coef, cov, rss, dof


def fit_distortion(XY: np.ndarray, xy_px: np.ndarray, keep: np.ndarray, tilts_arcsec, camera,
                   level_focal_px: float | None = None, config: DistortionConfig = DistortionConfig()) -> DistortionFit:
    """The lens distortion of a cycle from its identified stars, kept only where significant.

    Parameters
    ----------
    XY : (F, S, 2)
        Tangent-plane places of the stars about the trial zenith, times the nominal focal length.
    xy_px : (F, S, 2)
        Their measured pixels.
    keep : (F, S) bool
        The stars to use: all identified ones of the fitted frames. Outliers are clipped on the residuals
        of the four-term fit (a clipping on the affine residuals alone would select against the distortion).
    tilts_arcsec : sequence of (theta1, theta2) or None
        Per frame, the tilt of the CCD axes the station fit corrects for (arcsec).
    camera : dzc.camera.CameraModel
        Its nominal focal length and principal point define the distortion's normalisation.
    level_focal_px : float, optional
        Focal length of the tilt correction (the fitted one; default the nominal).
    config : DistortionConfig

    Returns
    -------
    DistortionFit
        With ``distortion`` None when no term is significant (or too few stars).
    """
    f, pp = camera.focal_length_px, camera.principal_px
    frame, slot = np.nonzero(keep)
    rotations = np.stack([np.eye(3) if t is None else leveling_rotation(t[0] * ARCSEC, t[1] * ARCSEC)
                          for t in tilts_arcsec]) if len(tilts_arcsec) else np.zeros((0, 3, 3))
    stars = _Stars(xy_px[frame, slot], XY[frame, slot], frame, rotations[frame], f, level_focal_px or f, pp)
    n_frames = len(np.unique(frame))
    if len(frame) < config.min_stars or 2 * len(frame) - 6 * n_frames - 4 < 10:
        return DistortionFit(None, "none", reason=f"too few stars to fit it ({len(frame)} in {n_frames} frames)",
                             n_stars=len(frame), n_frames=n_frames)
    memo: dict = {}  # the fits of one set of stars share its start (the no-term fit is the first step's)
    use, full = _clip(stars, config, memo)
    n_use = int(use.sum())
    _c0, _cv0, _r0, rss0, dof0 = _solve(stars, use, np.arange(0), config, memo)
    full = full if full is not None else _solve(stars, use, np.arange(4), config, memo)
    coef, cov, _r, rss, dof = full
    values = {n: float(coef[i]) for i, n in enumerate(NAMES)}
    sigmas = {n: float(np.sqrt(cov[i, i])) for i, n in enumerate(NAMES)}
    if _none_can_pass(rss0, rss, dof, config):
        terms = []  # what the elimination would end with (and its rms_after is rms0 either way)
    else:
        terms, coef, cov, rss, dof = _eliminate(stars, use, full, config, memo)
    rms0, rms1 = np.sqrt(rss0 / (2 * n_use)), np.sqrt(rss / (2 * n_use))
    common = dict(values=values, sigmas=sigmas, rms_before_px=float(rms0), n_stars=n_use, n_frames=n_frames)
    if not terms:
        return DistortionFit(None, "none", reason=f"no coefficient above {config.min_significance:g} sigma",
                             rms_after_px=float(rms0), **common)
    # only where a lens is fitted: scipy.special costs ~0.2 s of start-up (scipy.stats ~0.5 s)
    from scipy.special import fdtrc  # the F distribution's sf

    p = len(terms)
    F = ((rss0 - rss) / p) / (rss / dof)
    p_value = float(fdtrc(p, dof, F))
    drop = 1.0 - rms1 / rms0
    kept = tuple(NAMES[i] for i in terms)
    for i in terms:  # the kept terms' values and sigmas are those of the final fit
        values[NAMES[i]], sigmas[NAMES[i]] = float(coef[i]), float(np.sqrt(cov[terms.index(i), terms.index(i)]))
    if p_value >= config.max_p_value or drop < config.min_rms_drop:
        why = (f"{', '.join(kept)} not significant as a set (F-test p = {p_value:.2g}, rms drop {100 * drop:.2f} %; "
               f"needs p < {config.max_p_value:g} and >= {100 * config.min_rms_drop:g} %)")
        return DistortionFit(None, "none", reason=why, rms_after_px=float(rms0), p_value=p_value, **common)
    dist = Distortion(*coef)
    from ..camera import corner_displacement_px

    why = (f"{', '.join(kept)} above {config.min_significance:g} sigma, F-test p = {p_value:.2g}, "
           f"rms drop {100 * drop:.1f} %")
    return DistortionFit(dist, "fitted", kept, reason=why, rms_after_px=float(rms1), p_value=p_value,
                         corner_px=corner_displacement_px(dist, camera), **{**common, "values": values,
                                                                            "sigmas": sigmas})


def calibration_fit(camera) -> DistortionFit:
    """The :class:`DistortionFit` of a camera whose distortion is given (a stored calibration)."""
    from ..camera import corner_displacement_px

    d = camera.distortion
    return DistortionFit(d, "calibration", tuple(n for n in NAMES if getattr(d, n) != 0.0),
                         values=d.to_document(), reason="the camera's stored calibration",
                         corner_px=corner_displacement_px(d, camera))


def undistort_prepared(prep, distortion: Distortion | None, camera):
    """The prepared frames (:class:`dzc.positioning.frames.PreparedFrames`) with undistorted pixels."""
    if not distortion:
        return prep
    xy = prep.xy_px.copy()
    xy[prep.valid] = undistort_pixels(prep.xy_px[prep.valid], distortion, camera.focal_length_px, camera.principal_px)
    return replace(prep, xy_px=xy)


@dataclass(frozen=True)
class CycleStars:
    """One cycle's stars for a distortion fit: what :func:`fit_distortion` takes."""

    XY: np.ndarray  # (F, S, 2)
    xy_px: np.ndarray  # (F, S, 2) measured pixels
    keep: np.ndarray  # (F, S) identified stars of the fitted frames (clipped by the distortion fit itself)
    tilts_arcsec: tuple
    level_focal_px: float


def cycle_stars(cycle, result, catalog, config=None) -> CycleStars | None:
    """The identified stars of a solved cycle, after its station iteration (None: no station possible).

    The camera's own distortion, if any, is not applied: these are the measured pixels.
    """
    from .frames import prepare_frames
    from .results import PositioningConfig
    from .solve import _converge, _cycle_config

    config = _cycle_config(cycle, config or PositioningConfig())
    prep, _skipped = prepare_frames(cycle, result, catalog, config)
    if len(prep) < config.min_frames:
        return None
    trial = getattr(getattr(result, "prior", None), "site", None) or cycle.site  # as position_cycle starts
    done = _converge(cycle, prep, trial, cycle.camera.focal_length_px, config)
    if isinstance(done, dict):
        return None
    fits, _cfit, XY, run = done
    return CycleStars(XY, prep.xy_px, prep.valid & fits.ok[:, None], prep.tilt_arcsec, run.f_fit)


def fit_distortion_cycles(parts: list[CycleStars], camera, config: DistortionConfig = DistortionConfig()) -> DistortionFit:
    """One distortion over the frames of several cycles of the same camera (each frame its own affine)."""
    n_max = max(p.XY.shape[1] for p in parts)

    def pad(a, fill):
        shape = (a.shape[0], n_max) + a.shape[2:]
        out = np.full(shape, fill, dtype=a.dtype)
        out[:, :a.shape[1]] = a
        return out

    XY = np.concatenate([pad(p.XY, 0.0) for p in parts])
    xy = np.concatenate([pad(p.xy_px, 0.0) for p in parts])
    keep = np.concatenate([pad(p.keep, False) for p in parts])
    tilts = tuple(t for p in parts for t in p.tilts_arcsec)
    f_level = float(np.mean([p.level_focal_px for p in parts]))
    return fit_distortion(XY, xy, keep, tilts, camera, f_level, config)
