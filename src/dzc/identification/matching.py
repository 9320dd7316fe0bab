"""Point matching of predicted and measured star positions (seed eqs. 7 and 25)."""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree


def match_unique(pred_xy: np.ndarray, det_xy: np.ndarray, radius_px: float, det_tree: cKDTree | None = None):
    """Pairs (prediction, detection) closer than ``radius_px`` that are unambiguous.

    A prediction with two detections inside the radius, or a detection claimed
    by two predictions, is left unmatched: no guess is better than a wrong id.

    Returns
    -------
    pred_index, det_index : int arrays
    distance_px : float array
    """
    pred_xy = np.asarray(pred_xy, float)
    det_xy = np.asarray(det_xy, float)
    empty = (np.empty(0, np.intp), np.empty(0, np.intp), np.empty(0))
    if len(pred_xy) == 0 or len(det_xy) < 1:
        return empty
    if len(pred_xy) * len(det_xy) <= _BRUTE_FORCE_PAIRS:
        return _match_brute(pred_xy, det_xy, radius_px)
    tree = det_tree if det_tree is not None else cKDTree(det_xy)
    k = 2 if len(det_xy) > 1 else 1
    dist, idx = tree.query(pred_xy, k=k, distance_upper_bound=radius_px)
    if k == 1:
        dist, idx = dist[:, None], idx[:, None]
    hit = np.isfinite(dist[:, 0])
    if k == 2:
        hit &= ~np.isfinite(dist[:, 1])  # a second detection inside the radius: ambiguous
    pred_index = np.nonzero(hit)[0]
    det_index = idx[hit, 0]
    d = dist[hit, 0]
    # a detection within the radius of two predictions is ambiguous too
    near_pred = dist[:, 0] <= radius_px
    claimed = np.bincount(idx[near_pred, 0], minlength=len(det_xy) + 1)
    single = claimed[det_index] == 1
    return pred_index[single], det_index[single], d[single]


#: Below this many pairs a distance matrix beats a k-d tree query.
_BRUTE_FORCE_PAIRS = 6000


def _match_brute(pred_xy: np.ndarray, det_xy: np.ndarray, radius_px: float):
    """:func:`match_unique` by a full distance matrix (small sets)."""
    dx = pred_xy[:, 0:1] - det_xy[:, 0]
    dy = pred_xy[:, 1:2] - det_xy[:, 1]
    d2 = dx * dx + dy * dy
    within = d2 <= radius_px * radius_px
    # counts by add.reduce: np.count_nonzero with an axis is a Python wrapper (astype + sum)
    per_pred = np.add.reduce(within, axis=1)
    per_det = np.add.reduce(within, axis=0)
    pred_index = (per_pred == 1).nonzero()[0]
    det_index = within[pred_index].argmax(axis=1)
    single = per_det[det_index] == 1
    pred_index, det_index = pred_index[single], det_index[single]
    return pred_index, det_index, np.sqrt(d2[pred_index, det_index])
