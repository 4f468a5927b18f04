"""The report: renders, escapes, HTML and PDF agree, nothing remote, loads in Chromium.

Everything runs on a synthetic study directory (tests/report_fixture.py), so these tests
do not depend on the simulator; the report is rendered once per module.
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

from report_fixture import EVIL, make_study  # noqa: E402

from obsanalysis.errors import InputError  # noqa: E402
from obsanalysis.report import figures as F  # noqa: E402
from obsanalysis.report import render as R  # noqa: E402
from obsanalysis.report.compare import compare_cell, order_differs  # noqa: E402
from obsanalysis.report.load import load_study  # noqa: E402
from obsanalysis.report.math import MathRenderer  # noqa: E402

TABLES = ["I", "II", "III", "IV", "V", "VI", "VII", "VIII"]
CHROMIUM = shutil.which("chromium") or ("/usr/bin/chromium" if Path("/usr/bin/chromium").exists()
                                        else None)

DERIVATIONS = {  # a hand-made derivation dict as obsanalysis.report.derivations makes them
    "unicycle": {
        "model": "unicycle", "states": ["x_r", "y_r", "psi"], "inputs": ["u1", "u2"],
        "output_names": ["range_sq", "heading"], "order": 3, "generic_rank": 3,
        "full_rank": True, "rank_method": "symbolic",
        "rank_loss_conditions": ["u1"], "rank_loss_explained": ["the speed u1 is zero"],
        "observability_matrix": [["x_r", "y_r", "0"], ["0", "0", "1"]],
        "identities": {"eq12_eq16": {"equation": "C^-1 (12) = C^-1 (16)", "holds": True}},
        "latex": {"f": r"\begin{bmatrix} u_1\cos\psi \\ u_1\sin\psi \\ u_2 \end{bmatrix}",
                  "h": r"\begin{bmatrix} \tfrac12 (x_r^2 + y_r^2) \\ \psi \end{bmatrix}",
                  "position_block": r"\begin{bmatrix} x_r & y_r \\ v_{xr} & v_{yr} \end{bmatrix}",
                  "rank_loss_conditions": ["u_1 = 0"],
                  "metrics": {"det": r"\det(\mathcal{O}_p) = x_r v_{yr} - y_r v_{xr}",
                              "broken": r"x^"}},  # ziamath cannot typeset this one
    },
}


@pytest.fixture(scope="module")
def report(tmp_path_factory):
    root = tmp_path_factory.mktemp("report")
    make_study(root / "study", evil=True, missing=(("VI", 2),))
    paths = R.render_report(root / "study", root / "out", derivations=DERIVATIONS)
    html = Path(paths["html"]).read_text(encoding="utf-8")
    from pypdf import PdfReader

    text = " ".join(p.extract_text() or "" for p in PdfReader(paths["pdf"]).pages)
    return {"root": root, "paths": paths, "html": html, "pdf_text": re.sub(r"\s+", " ", text)}


def test_writes_html_and_pdf_and_nothing_else(report):
    out = report["root"] / "out"
    assert sorted(p.name for p in out.iterdir()) == ["report.html", "report.pdf"]
    assert Path(report["paths"]["pdf"]).read_bytes().startswith(b"%PDF")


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
    assert "does not hold" in html and "not evaluated" in html
    assert "Claim 8 about Table VIII." in html


def test_configuration_assumptions_and_versions(report):
    html = report["html"]
    for item in ("simulation duration", "EKF process noise", "target trajectory in fish runs"):
        assert item in html
    assert "Fish parameters are assumptions" in html and "K_D0" in html
    assert "weasyprint" in html and "casadi" in html


def test_math_is_svg_and_failures_are_recorded(report):
    html = report["html"]
    assert html.count('<span class="math') >= 6
    assert '<code class="math-fallback"' in html
    notes = html[html.index('id="notes"'):]
    assert "Expressions shown as text" in notes and "<code>x^</code>" in notes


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
    with pytest.raises(InputError, match="--format 'html,docx'"):
        R.parse_formats("html,docx")
    assert R.parse_formats("pdf") == ("pdf",)
    with pytest.raises(InputError, match="unknown report format docx"):
        R.render_report(tmp_path, tmp_path / "o", formats=("docx",))
    with pytest.raises(InputError, match="no study.json"):
        R.render_report(tmp_path, tmp_path / "o", formats=("html",))


def test_run_cli_refuses_bad_input_before_running(tmp_path):
    blocker = tmp_path / "file"
    blocker.write_text("x")
    base = dict(tables="all", quick=True, jobs=1, scheduler=None, seeds=1, cache=None,
                config=None, out=str(blocker / "rep"), format="html")
    with pytest.raises(InputError, match=str(blocker / "rep")):
        R.run_cli(argparse.Namespace(**base))
    with pytest.raises(InputError, match="--format"):
        R.run_cli(argparse.Namespace(**dict(base, format="htm")))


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
    assert "Table VIII" in dom and dom.count("<img") >= 34
