"""The report's sections: each a builder (study in, template data out) and a partial template.

To add a section write a builder ``def build(ctx: Context) -> dict | None`` and a partial
``templates/partials/<id>.html.j2``, and append a :class:`Section` to :data:`SECTIONS` (or
pass your own list to :func:`obsanalysis.report.render.render_report`). A builder
returning None leaves its section out (e.g. no derivations given, a single-seed study, no
sweeps), so the default report only grows when asked to. Builders run in document
order, so figure numbers follow the page; they never see SymPy or CasADi, only files and
dicts. Figures are requested by name (:meth:`Context.figure`) and drawn afterwards, from
the cache or in worker processes.

Beyond the paper (issue 7): :func:`build_ensembles` (mean and 95 % CI per cell over the
seeds, EKF divergence, the paper's number inside or outside, claim robustness),
:func:`build_fronts` (trade-off fronts of every metric per scenario and a recommendation
generated from the numbers, :func:`recommend`) and :func:`build_divergence` (heat maps of
EKF divergence over alpha x initial range per noise level, :func:`alive_sentence`).
"""

from __future__ import annotations

import hashlib
import json
import os
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field

import numpy as np

from ..settings import flatten
from . import discussion as D
from . import figures as F
from .cache import DiskCache, digest, source_hash
from .compare import RATIO, ROW_LABELS, compare_table
from .equations import MathRenderer
from .load import Study, Sweep, Table

METRIC_NAMES = {"O1": r"O_1 = -C^{-1}", "O2": r"O_2 = -\det(\mathcal{O}_p)^2",
                "O3": r"O_3 = \operatorname{tr} P", "O4": r"O_4 = -\lambda_{\min}(W_o)"}
METRIC_WORDS = {"O1": "inverse condition number", "O2": "determinant squared",
                "O3": "trace of the EKF covariance",
                "O4": "smallest eigenvalue of the observability Gramian"}
# the paper's setup_from_paper.not_given (used when study.json does not carry it)
NOT_GIVEN = ["simulation duration", "initial states", "noise standard deviations",
             "moving-target trajectory", "EKF process noise", "target trajectory in fish runs"]
# where each open assumption lives in a run's resolved configuration, and the target
# whose runs show it (None: any); an item that concerns one model alone names it in that
# model's facts (study.json "models": "not_given", from its plant spec)
NOT_GIVEN_KEYS = {
    "simulation duration": (None, ("duration", "dt")),
    "initial states": (None, ("x0", "u0", "x0_est", "P0", "est_init_std", "x0_spread")),
    "noise standard deviations": (None, ("range_std", "state_std", "noise")),
    "moving-target trajectory": ("moving", ("target_speed", "target_radius",
                                            "target_trajectory")),
    "EKF process noise": (None, ("process_std", "Q")),
    "target trajectory in fish runs": (None, ("target", "target_trajectory")),
}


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

    Figures are drawn after all builders ran (:meth:`draw_figures`): a builder asks for
    one with :meth:`figure`, gets its number and caption at once and its ``src`` filled
    in later, from the on-disk cache when the same inputs were drawn before, else in
    worker processes when there are several to draw.
    """

    study: Study
    derivations: dict = field(default_factory=dict)
    math: MathRenderer = field(default_factory=MathRenderer)
    figures: list = field(default_factory=list)
    extra: dict = field(default_factory=dict)
    cache: DiskCache = field(default_factory=DiskCache)
    pdf: bool = False  # also draw every figure as PDF (``item["pdf"]``, base64)
    on_figure: Callable | None = None  # called with each figure drawn (progress)
    _pending: list = field(default_factory=list, repr=False)

    def figure(self, caption: str, kind: str, *args, key=None, **kwargs) -> dict:
        """Number a figure ``kind(*args, **kwargs)`` (a function of :mod:`.figures`).

        ``key`` is what the drawing depends on beyond the arguments' values; by default
        the arguments themselves (arrays by the digest of their bytes). Returns
        ``{number, caption, src, id}``; ``src`` is set by :meth:`draw_figures`.
        """
        n = len(self.figures) + 1
        item = {"number": n, "caption": caption, "src": None, "id": f"figure-{n}"}
        self.figures.append(item)
        parts = _hashable([kind, args, kwargs] if key is None else [kind, key, kwargs])
        cache_key = digest("figure", parts, _FIGURE_CODE, _mpl_version())
        self._pending.append((item, kind, args, kwargs, cache_key))
        return item

    def draw_figures(self, jobs: int | None = None) -> dict:
        """Fill in every pending figure's ``src``; returns ``{"cached", "drawn"}`` counts.

        Figures not in the cache are drawn in up to ``jobs`` worker processes (default:
        the number of cores) when there are at least :data:`PARALLEL_MIN` of them, else
        here; each drawn SVG is written to the cache.
        """
        todo = []
        for item, kind, args, kwargs, key in self._pending:
            svg = self.cache.get("figures", key, "svg")
            pdf = self.cache.get("figures", key, "pdf.b64") if self.pdf else None
            if F.safe_svg(svg) and (pdf or not self.pdf):  # else drawn again
                item["src"], item["svg"], item["pdf"] = F.svg_data_uri(svg), svg, pdf
            else:
                todo.append((item, kind, args, kwargs, key))
        self._pending = []
        for (item, *_rest, key), got in zip(todo, _draw_all(todo, jobs, self.pdf)):
            svg, pdf = got if self.pdf else (got, None)
            self.cache.put("figures", key, svg, "svg")
            if pdf is not None:
                self.cache.put("figures", key, pdf, "pdf.b64")
            item["src"], item["svg"], item["pdf"] = F.svg_data_uri(svg), svg, pdf
            if self.on_figure is not None:
                self.on_figure(item)
        return {"cached": len(self.figures) - len(todo), "drawn": len(todo)}


PARALLEL_MIN = 4  # fewer figures than this are drawn here


def _draw_all(todo: list, jobs: int | None, pdf: bool = False) -> list:
    """SVG text of each ``(item, kind, args, kwargs, key)``, in order, in parallel if worth it.

    Workers are forked (they start in milliseconds and need no importable ``__main__``),
    and only from a single-threaded process, where forking is safe; otherwise, or if
    no pool can be made, the figures are drawn here.
    """
    import multiprocessing as mp
    import threading

    jobs = (os.cpu_count() or 1) if jobs is None else max(1, int(jobs))
    calls = [(kind, args, kwargs, key[:16], *((True,) if pdf else ()))
             for _item, kind, args, kwargs, key in todo]
    if (jobs > 1 and len(calls) >= PARALLEL_MIN and threading.active_count() == 1
            and "fork" in mp.get_all_start_methods()):
        from concurrent.futures import ProcessPoolExecutor
        from concurrent.futures.process import BrokenProcessPool

        try:
            with ProcessPoolExecutor(max_workers=min(jobs, len(calls)),
                                     mp_context=mp.get_context("fork")) as ex:
                return list(ex.map(F.render_svg, *zip(*calls)))
        except (OSError, BrokenProcessPool):  # no pool here: draw serially
            pass
    return [F.render_svg(*c) for c in calls]


def _mpl_version() -> str:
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


def claim_view(c: dict, seeds: int) -> dict:
    """A claim for the templates: verdict, robustness in words, the paired differences."""
    rob = _num(c.get("robustness"))
    n = int(c.get("seeds") or seeds or 1)
    comps = []
    for k in c.get("comparisons") or []:
        ci = k.get("ci95") or [None, None]
        frac = k.get("kind") == "fraction"
        comps.append({"claim": k.get("claim", ""), "mean": _num(k.get("mean")),
                      "lo": _num(ci[0]), "hi": _num(ci[1]), "n": k.get("n"), "fraction": frac,
                      "sign": {1: "above zero", -1: "below zero", 0: "contains zero"}.get(
                          k.get("sign"), "–") if not frac else
                      {1: "above 1/2", -1: "below 1/2" if k.get("alpha_a") is not None
                       else "not zero", 0: "contains 1/2"}.get(k.get("sign"), "–")})
    return dict(c, verdict=verdict(c), robustness=rob, seeds=n,
                held_in=None if rob is None else int(round(rob * n)), comparisons=comps,
                first_seed=c.get("first_seed"))


def _traces(t: Table):
    traces, missing = [], []
    for a in t.alphas:
        run = t.run_for(a)
        tr = run.trajectory() if run else None
        if tr is None:
            missing.append(a)
        else:
            traces.append((f"α = {a:g}", tr))
    return traces, missing


def _missing_note(missing) -> str:
    return (" Missing runs (not drawn): " + ", ".join(f"α = {a:g}" for a in missing) + "."
            if missing else "")


def _table_figures(ctx: Context, t: Table) -> list:
    traces, missing = _traces(t)
    if not traces:
        return []
    note = _missing_note(missing)
    paper_fig = f" (the paper's Fig. {t.figure})" if t.figure else ""
    where = f"Table {t.id}: {scenario(t)}"
    names = model_facts(ctx.study, t.model).get("input_labels") or t.raw.get("input_names")
    return [
        ctx.figure(f"Paths of the tracker for each α, {where}{paper_fig}; circles mark the "
                   f"start, squares the end, the star the target; equal axes." + note,
                   "paths_figure", traces),
        ctx.figure(f"Estimation error ‖p − p̂‖ with the EKF's bound 2√(tr P) (shaded; tr P is "
                   f"the expected squared error norm, so this is twice its RMS) and tracking "
                   f"error ‖τₑ‖ over time, {where}." + note, "errors_figure", traces),
        ctx.figure(f"Observability along the path, {where}: the three metrics C⁻¹, det(Oₚ)², "
                   f"tr P and the rank margin σ_min(Oₚ) at the true state (zero means Oₚ has "
                   f"lost rank)." + note, "observability_figure", traces),
        ctx.figure(f"Applied inputs against their bounds, {where}." + note, "inputs_figure",
                   traces, names),
    ]


def _paper_setting(ctx: Context, t: Table) -> dict | None:
    """The run of table ``t``'s model in the paper's own setting beside ours (study.json
    ``paper_setting``, :func:`obsanalysis.study.pipeline.paper_setting_plan`): numbers, paths
    and errors of both; None when the study has none for this table."""
    from .load import load_run

    rec = next((r for r in ctx.study.raw.get("paper_setting") or []
                if isinstance(r, dict) and r.get("table") == t.id), None)
    if rec is None:
        return None
    rows, traces = [], []
    for which, ref, label in (("our_setting", "ours_run", "ours (the defaults)"),
                              ("paper_setting", "paper_run", "the paper's setting")):
        s = rec.get(which) or {}
        run = load_run(ctx.study.path, rec.get(ref), rec.get("alpha"))
        summ = (run.summary or {}) if run.ok else {}
        setting = f"{_num(s.get('dt')) or 0:g} s / {_num(s.get('horizon')) or 0:g} s"
        rows.append({"label": label, "setting": setting,
                     "track_mean": (summ.get("tracking_error") or {}).get("mean"),
                     "track_min": (summ.get("tracking_error") or {}).get("min"),
                     "est_mean": (summ.get("estimation_error") or {}).get("mean"),
                     "failures": (summ.get("solver") or {}).get("failures", "–")
                     if run.ok else run.status})
        tr = run.trajectory() if run.ok else None
        if tr is not None:
            traces.append((f"{label}: {setting}", tr))
    ours, paper = rows
    text = (f"One cell of Table {t.id} ({t.metric}, α = {rec.get('alpha')}, seed "
            f"{rec.get('seed')}) run twice: with our step and horizon and with the paper's "
            f"({paper['setting']}), everything else equal.")
    if ours["track_mean"] is not None and paper["track_mean"] is not None:
        text += (f" The mean tracking error is {paper['track_mean']:.2f} m in the paper's "
                 f"setting against {ours['track_mean']:.2f} m in ours.")
    figures = []
    if traces:
        where = f"Table {t.id}, α = {rec.get('alpha')}, seed {rec.get('seed')}"
        figures = [
            ctx.figure(f"Paths in our setting and in the paper's ({paper['setting']}), "
                       f"{where}; circles mark the start, squares the end, the star the "
                       f"target; equal axes.", "paths_figure", traces),
            ctx.figure(f"Estimation and tracking error over time in our setting and in the "
                       f"paper's, {where}.", "errors_figure", traces)]
    return {"alpha": rec.get("alpha"), "seed": rec.get("seed"), "rows": rows,
            "text": text, "figures": figures}


def _name_words(names, units) -> list:
    """``[{name, unit}]`` of a model's states or outputs."""
    return [{"name": str(n), "unit": str((units or {}).get(n) or "")} for n in names or []]


def build_models(ctx: Context) -> dict | None:
    """Each model of the report in its own names: states, inputs (with the axis labels
    the figures use), outputs, units and description, as the results record them
    (study.json ``models``, sweep.json ``model_facts``). None when none is recorded."""
    seen: dict = {}
    for t in ctx.study.tables:
        facts = model_facts(ctx.study, t.model)
        if facts:
            seen.setdefault(str(facts.get("name") or t.model), (facts, t.model))
    for sw in ctx.extra.get("sweeps") or []:
        if sw.facts:
            seen.setdefault(sw.label, (sw.facts, sw.model))
    items = []
    for name, (facts, source) in seen.items():
        units = facts.get("units") or {}
        inputs = facts.get("inputs") or []
        labels = list(facts.get("input_labels") or []) + [None] * len(inputs)
        items.append({"name": name, "source": source if source != name else None,
                      "description": facts.get("description") or "",
                      "states": _name_words(facts.get("states"), units),
                      "inputs": [{"name": str(u), "unit": str(units.get(u) or ""),
                                  "label": None if labels[i] in (None, u, f"{u} ({units.get(u)})")
                                  else labels[i]} for i, u in enumerate(inputs)],
                      "outputs": _name_words(facts.get("outputs"), units),
                      "follows_paper": not facts.get("departures")})
    return {"items": items} if items else None


def build_summary(ctx: Context) -> dict | None:
    """Headline numbers: claims that hold, cells that differ, runs missing (None for a
    report of sweeps alone)."""
    if not ctx.study.tables:
        return None
    claims = ctx.study.claims
    n_cells = n_diff = n_order = 0
    for t in ctx.study.tables:
        for row in compare_table(t.ours, t.paper, len(t.alphas)):
            n_cells += sum(c.ours is not None and c.paper is not None for c in row.cells)
            n_diff += sum(c.differs for c in row.cells)
            n_order += bool(row.order_differs)
    runs = [r for t in ctx.study.tables for r in t.runs]
    verdicts = [verdict(c) for c in claims]
    return {
        "claims_total": len(claims),
        "claims_hold": verdicts.count("holds"),
        "claims_fail": verdicts.count("does not hold"),
        "claims_noise": verdicts.count("within noise"),
        "claims_open": verdicts.count("not judged"),
        "seeds": _seeds(ctx.study), "quick": bool(ctx.study.raw.get("quick")),
        "cells": n_cells, "cells_differ": n_diff, "orders_differ": n_order,
        "runs": len(runs), "runs_bad": [r for r in runs if not r.ok],
        "tables": [{"id": t.id, "scenario": scenario(t)} for t in ctx.study.tables],
        "ratio": RATIO,
    }


def _code_matrix(rows) -> list:
    return [[str(e) for e in row] for row in rows or []]


RANK_METHODS = {"exact": "computed exactly at random rational points",
                "symbolic": "computed symbolically",
                "numeric": "computed at random points in 50-digit arithmetic"}


def rank_method_words(method) -> str:
    """A derivation's ``rank_method`` key as a sentence fragment."""
    return RANK_METHODS.get(str(method), f"computed by the {method} method") if method else ""


def _identity_sentence(value: dict) -> str:
    """``C^-1 (12) = C^-1 (16) holds: checked symbolically at 20 random points ...``."""
    eq = value.get("equation") or value.get("statement") or value.get("text") or ""
    how = []
    if value.get("method"):
        how.append(f"checked {value['method']}ally" if value["method"] in ("symbolic", "numeric")
                   else f"checked by {value['method']}")
    if value.get("points"):
        how.append(f"at {value['points']} random 50-digit points")
    if value.get("max_discrepancy") is not None:
        how.append(f"largest difference {float(value['max_discrepancy']):.1e}")
    return eq + (" (" + ", ".join(how) + ")" if how else "")


def _identity(name, value, math: MathRenderer) -> dict:
    if isinstance(value, dict):
        holds = value.get("holds", value.get("verified", value.get("ok")))
        text = _identity_sentence(value)
        formula = math(value["latex"]) if value.get("latex") else None
    else:
        holds, text, formula = (value if isinstance(value, bool) else None), "", None
        if not isinstance(value, bool):
            text = str(value)
    return {"name": str(name), "holds": holds, "text": text, "formula": formula}


def _derivation(name: str, d: dict, math: MathRenderer) -> dict:
    tex = d.get("latex") or {}
    big = len(d.get("states", [])) > 6
    eqs = []
    if tex.get("f"):
        eqs.append(("dynamics", math(r"\dot{x} = f(x,u) = " + tex["f"], display=True)))
    if tex.get("h"):
        eqs.append(("outputs", math(r"y = h(x) = " + tex["h"], display=True)))
    if tex.get("observability_matrix") and not big:
        eqs.append((f"observability matrix, eq. (7) with l = {d.get('order', '?')} "
                    "(the paper's eq. 18 for the unicycle)",
                    math(r"\mathcal{O} = " + tex["observability_matrix"], display=True)))
    if tex.get("position_block"):
        eqs.append(("position block Oₚ (eq. 10; eq. 21 for the fish)",
                    math(r"\mathcal{O}_p = " + tex["position_block"], display=True)))
    metrics = [(k, math(v, display=True)) for k, v in (tex.get("metrics") or {}).items()
               if k != "inv_cond" or not tex.get("inv_cond_parts")]
    if tex.get("inv_cond_parts"):
        metrics += _inv_cond_equations(tex["inv_cond_parts"], math)
    formulas = tex.get("rank_loss_conditions") or []
    words = list(d.get("rank_loss_explained") or [])
    if any(c.get("case") == "u2=0" for c in d.get("cases") or []):  # analysed below instead
        words = [w.replace("(explore them with --when)", "(one such set, u2 = 0, is analysed "
                           "below)") for w in words]
    plain = d.get("rank_loss_conditions") or []
    conditions = []
    for i in range(max(len(words), len(plain), len(formulas))):
        conditions.append({
            "words": words[i] if i < len(words) else "",
            "formula": math(formulas[i]) if i < len(formulas) else None,
            "text": plain[i] if i < len(plain) else "",
        })
    O = d.get("observability_matrix") or []
    return {
        "name": str(d.get("model") or name), "equations": eqs, "metrics": metrics,
        "conditions": conditions,
        "states": d.get("states", []), "inputs": d.get("inputs", []),
        "outputs": d.get("outputs", []), "output_names": d.get("output_names", []),
        "order": d.get("order"), "generic_rank": d.get("generic_rank"),
        "full_rank": d.get("full_rank"), "rank_method": d.get("rank_method"),
        "shape": f"{len(O)} × {len(O[0]) if O else 0}" if O else None,
        "matrix_text": None if tex.get("observability_matrix") or big else _code_matrix(O),
        "position_text": None if tex.get("position_block")
        else _code_matrix(d.get("position_block")),
        "metrics_text": None if tex.get("metrics") else
        {k: str(v) for k, v in (d.get("metrics") or {}).items()},
        "identities": [_identity(k, v, math) for k, v in (d.get("identities") or {}).items()],
        "big": big, "rank_words": rank_method_words(d.get("rank_method")),
        "static": _static_words(d), "cases": [_case(c) for c in d.get("cases") or []],
    }


def _inv_cond_equations(parts: dict, math: MathRenderer) -> list:
    """C^-1 as eq. (16) over the rows X_r, V_r of O_p, then those three pieces.

    Expanded in the states the closed form is too wide to read at any size (hundreds to
    thousands of LaTeX characters); ``derive --format latex`` still prints it whole.
    """
    eqs = [("inv_cond", math(
        r"C^{-1} = \frac{2\,|\det\mathcal{O}_p|}{\|X_r\|^2 + \|V_r\|^2 + \sqrt{(\|X_r\|^2"
        r" - \|V_r\|^2)^2 + 4\,(X_r \cdot V_r)^2}} \quad \text{(eq. 16; } X_r, V_r "
        r"\text{ the rows of } \mathcal{O}_p)", display=True))]
    for key, head in (("X2", r"\|X_r\|^2"), ("V2", r"\|V_r\|^2"), ("XV", r"X_r \cdot V_r")):
        eqs.append((key, math(f"{head} = {parts[key]}", display=True)))
    return eqs


def _static_words(d: dict) -> str | None:
    """``for a static target (v_xta = v_yta = 0 m/s)`` when the model has a target velocity."""
    p = d.get("parameters") or {}
    if "v_xta" in p and "v_yta" in p:
        kind = "a static target" if not p["v_xta"] and not p["v_yta"] else "a moving target"
        return f"for {kind} (v_xta = {p['v_xta']:g} m/s, v_yta = {p['v_yta']:g} m/s)"
    return None


def _case(c: dict) -> dict:
    """A further case of the rank analysis (moving target, ``u2 = 0``) in words."""
    vals = ", ".join(f"{k} = {v:g}" for k, v in (c.get("values") or {}).items())
    if c.get("case") == "moving":
        title = (f"Moving target ({vals} m/s, the default moving target's velocity at "
                 f"t = 0, held constant)")
    elif c.get("case") == "u2=0":
        title = "Driving straight (u2 = 0)"
    else:
        title = vals or str(c.get("case"))
    rank = c.get("generic_rank")
    text = (f"generic rank {rank}" + (" (full)" if c.get("full_rank") else " (not full)")
            if rank is not None else "rank not computed")
    if c.get("rank_method"):
        text += ", " + rank_method_words(c["rank_method"])
    exact = c.get("det_zero_exactly")
    return {"title": title, "rank": text, "explained": list(c.get("rank_loss_explained") or []),
            "det": c.get("det"), "det_exact": exact}


def build_derivations(ctx: Context) -> dict | None:
    """Each model's equations, observability matrix, rank, rank-loss conditions and metrics."""
    if not ctx.derivations:
        return None
    defs = [(k, ctx.math(v, display=True)) for k, v in (
        ("O1", r"O_1 = -C^{-1}, \quad C^{-1} = \frac{\sigma_{\min}(\mathcal{O}_p)}"
               r"{\sigma_{\max}(\mathcal{O}_p)} = \frac{2\gamma|\sin\theta|}{\gamma^2 + 1 + "
               r"\sqrt{\gamma^4 + 2\gamma^2\cos 2\theta + 1}}"),
        ("O2", r"O_2 = -\det(\mathcal{O}_p)^2, \quad \det(\mathcal{O}_p) = x_r v_{yr} - y_r v_{xr}"
               r" = \|V_r\|\,\|X_r\|\sin\theta"),
        ("O3", r"O_3 = \operatorname{tr} P"),
        ("cost", r"J = \int_{T_0}^{T_1} \alpha\,\|\tau_e\|^2 + (1-\alpha)\,O \,\mathrm{d}t"))]
    return {"models": [_derivation(k, v, ctx.math) for k, v in ctx.derivations.items()],
            "definitions": defs}


def build_tables(ctx: Context) -> dict:
    """Per paper table: the comparison, the claims about it and its figures."""
    claims_by_table = {}
    seeds = _seeds(ctx.study)
    for c in ctx.study.claims:
        claims_by_table.setdefault(str(c.get("table")), []).append(claim_view(c, seeds))
    items = []
    for t in ctx.study.tables:
        bad = [r for r in t.runs if not r.ok]
        items.append({
            "id": t.id, "table": t, "scenario": scenario(t),
            "metric_tex": ctx.math(METRIC_NAMES.get(t.metric, t.metric)),
            "metric_words": METRIC_WORDS.get(t.metric, t.metric),
            "rows": compare_table(t.ours, t.paper, len(t.alphas)),
            "claims": claims_by_table.get(t.id, []),
            "bad_runs": bad,
            "missing_alphas": [a for a in t.alphas if t.run_for(a) is None],
            "figures": _table_figures(ctx, t),
            "seed": t.seed, "departures": model_facts(ctx.study, t.model).get("departures"),
            "paper_setting": _paper_setting(ctx, t),
        })
    if not items:
        return None
    return {"items": items, "ratio": RATIO, "seeds": seeds}


def build_tradeoff(ctx: Context) -> dict | None:
    """Per scenario (model, target): mean tracking vs mean estimation error per metric."""
    groups: dict = {}
    for t in ctx.study.tables:
        groups.setdefault((t.model, t.target), []).append(t)
    out = []
    for (model, target), tables in groups.items():
        def pts(which, tables=tables):
            out = {}
            for t in tables:
                rows = t.paper if which == "paper" else ours_rows(t)
                out[t.metric] = list(zip(t.alphas, (rows.get("estimation_error_mean")
                                                    or [None] * len(t.alphas)),
                                         (rows.get("tracking_error_mean")
                                          or [None] * len(t.alphas))))
            return out
        ids = ", ".join(f"Table {t.id}" for t in tables)
        n = _seeds(ctx.study)
        ours = f"ours (mean over {n} seeds)" if n > 1 else "ours (one realisation)"
        out.append(ctx.figure(f"Trade-off, {model}, {target} target ({ids}): mean tracking "
                              f"error against mean estimation error, one point per α, one curve "
                              f"per metric; filled: {ours}, hollow: the paper (one run each).",
                              "tradeoff_figure", pts("ours"), pts("paper")))
    return {"figures": out} if out else None


def ours_rows(t: Table) -> dict:
    """Our rows of a table: the ensemble means of a multi-seed study, else the one run."""
    return t.ensemble["mean"] if t.ensemble else t.ours


def _num(v):
    try:
        v = None if v is None else float(v)
    except (TypeError, ValueError):
        return None
    return v if v is not None and np.isfinite(v) else None


def _interval_cell(mean, ci, paper) -> dict:
    """A table cell of an ensemble: mean, 95 % interval and where the paper's value falls."""
    mean, paper = _num(mean), _num(paper)
    lo, hi = (_num(ci[0]), _num(ci[1])) if isinstance(ci, (list, tuple)) and len(ci) == 2 \
        else (None, None)
    inside = None
    if paper is not None and lo is not None and hi is not None:
        inside = lo <= paper <= hi
    return {"mean": mean, "lo": lo, "hi": hi, "paper": paper, "inside": inside,
            "missing": mean is None}


def _seeds(study: Study) -> int:
    try:
        return max(1, int(study.raw.get("seeds") or 1))
    except (TypeError, ValueError):
        return 1


def build_ensembles(ctx: Context) -> dict | None:
    """Per table: mean and 95 % CI over the seeds, EKF divergence, the paper inside or not.

    Left out (None) for a single-seed study: there is no interval to place the paper in.
    """
    seeds = _seeds(ctx.study)
    tables = [t for t in ctx.study.tables if t.ensemble]
    if seeds <= 1 or not tables:
        return None
    items, n_in, n_cmp = [], 0, 0
    for t in tables:
        ci = t.ensemble.get("ci95") or {}
        rows = []
        for key, (quantity, stat) in ROW_LABELS.items():
            means = list(t.ensemble["mean"].get(key) or []) + [None] * len(t.alphas)
            cis = list(ci.get(key) or []) + [None] * len(t.alphas)
            paper = list(t.paper.get(key) or []) + [None] * len(t.alphas)
            cells = [_interval_cell(means[i], cis[i], paper[i]) for i in range(len(t.alphas))]
            n_cmp += sum(c["inside"] is not None for c in cells)
            n_in += sum(c["inside"] is True for c in cells)
            rows.append({"quantity": quantity, "stat": stat, "cells": cells})
        div = list(t.raw.get("divergence_fraction") or []) + [None] * len(t.alphas)
        runs = [sum(r.ok and r.alpha is not None and abs(r.alpha - a) < 1e-12 for r in t.runs)
                for a in t.alphas]
        items.append({"id": t.id, "table": t, "scenario": scenario(t), "rows": rows,
                      "diverged": [_num(d) for d in div[:len(t.alphas)]], "runs": runs})
    claims = [claim_view(c, seeds) for c in ctx.study.claims]
    return {"items": items, "seeds": seeds, "inside": n_in, "compared": n_cmp,
            "claims": claims, "interval": tables[0].ensemble.get("interval")
            or "95 % interval"}


def pareto_set(points) -> list:
    """Indices of the points ``(tracking, estimation)`` no other point beats in both."""
    out = []
    for i, (a, b) in enumerate(points):
        if not any(c <= a and d <= b and (c < a or d < b)
                   for j, (c, d) in enumerate(points) if j != i):
            out.append(i)
    return out


def _scenarios(sweeps) -> dict:
    groups: dict = {}
    for sw in sweeps:
        groups.setdefault((sw.label, sw.target), []).append(sw)
    return groups


def _usable(p) -> bool:
    return bool(p.get("runs")) and _num(p.get("tracking_mean")) is not None \
        and _num(p.get("estimation_mean")) is not None


def objective(p, weights) -> float:
    """``w_t * mean tracking error + w_e * mean estimation error`` of a sweep point."""
    return (float(weights.get("tracking", 1.0)) * float(p["tracking_mean"])
            + float(weights.get("estimation", 1.0)) * float(p["estimation_mean"]))


def _ci_words(mean, ci) -> str:
    lo, hi = (ci or [None, None])[:2] if isinstance(ci, (list, tuple)) else (None, None)
    if _num(lo) is None or _num(hi) is None or lo == hi:
        return f"{mean:.3f} m"
    return f"{mean:.3f} m (95 % CI {lo:.3f} to {hi:.3f})"


def _alpha_list(alphas) -> str:
    return ", ".join(f"{a:g}" for a in alphas)


def recommend(model: str, target: str, sweeps, weights: dict) -> dict | None:
    """The (metric, alpha) minimising the weighted objective over a scenario's sweeps.

    Returns ``{"metric", "alpha", "objective", "point", "pareto": [(metric, alpha)],
    "runner_up", "text"}``, the sentence generated from these numbers alone; None when
    no point of any sweep has finished runs.
    """
    cands = [(sw.metric, p) for sw in sweeps for p in sw.points if _usable(p)]
    if not cands:
        return None
    order = {sw.metric: i for i, sw in enumerate(sweeps)}
    scored = sorted(cands, key=lambda mp: (objective(mp[1], weights), order[mp[0]],
                                           mp[1]["alpha"]))
    metric, best = scored[0]
    obj = objective(best, weights)
    front = pareto_set([(p["tracking_mean"], p["estimation_mean"]) for _m, p in cands])
    par = sorted(((cands[i][0], float(cands[i][1]["alpha"])) for i in front),
                 key=lambda ma: (order[ma[0]], ma[1]))
    runner = next(((m, p) for m, p in scored if m != metric), None)
    wt, we = float(weights.get("tracking", 1.0)), float(weights.get("estimation", 1.0))
    seeds = sorted({sw.seeds for sw in sweeps})
    n_runs = sum(int(p.get("runs") or 0) for _m, p in cands)
    text = (f"For the {model} with a {target} target, {metric} "
            f"({METRIC_WORDS.get(metric, metric)}) at α = {best['alpha']:g} minimises "
            f"{wt:g} × mean tracking error + {we:g} × mean estimation error over the "
            f"{len(cands)} (metric, α) points swept ({n_runs} runs, "
            f"{'/'.join(str(s) for s in seeds)} seed{'s' if seeds != [1] else ''} per grid "
            f"cell): {obj:.3f} m, with mean tracking error "
            f"{_ci_words(best['tracking_mean'], best.get('tracking_ci95'))} and mean "
            f"estimation error {_ci_words(best['estimation_mean'], best.get('estimation_ci95'))}.")
    div = _num(best.get("divergence_fraction"))
    if div:
        text += f" Its EKF diverged in {100 * div:.0f} % of the runs."
    if runner is not None:
        r_obj = objective(runner[1], weights)
        rel = (r_obj - obj) / obj if obj else None
        how = ("." if rel is None else " (a tie: within 1 %)." if rel < 0.01
               else f" ({100 * rel:.0f} % more).")
        text += (f" The best of another metric, {runner[0]} at α = {runner[1]['alpha']:g}, "
                 f"reaches {r_obj:.3f} m" + how)
    if float(best["alpha"]) == 1.0:
        text += (" At α = 1 the cost has no observability term (pure tracking), so there the "
                 "metric makes no difference.")
        below = next(((m, p) for m, p in scored if float(p["alpha"]) < 1.0), None)
        if below is not None:
            text += (f" The best point that does weigh observability is {below[0]} at "
                     f"α = {below[1]['alpha']:g}, with {objective(below[1], weights):.3f} m.")
    by_metric = {}
    for m, a in par:
        by_metric.setdefault(m, []).append(a)
    text += (" Pareto-optimal (no other point has both a lower mean tracking and a lower mean "
             "estimation error): " + "; ".join(f"{m} at α = {_alpha_list(a)}"
                                               for m, a in by_metric.items()) + ".")
    return {"metric": metric, "alpha": float(best["alpha"]), "objective": obj, "point": best,
            "pareto": par, "runner_up": runner, "text": text, "weights": {"tracking": wt,
                                                                          "estimation": we}}


def _grid_words(sw: Sweep) -> str:
    parts = [f"{sw.seeds} seed{'s' if sw.seeds != 1 else ''}"]
    if sw.ranges:
        parts.append(f"initial ranges {_alpha_list(sw.ranges)} m")
    if sw.noises:
        parts.append(f"range noise {_alpha_list(sw.noises)} m")
    return " × ".join(parts)


def build_fronts(ctx: Context) -> dict | None:
    """Per scenario: the trade-off fronts of all its metrics and a generated recommendation.

    Left out (None) unless the report was given sweeps (``obsanalysis report --fronts``).
    """
    sweeps = ctx.extra.get("sweeps") or []
    if not sweeps:
        return None
    items = []
    for (model, target), group in _scenarios(sweeps).items():
        weights = group[0].weights
        mixed = any(sw.weights != weights for sw in group)
        rec = recommend(model, target, group, weights)
        rows = []
        for sw in group:
            ok = [p for p in sw.points if _usable(p)]
            b = min(ok, key=lambda p: objective(p, weights)) if ok else None
            rows.append({"metric": sw.metric, "words": METRIC_WORDS.get(sw.metric, sw.metric),
                         "best": b, "objective": objective(b, weights) if b else None,
                         "missing": [p["alpha"] for p in sw.points if not _usable(p)],
                         "pareto": [p["alpha"] for p in ok if p.get("pareto")],
                         "grid": _grid_words(sw), "n_alphas": len(sw.points)})
        metrics = ", ".join(sw.metric for sw in group)
        ensemble = "; ".join(dict.fromkeys(_grid_words(sw) for sw in group))
        fig = ctx.figure(
            f"Trade-off fronts, {model}, {target} target ({metrics}): mean tracking error "
            f"against mean estimation error over {ensemble} per α (labelled), bars the 95 % "
            f"intervals; filled points are Pareto-optimal within their metric, ringed ones "
            f"over all metrics, the square is the recommendation.",
            "front_figure", {sw.metric: sw.points for sw in group},
            overall=rec["pareto"] if rec else None,
            best=(rec["metric"], rec["alpha"]) if rec else None)
        items.append({"model": model, "target": target, "recommendation": rec, "rows": rows,
                      "figure": fig, "weights": weights, "mixed_weights": mixed})
    return {"items": items}


def _runs_of_alphas(alphas, alive) -> str:
    """``0–0.5, 1`` for the alphas (sorted grid) whose flag in ``alive`` is set."""
    spans, start = [], None
    for i, ok in enumerate(list(alive) + [False]):
        if ok and start is None:
            start = i
        elif not ok and start is not None:
            a, b = alphas[start], alphas[i - 1]
            spans.append(f"{a:g}" if start == i - 1 else f"{a:g}–{b:g}")
            start = None
    return ", ".join(spans)


def _none_first(v):
    return -1.0 if v is None else float(v)


def alive_sentence(sw: Sweep) -> str:
    """Where the sweep's metric keeps the EKF estimate alive, in words, from its map."""
    cells = [c for c in sw.divergence_map if _num(c.get("divergence_fraction")) is not None]
    name = f"{sw.metric} ({METRIC_WORDS.get(sw.metric, sw.metric)})"
    if not cells:
        return f"{name}: no finished runs to judge."
    alphas = sorted({float(c["alpha"]) for c in sw.divergence_map})  # gaps break the spans
    n_runs = sum(int(c.get("runs") or 0) for c in cells)

    def lvl(v, unit=" m"):
        return "the default" if v is None else f"{v:g}{unit}"
    worst = max(cells, key=lambda c: c["divergence_fraction"])
    if worst["divergence_fraction"] == 0:
        return (f"{name}: the EKF kept the estimate in all {n_runs} runs, over α "
                f"{alphas[0]:g}–{alphas[-1]:g}" + (f", initial ranges {_alpha_list(sw.ranges)} m"
                                                   if sw.ranges else "")
                + (f" and range noise {_alpha_list(sw.noises)} m" if sw.noises else "") + ".")
    alive = sum(c["divergence_fraction"] == 0 for c in cells)
    parts = []
    for sd in sorted({c.get("range_std") for c in cells}, key=_none_first):
        for r in sorted({c.get("initial_range") for c in cells}, key=_none_first):
            row = {float(c["alpha"]): c["divergence_fraction"] == 0 for c in cells
                   if c.get("range_std") == sd and c.get("initial_range") == r}
            ok = _runs_of_alphas(alphas, [row.get(a, False) for a in alphas])
            where = f"starting {lvl(r)} away" + (f" with range noise {lvl(sd)}"
                                                 if sw.noises else "")
            parts.append(f"{where}, for {'α = ' + ok if ok else 'no α'}")
    return (f"{name}: no run diverged in {alive} of {len(cells)} grid cells ({n_runs} runs). "
            f"The EKF kept the estimate in every run " + "; ".join(parts) + ". The worst "
            f"cell is α = {worst['alpha']:g}, initial range {lvl(worst.get('initial_range'))}, "
            f"range noise {lvl(worst.get('range_std'))}, where "
            f"{100 * worst['divergence_fraction']:.0f} % of its {worst.get('runs')} runs "
            f"diverged.")


def build_divergence(ctx: Context) -> dict | None:
    """Per sweep that varied initial range or noise: a heat map of EKF divergence, in words too.

    Left out (None) unless the report was given such sweeps.
    """
    sweeps = [sw for sw in ctx.extra.get("sweeps") or [] if sw.has_grid and sw.divergence_map]
    if not sweeps:
        return None
    items = []
    for (model, target), group in _scenarios(sweeps).items():
        for sw in group:
            fig = ctx.figure(
                f"Where the estimate survives, {model}, {target} target, {sw.metric}: the "
                f"percentage of runs whose EKF diverged ({_grid_words(sw)}) for each α and "
                f"initial range; one panel per range-noise level; “–”: no finished run.",
                "divergence_figure", sw.divergence_map)
            items.append({"model": model, "target": target, "metric": sw.metric,
                          "sentence": alive_sentence(sw), "figure": fig})
    return {"items": items,
            "criterion": _criterion(flatten(sweeps[0].raw.get("base_config") or {}))}


def _criterion(config: dict) -> str | None:
    """The divergence test of a run configuration in words, if it records one."""
    try:
        bound = float(config["nees_bound"])
        window = int(config.get("window", config.get("divergence_window")))
        err = float(config.get("error", config.get("divergence_error")))
    except (KeyError, TypeError, ValueError):
        return None
    return (f"NEES above {bound:g} for {window} consecutive steps while the position error "
            f"exceeds {err:g} m")


def _pct(values, q):
    return float(np.percentile(values, q)) if len(values) else None


def build_solver(ctx: Context) -> dict | None:
    """Solve times (median, p95), failures and EKF health per run, and pooled over all runs
    of the study's tables (None for a report of sweeps alone)."""
    if not ctx.study.tables:
        return None
    rows, pooled, fails, solves = [], [], 0, 0
    for t in ctx.study.tables:
        for r in t.runs:
            s = (r.summary or {}).get("solver", {}) if r.ok else {}
            e = (r.summary or {}).get("ekf", {}) if r.ok else {}
            tr = r.trajectory() if r.ok else None
            if tr is not None and "solve_ms" in tr:
                pooled.append(np.asarray(tr["solve_ms"], dtype=float))
            fails += int(s.get("failures") or 0)
            solves += int(s.get("n_solves") or 0)
            rows.append({"table": t.id, "alpha": r.alpha, "seed": r.seed, "status": r.status,
                         "solver": s, "ekf": e,
                         "wall": (r.summary or {}).get("wall_time_s") if r.ok else None})
    allms = np.concatenate(pooled) if pooled else np.array([])
    return {"rows": rows, "cells": _solver_cells(rows), "median_ms": _pct(allms, 50),
            "p95_ms": _pct(allms, 95), "failures": fails, "n_solves": solves}


def _solver_cells(rows: list) -> list:
    """The per-run solver rows pooled per table cell (table, alpha) over the seeds."""
    cells: dict = {}
    for r in rows:
        cells.setdefault((r["table"], r["alpha"]), []).append(r)
    out = []
    for (table, alpha), rs in cells.items():
        ok = [r for r in rs if r["status"] == "ok"]
        sv = [r["solver"] for r in ok]

        def vals(key, sv=sv):
            return [float(x[key]) for x in sv if x.get(key) is not None]
        div = [r for r in ok if r["ekf"].get("diverged")]
        out.append({
            "table": table, "alpha": alpha, "runs": len(rs), "ok": len(ok),
            "solver": ", ".join(sorted({str(x.get("name", "")) for x in sv})),
            "median_ms": float(np.median(vals("median_ms"))) if vals("median_ms") else None,
            "p95_ms": max(vals("p95_ms")) if vals("p95_ms") else None,
            "failures": int(sum(vals("failures"))), "n_solves": int(sum(vals("n_solves"))),
            "mean_iterations": float(np.mean(vals("mean_iterations")))
            if vals("mean_iterations") else None,
            "diverged": len(div),
            "nees_mean": float(np.mean([r["ekf"]["nees_mean"] for r in ok
                                        if r["ekf"].get("nees_mean") is not None]))
            if any(r["ekf"].get("nees_mean") is not None for r in ok) else None,
            "wall": float(sum(r["wall"] or 0.0 for r in ok))})
    return out


def _find_key(obj, names):
    """First value under any of ``names`` anywhere in a nested dict (depth-first)."""
    if isinstance(obj, dict):
        for n in names:
            if n in obj:
                return obj[n]
        for v in obj.values():
            got = _find_key(v, names)
            if got is not None:
                return got
    return None


def _value_words(v) -> str:
    """A parameter value as text: ``22``, ``-0.095 to 0.095``."""
    if isinstance(v, (list, tuple)) and len(v) == 2:
        return f"{_value_words(v[0])} to {_value_words(v[1])}"
    try:
        return f"{float(v):.4g}"
    except (TypeError, ValueError):
        return "" if v is None else str(v)


def _parameter_rows(table: list) -> list:
    """``[{name, value, unit, provenance}]`` (text) of a parameter-notes table."""
    out = []
    for p in table:
        if not isinstance(p, dict):
            continue
        value = _value_words(p.get("value"))
        if p.get("closed_loop_value") is not None:
            value += f" (closed loop: {_value_words(p['closed_loop_value'])})"
        out.append({"name": str(p.get("name")), "value": value,
                    "unit": str(p.get("unit") or ""),
                    "provenance": f"[{p.get('tag')}] {p.get('reason', '')}".strip()})
    return out


def _names_only(notes: dict) -> list:
    """The rows of an older study's notes, which stored the names alone."""
    assumed = _find_key(notes, ("assumed_parameters", "ASSUMED_PARAMETERS"))
    prov = _find_key(notes, ("parameter_provenance", "PARAMETER_PROVENANCE", "provenance"))
    prov = prov if isinstance(prov, dict) else {}
    items = list(assumed.items()) if isinstance(assumed, dict) else \
        [(k, None) for k in (assumed or prov)]

    def words(p):  # a Provenance(tag, reason) arrives as a pair
        return " ".join(f"[{p[0]}]" if i == 0 else str(x) for i, x in enumerate(p)) \
            if isinstance(p, (list, tuple)) else str(p)
    return [{"name": str(k), "value": _value_words(v), "unit": "",
             "provenance": words(prov.get(k, ""))} for k, v in items]


NOTES_SUFFIX = "_assumptions"
"""study.json keys ``<model>_assumptions`` hold a plant's parameter notes."""


def parameter_tables(study: Study) -> list:
    """Each model's parameter notes (``<model>_assumptions`` in study.json, from its plant
    spec's ``notes``) as ``[{model, slug, title, note, rows}]``, for the models of the
    study's tables; a study of this version stores every value and unit, an older one
    the names alone."""
    out = []
    for model in dict.fromkeys(t.model for t in study.tables):
        key = model_facts(study, model).get("notes_key") or f"{model}{NOTES_SUFFIX}"
        notes = study.raw.get(key)
        if not isinstance(notes, dict):
            continue
        table = notes.get("parameters")
        rows = _parameter_rows(table) if isinstance(table, list) and table \
            else _names_only(notes)
        if rows:
            out.append({"model": model, "slug": key[:-len(NOTES_SUFFIX)],
                        "title": str(notes.get("title") or
                                     f"{model.capitalize()} parameters are assumptions"),
                        "note": str(notes.get("note") or ""), "rows": rows})
    return out


def _representative(study: Study, want: str | None) -> dict:
    """A resolved run configuration of a table matching ``want`` (a target or a model)."""
    for t in study.tables:
        if want in (None, t.target, t.model):
            for r in t.runs:
                if r.ok:
                    return flatten(r.summary.get("config"))
            default = (study.raw.get("default_configs") or {}).get(t.model)
            if default:
                return flatten(default)
    return {}


def _assumptions(study: Study) -> list:
    """Each setting the paper leaves open, with our value and what the study says about it."""
    setup = study.raw.get("setup_from_paper") or study.raw.get("paper_setup") or {}
    notes = study.raw.get("assumptions")
    notes = notes if isinstance(notes, dict) else {}
    out = []
    owner = {item: m for m in dict.fromkeys(t.model for t in study.tables)
             for item in model_facts(study, m).get("not_given") or ()}
    for item in study.raw.get("not_given") or setup.get("not_given") or NOT_GIVEN:
        want, keys = NOT_GIVEN_KEYS.get(item, (None, ()))
        cfg = _representative(study, owner.get(item, want))
        value = {k: cfg[k] for k in keys if k in cfg}
        out.append({"item": item, "value": value or None,
                    "notes": [notes[k] for k in keys if k in notes],
                    "source": "run configuration" if value else "not recorded"})
    return out


def _toolchain() -> dict:
    from importlib import metadata

    out = {}
    for name in ("jinja2", "matplotlib", "weasyprint", "ziamath", "numpy"):
        try:
            out[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            out[name] = "not installed"
    return out


# shown in their own tables above the appendix (and every "<model>_assumptions")
_CONFIG_SHOWN = ("assumptions", "not_given", "paper_notes", "models")


def _flat_value(v) -> str:
    if isinstance(v, float):
        return f"{v:.6g}"
    if isinstance(v, (list, tuple)):
        if all(isinstance(x, (int, float)) and not isinstance(x, bool) for x in v):
            return "[" + ", ".join(f"{x:.4g}" for x in v) + "]"
        if all(isinstance(x, str) for x in v):
            return "; ".join(v)
        return json.dumps(v, default=str)
    return "null" if v is None else str(v)


def config_rows(config: dict, prefix: str = "") -> list:
    """The configuration flattened to ``[(dotted key, value text)]``, sorted, for a compact
    appendix table (numbers to 4-6 digits, numeric lists on one line)."""
    rows = []
    for k in sorted(config, key=str):
        if not prefix and (k in _CONFIG_SHOWN or str(k).endswith(NOTES_SUFFIX)):
            continue
        v = config[k]
        key = f"{prefix}{k}"
        if isinstance(v, dict) and v:
            rows += config_rows(v, key + ".")
        else:
            rows.append((key, _flat_value(v)))
    return rows


def build_configuration(ctx: Context) -> dict:
    """The resolved configuration, the paper's open assumptions, the models' parameter
    notes, versions (for a report of sweeps alone: the sweeps' settings)."""
    study = ctx.study
    run_assumptions = [] if isinstance(study.raw.get("assumptions"), dict) else \
        [str(a) for a in study.raw.get("assumptions") or []]
    for t in study.tables:
        for r in t.runs:
            for a in flatten((r.summary or {}).get("config")).get("assumptions", []) \
                    if r.ok else []:
                if a not in run_assumptions:
                    run_assumptions.append(a)
    config = study.config
    if not study.tables:  # a report of sweeps alone: their own resolved settings
        config = {f"{sw.label} {sw.target} {sw.metric}": sw.raw.get("base_config") or {}
                  for sw in ctx.extra.get("sweeps") or []}
    return {
        "config_json": json.dumps(config, indent=2, sort_keys=True, default=str),
        "config_rows": config_rows(config),
        "assumptions": _assumptions(study) if study.tables else [],
        "run_assumptions": run_assumptions,
        "parameters": parameter_tables(study),
        "versions": study.versions, "toolchain": _toolchain(),
    }


def build_discussion(ctx: Context) -> dict | None:
    """Agreement, differences and the paper's metric arguments, from the data."""
    seeds = _seeds(ctx.study)
    maps = any(sw.has_grid for sw in ctx.extra.get("sweeps") or [])
    return D.discussion(ctx.study, [claim_view(c, seeds) for c in ctx.study.claims], seeds,
                        maps=maps, models=ctx.study.raw.get("models") or {})


def build_notes(ctx: Context) -> dict:
    """How to read the report, and what could not be rendered (math shown as text, bad runs)."""
    bad = [(t.id, r) for t in ctx.study.tables for r in t.runs if not r.ok or r.problem]
    return {"math_failures": list(ctx.math.failures), "bad_runs": bad, "ratio": RATIO}


SECTIONS = [
    Section("summary", "Summary", "partials/summary.html.j2", build_summary),
    Section("models", "The models", "partials/models.html.j2", build_models),
    Section("derivations", "Observability analysis", "partials/derivations.html.j2",
            build_derivations),
    Section("tables", "The paper's tables, reproduced", "partials/tables.html.j2", build_tables),
    Section("ensembles", "Robustness over noise realisations", "partials/ensembles.html.j2",
            build_ensembles),
    Section("tradeoff", "Trade-off between tracking and estimation", "partials/tradeoff.html.j2",
            build_tradeoff),
    Section("fronts", "Dense α sweeps: trade-off fronts and recommendations",
            "partials/fronts.html.j2", build_fronts),
    Section("divergence", "Where estimation breaks down", "partials/divergence.html.j2",
            build_divergence),
    Section("discussion", "Discussion", "partials/discussion.html.j2", build_discussion),
    Section("solver", "Solver statistics", "partials/solver.html.j2", build_solver),
    Section("configuration", "Configuration and assumptions", "partials/configuration.html.j2",
            build_configuration),
    Section("notes", "Notes on this report", "partials/notes.html.j2", build_notes),
]
