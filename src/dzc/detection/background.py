"""Sky background and noise maps from a coarse mesh of sigma-clipped boxes.

Pixel convention: 0-based, (0, 0) is the centre of the first pixel, x = column,
y = row (``img[y, x]``).

The statistics are computed on the 2x2-binned image (sum of four pixels, see
:func:`bin2x2`): binned pixel ``(u, v)`` covers full-resolution pixels
``x = 2u, 2u+1`` and ``y = 2v, 2v+1``, so its centre is at full-resolution
``(2u + 0.5, 2v + 0.5)``.  The binned image is cut into boxes of about
``box_px`` full-resolution pixels; in each box a subsample of ~256 sums of 2x2
binned pixels (a quarter of the box's pixels, as precise as ~1000 single ones;
boxes of fewer than 64 x 64 binned pixels: every binned pixel, or every
``step``-th) is sorted once and the median and IQR-based sigma are iterated
with 3-sigma clipping (stars and hot pixels fall in the upper tail): the median
is the background.  The noise is the IQR sigma of ~1000 differences of
horizontally adjacent binned pixels divided by sqrt(2), so a sky gradient
inside a box does not inflate it; the differences being symmetric about 0,
half their IQR is taken as the median of their absolute values (one
``np.partition``, as precise).  Empty or
invalid boxes are filled from their nearest valid neighbour, the mesh is
median-filtered over 3x3 boxes (so a bright star cannot bias a box; the
border is padded by point reflection so a sloping sky stays unbiased) and
interpolated bilinearly between box centres (extended linearly over the
outer half boxes).  Because bilinear interpolation is separable, the full map is two
small matrix products, and a stamp's background is ``Wy @ mesh @ Wx.T``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .scratch import scratch
from .stats import median, unique

__all__ = ["BackgroundMesh", "BilinearRows", "FullResolutionGrid", "bilinear_map", "bin2x2", "bin2x2_checked", "estimate_background",
           "interpolation_matrix"]

_IQR_TO_SIGMA = 1.0 / 1.3489795
_MIN_SAMPLES = 16


#: Binned rows summed per block in :func:`bin2x2` (the row sums of a block stay in the CPU cache).
_BIN_BLOCK_ROWS = 32


def bin2x2(image: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
    """Sum 2x2 pixel blocks (float32); an odd last row/column is dropped.

    Binned pixel ``[v, u]`` = ``image[2v:2v+2, 2u:2u+2].sum()``: pairs of rows first (contiguous),
    then pairs of columns, by blocks of rows, so the intermediate row sums are one small buffer and
    not a half-frame array (a fresh array of tens of MB costs more in page faults than its sums).
    ``out``: a float32 array of the binned shape to fill (default: a new one).
    """
    return bin2x2_checked(image, out)[0]


def bin2x2_checked(image: np.ndarray, out: np.ndarray | None = None) -> tuple[np.ndarray, bool]:
    """:func:`bin2x2` and whether every binned pixel is finite, each block looked at while it is in
    the CPU cache (a separate ``np.isfinite(binned).all()`` reads the binned image once more)."""
    h2, w2 = image.shape[0] // 2, image.shape[1] // 2
    if h2 == 0 or w2 == 0:
        raise ValueError(f"image of shape {image.shape} is too small to bin 2x2")
    if out is None:
        out = np.empty((h2, w2), dtype=np.float32)
    rows = np.empty((min(_BIN_BLOCK_ROWS, h2), image.shape[1]), dtype=np.float32)
    finite = True
    integer = np.issubdtype(image.dtype, np.integer)  # their sums are finite: no test
    for v0 in range(0, h2, _BIN_BLOCK_ROWS):
        v1 = min(v0 + _BIN_BLOCK_ROWS, h2)
        r = rows[: v1 - v0]
        np.add(image[2 * v0 : 2 * v1 : 2], image[2 * v0 + 1 : 2 * v1 : 2], out=r, dtype=np.float32)
        np.add(r[:, 0 : 2 * w2 : 2], r[:, 1 : 2 * w2 : 2], out=out[v0:v1])
        finite = finite and (integer or bool(np.isfinite(out[v0:v1]).all()))
    return out, finite


def interpolation_matrix(coord: np.ndarray, centres: np.ndarray) -> np.ndarray:
    """Linear-interpolation weights (len(coord), len(centres)).

    ``values_at_coord = W @ values_at_centres``; beyond the outer centres
    (the outer half boxes) the end segments are extended linearly, so a sky
    gradient is followed up to the frame border.
    """
    coord = np.asarray(coord, dtype=float)
    n = len(centres)
    if n == 1:
        return np.ones((coord.size, 1))
    i0, f = _interpolation_weights(coord, centres)
    w = np.zeros((coord.size, n))
    rows = np.arange(coord.size)
    w[rows, i0] = 1.0 - f
    w[rows, i0 + 1] += f
    return w


def _interpolation_weights(coord: np.ndarray, centres: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The two non-zero weights of each row of :func:`interpolation_matrix`: ``1 - f`` at ``i0``
    and ``f`` at ``i0 + 1`` (for a single centre: ``i0 = 0``, ``f = 0``, and ``i0 + 1`` is clipped)."""
    coord, centres = np.asarray(coord, dtype=float), np.asarray(centres, dtype=float)
    n = len(centres)
    if n == 1:
        return np.zeros(coord.size, dtype=int), np.zeros(coord.size)
    t = np.interp(coord, centres, np.arange(n, dtype=float))
    lo, hi = coord < centres[0], coord > centres[-1]
    t[lo] = (coord[lo] - centres[0]) / (centres[1] - centres[0])
    t[hi] = n - 1 + (coord[hi] - centres[-1]) / (centres[-1] - centres[-2])
    i0 = np.clip(np.floor(t).astype(int), 0, n - 2)
    return i0, t - i0


def bilinear_map(mesh: np.ndarray, coord_v: np.ndarray, centres_v: np.ndarray, coord_u: np.ndarray,
                 centres_u: np.ndarray) -> np.ndarray:
    """``interpolation_matrix(coord_v, centres_v) @ mesh @ interpolation_matrix(coord_u, centres_u).T``
    without the matrix products: two weighted gathers per axis.

    For maps of the whole frame the products would be large enough for BLAS to spread them over
    threads, which costs more than it saves (and competes with the frames detected in parallel).
    """
    rows = BilinearRows.of(mesh, coord_v, centres_v, coord_u, centres_u)
    return rows.slab(0, rows.rows.shape[0])


@dataclass(frozen=True)
class BilinearRows:
    """:func:`bilinear_map` made by slabs of its rows (``slab(v0, v1)`` is ``bilinear_map(...)[v0:v1]``,
    the same float64 operations): a map as large as the frame is never held (nor its page faults paid).

    Attributes
    ----------
    rows : numpy.ndarray
        (len(coord_v), nx) the mesh interpolated along the first axis.
    ix, ix1, w0, w1 : numpy.ndarray
        The two mesh columns of each ``coord_u`` and their weights.
    """

    rows: np.ndarray
    ix: _Columns
    ix1: _Columns
    w0: np.ndarray
    w1: np.ndarray

    @classmethod
    def of(cls, mesh, coord_v, centres_v, coord_u, centres_u) -> BilinearRows:
        m = np.asarray(mesh, dtype=float)
        iy, iy1, wy0, wy1, used, ix, ix1, w0, w1 = _bilinear_geometry(coord_v, centres_v, coord_u, centres_u, m.shape)
        if used is not None:
            m = m[:, used]
        return cls(m[iy] * wy0 + m[iy1] * wy1, ix, ix1, w0, w1)

    def slab(self, v0: int, v1: int) -> np.ndarray:
        """Rows ``v0:v1`` of the map (float64)."""
        r = self.rows[v0:v1]
        out = self.ix.gather(r)  # fresh arrays (the gathers): the products and the sum made in place
        out *= self.w0
        right = self.ix1.gather(r)
        right *= self.w1
        out += right
        return out


#: :func:`_bilinear_geometry` of the coordinates, centres and mesh shapes seen last.
_GEOMETRY: dict[bytes, tuple] = {}


def _bilinear_geometry(coord_v, centres_v, coord_u, centres_u, shape: tuple[int, int]) -> tuple:
    """What :meth:`BilinearRows.of` needs besides the mesh values, kept for the next frame (the same for
    every frame of a size; ~50 small numpy calls a frame): the mesh rows ``iy``, ``iy1`` of each
    ``coord_v`` and their weights ``wy0``, ``wy1`` (columns), the mesh columns ``used`` (None: all;
    where few coordinates need few, the map of the frame's outer columns), and the two columns
    (:class:`_Columns`, indices into the used ones) of each ``coord_u`` and their weights."""
    arrays = [np.asarray(a, dtype=float) for a in (coord_v, centres_v, coord_u, centres_u)]
    key = b"|".join([b"%d %d" % tuple(shape)] + [b"%d:" % a.size + a.tobytes() for a in arrays])
    got = _GEOMETRY.get(key)
    if got is not None:
        return got
    iy, fy = _interpolation_weights(arrays[0], arrays[1])
    ix, fx = _interpolation_weights(arrays[2], arrays[3])
    iy1, ix1 = np.minimum(iy + 1, shape[0] - 1), np.minimum(ix + 1, shape[1] - 1)
    used = None
    if ix.size < shape[1]:  # a few columns (the frame's outer ones): only the mesh columns they use
        used = unique(np.concatenate([ix, ix1]))
        ix, ix1 = np.searchsorted(used, ix), np.searchsorted(used, ix1)
    got = (iy, iy1, (1.0 - fy)[:, None], fy[:, None], used, _Columns.of(ix), _Columns.of(ix1), 1.0 - fx, fx)
    for a in got:
        for arr in (a.idx, a.counts) if isinstance(a, _Columns) else (a,):
            if isinstance(arr, np.ndarray):
                arr.flags.writeable = False
    if len(_GEOMETRY) >= 32:
        _GEOMETRY.clear()
    _GEOMETRY[key] = got
    return got


@dataclass(frozen=True)
class _Columns:
    """Column indices ``idx`` to gather (``r[:, idx]``); when they do not decrease (the columns of
    increasing coordinates) as a ``np.repeat`` of the columns ``first:first + len(counts)``, ~2x
    faster than the fancy gather."""

    idx: np.ndarray
    first: int
    counts: np.ndarray | None

    @classmethod
    def of(cls, idx: np.ndarray) -> _Columns:
        if idx.size == 0 or np.any(idx[1:] < idx[:-1]):
            return cls(idx, 0, None)
        return cls(idx, int(idx[0]), np.bincount(idx - idx[0]))

    def gather(self, r: np.ndarray) -> np.ndarray:
        if self.counts is None:
            return r[:, self.idx]
        return np.repeat(r[:, self.first : self.first + self.counts.size], self.counts, axis=1)


@dataclass(frozen=True)
class BackgroundMesh:
    """Background and noise on a mesh of boxes of the 2x2-binned image.

    Attributes
    ----------
    level_binned : numpy.ndarray
        (ny, nx) background of a binned pixel (sum of 4 pixels), ADU.
    sigma_binned : numpy.ndarray
        (ny, nx) noise (rms) of a binned pixel, ADU.
    centres_u, centres_v : numpy.ndarray
        Box centres in binned pixel coordinates (x and y).
    shape_binned : tuple
        Shape of the binned image.
    """

    level_binned: np.ndarray
    sigma_binned: np.ndarray
    centres_u: np.ndarray
    centres_v: np.ndarray
    shape_binned: tuple[int, int]

    # -- binned resolution ---------------------------------------------------
    def map_binned(self, mesh: np.ndarray) -> np.ndarray:
        """Interpolate a mesh-shaped array to the whole binned image (float32)."""
        hb, wb = self.shape_binned
        return bilinear_map(mesh, np.arange(hb), self.centres_v, np.arange(wb), self.centres_u).astype(np.float32)

    # -- full resolution -----------------------------------------------------
    def _weights_full(self, x_px: np.ndarray, y_px: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        wx = interpolation_matrix((np.asarray(x_px, float) - 0.5) / 2.0, self.centres_u)
        wy = interpolation_matrix((np.asarray(y_px, float) - 0.5) / 2.0, self.centres_v)
        return wx, wy

    def level_grid(self, x_px: np.ndarray, y_px: np.ndarray) -> np.ndarray:
        """Per-pixel background (ADU) on the grid ``y_px`` x ``x_px`` (full resolution)."""
        wx, wy = self._weights_full(x_px, y_px)
        return (wy @ self.level_binned @ wx.T) * 0.25

    def sigma_grid(self, x_px: np.ndarray, y_px: np.ndarray) -> np.ndarray:
        """Per-pixel noise (ADU rms) on a grid, white-noise scaling of the binned noise."""
        wx, wy = self._weights_full(x_px, y_px)
        return (wy @ self.sigma_binned @ wx.T) * 0.5

    def sigma_at(self, x_px: np.ndarray, y_px: np.ndarray) -> np.ndarray:
        """Per-pixel noise (ADU rms) at points ``(x_px[i], y_px[i])``."""
        wx, wy = self._weights_full(x_px, y_px)
        return np.einsum("ij,jk,ik->i", wy, self.sigma_binned, wx) * 0.5

    def full_resolution(self, height_px: int, width_px: int) -> "FullResolutionGrid":
        """Precomputed interpolation onto the full-resolution pixel grid."""
        wx = _full_resolution_weights(int(width_px), self.centres_u)
        wy = _full_resolution_weights(int(height_px), self.centres_v)
        return FullResolutionGrid(self.level_binned * 0.25, self.sigma_binned * 0.5, wx, wy)

    @property
    def level_adu(self) -> float:
        """Median per-pixel background over the mesh, ADU."""
        return float(median(self.level_binned) * 0.25)

    @property
    def noise_adu(self) -> float:
        """Median per-pixel noise over the mesh, ADU rms."""
        return float(median(self.sigma_binned) * 0.5)


#: :func:`_full_resolution_weights` of the frame sizes seen last.
_FULL_WEIGHTS: dict[bytes, np.ndarray] = {}


def _full_resolution_weights(n_px: int, centres: np.ndarray) -> np.ndarray:
    """``interpolation_matrix`` of the ``n_px`` full-resolution pixel centres on the mesh ``centres``
    (binned coordinates), read-only and kept: the same for every frame of a size, and two fresh
    (4096, 32) matrices cost ~2 ms a frame, most of it page faults."""
    centres = np.asarray(centres, dtype=float)
    key = b"%d|" % n_px + centres.tobytes()
    w = _FULL_WEIGHTS.get(key)
    if w is None:
        if len(_FULL_WEIGHTS) >= 8:
            _FULL_WEIGHTS.clear()
        w = _FULL_WEIGHTS[key] = interpolation_matrix((np.arange(n_px) - 0.5) / 2.0, centres)
        w.flags.writeable = False
    return w


@dataclass(frozen=True)
class FullResolutionGrid:
    """Per-pixel background and noise of a full-resolution frame, on demand.

    ``wx`` (width, nx) and ``wy`` (height, ny) are the bilinear weights of
    each column / row on the mesh; a stamp ``[y0:y1, x0:x1]`` costs two small
    matrix products.
    """

    level_px: np.ndarray
    sigma_px: np.ndarray
    wx: np.ndarray
    wy: np.ndarray

    def level(self, y0: int, y1: int, x0: int, x1: int) -> np.ndarray:
        """Background (ADU) of the stamp ``[y0:y1, x0:x1]``."""
        return self.wy[y0:y1] @ self.level_px @ self.wx[x0:x1].T

    def sigma_point(self, x_px: float, y_px: float) -> float:
        """Noise (ADU rms) at a pixel (nearest row/column weights)."""
        iy = min(max(int(y_px + 0.5), 0), self.wy.shape[0] - 1)
        ix = min(max(int(x_px + 0.5), 0), self.wx.shape[0] - 1)
        return float(self.wy[iy] @ self.sigma_px @ self.wx[ix])

    def levels(self, rows: np.ndarray, cols: np.ndarray) -> np.ndarray:
        """Background (ADU) of many stamps at once, (K, h, w): stamp ``k`` the rows ``rows[k]`` (K, h)
        and columns ``cols[k]`` (K, w) of the frame; :meth:`level`'s two products, stacked."""
        return (self.wy[rows] @ self.level_px) @ self.wx[cols].transpose(0, 2, 1)

    def sigma_at(self, x_px: np.ndarray, y_px: np.ndarray) -> np.ndarray:
        """:meth:`sigma_point` of many pixels (x_px, y_px >= 0) at once: its products, stacked."""
        iy = np.minimum((np.asarray(y_px, float) + 0.5).astype(np.int64), self.wy.shape[0] - 1)
        ix = np.minimum((np.asarray(x_px, float) + 0.5).astype(np.int64), self.wx.shape[0] - 1)
        return ((self.wy[iy][:, None, :] @ self.sigma_px) @ self.wx[ix][:, :, None])[:, 0, 0]

    def level_points(self, x_px: np.ndarray, y_px: np.ndarray) -> np.ndarray:
        """Background at integer pixels ``(x_px[i], y_px[i])``."""
        return np.einsum("ij,jk,ik->i", self.wy[y_px], self.level_px, self.wx[x_px])

    def sigma_points(self, x_px: np.ndarray, y_px: np.ndarray) -> np.ndarray:
        """Noise at integer pixels ``(x_px[i], y_px[i])``."""
        return np.einsum("ij,jk,ik->i", self.wy[y_px], self.sigma_px, self.wx[x_px])


def _row_search(s: np.ndarray, n_valid: np.ndarray, values: np.ndarray, right: bool,
                rows: np.ndarray | None = None) -> np.ndarray:
    """Vectorised per-row ``searchsorted`` on the first ``n_valid`` entries of sorted rows (``rows``:
    of these rows of ``s`` only, ``n_valid`` and ``values`` being theirs).

    Binary lifting: each row's count grows by the powers of two, largest first, while the entry
    below the new count still passes the comparison; a handful of numpy calls per step on one
    value per row (the gathers from the flat sorted array).
    """
    nrow, ncol = s.shape
    if rows is None:
        rows = np.arange(nrow, dtype=np.int64)
    if ncol == 0:
        return np.zeros(rows.size, dtype=np.int64)
    flat = s.reshape(-1)
    last = rows.astype(np.int64) * ncol - 1  # + count: the row's entry count - 1
    n = np.asarray(n_valid).astype(np.int64)
    t = np.asarray(values)
    pos = np.zeros(rows.size, dtype=np.int64)
    step = 1 << max(ncol.bit_length() - 1, 0)
    while step:
        cand = pos + step
        ok = cand <= n
        v = flat[last + np.minimum(cand, ncol)]
        ok &= (v <= t) if right else (v < t)
        pos += step * ok
        step >>= 1
    return pos


def _clipped_stats(samples: np.ndarray, n_iter: int = 5, clip_sigma: float = 3.0) -> tuple[np.ndarray, np.ndarray]:
    """Row-wise clipped median and sigma of ``samples`` (rows = boxes); NaN-aware.

    Each row is sorted once; the clipped set is then an index range, so the
    iterations only move two indices per row (binary search).
    """
    s = np.sort(samples, axis=1)  # NaN sorts to the end
    nrow, ncol = s.shape
    rows = np.arange(nrow)
    n_fin = np.count_nonzero(np.isfinite(s), axis=1).astype(np.int64)
    lo = np.zeros(nrow, dtype=np.int64)
    hi = n_fin.copy()

    def stats(lo, hi, rows=rows):
        n = np.maximum(hi - lo, 1)
        med = s[rows, np.minimum(lo + n // 2, ncol - 1)].astype(float)
        q1 = s[rows, np.minimum(lo + n // 4, ncol - 1)]
        q3 = s[rows, np.minimum(lo + (3 * n) // 4, ncol - 1)]
        return med, ((q3 - q1) * _IQR_TO_SIGMA).astype(float)

    # a row whose clipped range did not move keeps it (its next statistics are the same): only the
    # rows still moving are iterated (after two rounds, ~1 % of a frame's boxes)
    # both ends in one search: ``v <= t`` is ``v < nextafter(t, inf)`` (no float64 lies between; the
    # searched entries are finite or -inf)
    act = rows
    for _ in range(n_iter):
        med, sig = stats(lo[act], hi[act], act)
        ends = np.concatenate([med - clip_sigma * sig, np.nextafter(med + clip_sigma * sig, np.inf)])
        both = _row_search(s, np.tile(n_fin[act], 2), ends, right=False, rows=np.tile(act, 2))
        new_lo, new_hi = both[: act.size], both[act.size :]
        moved = (new_lo != lo[act]) | (new_hi != hi[act])
        if not moved.any():
            break
        lo[act], hi[act] = new_lo, new_hi
        act = act[moved]
    med, sig = stats(lo, hi)
    n = hi - lo
    # quantised, almost noise-free data: IQR can be 0; fall back to the clipped rms
    zero = (sig <= 0) & (n >= _MIN_SAMPLES)
    for r in np.flatnonzero(zero):
        sig[r] = s[r, lo[r] : hi[r]].astype(float).std()
    bad = n < _MIN_SAMPLES
    med[bad] = np.nan
    sig[bad] = np.nan
    return med, sig


def _diff_sigma(diffs: np.ndarray, signed=None) -> np.ndarray:
    """Per-row noise from pixel differences: IQR sigma / sqrt(2) (no clipping needed:
    the differences are centred on 0 and stars are a small tail on both sides).  ``signed``: where
    given, ``diffs`` is the caller's to overwrite (no copy), and ``signed()`` makes them again for
    the rare rows of zero IQR (and for non-finite differences)."""
    n = diffs.shape[1]
    if n < _MIN_SAMPLES or diffs.size == 0:  # (every row NaN, as the clipped statistics would give)
        return np.full(diffs.shape[0], np.nan)
    # the differences are symmetric about 0: half their IQR is the median of |d|, which is as precise
    # (the same asymptotic variance) and one quantile: a partition, ~4x faster than the sort of both
    k = n // 2
    a = np.abs(diffs, out=diffs) if signed is not None else np.abs(diffs)
    a.partition(k, axis=1)  # in place: np.partition would copy the 4 MB of a 4096 x 4096 frame's
    # a NaN or infinity is partitioned above the k-th: the upper part's maximum tells (not a pass over all)
    if not np.isfinite(a[:, k:].max()):
        _, sig = _clipped_stats(diffs if signed is None else signed())
        return sig / np.sqrt(2.0)
    med_abs = a[:, k]
    sig = med_abs.astype(float) * (2.0 * _IQR_TO_SIGMA / np.sqrt(2.0))
    zero = sig <= 0
    if zero.any():  # quantised, nearly noise-free data
        again = diffs if signed is None else signed()
        sig[zero] = again[zero].astype(float).std(axis=1) / np.sqrt(2.0)
    return sig


def _median_filter_plane_safe(mesh: np.ndarray, size: int) -> np.ndarray:
    """Median filter whose border padding extends the mesh linearly (point reflection),
    so a sloping sky is not pulled down (or up) in the border boxes."""
    r = size // 2
    p = mesh
    for axis in (0, 1):
        n = p.shape[axis]
        if n >= 2:
            first = np.take(p, [0], axis=axis)
            last = np.take(p, [n - 1], axis=axis)
            k = min(r, n - 1)
            head = 2 * first - np.flip(np.take(p, np.arange(1, k + 1), axis=axis), axis=axis)
            tail = 2 * last - np.flip(np.take(p, np.arange(n - 1 - k, n - 1), axis=axis), axis=axis)
            if k < r:  # mesh shorter than the filter: repeat the outermost extension
                head = np.concatenate([np.repeat(np.take(head, [0], axis=axis), r - k, axis=axis), head], axis=axis)
                tail = np.concatenate([tail, np.repeat(np.take(tail, [-1], axis=axis), r - k, axis=axis)], axis=axis)
        else:
            head = np.repeat(p, r, axis=axis)
            tail = np.repeat(p, r, axis=axis)
        p = np.concatenate([head, p, tail], axis=axis)
    return _median_window(p, size)[r : r + mesh.shape[0], r : r + mesh.shape[1]]


def _median_window(p: np.ndarray, size: int) -> np.ndarray:
    """``scipy.ndimage.median_filter(p, size=size, mode="nearest")`` for a small finite mesh: the
    median of the ``size`` x ``size`` shifted copies (edges replicated), element by element; for an
    odd ``size`` it is one of the values, as the rank filter's."""
    if size % 2 == 0 or not np.isfinite(p).all():
        from scipy import ndimage

        return ndimage.median_filter(p, size=size, mode="nearest")
    r = size // 2
    q = np.pad(p, r, mode="edge")
    h, w = p.shape
    shifted = [q[dy : dy + h, dx : dx + w] for dy in range(size) for dx in range(size)]
    if size == 3:
        return _median9(shifted)
    return median(np.stack(shifted), axis=0)


#: The exchanges of a median-of-9 network (Paeth; Devillard's ``opt_med9``): element 4 ends as the median.
_MEDIAN9 = ((1, 2), (4, 5), (7, 8), (0, 1), (3, 4), (6, 7), (1, 2), (4, 5), (7, 8), (0, 3), (5, 8), (4, 7),
            (3, 6), (1, 4), (2, 5), (4, 7), (4, 2), (6, 4), (4, 2))


def _median9(values: list[np.ndarray]) -> np.ndarray:
    """Element-wise median of 9 finite arrays: min / max exchanges (one of the values, as the
    partition of ``np.median`` gives; ~3x faster on a 32 x 32 mesh: 56 against 170 us)."""
    p = list(values)
    for i, j in _MEDIAN9:
        p[i], p[j] = np.minimum(p[i], p[j]), np.maximum(p[i], p[j])
    return p[4]


def _fill_nearest(mesh: np.ndarray) -> np.ndarray:
    bad = ~np.isfinite(mesh)
    if not bad.any():
        return mesh
    from scipy import ndimage  # only when boxes are empty or invalid

    idx = ndimage.distance_transform_edt(bad, return_distances=False, return_indices=True)
    return mesh[tuple(idx)]


def _level_samples(view: np.ndarray, step: int) -> tuple[np.ndarray, float]:
    """(boxes, samples) of the level statistics of ``view`` (ny, bh, nx, bw) and the binned pixels'
    share of a sample (1 or 0.25): every ``step``-th binned pixel of the box along each axis, or,
    where ``step`` >= 2 (and the image is float32), the 2x2 sums of binned pixels starting every
    ``2 * step``-th pixel.

    The sums give a quarter of the samples (~256 a box: a quarter of the sort) with half the noise
    each, so the median is as precise, and a star's light is clipped at half the noise.
    """
    ny, bh, nx, bw = view.shape
    if step < 2 or view.dtype != np.float32:
        return view[:, ::step, :, ::step].transpose(0, 2, 1, 3).reshape(ny * nx, -1), 1.0
    s2 = 2 * step
    kh, kw = (bh - 2) // s2 + 1, (bw - 2) // s2 + 1  # sums per box along each axis (each pair inside the box)
    out = scratch("background_level", (ny, nx, kh, kw))  # summed straight into the (box, sample) layout

    def part(r: int, c: int) -> np.ndarray:
        return view[:, r : (kh - 1) * s2 + r + 1 : s2, :, c : (kw - 1) * s2 + c + 1 : s2].transpose(0, 2, 1, 3)

    np.add(part(0, 0), part(0, 1), out=out)
    out += part(1, 0)
    out += part(1, 1)
    return out.reshape(ny * nx, -1), 0.25


def estimate_background(binned: np.ndarray, box_px: int = 128, filter_size: int = 3) -> BackgroundMesh:
    """Background and noise mesh of a 2x2-binned image.

    Parameters
    ----------
    binned : numpy.ndarray
        Output of :func:`bin2x2` (NaN allowed: ignored).
    box_px : int
        Box size in full-resolution pixels (the binned box is ``box_px // 2``);
        the box count per axis is rounded so boxes tile the image.
    filter_size : int
        Median-filter size over the mesh (boxes).

    Returns
    -------
    BackgroundMesh

    Raises
    ------
    ValueError
        ``box_px`` < 8, or no box has enough finite pixels.
    """
    if box_px < 8:
        raise ValueError(f"box_px must be >= 8, got {box_px!r}")
    hb, wb = binned.shape
    box_b = box_px // 2
    ny, nx = max(1, int(round(hb / box_b))), max(1, int(round(wb / box_b)))
    bh, bw = hb // ny, wb // nx
    step = max(1, int(np.sqrt(bh * bw / 1024.0)))
    view = binned[: ny * bh, : nx * bw].reshape(ny, bh, nx, bw)
    samples, per_sample = _level_samples(view, step)
    med, _ = _clipped_stats(samples)
    med = med * per_sample
    # noise from differences of horizontally adjacent pixels: blind to gradients
    if bw >= 2:
        last = bw - 1 - (bw - 1) % step if bw - 1 >= step else bw - 1
        left = view[:, ::step, :, 0:last:step].transpose(0, 2, 1, 3)
        right = view[:, ::step, :, 1 : last + 1 : step].transpose(0, 2, 1, 3)
        # subtracted straight into the (box, sample) layout: one pass, no intermediate array
        def signed():
            dtype = np.result_type(left, right)
            # a reused buffer: a fresh one of several MB costs more in page faults than the pass (.scratch)
            buf = scratch("background_diffs", left.shape) if dtype == np.float32 else np.empty(left.shape, dtype)
            return np.subtract(left, right, out=buf).reshape(ny * nx, -1)

        sig = _diff_sigma(signed(), signed)
    else:
        _, sig = _clipped_stats(samples)
    if not np.isfinite(med).any():
        raise ValueError("no background box has enough finite pixels")
    level = _fill_nearest(med.reshape(ny, nx))
    sigma = _fill_nearest(sig.reshape(ny, nx))
    if filter_size > 1 and (ny > 1 or nx > 1):
        level = _median_filter_plane_safe(level, filter_size)
        sigma = _median_filter_plane_safe(sigma, filter_size)
    centres_v = np.arange(ny) * bh + (bh - 1) / 2.0
    centres_u = np.arange(nx) * bw + (bw - 1) / 2.0
    return BackgroundMesh(level, sigma, centres_u, centres_v, (hb, wb))
