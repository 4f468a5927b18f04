"""The paper's qualitative claims (``paper_tables.json`` ``claims``), judged on seed ensembles.

A claim compares settings (alphas) of one table. Each is encoded here (:data:`SPECS`) as
a formula of elementary comparisons:

* :class:`Greater` ``row(alpha_a) > factor * row(alpha_b)`` (or ``> constant``), judged
  on the paired differences ``d_s = row_s(alpha_a) - factor * row_s(alpha_b)`` over the
  seeds ``s`` (the same seeds, hence the same noise, for every alpha);
* :class:`Diverges` "the EKF diverges at alpha" (most seeds), judged on the Wilson
  interval of the diverged fraction against 1/2;
* :class:`NoDivergence` "no EKF diverges at any alpha";

joined by :class:`All` and :class:`Any`. Following ``paper_tables.json`` ``judging``
(:data:`RULE`), every comparison gets a sign: ``+1`` when its 95 % interval lies on the
claimed side (for ``holds``: an intersection-union test, no correction), ``-1`` when,
after Holm's step-down over all the claim's comparisons (paired differences and
divergence fractions alike, family-wise error 5 %), it is rejected on the wrong side,
``0`` otherwise; ``All``/``Any`` combine signs as three-valued logic (``All``: -1 if any
is -1, +1 if all are +1; ``Any`` the dual), and the claim's verdict is ``holds`` (+1),
``does not hold`` (-1) or ``within noise`` (0). An ``Any`` of two branches (C6) may hold
by either, so its false ``holds`` rate is at most twice one branch's 2.5 %, still 5 %.

Divergence is judged apart (the rule's "divergence fraction ... apart from the
statistics of the runs that did not"): a paired difference is taken over the seeds
whose EKF converged at both settings, and the divergence fraction of each setting is
reported beside the claim with its Wilson interval; C6, itself a claim about divergence
and its consequences, takes its rows over all seeds (``Greater.converged = False``).

With fewer than :data:`MIN_SEEDS` seeds the verdict is labelled provisional. Each claim
carries its power at the observed effect (the probability that the rule decides it,
taking the observed mean differences and spreads as the truth, the comparisons treated
as independent) and, when within noise, the seed count at which that power reaches
:data:`TARGET_POWER`. The same formula evaluated on one seed's numbers with strict
inequalities says whether the claim holds in that realisation; the fraction of seeds in
which it does is the claim's ``robustness``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ..stats import (
    holm,
    score_p_value,
    seeds_needed,
    t_interval,
    t_power,
    wilson,
    z_quantile,
)

ROWS = ("estimation_error_max", "estimation_error_mean", "tracking_error_min",
        "tracking_error_mean")
ROW_WORDS = {"estimation_error_max": "max estimation error",
             "estimation_error_mean": "mean estimation error",
             "tracking_error_min": "min tracking error",
             "tracking_error_mean": "mean tracking error",
             "path_deviation": "path deviation"}
UNITS = {"path_deviation": ""}  # rows are in metres; the deviation is a fraction
VERDICTS = {1: "holds", -1: "does not hold", 0: "within noise"}
NOT_JUDGED = "not judged"
PATH_THRESHOLD = 0.1  # C4: deviation from the straight line, fraction of the initial range
ALPHA = 0.05  # family-wise error of "does not hold"; "holds": each 95 % interval
MIN_SEEDS = 8  # paper_tables.json "judging": fewer seeds make a verdict provisional
TARGET_POWER = 0.8  # for the seeds needed to decide a "within noise" claim
MAX_SEEDS_NEEDED = 10_000  # beyond it: "more than"
RULE = {
    "name": "intersection-union test for 'holds', Holm-corrected union for 'does not hold'",
    "alpha": ALPHA, "min_seeds": MIN_SEEDS,
    "words": ("'holds' when the 95 % interval of every paired difference the claim rests "
              "on excludes zero on the claimed side (an intersection-union test: no "
              "correction needed); 'does not hold' when, after a Holm correction over the "
              "claim's comparisons (family-wise error 5 %), some comparison lies on the "
              "wrong side of zero; otherwise 'within noise'. Fewer than 8 seeds: "
              "provisional. Divergence is judged apart: the paired differences are over "
              "the seeds whose EKF converged at both settings (C6, a claim about "
              "divergence: over all seeds), the divergence fraction reported beside them "
              "with its Wilson interval."),
}


@dataclass(frozen=True)
class Greater:
    """``row(a) > factor * row(b)``; with ``b`` None, ``row(a) > constant``."""

    row: str
    a: float
    b: float | None = None
    factor: float = 1.0
    constant: float = 0.0
    converged: bool = True  # over the seeds whose EKF converged at a (and b) only

    def words(self) -> str:
        what = ROW_WORDS.get(self.row, self.row)
        if self.b is None:
            return f"{what} at α = {self.a:g} above {self.constant:g}"
        f = "" if self.factor == 1 else f"{self.factor:g} × "
        return f"{what}: α = {self.a:g} above {f}α = {self.b:g}"


@dataclass(frozen=True)
class Diverges:
    """The EKF diverges at alpha ``a`` (in more than half of the seeds)."""

    a: float

    def words(self) -> str:
        return f"the EKF diverges at α = {self.a:g}"


@dataclass(frozen=True)
class NoDivergence:
    """No EKF diverges at any alpha of the table."""

    def words(self) -> str:
        return "no EKF diverges at any α"


@dataclass(frozen=True)
class All:
    parts: tuple


@dataclass(frozen=True)
class Any:
    parts: tuple


def _falls(row, alphas):
    """``row`` falls strictly as alpha grows through ``alphas``."""
    return [Greater(row, a, b) for a, b in zip(alphas[:-1], alphas[1:])]


def _rises(row, alphas):
    return [Greater(row, b, a) for a, b in zip(alphas[:-1], alphas[1:])]


def _smallest_at(row, best, alphas):
    return [Greater(row, a, best) for a in alphas if a != best]


def spec(claim_id: str, alphas) -> All | None:
    """The formula of a claim for the table's ``alphas`` (ascending); None if not encoded.

    C1: min tracking error falls monotonically with alpha and the mean is smallest at
    0.5. C2: max and mean estimation error smallest at 0.5. C3: mean and max estimation
    error rise and mean tracking error falls with alpha. C4: the path at 0.5 deviates
    from the straight line by more than :data:`PATH_THRESHOLD` of the initial range. C5:
    max estimation error rises, mean tracking error falls. C6: at 0.5 (the EKF diverges
    or the mean estimation error is at least 10x each smaller alpha's) and the mean
    tracking error is at least 2x each smaller alpha's. C7: no divergence. C8: min and
    mean tracking error fall. C9: mean tracking error falls.
    """
    a = [float(x) for x in alphas]
    top = a[-1]
    if claim_id == "C1":
        return All(tuple(_falls("tracking_error_min", a)
                         + _smallest_at("tracking_error_mean", top, a)))
    if claim_id == "C2":
        return All(tuple(_smallest_at("estimation_error_max", top, a)
                         + _smallest_at("estimation_error_mean", top, a)))
    if claim_id == "C3":
        return All(tuple(_rises("estimation_error_mean", a) + _rises("estimation_error_max", a)
                         + _falls("tracking_error_mean", a)))
    if claim_id == "C4":
        return All((Greater("path_deviation", top, constant=PATH_THRESHOLD),))
    if claim_id == "C5":
        return All(tuple(_rises("estimation_error_max", a) + _falls("tracking_error_mean", a)))
    if claim_id == "C6":
        lower = [x for x in a if x != top]
        # a claim about divergence and what it brings: its rows over all seeds
        estimate = Any((Diverges(top), All(tuple(
            Greater("estimation_error_mean", top, x, factor=10.0, converged=False)
            for x in lower))))
        tracking = All(tuple(Greater("tracking_error_mean", top, x, factor=2.0,
                                     converged=False) for x in lower))
        return All((estimate, tracking))
    if claim_id == "C7":
        return All((NoDivergence(),))
    if claim_id == "C8":
        return All(tuple(_falls("tracking_error_min", a) + _falls("tracking_error_mean", a)))
    if claim_id == "C9":
        return All(tuple(_falls("tracking_error_mean", a)))
    return None


def _combine(node, signs) -> int:
    if isinstance(node, All):
        return -1 if -1 in signs else 1 if all(s == 1 for s in signs) else 0
    return 1 if 1 in signs else -1 if all(s == -1 for s in signs) else 0


def _series(data: dict, row: str, alphas, a: float) -> list:
    return list(data[row][list(alphas).index(a)])


def leaves(node) -> list:
    """The elementary comparisons of a formula, depth first (the Holm family)."""
    if isinstance(node, (All, Any)):
        return [x for p in node.parts for x in leaves(p)]
    return [node]


def _binomial_tail(n: int, p: float, k0: int) -> float:
    """``P(K >= k0)`` for ``K ~ Binomial(n, p)``."""
    if k0 <= 0:
        return 1.0
    if k0 > n:
        return 0.0
    if p <= 0:
        return 0.0
    if p >= 1:
        return 1.0
    k = np.arange(k0, n + 1)
    lg = (math.lgamma(n + 1) - np.array([math.lgamma(x + 1) for x in k])
          - np.array([math.lgamma(n - x + 1) for x in k]))
    return float(np.exp(lg + k * math.log(p) + (n - k) * math.log1p(-p)).sum())


def _fraction_power(p: float, n: int, level: float, above: bool) -> float:
    """Probability that the Wilson interval at ``1 - level`` of ``K / n``, ``K ~ Bin(n,
    p)``, lies above 1/2 (``above``) or below it."""
    if n < 2 or p is None or not math.isfinite(p):
        return 0.0
    z = z_quantile(1 - level)
    ks = range(n + 1)
    if above:
        k0 = next((k for k in ks if wilson(k, n, z)[0] > 0.5), n + 1)
        return _binomial_tail(n, p, k0)
    k1 = next((k for k in reversed(ks) if wilson(k, n, z)[1] < 0.5), -1)
    return 1.0 - _binomial_tail(n, p, k1 + 1)


class _Judge:
    """Evaluates a formula on per-seed data; records every elementary comparison."""

    def __init__(self, alphas, data: dict):
        self.alphas, self.data = [float(x) for x in alphas], data
        self.n = max((len(v) for rows in data.values() for v in rows), default=0)
        self.comparisons: list = []

    def _diverged(self, a: float, s: int) -> bool:
        div = self.data.get("diverged")
        if div is None:
            return False
        f = _series(self.data, "diverged", self.alphas, a)[s]
        return bool(f) if f is not None else False

    def measure(self, node) -> dict:
        """One comparison's statistics: estimate, 95 % interval, raw sign, p-value."""
        if isinstance(node, Greater):
            a = _series(self.data, node.row, self.alphas, node.a)
            b = ([node.constant] * len(a) if node.b is None
                 else _series(self.data, node.row, self.alphas, node.b))
            f = 1.0 if node.b is None else node.factor
            d, left_out = [], 0
            for s, (x, y) in enumerate(zip(a, b)):
                if x is None or y is None or not math.isfinite(x) or not math.isfinite(y):
                    continue
                if node.converged and (self._diverged(node.a, s) or (
                        node.b is not None and self._diverged(node.b, s))):
                    left_out += 1
                    continue
                d.append(x - f * y)
            t = t_interval(d, 1 - ALPHA)
            lo, hi = t["ci"]
            sign = 1 if t["n"] >= 2 and lo > 0 else -1 if t["n"] >= 2 and hi < 0 else 0
            sd = t["sd"]
            effect = (math.nan if t["n"] < 2 else t["mean"] / sd if sd > 0
                      else 0.0 if t["mean"] == 0 else math.copysign(math.inf, t["mean"]))
            return {"kind": "paired_difference", "claim": node.words(), "row": node.row,
                    "alpha_a": node.a, "alpha_b": node.b, "factor": node.factor,
                    "n": t["n"], "mean": t["mean"], "sd": sd, "ci95": [lo, hi],
                    "sign": sign, "p_value": t["p"] if t["n"] >= 2 else 1.0,
                    "effect": effect, "converged_only": node.converged,
                    "left_out_diverged": left_out, "_values": d}
        if isinstance(node, Diverges):
            flags = [f for f in _series(self.data, "diverged", self.alphas, node.a)
                     if f is not None]
            k, n = int(sum(flags)), len(flags)
            lo, hi = wilson(k, n)
            sign = 0 if n < 2 else 1 if lo > 0.5 else -1 if hi < 0.5 else 0
            return {"kind": "fraction", "claim": node.words(), "alpha_a": node.a, "n": n,
                    "k": k, "mean": k / n if n else None, "ci95": [lo, hi], "sign": sign,
                    "p_value": score_p_value(k, n, 0.5) if n >= 2 else 1.0}
        if isinstance(node, NoDivergence):
            flags = [f for rows in self.data["diverged"] for f in rows if f is not None]
            k, n = int(sum(flags)), len(flags)
            lo, hi = wilson(k, n)
            sign = -1 if k else (1 if n >= 2 else 0)
            # "none diverges" is refuted by one divergence (p = 0), else not rejected
            return {"kind": "fraction", "claim": node.words(), "alpha_a": None, "n": n,
                    "k": k, "mean": k / n if n else None, "ci95": [lo, hi], "sign": sign,
                    "p_value": 0.0 if k else 1.0}
        raise TypeError(f"unknown claim node {node!r}")

    def ensemble(self, node) -> int:
        """The verdict's sign: measure every comparison, Holm over them, combine."""
        family = leaves(node)
        for x in family:
            if not isinstance(x, (Greater, Diverges, NoDivergence)):
                raise TypeError(f"unknown claim node {x!r}")
        self.comparisons = [self.measure(x) for x in family]
        m = len(family)
        h = holm([c["p_value"] for c in self.comparisons], ALPHA)
        order = sorted(range(m), key=lambda i: (self.comparisons[i]["p_value"], i))
        for i, c in enumerate(self.comparisons):
            level = h["level"][i]
            if c["kind"] == "paired_difference":
                interval = t_interval(c["_values"], 1 - level)["ci"]
                wrong = c["mean"] < 0
            else:
                interval = list(wilson(c["k"], c["n"], z_quantile(1 - level)))
                wrong = (c["k"] > 0) if c["alpha_a"] is None else (
                    c["mean"] is not None and c["mean"] < 0.5)
            rejected = bool(h["rejected"][i])
            c["holm"] = {"rank": order.index(i) + 1, "family": m, "level": level,
                         "confidence": 1 - level, "interval": interval,
                         "adjusted_p": h["adjusted"][i], "rejected": rejected}
            c["verdict_sign"] = 1 if c["sign"] == 1 else -1 if rejected and wrong else 0
        signs = iter([c["verdict_sign"] for c in self.comparisons])
        return self._combine_signs(node, signs)

    def _combine_signs(self, node, signs) -> int:
        if isinstance(node, (All, Any)):
            return _combine(node, [self._combine_signs(p, signs) for p in node.parts])
        return next(signs)

    def power(self, node, n: int) -> tuple[float, float]:
        """``(P holds, P does not hold)`` at ``n`` seeds, the observed effects as truth.

        Each comparison's probability of lying on the claimed side at 95 % and on the
        wrong side at ``ALPHA / m`` (Bonferroni, Holm's strictest level: a lower bound
        on Holm's), combined through the formula as if the comparisons were independent
        (``All``: product of the holds; ``Any``: its dual).
        """
        m = len(self.comparisons)
        it = iter(self.comparisons)

        def leaf(c):
            if c["kind"] == "paired_difference":
                e = c["effect"]
                if math.isnan(e):
                    return 0.0, 0.0
                return t_power(e, n, ALPHA), t_power(-e, n, ALPHA / m)
            if c["alpha_a"] is not None:  # Diverges: Wilson against 1/2
                p = c["mean"]
                if p is None:
                    return 0.0, 0.0
                return (_fraction_power(p, n, ALPHA, True),
                        _fraction_power(p, n, ALPHA / m, False))
            if not c["n"]:  # NoDivergence: refuted by one divergence in n seeds
                return 0.0, 0.0
            runs = n * len(self.alphas)
            none = (1 - c["k"] / c["n"]) ** runs
            return none, 1 - none

        def walk(x):
            if isinstance(x, (All, Any)):
                parts = [walk(p) for p in x.parts]
                hold = np.prod([p[0] for p in parts])
                fail = 1 - np.prod([1 - p[1] for p in parts])
                if isinstance(x, Any):
                    hold = 1 - np.prod([1 - p[0] for p in parts])
                    fail = np.prod([p[1] for p in parts])
                return float(hold), float(fail)
            return leaf(next(it))

        return walk(node)

    def seed(self, node, s: int) -> int:
        """+1 if the formula holds on seed ``s`` (strict inequalities), -1 if not, 0 unknown."""
        if isinstance(node, (All, Any)):
            return _combine(node, [self.seed(p, s) for p in node.parts])
        if isinstance(node, Greater):
            a = _series(self.data, node.row, self.alphas, node.a)[s]
            b = node.constant if node.b is None else \
                _series(self.data, node.row, self.alphas, node.b)[s]
            if a is None or b is None or not np.isfinite(a) or not np.isfinite(b):
                return 0
            return 1 if a > (1.0 if node.b is None else node.factor) * b else -1
        if isinstance(node, Diverges):
            f = _series(self.data, "diverged", self.alphas, node.a)[s]
            return 0 if f is None else 1 if f else -1
        if isinstance(node, NoDivergence):
            flags = [rows[s] for rows in self.data["diverged"]]
            if any(f for f in flags if f is not None):
                return -1
            return 0 if any(f is None for f in flags) else 1
        raise TypeError(f"unknown claim node {node!r}")


def _fmt_cmp(c: dict) -> str:
    lo, hi = c["ci95"]
    unit = UNITS.get(c.get("row"), " m") if c["kind"] == "paired_difference" else ""
    h = c.get("holm") or {}
    holm_words = ""
    if c.get("verdict_sign") == -1 and h:
        hl, hh = h["interval"]
        fmt = (lambda v: f"{v:.0%}") if c["kind"] == "fraction" else (lambda v: f"{v:+.4g}")
        holm_words = (f"; wrong side after Holm (level {h['level']:.3g}, interval "
                      f"{fmt(hl)} to {fmt(hh)})")
    if c["kind"] == "fraction":
        return (f"{c['claim']}: {c['mean']:.0%} of {c['n']} runs "
                f"(95 % interval {lo:.0%} to {hi:.0%}){holm_words}") if c["n"] else \
            f"{c['claim']}: no runs"
    left = (f", {c['left_out_diverged']} diverged seed(s) left out"
            if c.get("left_out_diverged") else "")
    if c["n"] < 2:
        return f"{c['claim']}: difference {c['mean']:+.4g}{unit} ({c['n']} seed{left})"
    return (f"{c['claim']}: paired difference {c['mean']:+.4g}{unit} "
            f"(95 % interval {lo:+.4g} to {hi:+.4g}, {c['n']} seeds{left}){holm_words}")


def divergence_apart(alphas, data: dict) -> list:
    """Per alpha: the diverged runs, their fraction and its 95 % Wilson interval."""
    out = []
    for a, flags in zip(alphas, data.get("diverged") or []):
        f = [bool(x) for x in flags if x is not None]
        k, n = sum(f), len(f)
        out.append({"alpha": float(a), "diverged": k, "runs": n,
                    "fraction": k / n if n else None,
                    "wilson95": list(wilson(k, n)) if n else None})
    return out


def _seeds_words(verdict: str, needed, n: int) -> str:
    if verdict in ("holds", "does not hold"):
        return "not needed (decided)"
    if verdict == NOT_JUDGED:
        return "not estimated"
    if needed is None:
        return (f"more than {MAX_SEEDS_NEEDED}" if n >= 2 else "not estimated (one seed)")
    return f"{needed}"


def judge(claim_id: str, alphas, data: dict) -> dict:
    """Judge one claim on per-seed data of its table (the rule: :data:`RULE`).

    Parameters
    ----------
    claim_id : str
        ``C1`` ... ``C9``.
    alphas : list of float
        The table's alphas, ascending.
    data : dict
        ``data[row][i][s]``: the value of ``row`` (a key of :data:`ROWS`,
        ``"path_deviation"``, or ``"diverged"``, a bool) at alpha ``i`` and seed ``s``;
        ``None`` where the run is missing. Seed ``s`` is the same noise realisation at
        every alpha (paired).

    Returns
    -------
    dict
        ``verdict`` (``holds``, ``does not hold``, ``within noise``, or ``not judged``
        with fewer than two seeds or no encoding), ``sign``, ``provisional`` (judged on
        fewer than :data:`MIN_SEEDS` seeds), ``label`` (the verdict, with the
        provisional mark), ``rule`` (:data:`RULE` with the family size), ``robustness``
        (fraction of seeds in which the claim holds), ``seeds``, ``held_in`` (seed
        indices), ``first_seed`` (the verdict of seed index 0 alone, one realisation),
        ``comparisons`` (each elementary comparison with its mean, 95 % interval, raw
        sign, p-value, Holm rank, level, interval and decision, and ``verdict_sign``),
        ``divergence`` (per alpha, apart), ``power`` (probability that the rule decides
        the claim at the present seed count, the observed effects as truth),
        ``seeds_needed`` (the seed count at which that power reaches
        :data:`TARGET_POWER` for a claim within noise; None when decided or beyond
        :data:`MAX_SEEDS_NEEDED`), ``seeds_needed_words`` and ``evidence`` (words).
    """
    node = spec(claim_id, alphas)
    if node is None:
        return {"verdict": NOT_JUDGED, "label": NOT_JUDGED, "sign": None,
                "provisional": False, "rule": dict(RULE), "robustness": None, "seeds": 0,
                "held_in": [], "first_seed": None, "comparisons": [], "divergence": [],
                "power": None, "seeds_needed": None,
                "seeds_needed_words": "not estimated",
                "evidence": "no automatic check for this claim"}
    j = _Judge(alphas, data)
    sign = j.ensemble(node)
    per_seed = [j.seed(node, s) for s in range(j.n)]
    held = [s for s, v in enumerate(per_seed) if v == 1]
    verdict = VERDICTS[sign] if j.n >= 2 else NOT_JUDGED
    provisional = 2 <= j.n < MIN_SEEDS
    label = verdict + (f" (provisional: {j.n} seeds, fewer than {MIN_SEEDS})"
                       if provisional else "")
    power = float(min(1.0, sum(j.power(node, j.n)))) if j.n >= 2 else None
    needed = None
    if verdict == "within noise":
        needed = seeds_needed(lambda n: min(1.0, sum(j.power(node, n))), TARGET_POWER,
                              MAX_SEEDS_NEEDED, n_min=j.n + 1)
    for c in j.comparisons:
        c.pop("_values", None)
    div = divergence_apart(alphas, data)
    apart = [f"the EKF diverged in {d['diverged']} of {d['runs']} runs at α = {d['alpha']:g} "
             f"(95 % Wilson interval {d['wilson95'][0]:.0%} to {d['wilson95'][1]:.0%})"
             for d in div if d["diverged"]]
    return {"verdict": verdict, "label": label, "sign": sign if j.n >= 2 else None,
            "provisional": provisional, "rule": dict(RULE, family=len(j.comparisons)),
            "robustness": len(held) / j.n if j.n else None, "seeds": j.n, "held_in": held,
            "first_seed": None if not per_seed else
            {1: "holds", -1: "does not hold", 0: "not evaluated"}[per_seed[0]],
            "comparisons": j.comparisons, "divergence": div, "power": power,
            "seeds_needed": needed,
            "seeds_needed_words": _seeds_words(verdict, needed, j.n),
            "evidence": "; ".join([_fmt_cmp(c) for c in j.comparisons] + apart)}


def holds_on_numbers(claim_id: str, alphas, rows: dict) -> bool | None:
    """The claim on one set of table numbers (e.g. the paper's), strict inequalities.

    Comparisons that need run facts (divergence, paths) count as unknown; returns None
    when the result depends on them.
    """
    node = spec(claim_id, alphas)
    if node is None:
        return None
    data = {r: [[v] for v in rows[r]] for r in ROWS if r in rows}
    data["path_deviation"] = [[None] for _ in alphas]
    data["diverged"] = [[None] for _ in alphas]
    v = _Judge(alphas, data).seed(node, 0)
    return None if v == 0 else v == 1


def path_deviation(tracker: np.ndarray, target: np.ndarray) -> float:
    """Largest distance of the approach path from the straight start-to-target segment,
    as a fraction of the initial range (until the closest approach)."""
    rng = np.linalg.norm(tracker - target, axis=1)
    k = int(np.argmin(rng))
    a, b = tracker[0], target[0]
    d = b - a
    L = float(np.linalg.norm(d))
    if L == 0 or k == 0:
        return 0.0
    seg = tracker[: k + 1] - a
    cross = np.abs(seg[:, 0] * d[1] - seg[:, 1] * d[0]) / L
    return float(cross.max() / L)
