"""Lost-in-space identification: a frame identified with no prior pointing, from a pattern index.

The index is built once per catalog and camera (field size, pixel scale, magnitude limit) and
cached on disk beside the catalog cache (:func:`pattern_index`). The sky (or the band the catalog
covers) is cut into cells of half the sensor's short side; each cell keeps its brightest stars.
Every four of those stars whose six separations lie between ``MIN_EDGE_OVER_SIDE`` and
``SPAN_OVER_SIDE`` of the short side form a pattern; its key is the five smaller separations over
the largest, sorted and quantised (the idea of tetra3). The four stars are stored in a canonical
order (by distance from their centroid), so a match also gives the star-to-star correspondence.

A frame's brightest detections form patterns the same way, brightest first (:func:`identify_lost`);
a pattern whose key, exact ratios and scale agree proposes a pointing and roll; the proposal is
then verified as a prior pointing would be, with the frame's affine fit, its residuals and the
chance-match probability (:func:`dzc.identification.refine_solution`, every proposal counted as a
trial), so a wrong pattern match is not accepted.
"""

from __future__ import annotations

import hashlib
import itertools
import time
import zipfile
from dataclasses import dataclass
from functools import cached_property, lru_cache
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from ..astrometry import propagate
from ..atomic import atomic_write_with
from ..camera import CameraModel
from ..catalog import Catalog, cache_dir, radec_to_unit
from .field import FieldStars, tangent_basis
from .solve import IdentificationFailure, IdentifyConfig, IdentifyStats, RefineOptions, refine_solution
from .verify import log10_false_alarm
from .transform import fit_similarity, similarity_batch, similarity_from_params

if TYPE_CHECKING:  # (scipy.spatial imported where used: the normal path does without it, ~0.3 s of start-up)
    from scipy.spatial import cKDTree

#: cell side over the sensor's short side (angle): a frame holds at least 2 x 2 whole cells
CELL_OVER_SIDE = 0.5
#: brightest stars kept per cell
STARS_PER_CELL = 3
#: a pattern's largest separation over the short side: four stars that fit in the frame
SPAN_OVER_SIDE = 0.75
#: a pattern's smallest separation over the short side: short edges carry little shape
MIN_EDGE_OVER_SIDE = 0.05
#: quantisation of the five edge ratios (bins over [0, 1])
N_BINS = 50
#: the largest difference of an edge ratio between the frame and the catalog (centroid noise ~1 px)
RATIO_TOL = 0.005
#: the largest difference of a pattern's size (the focal length may be off by 10 %)
SCALE_TOL = 0.12
#: detections used for patterns, brightest first, in batches up to these counts
DETECTION_BATCHES = (6, 8, 10, 12, 14, 16, 20, 24)
#: proposals verified per frame at most
MAX_VERIFIED = 100
#: first match radius of a proposal (px): four stars leave the rest of the frame a few px off
COARSE_RADIUS_PX = 8.0
#: most pattern stars in an index (~64 patterns each, 34 bytes a pattern: ~175 MB)
MAX_INDEX_STARS = 80_000
#: index stars besides the pattern's four a proposal must put near a detection before it is verified
MIN_INDEX_STARS_SEEN = 2
INDEX_FORMAT = 2

_PAIRS = np.array([(0, 1), (0, 2), (0, 3), (1, 2), (1, 3), (2, 3)])
_BITS = np.array(list(itertools.product((0, 1), repeat=5)), bool)  # (32, 5): lower or upper bin per ratio
_POW = N_BINS ** np.arange(5, dtype=np.int64)
_RATIO_UNIT = 1.0 / 65535.0
_ARRAYS = ("rows", "vec", "quads", "keys", "ratios", "largest")


@dataclass(frozen=True)
class PatternIndex:
    """Four-star patterns of a catalog's brightest stars per sky cell.

    Attributes
    ----------
    catalog_name : the catalog it was built from
    rows : (S,) catalog rows of the pattern stars
    vec : (S, 3) their ICRS unit vectors (catalog epoch)
    quads : (P, 4) indices into ``rows``, each pattern in its canonical order, sorted by key
    keys : (P,) quantised edge ratios, sorted
    ratios : (P, 5) the edge ratios in units of 1/65535
    largest : (P,) the largest separation (rad)
    side_rad : the sensor's short side the index was built for (angle)
    mag_limit : the faintest magnitude used (None: all)
    build_s : seconds the build took
    """

    catalog_name: str
    rows: np.ndarray
    vec: np.ndarray
    quads: np.ndarray
    keys: np.ndarray
    ratios: np.ndarray
    largest: np.ndarray
    side_rad: float
    mag_limit: float | None
    build_s: float = 0.0

    @property
    def span_rad(self) -> float:
        return SPAN_OVER_SIDE * self.side_rad

    @property
    def min_edge_rad(self) -> float:
        return MIN_EDGE_OVER_SIDE * self.side_rad

    @property
    def nbytes(self) -> int:
        return int(sum(getattr(self, k).nbytes for k in _ARRAYS))

    def __len__(self) -> int:
        return len(self.keys)

    @cached_property
    def tree(self) -> cKDTree:
        """A tree of the pattern stars (unit vectors), for the quick check of a proposal."""
        from scipy.spatial import cKDTree

        return cKDTree(self.vec)

    def __repr__(self) -> str:
        return (f"PatternIndex({self.catalog_name}, {len(self.rows)} stars, {len(self)} patterns, "
                f"{self.nbytes / 1e6:.1f} MB, side {np.rad2deg(self.side_rad):.3f} deg)")


@dataclass(frozen=True)
class LostSolution:
    """A frame identified without a prior: the verified solution and where the camera pointed.

    ``solution.field`` is in a local frame of the sky (``basis`` rows: east, north, pointing of the
    proposal, ICRS); ``pointing_icrs`` is the ICRS unit vector (astrometric, catalog stars moved to
    the frame's epoch) that the principal point of the level pixels sees: the zenith seen.
    """

    solution: object
    basis: np.ndarray
    pointing_icrs: np.ndarray
    n_proposals: int
    n_verified: int

    def __bool__(self) -> bool:
        return True

    @property
    def ra_dec_rad(self) -> tuple[float, float]:
        x, y, z = self.pointing_icrs
        return float(np.mod(np.arctan2(y, x), 2 * np.pi)), float(np.arcsin(np.clip(z, -1, 1)))


def short_side_rad(camera: CameraModel) -> float:
    """The angle the sensor's short side spans."""
    return float(2.0 * np.arctan(0.5 * min(camera.width_px, camera.height_px) / camera.focal_length_px))


# --------------------------------------------------------------------------- pattern geometry
def pattern_geometry(vec: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Shape of four-star patterns: ``(ratios (P, 5), largest (P,), smallest (P,), canonical order (P, 4))``.

    ``vec`` is (P, 4, 3) unit vectors; separations are angles. The canonical order sorts the four
    stars by their distance from the pattern's centroid.
    """
    chord = np.linalg.norm(vec[:, _PAIRS[:, 0]] - vec[:, _PAIRS[:, 1]], axis=2)
    edges = np.sort(2.0 * np.arcsin(np.minimum(chord / 2.0, 1.0)), axis=1)
    centre = vec.sum(axis=1)
    centre /= np.linalg.norm(centre, axis=1, keepdims=True)
    order = np.argsort(np.linalg.norm(vec - centre[:, None], axis=2), axis=1)
    return edges[:, :5] / edges[:, 5:], edges[:, 5], edges[:, 0], order


def pattern_keys(ratios: np.ndarray) -> np.ndarray:
    """The index key of each row of edge ratios (P, 5)."""
    q = np.clip((ratios * N_BINS).astype(np.int64), 0, N_BINS - 1)
    return q @ _POW


def _nearby_keys(ratios: np.ndarray) -> np.ndarray:
    """(Q, 32) keys of the bins within ``RATIO_TOL`` of each row of ratios (-1 for repeats)."""
    lo = np.clip(np.floor((ratios - RATIO_TOL) * N_BINS), 0, N_BINS - 1).astype(np.int64)
    hi = np.clip(np.floor((ratios + RATIO_TOL) * N_BINS), 0, N_BINS - 1).astype(np.int64)
    choice = np.where(_BITS[None], hi[:, None], lo[:, None])  # (Q, 32, 5)
    keys = np.sort(choice @ _POW, axis=1)
    keys[:, 1:][keys[:, 1:] == keys[:, :-1]] = -1
    return keys


# --------------------------------------------------------------------------- building the index
def sky_cells(ra_rad: np.ndarray, dec_rad: np.ndarray, cell_rad: float) -> np.ndarray:
    """Cell number of each direction: declination bands of ``cell_rad``, each cut into near-square cells."""
    n_bands = int(np.ceil(np.pi / cell_rad))
    band = np.clip(((dec_rad + np.pi / 2) / cell_rad).astype(np.int64), 0, n_bands - 1)
    mid = -np.pi / 2 + (np.arange(n_bands) + 0.5) * cell_rad
    n_ra = np.maximum(1, np.floor(2 * np.pi * np.cos(np.minimum(mid, np.pi / 2)) / cell_rad)).astype(np.int64)
    first = np.concatenate([[0], np.cumsum(n_ra)[:-1]])
    k = np.clip((np.mod(ra_rad, 2 * np.pi) / (2 * np.pi) * n_ra[band]).astype(np.int64), 0, n_ra[band] - 1)
    return first[band] + k


def brightest_per_cell(catalog: Catalog, cell_rad: float, per_cell: int, mag_limit: float | None) -> np.ndarray:
    """Catalog rows of the ``per_cell`` brightest stars of each sky cell (brighter than ``mag_limit``)."""
    mag = np.asarray(catalog.stars["mag"], float)
    rows = np.flatnonzero(np.isfinite(mag) & ((mag <= mag_limit) if mag_limit is not None else True))
    cells = sky_cells(np.asarray(catalog.stars["ra_rad"])[rows], np.asarray(catalog.stars["dec_rad"])[rows], cell_rad)
    order = np.lexsort((mag[rows], cells))
    cells = cells[order]
    first = np.searchsorted(cells, cells, side="left")
    rank = np.arange(len(cells)) - first
    return np.sort(rows[order][rank < per_cell])


@lru_cache(maxsize=64)
def _triples(n: int) -> np.ndarray:
    return np.array(list(itertools.combinations(range(n), 3)), np.intp).reshape(-1, 3)


def four_star_cliques(vec: np.ndarray, span_rad: float, min_edge_rad: float, chunk: int = 2_000_000) -> np.ndarray:
    """Every four stars (P, 4), indices ascending, whose six separations lie in [min_edge_rad, span_rad]."""
    from scipy.spatial import cKDTree

    n = len(vec)
    pairs = cKDTree(vec).query_pairs(2 * np.sin(span_rad / 2), output_type="ndarray")
    if len(pairs) == 0:
        return np.empty((0, 4), np.int64)
    pairs = np.sort(pairs, axis=1)
    pairs = pairs[np.linalg.norm(vec[pairs[:, 0]] - vec[pairs[:, 1]], axis=1) >= 2 * np.sin(min_edge_rad / 2)]
    pairs = pairs[np.lexsort((pairs[:, 1], pairs[:, 0]))]
    codes = pairs[:, 0].astype(np.int64) * n + pairs[:, 1]
    start = np.searchsorted(pairs[:, 0], np.arange(n + 1))
    degree = np.diff(start)

    def linked(a, b):
        code = a.astype(np.int64) * n + b
        at = np.minimum(np.searchsorted(codes, code), len(codes) - 1)
        return codes[at] == code

    out = []
    for d in np.unique(degree[degree >= 3]):
        stars = np.flatnonzero(degree == d)
        comb = _triples(int(d))
        step = max(1, chunk // len(comb))
        for s in range(0, len(stars), step):
            group = stars[s:s + step]
            nb = pairs[start[group][:, None] + np.arange(d), 1]  # forward neighbours, ascending
            t = nb[:, comb]  # (m, C, 3)
            ok = linked(t[..., 0], t[..., 1]) & linked(t[..., 0], t[..., 2]) & linked(t[..., 1], t[..., 2])
            a = np.broadcast_to(group[:, None], ok.shape)[ok]
            out.append(np.column_stack([a, t[ok]]))
    return np.concatenate(out) if out else np.empty((0, 4), np.int64)


def needs_band(camera: CameraModel) -> bool:
    """Whether a whole-sky index for this field could hold more than ``MAX_INDEX_STARS`` stars (a small
    field over a deep catalog): the index then covers a declination band about a given centre."""
    cell = CELL_OVER_SIDE * short_side_rad(camera)
    n_bands = int(np.ceil(np.pi / cell))
    mid = -np.pi / 2 + (np.arange(n_bands) + 0.5) * cell
    n_cells = int(np.maximum(1, np.floor(2 * np.pi * np.cos(mid) / cell)).sum())
    return STARS_PER_CELL * n_cells > MAX_INDEX_STARS


def build_index(catalog: Catalog, camera: CameraModel, mag_limit: float | None = None,
                centre_dec_deg: float = 0.0, chunk: int = 500_000) -> PatternIndex:
    """The pattern index of ``catalog`` for ``camera`` (not cached: :func:`pattern_index` caches it).

    Where more than ``MAX_INDEX_STARS`` cells' stars qualify (a small field over a deep catalog), only
    those nearest in declination to ``centre_dec_deg`` are kept: the index covers a band about it.
    """
    t0 = time.perf_counter()
    side = short_side_rad(camera)
    rows = brightest_per_cell(catalog, CELL_OVER_SIDE * side, STARS_PER_CELL, mag_limit)
    if len(rows) > MAX_INDEX_STARS:  # the band about the centre that fits the budget
        off = np.abs(np.asarray(catalog.stars["dec_rad"])[rows] - np.deg2rad(centre_dec_deg))
        rows = np.sort(rows[np.argsort(off, kind="stable")[:MAX_INDEX_STARS]])
    vec = radec_to_unit(np.asarray(catalog.stars["ra_rad"])[rows], np.asarray(catalog.stars["dec_rad"])[rows])
    quads = four_star_cliques(vec, SPAN_OVER_SIDE * side, MIN_EDGE_OVER_SIDE * side)
    keys = np.empty(len(quads), np.int64)
    ratios = np.empty((len(quads), 5), np.uint16)
    largest = np.empty(len(quads), np.float32)
    for s in range(0, len(quads), chunk):
        part = quads[s:s + chunk]
        r, largest[s:s + chunk], _small, order = pattern_geometry(vec[part])
        keys[s:s + chunk] = pattern_keys(r)
        ratios[s:s + chunk] = np.round(r / _RATIO_UNIT)
        quads[s:s + chunk] = np.take_along_axis(part, order, axis=1)
    by_key = np.argsort(keys, kind="stable")
    return PatternIndex(catalog.name, rows.astype(np.int64), vec, quads[by_key].astype(np.int32),
                        keys[by_key].astype(np.int32), ratios[by_key], largest[by_key], side, mag_limit,
                        time.perf_counter() - t0)


# --------------------------------------------------------------------------- the cache
def index_path(catalog: Catalog, camera: CameraModel, mag_limit: float | None, centre_dec_deg: float = 0.0) -> Path:
    """Where the index of this catalog and camera is cached: its name says what it was built for (and the
    centre of its declination band, to the degree, where the field needs a band: :func:`needs_band`)."""
    stars = catalog.stars
    step = max(1, len(stars) // 20000)
    digest = hashlib.sha1()
    digest.update(np.ascontiguousarray(np.asarray(stars["id"])[::step]).tobytes())
    digest.update(np.ascontiguousarray(np.asarray(stars["mag"], np.float32)[::step]).tobytes())
    side_mdeg = int(round(np.rad2deg(short_side_rad(camera)) * 1000))  # the field, to 1 mdeg
    mag = "all" if mag_limit is None else f"{mag_limit:.2f}"
    safe = "".join(c if c.isalnum() or c in "-_" else "_" for c in catalog.name)[:40]
    band = f"-dec{int(round(centre_dec_deg)):+d}" if needs_band(camera) else ""
    return cache_dir() / (f"lost-{safe}-v{INDEX_FORMAT}-{len(stars)}-{digest.hexdigest()[:10]}-"
                          f"side{side_mdeg}mdeg-mag{mag}{band}.npz")


def _load(path: Path, catalog_name: str) -> PatternIndex | None:
    try:
        with np.load(path) as z:
            meta = z["meta"]
            mag = float(meta[1])
            return PatternIndex(catalog_name, *(z[k] for k in _ARRAYS), float(meta[0]),
                                None if np.isnan(mag) else mag, float(meta[2]))
    except (OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile):
        return None  # damaged or of another format: rebuilt


def _save(path: Path, index: PatternIndex) -> None:
    """Write atomically (temporary file, then rename); a read-only cache folder works uncached."""
    meta = np.array([index.side_rad, np.nan if index.mag_limit is None else index.mag_limit, index.build_s])
    try:
        atomic_write_with(path, lambda fh: np.savez(fh, meta=meta, **{k: getattr(index, k) for k in _ARRAYS}))
        for old in path.parent.glob("lost-*.npz"):  # indexes of an older format are never read again
            if f"-v{INDEX_FORMAT}-" not in old.name:
                old.unlink()
    except OSError:
        pass


_MEMORY: dict[str, PatternIndex] = {}


def pattern_index(catalog: Catalog, camera: CameraModel, mag_limit: float | None = None,
                  centre_dec_deg: float = 0.0) -> PatternIndex:
    """The pattern index of this catalog and camera: from memory, from the disk cache, or built and cached.

    The cache file (``lost-*.npz`` in :func:`dzc.catalog.cache_dir`) is named by the catalog (its
    size and a digest of its ids and magnitudes), the field's short side and the magnitude limit;
    a damaged file is rebuilt. ``centre_dec_deg`` (the site's latitude) centres the declination band
    of a field too small for a whole-sky index within the budget (:func:`needs_band`).
    """
    if not needs_band(camera):
        centre_dec_deg = 0.0
    path = index_path(catalog, camera, mag_limit, centre_dec_deg)
    key = str(path)
    if key in _MEMORY:
        return _MEMORY[key]
    index = _load(path, catalog.name) if path.exists() else None
    if index is None:
        index = build_index(catalog, camera, mag_limit, round(centre_dec_deg))
        _save(path, index)
    if len(_MEMORY) >= 4:
        _MEMORY.pop(next(iter(_MEMORY)))
    _MEMORY[key] = index
    return index


# --------------------------------------------------------------------------- matching a frame
def _frame_vectors(level_xy: np.ndarray, camera: CameraModel) -> np.ndarray:
    """Unit vectors of level pixels in the camera frame (nominal focal length, about the principal point)."""
    d = np.column_stack([level_xy - camera.principal_px, np.full(len(level_xy), camera.focal_length_px)])
    return d / np.linalg.norm(d, axis=1, keepdims=True)


@lru_cache(maxsize=8)
def _quads_by_brightness(n: int) -> np.ndarray:
    """Every four of ``n`` detections, those of the brightest first (sorted by their faintest member)."""
    q = np.array(list(itertools.combinations(range(n), 4)), np.intp).reshape(-1, 4)
    return q[np.lexsort((q[:, 2], q[:, 1], q[:, 0], q[:, 3]))]


def _proposals(det_vec: np.ndarray, quads: np.ndarray, index: PatternIndex):
    """Index patterns matching the frame's patterns ``quads``: ``(frame quads (canonical), index patterns)``,
    best ratio agreement first, and the number of key matches (the trials)."""
    ratios, big, small, order = pattern_geometry(det_vec[quads])
    fits = (big <= index.span_rad * (1 + SCALE_TOL)) & (small >= index.min_edge_rad * (1 - SCALE_TOL))
    quads, ratios, big, order = quads[fits], ratios[fits], big[fits], order[fits]
    empty = (np.empty((0, 4), np.intp), np.empty(0, np.intp)), 0
    if len(quads) == 0:
        return empty
    keys = _nearby_keys(ratios)
    qi, kk = np.nonzero(keys >= 0)
    wanted = keys[qi, kk].astype(index.keys.dtype)  # the index's own dtype: no copy of the index per call
    lo = np.searchsorted(index.keys, wanted, side="left")
    counts = np.searchsorted(index.keys, wanted, side="right") - lo
    total = int(counts.sum())
    if total == 0:
        return empty
    q_of = np.repeat(qi, counts)
    p_of = np.repeat(lo - np.cumsum(counts) + counts, counts) + np.arange(total)
    err = np.abs(index.ratios[p_of] * _RATIO_UNIT - ratios[q_of]).max(axis=1)
    scale = big[q_of] / index.largest[p_of]
    ok = (err <= RATIO_TOL) & (np.abs(scale - 1.0) <= SCALE_TOL)
    q_of, p_of, err = q_of[ok], p_of[ok], err[ok]
    best = np.argsort(err, kind="stable")
    q_of, p_of = q_of[best], p_of[best]
    return (np.take_along_axis(quads[q_of], order[q_of], axis=1), p_of), total


def _local_bases(p: np.ndarray) -> np.ndarray:
    """(M, 3, 3) rows east, north, ``p``: right-handed sky frames about directions ``p`` (M, 3)."""
    p = p / np.linalg.norm(p, axis=1, keepdims=True)
    east = np.column_stack([-p[:, 1], p[:, 0], np.zeros(len(p))])
    pole = np.linalg.norm(east, axis=1) < 1e-9
    east[pole] = (0.0, 1.0, 0.0)  # any east at a pole
    east /= np.linalg.norm(east, axis=1, keepdims=True)
    return np.stack([east, np.cross(p, east), p], axis=1)


def _starts(index: PatternIndex, patterns: np.ndarray, det4_xy: np.ndarray, camera: CameraModel):
    """Similarities of index patterns onto four detections each (best parity), in a sky frame about each
    pattern's centre. Returns ``(keep, bases, XY, params, parity)``; ``keep``: the four stars fit within
    the noise and the scale tolerance."""
    vec = index.vec[index.quads[patterns]]  # (M, 4, 3)
    bases = _local_bases(vec.sum(axis=1))
    local = np.einsum("mij,mkj->mki", bases, vec)
    XY = local[..., :2] / local[..., 2:3] * camera.focal_length_px
    fits = [similarity_batch(XY, det4_xy, parity) for parity in (1, -1)]
    mirrored = fits[1][1] < fits[0][1]
    params = np.where(mirrored[:, None], fits[1][0], fits[0][0])
    rms = np.where(mirrored, fits[1][1], fits[0][1])
    size_px = np.ptp(det4_xy, axis=1).max(axis=1)
    scale = np.hypot(params[:, 0], params[:, 1])
    keep = (rms <= 2.0 + 0.004 * size_px) & (np.abs(scale - 1.0) <= SCALE_TOL)
    return keep, bases, XY, params, np.where(mirrored, -1, 1)


def _field_about(catalog: Catalog, pointing: np.ndarray, camera: CameraModel, mag_limit, jyear: float):
    """The catalog stars the frame can see about ``pointing`` (ICRS), in its local frame: (FieldStars, basis)."""
    radius = camera.half_diagonal_rad * (1 + SCALE_TOL) + np.deg2rad(0.1)
    idx = catalog.cone(pointing, radius, mag_limit=mag_limit)
    stars = catalog.stars[idx]
    ra, dec, _px = propagate(stars, catalog.epoch_jyear, jyear)
    basis = _local_bases(pointing[None])[0]
    local = radec_to_unit(ra, dec) @ basis.T
    f = camera.focal_length_px
    field = FieldStars(catalog_index=idx, ids=np.asarray(stars["id"], np.int64), mag=np.asarray(stars["mag"], float),
                       enu=local, center_enu=np.array([0.0, 0.0, 1.0]), XY=local[:, :2] / local[:, 2:3] * f,
                       focal_length_px=f)
    return field, basis


def _sky_of_pixel(transform, field: FieldStars, basis: np.ndarray, xy: np.ndarray) -> np.ndarray:
    """ICRS unit vector that a level pixel sees through a transform of ``field`` (local frame ``basis``)."""
    tan = transform.inverse_apply(np.asarray(xy, float)[None])[0] / field.focal_length_px
    local = tangent_basis(field.center_enu).T @ np.array([tan[0], tan[1], 1.0])
    v = basis.T @ local
    return v / np.linalg.norm(v)


@dataclass(frozen=True)
class LostOptions:
    """Inputs of :func:`identify_lost` beyond the detections: ``jyear`` the frame's epoch (catalog motion),
    ``mag_limit`` the catalog's magnitude limit of the verification field, ``flux`` and ``err_px`` of the
    detections (optional), ``config`` the identification settings."""

    jyear: float
    mag_limit: float | None = None
    flux: np.ndarray | None = None
    err_px: np.ndarray | None = None
    config: IdentifyConfig = IdentifyConfig()


@dataclass(frozen=True)
class _Frame:
    """One frame being identified: its detections, their tree, the camera and the options."""

    det: np.ndarray
    tree: cKDTree
    camera: CameraModel
    options: LostOptions


def _index_stars_seen(index: PatternIndex, frame: _Frame, pointing, basis, start) -> int:
    """How many index stars besides the pattern's four the proposal puts near a detection (a quick check
    before the catalog field is built: a chance pattern match puts them nowhere)."""
    camera = frame.camera
    near = index.tree.query_ball_point(pointing, 2 * np.sin(camera.half_diagonal_rad / 2))
    if len(near) <= 4:
        return 0
    local = index.vec[near] @ basis.T
    xy = start.apply(local[:, :2] / local[:, 2:3] * camera.focal_length_px)
    inside = (xy[:, 0] >= 0) & (xy[:, 0] <= camera.width_px - 1) & (xy[:, 1] >= 0) & (xy[:, 1] <= camera.height_px - 1)
    if not inside.any():
        return 0
    d, _i = frame.tree.query(xy[inside], distance_upper_bound=COARSE_RADIUS_PX)
    return int(np.isfinite(d).sum()) - 4


def _whole_sky_check(sol, n_det: int, shape, config: IdentifyConfig, n_trials: int):
    """The stricter test of a whole-sky search: beyond the pattern's four stars (matched by construction)
    at least ``config.min_matches`` more, and their chance-match probability, every key match a trial."""
    n = sol.n_matched - 4
    if n < config.min_matches:
        return IdentificationFailure(f"only {n} stars beyond the pattern's four match (need {config.min_matches})")
    radius = getattr(sol, "match_radius_px", float("nan"))
    radius = radius if np.isfinite(radius) else config.match_radius_px
    lfa = log10_false_alarm(n, max(sol.n_predicted - 4, n), max(n_det - 4, n), radius, float(shape[0] * shape[1]),
                            max(1, n_trials))
    if lfa > config.max_log10_false_alarm:
        return IdentificationFailure(f"chance-match probability 10^{lfa:.1f} beyond the pattern's four stars "
                                     f"is too high")
    return None


def _verify(catalog: Catalog, index: PatternIndex, frame: _Frame, proposal, n_trials: int):
    """One proposal ``(pattern, frame quad, basis, XY, start)``: the field about its frame centre, the four
    stars' similarity there, the verification. Returns a LostSolution, a failure, or None (quick reject)."""
    pattern, quad, basis, XY, start = proposal
    camera, options = frame.camera, frame.options
    tan = start.inverse_apply(camera.principal_px[None])[0] / camera.focal_length_px
    pointing = basis.T @ (np.array([tan[0], tan[1], 1.0]) / np.hypot(1.0, np.hypot(*tan)))
    if _index_stars_seen(index, frame, pointing, basis, start) < MIN_INDEX_STARS_SEEN:
        return None
    field, fbasis = _field_about(catalog, pointing, camera, options.mag_limit, options.jyear)
    where = {int(r): k for k, r in enumerate(field.catalog_index)}
    fidx = [where.get(int(r), -1) for r in index.rows[index.quads[pattern]]]
    if min(fidx) < 0:
        return None
    start = fit_similarity(field.XY[fidx], frame.det[quad], start.parity)
    if not start:
        return None
    shape = (camera.width_px, camera.height_px)
    refine = dict(coarse_radius_px=COARSE_RADIUS_PX, n_trials=max(1, n_trials), det_err_px=options.err_px,
                  principal_px=camera.principal_px)  # tangent plane on the optical axis
    if "n_given" in RefineOptions.__dataclass_fields__:
        refine["n_given"] = 4  # the pattern's four stars match by construction
    sol = refine_solution(start, frame.det, field, shape, options.config, RefineOptions(**refine),
                          stats=IdentifyStats(), det_flux=options.flux)
    if not sol:
        return sol
    failure = _whole_sky_check(sol, len(frame.det), shape, options.config, n_trials)
    if failure is not None:
        return failure
    return LostSolution(sol, fbasis, _sky_of_pixel(sol.transform, sol.field, fbasis, camera.principal_px), 0, 0)


def _batch(catalog, index, frame: _Frame, quads: np.ndarray, counters: list):
    """The proposals of one batch of the frame's patterns, verified best first; ``counters`` is
    ``[key matches, proposals verified, last failure]``, updated. Returns a LostSolution or None."""
    (frame_quads, patterns), n_keys = _proposals(_frame_vectors(frame.det, frame.camera), quads, index)
    counters[0] += n_keys
    if len(patterns) == 0:
        return None
    keep, bases, XY, params, parity = _starts(index, patterns, frame.det[frame_quads], frame.camera)
    for k in np.flatnonzero(keep):
        if counters[1] >= MAX_VERIFIED:
            return None
        counters[1] += 1
        start = similarity_from_params(params[k], int(parity[k]))
        found = _verify(catalog, index, frame, (int(patterns[k]), frame_quads[k], bases[k], XY[k], start), counters[0])
        if found:
            return found
        counters[2] = found if found is not None else counters[2]
    return None


def identify_lost(level_xy: np.ndarray, catalog: Catalog, camera: CameraModel, index: PatternIndex,
                  options: LostOptions) -> LostSolution | IdentificationFailure:
    """Identify a frame anywhere on the sky the index covers.

    Parameters
    ----------
    level_xy : (N, 2) level pixels (tilt-corrected), brightest first
    catalog : the catalog the index was built from
    camera : the camera (nominal focal length, principal point)
    index : :func:`pattern_index` of the catalog and camera
    options : :class:`LostOptions`

    Returns
    -------
    LostSolution (``n_proposals``: key matches, ``n_verified``: proposals verified), or a falsy
    IdentificationFailure with the reason
    """
    det = np.asarray(level_xy, float)
    if len(det) < 4:
        return IdentificationFailure(f"{len(det)} detections are too few for a four-star pattern")
    from scipy.spatial import cKDTree

    frame = _Frame(det, cKDTree(det), camera, options)
    counters = [0, 0, None]
    done = 0
    for n in DETECTION_BATCHES:
        n = min(n, len(det))
        if n <= done:
            break
        quads = _quads_by_brightness(n)
        found = _batch(catalog, index, frame, quads[np.searchsorted(quads[:, 3], done):] if done else quads, counters)
        if found:
            return LostSolution(found.solution, found.basis, found.pointing_icrs, counters[0], counters[1])
        done = n
    why = f"; the best proposal: {counters[2].reason}" if counters[2] is not None else ""
    return IdentificationFailure(f"no pattern of the {done} brightest detections matched the sky index "
                                 f"({counters[0]} key matches, {counters[1]} proposals verified{why})")


__all__ = ["LostOptions", "LostSolution", "PatternIndex", "build_index", "identify_lost", "pattern_geometry",
           "pattern_index", "short_side_rad"]
