"""Lens-distortion calibration from a night's cycles: ``dzc calibrate MANIFEST... -o camera-distortion.json``.

Each cycle is identified and positioned as ``dzc solve`` does (without any stored distortion), then
one distortion (:class:`dzc.camera.Distortion`) is fitted to the stars of all their frames together
(:func:`dzc.positioning.distortion.fit_distortion_cycles`: every frame keeps its own affine map).
Only significant terms are kept, as in a single cycle's fit. The file it writes is read back by a
manifest's ``camera.distortion`` (:mod:`dzc.io.distortion`).
"""

from __future__ import annotations

import os
from dataclasses import dataclass, replace

from .errors import InputError


@dataclass(frozen=True)
class Calibration:
    """What :func:`calibrate_distortion` found: the fit, the camera it refers to, the cycles used and skipped."""

    fit: object  # dzc.positioning.distortion.DistortionFit
    camera: object  # dzc.camera.CameraModel (without distortion)
    used: tuple[str, ...]
    skipped: tuple[tuple[str, str], ...]  # (manifest, why)

    def document(self) -> dict:
        """The distortion file's document (:func:`dzc.io.distortion.distortion_document`)."""
        from .io.distortion import distortion_document

        doc = distortion_document(self.fit, self.camera, list(self.used), len(self.used))
        doc["skipped"] = [f"{m}: {r}" for m, r in self.skipped]
        return doc


def calibrate_distortion(manifests: list[str | os.PathLike], progress=None) -> Calibration:
    """Fit one lens distortion to the cycles of ``manifests`` (same camera geometry in all).

    Raises
    ------
    dzc.InputError
        A manifest that cannot be read, or cameras that differ between manifests.
    """
    from .catalog import load_catalog
    from .cycle import solve_cycle
    from .io.load import load_cycle
    from .io.manifest import load_manifest
    from .positioning.distortion import DistortionFit, cycle_stars, fit_distortion_cycles

    parts, used, skipped, camera, catalogs = [], [], [], None, {}
    for m in manifests:
        cycle, _loaded, _stats = load_cycle(load_manifest(m))
        cam = replace(cycle.camera, distortion=None)
        if camera is None:
            camera = cam
        elif _geometry(cam) != _geometry(camera):
            raise InputError(m, f"camera {_geometry(cam)} differs from the first manifest's {_geometry(camera)}",
                             "camera")
        cycle = replace(cycle, camera=cam)
        if cycle.catalog not in catalogs:
            catalogs[cycle.catalog] = load_catalog(cycle.catalog)
        cat = catalogs[cycle.catalog]
        stars = cycle_stars(cycle, solve_cycle(cycle, catalog=cat), cat)
        if stars is None:
            skipped.append((str(m), "no station could be computed from its frames"))
        else:
            parts.append(stars)
            used.append(str(m))
        if progress:
            progress(f"{m}: {'used' if stars is not None else 'skipped'}")
    if not parts:
        fit = DistortionFit(None, "none", reason="no cycle gave identified frames")
    else:
        fit = fit_distortion_cycles(parts, camera)
    return Calibration(fit, camera, tuple(used), tuple(skipped))


def _geometry(camera) -> tuple:
    return (camera.focal_length_mm, camera.pixel_size_um, camera.width_px, camera.height_px,
            tuple(float(v) for v in camera.principal_px))
