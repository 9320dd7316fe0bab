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
from .camera import CameraModel, inclinometer_to_tilt, level_pixels_many
from .catalog import Catalog, load_catalog
from .identification import (
    FrameSolution,
    IdentifyConfig,
    IdentifyStats,
    fit_affine,
    identify_frame,
    refine_solution,
)
from .identification.field import sky_patch
from .identification.solve import detection_box
from .reduction import ReductionModel, match_common_stars, psi_from_matrix, rotation_pixel_from_anchors
from .units import EARTH_ROTATION_RAD_S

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


@dataclass
class CycleResult:
    mode: str
    frames: list[FrameResult]
    anchors: tuple[int, ...]
    anchors_chosen: bool
    stats: dict
    model: ReductionModel | None = None


def _tilt(frame: FrameInput, camera: CameraModel) -> tuple[float, float]:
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
    stats = {**stats, "n_outlier_stars": int(len(sol.outlier_det_index))}
    return FrameResult(frame.position, "identified", None, ids, methods, resid, level_xy, sol, stats,
                       outlier_ids=out_ids, outlier_residual_px=out_res)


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
    # the second anchor: as many stars as possible, far in rotation (the rotation pixel needs it)
    def score(f):
        d = abs((f.rotation_deg - first.rotation_deg + 180) % 360 - 180)
        return len(f.xy_px) * (0.5 + 0.5 * np.sin(np.deg2rad(d / 2)))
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
    camera = cycle.camera
    shape = (camera.width_px, camera.height_px)
    frames = _fail_far_off_times(list(cycle.frames), config.max_frame_time_offset_s)
    usable = [f for f in frames if f.failure is None]
    instants = {f.position: instant_from_iso(f.time_utc) for f in usable}
    patch = sky_patch(catalog, camera, list(instants.values()), cycle.site,
                      prior_error_rad=np.deg2rad(config.prior_error_deg), mag_limit=cycle.mag_limit,
                      corrections=config.corrections) if usable else None

    levels = dict(zip([f.position for f in frames], level_pixels_many(
        [f.xy_px for f in frames], [_tilt(f, camera) for f in frames], camera.focal_length_px, camera.principal_px)))
    times_s = _elapsed_s(instants)
    fields = {}
    # a frame predicted from an anchor has a known pointing (within the ~100 px the
    # rotation-axis pixel may be off): its field needs only a small margin
    narrow_rad = camera.half_diagonal_rad + np.deg2rad(0.2)

    def field_of(pos, narrow=False):
        key = (pos, narrow)
        if key not in fields:
            fields[key] = patch.field(instants[pos], camera, narrow_rad if narrow else None)
        return fields[key]

    results: dict[int, FrameResult] = {}
    frame_ms: dict[int, float] = {}

    def independent(frame: FrameInput, method: str, why: str | None = None) -> FrameResult:
        t0 = time.perf_counter()
        sol = identify_frame(levels[frame.position], field_of(frame.position), shape, config.identify, frame.flux)
        st = _stats_dict(sol.stats)
        if why:
            st["fallback_reason"] = why
        if sol:
            res = _result_from_solution(frame, levels[frame.position], sol, method, st)
        else:
            res = _empty_result(frame, levels[frame.position], sol.reason, st)
        frame_ms[frame.position] = (time.perf_counter() - t0) * 1000
        return res

    for f in frames:
        if f.failure is not None:
            results[f.position] = _empty_result(f, levels[f.position], f.failure)

    anchors: list[int] = []
    anchors_chosen = False
    model = None
    if mode == "independent":
        for f in usable:
            results[f.position] = independent(f, "independent")
    else:
        candidates, anchors_chosen = _choose_anchors(usable, cycle.anchors)
        by_pos = {f.position: f for f in usable}
        # identify anchors on their own; a failed anchor is replaced by the next best frame
        tried = set()
        queue = list(candidates)
        # the requested anchors are honoured as given (one is enough: the common stars measure the
        # turn and shift a wrong rotation axis makes); others are tried only when none of them works
        wanted = len(candidates) if cycle.anchors and candidates else 2
        while len(anchors) < wanted and (queue or len(tried) < len(usable)):
            if not queue:
                if cycle.anchors and anchors:
                    break
                rest = sorted((f for f in usable if f.position not in tried), key=lambda f: -len(f.xy_px))
                if not rest:
                    break
                queue.append(rest[0].position)
                anchors_chosen = True
            pos = queue.pop(0)
            if pos in tried:
                continue
            tried.add(pos)
            res = independent(by_pos[pos], "anchor")
            results[pos] = res
            if res.status == "identified":
                anchors.append(pos)
        if anchors:
            model = _reduction_model(anchors, results, by_pos, camera, cycle.site, config, times_s)
            for f in usable:
                if f.position in anchors:
                    continue
                if f.position in results and f.position not in tried:
                    continue
                # frames never tried, and frames that failed as anchor candidates: the
                # common stars need fewer detections than identification on its own
                frame_ms.pop(f.position, None)
                t0 = time.perf_counter()
                results[f.position] = _solve_by_common_stars(
                    f, anchors, results, by_pos, levels, field_of(f.position, narrow=True), model, shape, config,
                    independent,
                    times_s)
                frame_ms.setdefault(f.position, (time.perf_counter() - t0) * 1000)
        else:
            for f in usable:
                if f.position not in results:
                    results[f.position] = independent(f, "independent", "no anchor frame could be identified")

    ordered = [results[f.position] for f in frames]
    for r in ordered:
        r.stats.setdefault("identify_ms", frame_ms.get(r.position, 0.0))
    totals = {
        "identify_ms": (time.perf_counter() - t_start) * 1000,
        "triangles_built": int(sum(r.stats.get("triangles_built", 0) for r in ordered)),
        "triangle_comparisons": int(sum(r.stats.get("triangle_comparisons", 0) for r in ordered)),
        "n_common": int(sum(r.stats.get("n_common", 0) for r in ordered)),
        "n_new": int(sum(r.stats.get("n_new", 0) for r in ordered)),
        "n_identified_stars": int(sum(int((r.ids != 0).sum()) for r in ordered)),
        "n_frames_identified": int(sum(r.status == "identified" for r in ordered)),
        "n_frames": len(ordered),
        "n_fallbacks": int(sum("fallback_reason" in r.stats for r in ordered)),
    }
    return CycleResult(mode, ordered, tuple(anchors), anchors_chosen, totals, model)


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


def _solve_by_common_stars(frame, anchors, results, by_pos, levels, fld, model, shape, config, independent, times_s):
    """Common stars from the nearest anchor, then the new stars by eq. 7; fall back to independent."""
    anchor = min(anchors, key=lambda a: _anchor_cost(frame, by_pos[a], model, times_s))
    ares = results[anchor]
    asol = ares.solution
    src = np.nonzero(ares.ids)[0]
    src_xy = ares.level_xy_px[src]
    src_ids = ares.ids[src]
    psi = psi_from_matrix(asol.transform.matrix, model.parity)
    dt = times_s[frame.position] - times_s[anchor]
    drot = frame.rotation_deg - by_pos[anchor].rotation_deg
    pred = model.predict(src_xy, psi, dt, drot)
    det = levels[frame.position]
    stats = {"triangles_built": 0, "triangle_comparisons": 0, "hypotheses": 0}
    box = detection_box(det, shape)
    found = match_common_stars(pred, det, shape, box=box, **_match_options(config))
    if not found and abs(np.sin(np.deg2rad(drot))) > 0.05:
        # a star list whose pixel axes turn the other way (another lab's convention, or a
        # rotation sign flipped in the manifest): try the opposite sense and say so
        reversed_pred = model.predict(src_xy, psi, dt, -drot)
        again = match_common_stars(reversed_pred, det, shape, box=box, **_match_options(config))
        if again:
            found, pred = again, reversed_pred
            stats["note"] = ("the image turned against the manifest's rotation sense (conventions.md); "
                             "predicted with the sense reversed")
    if not found:
        return independent(frame, "independent", f"the common-star prediction from frame {anchor} did not fit: {found.reason}")
    pi, di = found
    # the frame transform refitted from the common stars' catalog places, then eq. 7 for all field stars
    order = np.argsort(fld.ids)
    pos = np.clip(np.searchsorted(fld.ids[order], src_ids[pi]), 0, max(0, len(order) - 1))
    found_in_field = fld.ids[order][pos] == src_ids[pi] if len(order) else np.zeros(len(pi), bool)
    fidx = np.where(found_in_field, order[pos] if len(order) else -1, -1)
    ok = fidx >= 0
    if ok.sum() < config.min_common:
        return independent(frame, "independent", f"only {int(ok.sum())} common stars are in the frame's catalog field")
    start = fit_affine(fld.XY[fidx[ok]], det[di[ok]])
    if not start:
        return independent(frame, "independent", f"common stars: {start.reason}")
    st = IdentifyStats()
    sol = refine_solution(start, det, fld, shape, config.identify, n_trials=1, stats=st,
                          recenter=False, det_flux=frame.flux, box=box)
    if not sol:
        return independent(frame, "independent", f"common stars did not verify: {sol.reason}")
    res = _result_from_solution(frame, det, sol, "new", stats)
    # a common star keeps its id only where eq. 7 with the refitted transform agrees
    agree = res.ids[di] == src_ids[pi]
    pi, di = pi[agree], di[agree]
    res.methods[di] = "common"
    row = np.full(len(det), -1)
    row[sol.det_index] = np.arange(len(sol.det_index))
    common_resid = sol.residual_px[row[di]]  # measured minus the refitted frame transform
    raw_resid = det[di] - pred[pi]  # measured minus the reduction model
    res.anchor = anchor
    res.common_residual_px = common_resid
    res.common_det_index = di
    res.common_anchor_xy_px = src_xy[pi]
    res.common_predicted_xy_px = pred[pi]
    n = max(1, len(di))
    res.stats.update({
        "anchor": anchor,
        "n_common": int(len(di)),
        "n_new": int((res.methods == "new").sum()),
        "common_residual_max_px": float(np.abs(common_resid).max()) if len(di) else 0.0,
        "common_residual_rms_px": float(np.sqrt(np.einsum("ij,ij->", common_resid, common_resid) / n)),
        "prediction_max_px": float(np.abs(raw_resid).max()) if len(di) else 0.0,
        "prediction_rms_px": float(np.sqrt(np.einsum("ij,ij->", raw_resid, raw_resid) / n)),
    })
    return res


def _anchor_cost(frame, anchor_frame, model, times_s) -> float:
    """Expected mean displacement (px) between a frame and an anchor: Earth rotation plus the turn."""
    dt = abs(times_s[frame.position] - times_s[anchor_frame.position])
    drot = abs((frame.rotation_deg - anchor_frame.rotation_deg + 180) % 360 - 180)
    shift_px = EARTH_ROTATION_RAD_S * dt * abs(np.cos(model.lat_rad)) * model.focal_length_px
    return shift_px + np.deg2rad(drot) * 1500.0


def _match_options(config: CycleConfig) -> dict:
    return {"common_radius_px": config.common_radius_px, "coarse_radius_px": config.coarse_radius_px,
            "min_common": config.min_common}
