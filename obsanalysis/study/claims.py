"""The paper's qualitative claims (``paper_tables.json`` ``claims``), judged on seed ensembles.

A claim compares settings (alphas) of one table. Each is encoded here (:data:`SPECS`) as
a formula of elementary comparisons:

* :class:`Greater` ``row(alpha_a) > factor * row(alpha_b)`` (or ``> constant``), judged
  on the paired differences ``d_s = row_s(alpha_a) - factor * row_s(alpha_b)`` over the
  seeds ``s`` (the same seeds, hence the same noise, for every alpha);
* :class:`Diverges` "the EKF diverges at alpha" (most seeds), judged on the Wilson
  interval of the diverged fraction against 1/2;
* :class:`NoDivergence` "no EKF diverges at any alpha";

joined by :class:`All` and :class:`Any`. Following ``paper_tables.json`` ``judging``,
every comparison gets a sign: ``+1`` when its 95 % interval lies on the claimed side of
zero, ``-1`` when it lies on the wrong side, ``0`` when it contains zero; ``All``/``Any``
combine signs as three-valued logic (``All``: -1 if any is -1, +1 if all are +1;
``Any`` the dual), and the claim's verdict is ``holds`` (+1), ``does not hold`` (-1) or
``within noise`` (0). The same formula evaluated on one seed's numbers with strict
inequalities says whether the claim holds in that realisation; the fraction of seeds in
which it does is the claim's ``robustness``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..stats import paired_difference, wilson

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


@dataclass(frozen=True)
class Greater:
    """``row(a) > factor * row(b)``; with ``b`` None, ``row(a) > constant``."""

    row: str
    a: float
    b: float | None = None
    factor: float = 1.0
    constant: float = 0.0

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
        estimate = Any((Diverges(top), All(tuple(
            Greater("estimation_error_mean", top, x, factor=10.0) for x in lower))))
        tracking = All(tuple(Greater("tracking_error_mean", top, x, factor=2.0) for x in lower))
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


class _Judge:
    """Evaluates a formula on per-seed data; records every elementary comparison."""

    def __init__(self, alphas, data: dict):
        self.alphas, self.data = [float(x) for x in alphas], data
        self.n = max((len(v) for rows in data.values() for v in rows), default=0)
        self.comparisons: list = []

    def ensemble(self, node) -> int:
        if isinstance(node, (All, Any)):
            return _combine(node, [self.ensemble(p) for p in node.parts])
        if isinstance(node, Greater):
            a = _series(self.data, node.row, self.alphas, node.a)
            b = ([node.constant] * len(a) if node.b is None
                 else _series(self.data, node.row, self.alphas, node.b))
            d = paired_difference(a, b, 1.0 if node.b is None else node.factor)
            self.comparisons.append({"kind": "paired_difference", "claim": node.words(),
                                     "row": node.row, "alpha_a": node.a, "alpha_b": node.b,
                                     "factor": node.factor, "n": d["n"], "mean": d["mean"],
                                     "ci95": d["ci95"], "sign": d["sign"]})
            return d["sign"]
        if isinstance(node, Diverges):
            flags = [f for f in _series(self.data, "diverged", self.alphas, node.a)
                     if f is not None]
            lo, hi = wilson(sum(flags), len(flags))
            sign = 0 if len(flags) < 2 else 1 if lo > 0.5 else -1 if hi < 0.5 else 0
            self.comparisons.append({"kind": "fraction", "claim": node.words(),
                                     "alpha_a": node.a, "n": len(flags),
                                     "mean": sum(flags) / len(flags) if flags else None,
                                     "ci95": [lo, hi], "sign": sign})
            return sign
        if isinstance(node, NoDivergence):
            flags = [f for rows in self.data["diverged"] for f in rows if f is not None]
            k = int(sum(flags))
            lo, hi = wilson(k, len(flags))
            sign = -1 if k else (1 if len(flags) >= 2 else 0)
            self.comparisons.append({"kind": "fraction", "claim": node.words(),
                                     "alpha_a": None, "n": len(flags),
                                     "mean": k / len(flags) if flags else None,
                                     "ci95": [lo, hi], "sign": sign})
            return sign
        raise TypeError(f"unknown claim node {node!r}")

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
    if c["kind"] == "fraction":
        return (f"{c['claim']}: {c['mean']:.0%} of {c['n']} runs "
                f"(95 % interval {lo:.0%} to {hi:.0%})") if c["n"] else f"{c['claim']}: no runs"
    if c["n"] < 2:
        return f"{c['claim']}: difference {c['mean']:+.4g}{unit} (one seed)"
    return (f"{c['claim']}: paired difference {c['mean']:+.4g}{unit} "
            f"(95 % interval {lo:+.4g} to {hi:+.4g}, {c['n']} seeds)")


def judge(claim_id: str, alphas, data: dict) -> dict:
    """Judge one claim on per-seed data of its table.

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
        with fewer than two seeds or no encoding), ``sign``, ``robustness`` (fraction of
        seeds in which the claim holds), ``seeds``, ``held_in`` (seed indices),
        ``first_seed`` (the verdict of seed index 0 alone, one realisation),
        ``comparisons`` (each elementary comparison with its mean, 95 % interval and
        sign) and ``evidence`` (the comparisons in words).
    """
    node = spec(claim_id, alphas)
    if node is None:
        return {"verdict": NOT_JUDGED, "sign": None, "robustness": None, "seeds": 0,
                "held_in": [], "first_seed": None, "comparisons": [],
                "evidence": "no automatic check for this claim"}
    j = _Judge(alphas, data)
    sign = j.ensemble(node)
    per_seed = [j.seed(node, s) for s in range(j.n)]
    held = [s for s, v in enumerate(per_seed) if v == 1]
    verdict = VERDICTS[sign] if j.n >= 2 else NOT_JUDGED
    return {"verdict": verdict, "sign": sign if j.n >= 2 else None,
            "robustness": len(held) / j.n if j.n else None, "seeds": j.n, "held_in": held,
            "first_seed": None if not per_seed else
            {1: "holds", -1: "does not hold", 0: "not evaluated"}[per_seed[0]],
            "comparisons": j.comparisons,
            "evidence": "; ".join(_fmt_cmp(c) for c in j.comparisons)}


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
