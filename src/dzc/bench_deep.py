"""``dzc bench identify`` on deep fields: one frame on its own at about 30, 100 and 300 detections.

A TZK2-D-like camera (1530 x 1020 px of 9 um behind 1020 mm, 46' x 31') on a synthetic catalog
written as a Gaia archive CSV and imported into a temporary cache (uniform faint stars, counts rising
by 10^(0.4 G), no proper motions: the simulator and the identification see the same sky). The
detection limit sets the count: G 12.1, 13.4 and 14.6 give about 30, 100 and 300 stars per frame.
Targets: 5, 10 and 20 ms per frame (median).
"""

from __future__ import annotations

import statistics
import tempfile
import time
from pathlib import Path

import numpy as np

#: (detections wanted, detection limit G, target ms)
DENSITIES = ((30, 12.1, 5.0), (100, 13.4, 10.0), (300, 14.6, 20.0))
CAMERA = dict(width_px=1530, height_px=1020, pixel_size_um=9.0, focal_length_mm=1020.0, centroid_noise_px=0.1,
              false_fraction=0.05, missing_fraction=0.05, interval_s=20.0, n_frames=8)


def _write_sky(path: Path, ra_deg: float, dec_deg: float, radius_deg: float, g_max: float, seed: int = 0) -> Path:
    """A Gaia-archive CSV of uniform stars in a cap, G from 5 to ``g_max`` (11.7 per deg^2 to G 10)."""
    rng = np.random.default_rng(seed)
    k = 0.4 * np.log(10)
    area = 2 * np.pi * (1 - np.cos(np.deg2rad(radius_deg))) * (180 / np.pi) ** 2
    n = rng.poisson(11.7 * (np.exp(k * (g_max - 10)) - np.exp(k * (5.0 - 10))) * area)
    g = np.log(np.exp(k * 5.0) + rng.uniform(size=n) * (np.exp(k * g_max) - np.exp(k * 5.0))) / k
    t = np.arccos(rng.uniform(np.cos(np.deg2rad(radius_deg)), 1.0, n))
    phi = rng.uniform(0, 2 * np.pi, n)
    v = np.stack([np.sin(t) * np.cos(phi), np.sin(t) * np.sin(phi), np.cos(t)], axis=-1)
    a, d = np.deg2rad(ra_deg), np.deg2rad(dec_deg)
    ez = np.array([np.cos(d) * np.cos(a), np.cos(d) * np.sin(a), np.sin(d)])
    ex = np.array([-np.sin(a), np.cos(a), 0.0])
    w = v @ np.array([ex, np.cross(ez, ex), ez])
    ra = np.mod(np.rad2deg(np.arctan2(w[:, 1], w[:, 0])), 360)
    dec = np.rad2deg(np.arcsin(np.clip(w[:, 2], -1, 1)))
    rows = np.column_stack([np.arange(n) + 1, ra, dec, np.zeros(n), np.zeros(n), np.zeros(n), np.full(n, 2016.0), g])
    np.savetxt(path, rows, delimiter=",", fmt=["%d", "%.9f", "%.9f", "%.1f", "%.1f", "%.1f", "%.1f", "%.3f"],
               header="source_id,ra,dec,parallax,pmra,pmdec,ref_epoch,phot_g_mean_mag", comments="")
    return path


def _frames(catalog_name: str, g_limit: float):
    from .astrometry import instant_from_iso
    from .simulate import CycleSpec, simulate_cycle

    sim = simulate_cycle(CycleSpec(**CAMERA, mag_limit=g_limit, catalog=catalog_name, seed=int(g_limit * 10)))
    return [(sim, fr, instant_from_iso(fr.time_utc)) for fr in sim.frames]


def _identify_times(frames, catalog, repeats: int):
    from .identification import field_stars, identify_frame

    ms, wrong, failed = [], 0, 0
    for rep in range(repeats):
        for sim, fr, inst in frames:
            fld = field_stars(catalog, sim.camera, inst, sim.manifest_site, mag_limit=sim.spec.mag_limit)
            t = time.perf_counter()
            sol = identify_frame(fr.xy_px, fld, (sim.camera.width_px, sim.camera.height_px), det_flux=fr.flux)
            ms.append((time.perf_counter() - t) * 1000)
            if rep == 0:
                failed += not sol
                wrong += int(np.sum(sol.ids != fr.true_id[sol.det_index])) if sol else 0
    return ms, wrong, failed


def bench_identify_deep(repeats: int) -> None:
    """Per-frame identification time at about 30, 100 and 300 detections (deep catalog, small field)."""
    from .astrometry import Site, instant_from_iso, zenith_icrs
    from .catalog import cache_dir_at, import_catalog, load_catalog
    from .simulate import CycleSpec

    spec = CycleSpec(**CAMERA)
    z = zenith_icrs(instant_from_iso(spec.start_utc), Site.from_deg(spec.lat_deg, spec.lon_deg))
    ra, dec = np.rad2deg(np.arctan2(z[1], z[0])) % 360, np.rad2deg(np.arcsin(z[2]))
    print("identify, deep small field: 1530x1020 px, 46'x31', synthetic catalog; one frame on its own "
          "(targets 5 / 10 / 20 ms median at 30 / 100 / 300 detections)")
    with tempfile.TemporaryDirectory() as tmp, cache_dir_at(tmp):
        path = _write_sky(Path(tmp) / "sky.csv", ra, dec, 1.6, max(g for _n, g, _t in DENSITIES) + 1.0)
        import_catalog(path, "bench-deep")
        catalog = load_catalog("bench-deep")
        for n_wanted, g_limit, target in DENSITIES:
            frames = _frames("bench-deep", g_limit)
            n_det = [len(fr.xy_px) for _s, fr, _i in frames]
            ms, wrong, failed = _identify_times(frames, catalog, max(1, repeats // 2))
            print(f"  ~{n_wanted:3d} detections (G <= {g_limit}, {min(n_det)}-{max(n_det)}): "
                  f"median {statistics.median(ms):8.2f} ms  (min {min(ms):.2f}, max {max(ms):.2f}, n={len(ms)}); "
                  f"target {target:g} ms; {failed} of {len(frames)} frames failed, {wrong} wrong ids")
