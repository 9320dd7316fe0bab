"""Simulated station-nights for the night and campaign tests (not a test module).

The truth of a night is a station (geodetic site, deflection xi, eta); each cycle sees that plumb line
displaced by an independent Gaussian offset of ``scatter_arcsec`` per axis (anomalous refraction as
a between-cycle scatter), so the night's mean has a known truth and a known spread, independent of
the positioning code under test.
"""

from __future__ import annotations

import json
from datetime import datetime, timedelta
from pathlib import Path

import numpy as np

from dzc.simulate import CycleSpec, simulate_cycle, write_cycle


def simulate_night(root: Path, name: str | None, geo_lat_deg: float, geo_lon_deg: float,
                   deflection_arcsec: tuple[float, float], start_utc: str, n_cycles: int,
                   spacing_min: float = 15.0, scatter_arcsec: float = 0.0, seed: int = 0) -> dict:
    """Write ``n_cycles`` cycles under ``root/<name or site>-<k>/``; returns the night's truth."""
    rng = np.random.default_rng(seed)
    xi0, eta0 = deflection_arcsec
    cos_geo = np.cos(np.deg2rad(geo_lat_deg))
    t0 = datetime.fromisoformat(start_utc)
    manifests = []
    for k in range(n_cycles):
        dn, de = rng.normal(0.0, scatter_arcsec, 2) if scatter_arcsec > 0 else (0.0, 0.0)
        xi, eta = xi0 + dn, eta0 + de
        spec = CycleSpec(lat_deg=geo_lat_deg + xi / 3600.0, lon_deg=geo_lon_deg + eta / 3600.0 / cos_geo,
                         deflection_arcsec=(xi, eta), start_utc=(t0 + timedelta(minutes=spacing_min * k)).isoformat(),
                         seed=int(rng.integers(1 << 30)))
        folder = root / f"{name or 'site'}-{t0:%Y%m%d}-{k:02d}"
        manifest = write_cycle(simulate_cycle(spec), folder)
        if name:
            doc = json.loads(manifest.read_text())
            doc["site"]["name"] = name
            manifest.write_text(json.dumps(doc, indent=1))
        manifests.append(manifest)
    return {"station": name, "xi_arcsec": xi0, "eta_arcsec": eta0, "lat_deg": geo_lat_deg + xi0 / 3600.0,
            "lon_deg": geo_lon_deg + eta0 / 3600.0 / cos_geo, "manifests": manifests}
