"""Station-nights: the cycles of one station and one local night combined into one result.

A cycle gives the plumb line (Phi, Lambda) and the deflection (xi, eta) with formal sigmas. Over a
night the cycles scatter more than their formal sigmas say (anomalous refraction, 0.2-0.5"), so the
night's mean is a random-effects mean: each cycle weighs ``1 / (sigma_i^2 + tau^2)`` where the
between-cycle variance ``tau^2`` is chosen so that the weighted chi-square equals its expectation
``n - 1`` (Paule-Mandel); the sigma of the mean then includes the scatter. Bad cycles are rejected
first, each with its reason: positioning failed, a quality gate fired, or an outlier against the
night's median on a robust (MAD) scale.

Grouping: by ``site.name`` of the manifest, else by the site's coordinates (sites within
``SAME_SITE_M`` of each other are one station); the night is the local evening date, from the
longitude (local mean solar time = UTC + lon / 15 h; times before local noon belong to the evening
before).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from datetime import datetime, timedelta, timezone

import numpy as np

__all__ = ["AllanDeviation", "CycleRecord", "Estimate", "FrameRecord", "NightResult", "allan_deviation", "format_night",
           "combine", "cycle_record", "group_nights", "night_key", "nights_from_documents"]

#: Unnamed sites closer than this are one station (GNSS sites of one pillar agree to centimetres).
SAME_SITE_M = 50.0
#: A cycle whose north or east offset from the night's median exceeds this many robust sigmas is rejected.
REJECT_K = 4.0
#: Below this many good cycles the median and MAD are too poor to reject on.
MIN_CYCLES_TO_REJECT = 5
_EARTH_M_PER_DEG = 111_195.0


def parse_utc(text: str) -> datetime:
    """ISO 8601 UTC (``2025-11-15T13:00:00.000000``, an optional ``Z``) as an aware datetime."""
    t = datetime.fromisoformat(text.replace("Z", "+00:00"))
    return t.replace(tzinfo=timezone.utc) if t.tzinfo is None else t.astimezone(timezone.utc)


def _iso(t: datetime) -> str:
    return t.astimezone(timezone.utc).strftime("%Y-%m-%dT%H:%M:%S.%f")


def night_key(mid_utc: datetime, lon_deg: float) -> str:
    """The local evening date (YYYY-MM-DD) of an instant at east longitude ``lon_deg``."""
    local = mid_utc + timedelta(hours=((lon_deg + 180.0) % 360.0 - 180.0) / 15.0)
    return (local - timedelta(hours=12)).date().isoformat()


@dataclass(frozen=True)
class FrameRecord:
    """One frame's plumb line (tilt-corrected zenith) at its mid-exposure."""

    mid_utc: str
    lat_deg: float
    lon_deg: float
    xi_arcsec: float
    eta_arcsec: float
    used: bool


@dataclass(frozen=True)
class CycleRecord:
    """What a night needs of one solved cycle (from its JSON document).

    ``ok`` is False when positioning failed (``reason`` says why); the station values are then NaN.
    """

    manifest: str
    site_name: str | None
    geodetic_lat_deg: float
    geodetic_lon_deg: float
    first_utc: str
    last_utc: str
    mid_utc: str
    ok: bool
    reason: str | None
    quality: str
    warning: str | None
    lat_deg: float = math.nan
    lon_deg: float = math.nan
    lat_sigma_arcsec: float = math.nan
    east_sigma_arcsec: float = math.nan
    xi_arcsec: float = math.nan
    eta_arcsec: float = math.nan
    xi_sigma_arcsec: float = math.nan
    eta_sigma_arcsec: float = math.nan
    frames: tuple[FrameRecord, ...] = ()

    @property
    def mid(self) -> datetime:
        return parse_utc(self.mid_utc)


def cycle_record(doc: dict) -> CycleRecord:
    """The :class:`CycleRecord` of a cycle document (``dzc solve --json`` of one manifest)."""
    site = doc.get("site") or {}
    times = sorted(parse_utc(f["mid_utc"]) for f in doc.get("frames", ()) if f.get("mid_utc"))
    if not times:
        raise ValueError(f"{doc.get('manifest', 'cycle')}: frames carry no mid_utc; cannot place the cycle in a night")
    mid = times[0] + (times[-1] - times[0]) / 2
    st = doc.get("station") or {"status": "failed", "reason": "no station in the document"}
    geo = st.get("geodetic") or {}
    geo_lat = float(geo.get("lat_deg", site.get("lat_deg")))
    geo_lon = float(geo.get("lon_deg", site.get("lon_deg")))
    warnings = st.get("warnings") or []
    base = dict(manifest=str(doc.get("manifest", "")), site_name=site.get("name") or None,
                geodetic_lat_deg=geo_lat, geodetic_lon_deg=geo_lon, first_utc=_iso(times[0]),
                last_utc=_iso(times[-1]), mid_utc=_iso(mid), quality=st.get("quality", "ok"),
                warning=warnings[0]["message"] if warnings else None)
    if st.get("status") != "ok":
        return CycleRecord(ok=False, reason=str(st.get("reason")), **base)
    when = {f["position"]: f.get("mid_utc") for f in doc.get("frames", ())}
    cos_geo = math.cos(math.radians(geo_lat))
    frames = tuple(
        FrameRecord(mid_utc=when.get(f["position"]) or _iso(mid), lat_deg=f["corrected_lat_deg"],
                    lon_deg=f["corrected_lon_deg"], xi_arcsec=(f["corrected_lat_deg"] - geo_lat) * 3600.0,
                    eta_arcsec=_wrap_deg(f["corrected_lon_deg"] - geo_lon) * 3600.0 * cos_geo, used=bool(f.get("used")))
        for f in st.get("frames", ())
        if f.get("corrected_lat_deg") is not None and f.get("corrected_lon_deg") is not None)
    return CycleRecord(
        ok=True, reason=None, lat_deg=st["lat_deg"], lon_deg=st["lon_deg"], lat_sigma_arcsec=st["lat_sigma_arcsec"],
        east_sigma_arcsec=st.get("east_sigma_arcsec") or st["lon_sigma_arcsec"] * math.cos(math.radians(st["lat_deg"])),
        xi_arcsec=st["xi_arcsec"], eta_arcsec=st["eta_arcsec"],
        xi_sigma_arcsec=st.get("xi_sigma_arcsec") or st["lat_sigma_arcsec"],
        eta_sigma_arcsec=st.get("eta_sigma_arcsec") or st.get("east_sigma_arcsec"), frames=frames, **base)


def _wrap_deg(d: float) -> float:
    return (d + 180.0) % 360.0 - 180.0


# ---------------------------------------------------------------------------------------------- statistics
@dataclass(frozen=True)
class Estimate:
    """A random-effects mean: ``value +- sigma``; ``tau`` the between-cycle scatter beyond the formal sigmas,
    ``scatter`` the plain standard deviation of the values (NaN for one value)."""

    value: float
    sigma: float
    tau: float
    scatter: float
    n: int


def combine(values, sigmas) -> Estimate:
    """Paule-Mandel mean of ``values`` with formal ``sigmas``: weights ``1/(s_i^2 + tau^2)``, ``tau^2`` such that
    ``sum w (v - mean)^2 = n - 1`` (0 when the formal sigmas already explain the scatter).

    With fewer than 2 values no scatter can be estimated and the formal sigma is returned. Where a scatter
    beyond the formal sigmas was found (``tau > 0``) it is itself estimated from the ``n`` values, so the
    mean's error follows Student's t with ``n - 1`` degrees of freedom, whose variance is ``(n-1)/(n-3)``
    times the normal one: the sigma is scaled by its square root (``sqrt(2)`` for ``n < 5``, where that
    variance is infinite or as large) so that the z-scores of the nights have rms 1, not more.
    """
    v = np.asarray(values, float)
    s2 = np.asarray(sigmas, float) ** 2
    n = len(v)
    if n == 0:
        return Estimate(math.nan, math.nan, math.nan, math.nan, 0)
    if n == 1:
        return Estimate(float(v[0]), float(math.sqrt(s2[0])), math.nan, math.nan, 1)
    good = np.isfinite(s2) & (s2 > 0)  # a missing sigma: the others' median (or a tiny one when none has one)
    s2 = np.where(good, s2, float(np.median(s2[good])) if good.any() else 1e-6)

    def excess(tau2: float) -> tuple[float, float, float]:
        w = 1.0 / (s2 + tau2)
        m = float(np.sum(w * v) / np.sum(w))
        return float(np.sum(w * (v - m) ** 2)) - (n - 1), m, float(np.sum(w))

    tau2 = 0.0
    f0, mean, wsum = excess(0.0)
    if f0 > 0:  # the scatter exceeds the formal sigmas: bisect tau^2 (the excess falls monotonically in tau^2)
        lo, hi = 0.0, float(np.var(v)) * n + float(s2.max())
        while excess(hi)[0] > 0:
            hi *= 4.0
        for _ in range(100):
            mid = 0.5 * (lo + hi)
            lo, hi = (mid, hi) if excess(mid)[0] > 0 else (lo, mid)
            if hi - lo <= 1e-12 * max(hi, 1e-30):
                break
        tau2 = 0.5 * (lo + hi)
        _, mean, wsum = excess(tau2)
    t_scale = (math.sqrt((n - 1) / (n - 3)) if n >= 5 else math.sqrt(2.0)) if tau2 > 0 else 1.0
    return Estimate(mean, float(t_scale / math.sqrt(wsum)), float(math.sqrt(tau2)), float(np.std(v, ddof=1)), n)


@dataclass(frozen=True)
class AllanDeviation:
    """Overlapping Allan deviation of a cycle series: ``adev_arcsec[k]`` for averages over ``m[k]`` cycles,
    ``tau_s[k]`` = ``m[k]`` times the median cycle spacing; ``n_terms[k]`` differences entered each."""

    m: tuple[int, ...]
    tau_s: tuple[float, ...]
    adev_arcsec: tuple[float, ...]
    n_terms: tuple[int, ...]

    def to_document(self) -> dict:
        return {"m": list(self.m), "tau_s": [round(t, 3) for t in self.tau_s],
                "adev_arcsec": [round(a, 5) for a in self.adev_arcsec], "n_terms": list(self.n_terms)}


def allan_deviation(values, spacing_s: float = 1.0) -> AllanDeviation:
    """Overlapping Allan deviation of equally weighted, roughly equally spaced averages ``values``.

    ``AVAR(m) = sum_j (ybar_{j+m} - ybar_j)^2 / (2 (n - 2m + 1))`` over the running means ``ybar`` of ``m``
    values, for ``m = 1, 2, 4, ...`` while at least one difference exists. White noise falls as
    ``sigma / sqrt(m)``; a flattening curve shows the night's correlated (refraction) part.
    """
    v = np.asarray(values, float)
    v = v[np.isfinite(v)]
    n = len(v)
    ms, taus, adevs, terms = [], [], [], []
    c = np.concatenate([[0.0], np.cumsum(v - (v.mean() if n else 0.0))])  # centred: no cancellation
    m = 1
    while n - 2 * m + 1 >= 1:
        ybar = (c[m:] - c[:-m]) / m  # running means of m values, n - m + 1 of them
        d = ybar[m:] - ybar[:-m]
        ms.append(m)
        taus.append(m * float(spacing_s))
        adevs.append(float(math.sqrt(np.sum(d ** 2) / (2 * len(d)))))
        terms.append(len(d))
        m *= 2
    return AllanDeviation(tuple(ms), tuple(taus), tuple(adevs), tuple(terms))


# ---------------------------------------------------------------------------------------------- nights
@dataclass(frozen=True)
class NightResult:
    """One station-night: the combined plumb line and deflection, the cycles used and those rejected.

    ``north`` / ``east`` are the estimates of Phi and Lambda cos(Phi) as offsets in arcsec from the reference
    ``ref_lat_deg`` / ``ref_lon_deg`` (the first good cycle); ``xi`` / ``eta`` those of the deflection.
    """

    station: str
    night: str
    cycles: tuple[CycleRecord, ...]  # all of the night, time order
    used: tuple[bool, ...]
    rejected: tuple[tuple[str, str], ...]  # (manifest, reason)
    ref_lat_deg: float
    ref_lon_deg: float
    north: Estimate
    east: Estimate
    xi: Estimate
    eta: Estimate
    allan_north: AllanDeviation
    allan_east: AllanDeviation

    @property
    def n_cycles(self) -> int:
        return int(sum(self.used))

    @property
    def lat_deg(self) -> float:
        return self.ref_lat_deg + self.north.value / 3600.0

    @property
    def lon_deg(self) -> float:
        return self.ref_lon_deg + self.east.value / 3600.0 / math.cos(math.radians(self.ref_lat_deg))

    @property
    def lon_sigma_arcsec(self) -> float:
        return self.east.sigma / math.cos(math.radians(self.lat_deg))

    @property
    def first_utc(self) -> str:
        return min(c.first_utc for c in self.cycles)

    @property
    def last_utc(self) -> str:
        return max(c.last_utc for c in self.cycles)

    def to_document(self) -> dict:
        """JSON-ready (NaN as None): the keys of ``dzc solve --json``'s ``nights`` entries, and the scatter."""
        ok = self.n_cycles > 0
        r = lambda x, k: None if x is None or not math.isfinite(x) else round(float(x), k)  # noqa: E731
        span_h = (parse_utc(self.last_utc) - parse_utc(self.first_utc)).total_seconds() / 3600.0
        return {
            "station": self.station, "night": self.night, "n_cycles": self.n_cycles,
            "lat_deg": r(self.lat_deg, 10) if ok else None, "lon_deg": r(self.lon_deg, 10) if ok else None,
            "lat_sigma_arcsec": r(self.north.sigma, 5), "lon_sigma_arcsec": r(self.lon_sigma_arcsec, 5) if ok else None,
            "xi_arcsec": r(self.xi.value, 5), "eta_arcsec": r(self.eta.value, 5),
            "xi_sigma_arcsec": r(self.xi.sigma, 5), "eta_sigma_arcsec": r(self.eta.sigma, 5),
            "rejected_cycles": [{"manifest": m, "reason": why} for m, why in self.rejected],
            "first_utc": self.first_utc, "last_utc": self.last_utc, "span_h": round(span_h, 4),
            "between_cycle_north_arcsec": r(self.north.tau, 5), "between_cycle_east_arcsec": r(self.east.tau, 5),
            "scatter_north_arcsec": r(self.north.scatter, 5), "scatter_east_arcsec": r(self.east.scatter, 5),
            "cycles": [c.manifest for c, u in zip(self.cycles, self.used) if u],
            "allan_north": self.allan_north.to_document(), "allan_east": self.allan_east.to_document(),
        }


def _station_keys(records: list[CycleRecord]) -> list[str]:
    """A station name per record: ``site.name``, else a label of the first site within ``SAME_SITE_M``."""
    sites: list[tuple[float, float, str]] = []
    keys = []
    for rec in records:
        if rec.site_name:
            keys.append(rec.site_name)
            continue
        for lat, lon, label in sites:
            d_m = _EARTH_M_PER_DEG * math.hypot(rec.geodetic_lat_deg - lat,
                                                _wrap_deg(rec.geodetic_lon_deg - lon) * math.cos(math.radians(lat)))
            if d_m <= SAME_SITE_M:
                keys.append(label)
                break
        else:
            lat, lon = rec.geodetic_lat_deg, rec.geodetic_lon_deg
            label = (f"{abs(lat):.4f}{'N' if lat >= 0 else 'S'} "
                     f"{abs(_wrap_deg(lon)):.4f}{'E' if _wrap_deg(lon) >= 0 else 'W'}")
            sites.append((lat, lon, label))
            keys.append(label)
    return keys


def group_nights(records: list[CycleRecord]) -> dict[tuple[str, str], list[CycleRecord]]:
    """Records by (station, night), each group in time order; groups sorted by station, then night."""
    groups: dict[tuple[str, str], list[CycleRecord]] = {}
    for rec, key in zip(records, _station_keys(records)):
        groups.setdefault((key, night_key(rec.mid, rec.geodetic_lon_deg)), []).append(rec)
    return {k: sorted(groups[k], key=lambda c: (c.mid_utc, c.manifest)) for k in sorted(groups)}


def _offsets(cycles: list[CycleRecord], ref_lat: float, ref_lon: float) -> tuple[np.ndarray, np.ndarray]:
    north = np.array([(c.lat_deg - ref_lat) * 3600.0 for c in cycles])
    east = np.array([_wrap_deg(c.lon_deg - ref_lon) * 3600.0 * math.cos(math.radians(ref_lat)) for c in cycles])
    return north, east


def _outliers(cycles: list[CycleRecord], north: np.ndarray, east: np.ndarray) -> dict[int, str]:
    """Cycles off the median by more than ``REJECT_K`` robust sigmas (MAD scatter beyond the formal sigmas)."""
    if len(cycles) < MIN_CYCLES_TO_REJECT:
        return {}
    out: dict[int, str] = {}
    for name, v, s in (("north", north, np.array([c.lat_sigma_arcsec for c in cycles])),
                       ("east", east, np.array([c.east_sigma_arcsec for c in cycles]))):
        med = float(np.median(v))
        mad = 1.4826 * float(np.median(np.abs(v - med)))
        tau2 = max(0.0, mad ** 2 - float(np.median(s ** 2)))
        scale = np.sqrt(s ** 2 + tau2)
        z = np.abs(v - med) / scale
        for i in np.flatnonzero(z > REJECT_K):
            out.setdefault(int(i), f"outlier: {name} {v[i] - med:+.3f}\" from the night's median "
                                   f"({z[i]:.1f} x its robust sigma {scale[i]:.3f}\")")
    return out


def night_result(station: str, night: str, cycles: list[CycleRecord], reject_suspect: bool = True) -> NightResult:
    """Combine one station-night's cycles (time order), rejecting the bad ones with their reason."""
    reasons: dict[int, str] = {}
    for i, c in enumerate(cycles):
        if not c.ok:
            reasons[i] = f"positioning failed: {c.reason}"
        elif not all(math.isfinite(x) and x > 0 for x in (c.lat_sigma_arcsec, c.east_sigma_arcsec)):
            reasons[i] = "no finite sigma"
        elif reject_suspect and c.quality == "suspect":
            reasons[i] = f"quality gate: {c.warning or 'suspect'}"
    good = [i for i in range(len(cycles)) if i not in reasons]
    ref = cycles[good[0]] if good else None
    ref_lat = ref.lat_deg if ref else math.nan
    ref_lon = ref.lon_deg if ref else math.nan
    if good:
        n_all, e_all = _offsets([cycles[i] for i in good], ref_lat, ref_lon)
        for k, why in _outliers([cycles[i] for i in good], n_all, e_all).items():
            reasons[good[k]] = why
    used = tuple(i not in reasons for i in range(len(cycles)))
    kept = [c for c, u in zip(cycles, used) if u]
    north, east = _offsets(kept, ref_lat, ref_lon) if kept else (np.array([]), np.array([]))
    spacing = _median_spacing_s(kept)
    return NightResult(
        station=station, night=night, cycles=tuple(cycles), used=used,
        rejected=tuple((cycles[i].manifest, reasons[i]) for i in sorted(reasons)), ref_lat_deg=ref_lat,
        ref_lon_deg=ref_lon,
        north=combine(north, [c.lat_sigma_arcsec for c in kept]),
        east=combine(east, [c.east_sigma_arcsec for c in kept]),
        xi=combine([c.xi_arcsec for c in kept], [c.xi_sigma_arcsec for c in kept]),
        eta=combine([c.eta_arcsec for c in kept], [c.eta_sigma_arcsec for c in kept]),
        allan_north=allan_deviation(north, spacing), allan_east=allan_deviation(east, spacing))


def _median_spacing_s(cycles: list[CycleRecord]) -> float:
    if len(cycles) < 2:
        return math.nan
    t = np.array([c.mid.timestamp() for c in cycles])
    return float(np.median(np.diff(t)))


def nights_from_documents(docs: list[dict], reject_suspect: bool = True) -> list[NightResult]:
    """Every station-night of the solved cycles ``docs`` (cycle JSON documents), sorted by station and night.

    A document whose frames carry no time (none that dzc writes) cannot be placed in a night and is left out.
    """
    records = []
    for d in docs:
        try:
            records.append(cycle_record(d))
        except ValueError:
            continue
    return [night_result(st, night, group, reject_suspect) for (st, night), group in group_nights(records).items()]



def format_night(doc: dict) -> str:
    """One console line of a station-night document (:meth:`NightResult.to_document`)."""
    from .angles import format_dms

    head = f"night {doc['night']} {doc['station']}: {doc['n_cycles']} cycles"
    if doc["rejected_cycles"]:
        head += f" ({len(doc['rejected_cycles'])} rejected)"
    head += f", {doc['first_utc'][11:16]}..{doc['last_utc'][11:16]} UTC"
    if not doc["n_cycles"]:
        return head + "; no result"
    return (f"{head}; Phi {format_dms(doc['lat_deg'], 3)} +- {doc['lat_sigma_arcsec']:.3f}\", "
            f"Lambda {format_dms(doc['lon_deg'], 3)} +- {doc['lon_sigma_arcsec']:.3f}\"; "
            f"xi {doc['xi_arcsec']:+.3f}\" +- {doc['xi_sigma_arcsec']:.3f}\", "
            f"eta {doc['eta_arcsec']:+.3f}\" +- {doc['eta_sigma_arcsec']:.3f}\"")
