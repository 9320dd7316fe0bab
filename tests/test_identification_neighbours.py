"""The identification's matching without scipy.spatial: :func:`dzc.identification.matching.match_unique`
beyond its brute-force size (the size of deep fields, hundreds of predictions by hundreds of detections)
gives the pairs and distances, bit for bit, of the k-d tree version it replaces (frozen below as the
reference): random, clustered and deep-field-sized sets, ties at exactly the radius, ambiguous
predictions and detections claimed twice."""

import subprocess
import sys

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial import cKDTree

from dzc.identification import matching
from dzc.identification.matching import _BRUTE_FORCE_PAIRS, _match_brute, match_unique
from dzc.identification.solve import far_matches


def _match_unique_tree(pred_xy, det_xy, radius_px, det_tree=None):
    """``match_unique`` as it was with a k-d tree (frozen: the reference)."""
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


def _same(pred_xy, det_xy, radius_px):
    got = match_unique(pred_xy, det_xy, radius_px)
    want = _match_unique_tree(pred_xy, det_xy, radius_px)
    for g, w in zip(got, want):
        assert g.dtype == w.dtype and g.shape == w.shape
        assert g.tobytes() == w.tobytes()  # bit for bit, distances included
    return got


def _field(rng, n_det, n_pred, shape=(1530.0, 1020.0), noise_px=0.3, clustered=False):
    """Detections over a frame and predictions of some of them (noisy) plus stars not detected."""
    if clustered:  # a few tight groups: many predictions with two detections within, detections claimed twice
        centres = rng.uniform((0, 0), shape, (max(n_det // 20, 1), 2))
        det = centres[rng.integers(0, len(centres), n_det)] + rng.normal(0, 4.0, (n_det, 2))
    else:
        det = rng.uniform((0, 0), shape, (n_det, 2))
    n_seen = min(n_pred // 2, n_det)
    seen = det[rng.permutation(n_det)[:n_seen]] + rng.normal(0, noise_px, (n_seen, 2))
    return np.concatenate([seen, rng.uniform((-20, -20), np.add(shape, 20), (n_pred - len(seen), 2))]), det


@pytest.mark.parametrize("clustered", [False, True])
@pytest.mark.parametrize("n_pred, n_det", [(80, 76), (30, 330), (120, 350), (300, 300), (500, 450), (2600, 250)])
def test_random_and_clustered_fields_match_the_tree(n_pred, n_det, clustered):
    assert n_pred * n_det > _BRUTE_FORCE_PAIRS  # the path that was the tree's
    rng = np.random.default_rng(n_pred * 1000 + n_det + clustered)
    for trial in range(4):
        pred, det = _field(rng, n_det, n_pred, clustered=clustered)
        for radius_px in (0.5, 1.5, 4.5, 6.0, 12.0, 40.0):
            _same(pred, det, radius_px)


def test_deep_field_matches_are_found_and_unambiguous():
    rng = np.random.default_rng(1)
    pred, det = _field(rng, 400, 400, noise_px=0.1)
    pi, di, d = _same(pred, det, 1.5)
    assert len(pi) > 150 and len(set(di.tolist())) == len(di)


def test_ties_at_exactly_the_radius_are_outside_as_for_the_tree():
    # integer grids: 3-4-5 and axis offsets put detections exactly at the radius (strict bound: outside)
    g = np.array([(i, j) for i in range(0, 200, 7) for j in range(0, 200, 9)], float)
    for offset, radius_px in (((3.0, 4.0), 5.0), ((1.0, 0.0), 1.0), ((0.0, 2.0), 2.0), ((1.0, 1.0), np.sqrt(2.0))):
        pred = g + offset
        pi, _di, _d = _same(pred, g, radius_px)
        # every detection exactly at the radius or farther (sqrt(2)^2 rounds above 2: within, by both)
        assert len(pi) == (0 if radius_px * radius_px == sum(np.square(offset)) else len(g))
        pi, _di, d = _same(pred, g, np.nextafter(radius_px, np.inf))
        assert len(pi) == len(g) and np.all(d <= np.nextafter(radius_px, np.inf))
    # and predictions r apart give or take a few units in the last place
    rng = np.random.default_rng(4)
    det = rng.uniform(0, 1500, (400, 2))
    ang = rng.uniform(0, 2 * np.pi, 400)
    for radius_px in (1.5, 4.5, 6.0):
        pred = det + radius_px * np.column_stack([np.cos(ang), np.sin(ang)])
        pred += rng.integers(-3, 4, pred.shape) * np.spacing(pred)
        _same(pred, det, radius_px)


def test_ambiguous_predictions_and_detections_claimed_twice():
    rng = np.random.default_rng(2)
    det = rng.uniform(0, 1000, (200, 2))
    pairs = det[:40] + np.array([0.8, 0.0])  # two detections within 1 px of a prediction between them
    det = np.concatenate([det, pairs])
    # (0.3 and 0.5 px: not exactly as far, where the tree's pick among equals is its own)
    pred = np.concatenate([det[:40] + np.array([0.3, 0.0]),  # ambiguous: both within
                           det[40:80] + 0.2, det[40:80] - 0.2,  # two predictions claim one detection
                           det[80:200] + rng.normal(0, 0.1, (120, 2))])
    pi, _di, _d = _same(pred, det, 1.0)
    assert set(pi.tolist()) == set(range(120, 240))
    # an ambiguous prediction's nearest detection is claimed: the one matching it is refused
    pred2 = np.concatenate([pred, det[:40] + np.array([-0.3, 0.0])])
    pi2, _di2, _d2 = _same(pred2, det, 1.0)
    assert not set(pi2.tolist()) & set(range(240, 280))


def test_one_detection_and_empty_sets():
    rng = np.random.default_rng(3)
    pred = rng.uniform(0, 10, (7000, 2))
    _same(pred, np.array([[5.0, 5.0]]), 0.05)
    _same(pred, np.array([[5.0, 5.0]]), 3.0)
    _same(np.zeros((0, 2)), rng.uniform(0, 10, (9000, 2)), 1.0)
    _same(pred, np.zeros((0, 2)), 1.0)
    for radius_px in (0.0, -1.0, np.inf):
        _same(pred[:100], rng.uniform(0, 10, (100, 2)), radius_px)


_coord = st.one_of(st.integers(0, 40).map(float), st.floats(0, 60, allow_nan=False, allow_infinity=False))


@settings(max_examples=60, deadline=None)
@given(det=st.lists(st.tuples(_coord, _coord), min_size=1, max_size=90), n_pred=st.integers(70, 150),
       seed=st.integers(0, 2**16), radius_px=st.sampled_from([0.5, 1.0, 2.0, 5.0]))
def test_random_small_sets_on_the_tree_path_match_the_tree(det, n_pred, seed, radius_px):
    det = np.array(det, float)
    # (no two detections exactly as far from one prediction: which one the tree lists first is its own)
    det = det[np.unique(det, axis=0, return_index=True)[1]]
    rng = np.random.default_rng(seed)
    pred = det[rng.integers(0, len(det), n_pred)] + rng.normal(0, 0.7, (n_pred, 2))
    if len(pred) * len(det) > _BRUTE_FORCE_PAIRS:
        _same(pred, det, radius_px)


def test_far_matches_on_the_large_path_as_with_the_tree(monkeypatch):
    rng = np.random.default_rng(6)
    pred, det = _field(rng, 300, 300, noise_px=0.2)
    inside = (pred >= 0).all(axis=1) & (pred < (1530, 1020)).all(axis=1)
    pi, di, _d = match_unique(pred, det, 0.5)
    got = far_matches(pred, det, pi, di, inside, 4.5)
    monkeypatch.setattr("dzc.identification.solve.match_unique", _match_unique_tree)
    want = far_matches(pred, det, pi, di, inside, 4.5)
    for g, w in zip(got, want):
        assert g.tobytes() == w.tobytes()


def test_the_tree_rule_is_shared_with_the_table():
    # match_in_table's large-table rule and match_unique's agree (same pairs within, same nearest)
    rng = np.random.default_rng(9)
    pred, det = _field(rng, 200, 200, clustered=True)
    for radius_px in (1.5, 6.0):
        a = matching.match_in_table(matching.distance_table(pred, det), radius_px)
        b = match_unique(pred, det, radius_px)[:2]
        assert all(np.array_equal(x, y) for x, y in zip(a, b))


def test_the_identification_imports_no_scipy_spatial():
    code = ("import sys, dzc.identification, dzc.cycle, dzc.identification.lost; "
            "print(sorted(m for m in sys.modules if m.startswith('scipy.spatial')))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]"
