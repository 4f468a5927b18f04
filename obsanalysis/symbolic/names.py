"""Names that ``derive`` generates, and the model names that would collide with them.

``derive`` makes symbols of its own: the time derivatives ``<u>_d1, <u>_d2, ...`` of every
input u (``--input-derivatives``, and the derivative chains of unknown inputs), and helper
generators of the rank-loss machinery, all beginning with two underscores (``__g0``,
``__sin_<s>``, ``__cos_<s>``). A declared name equal to one of them would be merged with it
and change the answer silently (a state ``u_d1`` became observable with the symbolic method
and not with the numeric one). Such a name is refused, in one line, before any work:
:func:`check`.
"""

from __future__ import annotations

import re

from ..errors import InputError

HELPER_PREFIX = "__"


def clashes(model) -> list[str]:
    """One message per declared name that a generated symbol could take."""
    declared = [*(s.name for s in model.states), *(u.name for u in model.inputs),
                *(p.name for p in model.parameters)]
    inputs = [u.name for u in model.inputs]
    out = []
    for name in declared:
        if name.startswith(HELPER_PREFIX):
            out.append(f"name {name!r} is reserved: names beginning with '__' are derive's "
                       "internal helper symbols")
            continue
        for u in inputs:
            m = re.fullmatch(re.escape(u) + r"_d([0-9]+)", name)
            if m:
                out.append(f"name {name!r} is reserved: derive names the time derivatives of "
                           f"the input {u!r} {u}_d1, {u}_d2, ... (rename it)")
                break
    return out


def check(model) -> None:
    """Refuse a model with a name of :func:`clashes` (:class:`InputError`, one line)."""
    bad = clashes(model)
    if bad:
        more = f" (and {len(bad) - 1} more)" if len(bad) > 1 else ""
        raise InputError(bad[0] + more)
