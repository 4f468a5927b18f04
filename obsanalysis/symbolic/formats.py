"""Formats of a :class:`~obsanalysis.symbolic.derivation.Derivation`: the JSON contract of
``docs/CONTRACTS.md``, text, LaTeX and Markdown (tables of the per-variable verdicts).

Split from :mod:`obsanalysis.symbolic.derivation`,
which re-exports :func:`render` and :func:`to_dict`.
Every function takes the derivation ``d`` (a ``Derivation``) by its attributes only, so
this module does not import the one that uses it.
"""

from __future__ import annotations

import json

import sympy as sp

from .._version import SCHEMA_VERSION
from ..errors import InputError
from ..model import Model
from . import observability as ob

FORMATS = ("text", "latex", "markdown", "json")
PRETTY_LIMIT = 6000     # characters of str(O) beyond which text output shows structure only


# -- JSON ----------------------------------------------------------------------------------

def _s(e) -> str:
    return str(e)


def _matrix_str(Mx) -> list:
    return [[_s(e) for e in Mx.row(i)] for i in range(Mx.rows)]


def _rank_dict(rank: ob.RankResult) -> dict:
    red = rank.reduction
    return {"generic_rank": rank.rank, "full_rank": rank.full_rank, "method": rank.method,
            "statement": rank.statement, "points": rank.points, "tolerance": rank.tolerance,
            "margin": rank.margin, "pivot_columns": [c for _, c in red.pivots],
            "reduced_shape": list(red.matrix.shape)}


def _kind(d, name: str) -> str:
    aug = d.augmented
    if aug is not None and name in {p.name for p in aug.identified}:
        return "parameter"
    if aug is not None and name in {w.name for w in aug.unknown}:
        return "unknown input"
    return "state"


def structure_dict(d) -> dict:
    """The per-variable part of the JSON contract (``docs/CONTRACTS.md``)."""
    st, aug = d.structure, d.augmented
    if st is None:
        return {}
    return {
        "method": st.method,
        "method_note": d.method_note,
        "order_choice": {"auto": st.auto, "order": st.order, "ranks": list(st.ranks),
                         "stopping": st.stopping},
        "identify": [p.name for p in aug.identified],
        "unknown_inputs": [w.name for w in aug.unknown],
        "observable": dict(st.observable),
        "variable_kinds": {k: _kind(d, k) for k in st.observable},
        "checks": dict(st.checks),
        "kernel_dimension": st.kernel_dim,
        "unobservable_directions": [dict(v.vector) for v in st.directions],
        "unobservable_directions_explained": [v.reading for v in st.directions],
        "unobservable_directions_complete": st.directions_complete,
        "analysis": {"field": st.field, "exact": st.exact, "points": st.points,
                     "margin": st.margin, "notes": list(st.notes),
                     "criterion": VERDICT_CRITERION},
    }


VERDICT_CRITERION = ("z_j observable iff deleting column j of O lowers its generic rank; "
                     "g observable iff appending grad g does not raise it (Hermann-Krener; "
                     "STRIKE-GOLDD's column deletion)")


def to_dict(d) -> dict:
    """The derivation JSON contract (``docs/CONTRACTS.md``); expressions as SymPy ``str()``."""
    m = d.model
    out = {
        "schema_version": SCHEMA_VERSION,
        "model": m.name,
        "states": m.state_names,
        "inputs": m.input_names,
        "parameters": m.parameter_values,
        "outputs": [_s(e) for e in m.h],
        "output_names": list(m.output_names),
        "order": d.order,
        "input_derivatives": d.input_derivatives,
        "input_derivative_symbols": [s.name for s in d.input_derivative_symbols],
        "observability_matrix": _matrix_str(d.O) if d.O is not None else None,
        "shape": list(d.O.shape) if d.O is not None else [None, d.rank.n],
        "generic_rank": d.rank.rank,
        "full_rank": d.rank.full_rank,
        "rank_method": d.rank.method,
        "rank": _rank_dict(d.rank),
        "rank_loss_conditions": [_s(c) for c in d.loss.conditions],
        "rank_loss_explained": list(d.explained),
        "rank_loss_complete": d.loss.complete,
        "position_block": _matrix_str(d.position_block) if d.position_block is not None else None,
        "metrics": {k: _s(v) for k, v in d.metrics.items()},
        "identities": d.identities.as_dict() if d.identities is not None else {},
    }
    out.update(structure_dict(d))
    if d.at is not None:
        pr = d.at.rank
        out["at"] = {"values": pr.values, "rank": pr.rank, "full_rank": pr.full_rank,
                     "singular_values": list(pr.singular_values), "method": pr.method,
                     "tolerance": pr.tolerance, "metrics": d.at.metrics}
    if d.when is not None:
        w = d.when
        out["when"] = {"values": w.values, "observability_matrix": _matrix_str(w.matrix),
                       "generic_rank": w.rank.rank, "full_rank": w.rank.full_rank,
                       "rank_method": w.rank.method,
                       "rank_loss_conditions": [_s(c) for c in w.loss.conditions],
                       "rank_loss_explained": list(w.explained),
                       "rank_loss_complete": w.loss.complete,
                       "det": _s(w.det) if w.det is not None else None,
                       "rank_lost_exactly_when_det_zero": w.equals_det}
    out["timing_s"] = round(d.timing.get("total_s", 0.0), 6)
    out["timing_detail_s"] = {k: round(v, 6) for k, v in d.timing.items()}
    return out


# -- text, LaTeX, Markdown -----------------------------------------------------------------

def _grid(cells) -> str:
    """A bracketed, column-aligned matrix of the ``str()`` entries ``cells`` (rows of
    strings; fast, unlike sp.pretty)."""
    widths = [max(len(r[j]) for r in cells) for j in range(len(cells[0]))]  # rows >= 1
    lines = ["  ".join(c.ljust(w) for c, w in zip(r, widths)).rstrip() for r in cells]
    if len(lines) == 1:
        return f"[ {lines[0]} ]"
    out = []
    for k, line in enumerate(lines):
        left, right = ("⎡", "⎤") if k == 0 else ("⎣", "⎦") if k == len(lines) - 1 else ("⎢", "⎥")
        out.append(f"{left} {line.ljust(max(map(len, lines)))} {right}")
    return "\n".join(out)


def _structure(Mx) -> str:
    """One line per row: ``.`` zero, ``1`` a constant, ``*`` an expression."""
    def mark(e):
        return "." if e == 0 else "1" if e.is_number else "*"
    return "\n".join("  " + " ".join(mark(e) for e in Mx.row(i)) for i in range(Mx.rows))


def _printed_lower_bound(e) -> int:
    """A lower bound on ``len(str(e))``: every occurrence of a symbol prints its name."""
    return sum(len(a.name) for a in sp.preorder_traversal(e) if a.is_Symbol)


def _cells(Mx, limit: int = PRETTY_LIMIT):
    """The ``str()`` of every entry (rows of strings) when they print in at most ``limit``
    characters in all, else None.

    The same decision as summing ``len(str(e))`` over the entries, without printing a
    matrix that cannot fit: when the lower bounds (:func:`_printed_lower_bound`, a linear
    walk each) already sum past the limit, nothing is printed (printing a large O costs more
    than the rest of ``derive``)."""
    if sum(_printed_lower_bound(e) for e in Mx) > limit:
        return None
    total, cells = 0, []
    for i in range(Mx.rows):
        cells.append([str(e) for e in Mx.row(i)])
        total += sum(map(len, cells[-1]))
        if total > limit:
            return None
    return cells


def _printable(Mx, limit: int = PRETTY_LIMIT) -> bool:
    """Whether the entries of ``Mx`` print in at most ``limit`` characters in all."""
    return _cells(Mx, limit) is not None


def _matrix_text(Mx, label: str) -> list[str]:
    cells = _cells(Mx)
    if cells is not None:
        return [f"{label} =", _grid(cells) if cells else "[ ]"]
    return [f"{label}: {Mx.rows} x {Mx.cols}, too large to print ('.' zero, '1' constant, "
            "'*' expression; --format json has every entry):", _structure(Mx)]


def _rank_line(rank: ob.RankResult, n_states: int) -> str:
    verdict = "full rank: locally weakly observable" if rank.full_rank else "rank deficient"
    return (f"generic rank {rank.rank} of {n_states} ({verdict}); method: {rank.method} "
            f"({rank.statement})")


def _verdict_word(d, name: str, ok: bool) -> str:
    kind = _kind(d, name)
    word = "identifiable" if kind == "parameter" else "observable"
    return (word if ok else f"NOT {word}") + (f" ({kind})" if kind != "state" else "")


def structure_text(d) -> list[str]:
    """Per-variable verdicts, checks, unobservable directions and the order choice."""
    st = d.structure
    if st is None:
        return []
    L = [f"order: {st.order}" + (f" (chosen: {st.stopping}; ranks by order "
                                 f"{'/'.join(map(str, st.ranks))})" if st.auto else "")
         + f"; method {st.method}, {st.field}"]
    if d.method_note:
        L.append(d.method_note)
    aug = d.augmented
    if aug is not None and aug.identified:
        L.append("identified parameters (constant unknowns, their values not used): "
                 + ", ".join(p.name for p in aug.identified))
    if aug is not None and aug.unknown:
        L.append("unknown inputs (time-varying; their derivatives up to order "
                 f"{max(st.order - 1, 0)} are unknowns too): "
                 + ", ".join(w.name for w in aug.unknown))
    w = max(len(k) for k in st.observable)
    L += ["", "per-variable verdicts (column deletion):"]
    L += [f"  {k.ljust(w)}  {_verdict_word(d, k, v)}" for k, v in st.observable.items()]
    if st.checks:
        L += ["", "checks (grad g in the row space of O):"]
        L += [f"  {k}: {'observable' if v else 'NOT observable'}" for k, v in st.checks.items()]
    if st.kernel_dim:
        L += ["", f"unobservable directions (kernel of O, dimension {st.kernel_dim}):"]
        for v in st.directions:
            vec = ", ".join(f"{k}: {e}" for k, e in v.vector.items() if e != "0")
            L.append(f"  - ({vec}): {v.reading}")
        L += [f"  - {n}" for n in st.notes]
    return L


def render_text(d) -> str:
    """Human-readable report: matrices, rank, conditions in words and formulas."""
    m = d.model
    L = [f"model {m.name}: {m.description}".rstrip(": "),
         f"states x = [{', '.join(m.state_names)}]; inputs u = [{', '.join(m.input_names)}]",
         "parameters: " + (", ".join(f"{k} = {v:g}" for k, v in m.parameter_values.items())
                           or "none"),
         "outputs h = [" + ", ".join(f"{n}: {e}" for n, e in zip(m.output_names, m.h)) + "]",
         f"Lie order l = {d.order}" + (" (inputs time-varying: "
                                       + ", ".join(s.name for s in d.input_derivative_symbols)
                                       + ")" if d.input_derivatives else
                                       " (inputs held constant)"), ""]
    if d.O is not None:
        L += _matrix_text(d.O, f"observability matrix O (eq. 7), {d.O.rows} x {d.O.cols}")
    else:
        L += ["observability matrix O (eq. 7): not formed (numeric method: evaluated at "
              "random points from truncated Taylor series)"]
    red = d.rank.reduction
    if red.pivots:
        piv = ", ".join(m.state_names[c] if c < m.n else str(c) for _, c in red.pivots)
        L += ["", f"directly measured (pivot) columns eliminated: {piv}; "
              f"reduced matrix {red.matrix.rows} x {red.matrix.cols}"]
    L += ["", _rank_line(d.rank, m.n)]
    L += structure_text(d)
    L += ["", "rank-loss conditions:"]
    L += [f"  - {e}" for e in d.explained]
    if d.position_block is not None:
        L += [""] + _matrix_text(d.position_block, "position block O_p (eqs. 10, 21)")
        L += ["", f"det(O_p) (eq. 13) = {d.metrics['det']}",
              f"C^-1 (eq. 16, Cartesian) = {d.metrics['inv_cond']}",
              f"O1 = -C^-1, O2 = {d.metrics['O2']} (eq. 14)"]
    if d.identities is not None:
        L += ["", "identities:"]
        L += [f"  - {c.equation}: {'holds' if c.holds else 'FAILS'} ({c.method}; max "
              f"discrepancy {c.max_discrepancy:.1e} at {c.points} points, 50 digits)"
              for c in d.identities.checks]
    if d.when is not None:
        w = d.when
        L += ["", "restriction " + ", ".join(f"{k} = {v:g}" for k, v in w.values.items()) + ":"]
        L += _matrix_text(w.matrix, "  restricted O")
        L += ["  " + _rank_line(w.rank, m.n), "  rank-loss conditions:"]
        L += [f"    - {e}" for e in w.explained]
    if d.at is not None:
        pr = d.at.rank
        L += ["", "at " + ", ".join(f"{k} = {v:g}" for k, v in pr.values.items()) + ":",
              f"  rank {pr.rank} of {pr.n} ({pr.method}); singular values: "
              + ", ".join(f"{s:.6g}" for s in pr.singular_values)]
        if d.at.metrics:
            L.append(f"  det(O_p) = {d.at.metrics['det']:.6g}, "
                     f"C^-1 = {d.at.metrics['inv_cond']:.6g}")
    L += ["", f"time: {d.timing.get('total_s', 0.0):.3f} s"]
    return "\n".join(L) + "\n"


def _latex_names(m: Model) -> dict:
    names = {}
    for s in (*m.states, *m.inputs, *m.parameters):
        if s.name in m.latex:
            names[s] = m.latex[s.name]
    return names


def _tex(e, m) -> str:
    return sp.latex(e, symbol_names=_latex_names(m))


def render_latex(d) -> str:
    """A LaTeX fragment (amsmath) with O, rank, conditions, O_p and metrics."""
    m = d.model
    L = [f"% obsanalysis derive {m.name}, order {d.order}"]
    if d.O is not None:
        L += [r"\begin{equation}", r"\mathcal{O} = " + _tex(d.O, m), r"\end{equation}"]
    L += [f"Generic rank ${d.rank.rank}$ of ${m.n}$ ({d.rank.method}).", ""]
    st = d.structure
    if st is not None:
        L += [r"\begin{tabular}{ll}", r"variable & verdict \\ \hline"]
        by = {x.name: x for x in m.states}
        L += [rf"${_tex(by.get(k, sp.Symbol(k)), m)}$ & {_verdict_word(d, k, v)} \\"
              for k, v in st.observable.items()]
        L += [r"\end{tabular}", ""]
    if d.loss.conditions:
        L.append("Rank is lost when")
        L += [r"\begin{itemize}"] + [rf"\item ${_tex(c, m)} = 0$" for c in d.loss.conditions]
        L.append(r"\end{itemize}")
    if d.when is not None and d.when.loss.conditions:
        vals = ", ".join(f"{_tex(sp.Symbol(k), m)} = {v:g}" for k, v in d.when.values.items())
        L.append(f"With ${vals}$ rank {d.when.rank.rank} is lost when")
        L += [r"\begin{itemize}"] + [rf"\item ${_tex(c, m)} = 0$"
                                     for c in d.when.loss.conditions] + [r"\end{itemize}"]
    if d.position_block is not None:
        L += [r"\begin{equation}", r"\mathcal{O}_p = " + _tex(d.position_block, m),
              r"\end{equation}", r"\begin{equation}",
              r"\det(\mathcal{O}_p) = " + _tex(d.metrics["det"], m), r"\end{equation}",
              r"\begin{equation}", r"C^{-1} = " + _tex(d.metrics["inv_cond"], m),
              r"\end{equation}"]
    return "\n".join(L) + "\n"


def _md(text: str) -> str:
    """Escape the pipes of a Markdown table cell."""
    return text.replace("|", "\\|")


def render_markdown(d) -> str:
    """Markdown with inline LaTeX math; tables for the rank and the identities."""
    m = d.model
    L = [f"## Observability of `{m.name}` (order {d.order})", "",
         f"States ${', '.join(_tex(s, m) for s in m.states)}$; "
         f"inputs ${', '.join(_tex(s, m) for s in m.inputs) or '-'}$.", "",
         ("$$\\mathcal{O} = " + _tex(d.O, m) + "$$" if d.O is not None else
          "O evaluated numerically (not formed)."), "",
         "| quantity | value |", "|---|---|",
         f"| generic rank | {d.rank.rank} of {m.n} |",
         f"| full rank | {'yes' if d.rank.full_rank else 'no'} |",
         f"| method | {d.rank.method} |", ""]
    st = d.structure
    if st is not None:
        L += [f"Order {st.order}" + (f" (chosen: {st.stopping})" if st.auto else "") + ".",
              "", "| variable | kind | verdict |", "|---|---|---|"]
        L += [f"| `{k}` | {_kind(d, k)} | {_verdict_word(d, k, v)} |"
              for k, v in st.observable.items()]
        if st.checks:
            L += ["", "| check | verdict |", "|---|---|"]
            L += [f"| `{_md(k)}` | {'observable' if v else 'not observable'} |"
                  for k, v in st.checks.items()]
        if st.kernel_dim:
            L += ["", f"**Unobservable directions** (dimension {st.kernel_dim})", ""]
            L += ["- (" + ", ".join(f"`{k}`: `{e}`" for k, e in v.vector.items() if e != "0")
                  + f"): {v.reading}" for v in st.directions]
            L += [f"- {n}" for n in st.notes]
        L.append("")
    L += ["**Rank-loss conditions**", ""]
    L += [f"- {e}" for e in d.explained]
    if d.when is not None:
        L += ["", "**Restriction** " + ", ".join(f"`{k} = {v:g}`"
                                                for k, v in d.when.values.items()), ""]
        L += [f"- rank {d.when.rank.rank} of {m.n}"] + [f"- {e}" for e in d.when.explained]
    if d.at is not None:
        pr = d.at.rank
        L += ["", f"**At the point**: rank {pr.rank} of {pr.n}; singular values "
              + ", ".join(f"{s:.6g}" for s in pr.singular_values)]
    if d.position_block is not None:
        L += ["", "$$\\mathcal{O}_p = " + _tex(d.position_block, m) + "$$", "",
              "$$\\det(\\mathcal{O}_p) = " + _tex(d.metrics["det"], m) + "$$"]
    if d.identities is not None:
        L += ["", "| identity | method | max discrepancy | holds |", "|---|---|---|---|"]
        L += [f"| {_md(c.equation)} | {c.method} | {c.max_discrepancy:.1e} | "
              f"{'yes' if c.holds else 'no'} |" for c in d.identities.checks]
    return "\n".join(L) + "\n"


def render(d, fmt: str = "text") -> str:
    """Format ``d`` as ``text``, ``latex``, ``markdown`` or ``json``."""
    if fmt == "json":
        from ..results import finite_json

        # strict JSON (README): a non-finite number (C^-1 at a singular --at) is null
        return json.dumps(finite_json(to_dict(d)), indent=2, allow_nan=False) + "\n"
    if fmt == "text":
        return render_text(d)
    if fmt == "latex":
        return render_latex(d)
    if fmt == "markdown":
        return render_markdown(d)
    raise InputError(f"unknown format {fmt!r}: choose one of {', '.join(FORMATS)}")


