"""The pipeline of one positioning cycle: tilt correction, anchors, common stars, new stars.

Pure: takes star lists already read (``CycleInput``) and returns a
``CycleResult``; files, clocks for the user and printing live in ``io``/``cli``.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field, replace
from typing import NamedTuple

import erfa
import numpy as np

from .astrometry import Corrections, Site, instant_from_iso
from .camera import CameraModel, inclinometer_to_tilt, inclinometer_to_tilt_many, level_pixels_many, undistort_pixels
from .catalog import Catalog, load_catalog, rows_of_ids
from .identification import (
    FrameSolution,
    IdentifyConfig,
    IdentifyStats,
    RefineOptions,
    fit_affine,
    identify_frame,
    refine_solution,
    residual_rms,
)
from .identification.batch import FrameDetections, fit_affine_many, refine_many
from .identification.field import sky_patch
from .reduction import (ReductionModel, common_stars_direct_many, match_common_stars, psi_from_matrix,
                        rotation_pixel_from_anchors)

MODES = ("common", "independent")


@dataclass(frozen=True)
class FrameInput:
    """One frame's measurements: detections (pixel convention of :mod:`dzc.camera`), brightest first."""

    position: int
    time_utc: str
    rotation_deg: float
    xy_px: np.ndarray
    flux: np.ndarray
    tilt_arcsec: tuple[float, float] | None = None
    failure: str | None = None  # set when the frame's data could not be read or detected
    xy_err_px: np.ndarray | None = None  # (N, 2) 1-sigma centroid errors per axis, when the detector measured them

    def __repr__(self) -> str:  # one line, not the arrays
        tail = f", failed: {self.failure}" if self.failure else ""
        return (f"FrameInput({self.position}, {self.time_utc}, rotation {self.rotation_deg:g} deg, "
                f"{len(self.xy_px)} detections, tilt {self.tilt_arcsec}{tail})")


@dataclass(frozen=True)
class CycleInput:
    """A cycle's measurements and what the manifest says about the instrument.

    ``tilt_mode`` is ``"inclinometer"`` (frames carry inclinometer readings) or ``"none"`` (a camera without
    inclinometer: the sigmas carry the unknown tilt); ``inclinometer_sigma_arcsec`` the reading noise
    (None: the positioning default); ``parity`` the image parity the camera description implies (None:
    not checked); ``quality`` the quality-gate limits (a :class:`dzc.positioning.QualityLimits`, None:
    the defaults).
    """

    site: Site
    camera: CameraModel
    frames: tuple[FrameInput, ...]
    catalog: str = "hip2"
    anchors: tuple[int, ...] | None = None
    mag_limit: float | None = None
    tilt_mode: str = "inclinometer"
    inclinometer_sigma_arcsec: float | None = None
    parity: int | None = None
    quality: object | None = None

    def __repr__(self) -> str:  # one line, not every frame's arrays
        return (f"CycleInput({len(self.frames)} frames, site {self.site.lat_deg:.6f} {self.site.lon_deg:.6f}, "
                f"camera {self.camera.width_px}x{self.camera.height_px} px, catalog {self.catalog})")


@dataclass(frozen=True)
class CycleConfig:
    """Explicit settings of the cycle solver."""

    identify: IdentifyConfig = IdentifyConfig()
    common_radius_px: float = 3.0  # eq. 25 threshold
    coarse_radius_px: float = 25.0
    min_common: int = 5
    trust_site_latitude: bool = True
    prior_error_deg: float = 0.5
    corrections: Corrections = Corrections()
    max_frame_time_offset_s: float = 3600.0  # a frame further from the cycle's middle frame is not of this cycle
    lost_in_space: bool = True  # no frame identified about the prior: identify without it (dzc.identification.lost)


@dataclass
class FrameResult:
    """What the cycle found in one frame (arrays are per detection, in input order)."""

    position: int
    status: str  # "identified" | "failed"
    reason: str | None
    ids: np.ndarray  # catalog id, 0 where unidentified
    methods: np.ndarray  # "anchor" | "common" | "new" | "independent" | ""
    residual_px: np.ndarray  # |measured - predicted| of identified stars, NaN otherwise
    level_xy_px: np.ndarray
    solution: FrameSolution | None
    stats: dict = field(default_factory=dict)
    anchor: int | None = None
    common_residual_px: np.ndarray | None = None  # (n_common, 2) measured minus the refitted frame transform
    common_det_index: np.ndarray | None = None  # detections found as common stars
    common_anchor_xy_px: np.ndarray | None = None  # their level pixels in the anchor frame
    common_predicted_xy_px: np.ndarray | None = None  # the reduction model's prediction (before refit)
    outlier_ids: np.ndarray | None = None  # per detection: catalog id of an outlier star (far off the fit), else 0
    outlier_residual_px: np.ndarray | None = None  # per detection: its |measured - predicted|, NaN otherwise

    @property
    def azimuth_deg(self) -> float | None:
        return self.solution.azimuth_deg if self.solution else None

    def __repr__(self) -> str:  # one line, not the arrays
        how = f", {self.reason}" if self.reason else ""
        return (f"FrameResult({self.position}, {self.status}, {int((self.ids != 0).sum())}/{len(self.ids)} "
                f"identified{how})")


@dataclass
class CycleResult:
    """What :func:`solve_cycle` found.

    Attributes
    ----------
    mode : str
        ``"common"`` or ``"independent"``.
    frames : list of FrameResult
        In the input's frame order.
    anchors : tuple of int
        Positions of the anchor frames identified on their own (common mode).
    anchors_chosen : bool
        True when dzc chose the anchors (none requested, or none of those requested could be identified).
    stats : dict
        Counters of the cycle (``n_frames_identified``, ``n_identified_stars``, ``n_common``, ``n_new``,
        ``n_fallbacks``, triangle counts) and ``identify_ms``.
    model : dzc.reduction.ReductionModel or None
        The reduction model the common stars were predicted with.
    prior : dzc.positioning.diagnosis.PriorDiagnosis or None
        When no frame could be identified about the manifest's zenith: the site whose zenith the frames
        identified lost-in-space show (``prior.site``, the frames' catalog fields are about it) and what
        that says was wrong.
    """

    mode: str
    frames: list[FrameResult]
    anchors: tuple[int, ...]
    anchors_chosen: bool
    stats: dict
    model: ReductionModel | None = None
    prior: object | None = None  # a dzc.positioning.diagnosis.PriorDiagnosis when the prior failed

    def __repr__(self) -> str:  # one line, not every frame's arrays
        st = self.stats
        return (f"CycleResult({self.mode}, {st.get('n_frames_identified')}/{st.get('n_frames')} frames identified, "
                f"{st.get('n_identified_stars')} stars, anchors {list(self.anchors)})")


def frame_tilt(frame: FrameInput, camera: CameraModel) -> tuple[float, float]:
    """The frame's tilt (theta1, theta2) along the CCD axes, arcsec, from its inclinometer reading (0, 0 without).

    The one conversion of seed eq. 8 the cycle, the WCS files and the station use.
    """
    if frame.tilt_arcsec is None:
        return 0.0, 0.0
    return inclinometer_to_tilt(frame.tilt_arcsec[0], frame.tilt_arcsec[1], camera.inclinometer_angle_deg)


def _empty_result(frame: FrameInput, level_xy: np.ndarray, reason: str, stats: dict | None = None) -> FrameResult:
    n = len(frame.xy_px)
    return FrameResult(frame.position, "failed", reason, np.zeros(n, np.int64), _filled(n, "", object),
                       _filled(n, np.nan), level_xy, None, stats or {})


def _filled(n: int, value, dtype=float) -> np.ndarray:
    """``np.full(n, value, dtype)``: the same array, without np.full's Python layer (several times its
    cost for an object array)."""
    out = np.empty(n, dtype)
    out.fill(value)
    return out


def _result_from_solution(frame, level_xy, sol: FrameSolution, method: str, stats: dict) -> FrameResult:
    n = len(frame.xy_px)
    ids = np.zeros(n, np.int64)
    methods = _filled(n, "", object)
    resid = _filled(n, np.nan)
    ids[sol.det_index] = sol.ids
    methods[sol.det_index] = method
    resid[sol.det_index] = np.hypot(*sol.residual_px.T)
    # stars that match their catalog star unambiguously but sit far off the fit: reported, not used
    out_ids = np.zeros(n, np.int64)
    out_res = _filled(n, np.nan)
    out_ids[sol.outlier_det_index] = sol.outlier_ids
    out_res[sol.outlier_det_index] = np.hypot(*sol.outlier_residual_px.T) if len(sol.outlier_det_index) else []
    stats = {**stats, "n_outlier_stars": int(len(sol.outlier_det_index)),
             # the focal length the frame's fit measures, and the scatter its eq. 7 radius came from
             "focal_length_px": float(sol.focal_length_px), "sigma_px": float(sol.sigma_px),
             "match_radius_px": float(sol.match_radius_px)}
    return FrameResult(frame.position, "identified", None, ids, methods, resid, level_xy, sol, stats,
                       outlier_ids=out_ids, outlier_residual_px=out_res)


#: weight lost by a second-anchor candidate at the first anchor's turn (none at the opposite turn)
SAME_TURN_WEIGHT = 0.5


def _choose_anchors(frames: list[FrameInput], requested: tuple[int, ...] | None) -> tuple[list[int], bool]:
    """Anchor positions in order of preference: requested, else 9 and 10, else the two best frames."""
    positions = [f.position for f in frames if f.failure is None]
    if requested:
        return [p for p in requested if p in positions], False
    if 9 in positions and 10 in positions:
        return [9, 10], False
    by_count = sorted((f for f in frames if f.failure is None), key=lambda f: -len(f.xy_px))
    if not by_count:
        return [], True
    first = by_count[0]
    # the second anchor: as many stars as possible, far in rotation (the rotation pixel needs it):
    # stars weighted from 1/2 (same turn) to 1 (opposite)
    def score(f):
        d = abs((f.rotation_deg - first.rotation_deg + 180) % 360 - 180)
        return len(f.xy_px) * (1 - SAME_TURN_WEIGHT * (1 - np.sin(np.deg2rad(d / 2))))
    rest = sorted((f for f in by_count[1:]), key=lambda f: -score(f))
    return [first.position] + [f.position for f in rest[:1]], True


def _fail_far_off_times(frames: list[FrameInput], limit_s: float) -> list[FrameInput]:
    """Frames whose time is more than ``limit_s`` from the cycle's middle frame are failed, with the reason.

    One frame a day off would otherwise widen the catalog patch of the whole cycle past
    a hemisphere and stop every frame; it fails alone and the rest goes on. The
    reference is a frame's own time (the lower median), so a cycle split in two groups
    keeps the group holding its middle frame.
    """
    usable = [f for f in frames if f.failure is None]
    if len(usable) < 2:
        return frames
    days = {}  # days since J2000, small enough to keep sub-ms resolution in one float
    for f in usable:
        inst = instant_from_iso(f.time_utc)
        days[id(f)] = (inst.utc1 - 2451545.0) + inst.utc2
    middle = sorted(days.values())[(len(days) - 1) // 2]
    out = []
    for f in frames:
        dt_s = (days[id(f)] - middle) * 86400.0 if f.failure is None else 0.0
        if abs(dt_s) > limit_s:
            f = replace(f, failure=f"time_utc {f.time_utc} is {dt_s / 3600:+.2f} h from the cycle's middle frame "
                                   f"(more than {limit_s / 3600:g} h): not a frame of this cycle")
        out.append(f)
    return out


def solve_cycle(cycle: CycleInput, mode: str = "common", config: CycleConfig = CycleConfig(), *,
                catalog: Catalog | None = None) -> CycleResult:
    """Identify the stars of every frame of a cycle.

    ``mode="independent"`` identifies each frame on its own (seed section 2);
    ``mode="common"`` identifies the anchors on their own, predicts their stars
    into the other frames with the reduction model, finds the common stars and
    identifies only the new ones (seed sections 3-4).

    Parameters
    ----------
    cycle : CycleInput
        The measurements (:func:`dzc.io.load.load_cycle` reads them from a manifest).
    mode : {"common", "independent"}
    config : CycleConfig
    catalog : dzc.catalog.Catalog, optional
        The star catalog; :func:`dzc.catalog.load_catalog` of ``cycle.catalog`` when not given.

    Returns
    -------
    CycleResult
        Per frame the catalog id of every detection (0: unidentified), how it was found,
        and the frame's transform; ``stats`` counts triangles and times the identification.
    """
    if mode not in MODES:
        raise ValueError(f"mode must be one of {MODES}, got {mode!r}")
    if catalog is None:
        catalog = load_catalog(cycle.catalog)  # loaded before the clock starts: not part of identify_ms
    t_start = time.perf_counter()
    solver = _solved(cycle, mode, config, catalog)
    prior = None
    if config.lost_in_space and _prior_failed(solver):
        # no frame about the manifest's zenith: frames identified anywhere on the sky give the
        # corrected prior (and say what was wrong); the cycle is solved again about it
        prior = _lost_prior(solver, catalog)
        if prior:
            solver = _solved(replace(cycle, site=prior.site), mode, config, catalog)
        else:  # the frames keep their reasons, and say that the whole sky was searched too
            for pos in solver.by_pos:
                r = solver.results[pos]
                r.reason = f"{r.reason}; {prior.reason}" if r.reason else prior.reason
            prior = None
    ordered = [solver.results[f.position] for f in solver.frames]
    for r in ordered:
        r.stats.setdefault("identify_ms", solver.frame_ms.get(r.position, 0.0))
    totals = _totals(ordered, (time.perf_counter() - t_start) * 1000)
    if prior is not None:
        totals["lost_ms"] = prior.lost_ms
    return CycleResult(mode, ordered, tuple(solver.anchors), solver.anchors_chosen, totals, solver.model, prior)


def _solved(cycle: CycleInput, mode: str, config: CycleConfig, catalog: Catalog) -> "_CycleSolver":
    solver = _CycleSolver(cycle, config, catalog)
    if mode == "independent":
        solver.solve_independent()
    else:
        solver.solve_common()
    return solver


def _prior_failed(solver: "_CycleSolver") -> bool:
    """No usable frame could be identified about the prior pointing (the anchors and every fallback failed)."""
    return bool(solver.usable) and not any(r.status == "identified" for r in solver.results.values())


def _lost_prior(solver: "_CycleSolver", catalog: Catalog):
    """The corrected prior from frames identified lost-in-space (:mod:`dzc.positioning.diagnosis`), or a falsy
    failure with the reason."""
    from .positioning.diagnosis import lost_in_space_prior

    order = sorted(solver.usable, key=lambda f: -len(f.xy_px))
    frames = [(f.position, solver.levels[f.position], f.flux, f.xy_err_px, solver.instants[f.position]) for f in order]
    return lost_in_space_prior(frames, solver.camera, solver.cycle.site, catalog, solver.cycle.mag_limit,
                               solver.config.identify, solver.config.corrections)


#: margin of the catalog field of a frame predicted from an anchor, beyond the sensor's half-diagonal:
#: its pointing is known within the ~100 px the rotation-axis pixel may be off
NARROW_FIELD_MARGIN_DEG = 0.2
#: |sin| of the turn from the anchor above which a failed prediction is tried with the turn reversed
#: (a turn of a few degrees looks the same both ways)
REVERSE_SENSE_MIN_SIN = 0.05


def _level_pixels(frames: list[FrameInput], camera: CameraModel) -> list[np.ndarray]:
    """The level pixels of every frame (lens distortion first): :func:`level_pixels_many` of the frames'
    :func:`undistort_pixels` at their :func:`frame_tilt`, the tilts of all frames in one pass (the same
    arithmetic, element by element). Without distortion the pixels go in as they are:
    :func:`undistort_pixels` would only copy them, and :func:`level_pixels_many` copies them anyway."""
    tilt = np.zeros((len(frames), 2))
    rows = [k for k, f in enumerate(frames) if f.tilt_arcsec is not None]
    if rows:
        m, n = np.array([frames[k].tilt_arcsec for k in rows], float).T
        tilt[rows, 0], tilt[rows, 1] = inclinometer_to_tilt_many(m, n, camera.inclinometer_angle_deg)
    if camera.distortion:
        xy = [undistort_pixels(f.xy_px, camera.distortion, camera.focal_length_px, camera.principal_px)
              for f in frames]
    else:
        xy = [np.asarray(f.xy_px, float).reshape(-1, 2) for f in frames]
    return level_pixels_many(xy, tilt, camera.focal_length_px, camera.principal_px)


def _detection_boxes(levels: dict, shape_px: tuple[int, int]) -> dict:
    """:func:`dzc.identification.solve.detection_box` of every frame (``levels``: position -> level pixels)
    at once: the sensor, or the detections' bounding box where they lie elsewhere."""
    keys = list(levels)
    n = np.array([len(levels[k]) for k in keys], int)
    hi = np.array([shape_px[0] - 1.0, shape_px[1] - 1.0])
    lo_k, hi_k = np.zeros((len(keys), 2)), np.empty((len(keys), 2))
    hi_k[:] = hi
    some = n > 0
    if some.any():
        xy = np.concatenate([levels[k] for k in keys]).reshape(-1, 2)
        start = (n.cumsum() - n)[some]  # empty frames left out: each segment ends where the next begins
        mins, maxs = np.minimum.reduceat(xy, start, axis=0), np.maximum.reduceat(xy, start, axis=0)
        off = (mins < -0.5).any(axis=1) | (maxs > hi + 0.5).any(axis=1)
        if off.any():
            rows = np.flatnonzero(some)[off]
            lo_k[rows], hi_k[rows] = mins[off], maxs[off]
    return {k: (lo_k[i], hi_k[i]) for i, k in enumerate(keys)}


def _totals(ordered: list[FrameResult], identify_ms: float) -> dict:
    keys = ("triangles_built", "triangle_comparisons", "n_common", "n_new")
    sums = dict.fromkeys(keys, 0)
    stars = frames_identified = fallbacks = 0
    focal = []
    for r in ordered:  # one pass over the frames (np.count_nonzero: the count of (ids != 0).sum(), cheaper)
        st = r.stats
        for k in keys:
            sums[k] += st.get(k, 0)
        stars += np.count_nonzero(r.ids)
        frames_identified += r.status == "identified"
        fallbacks += "fallback_reason" in st
        if "focal_length_px" in st:
            focal.append(st["focal_length_px"])
    return {
        "identify_ms": identify_ms,
        **{k: int(v) for k, v in sums.items()},
        "n_identified_stars": int(stars),
        "n_frames_identified": int(frames_identified),
        "n_frames": len(ordered),
        "n_fallbacks": int(fallbacks),
        # the cycle's fitted focal length: the median of its identified frames' (NaN: none)
        "focal_length_px": _median(focal),
    }


def _median(values: list[float]) -> float:
    """``float(np.median(values))`` of a short list of floats (NaN: empty, or any NaN), without numpy's
    per-call cost: the middle value, or the two middle ones' sum halved, as np.median takes their mean."""
    if not values or any(v != v for v in values):
        return float("nan")
    s = sorted(values)
    h = len(s) // 2
    return float(s[h]) if len(s) % 2 else float((s[h - 1] + s[h]) / 2)


class _Prediction(NamedTuple):
    """An anchor's identified stars predicted into a frame (level pixels) by the reduction model (a named
    tuple: a dozen of them per cycle are made, at a fraction of a frozen dataclass's cost)."""

    anchor: int
    src_xy: np.ndarray  # the anchor's level pixels of its identified stars
    src_ids: np.ndarray  # their catalog ids
    xy: np.ndarray  # predicted level pixels in the frame
    turn_deg: float  # the frame's turn from the anchor (manifest)
    psi: float
    dt_s: float
    n_on_sensor: int


class _CycleSolver:
    """One call of :func:`solve_cycle`: the cycle's state, held once.

    The frames (far-off times failed), their level pixels, times and catalog fields, the
    results so far, the anchors and the reduction model; methods identify frames on their
    own (:meth:`independent`) or by the common stars of an anchor (:meth:`by_common_stars`).
    """

    def __init__(self, cycle: CycleInput, config: CycleConfig, catalog: Catalog):
        self.cycle, self.config, self.camera = cycle, config, cycle.camera
        camera = cycle.camera
        self.shape = (camera.width_px, camera.height_px)
        self.frames = _fail_far_off_times(list(cycle.frames), config.max_frame_time_offset_s)
        self.usable = [f for f in self.frames if f.failure is None]
        self.by_pos = {f.position: f for f in self.usable}
        self.instants = {f.position: instant_from_iso(f.time_utc) for f in self.usable}
        self.patch = sky_patch(catalog, camera, list(self.instants.values()), cycle.site,
                               prior_error_rad=np.deg2rad(config.prior_error_deg), mag_limit=cycle.mag_limit,
                               corrections=config.corrections) if self.usable else None
        self.levels = dict(zip([f.position for f in self.frames], _level_pixels(self.frames, camera)))
        # the area each frame's detections cover, computed once (every prediction and refit uses it)
        self.boxes = _detection_boxes(self.levels, self.shape)
        self.times_s = _elapsed_s(self.instants)
        self.narrow_rad = camera.half_diagonal_rad + np.deg2rad(NARROW_FIELD_MARGIN_DEG)
        self._fields: dict = {}
        self._places: tuple | None = None  # (SkyPatch.places of every frame, frame -> its row there)
        self.results: dict[int, FrameResult] = {f.position: _empty_result(f, self.levels[f.position], f.failure)
                                                for f in self.frames if f.failure is not None}
        self.frame_ms: dict[int, float] = {}
        self.anchors: list[int] = []
        self.anchors_chosen = False
        self.model: ReductionModel | None = None
        self._predictions: dict = {}  # (frame, anchor) -> _Prediction, made from _predict_all's arrays
        self._pred_row: dict = {}  # frame -> its row in _predict_all's arrays
        self._pred_arrays: tuple = ()
        self._pred_dets: tuple = ([], ())  # (frames, FrameDetections) of _predict_all
        self._first_anchor: dict = {}  # frame -> the anchor its common stars are tried with first
        self._direct: dict = {}  # (frame, anchor) -> common stars where the prediction passes eq. 25 as it stands

    # ------------------------------------------------------------------ building blocks
    def field_of(self, pos: int, narrow: bool = False):
        key = (pos, narrow)
        if key not in self._fields:
            self._fields[key] = self.patch.field(self.instants[pos], self.camera, self._field_radius(narrow))
        return self._fields[key]

    def _field_radius(self, narrow: bool) -> float | None:
        """The catalog field's radius: the patch's (None), or the sensor's half-diagonal plus a margin."""
        if not narrow:
            return None
        if self.model is not None:  # the sensor's half-diagonal with the anchors' fitted focal length
            half_px = 0.5 * np.hypot(*self.shape)
            return float(np.arctan(half_px / self.model.focal_length_px)) + np.deg2rad(NARROW_FIELD_MARGIN_DEG)
        return self.narrow_rad

    def _prefetch_fields(self, positions: list[int], narrow: bool) -> None:
        """:meth:`field_of` of many frames at once (:meth:`dzc.identification.field.SkyPatch.fields`)."""
        todo = [p for p in positions if (p, narrow) not in self._fields]
        if not todo:
            return
        if self._places is None:  # every usable frame's catalog places at once, for this prefetch and the next
            self._places = (self.patch.places(list(self.instants.values())),
                            dict(zip(self.instants, range(len(self.instants)))))
        places, row = self._places
        fields = self.patch.fields([self.instants[p] for p in todo], self.camera, self._field_radius(narrow),
                                   places.take([row[p] for p in todo], axis=0))
        self._fields.update({(p, narrow): fld for p, fld in zip(todo, fields)})

    def independent(self, frame: FrameInput, method: str, why: str | None = None) -> FrameResult:
        """Identify a frame on its own (triangles); ``why`` says why a common-star frame fell back."""
        t0 = time.perf_counter()
        level = self.levels[frame.position]
        sol = identify_frame(level, self.field_of(frame.position), self.shape, self.config.identify, frame.flux,
                             frame.xy_err_px, self.camera.principal_px)  # tangent plane on the optical axis
        st = _stats_dict(sol.stats)
        if why:
            st["fallback_reason"] = why
        res = _result_from_solution(frame, level, sol, method, st) if sol else _empty_result(frame, level, sol.reason, st)
        self.frame_ms[frame.position] = (time.perf_counter() - t0) * 1000
        return res

    # ------------------------------------------------------------------ the two modes
    def solve_independent(self) -> None:
        # every frame's catalog field at once (SkyPatch.fields: field's stars and places, bit for bit)
        self._prefetch_fields([f.position for f in self.usable], narrow=False)
        for f in self.usable:
            self.results[f.position] = self.independent(f, "independent")

    def solve_common(self) -> None:
        """Anchors on their own, the reduction model from them, every other frame by its common stars."""
        tried = self._identify_anchors()
        if not self.anchors:
            for f in self.usable:
                if f.position not in self.results:
                    self.results[f.position] = self.independent(f, "independent", "no anchor frame could be identified")
            return
        self.model = _reduction_model(self.anchors, self.results, self.by_pos, self.camera, self.cycle.site,
                                      self.config, self.times_s)
        todo = [f for f in self.usable
                if not (f.position in self.anchors or (f.position in self.results and f.position not in tried))]
        self._predict_all(todo)
        self._prefetch_fields([f.position for f in todo], narrow=True)
        # frames never tried, and frames that failed as anchor candidates: the
        # common stars need fewer detections than identification on its own
        self._by_common_stars_many(todo)

    def _by_common_stars_many(self, frames: list[FrameInput]) -> None:
        """:meth:`by_common_stars` of every frame of ``frames``, batched: the frames whose first anchor passed
        the batched common-star test (:meth:`_predict_all`) get their start transforms in one pass
        (:meth:`_direct_starts`), the others one by one (:meth:`_common_start`); the refinements run in one
        batch (:func:`dzc.identification.batch.refine_many`). Each frame's ``frame_ms`` is an equal share of
        the stage, plus its own identification where it fell back to it."""
        t0 = time.perf_counter()
        for f in frames:
            self.frame_ms.pop(f.position, None)
        starts = self._direct_starts([f for f in frames if self._first_direct(f.position) is not None])
        for f in frames:
            if f.position not in starts:
                starts[f.position] = self._common_start(f)
        todo = []
        for f in frames:
            if isinstance(starts[f.position], FrameResult):
                self.results[f.position] = starts[f.position]
            else:
                todo.append(f)
        pos, dets = self._pred_dets
        if [f.position for f in todo] != pos:
            dets = [self.levels[f.position] for f in todo]
        sols = refine_many([starts[f.position][5] for f in todo], dets,
                           [starts[f.position][4] for f in todo], self.shape, self.config.identify,
                           [self.boxes[f.position] for f in todo], [f.flux for f in todo],
                           [f.xy_err_px for f in todo])
        good = [k for k, sol in enumerate(sols) if sol]
        self.results.update(zip([todo[k].position for k in good], _common_results(
            [todo[k] for k in good], [self.levels[todo[k].position] for k in good], [sols[k] for k in good],
            [starts[todo[k].position][:4] for k in good])) if good else ())
        for f, sol in zip(todo, sols):
            if not sol:
                self.results[f.position] = self._common_finish(f, starts[f.position], sol)
        own = sum(self.frame_ms.get(f.position, 0.0) for f in frames)  # frames that fell back
        share = ((time.perf_counter() - t0) * 1000 - own) / max(len(frames), 1)
        for f in frames:
            self.frame_ms[f.position] = self.frame_ms.get(f.position, 0.0) + share

    def _first_direct(self, pos: int):
        """The common stars the batched test found with the frame's first anchor, or None."""
        return self._direct.get((pos, self._first_anchor.get(pos)))

    def _direct_starts(self, frames: list[FrameInput]) -> dict:
        """:meth:`_common_start` of frames whose first anchor passed the batched common-star test, all at
        once: their common stars looked up in their catalog fields together and the frame transforms
        refitted from them in one batch (:func:`_common_star_fits`). A frame with too few of them in its field,
        or whose batched fit is degenerate, is left out: :meth:`_common_start` (the same prediction, the same
        common stars) says why or refits it on its own."""
        if not frames:
            return {}
        preds = [self.predict(f, self._first_anchor[f.position]) for f in frames]
        found = [self._direct[(f.position, p.anchor)] for f, p in zip(frames, preds)]
        fields = [self.field_of(f.position, narrow=True) for f in frames]
        n_in, fits = _common_star_fits(fields, [self.levels[f.position] for f in frames],
                                       [p.src_ids[pi] for p, (pi, _di) in zip(preds, found)],
                                       [di for _pi, di in found])
        out = {}
        for f, pred, (pi, di), fld, n, fit in zip(frames, preds, found, fields, n_in, fits):
            if n < self.config.min_common or fit is None:
                continue
            stats = {"triangles_built": 0, "triangle_comparisons": 0, "hypotheses": 0}
            out[f.position] = (pred, pi, di, stats, fld, fit)
        return out

    def _identify_anchors(self) -> set[int]:
        """Identify the anchors on their own; a failed anchor is replaced by the next best frame.

        The requested anchors are honoured as given (one is enough: the common stars measure the
        turn and shift a wrong rotation axis makes); others are tried only when none of them works.
        Returns the positions tried.
        """
        requested = self.cycle.anchors
        candidates, self.anchors_chosen = _choose_anchors(self.usable, requested)
        tried: set[int] = set()
        queue = list(candidates)
        wanted = len(candidates) if requested and candidates else 2
        self._prefetch_fields(queue[:wanted], narrow=False)  # the first anchors' catalog fields at once
        while len(self.anchors) < wanted and (queue or len(tried) < len(self.usable)):
            if not queue:
                if requested and self.anchors:
                    break
                rest = sorted((f for f in self.usable if f.position not in tried), key=lambda f: -len(f.xy_px))
                if not rest:
                    break
                queue.append(rest[0].position)
                self.anchors_chosen = True
            pos = queue.pop(0)
            if pos in tried:
                continue
            tried.add(pos)
            self.results[pos] = res = self.independent(self.by_pos[pos], "anchor")
            if res.status == "identified":
                self.anchors.append(pos)
        return tried

    # ------------------------------------------------------------------ common stars
    def _predict_all(self, frames: list[FrameInput]) -> None:
        """Every anchor's identified stars predicted into every frame of ``frames`` at once
        (:meth:`dzc.reduction.ReductionModel.predict_sources`), kept for :meth:`predict`; then the
        batched common-star test (:func:`dzc.reduction.common_stars_direct_many`) of every frame with the
        anchor it tries first (:meth:`_anchor_order`), one call for all. A frame whose first anchor fails
        it tries the anchors one by one (:func:`dzc.reduction.match_common_stars`)."""
        self._predictions, self._pred_row = {}, {}
        if not frames:
            return
        pos = [f.position for f in frames]
        anchors = [self.results[a] for a in self.anchors]
        src = [np.flatnonzero(r.ids) for r in anchors]
        src_xy = [r.level_xy_px.take(i, axis=0) for r, i in zip(anchors, src)]  # (take: rows, cheaper than [i])
        psi = np.array([psi_from_matrix(r.solution.transform.matrix, self.model.parity) for r in anchors])
        dt = np.array([self.times_s[p] for p in pos])[:, None] - np.array([self.times_s[a] for a in self.anchors])
        turn = np.array([f.rotation_deg for f in frames])[:, None] - np.array(
            [self.by_pos[a].rotation_deg for a in self.anchors])
        xy = self.model.predict_sources(src_xy, psi, dt, turn)  # (frame, anchor, star, 2), NaN padded
        lo, hi = (np.array([self.boxes[p][j] for p in pos])[:, None, None, :] for j in (0, 1))
        x, y = xy[..., 0], xy[..., 1]
        on = (x >= lo[..., 0]) & (x <= hi[..., 0]) & (y >= lo[..., 1]) & (y <= hi[..., 1])
        n_on = on.sum(axis=2)  # NaN padding is off the sensor
        # _anchor_order's sort: the most stars on the sensor first, then the nearer in time (stable)
        first = np.lexsort((np.abs(dt), -n_on), axis=1)[:, 0]
        self._pred_arrays = ([r.ids[i] for r, i in zip(anchors, src)], src_xy, xy, turn.tolist(), psi.tolist(),
                             dt.tolist(), n_on.tolist())
        self._pred_row = dict(zip(pos, range(len(pos))))
        self._first_anchor = {p: self.anchors[a] for p, a in zip(pos, first.tolist())}
        # the frames' detections laid out once: the refinement of the same frames reuses them
        self._pred_dets = (pos, FrameDetections([self.levels[p] for p in pos]))
        direct = common_stars_direct_many(xy[np.arange(len(pos)), first], self._pred_dets[1],
                                          [self.boxes[p] for p in pos], common_radius_px=self.config.common_radius_px,
                                          min_common=self.config.min_common, refit=True)
        self._direct.update({(p, self._first_anchor[p]): d for p, d in zip(pos, direct)})

    def predict(self, frame: FrameInput, anchor: int, turn_deg: float | None = None) -> _Prediction:
        """The anchor's identified stars predicted into ``frame`` (seed eqs. 20-24)."""
        key = (frame.position, anchor)
        if turn_deg is None and key in self._predictions:
            return self._predictions[key]
        if turn_deg is None and frame.position in self._pred_row:  # from _predict_all's arrays
            k, a = self._pred_row[frame.position], self.anchors.index(anchor)
            ids, src_xy, xy, turn, psi, dt, n_on = self._pred_arrays  # (the scalars as nested lists)
            self._predictions[key] = pred = _Prediction(anchor, src_xy[a], ids[a], xy[k, a, :len(ids[a])],
                                                        turn[k][a], psi[a], dt[k][a], n_on[k][a])
            return pred
        ares = self.results[anchor]
        src = np.nonzero(ares.ids)[0]
        src_xy = ares.level_xy_px[src]
        psi = psi_from_matrix(ares.solution.transform.matrix, self.model.parity)
        dt = self.times_s[frame.position] - self.times_s[anchor]
        turn = frame.rotation_deg - self.by_pos[anchor].rotation_deg if turn_deg is None else turn_deg
        xy = self.model.predict(src_xy, psi, dt, turn)
        lo, hi = self.boxes[frame.position]
        n_on = int(np.all((xy >= lo) & (xy <= hi), axis=1).sum())
        return _Prediction(anchor, src_xy, ares.ids[src], xy, turn, psi, dt, n_on)

    def _anchor_order(self, frame: FrameInput) -> list[_Prediction]:
        """The anchors' predictions, the one with the most stars predicted onto the sensor first.

        The overlap, not the turn, decides: on a rectangular sensor a turn of 180 deg keeps the
        whole field while 90 deg keeps a square of the short side. Ties: the nearer in time.
        """
        preds = [self.predict(frame, a) for a in self.anchors]
        return sorted(preds, key=lambda p: (-p.n_on_sensor, abs(p.dt_s)))

    def _match(self, frame: FrameInput, stats: dict):
        """The common stars: ``(prediction, (pred_index, det_index))`` from the best anchor that fits,
        or ``(None, failure)`` with the first anchor's reason."""
        det = self.levels[frame.position]
        box = self.boxes[frame.position]
        first_failure = None
        for pred in self._anchor_order(frame):
            found = self._direct.get((frame.position, pred.anchor)) or match_common_stars(
                pred.xy, det, self.shape, box=box, **_match_options(self.config))
            if not found and abs(np.sin(np.deg2rad(pred.turn_deg))) > REVERSE_SENSE_MIN_SIN:
                # a star list whose pixel axes turn the other way (another lab's convention, or a
                # rotation sign flipped in the manifest): try the opposite sense and say so
                reverse = self.predict(frame, pred.anchor, -pred.turn_deg)
                again = match_common_stars(reverse.xy, det, self.shape, box=box, **_match_options(self.config))
                if again:
                    found, pred = again, reverse
                    stats["note"] = ("the image turned against the manifest's rotation sense (conventions.md); "
                                     "predicted with the sense reversed")
            if found:
                return pred, found
            if first_failure is None:
                first_failure = f"the common-star prediction from frame {pred.anchor} did not fit: {found.reason}"
        return None, first_failure

    def by_common_stars(self, frame: FrameInput) -> FrameResult:
        """Common stars from an anchor, then the new stars by eq. 7; falls back to :meth:`independent`."""
        start = self._common_start(frame)
        if isinstance(start, FrameResult):
            return start
        sol = refine_solution(start[5], self.levels[frame.position], start[4], self.shape, self.config.identify,
                              RefineOptions(n_trials=1, recenter=False, box=self.boxes[frame.position],
                                            det_err_px=frame.xy_err_px),
                              stats=IdentifyStats(), det_flux=frame.flux)
        return self._common_finish(frame, start, sol)

    def _common_start(self, frame: FrameInput):
        """The common stars and the frame transform refitted from them: ``(prediction, pred_index, det_index,
        stats, field, transform)``, or the :meth:`independent` result the frame falls back to."""
        stats = {"triangles_built": 0, "triangle_comparisons": 0, "hypotheses": 0}
        pred, found = self._match(frame, stats)
        if pred is None:
            return self.independent(frame, "independent", found)
        pi, di = found
        det = self.levels[frame.position]
        fld = self.field_of(frame.position, narrow=True)
        # the frame transform refitted from the common stars' catalog places, then eq. 7 for all field stars
        fidx = fld.index_of_id(pred.src_ids[pi])
        ok = fidx >= 0
        if ok.sum() < self.config.min_common:
            return self.independent(frame, "independent",
                                    f"only {int(ok.sum())} common stars are in the frame's catalog field")
        start = fit_affine(fld.XY[fidx[ok]], det[di[ok]])
        if not start:
            return self.independent(frame, "independent", f"common stars: {start.reason}")
        return pred, pi, di, stats, fld, start

    def _common_finish(self, frame: FrameInput, start, sol) -> FrameResult:
        """The frame's result from its refined solution (:func:`_common_results`), or the fallback."""
        if not sol:
            return self.independent(frame, "independent", f"common stars did not verify: {sol.reason}")
        return _common_results([frame], [self.levels[frame.position]], [sol], [start[:4]])[0]


def _global_rows(parts: list, first: np.ndarray) -> np.ndarray:
    """Indices local to each frame (``parts``) made indices into the frames' arrays concatenated
    (frame ``k``'s first row at ``first[k]``)."""
    return np.concatenate(parts).astype(np.intp, copy=False) + first.repeat([len(p) for p in parts])


def _solutions_per_detection(sols: list, n_det: list):
    """What :func:`_result_from_solution` fills per detection, for many frames at once over their
    detections concatenated: ``(rows, residual, ids, methods, residual_px, outlier_ids,
    outlier_residual_px)``, ``rows`` the matched detections and ``residual`` (n, 2) their residuals."""
    n_det = np.asarray(n_det)
    first = n_det.cumsum() - n_det
    total = int(n_det.sum())
    n_fld = np.array([len(s.field) for s in sols])
    f_ids = np.concatenate([s.field.ids for s in sols])
    # each frame's first detection and first field star, repeated for its matches and its outliers
    starts = np.array([first, n_fld.cumsum() - n_fld])  # (np.array of two rows: np.stack's array, cheaper)
    at = starts.repeat([len(s.det_index) for s in sols], axis=1)
    at_out = starts.repeat([len(s.outlier_det_index) for s in sols], axis=1)
    rows = np.concatenate([s.det_index for s in sols]) + at[0]
    res = np.concatenate([s.residual_px for s in sols]).reshape(-1, 2)
    ids = np.zeros(total, np.int64)
    ids[rows] = f_ids.take(np.concatenate([s.field_index for s in sols]) + at[1])
    methods = _filled(total, "", object)
    methods[rows] = "new"
    resid, out_resid = _filled(total, np.nan), _filled(total, np.nan)
    resid[rows] = np.hypot(res[:, 0], res[:, 1])
    out_rows = np.concatenate([s.outlier_det_index for s in sols]).astype(np.intp) + at_out[0]
    out_res = np.concatenate([s.outlier_residual_px for s in sols]).reshape(-1, 2)
    out_ids = np.zeros(total, np.int64)
    out_ids[out_rows] = f_ids.take(np.concatenate([s.outlier_field_index for s in sols]).astype(np.intp) + at_out[1])
    out_resid[out_rows] = np.hypot(out_res[:, 0], out_res[:, 1])
    return rows, res, ids, methods, resid, out_ids, out_resid


def _common_results(frames: list, dets: list, sols: list, starts: list) -> list[FrameResult]:
    """The frames' results (verified ``sols``; ``starts`` their ``(prediction, pred_index, det_index,
    stats)``): a common star keeps its id only where eq. 7 with the refitted transform agrees.

    :func:`_result_from_solution` and the common stars of every frame at once, over the frames'
    detections concatenated; each frame's arrays are then its slice.
    """
    n_det = np.array([len(d) for d in dets])
    first = n_det.cumsum() - n_det
    rows, res, ids, methods, resid, out_ids, out_resid = _solutions_per_detection(sols, n_det)
    preds, pis = [s[0] for s in starts], [s[1] for s in starts]
    c_rows = _global_rows([s[2] for s in starts], first)
    n_src = np.array([len(p.src_ids) for p in preds])
    c_src = _global_rows(pis, n_src.cumsum() - n_src)  # the common stars among the predictions concatenated
    agree = ids.take(c_rows) == np.concatenate([p.src_ids for p in preds]).take(c_src)
    c_rows, c_src = c_rows.compress(agree), c_src.compress(agree)
    c_frame = np.arange(len(frames)).repeat([len(pi) for pi in pis]).compress(agree)
    # rows taken by ``take`` (on numpy 2.4 several times cheaper than fancy indexing of 2-D arrays)
    src_xy = np.concatenate([p.src_xy for p in preds]).reshape(-1, 2).take(c_src, axis=0)
    pred_xy = np.concatenate([p.xy for p in preds]).reshape(-1, 2).take(c_src, axis=0)
    methods[c_rows] = "common"
    row = _filled(len(ids), -1, np.intp)
    row[rows] = np.arange(len(rows))
    common_resid = res.take(row.take(c_rows), axis=0)  # measured minus the refitted frame transform
    raw_resid = np.concatenate(dets).reshape(-1, 2).take(c_rows, axis=0) - pred_xy  # minus the reduction model
    c_local = c_rows - first.take(c_frame)
    n_c = np.bincount(c_frame, minlength=len(frames))
    c_end, d_end, n_c_k, n_det_k = n_c.cumsum().tolist(), n_det.cumsum().tolist(), n_c.tolist(), n_det.tolist()
    worst, rms = _per_frame_max_rms([common_resid, raw_resid], c_frame, n_c)
    # FrameSolution.focal_length_px of every frame: sqrt |det| of the transform times the field's focal length
    (a1, b1), (a2, b2) = np.array([s.transform.matrix for s in sols]).transpose(1, 2, 0)
    focal = (np.sqrt(np.abs(a1 * b2 - b1 * a2)) * np.array([s.field.focal_length_px for s in sols])).tolist()
    out = []
    for k, (frame, sol, (pred, _pi, _di, stats)) in enumerate(zip(frames, sols, starts)):
        a, b = d_end[k] - n_det_k[k], d_end[k]
        c, d = c_end[k] - n_c_k[k], c_end[k]
        st = {**stats, "n_outlier_stars": int(len(sol.outlier_det_index)),
              "focal_length_px": focal[k], "sigma_px": float(sol.sigma_px),
              "match_radius_px": float(sol.match_radius_px), "anchor": pred.anchor, "n_common": d - c,
              "n_new": int(len(sol.det_index) - (d - c)),  # the common stars are identified stars of the frame
              "common_residual_max_px": worst[0][k], "common_residual_rms_px": rms[0][k],
              "prediction_max_px": worst[1][k], "prediction_rms_px": rms[1][k]}
        out.append(FrameResult(frame.position, "identified", None, ids[a:b], methods[a:b], resid[a:b], dets[k], sol,
                               st, anchor=pred.anchor, common_residual_px=common_resid[c:d],
                               common_det_index=c_local[c:d], common_anchor_xy_px=src_xy[c:d],
                               common_predicted_xy_px=pred_xy[c:d], outlier_ids=out_ids[a:b],
                               outlier_residual_px=out_resid[a:b]))
    return out


def _per_frame_max_rms(residuals: list, frame_of: np.ndarray, n_per_frame: np.ndarray) -> tuple[list, list]:
    """Per frame, the largest ``|dx|, |dy|`` (0 for none) and :func:`dzc.identification.rms_px` (NaN for
    none) of each of ``residuals`` ((n, 2) arrays whose rows belong to frames ``frame_of``, in frame order):
    lists of Python floats."""
    K = len(n_per_frame)
    some = n_per_frame > 0
    start = (n_per_frame.cumsum() - n_per_frame)[some]
    worst, rms = [], []
    for r in residuals:
        x, y = r[:, 0], r[:, 1]
        top = np.zeros(K)
        if len(r):
            top[some] = np.maximum.reduceat(np.maximum(np.abs(x), np.abs(y)), start)
        ss = np.bincount(frame_of, weights=x * x + y * y, minlength=K)
        worst.append(top.tolist())
        rms.append(np.where(some, residual_rms(ss, n_per_frame), np.nan).tolist())
    return worst, rms


def _rows_in_fields(fields: list, ids: np.ndarray, frame_of: np.ndarray) -> np.ndarray:
    """Where each of ``ids`` is in the catalog field of its frame (``fields[frame_of]``), as an index into
    the fields' stars concatenated; -1 where absent. :meth:`FieldStars.index_of_id` of every frame in one
    lookup: a (frame, id) pair is one sortable integer key, the frame times the ids' span plus the id
    (no ranking of the ids first: one sort fewer)."""
    f_ids = np.concatenate([f.ids for f in fields])
    if len(f_ids) == 0 or len(ids) == 0:
        return np.full(len(ids), -1, dtype=np.intp)
    lo = min(int(f_ids.min()), int(ids.min()))
    width = max(int(f_ids.max()), int(ids.max())) - lo + 1
    if width * len(fields) >= 2**62:  # ids too far apart for one int64 key: each frame's own lookup
        first = np.cumsum([0] + [len(f) for f in fields[:-1]])
        rows = np.full(len(ids), -1, dtype=np.intp)
        for k in np.unique(frame_of).tolist():
            at = np.flatnonzero(frame_of == k)
            r = fields[k].index_of_id(ids[at])
            rows[at] = np.where(r >= 0, r + first[k], -1)
        return rows
    f_key = (np.arange(len(fields)) * width).repeat([len(f) for f in fields]) + (f_ids - lo)
    order = f_key.argsort(kind="stable")
    return rows_of_ids(order, f_key.take(order), frame_of * width + (ids - lo))


def _common_star_fits(fields: list, dets: list, ids: list, det_index: list) -> tuple[list, list]:
    """The common stars of many frames (catalog ``ids`` found at detections ``det_index``) in their catalog
    fields, and per frame the affine fit of their catalog places to their detections, all in one batch:
    ``(n_in_field, fits)``, a fit None where :func:`fit_affine_many` finds it degenerate."""
    K = len(fields)
    n_q = [len(i) for i in ids]
    frame_of = np.arange(K).repeat(n_q)
    rows = _rows_in_fields(fields, np.concatenate(ids), frame_of)
    ok = rows >= 0
    k = frame_of.compress(ok)
    n_in = np.bincount(k, minlength=K)
    det_start = np.cumsum([0] + [len(d) for d in dets[:-1]])
    det_rows = (np.concatenate(det_index) + det_start.repeat(n_q)).compress(ok)
    rows = rows.compress(ok)
    S = max(int(n_in.max()), 1)
    at = k * S + np.arange(len(k)) - (n_in.cumsum() - n_in).repeat(n_in)  # each frame's pairs in their order
    XY, xy, mask = np.zeros((K, S, 2)), np.zeros((K, S, 2)), np.zeros((K, S), bool)
    # rows read by ``take`` and written coordinate by coordinate through flat views: 2-D fancy indexing
    # costs ~10x more on numpy 2.4
    src, dst = np.concatenate([f.XY for f in fields]).take(rows, axis=0), np.concatenate(dets).take(det_rows, axis=0)
    flat_XY, flat_xy, at2 = XY.reshape(-1), xy.reshape(-1), 2 * at
    flat_XY[at2], flat_XY[at2 + 1], flat_xy[at2], flat_xy[at2 + 1] = src[:, 0], src[:, 1], dst[:, 0], dst[:, 1]
    mask.reshape(-1)[at] = True
    return n_in.tolist(), fit_affine_many(XY, xy, mask)


def _elapsed_s(instants: dict) -> dict:
    """SI seconds of each frame since the first (one vectorised UTC -> TAI, leap seconds honoured)."""
    if not instants:
        return {}
    keys = list(instants)
    tai1, tai2 = erfa.utctai(np.array([instants[k].utc1 for k in keys]), np.array([instants[k].utc2 for k in keys]))
    sec = ((tai1 - tai1[0]) + (tai2 - tai2[0])) * 86400.0
    return dict(zip(keys, sec.tolist()))


def _stats_dict(st: IdentifyStats) -> dict:
    return {"triangles_built": st.triangles_built, "triangle_comparisons": st.triangle_comparisons,
            "hypotheses": st.hypotheses}


def _reduction_model(anchors, results, by_pos, camera, site, config, times_s) -> ReductionModel:
    sols = [results[a].solution for a in anchors]
    f_fit = float(np.mean([s.transform.scale for s in sols])) * camera.focal_length_px
    parity = sols[0].transform.parity
    z = None
    if len(sols) == 2:
        z = rotation_pixel_from_anchors(sols[0].transform, sols[0].field.center_enu, sols[1].transform,
                                        sols[1].field.center_enu, camera.focal_length_px)
    if z is None:
        z = camera.principal_px
    lat = site.lat_rad
    if not config.trust_site_latitude and len(anchors) == 2:
        from .reduction import estimate_latitude

        a, b = anchors
        ra, rb = results[a], results[b]
        common, ia, ib = np.intersect1d(ra.ids[ra.ids != 0], rb.ids[rb.ids != 0], return_indices=True)
        if len(common) >= 3:
            xa = ra.level_xy_px[np.nonzero(ra.ids)[0][ia]]
            xb = rb.level_xy_px[np.nonzero(rb.ids)[0][ib]]
            m0 = ReductionModel(f_fit, z, lat, parity)
            lat = estimate_latitude(xa, xb, m0, psi_from_matrix(ra.solution.transform.matrix, parity),
                                    times_s[b] - times_s[a],
                                    by_pos[b].rotation_deg - by_pos[a].rotation_deg, lat)
    return ReductionModel(f_fit, np.asarray(z, float), lat, parity)


def _match_options(config: CycleConfig) -> dict:
    return {"common_radius_px": config.common_radius_px, "coarse_radius_px": config.coarse_radius_px,
            "min_common": config.min_common}
