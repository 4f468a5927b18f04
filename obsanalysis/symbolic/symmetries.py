"""Unobservable directions in closed form: affine vector fields in the kernel of O.

A vector field ``v(z)`` with ``O(z) v(z) = 0`` at every z is an infinitesimal symmetry
direction the outputs cannot see (Hermann & Krener 1977): moving the state and parameters
along it leaves every output derivative unchanged to first order. The symmetries met in
practice are of the simple forms translation (``v`` constant), scaling
(``v_j = c_j z_j``) and rotation (``v = (-y, x, ...)``). So the kernel is searched among
affine fields ``v(z) = b + A z (+ B u)`` with rational ``b``, ``A``, ``B`` (A diagonal, or
any matrix, and a part linear in the inputs u, when there are at most
:data:`FULL_LINEAR_MAX` variables): ``O(p) (b + A p + B u) = 0`` is linear in
``(b, A, B)``, so stacking it at enough random points of F_p and taking the null space gives
every such field; entries are lifted to rationals (rational reconstruction) and each
candidate is verified at fresh points. The found fields that are independent at a random
point form the reported basis; ``complete`` says whether they span the whole generic
kernel (otherwise the remaining directions are not affine and are only counted).
"""

from __future__ import annotations

from dataclasses import dataclass
from fractions import Fraction
from math import gcd, lcm

import numpy as np
import sympy as sp

from . import rowspace as rs
from .points import draw_point
from .taylor import P, Resample

FULL_LINEAR_MAX = 6     # variables up to which A may be any matrix (n^2 + n unknowns)
VERIFY_POINTS = 2



@dataclass(frozen=True)
class Direction:
    """A vector field in the kernel of O: ``vector`` (variable -> expression), a reading."""

    vector: dict
    reading: str | None
    kind: str


def _rows(blocks, k):
    return [r for b in blocks[:k + 1] for r in b]


def _points(source, aug, fld, order, seed, count):

    rng = np.random.default_rng(seed)
    out, tries = [], 0
    while len(out) < count and tries < 10 * count + 10:
        tries += 1
        pt = draw_point(fld, aug.variables, aug.model.inputs, order, rng)
        try:
            blocks, _ = source.blocks(pt, fld, order)
        except Resample:
            continue
        out.append((pt, _rows(blocks, order)))
    return out


def _unknowns(n: int, m: int = 0):
    """Index layout of theta = (b, A, B): ('b', j), ('A', j, k) and ('B', j, i), the
    last for a part ``B u`` linear in the m inputs (``b`` may depend on them)."""
    keys = [("b", j) for j in range(n)] + [("A", j, j) for j in range(n)]
    if n <= FULL_LINEAR_MAX:
        keys += [("A", j, k) for j in range(n) for k in range(n) if j != k]
        keys += [("B", j, i) for j in range(n) for i in range(m)]
    return keys


def _coefficient(key, z, u):
    return 1 if key[0] == "b" else z[key[2]] if key[0] == "A" else u[key[2]]


def _equations(rows, z, u, keys):
    return [[o[key[1]] * _coefficient(key, z, u) % P for key in keys] for o in rows]


def _as_field(theta, keys, variables, inputs=()):
    """The vector field (list of SymPy expressions) of rational theta, scaled to integers."""
    n = len(variables)
    v = [sp.Integer(0)] * n
    den = lcm(*[t.denominator for t in theta]) if theta else 1
    ints = [int(t * den) for t in theta]
    g = 0
    for i in ints:
        g = gcd(g, i)
    g = g or 1
    first = next((i for i in ints if i), 1)
    sign = -1 if first < 0 else 1
    for t, key in zip(ints, keys):
        c = sp.Integer(sign * t // g)
        if c == 0:
            continue
        j = key[1]
        v[j] += c if key[0] == "b" else c * (variables if key[0] == "A" else inputs)[key[2]]
    return v


def _value_at(vec, z_vals, variables, inputs=(), u_vals=()):
    sub = dict(zip(variables, z_vals))
    sub.update(zip(inputs, u_vals))
    out = []
    for e in vec:
        val = 0
        for term in sp.Add.make_args(e):
            c, rest = term.as_coeff_Mul()
            if rest == 1:
                val += int(c)
            else:
                val += int(c) * sub[rest]
        out.append(val % P)
    return out


def reading(vec, names) -> tuple[str, str]:
    """``(kind, one-line reading)`` of an affine field: translation, scaling, rotation."""
    n = len(vec)
    nz = [j for j in range(n) if vec[j] != 0]
    syms = [sp.Symbol(nm, real=True) for nm in names]
    if all(vec[j].is_number for j in nz):
        moved = ", ".join(names[j] for j in nz)
        if len(nz) == 1:
            return "translation", f"translation: shifting {moved} alone changes no output"
        return "translation", f"translation along ({moved}) together"
    lin = [j for j in nz if not vec[j].is_number]
    if all(vec[j].as_coeff_Mul()[1] == syms[j] for j in nz):
        def power(j):
            c = vec[j] / syms[j]
            return f"{names[j]} -> lambda*{names[j]}" if c == 1 else \
                f"{names[j]} -> lambda^({c})*{names[j]}"
        powers = ", ".join(power(j) for j in nz)
        return "scaling", f"scaling symmetry: {powers} leaves the outputs unchanged"
    pairs = []
    for j in lin:
        e = vec[j]
        if len(e.free_symbols) != 1:
            break
        (s,) = e.free_symbols
        c = e / s
        k = syms.index(s) if s in syms else j
        if not c.is_number or k == j or sp.expand(vec[k] + c * syms[j]) != 0:
            break
        pairs.append(tuple(sorted((j, k))))
    else:
        if pairs:
            planes = "; ".join(f"({names[a]}, {names[b]})" for a, b in sorted(set(pairs)))
            const = [names[j] for j in nz if vec[j].is_number]
            extra = f", with {', '.join(const)} turning by the same angle" if const else ""
            return "rotation", (f"rotation in the {planes} plane about the origin (in "
                                f"relative coordinates: about the beacon or target){extra}")
    if any(s.name not in names for e in vec for s in e.free_symbols):
        return "affine", "an affine symmetry direction (depending on the inputs)"
    return "affine", "an affine symmetry direction"


def directions(source, aug, fld, order: int, r: int, seed: int, budget):
    """``(directions, complete, notes)``: see the module docstring."""

    n = len(aug.variables)
    d = n - r
    if d == 0:
        return [], True, []
    if not fld.exact:
        return [], False, [f"{d} unobservable direction(s): closed forms are sought only in "
                           "the exact field (this model needs the real one)"]
    if aug.unknown:
        return [], False, [f"with unknown inputs the kernel (dimension {d}) includes "
                           "directions of their derivatives; no closed form sought"]
    inputs = list(aug.model.inputs)
    keys = _unknowns(n, len(inputs))
    need = len(keys) // max(r, 1) + 3
    pts = _points(source, aug, fld, order, seed + 104729, need + VERIFY_POINTS)
    budget.check(order)
    if len(pts) < need + VERIFY_POINTS:
        return [], False, ["could not find enough points where the model is defined"]
    fit, check = pts[:need], pts[need:]
    eqs = []
    def uvals(pt):
        return [pt.values[u] for u in inputs]

    for pt, rows in fit:
        z = [pt.values[s] for s in aug.variables]
        eqs += _equations(rows, z, uvals(pt), keys)
    basis = rs.kernel_basis(eqs, len(keys), True)
    found = []
    for theta in basis:
        q = [rs.rational_reconstruction(t) for t in theta]
        if any(v is None for v in q):
            continue
        vec = _as_field([Fraction(v) for v in q], keys, list(aug.variables), inputs)
        ok = True
        for pt, rows in check:
            z = [pt.values[s] for s in aug.variables]
            val = _value_at(vec, z, aug.variables, inputs, uvals(pt))
            if any(sum(a * b for a, b in zip(o, val)) % P for o in rows):
                ok = False
                break
        if ok:
            found.append(vec)
    found.sort(key=lambda v: (sum(1 for e in v if e != 0), sum(len(str(e)) for e in v)))
    chosen, vals = [], []
    pt0 = check[0][0]
    z0 = [pt0.values[s] for s in aug.variables]
    for vec in found:
        trial = vals + [_value_at(vec, z0, aug.variables, inputs, uvals(pt0))]
        if rs.rank(trial, n, True) == len(trial):
            chosen.append(vec)
            vals = trial
        if len(chosen) == d:
            break
    names = [s.name for s in aug.variables]
    out = []
    for vec in chosen:
        kind, text = reading(vec, names)
        out.append(Direction({nm: str(e) for nm, e in zip(names, vec)}, text, kind))
    notes = []
    if len(chosen) < d:
        notes.append(f"{d - len(chosen)} of {d} unobservable direction(s) are not affine "
                     "vector fields b + A z (the form searched); not given in closed form")
    return out, len(chosen) == d, notes
