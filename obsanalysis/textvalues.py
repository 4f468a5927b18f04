"""Numbers and ``name=number`` lists from command-line text, with ``float()`` only.

Nothing here evaluates text: no ``eval``, ``sympify`` or ``parse_expr``.
"""

from __future__ import annotations

import math

from .errors import InputError


def parse_number(text: str, what: str, name: str | None = None) -> float:
    """A finite float from ``text``; :class:`InputError` naming ``what`` (and ``name``)."""
    try:
        v = float(text)
    except ValueError:
        of = f"value {text!r} of {name}" if name else repr(text)
        raise InputError(f"{what}: {of} is not a number") from None
    if not math.isfinite(v):
        raise InputError(f"{what}: value of {name} must be finite, not {text}" if name
                         else f"{what}: {text!r} is not finite")
    return v


def parse_assignments(text: str, option: str) -> dict[str, float]:
    """Parse ``"name=number,name=number"`` with ``float()`` only (no eval of any kind).

    Raises
    ------
    InputError
        On empty text, a pair without ``=``, an empty name, a name given twice, or a
        value that is not a finite number.
    """
    if not isinstance(text, str) or not text.strip():
        raise InputError(f"{option}: expected name=value pairs, e.g. u2=0")
    out: dict[str, float] = {}
    for part in text.split(","):
        part = part.strip()
        name, sep, value = part.partition("=")
        name, value = name.strip(), value.strip()
        if not sep or not name or not value:
            raise InputError(f"{option}: {part!r} is not of the form name=value")
        if not name.isidentifier():
            raise InputError(f"{option}: {name!r} is not a valid symbol name")
        if name in out:
            raise InputError(f"{option}: {name} is given twice")
        out[name] = parse_number(value, option, name)
    return out
