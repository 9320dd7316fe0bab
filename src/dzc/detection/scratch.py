"""Per-thread scratch arrays for the full-frame passes of detection (binning, smoothing).

A fresh array of several MB costs more in page faults than the pass that fills it (with transparent
huge pages, ~1.5 ms per MB on the machines measured), so :func:`dzc.detection.detect_stars` fills the
same arrays frame after frame.  Each thread has its own; they never leave ``detect_stars`` (its
results are small arrays of their own).
"""

from __future__ import annotations

import threading

import numpy as np

__all__ = ["scratch"]

_local = threading.local()


def scratch(name: str, shape: tuple[int, ...]) -> np.ndarray:
    """This thread's float32 array ``name`` of ``shape`` (contents undefined), reused while the shape
    stays the same."""
    arrays = getattr(_local, "arrays", None)
    if arrays is None:
        arrays = _local.arrays = {}
    shape = tuple(int(n) for n in shape)
    buf = arrays.get(name)
    if buf is None or buf.shape != shape:
        buf = arrays[name] = np.empty(shape, dtype=np.float32)
    return buf
