"""What a report says about one model's observability, computed from its derivation.

:func:`reading` turns a :class:`~obsanalysis.symbolic.derivation.Derivation` (the
``derive`` analysis, order ``auto`` included) into plain data for the report:

* ``verdicts``: one row per variable that gets a verdict (states, identified parameters,
  unknown inputs) with its kind, unit and LaTeX name;
* ``directions``: the unobservable directions of ``derive`` (affine vector fields in the
  kernel of O) with their readings, each entry also as LaTeX;
* ``combinations``: functions of the state that stay identifiable along every such
  direction (the invariants of the symmetry: a radius and a relative angle of a rotation,
  a difference of a translation, a ratio of a scaling), each *verified* by ``derive``'s own
  check (``grad g`` in the row space of O, :func:`obsanalysis.symbolic.derivation.derive`
  with ``checks``), never assumed;
* ``decisive``: which columns of O decide its rank. Columns pivoted by constant unit rows
  (a state measured directly, or the derivative of one: :func:`~.rank.reduce_matrix`)
  add one each; the rest form the block whose rank decides. For the symbolic method this
  is the derivation's own reduction; for the numeric one (no symbolic O) the same
  reduction of the rows that are cheap to form (Lie derivatives of the outputs up to
  :data:`CHEAP_OPS` operations), which are rows of O all the same.

Every sentence is generated from the derivation: nothing here is written for one model.
"""

from __future__ import annotations

import re

import sympy as sp

from ..errors import InputError
from .rank import reduce_matrix

CHEAP_OPS = 300      # Lie derivatives larger than this are not formed for the reduction
MAX_CANDIDATES = 24  # candidate invariants checked at most


def _names_tex(model) -> dict:
    return {s: model.latex[s.name] for s in (*model.states, *model.inputs, *model.parameters)
            if s.name in model.latex}


_ATAN2 = re.compile(r"\\operatorname\{atan\}_\{2\}\{\((.*?)\s*\)\}")


def _tex(e, names) -> str:
    t = sp.latex(e, symbol_names=names).replace(r"\left(", "(").replace(r"\right)", ")")
    return _ATAN2.sub(r"\\operatorname{atan2}(\1)", t)


def _symbols(model) -> dict:
    return {s.name: s for s in (*model.states, *model.inputs, *model.parameters)}


def _parse(text: str, symbols: dict, field: str):
    """An entry of a direction (``-y_r``, ``2*x_r + 1``) through the model file's
    whitelisted parser (never eval); None when it is not one."""
    from ..models.modelfile import parse_expression

    try:
        return parse_expression(text, symbols, field)
    except InputError:
        return None


def verdicts(d) -> list:
    """``[{name, kind, observable, unit, latex}]`` in the derivation's order."""
    st = d.structure
    if st is None:
        return []
    from .formats import _kind

    m = d.model
    by = _symbols(m)
    names = _names_tex(m)
    out = []
    for k, ok in st.observable.items():
        sym = by.get(k, sp.Symbol(k))
        out.append({"name": k, "kind": _kind(d, k), "observable": bool(ok),
                    "unit": str(m.units.get(k) or ""), "latex": _tex(sym, names)})
    return out


def directions(d) -> list:
    """The derivation's unobservable directions: ``[{vector, reading, kind, moves,
    latex}]``; ``latex`` is the field as a column ``(dz_j/ds)``, ``moves`` the variables
    it moves."""
    st = d.structure
    if st is None:
        return []
    m = d.model
    symbols, names = _symbols(m), _names_tex(m)
    out = []
    for v in st.directions:
        parsed = {k: _parse(e, symbols, f"direction {k}") for k, e in v.vector.items()}
        moves = [k for k, e in v.vector.items() if e != "0"]
        tex = None
        if all(e is not None for e in parsed.values()):
            rows = [rf"\frac{{\mathrm{{d}}{_tex(by_name(m, k), names)}}}{{\mathrm{{d}}s}} &= "
                    rf"{_tex(parsed[k], names)}" for k in moves]
            tex = r"\begin{aligned}" + r" \\ ".join(rows) + r"\end{aligned}"
        out.append({"vector": dict(v.vector), "reading": v.reading, "kind": v.kind,
                    "moves": moves, "latex": tex})
    return out


def by_name(model, name: str):
    return _symbols(model).get(name, sp.Symbol(name))


def _candidates(d) -> list:
    """Candidate invariants ``(expr, why)`` of the affine directions found."""
    m = d.model
    symbols = _symbols(m)
    cands = []
    for v in d.structure.directions:
        vec = {k: _parse(e, symbols, f"direction {k}") for k, e in v.vector.items()}
        if any(e is None for e in vec.values()):
            continue
        moved = [(by_name(m, k), e) for k, e in vec.items() if e != 0]
        if v.kind == "translation":
            (z0, c0), rest = moved[0], moved[1:]
            for z, c in rest:
                cands.append((sp.simplify(c * z0 - c0 * z), "unchanged by the translation"))
        elif v.kind == "scaling":
            (z0, e0), rest = moved[0], moved[1:]
            c0 = sp.simplify(e0 / z0)
            for z, e in rest:
                c = sp.simplify(e / z)
                cands.append((sp.simplify(z ** c0 / z0 ** c), "unchanged by the scaling"))
        elif v.kind == "rotation":
            const = [(z, e) for z, e in moved if e.is_number]
            lin = [(z, e) for z, e in moved if not e.is_number]
            seen = set()
            for z, e in lin:  # e = k * w for the partner w of the plane (z, w)
                (w,) = e.free_symbols
                k = sp.simplify(e / w)
                pair = tuple(sorted((z.name, w.name)))
                if pair in seen or k.is_zero:
                    continue
                seen.add(pair)
                a, b = (z, w) if k.is_negative else (w, z)  # rotation a -> b
                rate = abs(k)
                cands.append((a ** 2 + b ** 2, "the distance from the centre of the rotation"))
                for c, kc in const:
                    cands.append((c - (kc / rate) * sp.atan2(b, a),
                                  f"{c.name} relative to the bearing atan2({b.name}, {a.name})"))
    uniq, out = set(), []
    for e, why in cands:
        if e.is_number or str(e) in uniq:
            continue
        uniq.add(str(e))
        out.append((e, why))
    return out[:MAX_CANDIDATES]


def combinations(d, analyse) -> list:
    """Identifiable combinations: each candidate invariant of the directions checked by
    ``analyse(texts)`` (``derive`` with ``checks``; returns ``{text: bool}``), with its
    verdict; those of observable variables alone are left out (they say nothing new)."""
    st = d.structure
    if st is None or not st.directions:
        return []
    observable = {k for k, ok in st.observable.items() if ok}
    cands = [(e, why) for e, why in _candidates(d)
             if not {s.name for s in e.free_symbols} <= observable]
    if not cands:
        return []
    texts = [str(e) for e, _ in cands]
    verdict = analyse(texts)
    names = _names_tex(d.model)
    return [{"expression": t, "latex": _tex(e, names), "why": why,
             "identifiable": bool(verdict.get(t))}
            for (e, why), t in zip(cands, texts)]


def _cheap_rows(d):
    """Gradients of the Lie derivatives of every output up to the derivation's order,
    each chain stopped where its derivative passes :data:`CHEAP_OPS` operations."""
    m = d.model
    sub = m.parameter_substitution()
    f = sp.Matrix([e.xreplace(sub) for e in m.f])
    xs = sp.Matrix(m.states)
    rows = []
    for h in m.h:
        e = h.xreplace(sub)
        for k in range(d.order + 1):
            if sp.count_ops(e) > CHEAP_OPS:
                break
            g = sp.Matrix([e]).jacobian(xs)
            rows.append(list(g))
            if k < d.order:
                e = sum((gi * fi for gi, fi in zip(g, f)), sp.Integer(0))
    return sp.Matrix(rows) if rows else sp.zeros(0, len(m.states))


def decisive(d) -> dict:
    """Which columns decide the rank: ``{pivoted, block, block_rank, rank, n, position,
    how, words}`` (see the module docstring)."""
    m = d.model
    names = list(m.state_names)
    if d.O is not None:
        red = d.rank.reduction
        how = "the reduction of the observability matrix"
    elif d.input_derivatives:
        return {"pivoted": [], "block": names, "block_rank": d.rank.rank, "rank": d.rank.rank,
                "n": len(names), "position": _position(m), "how": None,
                "words": "Which block decides the rank is not computed for time-varying "
                         "inputs with the numeric method."}
    else:
        red = reduce_matrix(_cheap_rows(d))
        how = ("the same reduction of the rows of the observability matrix that are cheap "
               "to form (the numeric method forms no symbolic matrix)")
    pivoted = [names[c] if c < len(names) else str(c) for _, c in red.pivots]
    block = [names[c] for c in red.cols]
    rank = d.rank.rank
    block_rank = rank - len(pivoted)
    pos = _position(m)
    if not pivoted:
        words = (f"No state is measured directly (no output or Lie derivative of one is a "
                 f"constant multiple of a single state), so the whole {d.rank.n}-column "
                 f"matrix decides the rank ({rank} of {d.rank.n}).")
    else:
        words = (f"The columns of {', '.join(pivoted)} are pivoted by constant unit rows (each "
                 f"state measured directly or the derivative of a measured one), so they "
                 f"add {len(pivoted)} to the rank; the block over "
                 f"{', '.join(block) or 'no column'} "
                 f"decides the rest: rank {rank} = {len(pivoted)} + {block_rank} "
                 f"(the block has {len(block)} column{'s' if len(block) != 1 else ''}).")
        if block and pos and block == pos:
            words += " Here that block is exactly the position block."
        elif block and pos:
            extra = [b for b in block if b not in pos]
            if extra:
                words += (f" That block is not the position block alone: it also holds "
                          f"{', '.join(extra)}.")
    return {"pivoted": pivoted, "block": block, "block_rank": block_rank, "rank": rank,
            "n": d.rank.n, "position": pos, "how": how, "words": words}


def _position(m) -> list:
    return [m.state_names[i] for i in m.position] if m.position is not None else []


def reading(d, analyse, symbolic=None) -> dict:
    """The report's reading of derivation ``d``: verdicts, directions, combinations,
    decisive block, order and method (module docstring). ``analyse(texts)`` checks
    candidate combinations with ``derive``'s ``checks``; ``symbolic``, the same model
    derived with the symbolic method at ``d``'s order when ``d`` is numeric, gives the
    decisive block its full reduction."""
    st = d.structure
    return {"verdicts": verdicts(d), "directions": directions(d),
            "directions_complete": bool(st.directions_complete) if st else None,
            "direction_notes": list(st.notes) if st else [],
            "kernel_dimension": st.kernel_dim if st else None,
            "combinations": combinations(d, analyse),
            "decisive": decisive(symbolic if symbolic is not None else d),
            "order_choice": ({"auto": st.auto, "order": st.order, "ranks": list(st.ranks),
                              "stopping": st.stopping} if st else None),
            "method": st.method if st else d.rank.method, "method_note": d.method_note}
