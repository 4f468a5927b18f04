"""Our numbers against the paper's: which cells and which orderings differ.

Two rules, both stated in the report:

* a cell differs when ``ours / paper`` lies outside ``[1/RATIO, RATIO]`` (RATIO = 2), i.e.
  more than a factor of two apart;
* a row's ordering differs when ranking the alphas by that row gives another order than
  the paper's (so a trend the paper reports is not reproduced), ignoring missing cells.
"""

from __future__ import annotations

from dataclasses import dataclass

from .format import number

RATIO = 2.0

ROW_LABELS = {
    "estimation_error_max": ("estimation error (m)", "max"),
    "estimation_error_mean": ("estimation error (m)", "mean"),
    "tracking_error_min": ("tracking error (m)", "min"),
    "tracking_error_mean": ("tracking error (m)", "mean"),
}


@dataclass(frozen=True)
class Cell:
    """One table cell: our value, the paper's, their ratio and whether they differ."""

    ours: float | None
    paper: float | None
    ratio: float | None
    differs: bool

    @property
    def missing(self) -> bool:
        return self.ours is None


@dataclass(frozen=True)
class Row:
    """One statistic over the alphas of a table."""

    key: str
    quantity: str
    stat: str
    cells: tuple
    order_differs: bool | None  # None: fewer than two comparable cells


def compare_cell(ours, paper, ratio: float = RATIO) -> Cell:
    """A :class:`Cell`; the ratio is undefined (None) when either value is missing or zero.

    A value that is not a finite number counts as missing (:func:`~.format.number`)."""
    ours, paper = number(ours), number(paper)
    if ours is None or paper is None:
        return Cell(ours, paper, None, False)
    if paper == 0 or ours == 0:
        return Cell(ours, paper, None, ours != paper)
    r = ours / paper
    return Cell(ours, paper, r, not (1 / ratio <= r <= ratio))


def _ranks(values):
    return sorted(range(len(values)), key=lambda i: values[i])


def order_differs(ours, paper) -> bool | None:
    """True when the alphas rank differently by ``ours`` than by ``paper``.

    Missing cells are dropped; None when fewer than two cells remain.
    """
    pairs = [(number(o), number(p)) for o, p in zip(ours, paper)]
    pairs = [(o, p) for o, p in pairs if o is not None and p is not None]
    if len(pairs) < 2:
        return None
    o, p = zip(*pairs)
    return _ranks(o) != _ranks(p)


def compare_table(ours: dict, paper: dict, n: int) -> list[Row]:
    """Rows of a table in the paper's order, each cell compared."""
    rows = []
    for key, (quantity, stat) in ROW_LABELS.items():
        o = list(ours.get(key) or [None] * n) + [None] * n
        p = list(paper.get(key) or [None] * n) + [None] * n
        cells = tuple(compare_cell(o[i], p[i]) for i in range(n))
        rows.append(Row(key, quantity, stat, cells, order_differs(o[:n], p[:n])))
    return rows
