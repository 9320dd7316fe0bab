"""Star detection in DZC frames: background, segmentation, the frame's measured PSF, centroids
matched to it (PSF fits, trail fits), artefact rejection relative to it (see docs/detection.md).

Pixel convention: 0-based, (0, 0) is the centre of the first pixel, x = column,
y = row (``img[y, x]``); ``Detections.xy_px[i] = (x, y)``.

Main entry: :func:`detect_stars` -> :class:`Detections` (brightest first,
flag bits :data:`SATURATED`, :data:`EDGE`, :data:`BLENDED`).
"""

from importlib import import_module

from .result import BLENDED, EDGE, SATURATED, DetectionError, Detections
from .settings import DetectionSettings

#: loaded on first use (scipy.ndimage and the detector are not needed to read a manifest or star lists)
_LAZY = {"BackgroundMesh": "background", "bin2x2": "background", "estimate_background": "background",
         "GaussFitOptions": "centroid", "PsfFit": "centroid", "fit_gaussians": "centroid",
         "detect_stars": "detect", "PsfModel": "psf"}


def __getattr__(name: str):
    if name in _LAZY:
        value = getattr(import_module(f".{_LAZY[name]}", __name__), name)
        globals()[name] = value
        return value
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")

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
