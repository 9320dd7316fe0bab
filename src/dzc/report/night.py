"""Night and campaign reports: a page per station-night, a campaign page with the summary and a map.

Layout of a campaign folder (``write_campaign(folder, nights, links)``)::

    report.html              campaign: every station-night, the deflection map, the tables
    nights/<slug>.html       one station-night: result, time series, Allan deviation, its cycles
    plots/<slug>-series.png  Phi, Lambda, xi, eta per frame and per cycle against time, mean and band
    plots/<slug>-allan.png   Allan deviation of the cycle series
    plots/deflection-map.png quiver map of the deflection vectors of all stations
    tables/nights.{csv,parquet}, tables/cycles.{csv,parquet}, tables/frames.{csv,parquet}

Offline, like the cycle report: no scripts, relative links, text escaped, files written atomically
(PNGs and tables first, pages last).
"""

from __future__ import annotations

import math
import os
import re
from pathlib import Path

import numpy as np

from ..io.tables import CYCLE_COLUMNS, FRAME_COLUMNS, NIGHT_COLUMNS, cycle_rows, frame_rows, night_rows, write_table
from ..nights import NightResult, parse_utc
from ._files import atomic_write_text
from .html import CSS, dms, esc, fmt
from .plots import _figure, _finish, nice_number

__all__ = ["CAMPAIGN_ENTRIES", "night_slug", "plot_allan", "plot_deflection_map", "plot_night_series",
           "write_campaign"]

#: What :func:`write_campaign` puts into its folder.
CAMPAIGN_ENTRIES = frozenset({"report.html", "nights", "plots", "tables"})


def night_slug(night: NightResult) -> str:
    """A file-name-safe ``station-night`` name."""
    return re.sub(r"[^A-Za-z0-9._-]+", "_", f"{night.station}-{night.night}").strip("._") or "night"


def _hours(utc: str, t0) -> float:
    return (parse_utc(utc) - t0).total_seconds() / 3600.0


def _series(night: NightResult):
    """Per cycle and per frame: hours since the first frame, north/east offsets (arcsec) from the night's mean,
    xi, eta; NaN for cycles whose positioning failed."""
    t0 = parse_utc(night.first_utc)
    ok = night.n_cycles > 0
    lat0 = night.lat_deg if ok else night.cycles[0].geodetic_lat_deg
    lon0 = night.lon_deg if ok else night.cycles[0].geodetic_lon_deg
    cos0 = math.cos(math.radians(lat0))
    cyc = {k: [] for k in ("t", "north", "east", "xi", "eta", "s_n", "s_e", "used")}
    frm = {k: [] for k in ("t", "north", "east", "xi", "eta")}
    for c, used in zip(night.cycles, night.used):
        cyc["t"].append(_hours(c.mid_utc, t0))
        cyc["north"].append((c.lat_deg - lat0) * 3600.0)
        cyc["east"].append(((c.lon_deg - lon0 + 180.0) % 360.0 - 180.0) * 3600.0 * cos0)
        cyc["xi"].append(c.xi_arcsec)
        cyc["eta"].append(c.eta_arcsec)
        cyc["s_n"].append(c.lat_sigma_arcsec)
        cyc["s_e"].append(c.east_sigma_arcsec)
        cyc["used"].append(bool(used))
        for f in c.frames:
            frm["t"].append(_hours(f.mid_utc, t0))
            frm["north"].append((f.lat_deg - lat0) * 3600.0)
            frm["east"].append(((f.lon_deg - lon0 + 180.0) % 360.0 - 180.0) * 3600.0 * cos0)
            frm["xi"].append(f.xi_arcsec)
            frm["eta"].append(f.eta_arcsec)
    return {k: np.asarray(v, float if k != "used" else bool) for k, v in cyc.items()}, \
        {k: np.asarray(v, float) for k, v in frm.items()}


def plot_night_series(night: NightResult, path, dpi: int = 100) -> Path:
    """Four panels against time: Phi and Lambda cos Phi (offsets from the night's mean), xi and eta; frames as
    grey dots, cycles with their 1-sigma bars (rejected ones as red crosses), the mean as a line with its
    1-sigma band (dark) and the between-cycle scatter (light)."""
    cyc, frm = _series(night)
    fig = _figure(11.0, 6.4)
    axes = fig.subplots(2, 2, sharex=True)
    ok = night.n_cycles > 0
    panels = [
        (axes[0, 0], "north", "s_n", 0.0, night.north, "Phi - mean (arcsec)",
         f"Phi = {dms(night.lat_deg)} +- {night.north.sigma:.3f}\"" if ok else "Phi"),
        (axes[1, 0], "east", "s_e", 0.0, night.east, "(Lambda - mean) cos Phi (arcsec)",
         f"Lambda = {dms(night.lon_deg)} +- {night.lon_sigma_arcsec:.3f}\"" if ok else "Lambda"),
        (axes[0, 1], "xi", "s_n", night.xi.value, night.xi, "xi (arcsec)",
         f"xi = {night.xi.value:+.3f}\" +- {night.xi.sigma:.3f}\"" if ok else "xi"),
        (axes[1, 1], "eta", "s_e", night.eta.value, night.eta, "eta (arcsec)",
         f"eta = {night.eta.value:+.3f}\" +- {night.eta.sigma:.3f}\"" if ok else "eta"),
    ]
    for ax, key, sig, mean, est, ylabel, title in panels:
        if len(frm["t"]):
            ax.plot(frm["t"], frm[key], ".", color="0.65", ms=3, label="frames", zorder=1)
        u = cyc["used"]
        ax.errorbar(cyc["t"][u], cyc[key][u], yerr=cyc[sig][u], fmt="o", color="tab:blue", ms=4, capsize=2,
                    label="cycles", zorder=3)
        if (~u).any():
            ax.plot(cyc["t"][~u], cyc[key][~u], "x", color="tab:red", ms=7, mew=2, label="rejected", zorder=4)
        if ok and math.isfinite(mean):
            ax.axhline(mean, color="k", lw=1.2, label="night mean", zorder=2)
            ax.axhspan(mean - est.sigma, mean + est.sigma, color="tab:blue", alpha=0.25, lw=0, label="+-1 sigma of mean")
            spread = est.scatter if math.isfinite(est.scatter) else 0.0
            if spread > 0:
                ax.axhspan(mean - spread, mean + spread, color="tab:blue", alpha=0.08, lw=0, label="+-1 cycle scatter")
        ax.set_ylabel(ylabel, fontsize=9)
        ax.set_title(title, fontsize=9)
        ax.tick_params(labelsize=8)
        ax.grid(alpha=0.3)
    for ax in axes[1]:
        ax.set_xlabel(f"hours since {night.first_utc[:19]} UTC", fontsize=9)
    axes[0, 0].legend(fontsize=7, loc="best", ncol=2)
    fig.suptitle(f"{night.station}, night of {night.night}: {night.n_cycles} cycles used, "
                 f"{len(night.rejected)} rejected", fontsize=11)
    fig.subplots_adjust(left=0.08, right=0.985, bottom=0.09, top=0.89, wspace=0.22, hspace=0.22)  # fixed: no layout pass
    return _finish(fig, path, dpi)


def plot_allan(night: NightResult, path, dpi: int = 100) -> Path:
    """Allan deviation of the cycle series, north and east, against averaging time, with the white-noise
    line ``adev(1) / sqrt(m)`` and the formal sigma of one cycle."""
    fig = _figure(6.4, 4.4)
    ax = fig.subplots()
    drew = False
    for adev, label, color in ((night.allan_north, "north (Phi)", "tab:blue"),
                               (night.allan_east, "east (Lambda cos Phi)", "tab:orange")):
        if not adev.m:
            continue
        tau_min = np.array(adev.tau_s) / 60.0 if all(math.isfinite(t) for t in adev.tau_s) else np.array(adev.m, float)
        ax.loglog(tau_min, adev.adev_arcsec, "o-", color=color, label=label)
        ax.loglog(tau_min, adev.adev_arcsec[0] / np.sqrt(np.array(adev.m, float)), ":", color=color,
                  label=f"{label.split()[0]}: white noise")
        drew = True
    formal = [c.lat_sigma_arcsec for c, u in zip(night.cycles, night.used) if u]
    if formal and drew:
        ax.axhline(float(np.median(formal)), color="0.4", ls="--", lw=1, label="formal sigma of a cycle")
    if not drew:
        ax.text(0.5, 0.5, "fewer than 2 cycles: no Allan deviation", ha="center", transform=ax.transAxes)
    finite = all(math.isfinite(t) for t in night.allan_north.tau_s)
    ax.set_xlabel("averaging time (min)" if finite else "cycles averaged", fontsize=9)
    ax.set_ylabel("Allan deviation (arcsec)", fontsize=9)
    from matplotlib.ticker import FormatStrFormatter

    for axis in (ax.xaxis, ax.yaxis):  # plain numbers, not 2 x 10^1
        axis.set_major_formatter(FormatStrFormatter("%g"))
        axis.set_minor_formatter(FormatStrFormatter("%g"))
    ax.set_title(f"{night.station}, {night.night}: how the error falls with observing time", fontsize=10)
    ax.grid(alpha=0.3, which="both")
    if drew:
        ax.legend(fontsize=7)
    fig.subplots_adjust(left=0.14, right=0.97, bottom=0.12, top=0.91)  # fixed margins: no layout pass
    return _finish(fig, path, dpi)


def _station_means(nights: list[NightResult]) -> dict[str, dict]:
    """Per station: site (mean of its nights), inverse-variance mean xi, eta over its nights, and each night's."""
    out: dict[str, dict] = {}
    for n in nights:
        if n.n_cycles == 0:
            continue
        s = out.setdefault(n.station, {"lat": [], "lon": [], "xi": [], "eta": [], "w_xi": [], "w_eta": []})
        s["lat"].append(n.lat_deg)
        s["lon"].append(n.lon_deg)
        s["xi"].append(n.xi.value)
        s["eta"].append(n.eta.value)
        s["w_xi"].append(1.0 / max(n.xi.sigma, 1e-6) ** 2)
        s["w_eta"].append(1.0 / max(n.eta.sigma, 1e-6) ** 2)
    for s in out.values():
        s["mean_xi"] = float(np.average(s["xi"], weights=s["w_xi"]))
        s["mean_eta"] = float(np.average(s["eta"], weights=s["w_eta"]))
    return out


def plot_deflection_map(nights: list[NightResult], path, dpi: int = 100) -> Path:
    """Quiver map: at each station an arrow (eta east, xi north), the mean of its nights; each night faintly."""
    stations = _station_means(nights)
    fig = _figure(8.0, 6.0)
    ax = fig.subplots()
    if not stations:
        ax.text(0.5, 0.5, "no station-night with a result", ha="center", transform=ax.transAxes)
        return _finish(fig, path, dpi)
    lat = np.array([np.mean(s["lat"]) for s in stations.values()])
    lon = np.array([np.mean(s["lon"]) for s in stations.values()])
    span = max(float(np.ptp(lat)), float(np.ptp(lon)), 0.01)
    biggest = max(max(math.hypot(x, e) for x, e in zip(s["xi"], s["eta"])) for s in stations.values()) or 1.0
    key = nice_number(biggest)
    per_arcsec = 0.25 * span / key  # the largest arrow a quarter of the map
    for (name, s), la, lo in zip(stations.items(), lat, lon):
        for xi, eta in zip(s["xi"], s["eta"]):
            ax.annotate("", xy=(lo + eta * per_arcsec, la + xi * per_arcsec), xytext=(lo, la),
                        arrowprops=dict(arrowstyle="->", color="tab:blue", alpha=0.25, lw=1))
        ax.annotate("", xy=(lo + s["mean_eta"] * per_arcsec, la + s["mean_xi"] * per_arcsec), xytext=(lo, la),
                    arrowprops=dict(arrowstyle="-|>", color="tab:blue", lw=2))
        ax.plot(lo, la, "k^", ms=6)
        ax.annotate(f"{name}\nxi {s['mean_xi']:+.2f}\", eta {s['mean_eta']:+.2f}\" ({len(s['xi'])} nights)",
                    (lo, la), textcoords="offset points", xytext=(6, -14), fontsize=7)
    pad = 0.4 * span
    ax.set_xlim(lon.min() - pad, lon.max() + pad)
    ax.set_ylim(lat.min() - pad, lat.max() + pad)
    x0, y0 = lon.min() - 0.3 * span, lat.min() - 0.3 * span
    ax.annotate("", xy=(x0 + key * per_arcsec, y0), xytext=(x0, y0),
                arrowprops=dict(arrowstyle="-|>", color="k", lw=2))
    ax.text(x0, y0 + 0.03 * span, f"{key:g}\" deflection", fontsize=8)
    ax.set_xlabel("longitude (deg east)", fontsize=9)
    ax.set_ylabel("latitude (deg north)", fontsize=9)
    ax.set_title("deflection of the vertical: arrow = (eta east, xi north), station mean; faint: each night",
                 fontsize=9)
    ax.grid(alpha=0.3)
    fig.subplots_adjust(left=0.11, right=0.97, bottom=0.1, top=0.93)  # fixed margins: no layout pass
    return _finish(fig, path, dpi)


# ------------------------------------------------------------------------------------------------ pages
def _page(title: str, body: str) -> str:
    return (f"<!DOCTYPE html>\n<html lang=\"en\"><head><meta charset=\"utf-8\"><title>{esc(title)}</title>"
            f"<style>{CSS}</style></head><body>{body}</body></html>\n")


def _rel(target: str | os.PathLike, start: Path) -> str:
    return Path(os.path.relpath(Path(target).absolute(), start.absolute())).as_posix()


def _night_page(n: NightResult, folder: Path, links: dict[str, str]) -> str:
    d = n.to_document()
    slug = night_slug(n)
    why = dict(n.rejected)
    ok = n.n_cycles > 0
    res = (f"<table><tbody>"
           f"<tr><th>Phi</th><td>{esc(dms(n.lat_deg) if ok else '—')} +- {esc(fmt(d['lat_sigma_arcsec'], 3))}\"</td></tr>"
           f"<tr><th>Lambda</th><td>{esc(dms(n.lon_deg) if ok else '—')} +- {esc(fmt(d['lon_sigma_arcsec'], 3))}\"</td></tr>"
           f"<tr><th>xi</th><td>{esc(fmt(d['xi_arcsec'], 3))}\" +- {esc(fmt(d['xi_sigma_arcsec'], 3))}\"</td></tr>"
           f"<tr><th>eta</th><td>{esc(fmt(d['eta_arcsec'], 3))}\" +- {esc(fmt(d['eta_sigma_arcsec'], 3))}\"</td></tr>"
           f"<tr><th>cycles</th><td>{n.n_cycles} used, {len(n.rejected)} rejected</td></tr>"
           f"<tr><th>time</th><td>{esc(d['first_utc'][:19])} .. {esc(d['last_utc'][:19])} UTC ({d['span_h']:.2f} h)</td></tr>"
           f"<tr><th>between-cycle scatter</th><td>north {esc(fmt(d['between_cycle_north_arcsec'], 3))}\", east "
           f"{esc(fmt(d['between_cycle_east_arcsec'], 3))}\" beyond the formal sigmas (in the sigmas above)</td></tr>"
           f"</tbody></table>")
    rows = []
    for c, used in zip(n.cycles, n.used):
        link = links.get(c.manifest)
        name = Path(c.manifest).parent.name or c.manifest
        cell = f"<a href=\"{esc(_rel(link, folder))}\">{esc(name)}</a>" if link else esc(name)
        status = "used" if used else f"rejected: {why.get(c.manifest, '')}"
        rows.append(f"<tr class=\"{'' if used else 'failed'}\"><td>{cell}</td><td>{esc(c.mid_utc[:19])}</td>"
                    + "".join(f"<td class=\"n\">{esc(fmt(v, k))}</td>" for v, k in (
                        (c.xi_arcsec, 3), (c.xi_sigma_arcsec, 3), (c.eta_arcsec, 3), (c.eta_sigma_arcsec, 3)))
                    + f"<td>{esc(c.quality)}</td><td>{esc(status)}</td></tr>")
    head = "".join(f"<th>{h}</th>" for h in ("cycle (report)", "mid UTC", "xi (\")", "sigma", "eta (\")", "sigma",
                                            "quality", "status"))
    plots = _rel(folder.parent / "plots", folder)
    body = (f"<nav><a href=\"../report.html\">campaign</a></nav><h1>{esc(n.station)}, night of {esc(n.night)}</h1>"
            f"<h2>Result</h2>{res}"
            f"<h2>Time series</h2><figure><img src=\"{esc(plots)}/{esc(slug)}-series.png\" alt=\"time series\">"
            f"<figcaption>Per frame (grey) and per cycle (blue, 1-sigma bars; red crosses: rejected); the night's mean "
            f"with the 1-sigma band of the mean (dark) and the between-cycle scatter (light).</figcaption></figure>"
            f"<h2>Allan deviation</h2><figure><img src=\"{esc(plots)}/{esc(slug)}-allan.png\" alt=\"Allan deviation\">"
            f"<figcaption>Overlapping Allan deviation of the cycle series: along the dotted white-noise line the error "
            f"falls as 1/sqrt(time); a flatter curve is correlated (refraction) noise that more cycles do not remove."
            f"</figcaption></figure>"
            f"<h2>Cycles</h2><table><thead><tr>{head}</tr></thead><tbody>{''.join(rows)}</tbody></table>")
    return _page(f"{n.station} {n.night}", body)


def _campaign_page(nights: list[NightResult]) -> str:
    rows = []
    for n in nights:
        d = n.to_document()
        rows.append(f"<tr><td><a href=\"nights/{esc(night_slug(n))}.html\">{esc(n.station)}</a></td><td>{esc(n.night)}</td>"
                    f"<td class=\"n\">{n.n_cycles}</td><td class=\"n\">{len(n.rejected)}</td>"
                    f"<td>{esc(dms(n.lat_deg) if n.n_cycles else '—')}</td><td>{esc(dms(n.lon_deg) if n.n_cycles else '—')}</td>"
                    + "".join(f"<td class=\"n\">{esc(fmt(d[k], 3))}</td>" for k in (
                        "xi_arcsec", "xi_sigma_arcsec", "eta_arcsec", "eta_sigma_arcsec")) + "</tr>")
    head = "".join(f"<th>{h}</th>" for h in ("station", "night", "cycles", "rejected", "Phi", "Lambda", "xi (\")",
                                            "sigma", "eta (\")", "sigma"))
    tables = " ".join(f"<a href=\"tables/{t}.{ext}\">{t}.{ext}</a>" for t in ("nights", "cycles", "frames")
                      for ext in ("csv", "parquet"))
    body = (f"<h1>Campaign: {len(nights)} station-night(s), {len({n.station for n in nights})} station(s)</h1>"
            f"<h2>Station-nights</h2><table><thead><tr>{head}</tr></thead><tbody>{''.join(rows)}</tbody></table>"
            f"<p class=\"note\">Tables (units in the column names and in the Parquet metadata): {tables}</p>"
            f"<h2>Deflection of the vertical</h2><figure><img src=\"plots/deflection-map.png\" alt=\"deflection map\">"
            f"</figure>")
    return _page("dzc campaign", body)


def write_campaign(folder: str | os.PathLike, nights: list[NightResult], links: dict[str, str] | None = None) -> Path:
    """Write the campaign folder (see the module docstring); ``links`` maps a cycle's manifest to its report
    (a path, made relative in the pages). Returns the campaign's ``report.html``."""
    folder = Path(folder)
    links = links or {}
    for n in nights:
        slug = night_slug(n)
        plot_night_series(n, folder / "plots" / f"{slug}-series.png")
        plot_allan(n, folder / "plots" / f"{slug}-allan.png")
    plot_deflection_map(nights, folder / "plots" / "deflection-map.png")
    write_table(night_rows(nights), NIGHT_COLUMNS, folder / "tables" / "nights")
    write_table(cycle_rows(nights), CYCLE_COLUMNS, folder / "tables" / "cycles")
    write_table(frame_rows(nights), FRAME_COLUMNS, folder / "tables" / "frames")
    for n in nights:
        atomic_write_text(folder / "nights" / f"{night_slug(n)}.html", _night_page(n, folder / "nights", links))
    return atomic_write_text(folder / "report.html", _campaign_page(nights))

