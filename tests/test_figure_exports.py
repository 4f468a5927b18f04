"""The report's figure exports (``OUT/figures/*.pdf``), drawn beside the report's PDF.

``draw_figures`` waits for the SVGs only; the exports' PDFs are queued in the same
workers behind them and drawn while WeasyPrint writes the report's PDF (``put_pdfs``
waits for them). The PDFs are those
:func:`obsanalysis.report.figures.render_pdf` draws, whichever process drew them; a
second render takes them from the figure cache; a figure that cannot be drawn as PDF is
one error naming it, the report already written stays.
"""

from __future__ import annotations

import base64
import sys
from pathlib import Path

import pytest

from obsanalysis.report import figures as F
from obsanalysis.report import render as R

sys.path.insert(0, str(Path(__file__).parent))

from report_fixture import make_study  # noqa: E402


@pytest.fixture
def study(tmp_path):
    make_study(tmp_path / "s", tables=("I",), k=20, missing=())
    return tmp_path / "s"


def _pdfs(out: Path) -> dict:
    return {p.name: p.read_bytes() for p in sorted((out / "figures").glob("*.pdf"))}


def test_exported_pdfs_are_render_pdfs_and_cached(study, tmp_path, monkeypatch):
    R.render_report(study, tmp_path / "a", formats=("html",), jobs=2)
    first = _pdfs(tmp_path / "a")
    assert first and all(b.startswith(b"%PDF") for b in first.values())
    # a second render draws no PDF (the cache has them) and exports the same bytes
    drawn = []
    real = F.render_pdf
    monkeypatch.setattr(F, "render_pdf", lambda *a: drawn.append(a[0]) or real(*a))
    _html, ctx = R._build(study, pdf_figures=True, jobs=1)
    ctx.put_pdfs()
    assert drawn == []
    assert sorted(base64.b64decode(f["pdf"]) for f in ctx.figures) == sorted(first.values())
    # ... which are render_pdf's own, drawn here (two of them: a PDF costs about 0.5 s)
    for item, kind, args, kwargs, _key in ctx._drawn[:2]:
        assert base64.b64decode(real(kind, args, kwargs)) == base64.b64decode(item["pdf"])


def test_a_figure_that_cannot_be_drawn_as_pdf_is_one_error(study, tmp_path, monkeypatch):
    def broken(*a):
        raise ValueError("no PDF today")

    monkeypatch.setattr(F, "render_pdf", broken)
    with pytest.raises(R.ReportError, match="could not draw the figures as PDF: ValueError"):
        R.render_report(study, tmp_path / "o", formats=("html",), jobs=1, cache=False)
    assert (tmp_path / "o" / "report.html").is_file()  # the report itself is written


def test_a_progress_bar_on_a_terminal_starts_no_thread(monkeypatch):
    """The figure workers fork only from a single-threaded process (report/context.Started);
    tqdm's monitor thread made a report run in a terminal draw every figure serially."""
    import threading

    from obsanalysis.study.pipeline import Progress

    monkeypatch.setattr(sys.stderr, "isatty", lambda: True)
    before = threading.active_count()
    bar = Progress(3, unit="step")
    try:
        assert bar.bar is not None  # a tqdm bar, as on a terminal
        bar.step("one")
        assert threading.active_count() == before
    finally:
        bar.close()


def test_figures_start_drawing_as_they_are_asked_for(study, monkeypatch):
    """With workers (``jobs`` > 1) a figure not in the cache is submitted when a section
    asks for it, so figures are drawn while the other sections are built; the SVGs are
    those drawn here, one by one."""
    from obsanalysis.report.context import PARALLEL_MIN, Started

    pool = Started(2)
    for i in range(PARALLEL_MIN - 1):
        pool.submit(0, pow, (2, i))
    assert pool.ex is None  # too few to start workers for
    pool.submit(0, pow, (2, PARALLEL_MIN - 1))
    pool.submit(1, pow, (3, 2))
    assert pool.ex is not None  # started: the calls run while the caller goes on
    assert pool.results(0) == [2 ** i for i in range(PARALLEL_MIN)]
    assert pool.results(1) == [9]
    pool.cancel()
    serial = Started(1)
    serial.submit(0, pow, (2, 5))
    assert serial.ex is None and serial.results(0) == [32]

    seen = {}
    real = R.Context.draw_figures

    def draw_figures(self):
        seen["started"] = self._pool is not None and self._pool.ex is not None
        return real(self)

    monkeypatch.setattr(R.Context, "draw_figures", draw_figures)
    _html, ctx = R._build(study, jobs=2, cache=False)
    monkeypatch.undo()
    assert seen["started"] and ctx._pool is None  # drawn, and the workers stopped
    _one, ctx1 = R._build(study, jobs=1, cache=False)
    assert [f["svg"] for f in ctx.figures] == [f["svg"] for f in ctx1.figures]


def _embedded_fonts(pdf: bytes) -> list:
    """The TrueType fonts a PDF embeds (``FontFile2``), parsed by fontTools."""
    import io

    import pypdf
    from fontTools.ttLib import TTFont

    fonts = []
    for obj in pypdf.PdfReader(io.BytesIO(pdf)).pages[0]["/Resources"]["/Font"].values():
        font = obj.get_object()
        desc = font.get("/FontDescriptor") or font["/DescendantFonts"][0].get_object()[
            "/FontDescriptor"]
        fonts.append(TTFont(io.BytesIO(desc.get_object()["/FontFile2"].get_data())))
    return fonts


def test_exported_fonts_leave_out_the_layout_tables_and_draw_the_same():
    """A figure's PDF embeds DejaVu subsets without their layout tables (a PDF never reads
    them) and draws, pixel for pixel, with the same text, what matplotlib's own export
    of the same figure draws."""
    import io

    import matplotlib
    import pypdfium2 as pdfium
    from matplotlib.backends import _backend_pdf_ps
    from matplotlib.figure import Figure
    from PIL import ImageChops

    fig = Figure(figsize=(5, 4))
    for i, ax in enumerate(fig.subplots(2, 1)):
        ax.plot(range(50), [((-1) ** i) * k * k for k in range(50)], label="estimate ± 2σ")
        ax.set_xlabel("t (s), α = 0.5, −x̂")
        ax.legend()
    ours = F.to_pdf(fig)
    buf = io.BytesIO()
    with matplotlib.rc_context({"pdf.fonttype": 42,
                                "font.family": ["DejaVu Sans", "sans-serif"]}):
        fig.savefig(buf, format="pdf", metadata={"CreationDate": None, "ModDate": None})
    theirs = buf.getvalue()

    def page(pdf):
        p = pdfium.PdfDocument(pdf)[0]
        return p.get_textpage().get_text_range(), p.render(scale=2).to_pil().convert("RGB")

    (t1, img1), (t2, img2) = page(ours), page(theirs)
    assert t1 == t2 and "α = 0.5" in t1
    assert ImageChops.difference(img1, img2).getbbox() is None
    assert any("GSUB" in f for f in _embedded_fonts(theirs))
    if hasattr(_backend_pdf_ps, "subset"):  # the matplotlib this was written for
        assert not any(t in f for f in _embedded_fonts(ours) for t in F.LAYOUT_TABLES)
    import fontTools.subset

    # put back afterwards
    assert getattr(_backend_pdf_ps, "subset", fontTools.subset) is fontTools.subset
