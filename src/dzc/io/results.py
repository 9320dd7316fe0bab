"""The JSON document of a solved cycle (what ``dzc solve --json`` prints)."""

from __future__ import annotations

import numpy as np

from ..cycle import CycleInput, CycleResult
from ..numbers import json_number as _num


def cycle_document(cycle: CycleInput, result: CycleResult, extra_stats: dict | None = None) -> dict:
    """Everything known about a solved cycle, JSON-ready: every detection appears in its frame's ``stars``."""
    frames = []
    for inp, fr in zip(cycle.frames, result.frames):
        stars = []
        for i in range(len(inp.xy_px)):
            sid = int(fr.ids[i]) if i < len(fr.ids) else 0
            stars.append({
                "x": _num(inp.xy_px[i, 0], 4),
                "y": _num(inp.xy_px[i, 1], 4),
                "flux": _num(inp.flux[i], 4),
                "id": sid if sid else None,
                "method": (fr.methods[i] or None) if sid else None,
                "residual_px": _num(fr.residual_px[i], 4) if sid else None,
            })
            oid = int(fr.outlier_ids[i]) if fr.outlier_ids is not None and i < len(fr.outlier_ids) else 0
            if oid:  # matches its catalog star unambiguously, far off the fit: flagged, left out of the fits
                stars[-1]["outlier"] = {"id": oid, "residual_px": _num(fr.outlier_residual_px[i], 4)}
        stats = {k: (_num(v, 4) if isinstance(v, float) else v) for k, v in fr.stats.items()}
        sol = fr.solution
        if sol:
            stats.update({"n_identified": int((fr.ids != 0).sum()), "rms_px": _num(sol.rms_px, 4),
                          "log10_false_alarm": _num(sol.log10_false_alarm, 2), "n_predicted": sol.n_predicted})
        entry = {"position": fr.position, "status": fr.status}
        outliers = [{"id": x["outlier"]["id"], "x": x["x"], "y": x["y"], "residual_px": x["outlier"]["residual_px"]}
                    for x in stars if "outlier" in x]
        if outliers:
            entry["outlier_stars"] = outliers
        if fr.reason:
            entry["reason"] = fr.reason
        common = []
        if fr.common_det_index is not None:
            for k, d in enumerate(fr.common_det_index):
                common.append({
                    "id": int(fr.ids[d]) if fr.ids[d] else None,
                    "x": _num(fr.level_xy_px[d, 0], 4), "y": _num(fr.level_xy_px[d, 1], 4),
                    "anchor_x": _num(fr.common_anchor_xy_px[k, 0], 4), "anchor_y": _num(fr.common_anchor_xy_px[k, 1], 4),
                    "predicted_x": _num(fr.common_predicted_xy_px[k, 0], 4),
                    "predicted_y": _num(fr.common_predicted_xy_px[k, 1], 4),
                    "refit_residual_x": _num(fr.common_residual_px[k, 0], 4),
                    "refit_residual_y": _num(fr.common_residual_px[k, 1], 4),
                })
        entry.update({
            "stars": stars,
            "common_stars": common,
            "azimuth_deg": _num(fr.azimuth_deg, 6),
            "anchor": fr.anchor,
            "transform": ({"matrix": np.round(sol.transform.matrix, 9).tolist(),
                           "offset_px": np.round(sol.transform.offset, 6).tolist(),
                           "scale": _num(sol.transform.scale, 9),
                           "parity": sol.transform.parity} if sol else None),
            "stats": stats,
        })
        frames.append(entry)
    stats = {k: (_num(v, 3) if isinstance(v, float) else v) for k, v in result.stats.items()}
    if extra_stats:
        stats.update({k: (_num(v, 3) if isinstance(v, float) else v) for k, v in extra_stats.items()})
    doc = {
        "mode": result.mode,
        "camera": {"width_px": cycle.camera.width_px, "height_px": cycle.camera.height_px,
                   "focal_length_mm": cycle.camera.focal_length_mm, "pixel_size_um": cycle.camera.pixel_size_um},
        "site": {"lat_deg": cycle.site.lat_deg, "lon_deg": cycle.site.lon_deg, "height_m": cycle.site.height_m},
        "catalog": cycle.catalog,
        "anchors": list(result.anchors),
        "anchors_chosen": result.anchors_chosen,
        "frames": frames,
        "stats": stats,
    }
    if result.model is not None:
        doc["reduction_model"] = {
            "focal_length_px": _num(result.model.focal_length_px, 3),
            "rotation_pixel_px": np.round(result.model.rotation_pixel_px, 3).tolist(),
            "lat_deg": _num(np.rad2deg(result.model.lat_rad), 8),
            "parity": result.model.parity,
        }
    return doc
