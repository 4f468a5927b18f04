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


def wilson(k: int, n: int) -> tuple[float, float]:
    """The 95 % Wilson score interval of a fraction ``k / n`` (``(nan, nan)`` for n = 0)."""
    if n <= 0:
        return math.nan, math.nan
    p, z2 = k / n, Z975 ** 2
    centre = (p + z2 / (2 * n)) / (1 + z2 / n)
    half = Z975 * math.sqrt(p * (1 - p) / n + z2 / (4 * n * n)) / (1 + z2 / n)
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
