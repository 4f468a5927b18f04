"""The error rates of the claim rule and the coverage of the ensemble intervals, checked by
simulation (paper_tables.json "judging"; study.claims, stats).

* false "does not hold" at the boundary (every true mean difference zero) stays at or
  below 5 % for families of 4 and 6 comparisons under Holm, where the uncorrected rule
  (any 95 % interval on the wrong side) fires about 9.6 % and 14 % of the time;
* on a 1-in-8 divergence mixture the divergence fraction's Wilson interval and the
  converged runs' positive interval each cover their quantity within
  :data:`COVERAGE_TOLERANCE` of 95 %, where one interval over all the runs covers the
  mixture's mean about two times in three;
* Holm, the t tails and the power on hand cases.

Each simulation is vectorised over a few thousand replications from a seeded Generator;
:data:`MC_SLACK` standard errors of Monte Carlo noise are allowed on top of the nominal
rate. The measured figures are printed (``pytest -s``) and quoted in docs/CONTRACTS.md.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from obsanalysis.stats import (
    holm,
    positive_mean_ci,
    score_p_value,
    seeds_needed,
    split_divergence,
    t975,
    t_interval,
    t_p_value,
    t_power,
    t_quantile,
    wilson,
    z_quantile,
)
from obsanalysis.study.claims import MIN_SEEDS, ROWS, judge

REPS = 4000
MC_SLACK = 3.0  # Monte Carlo standard errors allowed above a nominal rate
COVERAGE_TOLERANCE = 0.03  # |coverage - 0.95| for the ensemble intervals (n = 8)
ALPHAS = [0.02, 0.05, 0.5]


def _mc_bound(rate: float, reps: int = REPS) -> float:
    return rate + MC_SLACK * math.sqrt(rate * (1 - rate) / reps)


# -- the rule, vectorised -------------------------------------------------------------
def _rule(d: np.ndarray, alpha: float = 0.05) -> dict:
    """The claim rule on paired differences ``d`` (reps, seeds, m), all claimed > 0 (an
    ``All`` of ``m`` comparisons): holds / does not hold / uncorrected does not hold."""
    n = d.shape[1]
    mean, sd = d.mean(axis=1), d.std(axis=1, ddof=1)
    t = mean / (sd / math.sqrt(n))
    p = t_p_value(t, n - 1)
    h = holm(p, alpha)
    wrong = mean < 0
    half = t975(n - 1) * sd / math.sqrt(n)
    return {"holds": np.all(mean - half > 0, axis=1),
            "fails": np.any(h["rejected"] & wrong, axis=1),
            "fails_uncorrected": np.any(mean + half < 0, axis=1)}


def _correlated(rng, reps, n, m, rho):
    """Normal differences with equal correlation ``rho`` between the comparisons."""
    shared = rng.standard_normal((reps, n, 1))
    own = rng.standard_normal((reps, n, m))
    return math.sqrt(rho) * shared + math.sqrt(1 - rho) * own


@pytest.mark.parametrize("m", [4, 6])
@pytest.mark.parametrize("rho", [0.0, 0.5])
def test_false_does_not_hold_at_the_boundary_is_at_most_five_percent(m, rho):
    rng = np.random.default_rng(100 + m + int(10 * rho))
    got = _rule(_correlated(rng, REPS, MIN_SEEDS, m, rho))
    rate, old = got["fails"].mean(), got["fails_uncorrected"].mean()
    print(f"\nm = {m}, rho = {rho}: false 'does not hold' {rate:.2%} (Holm), "
          f"{old:.2%} uncorrected; false 'holds' {got['holds'].mean():.2%}")
    assert rate <= _mc_bound(0.05)
    assert got["holds"].mean() <= _mc_bound(0.025)  # intersection-union: one-sided 2.5 %
    if rho == 0:  # the figures for the uncorrected rule: 9.6 % and 14.3 %
        assert old == pytest.approx(1 - 0.975 ** m, abs=0.015)


def test_false_does_not_hold_with_the_other_comparisons_clearly_true():
    """The least favourable case for the step-down: m - 1 comparisons far on the claimed
    side (rejected first, loosening the level of the last), one at zero."""
    rng = np.random.default_rng(7)
    d = rng.standard_normal((REPS, MIN_SEEDS, 6))
    d[:, :, :5] += 5.0
    rate = _rule(d)["fails"].mean()
    print(f"\nfive comparisons true, one at zero: false 'does not hold' {rate:.2%}")
    assert rate <= _mc_bound(0.05)


def test_judge_agrees_with_the_vectorised_rule_and_keeps_the_error_rate():
    """``claims.judge`` itself on C1 (4 comparisons) at its boundary: the same verdicts as
    the vectorised rule, and at most 5 % false "does not hold"."""
    rng = np.random.default_rng(11)
    reps, n = 600, MIN_SEEDS
    base = rng.normal(1.0, 0.3, (reps, n))  # the seed's shared noise (paired)
    e = rng.normal(0, 0.05, (reps, 4, n))
    fails = 0
    for r in range(reps):
        rows = {k: np.ones((3, n)) for k in ROWS}
        # min tracking equal in law at all alphas; mean tracking equal at 0.02, 0.05, 0.5
        rows["tracking_error_min"] = np.stack([base[r] + e[r, 0], base[r] + e[r, 1],
                                               base[r] + e[r, 2]])
        rows["tracking_error_mean"] = np.stack([base[r] + e[r, 3], base[r] + e[r, 3],
                                                base[r] + e[r, 2] * 0.5 + e[r, 1] * 0.5])
        data = {k: [list(v) for v in rows[k]] for k in ROWS}
        data["diverged"] = [[False] * n for _ in ALPHAS]
        data["path_deviation"] = [[0.0] * n for _ in ALPHAS]
        got = judge("C1", ALPHAS, data)
        d = np.array([[c2 for c2 in _diffs(rows, k)] for k in range(4)]).T[None]
        want = _rule(d)
        verdict = ("does not hold" if want["fails"][0] else "holds" if want["holds"][0]
                   else "within noise")
        assert got["verdict"] == verdict
        fails += got["verdict"] == "does not hold"
    print(f"\njudge on C1 at the boundary: {fails / reps:.2%} false 'does not hold'")
    assert fails / reps <= _mc_bound(0.05, reps)


def _diffs(rows, k):
    tmin, tmean = rows["tracking_error_min"], rows["tracking_error_mean"]
    return [tmin[0] - tmin[1], tmin[1] - tmin[2], tmean[0] - tmean[2], tmean[1] - tmean[2]][k]


# -- ensemble intervals on a divergence mixture --------------------------------------
def _mixture(rng, reps, n, rate=1 / 8):
    diverged = rng.random((reps, n)) < rate
    converged = rng.lognormal(math.log(0.07), 0.3, (reps, n))
    blown = rng.lognormal(math.log(5.0), 1.0, (reps, n))
    return np.where(diverged, blown, converged), diverged


def test_ensemble_intervals_cover_on_a_one_in_eight_divergence_mixture():
    rng = np.random.default_rng(8)
    n, rate = MIN_SEEDS, 1 / 8
    conv_mean = math.exp(math.log(0.07) + 0.3 ** 2 / 2)
    mix_mean = (1 - rate) * conv_mean + rate * math.exp(math.log(5.0) + 0.5)
    values, diverged = _mixture(rng, REPS, n, rate)
    frac_hits = conv_hits = conv_tried = naive_hits = boot_hits = 0
    boot = np.random.default_rng(9)
    for v, f in zip(values, diverged):
        sp = split_divergence(v.tolist(), f.tolist())
        lo, hi = sp["wilson95"]
        frac_hits += lo <= rate <= hi
        if sp["basis"] != "diverged runs" and sp["used"] >= 2:
            conv_tried += 1
            clo, chi = sp["ci95"]
            conv_hits += clo <= conv_mean <= chi
        _, nlo, nhi = positive_mean_ci(v)  # one interval over the mixture
        naive_hits += nlo <= mix_mean <= nhi
        means = v[boot.integers(0, n, (1000, n))].mean(axis=1)  # percentile bootstrap
        blo, bhi = np.percentile(means, [2.5, 97.5])
        boot_hits += blo <= mix_mean <= bhi
    frac_cov, conv_cov = frac_hits / REPS, conv_hits / conv_tried
    naive_cov, boot_cov = naive_hits / REPS, boot_hits / REPS
    print(f"\n1-in-8 mixture, {n} seeds: Wilson coverage of the fraction {frac_cov:.1%}, "
          f"converged runs' interval {conv_cov:.1%} ({conv_tried} samples); one interval "
          f"over all runs {naive_cov:.1%}, percentile bootstrap {boot_cov:.1%}")
    # exact Wilson coverage at n = 8, p = 1/8: 93.3 % (it misses at k >= 3)
    exact = sum(math.comb(n, k) * rate ** k * (1 - rate) ** (n - k)
                for k in range(n + 1) if wilson(k, n)[0] <= rate <= wilson(k, n)[1])
    assert exact == pytest.approx(0.933, abs=0.001)
    assert abs(frac_cov - 0.95) <= COVERAGE_TOLERANCE
    assert abs(conv_cov - 0.95) <= COVERAGE_TOLERANCE
    # why they are reported apart: neither single interval covers the mixture's mean
    assert naive_cov < 0.85 and boot_cov < 0.85


def test_split_divergence_reports_apart():
    sp = split_divergence([0.05, 0.06, 0.07, 4.0, None], [False, False, False, True, None])
    assert (sp["runs"], sp["diverged"], sp["used"], sp["basis"]) == (4, 1, 3, "converged runs")
    assert sp["fraction"] == 0.25 and sp["wilson95"] == list(wilson(1, 4))
    assert sp["mean"] == pytest.approx(0.06) and 0 < sp["ci95"][0] < 0.06 < sp["ci95"][1] < 0.1
    assert sp["mean_all"] == pytest.approx((0.18 + 4.0) / 4)
    allgone = split_divergence([3.0, 5.0], [True, True])
    assert allgone["basis"] == "diverged runs" and allgone["mean"] == pytest.approx(4.0)
    assert split_divergence([1.0, 2.0], [False, False])["basis"] == "all runs"


# -- Holm and the tails on hand cases --------------------------------------------------
@pytest.mark.parametrize("p, rejected, adjusted", [
    ([0.01, 0.04, 0.03, 0.005], [True, False, False, True], [0.03, 0.06, 0.06, 0.02]),
    ([0.2, 0.001], [False, True], [0.2, 0.002]),
    ([0.013, 0.02, 0.04], [True, True, True], [0.039, 0.04, 0.04]),
    # the step-down stops at 0.03 > 0.025: 0.04 < 0.05 is not rejected after it
    ([0.03, 0.011, 0.04], [False, True, False], [0.06, 0.033, 0.06]),
    ([0.025, 0.025], [False, False], [0.05, 0.05]),  # a p equal to its level: not below
    ([0.049], [True], [0.049]),
    ([0.5, 0.6, 0.7, 0.8], [False] * 4, [1.0, 1.0, 1.0, 1.0]),
])
def test_holm_hand_cases(p, rejected, adjusted):
    got = holm(p, 0.05)
    assert got["rejected"] == rejected
    assert got["adjusted"] == pytest.approx(adjusted)
    m = len(p)
    ranks = np.argsort(np.argsort(p, kind="stable"), kind="stable")
    assert got["level"] == pytest.approx([0.05 / (m - r) for r in ranks])


def test_holm_vectorised_rows_equal_single_families():
    rng = np.random.default_rng(3)
    p = rng.random((50, 5)) ** 3
    got = holm(p)
    for i in range(50):
        one = holm(p[i].tolist())
        assert got["rejected"][i].tolist() == one["rejected"]
        assert got["adjusted"][i] == pytest.approx(one["adjusted"])


def test_t_tails_and_quantiles():
    for df in (1, 2, 3, 7, 8, 15, 30):
        assert t_quantile(0.95, df) == pytest.approx(t975(df), abs=2e-4)
        assert t_p_value(t975(df), df) == pytest.approx(0.05, abs=1e-4)
    assert t_p_value(0.0, 5) == pytest.approx(1.0)
    assert t_p_value(1.0, 1) == pytest.approx(0.5)  # Cauchy: P(|T| >= 1) = 1/2
    assert t_quantile(0.95, 10_000) == pytest.approx(1.96, abs=1e-3)
    assert z_quantile(0.95) == pytest.approx(1.959964, abs=1e-6)
    ci = t_interval([1.0, 2.0, 3.0], 0.99)
    assert ci["ci"][0] == pytest.approx(2 - t_quantile(0.99, 2) / math.sqrt(3))
    assert t_interval([1.0, 1.0, 1.0])["p"] == 0.0 and t_interval([0.0, 0.0])["p"] == 1.0
    # the score test rejects exactly where the Wilson interval excludes p0
    for k in range(9):
        lo, hi = wilson(k, 8)
        assert (score_p_value(k, 8, 0.5) < 0.05) == (not lo <= 0.5 <= hi)
    st = pytest.importorskip("scipy.stats")
    for df in (2, 7, 33, 250):
        for conf in (0.95, 0.9875, 0.99167):
            assert t_quantile(conf, df) == pytest.approx(st.t.ppf(0.5 + conf / 2, df),
                                                         rel=1e-6)
        assert t_p_value(2.3, df) == pytest.approx(2 * st.t.sf(2.3, df), rel=1e-9)


def test_power_and_seeds_needed_against_the_noncentral_t():
    st = pytest.importorskip("scipy.stats")
    for e, n in ((0.3, 8), (1.0, 8), (0.5, 20), (1.5, 5)):
        crit = st.t.ppf(0.975, n - 1)
        exact = st.nct.sf(crit, n - 1, e * math.sqrt(n))
        assert t_power(e, n) == pytest.approx(exact, abs=0.015)
    n = seeds_needed(lambda k: t_power(0.5, k))
    assert 33 <= n <= 35  # the textbook ((1.96 + 0.84) / 0.5)^2 + 2 ~ 33
    assert seeds_needed(lambda k: t_power(0.5, k), n_min=40) == 40
    assert seeds_needed(lambda k: t_power(0.0, k)) is None


# -- the claim's record ---------------------------------------------------------------
def _c1(n, dmin, dmean):
    """C1 data: min tracking 1 + dmin[i] (alpha i), mean tracking 2 + dmean[i]."""
    rows = {r: np.ones((3, n)) for r in ROWS}
    rows["tracking_error_min"] = 1.0 + np.asarray(dmin, float)
    rows["tracking_error_mean"] = 2.0 + np.asarray(dmean, float)
    data = {r: [list(map(float, v)) for v in rows[r]] for r in ROWS}
    data["diverged"] = [[False] * n for _ in ALPHAS]
    data["path_deviation"] = [[0.0] * n for _ in ALPHAS]
    return data


def _with_p(n, p, sign=-1):
    """``n`` differences whose mean has two-sided t p-value ``p`` (sd 1)."""
    z = np.linspace(-1, 1, n)
    z = (z - z.mean()) / z.std(ddof=1)
    return z + sign * t_quantile(1 - p, n - 1) / math.sqrt(n)


def test_one_interval_on_the_wrong_side_is_within_noise_after_holm():
    n = 8
    wrong = _with_p(n, 0.03)  # below zero at 95 %, not at Holm's level
    noise = np.linspace(-1, 1, n)[::-1]
    got = judge("C1", ALPHAS, _c1(n, [wrong, np.zeros(n), -noise], [noise * 0.5 + 1,
                                                                   noise + 1, np.zeros(n)]))
    first = got["comparisons"][0]
    assert first["sign"] == -1 and first["p_value"] == pytest.approx(0.03, rel=1e-6)
    # ranked third (the two clear mean-tracking differences come first): 0.05 / 2
    assert first["holm"]["rank"] == 3 and first["holm"]["level"] == pytest.approx(0.025)
    assert not first["holm"]["rejected"] and first["holm"]["interval"][1] > 0
    assert first["verdict_sign"] == 0 and got["verdict"] == "within noise"
    assert got["rule"]["family"] == 4 and "Holm" in got["rule"]["name"]
    assert got["seeds_needed"] is not None and got["seeds_needed"] > n
    assert got["seeds_needed_words"] == str(got["seeds_needed"])
    assert 0 <= got["power"] < 0.8
    # strong enough to survive Holm: does not hold, nothing more needed
    wrong = _with_p(n, 0.001)
    got = judge("C1", ALPHAS, _c1(n, [wrong, np.zeros(n), -noise], [noise * 0.5 + 1,
                                                                   noise + 1, np.zeros(n)]))
    assert got["verdict"] == "does not hold" and got["comparisons"][0]["holm"]["rejected"]
    assert got["seeds_needed"] is None and got["seeds_needed_words"] == "not needed (decided)"
    assert "wrong side after Holm" in got["evidence"]


def test_provisional_below_eight_seeds():
    for n, provisional in ((3, True), (7, True), (8, False), (12, False)):
        d = np.linspace(1, 2, n)
        got = judge("C1", ALPHAS, _c1(n, [2 * d, d, np.zeros(n)], [d, d, np.zeros(n)]))
        assert got["verdict"] == "holds" and got["provisional"] is provisional
        assert got["label"] == (f"holds (provisional: {n} seeds, fewer than 8)"
                                if provisional else "holds")


def test_diverged_seeds_are_left_out_of_the_paired_differences_and_reported_apart():
    n = 8
    d = np.linspace(1, 2, n)
    data = _c1(n, [2 * d, d, np.zeros(n)], [d, d, np.zeros(n)])
    data["tracking_error_min"][2][3] = 50.0  # seed 3 diverged at alpha 0.5
    data["diverged"][2][3] = True
    got = judge("C1", ALPHAS, data)
    assert got["verdict"] == "holds"  # on the seven converged pairs
    by = {(c["alpha_a"], c["alpha_b"], c["row"]): c for c in got["comparisons"]}
    c = by[(0.05, 0.5, "tracking_error_min")]
    assert c["n"] == 7 and c["left_out_diverged"] == 1
    assert by[(0.02, 0.05, "tracking_error_min")]["n"] == 8
    assert got["divergence"][2]["diverged"] == 1 and got["divergence"][2]["runs"] == 8
    assert "diverged in 1 of 8 runs at α = 0.5" in got["evidence"]
    assert got["robustness"] == 7 / 8  # the seed's own numbers: 50 m at 0.5 fails C1
