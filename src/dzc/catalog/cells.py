"""A declination-zone / right-ascension-cell index for large memory-mapped catalogs.

The sky is cut into zones of ``zone_deg`` in declination, each zone into cells of about
``zone_deg`` in right ascension (fewer toward the poles). The stars of a user catalog are
stored sorted by cell number, so the stars of a cell are one contiguous slice and only the
small ``offsets`` array (one integer per cell, ~5 MB for 0.25 deg) has to be in memory: a
cone search reads the slices of the cells the cone touches and tests them exactly. Nothing
is built at load time (a k-d tree over 10^7 stars takes seconds and 0.5 GB).
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import numpy as np

#: Default zone height (degrees).
ZONE_DEG = 0.25


@dataclass(frozen=True)
class CellGrid:
    """The cell layout for a zone height: zone ``z`` covers dec ``-90 + z h`` to ``-90 + (z + 1) h``."""

    zone_deg: float = ZONE_DEG

    @cached_property
    def n_zones(self) -> int:
        return int(np.ceil(180.0 / self.zone_deg))

    @cached_property
    def cells_per_zone(self) -> np.ndarray:
        """Cells of each zone: about ``zone_deg`` wide at the zone's edge nearest the equator."""
        lo = -90.0 + self.zone_deg * np.arange(self.n_zones)
        hi = np.minimum(lo + self.zone_deg, 90.0)
        widest = np.where((lo <= 0) & (hi >= 0), 1.0, np.maximum(np.cos(np.deg2rad(lo)), np.cos(np.deg2rad(hi))))
        return np.maximum(1, np.ceil(360.0 * widest / self.zone_deg)).astype(np.int64)

    @cached_property
    def first_cell(self) -> np.ndarray:
        """Number of the first cell of each zone (and the total as the last entry)."""
        return np.concatenate([[0], np.cumsum(self.cells_per_zone)])

    @property
    def n_cells(self) -> int:
        return int(self.first_cell[-1])

    def zone_of(self, dec_rad: np.ndarray) -> np.ndarray:
        z = np.floor((np.rad2deg(np.asarray(dec_rad, float)) + 90.0) / self.zone_deg).astype(np.int64)
        return np.clip(z, 0, self.n_zones - 1)

    def cell_of(self, ra_rad: np.ndarray, dec_rad: np.ndarray) -> np.ndarray:
        """Cell number of each position."""
        z = self.zone_of(dec_rad)
        n = self.cells_per_zone[z]
        c = np.floor(np.mod(np.asarray(ra_rad, float), 2 * np.pi) / (2 * np.pi) * n).astype(np.int64)
        return self.first_cell[z] + np.clip(c, 0, n - 1)

    def cell_ranges(self, ra0_rad: float, dec0_rad: float, radius_rad: float) -> list[tuple[int, int]]:
        """Half-open ranges of cell numbers ``[a, b)`` that hold every point within ``radius_rad``."""
        dec_lo, dec_hi = dec0_rad - radius_rad, dec0_rad + radius_rad
        z_lo, z_hi = int(self.zone_of(max(dec_lo, -np.pi / 2))), int(self.zone_of(min(dec_hi, np.pi / 2)))
        polar = dec_hi >= np.pi / 2 or dec_lo <= -np.pi / 2
        half_ra = np.pi if polar else float(np.arcsin(min(1.0, np.sin(radius_rad) / np.cos(dec0_rad))))
        out = []
        for z in range(z_lo, z_hi + 1):
            n, first = int(self.cells_per_zone[z]), int(self.first_cell[z])
            if half_ra >= np.pi or 2 * half_ra * n / (2 * np.pi) + 2 >= n:
                out.append((first, first + n))
                continue
            a = int(np.floor(np.mod(ra0_rad - half_ra, 2 * np.pi) / (2 * np.pi) * n))
            b = int(np.floor(np.mod(ra0_rad + half_ra, 2 * np.pi) / (2 * np.pi) * n))
            a, b = min(a, n - 1), min(b, n - 1)
            if a <= b:
                out.append((first + a, first + b + 1))
            else:  # the range wraps through ra = 0
                out.extend([(first + a, first + n), (first, first + b + 1)])
        return out


@dataclass(frozen=True)
class CellIndex:
    """Cone search over stars sorted by cell: ``offsets[c]:offsets[c + 1]`` are the rows of cell ``c``.

    Offers the ``query_ball_point`` of :class:`scipy.spatial.cKDTree` that :class:`dzc.catalog.Catalog`
    uses, with the same answer (every row whose unit vector lies within the chord).
    """

    grid: CellGrid
    offsets: np.ndarray
    ra_rad: np.ndarray  # columns of the (memory-mapped) star array
    dec_rad: np.ndarray

    def query_ball_point(self, center_unit: np.ndarray, chord: float) -> np.ndarray:
        c = np.asarray(center_unit, float)
        c = c / np.linalg.norm(c)
        radius = 2.0 * np.arcsin(min(1.0, chord / 2.0))
        ra0, dec0 = float(np.arctan2(c[1], c[0])), float(np.arcsin(np.clip(c[2], -1.0, 1.0)))
        pieces = [np.arange(self.offsets[a], self.offsets[b], dtype=np.intp)
                  for a, b in self.grid.cell_ranges(ra0, dec0, radius) if self.offsets[b] > self.offsets[a]]
        if not pieces:
            return np.zeros(0, np.intp)
        rows = np.concatenate(pieces)
        ra, dec = np.asarray(self.ra_rad[rows], float), np.asarray(self.dec_rad[rows], float)
        cd = np.cos(dec)
        d2 = (cd * np.cos(ra) - c[0]) ** 2 + (cd * np.sin(ra) - c[1]) ** 2 + (np.sin(dec) - c[2]) ** 2
        return rows[d2 <= chord * chord]


def cell_offsets(cells_sorted: np.ndarray, grid: CellGrid) -> np.ndarray:
    """``offsets`` (n_cells + 1) of an array of cell numbers sorted ascending."""
    return np.searchsorted(cells_sorted, np.arange(grid.n_cells + 1, dtype=cells_sorted.dtype), side="left").astype(np.int64)
