"""Independent renderer of star frames for the detector's PSF-family tests and benchmark.

Written independently of :mod:`dzc.detection` (whose fitter models pixel-integrated
Gaussians) and of :mod:`dzc.simulate.render`: every star is an analytic profile
(Gaussian, Moffat, elliptical Gaussian, comatic mixture) evaluated on an
oversampled sub-pixel grid (``OVERSAMPLE`` x ``OVERSAMPLE`` points per pixel,
averaged), so the pixel values are the profile integrated over each pixel.

Pixel convention: 0-based, (0, 0) is the centre of the first pixel, x = column,
y = row; pixel i covers [i - 0.5, i + 0.5].

* Elliptical PSFs: Gaussian in axes rotated by ``angle_deg``.
* Coma: a core plus a fan of wider, fainter Gaussians displaced along one
  direction; the *truth* of a comatic star is the light barycentre of its PSF
  (:meth:`Family.barycentre_offset_px`, analytic).  A detector may measure a
  constant offset from it (the peak is not the barycentre); the frame's affine
  plate fit absorbs a constant offset, so centroid errors of comatic frames are
  compared after removing the frame's mean offset.
* Earth-rotation trails: the sum of ``n`` sub-exposures along the segment from
  the star's position at exposure start to its position at exposure end (both
  computed by the simulator), centred on the mid-exposure position; the truth
  of a trailed star is its mid-exposure position.
* Saturation: clipping at ``saturation_adu``.
* 2x2 binned frames: stars rendered at twice the resolution (PSF twice as wide
  in fine pixels) and summed over 2x2 blocks; fine pixel ``i`` belongs to
  binned pixel ``i // 2``, so binned ``u`` is fine ``2 u + 0.5``.
* Sky (level + linear gradient), sky and read noise as normal variates (the
  normal approximation of Poisson at >= 100 e), Poisson noise of the stars,
  hot pixels, cosmic rays (1-3 pixel hits and 1-px wide tracks 4-15 px long),
  one bright star with an extended halo (not a catalog star).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

ZERO_POINT_MAG = 19.3  # 1 e/s at this magnitude
SKY_E_PER_S = 800.0
READ_NOISE_E = 10.0
GAIN_E_PER_ADU = 0.8
BIAS_ADU = 500.0
OVERSAMPLE = 5
#: sub-exposures per pixel of trail length (plus one)
TRAIL_STEPS_PER_PX = 2
#: Stars from this true SNR up get a Cramer-Rao bound.
CRLB_MIN_SNR = 50.0
COMA_FAN = ((0.35, 0.7, 1.4), (0.2, 1.5, 1.9), (0.1, 2.4, 2.5))  # (weight, shift / sigma, width / sigma)


@dataclass(frozen=True)
class Family:
    """One PSF family: profile, sampling, exposure and the frame's artefacts."""

    name: str
    profile: str = "gauss"  # gauss | moffat | elliptical | coma
    sigma_px: float = 1.5  # Gaussian sigma (minor axis for elliptical), detector pixels
    fwhm_px: float = 2.5  # Moffat
    beta: float = 2.5  # Moffat
    axis_ratio: float = 1.0  # elliptical: major / minor sigma
    angle_deg: float = 30.0  # elliptical major axis / coma direction, from +x toward +y
    exposure_s: float = 1.0
    trailed: bool = False  # Earth rotation during the exposure (no tracking)
    lat_deg: float = 34.25
    saturation_adu: float = 65535.0
    binned: bool = False
    mag_offset: float = 0.0  # brighter frames (saturation family)
    hot_pixels: int = 150
    cosmic_rays: int = 30
    halo_star: bool = True
    oversample: int = OVERSAMPLE

    @property
    def fine_scale(self) -> int:
        return 2 if self.binned else 1

    def barycentre_offset_px(self) -> np.ndarray:
        """Light barycentre of the PSF relative to the profile origin (coma only; else 0)."""
        if self.profile != "coma":
            return np.zeros(2)
        w = np.array([1.0] + [c[0] for c in COMA_FAN])
        s = np.array([0.0] + [c[1] for c in COMA_FAN]) * self.sigma_px
        a = np.deg2rad(self.angle_deg)
        return (w * s).sum() / w.sum() * np.array([np.cos(a), np.sin(a)])

    def half_size_px(self) -> int:
        """Stamp half-size on the fine grid (without the trail)."""
        s = self.sigma_px * max(self.axis_ratio, 1.0) * self.fine_scale
        if self.profile == "moffat":
            alpha = self.fwhm_px / (2.0 * np.sqrt(2.0 ** (1.0 / self.beta) - 1.0)) * self.fine_scale
            # radius holding all but ~1e-3 of the light
            return int(min(np.ceil(alpha * np.sqrt(1e-3 ** (-1.0 / (self.beta - 1.0)) - 1.0)), 40 * self.fine_scale))
        if self.profile == "coma":
            s *= 4.0
        return int(np.ceil(5.0 * s)) + 1


FAMILIES = (
    Family("gauss-0.35", sigma_px=0.35, oversample=11),
    Family("gauss-0.5", sigma_px=0.5, oversample=11),
    Family("gauss-1.7", sigma_px=1.7),
    Family("gauss-4", sigma_px=4.0, exposure_s=2.0),
    Family("moffat-b2", profile="moffat", fwhm_px=3.0, beta=2.0),
    Family("moffat-b5", profile="moffat", fwhm_px=2.5, beta=5.0),
    Family("elliptical", profile="elliptical", sigma_px=1.1, axis_ratio=1.8, angle_deg=35.0),
    Family("coma", profile="coma", sigma_px=1.0, angle_deg=-60.0),
    Family("trail-6", profile="moffat", fwhm_px=2.5, beta=2.5, exposure_s=2.0, trailed=True, lat_deg=50.0),
    Family("trail-20", sigma_px=1.0, exposure_s=5.0, trailed=True, lat_deg=34.25),
    Family("saturated", sigma_px=1.2, saturation_adu=16383.0, mag_offset=-2.0),
    Family("binned-2x2", sigma_px=0.7, binned=True),
)


def family(name: str) -> Family:
    """The family called ``name`` (KeyError if unknown)."""
    for fam in FAMILIES:
        if fam.name == name:
            return fam
    raise KeyError(name)


def profile_values(fam: Family, dx: np.ndarray, dy: np.ndarray) -> np.ndarray:
    """Unnormalised surface brightness at offsets (dx, dy) in fine pixels from the profile origin."""
    s = fam.sigma_px * fam.fine_scale
    if fam.profile == "gauss":
        return np.exp(-0.5 * (dx * dx + dy * dy) / (s * s))
    if fam.profile == "moffat":
        alpha = fam.fwhm_px * fam.fine_scale / (2.0 * np.sqrt(2.0 ** (1.0 / fam.beta) - 1.0))
        return (1.0 + (dx * dx + dy * dy) / (alpha * alpha)) ** (-fam.beta)
    a = np.deg2rad(fam.angle_deg)
    u = dx * np.cos(a) + dy * np.sin(a)  # along the major axis / coma direction
    v = -dx * np.sin(a) + dy * np.cos(a)
    if fam.profile == "elliptical":
        return np.exp(-0.5 * ((u / (s * fam.axis_ratio)) ** 2 + (v / s) ** 2))
    if fam.profile == "coma":
        out = np.exp(-0.5 * (u * u + v * v) / (s * s)) / (s * s)
        for w, shift, width in COMA_FAN:
            sw = width * s
            out = out + w * np.exp(-0.5 * ((u - shift * s) ** 2 + v * v) / (sw * sw)) / (sw * sw)
        return out
    raise ValueError(f"unknown profile {fam.profile!r}")


def render_stamp(fam: Family, x_fine: float, y_fine: float, trail_fine: np.ndarray) -> tuple[np.ndarray, int, int]:
    """Unit-flux stamp on the fine grid; returns (stamp, x0, y0) of its first pixel.

    ``trail_fine`` is the (dx, dy) displacement over the exposure; sub-exposures
    are spread evenly over it, centred on (x_fine, y_fine).
    """
    trail_len = float(np.hypot(*trail_fine))
    half = fam.half_size_px() + int(np.ceil(0.5 * trail_len)) + 1
    step = fam.fine_scale
    x0 = (int(np.floor(x_fine + 0.5)) - half) // step * step  # aligned to the 2x2 blocks when binned
    y0 = (int(np.floor(y_fine + 0.5)) - half) // step * step
    n = (2 * half + 2) // step * step + step
    os_ = fam.oversample
    sub = (np.arange(n * os_) + 0.5) / os_ - 0.5  # sub-pixel sample positions, pixel units
    n_t = 1 if trail_len == 0 else int(np.ceil(trail_len * TRAIL_STEPS_PER_PX)) + 1
    ts = (np.arange(n_t) + 0.5) / n_t - 0.5
    acc = np.zeros((n * os_, n * os_))
    for t in ts:
        cx = x_fine + t * trail_fine[0] - x0
        cy = y_fine + t * trail_fine[1] - y0
        acc += profile_values(fam, sub[None, :] - cx, sub[:, None] - cy)
    stamp = acc.reshape(n, os_, n, os_).sum(axis=(1, 3))
    return stamp / stamp.sum(), x0, y0


def _bin2(a: np.ndarray) -> np.ndarray:
    return a.reshape(a.shape[0] // 2, 2, a.shape[1] // 2, 2).sum(axis=(1, 3))


@dataclass
class RenderedFamilyFrame:
    """A rendered frame and its truth (detector pixel coordinates)."""

    data_adu: np.ndarray
    true_xy_px: np.ndarray  # (N, 2) PSF barycentre (coma) / mid-exposure position (trails)
    true_flux_e: np.ndarray
    true_snr: np.ndarray  # PSF-photometry SNR of the noiseless star
    saturated: np.ndarray  # the star's brightest pixel reached saturation
    hot_xy_px: np.ndarray
    cosmic_xy_px: np.ndarray  # every pixel a cosmic ray touched
    halo_xy_px: np.ndarray  # (1, 2) or (0, 2): the bright non-catalog star
    crlb_px: np.ndarray  # radial Cramer-Rao bound of the centroid (NaN below CRLB_MIN_SNR)
    trail_px: np.ndarray = field(default_factory=lambda: np.zeros(2))


def _sky(rng, shape, sky_e, grad):
    h, w = shape
    xs = (np.arange(w, dtype=np.float32) - (w - 1) / 2) * np.float32(grad[0])
    ys = (np.arange(h, dtype=np.float32) - (h - 1) / 2) * np.float32(grad[1])
    img = rng.standard_normal((h, w), dtype=np.float32)
    sky = ys[:, None] + (xs + np.float32(sky_e))[None, :]
    img *= np.sqrt(sky + np.float32(READ_NOISE_E**2))
    img += sky
    return img


def _cosmic_rays(rng, img, n) -> np.ndarray:
    h, w = img.shape
    pix = []
    for k in range(n):
        cx, cy = rng.uniform(10, w - 10), rng.uniform(10, h - 10)
        length = rng.integers(1, 4) if k % 2 == 0 else rng.uniform(4, 15)
        a = rng.uniform(0, np.pi)
        t = np.arange(int(np.ceil(length))) - 0.5 * (length - 1)
        pts = np.unique(np.rint(np.column_stack([cx + t * np.cos(a), cy + t * np.sin(a)])).astype(int), axis=0)
        img[pts[:, 1], pts[:, 0]] += rng.uniform(800, 2e4, len(pts)).astype(np.float32)
        pix.append(pts)
    return np.vstack(pix) if pix else np.zeros((0, 2), int)


def render_family_frame(
    fam: Family, xy_px: np.ndarray, mag: np.ndarray, trail_px: np.ndarray, shape_px: tuple[int, int], seed: int
) -> RenderedFamilyFrame:
    """Render a (height, width) uint16 frame of stars at ``xy_px`` (mid-exposure, detector pixels).

    ``trail_px`` (N, 2) is each star's displacement over the exposure (zeros when tracked).
    """
    rng = np.random.default_rng(seed)
    h, w = shape_px
    sky_e = SKY_E_PER_S * fam.exposure_s * fam.fine_scale**2
    img = _sky(rng, (h, w), sky_e, tuple(rng.uniform(-0.05, 0.05, 2) * fam.exposure_s))
    flux = fam.exposure_s * 10.0 ** (-0.4 * (np.asarray(mag, float) + fam.mag_offset - ZERO_POINT_MAG))
    halo = np.zeros((0, 2))
    if fam.halo_star:
        halo = rng.uniform(300, min(h, w) - 300, (1, 2))
    pos = np.vstack([xy_px, halo])
    fluxes = np.r_[flux, np.full(len(halo), 3e6 * fam.exposure_s)]
    trails = np.vstack([trail_px, np.zeros((len(halo), 2)) if not len(trail_px) else np.repeat(np.median(trail_px, 0)[None], len(halo), 0)])
    bary = fam.barycentre_offset_px()
    snr = np.zeros(len(pos))
    crlb = np.full(len(pos), np.nan)
    sat = np.zeros(len(pos), bool)
    noise_var = sky_e + READ_NOISE_E**2
    for i, ((x, y), f) in enumerate(zip(pos, fluxes)):
        # profile origin such that the barycentre (coma) lands on the true position
        xf, yf = (x - bary[0]) * fam.fine_scale + (fam.fine_scale - 1) * 0.5, (y - bary[1]) * fam.fine_scale + (fam.fine_scale - 1) * 0.5
        p, x0, y0 = render_stamp(fam, xf, yf, np.asarray(trails[i]) * fam.fine_scale)
        if fam.binned:
            p, x0, y0 = _bin2(p), x0 // 2, y0 // 2
        snr[i] = f / np.sqrt(f + noise_var / np.sum(p * p))
        if i < len(xy_px) and snr[i] >= CRLB_MIN_SNR:
            crlb[i] = _crlb_radial(fam, xf, yf, trails[i], f, noise_var, p.shape)
        xa, ya = max(x0, 0), max(y0, 0)
        xb, yb = min(x0 + p.shape[1], w), min(y0 + p.shape[0], h)
        if xa >= xb or ya >= yb:
            continue
        lam = f * p[ya - y0 : yb - y0, xa - x0 : xb - x0]
        img[ya:yb, xa:xb] += rng.poisson(lam).astype(np.float32)
        if i == len(pos) - len(halo) and len(halo):  # the halo: 3 % of the light in a wide Gaussian
            _add_halo(rng, img, x, y, 0.03 * f)
    hot = np.column_stack([rng.integers(0, w, fam.hot_pixels), rng.integers(0, h, fam.hot_pixels)])
    img[hot[:, 1], hot[:, 0]] += np.exp(rng.uniform(np.log(500.0), np.log(1e5), fam.hot_pixels)).astype(np.float32)
    cr = _cosmic_rays(rng, img, fam.cosmic_rays)
    img = img / np.float32(GAIN_E_PER_ADU) + np.float32(BIAS_ADU)
    np.rint(img, out=img)
    np.clip(img, 0, fam.saturation_adu, out=img)
    data = img.astype(np.uint16)
    n = len(xy_px)
    for i in range(n):  # the star's brightest pixel reached saturation
        ix, iy = int(np.clip(np.rint(pos[i, 0]), 1, w - 2)), int(np.clip(np.rint(pos[i, 1]), 1, h - 2))
        sat[i] = data[iy - 1 : iy + 2, ix - 1 : ix + 2].max() >= fam.saturation_adu
    return RenderedFamilyFrame(data, np.asarray(xy_px, float), flux, snr[:n], sat[:n], hot, cr, halo, crlb[:n],
                               np.asarray(trail_px))


def _crlb_radial(fam, xf, yf, trail, flux_e, noise_var, shape, h_px=0.05) -> float:
    """Radial Cramer-Rao bound (px) of a star's centroid: sqrt of the trace of the inverse Fisher
    matrix of (x, y) (flux and sky known), Poisson + sky + read noise, from stamps rendered at
    +-h_px (detector pixels)."""
    hf = h_px * fam.fine_scale
    grads = []
    for ddx, ddy in ((hf, 0.0), (0.0, hf)):
        pp = [render_stamp(fam, xf + s * ddx, yf + s * ddy, np.asarray(trail) * fam.fine_scale)[0] for s in (1, -1)]
        if fam.binned:
            pp = [_bin2(q) for q in pp]
        grads.append(flux_e * (pp[0] - pp[1]) / (2.0 * h_px))
    p0 = render_stamp(fam, xf, yf, np.asarray(trail) * fam.fine_scale)[0]
    if fam.binned:
        p0 = _bin2(p0)
    var = flux_e * p0 + noise_var
    fis = np.array([[np.sum(a * b / var) for b in grads] for a in grads])
    return float(np.sqrt(np.trace(np.linalg.inv(fis))))


def _add_halo(rng, img, x, y, flux_e, sigma_px=25.0):
    h, w = img.shape
    r = int(4 * sigma_px)
    x0, y0 = int(x) - r, int(y) - r
    yy, xx = np.mgrid[y0 : y0 + 2 * r + 1, x0 : x0 + 2 * r + 1]
    lam = np.exp(-0.5 * ((xx - x) ** 2 + (yy - y) ** 2) / sigma_px**2)
    lam *= flux_e / lam.sum()
    img[y0 : y0 + 2 * r + 1, x0 : x0 + 2 * r + 1] += rng.poisson(lam).astype(np.float32)


# --- true star positions from the cycle simulator ---------------------------------


def sep_winpos(data: np.ndarray) -> np.ndarray:
    """The reference the detector is compared with, as sep users measure: sep.Background + sep.extract
    + sep.flux_radius + sep.winpos (window from the half-light radius); (N, 2) centroids."""
    import sep

    d = np.asarray(data, np.float32)
    bkg = sep.Background(d)
    sub = d - bkg
    obj = sep.extract(sub, 1.5, err=bkg.globalrms)
    r, _ = sep.flux_radius(sub, obj["x"], obj["y"], 6.0 * obj["a"], 0.5, normflux=obj["flux"], subpix=5)
    x, y, _ = sep.winpos(sub, obj["x"], obj["y"], 2.0 / 2.35 * r)
    return np.column_stack([x, y])


def sim_spec(fam: Family, seed: int, **kw):
    """CycleSpec of a one-frame cycle for ``fam`` (binned frames: 2x larger pixels)."""
    from dzc.simulate import CycleSpec

    rng = np.random.default_rng(seed)
    size = 4096
    return CycleSpec(
        lat_deg=fam.lat_deg, lon_deg=float(rng.uniform(-180, 180)), n_frames=1,
        start_utc=f"2025-{rng.integers(1, 13):02d}-{rng.integers(1, 28):02d}T{rng.integers(0, 24):02d}:{rng.integers(0, 60):02d}:00",
        rotations_deg=(float(rng.uniform(0, 360)),), centroid_noise_px=0.0, missing_fraction=0.0,
        false_fraction=0.0, width_px=size, height_px=size, pixel_size_um=9.0 * fam.fine_scale, seed=seed, **kw,
    )


def family_truth(fam: Family, seed: int):
    """(sim, xy_mid, mag, trail) for ``fam``: the simulated frame, its stars' mid-exposure
    positions and magnitudes, and each star's displacement from exposure start to end."""
    from dataclasses import replace

    from astropy.time import Time, TimeDelta

    from dzc.simulate import simulate_cycle

    def _iso_plus(iso, seconds):
        return (Time(iso, format="isot", scale="utc") + TimeDelta(seconds, format="sec")).isot

    spec = sim_spec(fam, seed)
    sim = simulate_cycle(spec)
    fr = sim.frames[0]
    real = fr.true_id > 0
    ids, xy, mag = fr.true_id[real], fr.true_xy_px[real], fr.true_mag[real]
    trail = np.zeros_like(xy)
    if fam.trailed:
        ends = []
        for sign in (-0.5, 0.5):
            s2 = simulate_cycle(replace(spec, start_utc=_iso_plus(spec.start_utc, sign * fam.exposure_s)))
            f2 = s2.frames[0]
            lut = {int(i): p for i, p in zip(f2.true_id, f2.true_xy_px) if i}
            ends.append(np.array([lut.get(int(i), (np.nan, np.nan)) for i in ids]))
        trail = ends[1] - ends[0]
        ok = np.isfinite(trail).all(axis=1)
        trail[~ok] = np.nanmedian(trail[ok], axis=0)
    return sim, xy, mag, trail
