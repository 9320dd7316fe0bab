"""The pipeline of one positioning cycle: tilt correction, anchors, common stars, new stars.

Pure: takes star lists already read (``CycleInput``) and returns a
``CycleResult``; files, clocks for the user and printing live in ``io``/``cli``.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field, replace

import erfa
import numpy as np

from .astrometry import Corrections, Site, instant_from_iso
from .camera import CameraModel, inclinometer_to_tilt, level_pixels_many, undistort_pixels
from .catalog import Catalog, load_catalog
from .identification import (
    FrameSolution,
    IdentifyConfig,
    IdentifyStats,
    RefineOptions,
    fit_affine,
    identify_frame,
    refine_solution,
    rms_px,
)
from .identification.batch import refine_many
from .identification.field import sky_patch
from .identification.solve import detection_box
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
    return FrameResult(frame.position, "failed", reason, np.zeros(n, np.int64), np.full(n, "", dtype=object),
                       np.full(n, np.nan), level_xy, None, stats or {})


def _result_from_solution(frame, level_xy, sol: FrameSolution, method: str, stats: dict) -> FrameResult:
    n = len(frame.xy_px)
    ids = np.zeros(n, np.int64)
    methods = np.full(n, "", dtype=object)
    resid = np.full(n, np.nan)
    ids[sol.det_index] = sol.ids
    methods[sol.det_index] = method
    resid[sol.det_index] = np.hypot(*sol.residual_px.T)
    # stars that match their catalog star unambiguously but sit far off the fit: reported, not used
    out_ids = np.zeros(n, np.int64)
    out_res = np.full(n, np.nan)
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


def _totals(ordered: list[FrameResult], identify_ms: float) -> dict:
    return {
        "identify_ms": identify_ms,
        "triangles_built": int(sum(r.stats.get("triangles_built", 0) for r in ordered)),
        "triangle_comparisons": int(sum(r.stats.get("triangle_comparisons", 0) for r in ordered)),
        "n_common": int(sum(r.stats.get("n_common", 0) for r in ordered)),
        "n_new": int(sum(r.stats.get("n_new", 0) for r in ordered)),
        "n_identified_stars": int(sum(int((r.ids != 0).sum()) for r in ordered)),
        "n_frames_identified": int(sum(r.status == "identified" for r in ordered)),
        "n_frames": len(ordered),
        "n_fallbacks": int(sum("fallback_reason" in r.stats for r in ordered)),
        # the cycle's fitted focal length: the median of its identified frames' (NaN: none)
        "focal_length_px": float(np.median(focal)) if (focal := [r.stats["focal_length_px"] for r in ordered
                                                                 if "focal_length_px" in r.stats]) else float("nan"),
    }


@dataclass(frozen=True)
class _Prediction:
    """An anchor's identified stars predicted into a frame (level pixels) by the reduction model."""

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
        self.levels = dict(zip([f.position for f in self.frames], level_pixels_many(  # lens distortion first
            [undistort_pixels(f.xy_px, camera.distortion, camera.focal_length_px, camera.principal_px)
             for f in self.frames], [frame_tilt(f, camera) for f in self.frames], camera.focal_length_px,
            camera.principal_px)))
        # the area each frame's detections cover, computed once (every prediction and refit uses it)
        self.boxes = {pos: detection_box(xy, self.shape) for pos, xy in self.levels.items()}
        self.times_s = _elapsed_s(self.instants)
        self.narrow_rad = camera.half_diagonal_rad + np.deg2rad(NARROW_FIELD_MARGIN_DEG)
        self._fields: dict = {}
        self.results: dict[int, FrameResult] = {f.position: _empty_result(f, self.levels[f.position], f.failure)
                                                for f in self.frames if f.failure is not None}
        self.frame_ms: dict[int, float] = {}
        self.anchors: list[int] = []
        self.anchors_chosen = False
        self.model: ReductionModel | None = None
        self._predictions: dict = {}  # (frame, anchor) -> _Prediction, from _predict_all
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
        fields = self.patch.fields([self.instants[p] for p in todo], self.camera, self._field_radius(narrow))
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
        """:meth:`by_common_stars` of every frame of ``frames``, their refinements in one batch
        (:func:`dzc.identification.batch.refine_many`); each frame's ``frame_ms`` gets its own steps and
        an equal share of the batch."""
        starts, ms = {}, {}
        for f in frames:
            self.frame_ms.pop(f.position, None)
            t0 = time.perf_counter()
            start = self._common_start(f)
            if isinstance(start, FrameResult):
                self.results[f.position] = start
            else:
                starts[f.position] = start
            ms[f.position] = (time.perf_counter() - t0) * 1000
        t0 = time.perf_counter()
        todo = [self.by_pos[p] for p in starts]
        sols = refine_many([starts[f.position][5] for f in todo], [self.levels[f.position] for f in todo],
                           [starts[f.position][4] for f in todo], self.shape, self.config.identify,
                           [self.boxes[f.position] for f in todo], [f.flux for f in todo],
                           [f.xy_err_px for f in todo])
        share = (time.perf_counter() - t0) * 1000 / max(len(todo), 1)
        for f, sol in zip(todo, sols):
            t0 = time.perf_counter()
            self.results[f.position] = self._common_finish(f, starts[f.position], sol)
            ms[f.position] += share + (time.perf_counter() - t0) * 1000
        for f in frames:
            self.frame_ms.setdefault(f.position, ms[f.position])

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
        (:meth:`dzc.reduction.ReductionModel.predict_many`), kept for :meth:`predict`."""
        self._predictions = {}
        if not frames:
            return
        pos = [f.position for f in frames]
        lo = np.array([self.boxes[p][0] for p in pos])[:, None, :]
        hi = np.array([self.boxes[p][1] for p in pos])[:, None, :]
        xys = {}
        for a in self.anchors:
            ares = self.results[a]
            src = np.nonzero(ares.ids)[0]
            src_xy, src_ids = ares.level_xy_px[src], ares.ids[src]
            psi = psi_from_matrix(ares.solution.transform.matrix, self.model.parity)
            dt = [self.times_s[p] - self.times_s[a] for p in pos]
            turn = [f.rotation_deg - self.by_pos[a].rotation_deg for f in frames]
            xy = self.model.predict_many(src_xy, psi, np.array(dt), np.array(turn))
            n_on = np.all((xy >= lo) & (xy <= hi), axis=2).sum(axis=1).tolist()
            xys[a] = xy
            for k, p in enumerate(pos):
                self._predictions[(p, a)] = _Prediction(a, src_xy, src_ids, xy[k], turn[k], psi, dt[k], n_on[k])
        # the batched common-star test, for each frame with the anchor it tries first (:meth:`_anchor_order`);
        # a frame whose first anchor fails tries the next one by one (:func:`match_common_stars`)
        first = [self._anchor_order_of(p)[0] for p in pos]
        for a in self.anchors:
            ks = [k for k, b in enumerate(first) if b == a]
            if ks:
                direct = common_stars_direct_many(xys[a][ks], [self.levels[pos[k]] for k in ks],
                                                  [self.boxes[pos[k]] for k in ks],
                                                  common_radius_px=self.config.common_radius_px,
                                                  min_common=self.config.min_common, refit=True)
                self._direct.update({(pos[k], a): d for k, d in zip(ks, direct)})

    def _anchor_order_of(self, pos: int) -> list[int]:
        """The anchors in the order :meth:`_anchor_order` tries them for the frame at ``pos`` (predicted)."""
        return sorted(self.anchors, key=lambda a: (-self._predictions[(pos, a)].n_on_sensor,
                                                   abs(self._predictions[(pos, a)].dt_s)))

    def predict(self, frame: FrameInput, anchor: int, turn_deg: float | None = None) -> _Prediction:
        """The anchor's identified stars predicted into ``frame`` (seed eqs. 20-24)."""
        if turn_deg is None and (frame.position, anchor) in self._predictions:
            return self._predictions[(frame.position, anchor)]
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
        """The frame's result from its refined solution (:func:`_common_result`), or the fallback."""
        if not sol:
            return self.independent(frame, "independent", f"common stars did not verify: {sol.reason}")
        pred, pi, di, stats = start[:4]
        return _common_result(frame, self.levels[frame.position], sol, pred, pi, di, stats)


def _common_result(frame, det, sol, pred: _Prediction, pi, di, stats: dict) -> FrameResult:
    """The frame's result: a common star keeps its id only where eq. 7 with the refitted transform agrees."""
    res = _result_from_solution(frame, det, sol, "new", stats)
    agree = res.ids[di] == pred.src_ids[pi]
    pi, di = pi[agree], di[agree]
    res.methods[di] = "common"
    row = np.full(len(det), -1)
    row[sol.det_index] = np.arange(len(sol.det_index))
    common_resid = sol.residual_px[row[di]]  # measured minus the refitted frame transform
    raw_resid = det[di] - pred.xy[pi]  # measured minus the reduction model
    res.anchor = pred.anchor
    res.common_residual_px = common_resid
    res.common_det_index = di
    res.common_anchor_xy_px = pred.src_xy[pi]
    res.common_predicted_xy_px = pred.xy[pi]
    res.stats.update({
        "anchor": pred.anchor,
        "n_common": int(len(di)),
        "n_new": int(len(sol.det_index) - len(di)),  # the common stars are identified stars of the frame
        "common_residual_max_px": float(np.abs(common_resid).max()) if len(di) else 0.0,
        "common_residual_rms_px": rms_px(common_resid),
        "prediction_max_px": float(np.abs(raw_resid).max()) if len(di) else 0.0,
        "prediction_rms_px": rms_px(raw_resid),
    })
    return res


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
