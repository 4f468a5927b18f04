"""Models as plain data: states, inputs, parameters, dynamics f and outputs h (eq. 5).

A :class:`Model` knows nothing of solvers. The catalogue (:mod:`obsanalysis.models`) and
user TOML files (:mod:`obsanalysis.models.modelfile`) both produce this one object.
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Mapping
from dataclasses import dataclass, field, replace
from types import MappingProxyType

import sympy as sp

from .errors import ModelError


@dataclass(frozen=True)
class Model:
    """A control-affine-or-not nonlinear system ``xdot = f(x, u, p)``, ``y = h(x, p)`` (eq. 5).

    Parameters
    ----------
    name : str
        Short identifier, e.g. ``"unicycle"``.
    states, inputs : tuple of sympy.Symbol
        State vector x (length n) and input vector u (length m), in order.
    parameters : Mapping[sympy.Symbol, float]
        Symbolic parameters with their default numeric values, in order.
    f : sympy.Matrix
        Dynamics, n x 1, in the symbols of ``states``, ``inputs`` and ``parameters``.
    h : sympy.Matrix
        Outputs, o x 1, in the same symbols (inputs are not allowed in h).
    output_names : tuple of str
        One name per output.
    units, latex : Mapping[str, str]
        Units and LaTeX names keyed by symbol or output name (optional entries).
    position : tuple of int or None
        Indices in ``states`` of the planar relative position (x_r, y_r) used by the
        position block O_p (eq. 10), the tracking error (eq. 1) and the EKF. ``None`` for
        models that are not relative-position trackers.
    range_output : int or None
        Index in ``h`` of the range-type output whose Lie derivatives form O_p.
    input_limits, input_rate_limits : Mapping[str, tuple[float, float]]
        Physical limits of the inputs and of their rates (data, not solver settings).
    default_order : int
        The Lie order l (eq. 7) ``derive`` uses when none is given.
    description : str
        One paragraph for people.
    """

    name: str
    states: tuple
    inputs: tuple
    parameters: Mapping
    f: sp.Matrix
    h: sp.Matrix
    output_names: tuple
    units: Mapping = field(default_factory=dict)
    latex: Mapping = field(default_factory=dict)
    position: tuple | None = None
    range_output: int | None = None
    input_limits: Mapping = field(default_factory=dict)
    input_rate_limits: Mapping = field(default_factory=dict)
    default_order: int = 1
    description: str = ""

    def __post_init__(self):
        object.__setattr__(self, "states", tuple(self.states))
        object.__setattr__(self, "inputs", tuple(self.inputs))
        object.__setattr__(self, "output_names", tuple(self.output_names))
        object.__setattr__(self, "parameters", MappingProxyType(dict(self.parameters)))
        for key in ("units", "latex", "input_limits", "input_rate_limits"):
            object.__setattr__(self, key, MappingProxyType(dict(getattr(self, key))))
        object.__setattr__(self, "f", sp.ImmutableMatrix(sp.Matrix(self.f)))
        object.__setattr__(self, "h", sp.ImmutableMatrix(sp.Matrix(self.h)))
        self._validate()

    # -- validation -------------------------------------------------------------
    def _validate(self):
        if not self.name or not isinstance(self.name, str):
            raise ModelError("model name must be a non-empty string")
        syms = list(self.states) + list(self.inputs) + list(self.parameters)
        if not self.states:
            raise ModelError(f"model {self.name!r}: at least one state is needed")
        for s in syms:
            if not isinstance(s, sp.Symbol):
                raise ModelError(f"model {self.name!r}: {s!r} is not a symbol")
        names = [s.name for s in syms]
        dup = sorted({n for n in names if names.count(n) > 1})
        if dup:
            raise ModelError(f"model {self.name!r}: symbol declared twice: {', '.join(dup)}")
        if self.f.shape != (len(self.states), 1):
            raise ModelError(
                f"model {self.name!r}: f has {self.f.shape[0]} entries for "
                f"{len(self.states)} states"
            )
        if self.h.shape[1] != 1 or self.h.shape[0] == 0:
            raise ModelError(f"model {self.name!r}: h must be a non-empty column")
        if len(self.output_names) != self.h.shape[0]:
            raise ModelError(
                f"model {self.name!r}: {len(self.output_names)} output names for "
                f"{self.h.shape[0]} outputs"
            )
        declared = set(syms)
        for label, expr in [("f", self.f), ("h", self.h)]:
            extra = expr.free_symbols - declared
            if extra:
                raise ModelError(
                    f"model {self.name!r}: {label} uses undeclared symbol(s) "
                    f"{', '.join(sorted(str(s) for s in extra))}"
                )
        if self.h.free_symbols & set(self.inputs):
            raise ModelError(f"model {self.name!r}: outputs h must not depend on the inputs")
        for p, v in self.parameters.items():
            if not isinstance(v, (int, float)) or isinstance(v, bool):
                raise ModelError(f"model {self.name!r}: parameter {p} has non-numeric value {v!r}")
        if self.position is not None:
            if len(self.position) != 2 or not all(0 <= i < self.n for i in self.position):
                raise ModelError(f"model {self.name!r}: position must be two state indices")
        if self.range_output is not None and not 0 <= self.range_output < self.h.shape[0]:
            raise ModelError(f"model {self.name!r}: range_output is not an output index")
        inames = {u.name for u in self.inputs}
        for key in ("input_limits", "input_rate_limits"):
            for k, (lo, hi) in getattr(self, key).items():
                if k not in inames:
                    raise ModelError(f"model {self.name!r}: {key} names unknown input {k!r}")
                if not lo <= hi:
                    raise ModelError(f"model {self.name!r}: {key}[{k}] has lower > upper")

    # -- convenience ------------------------------------------------------------
    @property
    def n(self) -> int:
        """Number of states."""
        return len(self.states)

    @property
    def m(self) -> int:
        """Number of inputs."""
        return len(self.inputs)

    @property
    def state_names(self) -> list[str]:
        return [s.name for s in self.states]

    @property
    def input_names(self) -> list[str]:
        return [s.name for s in self.inputs]

    @property
    def parameter_names(self) -> list[str]:
        return [s.name for s in self.parameters]

    @property
    def parameter_values(self) -> dict[str, float]:
        return {s.name: float(v) for s, v in self.parameters.items()}

    def symbol(self, name: str) -> sp.Symbol:
        """The declared state, input or parameter called ``name``."""
        for s in (*self.states, *self.inputs, *self.parameters):
            if s.name == name:
                return s
        raise ModelError(f"model {self.name!r} has no symbol {name!r}")

    def with_parameters(self, values: Mapping[str, float]) -> Model:
        """A copy whose parameter defaults are replaced by ``values`` (by name)."""
        unknown = set(values) - set(self.parameter_names)
        if unknown:
            names = ", ".join(sorted(unknown))
            raise ModelError(f"model {self.name!r} has no parameter(s) {names}")
        params = {p: values.get(p.name, v) for p, v in self.parameters.items()}
        return replace(self, parameters=params)

    def parameter_substitution(self) -> dict:
        """Parameter symbols -> exact rationals of their decimal values (keeps ranks exact)."""
        return {p: sp.Rational(repr(float(v))) for p, v in self.parameters.items()}

    def numeric(self) -> Model:
        """A copy with every parameter replaced by its value in f and h (no parameters left)."""
        sub = self.parameter_substitution()
        return replace(self, f=self.f.xreplace(sub), h=self.h.xreplace(sub), parameters={})

    def latex_name(self, name: str) -> str:
        """LaTeX of a symbol or output, falling back to SymPy's rendering of the name."""
        if name in self.latex:
            return self.latex[name]
        return sp.latex(sp.Symbol(name))


def model_hash(model: Model) -> str:
    """A stable hash of what a model is: names, f, h, parameter values, LaTeX names,
    position, default order.

    Two models with equal hashes give the same derivation and the same compiled functions
    (with the same code). Only ``str`` of SymPy expressions is used, nothing is parsed back.
    """
    parts = {
        "name": model.name,
        "states": [s.name for s in model.states],
        "inputs": [s.name for s in model.inputs],
        "parameters": {p.name: float(v) for p, v in model.parameters.items()},
        "f": [str(e) for e in model.f], "h": [str(e) for e in model.h],
        "output_names": list(model.output_names),
        "latex": {str(k): str(v) for k, v in dict(model.latex).items()},
        "position": None if model.position is None else list(model.position),
        "default_order": model.default_order,
    }
    text = json.dumps(parts, sort_keys=True)
    return hashlib.sha256(text.encode("utf-8")).hexdigest()[:24]
