"""Star reduction model (seed eqs. 15-24): predict identified stars from one frame into another.

Everything here works on tilt-corrected ("level") pixels. A star imaged at
level pixel ``p`` of the source frame has, in that frame's level camera
coordinates, the image vector ``r = (p - z, -f)`` (z: the pixel where the
rotation axis, i.e. the vertical, meets the sensor; mirrored readouts are first
turned right-handed by flipping y). Then

1. ``r_N = Rz(psi_a) r`` (eqs. 15-16): ``psi`` is the angle of the CCD +x axis
   from east toward north, taken from the source frame's affine fit (eq. 17);
2. ``r_N' = Rot(u, -w t) r_N`` (eqs. 18-22): the Earth turns about
   ``u = (0, cos lat, sin lat)`` in the ENU frame; a fixed star's ENU direction
   turns by ``-w t`` (it moves west), ``w = 7.292115e-5 rad/s``;
3. the instrument turns: ``psi_k = psi_a - parity * (D_k - D_a)`` so that the
   image turns by +D in pixel coordinates (conventions.md; eq. 24);
4. ``p' = z - f (r'_x, r'_y) / r'_z`` in the target frame.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .camera import rotation_about, rotations_about
from .identification import fit_similarity, match_unique
from .identification.batch import FrameDetections
from .identification.matching import _BRUTE_FORCE_PAIRS as BRUTE_FORCE_PAIRS
from .identification.solve import detection_box
from .units import DEG, EARTH_ROTATION_RAD_S


@dataclass(frozen=True)
class ReductionModel:
    """Geometry shared by the frames of a cycle.

    Attributes
    ----------
    focal_length_px : fitted focal length (pixels)
    rotation_pixel_px : (2,) level pixel of the rotation axis
    lat_rad : latitude of the Earth rotation axis in the ENU frame
    parity : +1, or -1 for a mirrored readout
    """

    focal_length_px: float
    rotation_pixel_px: np.ndarray
    lat_rad: float
    parity: int = 1

    def predict(self, xy_px: np.ndarray, psi_source_rad: float, dt_s: float, d_rotation_deg: float) -> np.ndarray:
        """Level pixels in the target frame of stars at level pixels ``xy_px`` of the source frame."""
        flip = np.array([1.0, float(self.parity)])
        d = (np.asarray(xy_px, float) - self.rotation_pixel_px) * flip
        r = np.column_stack([d, np.full(len(d), -self.focal_length_px)])
        psi_target = psi_source_rad - self.parity * d_rotation_deg * DEG
        earth = rotation_about(np.array([0.0, np.cos(self.lat_rad), np.sin(self.lat_rad)]), -EARTH_ROTATION_RAD_S * dt_s)
        total = _rz(psi_target).T @ earth @ _rz(psi_source_rad)
        rp = r @ total.T
        out = -self.focal_length_px * rp[:, :2] / rp[:, 2:3]
        return out * flip + self.rotation_pixel_px

    def predict_sources(self, xy_px: list[np.ndarray], psi_source_rad: np.ndarray, dt_s: np.ndarray,
                        d_rotation_deg: np.ndarray) -> np.ndarray:
        """:meth:`predict` of ``A`` source frames (a cycle's anchors) into ``K`` target frames at once.

        ``xy_px`` holds each source's stars, ``psi_source_rad`` is ``(A,)``, ``dt_s`` and ``d_rotation_deg``
        ``(K, A)``. Returns ``(K, A, N, 2)``, each source's stars padded with NaN to the longest list:
        the Earth rotation, the instrument turn and the projection of every (frame, anchor) pair in
        one pass.
        """
        n_src, n_max = len(xy_px), max((len(x) for x in xy_px), default=0)
        src = np.empty((n_src, n_max, 2))
        src.fill(np.nan)  # (np.full's array, without its Python layer)
        for a, xy in enumerate(xy_px):
            src[a, :len(xy)] = xy
        flip = np.array([1.0, float(self.parity)])
        r = np.empty((n_src, n_max, 3))
        r[..., :2] = (src - self.rotation_pixel_px) * flip
        r[..., 2] = -self.focal_length_px
        dt_s, turn = np.asarray(dt_s, float), np.asarray(d_rotation_deg, float)
        psi_source = np.asarray(psi_source_rad, float)
        psi_target = psi_source - self.parity * turn * DEG
        axis = np.array([0.0, np.cos(self.lat_rad), np.sin(self.lat_rad)])
        earth = rotations_about(axis, -EARTH_ROTATION_RAD_S * dt_s.ravel()).reshape(dt_s.shape + (3, 3))
        total = _rz_many(psi_target.ravel()).reshape(dt_s.shape + (3, 3)).swapaxes(-1, -2) @ earth \
            @ _rz_many(psi_source)
        rp = r @ total.swapaxes(-1, -2)
        out = -self.focal_length_px * rp[..., :2] / rp[..., 2:3]
        return out * flip + self.rotation_pixel_px


def _rz(angle_rad: float) -> np.ndarray:
    c, s = np.cos(angle_rad), np.sin(angle_rad)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _rz_many(angle_rad: np.ndarray) -> np.ndarray:
    """:func:`_rz` of each angle, ``(K, 3, 3)``."""
    c, s = np.cos(angle_rad), np.sin(angle_rad)
    out = np.zeros((len(c), 3, 3))
    out[:, 0, 0], out[:, 0, 1], out[:, 1, 0], out[:, 1, 1], out[:, 2, 2] = c, -s, s, c, 1.0
    return out


def psi_from_matrix(matrix: np.ndarray, parity: int) -> float:
    """Angle of the CCD +x axis from east toward north, from an affine (east, north) -> pixel matrix."""
    # the first row of diag(1, parity) @ matrix is the matrix's own first row
    a1, b1 = np.asarray(matrix, float)[0].tolist()
    return float(np.arctan2(-b1, -a1))


def estimate_latitude(
    xy_a_px: np.ndarray,
    xy_b_px: np.ndarray,
    model: ReductionModel,
    psi_a_rad: float,
    dt_s: float,
    d_rotation_deg: float,
    lat_guess_rad: float,
) -> float:
    """Latitude that best predicts the common stars of two identified frames (seed eq. 21).

    Only useful when the frames are far apart in time; searched within
    +-10 deg of the guess.
    """

    def cost(lat: float) -> float:
        m = ReductionModel(model.focal_length_px, model.rotation_pixel_px, lat, model.parity)
        return float(np.sum((m.predict(xy_a_px, psi_a_rad, dt_s, d_rotation_deg) - xy_b_px) ** 2))

    from scipy.optimize import minimize_scalar  # here: scipy.optimize costs ~0.1 s of start-up

    res = minimize_scalar(cost, bounds=(lat_guess_rad - 10 * DEG, lat_guess_rad + 10 * DEG), method="bounded",
                          options={"xatol": 1e-7})
    return float(res.x)


def rotation_pixel_from_anchors(
    transform_a, center_a: np.ndarray, transform_b, center_b: np.ndarray, focal_length_px: float
) -> np.ndarray | None:
    """Level pixel of the vertical seen by two identified frames of different rotation.

    The vertical is one ENU direction for every frame; each frame's affine
    sends it to the same pixel (the image turns about it). Solves for that
    direction (Gauss-Newton on its tangent coordinates about the zenith) and
    returns its pixel, or None when the two frames' rotations are too close for
    the pixel to be determined (|rotation difference| < 30 deg).
    """
    from .identification.field import tangent_basis
    from .identification.transform import solve_2x2

    ang = abs(transform_a.rotation_rad - transform_b.rotation_rad)
    ang = min(ang, 2 * np.pi - ang)
    if ang < 30 * DEG:
        return None
    # Python floats throughout: two frames and three points are a few hundred operations, where numpy's
    # per-call cost is several times the arithmetic (the same formulas; sums in another order)
    frames = [(tangent_basis(c).tolist(), tr.matrix.tolist(), tr.offset.tolist())
              for c, tr in ((center_a, transform_a), (center_b, transform_b))]
    f = float(focal_length_px)

    def pixels(t0, t1):  # frame a's and frame b's pixels of the tangent point (t0, t1) about the zenith
        n = math.sqrt(t0 * t0 + t1 * t1 + 1.0)
        v0, v1, v2 = t0 / n, t1 / n, 1.0 / n
        out = []
        for (e, nn, c), ((a1, b1), (a2, b2)), (o1, o2) in frames:
            w = v0 * c[0] + v1 * c[1] + v2 * c[2]
            X = (v0 * e[0] + v1 * e[1] + v2 * e[2]) / w * f
            Y = (v0 * nn[0] + v1 * nn[1] + v2 * nn[2]) / w * f
            out.append((a1 * X + b1 * Y + o1, a2 * X + b2 * Y + o2))
        return out

    t0 = t1 = 0.0
    h = 1e-6
    for _ in range(2):  # nearly linear: the second step is below 1e-6 px
        # the point and its two finite-difference neighbours: d = a's pixel minus b's
        (d0x, d0y), (dxx, dxy), (dyx, dyy) = [(pa[0] - pb[0], pa[1] - pb[1]) for pa, pb in
                                              (pixels(t0, t1), pixels(t0 + h, t1), pixels(t0, t1 + h))]
        jac = np.array([[(dxx - d0x) / h, (dyx - d0x) / h], [(dxy - d0y) / h, (dyy - d0y) / h]])
        s0, s1 = solve_2x2(jac, (d0x, d0y))  # np.linalg.solve's steps
        t0, t1 = t0 - s0, t1 - s1
    pa, pb = pixels(t0, t1)
    return np.array([0.5 * (pa[0] + pb[0]), 0.5 * (pa[1] + pb[1])])


@dataclass(frozen=True)
class PredictionFailure:
    """Falsy: the prediction does not fit the frame, and why."""

    reason: str

    def __bool__(self) -> bool:
        return False


#: predicted stars this far outside the detection box still count as candidates: the rotation-axis
#: pixel may be off by ~100 px before the common stars measure it
PREDICTION_MARGIN_PX = 150.0


def match_common_stars(pred: np.ndarray, det: np.ndarray, shape_px: tuple[int, int], *, common_radius_px: float = 3.0,
                       coarse_radius_px: float = 25.0, min_common: int = 5, box=None):
    """The common stars of a frame: eq. 25 on the prediction, else coarse match, refit, eq. 25.

    ``pred`` are the reduction model's predictions (level pixels) of an anchor's
    identified stars, ``det`` the frame's level detections. When the prediction
    matches to the noise level no refit is needed; otherwise a coarse match
    (with a shift found by voting where the prediction is far off: the
    rotation-axis pixel unknown by up to ~100 px) and a similarity refit come
    before the eq. 25 test ``|dx|, |dy| <= common_radius_px``. ``box`` is the
    frame's :func:`detection_box` when the caller has it. Returns
    ``(pred_index, det_index)`` of the common stars, or a falsy
    :class:`PredictionFailure` with the reason.
    """
    lo, hi = detection_box(det, shape_px) if box is None else box
    margin = PREDICTION_MARGIN_PX
    inside = np.all((pred > lo - margin) & (pred < hi + margin), axis=1)
    cand = np.nonzero(inside)[0]
    if len(cand) < min_common or len(det) < min_common:
        return PredictionFailure(f"{len(cand)} predicted stars fall on the sensor")
    tight = common_radius_px * np.sqrt(2.0)
    # 1. fast path: when the model is good (rotation pixel known from opposite
    # anchors, rotation angles right) the prediction passes eq. 25 as it stands
    # (every match within half the eq. 25 threshold: residuals at the noise level, so
    # a systematic error that would push other stars out of the test is ruled out)
    pi, di, _ = match_unique(pred[cand], det, tight)
    enough = len(pi) >= max(min_common, len(cand) // 3)
    if enough and np.all(np.abs(det[di] - pred[cand][pi]) <= 0.5 * common_radius_px):
        return cand[pi], di
    # 2. when few stars are that close: a coarse match, with a shift found by voting when
    # the prediction is far off (the densest cell of detection-minus-prediction vectors,
    # counted on two grids offset by half a cell so a cluster is never split)
    if not enough:
        pi, di, _ = match_unique(pred[cand], det, coarse_radius_px)
    if len(pi) < max(min_common, len(cand) // 3):
        shift = vote_shift(det[None, :, :] - pred[cand][:, None, :], 2.0 * coarse_radius_px)
        if shift is None:
            return PredictionFailure("no consistent shift between predicted and detected stars")
        pi, di, _ = match_unique(pred[cand] + shift, det, coarse_radius_px)
    if len(pi) < min_common:
        return PredictionFailure(f"only {len(pi)} common stars within {coarse_radius_px:.0f} px")
    # 3. the errors left (rotation-axis pixel, rotation angle) make a similarity: one refit
    # removes them; then eq. 25: |dx| <= eps and |dy| <= eps
    transform = fit_similarity(pred[cand][pi], det[di], 1)
    if not transform:
        return PredictionFailure(transform.reason)
    refined = transform.apply(pred[cand])
    pi, di, _ = match_unique(refined, det, tight)
    box = np.all(np.abs(det[di] - refined[pi]) <= common_radius_px, axis=1)
    pi, di = pi[box], di[box]
    if len(pi) < min_common:
        return PredictionFailure(f"only {len(pi)} common stars pass the {common_radius_px} px test")
    return cand[pi], di


def common_stars_direct_many(preds: np.ndarray, dets: list[np.ndarray], boxes: list, *,
                             common_radius_px: float = 3.0, min_common: int = 5, refit: bool = False) -> list:
    """Step 1 of :func:`match_common_stars` (eq. 25 on the prediction as it stands) for many frames at once.

    ``preds`` ``(K, N, 2)`` are one anchor's stars predicted into ``K`` frames
    (:meth:`ReductionModel.predict_sources` of that anchor; NaN rows: no star), ``dets`` and ``boxes`` those frames' level
    detections (a :class:`dzc.identification.batch.FrameDetections` is used as it is, its sorted
    detections then shared with the caller's later batches) and detection boxes. The pairs within the
    radius are found for all frames at once (:class:`dzc.identification.batch.SortedDetections`). Returns per frame
    ``(pred_index, det_index)`` where step 1 accepts the prediction (exactly what
    :func:`match_common_stars` returns then), else None: :func:`match_common_stars` decides.
    With ``refit``, frames whose eq. 25 match has enough stars but not all at the noise level take
    steps 2-3 here too (the similarity refit from those matches and eq. 25 again,
    :func:`_refit_many`): the common stars where they pass, else None.
    """
    out = [None] * len(dets)
    if len(dets) == 0 or preds.shape[1] == 0:
        return out
    dets = FrameDetections.of(dets)
    n_det, rows, cols, flat = dets.n_det, dets.rows, dets.cols, dets.flat
    if n_det.max() == 0:
        return out
    K, N = preds.shape[0], dets.width
    det_xy = np.empty(2 * K * N)
    det_xy.fill(np.nan)  # padding: NaN is near nothing
    at = rows * N + cols
    det_xy[at], det_xy[at + K * N] = flat[:, 0], flat[:, 1]
    det_x, det_y = det_xy[:K * N].reshape(K, N), det_xy[K * N:].reshape(K, N)
    px, py = preds[..., 0], preds[..., 1]
    lo = np.array([b[0] for b in boxes], float) - PREDICTION_MARGIN_PX
    hi = np.array([b[1] for b in boxes], float) + PREDICTION_MARGIN_PX
    inside = (px > lo[:, :1]) & (px < hi[:, :1]) & (py > lo[:, 1:]) & (py < hi[:, 1:])
    n_cand = inside.sum(axis=1)  # (sum: count_nonzero's counts, without its Python layer)
    index = dets.sorted()
    tight = np.full(K, common_radius_px * np.sqrt(2.0))
    # match_unique's test (its brute-force path), predictions outside the box left out
    single, det_index = index.unique(px, py, np.arange(K), tight, inside)
    half = 0.5 * common_radius_px
    x, y = _row_pick_xy(det_x, det_y, det_index)
    n_far = (single & ((np.abs(x - px) > half) | (np.abs(y - py) > half))).sum(axis=1)
    enough = ((single.sum(axis=1) >= np.maximum(min_common, n_cand // 3)) & (n_cand >= min_common)
              & (n_det >= min_common) & (n_cand * n_det <= BRUTE_FORCE_PAIRS))  # larger: the k-d tree path decides
    accept = enough & (n_far == 0)
    for k, found in zip(np.flatnonzero(accept).tolist(),
                        _per_row(single.compress(accept, axis=0), det_index.compress(accept, axis=0))):
        out[k] = found
    enough &= ~accept
    if refit and enough.any():
        k = np.flatnonzero(enough)
        # the frames' rows taken out by ``take`` (several times cheaper than fancy indexing of 2-D arrays)
        rows_of = [a.take(k, axis=0) for a in (det_x, det_y, preds, inside, single, det_index)]
        for j, found in zip(k.tolist(), _refit_many((index, rows_of[0], rows_of[1], k, tight.take(k)), *rows_of[2:],
                                                    common_radius_px, min_common)):
            out[j] = found
    return out


def _row_pick_xy(det_x: np.ndarray, det_y: np.ndarray, det_index: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """:func:`dzc.identification.batch.row_pick` of both coordinates, the flat positions computed once."""
    at = det_index + (np.arange(len(det_x)) * det_x.shape[1])[:, None]
    return det_x.reshape(-1).take(at), det_y.reshape(-1).take(at)


def _refit_many(where, preds, inside, single, det_index, common_radius_px: float, min_common: int) -> list:
    """Steps 2-3 of :func:`match_common_stars` from its eq. 25 match (``single``, ``det_index``; enough
    stars), every frame at once: the similarity fit (parity +1) of the matched stars, their prediction
    refitted, eq. 25 again; per frame ``(pred_index, det_index)`` or None. ``where`` is ``(index, det_x,
    det_y, frames, tight)``: the batch's sorted detections, these frames' detections (R, N each), their
    rows in the batch and eq. 25's radius. Coordinates one array each: every operation runs along rows."""
    index, det_x, det_y, frames, tight = where
    X, Y = preds[..., 0], preds[..., 1]
    x, y = _row_pick_xy(det_x, det_y, det_index)
    n = single.sum(axis=1)
    # the four coordinates as one array: each step below is one call for all of them (every sum still
    # runs along one row of one coordinate)
    both = np.stack([X, Y, x, y])
    mX, mY, mx, my = means = np.where(single, both, 0.0).sum(axis=2) / n
    PX, PY, qx, qy = np.where(single, both - means[:, :, None], 0.0)
    denom = (PX * PX + PY * PY).sum(axis=1)
    a = ((PX * qx).sum(axis=1) + (PY * qy).sum(axis=1)) / denom
    b = ((PX * qy).sum(axis=1) - (PY * qx).sum(axis=1)) / denom
    tx = mx - (a * mX - b * mY)
    ty = my - (b * mX + a * mY)
    rx = X * a[:, None] - Y * b[:, None] + tx[:, None]
    ry = X * b[:, None] + Y * a[:, None] + ty[:, None]
    one, di = index.unique(rx, ry, frames, tight, inside)
    x, y = _row_pick_xy(det_x, det_y, di)
    ok = one & (np.abs(x - rx) <= common_radius_px) & (np.abs(y - ry) <= common_radius_px)
    good = (ok.sum(axis=1) >= min_common) & (denom > 0)
    out: list = [None] * len(ok)
    for k, found in zip(np.flatnonzero(good).tolist(), _per_row(ok.compress(good, axis=0), di.compress(good, axis=0))):
        out[k] = found
    return out


def _per_row(mask: np.ndarray, det_index: np.ndarray) -> list:
    """Per row of ``mask`` (R, P): ``(pred_index, det_index)`` of its True entries, all rows taken out at once."""
    rows, pi = mask.nonzero()
    di = det_index.reshape(-1).take(rows * mask.shape[1] + pi)  # (flat: cheaper than [rows, pi])
    end = mask.sum(axis=1).cumsum().tolist()
    return [(pi[a:b], di[a:b]) for a, b in zip([0] + end[:-1], end)]


def vote_shift(diffs: np.ndarray, cell_px: float) -> np.ndarray | None:
    """The most common shift among detection-minus-prediction vectors (median of the densest cell)."""
    diffs = diffs.reshape(-1, 2)
    lo = diffs.min(axis=0)
    best_count, best = 0, None
    for offset in (0.0, 0.5 * cell_px):
        cells = np.floor((diffs - lo + offset) / cell_px).astype(np.intp)
        n_y = int(cells[:, 1].max()) + 1
        flat = cells[:, 0] * n_y + cells[:, 1]
        counts = np.bincount(flat)
        k = int(np.argmax(counts))
        if counts[k] > best_count:
            best_count, best = int(counts[k]), flat == k
    if best_count < 3:
        return None
    return np.median(diffs[best], axis=0)
