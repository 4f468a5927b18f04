"""Claims judged on paired seed ensembles (study.claims) and the intervals behind them."""

from __future__ import annotations

import math

import numpy as np
import pytest

from obsanalysis.stats import mean_ci, paired_difference, positive_mean_ci, t975, wilson
from obsanalysis.study.claims import ROWS, holds_on_numbers, judge, spec
from obsanalysis.study.tables import paper

ALPHAS = [0.02, 0.05, 0.5]


def _data(rows: dict, n: int, diverged=None, path=None) -> dict:
    """Per-seed data ``data[row][i][s]`` from ``rows[row] = (n_alphas x n) array``."""
    out = {r: [list(map(float, v)) for v in np.asarray(rows[r])] for r in ROWS}
    out["diverged"] = diverged if diverged is not None else [[False] * n for _ in ALPHAS]
    out["path_deviation"] = path if path is not None else [[0.0] * n for _ in ALPHAS]
    return out


def _table_i(rng, n, tmin_step, noise):
    """Made-up Table I seeds: tracking min falls by ``tmin_step`` per alpha, plus noise."""
    base = rng.normal(0, noise, n)  # the shared noise of a seed (paired)
    rows = {}
    for r in ROWS:
        rows[r] = np.array([1.0 + base + rng.normal(0, noise / 4, n) for _ in ALPHAS])
    rows["tracking_error_min"] = np.array([0.3 - tmin_step * i + base + rng.normal(0, noise / 4, n)
                                           for i in range(3)])
    rows["tracking_error_mean"] = np.array([2.0, 2.2, 1.0])[:, None] + base
    return rows


# -- intervals -------------------------------------------------------------------------
def test_positive_interval_covers_the_lognormal_mean_and_stays_positive():
    """Known answer: the mean of LogNormal(0, s^2) is exp(s^2 / 2); samples of 8."""
    rng = np.random.default_rng(3)
    for sigma in (0.3, 1.0):
        true, hits = math.exp(sigma ** 2 / 2), 0
        for _ in range(3000):
            m, lo, hi = positive_mean_ci(rng.lognormal(0.0, sigma, 8))
            assert 0 < lo <= hi
            hits += lo <= true <= hi
        assert abs(hits / 3000 - 0.95) < 0.02


def test_positive_interval_of_a_skewed_sample_where_t_goes_negative():
    v = [0.04] * 7 + [4.0]  # one seed whose estimate diverged
    m, lo, hi = positive_mean_ci(v)
    assert mean_ci(v)[1] < 0 < lo < m < hi
    assert m == pytest.approx(np.mean(v))
    m0, lo0, hi0 = positive_mean_ci([0.0, 0.1, 0.2])  # not positive: t, clipped at zero
    assert lo0 == 0.0 and hi0 == pytest.approx(mean_ci([0.0, 0.1, 0.2])[2])


def test_paired_difference_uses_the_pairing():
    rng = np.random.default_rng(0)
    shared = rng.normal(0, 1.0, 8)  # seed noise far larger than the effect
    a, b = 5 + shared + 0.1, 5 + shared + rng.normal(0, 0.01, 8)
    d = paired_difference(a, b)
    assert d["sign"] == 1 and d["ci95"][0] > 0 and d["n"] == 8
    unpaired_half = t975(7) * np.std(shared, ddof=1) / math.sqrt(8)
    assert d["ci95"][1] - d["ci95"][0] < unpaired_half  # pairing removes the seed noise
    assert paired_difference(b, a)["sign"] == -1
    assert paired_difference([1.0], [0.0])["sign"] == 0  # one seed: no noise estimate
    assert paired_difference([3.0, 3.1], [1.0, 1.0], factor=2.0)["mean"] == pytest.approx(1.05)
    assert paired_difference([1.0, None, 2.0], [0.0, 5.0, 1.0])["n"] == 2


def test_wilson_interval():
    lo, hi = wilson(0, 8)
    assert lo == 0 and hi == pytest.approx(3.8415 / (8 + 3.8415), abs=1e-4)
    lo, hi = wilson(8, 8)
    assert hi == 1 and lo == pytest.approx(8 / (8 + 3.8415), abs=1e-4)
    assert all(math.isnan(x) for x in wilson(0, 0))


# -- verdicts --------------------------------------------------------------------------
def test_c1_holds_is_within_noise_and_fails_as_the_data_say():
    rng = np.random.default_rng(1)
    clear = judge("C1", ALPHAS, _data(_table_i(rng, 8, 0.05, 0.02), 8))
    assert clear["verdict"] == "holds" and clear["robustness"] == 1.0
    assert all(c["ci95"][0] > 0 for c in clear["comparisons"])
    assert len(clear["comparisons"]) == 4  # min: 0.02 > 0.05 > 0.5; mean: two against 0.5
    reversed_ = judge("C1", ALPHAS, _data(_table_i(rng, 8, -0.05, 0.02), 8))
    assert reversed_["verdict"] == "does not hold" and reversed_["robustness"] == 0.0
    noisy = judge("C1", ALPHAS, _data(_table_i(rng, 8, 0.001, 0.2), 8))
    assert noisy["verdict"] == "within noise"
    assert noisy["robustness"] == len(noisy["held_in"]) / 8


def test_robustness_counts_the_seeds_in_which_every_comparison_holds():
    rows = {r: np.ones((3, 4)) for r in ROWS}
    rows["tracking_error_min"] = np.array([[3, 3, 3, 3], [2, 2, 2, 2], [1, 1, 1, 4.0]])
    rows["tracking_error_mean"] = np.array([[3, 3, 3, 3], [3, 3, 3, 3], [1, 1, 5, 1.0]])
    got = judge("C1", ALPHAS, _data(rows, 4))
    assert got["held_in"] == [0, 1] and got["robustness"] == 0.5
    assert got["first_seed"] == "holds"


def test_c6_needs_divergence_or_tenfold_estimate_and_twofold_tracking():
    n = 8
    rows = {r: np.ones((3, n)) for r in ROWS}
    rows["tracking_error_mean"] = np.array([[2.0] * n, [2.0] * n,
                                            list(np.linspace(9, 11, n))])
    rows["estimation_error_mean"] = np.array([[0.1] * n, [0.1] * n, [0.2] * n])
    diverged = [[False] * n, [False] * n, [True] * n]
    assert judge("C6", ALPHAS, _data(rows, n, diverged))["verdict"] == "holds"
    # no divergence and the estimate only 2x: the estimate half fails
    got = judge("C6", ALPHAS, _data(rows, n))
    assert got["verdict"] == "does not hold" and got["robustness"] == 0
    # tenfold estimate without the EKF's divergence flag also counts
    rows["estimation_error_mean"][2] = np.linspace(1.5, 2.5, n)
    assert judge("C6", ALPHAS, _data(rows, n))["verdict"] == "holds"
    # estimate diverges but the tracking does not: fails (the corrected text's AND)
    rows["tracking_error_mean"][2] = 2.0
    assert judge("C6", ALPHAS, _data(rows, n, diverged))["verdict"] == "does not hold"


def test_c7_fails_on_any_divergence():
    n = 8
    rows = {r: np.ones((3, n)) for r in ROWS}
    assert judge("C7", ALPHAS, _data(rows, n))["verdict"] == "holds"
    div = [[False] * n, [False] * n, [False] * (n - 1) + [True]]
    got = judge("C7", ALPHAS, _data(rows, n, div))
    assert got["verdict"] == "does not hold" and got["robustness"] == (n - 1) / n


def test_c4_against_its_threshold():
    n = 8
    rows = {r: np.ones((3, n)) for r in ROWS}
    far = [[0.0] * n, [0.0] * n, list(np.linspace(0.2, 0.3, n))]
    assert judge("C4", [0.3, 0.4, 0.5], _data(rows, n, path=far))["verdict"] == "holds"
    near = [[0.0] * n, [0.0] * n, list(np.linspace(0.0, 0.05, n))]
    assert judge("C4", [0.3, 0.4, 0.5], _data(rows, n, path=near))["verdict"] == "does not hold"


def test_one_seed_is_not_judged_but_reported():
    rows = {r: np.ones((3, 1)) for r in ROWS}
    rows["tracking_error_min"] = np.array([[3.0], [2.0], [1.0]])
    rows["tracking_error_mean"] = np.array([[3.0], [3.0], [1.0]])
    got = judge("C1", ALPHAS, _data(rows, 1))
    assert got["verdict"] == "not judged" and got["first_seed"] == "holds"
    assert judge("C99", ALPHAS, _data(rows, 1))["verdict"] == "not judged"


def test_every_claim_of_the_digest_is_encoded_and_the_paper_numbers_are_read():
    data = paper()
    by_id = {t["id"]: t for t in data["tables"]}
    assert "judging" in data
    expect = {"C1": True, "C2": True, "C3": True, "C6": True, "C8": True, "C9": True}
    for c in data["claims"]:
        t = by_id[c["table"]]
        assert spec(c["id"], t["alphas"]) is not None
        got = holds_on_numbers(c["id"], t["alphas"], t)
        if c["id"] in expect:
            assert got is expect[c["id"]], c["id"]
        elif c["id"] in ("C4", "C7"):
            assert got is None  # need paths or divergence flags
    # Table III: the paper's own maximum estimation error rises with alpha, tracking falls
    assert holds_on_numbers("C5", by_id["III"]["alphas"], by_id["III"]) is True
