"""Random points at which the observability matrix is evaluated (symbolic.identifiability).

A point gives every variable, input and input derivative a random value of the field the
rank is computed in (exact residues modulo a prime, or 50-digit reals), so that a rank
drop at the point means a rank drop of the generic matrix only with a probability the
field makes negligible (Schwartz-Zippel).
"""

from __future__ import annotations

from dataclasses import dataclass

import sympy as sp


@dataclass
class PointSpec:
    """One random point: values of the variables, inputs and input derivatives, and the
    seed of the atom values (sin/cos/exp in the exact field)."""

    values: dict
    atom_seed: int


def draw_point(field, variables, inputs, max_input_order: int, rng) -> PointSpec:
    vals = {s: field.random(rng) for s in variables}
    for u in inputs:
        vals[u] = field.random(rng)
    atom_seed = int(rng.integers(2**62))
    # order by order, so that the point drawn for a higher order extends the one drawn for
    # a lower order (same seed): the automatic order choice raises the order on the
    # evaluations it already has
    for j in range(1, max_input_order + 1):
        for u in inputs:
            vals[sp.Symbol(f"{u.name}_d{j}", real=True)] = field.random(rng)
    return PointSpec(vals, atom_seed)
