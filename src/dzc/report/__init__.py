"""Offline HTML report of a solved cycle (``result.json``): ``DIR/report.html`` plus PNGs in ``DIR/plots/``.

    from dzc.report import write_report, report_from_dir
    write_report("results/", doc)        # doc: the dict that ``dzc solve --out results/`` wrote
    report_from_dir("results/")          # re-reads results/result.json (what ``dzc report DIR`` does)
    write_report("results/", doc, level="summary")   # the station and residual figures only

Levels (``LEVELS``, :mod:`dzc.report.draw`): ``full`` draws every frame's figures, ``summary``
only the station's and the cycle's refit residuals (every table either way); ``none`` is no
report.  Importing this package imports no matplotlib; drawing a figure does.

Optional blocks used when present: ``camera`` (sensor size, default 4096 x 4096),
``comparison`` (the same cycle in another mode, for the identification-cost table) and
``station`` (final position and per-frame zenith estimates).
"""

from __future__ import annotations

import json
from pathlib import Path

from .draw import LEVELS, resolve_level
from .html import REPORT_NAME, render_html, write_report

__all__ = ["write_report", "report_from_dir", "load_result", "render_html", "REPORT_NAME", "LEVELS",
           "resolve_level"]


def load_result(out_dir) -> dict:
    """The result document ``out_dir/result.json`` (format 1.x, or a file written before formats had versions).

    Raises
    ------
    dzc.InputError
        For a result of a newer major format (``docs/outputs.md``): its keys may mean something else.
    """
    from ..errors import InputError

    path = Path(out_dir) / "result.json"
    with open(path, encoding="utf-8") as fh:
        doc = json.load(fh)
    version = doc.get("format_version", "1.0") if isinstance(doc, dict) else "1.0"
    if not (isinstance(version, str) and version.split(".")[0] == "1"):
        raise InputError(path, f"result format {version!r} is newer than this dzc reads (1.x): update dzc",
                         "format_version")
    return doc


def report_from_dir(out_dir) -> Path:
    """Re-read ``out_dir/result.json`` and write ``out_dir/report.html``; returns its path."""
    return write_report(out_dir, load_result(out_dir))
