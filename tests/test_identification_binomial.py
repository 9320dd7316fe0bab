"""The binomial tail of the verification (dzc.identification.binomial) against scipy's betainc and exact
rational arithmetic, and the false-alarm probability's underflow fallback."""

from __future__ import annotations

import math
import sys
from fractions import Fraction

import numpy as np
import pytest
from scipy.special import betainc

from dzc.identification.batch import _log10_false_alarm_many
from dzc.identification.binomial import binomial_tail, binomial_tail_many, binomial_term
from dzc.identification.verify import log10_false_alarm

NS = (1, 2, 3, 5, 8, 13, 30, 64, 100, 250, 500, 1000, 1001, 2000, 3000)
PS = np.concatenate([np.logspace(-8, -0.31, 40), [0.1, 0.3, 0.5, 0.75, 0.9, 0.99, 1 - 1e-3, 1 - 1e-6, 1 - 1e-8]])


def _grid():
    """(k, n, p): k = 1, 2, 3, n - 1, n, fractions of n and the neighbourhood of the mean n p."""
    for n in NS:
        ks = {1, 2, 3, n // 10 + 1, n // 3 + 1, n // 2 + 1, n - 1, n} | {int(x) for x in np.linspace(1, n, 12)}
        for p in PS:
            around_mean = {int(n * p) + d for d in (-2, -1, 0, 1, 2, 5)}
            for k in sorted(k for k in ks | around_mean if 1 <= k <= n):
                yield k, n, float(p)


def _exact_tail(k: int, n: int, p: float) -> Fraction:
    """``P(K >= k)`` in rationals: ``p = a / b`` exactly (b a power of two), terms ``C(n, j) a^j (b - a)^(n - j)``."""
    a, b = Fraction(p).as_integer_ratio()
    c = b - a
    term, num = math.comb(n, k) * a**k * c ** (n - k), 0
    for j in range(k, n + 1):
        num += term
        if j < n:
            term = term * (n - j) * a // ((j + 1) * c)  # exact: the next term is an integer
    return Fraction(num, b**n)


def _old_log10_false_alarm(n_matched, n_predicted, n_detections, radius_px, area_px2, n_trials, n_given=0):
    """verify.log10_false_alarm as it was with scipy's betainc (the reference of the change)."""
    n_matched, n_predicted = n_matched - n_given, n_predicted - n_given
    if n_matched <= 0:
        return 0.0
    p = min(1.0, n_detections * np.pi * radius_px**2 / area_px2)
    n = max(n_predicted, n_matched)
    tail = float(betainc(n_matched, n - n_matched + 1, p)) if p < 1 else 1.0
    if tail <= 0.0:
        log_tail = (math.lgamma(n + 1) - math.lgamma(n_matched + 1) - math.lgamma(n - n_matched + 1)
                    + n_matched * math.log(p) + (n - n_matched) * np.log1p(-p)) / np.log(10)
    else:
        log_tail = math.log10(tail)
    return float(min(0.0, log_tail + math.log10(max(1, n_trials))))


def test_tail_matches_scipy_betainc_on_a_dense_grid():
    """Wherever scipy is accurate (its tails above 1e-280; below, Boost's ibeta loses digits, see the
    next test) the two agree to scipy's own error: a few 1e-13 in the worst case, 1e-16 typically."""
    rel = []
    for k, n, p in _grid():
        ref = float(betainc(k, n - k + 1, p))
        if ref >= 1e-280:
            rel.append(abs(binomial_tail(k, n, p) - ref) / ref)
    rel = np.array(rel)
    assert len(rel) > 7000
    assert rel.max() <= 1e-12
    assert np.median(rel) <= 1e-15


@pytest.mark.parametrize("seed", [0, 1])
def test_tail_is_exact_to_a_few_ulps(seed):
    """Against rational arithmetic: a few ulps at any magnitude down to the normal range's end
    (scipy there: 1e-13 at 1e-250, percent-level errors or 0.0 near 1e-300); a subnormal within one of
    its ulps (5e-324)."""
    rng = np.random.default_rng(seed)
    cases = [(1, 1, 0.3), (1, 3000, 1e-8), (3000, 3000, 0.999), (2999, 3000, 0.5), (1500, 3000, 0.5),
             (41, 64, 1e-8), (47, 69, 1.295025375176583e-07), (44, 57, 6.975310533911627e-08),
             (64, 100, 9.071775782684156e-06), (1001, 3000, 0.19753362134410302)]
    for _ in range(40):
        n = int(10 ** rng.uniform(0, math.log10(2000)))
        p = float(10 ** rng.uniform(-8, 0)) if rng.random() < 0.8 else float(1 - 10 ** rng.uniform(-8, -0.3))
        cases.append((int(rng.integers(1, n + 1)), n, min(p, 1 - 1e-16)))
    for k, n, p in cases:
        exact = _exact_tail(k, n, p)
        ours = binomial_tail(k, n, p)
        if exact >= sys.float_info.min:
            assert abs(Fraction(ours) - exact) <= 4e-15 * exact, (k, n, p)
        else:
            assert abs(Fraction(ours) - exact) <= Fraction(5e-324), (k, n, p)


def test_edges():
    assert binomial_tail(1, 1, 0.25) == 0.25
    assert binomial_tail(3, 3, 0.5) == 0.125
    assert binomial_tail(1, 10, 0.0) == 0.0 and binomial_tail(5, 10, 1.0) == 1.0 and binomial_tail(5, 10, 1.5) == 1.0
    assert binomial_tail(1, 5, 1e-8) == pytest.approx(-math.expm1(5 * math.log1p(-1e-8)), rel=1e-15)
    assert binomial_tail(1000, 1000, 1e-8) == 0.0  # 1e-8000
    assert binomial_tail(1000, 1000, 1 - 1e-8) == pytest.approx(math.exp(1000 * math.log1p(-1e-8)), rel=1e-14)
    # the terms of a distribution sum to 1, and the tail falls by one term from k to k + 1
    for n, p in ((30, 0.2), (1000, 0.01), (2500, 0.6)):
        terms = [binomial_term(j, n, p) for j in range(n + 1)]
        assert math.fsum(terms) == pytest.approx(1.0, abs=4e-15)
        for k in range(1, n, max(1, n // 17)):
            assert binomial_tail(k, n, p) - binomial_tail(k + 1, n, p) == pytest.approx(terms[k], rel=1e-12, abs=1e-15)


def test_array_form_is_the_scalar_form():
    k = np.array([1, 5, 30, 64, 3000, 2, 7])
    n = np.array([1, 40, 1000, 64, 3000, 2, 9])
    p = np.array([0.3, 1e-3, 2e-5, 1e-7, 0.999, 1.0, 0.0])
    many = binomial_tail_many(k, n, p)
    assert many.shape == k.shape
    assert many.tolist() == [binomial_tail(a, b, c) for a, b, c in zip(k.tolist(), n.tolist(), p.tolist())]


def test_log10_false_alarm_unchanged_and_its_underflow_fallback():
    """log10_false_alarm as with scipy within 1e-12 where scipy's tail is accurate (above 1e-250); where
    both tails are 0.0 the same log form; below 1e-250, where scipy loses digits (up to 10 % near 1e-300)
    or gives 0.0 early (true tails to 1e-306), the exact value."""
    rng = np.random.default_rng(3)
    n_cases = n_fallback = 0
    for _ in range(3000):
        n_pred = int(rng.integers(3, 400))
        n_matched = int(rng.integers(1, n_pred + 1))
        n_det = int(rng.integers(5, 400))
        radius, area = float(rng.uniform(0.5, 5.0)), float(10 ** rng.uniform(5, 7.5))
        trials = int(rng.integers(1, 5000))
        new = log10_false_alarm(n_matched, n_pred, n_det, radius, area, trials)
        old = _old_log10_false_alarm(n_matched, n_pred, n_det, radius, area, trials)
        p = min(1.0, n_det * np.pi * radius**2 / area)
        ref_tail = float(betainc(n_matched, n_pred - n_matched + 1, p)) if p < 1 else 1.0
        n_cases += 1
        if ref_tail >= 1e-250:
            assert abs(new - old) <= 1e-12
        elif binomial_tail(n_matched, n_pred, p) == 0.0:
            n_fallback += 1
            assert ref_tail == 0.0 and new == old  # the same log form
        else:  # scipy inaccurate or 0.0 here: compare with the exact tail
            exact = _exact_tail(n_matched, n_pred, p)
            shift = exact.denominator.bit_length() - exact.numerator.bit_length()  # exact * 2^shift ~ 1
            exact_log10 = min(0.0, math.log10(exact * 2**shift) - shift * math.log10(2) + math.log10(trials))
            # a subnormal tail has fewer digits (one ulp is 5e-324): its log10 is only that close
            assert abs(new - exact_log10) <= (1e-12 if exact >= sys.float_info.min else 0.5)
    assert n_fallback > 100 and n_cases == 3000


def test_batch_form_is_the_scalar_form():
    n_matched = np.array([0, 3, 12, 40, 200, 25])
    n_pred = np.array([0, 10, 30, 60, 220, 400])
    n_det = np.array([10, 50, 100, 30, 300, 500])
    radius = np.array([1.0, 2.0, 1.5, 3.0, 2.5, 40.0])
    area = np.full(6, 2.0e6)
    many = _log10_false_alarm_many(n_matched, n_pred, n_det, radius, area)
    assert many.tolist() == [log10_false_alarm(int(a), int(b), int(c), float(d), float(e), 1, 0)
                             for a, b, c, d, e in zip(n_matched, n_pred, n_det, radius, area)]
    # nothing matched; a tail that underflows (the log form); p >= 1
    assert many[0] == 0.0 and many[4] < -300 and many[5] == 0.0


def test_a_nan_probability_gives_nan_as_scipy():
    import math

    from scipy.special import betainc

    from dzc.identification.binomial import binomial_tail

    assert math.isnan(binomial_tail(3, 10, float("nan"))) and math.isnan(float(betainc(3, 8, float("nan"))))
