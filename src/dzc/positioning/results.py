"""Settings and results of astrogeodetic positioning (frozen dataclasses, JSON-ready documents)."""

from __future__ import annotations

from ..numbers import json_number as _num

import math
from dataclasses import asdict, dataclass, field

from ..astrometry import Corrections
from .quality import QualityLimits, QualityWarning


@dataclass(frozen=True)
class PositioningConfig:
    """Explicit settings of :func:`dzc.positioning.position_cycle`.

    Attributes
    ----------
    corrections : astrometry.Corrections
        Terms of the observed-place chain (polar motion, diurnal aberration, UT1-UTC).
    use_tilt : bool
        Correct each frame with its inclinometer tilt (frames without a reading are used as level).
    estimate_offset : bool
        Estimate the offset ``b`` that turns with the camera (when the orientations allow it).
    max_iterations : int
        Most passes over the trial station.
    convergence_mas : float
        Stop when the station moves by less than this (milliarcseconds).
    outlier_sigma : float
        Frames whose normalised residual (2-D, leverage-corrected, robust scale) exceeds this are rejected.
    star_clip_sigma : float
        Stars whose 2-D residual exceeds this many per-axis robust sigmas are clipped from a frame's fit.
    max_clip_rounds : int
        Most rounds of star clipping per frame.
    min_stars : int
        Fewest stars a frame's fit may keep (>= 4: the covariance needs residual degrees of freedom).
    min_frames : int
        Fewest frames a result may rest on (>= 2).
    min_rotation_spread : float
        Smallest spread of the frames' orientations (0: all alike, 1: balanced, e.g. opposite pairs)
        for which the offset ``b`` is estimated. Below it the offset stays in the station and its stated
        prior (``offset_prior_px``) is added to the station covariance.
    inclinometer_sigma_arcsec : float
        Reading noise of the inclinometer (per axis), added to each frame's zenith covariance (0: none);
        a cycle's own ``inclinometer_sigma_arcsec`` (manifest ``inclinometer.sigma_arcsec``) overrides it.
    offset_prior_px : float
        Stated prior of the offset ``b`` (per axis, pixels, mean 0): it keeps the estimate and its sigma
        honest when the turns separate the offset only weakly (a half cycle).
    quality : QualityLimits
        Thresholds of the quality gates (:mod:`dzc.positioning.quality`); a cycle's own ``quality`` overrides.
    fit_distortion : bool
        Fit the lens distortion from the cycle's stars (:mod:`dzc.positioning.distortion`) when the camera
        has none stored, and apply it where significant.
    """

    corrections: Corrections = Corrections()
    use_tilt: bool = True
    estimate_offset: bool = True
    max_iterations: int = 5
    convergence_mas: float = 0.01
    outlier_sigma: float = 4.0
    star_clip_sigma: float = 4.0
    max_clip_rounds: int = 6
    min_stars: int = 5
    min_frames: int = 2
    min_rotation_spread: float = 0.01
    inclinometer_sigma_arcsec: float = 0.0
    offset_prior_px: float = 50.0
    quality: QualityLimits = QualityLimits()
    fit_distortion: bool = True

    def __post_init__(self) -> None:
        checks = [
            (self.max_iterations >= 1, "max_iterations must be >= 1"),
            (self.convergence_mas > 0, "convergence_mas must be > 0"),
            (self.outlier_sigma > 0, "outlier_sigma must be > 0"),
            (self.star_clip_sigma > 0, "star_clip_sigma must be > 0"),
            (self.max_clip_rounds >= 1, "max_clip_rounds must be >= 1"),
            (self.min_stars >= 4, "min_stars must be >= 4"),
            (self.min_frames >= 2, "min_frames must be >= 2"),
            (0 <= self.min_rotation_spread <= 1, "min_rotation_spread must be in [0, 1]"),
            (self.inclinometer_sigma_arcsec >= 0, "inclinometer_sigma_arcsec must be >= 0"),
            (self.offset_prior_px > 0, "offset_prior_px must be > 0"),
        ]
        for ok, message in checks:
            if not ok:
                raise ValueError(f"PositioningConfig: {message}")


@dataclass(frozen=True)
class FramePosition:
    """One frame's part in the station solution.

    Attributes
    ----------
    position : frame position in the cycle
    status : ``"used"`` | ``"outlier"`` (rejected from the cycle fit) | ``"skipped"`` (no zenith)
    reason : why a frame was skipped or rejected (None when used)
    n_stars, n_clipped : stars kept in / clipped from the frame's affine fit
    rms_px : 2-D residual rms per star of the affine fit
    zenith_lat_deg, zenith_lon_deg : the frame's own plumb line (nominal principal point)
    corrected_lat_deg, corrected_lon_deg : the same with the fitted offset ``b`` taken out
    east_sigma_arcsec, north_sigma_arcsec : formal uncertainty of the frame's zenith (from its fit), arcsec on
        the sky (the station's names)
    east_north_correlation : correlation of the frame zenith's east and north errors
    residual_east_arcsec, residual_north_arcsec : corrected zenith minus station (the frame's cycle-fit residual)
    normalised_residual : 2-D residual in (robustly scaled) sigmas, compared with ``outlier_sigma``
    tilt_arcsec : the inclinometer reading ``[m, n]`` the tilt correction used: the manifest's
        ``tilt_arcsec``, same order and signs; None when the frame was not corrected
    ccd_tilt_arcsec : the same as the tilt of the CCD axes ``(theta1, theta2)`` (seed eq. 8), None likewise
    affine_rotation_deg : rotation angle of the frame's affine map from the tangent plane to pixels
        (counterclockwise in pixels); not the manifest's turn angle ``rotation_deg``
    clipped_ids : catalog ids of the identified stars clipped from the frame's affine fit (far off it)
    """

    position: int
    status: str
    reason: str | None = None
    n_stars: int = 0
    n_clipped: int = 0
    rms_px: float = math.nan
    zenith_lat_deg: float = math.nan
    zenith_lon_deg: float = math.nan
    corrected_lat_deg: float = math.nan
    corrected_lon_deg: float = math.nan
    east_sigma_arcsec: float = math.nan
    north_sigma_arcsec: float = math.nan
    east_north_correlation: float = math.nan
    residual_east_arcsec: float = math.nan
    residual_north_arcsec: float = math.nan
    normalised_residual: float = math.nan
    tilt_arcsec: tuple[float, float] | None = None
    ccd_tilt_arcsec: tuple[float, float] | None = None
    affine_rotation_deg: float = math.nan
    clipped_ids: tuple[int, ...] = ()

    @property
    def used(self) -> bool:
        return self.status == "used"

    def __repr__(self) -> str:  # one line, not every field
        if self.status == "skipped":
            return f"FramePosition({self.position}, skipped: {self.reason})"
        return (f"FramePosition({self.position}, {self.status}, {self.n_stars} stars, rms {self.rms_px:.3f} px, "
                f"residual E {self.residual_east_arcsec:+.3f}\" N {self.residual_north_arcsec:+.3f}\")")

    @property
    def outlier(self) -> bool:
        return self.status == "outlier"

    def to_document(self) -> dict:
        return {
            "position": int(self.position),
            "status": self.status,
            "reason": self.reason,
            "used": self.used,
            "outlier": self.outlier,
            "n_stars": int(self.n_stars),
            "n_clipped": int(self.n_clipped),
            "rms_px": _num(self.rms_px, 5),
            "zenith_lat_deg": _num(self.zenith_lat_deg, 10),
            "zenith_lon_deg": _num(self.zenith_lon_deg, 10),
            "corrected_lat_deg": _num(self.corrected_lat_deg, 10),
            "corrected_lon_deg": _num(self.corrected_lon_deg, 10),
            "east_sigma_arcsec": _num(self.east_sigma_arcsec, 5),
            "north_sigma_arcsec": _num(self.north_sigma_arcsec, 5),
            "east_north_correlation": _num(self.east_north_correlation, 4),
            "residual_east_arcsec": _num(self.residual_east_arcsec, 5),
            "residual_north_arcsec": _num(self.residual_north_arcsec, 5),
            "normalised_residual": _num(self.normalised_residual, 3),
            "tilt_arcsec": [_num(t, 6) for t in self.tilt_arcsec] if self.tilt_arcsec is not None else None,
            "ccd_tilt_arcsec": [_num(t, 4) for t in self.ccd_tilt_arcsec] if self.ccd_tilt_arcsec is not None else None,
            "affine_rotation_deg": _num(self.affine_rotation_deg, 6),
            "clipped_ids": [int(i) for i in self.clipped_ids],
        }


@dataclass(frozen=True)
class OffsetEstimate:
    """The offset ``b`` that turns with the camera: level pixel of the plumb line minus the nominal principal point.

    Attributes
    ----------
    estimated : whether ``b`` was estimated (else it is taken as 0 and ``reason`` says why)
    reason : why not estimated
    x_px, y_px, sigma_x_px, sigma_y_px : ``b`` along the pixel axes and its uncertainty
    x_arcsec, y_arcsec : the same as angles on the sky (nominal scale)
    rotation_spread : smallest eigenvalue of the orientations' spread (0: all alike, 1: balanced)
    condition_number : of the scaled normal matrix of the cycle fit
    """

    estimated: bool
    reason: str | None = None
    x_px: float = 0.0
    y_px: float = 0.0
    sigma_x_px: float = math.nan
    sigma_y_px: float = math.nan
    x_arcsec: float = 0.0
    y_arcsec: float = 0.0
    rotation_spread: float = math.nan
    condition_number: float = math.nan

    def to_document(self) -> dict:
        return {
            "estimated": self.estimated,
            "reason": self.reason,
            "x_px": _num(self.x_px, 5),
            "y_px": _num(self.y_px, 5),
            "sigma_x_px": _num(self.sigma_x_px, 5),
            "sigma_y_px": _num(self.sigma_y_px, 5),
            "rotation_spread": _num(self.rotation_spread, 4),
            "condition_number": _num(self.condition_number, 2),
        }


@dataclass(frozen=True)
class StationResult:
    """The station's plumb line from one cycle.

    Attributes
    ----------
    lat_deg, lon_deg : astronomical latitude Phi and longitude Lambda (ITRS-referred, degrees)
    lat_sigma_arcsec : uncertainty of Phi
    lon_sigma_arcsec : uncertainty of Lambda in arcsec of longitude (``east_sigma_arcsec / cos Phi``)
    east_sigma_arcsec : uncertainty of the position east on the sky (``Lambda cos Phi``)
    east_north_correlation : correlation of the east and north errors
    n_frames, n_stars : frames used in the cycle fit, stars in their affine fits
    xi_arcsec, eta_arcsec : deflection of the vertical against the manifest (geodetic) site
    geodetic_lat_deg, geodetic_lon_deg : the manifest site the deflection refers to
    frames : one :class:`FramePosition` per frame of the cycle, in input order
    offset : the estimated offset that turns with the camera
    outliers : positions of the frames rejected from the cycle fit
    iterations, converged, last_change_mas : the trial-station iteration
    chi2, dof : of the cycle fit with the frames' formal covariances
    sigma_scale : ``sqrt(max(1, chi2/dof))`` applied to the formal sigmas (1 when ``dof == 0``)
    sigma_basis : in words, how the sigmas were obtained
    corrections, use_tilt : the settings used
    stats : counters (frames fitted, stars clipped, focal lengths)
    xi_sigma_arcsec, eta_sigma_arcsec, xi_eta_correlation : uncertainty of the deflection (the GNSS site
        taken as exact: those of Phi and Lambda cos phi)
    quality : ``"ok"`` or ``"suspect"`` (some quality gate fired)
    warnings : the gates that fired, most specific cause first
    distortion : :class:`dzc.positioning.distortion.DistortionFit` or None
        The lens distortion applied (fitted with sigmas, or the camera's calibration) or why none was.
    """

    lat_deg: float
    lon_deg: float
    lat_sigma_arcsec: float
    lon_sigma_arcsec: float
    east_sigma_arcsec: float
    east_north_correlation: float
    n_frames: int
    n_stars: int
    xi_arcsec: float
    eta_arcsec: float
    geodetic_lat_deg: float
    geodetic_lon_deg: float
    height_m: float
    frames: tuple[FramePosition, ...]
    offset: OffsetEstimate
    outliers: tuple[int, ...]
    iterations: int
    converged: bool
    last_change_mas: float
    chi2: float
    dof: int
    sigma_scale: float
    sigma_basis: str
    corrections: Corrections = Corrections()
    use_tilt: bool = True
    stats: dict = field(default_factory=dict, compare=False)
    xi_sigma_arcsec: float = math.nan
    eta_sigma_arcsec: float = math.nan
    xi_eta_correlation: float = math.nan
    quality: str = "ok"
    warnings: tuple[QualityWarning, ...] = ()
    distortion: object | None = None  # a dzc.positioning.distortion.DistortionFit (None: not fitted)

    def __bool__(self) -> bool:
        return True

    @property
    def status(self) -> str:
        """``"ok"``: a station was determined (see :attr:`quality` for whether to trust it)."""
        return "ok"

    @property
    def north_sigma_arcsec(self) -> float:
        return self.lat_sigma_arcsec

    def __repr__(self) -> str:  # a few lines: the station, its deflection, its quality (the fields: dataclasses.fields)
        from ..angles import format_dms

        lines = [f"Station(Phi = {format_dms(self.lat_deg, 3)} +- {self.lat_sigma_arcsec:.3f}\", "
                 f"Lambda = {format_dms(self.lon_deg, 3)} +- {self.lon_sigma_arcsec:.3f}\", "
                 f"{self.n_frames} frames, {self.n_stars} stars,",
                 f"        xi = {self.xi_arcsec:+.3f}\" +- {self.xi_sigma_arcsec:.3f}\", "
                 f"eta = {self.eta_arcsec:+.3f}\" +- {self.eta_sigma_arcsec:.3f}\", quality {self.quality}"
                 + (f", outlying frames {list(self.outliers)}" if self.outliers else "") + ")"]
        lines += [f"  warning: {w.message}" for w in self.warnings]
        return "\n".join(lines)

    def to_document(self) -> dict:
        """JSON-ready dictionary (NaN and missing values as None)."""
        return {
            "status": "ok",
            "quality": self.quality,
            "warnings": [w.to_document() for w in self.warnings],
            "lat_deg": _num(self.lat_deg, 10),
            "lon_deg": _num(self.lon_deg, 10),
            "height_m": _num(self.height_m, 3),
            "lat_sigma_arcsec": _num(self.lat_sigma_arcsec, 5),
            "lon_sigma_arcsec": _num(self.lon_sigma_arcsec, 5),
            "east_sigma_arcsec": _num(self.east_sigma_arcsec, 5),
            "east_north_correlation": _num(self.east_north_correlation, 4),
            "n_frames": int(self.n_frames),
            "n_stars": int(self.n_stars),
            "xi_arcsec": _num(self.xi_arcsec, 5),
            "eta_arcsec": _num(self.eta_arcsec, 5),
            "xi_sigma_arcsec": _num(self.xi_sigma_arcsec, 5),
            "eta_sigma_arcsec": _num(self.eta_sigma_arcsec, 5),
            "xi_eta_correlation": _num(self.xi_eta_correlation, 4),
            "geodetic": {"lat_deg": _num(self.geodetic_lat_deg, 10), "lon_deg": _num(self.geodetic_lon_deg, 10)},
            "offset": self.offset.to_document(),
            "distortion": self.distortion.to_document() if self.distortion is not None else None,
            "outliers": [int(p) for p in self.outliers],
            "iterations": int(self.iterations),
            "converged": bool(self.converged),
            "last_change_mas": _num(self.last_change_mas, 6),
            "chi2": _num(self.chi2, 4),
            "dof": int(self.dof),
            "sigma_scale": _num(self.sigma_scale, 4),
            "sigma_basis": self.sigma_basis,
            "corrections": asdict(self.corrections),
            "use_tilt": bool(self.use_tilt),
            "frames": [f.to_document() for f in self.frames],
            "stats": {k: (_num(v, 3) if isinstance(v, float) else v) for k, v in self.stats.items()},
        }


@dataclass(frozen=True)
class PositioningFailure:
    """Falsy: no station could be determined, and why (with what is known of each frame)."""

    reason: str
    frames: tuple[FramePosition, ...] = ()

    def __bool__(self) -> bool:
        return False

    @property
    def status(self) -> str:
        return "failed"

    @property
    def quality(self) -> None:
        """No station, no quality."""
        return None

    @property
    def warnings(self) -> tuple:
        return ()

    def __repr__(self) -> str:
        return f"PositioningFailure({self.reason!r})"

    def to_document(self) -> dict:
        return {"status": "failed", "reason": self.reason, "frames": [f.to_document() for f in self.frames]}
