"""Detection on every PSF family real zenith cameras produce (issue 9), from an independent renderer.

Frames (4096 x 4096, uint16, bias, sky + gradient, Poisson + read noise, hot
pixels, cosmic rays, one bright star with a halo) come from
:mod:`tests.psf_families`, which renders analytic profiles on an oversampled
grid (not the detector's pixel-integrated Gaussian, not dzc.simulate.render);
the stars are those the cycle simulator puts in the field, so the frames can
be identified against the catalog.  ``detect_stars`` runs with its defaults
(only ``saturation_adu`` where the frame saturates below 65535).

Pixel convention: 0-based, (0, 0) is the centre of the first pixel, x = column,
y = row.  Tolerances in pixels (PX).  Centroid errors are radial; "rms at SNR
>= 50" is over the unsaturated stars whose true PSF-photometry SNR is >= 50.
Comatic frames are compared after removing the frame's mean offset (the truth
is the PSF's light barycentre; a constant offset is absorbed by the plate fit).
"""

from __future__ import annotations

import functools

import numpy as np
import pytest
from scipy.spatial import cKDTree

from dzc.astrometry import instant_from_iso
from dzc.catalog import load_catalog
from dzc.detection import SATURATED, detect_stars
from dzc.identification import field_stars, identify_frame
from dzc.units import PX

from psf_families import FAMILIES, family, family_truth, render_family_frame, sep_winpos

SHAPE = (4096, 4096)
SEED = 7
#: Done-means of issue 9: centroid rms at SNR >= 50.
RMS_TARGET_PX = 0.05 * PX
#: Where the Cramer-Rao bound of the stars itself exceeds the target (wide PSFs, long trails), the rms
#: must stay within this factor of the bound instead.
CRLB_FACTOR = 1.5
#: "At least as good as sep": on one frame (~25 stars at SNR >= 50) the rms of two near-optimal
#: centroiders differs by up to ~20 % from the noise alone (the benchmark averages more frames).
SEP_PARITY = 1.25
#: Identified fraction of the true stars (the issue's 90 %); the identifier gets the detections'
#: own centroid errors, so the faint stars of a broad PSF (0.3-0.5 px noise) are not screened out.
ID_FRACTION = 0.9
#: PSFs this sharp (Gaussian sigma, px) make faint hot pixels look like faint stars.
UNDERSAMPLED_SIGMA_PX = 0.5
UNDERSAMPLED_MAX_ARTEFACTS = 4


def _sep_winpos(data: np.ndarray) -> np.ndarray:
    """:func:`psf_families.sep_winpos`, skipped where sep is not installed."""
    pytest.importorskip("sep")
    return sep_winpos(data)


@functools.lru_cache(maxsize=None)
def _case(name: str):
    fam = family(name)
    sim, xy, mag, trail = family_truth(fam, SEED)
    fr = render_family_frame(fam, xy, mag, trail, SHAPE, SEED)
    kw = {} if fam.saturation_adu == 65535.0 else {"saturation_adu": fam.saturation_adu}
    det = detect_stars(fr.data_adu, **kw)
    return fam, sim, fr, det


def _match_radius_px(fam) -> float:
    """Detections within this of a true star are that star: 1 px, or the PSF sigma for wide PSFs."""
    return max(1.0, fam.sigma_px if fam.profile == "gauss" else 1.0)


def _errors(xy_found: np.ndarray, fr, radius_px: float, remove_mean: bool):
    """Found mask per true star and radial error vectors (NaN where not found)."""
    err = np.full(fr.true_xy_px.shape, np.nan)
    if len(xy_found) == 0:
        return np.zeros(len(err), bool), err
    d, j = cKDTree(xy_found).query(fr.true_xy_px)
    found = d < radius_px
    err[found] = xy_found[j[found]] - fr.true_xy_px[found]
    if remove_mean:
        err -= np.nanmean(err[(fr.true_snr >= 50) & found], axis=0)
    return found, err


def _rms_hi(err, fr) -> float:
    hi = (fr.true_snr >= 50) & ~fr.saturated & np.isfinite(err[:, 0])
    return float(np.sqrt(np.mean(np.sum(err[hi] ** 2, axis=1))))


@pytest.mark.parametrize("name", [f.name for f in FAMILIES])
def test_family_detected_as_well_as_sep_and_centroids_at_target(name):
    fam, sim, fr, det = _case(name)
    radius = _match_radius_px(fam)
    found, err = _errors(det.xy_px, fr, radius, fam.profile == "coma")
    sep_found, sep_err = _errors(_sep_winpos(fr.data_adu), fr, radius, fam.profile == "coma")
    assert found.mean() >= 0.9
    assert found.sum() >= sep_found.sum() - 1  # at least as complete as sep (one star of slack for a blend)
    rms, rms_sep = _rms_hi(err, fr), _rms_hi(sep_err, fr)
    hi = (fr.true_snr >= 50) & ~fr.saturated
    bound = float(np.sqrt(np.nanmean(fr.crlb_px[hi] ** 2)))
    assert rms <= max(RMS_TARGET_PX, CRLB_FACTOR * bound), (rms, bound)
    assert rms <= SEP_PARITY * rms_sep, (rms, rms_sep)
    # saturated stars: found, flagged, centred on their wings
    sat = fr.saturated & found
    if sat.any():
        d, j = cKDTree(det.xy_px).query(fr.true_xy_px[sat])
        assert np.all(det.flags[j] & SATURATED)
        assert np.sqrt(np.mean(d**2)) <= 0.5 * PX


@pytest.mark.parametrize("name", [f.name for f in FAMILIES])
def test_family_detected_the_same_from_uint16_and_float32(name):
    """``dzc solve`` hands the detector the frames' native uint16 pixels (``keep_integers``): the
    detections are those of the same frame as float32, bit for bit, on every PSF family."""
    fam, _sim, fr, det = _case(name)
    assert fr.data_adu.dtype == np.uint16
    kw = {} if fam.saturation_adu == 65535.0 else {"saturation_adu": fam.saturation_adu}
    as_float = detect_stars(fr.data_adu.astype(np.float32), **kw)
    for field in ("xy_px", "flux", "snr", "flags", "xy_err_px", "sigma_px"):
        np.testing.assert_array_equal(getattr(as_float, field), getattr(det, field), strict=True)
    assert (as_float.n_rejected_sharp, as_float.n_rejected_streak, as_float.n_rejected_broad) == (
        det.n_rejected_sharp, det.n_rejected_streak, det.n_rejected_broad)


@pytest.mark.parametrize("name", [f.name for f in FAMILIES])
def test_family_no_artefact_or_halo_light_is_a_star(name):
    fam, sim, fr, det = _case(name)
    d_star, _ = cKDTree(fr.true_xy_px).query(det.xy_px)
    junk = np.vstack([fr.hot_xy_px, fr.cosmic_xy_px]).astype(float)
    d_junk, _ = cKDTree(junk).query(det.xy_px)
    d_halo = np.hypot(*(det.xy_px - fr.halo_xy_px[0]).T)
    not_star = d_star > 2.0 * _match_radius_px(fam)
    on_junk = not_star & (d_junk < 2.0)
    if fam.sigma_px <= UNDERSAMPLED_SIGMA_PX and fam.profile == "gauss":
        # a faint hot pixel cannot be told from a faint undersampled star (a few neighbour counts
        # decide): a few of the frame's 180 artefacts may pass, never a bright one
        assert on_junk.sum() <= UNDERSAMPLED_MAX_ARTEFACTS and np.all(det.snr[on_junk] < 50), det.xy_px[on_junk]
    else:
        assert not on_junk.any(), det.xy_px[on_junk]
    # the bright star itself (not a catalog star) is found once; nothing else in its halo
    assert np.sum(d_halo < 2.0) == 1
    assert not (not_star & (d_halo >= 2.0) & (d_halo < 100.0)).any()
    assert np.sum(not_star) <= 1 + 2  # the bright star and at most two faint spurious ones


@pytest.mark.parametrize("name", [f.name for f in FAMILIES])
def test_family_frame_identified_without_a_wrong_star(name):
    fam, sim, fr, det = _case(name)
    frame = sim.frames[0]
    cat = load_catalog(sim.spec.catalog)
    fld = field_stars(cat, sim.camera, instant_from_iso(frame.time_utc), sim.manifest_site, mag_limit=sim.spec.mag_limit)
    sol = identify_frame(det.xy_px, fld, SHAPE, det_flux=det.flux, det_err_px=det.xy_err_px)
    assert sol, sol.reason
    real = frame.true_id > 0
    truth = {int(i): xy for i, xy in zip(frame.true_id[real], frame.true_xy_px[real])}
    found_xy = det.xy_px[sol.det_index]
    right = np.array([int(i) in truth and np.hypot(*(xy - truth[int(i)])) < 2.0 * _match_radius_px(fam)
                      for i, xy in zip(sol.ids, found_xy)])
    assert right.all(), sol.ids[~right]  # none wrong
    assert right.sum() >= ID_FRACTION * len(truth), (right.sum(), len(truth))


@pytest.mark.parametrize("name", ["trail-6", "trail-20"])
def test_trail_centroid_is_the_star_at_mid_exposure(name):
    """The centroid of an Earth-rotation trail is the star's position at mid-exposure, not at its start."""
    fam, sim, fr, det = _case(name)
    found, err = _errors(det.xy_px, fr, 1.0, remove_mean=False)
    hi = (fr.true_snr >= 50) & ~fr.saturated & found
    u = fr.trail_px[hi] / np.linalg.norm(fr.trail_px[hi], axis=1)[:, None]
    along = np.sum(err[hi] * u, axis=1)
    sem = along.std(ddof=1) / np.sqrt(along.size)
    assert abs(along.mean()) < max(3.0 * sem, 0.01 * PX)  # no bias along the trail
    start = fr.true_xy_px[hi] - 0.5 * fr.trail_px[hi]
    d_start = np.hypot(*(det.xy_px[cKDTree(det.xy_px).query(fr.true_xy_px[hi])[1]] - start).T)
    np.testing.assert_allclose(d_start, 0.5 * np.linalg.norm(fr.trail_px[hi], axis=1), atol=0.3)


def test_psf_measured_from_the_frame():
    """The widths the detector reports match the rendered PSF (undersampled and wide)."""
    fam, _, fr, det = _case("gauss-0.35")
    assert np.median(det.sigma_px[det.flags == 0]) == pytest.approx(0.35, abs=0.08)
    fam, _, fr, det = _case("gauss-4")
    assert np.median(det.sigma_px[det.flags == 0]) == pytest.approx(4.0, rel=0.1)


def test_border_px_drops_detections_near_the_border():
    fam, sim, fr, det = _case("gauss-1.7")
    inner = detect_stars(fr.data_adu, border_px=300)
    x, y = det.xy_px.T
    away = (x > 299.5) & (x < 4096 - 300.5) & (y > 299.5) & (y < 4096 - 300.5)
    assert len(inner) == int(away.sum()) and len(inner) < len(det)


def test_every_detection_setting_is_a_keyword():
    """detect_stars takes every field of DetectionSettings (the manifest's ``detection`` section)."""
    from dzc.detection import DetectionSettings

    fam, sim, fr, det = _case("saturated")
    settings = DetectionSettings(threshold_sigma=6.0, saturation_adu=fam.saturation_adu, gain_e_per_adu=0.8,
                                 psf_sigma_px=1.2, max_stars=10, border_px=16)
    top = detect_stars(fr.data_adu, **settings.detect_kwargs())
    assert len(top) == 10
    np.testing.assert_allclose(top.xy_px, det.xy_px[:10], atol=0.05)  # the same brightest stars
    assert set(DetectionSettings.field_names()) <= set(detect_stars.__kwdefaults__)
