"""Detection settings: the ``detection`` section of a manifest or an instrument profile.

Every field has a default that works untouched on the PSF families dzc is
tested on; a camera sets only what differs (its saturation level, its gain).
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, fields

from .result import DetectionError

__all__ = ["DetectionSettings"]


@dataclass(frozen=True)
class DetectionSettings:
    """How :func:`dzc.detection.detect_stars` searches a frame.

    Attributes
    ----------
    threshold_sigma : float
        Detection threshold in noise units of the matched-filtered image.
    saturation_adu : float
        Pixels at or above this level are saturated (excluded from the fits).
    gain_e_per_adu : float or None
        Detector gain; adds the stars' Poisson noise to the flux errors.
    psf_sigma_px : float or None
        A hint for the PSF's Gaussian sigma in pixels; by default measured
        from the frame's brightest clean stars.
    max_stars : int or None
        Keep only the brightest ``max_stars`` detections.
    border_px : int
        Ignore detections whose centroid lies within this many pixels of the
        frame border (vignetted or overscan edges).
    """

    threshold_sigma: float = 5.0
    saturation_adu: float = 65535.0
    gain_e_per_adu: float | None = None
    psf_sigma_px: float | None = None
    max_stars: int | None = None
    border_px: int = 0

    def __post_init__(self):
        def bad(name, why):
            raise DetectionError(f"detection.{name} {why}, got {getattr(self, name)!r}")

        if not (_number(self.threshold_sigma) and self.threshold_sigma > 0):
            bad("threshold_sigma", "must be > 0")
        if not (_number(self.saturation_adu) and self.saturation_adu > 0):
            bad("saturation_adu", "must be > 0")
        if self.gain_e_per_adu is not None and not (_number(self.gain_e_per_adu) and self.gain_e_per_adu > 0):
            bad("gain_e_per_adu", "must be > 0")
        if self.psf_sigma_px is not None and not (_number(self.psf_sigma_px) and 0.3 <= self.psf_sigma_px <= 12):
            bad("psf_sigma_px", "must be in [0.3, 12] px")
        if self.max_stars is not None and not (_integer(self.max_stars) and self.max_stars >= 1):
            bad("max_stars", "must be a whole number >= 1")
        if not (_integer(self.border_px) and self.border_px >= 0):
            bad("border_px", "must be a whole number >= 0")

    @classmethod
    def field_names(cls) -> tuple[str, ...]:
        """The keys a ``detection`` section may hold."""
        return tuple(f.name for f in fields(cls))

    def detect_kwargs(self) -> dict:
        """Keyword arguments for :func:`dzc.detection.detect_stars`."""
        return asdict(self)

    def merged(self, overrides: dict) -> "DetectionSettings":
        """A copy with ``overrides`` (a manifest's section over a profile's) applied."""
        return DetectionSettings(**{**asdict(self), **overrides})


def _number(value) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)


def _integer(value) -> bool:
    return isinstance(value, int) and not isinstance(value, bool)
