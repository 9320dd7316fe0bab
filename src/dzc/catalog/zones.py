"""The cone-search index of a bundled catalog: stars sorted by declination zone and right ascension.

Pure numpy, cached on disk beside the star cache (a new process maps it instead of building it). The
stars are sorted by the key ``8 z + ra`` (``z``: the zone of ``zone_deg`` in declination, ``ra`` in
[0, 2 pi]), so the stars of a zone within an RA window are one slice, and one ``searchsorted`` finds
the slices of every zone a cone touches. The slices' stars are then tested exactly, as
:class:`scipy.spatial.cKDTree`'s ``query_ball_point`` tests them (the index replaces that tree and
gives the same set): the squared chord ``((x - cx)^2 + (y - cy)^2) + (z - cz)^2`` of the stored unit
vectors (``radec_to_unit(ra, dec)``, bit for bit the tree's points) against ``chord * chord``,
inclusive. The slices are padded (``_PAD_RAD``): they hold every star within the chord and some more.

File: ``STEM.cones-v2-CRC.bin`` (``STEM``: the star cache's name, which carries the CRC-32 of the
stars); little-endian: int64 magic, int64 ``n``, float64 ``zone_deg``, then the keys (``n`` float64),
the unit vectors (``n x 3`` float64) and the catalog row of each (``n`` int64), all in key order. A
file whose bytes do not match its CRC, or whose header or rows do not fit the stars, is discarded and
rebuilt; a read-only cache directory leaves the index uncached (built in each process, ~35 ms for
Hipparcos-2). The order of the keys is not checked on load (the CRC guards against damage): the file
is the build's, byte for byte.
"""

from __future__ import annotations

import math
import zlib
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..atomic import atomic_write_with

_MAGIC = 0x7A6F6E6573303031  # b"zones001" as an int64
_HEAD = 3  # 8-byte words: magic, n, zone_deg
_VERSION = "v2"

#: Zone height (degrees): the cones of dzc (0.3 deg to a few degrees) touch a few zones of little more.
ZONE_DEG = 0.5

#: Margin of the slices (radians): far above the rounding of the angles that bound them (~1e-12), far
#: below any star spacing that matters for the work the margin adds.
_PAD_RAD = 1e-7

#: Cones whose edge comes this close to a pole take whole zones (RA windows degenerate there).
_POLAR_RAD = 1e-3

_ZONE_SPAN = 8.0  # key units per zone: more than 2 pi, so the zones do not overlap


@dataclass(frozen=True)
class ZoneIndex:
    """Cone search over unit vectors sorted by zone and RA; offers ``query_ball_point`` as cKDTree does.

    Attributes
    ----------
    zone_deg : float
        Zone height (degrees).
    keys : ndarray (n,)
        ``8 zone + ra`` of each star, ascending.
    units : ndarray (n, 3)
        The stars' unit vectors in key order.
    rows : ndarray (n,) of int64
        The catalog row of each star in key order.
    """

    zone_deg: float
    keys: np.ndarray
    units: np.ndarray
    rows: np.ndarray

    @property
    def n_zones(self) -> int:
        return int(math.ceil(180.0 / self.zone_deg))

    def query_ball_point(self, center: np.ndarray, chord: float) -> np.ndarray:
        """Catalog rows (unsorted) of the unit vectors within ``chord`` of ``center`` (squared
        differences summed, ``<= chord * chord``: cKDTree's test, on the same points)."""
        c0, c1, c2 = np.asarray(center, float).reshape(3).tolist()
        # the slices' bounds, both sides by one search (left for the upper bound too: the windows are padded)
        bounds = np.searchsorted(self.keys, self._windows(c0, c1, c2, float(chord)))
        starts, lengths = bounds[0], bounds[1] - bounds[0]
        total = int(lengths.sum())
        if total == 0:
            return np.zeros(0, np.intp)
        # positions of the slices, concatenated: the start of its slice plus the rank within it
        pos = np.arange(total) + np.repeat(starts - (np.cumsum(lengths) - lengths), lengths)
        sq = (self.units.take(pos, axis=0) - (c0, c1, c2)) ** 2
        d2 = sq[:, 0] + sq[:, 1]  # summed in cKDTree's order: ((dx^2 + dy^2) + dz^2)
        d2 += sq[:, 2]
        return self.rows.take(pos[d2 <= chord * chord])

    def _windows(self, c0: float, c1: float, c2: float, chord: float) -> np.ndarray:
        """Key bounds (2, k): ``[lo, hi)`` of the slices that hold every unit vector within ``chord`` of the center."""
        norm = math.sqrt(c0 * c0 + c1 * c1 + c2 * c2)
        if not (norm > 0 and math.isfinite(norm) and math.isfinite(chord)):
            return self._whole(0, self.n_zones - 1)  # the whole sky; the exact test decides
        # a unit vector u lies within the chord of c iff u.c / |c| >= (1 + |c|^2 - chord^2) / (2 |c|)
        cos_r = (1.0 + norm * norm - chord * chord) / (2.0 * norm)
        if cos_r <= -1.0:
            return self._whole(0, self.n_zones - 1)
        radius = math.acos(min(1.0, cos_r)) + _PAD_RAD
        dec0 = math.atan2(c2, math.hypot(c0, c1))
        ra0 = math.atan2(c1, c0) % (2 * math.pi)
        h = math.radians(self.zone_deg)
        z_lo = min(max(int(math.floor((dec0 - radius + math.pi / 2) / h)), 0), self.n_zones - 1)
        z_hi = min(max(int(math.floor((dec0 + radius + math.pi / 2) / h)), 0), self.n_zones - 1)
        sin_ratio = math.sin(radius) / math.cos(dec0) if abs(dec0) + radius + _POLAR_RAD < math.pi / 2 else 2.0
        if abs(dec0) + radius + _POLAR_RAD >= math.pi / 2 or sin_ratio >= 1.0 - 1e-9:
            return self._whole(z_lo, z_hi)
        half_ra = math.asin(sin_ratio) + _PAD_RAD  # the RA half-width of a cap off the poles
        a, b = ra0 - half_ra, ra0 + half_ra
        if a >= 0.0 and b <= 2 * math.pi:
            lo, hi = [a], [b]
        elif a < 0.0:  # through RA = 0: [a + 2 pi, 2 pi] and [0, b]
            lo, hi = [a + 2 * math.pi, -0.5], [7.5, b]
        else:
            lo, hi = [a, -0.5], [7.5, b - 2 * math.pi]
        zones = [_ZONE_SPAN * z for z in range(z_lo, z_hi + 1)]  # a few: Python floats beat numpy's small arrays
        return np.array([[z + v for z in zones for v in lo], [z + v for z in zones for v in hi]])

    def _whole(self, z_lo: int, z_hi: int) -> np.ndarray:
        """Key bounds (2, k) of the zones ``z_lo`` to ``z_hi``, whole."""
        base = np.arange(z_lo, z_hi + 1, dtype=float) * _ZONE_SPAN
        return np.stack([base - 0.5, base + 7.5])


def build_index(ra_rad: np.ndarray, dec_rad: np.ndarray, units: np.ndarray, zone_deg: float = ZONE_DEG) -> ZoneIndex:
    """The index over stars at ``ra_rad``, ``dec_rad`` whose unit vectors are ``units`` (n, 3)."""
    ra = np.mod(np.asarray(ra_rad, float), 2 * np.pi)
    n_zones = int(math.ceil(180.0 / zone_deg))
    zone = np.clip(np.floor((np.asarray(dec_rad, float) + np.pi / 2) / np.radians(zone_deg)), 0, n_zones - 1)
    keys = zone * _ZONE_SPAN + ra
    order = np.argsort(keys, kind="stable")
    return ZoneIndex(float(zone_deg), keys[order], np.ascontiguousarray(np.asarray(units, float)[order]),
                     order.astype(np.int64))


def cached_index(folder: Path, stem: str, n: int, build: Callable[[], ZoneIndex]) -> ZoneIndex:
    """The index of ``n`` stars from ``folder``'s cache named after ``stem``, or built and cached.

    Parameters
    ----------
    folder : Path
        The catalog cache directory.
    stem : str
        Names what the index covers: the star cache's file name without suffix (it carries the stars' CRC-32).
    n : int
        The number of stars (a file of another size is discarded).
    build : callable
        Returns the index; called only when it has to be built.
    """
    prefix = f"{stem}.cones-{_VERSION}-"
    try:
        candidates = sorted(folder.glob(f"{prefix}*.bin"))
    except OSError:
        candidates = []
    for path in candidates:
        index = _read(path, path.name[len(prefix):-len(".bin")], n)
        if index is not None:
            return index
        _unlink(path)  # damaged: rebuilt below
    index = build()
    _write(folder, prefix, stem, index)
    return index


def _unlink(path: Path) -> None:
    try:
        path.unlink()
    except OSError:
        pass


def _read(path: Path, crc_text: str, n: int) -> ZoneIndex | None:
    """The index of a cache file, or None where the file is damaged or not of ``n`` stars."""
    try:
        raw = np.memmap(path, dtype=np.uint8, mode="r")
    except (OSError, ValueError):  # unreadable, or empty
        return None
    if f"{zlib.crc32(raw):08x}" != crc_text or len(raw) != 8 * (_HEAD + 5 * n) or n < 1:
        return None
    magic, n_file = (int(v) for v in raw[:16].view("<i8"))
    zone_deg = float(raw[16:24].view("<f8")[0])
    if magic != _MAGIC or n_file != n or not 0.01 <= zone_deg <= 180.0:
        return None
    words = np.asarray(raw[8 * _HEAD:]).view("<f8")  # plain ndarray views: no numpy.memmap overhead per call
    rows = words[4 * n:].view("<i8")
    if rows.min() < 0 or rows.max() >= n:
        return None  # (a row out of range would raise in a cone search)
    return ZoneIndex(zone_deg, words[:n], words[n:4 * n].reshape(n, 3), rows)


def _write(folder: Path, prefix: str, stem: str, index: ZoneIndex) -> None:
    """Cache the index (atomically; a read-only cache directory leaves it uncached); older files for the
    same stars (other versions, the k-d tree cache of earlier dzc) are removed."""
    head = np.array([_MAGIC, len(index.keys)], "<i8").tobytes() + np.array([index.zone_deg], "<f8").tobytes()
    parts = [np.ascontiguousarray(a, "<f8") for a in (index.keys, index.units)]
    blob = head + b"".join(p.tobytes() for p in parts) + np.ascontiguousarray(index.rows, "<i8").tobytes()
    try:
        for old in [*folder.glob(f"{stem}.cones-*.bin"), *folder.glob(f"{stem}.kdtree-*.bin")]:
            _unlink(old)
        atomic_write_with(folder / f"{prefix}{zlib.crc32(blob):08x}.bin", lambda fh: fh.write(blob))
    except OSError:
        pass
