"""Star detection pipeline: background, segmentation, PSF fit, shape tests, flags.

Pixel convention: 0-based, (0, 0) is the centre of the first pixel, x = column,
y = row (``img[y, x]``).  A FITS pixel (i, j) (1-based) is (i - 1, j - 1) here.

Passes over the full frame: one 2x2 binning (plus one more when the image
has NaNs, which are replaced by the median for detection and masked in the
fits); everything else runs on the 4x smaller binned image (mesh statistics on
a subsample, smoothing, one threshold comparison, labelling) or on small
stamps around the candidates.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .background import BackgroundMesh, bin2x2, bin2x2_checked, estimate_background
from .fitted import CandidateFits
from .measure import FitContext, measure_candidates, psf_sigma_from_fits, split_blends
from .neighbours import any_within, pairs_within
from .psf import MIN_PSF_STARS, PsfModel, measure_psf
from .result import BLENDED, EDGE, SATURATED, DetectionError, Detections
from .scratch import scratch
from .segment import (Candidates, PeakSearch, find_candidates, label_regions, smooth121, smooth_and_threshold,
                      trail_regions)
from .shapes import SaturatedCores, ShapeLimits, artefact_mask, classify_shapes, light_beside_artefacts, sharp_peaks
from .stats import median
from .windowed import in_saturated_wings, measure_windowed, shape_tests_windowed

__all__ = ["detect_stars"]

#: Unsaturated fits broader than this times the PSF sigma are not point sources.
_MAX_BROAD = 2.0

#: Fits with a sigma below this fraction of the PSF's are hot pixels / cosmic rays
#: (0.41 x 1.7 px = the former fixed 0.7 px).
SHARP_FRACTION = 0.41
#: Windowed minor axis below this fraction of the PSF's: a track or hot pixel
#: (0.42 x 1.2 px = the former fixed 0.5 px for a 1.7 px PSF).
THIN_FRACTION = 0.42

#: A saturated core of <= 3 px is a saturated hot pixel when its ring is below
#: this fraction of the PSF's neighbour ratio (at most SAT_RING_MAX of the height).
PSF_RING_FRACTION = 0.5
SAT_RING_MAX = 0.3

#: Elongated PSFs: two peaks of a region are two stars only this many major-axis sigmas apart
#: and with a dip of this fraction between them.
TRAIL_SEPARATION_MAJOR = 2.0
TRAIL_DIP_FRACTION = 0.2

#: Stars under a hot pixel / cosmic ray are looked for when the PSF's neighbour ratio is at
#: least this (sigma >~ 0.6 px).
RESCUE_MIN_ORTH_RATIO = 0.3

#: Stride of the subsample that shows a frame is not constant (the full min/max is needed only
#: when that subsample is flat); the range is only a floor for noise-free synthetic data.
CONSTANT_PROBE_STEP = 7

#: At most this many above-threshold regions are examined (the largest).
_MAX_REGIONS = 20000
#: Detections closer than this many PSF sigmas are flagged BLENDED.
_BLEND_RADIUS_SIGMA = 4.0
#: With deblending, at most this many peaks of one region are separate candidates.
_MAX_PEAKS_PER_REGION = 8
#: Refit every candidate when the fitted PSF sigma differs from the moments' one by more than this fraction.
_REFIT_SIGMA_CHANGE = 0.3
#: Windowed moments (shape tests) are trusted from this SNR up.
_MIN_SNR_MOMENTS = 10.0
#: Split tests: single fits from this SNR up, with a residual peak above _COMPANION_Z holding more than
#: _COMPANION_FRAC of the star's peak, or elongated beyond _SPLIT_ELONGATION and broader than
#: _SPLIT_BROADENING times the PSF sigma.
_SPLIT_MIN_SNR = 20.0
_COMPANION_Z = 5.0
_COMPANION_FRAC = 0.1
_SPLIT_ELONGATION = 1.15
_SPLIT_BROADENING = 1.15
#: The PSF sigma of the split tests is measured from at least this many fits.
_SPLIT_MIN_PSF_STARS = 5
#: Detections closer than this (px) are one star (the fainter is dropped) ...
_SAME_STAR_PX = 1.0
#: ... and candidate peaks closer than this one peak.
_SAME_PEAK_PX = 2.0
#: A star rescued from under an artefact this close (px) to another candidate is that candidate's light.
_RESCUE_NEIGHBOUR_PX = 3.0
#: EDGE: the core within this many fitted sigmas of the border.
_EDGE_SIGMAS = 2.0


def _check_params(threshold_sigma, saturation_adu, max_stars, box_px, psf_sigma_px, gain_e_per_adu, min_snr, border_px):
    if not (np.isfinite(threshold_sigma) and threshold_sigma > 0):
        raise DetectionError(f"threshold_sigma must be > 0, got {threshold_sigma!r}")
    if not saturation_adu > 0:
        raise DetectionError(f"saturation_adu must be > 0, got {saturation_adu!r}")
    if max_stars is not None and (int(max_stars) != max_stars or max_stars < 0):
        raise DetectionError(f"max_stars must be a non-negative integer or None, got {max_stars!r}")
    if int(box_px) != box_px or box_px < 16:
        raise DetectionError(f"box_px must be an integer >= 16, got {box_px!r}")
    if psf_sigma_px is not None and not (0.3 <= psf_sigma_px <= 12):
        raise DetectionError(f"psf_sigma_px must be in [0.3, 12] px, got {psf_sigma_px!r}")
    if gain_e_per_adu is not None and not gain_e_per_adu > 0:
        raise DetectionError(f"gain_e_per_adu must be > 0, got {gain_e_per_adu!r}")
    if min_snr is not None and not min_snr >= 0:
        raise DetectionError(f"min_snr must be >= 0, got {min_snr!r}")
    if int(border_px) != border_px or border_px < 0:
        raise DetectionError(f"border_px must be a whole number >= 0, got {border_px!r}")


def detect_stars(
    image: np.ndarray,
    *,
    saturation_adu: float = 65535.0,
    threshold_sigma: float = 5.0,
    max_stars: int | None = None,
    min_snr: float | None = None,
    box_px: int = 128,
    psf_sigma_px: float | None = None,
    gain_e_per_adu: float | None = None,
    sharp_sigma_px: float | None = None,
    max_elongation: float = 2.5,
    deblend: bool = True,
    border_px: int = 0,
) -> Detections:
    """Find stars in a frame and measure sub-pixel centroids.

    Pixel convention: 0-based, (0, 0) is the centre of the first pixel,
    x = column, y = row; ``xy_px[i] = (x, y)`` refers to ``image[y, x]``.

    Parameters
    ----------
    image : array_like, shape (height, width)
        Frame in ADU (BZERO/BSCALE applied); NaN marks bad pixels (masked).
    saturation_adu : float
        Pixels at or above this are saturated: excluded from the fits (the
        centroid comes from the unsaturated wings) and the star is flagged
        SATURATED.
    threshold_sigma : float
        Detection threshold in noise units of the smoothed 2x2-binned image.
    max_stars : int, optional
        Keep only the brightest ``max_stars`` detections.
    min_snr : float, optional
        Drop stars with SNR below this (default ``threshold_sigma``).
    box_px : int
        Background mesh box size in pixels.
    psf_sigma_px : float, optional
        A hint for the PSF's Gaussian sigma, used only when the frame has too
        few bright clean stars to measure its PSF (default 1.7 px then).
    gain_e_per_adu : float, optional
        Adds the stars' Poisson noise to the flux errors (SNR) when given.
    sharp_sigma_px : float, optional
        Fixed limit for the fitted sigma below which a candidate is a hot pixel
        / cosmic ray; by default ``SHARP_FRACTION`` of the measured PSF sigma.
    max_elongation : float
        Round PSFs: candidates with windowed moment axis ratio above this are streaks.
    deblend : bool
        Split regions with several significant peaks into separate stars.
    border_px : int
        Drop detections whose centroid lies within this many pixels of the border.

    Returns
    -------
    Detections
        Sorted by flux, brightest first; flagged stars (SATURATED, EDGE,
        BLENDED) are included in that order, use ``reliable()`` to drop them.

    Raises
    ------
    DetectionError
        Not a 2-D array, smaller than 8x8, all NaN or constant; bad parameters.
        A frame without stars (or behind clouds) is no error: zero detections.

    Notes
    -----
    1. 2x2 binning (the only full-resolution pass), sky and noise mesh
       (:mod:`.background`), 3x3 binomial smoothing and one threshold
       comparison, connected regions, peaks (:mod:`.segment`); an elongated
       PSF (trail) adds a pass of the smoothed image shifted and summed along
       the trail (the matched filter of the trail) before thresholding.
    2. The frame's PSF (width, ellipticity, trail length and direction,
       neighbour ratios) from its brightest clean stars (:mod:`.psf`).
    3. Hot pixels / cosmic rays: peaks much sharper than *this* PSF are
       rejected before the fits and their pixels masked; a star under one is
       kept (:mod:`.shapes`).
    4. Round PSFs: joint fits of pixel-integrated Gaussians per group of
       neighbours (:mod:`.measure`), sharp outliers clipped, unresolved pairs
       split; elongated PSFs (trails): matched-window centroids
       (:mod:`.windowed`), the centroid of a trail being the star at
       mid-exposure.
    5. Shape tests relative to the PSF, flags SATURATED, EDGE (core within 2
       sigma of the border or on masked pixels), BLENDED (another detection
       within 4 sigma).

    Size exemption: the keywords are the documented call: every :class:`DetectionSettings` field is
    a keyword (``test_every_detection_setting_is_a_keyword`` pins it) plus the tuning keywords, one
    per setting, with no bundle a caller would have to build; and
    this numpydoc reference of the whole pipeline is about 70 of its lines; the steps themselves
    are helpers (``_segment``, ``_screen_artefacts``, ``_measure_round``, ``_select``).
    """
    _check_params(threshold_sigma, saturation_adu, max_stars, box_px, psf_sigma_px, gain_e_per_adu, min_snr, border_px)
    img, binned, spread = _as_frame(image)
    try:
        mesh = estimate_background(binned, box_px=int(box_px))
    except ValueError as exc:
        raise DetectionError(f"background estimate failed: {exc}") from exc
    mesh = _floor_noise(mesh, spread)
    diag = dict(background_adu=mesh.level_adu, noise_adu=mesh.noise_adu, image_shape=img.shape)
    above = smooth_and_threshold(binned, mesh, threshold_sigma)
    grid, psf, cands = _segment(img, (binned, above), mesh, threshold_sigma, float(saturation_adu), psf_sigma_px,
                                deblend)
    del binned
    n_streak = cands.n_streak_regions
    if cands.x_px.size == 0:
        return Detections.empty(n_rejected_streak=n_streak, **diag)
    cands, art, n_sharp_pre = _screen_artefacts(img, grid, cands, psf)
    if cands.x_px.size == 0:
        return Detections.empty(n_rejected_sharp=n_sharp_pre, n_rejected_streak=n_streak, **diag)
    sat_peak = img[cands.y_px, cands.x_px] >= saturation_adu
    gain_eff = gain_e_per_adu if gain_e_per_adu is not None else _effective_gain(mesh)
    ctx = FitContext(img, grid, art, float(saturation_adu), gain_e_per_adu, gain_eff)
    min_snr = threshold_sigma if min_snr is None else float(min_snr)
    if psf.elongated:
        out, keep, n_sharp, n_str, n_broad = _measure_elongated(ctx, cands, sat_peak, psf)
    else:
        opts = _RoundOptions(psf_sigma_px, sharp_sigma_px, max_elongation, deblend, min_snr)
        out, keep, n_sharp, n_str, n_broad = _measure_round(ctx, cands, sat_peak, psf, opts)
    counts = dict(n_rejected_sharp=n_sharp + n_sharp_pre, n_rejected_streak=n_streak + n_str, n_rejected_broad=n_broad,
                  **diag)
    det = _select(out, keep, img.shape, min_snr, int(border_px), counts)
    if max_stars is not None and len(det) > max_stars:
        det = det.select(np.arange(int(max_stars)))
    return det


def _segment(img, binned_above, mesh, threshold_sigma, saturation_adu, psf_sigma_px, deblend):
    """Labelling of the smoothed binned frame (``binned_above``: the binned frame and the pixels of
    its smoothing above the threshold, :func:`.segment.smooth_and_threshold`), the frame's PSF and
    the candidate peaks; returns (full-resolution grid, PsfModel, Candidates)."""
    binned, above = binned_above
    regions = label_regions(binned, mesh, threshold_sigma, max_regions=_MAX_REGIONS, above=above)
    grid = mesh.full_resolution(*img.shape)
    # the brightest pixel of each region is enough to measure the PSF; peaks are searched once it is known
    brightest = find_candidates(img, regions, grid, threshold_sigma, PeakSearch(max_peaks_per_region=1))
    psf = measure_psf(img, grid, brightest, saturation_adu, psf_sigma_px)
    max_peaks = _MAX_PEAKS_PER_REGION if deblend else 1
    if not psf.elongated:
        return grid, psf, find_candidates(img, regions, grid, threshold_sigma, PeakSearch(max_peaks_per_region=max_peaks),
                                          brightest)
    # a trail: its matched filter starts from the smoothed frame (smoothed again: only the round
    # PSF's regions, the usual case, are found without keeping it)
    regions = trail_regions(smooth121(binned, normalise=False, work=scratch), mesh, psf, threshold_sigma,
                            max_regions=_MAX_REGIONS)
    # peaks of one trail are not separate stars: deblend only well beyond the trail's own extent
    search = PeakSearch(max_peaks_per_region=max_peaks, min_separation_px=TRAIL_SEPARATION_MAJOR * psf.major_px,
                        dip_fraction=TRAIL_DIP_FRACTION)
    return grid, psf, find_candidates(img, regions, grid, threshold_sigma, search)


def _as_frame(image) -> tuple[np.ndarray, np.ndarray, float]:
    """The frame (integer frames as they are, others as float32), its 2x2-binned float32 sum (NaNs
    replaced by the median there) and that sum's range."""
    img = np.asarray(image)
    if img.ndim != 2:
        raise DetectionError(f"image must be 2-D, got shape {img.shape}")
    if img.shape[0] < 8 or img.shape[1] < 8:
        raise DetectionError(f"image must be at least 8x8 pixels, got shape {img.shape}")
    if np.issubdtype(img.dtype, np.integer):
        pass  # no NaN possible; stamps are converted where they are cut (saves a full-frame copy)
    elif img.dtype != np.float32:
        img = img.astype(np.float32)
    binned, all_finite = bin2x2_checked(img, out=scratch("binned", (img.shape[0] // 2, img.shape[1] // 2)))
    if not all_finite:
        finite = np.isfinite(img)
        if not finite.any():
            raise DetectionError("image is all NaN (or infinite)")
        fill = np.float32(median(img[finite][:: max(1, int(finite.sum()) // 100000)]))
        binned = bin2x2(np.where(finite, img, fill))
        del finite
    probe = binned[::CONSTANT_PROBE_STEP, ::CONSTANT_PROBE_STEP]
    bmin, bmax = float(probe.min()), float(probe.max())
    if bmin == bmax:  # the sparse probe is flat: look at every pixel
        bmin, bmax = float(binned.min()), float(binned.max())
    if bmin == bmax:
        raise DetectionError(f"image is constant (value {bmin / 4.0:g}); no noise to detect against")
    return img, binned, bmax - bmin


@dataclass(frozen=True)
class _RoundOptions:
    """The detect_stars settings :func:`_measure_round` needs."""

    psf_sigma_px: float | None
    sharp_sigma_px: float | None
    max_elongation: float
    deblend: bool
    min_snr: float


def _measure_round(ctx, cands, sat_peak, psf, opts: _RoundOptions):
    """Gaussian fits of a round PSF; returns (out, keep, n_sharp, n_streak, n_broad)."""
    sigma0 = psf.sigma_px
    out = measure_candidates(ctx, cands, sat_peak, sigma0)
    # fitted PSF much wider or narrower than the moments suggest: refit with the fitted sigma
    sigma_meas = psf_sigma_from_fits(out, min_count=MIN_PSF_STARS)
    if sigma_meas is not None and abs(sigma_meas / sigma0 - 1.0) > _REFIT_SIGMA_CHANGE:
        sigma0 = sigma_meas
        out = measure_candidates(ctx, cands, sat_peak, sigma0)
    sharp_px = SHARP_FRACTION * sigma0 if opts.sharp_sigma_px is None else float(opts.sharp_sigma_px)
    ring = min(SAT_RING_MAX, PSF_RING_FRACTION * psf.orth_ratio)
    n_sharp, n_str, keep = _shape_filter(out, sharp_px, _thin_limit(psf, sigma0), opts.max_elongation, ring)
    if opts.deblend:
        out, keep = _split_blends(ctx, out, keep, opts.psf_sigma_px, opts.min_snr)
    broad = ~out.saturated & (out.sigma > _MAX_BROAD * sigma0) & keep & out.ok
    return out, keep & ~broad, n_sharp, n_str, int(broad.sum())


def _thin_limit(psf: PsfModel, sigma_fit_px: float) -> float:
    """Windowed minor axis below which a candidate is a track / hot pixel: ``THIN_FRACTION`` of the
    PSF's own, windowed by the window :func:`.measure.measure_candidates` uses (sigma >= 1 px)."""
    c, w = psf.minor_px**2, max(sigma_fit_px, 1.0) ** 2
    return THIN_FRACTION * float(np.sqrt(c * w / (c + w)))


def _measure_elongated(ctx, cands, sat_peak, psf):
    """Matched-window centroids of a trailed / elongated PSF; returns (out, keep, n_sharp, n_streak, n_broad);
    the light in a saturated star's wings counts as broad."""
    out = measure_windowed(ctx, cands, sat_peak, psf)
    sharp, streak = shape_tests_windowed(out, psf)
    ok = out.ok & (out.flux > 0)
    wings = in_saturated_wings(out, psf)
    return out, ~(sharp | streak | wings), int((sharp & ok).sum()), int((streak & ok).sum()), int((wings & ok).sum())


def _select(out, keep, shape, min_snr, border_px, counts) -> Detections:
    """Valid, deduplicated detections inside the border, brightest first."""
    h, w = shape
    valid = keep & out.ok & (out.flux > 0) & (out.snr >= min_snr)
    lo = -0.5 + border_px
    valid &= (out.x > lo) & (out.x < w - 0.5 - border_px) & (out.y > lo) & (out.y < h - 0.5 - border_px)
    valid &= out.shift <= out.max_shift
    idx = np.flatnonzero(valid)
    idx = idx[np.argsort(-out.flux[idx], kind="stable")]
    idx = _dedupe(out.x[idx], out.y[idx], idx, min_dist_px=_SAME_STAR_PX)
    if idx.size == 0:
        return Detections.empty(**counts)
    return _assemble(out, idx, shape, counts)


def _screen_artefacts(img: np.ndarray, grid, cands: Candidates, psf: PsfModel) -> tuple[Candidates, np.ndarray, int]:
    """Reject candidates sharper than the PSF before fitting, mask their pixels, rescue stars under them.

    Returns the remaining candidates, the artefact pixel mask and the number rejected.
    """
    lvl = grid.level_points(cands.x_px, cands.y_px)
    sig = grid.sigma_points(cands.x_px, cands.y_px)
    ratios = psf.ratios
    pre_sharp, xpk, ypk = sharp_peaks(img, lvl, sig, cands.x_px, cands.y_px, psf_ratios=ratios)
    art = artefact_mask(img.shape, img, lvl[pre_sharp], sig[pre_sharp], xpk[pre_sharp], ypk[pre_sharp], psf_ratios=ratios)
    n_rejected = int(pre_sharp.sum())
    keep = ~pre_sharp
    x_new, y_new = cands.x_px.copy(), cands.y_px.copy()
    # a star under a hot pixel / cosmic ray: keep a candidate on its unmasked light (a star of an
    # undersampled PSF has too little light beside a hit for that: its "light" is the track's)
    sel = np.flatnonzero(pre_sharp) if psf.orth_ratio >= RESCUE_MIN_ORTH_RATIO else np.zeros(0, dtype=np.int64)
    under, xu, yu = light_beside_artefacts(img, art, lvl[sel], sig[sel], xpk[sel], ypk[sel])
    keep[sel[under]] = True
    x_new[sel[under]], y_new[sel[under]] = xu[under], yu[under]
    if under.any() and (~pre_sharp).any():
        # a rescued peak next to another candidate is that candidate's light
        near = any_within(np.column_stack([cands.x_px, cands.y_px])[~pre_sharp], np.column_stack([xu[under], yu[under]]),
                          _RESCUE_NEIGHBOUR_PX)
        keep[sel[under][near]] = False
    # peaks lying on another candidate's artefact pixels are part of that artefact
    on_art = art[cands.y_px, cands.x_px] & ~pre_sharp
    n_rejected += int(on_art.sum())
    keep &= ~on_art
    moved = Candidates(x_new, y_new, cands.height_adu, cands.region, cands.n_regions, cands.n_streak_regions)
    out = _subset(moved, keep)
    return _subset(out, _dedupe_candidates(out, min_dist_px=_SAME_PEAK_PX)), art, n_rejected


def _assemble(out: CandidateFits, idx: np.ndarray, shape: tuple[int, int], counts: dict) -> Detections:
    """Detections from the fit results ``out`` at indices ``idx`` (sorted), with flags."""
    h, w = shape
    xy = np.column_stack([out.x[idx], out.y[idx]])
    sig = out.sigma[idx]
    flags = np.where(out.saturated[idx], SATURATED, 0)
    margin = _EDGE_SIGMAS * sig
    at_edge = (xy[:, 0] - margin < -0.5) | (xy[:, 0] + margin > w - 0.5) | (xy[:, 1] - margin < -0.5) | (xy[:, 1] + margin > h - 0.5)
    flags |= np.where(at_edge | out.masked_core[idx], EDGE, 0)
    if len(idx) > 1:
        pairs = pairs_within(xy, _BLEND_RADIUS_SIGMA * float(median(sig)))
        blended = np.zeros(len(idx), dtype=bool)
        blended[pairs.ravel()] = True
        flags |= np.where(blended, BLENDED, 0)
    return Detections(
        xy_px=xy,
        flux=out.flux[idx],
        snr=out.snr[idx],
        flags=flags.astype(np.int64),
        xy_err_px=np.column_stack([out.ex[idx], out.ey[idx]]),
        sigma_px=sig,
        **counts,
    )


def _split_blends(ctx, out, keep, psf_sigma_px, min_snr):
    """Try two-star fits on single fits with a companion in the residual, or
    broad and elongated ones; replace the accepted ones by the pairs."""
    sigma_psf = psf_sigma_from_fits(out, min_count=_SPLIT_MIN_PSF_STARS)
    if sigma_psf is None and psf_sigma_px is not None:
        sigma_psf = float(psf_sigma_px)
    with np.errstate(invalid="ignore", divide="ignore"):
        elong = out.major / out.minor
        companion = (out.rp_z > _COMPANION_Z) & (out.rp_frac > _COMPANION_FRAC)
        broad = (elong > _SPLIT_ELONGATION) & (out.sigma > _SPLIT_BROADENING * sigma_psf) if sigma_psf is not None else False
    cand = keep & out.ok & ~out.saturated & (out.snr > _SPLIT_MIN_SNR) & (companion | broad)
    cand &= out.shift <= out.max_shift
    split = split_blends(ctx, out, np.flatnonzero(cand), sigma_psf, min_snr)
    if split.index.size == 0:
        return out, keep
    new = out.with_pairs(split)
    keep = np.concatenate([keep, np.ones(split.x.size, dtype=bool)])
    keep[split.index] = False
    return new, keep


def _floor_noise(mesh: BackgroundMesh, spread: float) -> BackgroundMesh:
    """Replace zero noise (noise-free synthetic data) by a tiny positive floor."""
    sig = mesh.sigma_binned
    if np.all(sig > 0):
        return mesh
    floor = max(float(np.max(sig)), 1e-4 * spread, 1e-6)
    return BackgroundMesh(mesh.level_binned, np.where(sig > 0, sig, floor), mesh.centres_u, mesh.centres_v, mesh.shape_binned)


def _dedupe_candidates(c: Candidates, min_dist_px: float) -> np.ndarray:
    """Keep mask dropping the lower of two candidate peaks closer than ``min_dist_px``."""
    n = c.x_px.size
    keep = np.ones(n, dtype=bool)
    if n < 2:
        return keep
    order = np.argsort(-c.height_adu, kind="stable")
    kept = _dedupe(c.x_px[order].astype(float), c.y_px[order].astype(float), order, min_dist_px)
    keep[:] = False
    keep[kept] = True
    return keep


def _dedupe(x: np.ndarray, y: np.ndarray, idx: np.ndarray, min_dist_px: float) -> np.ndarray:
    """Drop fainter duplicates (``idx`` sorted brightest first) closer than ``min_dist_px``."""
    if idx.size < 2:
        return idx
    pairs = pairs_within(np.column_stack([x, y]), min_dist_px)
    if pairs.size == 0:
        return idx
    drop = np.zeros(idx.size, dtype=bool)
    for i, j in sorted(map(tuple, np.sort(pairs, axis=1))):
        if not drop[i]:
            drop[j] = True
    return idx[~drop]


def _subset(c: Candidates, keep: np.ndarray) -> Candidates:
    return Candidates(c.x_px[keep], c.y_px[keep], c.height_adu[keep], c.region[keep], c.n_regions, c.n_streak_regions)


def _effective_gain(mesh: BackgroundMesh) -> float:
    """Gain (e/ADU) implied by the sky if its noise were pure shot noise (an upper bound)."""
    level, noise = mesh.level_adu, mesh.noise_adu
    if level > 0 and noise > 0:
        return max(level / noise**2, 1e-3)
    return 1.0


def _shape_filter(res, sharp_sigma_px, thin_sigma_px, max_elongation, sat_ring_limit):
    """Apply the shape tests; returns (n_sharp, n_streak, keep mask)."""
    significant = res.snr >= _MIN_SNR_MOMENTS
    cores = SaturatedCores(res.sat_npix, res.sat_ring, res.sat_elong)
    limits = ShapeLimits(sharp_sigma_px=sharp_sigma_px, thin_sigma_px=thin_sigma_px, max_elongation=max_elongation,
                         sat_ring_limit=sat_ring_limit)
    sharp, streak = classify_shapes(res.sigma, res.major, res.minor, significant, res.saturated, cores, limits)
    ok = res.ok & (res.flux > 0)
    return int((sharp & ok).sum()), int((streak & ok).sum()), ~(sharp | streak)
