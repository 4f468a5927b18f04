"""Numbers as the report reads and prints them: one place for all of it.

* :func:`number`: a value of a results file as a float, or None when it is missing, not
  a number or not finite (the writers store non-finite numbers as ``null``, so NaN and
  infinities read as missing too);
* :func:`table_number`, :func:`ratio`, :func:`percent`: the templates' ``num``,
  ``ratio`` and ``pct`` filters (:data:`FILTERS`);
* :func:`measure`, :func:`alpha`: errors and alphas with enough significant digits to
  tell small values apart (the ``measure`` and ``alpha`` filters);
* :func:`fixed`: a number with fixed decimals for the exported CSV and LaTeX tables.
"""

from __future__ import annotations

import math


def number(v) -> float | None:
    """``v`` as a float; None when it is None, not a number, or not finite."""
    try:
        v = None if v is None else float(v)
    except (TypeError, ValueError):
        return None
    return v if v is not None and math.isfinite(v) else None


def _printable(value, missing: str) -> tuple[float | None, str | None]:
    """``(v, None)`` with ``v`` the float ``value`` is, or ``(None, text)`` when it prints
    as is: ``missing`` for None, ``nan`` for NaN, ``str(value)`` when not a number."""
    if value is None:
        return None, missing
    try:
        v = float(value)
    except (TypeError, ValueError):
        return None, str(value)
    return (None, "nan") if v != v else (v, None)


def table_number(value, digits: int = 4) -> str:
    """A table number as the paper prints it (4 decimals; fewer above 100); None -> missing."""
    v, text = _printable(value, "missing")
    if text is not None:
        return text
    return f"{v:.1f}" if abs(v) >= 100 else f"{v:.{digits}f}"


def ratio(r) -> str:
    """``×17``, ``×3.4``, ``×0.26``: how many times the paper's value ours is."""
    if r is None:
        return ""
    return f"×{r:.0f}" if abs(r) >= 10 else f"×{r:.2g}"


def percent(value) -> str:
    """A fraction as a percentage (``0.25`` -> ``25 %``); None -> ``–``."""
    v, text = _printable(value, "–")
    return text if text is not None else f"{100 * v:.0f} %"


def measure(v, digits: int = 3, fixed_from: float = 0.1) -> str:
    """A measured value (an error in m, an objective, an interval end) with at least
    ``digits`` significant digits: ``digits`` decimals from ``fixed_from`` up (``1.234``),
    else ``digits`` significant ones (``0.0213``, ``0.000213``, ``2.13e-05``), so that
    small values stay apart; ``–`` when :func:`number` reads it as missing."""
    x = number(v)
    if x is None:
        return "–"
    if x == 0:
        return "0"
    return f"{x:.{digits}f}" if abs(x) >= fixed_from else f"{x:#.{digits}g}"


def alpha(v) -> str:
    """A weight alpha as the grid gave it, to 6 significant digits (``0.5``, ``0.0001``,
    ``1e-05``): two different alphas never print alike at the grids' resolution."""
    x = number(v)
    return "–" if x is None else f"{x:.6g}"


def fixed(v, digits: int = 4) -> str:
    """``v`` with ``digits`` decimals for an exported table; ``""`` when :func:`number`
    reads it as missing."""
    x = number(v)
    return "" if x is None else f"{x:.{digits}f}"


FILTERS = {"num": table_number, "ratio": ratio, "pct": percent, "measure": measure,
           "alpha": alpha}
"""The jinja2 filters of :func:`obsanalysis.report.render.environment`."""
