"""Derivation dicts with ready LaTeX for the report, made by the pipeline.

The report never sees SymPy: :func:`obsanalysis.study.pipeline.run_report` makes these dicts
here and the rendering (:func:`obsanalysis.report.render.render_report`) takes them as
plain data. The dicts
are :func:`obsanalysis.symbolic.derivation.to_dict` (the derivation JSON contract) plus a ``latex``
entry made with :func:`sympy.latex` from the :class:`~obsanalysis.symbolic.derivation.Derivation`
object's expressions, never by parsing text.

Deriving takes seconds, so each result is kept in the study's report cache
(:mod:`obsanalysis.report.cache`) under a hash of the model (:func:`model_hash`), the
package version and the source of the derivation code; a re-render only loads the
model to compute that hash.
"""

from __future__ import annotations

import json

from ..diskcache import DiskCache, closure_hash, digest
from ..model import model_hash

MAX_ENTRIES = 60  # larger observability matrices are summarised, not printed
SIMPLIFY_OPS = 70  # display simplification only below this size (it grows steeply)


def latex_of(d) -> dict:
    """LaTeX strings of a Derivation: f, h, O, O_p, metrics and rank-loss conditions."""
    import sympy as sp

    m = d.model
    names = {s: m.latex[s.name] for s in (*m.states, *m.inputs, *m.parameters)
             if s.name in m.latex}

    def tex(e):  # plain parentheses: same mathematics, and ziamath typesets them far faster
        return sp.latex(e, symbol_names=names).replace(r"\left(", "(").replace(r"\right)", ")")

    out = {"f": tex(m.f), "h": tex(m.h),
           "rank_loss_conditions": [tex(c) + " = 0" for c in d.loss.conditions]}
    if d.O.rows * d.O.cols <= MAX_ENTRIES:
        # trigsimp folds the unicycle's sin^2 + cos^2 (eq. 18); on entries of hundreds of
        # operations (3-D ranges) it runs for minutes and their LaTeX is too long to show
        out["observability_matrix"] = tex(d.O.applyfunc(
            lambda e: sp.trigsimp(e) if _small(e) else e))
    if d.position_block is not None:
        out["position_block"] = tex(d.position_block)
        heads = {"det": r"\det(\mathcal{O}_p)", "inv_cond": r"C^{-1}", "O1": "O_1", "O2": "O_2"}
        out["metrics"] = {k: f"{heads.get(k, k)} = {tex(v)}" for k, v in d.metrics.items()
                          if k in ("det", "inv_cond")}
        out["inv_cond_parts"] = _inv_cond_parts(d.position_block, tex)
    return out


def _small(e) -> bool:
    """Cheap enough to simplify for display: few operations and no square roots."""
    import sympy as sp

    return sp.count_ops(e) <= SIMPLIFY_OPS and not any(
        a.exp.is_Rational and not a.exp.is_Integer for a in e.atoms(sp.Pow))


def _inv_cond_parts(Op, tex) -> dict:
    """``||X_r||^2``, ``||V_r||^2`` and ``X_r . V_r`` of O_p's rows, the pieces of eq. (16).

    Expanded in the states, C^-1 runs to hundreds or thousands of LaTeX characters, too
    wide to read at any size; the report shows eq. (16) over these three instead.
    """
    import sympy as sp

    def short(e):
        """The shortest of e, cancel(e), factor(cancel(e)), with square roots held.

        sqrt(b)**n becomes b**(n // 2) * R_b**(n % 2) for a symbol R_b, so the expression
        is rational and cancel/factor stay fast (factoring through radicals can take
        minutes); R_b**2 left by cancel is folded back into b the same way.
        """
        roots, base_of = {}, {}  # b -> R_b and back

        def hold(x):
            rep = {}
            for a in x.atoms(sp.Pow):
                if a.base in base_of:  # R_b**n
                    b, n = base_of[a.base], int(a.exp)
                elif a.exp.is_Rational and a.exp.q == 2:  # sqrt(b)**n
                    b, n = a.base, int(a.exp.p)
                    if b not in roots:
                        roots[b] = sp.Dummy("R", positive=True)
                        base_of[roots[b]] = b
                else:
                    continue
                rep[a] = b ** (n // 2) * roots[b] ** (n % 2)
            return x.xreplace(rep)

        forms = [e]
        try:
            c = sp.cancel(hold(sp.cancel(hold(e))))
            back = {r: sp.sqrt(b) for b, r in roots.items()}
            forms.append(c.xreplace(back))
            if sp.count_ops(c) <= 4 * SIMPLIFY_OPS:  # factor is the slow step
                forms.append(sp.factor(c).xreplace(back))
        except (sp.PolynomialError, TypeError, ValueError):
            pass
        return min(forms, key=sp.count_ops)

    X, V = Op.row(0), Op.row(1)
    return {"X2": tex(short(X.dot(X))), "V2": tex(short(V.dot(V))), "XV": tex(short(X.dot(V)))}


def derivation_for(name: str, cache: DiskCache | None = None) -> dict:
    """The derivation JSON dict of model ``name`` (a catalogue name or a model file)
    with its ``latex`` entry.

    With ``cache``, a derivation of the same model (by :func:`model_hash`) and code is
    read from it instead of derived, and a new one is written to it.
    """
    from ..models import load_model

    model = load_model(name)
    cache = cache or DiskCache()
    key = digest("derivation", model_hash(model), closure_hash(__name__))
    got = cache.get_json("derivations", key)
    if isinstance(got, dict) and got.get("model") == model.name and "latex" in got:
        return got
    from .derivation import derive, to_dict

    d = derive(model)
    from ..results import finite_json

    out = json.loads(json.dumps(finite_json({**to_dict(d), "latex": latex_of(d),
                                             "cases": _cases(model)}), default=_plain))
    cache.put_json("derivations", key, out)
    return out


MOVING_VELOCITY = (0.1, 0.0)  # m/s: the default moving target's velocity at t = 0


def _cases(model) -> list:
    """The rank analysis of the cases the report states besides the catalogue default.

    A model with a target velocity (``v_xta``, ``v_yta``; zero by default: a static
    target) is also derived for a moving target, at the velocity
    :data:`MOVING_VELOCITY` (the default moving target's at t = 0, held constant over the
    Lie derivatives); a model with a turn rate ``u2`` also on the branch ``u2 = 0``
    (driving straight), where the derivation says whether the rank is lost exactly when
    det(O_p) = 0.
    """
    import dataclasses

    from .derivation import derive, to_dict

    out = []
    names = {p.name: p for p in model.parameters}
    if {"v_xta", "v_yta"} <= set(names):
        vel = dict(zip(("v_xta", "v_yta"), MOVING_VELOCITY))
        moving = dataclasses.replace(model, parameters={
            p: vel.get(p.name, v) for p, v in model.parameters.items()})
        d = to_dict(derive(moving))
        out.append({"case": "moving", "values": vel, "generic_rank": d["generic_rank"],
                    "full_rank": d["full_rank"], "rank_method": d["rank_method"],
                    "rank_loss_conditions": d["rank_loss_conditions"],
                    "rank_loss_explained": d["rank_loss_explained"]})
    if "u2" in model.input_names:
        w = to_dict(derive(model, when="u2=0")).get("when") or {}
        out.append({"case": "u2=0", "values": w.get("values"),
                    "generic_rank": w.get("generic_rank"), "full_rank": w.get("full_rank"),
                    "rank_method": w.get("rank_method"),
                    "rank_loss_conditions": w.get("rank_loss_conditions"),
                    "rank_loss_explained": w.get("rank_loss_explained"), "det": w.get("det"),
                    "det_zero_exactly": w.get("rank_lost_exactly_when_det_zero")})
    return out


def _plain(o):
    """JSON for the odd non-JSON value of a derivation dict (numpy scalars, SymPy numbers)."""
    try:
        return float(o)
    except (TypeError, ValueError):
        return str(o)


def derivations_for(models, cache: DiskCache | None = None) -> dict:
    """``{model: derivation}`` for each of ``models`` that is a catalogue name or a model
    file (``*.toml``), others skipped.

    A model whose derivation fails gets a stub whose explanation says so, so the report
    shows the failure instead of leaving the model out (and nothing is cached). With
    ``cache`` (e.g. ``DiskCache.for_study(study_dir)``) derivations are kept there.
    """
    from ..models import REGISTRY

    out = {}
    for name in dict.fromkeys(str(m) for m in models):
        if name not in REGISTRY and not name.endswith(".toml"):
            continue
        try:
            out[name] = derivation_for(name, cache)
        except Exception as exc:  # noqa: BLE001 - a failed derivation must not sink the report
            out[name] = {"model": name, "rank_loss_explained": [
                f"derivation failed: {type(exc).__name__}: {exc}"]}
    return out
