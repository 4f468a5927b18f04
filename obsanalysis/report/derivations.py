"""Derivation dicts with ready LaTeX for the report, made in the study process.

This is the report's only door to SymPy, and only ``run_cli`` opens it: the rendering
itself (:func:`obsanalysis.report.render.render_report`) takes plain dicts. The dicts
are :func:`obsanalysis.derive.to_dict` (the derivation JSON contract) plus a ``latex``
entry made with :func:`sympy.latex` from the :class:`~obsanalysis.derive.Derivation`
object's expressions, never by parsing text.
"""

from __future__ import annotations

import json
from pathlib import Path

MAX_ENTRIES = 60  # larger observability matrices are summarised, not printed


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
        out["observability_matrix"] = tex(d.O.applyfunc(sp.trigsimp))
    if d.position_block is not None:
        out["position_block"] = tex(d.position_block)
        heads = {"det": r"\det(\mathcal{O}_p)", "inv_cond": r"C^{-1}", "O1": "O_1", "O2": "O_2"}
        out["metrics"] = {k: f"{heads.get(k, k)} = {tex(v)}" for k, v in d.metrics.items()
                          if k in ("det", "inv_cond")}
    return out


def derivation_for(name: str) -> dict:
    """The derivation JSON dict of catalogue model ``name`` with its ``latex`` entry."""
    from ..derive import derive, to_dict
    from ..models import load_model

    d = derive(load_model(name))
    return {**to_dict(d), "latex": latex_of(d)}


def derivations_for(study_dir) -> dict:
    """``{model: derivation}`` for each catalogue model of the study.

    A model whose derivation fails gets a stub whose explanation says so, so the
    report shows the failure instead of leaving the model out.
    """
    from ..models import REGISTRY

    study = json.loads((Path(study_dir) / "study.json").read_text(encoding="utf-8"))
    out = {}
    for name in dict.fromkeys(str(t.get("model")) for t in study.get("tables", [])):
        if name not in REGISTRY:
            continue
        try:
            out[name] = derivation_for(name)
        except Exception as exc:  # noqa: BLE001 - a failed derivation must not sink the report
            out[name] = {"model": name, "rank_loss_explained": [
                f"derivation failed: {type(exc).__name__}: {exc}"]}
    return out
