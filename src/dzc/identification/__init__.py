"""Single-frame star identification: triangles, affine fit (seed eq. 6), eq. 7 matching, verification."""

from .field import FieldStars, field_stars, tangent_about, tangent_basis
from .matching import match_unique
from .solve import (FrameSolution, IdentificationFailure, IdentifyConfig, IdentifyStats, RefineOptions, identify_frame,
                    refine_solution)
from .transform import AffineTransform, FitFailure, fit_affine, fit_similarity, residual_rms, rms_px
from .triangles import TriangleIndex, Triangles, build_triangles
from .verify import log10_false_alarm

__all__ = [
    "AffineTransform", "FieldStars", "FitFailure", "FrameSolution", "IdentificationFailure", "IdentifyConfig",
    "IdentifyStats", "TriangleIndex", "Triangles", "build_triangles", "field_stars", "fit_affine", "fit_similarity",
    "RefineOptions", "identify_frame", "log10_false_alarm", "match_unique", "refine_solution", "residual_rms", "rms_px",
    "tangent_about", "tangent_basis",
]
