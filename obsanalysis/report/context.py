"""What the report's sections share: the :class:`Context` they are built in (the
study, the typesetter, figure numbering and drawing, the caches), the :class:`Section`
record, and the words and readers more than one section uses (metric names, the
scenario of a table, a model's recorded facts, seeds, claim verdicts).

Figures are requested by name (:meth:`Context.figure`) while the sections are built, so
they are numbered in document order, and drawn afterwards (:meth:`Context.draw_figures`),
from the cache or in worker processes. A figure's cache key is the digest of its
function's name and arguments, the source of :mod:`obsanalysis.report.figures` and the
matplotlib version.
"""

from __future__ import annotations

import functools
import hashlib
import os
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field

import numpy as np

from . import figures as F
from .cache import DiskCache, digest, source_hash
from .equations import MathRenderer
from .format import number
from .load import Study, Table

METRIC_WORDS = {"O1": "inverse condition number",
                "O2": "determinant squared: D-optimal",
                "O3": "trace of the EKF covariance: A-optimal",
                "O4": "smallest eigenvalue of the information: E-optimal"}
"""How the report names each metric, with its optimal-design criterion (Salaris et al.,
ICRA 2017; :mod:`obsanalysis.nmpc.information`): O1 is the condition number's inverse."""


def model_facts(study: Study, model: str) -> dict:
    """What the results record about ``model`` (study.json ``models``, written by
    :func:`obsanalysis.study.pipeline.model_facts`); empty for an older study."""
    facts = (study.raw.get("models") or {}).get(model)
    return facts if isinstance(facts, dict) else {}


def _hashable(obj):
    """``obj`` with numpy arrays replaced by a digest of their bytes (for cache keys)."""
    if isinstance(obj, np.ndarray):
        a = np.ascontiguousarray(obj)
        return ["ndarray", a.dtype.str, list(a.shape),
                hashlib.sha256(a.tobytes()).hexdigest()]
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, Mapping):
        return {str(k): _hashable(v) for k, v in sorted(obj.items(), key=lambda kv: str(kv[0]))}
    if isinstance(obj, (list, tuple)):
        return [_hashable(v) for v in obj]
    if isinstance(obj, (set, frozenset)):
        return sorted((_hashable(v) for v in obj), key=repr)
    return obj


@dataclass
class Context:
    """What builders share: the study, the math typesetter, the figures and the caches.

    A builder asks for a figure with :meth:`figure` and gets its number and caption at
    once; its ``src`` comes from the on-disk cache when the same inputs were drawn
    before, else it is drawn in up to ``jobs`` worker processes (:class:`Started`),
    started as soon as it is asked for, so the figures are drawn while the other
    sections are built; :meth:`draw_figures` waits for them after all builders ran.
    """

    study: Study
    derivations: dict = field(default_factory=dict)
    math: MathRenderer = field(default_factory=MathRenderer)
    figures: list = field(default_factory=list)
    extra: dict = field(default_factory=dict)
    cache: DiskCache = field(default_factory=DiskCache)
    pdf: bool = False  # also draw every figure as PDF (``item["pdf"]``, base64)
    on_figure: Callable | None = None  # called with each figure drawn (progress)
    jobs: int | None = None  # worker processes for the figures (None: the cores)
    _pending: list = field(default_factory=list, repr=False)  # (item, kind, args, kwargs, key)
    _todo: list = field(default_factory=list, repr=False)  # ... of them not in the cache
    _drawn: list = field(default_factory=list, repr=False)  # after draw_figures
    _pool: object = field(default=None, repr=False)  # Started: the SVGs, then the PDFs

    def figure(self, caption: str, kind: str, *args, key=None, **kwargs) -> dict:
        """Number a figure ``kind(*args, **kwargs)`` (a function of :mod:`.figures`).

        ``key`` is what the drawing depends on beyond the arguments' values; by default
        the arguments themselves (arrays by the digest of their bytes). Returns
        ``{number, caption, src, id}``; ``src`` is set from the cache here, or by
        :meth:`draw_figures`.
        """
        n = len(self.figures) + 1
        item = {"number": n, "caption": caption, "src": None, "id": f"figure-{n}"}
        self.figures.append(item)
        parts = _hashable([kind, args, kwargs] if key is None else [kind, key, kwargs])
        cache_key = digest("figure", parts, _FIGURE_CODE, _mpl_version())
        entry = (item, kind, args, kwargs, cache_key)
        self._pending.append(entry)
        svg = self.cache.get("figures", cache_key, "svg")
        item["pdf"] = self.cache.get("figures", cache_key, "pdf.b64") if self.pdf else None
        if F.safe_svg(svg):  # else drawn again
            item["src"], item["svg"] = F.svg_data_uri(svg), svg
        else:
            self._todo.append(entry)
            # drawn in this one process, kept for the export's PDF (F.KEEP_FIGURES); in a
            # pool a PDF lands in the worker that drew its SVG only about half the time,
            # which measured no faster than drawing again
            self._started().submit(0, F.render_svg, (kind, args, kwargs, cache_key[:16],
                                                     self.pdf and self.jobs == 1))
        return item

    def _started(self) -> Started:
        if self._pool is None:
            self._pool = Started(self.jobs)
        return self._pool

    def draw_figures(self) -> dict:
        """Fill in every pending figure's ``src``; returns ``{"cached", "drawn"}`` counts.

        The figures not in the cache are drawn in the workers when there are at least
        :data:`PARALLEL_MIN` of them, else here; each drawn SVG is written to the cache.
        With ``pdf`` the exports' PDFs that the cache lacks are queued in the same
        workers behind the SVGs, and go on being drawn after this returns, while the
        report's own PDF is written (embedding a figure's fonts, Type 42 subset by
        fontTools, costs about three times drawing its SVG); :meth:`put_pdfs` waits for
        them.
        """
        todo, self._todo = self._todo, []
        pool = self._started()
        self._drawn += self._pending
        self._pending = []
        if self.pdf:
            for _item, kind, args, kwargs, key in self._pdfs_missing():
                pool.submit(1, F.render_pdf, (kind, args, kwargs, key[:16]))
        svgs = pool.results(0)  # on failure the caller stops the workers (stop_drawing)
        if not self.pdf:
            self.stop_drawing()
        for (item, *_rest, key), svg in zip(todo, svgs):
            self.cache.put("figures", key, svg, "svg")
            item["src"], item["svg"] = F.svg_data_uri(svg), svg
            if self.on_figure is not None:
                self.on_figure(item)
        return {"cached": len(self.figures) - len(todo), "drawn": len(todo)}

    def _pdfs_missing(self) -> list:
        """The drawn figures whose export PDF the cache lacked (``pdf`` only)."""
        return [t for t in self._drawn if self.pdf and not t[0].get("pdf")]

    def put_pdfs(self) -> None:
        """Wait for the exports' PDFs queued by :meth:`draw_figures` (``pdf`` only), then
        fill in each figure's ``pdf`` (base64) and write it to the cache."""
        pool, self._pool = self._pool, None
        if pool is None:
            return
        try:
            pdfs = pool.results(1)
        finally:
            pool.cancel()
            F.forget_kept()
        for (item, *_rest, key), pdf in zip(self._pdfs_missing(), pdfs):
            self.cache.put("figures", key, pdf, "pdf.b64")
            item["pdf"] = pdf

    def stop_drawing(self) -> None:
        """Stop the figure workers and drop what they have not drawn (a render that
        failed or was interrupted, or one without exports once its SVGs are in)."""
        pool, self._pool = self._pool, None
        if pool is not None:
            pool.cancel()
        F.forget_kept()


PARALLEL_MIN = 4  # fewer figures than this are drawn here


class Started:
    """Calls run in up to ``jobs`` worker processes (default, and at most: the cores), each
    started as it is submitted, once at least :data:`PARALLEL_MIN` have been, when
    ``jobs`` is above 1; fewer are computed here when their results are asked for.

    Calls are submitted to numbered groups (:meth:`submit`); the workers take them in
    the order submitted, and :meth:`results` waits for one group and gives its results
    in that order. :meth:`cancel` stops the pool and drops what has not run.

    Workers are forked (they start in milliseconds and need no importable ``__main__``),
    and only from a single-threaded process, where forking is safe; otherwise, or if no
    pool can be made or it breaks, :meth:`results` computes a group here, when asked.
    """

    def __init__(self, jobs: int | None):
        import multiprocessing as mp

        self.jobs = (os.cpu_count() or 1) if jobs is None else max(1, int(jobs))
        self.calls: dict = {}  # group -> [(fn, call)], in the order submitted
        self.futures: dict = {}  # group -> [future], with a pool
        self.ex = None
        self._can = self.jobs > 1 and "fork" in mp.get_all_start_methods()

    def submit(self, group: int, fn: Callable, call: tuple) -> None:
        self.calls.setdefault(group, []).append((fn, call))
        if self.ex is not None:
            self.futures.setdefault(group, []).append(self.ex.submit(fn, *call))
        elif self._can and sum(map(len, self.calls.values())) >= PARALLEL_MIN:
            self._start()

    def _start(self) -> None:
        """The pool, once (forked only from a single-threaded process), and every call so
        far submitted to it, group by group."""
        import multiprocessing as mp
        import threading
        from concurrent.futures import ProcessPoolExecutor

        self._can = False  # one attempt
        if threading.active_count() != 1:
            return
        try:
            # all forked at once: no more than the cores (the calls are CPU-bound)
            self.ex = ProcessPoolExecutor(max_workers=min(self.jobs, os.cpu_count() or 1),
                                          mp_context=mp.get_context("fork"))
            self.futures = {g: [self.ex.submit(fn, *c) for fn, c in calls]
                            for g, calls in sorted(self.calls.items())}
        except OSError:  # no pool here: computed serially
            self.cancel()

    def results(self, group: int = 0) -> list:
        """Group ``group``'s results, in the order submitted (computed here without a
        pool)."""
        calls = self.calls.get(group, [])
        if self.ex is None:
            return [fn(*c) for fn, c in calls]
        from concurrent.futures.process import BrokenProcessPool

        try:
            return [f.result() for f in self.futures.get(group, [])]
        except BrokenProcessPool:  # a worker died: this group computed here, and the rest
            self.cancel()
            return [fn(*c) for fn, c in calls]

    def cancel(self) -> None:
        self._can = False
        if self.ex is not None:
            self.ex.shutdown(wait=True, cancel_futures=True)
            self.ex = None


@functools.lru_cache(maxsize=1)
def _mpl_version() -> str:
    """matplotlib's version (a figure's cache key; read once: the package metadata lookup
    took 15 ms a figure, 0.6 s of a 43-figure render)."""
    from importlib import metadata

    try:
        return metadata.version("matplotlib")
    except metadata.PackageNotFoundError:
        return "?"


_FIGURE_CODE = source_hash(F)


@dataclass(frozen=True)
class Section:
    """A report section: its anchor id, heading, partial template and builder."""

    id: str
    title: str
    template: str
    build: Callable[[Context], dict | None]


def scenario(t: Table) -> str:
    """Words for a table's scenario, e.g. ``unicycle, static target, O1``."""
    return f"{t.model}, {t.target} target, {t.metric} ({METRIC_WORDS.get(t.metric, t.metric)})"


def study_seeds(study: Study) -> int:
    """The seeds per table cell of the study (study.json ``seeds``; 1 if not recorded)."""
    try:
        return max(1, int(study.raw.get("seeds") or 1))
    except (TypeError, ValueError):
        return 1


VERDICTS = ("holds", "does not hold", "within noise", "not judged")


def verdict(claim) -> str:
    """A claim's verdict: ``holds``, ``does not hold``, ``within noise`` or ``not judged``.

    ``claim`` is a claim dict of study.json (its ``verdict``); for a study written before
    the ensemble judging (only ``holds``) or a bare bool, ``holds``/``does not hold``/
    ``not judged``.
    """
    if isinstance(claim, dict):
        if claim.get("verdict") in VERDICTS:
            return claim["verdict"]
        claim = claim.get("holds")
    return {True: "holds", False: "does not hold"}.get(claim, "not judged")


MIN_SEEDS = 8  # paper_tables.json "judging": fewer paired seeds make a verdict provisional


def _holm_words(k: dict) -> str:
    """A comparison's Holm step in words (empty for a study judged before Holm)."""
    h = k.get("holm")
    if not isinstance(h, dict) or number(h.get("level")) is None:
        return ""
    level = f"level {number(h['level']):.3g} (rank {h.get('rank')} of {h.get('family')})"
    if not h.get("rejected"):
        return f"{level}: not rejected"
    return f"{level}: rejected, " + ("wrong side" if k.get("verdict_sign") == -1
                                     else "claimed side")


def claim_view(c: dict, seeds: int) -> dict:
    """A claim for the templates: verdict, provisional mark, robustness in words, the rule,
    power and seeds needed, the paired differences with their Holm steps."""
    rob = number(c.get("robustness"))
    n = int(c.get("seeds") or seeds or 1)
    comps = []
    for k in c.get("comparisons") or []:
        ci = k.get("ci95") or [None, None]
        frac = k.get("kind") == "fraction"
        comps.append({"claim": k.get("claim", ""), "mean": number(k.get("mean")),
                      "lo": number(ci[0]), "hi": number(ci[1]), "n": k.get("n"), "fraction": frac,
                      "sign": {1: "above zero", -1: "below zero", 0: "contains zero"}.get(
                          k.get("sign"), "–") if not frac else
                      {1: "above 1/2", -1: "below 1/2" if k.get("alpha_a") is not None
                       else "not zero", 0: "contains 1/2"}.get(k.get("sign"), "–"),
                      "holm": _holm_words(k)})
    v = verdict(c)
    provisional = c.get("provisional")
    if provisional is None:  # a study judged before the provisional label
        provisional = v != "not judged" and 2 <= n < MIN_SEEDS
    rule = c.get("rule") if isinstance(c.get("rule"), dict) else {}
    return dict(c, verdict=v, robustness=rob, seeds=n,
                held_in=None if rob is None else int(round(rob * n)), comparisons=comps,
                first_seed=c.get("first_seed"), provisional=bool(provisional),
                provisional_words=(f"provisional: {n} seeds, fewer than {MIN_SEEDS}"
                                   if provisional else ""),
                rule_words=rule.get("words"), power=number(c.get("power")),
                seeds_needed_words=c.get("seeds_needed_words"))
