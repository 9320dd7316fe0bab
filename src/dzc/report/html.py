"""A self-contained HTML report of a solved cycle: DIR/report.html and PNGs under DIR/plots/.

What figures it holds depends on the report level (:mod:`dzc.report.draw`): ``full`` every
frame's, ``summary`` the station and the cycle's refit residuals only (every table either way).
This module imports no matplotlib: the figures are drawn by :func:`dzc.report.draw.draw_figures`.

Offline: no scripts, no web fonts, no CDN; small CSS inline; images by relative links.
Every file is written atomically (temporary file in the same folder, then ``os.replace``),
the PNGs first and report.html last, so an interrupted run leaves the previous report (or
none), never a half-written one.  All text taken from the document is HTML-escaped.
"""

from __future__ import annotations

import datetime as _dt
import html as _html
import math
import warnings
from pathlib import Path
from urllib.parse import quote

from ..angles import UNICODE, format_dms
from . import _geometry as P
from ._files import atomic_write_text
from .draw import PLOTS_DIR, draw_figures, frame_label, resolve_level
REPORT_NAME = "report.html"

CSS = """
body{font:14px/1.45 system-ui,-apple-system,"Segoe UI",Roboto,Helvetica,Arial,sans-serif;color:#222;
 margin:1.5em auto;max-width:1180px;padding:0 1em}
h1{font-size:1.6em;margin-bottom:.2em}h2{font-size:1.25em;border-bottom:1px solid #ccc;margin-top:1.8em}
h3{font-size:1.05em;margin:1.2em 0 .3em}
table{border-collapse:collapse;margin:.5em 0 1em;font-size:13px}
th,td{border:1px solid #ccc;padding:2px 7px;vertical-align:top}
th{background:#eef1f5;text-align:center}td.n{text-align:right;font-variant-numeric:tabular-nums}
tr:nth-child(even) td{background:#fafafa}tr.failed td{background:#fde8e8}tr.outlier td{background:#fff4df}
tfoot td{font-weight:600;background:#eef1f5}
.ok{color:#1b6e20}.meta{color:#555}.note{color:#555;font-size:13px}.bad{color:#b00020;font-weight:600}
figure{margin:.6em 0 1.2em}figure img{max-width:100%;height:auto;border:1px solid #ddd}
figcaption{font-size:12.5px;color:#555;max-width:900px}
.frame{border-top:1px dashed #ccc;padding-top:.3em}.pair{display:flex;flex-wrap:wrap;gap:10px}
nav a{margin-right:1em}code{font-size:12.5px}
"""


# --------------------------------------------------------------------------- formatting
def esc(v) -> str:
    """HTML-escape anything (quotes too)."""
    return _html.escape("" if v is None else str(v), quote=True)


def _is_num(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def fmt(v, digits: int | None = None, dash: str = "—") -> str:
    """A number with ``digits`` decimals (ints as they are); None / NaN as a dash; other values as text."""
    if v is None:
        return dash
    if isinstance(v, bool):
        return "yes" if v else "no"
    if _is_num(v):
        if not math.isfinite(v):
            return dash
        if digits is None or (isinstance(v, int) and digits == 0):
            return str(v)
        return f"{v:.{digits}f}"
    return str(v)


def _cell(v, digits: int | None = None, num: bool | None = None) -> str:
    num = _is_num(v) if num is None else num
    return f'<td class="n">{esc(fmt(v, digits))}</td>' if num else f"<td>{esc(fmt(v, digits))}</td>"


def _table(headers: list[str], rows: list[str], foot: str = "", caption: str = "") -> str:
    head = "".join(f"<th>{esc(h)}</th>" for h in headers)
    cap = f"<caption class=\"note\">{esc(caption)}</caption>" if caption else ""
    return (f"<table>{cap}<thead><tr>{head}</tr></thead><tbody>{''.join(rows)}</tbody>"
            f"{f'<tfoot>{foot}</tfoot>' if foot else ''}</table>")


def dms(deg, digits: int = 3, signs: str = "+-") -> str:
    """Degrees as ±DD°MM′SS.sss″ (:func:`dzc.angles.format_dms`, the one formatter: right at every carry)."""
    return format_dms(deg, digits, signs, UNICODE)


_frame_label = frame_label


def _is_anchor_frame(doc: dict, fr: dict) -> bool:
    """An anchor frame of a common-mode cycle (identified by triangles, not predicted)."""
    s = fr.get("stats") or {}
    pos = fr.get("position")
    if pos in (doc.get("anchors") or []) and fr.get("anchor") is None:
        return fr.get("status") == "identified" and "fallback_reason" not in s
    return (doc.get("mode") == "common" and fr.get("anchor") is None and fr.get("status") == "identified"
            and "fallback_reason" not in s and not fr.get("common_stars"))


def _counts(fr: dict) -> tuple[int, int]:
    stars = fr.get("stars") or []
    return len(stars), sum(1 for s in stars if s.get("id") is not None)


def _img(rel: str, alt: str, caption: str = "") -> str:
    src = esc(quote(rel))
    cap = f"<figcaption>{caption}</figcaption>" if caption else ""
    return f'<figure><a href="{src}"><img src="{src}" alt="{esc(alt)}" loading="lazy"></a>{cap}</figure>'


# --------------------------------------------------------------------------- sections
def _header(doc: dict) -> str:
    st = doc.get("stats") or {}
    frames = doc.get("frames") or []
    n_ok = sum(1 for f in frames if f.get("status") == "identified")
    anchors = ", ".join(str(a) for a in doc.get("anchors") or []) or "—"
    w, h = P.camera_size(doc)
    cam_note = "" if doc.get("camera") else " (not in the document; assumed)"
    try:
        from importlib.metadata import version
        ver = version("dzc")
    except Exception:  # pragma: no cover - not installed
        ver = "?"
    when = _dt.datetime.now(_dt.timezone.utc).strftime("%Y-%m-%d %H:%M:%S UTC")
    items = [
        ("manifest", doc.get("manifest", "—")),
        ("mode", doc.get("mode", "—")),
        ("anchors", anchors + (" (chosen automatically)" if doc.get("anchors_chosen") else "")),
        ("frames identified", f"{n_ok} / {len(frames)}"),
        ("identified stars", f"{fmt(st.get('n_identified_stars'))} ({fmt(st.get('n_common'))} common, "
                             f"{fmt(st.get('n_new'))} new)"),
        ("camera", f"{w} × {h} px{cam_note}"),
    ]
    rows = "".join(f"<tr><th>{esc(k)}</th><td>{esc(v)}</td></tr>" for k, v in items)
    return (f"<h1>DZC cycle report</h1><p class=\"meta\">generated {esc(when)} by dzc {esc(ver)}</p>"
            f"<table>{rows}</table>")


def _quality_section(doc: dict) -> str:
    """The station's quality gates, at the top of the page: ok, or suspect with each warning."""
    st = doc.get("station")
    if not isinstance(st, dict) or st.get("status") != "ok" or "quality" not in st:
        return ""
    warnings = [w for w in st.get("warnings") or [] if isinstance(w, dict)]
    if st.get("quality") == "ok":
        return '<p class="ok" id="quality"><b>Quality: ok</b> — every quality gate passed.</p>'
    items = "".join(f"<li><b>{esc(w.get('gate'))}</b>: {esc(w.get('message'))}</li>" for w in warnings)
    return (f'<div class="bad" id="quality"><p>Quality: SUSPECT — do not use this station before the cause '
            f"is found.</p><ul>{items}</ul></div>")


def _station_section(doc: dict, fig: str | None, problems: dict) -> str:
    st = doc.get("station")
    out = ['<h2 id="station">Station</h2>']
    if not isinstance(st, dict):
        out.append('<p class="note">No station solution in this document.</p>')
        return "".join(out)
    sn, se = P.station_sigmas_arcsec(st)
    pts = P.zenith_offsets_arcsec(st)
    items = [
        ("latitude Φ", f"{dms(st.get('lat_deg'), 3, 'NS')} ({fmt(st.get('lat_deg'), 8)}°) ± "
                       f"{fmt(st.get('lat_sigma_arcsec'), 3)}″"),
        ("longitude Λ", f"{dms(st.get('lon_deg'), 3, 'EW')} ({fmt(st.get('lon_deg'), 8)}°) ± "
                        f"{fmt(st.get('lon_sigma_arcsec'), 3)}″ (σ east on the sky {fmt(se, 3)}″)"),
        ("deflection ξ (north-south)", f"{fmt(st.get('xi_arcsec'), 3)}″ ± {fmt(st.get('xi_sigma_arcsec'), 3)}″"),
        ("deflection η (east-west)", f"{fmt(st.get('eta_arcsec'), 3)}″ ± {fmt(st.get('eta_sigma_arcsec'), 3)}″ "
                                     f"(correlation with ξ {fmt(st.get('xi_eta_correlation'), 2)})"),
        ("frames used", fmt(st.get("n_frames"))),
        ("stars used", fmt(st.get("n_stars"))),
        ("outlier frames", str(sum(p["outlier"] for p in pts))),
    ]
    out.append("<table>" + "".join(f"<tr><th>{esc(k)}</th><td>{esc(v)}</td></tr>" for k, v in items) + "</table>")
    if fig:
        out.append(_img(fig, "per-frame zenith estimates around the station",
                        "Per-frame zenith estimates as north/east offsets from the station, in arcsec on the sky "
                        "(east offset = ΔΛ·cos Φ). Ellipses are 2σ, from each frame's covariance where given, "
                        "else from its north/east sigmas; red crosses are outliers; the thick black ellipse is the "
                        "station's (σ north = lat_sigma, σ east = lon_sigma·cos Φ)."))
    elif "station" in problems:
        out.append(f'<p class="bad">Station plot could not be drawn: {esc(problems["station"])}</p>')
    by_pos = {p["position"]: p for p in pts}
    rows = []
    for f in st.get("frames") or []:
        p = by_pos.get(f.get("position"), {})
        cov = p.get("cov")
        sn_f = math.sqrt(cov[0, 0]) if cov is not None else None
        se_f = math.sqrt(cov[1, 1]) if cov is not None else None
        r = float(cov[0, 1] / math.sqrt(cov[0, 0] * cov[1, 1])) if cov is not None and cov[0, 0] * cov[1, 1] > 0 else None
        cls = ' class="outlier"' if f.get("outlier") else ""
        # the offset-corrected zenith where positioning gives it (the raw one carries the
        # offset that turns with the camera), as the plot above shows it
        lat = f.get("corrected_lat_deg", f.get("zenith_lat_deg"))
        lon = f.get("corrected_lon_deg", f.get("zenith_lon_deg"))
        rows.append(f"<tr{cls}>{_cell(f.get('position'))}{_cell(lat, 7)}"
                    f"{_cell(lon, 7)}{_cell(p.get('north'), 3)}{_cell(p.get('east'), 3)}"
                    f"{_cell(sn_f, 3)}{_cell(se_f, 3)}{_cell(r, 2)}<td>{'outlier' if f.get('outlier') else ''}</td></tr>")
    if rows:
        out.append("<h3>Per-frame zenith</h3>")
        if any("corrected_lat_deg" in f for f in st.get("frames") or []):
            out.append("<p>Each frame's zenith corrected for the offset that turns with the camera "
                       "(principal point and inclinometer zero), as fitted by the cycle.</p>")
        out.append(_table(["frame", "zenith φ (°)", "zenith λ (°)", "north (″)", "east (″)", "σ N (″)", "σ E (″)",
                           "corr", "flag"], rows))
    return "".join(out)


def _summary_section(doc: dict) -> str:
    rows = []
    for fr in doc.get("frames") or []:
        s = fr.get("stats") or {}
        n_det, n_id = _counts(fr)
        anchor_frame = _is_anchor_frame(doc, fr)
        failed = fr.get("status") != "identified"
        note = fr.get("reason") or s.get("fallback_reason") or ""
        if fr.get("outlier_stars"):  # matched unambiguously, far off the fit: reported, not used
            note = "; ".join(filter(None, [note, "outlier stars (not used): " + ", ".join(
                f"{o.get('id')} at {fmt(o.get('residual_px'), 2)} px" for o in fr["outlier_stars"])]))
        cls = ' class="failed"' if failed else ""
        rows.append(
            f"<tr{cls}>{_cell(fr.get('position'))}<td>{esc(fr.get('status', '?'))}</td>{_cell(n_det)}{_cell(n_id)}"
            + ('<td class="n">anchor</td><td></td>' if anchor_frame else f"{_cell(s.get('n_common'))}{_cell(s.get('n_new'))}")
            + f"{_cell(fr.get('anchor'))}{_cell(s.get('common_residual_max_px'), 3)}"
              f"{_cell(s.get('common_residual_rms_px'), 3)}{_cell(s.get('rms_px'), 3)}{_cell(fr.get('azimuth_deg'), 3)}"
              f"{_cell(s.get('triangle_comparisons'))}{_cell(s.get('identify_ms'), 2)}<td>{esc(note)}</td></tr>")
    headers = ["frame", "status", "detections", "identified", "common", "new", "anchor", "common res. max (px)",
               "common res. rms (px)", "fit rms (px)", "azimuth (°)", "triangle comparisons", "identify (ms)",
               "reason / note"]
    return ('<h2 id="frames">Frames</h2>' + _table(headers, rows) +
            '<p class="note">common / new: stars identified by prediction from the anchor frame / matched anew; '
            "common residuals are measured minus refitted prediction; fit rms is the identification fit.</p>")


def _common_table_section(doc: dict) -> str:
    """Common stars per frame, as the seed paper's Table 4."""
    rows = []
    tot_c = tot_n = tot_id = 0
    for fr in doc.get("frames") or []:
        s = fr.get("stats") or {}
        _, n_id = _counts(fr)
        tot_id += n_id
        failed = fr.get("status") != "identified"
        cls = ' class="failed"' if failed else ""
        if _is_anchor_frame(doc, fr):
            common, new, src = "anchor", "", "triangles"
        else:
            common, new = s.get("n_common"), s.get("n_new")
            src = fr.get("anchor")
            if src is None and not failed:
                src = "triangles"  # independent mode, or a fallback from prediction
            if _is_num(common):
                tot_c += common
            if _is_num(new):
                tot_n += new
        rows.append(f"<tr{cls}>{_cell(fr.get('position'))}{_cell(src, num=True)}{_cell(n_id)}{_cell(common, num=True)}"
                    f"{_cell(new, num=True)}{_cell(s.get('common_residual_max_px'), 3)}"
                    f"{_cell(s.get('prediction_rms_px'), 3)}</tr>")
    foot = (f'<tr><td>total</td><td></td><td class="n">{tot_id}</td><td class="n">{tot_c}</td>'
            f'<td class="n">{tot_n}</td><td></td><td></td></tr>')
    return ('<h2 id="common">Common stars per frame</h2>'
            + _table(["frame", "predicted from", "identified", "common stars", "new stars", "residual max (px)",
                      "prediction rms (px)"], rows, foot) +
            '<p class="note">As Table 4 of the seed paper: per frame, the stars shared with its anchor frame '
            "(identified by the reduction-model prediction) and the further stars identified anew.</p>")


COST_KEYS = [("triangles_built", "triangles built", 0), ("triangle_comparisons", "triangle comparisons", 0),
             ("identify_ms", "identification time (ms)", 1), ("n_identified_stars", "identified stars", 0),
             ("n_frames_identified", "frames identified", 0), ("n_fallbacks", "fallbacks to triangles", 0)]


def _cost_section(doc: dict) -> str:
    st = doc.get("stats") or {}
    mode = str(doc.get("mode", "this run"))
    comp = doc.get("comparison") if isinstance(doc.get("comparison"), dict) else {}
    others = [(str(k), v) for k, v in comp.items() if isinstance(v, dict)]
    headers = ["", f"{mode} (this run)"]
    for name, _ in others:
        headers += [name, f"{name} / {mode}"]
    rows = []
    for key, label, digits in COST_KEYS:
        if key not in st and not any(key in v for _, v in others):
            continue
        mine = st.get(key)
        cells = f"<th>{esc(label)}</th>{_cell(mine, digits)}"
        for _, v in others:
            theirs = v.get(key)
            ratio = None
            if _is_num(theirs) and _is_num(mine) and mine:
                ratio = theirs / mine
            cells += f"{_cell(theirs, digits)}{_cell(ratio, 2)}"
        rows.append(f"<tr>{cells}</tr>")
    out = ['<h2 id="cost">Identification cost</h2>', _table(headers, rows)]
    if not others:
        out.append('<p class="note">No comparison run in this document (a <code>comparison</code> block holds the '
                   "same cycle solved in another mode, e.g. independent).</p>")
    else:
        out.append(f'<p class="note">Ratios are the other mode\'s count over this run\'s ({esc(mode)}).</p>')
    return "".join(out)


def _model_section(doc: dict, fig: str | None, problems: dict) -> str:
    out = ['<h2 id="reduction">Reduction</h2>']
    rm = doc.get("reduction_model")
    if isinstance(rm, dict):
        items = [("focal length (px)", fmt(rm.get("focal_length_px"), 3)),
                 ("rotation pixel (px)", ", ".join(fmt(v, 3) for v in rm.get("rotation_pixel_px") or []) or "—"),
                 ("latitude used (°)", fmt(rm.get("lat_deg"), 8)), ("parity", fmt(rm.get("parity")))]
        out.append("<table>" + "".join(f"<tr><th>{esc(k)}</th><td>{esc(v)}</td></tr>" for k, v in items) + "</table>")
    else:
        out.append('<p class="note">No reduction model in this document.</p>')
    if fig:
        out.append(_img(fig, "refit residual vectors of the common stars",
                        "Refit residuals of the common stars (measured minus refitted prediction) per frame, as "
                        "exaggerated vectors (factor and scale arrow in the figure title). Axes in pixels, x right, "
                        "y down."))
    elif "residuals" in problems:
        out.append(f'<p class="bad">Residual plot could not be drawn: {esc(problems["residuals"])}</p>')
    else:
        out.append('<p class="note">No common stars with refit residuals (e.g. an independent-mode run).</p>')
    return "".join(out)


def _gallery_section(doc: dict, figs: dict, problems: dict) -> str:
    out = ['<h2 id="gallery">Frames one by one</h2>',
           '<p class="note">Pixel coordinates are 0-based, x right (column), y down (row), origin at the upper '
           "left as the image is shown with <code>img[y, x]</code>. Hollow circles: all detections (area grows "
           "with log flux); filled: identified stars by method (blue anchor, orange common, green new); the "
           "brightest identified stars carry their catalog id.</p>"]
    for i, fr in enumerate(doc.get("frames") or []):
        lab = _frame_label(fr, i)
        status = fr.get("status", "?")
        head = f"Frame {esc(fr.get('position', '?'))} — {esc(status)}"
        out.append(f'<div class="frame" id="frame-{esc(lab)}"><h3>{head}</h3>')
        if status != "identified":
            reason = fr.get("reason") or (fr.get("stats") or {}).get("fallback_reason") or "no reason given"
            out.append(f'<p class="bad">Failed: {esc(reason)}</p>')
        imgs = []
        if ("frame", lab) in figs:
            imgs.append(_img(figs[("frame", lab)], f"frame {fr.get('position')} detections"))
        if ("common", lab) in figs:
            imgs.append(_img(figs[("common", lab)], f"frame {fr.get('position')} common stars",
                             "Common stars with the anchor frame (seed Fig. 3): squares in the anchor frame, "
                             "plus signs predicted, dots measured; right, measured − predicted at true scale."))
        if imgs:
            out.append('<div class="pair">' + "".join(imgs) + "</div>")
        for kind in ("frame", "common"):
            if (kind, lab) in problems:
                out.append(f'<p class="bad">{kind} plot could not be drawn: {esc(problems[(kind, lab)])}</p>')
        out.append("</div>")
    return "".join(out)


def _gallery_note(doc: dict) -> str:
    """In place of the gallery at report level ``summary``."""
    n = len(doc.get("frames") or [])
    return ('<h2 id="gallery">Frames one by one</h2>'
            f'<p class="note">Report level <b>summary</b>: the {n} frames\' own figures (detections, common stars) '
            "are not drawn; the tables above hold their numbers. <code>dzc report DIR</code> draws them "
            "(level full), as does <code>dzc solve --report full</code>.</p>")


def render_html(doc: dict, figs: dict, problems: dict | None = None, level: str = "full") -> str:
    """The report page; ``figs`` maps plot keys to paths relative to the report; at ``level``
    ``summary`` the frames' gallery says how to draw it instead."""
    problems = problems or {}
    nav = ('<nav><a href="#station">station</a><a href="#frames">frames</a><a href="#common">common stars</a>'
           '<a href="#cost">identification cost</a><a href="#reduction">reduction</a>'
           '<a href="#gallery">frame plots</a></nav>')
    body = "".join([_header(doc), _quality_section(doc), nav, _station_section(doc, figs.get("station"), problems), _summary_section(doc),
                    _common_table_section(doc), _cost_section(doc), _model_section(doc, figs.get("residuals"), problems),
                    _gallery_section(doc, figs, problems) if level == "full" else _gallery_note(doc)])
    title = f"DZC report — {doc.get('manifest', 'cycle')}"
    return (f'<!DOCTYPE html>\n<html lang="en"><head><meta charset="utf-8">'
            f'<meta name="viewport" content="width=device-width, initial-scale=1">'
            f"<title>{esc(title)}</title><style>{CSS}</style></head>\n<body>\n{body}\n</body></html>\n")


# --------------------------------------------------------------------------- driver
def write_report(out_dir, doc: dict, *, strict_io: bool = False, level: str = "full", jobs: int = 1) -> Path:
    """Draw the plots of ``level`` into ``out_dir/plots/`` and write ``out_dir/report.html``; returns its path.

    ``level``: ``full`` (every figure) or ``summary`` (the station and the refit residuals, no
    per-frame figures; :mod:`dzc.report.draw`); ``jobs``: processes drawing the per-frame figures.
    A plot that cannot be drawn is reported in the page (and as a warning) instead of
    stopping the report; failed frames are shown with their reason. With ``strict_io`` a
    plot that cannot be *written* (``OSError``: full or read-only disk) stops the report:
    ``dzc solve --out`` then writes no folder at all rather than one missing plots."""
    level = resolve_level(level)
    if level == "none":
        raise ValueError("report level none: no report to write")
    out = Path(out_dir)
    (out / PLOTS_DIR).mkdir(parents=True, exist_ok=True)
    figs, problems, failed = draw_figures(doc, out, level, strict_io=strict_io, jobs=jobs)
    for name, reason in failed:
        warnings.warn(f"dzc report: plot {name} failed: {reason}", RuntimeWarning, stacklevel=2)
    return atomic_write_text(out / REPORT_NAME, render_html(doc, figs, problems, level))
