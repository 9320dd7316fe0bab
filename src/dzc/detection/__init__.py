"""Star detection in DZC frames: background, segmentation, the frame's measured PSF, centroids
matched to it (PSF fits, trail fits), artefact rejection relative to it (see docs/detection.md).

Pixel convention: 0-based, (0, 0) is the centre of the first pixel, x = column,
y = row (``img[y, x]``); ``Detections.xy_px[i] = (x, y)``.

Main entry: :func:`detect_stars` -> :class:`Detections` (brightest first,
flag bits :data:`SATURATED`, :data:`EDGE`, :data:`BLENDED`).
"""

from .background import BackgroundMesh, bin2x2, estimate_background
from .centroid import GaussFitOptions, PsfFit, fit_gaussians
from .detect import detect_stars
from .psf import PsfModel
from .result import BLENDED, EDGE, SATURATED, DetectionError, Detections
from .settings import DetectionSettings

__all__ = [
    "BLENDED",
    "EDGE",
    "SATURATED",
    "BackgroundMesh",
    "DetectionError",
    "DetectionSettings",
    "Detections",
    "GaussFitOptions",
    "PsfFit",
    "PsfModel",
    "bin2x2",
    "detect_stars",
    "estimate_background",
    "fit_gaussians",
]
