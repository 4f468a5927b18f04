"""How the report reads and prints numbers (obsanalysis.report.format), in one place."""

from __future__ import annotations

import math

import numpy as np

from obsanalysis.report.compare import compare_cell, order_differs
from obsanalysis.report.format import (
    FILTERS,
    alpha,
    fixed,
    measure,
    number,
    percent,
    ratio,
    table_number,
)


def test_number_reads_finite_numbers_and_nothing_else():
    assert number(1) == 1.0 and isinstance(number(1), float)
    assert number("2.5") == 2.5 and number(np.float32(0.5)) == 0.5
    for bad in (None, "x", [1.0], {}, math.nan, math.inf, -math.inf, "nan"):
        assert number(bad) is None, bad


def test_a_cell_that_is_not_a_finite_number_is_missing():
    # the writers store NaN and infinities as null: a hand-edited NaN reads the same way
    c = compare_cell(math.nan, 1.0)
    assert c.missing and not c.differs and c.ratio is None
    assert compare_cell(1.0, math.inf).paper is None
    assert order_differs([1, math.nan, 3], [1, 2, 0]) is True  # the NaN cell is dropped


def test_the_exported_and_the_printed_numbers():
    assert fixed(0.123456) == "0.1235" and fixed(0.5, 2) == "0.50"
    assert fixed(None) == fixed(math.nan) == fixed("x") == ""
    assert table_number(None) == "missing" and table_number(123.456) == "123.5"
    assert table_number(0.1) == "0.1000" and table_number(math.nan) == "nan"
    assert ratio(17.2) == "×17" and ratio(0.26) == "×0.26" and ratio(None) == ""
    assert percent(0.25) == "25 %" and percent(None) == "–"
    assert FILTERS == {"num": table_number, "ratio": ratio, "pct": percent,
                       "measure": measure, "alpha": alpha}
