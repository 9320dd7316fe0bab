"""Astrogeodetic positioning: the plumb line of the station from a solved cycle.

From the identified stars of every frame of a positioning cycle this package
finds the station's astronomical latitude ``Phi`` and longitude ``Lambda`` (the
direction of the plumb line, ITRS-referred: polar motion is applied through
ERFA) and, with the GNSS (geodetic) site of the manifest ``(phi, lambda)``, the
deflection of the vertical ``xi = Phi - phi``, ``eta = (Lambda - lambda) cos(phi)``.

Method (what a digital zenith camera does)
------------------------------------------
1. **Frame.** The identified stars' measured pixels are turned into level
   pixels with the frame's inclinometer tilt (:func:`dzc.camera.level_pixels`
   about the nominal principal point, with the focal length the affine fits
   measure once the first pass has run: a tilt theta moves the image by
   ``f theta``, so a 1 % focal-length error would otherwise leave 1 % of each
   tilt in the zenith). Their exact observed places
   (:mod:`dzc.astrometry`: space motion to the frame's instant, precession-
   nutation, light deflection, annual and diurnal aberration, UT1-UTC, polar
   motion; no refraction) are computed for a *trial* station (first the
   manifest site) and projected on the tangent plane about the trial zenith
   (``X = f e/u``, ``Y = f n/u``, ``f`` the nominal focal length in pixels).
   An affine map (6 parameters, least squares, iterative 4-sigma clipping of
   stars on a robust scale) takes ``(X, Y)`` to level pixels. By definition
   of the tilt correction the plumb line falls on the nominal principal point;
   the inverse affine of that pixel is the frame's zenith in the trial tangent
   plane, and, through the ITRS rotation of the trial site's ENU basis
   (exact, no small-angle step), the frame's ``Phi_k, Lambda_k``. Its
   covariance comes from the fit residuals (propagated through the inverse
   affine at the principal point).
2. **Cycle.** The frame zeniths ``d_k`` (east, north, radians) are combined by
   weighted least squares with the offset that turns with the camera::

       d_k = d - M_k^-1 b

   ``M_k`` is the frame's affine matrix (pixels per tangent-plane unit) and
   ``b`` the level pixel where the plumb line really falls minus the nominal
   principal point (principal-point error + inclinometer zero offset, both
   constant in the camera frame); ``M_k^-1 b`` turns with the camera, so frames
   of different orientation (opposite ones ideal) separate it from ``d``.
   Where the orientations do not span enough (:attr:`OffsetEstimate.rotation_spread`
   below ``min_rotation_spread``) only ``d`` is estimated and the result says
   so. Frames whose leverage-corrected, robustly scaled 2-D residual exceeds
   ``outlier_sigma`` are rejected one at a time (worst first) and reported;
   the fit starts from the largest consistent set of frames (least median of
   squares over pairs), so even half the frames bad do not pull it. The offset
   has a stated prior (``offset_prior_px``, mean 0) that keeps its estimate and
   sigma honest when the turns separate it only weakly (half a cycle); below
   ``min_rotation_spread`` it is not estimated and the prior enters the sigma.
   The covariance is the inverse weighted normal matrix times
   ``max(1, chi2/dof)`` (never below the formal one; with ``dof = 0`` it is
   the formal covariance and ``sigma_basis`` says so).
3. **Iteration.** The trial station is set to the new ``(Phi, Lambda)`` and
   everything is recomputed until it moves by less than ``convergence_mas``.

4. **Quality.** :mod:`dzc.positioning.quality` checks the result for the
   everyday mistakes that leave a plausible but wrong station (tilt readings,
   clock, site, mixed nights, mirrored lists, weak offsets, catalogs without
   proper motions) and marks it ``"suspect"`` with the likely cause.

Modelled and not modelled
-------------------------
* Absorbed by the affine map: focal-length error, rotation, shear and
  non-square pixels, and astronomical refraction near the zenith, which to
  first order in the field radius is a pure scale change about the zenith
  (``R0 tan z``; the cubic term is below 1e-3 px for a 3.5 deg field).
* Absorbed by the offset ``b``: principal-point error and inclinometer zero
  offset (constant in the camera frame), which make a zenith error that turns
  with the camera. Collimation (CCD normal vs rotation axis) does not bias
  the result when the inclinometer reads the CCD axes.
* Diurnal aberration: ``erfa.apco13`` puts it into the observer's velocity
  (``astrom["v"]``, ``diurab = 0``); switching it off
  (``Corrections(diurnal_aberration=False)``) redoes the ICRS-GCRS step with
  the observer's velocity set to zero (:func:`dzc.astrometry.astrom_for`).
* Lens distortion (Brown-Conrady k1, k2, p1, p2, fixed to the camera): the
  camera's stored one undistorts the measured pixels first; without one it is
  fitted to the converged frames' stars (:mod:`dzc.positioning.distortion`),
  and where significant the pixels are undistorted and the iteration rerun.
* Not modelled: anomalous and lateral refraction (tilted air layers shift the
  zenith directly), seeing beyond what the residuals show, optical distortion
  beyond the Brown-Conrady terms, inclinometer scale errors and zero drift within a cycle,
  flexure that depends on orientation, time-tag (clock) errors (15"/s in
  longitude), catalog systematics. Refraction is not computed (the observed
  places have zero pressure) because its zenith part is a scale.
"""

from .results import (
    FramePosition,
    OffsetEstimate,
    PositioningConfig,
    PositioningFailure,
    StationResult,
)
from .quality import QualityLimits, QualityWarning
from .solve import position_cycle
from .geometry import enu_basis_itrs, latlon_of_itrs, station_shift_arcsec

__all__ = [
    "FramePosition", "OffsetEstimate", "PositioningConfig", "PositioningFailure", "QualityLimits", "QualityWarning",
    "StationResult",
    "enu_basis_itrs", "latlon_of_itrs", "position_cycle", "station_shift_arcsec",
]
