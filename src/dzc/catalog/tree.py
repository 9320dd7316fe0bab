"""The k-d tree of a bundled catalog, cached on disk beside its star cache.

Building :class:`scipy.spatial.cKDTree` over Hipparcos-2's 118,000 unit vectors takes ~45 ms, and the
unit vectors ~12 ms more, in every new process: more than all of ``dzc solve``'s own work on a star
list. The cache holds the tree's own state (what ``cKDTree.__getstate__`` gives: the node array, the
points, the index permutation, the bounds) in one raw file, memory-mapped and restored with
``__setstate__``: the very tree a build gives, so a cone search returns the same stars in the same
order (ties in magnitude keep their tree order).

File: ``STEM.kdtree-SCIPYVERSION-CRC.bin`` (``STEM``: the star cache's name, which carries the CRC-32
of the stars; the state's layout is scipy's, hence its version); five little-endian int64 (magic,
``n``, ``m``, ``leafsize``, node count), the points (``n x m`` float64), the index (``n`` int64),
maxes and mins (``m`` float64 each), the nodes. A file whose bytes do not match its CRC, or whose
nodes do not form a tree over the points (a damaged node array would crash scipy's C++ traversal),
is discarded and rebuilt; anything unexpected (another scipy, a 32-bit build) falls back to building.
"""

from __future__ import annotations

import sys
import zlib
from collections.abc import Callable
from pathlib import Path

import numpy as np
import scipy
from scipy.spatial import cKDTree

from ..atomic import atomic_write_with

_MAGIC = 0x6B64747265653031  # b"kdtree01" as an int64
_HEAD = 5  # int64 words: magic, n, m, leafsize, n_nodes

#: scipy's ``ckdtreenode`` on a 64-bit build (ckdtree_decl.h): 9 words, pointers rebuilt by __setstate__
_NODE = np.dtype([("split_dim", "<i8"), ("children", "<i8"), ("split", "<f8"), ("start_idx", "<i8"),
                  ("end_idx", "<i8"), ("less", "<u8"), ("greater", "<u8"), ("_less", "<i8"), ("_greater", "<i8")])


def _usable() -> bool:
    """Whether this platform's ``ckdtreenode`` has the layout of ``_NODE`` (64-bit, little-endian)."""
    return np.dtype(np.intp).itemsize == 8 and sys.byteorder == "little"


def cached_tree(folder: Path, stem: str, points: Callable[[], np.ndarray]) -> cKDTree:
    """The k-d tree over ``points()`` from ``folder``'s cache named after ``stem``, or built and cached.

    Parameters
    ----------
    folder : Path
        The catalog cache directory.
    stem : str
        Names what the tree indexes: the star cache's file name without suffix (it carries the stars' CRC-32).
    points : callable
        Returns the (n, m) points; called only when the tree has to be built.
    """
    if not _usable():
        return cKDTree(points())
    prefix = f"{stem}.kdtree-{scipy.__version__}-"
    try:
        candidates = sorted(folder.glob(f"{prefix}*.bin"))
    except OSError:
        candidates = []
    for path in candidates:
        tree = _read(path, path.name[len(prefix):-len(".bin")])
        if tree is not None:
            return tree
        _unlink(path)  # damaged: rebuilt below
    tree = cKDTree(points())
    _write(folder, prefix, stem, tree)
    return tree


def _unlink(path: Path) -> None:
    try:
        path.unlink()
    except OSError:
        pass


def _read(path: Path, crc_text: str) -> cKDTree | None:
    """The tree of a cache file, or None where the file is damaged or not of this layout."""
    try:
        raw = np.memmap(path, dtype=np.uint8, mode="r")
    except (OSError, ValueError):  # unreadable, or empty
        return None
    if f"{zlib.crc32(raw):08x}" != crc_text or len(raw) < 8 * _HEAD:
        return None
    magic, n, m, leafsize, n_nodes = (int(v) for v in raw[:8 * _HEAD].view("<i8"))
    sizes = [8 * n * m, 8 * n, 8 * m, 8 * m, _NODE.itemsize * n_nodes]
    if magic != _MAGIC or min(n, m, leafsize, n_nodes) < 1 or 8 * _HEAD + sum(sizes) != len(raw):
        return None
    ends = np.cumsum([8 * _HEAD] + sizes)
    data = raw[ends[0]:ends[1]].view("<f8").reshape(n, m)
    indices = raw[ends[1]:ends[2]].view("<i8")
    maxes, mins = raw[ends[2]:ends[3]].view("<f8"), raw[ends[3]:ends[4]].view("<f8")
    nodes = raw[ends[4]:ends[5]]
    if not _is_tree(nodes.view(_NODE), n, m) or indices.min() < 0 or indices.max() >= n:
        return None
    tree = cKDTree.__new__(cKDTree)
    try:
        tree.__setstate__((nodes.view("S1"), data, n, m, leafsize, maxes, mins, indices.view(np.intp), None, None))
    except (TypeError, ValueError):  # another state layout
        return None
    return tree


def _is_tree(nodes: np.ndarray, n: int, m: int) -> bool:
    """Whether ``nodes`` form a tree over ``n`` points of ``m`` dimensions: split axes in range, point ranges
    within the points, and every inner node's children after it in the array (so the traversal ends)."""
    split, k = nodes["split_dim"], np.arange(len(nodes))
    inner = split >= 0
    children_ok = all(np.all((c[inner] > k[inner]) & (c[inner] < len(nodes)))
                      for c in (nodes["_less"], nodes["_greater"]))
    ranges_ok = np.all((nodes["start_idx"] >= 0) & (nodes["start_idx"] <= nodes["end_idx"]) & (nodes["end_idx"] <= n))
    return bool(children_ok and ranges_ok and np.all((split >= -1) & (split < m)))


def _write(folder: Path, prefix: str, stem: str, tree: cKDTree) -> None:
    """Cache the tree (atomically; a read-only cache directory leaves it uncached); files of other scipy
    versions for the same stars are removed."""
    nodes, data, n, m, leafsize, maxes, mins, indices, boxsize, _box_data = tree.__getstate__()
    if boxsize is not None or nodes.nbytes != _NODE.itemsize * tree.size:
        return  # not the layout this module knows
    parts = [np.array([_MAGIC, n, m, leafsize, tree.size], "<i8"), np.ascontiguousarray(data, "<f8"),
             np.ascontiguousarray(indices, "<i8"), np.asarray(maxes, "<f8"), np.asarray(mins, "<f8"), nodes]
    blob = b"".join(np.ascontiguousarray(p).tobytes() for p in parts)
    try:
        for old in folder.glob(f"{stem}.kdtree-*.bin"):
            _unlink(old)
        atomic_write_with(folder / f"{prefix}{zlib.crc32(blob):08x}.bin", lambda fh: fh.write(blob))
    except OSError:
        pass
