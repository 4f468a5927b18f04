"""The extended report (tests/report_fixture.py: three seeds, sweeps): the ensemble,
trade-off-front, divergence-map, claim-verdict and discussion sections.

A module of its own so that its rendering runs beside the default report's
(tests/test_report.py) when the tier runs on several workers.
"""

from __future__ import annotations

import base64
import json
import re
import sys
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).parent))

from report_fixture import (  # noqa: E402
    EVIL,
    FRONT_METRICS,
    SCENARIOS,
    WEIGHTS,
    make_study,
    make_sweeps,
    pdf_text,
    section_html,
)

from obsanalysis.report import render as R  # noqa: E402
from obsanalysis.report import sections as S  # noqa: E402
from obsanalysis.report.load import load_sweep  # noqa: E402


@pytest.fixture(scope="module")
def extended(tmp_path_factory):
    root = tmp_path_factory.mktemp("extended")
    study = root / "study"
    make_study(study, seeds=3, tables=("I", "IV", "VII"), k=40, evil=True, missing=(),
               diverged=(("IV", 2, 1),))
    raw = json.loads((study / "study.json").read_text())
    t = raw["tables"][0]  # one paper value surely inside our interval
    t["paper"]["estimation_error_mean"][0] = t["ensemble"]["mean"]["estimation_error_mean"][0]
    (study / "study.json").write_text(json.dumps(raw))
    sweeps = make_sweeps(study / "sweeps", SCENARIOS, weights=WEIGHTS, evil=True,
                         missing=(("O2", 0.5),))
    # jobs=1: the tier runs on two workers already (a figure pool would only add start-up);
    # HTML only: its PDF (half the rendering) is test_extended_report_pdf_has_every_caption's
    # in the slow tier, and the default report's PDF is checked in tests/test_report.py
    paths = R.render_report(study, root / "out", formats=("html",), sweeps=sweeps, jobs=1,
                            exports=False)
    html = Path(paths["html"]).read_text(encoding="utf-8")
    return {"root": root, "study_dir": study, "sweep_dirs": sweeps, "study": raw,
            "sweeps": [load_sweep(d) for d in sweeps], "html": html}


def test_ensemble_cells_show_intervals_and_where_the_paper_falls(extended):
    sec = section_html(extended["html"], "ensembles")
    inside = outside = 0
    for t in extended["study"]["tables"]:
        for key, means in t["ensemble"]["mean"].items():
            for i, m in enumerate(means):
                lo, hi = t["ensemble"]["ci95"][key][i]
                p = t["paper"][key][i]
                inside += lo <= p <= hi
                outside += not lo <= p <= hi
                assert f"{m:.4f}<span class=\"interval\">[{lo:.4f}, {hi:.4f}]</span>" in sec
    assert inside >= 1 and outside >= 1
    assert sec.count("✓ inside</span></td>") == inside
    assert sec.count("✗ outside</span></td>") == outside
    assert f"{inside} of {inside + outside} of the paper" in sec
    # Table IV, alpha = 0.5: one of three seeds diverged
    iv = sec[sec.index("Table IV over 3 seeds"):]
    assert re.search(r'<td class="differs">33 % of 3<span class="interval">\[6 %, 79 %\]'
                     r'</span></td>', iv)  # with its Wilson interval


def test_claims_carry_their_robustness(extended):
    sec = section_html(extended["html"], "ensembles")
    # three seeds: every verdict is provisional (paper_tables.json "judging": at least 8)
    assert sec.count("(provisional: 3 seeds, fewer than 8)") == len(
        [c for t in extended["study"]["tables"] for c in t["claims"]])
    claims = [c for t in extended["study"]["tables"] for c in t["claims"]]
    assert claims
    for c in claims:
        if c["robustness"] is None:
            assert "robustness not evaluated" in sec
        else:
            k = round(c["robustness"] * 3)
            assert f"holds in {k} of 3 realisations ({100 * c['robustness']:.0f} %)" in sec


def _argmin(sweeps, weights):
    pts = [(weights["tracking"] * p["tracking_mean"] + weights["estimation"]
            * p["estimation_mean"], sw.metric, p["alpha"])
           for sw in sweeps for p in sw.points if p["runs"]]
    return min(pts)


def test_recommendation_is_the_weighted_argmin(extended):
    sec = section_html(extended["html"], "fronts")
    recs = re.findall(r'<p class="recommendation">(.*?)</p>', sec, re.S)
    assert len(recs) == len(SCENARIOS)
    for (model, target), rec in zip(SCENARIOS, recs):
        group = [sw for sw in extended["sweeps"] if sw.model.startswith(model)
                 and sw.target == target]
        assert len(group) == len(FRONT_METRICS[model])
        obj, metric, alpha = _argmin(group, WEIGHTS)
        assert f", {metric} (" in rec and f"at α = {alpha:g} minimises 1 × mean tracking " \
            "error + 4 × mean estimation error" in rec
        assert f": {obj:.3f} m, with" in rec
        got = S.recommend(model, target, group, WEIGHTS)
        assert (got["metric"], got["alpha"]) == (metric, alpha)
        # the default weights give another answer on this data: the weights are used
        assert _argmin(group, {"tracking": 1.0, "estimation": 1.0})[1:] != (metric, alpha) \
            or model == "fish"


def test_pareto_set_over_all_metrics_of_a_scenario(extended):
    group = [sw for sw in extended["sweeps"] if sw.target == "moving"]
    pts = [(sw.metric, p) for sw in group for p in sw.points if p["runs"]]
    front = {(m, p["alpha"]) for m, p in pts
             if not any(q["tracking_mean"] <= p["tracking_mean"]
                        and q["estimation_mean"] <= p["estimation_mean"] and q is not p
                        and (q["tracking_mean"], q["estimation_mean"])
                        != (p["tracking_mean"], p["estimation_mean"]) for _n, q in pts)}
    got = S.recommend("unicycle", "moving", group, WEIGHTS)
    assert set(got["pareto"]) == front and front


def _figures(html, caption_start):
    out = []
    for src, cap in re.findall(r'<img src="data:image/svg\+xml;base64,([^"]+)"[^>]*>\s*'
                               r"<figcaption>Figure \d+: ([^<]*)", html):
        if cap.startswith(caption_start):
            out.append(base64.b64decode(src).decode("utf-8"))
    return out


def test_fronts_figures_one_per_scenario(extended):
    sec = section_html(extended["html"], "fronts")
    figs = _figures(sec, "Trade-off fronts")
    assert len(figs) == len(SCENARIOS)
    for svg in figs:
        ET.fromstring(svg)
        assert "<image" not in svg
    assert "O2: no finished runs for α = 0.5" in sec  # missing sweep points are said


def test_divergence_heat_maps_and_sentences(extended):
    sec = section_html(extended["html"], "divergence")
    figs = _figures(sec, "Where the estimate survives")
    assert len(figs) == len(extended["sweeps"]) == 8
    for svg in figs:
        assert "<image" not in svg and "range noise 0.2 m" in svg  # vector, one panel per noise
    sentences = re.findall(r'<p class="alive">(.*?)</p>', sec, re.S)
    assert len(sentences) == 8
    for sw, text in zip(extended["sweeps"], sentences):
        cells = [c for c in sw.divergence_map if c["divergence_fraction"] is not None]
        worst = max(cells, key=lambda c: c["divergence_fraction"])
        assert text.startswith(sw.metric)
        assert (f"The worst cell is α = {worst['alpha']:g}, initial range "
                f"{worst['initial_range']:g} m, range noise {worst['range_std']:g} m") in text
        assert f"no run diverged in {sum(c['divergence_fraction'] == 0 for c in cells)} of " \
            f"{len(cells)} grid cells" in text


N_FIGURES = 3 * 4 + 2 + 3 + 3 + 8 + 3 * 2  # tables, the fish in the paper's setting,
# trade-off, fronts, maps, paths and estimates per scenario


def test_extended_report_escapes_and_has_every_caption(extended):
    html = extended["html"]
    assert EVIL not in html and "<script" not in html.lower()
    assert "unicycle &lt;script&gt;alert(1)&lt;/script&gt;, static target" in html
    numbers = [int(i) for i in re.findall(r"Figure\s+(\d+):", html)]
    assert numbers == list(range(1, N_FIGURES + 1))
    text = re.sub(r"<[^>]+>", " ", html)
    for t in ("I", "IV", "VII"):
        assert re.search(rf"Table\s+{t}\s+over\s+3\s+seeds", text)
    assert "Recommendation." in text and "Where estimation breaks down" in text
    assert not re.findall(r'(?:src|href)\s*=\s*["\']?\s*(?:https?:)?//', html)


@pytest.mark.slow
def test_extended_report_pdf_has_every_caption(extended, tmp_path):
    """The extended sections reach the PDF: every figure and table caption (the figures
    come from the fixture's report cache; the PDF is what takes the time)."""
    paths = R.render_report(extended["study_dir"], tmp_path / "out", formats=("pdf",),
                            sweeps=extended["sweep_dirs"], jobs=1, exports=False)
    pdf = pdf_text(paths["pdf"])
    for i in range(1, N_FIGURES + 1):
        assert re.search(rf"Figure\s+{i}:", pdf), f"Figure {i} missing from the PDF"
    for t in ("I", "IV", "VII"):
        assert re.search(rf"Table\s+{t}\s+over\s+3\s+seeds", pdf)
    assert "Recommendation." in pdf and "Where estimation breaks down" in pdf


# ------------------------------------------ verdicts, intervals, discussion, departures


def test_claims_show_three_verdicts_and_the_intervals_they_rest_on(extended):
    sec = section_html(extended["html"], "tables")
    for v in ("holds", "does not hold", "within noise"):
        assert f'<span class="verdict">{v}</span>' in sec
    assert sec.count("Judged on 3 paired seeds") == 4  # C1, C2 (Table I), C7 (IV), C9 (VII)
    for t in extended["study"]["tables"]:
        for c in t["claims"]:
            for k in c["comparisons"]:
                lo, hi = k["ci95"]
                want = (f"{100 * lo:.0f} % to {100 * hi:.0f} %" if k["kind"] == "fraction"
                        else f"{lo:.4f} to {hi:.4f}")
                assert f"<td>{k['claim']}</td>" in sec and want in sec


def test_discussion_is_generated_from_the_verdicts_and_paths(extended):
    sec = section_html(extended["html"], "discussion")
    agree = sec[sec.index("Where we agree"):sec.index("Where we differ")]
    differ = sec[sec.index("Where we differ"):]
    for t in extended["study"]["tables"]:
        for c in t["claims"]:
            line = f"{c['id']} (Table {t['id']}): {c['verdict']}"
            if c["verdict"] == "holds":
                assert line in agree
            else:
                assert line in differ
    iv = next(t for t in extended["study"]["tables"] if t["id"] == "IV")
    est = iv["ensemble"]["per_seed"]["estimation_error_mean"][2][1]  # the diverged run
    assert (f"Table IV (moving target, O1) at α = 0.5: the EKF diverged in 1 of 3 seeds "
            f"(the worst, seed 1, has a mean estimation error of {est:.2g} m)") in differ
    t1 = extended["study"]["tables"][0]  # Table I: O1, static: the paper's Sec. III-C check
    dev = [np.mean(v) for v in t1["ensemble"]["per_seed"]["path_deviation"]]
    assert f"{dev[0]:.0%} at α = 0.02" in sec and "the paper argues" in sec



def test_claim_view_shows_the_rule_provisional_power_and_holm_steps():
    """A claim judged by study.claims (the Holm rule) as the templates get it."""
    from obsanalysis.study.claims import ROWS, judge

    n, alphas = 4, [0.02, 0.05, 0.5]
    d = np.linspace(1, 2, n)
    data = {r: [[1.0] * n for _ in alphas] for r in ROWS}
    data["tracking_error_min"] = [list(3 * d), list(2 * d), [0.0] * n]
    data["tracking_error_mean"] = [list(d), list(d + np.array([0, 0.3, -0.2, 0.1])), [0.9] * n]
    data["diverged"] = [[False] * n for _ in alphas]
    data["path_deviation"] = [[0.0] * n for _ in alphas]
    c = dict(judge("C1", alphas, data), id="C1", table="I", text="t")
    v = S.claim_view(c, n)
    assert v["provisional"] and v["provisional_words"] == "provisional: 4 seeds, fewer than 8"
    assert "Holm" in v["rule_words"] and v["power"] == pytest.approx(c["power"])
    assert v["seeds_needed_words"] == c["seeds_needed_words"]
    assert all(k["holm"].startswith("level ") for k in v["comparisons"])
    assert any(k["holm"].endswith("rejected, claimed side") for k in v["comparisons"])
    old = S.claim_view({"verdict": "holds", "seeds": 8, "comparisons": [{"sign": 1}]}, 8)
    assert not old["provisional"] and old["comparisons"][0]["holm"] == ""
