"""The parsers of user text, together: numbers, ``name=number`` lists, grids, weights, table
and format lists, sweep directories; with ``float()`` and ``int()`` only.

Nothing here evaluates text: no ``eval``, ``sympify`` or ``parse_expr``. Each parser takes
``what``, the parameter the text is for: its messages name it (``alphas: count must be
...``) and carry it as the error's ``param``, which the command line spells as its flag
(``--alphas: count must be ...``, :data:`obsanalysis.commands.options.FLAGS`). The
vocabulary of a list (the paper's table ids, the report's formats) is passed in by the
module that owns it.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from pathlib import Path

from .errors import InputError

MAX_GRID_POINTS = 1001  # values of one start:stop:count grid
WEIGHT_NAMES = ("tracking", "estimation")  # the terms a sweep's recommendation weighs


def parse_number(text: str, what: str, name: str | None = None) -> float:
    """A finite float from ``text``; :class:`InputError` naming ``what`` (and ``name``)."""
    try:
        v = float(text)
    except ValueError:
        of = f"value {text!r} of {name}" if name else repr(text)
        raise InputError(f"{what}: {of} is not a number", param=what) from None
    if not math.isfinite(v):
        raise InputError(f"{what}: value of {name} must be finite, not {text}" if name
                         else f"{what}: {text!r} is not finite", param=what)
    return v


def parse_assignments(text: str, what: str) -> dict[str, float]:
    """Parse ``"name=number,name=number"`` with ``float()`` only (no eval of any kind).

    Raises
    ------
    InputError
        On empty text, a pair without ``=``, an empty name, a name given twice, or a
        value that is not a finite number.
    """
    if not isinstance(text, str) or not text.strip():
        raise InputError(f"{what}: expected name=value pairs, e.g. u2=0", param=what)
    out: dict[str, float] = {}
    for part in text.split(","):
        part = part.strip()
        name, sep, value = part.partition("=")
        name, value = name.strip(), value.strip()
        if not sep or not name or not value:
            raise InputError(f"{what}: {part!r} is not of the form name=value", param=what)
        if not name.isidentifier():
            raise InputError(f"{what}: {name!r} is not a valid symbol name", param=what)
        if name in out:
            raise InputError(f"{what}: {name} is given twice", param=what)
        out[name] = parse_number(value, what, name)
    return out


def parse_values(spec, what: str) -> dict[str, float] | None:
    """A point or restriction (derive's ``at``, ``when``): ``"name=value,..."`` or a mapping
    of names to numbers; None stays None."""
    if spec is None:
        return None
    if isinstance(spec, str):
        return parse_assignments(spec, what)
    if isinstance(spec, Mapping):
        return parse_assignments(",".join(f"{k}={v}" for k, v in spec.items()), what)
    raise InputError(f"{what}: expected 'name=value,...' or a mapping, not {spec!r}",
                     param=what)


def parse_grid(spec: str, what: str, lo: float | None = None, hi: float | None = None):
    """``start:stop:count`` (inclusive, evenly spaced) or a comma list of numbers, each in
    ``[lo, hi]`` and none twice."""
    import numpy as np

    if not isinstance(spec, str) or not spec.strip():
        raise InputError(f"{what} needs a value such as 0:1:21 or 0.1,0.5", param=what)
    s = spec.replace(" ", "")
    if ":" in s:
        parts = s.split(":")
        if len(parts) != 3:
            raise InputError(f"{what}: {spec!r} is not start:stop:count", param=what)
        a, b = parse_number(parts[0], what), parse_number(parts[1], what)
        try:
            n = int(parts[2])
        except ValueError:
            raise InputError(f"{what}: count {parts[2]!r} is not an integer",
                             param=what) from None
        if not 1 <= n <= MAX_GRID_POINTS:
            raise InputError(f"{what}: count must be between 1 and {MAX_GRID_POINTS}, not {n}",
                             param=what)
        if n == 1 and a != b:
            raise InputError(f"{what}: a single point needs start == stop", param=what)
        values = list(np.linspace(a, b, n))
    else:
        values = [parse_number(p, what) for p in s.split(",") if p != ""]
        if not values or len(values) != len(s.split(",")):
            raise InputError(f"{what}: {spec!r} has an empty entry", param=what)
    return _grid_values(values, what, lo, hi, spec)


def _grid_values(values, what: str, lo, hi, given) -> list:
    """``values`` rounded to 12 digits, each in ``[lo, hi]`` and none twice (``given``:
    what the user wrote, echoed when a value repeats)."""
    out = [round(float(v), 12) for v in values]
    for v in out:
        if (lo is not None and v < lo) or (hi is not None and v > hi):
            lo_t = "-inf" if lo is None else f"{lo:g}"
            hi_t = "inf" if hi is None else f"{hi:g}"
            raise InputError(f"{what}: {v:g} is outside [{lo_t}, {hi_t}]", param=what)
    if len(set(out)) != len(out):
        raise InputError(f"{what}: {given!r} repeats a value", param=what)
    return out


def check_grid(values, what: str, lo: float | None = None, hi: float | None = None,
               empty: bool = False) -> list | None:
    """A grid given as a list (the Python API) checked as :func:`parse_grid` checks a
    string: real numbers (not bools or strings), within ``[lo, hi]``, no repeats, at least
    one (``empty``: an empty list is None, no grid)."""
    from numbers import Real

    import numpy as np

    if not isinstance(values, (list, tuple)) and not (
            isinstance(values, np.ndarray) and values.ndim == 1):
        raise InputError(f"{what} must be a list of numbers or a string such as 0:1:21, "
                         f"not {values!r}", param=what)
    values = list(values)
    if not values:
        if empty:
            return None
        raise InputError(f"{what}: give at least one value", param=what)
    for v in values:
        if isinstance(v, (bool, np.bool_)) or not isinstance(v, Real) or \
                not math.isfinite(float(v)):
            raise InputError(f"{what}: {v!r} is not a number", param=what)
    return _grid_values(values, what, lo, hi, values)


def parse_weights(spec: str | None, what: str = "weights") -> dict:
    """``tracking=1,estimation=4`` -> weights of the combination to minimise (each 1 unless
    given; non-negative, not both zero)."""
    w = dict.fromkeys(WEIGHT_NAMES, 1.0)
    if not spec:
        return w
    given = parse_assignments(spec, what)
    unknown = sorted(set(given) - set(w))
    if unknown:
        raise InputError(f"{what}: {', '.join(unknown)} is not "
                         + " or ".join(f"{n}=W" for n in WEIGHT_NAMES), param=what)
    if any(v < 0 for v in given.values()):
        raise InputError(f"{what} must be non-negative", param=what)
    w.update(given)
    if not any(w.values()):
        raise InputError(f"{what}: at least one weight must be positive", param=what)
    return w


def parse_tables(spec: str, ids, what: str = "tables") -> list[str]:
    """``all``, a range ``I-VI``, or a list ``I,III,VII`` of the table ids ``ids`` (in
    order) -> the chosen ids in that order."""
    ids = tuple(ids)
    if not isinstance(spec, str) or not spec.strip():
        raise InputError(f"{what} needs a value such as all, I-VI or I,III", param=what)
    chosen: set[str] = set()
    for part in spec.replace(" ", "").split(","):
        if part.lower() == "all":
            chosen.update(ids)
            continue
        ends = part.split("-")
        bad = [e for e in ends if e.upper() not in ids]
        if len(ends) > 2 or bad or not part:
            raise InputError(f"unknown table {part!r}: tables are {', '.join(ids)} "
                             "(e.g. all, I-VI, I,III)")
        lo, hi = ids.index(ends[0].upper()), ids.index(ends[-1].upper())
        if lo > hi:
            raise InputError(f"table range {part!r} runs backwards")
        chosen.update(ids[lo:hi + 1])
    return [t for t in ids if t in chosen]


def parse_formats(spec, formats, what: str = "formats") -> tuple:
    """``"html"``, ``"pdf"`` or ``"html,pdf"``: distinct members of ``formats``, as a tuple."""
    formats = tuple(formats)
    parts = tuple(p.strip().lower() for p in str(spec).split(","))
    if not parts or any(p not in formats for p in parts) or len(set(parts)) != len(parts):
        raise InputError(f"{what} {spec!r}: use {', '.join(formats)} or {','.join(formats)}",
                         param=what)
    return parts


def parse_sweep_dirs(spec, what: str = "sweeps") -> list[Path]:
    """``DIR[,DIR...]`` (or a sequence of them): existing sweep directories (or
    ``sweep.json`` files), each checked to hold a sweep file; InputError naming the first
    that does not."""
    if spec is None:
        return []
    if isinstance(spec, Path):
        parts = [str(spec)]
    elif isinstance(spec, str):
        parts = [p.strip() for p in spec.split(",")]
    else:
        parts = [str(p).strip() for p in spec]
    if not parts or any(not p for p in parts):
        raise InputError(f"{what} {spec!r}: give directories written by obsanalysis sweep, "
                         "separated by commas", param=what)
    from .results import check_path_name

    out = []
    for p in parts:
        check_path_name(p, what)
        path = Path(p)
        file = path / "sweep.json" if path.is_dir() else path
        if not file.is_file():
            raise InputError(f"{what}: no sweep.json in {p} (a directory written by "
                             "obsanalysis sweep)", param=what)
        out.append(file.parent)
    return out
