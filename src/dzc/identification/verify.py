"""Verification of a frame solution: how likely is the match by chance?"""

from __future__ import annotations

import math

import numpy as np

from .binomial import binomial_tail


def log10_false_alarm(n_matched: int, n_predicted: int, n_detections: int, radius_px: float, area_px2: float,
                      n_trials: int, n_given: int = 0) -> float:
    """log10 of the probability that a wrong solution matches ``n_matched`` stars by chance.

    Each of ``n_predicted`` catalog stars falls near one of ``n_detections``
    uniformly scattered detections with probability
    ``p = n_detections * pi * radius^2 / area`` (the density of the frame's
    detections: a deep field of hundreds of detections needs more matches); the
    tail of the binomial ``P(K >= n_matched)`` (regularised incomplete beta) is
    multiplied by the number of hypotheses tested (a Bonferroni trials factor).
    ``n_given`` matches were fixed by the hypothesis itself (a triangle's three
    stars match by construction): they count neither as matched nor as predicted.
    """
    n_matched, n_predicted = n_matched - n_given, n_predicted - n_given
    if n_matched <= 0:
        return 0.0
    p = min(1.0, n_detections * np.pi * radius_px**2 / area_px2)
    n = max(n_predicted, n_matched)
    tail = binomial_tail(n_matched, n, p)  # (scipy's betainc(n_matched, n - n_matched + 1, p))
    if tail <= 0.0:
        # underflow: use the leading binomial term in logs
        from math import lgamma, log

        log_tail = (lgamma(n + 1) - lgamma(n_matched + 1) - lgamma(n - n_matched + 1)
                    + n_matched * log(p) + (n - n_matched) * np.log1p(-p)) / np.log(10)
    else:
        log_tail = math.log10(tail)  # (Python floats: math.log10, without numpy's scalar machinery)
    return float(min(0.0, log_tail + math.log10(max(1, n_trials))))
