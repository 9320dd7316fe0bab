"""The HTML report (dzc.report): plots exist and are PNGs, tables carry the numbers, failures and
missing blocks degrade gracefully, an interrupted write never leaves a half-written report.html."""

from __future__ import annotations

import copy
import html
import json
import math
import os
import re
import sys
from pathlib import Path

import matplotlib.image
import numpy as np
import pytest

from dzc.cli import main
from dzc.report import load_result, report_from_dir, write_report
from dzc.report import plots as P

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


# --------------------------------------------------------------------------- fixtures
@pytest.fixture(scope="module")
def solved(tmp_path_factory):
    """A simulated 16-frame cycle solved in common mode and in independent mode (real pipeline)."""
    tmp = tmp_path_factory.mktemp("cycle")
    assert main(["simulate", str(tmp / "sim"), "--seed", "3", "--false", "0.1"]) == 0
    main(["solve", str(tmp / "sim" / "manifest.json"), "--out", str(tmp / "common"), "--quiet"])
    main(["solve", str(tmp / "sim" / "manifest.json"), "--out", str(tmp / "indep"), "--mode", "independent",
          "--quiet"])
    return load_result(tmp / "common"), load_result(tmp / "indep")


def fake_station(doc: dict, seed: int = 1) -> dict:
    """A consistent station block: per-frame zeniths scattered ~0.3" about the station, the
    uncertainty given every way the format allows, one outlier."""
    rng = np.random.default_rng(seed)
    lat0, lon0 = 34.2491667, 108.9516802
    coslat = math.cos(math.radians(lat0))
    frames = []
    for i, fr in enumerate(f for f in doc["frames"] if f["status"] == "identified"):
        n, e = rng.normal(0, 0.3, 2)
        entry = {"position": fr["position"], "outlier": False}
        if i == 4:
            n, e = 2.5, -1.8
            entry["outlier"] = True
        entry["zenith_lat_deg"] = lat0 + n / 3600
        entry["zenith_lon_deg"] = lon0 + e / 3600 / coslat
        if i % 3 == 0:
            entry["cov_arcsec2"] = [[0.09, 0.02], [0.02, 0.05]]
        elif i % 3 == 1:
            entry.update(sigma_north_arcsec=0.3, sigma_east_arcsec=0.22, corr=-0.4)
        else:
            entry.update(sigma_north_arcsec=0.25, sigma_east_arcsec=0.25)
        frames.append(entry)
    used = [f for f in frames if not f["outlier"]]
    return {"lat_deg": lat0 + 0.01 / 3600, "lon_deg": lon0 - 0.02 / 3600, "lat_sigma_arcsec": 0.07,
            "lon_sigma_arcsec": 0.08, "n_frames": len(used), "n_stars": 420, "xi_arcsec": 3.02,
            "eta_arcsec": -4.97, "frames": frames}


def full_doc(solved) -> dict:
    common, indep = solved
    doc = copy.deepcopy(common)
    doc["camera"] = {"width_px": 4096, "height_px": 4096}
    doc["comparison"] = {"independent": copy.deepcopy(indep["stats"])}
    doc["station"] = fake_station(doc)
    return doc


def img_sources(page: str) -> list[str]:
    return re.findall(r'<img\s[^>]*src="([^"]+)"', page)


def check_images(report: Path) -> list[Path]:
    page = report.read_text(encoding="utf-8")
    srcs = img_sources(page)
    assert srcs, "no images in the report"
    paths = []
    for src in srcs:
        assert not re.match(r"^[a-z]+:", src) and not src.startswith("/"), f"not a relative link: {src}"
        p = report.parent / html.unescape(src)
        assert p.is_file(), f"missing image {src}"
        data = p.read_bytes()
        assert len(data) > 0 and data.startswith(PNG_MAGIC), src
        img = matplotlib.image.imread(p)
        assert img.shape[0] > 100 and img.shape[1] > 100, (src, img.shape)
        paths.append(p)
    return paths


def section(page: str, anchor: str) -> str:
    start = page.index(f'id="{anchor}"')
    end = page.find("<h2", start)
    return page[start:end if end >= 0 else None]


def rows(fragment: str) -> list[list[str]]:
    out = []
    for tr in re.findall(r"<tr[^>]*>(.*?)</tr>", fragment, re.S):
        out.append([html.unescape(re.sub(r"<[^>]+>", "", c)).strip()
                    for c in re.findall(r"<t[dh][^>]*>(.*?)</t[dh]>", tr, re.S)])
    return out


# --------------------------------------------------------------------------- the full report
def test_full_report_has_valid_plots_and_the_table_numbers(solved, tmp_path):
    doc = full_doc(solved)
    before = json.dumps(doc, sort_keys=True)
    path = write_report(tmp_path, doc)
    assert path == tmp_path / "report.html" and path.is_file()
    assert json.dumps(doc, sort_keys=True) == before, "write_report must not change the document"
    page = path.read_text(encoding="utf-8")
    assert page.startswith("<!DOCTYPE html>") and page.rstrip().endswith("</html>")
    assert "could not be drawn" not in page
    # offline: no scripts, nothing fetched from elsewhere
    assert "<script" not in page and "http://" not in page and "https://" not in page

    imgs = {p.name for p in check_images(path)}
    frames = doc["frames"]
    assert {f"frame_{f['position']:02d}.png" for f in frames} <= imgs
    non_anchor = [f for f in frames if f["common_stars"]]
    assert len(non_anchor) >= 10
    assert {f"common_{f['position']:02d}.png" for f in non_anchor} <= imgs
    assert {"residuals.png", "station.png"} <= imgs
    assert all(p.parent == tmp_path / "plots" for p in check_images(path))

    # Table 4: common stars per frame
    t4 = {r[0]: r for r in rows(section(page, "common")) if r and r[0].isdigit()}
    for f in frames:
        r = t4[str(f["position"])]
        if f["position"] in doc["anchors"]:
            assert r[3] == "anchor"
        else:
            assert r[1] == str(f["anchor"])
            assert r[3] == str(f["stats"]["n_common"])
            assert r[4] == str(f["stats"]["n_new"])
    total = [r for r in rows(section(page, "common")) if r and r[0] == "total"][0]
    assert total[2] == str(doc["stats"]["n_identified_stars"])
    assert total[3] == str(doc["stats"]["n_common"]) and total[4] == str(doc["stats"]["n_new"])

    # identification cost: both modes and their ratio
    cost = {r[0]: r[1:] for r in rows(section(page, "cost")) if r}
    st, ind = doc["stats"], doc["comparison"]["independent"]
    for key, label in (("triangle_comparisons", "triangle comparisons"), ("triangles_built", "triangles built")):
        assert cost[label][0] == str(st[key]) and cost[label][1] == str(ind[key])
        assert cost[label][2] == f"{ind[key] / st[key]:.2f}"
    assert ind["triangle_comparisons"] > st["triangle_comparisons"]
    assert cost["identification time (ms)"][0] == f"{st['identify_ms']:.1f}"

    # per-frame summary
    summ = {r[0]: r for r in rows(section(page, "frames")) if r and r[0].isdigit()}
    for f in frames:
        r = summ[str(f["position"])]
        assert r[1] == "identified"
        assert r[2] == str(len(f["stars"]))
        assert r[3] == str(sum(s["id"] is not None for s in f["stars"]))
        assert r[10] == f"{f['azimuth_deg']:.3f}"

    # station: values and one row per frame, the outlier flagged
    stn = section(page, "station")
    assert "0.070″" in stn and "3.020″" in stn
    srows = [r for r in rows(stn) if r and r[0].isdigit()]
    assert len(srows) == len(doc["station"]["frames"])
    assert sum(r[-1] == "outlier" for r in srows) == 1

    if "matplotlib.pyplot" in sys.modules:  # no figure left open in pyplot's list
        assert sys.modules["matplotlib.pyplot"].get_fignums() == []


def test_report_from_dir_rereads_result_json(solved, tmp_path):
    doc = copy.deepcopy(solved[0])
    doc["frames"] = doc["frames"][:3]
    (tmp_path / "result.json").write_text(json.dumps(doc))
    path = report_from_dir(tmp_path)
    assert path == tmp_path / "report.html"
    check_images(path)


# --------------------------------------------------------------------------- degraded documents
def test_failed_frame_renders_with_its_reason(solved, tmp_path):
    doc = full_doc(solved)
    doc["frames"] = doc["frames"][:5] + [f for f in doc["frames"] if f["position"] in doc["anchors"]]
    fr = next(f for f in doc["frames"] if f["common_stars"])
    reason = "too few detections: 2 < 3 & <b>no</b> match"
    fr.update(status="failed", reason=reason, common_stars=[], azimuth_deg=None, anchor=None, transform=None,
              stats={"triangles_built": 12, "triangle_comparisons": 40, "hypotheses": 0, "identify_ms": 1.5})
    for s in fr["stars"]:
        s.update(id=None, method=None, residual_px=None)
    doc["station"]["frames"] = [f for f in doc["station"]["frames"] if f["position"] != fr["position"]]
    path = write_report(tmp_path, doc)
    page = path.read_text(encoding="utf-8")
    assert html.escape(reason) in page and "<b>no</b>" not in page
    assert f"frame_{fr['position']:02d}.png" in page
    assert f"common_{fr['position']:02d}.png" not in page
    summ = {r[0]: r for r in rows(section(page, "frames")) if r and r[0].isdigit()}
    assert summ[str(fr["position"])][1] == "failed" and summ[str(fr["position"])][-1] == reason
    assert summ[str(fr["position"])][3] == "0"
    check_images(path)


def test_document_without_optional_blocks_renders(solved, tmp_path):
    doc = copy.deepcopy(solved[0])
    doc["frames"] = doc["frames"][:6] + [f for f in doc["frames"] if f["position"] in doc["anchors"]]
    for key in ("station", "comparison", "camera"):
        doc.pop(key, None)
    path = write_report(tmp_path, doc)
    page = path.read_text(encoding="utf-8")
    assert "No station solution" in page and "No comparison run" in page
    assert "station.png" not in page and "4096 × 4096 px (not in the document; assumed)" in page
    cost = {r[0]: r[1:] for r in rows(section(page, "cost")) if r}
    assert cost["triangle comparisons"] == [str(doc["stats"]["triangle_comparisons"])]
    check_images(path)


def test_independent_mode_document_has_no_residual_plot(solved, tmp_path):
    doc = copy.deepcopy(solved[1])
    doc["frames"] = doc["frames"][:4]
    path = write_report(tmp_path, doc)
    page = path.read_text(encoding="utf-8")
    assert "residuals.png" not in page and "common_" not in page
    t4 = [r for r in rows(section(page, "common")) if r and r[0].isdigit()]
    assert len(t4) == 4 and all(r[1] == "triangles" for r in t4)
    assert "could not be drawn" not in page
    check_images(path)
    with pytest.raises(ValueError):
        P.plot_residuals(doc, tmp_path / "r.png")
    doc.pop("station", None)  # dzc solve adds one now; without it there is nothing to plot
    with pytest.raises(ValueError):
        P.plot_station(doc, tmp_path / "s.png")


def test_bare_document_renders(tmp_path):
    path = write_report(tmp_path, {"mode": "common", "frames": []})
    assert "DZC cycle report" in path.read_text(encoding="utf-8")


# --------------------------------------------------------------------------- atomic writes
def _failing_replace(monkeypatch, name="report.html"):
    real = os.replace

    def replace(src, dst, *a, **kw):
        if Path(dst).name == name:
            raise OSError("disk full (simulated)")
        return real(src, dst, *a, **kw)

    monkeypatch.setattr(os, "replace", replace)


def small_doc(solved) -> dict:
    doc = full_doc(solved)
    doc["frames"] = doc["frames"][:2]
    return doc


def test_interrupted_write_leaves_no_report(solved, tmp_path, monkeypatch):
    _failing_replace(monkeypatch)
    with pytest.raises(OSError, match="simulated"):
        write_report(tmp_path, small_doc(solved))
    assert not (tmp_path / "report.html").exists()
    assert not [p for p in tmp_path.rglob("*") if "report.html" in p.name], "temporary file left behind"
    assert not list(tmp_path.rglob("*.tmp"))


def test_interrupted_rewrite_keeps_the_previous_report(solved, tmp_path, monkeypatch):
    first = write_report(tmp_path, small_doc(solved)).read_bytes()
    _failing_replace(monkeypatch)
    with pytest.raises(OSError):
        write_report(tmp_path, small_doc(solved))
    assert (tmp_path / "report.html").read_bytes() == first
    assert [p.name for p in tmp_path.iterdir() if "report" in p.name] == ["report.html"]


def test_interrupted_plot_write_leaves_no_partial_png(solved, tmp_path, monkeypatch):
    _failing_replace(monkeypatch, "frame_01.png")
    with pytest.warns(RuntimeWarning, match="frame_01.png"):
        path = write_report(tmp_path, small_doc(solved))
    page = path.read_text(encoding="utf-8")
    assert "frame_01.png" not in img_sources(page) and "could not be drawn" in page
    assert not (tmp_path / "plots" / "frame_01.png").exists()
    assert not list(tmp_path.rglob("*.tmp"))
    check_images(path)


# --------------------------------------------------------------------------- helpers
def test_station_geometry():
    st = {"lat_deg": 60.0, "lon_deg": 10.0, "lat_sigma_arcsec": 0.1, "lon_sigma_arcsec": 0.2,
          "frames": [{"position": 1, "zenith_lat_deg": 60.0 + 1 / 3600, "zenith_lon_deg": 10.0 + 2 / 3600,
                      "sigma_north_arcsec": 0.3, "sigma_east_arcsec": 0.4, "corr": 0.5},
                     {"position": 2, "zenith_lat_deg": 60.0, "zenith_lon_deg": 10.0,
                      "cov_arcsec2": [[0.04, 0.01], [0.01, 0.09]], "outlier": True},
                     {"position": 3, "zenith_lat_deg": None, "zenith_lon_deg": 10.0}]}
    pts = P.zenith_offsets_arcsec(st)
    assert [p["position"] for p in pts] == [1, 2]
    assert pts[0]["north"] == pytest.approx(1.0) and pts[0]["east"] == pytest.approx(1.0)  # 2" * cos 60
    np.testing.assert_allclose(pts[0]["cov"], [[0.09, 0.06], [0.06, 0.16]])
    np.testing.assert_allclose(pts[1]["cov"], [[0.04, 0.01], [0.01, 0.09]])
    assert pts[1]["outlier"] and not pts[0]["outlier"]
    assert P.station_sigmas_arcsec(st) == pytest.approx((0.1, 0.1))
    # a 2-sigma ellipse of an uncorrelated covariance: axes 4 sigma along east (x) and north (y)
    ell = P._ellipse_en(np.diag([0.01, 0.04]), 2.0)
    assert sorted([ell.width, ell.height]) == pytest.approx([0.4, 0.8])
    assert abs(math.cos(math.radians(ell.angle))) == pytest.approx(1.0)  # major axis east-west


def test_small_helpers():
    assert P.camera_size({}) == (4096, 4096)
    assert P.camera_size({"camera": {"width_px": 2048, "height_px": 1536}}) == (2048, 1536)
    assert P.camera_size({"camera": {"width_px": None}}) == (4096, 4096)
    assert [P.nice_number(v) for v in (0.13, 0.31, 0.8, 4000)] == [0.1, 0.2, 1.0, 5000.0]


# --------------------------------------------------------------------------- report levels (issue 14)
def _plot_names(folder: Path) -> set[str]:
    return {p.name for p in (folder / "plots").iterdir()} if (folder / "plots").is_dir() else set()


def test_levels_write_their_files(solved, tmp_path):
    """full: every frame's figures and the cycle's; summary: the station and residual figures only, every
    table still there and the gallery replaced by a note saying how to draw it."""
    doc = full_doc(solved)
    frames = doc["frames"]
    full = write_report(tmp_path / "full", doc, level="full")
    expected = ({f"frame_{f['position']:02d}.png" for f in frames}
                | {f"common_{f['position']:02d}.png" for f in frames if f["common_stars"]}
                | {"residuals.png", "station.png"})
    assert _plot_names(tmp_path / "full") == expected
    summary = write_report(tmp_path / "summary", doc, level="summary")
    assert _plot_names(tmp_path / "summary") == {"residuals.png", "station.png"}
    assert {p.name for p in check_images(summary)} == {"residuals.png", "station.png"}
    page, page_full = summary.read_text(encoding="utf-8"), full.read_text(encoding="utf-8")
    assert "Report level <b>summary</b>" in page and "dzc report DIR" in page and "frame_" not in page
    for anchor in ("station", "frames", "common", "cost"):  # the same tables as the full report
        assert rows(section(page, anchor)) == rows(section(page_full, anchor))
    with pytest.raises(ValueError, match="report level"):
        write_report(tmp_path / "x", doc, level="some")


def test_two_processes_draw_what_one_draws(solved, tmp_path, monkeypatch):
    """jobs=2 (forked processes, each with its own painters) writes the same PNGs, byte for byte, as jobs=1."""
    from dzc.report import draw

    doc = full_doc(solved)
    doc["frames"] = doc["frames"][:6] + [f for f in doc["frames"] if f["position"] in doc["anchors"]]  # 8 + 6 figures
    doc["station"]["frames"] = [f for f in doc["station"]["frames"] if f["position"] in
                                {fr["position"] for fr in doc["frames"]}]
    forked = []
    real = draw._draw_parallel
    monkeypatch.setattr(draw, "_draw_parallel", lambda *a: forked.append(1) or real(*a))
    monkeypatch.setattr(draw, "_idle_cores", lambda cores: True)  # fork even on a busy machine
    write_report(tmp_path / "one", doc, jobs=1)
    write_report(tmp_path / "two", doc, jobs=2)
    if draw._can_fork() and len(os.sched_getaffinity(0)) > 1:
        assert forked, "the two-process path did not run"
    names = _plot_names(tmp_path / "one")
    assert names == _plot_names(tmp_path / "two") and len(names) == 16
    for name in names:
        assert (tmp_path / "one" / "plots" / name).read_bytes() == (tmp_path / "two" / "plots" / name).read_bytes(), name


def test_a_painter_reused_draws_what_a_new_one_draws(solved, tmp_path):
    """Artist reuse leaves nothing of the previous frame: a frame drawn after others with one painter has the
    pixels of the same frame drawn by a fresh painter (a failed frame among them)."""
    from dzc.report.figures import CommonPainter, FramePainter

    doc = full_doc(solved)
    frames = [f for f in doc["frames"] if f["common_stars"]][:4]
    failed = copy.deepcopy(frames[1])
    failed.update(status="failed", reason="too few detections", common_stars=[])
    for painter_type in (FramePainter, CommonPainter):
        reused = painter_type()
        for i, fr in enumerate([frames[0], failed, frames[2], frames[3]]):
            reused.draw(fr, tmp_path / f"reused_{i}.png")
        painter_type().draw(frames[3], tmp_path / "fresh.png")
        a = matplotlib.image.imread(tmp_path / "reused_3.png")
        b = matplotlib.image.imread(tmp_path / "fresh.png")
        assert a.shape == b.shape and np.array_equal(a, b), painter_type.__name__


def test_png_writer_round_trips_through_pillow():
    """The report's own PNG encoder: what Pillow decodes is the array written."""
    import io

    from PIL import Image

    from dzc.report.figures import png_bytes

    rgba = np.random.default_rng(5).integers(0, 256, (37, 53, 4), dtype=np.uint8)
    img = Image.open(io.BytesIO(png_bytes(rgba)))
    assert img.mode == "RGBA" and img.size == (53, 37)
    np.testing.assert_array_equal(np.asarray(img), rgba)


def test_cli_report_levels_and_matplotlib_only_for_reports(solved, tmp_path):
    """``--report none`` and ``--no-report`` write no report and import no matplotlib (nor astropy);
    ``--report summary`` writes the report without per-frame figures, and is the default, for one manifest
    as for several."""
    import subprocess
    from types import SimpleNamespace

    from dzc.cli import _report_level

    manifest = solved[0]["manifest"]
    script = ("import sys; from dzc.cli import main\n"
              f"for i, opt in enumerate(('--no-report', '--report=none')):\n"
              f"    assert main(['solve', {manifest!r}, '--out', {str(tmp_path)!r} + f'/none{{i}}', '--quiet', opt]) == 0\n"
              "print('matplotlib' in sys.modules, any(m.split('.')[0] == 'astropy' for m in sys.modules))\n")
    r = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    mpl, astropy = r.stdout.splitlines()[-1].split()
    assert mpl == "False", "matplotlib imported without a report"
    assert astropy == "False", "astropy imported to write the result files (dzc.io.wcs writes its own FITS cards)"
    for i in range(2):
        assert sorted(p.name for p in (tmp_path / f"none{i}").iterdir()) == ["frames", "result.json", "station.json",
                                                                             "wcs"]
    assert main(["solve", manifest, "--out", str(tmp_path / "default"), "--quiet"]) == 0  # the default: summary
    assert "Report level <b>summary</b>" in (tmp_path / "default" / "report.html").read_text(encoding="utf-8")
    assert _plot_names(tmp_path / "default") == {"residuals.png", "station.png"}
    assert _report_level(SimpleNamespace(no_report=False, report=None)) == "summary"
    assert _report_level(SimpleNamespace(no_report=False, report="summary")) == "summary"
    assert _report_level(SimpleNamespace(no_report=False, report="full")) == "full"
    assert _report_level(SimpleNamespace(no_report=True, report=None)) == "none"
