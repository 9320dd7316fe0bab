"""What the report's figures and tables compute from a result document, without matplotlib.

Pixel convention (as everywhere in dzc): 0-based, x = column growing to the right, y = row
growing downward, origin at the upper left, as an image shown with ``img[y, x]``.
"""

from __future__ import annotations

import math

import numpy as np

DEFAULT_CAMERA = (4096, 4096)
METHOD_COLORS = {"anchor": "tab:blue", "common": "tab:orange", "new": "tab:green", "independent": "tab:purple"}
OTHER_COLOR = "tab:purple"
X_LABEL = "x (px, 0-based, column, grows right)"
Y_LABEL = "y (px, 0-based, row, grows down)"


def camera_size(doc: dict | None) -> tuple[int, int]:
    """(width, height) in px from ``doc["camera"]``; 4096 x 4096 where absent or unusable."""
    cam = (doc or {}).get("camera") or {}
    out = []
    for key, default in zip(("width_px", "height_px"), DEFAULT_CAMERA):
        try:
            v = int(cam.get(key))
            out.append(v if v > 0 else default)
        except (TypeError, ValueError):
            out.append(default)
    return out[0], out[1]


def num(v) -> float | None:
    """A finite float, or None."""
    if v is None or isinstance(v, bool):
        return None
    try:
        f = float(v)
    except (TypeError, ValueError):
        return None
    return f if math.isfinite(f) else None


def nice_number(v: float) -> float:
    """The 1-2-5 x 10^n number nearest to ``v`` (in log)."""
    if not v or not math.isfinite(v) or v <= 0:
        return 1.0
    e = math.floor(math.log10(v))
    m = v / 10 ** e
    best = min((1, 2, 5, 10), key=lambda c: abs(math.log(m / c)))
    return float(best * 10 ** e)


def frame_stars(frame: dict) -> tuple[np.ndarray, np.ndarray, list, list]:
    """xy (n, 2), flux (n,), ids, methods of the frame's detections with usable positions."""
    xy, flux, ids, methods = [], [], [], []
    for s in frame.get("stars") or []:
        x, y = num(s.get("x")), num(s.get("y"))
        if x is None or y is None:
            continue
        xy.append((x, y))
        f = num(s.get("flux"))
        flux.append(f if f is not None and f > 0 else np.nan)
        ids.append(s.get("id"))
        methods.append(s.get("method"))
    return np.array(xy, float).reshape(-1, 2), np.array(flux, float), ids, methods


def marker_sizes(flux: np.ndarray, smin: float = 6.0, smax: float = 70.0) -> np.ndarray:
    """Marker areas growing with log flux; unknown flux gets the smallest."""
    if flux.size == 0:
        return flux
    lf = np.log10(flux)
    ok = np.isfinite(lf)
    out = np.full(flux.shape, smin)
    if ok.any():
        lo, hi = np.min(lf[ok]), np.max(lf[ok])
        t = (lf[ok] - lo) / (hi - lo) if hi > lo else np.full(ok.sum(), 0.5)
        out[ok] = smin + t * (smax - smin)
    return out


def frame_title(frame: dict) -> str:
    """``frame N: status, azimuth A°, predicted from anchor M`` (what is known)."""
    pos = frame.get("position", "?")
    parts = [f"frame {pos}: {frame.get('status', '?')}"]
    az = num(frame.get("azimuth_deg"))
    if az is not None:
        parts.append(f"azimuth {az:.3f}°")
    if frame.get("anchor") is not None:
        parts.append(f"predicted from anchor {frame['anchor']}")
    return ", ".join(parts)


def common_arrays(frame: dict) -> dict[str, np.ndarray]:
    """The frame's ``common_stars`` as arrays (NaN where a value is missing) and their ids."""
    keys = ("x", "y", "anchor_x", "anchor_y", "predicted_x", "predicted_y", "refit_residual_x", "refit_residual_y")
    rows = frame.get("common_stars") or []
    arr = {k: np.array([num(r.get(k)) if num(r.get(k)) is not None else np.nan for r in rows], float) for k in keys}
    arr["id"] = np.array([r.get("id") for r in rows], object)
    return arr


def residual_frames(doc: dict) -> list[dict]:
    """Frames with at least one common star that has a refit residual."""
    out = []
    for fr in doc.get("frames") or []:
        c = common_arrays(fr)
        if len(c["x"]) and np.isfinite(c["refit_residual_x"] + c["refit_residual_y"] + c["x"] + c["y"]).any():
            out.append(fr)
    return out


def station_sigmas_arcsec(station: dict) -> tuple[float | None, float | None]:
    """(sigma north, sigma east) of the station in arcsec on the sky.

    ``lat_sigma_arcsec`` is the north sigma; ``lon_sigma_arcsec`` is taken as arcsec of
    longitude and multiplied by cos(latitude), unless the block gives ``east_sigma_arcsec``
    (``sigma_north_arcsec`` / ``sigma_east_arcsec``: result files before format 1.0)."""
    sn = num(station.get("sigma_north_arcsec"))
    if sn is None:
        sn = num(station.get("lat_sigma_arcsec"))
    se = num(station.get("east_sigma_arcsec"))
    if se is None:
        se = num(station.get("sigma_east_arcsec"))
    if se is None:
        sl, lat = num(station.get("lon_sigma_arcsec")), num(station.get("lat_deg"))
        if sl is not None:
            se = sl * math.cos(math.radians(lat)) if lat is not None else sl
    return sn, se


def frame_covariance(fr: dict) -> np.ndarray | None:
    """2x2 covariance [[nn, ne], [en, ee]] in arcsec^2 of a station frame, or None."""
    cov = fr.get("cov_arcsec2")
    if cov is not None:
        try:
            c = np.array(cov, float).reshape(2, 2)
            if np.all(np.isfinite(c)):
                return 0.5 * (c + c.T)
        except (TypeError, ValueError):
            pass
    # format 1.0 names, else those of older result files
    sn = num(fr.get("north_sigma_arcsec", fr.get("sigma_north_arcsec")))
    se = num(fr.get("east_sigma_arcsec", fr.get("sigma_east_arcsec")))
    if sn is None or se is None:
        return None
    r = num(fr.get("east_north_correlation", fr.get("corr"))) or 0.0
    r = max(-0.999, min(0.999, r))
    return np.array([[sn * sn, r * sn * se], [r * sn * se, se * se]])


def zenith_offsets_arcsec(station: dict) -> list[dict]:
    """Per station frame: position, north and east offset from the station (arcsec on the sky),
    covariance (or None) and outlier flag.  Frames without a usable zenith are skipped."""
    lat0, lon0 = num(station.get("lat_deg")), num(station.get("lon_deg"))
    if lat0 is None or lon0 is None:
        return []
    coslat = math.cos(math.radians(lat0))
    out = []
    for fr in station.get("frames") or []:
        # the offset-corrected zenith where positioning gives it: the raw one carries
        # the offset that turns with the camera (a circle of tens of arcsec)
        lat = num(fr.get("corrected_lat_deg", fr.get("zenith_lat_deg")))
        lon = num(fr.get("corrected_lon_deg", fr.get("zenith_lon_deg")))
        if lat is None or lon is None:
            continue
        dlon = (lon - lon0 + 180.0) % 360.0 - 180.0
        out.append({"position": fr.get("position"), "north": (lat - lat0) * 3600.0,
                    "east": dlon * 3600.0 * coslat, "cov": frame_covariance(fr), "outlier": bool(fr.get("outlier"))})
    return out
