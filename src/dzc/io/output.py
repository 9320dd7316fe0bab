"""Writing a solved cycle to a folder: every file atomically, ``result.json`` last.

Layout of ``DIR``::

    result.json             everything ``dzc solve --json`` prints (written last: its presence
                            means the folder is complete)
    station.json            the station result (when positioning ran)
    frames/frame_NN.csv     identified stars per frame
    wcs/frame_NN.wcs        FITS header-only file with the frame's TAN(-SIP) WCS
    report.html, plots/     the report (``dzc report DIR`` rebuilds it)
"""

from __future__ import annotations

import io
import json
import os
from pathlib import Path

import numpy as np

from ..astrometry import instant_from_iso
from ..catalog import load_catalog
from .atomic import atomic_write_bytes, atomic_write_text


def frame_csv(position: int, frame_input, frame_result, catalog) -> str:
    """CSV of one frame's detections with their identification (every detection, id empty if none)."""
    lines = ["position,x,y,flux,id,mag,method,residual_px"]
    mags = np.full(len(frame_result.ids), np.nan)
    got = frame_result.ids != 0
    if got.any():
        rows = catalog.index_of_id(frame_result.ids[got])
        mags[got] = np.where(rows >= 0, catalog.stars["mag"][np.clip(rows, 0, None)], np.nan)
    for i, (x, y) in enumerate(frame_input.xy_px):
        sid = int(frame_result.ids[i])
        lines.append(",".join([
            str(position), f"{x:.4f}", f"{y:.4f}", f"{frame_input.flux[i]:.4f}",
            str(sid) if sid else "",
            f"{mags[i]:.3f}" if sid and np.isfinite(mags[i]) else "",
            frame_result.methods[i] if sid else "",
            f"{frame_result.residual_px[i]:.4f}" if sid else "",
        ]))
    return "\n".join(lines) + "\n"


def write_outputs(out_dir: str | os.PathLike, cycle, result, doc: dict, station_doc: dict | None = None,
                  write_wcs: bool = True) -> Path:
    """Write a solved cycle into ``out_dir``; returns the path of ``result.json``."""
    from ..cycle import _tilt  # the same tilt the cycle used
    from .wcs import frame_wcs, wcs_header

    out = Path(out_dir)
    catalog = load_catalog(cycle.catalog)
    for fin, fres in zip(cycle.frames, result.frames):
        atomic_write_text(out / "frames" / f"frame_{fin.position:02d}.csv", frame_csv(fin.position, fin, fres, catalog))
        if write_wcs and fres.solution:
            from astropy.io import fits

            wcs = frame_wcs(fres.solution, cycle.camera, _tilt(fin, cycle.camera), instant_from_iso(fin.time_utc),
                            cycle.site)
            header = wcs_header(wcs, {"DZC-POS": fin.position, "DATE-OBS": fin.time_utc,
                                      "IMAGEW": cycle.camera.width_px, "IMAGEH": cycle.camera.height_px})
            buf = io.BytesIO()
            fits.PrimaryHDU(header=header).writeto(buf)
            atomic_write_bytes(out / "wcs" / f"frame_{fin.position:02d}.wcs", buf.getvalue())
    if station_doc is not None:
        atomic_write_text(out / "station.json", json.dumps(station_doc, indent=1))
    return atomic_write_text(out / "result.json", json.dumps(doc, indent=1))
