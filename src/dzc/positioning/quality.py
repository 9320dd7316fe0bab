"""Quality gates of a positioned cycle: is the station trustworthy, and if not, what is the likely cause?

Each gate looks for one everyday mistake that leaves a plausible-looking but
wrong station (issue 10) and, when it fires, says the likely cause and the
number behind it. A cycle with any warning is ``"suspect"``; the command line
then exits with status 3 (unless ``--accept-suspect``).

The gates work on the frame zeniths of the final cycle fit (``y_k = d + G_k b``,
see :mod:`dzc.positioning.solve`) and test extensions of that model by the drop
in chi-square, scaled by the extended fit's reduced chi-square (so frame sigmas
that are a little too small do not raise alarms):

* drift: ``+ v (t_k - t_mean)`` -- the zenith moves across the cycle against the
  Earth's rotation: the frame times run at the wrong rate, or are stuck;
* tilt: ``+ G_k (A - I) u_k`` with ``u_k`` the tilt correction applied to frame k
  (level-pixel shift, camera-fixed) -- the inclinometer disagrees with the zenith
  shifts: sign, swapped axes, angle, unit; ``A`` says which;
* groups: a least-median fit over pairs of frames finds the largest consistent
  set; more than ``max_rejected_fraction`` of the frames outside it (two groups:
  frames from another night) is a warning, not an average.

And direct checks: the reduced chi-square, the deflection against a plausible
bound (the site or the clock), repeated frame times (a stuck clock), frames
without a tilt reading, the image parity against the camera description, a
catalog without proper motions, and an offset the turns cannot separate. A prior
that failed (no frame identified about the manifest's zenith, the cycle solved from
frames identified lost-in-space) is the ``prior`` warning of
:mod:`dzc.positioning.diagnosis`, first in the order: the site or the clock.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ..numbers import json_number as _num

#: one-sided tail probability of 5 sigma: the extension tests' false-alarm rate per gate
_P_ALARM = 2.9e-7
_SIDEREAL_ARCSEC_PER_S = 15.0410686  # the Earth's rotation, arcsec of longitude per SI second


def _chdtri(dof: int, p: float) -> float:
    """``scipy.special.chdtri(dof, p)``: the chi-square value exceeded with probability ``p``.

    For even degrees of freedom 2-8 and ``p <= 0.5`` (the extension tests' 2 and 4, the chi-square
    gate of a small cycle) from the closed form of the tail, ``exp(-x/2) * sum_{i<dof/2} (x/2)**i / i!``,
    by Newton's method in Python floats (within 1 ulp of scipy's values, its bits at the gates'
    probability for 2, 4 and 8; ``tests/test_quality.py``): ``scipy.special`` costs ~0.2 s of a
    cycle's start-up, which no longer imports it; otherwise (the chi-square gate of a larger cycle
    beyond its fixed limit) it is imported here.
    """
    if dof % 2 or not 2 <= dof <= 8 or not 0 < p <= 0.5:  # (near 1 the log of the tail cancels)
        from scipy.special import chdtri

        return float(chdtri(dof, p))
    m = dof // 2
    log_p = math.log(p)
    h = -log_p  # x/2 for dof 2 exactly; the start for larger dof (the tail only grows with the sum)
    for _ in range(100):
        terms = [1.0]
        for i in range(1, m):
            terms.append(terms[-1] * h / i)
        total = math.fsum(terms)
        # g(h) = log(tail at 2h) - log p and g'(h) = -(last term) / (sum): Newton's step
        step = (-h + math.log(total) - log_p) / (-terms[-1] / total)
        h -= step
        if abs(step) <= 1e-16 * h:
            break
    return 2.0 * h


@dataclass(frozen=True)
class QualityLimits:
    """The gates' thresholds (manifest section ``quality``; defaults in the README).

    Attributes
    ----------
    max_deflection_arcsec : a deflection of the vertical beyond this is implausible (real ones stay below ~1')
    max_reduced_chi2 : the cycle fit's chi2/dof beyond this: the frames disagree beyond their sigmas
    max_rejected_fraction : more frames than this fraction outside the largest consistent set is suspect
    max_offset_inflation : the offset the turns cannot separate may multiply the station sigma by at most this ...
    max_sigma_arcsec : ... unless the station sigma stays below this
    pm_sigma_mas_yr : per-axis uncertainty of a field's mean proper motion, for catalogs without proper motions
    """

    max_deflection_arcsec: float = 90.0
    max_reduced_chi2: float = 4.0
    max_rejected_fraction: float = 0.25
    max_offset_inflation: float = 3.0
    max_sigma_arcsec: float = 0.05
    pm_sigma_mas_yr: float = 15.0

    def __post_init__(self) -> None:
        for name in ("max_deflection_arcsec", "max_reduced_chi2", "max_offset_inflation", "max_sigma_arcsec",
                     "pm_sigma_mas_yr"):
            if not getattr(self, name) > 0:
                raise ValueError(f"QualityLimits: {name} must be > 0, got {getattr(self, name)!r}")
        if not 0 < self.max_rejected_fraction < 1:
            raise ValueError(f"QualityLimits: max_rejected_fraction must be in (0, 1), got {self.max_rejected_fraction!r}")


@dataclass(frozen=True)
class QualityWarning:
    """One gate that fired: which, the likely cause in words, and the number behind it."""

    gate: str
    message: str
    value: float
    limit: float | None = None

    def to_document(self) -> dict:
        return {"gate": self.gate, "message": self.message, "value": _num(self.value, 6),
                "limit": _num(self.limit, 6) if self.limit is not None else None}


#: order of the warnings: the most specific cause first (the first line of a suspect run names it)
_ORDER = ("prior", "parity", "clock", "tilt_missing", "tilt", "drift", "groups", "offset", "deflection", "catalog", "chi2")


@dataclass(frozen=True)
class CycleDiagnostics:
    """What the gates need from the final cycle fit (fitted frames only, arcsec).

    Attributes
    ----------
    positions : (F,) frame positions
    y : (F, 2) tilt-corrected frame zeniths (east, north) in the trial tangent plane
    C : (F, 2, 2) their covariances
    G : (F, 2, 2) ``-M_k^-1``: how the camera-fixed offset moves each zenith
    used : (F,) frames kept in the cycle fit
    times_s : (F,) frame times since the first, SI seconds
    u : (F, 2) the tilt correction applied to each frame as a camera-fixed shift (``M_k`` times its zenith shift)
    with_offset : whether the cycle fit estimated the offset
    offset_prior : (2, 2) prior precision of the offset (arcsec^-2), zeros for none
    consensus : ``(consistent_set(self),)`` where the cycle fit's robust start already found it, else ``()``
    """

    positions: np.ndarray
    y: np.ndarray
    C: np.ndarray
    G: np.ndarray
    used: np.ndarray
    times_s: np.ndarray
    u: np.ndarray
    with_offset: bool
    offset_prior: np.ndarray
    consensus: tuple = ()


def _wls(y, W, A, prior=None):
    """Weighted least squares ``y_k = A_k x`` (per-frame 2x2 weights); returns x, inverse normal, chi2."""
    normal = np.einsum("kji,kjl,klm->im", A, W, A)
    if prior is not None:
        normal = normal + prior
    rhs = np.einsum("kji,kjl,kl->i", A, W, y)
    try:
        inv = np.linalg.inv(normal)
    except np.linalg.LinAlgError:
        inv = np.linalg.pinv(normal)
    x = inv @ rhs
    r = y - A @ x
    return x, inv, float(np.einsum("ki,kij,kj->", r, W, r))


def _base_design(diag: CycleDiagnostics) -> tuple[np.ndarray, np.ndarray | None]:
    n = len(diag.y)
    eye = np.broadcast_to(np.eye(2), (n, 2, 2))
    if not diag.with_offset:
        return np.array(eye), None
    prior = np.zeros((4, 4))
    prior[2:, 2:] = diag.offset_prior
    return np.concatenate([eye, diag.G], axis=2), prior


def _extension_test(diag: CycleDiagnostics, extra: np.ndarray, mask: np.ndarray):
    """Fit base + ``extra`` (F, 2, q) on the frames in ``mask``; returns (significance ratio, x_extra, cov_extra).

    The ratio is ``(chi2_base - chi2_ext) / max(1, chi2_ext / dof)`` over the 5-sigma chi-square quantile of
    ``q`` degrees of freedom (> 1: the extension is needed); None when there are too few degrees of freedom.
    """
    base, prior = _base_design(diag)
    q = extra.shape[2]
    y, C, A0, X = diag.y[mask], diag.C[mask], base[mask], extra[mask]
    dof = 2 * len(y) - A0.shape[2] - q
    if dof < 2:
        return None
    W = np.linalg.inv(C)
    _x, _inv, chi_base = _wls(y, W, A0, prior)
    full_prior = None if prior is None else np.pad(prior, ((0, q), (0, q)))
    x, inv, chi_ext = _wls(y, W, np.concatenate([A0, X], axis=2), full_prior)
    scale = max(1.0, chi_ext / dof)
    ratio = (chi_base - chi_ext) / scale / _chdtri(q, _P_ALARM)
    return ratio, x[-q:], inv[-q:, -q:] * scale, chi_ext / dof


def _drift_test(diag: CycleDiagnostics, mask: np.ndarray):
    """``(extension test, span s)`` of a drift on the frames in ``mask``; None without a time span."""
    t = diag.times_s - np.mean(diag.times_s[mask]) if mask.any() else diag.times_s
    span = float(np.ptp(diag.times_s[mask])) if mask.sum() >= 2 else 0.0
    if span <= 0:
        return None
    extra = t[:, None, None] * np.eye(2)[None]
    return _extension_test(diag, extra, mask), span


def _gate_drift(found, max_reduced_chi2: float = np.inf) -> list[QualityWarning]:
    """The drift warning of a :func:`_drift_test`; with ``max_reduced_chi2`` only a drift that explains them all."""
    test, span = found if found is not None else (None, 0.0)
    if test is None or test[0] <= 1.0 or test[3] > max_reduced_chi2:
        return []
    v = test[1]
    speed = float(np.hypot(*v))
    return [QualityWarning(
        "drift", f"the zenith drifts by {speed:.3g}\"/s across the cycle (east {v[0]:+.3g}, north {v[1]:+.3g} "
                 f"\"/s, {speed * span:.2f}\" over {span:.0f} s) against the Earth's rotation: the frame times "
                 "run at a wrong rate (a drifting or stuck clock) or the instrument moved", speed * span, None)]


def _gate_tilt(diag: CycleDiagnostics) -> list[QualityWarning]:
    mask = diag.used & np.any(diag.u != 0, axis=1)
    if mask.sum() < 4:
        return []
    # columns of A - I: G_k[:, i] * u_k[j] for the element (i, j)
    extra = np.stack([diag.G[:, :, i] * diag.u[:, j, None] for i in range(2) for j in range(2)], axis=2)
    test = _extension_test(diag, extra, mask)
    if test is None or test[0] <= 1.0:
        return []
    a = np.eye(2) + test[1].reshape(2, 2)
    det = float(np.linalg.det(a))
    scale = math.sqrt(abs(det))
    angle = math.degrees(math.atan2(a[1, 0] - a[0, 1], a[0, 0] + a[1, 1]))
    if det < 0 and scale > 0.3:
        cause = "the tilt readings m and n look swapped (or one of their signs flipped): tilt_arcsec is [m, n]"
    elif abs(angle) > 135 and 0.3 < scale < 3:
        cause = "the tilt signs look flipped (both m and n)"
    elif 45 < abs(angle) <= 135 and 0.3 < scale < 3:
        cause = f"the inclinometer angle looks {abs(angle):.0f} deg off (camera.inclinometer_angle_deg)"
    elif scale >= 3:
        cause = (f"the tilt readings look {scale:.3g} times too small: a wrong unit "
                 f"(degrees given as arcsec would be 3600)")
    elif scale <= 0.3:
        cause = f"the tilt readings look {1 / max(scale, 1e-12):.3g} times too large: a wrong unit"
    else:
        cause = f"the inclinometer disagrees with the zenith shifts (scale {scale:.3f}, angle {angle:+.1f} deg)"
    return [QualityWarning(
        "tilt", f"{cause}; the zenith shifts between turns say tilt = {scale:.3g} x reading turned by "
                f"{angle:+.1f} deg{' and mirrored' if det < 0 else ''} (should be 1 x, 0 deg)",
        float(np.linalg.norm(a - np.eye(2))), None)]


def _pair_solutions(diag: CycleDiagnostics) -> np.ndarray:
    """Exact station (and offset) of every pair of frames whose orientations differ enough, in pair order
    ``(0, 1), (0, 2), ...``; else of every frame. One row per solution."""
    n = len(diag.y)
    if not diag.with_offset:
        return np.asarray(diag.y, float)
    i, j = np.triu_indices(n, 1)
    eye = np.broadcast_to(np.eye(2), (len(i), 2, 2))
    A = np.concatenate([np.concatenate([eye, diag.G[i]], 2), np.concatenate([eye, diag.G[j]], 2)], 1)
    keep = np.abs(np.linalg.det(A)) > 0.05  # rotation difference above ~13 deg
    rhs = np.concatenate([diag.y[i[keep]], diag.y[j[keep]]], 1)
    return np.linalg.solve(A[keep], rhs[..., None])[..., 0]


def consistent_set(diag: CycleDiagnostics) -> tuple[np.ndarray, float] | None:
    """Least-median-of-squares consensus of the fitted frames: (inlier mask, robust scale^2).

    Every candidate solution (:func:`_pair_solutions`) is scored at once; the first with the smallest
    median squared z wins."""
    n = len(diag.y)
    if n < 4:
        return None
    base, _prior = _base_design(diag)
    W = np.linalg.inv(diag.C)
    h = (n - 1) // 2  # the largest of the better half: holds with up to half the frames bad
    X = _pair_solutions(diag)
    if len(X) == 0:
        return None
    r = diag.y[None] - np.einsum("nik,pk->pni", base, X)
    z2 = np.einsum("pni,nij,pnj->pn", r, W, r)
    med = np.partition(z2, h, axis=1)[:, h]
    best = int(np.argmin(med))
    s2 = max(1.0, float(med[best]) / (2.0 * np.log(2.0)))
    return z2[best] / s2 <= 25.0, s2


def _gate_groups(diag: CycleDiagnostics, limits: QualityLimits) -> list[QualityWarning]:
    found = diag.consensus[0] if diag.consensus else consistent_set(diag)
    if found is None:
        return []
    inl, s2 = found
    n = len(inl)
    out = ~inl
    if out.sum() < limits.max_rejected_fraction * n:
        return []
    a, b = diag.positions[inl].tolist(), diag.positions[out].tolist()
    text = f"{int(out.sum())} of {n} frames ({b}) disagree with the largest consistent set ({a})"
    # is the rest a group of its own (frames of another night or another place)?
    rest = dict(positions=diag.positions[out], y=diag.y[out], C=diag.C[out], G=diag.G[out],
                used=np.ones(int(out.sum()), bool), times_s=diag.times_s[out], u=diag.u[out],
                with_offset=diag.with_offset, offset_prior=diag.offset_prior)
    other = consistent_set(CycleDiagnostics(**rest))
    base, prior = _base_design(diag)
    W = np.linalg.inv(diag.C)
    xa = _wls(diag.y[inl], W[inl], base[inl], prior)[0]
    xb = _wls(diag.y[out], W[out], base[out], prior)[0]
    sep = float(np.hypot(*(xa[:2] - xb[:2])))
    if other is not None and other[0].mean() >= 0.75:
        text += f"; they form a second consistent group {sep:.1f}\" away: frames from another night or with wrong times?"
    else:
        text += f" (their mean station is {sep:.1f}\" away): frames from another night or with wrong times?"
    return [QualityWarning("groups", text, float(out.sum()), limits.max_rejected_fraction * n)]


def _gate_times(frames) -> list[QualityWarning]:
    times = [f.time_utc for f in frames if f.failure is None]
    if len(times) < 2:
        return []
    counts: dict = {}
    for t in times:
        counts[t] = counts.get(t, 0) + 1
    repeated = {t: c for t, c in counts.items() if c > 1}
    if not repeated:
        return []
    if len(counts) == 1:
        msg = f"all {len(times)} frames carry the same time {times[0]}: a stuck clock (time_utc)"
    else:
        n_rep = sum(repeated.values())
        msg = f"{n_rep} frames share {len(repeated)} time stamp(s) (e.g. {next(iter(repeated))}): a stuck clock?"
    return [QualityWarning("clock", msg, float(max(repeated.values())), 1.0)]


def _gate_tilt_missing(frames, tilt_mode: str) -> list[QualityWarning]:
    if tilt_mode == "none":
        return []
    usable = [f for f in frames if f.failure is None]
    missing = [f.position for f in usable if f.tilt_arcsec is None]
    if not missing:
        return []
    if len(missing) == len(usable):
        msg = ("no frame has a tilt reading (tilt_arcsec): each zenith is off by its tilt; for a camera without "
               "inclinometer say \"tilt\": \"none\" so the sigmas carry the unknown tilt")
    else:
        msg = (f"frames {missing} have no tilt reading (tilt_arcsec) while {len(usable) - len(missing)} others do: "
               "their zeniths are off by their tilt")
    return [QualityWarning("tilt_missing", msg, float(len(missing)), 0.0)]


def _gate_deflection(xi: float, eta: float, lat_deg: float, limits: QualityLimits) -> list[QualityWarning]:
    total = math.hypot(xi, eta)
    if not total > limits.max_deflection_arcsec:
        return []
    clock_s = -eta / (_SIDEREAL_ARCSEC_PER_S * math.cos(math.radians(lat_deg)))
    return [QualityWarning(
        "deflection", f"deflection {total:.0f}\" (xi {xi:+.1f}\", eta {eta:+.1f}\") is beyond a plausible "
                      f"{limits.max_deflection_arcsec:g}\": check the site (site.lat_deg off by {xi / 3600:+.4f} deg, "
                      f"site.lon_deg by {eta / 3600 / math.cos(math.radians(lat_deg)):+.4f} deg?) or the clock "
                      f"(eta alone is time_utc {abs(clock_s):.1f} s {'late' if clock_s > 0 else 'early'})",
        total, limits.max_deflection_arcsec)]


def _gate_chi2(chi2: float, dof: int, limits: QualityLimits, tilt_mode: str) -> list[QualityWarning]:
    if dof < 2 or tilt_mode == "none":  # without inclinometer the tilt scatter is expected (and in the sigmas)
        return []
    red = chi2 / dof
    # the fixed limit first: the chi-square quantile is computed only for a cycle beyond it
    if not red > limits.max_reduced_chi2 or not red > _chdtri(dof, _P_ALARM) / dof:
        return []
    return [QualityWarning(
        "chi2", f"reduced chi-square {red:.3g} > {limits.max_reduced_chi2:g}: the frames disagree far beyond their "
                "sigmas (tilt readings missing or wrong, an inclinometer noisier than inclinometer.sigma_arcsec "
                "states, frames of another time, the instrument moved)",
        red, limits.max_reduced_chi2)]


def _gate_parity(found: int | None, expected: int | None) -> list[QualityWarning]:
    if found is None or expected is None or found == expected:
        return []
    return [QualityWarning(
        "parity", f"the star lists are mirrored against the camera description (parity {found:+d} found, "
                  f"camera.parity {expected:+d}): a transposed (x and y swapped) or mirrored star list",
        float(found), float(expected))]


def offset_gate(sigma: float, sigma_known: float, spread: float, estimated: bool, prior_px: float,
                 limits: QualityLimits) -> list[QualityWarning]:
    inflation = sigma / sigma_known if sigma_known > 0 else math.inf
    if inflation <= limits.max_offset_inflation or sigma <= limits.max_sigma_arcsec:
        return []
    how = ("is estimated only weakly" if estimated else
           "is not separated at all and is in the station")
    return [QualityWarning(
        "offset", f"the offset that turns with the camera (principal point, inclinometer zero) {how}: the turns "
                  f"span too little (spread {spread:.3f}); station sigma {sigma:.3g}\" with the stated prior of "
                  f"{prior_px:g} px, {sigma_known:.3g}\" were it known: add frames at opposite turns",
        inflation, limits.max_offset_inflation)]


def catalog_gate(catalog: str, epoch_sigma_arcsec: float, years: float) -> list[QualityWarning]:
    if epoch_sigma_arcsec <= 0:
        return []
    return [QualityWarning(
        "catalog", f"catalog {catalog} has no proper motions: its positions are {years:.1f} years old; the sigmas "
                   f"include {epoch_sigma_arcsec:.3f}\" for the field's mean motion (use hip2)",
        epoch_sigma_arcsec, 0.0)]


def station_gates(cycle, station, parity_found: int | None, limits: QualityLimits) -> list[QualityWarning]:
    """The direct checks: frame times, missing tilts, parity, the deflection bound, the reduced chi-square.

    ``cycle`` is the :class:`dzc.cycle.CycleInput`, ``station`` the :class:`StationResult`.
    """
    tilt_mode = getattr(cycle, "tilt_mode", "inclinometer")
    return (_gate_times(cycle.frames) + _gate_tilt_missing(cycle.frames, tilt_mode)
            + _gate_parity(parity_found, getattr(cycle, "parity", None))
            + _gate_deflection(station.xi_arcsec, station.eta_arcsec, station.geodetic_lat_deg, limits)
            + _gate_chi2(station.chi2, station.dof, limits, tilt_mode))


def sort_warnings(warnings: list[QualityWarning]) -> tuple[QualityWarning, ...]:
    """The warnings, most specific cause first."""
    return tuple(sorted(warnings, key=lambda w: _ORDER.index(w.gate) if w.gate in _ORDER else len(_ORDER)))


def model_gates(diag: CycleDiagnostics, limits: QualityLimits, tilt_mode: str) -> list[QualityWarning]:
    """The gates that test the cycle fit's model: drift, tilt consistency, consistent groups."""
    # a drift that explains every frame (frames the cycle fit left out too) is the cause, not two groups
    every = np.ones(len(diag.y), bool)
    drift = _drift_test(diag, every)
    explained = _gate_drift(drift, limits.max_reduced_chi2)
    # with every frame used, the drift test of the used frames is that same test
    out = explained or _gate_drift(drift if diag.used.all() else _drift_test(diag, diag.used))
    if tilt_mode != "none":
        out += _gate_tilt(diag)
    return out + ([] if explained else _gate_groups(diag, limits))


__all__ = ["CycleDiagnostics", "QualityLimits", "QualityWarning", "catalog_gate", "consistent_set", "model_gates",
           "offset_gate", "sort_warnings", "station_gates"]
