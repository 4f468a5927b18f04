"""The shape of ``study.json`` and ``sweep.json`` as the report reads them, checked on load.

A results file is data from disk: edited, truncated or written by something else. Every
field the report reads is checked here for its type (a finite number, a string, an
array of ..., a table of ...) before anything is drawn or cached, so that a malformed
file is refused with one line naming the file and the field
(``sweep.json: points[0]: no 'alpha' field``), not met later as a ``TypeError``. Fields
the report does not read, and unknown ones, are not checked.
"""

from __future__ import annotations

import math

from ..errors import InputError


def _kind(v) -> str:
    return {dict: "a table", list: "an array", str: "a string", bool: "a boolean",
            int: "an integer", float: "a number", type(None): "null"}.get(type(v),
                                                                        type(v).__name__)


def _shown(v) -> str:
    text = repr(v)
    return text if len(text) <= 40 else text[:37] + "..."


class Spec:
    """A check of one value; ``check(v, where)`` raises :class:`InputError` naming ``where``."""

    what = "a value"

    def ok(self, v) -> bool:  # pragma: no cover - every spec overrides ok or check
        return True

    def check(self, v, where: str) -> None:
        if not self.ok(v):
            raise InputError(f"{where}: expected {self.what}, got {_kind(v)} {_shown(v)}")


class Any(Spec):
    pass


class Num(Spec):
    what = "a finite number"

    def ok(self, v):
        return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


class Int(Spec):
    def __init__(self, low=None):
        self.low = low
        self.what = "an integer" if low is None else f"an integer of at least {low}"

    def ok(self, v):
        return isinstance(v, int) and not isinstance(v, bool) and (
            self.low is None or v >= self.low)


class Str(Spec):
    what = "a string"

    def ok(self, v):
        return isinstance(v, str)


class Bool(Spec):
    what = "true or false"

    def ok(self, v):
        return isinstance(v, bool)


class Opt(Spec):
    """``null`` or ``inner``."""

    def __init__(self, inner: Spec):
        self.inner = inner

    def check(self, v, where):
        if v is not None:
            self.inner.check(v, where)


class OneOf(Spec):
    """The first of ``specs`` whose type matches (a run reference: a string or a table)."""

    def __init__(self, *specs: Spec, what: str):
        self.specs, self.what = specs, what

    def check(self, v, where):
        for s in self.specs:
            try:
                s.check(v, where)
                return
            except InputError:
                continue
        super().check(v, where)

    def ok(self, v):
        return False


class List(Spec):
    def __init__(self, item: Spec, length: int | None = None, nonempty: bool = False):
        self.item, self.length, self.nonempty = item, length, nonempty
        self.what = "an array" + (f" of {length}" if length else "") + (
            " (not empty)" if nonempty else "")

    def check(self, v, where):
        if not isinstance(v, list) or (self.length is not None and len(v) != self.length) \
                or (self.nonempty and not v):
            super().check(v, where)
        for i, x in enumerate(v):
            self.item.check(x, f"{where}[{i}]")

    def ok(self, v):
        return False


class Map(Spec):
    """A table of any keys, each value ``value``."""

    what = "a table"

    def __init__(self, value: Spec):
        self.value = value

    def check(self, v, where):
        if not isinstance(v, dict):
            super().check(v, where)
        for k, x in v.items():
            self.value.check(x, f"{where}.{k}")

    def ok(self, v):
        return False


class Fields(Spec):
    """A table whose listed fields (when present; ``required`` ones always) match."""

    what = "a table"

    def __init__(self, fields: dict, required=()):
        self.fields, self.required = fields, tuple(required)

    def check(self, v, where):
        if not isinstance(v, dict):
            super().check(v, where)
        for k in self.required:
            if k not in v:
                raise InputError(f"{where}: no {k!r} field")
        for k, spec in self.fields.items():
            if k in v:
                spec.check(v[k], f"{where}.{k}" if where else k)

    def ok(self, v):
        return False


NUM, STR, BOOL, ANY = Num(), Str(), Bool(), Any()
ONUM = Opt(NUM)
INTERVAL = Opt(List(ONUM, length=2))

FACTS = Fields({
    "name": Opt(STR), "description": Opt(STR), "states": Opt(List(STR)),
    "inputs": Opt(List(STR)), "outputs": Opt(List(STR)), "units": Opt(Map(STR)),
    "input_labels": Opt(List(Opt(STR))), "notes_key": Opt(STR), "departures": Opt(List(ANY)),
    "not_given": Opt(List(STR)),
})

POINT = Fields({
    "alpha": NUM, "runs": Opt(Int(0)), "missing": Opt(Int(0)), "tracking_mean": ONUM,
    "tracking_ci95": INTERVAL, "estimation_mean": ONUM, "estimation_ci95": INTERVAL,
    "divergence_fraction": ONUM, "pareto": Opt(BOOL), "objective": ONUM,
}, required=("alpha",))

CELL = Fields({"alpha": NUM, "initial_range": ONUM, "range_std": ONUM, "runs": Opt(Int(0)),
               "divergence_fraction": ONUM}, required=("alpha",))

SWEEP = Fields({
    "model": STR, "target": STR, "metric": STR, "seeds": Opt(Int(1)),
    "alphas": Opt(List(NUM)), "ranges": Opt(List(NUM)), "noises": Opt(List(NUM)),
    "points": List(POINT, nonempty=True), "best": Opt(POINT),
    "weights": Opt(Fields({"tracking": NUM, "estimation": NUM})),
    "divergence_map": Opt(List(CELL)), "model_facts": Opt(FACTS), "failed": Opt(List(ANY)),
    "base_config": Opt(Map(ANY)),
}, required=("model", "target", "metric", "points"))

COMPARISON = Fields({
    "kind": Opt(STR), "claim": Opt(STR), "row": Opt(STR), "alpha_a": ONUM, "alpha_b": ONUM,
    "factor": ONUM, "n": Opt(Int(0)), "mean": ONUM, "ci95": INTERVAL, "sign": Opt(Int()),
})

_CLAIM_FIELDS = {
    "id": STR, "table": STR, "text": STR, "verdict": Opt(STR),
    "holds": Opt(BOOL), "robustness": ONUM, "seeds": Opt(Int(1)), "held_in": Opt(List(ANY)),
    "first_seed": Opt(STR), "evidence": STR, "comparisons": Opt(List(COMPARISON)),
}
CLAIM = Fields(_CLAIM_FIELDS, required=("id", "text", "evidence"))  # what the page prints
TOP_CLAIM = Fields(_CLAIM_FIELDS, required=("id", "table", "text", "evidence"))

ROWS = Map(List(ONUM))
RUN_REF = OneOf(Opt(STR), Map(ANY), what="a run directory (a string) or a table")

TABLE = Fields({
    "id": STR, "model": STR, "target": STR, "metric": STR, "alphas": List(NUM),
    "figure": Opt(Int()), "ours": Opt(ROWS), "paper": Opt(ROWS), "ours_seed": Opt(Int()),
    "runs": Opt(List(OneOf(RUN_REF, List(RUN_REF), what="a run or an array of runs"))),
    "ensemble": Opt(Fields({"seeds": Opt(Int(1)), "seed_list": Opt(List(Int())),
                            "mean": Opt(ROWS), "ci95": Opt(Map(List(INTERVAL))),
                            "per_seed": Opt(Map(List(Opt(List(ANY))))),
                            "interval": Opt(STR)})),
    "divergence_fraction": Opt(List(ONUM)), "claims": Opt(List(CLAIM)),
    "input_names": Opt(List(STR)),
}, required=("id", "model", "target", "metric", "alphas"))

STUDY = Fields({
    "tables": List(TABLE), "claims": Opt(List(TOP_CLAIM)), "models": Opt(Map(FACTS)),
    "config": Opt(Map(ANY)), "versions": Opt(Map(ANY)), "seeds": Opt(Int(1)),
    "quick": Opt(BOOL), "paper_setting": Opt(List(Map(ANY))), "not_given": Opt(List(STR)),
    "default_configs": Opt(Map(Opt(Map(ANY)))), "base_config": Opt(Map(ANY)),
    "setup_from_paper": Opt(Map(ANY)), "paper_setup": Opt(Map(ANY)),
    "assumptions": Opt(OneOf(Map(ANY), List(ANY), what="a table or an array")),
})


def check(raw, spec: Spec, file) -> None:
    """Check a parsed results file against ``spec``; InputError ``"<file>: <field>: ..."``."""
    try:
        spec.check(raw, "")
    except InputError as e:
        msg = str(e)
        raise InputError(f"{file}: {msg[2:] if msg.startswith(': ') else msg}") from None
