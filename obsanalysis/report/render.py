"""Study directory and sweep files -> HTML report -> PDF of that same HTML.

Only results files are read (``study.json`` and its runs, ``sweep.json``) and the
derivation dicts handed in: running the study, the sweeps and the derivations is
:func:`obsanalysis.study.pipeline.run_report` (``obsanalysis report``).

Writes are atomic: the HTML goes to a temporary file, the PDF is made from that file
(WeasyPrint), then the PDF and finally the HTML are moved into place with
:func:`os.replace`. If anything fails, the temporary files and any stale report of
the requested formats are removed and the error is raised, so a partial or out-of-date
report never looks complete.

A re-render from cached runs is fast because figures, typeset equations and derivations
are cached too (``<study>/report-cache``, :mod:`obsanalysis.report.cache`); what remains
is mostly WeasyPrint laying out and drawing the PDF.
"""

from __future__ import annotations

import datetime as _dt
import logging
import os
import tempfile
import time
from pathlib import Path

import jinja2

from .._version import __version__
from ..errors import InputError, ObsError
from ..results import WRITE_ERRNOS, OutputError, write_error
from ..settings import flatten
from .cache import DiskCache
from .context import Context
from .equations import MathRenderer
from .format import FILTERS
from .load import empty_study, load_study, load_sweeps
from .sections import SECTIONS

TEMPLATES = Path(__file__).resolve().parent.parent / "templates"
FORMATS = ("html", "pdf")
_UMASK = os.umask(0o022)
os.umask(_UMASK)
_MODE = 0o666 & ~_UMASK  # mkstemp makes 0600 files; a report is for reading


class ReportError(ObsError, RuntimeError):
    """The report could not be rendered (template, figure or PDF failure)."""


def environment(templates_dir: Path = TEMPLATES) -> jinja2.Environment:
    """The report's jinja2 environment: autoescape on, strict undefined, number filters."""
    env = jinja2.Environment(loader=jinja2.FileSystemLoader(str(templates_dir)), autoescape=True,
                             undefined=jinja2.StrictUndefined, trim_blocks=True,
                             lstrip_blocks=True)
    env.filters.update(FILTERS)
    return env


def render_html(study_dir, derivations: dict | None = None, sections=None,
                templates_dir: Path = TEMPLATES, *, sweeps=None, cache: bool = True,
                jobs: int | None = None) -> str:
    """The report as an HTML string (self-contained: CSS inline, figures as data: URIs).

    ``sweeps`` are sweep directories or ``sweep.json`` paths for the fronts and divergence
    sections (none by default). With ``cache`` figures and equations are read from, and
    written to, ``<study>/report-cache`` (:mod:`obsanalysis.report.cache`); figures not
    cached are drawn in up to ``jobs`` worker processes.
    """
    return _build(study_dir, derivations, sections, templates_dir, sweeps=sweeps,
                  cache=cache, jobs=jobs)[0]


def _build(study_dir, derivations=None, sections=None, templates_dir: Path = TEMPLATES, *,
           sweeps=None, cache: bool = True, jobs=None, pdf_figures: bool = False,
           progress=None, cache_root=None, study_raw=None):
    """``(html, context)``: :func:`render_html` and what the exports need."""
    root = study_dir if study_dir is not None else cache_root
    store = DiskCache.for_study(root) if cache and root is not None else DiskCache()
    study = load_study(study_dir, study_raw) if study_dir is not None else empty_study()
    ctx = Context(study=study, derivations=dict(derivations or {}),
                  math=MathRenderer(cache=store), cache=store, pdf=pdf_figures, jobs=jobs)
    if sweeps:
        ctx.extra["sweeps"] = load_sweeps(sweeps)
    built = []
    try:  # the figures are drawn in workers as the sections ask for them
        for sec in SECTIONS if sections is None else sections:
            try:
                data = sec.build(ctx)
            except ObsError:
                raise
            except Exception as exc:  # noqa: BLE001 - one line naming the section
                raise ReportError(f"report section {sec.id!r} failed: "
                                  f"{type(exc).__name__}: {exc}") from exc
            if data is not None:
                built.append({"id": sec.id, "title": sec.title, "template": sec.template,
                              "data": data})
        if progress is not None:
            progress.add(len(ctx.figures))
            ctx.on_figure = lambda item: progress.step(f"figure {item['number']}")
        stats = ctx.draw_figures()  # with pdf_figures the exports' PDFs go on being drawn
        if progress is not None:
            for _ in range(stats["cached"]):
                progress.step("figure (cached)")
        env = environment(templates_dir)
        html = env.get_template("report.html.j2").render(
            sections=built, study=ctx.study, version=__version__, n_figures=len(ctx.figures),
            quick=quick_notice(ctx.study),
            generated=_dt.datetime.now(_dt.UTC).strftime("%Y-%m-%d %H:%M UTC"))
    except BaseException:
        ctx.stop_drawing()
        raise
    ctx.extra["built"] = built
    return html, ctx


def quick_notice(study) -> dict | None:
    """What the ``--quick`` notice says (run durations per model, seeds); None if not quick."""
    if not study.raw.get("quick"):
        return None
    durations = {}
    for t in study.tables:
        for r in t.runs:
            d = flatten((r.summary or {}).get("config")).get("duration") if r.ok else None
            if d is not None:
                durations.setdefault(t.model, set()).add(float(d))
    words = ", ".join(f"{m}: {'/'.join(f'{d:g}' for d in sorted(v))} s"
                      for m, v in durations.items())
    return {"durations": words or "durations not recorded", "seeds": study.raw.get("seeds")}


def _write_pdf(html_file: Path, pdf_file: Path) -> None:
    import weasyprint

    logger = logging.getLogger("weasyprint")
    level = logger.level
    logger.setLevel(logging.ERROR)  # its CSS warnings about SVG presentation attributes are noise
    try:
        weasyprint.HTML(filename=str(html_file)).write_pdf(str(pdf_file))
    finally:
        logger.setLevel(level)


def _remove(*paths) -> None:
    for p in paths:
        if p is not None:
            try:
                os.unlink(p)
            except OSError:  # absent, or not ours to remove (a directory)
                pass


def render_report(study_dir, out_dir, formats=FORMATS, derivations: dict | None = None,
                  basename: str = "report", sections=None, *, sweeps=None, cache: bool = True,
                  jobs: int | None = None, exports: bool = True, progress=None,
                  study_raw: dict | None = None) -> dict:
    """Render the study in ``study_dir`` into ``out_dir``; return ``{format: path}`` written.

    With ``exports`` also every table as CSV and LaTeX (booktabs) under
    ``out_dir/tables/`` and every figure as SVG and PDF under ``out_dir/figures/``
    (:mod:`obsanalysis.report.export`).

    Parameters
    ----------
    study_dir : path-like or None
        A study directory (``study.json`` and ``runs/``, docs/CONTRACTS.md); None for a
        report of ``sweeps`` alone (then the caches live in ``out_dir/report-cache``).
    out_dir : path-like
        Where ``<basename>.html`` and ``<basename>.pdf`` go (created if needed).
    formats : iterable of {"html", "pdf"}
    derivations : dict, optional
        ``{model name: derivation dict}`` in the derivation-JSON format, optionally with a
        ``"latex"`` entry of ready LaTeX strings (``f``, ``h``, ``observability_matrix``,
        ``position_block``, ``metrics``, ``rank_loss_conditions``). Without it the
        observability section is left out.
    basename : str
        File name stem of the outputs.
    sections : list of Section, optional
        Overrides :data:`obsanalysis.report.sections.SECTIONS`.
    sweeps : list of path-like, optional
        Sweep directories (or their ``sweep.json``) of :func:`obsanalysis.study.pipeline.run_sweep`:
        with them the report gains the trade-off fronts, recommendations and divergence
        maps; without, those sections are left out.
    cache : bool
        Reuse and keep rendered figures and equations in ``<study_dir>/report-cache``.
    jobs : int, optional
        Worker processes for figures not in the cache (default: the number of cores).
    exports : bool
        Write ``tables/`` and ``figures/`` beside the report.
    progress : obsanalysis.study.pipeline.Progress, optional
        A progress bar to advance (figures, PDF, exports).
    study_raw : dict, optional
        ``study.json`` as the study layer recomputed it from the runs
        (:func:`obsanalysis.study.tables.recheck`); the file itself otherwise.

    Raises
    ------
    InputError
        Unknown format, or an unreadable study directory.
    ReportError
        Rendering failed; no report of the requested formats is left behind.
    """
    formats = tuple(dict.fromkeys(formats))
    bad = [f for f in formats if f not in FORMATS]
    if bad or not formats:
        raise InputError(f"unknown report format {','.join(bad) or '(none)'}: "
                         "use html, pdf or html,pdf")
    out = Path(out_dir)
    created = not out.exists()
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise write_error(out, e) from None
    _remove_stale_temporaries(out, basename)
    targets = {f: out / f"{basename}.{f}" for f in formats}
    for t in targets.values():
        if t.is_dir() and not t.is_symlink():
            raise OutputError(f"{t} is a directory: cannot write the report there")
    if study_dir is None and not sweeps:
        raise InputError("nothing to report: give a study directory or sweeps")
    try:
        html, ctx = _build(study_dir, derivations, sections, sweeps=sweeps, cache=cache,
                           jobs=jobs, pdf_figures=exports, progress=progress,
                           cache_root=out, study_raw=study_raw)  # InputError passes up
    except BaseException as exc:
        if not isinstance(exc, InputError):  # bad input loses nothing already written;
            remove_reports(out, formats, basename)  # a failed render leaves no older report
        if created:  # looking like its result, and no directory it made
            try:
                out.rmdir()
            except OSError:
                pass
        if isinstance(exc, Exception) and not isinstance(exc, ObsError):
            raise ReportError(f"report rendering failed: {type(exc).__name__}: {exc}") from exc
        raise
    if progress is not None:
        progress.add(int("pdf" in targets) + int(exports))
    # the exports' figure PDFs, queued behind the SVGs (Context.draw_figures), are drawn
    # in the figure workers while WeasyPrint writes the report's PDF here
    tmp_html = tmp_pdf = None
    try:
        fd, tmp_html = tempfile.mkstemp(prefix=_temp_prefix(basename), suffix=".html",
                                        dir=out)
        with os.fdopen(fd, "w", encoding="utf-8") as fh:
            fh.write(html)
        os.chmod(tmp_html, _MODE)
        if "pdf" in targets:
            fd, tmp_pdf = tempfile.mkstemp(prefix=_temp_prefix(basename), suffix=".pdf",
                                           dir=out)
            os.close(fd)
            _write_pdf(Path(tmp_html), Path(tmp_pdf))
            os.chmod(tmp_pdf, _MODE)
            if progress is not None:
                progress.step("PDF")
            os.replace(tmp_pdf, targets["pdf"])
            tmp_pdf = None
        if "html" in targets:
            os.replace(tmp_html, targets["html"])
            tmp_html = None
    except BaseException as exc:
        ctx.stop_drawing()
        _remove(tmp_html, tmp_pdf, *targets.values())
        if isinstance(exc, OSError) and exc.errno in WRITE_ERRNOS:  # disk full, ...: exit 2
            raise write_error(out, exc) from None
        if isinstance(exc, Exception) and not isinstance(exc, ObsError):
            raise ReportError(f"report rendering failed: {type(exc).__name__}: {exc}") from exc
        raise
    _remove(tmp_html)
    written = {f: str(p) for f, p in targets.items()}
    if exports:
        try:
            ctx.put_pdfs()
        except Exception as exc:  # noqa: BLE001 - the report stands; its exports cannot
            raise ReportError(f"could not draw the figures as PDF: {type(exc).__name__}: "
                              f"{exc}") from exc
        _export(ctx, out)
        written.update(tables=str(out / "tables"), figures=str(out / "figures"))
        if progress is not None:
            progress.step("tables and figures")
    return written


def remove_reports(out_dir, formats=FORMATS, basename: str = "report") -> None:
    """Remove ``<basename>.<format>`` of ``formats`` in ``out_dir`` (files only): what a
    failed command calls so that no older report is left looking like its result."""
    out = Path(out_dir)
    for f in formats:
        t = out / f"{basename}.{f}"
        if t.is_file() or t.is_symlink():
            _remove(t)


def _export(ctx, out: Path) -> None:
    from .context import verdict
    from .export import export
    from .sections.configuration import parameter_tables

    claims = [dict(c, verdict=verdict(c)) for c in ctx.study.claims]
    try:
        export(out, ctx.study, claims, ctx.figures, parameter_tables(ctx.study))
    except OSError as exc:
        raise ReportError(f"could not write the tables and figures: {exc}") from exc


def _temp_prefix(basename: str) -> str:
    """Temporaries carry the writer's PID, so a later run can tell a dead writer's."""
    return f".{basename}.{os.getpid()}."


def _remove_stale_temporaries(out: Path, basename: str) -> None:
    """Remove ``.{basename}.PID.*.html|pdf`` left by a writer that was killed (its PID no
    longer runs); a concurrent writer's temporaries are kept."""
    for p in out.glob(f".{basename}.*"):
        if p.suffix not in (".html", ".pdf") or not p.is_file():
            continue
        pid = p.name[len(basename) + 2:].split(".", 1)[0]
        alive = True
        if pid.isdigit():
            try:
                os.kill(int(pid), 0)
            except ProcessLookupError:
                alive = False
            except PermissionError:
                pass
        else:  # an older version's temporary (no PID): stale once it is a day old
            alive = time.time() - p.stat().st_mtime < 86400
        if not alive:
            p.unlink(missing_ok=True)
