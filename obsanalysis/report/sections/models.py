"""The models and their observability analysis: each model in its own names (states,
inputs, outputs, units, as the results record them) and, when derivations are given, its
equations, observability matrix, rank, rank-loss conditions and metrics.

Partials: ``models.html.j2``, ``derivations.html.j2``.
"""

from __future__ import annotations

from ..context import METRIC_WORDS, Context, model_facts
from ..equations import MathRenderer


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
            copy = sw.raw.get("model_file") if isinstance(sw.raw.get("model_file"), dict) \
                else None  # the report analyses the copy kept beside the sweep
            where = (f"{sw.model}, analysed from the copy {sw.path / copy['copy']} the sweep "
                     "kept" if copy else sw.model)
            seen.setdefault(sw.label, (sw.facts, where))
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


def _code_matrix(rows) -> list:
    return [[str(e) for e in row] for row in rows or []]


RANK_METHODS = {"exact": "computed exactly at random rational points",
                "symbolic": "computed symbolically",
                "numeric": "computed at random points in 50-digit arithmetic",
                "numeric-series": "computed from truncated Taylor series of the solution at "
                                  "random points (no symbolic matrix formed)"}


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
        eqs.append((f"observability matrix, eq. (7) with l = {d.get('order', '?')}",
                    math(r"\mathcal{O} = " + tex["observability_matrix"], display=True)))
    if tex.get("position_block"):
        eqs.append(("position block Oₚ (eq. 10): the Lie derivatives of order 0 and 1 of "
                    "the range over the planar position",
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
    conditions = _conditions(words, plain, formulas, math)
    O = d.get("observability_matrix") or []
    reading = d.get("reading") or {}
    return {
        "slug": _slug(str(d.get("model") or name)), "analysis": _analysis(d, reading, math),
        "name": str(d.get("model") or name), "equations": eqs, "metrics": metrics,
        "conditions": conditions, "conditions_source": d.get("rank_loss_source"),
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


def _conditions(words, plain, formulas, math) -> list:
    """The rank-loss conditions as ``[{words, formula, text}]``: each condition once, with
    every explanation of it (the entries of ``rank_loss_explained`` that start
    ``"<condition> = 0:"``, joined; their prefix dropped where the formula is shown), and
    the explanations that belong to no condition (the generic rank, a note) on their own,
    first."""
    out, used = [], set()
    for i, c in enumerate(plain):
        head = f"{c} = 0:"
        mine = [k for k, w in enumerate(words) if k not in used and str(w).startswith(head)]
        used.update(mine)
        formula = math(formulas[i]) if i < len(formulas) and formulas[i] else None
        texts = [str(words[k])[len(head):].strip() for k in mine]
        if formula is None and texts:
            texts[0] = f"{head} {texts[0]}"
        out.append({"words": "; ".join(texts), "formula": formula, "text": c})
    rest = [{"words": str(w), "formula": None, "text": ""} for k, w in enumerate(words)
            if k not in used]
    return rest + out


def _slug(name: str) -> str:
    return "".join(c if c.isalnum() or c in "-_" else "-" for c in name) or "model"


VERDICT_WORDS = {("parameter", True): "identifiable", ("parameter", False): "not identifiable",
                 (None, True): "observable", (None, False): "not observable"}


def _verdict_rows(d: dict, reading: dict, math: MathRenderer) -> list:
    """One row per variable with a verdict (states, identified parameters, unknown inputs):
    the derivation's reading (``reading.verdicts``), else its bare ``observable``."""
    rows = reading.get("verdicts")
    if rows is None:  # a derivation dict without the reading
        kinds = d.get("variable_kinds") or {}
        rows = [{"name": k, "kind": kinds.get(k, "state"), "observable": bool(v), "unit": "",
                 "latex": None} for k, v in (d.get("observable") or {}).items()]
    out = []
    for r in rows:
        kind = r.get("kind") or "state"
        ok = bool(r.get("observable"))
        out.append({"name": r["name"], "kind": kind, "unit": r.get("unit") or "",
                    "symbol": math(r["latex"]) if r.get("latex") else None, "ok": ok,
                    "verdict": VERDICT_WORDS[("parameter" if kind == "parameter" else None,
                                              ok)]})
    return out


def _order_words(d: dict, reading: dict) -> str:
    oc = reading.get("order_choice") or {}
    order = d.get("order")
    if oc.get("auto"):
        ranks = "/".join(str(r) for r in oc.get("ranks") or [])
        return (f"Lie order l = {order}, chosen by derive (the model file sets no order): "
                f"{oc.get('stopping')}; ranks by order {ranks}.")
    return f"Lie order l = {order}" + (" (the model's own)." if order is not None else ".")


def _analysis(d: dict, reading: dict, math: MathRenderer) -> dict:
    """The model's own findings: verdicts, unobservable directions, identifiable
    combinations, the block that decides the rank, the order and method used."""
    dirs = []
    for v in reading.get("directions") or []:
        dirs.append({"reading": v.get("reading") or v.get("kind") or "a direction",
                     "moves": v.get("moves") or [],
                     "formula": math(v["latex"], display=True) if v.get("latex") else None,
                     "text": ", ".join(f"{k}: {e}" for k, e in (v.get("vector") or {}).items()
                                       if e != "0")})
    if not dirs and d.get("unobservable_directions"):  # no reading: the bare contract
        dirs = [{"reading": w, "moves": [], "formula": None, "text": ""} for w in
                d.get("unobservable_directions_explained") or []]
    combos = [{"formula": math(c["latex"]) if c.get("latex") else None,
               "text": c.get("expression"), "why": c.get("why"), "ok": c.get("identifiable")}
              for c in reading.get("combinations") or []]
    dec = reading.get("decisive") or {}
    kernel = reading.get("kernel_dimension", d.get("kernel_dimension"))
    return {"verdicts": _verdict_rows(d, reading, math), "directions": dirs,
            "kernel": kernel, "complete": reading.get("directions_complete"),
            "direction_notes": list(reading.get("direction_notes") or []),
            "combinations": [c for c in combos if c["ok"]],
            "not_combinations": [c for c in combos if c["ok"] is False],
            "decisive": dec.get("words"), "decisive_how": dec.get("how"),
            "block": dec.get("block") or [], "order": _order_words(d, reading),
            "method_note": reading.get("method_note") or d.get("method_note")}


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


DEFINITIONS = (
    ("O1", r"O_1 = -C^{-1}, \quad C^{-1} = \frac{\sigma_{\min}(\mathcal{O}_p)}"
           r"{\sigma_{\max}(\mathcal{O}_p)} = \frac{2\gamma|\sin\theta|}{\gamma^2 + 1 + "
           r"\sqrt{\gamma^4 + 2\gamma^2\cos 2\theta + 1}}"),
    ("O2", r"O_2 = -\det(\mathcal{O}_p)^2, \quad \det(\mathcal{O}_p) = x_r v_{yr} - y_r v_{xr}"
           r" = \|V_r\|\,\|X_r\|\sin\theta"),
    ("O3", r"O_3 = \operatorname{tr} P"),
    ("O4", r"O_4 = -\lambda_{\min}(W_o), \quad W_o = \sum_k \Phi_k^\top H_k^\top R^{-1} "
           r"H_k \Phi_k \text{ (the position's observability Gramian over the horizon)}"),
    ("cost", r"J = \int_{T_0}^{T_1} \alpha\,\|\tau_e\|^2 + (1-\alpha)\,O \,\mathrm{d}t"))
"""The definitions typeset above the models' derivations: the metrics O1-O4 (C^-1 and
det O_p in the paper's closed forms) and the NMPC cost J; a report shows those of the
metrics its runs used."""


INFORMATION_DEFINITIONS = (
    ("O1", r"O_1 = -\sqrt{\lambda_{\min}(J_p) / \lambda_{\max}(J_p)}"),
    ("O2", r"O_2 = -\det J_p"),
    ("O4", r"O_4 = -\lambda_{\min}(J_0 + W_o)"),
    ("J_p", r"J_p = J_{pp} - J_{pq} J_{qq}^{-1} J_{qp}, \quad J = \sum_i "
            r"\frac{1}{\sigma_i^2} \nabla L^k h_i^\top \nabla L^k h_i \text{ (every fused "
            r"output } h_i\text{, position } p \text{ given the other unknown states } q)"))
"""``metric_form = "information"`` (a model file's default): the metrics of the position
information ``J_p``, the Schur complement of the noise-weighted Lie rows of every fused
output (:mod:`obsanalysis.nmpc.information`); O4 starts from the filter's information
``J_0`` (``gramian_prior = "filter"``)."""


def metric_forms(ctx: Context) -> set:
    """The ``metric_form`` values the report's runs planned with (each table's and sweep's
    first finished run, as its summary records it)."""
    runs = [t.run_for(t.alphas[0]) for t in ctx.study.tables if t.alphas]
    for sw in ctx.extra.get("sweeps") or []:
        refs = sw.run_refs()
        runs.append(refs[0] if refs else None)
    forms = set()
    for r in runs:
        if r is not None and r.ok and isinstance(r.summary, dict):
            forms.add(((r.summary.get("config") or {}).get("nmpc") or {}).get("metric_form"))
    return {f for f in forms if f}


def metrics_run(ctx: Context) -> list:
    """The metrics the report's runs used (its tables', then its sweeps'), in order."""
    found = [t.metric for t in ctx.study.tables]
    found += [sw.metric for sw in ctx.extra.get("sweeps") or []]
    return list(dict.fromkeys(str(m) for m in found))


def build_derivations(ctx: Context) -> dict | None:
    """Each model's equations, its own analysis (verdicts, unobservable directions,
    identifiable combinations, rank-loss conditions, the block that decides the rank) and
    the closed-form metrics; above them the definitions of the metrics run."""
    if not ctx.derivations:
        return None
    run = metrics_run(ctx)
    known = {k for k, _ in DEFINITIONS}
    shown = [m for m in run if m in known] or [k for k in known if k != "cost"]
    defs = [(k, ctx.math(v, display=True)) for k, v in DEFINITIONS
            if k in shown or k == "cost"]
    information = "information" in metric_forms(ctx)  # a model file's planner: J_p
    info_defs = [(k, ctx.math(v, display=True)) for k, v in INFORMATION_DEFINITIONS
                 if k in shown or k == "J_p"] if information else []
    models = [_derivation(k, v, ctx.math) for k, v in ctx.derivations.items()]
    for i, m in enumerate(models):
        m["verdicts_id"] = "verdicts" if i == 0 else f"verdicts-{m['slug']}"
    return {"models": models, "definitions": defs, "metrics": run,
            "information_definitions": info_defs,
            "metric_words": [f"{m} ({METRIC_WORDS.get(m, m)})" for m in run]}
