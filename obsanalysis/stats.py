"""Small statistics for seed ensembles.

* :func:`mean_ci`: mean with a two-sided 95 % Student-t interval (any sign);
* :func:`positive_mean_ci`: mean of a positive quantity (an error norm) with a 95 %
  interval that never leaves the positive axis: a t-interval on the logarithm, for the
  arithmetic mean of a log-normal (the "modified Cox" interval, Zhou & Gao 1997);
* :func:`paired_difference`: the paired differences ``a_s - factor * b_s`` over seeds
  ``s`` and the t-interval of their mean, on which the claims are judged;
* :func:`wilson`: the Wilson score interval of a fraction (e.g. diverged runs);
* :func:`pareto_mask`, :func:`weighted_objective`, :func:`weighted_argmin`: the Pareto set
  and the weighted-sum minimiser of points to be made small in every coordinate, and
  :func:`front_points`, :func:`front_weights`: the trade-off of a sweep point (mean
  tracking error, mean estimation error) as such points. One implementation, for the
  sweeps (:func:`obsanalysis.study.sweep.front`) and the report's fronts alike.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Mapping, Sequence

import numpy as np

# two-sided 95 % Student-t quantiles t_{0.975, df}; beyond the table the normal 1.95996
_T975 = {1: 12.7062, 2: 4.3027, 3: 3.1824, 4: 2.7764, 5: 2.5706, 6: 2.4469, 7: 2.3646,
         8: 2.3060, 9: 2.2622, 10: 2.2281, 11: 2.2010, 12: 2.1788, 13: 2.1604, 14: 2.1448,
         15: 2.1314, 16: 2.1199, 17: 2.1098, 18: 2.1009, 19: 2.0930, 20: 2.0860, 21: 2.0796,
         22: 2.0739, 23: 2.0687, 24: 2.0639, 25: 2.0595, 26: 2.0555, 27: 2.0518, 28: 2.0484,
         29: 2.0452, 30: 2.0423, 40: 2.0211, 60: 2.0003, 120: 1.9799}
Z975 = 1.959964


def t975(df: int) -> float:
    """The 0.975 quantile of Student's t with ``df`` degrees of freedom (table, 4 digits)."""
    if df < 1:
        raise ValueError("df must be >= 1")
    if df in _T975:
        return _T975[df]
    keys = sorted(_T975)
    if df > keys[-1]:
        return 1.95996 + (_T975[120] - 1.95996) * 120 / df  # ~1/df decay to the normal
    lo = max(k for k in keys if k < df)
    hi = min(k for k in keys if k > df)
    # interpolate linearly in 1/df, the usual rule for t tables
    w = (1 / lo - 1 / df) / (1 / lo - 1 / hi)
    return _T975[lo] + w * (_T975[hi] - _T975[lo])


def _finite(values) -> np.ndarray:
    return np.asarray([x for x in values if x is not None and math.isfinite(x)], float)


def mean_ci(values) -> tuple[float, float, float]:
    """Mean and two-sided 95 % t interval of ``values`` (degenerate for one value)."""
    v = _finite(values)
    if v.size == 0:
        return math.nan, math.nan, math.nan
    m = float(v.mean())
    if v.size == 1:
        return m, m, m
    half = t975(v.size - 1) * float(v.std(ddof=1)) / math.sqrt(v.size)
    return m, m - half, m + half


def positive_mean_ci(values) -> tuple[float, float, float]:
    """Mean of a positive quantity and a 95 % interval inside ``(0, inf)``.

    With ``y = log(values)`` (mean ``ybar``, variance ``s2``, ``n`` values) the interval
    is ``exp(ybar + s2/2 +- t_{0.975,n-1} sqrt(s2/n + s2^2 / (2 (n-1))))``: the t-interval
    of the log of a log-normal's arithmetic mean (modified Cox method; X.-H. Zhou and
    S. Gao, Statistics in Medicine 16, 1997). Both ends are positive by construction, and
    for skewed samples (one seed whose estimate diverged) the interval stretches upwards
    instead of below zero as the plain t-interval does. The returned mean is the sample's
    arithmetic mean. Values that are not positive make the log undefined: then the plain
    t-interval is returned with its lower end clipped at 0.
    """
    v = _finite(values)
    m, lo, hi = mean_ci(v)
    if v.size <= 1:  # no values, or one: the degenerate interval of mean_ci
        return m, lo, hi
    if np.any(v <= 0):
        return m, max(lo, 0.0), hi
    y = np.log(v)
    n, ybar, s2 = v.size, float(y.mean()), float(y.var(ddof=1))
    half = t975(n - 1) * math.sqrt(s2 / n + s2 ** 2 / (2 * (n - 1)))
    centre = ybar + s2 / 2
    return m, math.exp(centre - half), math.exp(centre + half)


def paired_difference(a, b, factor: float = 1.0) -> dict:
    """Paired differences ``d_s = a_s - factor * b_s`` and the 95 % t-interval of their mean.

    ``a`` and ``b`` hold one value per seed, in the same seed order (a seed whose value is
    missing or not finite in either is left out). Returns ``{"n", "mean", "ci95",
    "sign"}``: ``sign`` is ``+1`` when the interval lies above zero, ``-1`` when it lies
    below, ``0`` when it contains zero (or fewer than two seeds: no noise estimate).
    """
    pairs = [(x, y) for x, y in zip(a, b) if x is not None and y is not None
             and math.isfinite(x) and math.isfinite(y)]
    d = [x - factor * y for x, y in pairs]
    m, lo, hi = mean_ci(d)
    sign = 0
    if len(d) >= 2:
        sign = 1 if lo > 0 else -1 if hi < 0 else 0
    return {"n": len(d), "mean": m, "ci95": [lo, hi], "sign": sign, "values": d}


def wilson(k: int, n: int, z: float = Z975) -> tuple[float, float]:
    """The 95 % Wilson score interval of a fraction ``k / n`` (``(nan, nan)`` for n = 0);
    another level with ``z`` its two-sided normal quantile (:func:`z_quantile`)."""
    if n <= 0:
        return math.nan, math.nan
    p, z2 = k / n, z ** 2
    centre = (p + z2 / (2 * n)) / (1 + z2 / n)
    half = z * math.sqrt(p * (1 - p) / n + z2 / (4 * n * n)) / (1 + z2 / n)
    return max(0.0, centre - half), min(1.0, centre + half)


# -- trade-offs: Pareto set and weighted objective ------------------------------------------

FRONT_KEYS = ("tracking_mean", "estimation_mean")
"""The coordinates of a sweep's front point (a dict of ``sweep.json`` ``points``)."""
FRONT_WEIGHTS = ("tracking", "estimation")
"""The names of the weights of :data:`FRONT_KEYS`, in that order (``--weights``)."""


def _points(points) -> np.ndarray:
    P = np.asarray(points, dtype=float)
    if P.size == 0:
        return P.reshape(len(P), 0)
    if P.ndim != 2:
        raise ValueError(f"points must be a sequence of coordinate tuples, shape (n, k), "
                         f"not an array of shape {P.shape}")
    return P


def pareto_mask(points) -> np.ndarray:
    """Which points no other point dominates, smaller being better in every coordinate.

    Point ``j`` dominates point ``i`` when ``points[j] <= points[i]`` in every coordinate
    and ``<`` in at least one.

    Parameters
    ----------
    points : array_like, shape (n, k)
        One row per point.

    Returns
    -------
    numpy.ndarray of bool, shape (n,)
        True for the Pareto-optimal points.

    Notes
    -----
    Equal points do not dominate each other, so every copy of a tied optimal point is
    kept. A point with a coordinate that is not finite (NaN, a missing mean, or +-inf)
    takes no part: it is not optimal and dominates no other point.

    Examples
    --------
    >>> pareto_mask([(1, 5), (2, 2), (3, 3), (5, 1)]).tolist()
    [True, True, False, True]
    """
    P = _points(points)
    finite = np.isfinite(P).all(axis=1)
    F = P[finite]
    out = np.zeros(len(P), dtype=bool)
    for i in np.flatnonzero(finite):
        x = P[i]
        out[i] = not bool(np.any(np.all(F <= x, axis=1) & np.any(F < x, axis=1)))
    return out


def weighted_objective(points, weights) -> np.ndarray:
    """The weighted sums ``sum_j weights[j] * points[i, j]`` of each point.

    Parameters
    ----------
    points : array_like, shape (n, k)
    weights : array_like, shape (k,)

    Returns
    -------
    numpy.ndarray, shape (n,)
        NaN where a coordinate is NaN (or a zero weight meets an infinite coordinate).
    """
    P = _points(points)
    w = np.asarray(weights, dtype=float).reshape(-1)
    if P.shape[1] not in (0, w.size):
        raise ValueError(f"{w.size} weights for points of {P.shape[1]} coordinates")
    if P.shape[1] == 0:
        return np.zeros(len(P))
    return (P * w).sum(axis=1)


def weighted_argmin(points, weights) -> int | None:
    """The index of the point of smallest :func:`weighted_objective`.

    Parameters
    ----------
    points : array_like, shape (n, k)
    weights : array_like, shape (k,)

    Returns
    -------
    int or None
        The first such point when several tie; points whose objective is not finite are
        skipped; None when no point is left.
    """
    obj = weighted_objective(points, weights)
    ok = np.flatnonzero(np.isfinite(obj))
    if ok.size == 0:
        return None
    return int(ok[np.argmin(obj[ok])])


def front_points(points: Sequence[Mapping]) -> np.ndarray:
    """The :data:`FRONT_KEYS` (mean tracking error, mean estimation error) of sweep points.

    Parameters
    ----------
    points : sequence of dict
        Front points of a sweep (``sweep.json`` ``points``).

    Returns
    -------
    numpy.ndarray, shape (n, 2)
        NaN where a point has no such mean (no finished run).
    """
    def value(p, key):
        v = p.get(key)
        try:
            return math.nan if v is None else float(v)
        except (TypeError, ValueError):
            return math.nan
    return np.array([[value(p, k) for k in FRONT_KEYS] for p in points],
                    dtype=float).reshape(len(points), len(FRONT_KEYS))


def front_weights(weights: Mapping) -> np.ndarray:
    """The weights of :data:`FRONT_KEYS` from ``{"tracking": w_t, "estimation": w_e}``.

    A weight not given is 1, so ``{}`` weighs both errors equally.
    """
    return np.array([float(weights.get(k, 1.0)) for k in FRONT_WEIGHTS])

# -- claims judging: p-values, Holm, power, divergence mixtures ------------------------
# (paper_tables.json "judging": an intersection-union test for "holds", a Holm-corrected
# union for "does not hold", the divergence fraction apart from the converged runs)
#
# * :func:`t_p_value`, :func:`t_quantile`, :func:`z_quantile`: Student-t and normal tails
#   at any level (integer degrees of freedom; no SciPy), vectorised over the statistic;
# * :func:`t_interval`: :func:`mean_ci` at any confidence level, with the p-value of zero;
# * :func:`holm`: Holm's step-down over a family of p-values, vectorised over replications;
# * :func:`score_p_value`: the two-sided score test of a fraction (the test the Wilson
#   interval inverts);
# * :func:`t_power`, :func:`seeds_needed`: power of the paired t test at an effect size
#   and the smallest seed count reaching a target power;
# * :func:`split_divergence`: the divergence fraction (Wilson) and the converged runs'
#   mean with its positive interval, reported apart.


def _t_abs_cdf(t, df: int) -> np.ndarray:
    """``P(|T| <= |t|)`` for Student's t with integer ``df`` (Abramowitz & Stegun 26.7.3-4).

    A finite series in ``theta = atan(|t| / sqrt(df))``: exact for integer ``df``, no
    special functions; vectorised over ``t``.
    """
    x = np.abs(np.asarray(t, dtype=float))
    theta = np.arctan(x / math.sqrt(df))
    c, s = np.cos(theta), np.sin(theta)
    c2 = c * c
    if df % 2:  # odd: (2/pi) (theta + sin cos (1 + 2/3 cos^2 + 2*4/(3*5) cos^4 + ...))
        total = np.zeros_like(theta)
        if df > 1:
            term = c.copy()
            total = term.copy()
            for k in range(1, (df - 3) // 2 + 1):
                term = term * c2 * (2 * k) / (2 * k + 1)
                total = total + term
        return np.clip(2 / math.pi * (theta + s * total), 0.0, 1.0)
    term = np.ones_like(theta)  # even: sin (1 + 1/2 cos^2 + 1*3/(2*4) cos^4 + ...)
    total = term.copy()
    for k in range(1, (df - 2) // 2 + 1):
        term = term * c2 * (2 * k - 1) / (2 * k)
        total = total + term
    return np.clip(s * total, 0.0, 1.0)


def _t_abs_cdf_at_angle(theta: float, df: int) -> float:
    """:func:`_t_abs_cdf` at ``|t| = sqrt(df) tan(theta)``, in plain floats (bisection)."""
    c, s = math.cos(theta), math.sin(theta)
    c2 = c * c
    if df % 2:
        total, term = (c, c) if df > 1 else (0.0, 0.0)
        for k in range(1, (df - 3) // 2 + 1):
            term *= c2 * (2 * k) / (2 * k + 1)
            total += term
        return 2 / math.pi * (theta + s * total)
    total = term = 1.0
    for k in range(1, (df - 2) // 2 + 1):
        term *= c2 * (2 * k - 1) / (2 * k)
        total += term
    return s * total


def t_p_value(t, df: int):
    """Two-sided p-value ``P(|T_df| >= |t|)``; an array for an array ``t``."""
    if int(df) != df or df < 1:
        raise ValueError("df must be an integer >= 1")
    p = 1.0 - _t_abs_cdf(t, int(df))
    return float(p) if np.ndim(p) == 0 else p


def z_quantile(confidence: float) -> float:
    """The two-sided normal quantile ``z`` with ``P(|Z| <= z) = confidence``."""
    from statistics import NormalDist

    return NormalDist().inv_cdf(0.5 + confidence / 2)


def t_quantile(confidence: float, df: int) -> float:
    """The two-sided Student-t quantile ``t`` with ``P(|T_df| <= t) = confidence``.

    Bisection on the exact distribution function for ``df <= 200`` (to 1e-12 in the
    angle), the Cornish-Fisher expansion in ``1/df`` beyond (error below 1e-6 there).
    """
    if not 0 < confidence < 1:
        raise ValueError("confidence must lie in (0, 1)")
    if int(df) != df or df < 1:
        raise ValueError("df must be an integer >= 1")
    df = int(df)
    if df > 200:
        z = z_quantile(confidence)
        g1 = (z ** 3 + z) / 4
        g2 = (5 * z ** 5 + 16 * z ** 3 + 3 * z) / 96
        g3 = (3 * z ** 7 + 19 * z ** 5 + 17 * z ** 3 - 15 * z) / 384
        return z + g1 / df + g2 / df ** 2 + g3 / df ** 3
    return _t_quantile(float(confidence), df)


@functools.lru_cache(maxsize=4096)
def _t_quantile(confidence: float, df: int) -> float:
    lo, hi = 0.0, math.pi / 2
    for _ in range(60):
        mid = (lo + hi) / 2
        if _t_abs_cdf_at_angle(mid, df) < confidence:
            lo = mid
        else:
            hi = mid
    return math.sqrt(df) * math.tan((lo + hi) / 2)


def t_interval(values, confidence: float = 0.95) -> dict:
    """Mean, sample standard deviation, two-sided t-interval at ``confidence`` and the
    two-sided p-value of a zero mean, of the finite ``values``.

    With fewer than two values there is no noise estimate: the interval is the mean
    itself and the p-value 1. With a zero standard deviation the p-value is 0 unless the
    mean is 0 too.
    """
    v = _finite(values)
    n = int(v.size)
    if n == 0:
        return {"n": 0, "mean": math.nan, "sd": math.nan, "ci": [math.nan, math.nan],
                "p": 1.0}
    m = float(v.mean())
    if n == 1:
        return {"n": 1, "mean": m, "sd": math.nan, "ci": [m, m], "p": 1.0}
    sd = float(v.std(ddof=1))
    se = sd / math.sqrt(n)
    half = t_quantile(confidence, n - 1) * se
    if se == 0:
        p = 1.0 if m == 0 else 0.0
    else:
        p = t_p_value(m / se, n - 1)
    return {"n": n, "mean": m, "sd": sd, "ci": [m - half, m + half], "p": float(p)}


def holm(pvalues, alpha: float = 0.05) -> dict:
    """Holm's step-down procedure over the last axis of ``pvalues`` (a family of ``m``).

    Sort the p-values ascending; the ``k``-th smallest (``k = 1..m``) is tested at level
    ``alpha / (m - k + 1)``; reject the sorted hypotheses up to the first that is not
    below its level, none after it. The family-wise error is at most ``alpha`` for any
    dependence between the tests (Holm 1979). Leading axes are independent replications
    (the simulation tests call it on thousands at once).

    Returns ``{"rejected", "level", "adjusted"}`` in the input order: whether each is
    rejected, the level its rank is tested at (a p-value equal to it is not below it: the
    interval at that level then just touches zero), and Holm's adjusted p-value
    ``max_{j <= k} min(1, (m - j + 1) p_(j))``, below ``alpha`` exactly for the rejected.
    """
    p = np.asarray(pvalues, dtype=float)
    scalar_family = p.ndim == 1
    p2 = p.reshape(-1, p.shape[-1]) if p.ndim else p.reshape(1, 1)
    m = p2.shape[1]
    order = np.argsort(p2, axis=1, kind="stable")
    ps = np.take_along_axis(p2, order, axis=1)
    levels_sorted = alpha / (m - np.arange(m))
    below = ps < levels_sorted
    rejected_sorted = np.cumprod(below, axis=1).astype(bool)
    adjusted_sorted = np.maximum.accumulate(np.minimum(1.0, (m - np.arange(m)) * ps), axis=1)
    rejected, level, adjusted = (np.empty_like(rejected_sorted), np.empty_like(ps),
                                 np.empty_like(ps))
    np.put_along_axis(rejected, order, rejected_sorted, axis=1)
    np.put_along_axis(level, order, np.broadcast_to(levels_sorted, ps.shape), axis=1)
    np.put_along_axis(adjusted, order, adjusted_sorted, axis=1)
    shape = p.shape if p.ndim else (1,)
    out = {"rejected": rejected.reshape(shape), "level": level.reshape(shape),
           "adjusted": adjusted.reshape(shape)}
    if scalar_family:
        return {k: v.tolist() for k, v in out.items()}
    return out


def score_p_value(k: int, n: int, p0: float = 0.5) -> float:
    """Two-sided p-value of the score test of a fraction ``k / n`` against ``p0``.

    Its acceptance region is the Wilson interval's: the 95 % Wilson interval excludes
    ``p0`` exactly when this p-value is below 0.05.
    """
    from statistics import NormalDist

    if n <= 0:
        return 1.0
    z = abs(k / n - p0) / math.sqrt(p0 * (1 - p0) / n)
    return 2 * (1 - NormalDist().cdf(z))


def t_power(effect: float, n: int, alpha: float = 0.05) -> float:
    """Power of the two-sided paired t test at level ``alpha`` to find a mean difference
    on the side of ``effect`` (mean / sd of the differences) with ``n`` seeds.

    The noncentral t's tail by the normal approximation
    ``Phi((effect sqrt(n) - t_c (1 - 1/(4 df))) / sqrt(1 + t_c^2 / (2 df)))``
    (``t_c`` the two-sided critical value, ``df = n - 1``); the opposite tail is left
    out. Negative ``effect`` gives the power on the negative side: call it with the
    effect in the direction you want to detect.
    """
    from statistics import NormalDist

    if n < 2 or math.isnan(effect):
        return 0.0
    if math.isinf(effect):
        return 1.0 if effect > 0 else 0.0
    df = n - 1
    tc = t_quantile(1 - alpha, df)
    z = (effect * math.sqrt(n) - tc * (1 - 1 / (4 * df))) / math.sqrt(1 + tc * tc / (2 * df))
    return NormalDist().cdf(z)


def seeds_needed(power_of_n, target: float = 0.8, n_max: int = 10_000,
                 n_min: int = 2) -> int | None:
    """The smallest ``n`` in ``[n_min, n_max]`` with ``power_of_n(n) >= target`` (None if
    none). ``power_of_n`` should not decrease with ``n`` (doubling, then bisection).
    """
    n_min = max(2, int(n_min))
    if n_min > n_max or power_of_n(n_max) < target:
        return None
    hi = n_min
    while hi < n_max and power_of_n(hi) < target:
        hi = min(2 * hi, n_max)
    lo = max(n_min, hi // 2)
    if power_of_n(lo) >= target:
        return lo
    while hi - lo > 1:  # power(lo) < target <= power(hi)
        mid = (lo + hi) // 2
        if power_of_n(mid) >= target:
            hi = mid
        else:
            lo = mid
    return hi


def split_divergence(values, diverged) -> dict:
    """The statistics of a mixture of converged and diverged runs, reported apart.

    ``values[s]`` a positive error norm of seed ``s`` and ``diverged[s]`` its EKF's
    divergence flag (None where unknown: counted as converged). Returns the divergence
    fraction ``k / n`` with its 95 % Wilson interval, and the mean of the converged runs
    with its positive 95 % interval (:func:`positive_mean_ci`); where every run diverged
    the mean and interval are those of the diverged runs (``basis`` says which). The
    plain interval over a mixture has no honest coverage with a few seeds (a sample of 8
    holds no diverged run with probability 0.34 at a 1-in-8 divergence rate); the
    coverage of these two is tested by simulation in ``tests/test_claims_stats.py``.
    """
    pairs = [(v, bool(f)) for v, f in zip(values, diverged)
             if v is not None and math.isfinite(v)]
    n = len(pairs)
    k = sum(f for _, f in pairs)
    conv = [v for v, f in pairs if not f]
    basis = "all runs" if k == 0 else "converged runs" if conv else "diverged runs"
    use = conv if conv else [v for v, _ in pairs]
    m, lo, hi = positive_mean_ci(use)
    return {"runs": n, "diverged": int(k), "fraction": k / n if n else None,
            "wilson95": list(wilson(k, n)) if n else None, "basis": basis,
            "used": len(use), "mean": m if use else None,
            "ci95": [lo, hi] if use else None,
            "mean_all": float(np.mean([v for v, _ in pairs])) if pairs else None}
