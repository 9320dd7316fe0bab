"""Per-candidate measurements: the record the fits write and the selection reads.

Pixel convention: 0-based, (0, 0) is the centre of the first pixel, x = column,
y = row (``img[y, x]``).
"""

from __future__ import annotations

from dataclasses import dataclass, fields

import numpy as np

__all__ = ["CandidateFits", "SplitPairs"]


@dataclass(eq=False)
class CandidateFits:
    """Measurements of N candidates, one (N,) array per quantity.

    Not frozen: the measuring steps fill the arrays in place (rows of a batch,
    refined centroids); the fields themselves are never rebound after a step.

    Attributes
    ----------
    x, y : fitted centre (px).
    flux : fitted (or aperture) flux, ADU above the background.
    sigma : fitted PSF sigma (px).
    snr : flux / flux error.
    ex, ey : 1-sigma centroid errors (px).
    major, minor, theta : windowed second-moment axes (px) and major-axis angle (rad) of the
        star's own light (round PSFs).
    shift, max_shift : distance of the fit from its start and the most it may move (px).
    rp_x, rp_y, rp_z, rp_frac : strongest residual peak of a single fit: position, significance
        and height relative to the star's (a companion the segmentation did not resolve).
    ok : the fit converged with finite, small centroid errors.
    saturated : the star's peak (or core) is saturated.
    masked_core : bad pixels within 2 sigma of the centre.
    sat_npix, sat_ring, sat_elong : shape of a saturated core (pixels, ring ratio, elongation).
    cand_major, cand_minor : adaptive-moment axes (px) of an elongated-PSF candidate.
    """

    x: np.ndarray
    y: np.ndarray
    flux: np.ndarray
    sigma: np.ndarray
    snr: np.ndarray
    ex: np.ndarray
    ey: np.ndarray
    major: np.ndarray
    minor: np.ndarray
    theta: np.ndarray
    shift: np.ndarray
    rp_x: np.ndarray
    rp_y: np.ndarray
    rp_z: np.ndarray
    rp_frac: np.ndarray
    ok: np.ndarray
    saturated: np.ndarray
    masked_core: np.ndarray
    max_shift: np.ndarray
    sat_npix: np.ndarray
    sat_ring: np.ndarray
    sat_elong: np.ndarray
    cand_major: np.ndarray
    cand_minor: np.ndarray

    @classmethod
    def blank(cls, n: int) -> "CandidateFits":
        """N rows not measured yet: NaN values, ``ok``/``saturated``/``masked_core`` False, no
        saturated core (0 pixels, ring and elongation 1)."""
        nan = {f.name: np.full(n, np.nan) for f in fields(cls)}
        nan.update(
            ok=np.zeros(n, dtype=bool), saturated=np.zeros(n, dtype=bool), masked_core=np.zeros(n, dtype=bool),
            sat_npix=np.zeros(n, dtype=np.int64), sat_ring=np.ones(n), sat_elong=np.ones(n),
        )
        return cls(**nan)

    def __len__(self) -> int:
        return len(self.x)

    def arrays(self):
        """(name, array) of every field, in field order."""
        return ((f.name, getattr(self, f.name)) for f in fields(self))

    def set_rows(self, rows: np.ndarray, other: "CandidateFits") -> None:
        """Overwrite rows ``rows`` of every field by ``other``'s (one row each)."""
        for name, arr in self.arrays():
            arr[rows] = getattr(other, name)

    def with_pairs(self, pairs: "SplitPairs") -> "CandidateFits":
        """These rows followed by the 2M stars of ``pairs``: their fitted values, ``ok``, no shift
        and no shift limit, other quantities unmeasured (NaN, False, 0)."""
        m = pairs.x.size
        new = {}
        for name, arr in self.arrays():
            if name in SplitPairs.STAR_FIELDS:
                extra = getattr(pairs, name)
            elif arr.dtype == bool:
                extra = np.zeros(m, dtype=bool) | (name == "ok")
            elif name in ("shift", "sat_npix"):
                extra = np.zeros(m, dtype=arr.dtype)
            else:
                extra = np.full(m, np.nan if arr.dtype.kind == "f" else 0, dtype=arr.dtype)
            new[name] = np.concatenate([arr, extra])
        out = CandidateFits(**new)
        out.max_shift[-m:] = np.inf
        out.shift[-m:] = 0.0
        return out


@dataclass(frozen=True)
class SplitPairs:
    """Accepted two-star fits of :func:`dzc.detection.measure.split_blends`.

    Attributes
    ----------
    index : (M,) candidates replaced by a pair.
    x, y, flux, snr, ex, ey, sigma : (2M,) the two stars of each pair, in ``index`` order.
    """

    STAR_FIELDS = ("x", "y", "flux", "snr", "ex", "ey", "sigma")

    index: np.ndarray
    x: np.ndarray
    y: np.ndarray
    flux: np.ndarray
    snr: np.ndarray
    ex: np.ndarray
    ey: np.ndarray
    sigma: np.ndarray
