"""Segmentation: threshold the smoothed binned image, label regions, find peaks.

Pixel convention: 0-based, (0, 0) is the centre of the first pixel, x = column,
y = row (``img[y, x]``).  Binned pixel (u, v) holds full-resolution pixels
x = 2u, 2u+1 and y = 2v, 2v+1.

Detection runs on the 2x2-binned image smoothed with the 3x3 binomial kernel
``[1, 2, 1] x [1, 2, 1] / 16`` (together close to a matched filter for a PSF of
sigma ~1.5-2 px), against a threshold of ``threshold_sigma`` times the noise of
that smoothed image, which is ``0.375 * sigma_binned`` for white noise (the
smoothing and the comparison in one pass by blocks of rows, the smoothed image
not kept, and for a frame its last sums made only beside the pixels that can
pass: :func:`smooth_and_threshold`).  Each connected region (8-connectivity:
:func:`connected_labels` on the sparse graph of the pixels above threshold,
``scipy.ndimage.label`` for crowded frames) is then examined at
full resolution on a small stamp: local maxima of the lightly smoothed
(same binomial kernel) background-subtracted stamp are peaks; a fainter peak
is kept as a separate star (deblending) only if the smoothed profile dips
between it and every brighter peak by more than ``dip_sigma`` noise and
``dip_fraction`` of its height, and it is ``min_separation_px`` away.
Regions of at most 9 binned pixels (faint stars, hot pixels) cannot hold two
resolved stars: their single peak is the brightest raw pixel.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .background import BackgroundMesh, BilinearRows, FullResolutionGrid, bilinear_map
from .scratch import scratch
from .stats import unique

__all__ = ["SMOOTH_NOISE_FACTOR", "Candidates", "PeakSearch", "Region", "find_candidates", "label_regions", "smooth121", "trail_filter",
           "trail_noise_factor", "trail_regions"]

#: rms of the normalised 3x3 binomial kernel: noise(smoothed) / noise(input) for white noise.
SMOOTH_NOISE_FACTOR = 0.375
_EIGHT = np.ones((3, 3), dtype=bool)
#: Blocks (binned px) sharing one threshold value (the mesh boxes are ~64 binned px).
THRESHOLD_BLOCK = 4
#: Regions of at most this many binned pixels hold one peak (no deblending search).
_SMALL_AREA = 9


#: Rows smoothed per block in :func:`smooth121` (a block's pair sums stay near the CPU, in L2/L3; 64
#: rows of a 2048-wide binned frame: ~11.4 ms against 13.5 ms for 32 rows and 12.9 ms for 96, the
#: numpy calls per block weighing against the cache).
_SMOOTH_BLOCK_ROWS = 64


def smooth121(a: np.ndarray, normalise: bool = True, work=None) -> np.ndarray:
    """3x3 binomial smoothing ([1,2,1] along each axis), edges replicated.

    Done as two pair sums per axis ([1,1] * [1,1] = [1,2,1]), by blocks of rows: the pair sums of
    a block are two small buffers that stay in the CPU cache, each output pixel the same float32
    sums as a pass over the whole image would give.  With ``normalise=False`` the result is 16 times
    the normalised one (saves a pass over large images).  ``work``: a callable ``(name, shape) ->
    float32 array`` giving the result array to fill, such as :func:`.scratch.scratch`; default: a
    new array.
    """
    a = np.asarray(a, dtype=np.float32)
    h, w = a.shape
    if h < 2 or w < 2:
        return a.copy()
    v = np.empty((h, w), dtype=np.float32) if work is None else work("smooth121_v", (h, w))
    n = min(_SMOOTH_BLOCK_ROWS, h)
    t_buf = np.empty((n + 1, w), dtype=np.float32)
    u_buf = np.empty((n, w + 1), dtype=np.float32)
    for r0 in range(0, h, n):
        r1 = min(r0 + n, h)
        _smooth_block(a, r0, r1, t_buf[: r1 - r0 + 1], u_buf[: r1 - r0], v[r0:r1])
    if normalise:
        v *= np.float32(1.0 / 16.0)
    return v


def _smooth_block(a: np.ndarray, r0: int, r1: int, t: np.ndarray, u: np.ndarray, out: np.ndarray) -> None:
    """Rows ``r0:r1`` of the unnormalised [1,2,1] x [1,2,1] smoothing of ``a`` into ``out``; ``t``
    (r1 - r0 + 1, w) and ``u`` (r1 - r0, w + 1) are the vertical and horizontal pair sums."""
    _smooth_vertical(a, r0, r1, t, out)
    _smooth_horizontal(out, u)


def _smooth_vertical(a: np.ndarray, r0: int, r1: int, t: np.ndarray, out: np.ndarray) -> None:
    """Rows ``r0:r1`` of the vertical [1,2,1] pass of :func:`_smooth_block` into ``out`` (``t``: its pair sums)."""
    h = a.shape[0]
    # t[k - r0] = a[k - 1] + a[k], the edge rows doubled (t[0] = 2 a[0], t[h] = 2 a[h - 1])
    k0, k1 = max(r0, 1), min(r1, h - 1)
    np.add(a[k0 - 1 : k1], a[k0 : k1 + 1], out=t[k0 - r0 : k1 - r0 + 1])
    if r0 == 0:
        np.multiply(a[0], 2.0, out=t[0])
    if r1 == h:
        np.multiply(a[h - 1], 2.0, out=t[h - r0])
    np.add(t[:-1], t[1:], out=out)


def _smooth_horizontal(out: np.ndarray, u: np.ndarray) -> None:
    """The horizontal [1,2,1] pass of :func:`_smooth_block`, in place on ``out`` (``u``: its pair sums)."""
    if not (out.flags.c_contiguous and u.flags.c_contiguous):
        np.add(out[:, :-1], out[:, 1:], out=u[:, 1:-1])
        np.multiply(out[:, 0], 2.0, out=u[:, 0])
        np.multiply(out[:, -1], 2.0, out=u[:, -1])
        np.add(u[:, :-1], u[:, 1:], out=out)
        return
    _finish_horizontal(out, *_horizontal_pairs(out, u))


def _horizontal_pairs(out: np.ndarray, u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The horizontal pair sums of the rows ``out`` (C-contiguous), in the storage of ``u``
    (C-contiguous, one column wider): ``(pairs, last)``, ``pairs[:, x] = out[:, x - 1] + out[:, x]``
    (``2 out[:, 0]`` at ``x = 0``) and ``last = 2 out[:, -1]`` (the pair past the last column).

    Shifted sums over the flattened rows (the row ends fixed after): numpy adds a 2-D slice such as
    ``out[:, 1:]`` ~3x slower than a 1-D one.
    """
    rows, w = out.shape
    store = u.reshape(-1)
    pairs, last = store[: rows * w].reshape(rows, w), store[rows * w : rows * w + rows]
    flat = out.reshape(-1)
    np.add(flat[:-1], flat[1:], out=pairs.reshape(-1)[1:])
    np.multiply(out[:, 0], 2.0, out=pairs[:, 0])
    np.multiply(out[:, -1], 2.0, out=last)
    return pairs, last


def _finish_horizontal(out: np.ndarray, pairs: np.ndarray, last: np.ndarray) -> None:
    """``out[:, x] = pairs[:, x] + pairs[:, x + 1]`` (``+ last`` for the last column), in place."""
    flat = pairs.reshape(-1)
    np.add(flat[:-1], flat[1:], out=out.reshape(-1)[:-1])
    np.add(pairs[:, -1], last, out=out[:, -1])


@dataclass(frozen=True)
class Region:
    """A connected region of above-threshold binned pixels.

    Attributes
    ----------
    slices : (slice, slice)
        Bounding box in the binned image (rows, columns).
    mask : numpy.ndarray
        Boolean mask of the region inside the bounding box.
    """

    slices: tuple[slice, slice]
    mask: np.ndarray

    @property
    def area(self) -> int:
        return int(np.count_nonzero(self.mask))


def _trail_offsets(psf) -> np.ndarray:
    """Integer offsets (n, 2) (dx, dy) of the coarse (4x4-binned) grid spread along the trail, centred on 0."""
    length_c = 0.25 * psf.trail_px
    n = max(int(round(length_c)) + 1, 1)
    t = (np.arange(n) - 0.5 * (n - 1)) * (length_c / max(n - 1, 1))
    off = np.rint(np.column_stack([t * np.cos(psf.theta_rad), t * np.sin(psf.theta_rad)])).astype(int)
    return unique(off, axis=0)


def trail_filter(coarse: np.ndarray, psf) -> np.ndarray:
    """``coarse`` averaged along the PSF's trail (edges replicated): with the binomial smoothing
    and the 2x2 sums before it, the matched filter of a trail of ``psf.trail_px`` at
    ``psf.theta_rad``; a faint trailed star's light, spread along the trail, is summed."""
    off = _trail_offsets(psf)
    r = int(np.abs(off).max())
    if r == 0:
        return coarse
    h, w = coarse.shape
    p = np.pad(coarse, r, mode="edge")
    (dx0, dy0), rest = off[0], off[1:]
    out = p[r + dy0 : r + dy0 + h, r + dx0 : r + dx0 + w].copy()
    for dx, dy in rest:
        out += p[r + dy : r + dy + h, r + dx : r + dx + w]
    out *= np.float32(1.0 / len(off))
    return out


def trail_noise_factor(psf) -> float:
    """rms of the combined kernel (binomial, 2x2 sum, trail average) in binned pixels:
    noise(filtered) / noise(binned) for white noise."""
    off = 2 * _trail_offsets(psf)
    r = int(np.abs(off).max()) + 3
    k = np.zeros((2 * r + 1, 2 * r + 1))
    b = np.outer([1, 2, 1], [1, 2, 1]) / 16.0
    for dx, dy in off:
        for i in (0, 1):
            for j in (0, 1):
                y, x = r + dy + i, r + dx + j
                k[y - 1 : y + 2, x - 1 : x + 2] += b / len(off)
    return float(np.sqrt((k * k).sum()))


def trail_regions(smoothed16_binned: np.ndarray, mesh: BackgroundMesh, psf, threshold_sigma: float,
                  max_regions: int = 20000) -> list[Region]:
    """Regions of the trail-filtered image, in binned-pixel coordinates like :func:`label_regions`.

    The smoothed binned image is summed over 2x2 blocks (a trail of 20 px spans 5 of them) and
    averaged along the trail (:func:`trail_filter`), thresholded against the mesh scaled to that
    grid, and the regions are mapped back to the binned grid (each coarse pixel = 2x2 binned).
    """
    from .background import bin2x2

    hb, wb = smoothed16_binned.shape
    coarse = bin2x2(smoothed16_binned)
    mesh_c = BackgroundMesh(4.0 * mesh.level_binned, mesh.sigma_binned, (mesh.centres_u - 0.5) / 2.0,
                            (mesh.centres_v - 0.5) / 2.0, coarse.shape)
    regs = label_regions(trail_filter(coarse, psf), mesh_c, threshold_sigma, max_regions, trail_noise_factor(psf))
    out = []
    for reg in regs:
        sl_y = slice(2 * reg.slices[0].start, min(2 * reg.slices[0].stop, hb))
        sl_x = slice(2 * reg.slices[1].start, min(2 * reg.slices[1].stop, wb))
        m = np.repeat(np.repeat(reg.mask, 2, axis=0), 2, axis=1)[: sl_y.stop - sl_y.start, : sl_x.stop - sl_x.start]
        out.append(Region((sl_y, sl_x), m))
    return out


def label_regions(
    smoothed16_binned: np.ndarray,
    mesh: BackgroundMesh,
    threshold_sigma: float,
    max_regions: int = 20000,
    noise_factor: float = SMOOTH_NOISE_FACTOR,
    above: np.ndarray | None = None,
) -> list[Region]:
    """Connected regions (8-connectivity) of the smoothed binned image above threshold.

    ``smoothed16_binned`` is :func:`smooth121` with ``normalise=False`` (or a
    further filtered image, see :func:`trail_regions`, whose noise is
    ``noise_factor`` of the binned noise).  When few pixels are above threshold (the usual case) the regions
    are found as connected components of the sparse pixel-adjacency graph,
    otherwise with ``scipy.ndimage.label``.  At most ``max_regions`` (the
    largest) are returned.  ``above``: the sorted flat indices of the pixels above the threshold
    when they are known (:func:`smooth_and_threshold`); only the image's shape is used then.
    """
    hb, wb = smoothed16_binned.shape
    if above is None:
        thr_mesh = 16.0 * (mesh.level_binned + threshold_sigma * noise_factor * mesh.sigma_binned)
        idx = np.flatnonzero(_threshold_mask(smoothed16_binned, mesh, thr_mesh, 16.0 * threshold_sigma * noise_factor))
    else:
        idx = above
    if idx.size == 0:
        return []
    if idx.size > max(200000, (hb * wb) // 50):
        from scipy import ndimage  # only for crowded masks: its import (~40 ms) is not on the usual path

        mask = np.zeros(hb * wb, dtype=bool)
        mask[idx] = True
        mask = mask.reshape(hb, wb)

        labels, _ = ndimage.label(mask, structure=_EIGHT)
        regions = [Region(sl, labels[sl] == i + 1) for i, sl in enumerate(ndimage.find_objects(labels)) if sl is not None]
    else:
        regions = _sparse_regions(idx, hb, wb)
    if len(regions) > max_regions:
        areas = np.array([r.area for r in regions])
        keep = np.sort(np.argsort(-areas, kind="stable")[:max_regions])
        regions = [regions[i] for i in keep]
    return regions


def smooth_and_threshold(binned: np.ndarray, mesh: BackgroundMesh, threshold_sigma: float) -> np.ndarray:
    """The sorted flat indices of the pixels of :func:`smooth121` of the binned image
    (``normalise=False``) above the threshold of :func:`label_regions` (its ``above``).

    The smoothed image is not made where the image is made of whole threshold blocks: a frame's
    regions need only the indices, and the 16 MB of a 4096 x 4096 frame's smoothed image would be
    written and read again for nothing; the vertical pass and the horizontal pair sums are made by
    blocks of rows, the last sums only beside the pixels that could pass (:func:`_above_by_blocks`:
    the same indices as :func:`_threshold_mask` of the smoothed image).
    """
    binned = np.asarray(binned, dtype=np.float32)
    hb, wb = binned.shape
    b = THRESHOLD_BLOCK
    thr_mesh = 16.0 * (mesh.level_binned + threshold_sigma * SMOOTH_NOISE_FACTOR * mesh.sigma_binned)
    k16 = 16.0 * threshold_sigma * SMOOTH_NOISE_FACTOR
    if hb % b or wb % b or hb < 2 * b or wb < 2 * b:
        return np.flatnonzero(_threshold_mask(smooth121(binned, normalise=False), mesh, thr_mesh, k16))
    return _above_by_blocks(binned, _BorderThresholds.of(mesh, thr_mesh, k16, hb, wb))


@dataclass(frozen=True)
class _BorderThresholds:
    """The thresholds of :func:`_threshold_mask`: per block of ``THRESHOLD_BLOCK`` rows and columns
    (``block``: the (hb / b, wb / b) map, made by slabs of rows), and exact ones on the outer rows (``rows`` (2, wb)) and columns
    (``cols`` (hb, 2)), raised there (:func:`_border_extras`)."""

    block: BilinearRows
    rows: np.ndarray
    cols: np.ndarray

    @classmethod
    def of(cls, mesh: BackgroundMesh, thr_mesh: np.ndarray, k16: float, hb: int, wb: int) -> _BorderThresholds:
        b = THRESHOLD_BLOCK
        # made by slabs as the blocks of rows need them (the map of a 4096 x 4096 frame's blocks is 2 MB)
        block = BilinearRows.of(thr_mesh, np.arange(hb // b) * b + 0.5 * (b - 1), mesh.centres_v,
                                np.arange(wb // b) * b + 0.5 * (b - 1), mesh.centres_u)
        ends_y, ends_x = np.array([0, hb - 1]), np.array([0, wb - 1])
        rows = bilinear_map(thr_mesh, ends_y, mesh.centres_v, np.arange(wb), mesh.centres_u)  # (2, wb)
        cols = bilinear_map(thr_mesh, np.arange(hb), mesh.centres_v, ends_x, mesh.centres_u)  # (hb, 2)
        extra_rows, extra_cols = _border_extras(mesh, hb, wb, k16)
        return cls(block, rows + extra_rows, cols + extra_cols)

    def above(self, r0: int, r1: int, sm_rows: np.ndarray, block32: np.ndarray) -> np.ndarray:
        """Flat indices of the pixels of rows ``r0:r1`` (``sm_rows``, ``r0`` and ``r1`` multiples of the
        block) above their threshold (``block32``: the float32 block thresholds of these rows)."""
        return np.flatnonzero(self.mask(r0, r1, sm_rows, block32)) + r0 * sm_rows.shape[1]

    def mask(self, r0: int, r1: int, sm_rows: np.ndarray, block32: np.ndarray) -> np.ndarray:
        """The boolean mask (r1 - r0, wb) of :meth:`above`."""
        b = THRESHOLD_BLOCK
        hb, wb = self.cols.shape[0], sm_rows.shape[1]
        rep = np.repeat(block32, b, axis=1)[:, None, :]
        mask = np.greater(sm_rows.reshape((r1 - r0) // b, b, wb), rep).reshape(r1 - r0, wb)
        lo, hi = max(r0, 1), min(r1, hb - 1)  # the outer columns of the inner rows, then the outer rows
        mask[lo - r0 : hi - r0, [0, -1]] = sm_rows[lo - r0 : hi - r0][:, [0, -1]] > self.cols[lo:hi]
        if r0 == 0:
            mask[0] = sm_rows[0] > self.rows[0]
        if r1 == hb:
            mask[-1] = sm_rows[-1] > self.rows[1]
        return mask

    def block_map(self, hb: int, wb: int) -> np.ndarray:
        """The float32 thresholds of every block, (hb / b, wb / b), made by slabs of rows into a reused
        buffer (:meth:`above` casts the same float64 values); slabs of 32 rows: the float64
        temporaries of a 2048-wide binned frame stay below malloc's mmap threshold (larger ones
        page-fault: ~4 ms for the map at once, against ~0.8 ms)."""
        b = THRESHOLD_BLOCK
        out = scratch("threshold_blocks", (hb // b, wb // b))
        for i in range(0, hb // b, 32):
            out[i : i + 32] = self.block.slab(i, min(i + 32, hb // b))
        return out

    def lower_bounds(self, block32: np.ndarray, n: int) -> tuple[np.ndarray, np.ndarray]:
        """Per block of ``n`` rows (``n`` a multiple of the block) and block of columns, a float32 ``c``
        (nslab, wb / b) such that 2 ``c`` is at most the threshold of every pixel of these rows in
        the block of columns and the two beside it, and whether it is usable (finite, far from overflow)."""
        b = THRESHOLD_BLOCK
        hb, nbx = self.cols.shape[0], block32.shape[1]
        if hb % n:
            low = np.minimum.reduceat(block32, np.arange(0, hb // b, n // b), axis=0).astype(float)
            cols = np.minimum.reduceat(self.cols, np.arange(0, hb, n), axis=0)
        else:  # the same minima, faster
            low = block32.reshape(hb // n, n // b, nbx).min(axis=1).astype(float)
            cols = self.cols.reshape(hb // n, n, 2).min(axis=1)
        low[:, [0, -1]] = np.minimum(low[:, [0, -1]], cols)
        low[0] = np.minimum(low[0], self.rows[0].reshape(nbx, b).min(axis=1))
        low[-1] = np.minimum(low[-1], self.rows[1].reshape(nbx, b).min(axis=1))
        low[:, 1:] = np.minimum(low[:, 1:], low[:, :-1].copy())  # the pixel's own threshold or a neighbour's
        low[:, :-1] = np.minimum(low[:, :-1], low[:, 1:].copy())
        half = 0.5 * low  # exact (a power of two)
        ok = np.isfinite(half).all(axis=1) & (np.abs(half).max(axis=1) < 1e37)
        half[~ok] = 0.0
        c = half.astype(np.float32)
        up = c.astype(float) > half  # rounded up: one float32 lower, so that 2 c stays at or below
        c[up] = np.nextafter(c[up], np.float32(-np.inf))
        return c, ok

    def at(self, idx: np.ndarray, block32: np.ndarray) -> np.ndarray:
        """The thresholds (float64) :meth:`above` compares the pixels of flat indices ``idx`` with."""
        b = THRESHOLD_BLOCK
        hb, wb = self.cols.shape[0], block32.shape[1] * b
        y, x = np.divmod(idx, wb)
        t = block32[y // b, x // b].astype(float)
        edge = ((x == 0) | (x == wb - 1)) & (y >= 1) & (y < hb - 1)
        t[edge] = self.cols[y[edge], (x[edge] > 0).astype(np.int64)]
        for row, k in ((0, 0), (hb - 1, 1)):
            at = y == row
            t[at] = self.rows[k][x[at]]
        return t


def _above_by_blocks(binned: np.ndarray, thr: _BorderThresholds) -> np.ndarray:
    """The sorted flat indices of :func:`smooth_and_threshold` without its smoothed image.

    A smoothed pixel is ``u[x] + u[x+1]`` of the horizontal pair sums ``u`` of the vertical pass
    (:func:`_smooth_vertical`, :func:`_horizontal_pairs`), at most twice the larger of the two in
    float32 too (rounding is monotonic, doubling exact).  So only the pixels beside a ``u`` above
    half the lowest threshold around (:meth:`_BorderThresholds.lower_bounds`; a pair sum has ~3.5x
    the noise, and a 5-sigma threshold is ~4.3 of them above its mean: stars' pixels and a handful
    of noise ones, ~0.03 % of a sky frame) can pass: they alone are summed (the same float32 sum) and compared with the same
    thresholds as :meth:`_BorderThresholds.above`.  Blocks of rows with too many such pixels
    (crowded, or without finite thresholds) are smoothed whole, as before.
    """
    hb, wb = binned.shape
    b = THRESHOLD_BLOCK
    n = min(_SMOOTH_BLOCK_ROWS, hb)
    # reused buffers: at 64 rows each is above malloc's mmap threshold, and fresh ones page-fault every frame
    t_buf, u_buf = scratch("smooth_pairs_v", (n + 1, wb)), scratch("smooth_pairs_u", (n, wb + 1))
    rows = scratch("smooth_rows", (n, wb))
    over, cp = np.empty((n, wb), dtype=bool), np.empty(wb, dtype=np.float32)
    block32 = thr.block_map(hb, wb)
    low, ok = thr.lower_bounds(block32, n)
    parts, hots, around, lasts = [], [], [], []
    near = np.arange(-1, 2)
    for k, r0 in enumerate(range(0, hb, n)):
        r1 = min(r0 + n, hb)
        v = rows[: r1 - r0]
        _smooth_vertical(binned, r0, r1, t_buf[: r1 - r0 + 1], v)
        pairs, last = _horizontal_pairs(v, u_buf[: r1 - r0])
        hot = None
        if ok[k]:
            cp.reshape(-1, b)[:] = low[k][:, None]  # each block's bound on its columns
            hot = np.flatnonzero(np.greater(pairs, cp, out=over[: r1 - r0]))
            past = np.flatnonzero(last > low[k][-1])  # the pair past the last column: its pixel is the last
            if past.size:
                hot = np.concatenate([hot, past * wb + wb - 1])
        if hot is None or hot.size > v.size // 16:
            _finish_horizontal(v, pairs, last)
            parts.append(thr.above(r0, r1, v, block32[r0 // b : r1 // b]))
            continue
        three = hot[:, None] + near
        np.minimum(np.maximum(three, 0, out=three), v.size - 1, out=three)  # (np.clip: ~10 us more a call)
        around.append(pairs.reshape(-1)[three])
        lasts.append(last[hot // wb])
        hots.append(hot + r0 * wb)
    if hots:
        cand, sm = _smoothed_beside(np.concatenate(hots), np.concatenate(around), np.concatenate(lasts), wb)
        parts.append(cand[sm > thr.at(cand, block32)])
    return np.sort(np.concatenate(parts)) if len(parts) > 1 else (parts[0] if parts else np.zeros(0, np.int64))


def _smoothed_beside(hot: np.ndarray, around: np.ndarray, last: np.ndarray, wb: int) -> tuple[np.ndarray, np.ndarray]:
    """The sorted flat indices of the pixels ``x - 1`` and ``x`` of the high pair sums ``u[x]`` (``hot``:
    their flat indices, ``wb`` columns) and their smoothed values ``u[x] + u[x+1]``, from ``around``
    (len(hot), 3): ``u`` at ``x - 1 .. x + 1`` (the pairs of :func:`_horizontal_pairs`), and ``last``:
    the rows' pair past the last column."""
    y, j = np.divmod(hot, wb)
    left = j >= 1  # pixel j - 1: u[j - 1] + u[j]; pixel j: u[j] + u[j + 1] (past the last column: last)
    right = np.where(j < wb - 1, around[:, 2], last)
    cand = np.concatenate([y[left] * wb + j[left] - 1, y * wb + j])
    sm = np.concatenate([around[left, 0] + around[left, 1], around[:, 1] + right])
    order = np.argsort(cand, kind="stable")
    cand, sm = cand[order], sm[order]
    first = np.ones(cand.size, dtype=bool)
    first[1:] = cand[1:] != cand[:-1]
    return cand[first], sm[first]


def _threshold_mask(sm: np.ndarray, mesh: BackgroundMesh, thr_mesh: np.ndarray, k16: float) -> np.ndarray:
    """``sm > threshold``, the threshold interpolated from the mesh.

    The mesh boxes are ~64 binned px, so inside blocks of ``THRESHOLD_BLOCK``
    binned px the threshold is taken at the block centre (a full-resolution
    map costs more than the comparison); the outer rows and columns, whose
    threshold is raised (:func:`_raise_border_threshold`), are compared exactly
    (:class:`_BorderThresholds`).
    """
    hb, wb = sm.shape
    b = THRESHOLD_BLOCK
    if hb % b or wb % b or hb < 2 * b or wb < 2 * b:
        thr = mesh.map_binned(thr_mesh)
        _raise_border_threshold(thr, mesh, k16)
        return np.greater(sm, thr)
    thr_b = _BorderThresholds.of(mesh, thr_mesh, k16, hb, wb)
    return thr_b.mask(0, hb, sm, thr_b.block.slab(0, hb // b).astype(np.float32))


def _border_extras(mesh: BackgroundMesh, h: int, w: int, k16: float) -> tuple[np.ndarray, np.ndarray]:
    """Threshold increments of the outer rows (2, w) and columns (h, 2) (see below)."""
    f = np.sqrt(10.0 / 6.0)
    fy = np.ones(h)
    fx = np.ones(w)
    fy[[0, -1]] = f
    fx[[0, -1]] = f
    ends_y, ends_x = np.array([0, h - 1]), np.array([0, w - 1])
    sig_rows = bilinear_map(mesh.sigma_binned, ends_y, mesh.centres_v, np.arange(w), mesh.centres_u)  # (2, w)
    sig_cols = bilinear_map(mesh.sigma_binned, np.arange(h), mesh.centres_v, ends_x, mesh.centres_u)  # (h, 2)
    return k16 * sig_rows * (fy[[0, -1], None] * fx[None, :] - 1.0), k16 * sig_cols * (fy[:, None] * fx[None, [0, -1]] - 1.0)


def _raise_border_threshold(thr: np.ndarray, mesh: BackgroundMesh, k16: float) -> None:
    """Raise the threshold on the outer rows/columns (in place).

    With replicated edges the smoothing averages fewer independent pixels
    there: its noise is ``sqrt(10)/4`` instead of ``sqrt(6)/4`` of the input
    along each axis at the border, so the noise part of the threshold grows by
    ``sqrt(10/6)`` (``10/6`` in the corners).
    """
    h, w = thr.shape
    if h < 2 or w < 2:
        return
    extra_rows, extra_cols = _border_extras(mesh, h, w, k16)
    thr[[0, -1], :] += extra_rows.astype(thr.dtype)
    thr[1:-1, [0, -1]] += extra_cols[1:-1].astype(thr.dtype)


#: Rounds of :func:`connected_labels` before scipy.sparse.csgraph takes over, and the most nodes it labels itself.
_MAX_LABEL_ROUNDS = 24
_MAX_LABEL_NODES = 20000


def connected_labels(n: int, rows: np.ndarray, cols: np.ndarray) -> tuple[int, np.ndarray]:
    """Connected components of the undirected graph on ``n`` nodes with edges ``rows[i] - cols[i]``:
    ``(count, labels)`` as ``scipy.sparse.csgraph.connected_components(..., directed=False)`` numbers
    them (by the smallest node of each component), without importing scipy.sparse.csgraph (~20 ms).

    Each node's label falls to the smallest label among its neighbours' and is then short-cut to
    its label's label, until nothing changes: every label is then its component's smallest node.
    Star regions and groups settle in a few rounds; a long winding component (whose rounds grow
    with its length) goes to scipy after ``_MAX_LABEL_ROUNDS``, and so do graphs of more than
    ``_MAX_LABEL_NODES`` nodes (crowded masks, where scipy's import is the lesser cost).
    """
    lab = np.arange(n, dtype=np.int64)
    a = np.concatenate([rows, cols]).astype(np.int64)
    b = np.concatenate([cols, rows]).astype(np.int64)
    for _ in range(_MAX_LABEL_ROUNDS if 0 < a.size and n <= _MAX_LABEL_NODES else 0):
        new = lab.copy()
        np.minimum.at(new, a, lab[b])
        new = new[new]
        if np.array_equal(new, lab):
            break
        lab = new
    else:
        if a.size:
            from scipy.sparse import coo_matrix
            from scipy.sparse.csgraph import connected_components

            graph = coo_matrix((np.ones(a.size, dtype=np.int8), (a, b)), shape=(n, n))
            count, labels = connected_components(graph, directed=False)
            return int(count), labels
    roots, labels = np.unique(lab, return_inverse=True)
    return int(roots.size), labels.astype(np.int32)


def connected_component(mask: np.ndarray, seed_yx: tuple[int, int]) -> np.ndarray:
    """The 8-connected component of the boolean ``mask`` that holds pixel ``seed_yx`` (set in it), as a
    boolean array of ``mask``'s shape: ``labels == labels[seed_yx]`` of ``scipy.ndimage.label`` with
    the 3x3 structure."""
    out = np.zeros(mask.shape, dtype=bool)
    h, w = mask.shape
    for reg in _sparse_regions(np.flatnonzero(mask), h, w):
        sy, sx = reg.slices
        if sy.start <= seed_yx[0] < sy.stop and sx.start <= seed_yx[1] < sx.stop and reg.mask[seed_yx[0] - sy.start,
                                                                                              seed_yx[1] - sx.start]:
            out[sy, sx] = reg.mask
            return out
    return out


def _sparse_regions(idx: np.ndarray, hb: int, wb: int) -> list[Region]:
    """8-connected components of the sorted flat pixel indices ``idx``."""
    n = idx.size
    ys, xs = np.divmod(idx, wb)
    rows, cols = [], []
    for off, dx in ((1, 1), (wb - 1, -1), (wb, 0), (wb + 1, 1)):
        cand = idx + off
        pos = np.minimum(np.searchsorted(idx, cand), n - 1)
        hit = idx[pos] == cand
        xn = xs + dx
        hit &= (xn >= 0) & (xn < wb)
        rows.append(np.flatnonzero(hit))
        cols.append(pos[hit])
    ncomp, comp = connected_labels(n, np.concatenate(rows), np.concatenate(cols))
    order = np.argsort(comp, kind="stable")
    starts = np.flatnonzero(np.r_[True, np.diff(comp[order]) != 0])
    bounds = np.r_[starts, n]
    ys_o, xs_o = ys[order], xs[order]
    y_min = np.minimum.reduceat(ys_o, starts)
    y_max = np.maximum.reduceat(ys_o, starts)
    x_min = np.minimum.reduceat(xs_o, starts)
    x_max = np.maximum.reduceat(xs_o, starts)
    # every region's mask in one buffer, set by one assignment (each mask a view of its part)
    hk, wk = y_max - y_min + 1, x_max - x_min + 1
    ends = np.cumsum(hk * wk)
    starts_m = ends - hk * wk
    k_of = np.repeat(np.arange(ncomp), np.diff(bounds))
    buf = np.zeros(int(ends[-1]) if ncomp else 0, dtype=bool)
    buf[starts_m[k_of] + (ys_o - y_min[k_of]) * wk[k_of] + (xs_o - x_min[k_of])] = True
    y0s, y1s, x0s, x1s = y_min.tolist(), (y_max + 1).tolist(), x_min.tolist(), (x_max + 1).tolist()
    hs, ws, s0s, e0s = hk.tolist(), wk.tolist(), starts_m.tolist(), ends.tolist()
    return [Region((slice(y0s[k], y1s[k]), slice(x0s[k], x1s[k])), buf[s0s[k] : e0s[k]].reshape(hs[k], ws[k]))
            for k in range(ncomp)]


@dataclass(frozen=True)
class Candidates:
    """Peaks to fit: integer full-resolution positions and grouping.

    Attributes
    ----------
    x_px, y_px : numpy.ndarray
        Peak pixel (int) at full resolution.
    height_adu : numpy.ndarray
        Background-subtracted value of the peak pixel.
    region : numpy.ndarray
        Region index the peak came from (peaks of one region are fitted together).
    n_regions : int
        Number of regions examined.
    n_streak_regions : int
        Regions dropped as long streaks (satellite / aircraft trails).
    """

    x_px: np.ndarray
    y_px: np.ndarray
    height_adu: np.ndarray
    region: np.ndarray
    n_regions: int
    n_streak_regions: int


def _dip_ok(ds: np.ndarray, p: tuple[int, int], q: tuple[int, int], need: float) -> bool:
    """True if the profile between pixels p and q (y, x) dips by more than ``need`` below ds[p]."""
    if p == q:
        return False
    n = int(2.0 * max(abs(p[0] - q[0]), abs(p[1] - q[1]))) + 1
    t = np.arange(n + 1) / n
    yy = (p[0] + t * (q[0] - p[0]) + 0.5).astype(int)
    xx = (p[1] + t * (q[1] - p[1]) + 0.5).astype(int)
    return bool(ds[p] - ds[yy, xx].min() > need)


def _region_is_streak(sub_mask: np.ndarray, min_length_binned: float, min_elongation: float) -> bool:
    """Long thin region: major axis rms > ``min_length_binned`` and axis ratio > ``min_elongation``."""
    if max(sub_mask.shape) < 2.0 * min_length_binned:
        return False  # too short to be a streak of that length (rms <= extent / 2)
    yy, xx = np.nonzero(sub_mask)
    dx, dy = xx - xx.mean(), yy - yy.mean()
    cxx, cyy, cxy = (dx * dx).mean() + 1 / 12, (dy * dy).mean() + 1 / 12, (dx * dy).mean()
    tr, disc = 0.5 * (cxx + cyy), np.sqrt(0.25 * (cxx - cyy) ** 2 + cxy**2)
    l1, l2 = tr + disc, tr - disc
    return bool(np.sqrt(l1) > min_length_binned and l1 > min_elongation**2 * l2)


@dataclass(frozen=True)
class PeakSearch:
    """How :func:`find_candidates` looks for peaks in a region.

    Attributes
    ----------
    min_area_binned : int
        Regions smaller than this (binned pixels) are ignored.
    max_peaks_per_region : int
        At most this many peaks per region (1: its brightest pixel only).
    dip_sigma, dip_fraction : float
        A further peak needs a dip towards every kept one of more than ``dip_sigma`` noise of the
        smoothed stamp and ``dip_fraction`` of its height.
    min_separation_px : float
        ... and must lie this far from every kept one.
    streak_length_binned, streak_elongation : float
        Regions with a major-axis rms above ``streak_length_binned`` and an axis ratio above
        ``streak_elongation`` are streaks (counted, not searched).
    """

    min_area_binned: int = 2
    max_peaks_per_region: int = 8
    dip_sigma: float = 3.0
    dip_fraction: float = 0.03
    min_separation_px: float = 2.5
    streak_length_binned: float = 10.0
    streak_elongation: float = 4.0


#: Regions of at least this many binned pixels are tested for being streaks.
_MIN_STREAK_AREA = 12
#: Full-resolution margin (px) around a region's stamp.
_STAMP_PAD_PX = 2
#: Local maxima examined per region (the highest).
_MAX_LOCAL_MAXIMA = 16


def find_candidates(
    image: np.ndarray,
    regions: list[Region],
    grid: FullResolutionGrid,
    threshold_sigma: float,
    search: PeakSearch = PeakSearch(),
    brightest: Candidates | None = None,
) -> Candidates:
    """Peaks of each labelled region, found on full-resolution stamps.

    Parameters
    ----------
    image : numpy.ndarray
        Full-resolution image (NaN marks bad pixels).
    regions : list of Region
        Output of :func:`label_regions`.
    grid : FullResolutionGrid
        Per-pixel background and noise.
    threshold_sigma : float
        Further peaks of a region (beyond its highest) must exceed
        ``threshold_sigma`` noise of the smoothed full-resolution stamp.
    search : PeakSearch
        Area, peak count, dip, separation and streak limits.
    brightest : Candidates, optional
        This call's result with ``max_peaks_per_region=1`` (the same regions and limits otherwise):
        the single peaks of the small regions are taken from it, not looked for again.

    Returns
    -------
    Candidates
    """
    kinds = [_region_kind(reg, search) for reg in regions]
    n_streak = kinds.count("streak")
    if brightest is None:  # one star (or artefact) at most: brightest raw pixel of the region
        known = _brightest_pixels(image, [(i, r) for i, (r, k) in enumerate(zip(regions, kinds)) if k == "one"])
    else:
        known = dict(zip(brightest.region.tolist(), zip(brightest.x_px.tolist(), brightest.y_px.tolist())))
    found = _search_peaks(image, [(i, r) for i, (r, k) in enumerate(zip(regions, kinds)) if k == "search"], grid,
                          threshold_sigma, search)
    xs_, ys_, rs_ = [], [], []
    for idx, kind in enumerate(kinds):
        if kind == "one":
            peaks = [known[idx]] if idx in known else []
        elif kind == "search":
            peaks = found[idx]
        else:
            continue
        for x, y in peaks:
            xs_.append(x)
            ys_.append(y)
            rs_.append(idx)
    x_px = np.asarray(xs_, dtype=np.int64)
    y_px = np.asarray(ys_, dtype=np.int64)
    return Candidates(
        x_px=x_px,
        y_px=y_px,
        height_adu=np.nan_to_num(image[y_px, x_px] - grid.level_points(x_px, y_px), nan=0.0),
        region=np.asarray(rs_, dtype=np.int64),
        n_regions=len(regions),
        n_streak_regions=n_streak,
    )


def _region_kind(reg: Region, search: PeakSearch) -> str:
    """How :func:`find_candidates` treats a region: "small" (ignored), "streak" (counted), "one" (its
    brightest raw pixel) or "search" (its separate peaks)."""
    area = int(np.count_nonzero(reg.mask))
    if area < search.min_area_binned:
        return "small"
    if area >= _MIN_STREAK_AREA and _region_is_streak(reg.mask, search.streak_length_binned, search.streak_elongation):
        return "streak"
    return "one" if area <= _SMALL_AREA or search.max_peaks_per_region == 1 else "search"


def _brightest_pixels(image: np.ndarray, regions: list[tuple[int, Region]]) -> dict[int, tuple[int, int]]:
    """``{index: (x, y)}`` of each region's brightest finite raw pixel, for the (index, region) pairs all
    at once (a frame's few hundred regions cost ~20 numpy calls, not ~20 each): the first (in raster order) of
    the highest finite raw pixels under each region's mask; regions without one are left out.  The
    indices are distinct."""
    if not regions:
        return {}
    height, width = image.shape
    # the masks laid end to end: one nonzero, each pixel's region found from the offsets
    sizes = np.array([r.mask.size for _, r in regions])
    ends = np.cumsum(sizes)
    pos = np.flatnonzero(np.concatenate([r.mask.reshape(-1) for _, r in regions]))
    k = np.searchsorted(ends, pos, side="right")
    mask_w = np.array([r.mask.shape[1] for _, r in regions])
    yy, xx = np.divmod(pos - (ends - sizes)[k], mask_w[k])
    ids = np.array([i for i, _ in regions])
    ys = 2 * (yy + np.array([r.slices[0].start for _, r in regions])[k])
    xs = 2 * (xx + np.array([r.slices[1].start for _, r in regions])[k])
    # the 2x2 full-resolution pixels of each binned one (inside the frame, as the stamp is cut)
    k = np.repeat(k, 4)
    ys = (ys[:, None] + np.array([0, 0, 1, 1])).reshape(-1)
    xs = (xs[:, None] + np.array([0, 1, 0, 1])).reshape(-1)
    inside = (ys < height) & (xs < width)
    k, ys, xs = k[inside], ys[inside], xs[inside]
    flat = ys * width + xs
    vals = image[ys, xs].astype(float)
    vals[~np.isfinite(vals)] = -np.inf
    if k.size == 0:
        return {}
    # each region's pixels are one run (k ascending): its highest, then the first of them in raster order
    # (reductions over the runs: a sort of all the pixels costs ~0.4 ms a frame more)
    starts = np.flatnonzero(np.r_[True, k[1:] != k[:-1]])
    best = np.maximum.reduceat(vals, starts)
    first = np.minimum.reduceat(np.where(vals == np.repeat(best, np.diff(np.r_[starts, k.size])), flat, flat.max() + 1),
                                starts)
    found = np.isfinite(best)
    return {int(i): (int(f % width), int(f // width)) for i, f in zip(ids[k[starts]][found], first[found])}


def _region_peaks(image, reg: Region, grid, threshold_sigma: float, search: PeakSearch) -> list[tuple[int, int]]:
    """[(x, y)] of the region's separate peaks on its smoothed full-resolution stamp, highest first."""
    height, width = image.shape
    sl, sub_mask = reg.slices, reg.mask
    v0, u0 = sl[0].start, sl[1].start
    y0, y1 = max(2 * v0 - _STAMP_PAD_PX, 0), min(2 * sl[0].stop + _STAMP_PAD_PX, height)
    x0, x1 = max(2 * u0 - _STAMP_PAD_PX, 0), min(2 * sl[1].stop + _STAMP_PAD_PX, width)
    d = image[y0:y1, x0:x1] - grid.level(y0, y1, x0, x1)
    d = np.where(np.isfinite(d), d, 0.0)
    ds = smooth121(d)
    noise_s = SMOOTH_NOISE_FACTOR * grid.sigma_point(0.5 * (x0 + x1 - 1), 0.5 * (y0 + y1 - 1))
    # pixels of the stamp that belong to the region (binned mask upsampled)
    own = np.zeros(ds.shape, dtype=bool)
    up = np.repeat(np.repeat(sub_mask, 2, axis=0), 2, axis=1)
    oy, ox = 2 * v0 - y0, 2 * u0 - x0
    hh, ww = min(up.shape[0], own.shape[0] - oy), min(up.shape[1], own.shape[1] - ox)
    own[oy : oy + hh, ox : ox + ww] = up[:hh, :ww]
    masked = np.where(own, ds, -np.inf)
    p0 = np.unravel_index(int(np.argmax(masked)), ds.shape)
    kept: list[tuple[int, int]] = [(int(p0[0]), int(p0[1]))]
    if search.max_peaks_per_region > 1:
        _add_separate_peaks(ds, masked, threshold_sigma * noise_s, noise_s, kept, search)
    return [(x + x0, y + y0) for y, x in kept]


def _add_separate_peaks(ds, masked, thr, noise_s, kept: list[tuple[int, int]], search: PeakSearch) -> None:
    """Append to ``kept`` ((y, x) on the stamp) the local maxima of ``masked`` above ``thr`` that are
    far enough from, and separated by a dip from, every kept peak."""
    inner = masked[1:-1, 1:-1]
    c = inner > thr
    if c.sum() <= 1:
        return
    # a local maximum is >= each of its 8 neighbours, i.e. >= the max of its 3x3 box (separable: 4 calls, not 16)
    rows = np.maximum(np.maximum(masked[:, :-2], masked[:, 1:-1]), masked[:, 2:])
    c &= inner >= np.maximum(np.maximum(rows[:-2], rows[1:-1]), rows[2:])
    py, px = np.nonzero(c)
    order = np.argsort(-inner[py, px], kind="stable")[:_MAX_LOCAL_MAXIMA]
    _keep_separate(ds, list(zip((py[order] + 1).tolist(), (px[order] + 1).tolist())), noise_s, kept, search)


def _keep_separate(ds, maxima: list[tuple[int, int]], noise_s, kept: list[tuple[int, int]], search: PeakSearch) -> None:
    """Append to ``kept`` those of the local maxima (``maxima``: (y, x) on the stamp ``ds``, highest
    first) that are far enough from, and separated by a dip from, every kept peak."""
    for p in maxima:
        if len(kept) >= search.max_peaks_per_region:
            break
        need = max(search.dip_sigma * noise_s, search.dip_fraction * ds[p])
        if all(
            (p[0] - q[0]) ** 2 + (p[1] - q[1]) ** 2 >= search.min_separation_px**2 and _dip_ok(ds, p, q, need)
            for q in kept
        ):
            kept.append(p)


#: Stamps at most this wide (px) have their peaks looked for together, one under another on one canvas
#: as wide as the widest of them (:func:`_stacked_peaks`); a wider one (a bright star's) on its own.
_STACK_WIDTH_PX = 64


def _search_peaks(image, regions: list[tuple[int, Region]], grid, threshold_sigma: float,
                  search: PeakSearch) -> dict[int, list[tuple[int, int]]]:
    """``{index: peaks}`` of :func:`_region_peaks` for the (index, region) pairs, the stamps of most
    regions searched together (a frame's ~30 regions cost ~30 numpy calls together, not ~30 each)."""
    height, width = image.shape
    out: dict[int, list[tuple[int, int]]] = {}
    stacked = []
    for i, reg in regions:
        sy, sx = reg.slices
        h = min(2 * sy.stop + _STAMP_PAD_PX, height) - max(2 * sy.start - _STAMP_PAD_PX, 0)
        w = min(2 * sx.stop + _STAMP_PAD_PX, width) - max(2 * sx.start - _STAMP_PAD_PX, 0)
        # stacked: the binned mask, upsampled, lies in the stamp whole (a region of the frame's binned image)
        if (h >= 2 and 2 <= w <= _STACK_WIDTH_PX and 2 * sy.stop <= height and 2 * sx.stop <= width
                and reg.mask.shape == (sy.stop - sy.start, sx.stop - sx.start)):
            stacked.append((i, reg))
        else:
            out[i] = _region_peaks(image, reg, grid, threshold_sigma, search)
    if stacked:
        peaks = _stacked_peaks(image, [r for _, r in stacked], grid, threshold_sigma, search)
        out.update(zip([i for i, _ in stacked], peaks))
    return out


@dataclass(frozen=True)
class _StampStack:
    """The full-resolution stamps of :func:`_region_peaks` laid one under another on a canvas: stamp
    ``k`` is ``image[y0[k]:y1[k], x0[k]:x1[k]]``, on canvas rows ``row0[k] : row0[k] + h[k]`` and columns
    ``2 : 2 + w[k]``, framed by one row or column on each side (its edges repeated there, so that one
    smoothing of the canvas gives each stamp's own: :func:`_stacked_stamps`).  Stamps start on even
    rows and columns (``y0``, ``x0`` are even): the binned masks are upsampled on the canvas at once."""

    y0: np.ndarray
    y1: np.ndarray
    x0: np.ndarray
    x1: np.ndarray
    row0: np.ndarray
    shape: tuple[int, int]

    @classmethod
    def of(cls, regions: list[Region], height: int, width: int) -> _StampStack:
        v0, v1 = np.array([[r.slices[0].start, r.slices[0].stop] for r in regions], dtype=np.int64).T
        u0, u1 = np.array([[r.slices[1].start, r.slices[1].stop] for r in regions], dtype=np.int64).T
        y0, y1 = np.maximum(2 * v0 - _STAMP_PAD_PX, 0), np.minimum(2 * v1 + _STAMP_PAD_PX, height)
        x0, x1 = np.maximum(2 * u0 - _STAMP_PAD_PX, 0), np.minimum(2 * u1 + _STAMP_PAD_PX, width)
        h, w = y1 - y0, int((x1 - x0).max())
        ends = np.cumsum(h + 4 - h % 2)  # a blank row, the frame's row, the stamp, its row (and one: even)
        return cls(y0, y1, x0, x1, ends - (h + 4 - h % 2) + 2, (int(ends[-1]), w + 4 - w % 2))

    @property
    def h(self) -> np.ndarray:
        return self.y1 - self.y0

    @property
    def w(self) -> np.ndarray:
        return self.x1 - self.x0


def _stacked_stamps(image, grid, st: _StampStack) -> np.ndarray:
    """The canvas (float32) of the background-subtracted stamps (non-finite values as 0), each framed
    by its edges repeated: the input of :func:`_region_peaks`' smoothing, stamp by stamp."""
    d = np.zeros(st.shape, dtype=np.float64)
    for y0, y1, x0, x1, r0 in zip(st.y0.tolist(), st.y1.tolist(), st.x0.tolist(), st.x1.tolist(), st.row0.tolist()):
        np.subtract(image[y0:y1, x0:x1], grid.level(y0, y1, x0, x1), out=d[r0 : r0 + y1 - y0, 2 : 2 + x1 - x0])
    a = np.where(np.isfinite(d), d, 0.0).astype(np.float32)
    # the frame: the first and last column of each stamp's rows, then its first and last row (with the corners)
    h, w = st.h, st.w
    rows = np.repeat(st.row0, h) + (np.arange(int(h.sum())) - np.repeat(np.cumsum(h) - h, h))
    a[:, 1] = a[:, 2]
    right = np.repeat(w, h) + 2
    a[rows, right] = a[rows, right - 1]
    a[st.row0 - 1] = a[st.row0]
    a[st.row0 + h] = a[st.row0 + h - 1]
    return a


def _stacked_own(regions: list[Region], st: _StampStack) -> np.ndarray:
    """Boolean canvas of :class:`_StampStack`: the full-resolution pixels of each region's binned mask
    (the ``own`` of :func:`_region_peaks`; the masks placed on the binned canvas, upsampled at once)."""
    b = np.zeros((st.shape[0] // 2, st.shape[1] // 2), dtype=bool)
    for reg, r0, y0, x0 in zip(regions, st.row0.tolist(), st.y0.tolist(), st.x0.tolist()):
        r, c = (r0 + 2 * reg.slices[0].start - y0) // 2, (2 + 2 * reg.slices[1].start - x0) // 2
        b[r : r + reg.mask.shape[0], c : c + reg.mask.shape[1]] = reg.mask
    return b.repeat(2, axis=0).repeat(2, axis=1)


def _smooth_stack(a: np.ndarray) -> np.ndarray:
    """:func:`smooth121` of the canvas ``a`` (float32, normalised) in one pass (:func:`_smooth_block`
    over all its rows: a canvas of a few thousand pixels, not by blocks of rows).  Away from the
    outer rows and columns these are the float32 sums of each stamp's own smoothing (the frame of
    repeated edges around each stamp); the outer ones (edges replicated) are never read."""
    h, w = a.shape
    out = np.empty((h, w), dtype=np.float32)
    _smooth_block(a, 0, h, np.empty((h + 1, w), dtype=np.float32), np.empty((h, w + 1), dtype=np.float32), out)
    out *= np.float32(1.0 / 16.0)
    return out


def _stacked_argmax(masked: np.ndarray, st: _StampStack) -> tuple[np.ndarray, np.ndarray]:
    """(y, x) on each stamp of its ``np.argmax`` (the first highest, or the first NaN, in raster order).

    Each stamp's rows are one stretch of the flattened canvas, the pixels beside the stamp there -inf."""
    n, width = st.row0.size, st.shape[1]
    base = int(st.row0[0]) * width
    flat = masked.reshape(-1)[base:]
    starts = st.row0 * width - base
    best = np.maximum.reduceat(flat, starts)
    seg = np.repeat(np.arange(n), np.diff(np.r_[starts, flat.size]))
    hit = flat == best[seg]
    if np.isnan(best).any():
        hit |= np.isnan(flat) & np.isnan(best)[seg]
    first = np.flatnonzero(hit)
    first = first[np.searchsorted(seg[first], np.arange(n))] + base
    y, x = first // width - st.row0, first % width - 2
    for k in np.flatnonzero(best == -np.inf).tolist():  # no pixel above -inf: the stamp's first
        y[k], x[k] = 0, 0
    return y, x


def _stacked_maxima(masked: np.ndarray, st: _StampStack, thr: list[float], p0: tuple[np.ndarray, np.ndarray],
                    min_separation_px: float) -> dict[int, list[tuple[int, int]]]:
    """``{k: [(y, x), ...]}``: the local maxima that :func:`_add_separate_peaks` examines on stamp ``k``
    of the canvas ``masked`` (:func:`_region_peaks`' ``masked``, stamp by stamp), highest first, at most
    ``_MAX_LOCAL_MAXIMA``, for the stamps with more than one inner pixel above their ``thr``; less
    those closer than ``min_separation_px`` to, or at, the stamp's highest pixel ``p0`` (never kept)."""
    # each stamp's threshold on its inner pixels (cast to float32, as its comparison with the stamp does), +inf elsewhere
    t = np.full(st.shape, np.inf, dtype=np.float32)
    for tk, h, w, r0 in zip(thr, st.h.tolist(), st.w.tolist(), st.row0.tolist()):
        t[r0 + 1 : r0 + h - 1, 3 : w + 1] = tk
    cy, cx = np.nonzero(masked > t)
    k = np.repeat(np.arange(st.row0.size), np.diff(np.r_[st.row0 - 2, st.shape[0]]))[cy]
    many = np.bincount(k, minlength=st.row0.size)[k] > 1
    cy, cx, k = cy[many], cx[many], k[many]
    # a local maximum is >= each of its 8 neighbours, all in its stamp (inner pixels only)
    rows = np.maximum(np.maximum(masked[:, :-2], masked[:, 1:-1]), masked[:, 2:])
    box = np.maximum(np.maximum(rows[:-2], rows[1:-1]), rows[2:])
    v = masked[cy, cx]
    top = v >= box[cy - 1, cx - 1]
    cy, cx, k, v = cy[top], cx[top], k[top], v[top]
    # per stamp: highest first, ties in raster order (nonzero's, kept by the stable sort), the first few
    order = np.lexsort((-v, k))
    y, x, k = (cy - st.row0[k])[order], (cx - 2)[order], k[order]
    sel = np.arange(k.size) - np.searchsorted(k, k) < _MAX_LOCAL_MAXIMA
    dy, dx = y - p0[0][k], x - p0[1][k]
    sel &= (dy * dy + dx * dx >= min_separation_px**2) & ((dy != 0) | (dx != 0))
    out: dict[int, list[tuple[int, int]]] = {}
    for kk, yy, xx in zip(k[sel].tolist(), y[sel].tolist(), x[sel].tolist()):
        out.setdefault(kk, []).append((yy, xx))
    return out


def _stacked_peaks(image, regions: list[Region], grid, threshold_sigma: float,
                   search: PeakSearch) -> list[list[tuple[int, int]]]:
    """:func:`_region_peaks` of each region, the stamps smoothed and their local maxima found together
    on one canvas (:class:`_StampStack`): the same sums and comparisons, pixel by pixel."""
    st = _StampStack.of(regions, *image.shape)
    ds = _smooth_stack(_stacked_stamps(image, grid, st))
    masked = np.where(_stacked_own(regions, st), ds, -np.inf)
    p0 = _stacked_argmax(masked, st)
    kept = [[yx] for yx in zip(p0[0].tolist(), p0[1].tolist())]
    y0s, y1s, x0s, x1s, row0s = st.y0.tolist(), st.y1.tolist(), st.x0.tolist(), st.x1.tolist(), st.row0.tolist()
    if search.max_peaks_per_region > 1:
        noise = (SMOOTH_NOISE_FACTOR * grid.sigma_at(0.5 * (st.x0 + st.x1 - 1), 0.5 * (st.y0 + st.y1 - 1))).tolist()
        maxima = _stacked_maxima(masked, st, [threshold_sigma * n for n in noise], p0, search.min_separation_px)
        for k, mk in maxima.items():
            r0 = row0s[k]
            _keep_separate(ds[r0 : r0 + y1s[k] - y0s[k], 2 : 2 + x1s[k] - x0s[k]], mk, noise[k], kept[k], search)
    return [[(x + x0, y + y0) for y, x in kp] for kp, x0, y0 in zip(kept, x0s, y0s)]
