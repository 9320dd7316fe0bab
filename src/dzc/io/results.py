"""The JSON document of a solved cycle (what ``dzc solve --json`` prints)."""

from __future__ import annotations

import numpy as np

from ..cycle import CycleInput, CycleResult
from ..numbers import json_number as _num

#: Version of the result format (``result.json``, ``station.json``, ``frames/*.csv``; ``docs/outputs.md``,
#: schema ``dzc/data/result.schema.json``): a minor step only adds keys, a major step changes or removes some.
FORMAT_VERSION = "1.0"

#: the per-frame CSV's name of the id column, by catalog: what the ids are
CSV_ID_COLUMNS = {"hip2": "hip", "gaia-dr3": "gaia_dr3_source_id"}


def csv_id_column(catalog_name: str) -> str:
    """The per-frame CSV's id column for a catalog (``hip``: Hipparcos numbers)."""
    return CSV_ID_COLUMNS.get(catalog_name, "catalog_id")


def result_schema() -> dict:
    """The JSON Schema of the result format (``dzc/data/result.schema.json``, draft 2020-12)."""
    import json
    from importlib import resources

    return json.loads(resources.files("dzc").joinpath("data/result.schema.json").read_text("utf-8"))


def validate_result(doc: dict) -> None:
    """Check a result document (``result.json``, ``station.json``, ``dzc solve --json``) against the schema.

    Raises
    ------
    jsonschema.ValidationError
        The first (deepest) error, with its path in the document.
    """
    import jsonschema

    validator = jsonschema.Draft202012Validator(result_schema())
    error = jsonschema.exceptions.best_match(validator.iter_errors(doc))
    if error is not None:
        raise error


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
        "format_version": FORMAT_VERSION,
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


def star_columns(frame_input, frame_result, catalog) -> dict[str, np.ndarray]:
    """One frame's detections with their identification and catalog places, as numpy arrays.

    ``x``, ``y`` (pixels), ``flux`` (as measured), ``id`` (the catalog's id, 0 where unidentified),
    ``method`` (``""`` where unidentified), ``residual_px``, ``ra_deg``, ``dec_deg`` (ICRS at the catalog
    epoch) and ``mag`` of the catalog star (NaN where unidentified): the columns of
    :attr:`dzc.api.Frame.stars` and of the per-frame CSV files.
    """
    xy = np.asarray(frame_input.xy_px, float).reshape(-1, 2)
    n = len(xy)
    ids = np.zeros(n, np.int64)
    ids[: len(frame_result.ids)] = np.asarray(frame_result.ids, np.int64)[:n]
    methods = np.full(n, "", dtype="<U11")
    got = ids != 0
    methods[got] = [str(m) for m in np.asarray(frame_result.methods, object)[:n][got]]
    ra = np.full(n, np.nan)
    dec = np.full(n, np.nan)
    mag = np.full(n, np.nan)
    if got.any():
        rows = catalog.index_of_id(ids[got])
        ok = rows >= 0
        stars = catalog.stars
        idx = np.nonzero(got)[0][ok]
        ra[idx] = np.rad2deg(np.asarray(stars["ra_rad"])[rows[ok]])
        dec[idx] = np.rad2deg(np.asarray(stars["dec_rad"])[rows[ok]])
        mag[idx] = np.asarray(stars["mag"], float)[rows[ok]]
    residual = np.where(got, np.asarray(frame_result.residual_px, float)[:n], np.nan)
    return {"x": xy[:, 0], "y": xy[:, 1], "flux": np.asarray(frame_input.flux, float)[:n], "id": ids,
            "method": methods, "residual_px": residual, "ra_deg": ra, "dec_deg": dec, "mag": mag}
