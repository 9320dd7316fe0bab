"""Figures of a solved cycle, drawn from its result document (``result.json``).

One job per function, each ``plot_xxx(doc_or_frame, path, ...) -> Path``: it draws
one PNG, writes it atomically and releases the figure.  Figures are plain
``matplotlib.figure.Figure`` objects on an Agg canvas; pyplot is never used, so
no GUI backend is touched, nothing is registered in pyplot's figure list and
nothing stays open after a call.

Pixel convention (as everywhere in dzc): 0-based, x = column growing to the
right, y = row growing downward, origin at the upper left, as an image shown
with ``img[y, x]`` in DS9 or numpy/matplotlib ``imshow``.  The sensor outline
is drawn at the pixel edges, from (-0.5, -0.5) to (width - 0.5, height - 0.5).
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.collections import LineCollection
from matplotlib.figure import Figure
from matplotlib.patches import Ellipse, Rectangle

from ._files import atomic_savefig

DEFAULT_CAMERA = (4096, 4096)
DPI = 100
METHOD_COLORS = {"anchor": "tab:blue", "common": "tab:orange", "new": "tab:green", "independent": "tab:purple"}
OTHER_COLOR = "tab:purple"
X_LABEL = "x (px, 0-based, column, grows right)"
Y_LABEL = "y (px, 0-based, row, grows down)"


# --------------------------------------------------------------------------- helpers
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


def _num(v) -> float | None:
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


def _figure(w_in: float, h_in: float) -> Figure:
    fig = Figure(figsize=(w_in, h_in))
    FigureCanvasAgg(fig)
    return fig


def _finish(fig: Figure, path, dpi: int = DPI) -> Path:
    try:
        return atomic_savefig(fig, Path(path), dpi=dpi)
    finally:
        fig.clear()  # drop every artist now; the figure was never registered with pyplot


def _sensor_axes(ax, size: tuple[int, int], margin: float = 0.03, labels: bool = True,
                 bottom: float | None = None) -> None:
    w, h = size
    ax.add_patch(Rectangle((-0.5, -0.5), w, h, fill=False, edgecolor="0.2", linewidth=1.0, zorder=0))
    mx, my = margin * w, margin * h
    mb = my if bottom is None else bottom * h
    ax.set_xlim(-0.5 - mx, w - 0.5 + mx)
    ax.set_ylim(h - 0.5 + mb, -0.5 - my)  # y grows downward, origin upper left
    ax.set_aspect("equal")
    if labels:
        ax.set_xlabel(X_LABEL, fontsize=8)
        ax.set_ylabel(Y_LABEL, fontsize=8)
    ax.tick_params(labelsize=7)


def _stars(frame: dict) -> tuple[np.ndarray, np.ndarray, list, list]:
    """xy (n, 2), flux (n,), ids, methods of the frame's detections with usable positions."""
    xy, flux, ids, methods = [], [], [], []
    for s in frame.get("stars") or []:
        x, y = _num(s.get("x")), _num(s.get("y"))
        if x is None or y is None:
            continue
        xy.append((x, y))
        f = _num(s.get("flux"))
        flux.append(f if f is not None and f > 0 else np.nan)
        ids.append(s.get("id"))
        methods.append(s.get("method"))
    return np.array(xy, float).reshape(-1, 2), np.array(flux, float), ids, methods


def _sizes(flux: np.ndarray, smin: float = 6.0, smax: float = 70.0) -> np.ndarray:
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


def _frame_title(frame: dict) -> str:
    pos = frame.get("position", "?")
    parts = [f"frame {pos}: {frame.get('status', '?')}"]
    az = _num(frame.get("azimuth_deg"))
    if az is not None:
        parts.append(f"azimuth {az:.3f}°")
    if frame.get("anchor") is not None:
        parts.append(f"predicted from anchor {frame['anchor']}")
    return ", ".join(parts)


def _common_arrays(frame: dict) -> dict[str, np.ndarray]:
    keys = ("x", "y", "anchor_x", "anchor_y", "predicted_x", "predicted_y", "refit_residual_x", "refit_residual_y")
    rows = frame.get("common_stars") or []
    arr = {k: np.array([_num(r.get(k)) if _num(r.get(k)) is not None else np.nan for r in rows], float) for k in keys}
    arr["id"] = np.array([r.get("id") for r in rows], object)
    return arr


# --------------------------------------------------------------------------- 1. a frame
def plot_frame(frame: dict, path, *, camera: tuple[int, int] | None = None, n_labels: int = 6,
               dpi: int = DPI) -> Path:
    """One frame: every detection (hollow circle, area ~ log flux), identified stars coloured
    by method (anchor / common / new), the ``n_labels`` brightest identified stars labelled with
    their catalog id, the sensor outline.  A failed frame shows its detections and its reason."""
    size = tuple(camera or DEFAULT_CAMERA)
    xy, flux, ids, methods = _stars(frame)
    s = _sizes(flux)
    fig = _figure(7.4, 5.6)
    ax = fig.add_axes([0.1, 0.1, 0.6, 0.8])
    _sensor_axes(ax, size)
    if len(xy):
        ax.scatter(xy[:, 0], xy[:, 1], s=s, facecolors="none", edgecolors="0.35", linewidths=0.7,
                   label=f"detections ({len(xy)})", zorder=2)
    ident = np.array([i is not None for i in ids], bool)
    meth = np.array([m if m in METHOD_COLORS else "other" for m in methods], object)
    for m, color in list(METHOD_COLORS.items()) + [("other", OTHER_COLOR)]:
        sel = ident & (meth == m)
        if sel.any():
            ax.scatter(xy[sel, 0], xy[sel, 1], s=0.45 * s[sel] + 4, c=color, edgecolors="none",
                       label=f"{m} ({int(sel.sum())})", zorder=3)
    if ident.any() and n_labels > 0:
        order = np.argsort(-np.nan_to_num(flux, nan=-np.inf))
        chosen = [k for k in order if ident[k]][:n_labels]
        for k in chosen:
            right = xy[k, 0] > 0.85 * size[0]  # keep labels near the right edge inside the sensor
            ax.annotate(str(ids[k]), (xy[k, 0], xy[k, 1]), xytext=(-4 if right else 4, -4),
                        textcoords="offset points", ha="right" if right else "left", fontsize=7, color="0.1",
                        zorder=4)
    ax.set_title(_frame_title(frame), fontsize=9)
    if frame.get("status") != "identified":
        reason = frame.get("reason") or (frame.get("stats") or {}).get("fallback_reason") or "no reason given"
        ax.text(0.5, 0.5, f"FAILED\n{reason}", transform=ax.transAxes, ha="center", va="center",
                fontsize=9, color="tab:red", wrap=True,
                bbox=dict(boxstyle="round", facecolor="white", edgecolor="tab:red", alpha=0.9), zorder=5)
    handles, _ = ax.get_legend_handles_labels()
    if handles:
        n_lab = min(n_labels, int(ident.sum()))
        ax.legend(loc="upper left", bbox_to_anchor=(1.02, 1.0), fontsize=7, frameon=False,
                  title=f"catalog ids of the {n_lab} brightest\nidentified stars labelled" if n_lab else None,
                  title_fontsize=7)
    return _finish(fig, path, dpi)


# --------------------------------------------------------------------------- 2. common stars
def plot_common(frame: dict, path, *, camera: tuple[int, int] | None = None, exaggeration: float | None = None,
                dpi: int = DPI) -> Path:
    """The frame's common stars with its anchor frame (seed paper Fig. 3).

    Left: position in the anchor frame (square), reduction-model prediction into this frame
    (plus) and measured position in this frame (dot); a grey line joins the anchor position
    to the measurement, a red line runs from the prediction towards the measurement with the
    prediction error exaggerated by a stated factor.  Right: measured minus predicted at true
    scale, a line from the prediction (origin) to each measurement."""
    size = tuple(camera or DEFAULT_CAMERA)
    c = _common_arrays(frame)
    dx, dy = c["x"] - c["predicted_x"], c["y"] - c["predicted_y"]
    mag = np.hypot(dx, dy)
    ok = np.isfinite(mag)
    if exaggeration is None:
        p95 = float(np.percentile(mag[ok], 95)) if ok.any() else 0.0
        exaggeration = nice_number(0.04 * max(size) / p95) if p95 > 0 else 1.0
    fig = _figure(11.0, 6.0)
    ax = fig.add_axes([0.07, 0.2, 0.5, 0.72])
    _sensor_axes(ax, size)
    n = len(c["x"])
    if n:
        travel = np.stack([np.column_stack([c["anchor_x"], c["anchor_y"]]), np.column_stack([c["x"], c["y"]])], axis=1)
        ax.add_collection(LineCollection(travel, colors="0.6", linewidths=0.5, alpha=0.6, zorder=1))
        p0 = np.column_stack([c["predicted_x"], c["predicted_y"]])[ok]
        err = np.stack([p0, p0 + exaggeration * np.column_stack([dx, dy])[ok]], axis=1)
        ax.add_collection(LineCollection(err, colors="tab:red", linewidths=1.2, zorder=4))
        ax.scatter(c["anchor_x"], c["anchor_y"], marker="s", s=22, facecolors="none", edgecolors="tab:blue",
                   linewidths=0.8, label="in the anchor frame", zorder=2)
        ax.scatter(c["predicted_x"], c["predicted_y"], marker="+", s=40, c="tab:orange", linewidths=1.0,
                   label="predicted (reduction model)", zorder=3)
        ax.scatter(c["x"], c["y"], marker="o", s=9, c="black", edgecolors="none", label="measured (this frame)",
                   zorder=5)
        ax.plot([], [], color="tab:red", lw=1.2, label=f"predicted → measured, ×{exaggeration:g}")
        ax.legend(loc="upper center", bbox_to_anchor=(0.5, -0.09), ncol=2, fontsize=7, frameon=False)
    else:
        ax.text(0.5, 0.5, "no common stars", transform=ax.transAxes, ha="center", va="center", fontsize=10)
    pos, anchor = frame.get("position", "?"), frame.get("anchor")
    ax.set_title(f"frame {pos}: {n} common stars with anchor frame {anchor if anchor is not None else '—'}",
                 fontsize=9)
    ax.set_xlabel(X_LABEL + "  (anchor positions: anchor-frame pixels)", fontsize=7)

    bx = fig.add_axes([0.64, 0.25, 0.33, 0.6])
    if ok.any():
        d = np.column_stack([dx, dy])[ok]
        bx.add_collection(LineCollection(np.stack([np.zeros_like(d), d], axis=1), colors="tab:red",
                                         linewidths=0.7, alpha=0.7))
        bx.scatter(dx[ok], dy[ok], s=10, c="black", zorder=3)
        rms = float(np.sqrt(np.mean(mag[ok] ** 2)))
        lim = 1.15 * max(float(np.max(mag[ok])), 1e-3)
        bx.add_patch(Ellipse((0, 0), 2 * rms, 2 * rms, fill=False, ls="--", edgecolor="0.4"))
        bx.set_xlim(-lim, lim)
        bx.set_ylim(lim, -lim)  # y down, as in the image
        bx.set_title(f"measured − predicted (true scale)\nrms {rms:.3f} px (dashed), max {np.max(mag[ok]):.3f} px",
                     fontsize=8)
    else:
        bx.set_title("measured − predicted: none", fontsize=8)
    bx.axhline(0, color="0.8", lw=0.5)
    bx.axvline(0, color="0.8", lw=0.5)
    bx.set_aspect("equal", adjustable="box")
    bx.set_xlabel("Δx (px, right)", fontsize=8)
    bx.set_ylabel("Δy (px, down)", fontsize=8)
    bx.tick_params(labelsize=7)
    return _finish(fig, path, dpi)


# --------------------------------------------------------------------------- 3. refit residuals
def residual_frames(doc: dict) -> list[dict]:
    """Frames with at least one common star that has a refit residual."""
    out = []
    for fr in doc.get("frames") or []:
        c = _common_arrays(fr)
        if len(c["x"]) and np.isfinite(c["refit_residual_x"] + c["refit_residual_y"] + c["x"] + c["y"]).any():
            out.append(fr)
    return out


def plot_residuals(doc: dict, path, *, exaggeration: float | None = None, key_px: float | None = None,
                   dpi: int = DPI) -> Path:
    """Refit residuals (measured minus refitted prediction) of the common stars, one panel per
    frame, as vectors exaggerated by a stated factor, with a scale arrow of ``key_px`` pixels.
    Raises ValueError when no frame has common stars (e.g. an independent-mode document)."""
    frames = residual_frames(doc)
    if not frames:
        raise ValueError("no frame has common stars with refit residuals")
    size = camera_size(doc)
    data = []
    for fr in frames:
        c = _common_arrays(fr)
        ok = np.isfinite(c["refit_residual_x"] + c["refit_residual_y"] + c["x"] + c["y"])
        data.append((fr, c["x"][ok], c["y"][ok], c["refit_residual_x"][ok], c["refit_residual_y"][ok]))
    mags = np.concatenate([np.hypot(u, v) for _, _, _, u, v in data])
    p95 = float(np.percentile(mags, 95)) if mags.size else 0.0
    if key_px is None:
        key_px = nice_number(p95) if p95 > 0 else 0.5
    if exaggeration is None:
        exaggeration = nice_number(0.08 * max(size) / p95) if p95 > 0 else 1.0
    n = len(data)
    ncols = min(4, n)
    nrows = math.ceil(n / ncols)
    fig = _figure(3.0 * ncols + 0.4, 3.1 * nrows + 0.8)
    top = 1 - 0.75 / (3.1 * nrows + 0.8)
    fig.subplots_adjust(left=0.08, right=0.98, bottom=0.06, top=top, wspace=0.25, hspace=0.35)
    for i, (fr, x, y, u, v) in enumerate(data):
        ax = fig.add_subplot(nrows, ncols, i + 1)
        _sensor_axes(ax, size, labels=False, bottom=0.14)  # room below the sensor for the scale arrow
        q = ax.quiver(x, y, u, v, angles="xy", scale_units="xy", scale=1.0 / exaggeration, width=0.006,
                      color="tab:red", zorder=3)
        ax.scatter(x, y, s=4, c="black", zorder=2)
        ax.quiverkey(q, 0.08, 0.045, key_px, f"{key_px:g} px", labelpos="E", coordinates="axes",
                     fontproperties={"size": 7})
        rms = float(np.sqrt(np.mean(u ** 2 + v ** 2))) if len(u) else float("nan")
        anchor = fr.get("anchor")
        ax.set_title(f"frame {fr.get('position', '?')} (anchor {anchor if anchor is not None else '—'}): "
                     f"n {len(u)}, rms {rms:.3f} px", fontsize=7)
        left, bottom_row = i % ncols == 0, i >= n - ncols
        ax.tick_params(labelleft=left, labelbottom=bottom_row)
        if left:
            ax.set_ylabel("y (px, down)", fontsize=7)
        if bottom_row:
            ax.set_xlabel("x (px, right)", fontsize=7)
    fig.suptitle(f"Refit residuals of the common stars (measured − refitted prediction); vectors ×{exaggeration:g}, "
                 f"scale arrow {key_px:g} px", fontsize=9)
    return _finish(fig, path, dpi)


# --------------------------------------------------------------------------- 4. station
def station_sigmas_arcsec(station: dict) -> tuple[float | None, float | None]:
    """(sigma north, sigma east) of the station in arcsec on the sky.

    ``lat_sigma_arcsec`` is the north sigma; ``lon_sigma_arcsec`` is taken as arcsec of
    longitude and multiplied by cos(latitude), unless the block gives ``east_sigma_arcsec``
    (``sigma_north_arcsec`` / ``sigma_east_arcsec``: result files before format 1.0)."""
    sn = _num(station.get("sigma_north_arcsec"))
    if sn is None:
        sn = _num(station.get("lat_sigma_arcsec"))
    se = _num(station.get("east_sigma_arcsec"))
    if se is None:
        se = _num(station.get("sigma_east_arcsec"))
    if se is None:
        sl, lat = _num(station.get("lon_sigma_arcsec")), _num(station.get("lat_deg"))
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
    sn = _num(fr.get("north_sigma_arcsec", fr.get("sigma_north_arcsec")))
    se = _num(fr.get("east_sigma_arcsec", fr.get("sigma_east_arcsec")))
    if sn is None or se is None:
        return None
    r = _num(fr.get("east_north_correlation", fr.get("corr"))) or 0.0
    r = max(-0.999, min(0.999, r))
    return np.array([[sn * sn, r * sn * se], [r * sn * se, se * se]])


def zenith_offsets_arcsec(station: dict) -> list[dict]:
    """Per station frame: position, north and east offset from the station (arcsec on the sky),
    covariance (or None) and outlier flag.  Frames without a usable zenith are skipped."""
    lat0, lon0 = _num(station.get("lat_deg")), _num(station.get("lon_deg"))
    if lat0 is None or lon0 is None:
        return []
    coslat = math.cos(math.radians(lat0))
    out = []
    for fr in station.get("frames") or []:
        # the offset-corrected zenith where positioning gives it: the raw one carries
        # the offset that turns with the camera (a circle of tens of arcsec)
        lat = _num(fr.get("corrected_lat_deg", fr.get("zenith_lat_deg")))
        lon = _num(fr.get("corrected_lon_deg", fr.get("zenith_lon_deg")))
        if lat is None or lon is None:
            continue
        dlon = (lon - lon0 + 180.0) % 360.0 - 180.0
        out.append({"position": fr.get("position"), "north": (lat - lat0) * 3600.0,
                    "east": dlon * 3600.0 * coslat, "cov": frame_covariance(fr), "outlier": bool(fr.get("outlier"))})
    return out


def _ellipse_en(cov_nn_ne: np.ndarray, k: float, **kw) -> Ellipse:
    """A k-sigma ellipse centred at the origin in (east, north) axes from a [[nn, ne], [en, ee]] covariance."""
    c = np.array([[cov_nn_ne[1, 1], cov_nn_ne[1, 0]], [cov_nn_ne[0, 1], cov_nn_ne[0, 0]]])  # (E, N)
    vals, vecs = np.linalg.eigh(c)
    vals = np.clip(vals, 0.0, None)
    angle = math.degrees(math.atan2(vecs[1, 1], vecs[0, 1]))
    return Ellipse((0, 0), 2 * k * math.sqrt(vals[1]), 2 * k * math.sqrt(vals[0]), angle=angle, **kw)


def plot_station(doc: dict, path, *, k_sigma: float = 2.0, dpi: int = DPI) -> Path:
    """Per-frame zenith estimates as north/east offsets (arcsec) from the final station, with
    their ``k_sigma`` error ellipses, outliers marked, and the station's own ellipse.
    Raises ValueError when the document has no usable station block."""
    st = doc.get("station")
    if not isinstance(st, dict) or _num(st.get("lat_deg")) is None or _num(st.get("lon_deg")) is None:
        raise ValueError("the document has no station with lat_deg and lon_deg")
    pts = zenith_offsets_arcsec(st)
    fig = _figure(7.0, 6.2)
    ax = fig.add_axes([0.12, 0.1, 0.62, 0.8])
    ext = [0.0]
    for p in pts:
        e, nn = p["east"], p["north"]
        color = "tab:red" if p["outlier"] else "tab:blue"
        if p["cov"] is not None:
            ell = _ellipse_en(p["cov"], k_sigma, fill=False, edgecolor=color, lw=0.8,
                              ls="--" if p["outlier"] else "-", alpha=0.7)
            ell.set_center((e, nn))
            ax.add_patch(ell)
            r = k_sigma * math.sqrt(max(0.0, float(np.max(np.linalg.eigvalsh(p["cov"])))))
        else:
            r = 0.0
        ext.append(max(abs(e), abs(nn)) + r)
        ax.plot(e, nn, "x" if p["outlier"] else "o", color=color, ms=7 if p["outlier"] else 4, mew=1.5)
        ax.annotate(str(p["position"]), (e, nn), xytext=(4, 3), textcoords="offset points", fontsize=7, color=color)
    sn, se = station_sigmas_arcsec(st)
    if sn is not None and se is not None:
        ell = _ellipse_en(np.diag([sn * sn, se * se]), k_sigma, fill=False, edgecolor="black", lw=1.8, zorder=6)
        ax.add_patch(ell)
        ext.append(k_sigma * max(sn, se))
    ax.plot(0, 0, marker="*", color="black", ms=8, ls="none", zorder=5)
    lim = 1.15 * max(ext) if max(ext) > 0 else 1.0
    ax.set_xlim(-lim, lim)
    ax.set_ylim(-lim, lim)
    ax.set_aspect("equal")
    ax.axhline(0, color="0.85", lw=0.6, zorder=0)
    ax.axvline(0, color="0.85", lw=0.6, zorder=0)
    ax.set_xlabel("east offset from the station (arcsec)", fontsize=8)
    ax.set_ylabel("north offset from the station (arcsec)", fontsize=8)
    ax.tick_params(labelsize=7)
    n_out = sum(p["outlier"] for p in pts)
    ax.set_title(f"Zenith per frame around the station: {len(pts)} frames, {n_out} outlier{'' if n_out == 1 else 's'}; "
                 f"{k_sigma:g}σ ellipses", fontsize=9)
    ax.plot([], [], "o", color="tab:blue", ms=4, label="frame zenith")
    ax.plot([], [], "x", color="tab:red", ms=7, mew=1.5, label="outlier (rejected)")
    ax.plot([], [], "*", color="black", ms=8, label="station")
    ax.plot([], [], color="black", lw=1.8, label=f"station {k_sigma:g}σ")
    ax.plot([], [], color="tab:blue", lw=0.8, label=f"frame {k_sigma:g}σ")
    ax.legend(loc="upper left", bbox_to_anchor=(1.02, 1.0), fontsize=7, frameon=False)
    return _finish(fig, path, dpi)
