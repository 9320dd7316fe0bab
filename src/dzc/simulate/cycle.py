"""Synthetic positioning cycles: the true instrument, the sky it sees, the star lists it yields.

Truth model of frame k (all rotations are exact, no small-angle shortcuts):

* the station's astronomical latitude/longitude define the ENU frame; observed
  places come from :func:`dzc.astrometry.observed_enu` (no refraction);
* camera axes in ENU: ``R_k = T_k @ Rz(psi0 + beta_k) @ C`` with ``T_k`` the
  levelling error of the frame (a turn about a horizontal axis), ``Rz`` the turn
  about the vertical, ``C`` the collimation (CCD normal vs rotation axis);
  ``beta_k = -parity * rotation_deg_k`` so that the sky image turns by
  +rotation in pixel coordinates (conventions.md);
* pixel = principal point - f (s_x, parity * s_y) / s_z for the camera-frame
  direction s (inverted image, mirrored readout for parity -1), then the lens
  distortion of the spec (:class:`dzc.camera.Distortion` about the true principal
  point, in readout pixels);
* inclinometer readings: seed eq. 8 inverted from the elevations of the pixel
  axes, plus zero offsets and reading noise.
"""

from __future__ import annotations

import json
import os
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from ..astrometry import Site, instant_from_iso, observed_enu, zenith_icrs
from ..camera import CameraModel, Distortion, corner_radius_px, distort_pixels, rotation_about, tilt_to_inclinometer
from ..catalog import load_catalog
from ..units import ARCSEC, DEG


def seed_schedule(n_frames: int = 16, step_deg: float = 22.5) -> list[float]:
    """Rotation angles like the seed's cycle: 1-8 turning toward 9, 9 and 10 opposite, 11-16 away from 10."""
    if n_frames != 16:
        return [float(np.mod(k * 360.0 / n_frames, 360.0)) for k in range(n_frames)]
    rot = [float(np.mod(-(9 - k) * step_deg, 360.0)) for k in range(1, 9)]
    rot += [0.0, 180.0]
    rot += [180.0 + j * step_deg for j in range(1, 7)]
    return rot


@dataclass(frozen=True)
class CycleSpec:
    """Everything that defines a simulated cycle (defaults: a level, ideal DZC near Xi'an)."""

    lat_deg: float = 34.25
    lon_deg: float = 108.95
    height_m: float = 420.0
    deflection_arcsec: tuple[float, float] = (3.0, -5.0)  # (xi, eta): astronomical minus geodetic
    start_utc: str = "2025-11-15T13:00:00"
    n_frames: int = 16
    interval_s: float = 50.0
    rotations_deg: tuple[float, ...] | None = None  # default: seed_schedule
    focal_length_mm: float = 600.0
    pixel_size_um: float = 9.0
    width_px: int = 4096
    height_px: int = 4096
    focal_error_frac: float = 0.0  # manifest focal length = true * (1 + error)
    principal_offset_px: tuple[float, float] = (0.0, 0.0)  # true principal point - sensor centre
    collimation_arcsec: tuple[float, float] = (0.0, 0.0)
    tilt_max_arcsec: float = 0.0  # levelling error of each frame, random up to this
    inclinometer_angle_deg: float = 0.0
    inclinometer_zero_arcsec: tuple[float, float] = (0.0, 0.0)
    inclinometer_noise_arcsec: float = 0.0
    write_tilts: bool = True
    azimuth0_deg: float = 0.0  # instrument orientation at rotation 0
    parity: int = 1
    rotation_error_deg: float = 0.0  # max error of the manifest's rotation angles
    time_error_s: float = 0.0
    centroid_noise_px: float = 0.1
    mag_limit: float = 10.5
    false_fraction: float = 0.0  # fraction of all detections that are not catalog stars
    missing_fraction: float = 0.0  # fraction of catalog stars in the field not detected
    site_error_deg: float = 0.0  # prior pointing error: manifest site off by this much
    catalog: str = "hip2"
    anchors: tuple[int, ...] | None = None
    seed: int = 0
    distortion: tuple[float, ...] = ()  # true lens distortion (k1, k2[, p1, p2]) about the true principal point
    distortion_corner_px: float = 0.0  # or: a radial k1 moving the farthest corner by this (pixels, outward > 0)

    def rotations(self) -> list[float]:
        return list(self.rotations_deg) if self.rotations_deg is not None else seed_schedule(self.n_frames)


@dataclass(frozen=True)
class SimFrame:
    """One simulated frame: the star list and its truth."""

    position: int
    time_utc: str
    rotation_deg: float  # as written in the manifest
    tilt_arcsec: tuple[float, float] | None  # inclinometer readings (m, n) as written
    xy_px: np.ndarray  # (N, 2) detections, brightest first
    flux: np.ndarray
    true_id: np.ndarray  # catalog id per detection, 0 for a false detection
    true_xy_px: np.ndarray  # noise-free positions (NaN for false detections)
    true_mag: np.ndarray
    theta_rad: tuple[float, float]  # true elevations of the pixel axes (true_xy_px: distorted by the lens)
    rotation_pixel_px: np.ndarray  # image of the rotation axis in raw pixels (tilt-corrected: the principal point)


@dataclass(frozen=True)
class SimCycle:
    spec: CycleSpec
    frames: tuple[SimFrame, ...]
    camera: CameraModel  # as written in the manifest
    true_focal_length_px: float
    true_principal_px: np.ndarray
    true_site: Site  # astronomical
    manifest_site: Site  # geodetic (GNSS) or perturbed prior
    true_distortion: Distortion | None = None  # the lens's (about the true principal point, true focal length)

    def manifest(self, star_files: list[str] | None = None) -> dict:
        cam = {
            "focal_length_mm": self.camera.focal_length_mm,
            "pixel_size_um": self.camera.pixel_size_um,
            "width_px": self.camera.width_px,
            "height_px": self.camera.height_px,
            "inclinometer_angle_deg": self.camera.inclinometer_angle_deg,
        }
        frames = []
        for i, fr in enumerate(self.frames):
            entry = {"position": fr.position, "time_utc": fr.time_utc, "rotation_deg": fr.rotation_deg}
            if fr.tilt_arcsec is not None:
                entry["tilt_arcsec"] = list(fr.tilt_arcsec)
            entry["stars"] = star_files[i] if star_files else f"frame_{fr.position:02d}.csv"
            frames.append(entry)
        out = {
            "site": {"lat_deg": self.manifest_site.lat_deg, "lon_deg": self.manifest_site.lon_deg,
                     "height_m": self.manifest_site.height_m},
            "camera": cam,
            "catalog": self.spec.catalog,
            "frames": frames,
        }
        if not self.spec.write_tilts:
            out["tilt"] = "none"  # a camera without inclinometer
        if self.spec.parity == -1:
            cam["parity"] = -1  # the camera description states its mirrored readout
        if self.spec.inclinometer_noise_arcsec > 0:
            out["inclinometer"] = {"sigma_arcsec": self.spec.inclinometer_noise_arcsec}  # the datasheet's noise
        if self.spec.anchors is not None:
            out["anchors"] = list(self.spec.anchors)
        return out

    def truth(self) -> dict:
        return {
            "station": {"lat_deg": self.true_site.lat_deg, "lon_deg": self.true_site.lon_deg,
                        "height_m": self.true_site.height_m},
            "deflection_arcsec": list(self.spec.deflection_arcsec),
            "focal_length_px": self.true_focal_length_px,
            "principal_px": self.true_principal_px.tolist(),
            "distortion": self.true_distortion.to_document() if self.true_distortion else None,
            "spec": {k: (list(v) if isinstance(v, tuple) else v) for k, v in asdict(self.spec).items()},
            "frames": [
                {
                    "position": fr.position,
                    "ids": [int(i) if i else None for i in fr.true_id],
                    "theta_arcsec": [fr.theta_rad[0] / ARCSEC, fr.theta_rad[1] / ARCSEC],
                    "rotation_pixel_px": fr.rotation_pixel_px.tolist(),
                }
                for fr in self.frames
            ],
        }


def _random_horizontal_turn(rng: np.random.Generator, max_rad: float) -> np.ndarray:
    if max_rad <= 0:
        return np.eye(3)
    az = rng.uniform(0, 2 * np.pi)
    angle = max_rad * np.sqrt(rng.uniform(0, 1))
    return rotation_about(np.array([np.cos(az), np.sin(az), 0.0]), angle)


def _small_turn(vec_arcsec: tuple[float, float]) -> np.ndarray:
    """Rotation tipping +z toward +x by vec[0] and toward +y by vec[1] (arcsec)."""
    a = np.asarray(vec_arcsec, float) * ARCSEC
    angle = float(np.hypot(*a))
    if angle == 0.0:
        return np.eye(3)
    return rotation_about(np.array([-a[1], a[0], 0.0]), angle)


def _rz(angle_rad: float) -> np.ndarray:
    return rotation_about(np.array([0.0, 0.0, 1.0]), angle_rad)


def _iso_plus(time_utc: str, seconds: float) -> str:
    from astropy.time import Time, TimeDelta

    t = Time(time_utc, format="isot", scale="utc") + TimeDelta(seconds, format="sec")
    t.precision = 6  # microseconds: astropy's default isot keeps milliseconds only
    return t.isot


@dataclass(frozen=True)
class _Truth:
    """What every frame of a simulated cycle shares: the catalog, the true station and camera."""

    catalog: object
    true_site: Site
    camera: CameraModel
    f_true: float
    pp_true: np.ndarray
    colli: np.ndarray
    rotations: list
    distortion: Distortion | None = None


def simulate_cycle(spec: CycleSpec) -> SimCycle:
    """Simulate one positioning cycle of star lists with known truth.

    The random draws come in a fixed order (per frame: levelling error, missed stars, fluxes,
    centroid noise, false detections, inclinometer noise, written rotation and time errors), so a
    seed gives the same cycle on every machine.
    """
    rng = np.random.default_rng(spec.seed)
    if spec.parity not in (1, -1):
        raise ValueError(f"parity must be +1 or -1, got {spec.parity!r}")
    catalog = load_catalog(spec.catalog)
    xi, eta = spec.deflection_arcsec
    true_site = Site.from_deg(spec.lat_deg, spec.lon_deg, spec.height_m)
    geo_lat = spec.lat_deg - xi / 3600.0
    geo_lon = spec.lon_deg - eta / 3600.0 / np.cos(np.deg2rad(geo_lat))
    if spec.site_error_deg > 0:
        d = rng.uniform(0, 2 * np.pi)
        geo_lat += spec.site_error_deg * np.cos(d)
        geo_lon += spec.site_error_deg * np.sin(d) / np.cos(np.deg2rad(geo_lat))
    manifest_site = Site.from_deg(geo_lat, geo_lon, spec.height_m)

    f_true = spec.focal_length_mm * 1000.0 / spec.pixel_size_um
    camera = CameraModel(
        focal_length_mm=spec.focal_length_mm * (1.0 + spec.focal_error_frac),
        pixel_size_um=spec.pixel_size_um,
        width_px=spec.width_px,
        height_px=spec.height_px,
        inclinometer_angle_deg=spec.inclinometer_angle_deg,
    )
    pp_true = camera.center_px + np.asarray(spec.principal_offset_px, float)
    rotations = spec.rotations()
    if len(rotations) != spec.n_frames:
        raise ValueError(f"{len(rotations)} rotation angles for {spec.n_frames} frames")
    lens = _true_distortion(spec, camera, f_true, pp_true)
    truth = _Truth(catalog, true_site, camera, f_true, pp_true, _small_turn(spec.collimation_arcsec), rotations, lens)
    frames = tuple(_simulate_frame(spec, truth, k, rng) for k in range(spec.n_frames))
    return SimCycle(spec=spec, frames=frames, camera=camera, true_focal_length_px=f_true, true_principal_px=pp_true,
                    true_site=true_site, manifest_site=manifest_site, true_distortion=lens)


def _true_distortion(spec: CycleSpec, camera: CameraModel, f_true: float, pp_true: np.ndarray) -> Distortion | None:
    """The lens of the spec: its coefficients, or a radial k1 moving the farthest corner by ``distortion_corner_px``."""
    if spec.distortion and spec.distortion_corner_px:
        raise ValueError("give the distortion as coefficients or as a corner displacement, not both")
    if spec.distortion_corner_px:
        r = corner_radius_px(camera, pp_true)
        return Distortion(k1=float(spec.distortion_corner_px / (r * (r / f_true) ** 2)))
    if spec.distortion:
        return Distortion.from_coefficients(spec.distortion) or None
    return None


def _simulate_frame(spec: CycleSpec, truth: _Truth, k: int, rng: np.random.Generator) -> SimFrame:
    """Frame ``k``: the catalog stars on the turned, tilted sensor, measured (:func:`_measure`)."""
    time_utc = _iso_plus(spec.start_utc, k * spec.interval_s)
    instant = instant_from_iso(time_utc)
    rot_true = truth.rotations[k]
    beta = -spec.parity * rot_true * DEG
    R = _random_horizontal_turn(rng, spec.tilt_max_arcsec * ARCSEC) @ _rz(spec.azimuth0_deg * DEG + beta) @ truth.colli
    up = np.array([0.0, 0.0, 1.0])
    theta1 = float(np.arcsin(R[:, 0] @ up))
    theta2 = float(np.arcsin(spec.parity * R[:, 1] @ up))

    radius = truth.camera.half_diagonal_rad * 1.05 + 0.02
    idx = truth.catalog.cone(zenith_icrs(instant, truth.true_site), radius, mag_limit=spec.mag_limit)
    stars = truth.catalog.stars[idx]
    cam = observed_enu(stars, truth.catalog.epoch_jyear, instant, truth.true_site) @ R  # camera-frame directions
    xy = np.empty((len(cam), 2))
    xy[:, 0] = truth.pp_true[0] - truth.f_true * cam[:, 0] / cam[:, 2]
    xy[:, 1] = truth.pp_true[1] - spec.parity * truth.f_true * cam[:, 1] / cam[:, 2]
    xy = distort_pixels(xy, truth.distortion, truth.f_true, truth.pp_true)  # the lens, fixed to the sensor
    inside = (xy[:, 0] >= 0) & (xy[:, 0] <= spec.width_px - 1) & (xy[:, 1] >= 0) & (xy[:, 1] <= spec.height_px - 1)
    meas, flux, ids, xy, mags = _measure(spec, xy[inside], stars[inside], rng)
    order = np.argsort(-flux)

    # inclinometer readings of the pixel-axis elevations
    m, n = tilt_to_inclinometer(theta1, theta2, spec.inclinometer_angle_deg)
    noise_mn = rng.normal(0.0, spec.inclinometer_noise_arcsec, 2) if spec.inclinometer_noise_arcsec else np.zeros(2)
    m += spec.inclinometer_zero_arcsec[0] + noise_mn[0]
    n += spec.inclinometer_zero_arcsec[1] + noise_mn[1]
    tilt = (round(float(m), 4), round(float(n), 4)) if spec.write_tilts else None

    # image of the rotation axis for the level camera: instrument z in camera coordinates
    axis_cam = truth.colli.T @ up
    rot_px = truth.pp_true - truth.f_true * np.array([axis_cam[0], spec.parity * axis_cam[1]]) / axis_cam[2]

    rot_written = rot_true + (rng.uniform(-spec.rotation_error_deg, spec.rotation_error_deg) if spec.rotation_error_deg else 0.0)
    time_written = _iso_plus(time_utc, rng.uniform(-spec.time_error_s, spec.time_error_s)) if spec.time_error_s else time_utc
    return SimFrame(position=k + 1, time_utc=time_written, rotation_deg=float(np.round(rot_written, 6)),
                    tilt_arcsec=tilt, xy_px=meas[order], flux=flux[order], true_id=ids[order],
                    true_xy_px=xy[order], true_mag=mags[order], theta_rad=(theta1, theta2), rotation_pixel_px=rot_px)


def _measure(spec: CycleSpec, xy: np.ndarray, stars: np.ndarray, rng: np.random.Generator):
    """The star list a detector would give: blends merged, stars missed, fluxes, centroid noise, false detections.

    Returns ``(measured xy, flux, true ids (0: false), true xy (NaN: false), true mags)``, unsorted.
    """
    ids = stars["id"].astype(np.int64)
    mags = stars["mag"].astype(float)
    # blends: two stars closer than 3 px appear as one detection at the brighter one
    keep = np.ones(len(xy), bool)
    for i in range(len(xy)):
        if keep[i]:
            close = np.hypot(*(xy[i + 1 :] - xy[i]).T) < 3.0
            keep[i + 1 :][close] = False
    xy, ids, mags = xy[keep], ids[keep], mags[keep]

    detected = rng.uniform(size=len(xy)) >= spec.missing_fraction
    xy, ids, mags = xy[detected], ids[detected], mags[detected]
    flux = 10 ** (-0.4 * (mags - 10.0)) * 1000.0 * rng.lognormal(0.0, 0.1, len(mags))
    meas = xy + rng.normal(0.0, spec.centroid_noise_px, xy.shape)

    n_false = int(round(len(xy) * spec.false_fraction / max(1e-9, 1.0 - spec.false_fraction)))
    if n_false:
        fxy = np.column_stack([rng.uniform(0, spec.width_px - 1, n_false), rng.uniform(0, spec.height_px - 1, n_false)])
        fflux = 10 ** (-0.4 * (rng.uniform(4.0, spec.mag_limit + 1.0, n_false) - 10.0)) * 1000.0
        meas = np.vstack([meas, fxy])
        flux = np.concatenate([flux, fflux])
        ids = np.concatenate([ids, np.zeros(n_false, np.int64)])
        xy = np.vstack([xy, np.full((n_false, 2), np.nan)])
        mags = np.concatenate([mags, np.full(n_false, np.nan)])
    return meas, flux, ids, xy, mags


def write_cycle(sim: SimCycle, out_dir: str | os.PathLike) -> Path:
    """Write ``manifest.json``, one ``frame_NN.csv`` per frame and ``truth.json``; returns the manifest path."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    for fr in sim.frames:
        rows = "\n".join(f"{x:.4f},{y:.4f},{fl:.2f}" for (x, y), fl in zip(fr.xy_px, fr.flux))
        (out / f"frame_{fr.position:02d}.csv").write_text("x,y,flux\n" + rows + ("\n" if rows else ""))
    (out / "truth.json").write_text(json.dumps(sim.truth(), indent=1))
    manifest = out / "manifest.json"
    manifest.write_text(json.dumps(sim.manifest(), indent=1))
    return manifest


__all__ = ["CycleSpec", "SimCycle", "SimFrame", "seed_schedule", "simulate_cycle", "write_cycle"]
