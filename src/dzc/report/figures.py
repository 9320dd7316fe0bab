"""Figures drawn many times per report, one :class:`Painter` per figure type.

A painter builds its figure once (a ``matplotlib.figure.Figure`` on an Agg canvas, never
pyplot): the axes, the sensor outline, the tick labels and the axis labels, which are the
same for every frame, are drawn once and kept as a pixel background.  Each frame then
restores that background, draws only its own artists (detections, common stars, title,
legend) on top, writes the canvas as PNG and removes those artists again.  Axis set-up and
tick-label text, most of the cost of a figure, are thus paid once per report, not per frame.
Parts that take a few forms (the common-star figure's right axes, whose limits are rounded to
a short list; its legend, per exaggeration factor; the frame legend's title) are drawn once per
form and kept as pixel tiles (:meth:`Painter.tile`).

Everything here is raster (Agg, PNG): there are no vector artists to rasterise.  The PNG is
written straight from the canvas buffer (8-bit RGBA, no row filters, zlib level 3): about twice
as fast as matplotlib's own PNG writer (Pillow with adaptive row filters at zlib level 6), and
about 10 % larger.
"""

from __future__ import annotations

import struct
import zlib
from pathlib import Path

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.collections import LineCollection
from matplotlib.figure import Figure
from matplotlib.lines import Line2D
from matplotlib.patches import Ellipse, Rectangle
from matplotlib.transforms import Bbox, offset_copy

from ._files import atomic_write_with
from ._geometry import DEFAULT_CAMERA, METHOD_COLORS, OTHER_COLOR, X_LABEL, Y_LABEL, common_arrays, frame_stars, \
    frame_title, marker_sizes, nice_number

__all__ = ["CommonPainter", "DPI", "FramePainter", "PNG_COMPRESS_LEVEL", "Painter", "PanelGrid", "png_bytes",
           "round_up", "save_png", "sensor_axes"]

DPI = 100
#: zlib level of the PNGs (matplotlib's is 6; 1-3 take the same time here, 3 is a little smaller).
PNG_COMPRESS_LEVEL = 3


def sensor_axes(ax, size: tuple[int, int], margin: float = 0.03, labels: bool = True,
                bottom: float | None = None) -> None:
    """Axes showing the sensor ``size`` = (width, height) px: its outline at the pixel edges, from
    (-0.5, -0.5) to (width - 0.5, height - 0.5), y growing downward, equal aspect; ``bottom`` the
    margin below the sensor as a fraction of its height (room for a scale arrow)."""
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


def png_bytes(rgba: np.ndarray, level: int = PNG_COMPRESS_LEVEL) -> bytes:
    """A PNG file (8-bit RGBA, filter type 0 on every row) of an (h, w, 4) uint8 image."""
    h, w, _ = rgba.shape
    rows = np.empty((h, 4 * w + 1), np.uint8)
    rows[:, 0] = 0  # the filter byte of each row: none
    rows[:, 1:] = rgba.reshape(h, 4 * w)

    def chunk(kind: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data) & 0xFFFFFFFF)

    header = struct.pack(">IIBBBBB", w, h, 8, 6, 0, 0, 0)  # 8 bits, colour type 6 (RGBA), deflate, no interlace
    return (b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", header) + chunk(b"IDAT", zlib.compress(rows.data, level))
            + chunk(b"IEND", b""))


def save_png(canvas: FigureCanvasAgg, path) -> Path:
    """Write what ``canvas`` holds now (its last render) as a PNG, atomically; returns ``path``."""
    data = png_bytes(np.asarray(canvas.buffer_rgba()))
    return atomic_write_with(Path(path), lambda fh: fh.write(data))


class Painter:
    """A figure with a static background drawn once and per-image artists drawn over it.

    Subclasses build the figure in ``__init__``, then call :meth:`freeze` with the artists
    that change per image (hidden while the background is drawn); :meth:`render` draws an image
    from the background, the tiles it needs and its own artists.
    """

    def __init__(self, w_in: float, h_in: float, dpi: int = DPI):
        self.fig = Figure(figsize=(w_in, h_in), dpi=dpi)
        self.canvas = FigureCanvasAgg(self.fig)
        self._background = None
        self._tiles: dict = {}

    def tile(self, key, artists):
        """The pixels of ``artists`` drawn over the background (their bounding box), drawn at the first
        call with ``key`` and kept: a part of the figure that takes few forms (an axes whose limits
        come from a short list, a legend whose one number repeats), restored per image."""
        if key not in self._tiles:
            self.canvas.restore_region(self._background)
            renderer = self.canvas.get_renderer()
            boxes = []
            for a in artists:
                a.draw(renderer)
                boxes.append(a.get_tightbbox(renderer) if hasattr(a, "get_tightbbox") else a.get_window_extent(renderer))
            box = Bbox.union(boxes).padded(2)
            self._tiles[key] = self.canvas.copy_from_bbox(Bbox.intersection(box, self.fig.bbox))
        return self._tiles[key]

    def freeze(self, hidden=()) -> None:
        """Draw the figure without ``hidden`` and keep its pixels as the background."""
        for a in hidden:
            a.set_visible(False)
        self.canvas.draw()
        self._background = self.canvas.copy_from_bbox(self.fig.bbox)
        for a in hidden:
            a.set_visible(True)

    def render(self, path, temporary=(), kept=(), tiles=()) -> Path:
        """Background, ``tiles`` (:meth:`tile`), then ``kept`` (such as a title whose text changes) and
        ``temporary`` artists in z-order; write the PNG; remove ``temporary``."""
        try:
            self.canvas.restore_region(self._background)
            for t in tiles:
                self.canvas.restore_region(t)
            renderer = self.canvas.get_renderer()
            for a in sorted([*kept, *temporary], key=lambda a: a.get_zorder()):
                a.draw(renderer)
            return save_png(self.canvas, path)
        finally:
            for a in temporary:
                a.remove()


class FramePainter(Painter):
    """One frame: every detection (hollow circle, area ~ log flux), identified stars coloured by
    method (anchor / common / new), the ``n_labels`` brightest identified stars labelled with their
    catalog id, the sensor outline.  A failed frame shows its detections and its reason.  The
    legend right of the axes is laid out here (a row per kind of star with its count), its title
    kept as a tile."""

    def __init__(self, camera: tuple[int, int] | None = None, n_labels: int = 6, dpi: int = DPI):
        super().__init__(7.4, 5.6, dpi)
        self.size = tuple(camera or DEFAULT_CAMERA)
        self.n_labels = n_labels
        self.ax = self.fig.add_axes([0.1, 0.1, 0.6, 0.8])
        sensor_axes(self.ax, self.size)
        self.ax.title.set_fontsize(9)  # its text stays empty in the background: no position search
        self.freeze()

    def draw(self, frame: dict, path) -> Path:
        """Draw ``frame`` (a frame of ``result.json``) into the PNG ``path``; returns ``path``."""
        ax = self.ax
        xy, flux, ids, methods = frame_stars(frame)
        ident = np.array([i is not None for i in ids], bool)
        arts: list = []
        try:
            rows = self._stars(xy, flux, ident, methods, arts)
            arts += self._labels(xy, flux, ids, ident)
            if frame.get("status") != "identified":
                reason = frame.get("reason") or (frame.get("stats") or {}).get("fallback_reason") or "no reason given"
                arts.append(ax.text(0.5, 0.5, f"FAILED\n{reason}", transform=ax.transAxes, ha="center",
                                    va="center", fontsize=9, color="tab:red", wrap=True, zorder=5,
                                    bbox=dict(boxstyle="round", facecolor="white", edgecolor="tab:red", alpha=0.9)))
            legend, tiles = self._legend(rows, min(self.n_labels, int(ident.sum())))
        except BaseException:
            for a in arts:
                a.remove()
            raise
        ax.title.set_text(frame_title(frame))
        return self.render(path, arts + legend, [ax.title], tiles)

    def _stars(self, xy, flux, ident, methods, arts: list) -> list[tuple[dict, str]]:
        """Scatter the detections and the identified stars by method into ``arts``; the legend's rows."""
        ax = self.ax
        s = marker_sizes(flux)
        rows = []
        if len(xy):
            arts.append(ax.scatter(xy[:, 0], xy[:, 1], s=s, facecolors="none", edgecolors="0.35", linewidths=0.7,
                                   zorder=2))
            rows.append((dict(mfc="none", mec="0.35", mew=0.7, ms=6), f"detections ({len(xy)})"))
        meth = np.array([m if m in METHOD_COLORS else "other" for m in methods], object)
        for m, color in list(METHOD_COLORS.items()) + [("other", OTHER_COLOR)]:
            sel = ident & (meth == m)
            if sel.any():
                arts.append(ax.scatter(xy[sel, 0], xy[sel, 1], s=0.45 * s[sel] + 4, c=color, edgecolors="none",
                                       zorder=3))
                rows.append((dict(mfc=color, mec="none", ms=4.5), f"{m} ({int(sel.sum())})"))
        return rows

    def _labels(self, xy, flux, ids, ident) -> list:
        """The catalog ids of the ``n_labels`` brightest identified stars, beside them."""
        if not ident.any() or self.n_labels <= 0:
            return []
        ax, w = self.ax, self.size[0]
        order = np.argsort(-np.nan_to_num(flux, nan=-np.inf))
        out = []
        for k in [k for k in order if ident[k]][:self.n_labels]:
            right = xy[k, 0] > 0.85 * w  # keep labels near the right edge inside the sensor
            shift = offset_copy(ax.transData, fig=self.fig, x=-4 if right else 4, y=-4, units="points")
            out.append(ax.text(xy[k, 0], xy[k, 1], str(ids[k]), transform=shift, ha="right" if right else "left",
                               va="baseline", fontsize=7, color="0.1", zorder=4, clip_on=False))
        return out

    def _legend(self, rows: list[tuple[dict, str]], n_lab: int) -> tuple[list, list]:
        """Right of the axes, from its top: the title (which ids are labelled; a tile per ``n_lab``)
        and a marker and its label per row."""
        fig = self.fig
        pt_x, pt_y = fig.dpi / 72.0 / fig.bbox.width, fig.dpi / 72.0 / fig.bbox.height  # a point, figure fraction
        x0, y = 0.1 + 0.6 * 1.02, 0.9  # (1.02, 1.0) in the axes' fraction
        tiles = []
        if rows and n_lab:
            key = ("title", n_lab)
            if key not in self._tiles:
                title = fig.text(x0 + 4 * pt_x, y, f"catalog ids of the {n_lab} brightest\nidentified stars labelled",
                                 fontsize=7, va="top", ha="left")
                try:
                    self.tile(key, [title])
                finally:
                    title.remove()
            tiles.append(self._tiles[key])
            y -= 24 * pt_y
        arts = []
        for style, label in rows:
            y -= 12 * pt_y
            arts.append(fig.add_artist(Line2D([x0 + 10 * pt_x], [y], transform=fig.transFigure, ls="none", marker="o",
                                              **style)))
            arts.append(fig.text(x0 + 22 * pt_x, y, label, fontsize=7, va="center", ha="left"))
        return arts, tiles


class CommonPainter(Painter):
    """The frame's common stars with its anchor frame (seed paper Fig. 3).

    Left: position in the anchor frame (square), reduction-model prediction into this frame
    (plus) and measured position in this frame (dot); a grey line joins the anchor position
    to the measurement, a red line runs from the prediction towards the measurement with the
    prediction error exaggerated by a stated factor.  Right: measured minus predicted at true
    scale, a line from the prediction (origin) to each measurement.  The right panel's limits
    are rounded up to a short list of values (:func:`round_up`), so that its axes are drawn
    once per value (:meth:`Painter.tile`), as is the legend once per exaggeration factor."""

    def __init__(self, camera: tuple[int, int] | None = None, dpi: int = DPI):
        super().__init__(11.0, 6.0, dpi)
        self.size = tuple(camera or DEFAULT_CAMERA)
        ax = self.ax = self.fig.add_axes([0.07, 0.2, 0.5, 0.72])
        sensor_axes(ax, self.size)
        ax.title.set_fontsize(9)
        ax.set_xlabel(X_LABEL + "  (anchor positions: anchor-frame pixels)", fontsize=7)
        bx = self.bx = self.fig.add_axes([0.64, 0.25, 0.33, 0.6])
        bx.axhline(0, color="0.8", lw=0.5)
        bx.axvline(0, color="0.8", lw=0.5)
        bx.set_aspect("equal", adjustable="box")
        bx.set_xlabel("Δx (px, right)", fontsize=8)
        bx.set_ylabel("Δy (px, down)", fontsize=8)
        bx.tick_params(labelsize=7)
        bx.set_title("", fontsize=8, y=1.0)  # a fixed place: drawn on its own over the axes' tile
        self.freeze([bx])

    def draw(self, frame: dict, path, exaggeration: float | None = None) -> Path:
        """Draw ``frame``'s common stars into the PNG ``path``; returns ``path``."""
        ax, size = self.ax, self.size
        c = common_arrays(frame)
        dx, dy = c["x"] - c["predicted_x"], c["y"] - c["predicted_y"]
        mag = np.hypot(dx, dy)
        ok = np.isfinite(mag)
        if exaggeration is None:
            p95 = float(np.percentile(mag[ok], 95)) if ok.any() else 0.0
            exaggeration = nice_number(0.04 * max(size) / p95) if p95 > 0 else 1.0
        n = len(c["x"])
        tiles = [self._right_axes(mag, ok)]  # before any artist of this frame joins the axes
        arts = []
        try:
            if n:
                arts += self._left(c, dx, dy, ok, exaggeration, tiles)
            else:
                arts.append(ax.text(0.5, 0.5, "no common stars", transform=ax.transAxes, ha="center", va="center",
                                    fontsize=10))
            arts += self._right(dx, dy, mag, ok)
        except BaseException:
            for a in arts:
                a.remove()
            raise
        pos, anchor = frame.get("position", "?"), frame.get("anchor")
        ax.title.set_text(f"frame {pos}: {n} common stars with anchor frame {anchor if anchor is not None else '—'}")
        return self.render(path, arts, [ax.title, self.bx.title], tiles)

    def _left(self, c: dict, dx, dy, ok, exaggeration: float, tiles: list) -> list:
        ax = self.ax
        travel = np.stack([np.column_stack([c["anchor_x"], c["anchor_y"]]), np.column_stack([c["x"], c["y"]])], axis=1)
        p0 = np.column_stack([c["predicted_x"], c["predicted_y"]])[ok]
        err = np.stack([p0, p0 + exaggeration * np.column_stack([dx, dy])[ok]], axis=1)
        arts = [ax.add_collection(LineCollection(travel, colors="0.6", linewidths=0.5, alpha=0.6, zorder=1),
                                  autolim=False),
                ax.add_collection(LineCollection(err, colors="tab:red", linewidths=1.2, zorder=4), autolim=False),
                ax.scatter(c["anchor_x"], c["anchor_y"], marker="s", s=22, facecolors="none", edgecolors="tab:blue",
                           linewidths=0.8, label="in the anchor frame", zorder=2),
                ax.scatter(c["predicted_x"], c["predicted_y"], marker="+", s=40, c="tab:orange", linewidths=1.0,
                           label="predicted (reduction model)", zorder=3),
                ax.scatter(c["x"], c["y"], marker="o", s=9, c="black", edgecolors="none", label="measured (this frame)",
                           zorder=5)]
        key = ("legend", f"{exaggeration:g}")
        if key not in self._tiles:
            handles = arts[2:] + [Line2D([], [], color="tab:red", lw=1.2)]
            labels = [h.get_label() for h in arts[2:]] + [f"predicted → measured, ×{exaggeration:g}"]
            legend = ax.legend(handles, labels, loc="upper center", bbox_to_anchor=(0.5, -0.09), ncol=2, fontsize=7,
                               frameon=False)
            try:
                self.tile(key, [legend])
            finally:
                legend.remove()
        tiles.append(self._tiles[key])
        return arts

    def _right_axes(self, mag, ok):
        """Set the right panel's limits (rounded up) and return the tile of its axes at them."""
        bx = self.bx
        lim = round_up(1.15 * max(float(np.max(mag[ok])), 1e-3)) if ok.any() else 1.0
        bx.set_xlim(-lim, lim)
        bx.set_ylim(lim, -lim)  # y down, as in the image
        bx.title.set_text("")
        return self.tile(("axes", lim), [bx])

    def _right(self, dx, dy, mag, ok) -> list:
        bx = self.bx
        if not ok.any():
            bx.title.set_text("measured − predicted: none")
            return []
        d = np.column_stack([dx, dy])[ok]
        rms = float(np.sqrt(np.mean(mag[ok] ** 2)))
        bx.title.set_text(f"measured − predicted (true scale)\nrms {rms:.3f} px (dashed), max {np.max(mag[ok]):.3f} px")
        return [bx.add_collection(LineCollection(np.stack([np.zeros_like(d), d], axis=1), colors="tab:red",
                                                 linewidths=0.7, alpha=0.7), autolim=False),
                bx.scatter(dx[ok], dy[ok], s=10, c="black", zorder=3),
                bx.add_patch(Ellipse((0, 0), 2 * rms, 2 * rms, fill=False, ls="--", edgecolor="0.4"))]


def round_up(v: float) -> float:
    """``v`` rounded up to 1, 1.2, 1.5, 2, 2.5, 3, 4, 5, 6 or 8 x 10^n (at most 25 % more)."""
    if not v > 0 or not np.isfinite(v):
        return 1.0
    e = np.floor(np.log10(v))
    m = v / 10 ** e
    step = next(c for c in (1, 1.2, 1.5, 2, 2.5, 3, 4, 5, 6, 8, 10) if c >= m * (1 - 1e-12))
    return float(f"{step * 10 ** e:.12g}")  # 0.6, not 0.6000000000000001


class PanelGrid(Painter):
    """A grid of equal sensor panels in one figure (the refit residuals of a cycle, a panel per frame).

    One axes serves every panel: the axes of each kind of panel (tick labels on the left or not,
    at the bottom or not) are drawn once, copied, and pasted at every panel of that kind; then each
    panel's own artists are drawn at its place.  Panels are placed on whole pixels, so that the pasted
    axes and the artists drawn into them agree exactly."""

    def __init__(self, size: tuple[int, int], nrows: int, ncols: int, fig_in: tuple[float, float],
                 margins: dict, dpi: int = DPI):
        super().__init__(fig_in[0], fig_in[1], dpi)
        self.size, self.ncols = tuple(size), ncols
        self.ax = self.fig.add_axes([0, 0, 1, 1])
        sensor_axes(self.ax, self.size, labels=False, bottom=0.14)  # room below the sensor for a scale arrow
        self.ax.set_aspect("auto")  # the panels below are given the sensor's aspect
        self.ax.set_xticks(_ticks(self.size[0]))  # fixed ticks: none made for positions outside the view
        self.ax.set_yticks(_ticks(self.size[1]))
        self.ax.set_title("", fontsize=7, y=1.0)
        self.boxes = self._boxes(nrows, ncols, margins)
        self._kinds: dict = {}

    def _boxes(self, nrows: int, ncols: int, margins: dict) -> list[tuple[int, int, int, int]]:
        """Per cell (row-major): (x0, y0, width, height) in whole display pixels, the sensor's aspect."""
        from matplotlib.gridspec import GridSpec

        bottoms, tops, lefts, rights = GridSpec(nrows, ncols, **margins).get_grid_positions(self.fig)
        fw, fh = self.fig.bbox.width, self.fig.bbox.height
        x_span, y_span = (abs(lim[1] - lim[0]) for lim in (self.ax.get_xlim(), self.ax.get_ylim()))
        cell_w, cell_h = (rights[0] - lefts[0]) * fw, (tops[0] - bottoms[0]) * fh
        w = min(cell_w, cell_h * x_span / y_span)
        h = w * y_span / x_span
        return [(round(lefts[c] * fw + (cell_w - w) / 2), round(bottoms[r] * fh + (cell_h - h) / 2), round(w), round(h))
                for r in range(nrows) for c in range(ncols)]

    def place(self, i: int) -> None:
        """Put the axes at panel ``i``."""
        x0, y0, w, h = self.boxes[i]
        fw, fh = self.fig.bbox.width, self.fig.bbox.height
        self.ax.set_position([x0 / fw, y0 / fh, w / fw, h / fh])

    def kind_tile(self, i: int, left: bool, bottom: bool):
        """The axes as panel ``i`` shows them (tick labels left / bottom; with what the axes hold, such as a
        scale arrow), drawn at the first panel of that kind; (tile, panel it was drawn at)."""
        key = (left, bottom)
        if key not in self._kinds:
            ax = self.ax
            self.place(i)
            ax.tick_params(labelleft=left, labelbottom=bottom)
            ax.set_ylabel("y (px, down)" if left else "", fontsize=7)
            ax.set_xlabel("x (px, right)" if bottom else "", fontsize=7)
            ax.title.set_text("")
            self.canvas.restore_region(self._background)
            renderer = self.canvas.get_renderer()
            ax.draw(renderer)
            box = Bbox.intersection(ax.get_tightbbox(renderer).padded(2), self.fig.bbox)
            self._kinds[key] = (self.canvas.copy_from_bbox(box), i)
        return self._kinds[key]

    def paste(self, i: int, tile) -> None:
        """Paste a :meth:`kind_tile` at panel ``i``."""
        region, at = tile
        dx = self.boxes[i][0] - self.boxes[at][0]
        dy = self.boxes[i][1] - self.boxes[at][1]  # display y grows up, the canvas rows down
        x1, y1, _, _ = region.get_extents()
        self.canvas.restore_region(region, xy=(x1 + dx, y1 - dy))


def _ticks(n_px: int) -> np.ndarray:
    """Tick positions every 1-2-5 x 10^n px, about four per sensor side, within the sensor."""
    return np.arange(0.0, n_px, nice_number(n_px / 4.0))
