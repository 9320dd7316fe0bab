"""The binomial tail ``P(K >= k)``, ``K ~ Binomial(n, p)``, in double precision without scipy.

The verification's false-alarm probability is the regularised incomplete beta ``I_p(k, n - k + 1)``
with integer arguments, which is this tail. scipy's ``betainc`` would cost its import (about 0.2 s,
a fifth of a cycle) for one formula; here the tail is a short sum of binomial terms.

The largest term, ``C(n, k) p^k (1 - p)^(n - k)``, is the one that needs care: through logs
(``lgamma(n + 1) - lgamma(k + 1) - ...``, or ``k log p``) its relative error would be about
``|log(term)|`` ulps or ``n log n`` ulps (1e-13 for a term of 1e-300). Here it is a product of
``pow`` of exact doubles (``n``, ``k``, ``n - k``, ``p``, each ``pow`` rounding once whatever the size
of the result), Stirling's error terms and the exact rounding error of ``1 - p``, with the binary
exponents kept apart so that nothing overflows or underflows on the way: a few ulps, whatever the
magnitude. Results below the normal range come out subnormal, then 0.0, as scipy's do (scipy's own,
Boost's ``ibeta``, lose digits below about 1e-250 and can be 0.0 from about 1e-306: there these are the
exact ones; the verification's log form for a tail of 0.0 is unchanged)."""

from __future__ import annotations

import math

import numpy as np

#: ``stirlerr(j) = log(j!) - (j + 1/2) log(j) + j - log(2 pi) / 2`` for j = 0..15 (from 60-digit
#: decimals; the series below is not accurate there). stirlerr(0) is never used.
_STIRLERR = (0.0, 0.08106146679532726, 0.0413406959554093, 0.02767792568499834, 0.020790672103765093,
             0.016644691189821193, 0.013876128823070748, 0.01189670994589177, 0.010411265261972096,
             0.009255462182712733, 0.00833056343336287, 0.007573675487951841, 0.00694284010720953,
             0.006408994188004207, 0.0059513701127588475, 0.005554733551962801)
_S0, _S1, _S2, _S3, _S4 = 1 / 12, 1 / 360, 1 / 1260, 1 / 1680, 1 / 1188
_2PI = 2 * math.pi
#: the sums stop when a term falls below this fraction of the sum (an eighth of the machine epsilon)
_EPS = 2.0**-55
#: the smallest power of a mantissa taken in one step (a product of three stays in range)
_TINY = 2.0**-1000


def _stirlerr(j: int) -> float:
    """``log(j!) - log(sqrt(2 pi j) (j/e)^j)``: a table to 15, the Stirling series beyond (truncated
    where its next term is below 1e-16, as in Loader's code)."""
    if j <= 15:
        return _STIRLERR[j]
    jj = float(j) * j
    if j > 500:
        return (_S0 - _S1 / jj) / j
    if j > 80:
        return (_S0 - (_S1 - _S2 / jj) / jj) / j
    if j > 35:
        return (_S0 - (_S1 - (_S2 - _S3 / jj) / jj) / jj) / j
    return (_S0 - (_S1 - (_S2 - (_S3 - _S4 / jj) / jj) / jj) / jj) / j


def _pow_split(x: float, e: int) -> tuple[float, int]:
    """``x**e`` (``x > 0``, ``e >= 0``) as ``(mantissa, exponent)``: ``pow`` of ``x``'s mantissa, in
    steps of 1000 that neither underflow nor overflow (pow rounds once per step, whatever the size)."""
    f, ex = math.frexp(x)
    exponent = ex * e
    mantissa = 1.0
    while e > 0:
        step = 1000 if e > 1000 else e
        mantissa, ee = math.frexp(mantissa * math.pow(f, step))
        exponent += ee
        e -= step
    return mantissa, exponent


#: j -> (mantissa, exponent, stirlerr(j)) of j^j, filled as calls come (a frame's n and k recur)
_FACTORS: dict[int, tuple[float, int, float]] = {}


def _factors(j: int) -> tuple[float, int, float]:
    """``j^j`` as ``(mantissa, exponent)`` and ``stirlerr(j)``, remembered in :data:`_FACTORS`."""
    out = _FACTORS[j] = (*_pow_split(float(j), j), _stirlerr(j))
    return out


def binomial_term(k: int, n: int, p: float) -> float:
    """``P(K = k) = C(n, k) p^k (1 - p)^(n - k)`` for ``K ~ Binomial(n, p)``, ``0 <= k <= n``,
    ``0 < p < 1``, to a few ulps (subnormal, then 0.0, below the normal range).

    ``C(n, k) = sqrt(n / (2 pi k m)) exp(stirlerr(n) - stirlerr(k) - stirlerr(m)) n^n / (k^k m^m)``
    (``m = n - k``; Stirling's formula with its error terms): every power is ``pow`` of an exact
    double, and ``1 - p``, rounded, is corrected by its exact rounding error ``dq``.
    """
    if k == n:
        return math.pow(p, n)
    m = n - k
    q = 1.0 - p
    dq = (1.0 - q) - p  # exact (Sterbenz): 1 - p == q + dq
    if k == 0:
        mq, eq = _pow_split(q, m)
        return math.ldexp(mq * math.exp(m * dq / q), eq)
    # the factors of n, k and m: j^j (mantissa, exponent) and stirlerr(j), the same for every p
    fn, en, sn = _FACTORS.get(n) or _factors(n)
    fk, ek, sk = _FACTORS.get(k) or _factors(k)
    fm, em, sm = _FACTORS.get(m) or _factors(m)
    fp, ep = math.frexp(p)
    pp = math.pow(fp, k)
    fp, ep = (pp, ep * k) if pp >= _TINY else _pow_split(p, k)  # (the pow of a mantissa >= 2^-1000: in range)
    fq, eq = math.frexp(q)
    pq = math.pow(fq, m)
    fq, eq = (pq, eq * m) if pq >= _TINY else _pow_split(q, m)
    a, ea = math.frexp(fp * (fn / (fk * fm)))  # (a product of two in [2^-1000, 4] stays in range)
    mantissa = a * fq
    exponent = ea + ep + eq + en - ek - em
    scale = math.sqrt(n / (_2PI * k * m)) * math.exp(sn - sk - sm + m * dq / q)
    return math.ldexp(scale * mantissa, exponent)


def binomial_tail(k: int, n: int, p: float) -> float:
    """``P(K >= k)`` for ``K ~ Binomial(n, p)``: scipy's ``betainc(k, n - k + 1, p)``.

    Parameters
    ----------
    k : int
        Successes, ``1 <= k <= n``.
    n : int
        Trials.
    p : float
        Probability of a success, ``0 <= p <= 1``.

    Returns
    -------
    float
        The tail, to a few ulps; subnormal, then 0.0, where it underflows.

    Notes
    -----
    Above the mean (``k > n p``) the terms fall from ``k`` on: they are summed upward from the
    largest, each from the last by ``(n - j) / (j + 1) * p / (1 - p)``. At or below it the tail is at
    least 1/2 (the median is ``floor(n p)`` or ``ceil(n p)``), so ``1 - P(K <= k - 1)`` loses nothing,
    and those terms fall from ``k - 1`` downward.
    """
    k, n, p = int(k), int(n), float(p)
    if p != p:  # NaN, as scipy's betainc (a tail of 0 would say "cannot be chance")
        return p
    if p <= 0.0:
        return 0.0
    if p >= 1.0:
        return 1.0
    if k > n * p:
        t = binomial_term(k, n, p)
        ratio = p / (1.0 - p)
        total = t
        j = k
        while j < n:
            t *= (n - j) * ratio / (j + 1)
            total += t
            if t <= total * _EPS:
                break
            j += 1
        return min(total, 1.0)
    t = binomial_term(k - 1, n, p)
    ratio = (1.0 - p) / p
    total = t
    j = k - 1
    while j > 0:
        t *= j * ratio / (n - j + 1)
        total += t
        if t <= total * _EPS:
            break
        j -= 1
    return max(0.0, 1.0 - total)


def binomial_tail_many(k, n, p) -> np.ndarray:
    """:func:`binomial_tail` of each element of broadcast arrays ``k``, ``n`` (integers) and ``p``.

    A frame's worth of calls (a cycle's ~16 frames): one scalar call each is cheaper than a
    vectorised sum of varying length, and gives bit for bit the scalar function's results.
    """
    k, n, p = np.broadcast_arrays(np.asarray(k), np.asarray(n), np.asarray(p, float))
    out = [binomial_tail(int(a), int(b), c) for a, b, c in zip(k.ravel().tolist(), n.ravel().tolist(),
                                                            p.ravel().tolist())]
    return np.array(out, float).reshape(k.shape)
