"""The paper's qualitative claims (``paper_tables.json`` ``claims``) as checks on our numbers.

Each check receives one table's per-alpha statistics (``rows[row_key][i]`` for the i-th
alpha, ascending) and, where a claim is about geometry or divergence, the runs' paths
and EKF flags; it returns ``(holds, evidence)``.
"""

from __future__ import annotations

import numpy as np

ROWS = ("estimation_error_max", "estimation_error_mean", "tracking_error_min",
        "tracking_error_mean")


def _increasing(v) -> bool:
    return all(a < b for a, b in zip(v[:-1], v[1:]))


def _decreasing(v) -> bool:
    return all(a > b for a, b in zip(v[:-1], v[1:]))


def _fmt(v) -> str:
    return "[" + ", ".join(f"{x:.4g}" for x in v) + "]"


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


def check(claim_id: str, alphas, rows: dict, runs: list[dict]):
    """Evaluate one claim; ``runs[i]`` holds ``diverged`` and ``path_deviation`` of alpha i."""
    a = list(alphas)
    em, ea = rows["estimation_error_max"], rows["estimation_error_mean"]
    tmin, tmean = rows["tracking_error_min"], rows["tracking_error_mean"]
    if claim_id == "C1":
        i = a.index(0.5)
        ok = tmean[i] == min(tmean) and tmin[i] == min(tmin)
        return ok, f"tracking mean {_fmt(tmean)}, min {_fmt(tmin)} for alpha {a}"
    if claim_id == "C2":
        i = a.index(0.5)
        return ea[i] == min(ea), f"estimation mean {_fmt(ea)} for alpha {a}"
    if claim_id == "C3":
        ok = _increasing(ea) and _increasing(em) and _decreasing(tmean)
        return ok, (f"estimation mean {_fmt(ea)}, max {_fmt(em)} should rise and tracking mean "
                    f"{_fmt(tmean)} fall with alpha {a}")
    if claim_id == "C4":
        i = a.index(0.5)
        dev = runs[i]["path_deviation"]
        return dev > 0.1, (f"approach path deviates {dev:.1%} of the initial range from the "
                           f"straight line at alpha 0.5 (threshold 10 %)")
    if claim_id == "C5":
        ok = _increasing(em) and _decreasing(tmean)
        return ok, f"estimation max {_fmt(em)} should rise, tracking mean {_fmt(tmean)} fall"
    if claim_id == "C6":
        i = a.index(0.5)
        others = [ea[j] for j in range(len(a)) if j != i]
        ratio = ea[i] / max(max(others), 1e-12)
        div = runs[i]["diverged"]
        return bool(ratio >= 10 or div), (f"mean estimation error at alpha 0.5 is {ratio:.3g}x "
                                          f"the others ({_fmt(ea)}); EKF diverged: {div}")
    if claim_id == "C7":
        divs = [r["diverged"] for r in runs]
        return not any(divs), f"EKF diverged per alpha {a}: {divs}"
    if claim_id == "C8":
        ok = _decreasing(tmin) and _decreasing(tmean)
        return ok, f"tracking min {_fmt(tmin)} and mean {_fmt(tmean)} should fall with alpha {a}"
    if claim_id == "C9":
        return _decreasing(tmean), f"tracking mean {_fmt(tmean)} should fall with alpha {a}"
    return None, "no automatic check for this claim"
