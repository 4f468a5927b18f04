"""The report: renders, escapes, HTML and PDF agree, nothing remote, loads in Chromium.

Everything runs on synthetic study and sweep directories (tests/report_fixture.py), so
these tests do not depend on the simulator. The default report (one seed, no sweeps) is
rendered once for the module; the extended one (three seeds, sweeps) is
tests/test_report_ensemble.py's.
"""

from __future__ import annotations

import argparse
import json
import re
import shutil
import subprocess
import sys
from html.parser import HTMLParser
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).parent))

from report_fixture import (  # noqa: E402
    DERIVATIONS,
    EVIL,
    SCENARIOS,
    make_study,
    make_sweeps,
    pdf_text,
    table_html,
)

from obsanalysis.commands import report as report_cmd  # noqa: E402
from obsanalysis.errors import InputError  # noqa: E402
from obsanalysis.models.plants import plant  # noqa: E402
from obsanalysis.report import figures as F  # noqa: E402
from obsanalysis.report import render as R  # noqa: E402
from obsanalysis.report.compare import compare_cell, order_differs  # noqa: E402
from obsanalysis.report.equations import MathRenderer  # noqa: E402
from obsanalysis.report.load import load_study  # noqa: E402
from obsanalysis.study import pipeline as P  # noqa: E402

# both targets and two metrics of the unicycle, a missing cell (VI), both fish tables: the
# other three unicycle tables would add 12 figures and nothing new to check
TABLES = ["I", "II", "VI", "VII", "VIII"]
CHROMIUM = shutil.which("chromium") or ("/usr/bin/chromium" if Path("/usr/bin/chromium").exists()
                                        else None)

@pytest.fixture(scope="module")
def report(tmp_path_factory):
    root = tmp_path_factory.mktemp("report")
    make_study(root / "study", evil=True, missing=(("VI", 2),), k=40, tables=tuple(TABLES))
    # jobs=1: the tier runs on two workers already (a figure pool would only add start-up)
    paths = R.render_report(root / "study", root / "out", derivations=DERIVATIONS,
                            exports=False, jobs=1)  # exports: test_report_caches.py
    html = Path(paths["html"]).read_text(encoding="utf-8")
    return {"root": root, "paths": paths, "html": html, "pdf_text": pdf_text(paths["pdf"])}


def test_writes_html_and_pdf_and_nothing_else(report):
    out = report["root"] / "out"
    assert sorted(p.name for p in out.iterdir()) == ["report.html", "report.pdf"]
    assert Path(report["paths"]["pdf"]).read_bytes().startswith(b"%PDF")


def test_pdf_bookmarks_keep_the_metric(report):
    from pypdf import PdfReader

    titles = []

    def walk(items):
        for x in items:
            walk(x) if isinstance(x, list) else titles.append(x.title)
    walk(PdfReader(report["paths"]["pdf"]).outline)
    assert "Table II · unicycle, static target, O2 (determinant squared: D-optimal)" in titles
    assert "Table VII · fish, static target, O1 (inverse condition number)" in titles


def test_html_escapes_study_strings(report):
    html = report["html"]
    assert EVIL not in html
    assert "&lt;script&gt;alert(1)&lt;/script&gt;" in html
    assert "<script" not in html.lower()


@pytest.mark.parametrize("where", ["html", "pdf_text"])
def test_every_table_and_figure_caption_is_present(report, where):
    doc = report[where]
    for t in TABLES:
        assert re.search(rf"Table\s+{t}\b", doc), f"Table {t} missing from {where}"
    n = len(re.findall(r"Figure\s+(\d+):", report["html"]))
    assert n >= 4 * len(TABLES) + 2  # four per table and the trade-off figures
    for i in range(1, n + 1):
        assert re.search(rf"Figure\s+{i}:", doc), f"Figure {i} missing from {where}"


def test_no_remote_assets(report):
    assert not re.findall(r'(?:src|href)\s*=\s*["\']?\s*(?:https?:)?//', report["html"])


def test_missing_run_is_shown_not_dropped(report):
    html = report["html"]
    section = html[html.index('id="table-VI"'):html.index('id="table-VII"')]
    assert section.count(">missing<") >= 4  # all four rows of alpha = 0.5
    assert "Missing runs (not drawn): α = 0.5" in section


def test_differences_highlighted_and_claims_shown(report):
    html = report["html"]
    assert 'class="ours differs"' in html
    # one seed: no verdict beyond noise, but the single realisation is reported
    claims = html[html.index('id="tables"'):html.index('id="discussion"')]
    study = json.loads((report["root"] / "study" / "study.json").read_text())
    n_claims = sum(len(t["claims"]) for t in study["tables"])
    assert n_claims >= 5 and claims.count('<span class="verdict">not judged</span>') == n_claims
    assert "One seed: no noise estimate, no verdict" in claims
    assert "in seed 0 alone (the table above): does not hold" in claims
    assert "Claim 8 about Table VIII." in html
    assert "ours, seed 0" in html and "(seed 0, one realisation)" in html


def test_configuration_assumptions_and_versions(report):
    html = report["html"]
    for item in ("simulation duration", "EKF process noise", "target trajectory in fish runs"):
        assert item in html
    assert "Fish parameters are assumptions" in html and "K_D0" in html
    assert 'id="configuration-appendix"' in html and '<pre class="config">' not in html
    appendix = html[html.index('id="configuration-appendix"'):]
    assert "<code>base_config.note</code></th><td>fixture &lt;script&gt;" in appendix
    fish = table_html(html, "fish-parameters")
    rows = re.findall(r"<tr><td><code>(.*?)</code></td><td class=\"num\">(.*?)</td><td>(.*?)</td>",
                      fish)
    assert ("K_D0", "6", "kg/m") in rows and ("m_h", "20", "kg") in rows
    assert ("input_limits.u3", "-0.785 to 0.785 (closed loop: -0.524 to 0.524)", "rad") in rows
    assert all(v and u for _n, v, u in rows)  # every value and unit filled in
    assert "weasyprint" in html and "casadi" in html


def test_math_is_svg_and_failures_are_recorded(report):
    html = report["html"]
    assert html.count('<span class="math') >= 6
    assert '<code class="math-fallback"' in html
    notes = html[html.index('id="notes"'):]
    assert "Expressions shown as text" in notes and "<code>x^</code>" in notes


def test_derivation_states_static_moving_and_straight_cases_in_words(report):
    html = report["html"]
    sec = html[html.index('id="derivations"'):html.index('id="tables"')]
    assert "Generic rank for a static target (v_xta = 0 m/s, v_yta = 0 m/s):" in sec
    assert "Moving target (v_xta = 0.1, v_yta = 0 m/s" in sec
    assert "Driving straight (u2 = 0):</strong> generic rank 3 (full)" in sec
    assert "and the rank is lost exactly where it vanishes" in sec
    assert "C^-1 (12) = C^-1 (16) (checked symbolically, at 20 random 50-digit points" in sec
    assert "eq12_eq16" not in sec and "by exact" not in sec and "by symbolic" not in sec


def test_math_renderer_fallback_escapes():
    m = MathRenderer()
    assert "<svg" in m(r"\frac{a}{b}")
    out = m(r"\left( <b>")
    assert "<b>" not in out and "&lt;b&gt;" in out
    assert [latex for latex, _ in m.failures] == [r"\left( <b>"]


def test_compare_rules():
    assert compare_cell(1.0, 0.4).differs and compare_cell(0.4, 1.0).differs
    assert not compare_cell(1.0, 0.6).differs
    assert compare_cell(None, 1.0).missing and not compare_cell(None, 1.0).differs
    assert order_differs([1, 2, 3], [3, 2, 1]) is True
    assert order_differs([1, 2, None], [1, 5, 0]) is False
    assert order_differs([1, None, None], [1, 2, 3]) is None


def test_loads_the_contract_layout_too(tmp_path):
    """Flat run keys under runs/ and top-level claims (docs/CONTRACTS.md) read the same."""
    make_study(tmp_path, k=20)
    raw = json.loads((tmp_path / "study.json").read_text())
    raw["claims"] = [c for t in raw["tables"] for c in t.pop("claims")]
    for t in raw["tables"]:
        t["runs"] = [r[0].split("/")[-1] if r[0] else "gone" for r in t["runs"]]
    (tmp_path / "study.json").write_text(json.dumps(raw))
    study = load_study(tmp_path)
    assert len(study.claims) == 9
    vi = study.tables[5]
    assert [r.status for r in vi.runs] == ["ok", "ok", "missing"]
    assert vi.run_for(0.02).trajectory()["tracker"].shape == (21, 2)


def test_bad_format_and_study(tmp_path):
    from obsanalysis.textvalues import parse_formats

    with pytest.raises(InputError, match="formats 'html,docx'") as e:
        parse_formats("html,docx", R.FORMATS)
    assert e.value.param == "formats"
    assert parse_formats("pdf", R.FORMATS) == ("pdf",)
    with pytest.raises(InputError, match="unknown report format docx"):
        R.render_report(tmp_path, tmp_path / "o", formats=("docx",))
    with pytest.raises(InputError, match="no study.json"):
        R.render_report(tmp_path, tmp_path / "o", formats=("html",))


def test_run_cli_refuses_bad_input_before_running(tmp_path, capsys):
    from obsanalysis.cli import main

    blocker = tmp_path / "file"
    blocker.write_text("x")
    base = ["report", "--tables", "all", "--quick", "--jobs", "1", "--seeds", "1",
            "--out", str(blocker / "rep")]
    assert main([*base, "--format", "html"]) == 2
    assert str(blocker / "rep") in capsys.readouterr().err
    assert main([*base, "--format", "htm"]) == 2
    assert "error: --format 'htm': use html, pdf or html,pdf" in capsys.readouterr().err
    with pytest.raises(InputError, match="formats 'htm'"):  # the library names parameters
        report_cmd.run(argparse.Namespace(
            tables="all", quick=True, jobs=1, scheduler=None, seeds=1, cache=None,
            config=None, out=str(blocker / "rep"), format="htm", fronts=False,
            alphas=None, ranges=None, noise=None, weights=None, sweeps=None,
            estimators=None))


def test_pdf_failure_leaves_no_report(tmp_path, monkeypatch):
    make_study(tmp_path / "s", k=20)
    out = tmp_path / "o"
    out.mkdir()
    (out / "report.html").write_text("stale")
    (out / "report.pdf").write_text("stale")

    def boom(html_file, pdf_file):
        Path(pdf_file).write_text("half a pdf")
        raise OSError("disk full")

    monkeypatch.setattr(R, "_write_pdf", boom)
    with pytest.raises(R.ReportError, match="disk full"):
        R.render_report(tmp_path / "s", out, sections=[])
    assert list(out.iterdir()) == []


def test_figure_functions_return_figures():
    t = np.linspace(0, 10, 51)
    tr = {"t": t, "tracker": np.c_[np.cos(t), np.sin(t)], "target": np.zeros((51, 2)),
          "est_error": 0.1 + 0 * t, "track_error": 1 + 0 * t,
          "P": np.tile(np.eye(2) * 0.01, (51, 1, 1)), "O1": -0.5 + 0 * t, "O2": -1 + 0 * t,
          "sigma_min": 0.5 + 0 * t, "u": np.ones((50, 2)), "u_lo": np.zeros(2),
          "u_hi": np.full(2, 2.0)}
    traces = [("α = 0.5", tr)]
    figs = [F.paths_figure(traces), F.errors_figure(traces), F.observability_figure(traces),
            F.inputs_figure(traces), F.tradeoff_figure({"O1": [(0.5, 0.1, 1.0)]})]
    for i, fig in enumerate(figs):
        svg = F.to_svg(fig, salt=str(i))
        assert "<svg" in svg
        assert not re.search(r'(?:href\s*=\s*["\']|url\()\s*(?:https?:)?//', svg)
    assert np.allclose(F.two_sigma(tr["P"]), 2 * np.sqrt(0.02))
    assert "matplotlib.pyplot" not in sys.modules


class _Refs(HTMLParser):
    def __init__(self):
        super().__init__()
        self.refs = []

    def handle_starttag(self, tag, attrs):
        a = dict(attrs)
        for key in ("src", "href", "data"):
            if tag in ("img", "link", "object", "script", "iframe", "source") and a.get(key):
                self.refs.append(a[key])


def test_all_asset_references_resolve(report):
    parser = _Refs()
    parser.feed(report["html"])
    assert parser.refs, "expected embedded figures"
    base = Path(report["paths"]["html"]).parent
    for ref in parser.refs:
        assert ref.startswith("data:") or (base / ref).is_file(), ref


@pytest.mark.browser
@pytest.mark.skipif(CHROMIUM is None, reason="Debian chromium not installed")
def test_chromium_loads_and_draws(report, tmp_path):
    html = Path(report["paths"]["html"]).resolve()
    shot = tmp_path / "shot.png"
    flags = [CHROMIUM, "--headless", "--no-sandbox", "--disable-gpu",
             "--disable-background-networking", "--disable-component-update", "--disable-sync",
             "--no-first-run", "--hide-scrollbars", f"--user-data-dir={tmp_path / 'profile'}"]
    subprocess.run(flags + [f"--screenshot={shot}", "--window-size=1200,1600", html.as_uri()],
                   check=True, capture_output=True, timeout=60)
    from PIL import Image

    pixels = np.asarray(Image.open(shot).convert("L"), dtype=float)
    assert pixels.std() > 10, "screenshot is blank"
    dom = subprocess.run(flags + ["--dump-dom", html.as_uri()], check=True, capture_output=True,
                         timeout=60, text=True).stdout
    assert "Table VIII" in dom and dom.count("<img") >= 4 * len(TABLES) + 2


def test_quick_notice_on_top_of_quick_reports_only(report, tmp_path):
    html = report["html"]
    assert 'id="quick-notice"' in html
    assert html.index('id="quick-notice"') < html.index("<h1>") < html.index('<nav class="toc"')
    first = pdf_text(report["paths"]["pdf"], pages=[0])
    assert "Quick look, not the study" in first
    assert "Contents" in first  # the title page holds the table of contents
    make_study(tmp_path / "s", tables=("I",), k=10, missing=(), quick=False)
    # the notice is the page's, not a section's: the page alone, no figure drawn
    full = R.render_html(tmp_path / "s", sections=[], jobs=1)
    assert "<h1>" in full and 'id="quick-notice"' not in full


def test_fish_departures_stand_beside_the_fish_tables(report):
    html = report["html"]
    for tid, nxt in (("VII", 'id="table-VIII"'), ("VIII", 'id="tradeoff"')):
        sec = html[html.index(f'id="table-{tid}"'):html.index(nxt)]
        assert f'id="departures-{tid}"' in sec
        assert "control step / horizon</td><td>0.2 s / 1 s</td><td>0.2 s / 5 s" in sec
    assert 'id="departures-I"' not in html


def test_fish_run_in_the_papers_setting_stands_beside_table_vii(report):
    html = report["html"]
    sec = html[html.index('id="table-VII"'):html.index('id="table-VIII"')]
    beside = sec[sec.index('id="paper-setting-VII"'):]
    assert "The paper's own setting beside ours" in beside
    assert "ours (the defaults)</td><td>1 s / 10 s" in beside
    assert "the paper&#39;s setting</td><td>0.2 s / 1 s" in beside
    assert "missing" not in beside.split("</table>")[0]
    assert len(re.findall(r"<figcaption>Figure", beside)) == 2
    assert html.count('class="paper-setting"') == 1


def test_paper_setting_costs_one_run_per_departing_model():
    from obsanalysis.study.tables import paper, table_configs

    by_id = {t["id"]: t for t in paper()["tables"]}
    ids = ["I", "VII", "VIII"]
    plan = {t: table_configs(by_id[t], 2, True, {}) for t in ids}
    beside = P.paper_setting_plan(ids, plan, by_id)
    assert [(b["model"], b["table"]) for b in beside] == [("fish", "VII")]
    c, ours = beside[0]["config"], beside[0]["ours"]
    assert ours in plan["VII"] and ours.scenario.seed == 0 and ours.nmpc.alpha == 0.7
    assert (c.simulation.dt, c.nmpc.horizon) == (0.2, 1.0)
    assert (ours.simulation.dt, ours.nmpc.horizon) == (1.0, 10.0)
    assert c.replace(dt=1.0, horizon=10.0) == ours  # nothing else differs
    assert c.simulation.duration == plant("fish").quick_duration


# ---------------------------------------------------------------- report --fronts


def _namespace(out, **kw):
    base = dict(tables="I,VII", quick=True, jobs=1, scheduler=None, seeds=2, cache=None,
                config=None, out=str(out), format="html", fronts=True, alphas=None,
                ranges=None, noise=None, weights="tracking=1,estimation=2", sweeps=None,
                estimators=None)
    return argparse.Namespace(**(base | kw))


@pytest.mark.slow  # end to end (a compile, a sweep, a render): the fast tier's time
def test_report_fronts_runs_one_sweep_per_scenario_and_metric(tmp_path, monkeypatch, capsys):
    import obsanalysis.symbolic.latex as D

    calls = []

    def fake_study(tables, out_dir, **kw):
        assert tables == ["I", "VII"]
        return make_study(out_dir, tables=("I", "VII"), k=20, missing=())

    def fake_sweep(model, target, metric, alphas, out_dir, **kw):
        calls.append(dict(kw, model=model, target=target, metric=metric, alphas=alphas,
                          out_dir=Path(out_dir)))
        made = make_sweeps(tmp_path / "made" / str(len(calls)), ((model, target),),
                           weights=kw["weights"])
        src = next(d for d in made if d.name.endswith(metric))
        Path(out_dir).mkdir(parents=True, exist_ok=True)
        (Path(out_dir) / "sweep.json").write_text((src / "sweep.json").read_text())
        return Path(out_dir) / "sweep.json"

    monkeypatch.setattr(P, "run_study", fake_study)
    monkeypatch.setattr(P, "run_sweep", fake_sweep)
    monkeypatch.setattr(D, "derivations_for", lambda models, cache: {})
    out = tmp_path / "rep"
    assert report_cmd.run(_namespace(out)) == 0
    err = capsys.readouterr().err  # one progress count over the whole command
    steps = re.findall(r"^\[(\d+)/(\d+)\] (.*)$", err, re.M)
    assert [s[2] for s in steps[:1]] == ["derivations"] and steps[-1][2] == "tables and figures"
    assert any(s[2] == "PDF" for s in steps) is False  # format html only: no PDF step
    assert int(steps[-1][0]) == int(steps[-1][1]) == len(steps)
    assert sum(s[2].startswith("figure") for s in steps) == len(
        re.findall(r"<figcaption>Figure", (out / "report.html").read_text(encoding="utf-8")))
    got = [(c["model"], c["target"], c["metric"]) for c in calls]
    assert got == [("unicycle", "static", m) for m in ("O1", "O2", "O3")] + \
        [("fish", "static", m) for m in ("O1", "O2")]
    for c in calls:
        assert c["out_dir"] == out / "study" / "sweeps" / f"{c['model']}_static_{c['metric']}"
        assert Path(c["cache_dir"]) == out / "study" / "runs"
        assert (c["alphas"], c["ranges"], c["noises"], c["seeds"]) == ("0:1:5", "3,7", "0.1", 2)
        assert c["duration"] == plant(c["model"]).quick_duration
        assert c["weights"] == {"tracking": 1.0, "estimation": 2.0}
    html = (out / "report.html").read_text(encoding="utf-8")
    assert 'id="fronts"' in html and 'id="divergence"' in html
    assert 'id="ensembles"' not in html  # one seed in this study


def test_report_fronts_refuses_bad_grids_before_running(tmp_path, monkeypatch, capsys):
    def never(*a, **kw):
        raise AssertionError("the study must not start")

    from obsanalysis.cli import main

    monkeypatch.setattr(P, "run_study", never)
    for flag, value, what in (("--alphas", "0:2:3", "--alphas: 2 is outside"),
                              ("--ranges", "3,,7", "--ranges: '3,,7' has an empty entry"),
                              ("--noise", "x", "--noise: 'x' is not a number"),
                              ("--weights", "speed=1", "--weights: speed is not")):
        assert main(["report", "--tables", "I,VII", "--quick", "--fronts", "--format", "html",
                     "--out", str(tmp_path / "r"), flag, value]) == 2
        assert what in capsys.readouterr().err
        with pytest.raises(InputError, match=what[2:]) as e:  # the API's: its parameter
            report_cmd.run(_namespace(tmp_path / "r", **{flag[2:]: value}))
        assert e.value.param == flag[2:]
    assert not (tmp_path / "r").exists()
    plan = P.front_plan(["I", "IV", "VII"], weights="tracking=1,estimation=2")
    assert plan["scenarios"] == list(SCENARIOS)
    assert (plan["alphas"], plan["ranges"], plan["noise"]) == ("0:1:11", "3,7,12", "0.1")
    assert plan["weights"] == {"tracking": 1.0, "estimation": 2.0}
    assert P.front_plan(["I"], fronts=False) is None


def test_default_report_has_no_ensemble_front_or_divergence_sections(report):
    for sid in ("ensembles", "fronts", "divergence"):
        assert f'id="{sid}"' not in report["html"]
