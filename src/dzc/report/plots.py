"""Figures of a solved cycle, drawn from its result document (``result.json``).

One job per function, each ``plot_xxx(doc_or_frame, path, ...) -> Path``: it draws
one PNG, writes it atomically and releases the figure.  Figures are plain
``matplotlib.figure.Figure`` objects on an Agg canvas; pyplot is never used, so
no GUI backend is touched, nothing is registered in pyplot's figure list and
nothing stays open after a call.  The per-frame figures (:func:`plot_frame`,
:func:`plot_common`) are :mod:`dzc.report.figures` painters: a report draws all its
frames with one painter per figure type, these functions draw one frame with a new one.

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
from matplotlib.figure import Figure
from matplotlib.lines import Line2D
from matplotlib.patches import Ellipse
from matplotlib.transforms import offset_copy

from ._geometry import (DEFAULT_CAMERA, METHOD_COLORS, OTHER_COLOR, X_LABEL, Y_LABEL, camera_size,  # noqa: F401
                        common_arrays, frame_covariance, frame_stars, frame_title, marker_sizes, nice_number, num,
                        residual_frames, station_sigmas_arcsec, zenith_offsets_arcsec)
from .figures import DPI, CommonPainter, FramePainter, PanelGrid, save_png, sensor_axes

# the names these helpers had before they moved to ._geometry and .figures
_num, _stars, _sizes, _frame_title, _common_arrays = num, frame_stars, marker_sizes, frame_title, common_arrays
_sensor_axes = sensor_axes


def _figure(w_in: float, h_in: float, dpi: int = DPI) -> Figure:
    fig = Figure(figsize=(w_in, h_in), dpi=dpi)
    FigureCanvasAgg(fig)
    return fig


def _finish(fig: Figure, path, dpi: int = DPI) -> Path:
    """Draw ``fig`` at ``dpi`` and write it as PNG (:func:`dzc.report.figures.save_png`).

    The figure was never registered with pyplot: it goes with its last reference (clearing it
    first would rebuild every axis for nothing)."""
    if fig.dpi != dpi:
        fig.set_dpi(dpi)
    fig.canvas.draw()
    return save_png(fig.canvas, Path(path))


# --------------------------------------------------------------------------- 1. a frame
def plot_frame(frame: dict, path, *, camera: tuple[int, int] | None = None, n_labels: int = 6,
               dpi: int = DPI) -> Path:
    """One frame (:class:`dzc.report.figures.FramePainter`): every detection (hollow circle, area ~
    log flux), identified stars coloured by method (anchor / common / new), the ``n_labels``
    brightest identified stars labelled with their catalog id, the sensor outline.  A failed
    frame shows its detections and its reason."""
    return FramePainter(camera, n_labels=n_labels, dpi=dpi).draw(frame, path)


# --------------------------------------------------------------------------- 2. common stars
def plot_common(frame: dict, path, *, camera: tuple[int, int] | None = None, exaggeration: float | None = None,
                dpi: int = DPI) -> Path:
    """The frame's common stars with its anchor frame (seed paper Fig. 3;
    :class:`dzc.report.figures.CommonPainter`): left, anchor position, prediction and
    measurement with the prediction error exaggerated by a stated factor; right, measured minus
    predicted at true scale."""
    return CommonPainter(camera, dpi=dpi).draw(frame, path, exaggeration=exaggeration)


# --------------------------------------------------------------------------- 3. refit residuals
def plot_residuals(doc: dict, path, *, exaggeration: float | None = None, key_px: float | None = None,
                   dpi: int = DPI) -> Path:
    """Refit residuals (measured minus refitted prediction) of the common stars, one panel per
    frame, as vectors exaggerated by a stated factor, with a scale arrow of ``key_px`` pixels
    (:class:`dzc.report.figures.PanelGrid`: the axes of the panels are drawn once per kind).
    Raises ValueError when no frame has common stars (e.g. an independent-mode document)."""
    frames = residual_frames(doc)
    if not frames:
        raise ValueError("no frame has common stars with refit residuals")
    size = camera_size(doc)
    data = []
    for fr in frames:
        c = common_arrays(fr)
        ok = np.isfinite(c["refit_residual_x"] + c["refit_residual_y"] + c["x"] + c["y"])
        data.append((fr, c["x"][ok], c["y"][ok], c["refit_residual_x"][ok], c["refit_residual_y"][ok]))
    mags = np.concatenate([np.hypot(u, v) for _, _, _, u, v in data])
    p95 = float(np.percentile(mags, 95)) if mags.size else 0.0
    if key_px is None:
        key_px = nice_number(p95) if p95 > 0 else 0.5
    if exaggeration is None:
        exaggeration = nice_number(0.08 * max(size) / p95) if p95 > 0 else 1.0
    grid = _residual_grid(size, len(data), exaggeration, key_px, dpi)
    quiver = dict(angles="xy", scale_units="xy", scale=1.0 / exaggeration, width=0.006, color="tab:red", zorder=3)
    q0 = grid.ax.quiver(*data[0][1:], **quiver)  # for the scale arrow, the same in every panel
    key = grid.ax.quiverkey(q0, 0.08, 0.045, key_px, f"{key_px:g} px", labelpos="E", coordinates="axes",
                            fontproperties={"size": 7})
    q0.set_visible(False)  # after the key took its style: the arrows are each panel's own
    n, ncols = len(data), grid.ncols
    tiles = [grid.kind_tile(i, i % ncols == 0, i >= n - ncols) for i in range(n)]
    key.remove()
    q0.remove()
    grid.canvas.restore_region(grid._background)
    renderer = grid.canvas.get_renderer()
    for i, (fr, x, y, u, v) in enumerate(data):
        grid.paste(i, tiles[i])
        grid.place(i)
        rms = float(np.sqrt(np.mean(u ** 2 + v ** 2))) if len(u) else float("nan")
        anchor = fr.get("anchor")
        grid.ax.title.set_text(f"frame {fr.get('position', '?')} (anchor {anchor if anchor is not None else '—'}): "
                               f"n {len(u)}, rms {rms:.3f} px")
        # the dots as a marker line: the look of scatter(s=4) (2 pt, 1.5 pt edge) at a third of its cost
        arts = [*grid.ax.plot(x, y, ls="none", marker="o", ms=2, mew=1.5, color="black", zorder=2, scalex=False,
                              scaley=False), grid.ax.quiver(x, y, u, v, **quiver)]
        for a in arts + [grid.ax.title]:
            a.draw(renderer)
        for a in arts:
            a.remove()
    return save_png(grid.canvas, Path(path))


def _residual_grid(size: tuple[int, int], n: int, exaggeration: float, key_px: float, dpi: int) -> PanelGrid:
    """The figure of :func:`plot_residuals`: up to four panels a row, its title; background drawn."""
    ncols = min(4, n)
    nrows = math.ceil(n / ncols)
    fig_h = 3.1 * nrows + 0.8
    grid = PanelGrid(size, nrows, ncols, (3.0 * ncols + 0.4, fig_h),
                     dict(left=0.08, right=0.98, bottom=0.06, top=1 - 0.75 / fig_h, wspace=0.25, hspace=0.35), dpi)
    grid.fig.suptitle(f"Refit residuals of the common stars (measured − refitted prediction); vectors ×{exaggeration:g}, "
                      f"scale arrow {key_px:g} px", fontsize=9)
    grid.freeze([grid.ax])
    return grid


# --------------------------------------------------------------------------- 4. station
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
    Raises ValueError when the document has no usable station block.

    Drawn with few artists (one marker line per kind, ellipses added without data-limit updates, labels as
    offset text, the title at a fixed place): the limits are set here, so matplotlib's autoscaling and
    title placement would only cost time."""
    st = doc.get("station")
    if not isinstance(st, dict) or _num(st.get("lat_deg")) is None or _num(st.get("lon_deg")) is None:
        raise ValueError("the document has no station with lat_deg and lon_deg")
    pts = zenith_offsets_arcsec(st)
    fig = _figure(7.0, 6.2)
    ax = fig.add_axes([0.12, 0.1, 0.62, 0.8])
    ext = [0.0] + _frame_zeniths(ax, pts, k_sigma)
    sn, se = station_sigmas_arcsec(st)
    if sn is not None and se is not None:
        ax.add_artist(_ellipse_en(np.diag([sn * sn, se * se]), k_sigma, fill=False, edgecolor="black", lw=1.8,
                                  zorder=6))
        ext.append(k_sigma * max(sn, se))
    ax.plot(0, 0, marker="*", color="black", ms=8, ls="none", zorder=5, scalex=False, scaley=False)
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
                 f"{k_sigma:g}σ ellipses", fontsize=9, y=1.0)  # a fixed place: no search for overlapping labels
    handles = [Line2D([], [], ls="none", marker="o", color="tab:blue", ms=4),
               Line2D([], [], ls="none", marker="x", color="tab:red", ms=7, mew=1.5),
               Line2D([], [], ls="none", marker="*", color="black", ms=8),
               Line2D([], [], color="black", lw=1.8), Line2D([], [], color="tab:blue", lw=0.8)]
    labels = ["frame zenith", "outlier (rejected)", "station", f"station {k_sigma:g}σ", f"frame {k_sigma:g}σ"]
    ax.legend(handles, labels, loc="upper left", bbox_to_anchor=(1.02, 1.0), fontsize=7, frameon=False)
    return _finish(fig, path, dpi)


def _frame_zeniths(ax, pts: list[dict], k_sigma: float) -> list[float]:
    """Each frame's zenith (a dot, a cross if an outlier), its ellipse and its position as a label; returns
    how far each reaches from the station (arcsec), for the limits."""
    ext = []
    for outlier, color, style in ((False, "tab:blue", dict(marker="o", ms=4)),
                                  (True, "tab:red", dict(marker="x", ms=7))):
        sel = [p for p in pts if p["outlier"] == outlier]
        if sel:  # one line of markers per kind, not one per frame
            ax.plot([p["east"] for p in sel], [p["north"] for p in sel], ls="none", color=color, mew=1.5,
                    scalex=False, scaley=False, **style)
    label_shift = offset_copy(ax.transData, fig=ax.figure, x=4, y=3, units="points")
    for p in pts:
        e, nn = p["east"], p["north"]
        color = "tab:red" if p["outlier"] else "tab:blue"
        r = 0.0
        if p["cov"] is not None:
            ell = _ellipse_en(p["cov"], k_sigma, fill=False, edgecolor=color, lw=0.8,
                              ls="--" if p["outlier"] else "-", alpha=0.7)
            ell.set_center((e, nn))
            ax.add_artist(ell)  # not add_patch: the limits are set by the caller
            r = k_sigma * math.sqrt(max(0.0, float(np.max(np.linalg.eigvalsh(p["cov"])))))
        ext.append(max(abs(e), abs(nn)) + r)
        ax.text(e, nn, str(p["position"]), transform=label_shift, fontsize=7, color=color, ha="left", va="baseline")
    return ext
