"""User models from TOML files, parsed through a whitelisted AST into SymPy (no ``eval``).

A model file declares states, inputs and parameters (with values), the dynamics f as one
expression string per state and the outputs h as named expression strings::

    name = "unicycle"
    states = ["x_r", "y_r", "psi"]
    inputs = ["u1", "u2"]
    [parameters]
    v_xta = 0.0
    v_yta = 0.0
    [dynamics]            # one entry per state, in any order
    x_r = "u1*cos(psi) - v_xta"
    y_r = "u1*sin(psi) - v_yta"
    psi = "u2"
    [outputs]             # named outputs, in order
    range_sq = "(x_r**2 + y_r**2)/2"
    heading = "psi"

Optional keys: ``description`` (str), ``order`` (int, the default Lie order),
``position = ["x_r", "y_r"]`` (two states), ``range_output = "range_sq"`` (an output),
``range_form = "half_squared"`` (the range output ``r`` is read as the paper's ``r**2 / 2``
by ``derive`` and the planner; the closed loop's sensor still measures ``r``), and
the tables ``[units]``, ``[latex]`` (symbol or output name -> str), ``[input_limits]`` and
``[input_rate_limits]`` (input name -> ``[lo, hi]``), ``angles`` (output names that are
angles; every ``atan2`` output is one anyway) and, for the closed loop's filter,
``[filter_noise]`` (output -> std of its measurement, state -> std of its process noise)
and ``[filter_initial_std]`` (state -> std of its initial covariance). ``inputs`` and
``[parameters]`` may be left out for an autonomous, parameter-free model.

Expressions are read with :func:`ast.parse` in ``"eval"`` mode and translated node by node;
only numbers, declared names, ``pi``, unary ``+``/``-``, binary ``+ - * / **``, parentheses
and calls of :data:`FUNCTIONS` by bare name are accepted. The text is never evaluated,
compiled to code, or handed to ``sympify``/``parse_expr``. Anything else raises
:class:`~obsanalysis.errors.ModelError` with a one-line message naming the TOML field and
the offending fragment.

Number convention: integer literals become :class:`sympy.Integer`; float literals become the
exact rational of their shortest decimal representation, ``sympy.Rational(repr(value))``
(``0.1`` -> ``1/10``), the same convention as :meth:`Model.parameter_substitution`, so that
ranks computed at exact points stay exact.
"""

from __future__ import annotations

import ast
import keyword
import math
import unicodedata
from collections.abc import Mapping
from dataclasses import dataclass, field, replace
from pathlib import Path
from types import MappingProxyType

import sympy as sp

from ..errors import ModelError
from ..model import Model
from .limits import LIMITS, rate_limits_ok

try:  # Python >= 3.11
    import tomllib
except ModuleNotFoundError:  # pragma: no cover - Python 3.10 only
    import tomli as tomllib

#: Functions callable by bare name: name -> (SymPy callable, min arity, max arity or None).
FUNCTIONS: dict[str, tuple] = {
    "sin": (sp.sin, 1, 1),
    "cos": (sp.cos, 1, 1),
    "tan": (sp.tan, 1, 1),
    "exp": (sp.exp, 1, 1),
    "log": (sp.log, 1, 1),
    "sqrt": (sp.sqrt, 1, 1),
    "atan2": (sp.atan2, 2, 2),
    "asin": (sp.asin, 1, 1),
    "acos": (sp.acos, 1, 1),
    "atan": (sp.atan, 1, 1),
    "sinh": (sp.sinh, 1, 1),
    "cosh": (sp.cosh, 1, 1),
    "tanh": (sp.tanh, 1, 1),
    "abs": (sp.Abs, 1, 1),
    "sign": (sp.sign, 1, 1),
    "min": (sp.Min, 2, None),
    "max": (sp.Max, 2, None),
}

#: Named constants usable in expressions.
CONSTANTS: dict[str, sp.Expr] = {"pi": sp.pi}

#: Names a model file may not declare as a symbol.
RESERVED = frozenset(FUNCTIONS) | frozenset(CONSTANTS)

MAX_EXPRESSION_LENGTH = 10_000  #: characters in one expression string
MAX_DEPTH = 100  #: nesting of the expression tree (chains of + - and * / count once)
MAX_EXPONENT = 1_000  #: largest ``|numeric exponent|`` accepted in ``**``
MAX_NUMBER_BITS = 2_048  #: largest numerator/denominator of any numeric (sub)result

_TOP_KEYS = {
    "name", "description", "states", "inputs", "parameters", "dynamics", "outputs",
    "order", "position", "range_output", "units", "latex", "input_limits",
    "input_rate_limits", "unknown_inputs", "target_velocity", "noise", "initial_state",
    "initial_std", "state_limits", "min_range", "effort_weight", "terminal_weight",
    "angles", "filter_noise", "filter_initial_std", "range_form",
}
MAX_ORDER = 1000  #: largest ``order`` a file may set (the numeric method's limit)

RANGE_FORMS = ("as_written", "half_squared")
"""Values of a file's ``range_form``: the range output as written, or ``r**2 / 2`` of it
(the paper's half-squared range, as the catalogue's ``range_output = "half_squared"``)."""

RANGE_OUTPUT_OPTIONS = {"range": "as_written", "half_squared": "half_squared"}
"""The ``range_output`` load option (the catalogue's names, ``derive --range-output``)
-> the ``range_form`` it sets, overriding the file's."""


@dataclass(frozen=True)
class FileModel(Model):
    """A :class:`Model` read from a file, with what only files can say.

    ``unknown_inputs`` are names of inputs (also listed at the end of ``inputs``) whose
    values are unknown and time-varying (disturbances): ``derive`` treats them and their
    derivatives as unknowns. ``order_auto`` is True when the file sets no ``order`` (or
    ``order = "auto"``): ``derive`` then chooses the Lie order. ``angles`` are the names
    of the outputs that are angles (:func:`angle_outputs`): those marked in ``angles``
    and every output that is ``atan2`` of something; their residuals are wrapped to
    (-pi, pi].
    """

    unknown_inputs: tuple = ()
    order_auto: bool = False
    angles: tuple = ()
    closed_loop: Mapping = None  # what simulate needs (see _closed_loop); {} if nothing
    # the file it was read from (absolute) and its text then: the model is that text,
    # whatever the path holds later (obsanalysis.api runs a changed file's text as loaded)
    source: str | None = field(default=None, compare=False, repr=False)
    source_text: str | None = field(default=None, compare=False, repr=False)
    source_options: Mapping | None = field(default=None, compare=False, repr=False)

    def __post_init__(self):
        super().__post_init__()
        object.__setattr__(self, "closed_loop",
                           MappingProxyType(dict(self.closed_loop or {})))
_REQUIRED = ("name", "states", "dynamics", "outputs")

_BINOPS = {ast.Add: "+", ast.Sub: "-", ast.Mult: "*", ast.Div: "/", ast.Pow: "**"}
_OTHER_BINOPS = {
    ast.Mod: "%", ast.FloorDiv: "//", ast.MatMult: "@", ast.LShift: "<<", ast.RShift: ">>",
    ast.BitOr: "|", ast.BitXor: "^", ast.BitAnd: "&",
}
_REFUSED_NODES = {
    ast.Attribute: "attribute access is not allowed",
    ast.Subscript: "subscripts are not allowed",
    ast.Lambda: "lambdas are not allowed",
    ast.ListComp: "comprehensions are not allowed",
    ast.SetComp: "comprehensions are not allowed",
    ast.DictComp: "comprehensions are not allowed",
    ast.GeneratorExp: "comprehensions are not allowed",
    ast.Compare: "comparisons are not allowed",
    ast.BoolOp: "boolean operators are not allowed",
    ast.IfExp: "conditional expressions are not allowed",
    ast.NamedExpr: "assignment expressions are not allowed",
    ast.Starred: "starred arguments are not allowed",
    ast.Tuple: "tuples are not allowed",
    ast.List: "lists are not allowed",
    ast.Set: "sets are not allowed",
    ast.Dict: "dicts are not allowed",
    ast.JoinedStr: "f-strings are not allowed",
    ast.FormattedValue: "f-strings are not allowed",
    ast.Await: "await is not allowed",
    ast.Yield: "yield is not allowed",
    ast.YieldFrom: "yield is not allowed",
    ast.Slice: "slices are not allowed",
}


# -- expressions ---------------------------------------------------------------------


def _fragment(text: str, node: ast.AST | None) -> str:
    """The source of ``node`` on one line, shortened, quoted."""
    seg = ast.get_source_segment(text, node) if node is not None else None
    seg = " ".join((seg if seg is not None else text).split())
    if len(seg) > 60:
        seg = seg[:57] + "..."
    return repr(seg)


def _number_too_large(value: sp.Expr) -> bool:
    if isinstance(value, sp.Rational):
        return max(int(value.p).bit_length(), int(value.q).bit_length()) > MAX_NUMBER_BITS
    return False


class _Translator:
    """One expression's AST -> SymPy walk; every refusal names the field and the fragment."""

    def __init__(self, text: str, symbols: Mapping[str, sp.Symbol], field: str):
        self.text = text
        self.symbols = symbols
        self.field = field

    def fail(self, reason: str, node: ast.AST | None = None) -> ModelError:
        return ModelError(f"{self.field}: {reason}: {_fragment(self.text, node)}")

    def checked(self, value: sp.Expr, node: ast.AST) -> sp.Expr:
        if value in (sp.zoo, sp.nan, sp.oo, -sp.oo):
            raise self.fail("expression is infinite or undefined", node)
        # sqrt(-1), log(-2), (-1)**0.5, asin(2): complex constants, refused as 1j is
        if value.has(sp.I) or (value.is_number and value.is_extended_real is False):
            raise self.fail("complex numbers are not allowed", node)
        if _number_too_large(value):
            raise self.fail(f"number too large (more than {MAX_NUMBER_BITS} bits)", node)
        return value

    def visit(self, node: ast.AST, depth: int = 0) -> sp.Expr:
        if depth > MAX_DEPTH:
            raise self.fail(f"expression nested more than {MAX_DEPTH} levels deep", node)
        if isinstance(node, ast.Constant):
            return self.checked(self.constant(node), node)
        if isinstance(node, ast.Name):
            return self.name(node)
        if isinstance(node, ast.UnaryOp):
            if isinstance(node.op, ast.USub):
                return -self.visit(node.operand, depth + 1)
            if isinstance(node.op, ast.UAdd):
                return self.visit(node.operand, depth + 1)
            op = "not" if isinstance(node.op, ast.Not) else "~"
            raise self.fail(f"operator {op!r} is not allowed", node)
        if isinstance(node, ast.BinOp):
            return self.checked(self.binop(node, depth), node)
        if isinstance(node, ast.Call):
            return self.checked(self.call(node, depth), node)
        reason = _REFUSED_NODES.get(type(node), f"{type(node).__name__} nodes are not allowed")
        raise self.fail(reason, node)

    def constant(self, node: ast.Constant) -> sp.Expr:
        v = node.value
        if isinstance(v, bool) or v is None or v is Ellipsis:
            raise self.fail(f"constant {v!r} is not allowed", node)
        if isinstance(v, int):
            return sp.Integer(v)
        if isinstance(v, float):
            if not math.isfinite(v):
                raise self.fail("number is not finite", node)
            return sp.Rational(repr(v))
        if isinstance(v, complex):
            raise self.fail("complex numbers are not allowed", node)
        if isinstance(v, (str, bytes)):
            raise self.fail("strings are not allowed", node)
        raise self.fail(f"constant of type {type(v).__name__} is not allowed", node)

    def name(self, node: ast.Name) -> sp.Expr:
        if node.id in self.symbols:
            return self.symbols[node.id]
        if node.id in CONSTANTS:
            return CONSTANTS[node.id]
        if node.id in FUNCTIONS:
            raise self.fail(f"function {node.id!r} used without arguments", node)
        raise self.fail(f"undeclared name {node.id!r}", node)

    def binop(self, node: ast.BinOp, depth: int) -> sp.Expr:
        op = type(node.op)
        if op not in _BINOPS:
            sym = _OTHER_BINOPS.get(op, op.__name__)
            raise self.fail(f"operator {sym!r} is not allowed", node)
        if op is ast.Pow:
            return self.power(node, depth)
        # Flatten left-nested chains (a + b - c + ..., a * b / c * ...) so that long sums and
        # products do not count as deep nesting.
        group = (ast.Add, ast.Sub) if op in (ast.Add, ast.Sub) else (ast.Mult, ast.Div)
        chain = []
        cur: ast.AST = node
        while isinstance(cur, ast.BinOp) and isinstance(cur.op, group):
            chain.append((cur.op, cur.right))
            cur = cur.left
        terms = [self.visit(cur, depth + 1)]
        for bop, right in reversed(chain):
            r = self.visit(right, depth + 1)
            if isinstance(bop, ast.Sub):
                r = -r
            elif isinstance(bop, ast.Div):
                if r.is_Number and r.is_zero:
                    raise self.fail("division by zero", node)
                r = sp.Pow(r, -1)
            terms.append(r)
        return sp.Add(*terms) if group[0] is ast.Add else sp.Mul(*terms)

    def power(self, node: ast.BinOp, depth: int) -> sp.Expr:
        base = self.visit(node.left, depth + 1)
        expo = self.visit(node.right, depth + 1)
        if expo.is_Number:
            if abs(expo) > MAX_EXPONENT:
                raise self.fail(f"exponent larger than {MAX_EXPONENT} in magnitude", node)
            if isinstance(base, sp.Rational) and base not in (0, 1, -1):
                bits = max(int(base.p).bit_length(), int(base.q).bit_length())
                if abs(expo) * bits > MAX_NUMBER_BITS:
                    raise self.fail(f"number too large (more than {MAX_NUMBER_BITS} bits)", node)
            if base == 0 and expo.is_negative:
                raise self.fail("division by zero", node)
        return base**expo

    def call(self, node: ast.Call, depth: int) -> sp.Expr:
        func = node.func
        if not isinstance(func, ast.Name):
            if isinstance(func, ast.Attribute):
                raise self.fail("attribute access is not allowed", func)
            raise self.fail("only named functions may be called", node)
        if func.id not in FUNCTIONS:
            if func.id in self.symbols:
                raise self.fail(f"{func.id!r} is a symbol, not a function", node)
            allowed = ", ".join(FUNCTIONS)
            raise self.fail(f"call of undeclared function {func.id!r} (allowed: {allowed})", node)
        if node.keywords:
            raise self.fail("keyword arguments are not allowed", node)
        for a in node.args:
            if isinstance(a, ast.Starred):
                raise self.fail("starred arguments are not allowed", a)
        fn, lo, hi = FUNCTIONS[func.id]
        n = len(node.args)
        if n < lo or (hi is not None and n > hi):
            want = f"{lo}" if lo == hi else (f"at least {lo}" if hi is None else f"{lo} to {hi}")
            plural = "" if lo == hi == 1 else "s"
            raise self.fail(f"{func.id}() takes {want} argument{plural}, got {n}", node)
        args = [self.visit(a, depth + 1) for a in node.args]
        return fn(*args)


def parse_expression(text: str, symbols: Mapping[str, sp.Symbol], field: str) -> sp.Expr:
    """Translate one expression string into SymPy through a whitelisted AST walk.

    Parameters
    ----------
    text : str
        The expression, in Python syntax restricted to numbers, the names in ``symbols``,
        ``pi``, unary ``+``/``-``, binary ``+ - * / **``, parentheses and calls of
        :data:`FUNCTIONS` by bare name (e.g. ``"u1*cos(psi) - v_xta"``). Line breaks are
        allowed inside parentheses, as in Python.
    symbols : Mapping[str, sympy.Symbol]
        The declared names and their symbols; no other name is accepted.
    field : str
        The TOML field the text comes from (e.g. ``"dynamics.x_r"``), used in messages.

    Returns
    -------
    sympy.Expr
        The expression. Integer literals are exact integers; float literals are the exact
        rationals of their decimal representation (``0.1`` -> ``1/10``).

    Raises
    ------
    ModelError
        For anything outside the whitelist, undeclared names, wrong arities, texts longer
        than :data:`MAX_EXPRESSION_LENGTH` characters, nesting deeper than
        :data:`MAX_DEPTH`, exponents larger than :data:`MAX_EXPONENT`, numbers larger than
        :data:`MAX_NUMBER_BITS` bits, division by zero and syntax errors. The one-line
        message names ``field`` and the offending fragment.
    """
    if not isinstance(text, str):
        raise ModelError(f"{field}: expected an expression string, got {type(text).__name__}")
    if len(text) > MAX_EXPRESSION_LENGTH:
        raise ModelError(
            f"{field}: expression longer than {MAX_EXPRESSION_LENGTH} characters "
            f"({len(text)}): {_fragment(text, None)}"
        )
    src = text.strip()
    if not src:
        raise ModelError(f"{field}: empty expression")
    try:
        tree = ast.parse(src, mode="eval")
    except SyntaxError as e:
        msg = " ".join(str(e.msg).split())
        where = f" at column {e.offset}" if e.offset and "\n" not in src else ""
        raise ModelError(f"{field}: invalid expression ({msg}{where}): "
                         f"{_fragment(src, None)}") from None
    except (RecursionError, MemoryError, ValueError):
        raise ModelError(f"{field}: expression nested too deeply: {_fragment(src, None)}") from None
    tr = _Translator(src, symbols, field)
    try:
        expr = tr.visit(tree.body)
    except RecursionError:  # pragma: no cover - MAX_DEPTH keeps the walk shallow
        raise tr.fail("expression nested too deeply") from None
    if expr.has(sp.zoo, sp.nan, sp.oo):
        raise tr.fail("expression is infinite or undefined")
    for pw in expr.atoms(sp.Pow):  # products such as x*x**1000*x**1000 combine exponents
        if pw.exp.is_Number and abs(pw.exp) > MAX_EXPONENT:
            raise tr.fail(f"exponent larger than {MAX_EXPONENT} in magnitude once combined")
    return expr


# -- the file ------------------------------------------------------------------------


def _read(path: Path) -> dict:
    return _read_text(path)[0]


def _read_text(path: Path) -> tuple[dict, str]:
    """``(table, text)`` of a model file."""
    from ..results import read_input_file  # at most MAX_INPUT_BYTES, as a config file

    text = read_input_file(path, "model file", error=ModelError)
    return _parse_toml(text, path), text


def _parse_toml(text: str, path: Path) -> dict:
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        msg = " ".join(str(e).split())
        raise ModelError(f"{path}: malformed TOML: {msg}") from None
    except RecursionError:  # tomllib parses nested arrays recursively
        raise ModelError(f"{path}: arrays or tables nest too deeply") from None


def _type_name(v) -> str:
    return {dict: "table", list: "array", str: "string", bool: "boolean", int: "integer",
            float: "float"}.get(type(v), type(v).__name__)


def _is_number(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def _want(data: Mapping, key: str, kind: type, label: str | None = None):
    v = data[key]
    if not isinstance(v, kind) or (isinstance(v, bool) and kind is not bool):
        names = {str: "a string", list: "an array", dict: "a table", int: "an integer"}
        raise ModelError(f"{label or key}: expected {names.get(kind, kind.__name__)}, "
                         f"got {_type_name(v)}")
    return v


def _check_name(name, label: str) -> str:
    if not isinstance(name, str):
        raise ModelError(f"{label}: names must be strings, got {_type_name(name)} {name!r}")
    if (not name.isidentifier() or keyword.iskeyword(name)
            or unicodedata.normalize("NFKC", name) != name):
        raise ModelError(f"{label}: {name!r} is not a valid name (letters, digits and _, "
                         "not starting with a digit, not a Python keyword)")
    if name in RESERVED:
        raise ModelError(f"{label}: {name!r} is reserved for a function or constant")
    return name


def _names(data: Mapping, key: str) -> list[str]:
    if key not in data:
        return []
    items = _want(data, key, list)
    return [_check_name(n, f"{key}[{i}]") for i, n in enumerate(items)]


def _string_table(data: Mapping, key: str, known: set[str]) -> dict[str, str]:
    if key not in data:
        return {}
    table = _want(data, key, dict)
    out = {}
    for k, v in table.items():
        if k not in known:
            raise ModelError(f"{key}.{k}: {k!r} is not a declared symbol or output")
        if not isinstance(v, str):
            raise ModelError(f"{key}.{k}: expected a string, got {_type_name(v)}")
        out[k] = v
    return out


def _number_table(data: Mapping, key: str, names, *, positive: bool,
                  hi: float = 1e6) -> dict[str, float]:
    """``[key]``: name -> finite number (>= 0, or > 0 with ``positive``) of at most ``hi``,
    names from ``names``."""
    if key not in data:
        return {}
    out = {}
    for k, v in _want(data, key, dict).items():
        label = f"{key}.{k}"
        if k not in names:
            raise ModelError(f"{label}: {k!r} is not one of {', '.join(names)}")
        if not _is_number(v) or not math.isfinite(v) or (v <= 0 if positive else v < 0) \
                or abs(v) > hi:
            sign = "positive" if positive else "non-negative"
            raise ModelError(f"{label}: expected a finite {sign} number of at most {hi:g}, "
                             f"got {v!r}")
        out[k] = float(v)
    return out


def _closed_loop(data: Mapping, states, params: Mapping, outputs, position) -> dict:
    """What ``simulate`` needs beyond ``derive`` (checked for completeness only there,
    by :func:`obsanalysis.models.plants.plant`): ``position`` (2 or 3 states, the third
    depth-like), ``target_velocity`` (parameters set from the target's path), ``[noise]``
    (output -> std of its Gaussian noise), ``[initial_state]`` and ``[initial_std]``."""
    out = {"position": tuple(position)}
    if "target_velocity" in data:
        tv = _want(data, "target_velocity", list)
        if not all(isinstance(p, str) and p in params for p in tv) or len(set(tv)) != len(tv):
            raise ModelError(f"target_velocity: expected distinct parameter names, got {tv!r}")
        if position and len(tv) != 2:
            raise ModelError(f"target_velocity: expected two parameters (the target's planar "
                             f"velocity), got {tv!r}")
        out["target_velocity"] = tuple(tv)
    # the standard deviations become range_std, state_std, est_init_std: the run's limit
    std = LIMITS["std"]
    out["noise"] = _number_table(data, "noise", list(outputs), positive=True, hi=std)
    out["initial_state"] = {k: v for k, v in _initial(data, states).items()}
    out["initial_std"] = _number_table(data, "initial_std", list(states), positive=False,
                                       hi=std)
    # the NMPC's soft state limits (an infinite bound is none), keep-out distance, weights
    out["state_limits"] = _limits(data, "state_limits", set(states), "state",
                                  infinite=True)
    for key in ("min_range", "effort_weight", "terminal_weight"):
        if key in data:
            v = data[key]
            if not _is_number(v) or not math.isfinite(v) or v < 0 or v > 1e6:
                raise ModelError(f"{key}: expected a finite non-negative number of at most "
                                 f"1e6, got {v!r}")
            out[key] = float(v)
    out["filter_noise"] = _filter_noise(data, states, outputs)
    out["filter_initial_std"] = _number_table(data, "filter_initial_std", list(states),
                                              positive=False, hi=std)
    return out


def _filter_noise(data: Mapping, states, outputs) -> dict[str, float]:
    """``[filter_noise]``: the noise the closed loop's filter assumes where it differs from
    the simulated one. An output name -> the std of its measurement (its row of ``R``,
    positive; default: its ``[noise]``); a state name -> the std per step of its process
    noise (its entry of ``Q``, non-negative). A name that is both means the output."""
    if "filter_noise" not in data:
        return {}
    outs = set(outputs)
    known = [*outputs, *(s for s in states if s not in outs)]
    table = _number_table(data, "filter_noise", known, positive=False, hi=LIMITS["std"])
    for k, v in table.items():
        if k in outs and not v > 0:
            raise ModelError(f"filter_noise.{k}: the std of output {k!r} must be positive "
                             f"(the filter divides by it), got {v!r}")
    return table


def atan2_outputs(h) -> tuple[int, ...]:
    """Indices of the outputs whose expression is ``atan2`` of something: angles, whether
    the file marks them or not."""
    return tuple(j for j, e in enumerate(h) if isinstance(e, sp.atan2))


def angle_outputs(model: Model) -> tuple[int, ...]:
    """Indices of the outputs of any :class:`~obsanalysis.model.Model` that are angles:
    those a model file marks (``angles``) and every ``atan2`` output."""
    marked = set(getattr(model, "angles", ()) or ())
    auto = set(atan2_outputs(model.h))
    return tuple(j for j, name in enumerate(model.output_names) if name in marked or j in auto)


def _angles(data: Mapping, output_names, h, range_output) -> tuple[str, ...]:
    """``angles``: the outputs marked as angles, and every ``atan2`` output, in output
    order; the range output cannot be one."""
    marked = _want(data, "angles", list) if "angles" in data else []
    for i, a in enumerate(marked):
        if not isinstance(a, str):
            raise ModelError(f"angles[{i}]: expected an output name, got {_type_name(a)}")
        if a not in output_names:
            raise ModelError(f"angles[{i}]: {a!r} is not an output "
                             f"(outputs: {', '.join(output_names)})")
    if len(set(marked)) != len(marked):
        raise ModelError("angles: an output is named twice")
    auto = {output_names[j] for j in atan2_outputs(h)}
    out = tuple(o for o in output_names if o in marked or o in auto)
    if range_output is not None and output_names[range_output] in out:
        raise ModelError(f"angles: the range output {output_names[range_output]!r} cannot "
                         "be an angle")
    return out


def _initial(data: Mapping, states) -> dict[str, float]:
    if "initial_state" not in data:
        return {}
    out = {}
    for k, v in _want(data, "initial_state", dict).items():
        if k not in states:
            raise ModelError(f"initial_state.{k}: {k!r} is not a state")
        if not _is_number(v) or not math.isfinite(v) or abs(v) > LIMITS["length"]:
            raise ModelError(f"initial_state.{k}: expected a finite number of at most "
                             f"{LIMITS['length']:g} in magnitude, got {v!r}")
        out[k] = float(v)
    return out


def _limits(data: Mapping, key: str, inputs: set[str], what: str = "input",
            infinite: bool = False) -> dict[str, tuple[float, float]]:
    """``[key]``: ``name = [lower, upper]`` for declared ``what``s (inputs, or states);
    ``infinite``: a bound may be ``inf`` (``-inf``) for none."""
    if key not in data:
        return {}
    table = _want(data, key, dict)
    out = {}
    for k, v in table.items():
        label = f"{key}.{k}"
        if k not in inputs:
            raise ModelError(f"{label}: {k!r} is not a declared {what}")
        if infinite and isinstance(v, list) and len(v) == 2 and all(_is_number(x) for x in v) \
                and (v[0] == math.inf or v[1] == -math.inf):
            raise ModelError(f"{label}: a lower bound of inf or an upper of -inf is empty")
        if not (isinstance(v, list) and len(v) == 2 and all(_is_number(x) for x in v)):
            raise ModelError(f"{label}: expected [lower, upper] numbers, got {v!r}")
        lo, hi = (float(x) for x in v)
        if math.isnan(lo) or math.isnan(hi):
            raise ModelError(f"{label}: limits must not be nan")
        big = [x for x in (lo, hi) if math.isfinite(x) and abs(x) > LIMITS["length"]]
        if big:  # the run's bound on u_min, u_max, du_max (infinite: no limit)
            raise ModelError(f"{label}: {big[0]:g} is larger than {LIMITS['length']:g} in "
                             "magnitude (use inf for no limit)")
        if lo > hi:
            raise ModelError(f"{label}: lower limit {lo} is above upper limit {hi}")
        if key == "input_rate_limits" and not rate_limits_ok(lo, hi):
            raise ModelError(f"{label}: [{lo:g}, {hi:g}] must contain 0 and not be [0, 0] "
                             "(the input must be able to stay constant, and to move)")
        out[k] = (lo, hi)
    return out


def _expression(value, symbols: Mapping[str, sp.Symbol], label: str) -> sp.Expr:
    if _is_number(value):
        if not math.isfinite(value):
            raise ModelError(f"{label}: {value!r} is not a finite number")
        value = repr(value)
    elif not isinstance(value, str):
        raise ModelError(f"{label}: expected an expression string, got {_type_name(value)}")
    return parse_expression(value, symbols, label)


def _check_position_block(ro: str, hr, f, states, pos, params, symbols) -> None:
    """Refuse a range output whose O_p (eq. 10: the gradients of ``hr`` and of its Lie
    derivative along ``f`` with respect to the two position states) is identically zero:
    C^-1 and the costs O1/O2 would be 0/0 at every point. Zero as SymPy writes it, or at
    every one of a few random points (parameters at their values) where it is defined."""
    lf = sum((sp.diff(hr, x) * fx for x, fx in zip(states, f)), sp.Integer(0))
    entries = [sp.diff(e, p) for e in (hr, lf) for p in pos]
    zero = all(e == 0 for e in entries)
    if not zero:
        import random

        rng = random.Random(0)
        fixed = {symbols[k]: sp.Rational(repr(v)) for k, v in params.items()}
        free = sorted(set().union(*(e.free_symbols for e in entries)) - set(fixed),
                      key=lambda s: s.name)
        seen = 0
        for _ in range(6):
            at = {**fixed, **{s: sp.Rational(rng.randint(-300, 300), 100) for s in free}}
            try:
                vals = [complex(e.evalf(30, subs=at)) for e in entries]
            except (TypeError, ValueError, ZeroDivisionError, OverflowError, ArithmeticError):
                continue
            if not all(math.isfinite(v.real) and abs(v.imag) < 1e-20 for v in vals):
                continue
            if any(abs(v) > 1e-20 for v in vals):
                return
            seen += 1
        zero = seen > 0
    if zero:
        names = " and ".join(p.name for p in pos)
        raise ModelError(f"range_output: {ro!r} does not depend on the position ({names}): "
                         "its O_p (eq. 10) is identically zero, so C^-1, O1 and O2 are "
                         "undefined; name a range-type output")


def _build(data: dict, range_form: str | None = None) -> Model:
    unknown = sorted(set(data) - _TOP_KEYS)
    if unknown:
        raise ModelError(f"unknown key(s) {', '.join(unknown)} (allowed: "
                         f"{', '.join(sorted(_TOP_KEYS))})")
    missing = [k for k in _REQUIRED if k not in data]
    if missing:
        raise ModelError(f"missing required key(s): {', '.join(missing)}")

    name = _want(data, "name", str)
    if not name.strip():
        raise ModelError("name: must not be empty")
    if not (name.isascii() and name.isidentifier()) or keyword.iskeyword(name):
        raise ModelError(f"name: {_fragment(name, None)} is not a valid name (ASCII letters, "
                         "digits and _, not starting with a digit: it names output files)")
    description = _want(data, "description", str) if "description" in data else ""

    states = _names(data, "states")
    if not states:
        raise ModelError("states: at least one state is needed")
    inputs = _names(data, "inputs")
    unknown_inputs = _names(data, "unknown_inputs")
    for w in unknown_inputs:
        if w in inputs:
            raise ModelError(f"unknown_inputs: {w!r} is also declared in inputs (an input is "
                             "either known or unknown)")
    if len(set(unknown_inputs)) != len(unknown_inputs):
        raise ModelError("unknown_inputs: a name is declared twice")
    params_raw = _want(data, "parameters", dict) if "parameters" in data else {}
    params = {}
    for k, v in params_raw.items():
        _check_name(k, f"parameters.{k}")
        if not _is_number(v):
            raise ModelError(f"parameters.{k}: expected a number, got {_type_name(v)} {v!r}")
        if not math.isfinite(v):
            raise ModelError(f"parameters.{k}: {v!r} is not a finite number")
        params[k] = float(v)

    kinds: dict[str, str] = {}
    for kind, names in (("state", states), ("input", inputs), ("unknown input", unknown_inputs),
                        ("parameter", list(params))):
        for n in names:
            if n in kinds:
                if kinds[n] == kind:
                    raise ModelError(f"{kind}s: {n!r} is declared twice")
                raise ModelError(f"{n!r} is declared both as {kinds[n]} and as {kind}")
            kinds[n] = kind
    symbols = {n: sp.Symbol(n, real=True) for n in kinds}

    dyn = _want(data, "dynamics", dict)
    for k in dyn:
        if k not in states:
            what = f"a declared {kinds[k]}, not a state" if k in kinds else "not a declared state"
            raise ModelError(f"dynamics.{k}: {k!r} is {what}")
    absent = [s for s in states if s not in dyn]
    if absent:
        raise ModelError(f"dynamics: no entry for state(s) {', '.join(absent)}")
    f = [_expression(dyn[s], symbols, f"dynamics.{s}") for s in states]

    outs = _want(data, "outputs", dict)
    if not outs:
        raise ModelError("outputs: at least one output is needed")
    input_syms = {symbols[u] for u in (*inputs, *unknown_inputs)}
    h = []
    for k, v in outs.items():
        label = f"outputs.{k}"
        if not k.strip():
            raise ModelError(f"{label}: output names must not be empty")
        e = _expression(v, symbols, label)
        used = sorted(s.name for s in e.free_symbols & input_syms)
        if used:
            raise ModelError(f"{label}: outputs must not depend on inputs ({', '.join(used)}): "
                             f"{_fragment(str(v), None)}")
        h.append(e)
    output_names = list(outs)

    order, order_auto = 1, True
    if "order" in data and data["order"] != "auto":
        order, order_auto = _want(data, "order", int), False
        if not 0 <= order <= MAX_ORDER:
            raise ModelError(f"order: must be between 0 and {MAX_ORDER}, got {order} (or "
                             "\"auto\")")

    position, pos = None, []
    if "position" in data:
        pos = _want(data, "position", list)
        if len(pos) not in (2, 3) or not all(isinstance(p, str) and p in states for p in pos):
            raise ModelError(f"position: expected two state names (or three, the third "
                             f"depth-like), got {pos!r}")
        if len(set(pos)) != len(pos):
            raise ModelError(f"position: the states must differ, got {pos!r}")
        position = tuple(states.index(p) for p in pos[:2])  # O_p and tracking: planar

    form = _range_form(data, range_form)
    range_output = None
    if "range_output" in data:
        ro = _want(data, "range_output", str)
        if ro not in output_names:
            raise ModelError(f"range_output: {ro!r} is not an output "
                             f"(outputs: {', '.join(output_names)})")
        range_output = output_names.index(ro)
        if form == "half_squared":  # the paper's ||tau||^2 / 2 of a range r: r**2 / 2
            h[range_output] = h[range_output] ** 2 / 2
        if position is not None:
            _check_position_block(ro, h[range_output], f, [symbols[s] for s in states],
                                  [symbols[p] for p in pos[:2]], params, symbols)

    known = set(kinds) | set(output_names)
    closed_loop = _closed_loop(data, states, params, output_names, pos)
    if range_output is not None:
        closed_loop["range_form"] = form
    angles = _angles(data, output_names, h, range_output)
    return FileModel(
        name=name,
        states=tuple(symbols[s] for s in states),
        inputs=tuple(symbols[u] for u in (*inputs, *unknown_inputs)),
        parameters={symbols[p]: v for p, v in params.items()},
        f=sp.Matrix(f),
        h=sp.Matrix(h),
        output_names=tuple(output_names),
        units=_string_table(data, "units", known),
        latex=_string_table(data, "latex", known),
        position=position,
        range_output=range_output,
        input_limits=_limits(data, "input_limits", set(inputs)),
        input_rate_limits=_limits(data, "input_rate_limits", set(inputs)),
        default_order=order,
        description=description,
        unknown_inputs=tuple(unknown_inputs),
        order_auto=order_auto,
        closed_loop=closed_loop,
        angles=angles,
    )


def loads_toml(text: str, path: str | Path, range_output: str | None = None) -> Model:
    """The model of model-file ``text`` as :func:`load_toml` reads it from ``path`` (which
    only names it in messages and ``source``), with the same ``range_output`` option."""
    path = Path(path)
    form = _range_output_form(path, range_output)
    try:
        model = _build(_parse_toml(text, path), form)
    except ModelError as e:
        raise ModelError(f"{path}: {e}") from None
    return replace(model, source=str(path.resolve()), source_text=text,
                   source_options={} if range_output is None else {"range_output": range_output})


def _range_output_form(path: Path, range_output: str | None) -> str | None:
    """The ``range_form`` the ``range_output`` option asks for (None: the file's own)."""
    if range_output is None:
        return None
    if range_output not in RANGE_OUTPUT_OPTIONS:
        raise ModelError(f"{path}: range_output option: expected 'half_squared' or "
                         f"'range', not {range_output!r}")
    return RANGE_OUTPUT_OPTIONS[range_output]


def _range_form(data: Mapping, override: str | None) -> str:
    """The form of the range output: ``override`` (a ``range_form`` value) when given,
    else the file's ``range_form`` (default ``"as_written"``), which needs a
    ``range_output``."""
    form = "as_written"
    if "range_form" in data:
        form = _want(data, "range_form", str)
        if form not in RANGE_FORMS:
            raise ModelError(f"range_form: expected one of {', '.join(map(repr, RANGE_FORMS))}"
                             f", got {_fragment(form, None)}")
        if "range_output" not in data:
            raise ModelError("range_form: needs a range_output (the output it applies to)")
    if override is not None:
        if override == "half_squared" and "range_output" not in data:
            raise ModelError("range_output option 'half_squared': the file declares no "
                             "range_output")
        form = override
    return form


def load_toml(path: str | Path, range_output: str | None = None) -> Model:
    """Read a TOML model file into a :class:`~obsanalysis.model.Model`.

    Parameters
    ----------
    path : str or pathlib.Path
        The ``.toml`` file (format in the module docstring and ``examples/README.md``).
    range_output : {"half_squared", "range"}, optional
        Overrides the file's ``range_form`` as the catalogue's option of that name does:
        ``"half_squared"`` makes the range output ``r`` the paper's ``r**2 / 2``,
        ``"range"`` keeps it as written. None: the file's ``range_form``.

    Returns
    -------
    Model
        States, inputs and parameters as real SymPy symbols named as in the file, f in the
        order of ``states``, h in the order of ``[outputs]``.

    Raises
    ------
    ModelError
        File missing or unreadable, malformed TOML, missing or unknown keys, wrong types,
        bad or duplicate names, dynamics entries for unknown or missing states,
        non-numeric parameters, empty outputs, unsafe or invalid expressions, and anything
        :class:`Model` itself rejects. The message is one line, starts with the file name
        and names the offending field.
    """
    path = Path(path)
    form = _range_output_form(path, range_output)
    data, text = _read_text(path)
    try:
        model = _build(data, form)
    except ModelError as e:
        raise ModelError(f"{path}: {e}") from None
    return replace(model, source=str(path.resolve()), source_text=text,
                   source_options={} if range_output is None else {"range_output": range_output})
