"""Deep test catalogs: Hipparcos-2 stars plus synthetic faint stars with proper motions, written as
the Gaia archive writes them (``gaiadr3.gaia_source`` column names; CSV, ECSV, FITS, VOTable).

Use::

    from deep_catalog import write_synthetic_gaia
    from dzc.catalog import import_catalog, load_catalog

    path = write_synthetic_gaia(tmp_path / "field.csv", "csv", ra_deg=40.0, dec_deg=34.25,
                                radius_deg=1.0, g_max=14.0, seed=1)
    import_catalog(path, "deep")          # or a manifest's "catalog": "field.csv" (imported on use)
    cat = load_catalog("deep")            # with DZC_CACHE_DIR pointing at a temporary folder

The positions are at ``ref_epoch`` 2016.0. Hipparcos-2 stars are moved there with their own
proper motions and parallaxes (``erfa.pmsafe``), so a simulator that moves every star by its
proper motion to the date sees the same sky as Hipparcos-2 does. Faint stars: uniform on the sky,
counts rising by 10^(0.4 G) (about 12 per square degree to G 10, 470 to G 14), proper motions
``pm_mean_mas_yr`` plus a Gaussian scatter, a ``no_pm_fraction`` of two-parameter solutions
(pmra, pmdec and parallax empty, as the archive writes them).
"""

from __future__ import annotations

from pathlib import Path

import erfa
import numpy as np

GAIA_NAMES = ("source_id", "ra", "dec", "parallax", "pmra", "pmdec", "ref_epoch", "phot_g_mean_mag", "ruwe")
SYNTHETIC_ID0 = 4_000_000_000_000_000  # far above the HIP numbers (<= 120404)
_MAS = np.deg2rad(1.0 / 3.6e6)


def _cap_or_band(rng, ra_deg, dec_deg, radius_deg, n_per_deg2, dec_band):
    """Uniform positions (deg) in a cap around (ra, dec), or in a declination band over all RA."""
    if dec_band is not None:
        lo, hi = np.sin(np.deg2rad(dec_band[0])), np.sin(np.deg2rad(dec_band[1]))
        area = 2 * np.pi * (hi - lo) * (180 / np.pi) ** 2
        n = rng.poisson(n_per_deg2 * area)
        return rng.uniform(0, 360, n), np.rad2deg(np.arcsin(rng.uniform(lo, hi, n)))
    r = np.deg2rad(radius_deg)
    area = 2 * np.pi * (1 - np.cos(r)) * (180 / np.pi) ** 2
    n = rng.poisson(n_per_deg2 * area)
    cos_t = rng.uniform(np.cos(r), 1.0, n)
    t, phi = np.arccos(cos_t), rng.uniform(0, 2 * np.pi, n)
    # offsets about the pole, then turned to (ra, dec)
    v = np.stack([np.sin(t) * np.cos(phi), np.sin(t) * np.sin(phi), cos_t], axis=-1)
    a, d = np.deg2rad(ra_deg), np.deg2rad(dec_deg)
    ez = np.array([np.cos(d) * np.cos(a), np.cos(d) * np.sin(a), np.sin(d)])
    ex = np.array([-np.sin(a), np.cos(a), 0.0])
    ey = np.cross(ez, ex)
    w = v[:, :1] * ex + v[:, 1:2] * ey + v[:, 2:] * ez
    return np.mod(np.rad2deg(np.arctan2(w[:, 1], w[:, 0])), 360), np.rad2deg(np.arcsin(np.clip(w[:, 2], -1, 1)))


def hipparcos_at_2016(ra_deg, dec_deg, radius_deg, dec_band=None) -> dict:
    """Hipparcos-2 stars of the cap (or band) moved to 2016.0: Gaia archive columns (HIP number as id)."""
    from dzc.catalog import load_catalog

    hip = load_catalog("hip2")
    s = np.asarray(hip.stars)
    if dec_band is not None:
        dec = np.rad2deg(s["dec_rad"])
        s = s[(dec >= dec_band[0] - 0.1) & (dec <= dec_band[1] + 0.1)]
    else:
        from dzc.catalog import radec_to_unit

        c = radec_to_unit(np.deg2rad(ra_deg), np.deg2rad(dec_deg))
        s = s[hip.cone(c, np.deg2rad(radius_deg) + 0.002)]
    pmr = s["pm_ra_cosdec_mas_yr"] * _MAS / np.cos(s["dec_rad"])
    a1, b1 = erfa.epj2jd(1991.25)
    a2, b2 = erfa.epj2jd(2016.0)
    plx = np.clip(s["parallax_mas"].astype(float), 0, None) / 1000.0
    with np.errstate(all="ignore"):
        import warnings

        with warnings.catch_warnings():
            warnings.simplefilter("ignore", erfa.ErfaWarning)
            ra, dec, pr, pd, px, _rv = erfa.pmsafe(s["ra_rad"], s["dec_rad"], pmr, s["pm_dec_mas_yr"] * _MAS,
                                                   plx, 0.0, a1, b1, a2, b2)
    return {"source_id": s["id"].astype(np.int64), "ra": np.rad2deg(np.mod(ra, 2 * np.pi)), "dec": np.rad2deg(dec),
            "parallax": px * 1000.0, "pmra": pr * np.cos(dec) / _MAS, "pmdec": pd / _MAS,
            "phot_g_mean_mag": s["mag"].astype(float)}


def synthetic_gaia_table(ra_deg: float, dec_deg: float, radius_deg: float, g_max: float = 14.0, seed: int = 0, *,
                         dec_band: tuple[float, float] | None = None, g_faint_from: float = 8.0,
                         pm_mean_mas_yr: tuple[float, float] = (-4.0, -7.0), pm_sigma_mas_yr: float = 8.0,
                         no_pm_fraction: float = 0.02, density_scale: float = 1.0,
                         with_hipparcos: bool = True) -> dict:
    """Columns (numpy arrays, Gaia archive names, NaN for empty) of a synthetic Gaia field at 2016.0.

    ``dec_band=(lo, hi)`` gives a declination band over all right ascensions instead of the cap.
    """
    rng = np.random.default_rng(seed)
    k = 0.4 * np.log(10)
    n_per_deg2 = density_scale * 11.7 * (np.exp(k * (g_max - 10)) - np.exp(k * (g_faint_from - 10)))
    ra, dec = _cap_or_band(rng, ra_deg, dec_deg, radius_deg, n_per_deg2, dec_band)
    n = len(ra)
    u = rng.uniform(size=n)
    lo, hi = np.exp(k * g_faint_from), np.exp(k * g_max)
    g = np.log(lo + u * (hi - lo)) / k
    pmra = pm_mean_mas_yr[0] + rng.normal(0, pm_sigma_mas_yr, n)
    pmdec = pm_mean_mas_yr[1] + rng.normal(0, pm_sigma_mas_yr, n)
    plx = rng.lognormal(0.0, 0.6, n)
    two_param = rng.uniform(size=n) < no_pm_fraction
    pmra[two_param] = pmdec[two_param] = plx[two_param] = np.nan
    cols = {"source_id": SYNTHETIC_ID0 + np.arange(n, dtype=np.int64) * 7 + 3, "ra": ra, "dec": dec,
            "parallax": plx, "pmra": pmra, "pmdec": pmdec, "phot_g_mean_mag": g}
    if with_hipparcos:
        hip = hipparcos_at_2016(ra_deg, dec_deg, radius_deg, dec_band)
        cols = {key: np.concatenate([hip[key], cols[key]]) for key in cols}
    n = len(cols["ra"])
    cols["ref_epoch"] = np.full(n, 2016.0)
    cols["ruwe"] = np.round(rng.lognormal(0.0, 0.1, n), 3)  # a column dzc does not use
    return {key: cols[key] for key in GAIA_NAMES}


def write_gaia_table(path, fmt: str, cols: dict) -> Path:
    """Write columns as the Gaia archive does: CSV (empty fields for nulls), ECSV, FITS, VOTable."""
    path = Path(path)
    if fmt == "csv":
        import pyarrow as pa
        from pyarrow import csv

        arrays = [pa.array(v, from_pandas=True) if v.dtype.kind == "f" else pa.array(v) for v in cols.values()]
        csv.write_csv(pa.table(arrays, names=list(cols)), path, csv.WriteOptions(quoting_style="none"))
        return path
    from astropy.table import MaskedColumn, Table

    units = {"ra": "deg", "dec": "deg", "parallax": "mas", "pmra": "mas / yr", "pmdec": "mas / yr",
             "ref_epoch": "yr", "phot_g_mean_mag": "mag"}
    table = Table()
    for key, v in cols.items():
        if v.dtype.kind == "f" and np.isnan(v).any():
            table[key] = MaskedColumn(v, mask=np.isnan(v), unit=units.get(key))
        else:
            table[key] = MaskedColumn(v, unit=units.get(key)) if key in units else v
    writer = {"ecsv": "ascii.ecsv", "fits": "fits", "votable": "votable"}[fmt]
    table.write(path, format=writer, overwrite=True)
    return path


def write_synthetic_gaia(path, fmt: str = "csv", ra_deg: float = 0.0, dec_deg: float = 34.25,
                         radius_deg: float = 1.0, g_max: float = 14.0, seed: int = 0, **kw) -> Path:
    """Write a synthetic Gaia field (:func:`synthetic_gaia_table`; ``kw`` passed on) as ``fmt``."""
    return write_gaia_table(path, fmt, synthetic_gaia_table(ra_deg, dec_deg, radius_deg, g_max, seed, **kw))
