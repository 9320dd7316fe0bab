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

from dataclasses import dataclass

import numpy as np

from .camera import rotation_about, rotations_about
from .identification import fit_similarity, match_unique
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

    def predict_many(self, xy_px: np.ndarray, psi_source_rad: float, dt_s: np.ndarray,
                     d_rotation_deg: np.ndarray) -> np.ndarray:
        """:meth:`predict` of one source frame's stars into ``K`` target frames at once, ``(K, N, 2)``.

        ``dt_s`` and ``d_rotation_deg`` are ``(K,)``: one matrix product for every frame of a cycle
        instead of a dozen small numpy calls per frame.
        """
        flip = np.array([1.0, float(self.parity)])
        d = (np.asarray(xy_px, float) - self.rotation_pixel_px) * flip
        r = np.column_stack([d, np.full(len(d), -self.focal_length_px)])
        psi_target = psi_source_rad - self.parity * np.asarray(d_rotation_deg, float) * DEG
        axis = np.array([0.0, np.cos(self.lat_rad), np.sin(self.lat_rad)])
        earth = rotations_about(axis, -EARTH_ROTATION_RAD_S * np.asarray(dt_s, float))
        total = np.swapaxes(_rz_many(psi_target), 1, 2) @ earth @ _rz(psi_source_rad)
        rp = r @ np.swapaxes(total, 1, 2)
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
    m = np.diag([1.0, float(parity)]) @ np.asarray(matrix, float)
    a1, b1 = m[0]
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
    from .identification.field import tangent_about

    def pixel(transform, center, v_tan):
        v = np.array([v_tan[0], v_tan[1], 1.0])
        v /= np.linalg.norm(v)
        return transform.apply(tangent_about(v[None], center) * focal_length_px)[0]

    ang = abs(transform_a.rotation_rad - transform_b.rotation_rad)
    ang = min(ang, 2 * np.pi - ang)
    if ang < 30 * DEG:
        return None
    t = np.zeros(2)
    for _ in range(2):  # nearly linear: the second step is below 1e-6 px
        r = pixel(transform_a, center_a, t) - pixel(transform_b, center_b, t)
        jac = np.empty((2, 2))
        h = 1e-6
        for j in range(2):
            dt = np.zeros(2)
            dt[j] = h
            jac[:, j] = (pixel(transform_a, center_a, t + dt) - pixel(transform_b, center_b, t + dt) - r) / h
        t = t - np.linalg.solve(jac, r)
    return 0.5 * (pixel(transform_a, center_a, t) + pixel(transform_b, center_b, t))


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
    (:meth:`ReductionModel.predict_many`), ``dets`` and ``boxes`` those frames' level detections and
    detection boxes. One padded distance table serves all frames. Returns per frame
    ``(pred_index, det_index)`` where step 1 accepts the prediction (exactly what
    :func:`match_common_stars` returns then), else None: :func:`match_common_stars` decides.
    With ``refit``, frames whose eq. 25 match has enough stars but not all at the noise level take
    steps 2-3 here too (the similarity refit from those matches and eq. 25 again,
    :func:`_refit_many`): the common stars where they pass, else None.
    """
    out = [None] * len(dets)
    n_det = np.array([len(d) for d in dets], int)
    if len(dets) == 0 or preds.shape[1] == 0 or n_det.max() == 0:
        return out
    det = np.full((len(dets), int(n_det.max()), 2), np.nan)  # padding: NaN is near nothing
    for k, d in enumerate(dets):
        det[k, :len(d)] = d
    lo = np.array([b[0] for b in boxes], float)[:, None, :] - PREDICTION_MARGIN_PX
    hi = np.array([b[1] for b in boxes], float)[:, None, :] + PREDICTION_MARGIN_PX
    inside = np.all((preds > lo) & (preds < hi), axis=2)
    n_cand = np.count_nonzero(inside, axis=1)
    tight = common_radius_px * np.sqrt(2.0)
    # match_unique's distance table (its brute-force path), predictions outside the box left out
    dx = preds[:, :, None, 0] - det[:, None, :, 0]
    dy = preds[:, :, None, 1] - det[:, None, :, 1]
    within = (dx * dx + dy * dy <= tight * tight) & inside[:, :, None]
    det_index = within.argmax(axis=2)
    single = (within.sum(axis=2) == 1) & (np.take_along_axis(within.sum(axis=1), det_index, axis=1) == 1)
    close = np.all(np.abs(np.take_along_axis(det, det_index[..., None], axis=1) - preds) <= 0.5 * common_radius_px,
                   axis=2)
    accept = ((np.count_nonzero(single, axis=1) >= np.maximum(min_common, n_cand // 3))
              & np.all(close | ~single, axis=1) & (n_cand >= min_common) & (n_det >= min_common)
              & (n_cand * n_det <= BRUTE_FORCE_PAIRS))  # larger sets: match_unique's k-d tree path decides
    for k in np.flatnonzero(accept):
        pi = np.flatnonzero(single[k])
        out[k] = (pi, det_index[k, pi])
    enough = ((np.count_nonzero(single, axis=1) >= np.maximum(min_common, n_cand // 3)) & (n_cand >= min_common)
              & (n_det >= min_common) & (n_cand * n_det <= BRUTE_FORCE_PAIRS) & ~accept)
    if refit and enough.any():
        k = np.flatnonzero(enough)
        for j, found in zip(k, _refit_many(preds[k], det[k], inside[k], single[k], det_index[k], common_radius_px,
                                           min_common)):
            out[j] = found
    return out


def _refit_many(preds, det, inside, single, det_index, common_radius_px: float, min_common: int) -> list:
    """Steps 2-3 of :func:`match_common_stars` from its eq. 25 match (``single``, ``det_index``; enough
    stars), every frame at once: the similarity fit (parity +1) of the matched stars, their
    prediction refitted, eq. 25 again; per frame ``(pred_index, det_index)`` or None."""
    w = single[..., None]
    n = single.sum(axis=1)[:, None]
    xy = np.take_along_axis(det, det_index[..., None], axis=1)
    XY = np.where(w, preds, 0.0)
    mX, mx = XY.sum(axis=1) / n, np.where(w, xy, 0.0).sum(axis=1) / n
    P = np.where(w, preds - mX[:, None, :], 0.0)
    q = np.where(w, xy - mx[:, None, :], 0.0)
    denom = np.sum(P * P, axis=(1, 2))
    a = (np.sum(P[..., 0] * q[..., 0], axis=1) + np.sum(P[..., 1] * q[..., 1], axis=1)) / denom
    b = (np.sum(P[..., 0] * q[..., 1], axis=1) - np.sum(P[..., 1] * q[..., 0], axis=1)) / denom
    tx = mx[:, 0] - (a * mX[:, 0] - b * mX[:, 1])
    ty = mx[:, 1] - (b * mX[:, 0] + a * mX[:, 1])
    rx = preds[..., 0] * a[:, None] - preds[..., 1] * b[:, None] + tx[:, None]
    ry = preds[..., 0] * b[:, None] + preds[..., 1] * a[:, None] + ty[:, None]
    tight = common_radius_px * np.sqrt(2.0)
    dx = rx[:, :, None] - det[:, None, :, 0]
    dy = ry[:, :, None] - det[:, None, :, 1]
    within = (dx * dx + dy * dy <= tight * tight) & inside[:, :, None]
    di = within.argmax(axis=2)
    one = (np.add.reduce(within, axis=2) == 1) & (np.take_along_axis(np.add.reduce(within, axis=1), di, axis=1) == 1)
    hit = np.take_along_axis(det, di[..., None], axis=1)
    ok = one & (np.abs(hit[..., 0] - rx) <= common_radius_px) & (np.abs(hit[..., 1] - ry) <= common_radius_px)
    out = []
    for k in range(len(ok)):
        pi = np.flatnonzero(ok[k])
        out.append((pi, di[k, pi]) if len(pi) >= min_common and denom[k] > 0 else None)
    return out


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
