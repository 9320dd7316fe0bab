"""Detection result container, flag bits and the detection error.

Pixel convention: 0-based, (0, 0) is the centre of the first pixel, x = column,
y = row (``img[y, x]``).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

__all__ = ["SATURATED", "EDGE", "BLENDED", "DetectionError", "Detections"]

#: A pixel of the star's core reached the saturation level; the centroid comes
#: from the unsaturated wings.
SATURATED = 1
#: The star's core (within ~2 PSF sigma) touches the frame border or masked pixels there.
EDGE = 2
#: Another detection lies within the blend radius; the pair was fitted jointly.
BLENDED = 4


class DetectionError(ValueError):
    """The image cannot be searched for stars (all NaN, constant, wrong shape)."""


def _readonly(a: np.ndarray) -> np.ndarray:
    a = np.array(a, copy=True)  # never freeze the caller's array
    a.setflags(write=False)
    return a


@dataclass(frozen=True)
class Detections:
    """Stars found in one frame, sorted by ``flux`` descending (flagged ones included).

    Attributes
    ----------
    xy_px : numpy.ndarray
        (N, 2) centroids (x, y), 0-based pixel coordinates, x = column.
    flux : numpy.ndarray
        (N,) PSF-fit flux in ADU above the background (integral of the fitted
        pixel-integrated Gaussian; for unsaturated isolated stars it matches a
        background-subtracted aperture sum).
    snr : numpy.ndarray
        (N,) ``flux / flux_err`` with the background noise of the fixed PSF
        (plus the source's Poisson term when a gain was given).
    flags : numpy.ndarray
        (N,) int bit flags: SATURATED=1, EDGE=2, BLENDED=4.
    xy_err_px : numpy.ndarray
        (N, 2) 1-sigma centroid errors from the fit covariance (background-limited).
    sigma_px : numpy.ndarray
        (N,) fitted PSF Gaussian sigma.
    n_rejected_sharp : int
        Candidate peaks rejected as hot pixels / cosmic-ray hits (too sharp);
        a multi-pixel artefact may count more than once.
    n_rejected_streak : int
        Candidates rejected as streaks (too elongated or thin), and long
        streak regions.
    n_rejected_broad : int
        Fits much broader than the PSF (noise or extended light), dropped.
    background_adu : float
        Median sky background per pixel.
    noise_adu : float
        Median sky noise per pixel (rms).
    image_shape : tuple
        (height, width) of the searched image.
    """

    xy_px: np.ndarray
    flux: np.ndarray
    snr: np.ndarray
    flags: np.ndarray
    xy_err_px: np.ndarray
    sigma_px: np.ndarray
    n_rejected_sharp: int = 0
    n_rejected_streak: int = 0
    n_rejected_broad: int = 0
    background_adu: float = float("nan")
    noise_adu: float = float("nan")
    image_shape: tuple[int, int] = field(default=(0, 0))

    def __post_init__(self) -> None:
        n = len(self.flux)
        for name in ("xy_px", "flux", "snr", "flags", "xy_err_px", "sigma_px"):
            a = getattr(self, name)
            if len(a) != n:
                raise ValueError(f"Detections.{name} has {len(a)} rows, expected {n}")
            object.__setattr__(self, name, _readonly(a))

    def __len__(self) -> int:
        return len(self.flux)

    @classmethod
    def empty(cls, **diagnostics) -> "Detections":
        """No detections, with the given scalar diagnostics."""
        z = np.zeros(0)
        return cls(np.zeros((0, 2)), z, z.copy(), np.zeros(0, dtype=np.int64), np.zeros((0, 2)), z.copy(), **diagnostics)

    def select(self, keep: np.ndarray) -> "Detections":
        """Subset by boolean mask or index array (order kept), diagnostics copied."""
        keep = np.asarray(keep)
        return Detections(
            self.xy_px[keep],
            self.flux[keep],
            self.snr[keep],
            self.flags[keep],
            self.xy_err_px[keep],
            self.sigma_px[keep],
            n_rejected_sharp=self.n_rejected_sharp,
            n_rejected_streak=self.n_rejected_streak,
            n_rejected_broad=self.n_rejected_broad,
            background_adu=self.background_adu,
            noise_adu=self.noise_adu,
            image_shape=self.image_shape,
        )

    def reliable(self, exclude: int = SATURATED | EDGE | BLENDED) -> "Detections":
        """Detections with none of the ``exclude`` flag bits set (for positioning)."""
        return self.select((self.flags & exclude) == 0)

    def to_star_table(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(x_px, y_px, flux)`` 1-D arrays, brightest first."""
        return self.xy_px[:, 0].copy(), self.xy_px[:, 1].copy(), self.flux.copy()
