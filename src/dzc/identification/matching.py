"""Point matching of predicted and measured star positions (seed eqs. 7 and 25)."""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

from ..detection.neighbours import pairs_between


def match_unique(pred_xy: np.ndarray, det_xy: np.ndarray, radius_px: float):
    """Pairs (prediction, detection) closer than ``radius_px`` that are unambiguous.

    A prediction with two detections inside the radius, or a detection claimed
    by two predictions, is left unmatched: no guess is better than a wrong id.

    Up to ``_BRUTE_FORCE_PAIRS`` pairs by a distance matrix (within: ``<=``); beyond, the decision a
    k-d tree's ``query(pred_xy, k=2, distance_upper_bound=radius_px)`` gave (within: ``<``, a prediction
    with two detections within claims its nearest), on the pairs of
    :func:`dzc.detection.neighbours.pairs_between` (numpy: no scipy.spatial to import). (Two detections
    exactly as far from an ambiguous prediction: which of them it claims may differ from the tree's pick.)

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
    if not radius_px > 0:  # (nothing: at r < 0 the tree's rule claimed no detection, NaN finds none)
        return empty
    rows, cols, d2 = pairs_between(det_xy, pred_xy, radius_px)  # (by ascending prediction)

    kept = _tree_kept(rows, cols, (len(pred_xy), len(det_xy)), lambda multi: _nearest_in_runs(rows, cols, d2, multi))
    # the square root of the squared distance a tree computes: the distance it returns (the same bits)
    return rows.take(kept), cols.take(kept), np.sqrt(d2.take(kept))


def _nearest_in_runs(rows: np.ndarray, cols: np.ndarray, d2: np.ndarray, multi: np.ndarray) -> np.ndarray:
    """The nearest detection (``cols`` at the least ``d2``; the first detection of equals) of each prediction
    ``multi`` (ascending) among the pairs ``rows``, ``cols`` (ascending ``rows``: a prediction's pairs one run)."""
    lo = rows.searchsorted(multi)
    n = rows.searchsorted(multi, side="right") - lo
    ends = n.cumsum()
    owner = np.arange(multi.size).repeat(n)
    at = np.arange(ends[-1]) + (lo - ends + n).take(owner)  # the positions of their pairs
    d2_at = d2.take(at)
    best = d2_at == np.minimum.reduceat(d2_at, ends - n).take(owner)
    near, who = at[best], owner[best]
    if near.size > multi.size:  # equal nearest distances (rare): the first detection of them
        order = np.lexsort((cols.take(near), who))
        first = np.ones(order.size, bool)
        first[1:] = who.take(order[1:]) != who.take(order[:-1])
        near = near.take(order[first])
    return cols.take(near)


#: Below this many pairs a distance matrix beats a neighbour search (once a k-d tree query).
_BRUTE_FORCE_PAIRS = 6000
#: Up to this many pairs a refinement matches on one distance table (:func:`distance_table`), which
#: also serves its last checks; beyond, :func:`match_unique`'s neighbour search of the detections (a deep
#: field: hundreds by hundreds)
TABLE_MAX_PAIRS = 24000


def distance_table(pred_xy: np.ndarray, det_xy: np.ndarray) -> np.ndarray:
    """Squared distances (P, D) of predictions and detections, as :func:`match_unique` computes them."""
    dx = pred_xy[:, 0:1] - det_xy[:, 0]
    dy = pred_xy[:, 1:2] - det_xy[:, 1]
    dx *= dx  # (in place: dx * dx + dy * dy without two more tables)
    dy *= dy
    dx += dy
    return dx


def match_in_table(d2: np.ndarray, radius_px: float) -> tuple[np.ndarray, np.ndarray]:
    """:func:`match_unique`'s pairs ``(pred_index, det_index)`` from a :func:`distance_table`.

    The same decision as :func:`match_unique` on the same points: for a table of up to
    ``_BRUTE_FORCE_PAIRS`` entries that of its distance matrix; for a larger one that of its k-d
    tree, reproduced on the table (a detection strictly inside the radius, a detection claimed
    ambiguously only by predictions it is the nearest of), so a refinement may use one table for
    several checks whatever the size. (Two detections exactly as far from a prediction, inside the
    radius, leave it unmatched either way; which of them it claims may differ from the tree's pick.)
    """
    if d2.size <= _BRUTE_FORCE_PAIRS:
        return _unique_in_table(d2 <= radius_px * radius_px)
    within = d2 < radius_px * radius_px  # the tree's distance_upper_bound is exclusive
    # on the pairs within (a few per prediction): counts by bincount, not reductions over the table
    rows, cols = np.divmod(within.ravel().nonzero()[0], d2.shape[1])
    # (argmin: the first of equals)
    return _tree_rule(rows, cols, d2.shape, lambda multi: d2.take(multi, axis=0).argmin(axis=1))


def _unique_rule(rows: np.ndarray, cols: np.ndarray, shape: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    """The unambiguous ones of the pairs within (``rows``, ``cols`` of a (predictions, detections) table of
    ``shape``): one detection for the prediction, one prediction for it (counts by bincount: reductions
    over the whole table cost several times more)."""
    one = (np.bincount(rows, minlength=shape[0]).take(rows) == 1) \
        & (np.bincount(cols, minlength=shape[1]).take(cols) == 1)
    return rows[one], cols[one]


def _tree_rule(rows: np.ndarray, cols: np.ndarray, shape: tuple[int, int], nearest_of) -> tuple[np.ndarray, np.ndarray]:
    """The k-d tree's decision (:func:`match_unique` beyond the brute-force size) on the pairs strictly
    within (``rows``, ``cols`` of a table of ``shape``): a prediction with one detection within takes it,
    unless another prediction claims that detection too; a prediction with several within claims its
    nearest (``nearest_of(multi)``: their detection indices) and takes none."""
    kept = _tree_kept(rows, cols, shape, nearest_of)
    return rows.take(kept), cols.take(kept)


def _tree_kept(rows: np.ndarray, cols: np.ndarray, shape: tuple[int, int], nearest_of) -> np.ndarray:
    """The positions in ``rows``, ``cols`` of the pairs :func:`_tree_rule` keeps (in their order)."""
    n_pred, n_det = shape
    per_pred = np.bincount(rows, minlength=n_pred)
    one = (per_pred.take(rows) == 1).nonzero()[0]  # (the one detection within: the nearest)
    det_index = cols.take(one)
    claimed = np.bincount(det_index, minlength=n_det)
    if one.size < rows.size:  # some prediction has several within
        claimed += np.bincount(nearest_of((per_pred > 1).nonzero()[0]), minlength=n_det)
    return one[claimed.take(det_index) == 1]


def _unique_in_table(within: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The unambiguous pairs of a boolean table: one detection for the prediction, one prediction for it."""
    return _unique_rule(*np.divmod(within.ravel().nonzero()[0], within.shape[1]), within.shape)


def _match_brute(pred_xy: np.ndarray, det_xy: np.ndarray, radius_px: float):
    """:func:`match_unique` by a full distance matrix (small sets)."""
    d2 = distance_table(pred_xy, det_xy)
    pred_index, det_index = _unique_in_table(d2 <= radius_px * radius_px)
    return pred_index, det_index, np.sqrt(d2[pred_index, det_index])


class NearPairs(NamedTuple):
    """The (prediction, detection) pairs of a :func:`distance_table` near enough to matter, row-major.

    Attributes
    ----------
    rows, cols : prediction and detection index of each pair (ascending rows, then columns)
    d2 : their squared distances, as :func:`distance_table` computes them (the same numbers)
    shape : (predictions, detections) of the whole table
    reach_px : every pair this close or closer is among them (a match at a radius up to it is the table's)
    pred0_xy : the predictions the pairs were selected at (:func:`pairs_moved` measures from there)
    select_px : the radius they were selected within at ``pred0_xy``
    """

    rows: np.ndarray
    cols: np.ndarray
    d2: np.ndarray
    shape: tuple[int, int]
    reach_px: float
    pred0_xy: np.ndarray
    select_px: float


def near_pairs(table: np.ndarray, pred_xy: np.ndarray, radius_px: float) -> NearPairs:
    """The pairs of a :func:`distance_table` of ``pred_xy`` within ``radius_px`` (inclusive): a match
    at that radius or less is :func:`match_in_pairs`'."""
    n_det = table.shape[1]
    flat = (table <= radius_px * radius_px).ravel().nonzero()[0]
    rows, cols = np.divmod(flat, n_det)
    return NearPairs(rows, cols, table.ravel().take(flat), table.shape, radius_px, pred_xy, radius_px)


#: room left for rounding between a distance and its bound by the predictions' movement (px)
_MOVE_MARGIN_PX = 1e-6


def pairs_moved(near: NearPairs, pred_xy: np.ndarray, det_xy: np.ndarray) -> NearPairs | None:
    """``near``'s pairs with their distances at the predictions ``pred_xy`` of the same stars (moved a
    little by a refit): a pair closer than ``select_px`` minus the largest movement now was within
    ``select_px`` before (triangle inequality), so it is among them. None when the predictions moved
    as far as the selection radius."""
    move = pred_xy - near.pred0_xy
    move *= move
    moved2 = move[:, 0] + move[:, 1]
    # (the largest by argmax: the reduction's value for a third of its cost)
    reach = near.select_px - math.sqrt(float(moved2[moved2.argmax()])) - _MOVE_MARGIN_PX
    if not reach > 0:
        return None
    # the same operations per pair as distance_table: (px - dx)^2 + (py - dy)^2
    diff = pred_xy.take(near.rows, axis=0) - det_xy.take(near.cols, axis=0)
    diff *= diff
    return NearPairs(near.rows, near.cols, diff[:, 0] + diff[:, 1], near.shape, reach, near.pred0_xy, near.select_px)


def _unique_of_pairs(near: NearPairs, within: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The unambiguous pairs among those of ``near`` marked ``within`` (:func:`_unique_in_table`'s rule)."""
    w = within.nonzero()[0]
    return _unique_rule(near.rows.take(w), near.cols.take(w), near.shape)


def match_in_pairs_since(near: NearPairs, radius_px: float, previous: tuple | None = None):
    """:func:`match_in_pairs` of all predictions, and what decided it, for the next match of the same
    pairs (:func:`pairs_moved` of one selection, the predictions moved by a refit). Returns
    ``(pred_index, det_index, decision)``. Up to the brute-force size the pairs follow from which of
    them lie within the radius alone: when those are the ones of ``previous`` (a decision of the same
    pairs, the same shape), so is the result, taken from it without the selection. Beyond, the
    tree's rule compares distances too: ``decision`` None."""
    n_pred, n_det = near.shape
    if n_pred * n_det > _BRUTE_FORCE_PAIRS:
        return match_in_pairs(near, radius_px) + (None,)
    within = near.d2 <= radius_px * radius_px
    key = within.tobytes()  # (a bytes comparison: cheaper than array_equal's layers)
    if previous is not None and previous[0] is near.rows and previous[1] == key:
        return previous[2], previous[3], previous
    pred_index, det_index = _unique_of_pairs(near, within)
    return pred_index, det_index, (near.rows, key, pred_index, det_index)


def match_in_pairs(near: NearPairs, radius_px: float, rows: np.ndarray | None = None):
    """:func:`match_in_table`'s pairs ``(pred_index, det_index)`` from :class:`NearPairs` (``radius_px``
    up to their ``reach_px``): the same decision, on the few pairs instead of the table. ``rows``: a
    boolean mask of the predictions taking part (:func:`match_in_table` of ``table[rows]``; the
    indices returned are the table's)."""
    n_pred, n_det = near.shape
    r2 = radius_px * radius_px
    if rows is None:
        size, sel = n_pred * n_det, None
    else:
        size, sel = int(np.count_nonzero(rows)) * n_det, rows.take(near.rows)
    if size <= _BRUTE_FORCE_PAIRS:
        w = near.d2 <= r2
        if sel is not None:
            w &= sel
        return _unique_of_pairs(near, w)
    w = near.d2 < r2  # the tree's distance_upper_bound is exclusive
    if sel is not None:
        w &= sel
    w = w.nonzero()[0]
    pr, dc = near.rows.take(w), near.cols.take(w)  # (ascending rows: the table's pairs are row-major)
    return _tree_rule(pr, dc, near.shape, lambda multi: _nearest_in_runs(pr, dc, near.d2.take(w), multi))
