"""TOML model files: the whitelisted expression parser and the file checks."""

from __future__ import annotations

import json
import re
from pathlib import Path

import pytest
import sympy as sp

from obsanalysis.errors import InputError, ModelError
from obsanalysis.model import Model
from obsanalysis.models import load_model, unicycle
from obsanalysis.models.modelfile import load_toml, parse_expression

ROOT = Path(__file__).resolve().parents[1]

BASE = '''\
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
'''

SYMS = {n: sp.Symbol(n, real=True) for n in ("x", "y", "psi", "u1")}


def write(tmp_path: Path, text: str, name: str = "model.toml") -> Path:
    path = tmp_path / name
    path.write_text(text, encoding="utf-8")
    return path


def with_x_r(expr: str) -> str:
    """BASE with the dynamics of x_r replaced by ``expr`` (a TOML literal string)."""
    return BASE.replace('x_r = "u1*cos(psi) - v_xta"', f"x_r = '''{expr}'''")


def assert_same(a: sp.Matrix, b: sp.Matrix) -> None:
    assert a.shape == b.shape
    for ea, eb in zip(a, b):
        assert sp.simplify(ea - eb) == 0


# -- the happy path ----------------------------------------------------------------------


def test_example_equals_catalogue_unicycle(tmp_path):
    m = load_toml(write(tmp_path, BASE))
    ref = unicycle()
    assert isinstance(m, Model)
    assert m.name == "unicycle"
    assert m.state_names == ["x_r", "y_r", "psi"]
    assert m.input_names == ["u1", "u2"]
    assert m.parameter_values == {"v_xta": 0.0, "v_yta": 0.0}
    assert m.output_names == ("range_sq", "heading")
    assert_same(m.f, ref.f)
    assert_same(m.h, ref.h)
    # same names and assumptions (real=True): the symbols are the catalogue's own
    assert m.states == ref.states and m.inputs == ref.inputs
    assert m.f == ref.f and m.h == ref.h


def test_shipped_example_matches_catalogue_including_metadata():
    m = load_toml(ROOT / "examples" / "unicycle.toml")
    ref = unicycle()
    assert_same(m.f, ref.f)
    assert_same(m.h, ref.h)
    assert m.position == ref.position == (0, 1)
    assert m.range_output == ref.range_output == 0
    assert m.default_order == ref.default_order == 3
    assert dict(m.input_limits) == dict(ref.input_limits)
    assert dict(m.input_rate_limits) == dict(ref.input_rate_limits)
    for key in ("units", "latex"):
        mine, theirs = dict(getattr(m, key)), dict(getattr(ref, key))
        assert mine == {k: theirs[k] for k in mine}
        assert set(mine) == set(theirs) - {"range"}  # the file has only the range_sq output
    assert m.latex_name("psi") == r"\psi"
    assert m.description == ref.description


def test_load_model_dispatches_toml_paths(tmp_path):
    m = load_model(str(write(tmp_path, BASE)))
    assert m.f == unicycle().f


def test_dynamics_order_in_file_does_not_matter(tmp_path):
    text = BASE.replace('x_r = "u1*cos(psi) - v_xta"\ny_r = "u1*sin(psi) - v_yta"\npsi = "u2"',
                        'psi = "u2"\ny_r = "u1*sin(psi) - v_yta"\nx_r = "u1*cos(psi) - v_xta"')
    assert text != BASE
    m = load_toml(write(tmp_path, text))
    assert m.f == unicycle().f


def test_optional_keys_and_autonomous_model(tmp_path):
    text = '''
name = "osc"
description = "harmonic oscillator"
states = ["q", "p"]
order = 2
[parameters]
w = 2
[dynamics]
q = "p"
p = "-w**2*q"
[outputs]
position = "q"
'''
    m = load_toml(write(tmp_path, text))
    q, p = m.states
    w = m.symbol("w")
    assert m.inputs == ()
    assert m.parameter_values == {"w": 2.0}
    assert m.f == sp.ImmutableMatrix([p, -(w**2) * q])
    assert m.default_order == 2 and m.description == "harmonic oscillator"
    assert m.position is None and m.range_output is None


def test_numbers_are_exact_and_toml_numbers_are_expressions(tmp_path):
    text = BASE.replace('psi = "u2"', "psi = 0.25").replace(
        'heading = "psi"', 'heading = "0.1*psi + 3"')
    m = load_toml(write(tmp_path, text))
    psi = m.symbol("psi")
    assert m.f[2] == sp.Rational(1, 4)
    assert m.h[1] == sp.Rational(1, 10) * psi + 3


def test_every_whitelisted_function(tmp_path):
    x, y = SYMS["x"], SYMS["y"]
    cases = {
        "sin(x)": sp.sin(x), "cos(x)": sp.cos(x), "tan(x)": sp.tan(x), "exp(x)": sp.exp(x),
        "log(x)": sp.log(x), "sqrt(x)": sp.sqrt(x), "atan2(y, x)": sp.atan2(y, x),
        "asin(x)": sp.asin(x), "acos(x)": sp.acos(x), "atan(x)": sp.atan(x),
        "sinh(x)": sp.sinh(x), "cosh(x)": sp.cosh(x), "tanh(x)": sp.tanh(x),
        "abs(x)": sp.Abs(x), "sign(x)": sp.sign(x), "min(x, y)": sp.Min(x, y),
        "max(x, y, 1)": sp.Max(x, y, 1), "pi*x": sp.pi * x, "-x + +y": y - x,
        "x**2/3 - 1/2": x**2 / 3 - sp.Rational(1, 2), "2**0.5": sp.sqrt(2),
        "(x +\n y)": x + y, "  x  ": x, "1e-3*x": x / 1000,
    }
    for text, want in cases.items():
        assert parse_expression(text, SYMS, "dynamics.x") == want, text


def test_long_flat_sum_is_not_deep_nesting():
    x = SYMS["x"]
    assert parse_expression("x" + " + x" * 1500, SYMS, "outputs.s") == 1501 * x


# -- refused expressions -----------------------------------------------------------------

REFUSED = [
    ("psi.real", "attribute access", "psi.real"),
    ("().__class__.__bases__", "attribute access", "().__class__"),
    ("__import__('os')", "undeclared function '__import__'", "__import__('os')"),
    ("__import__('os').system('touch pwned')", "attribute access", "__import__('os').system"),
    ("lambda: 1", "lambdas", "lambda: 1"),
    ("[t for t in psi]", "comprehensions", "[t for t in psi]"),
    ("sum(t for t in psi)", "undeclared function 'sum'", "sum(t for t in psi)"),
    ("foo(psi)", "undeclared function 'foo'", "foo(psi)"),
    ("psi(1)", "'psi' is a symbol, not a function", "psi(1)"),
    ("sin(psi, u1)", r"sin\(\) takes 1 argument, got 2", "sin(psi, u1)"),
    ("atan2(psi)", r"atan2\(\) takes 2 arguments, got 1", "atan2(psi)"),
    ("max(psi)", r"max\(\) takes at least 2 arguments, got 1", "max(psi)"),
    ("sin(x=psi)", "keyword arguments", "sin(x=psi)"),
    ("sin(*psi)", "starred arguments", "*psi"),
    ("psi[0]", "subscripts", "psi[0]"),
    ("psi < 1", "comparisons", "psi < 1"),
    ("psi and u1", "boolean operators", "psi and u1"),
    ("not psi", "operator 'not'", "not psi"),
    ("psi if u1 else 0", "conditional expressions", "psi if u1 else 0"),
    ("(y := 1)", "assignment expressions", "y := 1"),
    ('"abc"', "strings", '"abc"'),
    ("u1 * zeta", "undeclared name 'zeta'", "zeta"),
    ("psi % 2", "operator '%'", "psi % 2"),
    ("psi // 2", "operator '//'", "psi // 2"),
    ("1j*psi", "complex numbers", "1j"),
    ("True*psi", "constant True", "True"),
    ("sin", "function 'sin' used without arguments", "sin"),
    ("10**10**10", "exponent larger than 1000", "10**10**10"),
    ("psi**5000", "exponent larger than 1000", "psi**5000"),
    ("psi*10**700", "number too large", "10**700"),
    ("psi**600*psi**600", "exponent larger than 1000 in magnitude once combined",
     "psi**600*psi**600"),
    ("psi/0", "division by zero", "psi/0"),
    ("log(0)*psi", "infinite or undefined", "log(0)"),
    ("u1 + ", "invalid expression", "u1 +"),
    ("-(" * 150 + "psi" + ")" * 150, "nested", "-(-(-("),
    ("(" * 300 + "psi" + ")" * 300, "nested", "(((("),
]


@pytest.mark.parametrize(("expr", "reason", "fragment"), REFUSED)
def test_refused_expression_names_field_and_fragment(tmp_path, expr, reason, fragment):
    path = write(tmp_path, with_x_r(expr))
    with pytest.raises(ModelError, match=re.escape("dynamics.x_r: ")) as info:
        load_toml(path)
    msg = str(info.value)
    assert "\n" not in msg
    assert re.search(reason, msg), msg
    assert fragment in msg, msg
    assert str(path) in msg


def test_refused_expression_has_no_side_effect(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    path = write(tmp_path, with_x_r("__import__('os').system('touch pwned')"))
    with pytest.raises(ModelError, match="__import__"):
        load_toml(path)
    assert not (tmp_path / "pwned").exists()


def test_too_long_expression():
    with pytest.raises(ModelError, match=r"outputs\.big: expression longer than 10000"):
        parse_expression("psi+" * 2500 + "psi", SYMS, "outputs.big")


def test_huge_integer_literal_is_refused():
    with pytest.raises(ModelError, match=r"dynamics\.x: .*digits"):
        parse_expression("1" * 5000, SYMS, "dynamics.x")


def test_output_field_named_in_message(tmp_path):
    path = write(tmp_path, BASE.replace('heading = "psi"', 'heading = "psi.conjugate()"'))
    with pytest.raises(ModelError, match=r"outputs\.heading: attribute access .*'psi\.conjugate"):
        load_toml(path)


def test_outputs_must_not_use_inputs(tmp_path):
    path = write(tmp_path, BASE.replace('heading = "psi"', 'heading = "psi + u2"'))
    with pytest.raises(ModelError, match=r"outputs\.heading: outputs must not depend on inputs "
                                         r"\(u2\): 'psi \+ u2'"):
        load_toml(path)


def test_the_parser_never_evaluates_text():
    source = (ROOT / "obsanalysis" / "models" / "modelfile.py").read_text(encoding="utf-8")
    code = "\n".join(line.split("#")[0] for line in source.splitlines())
    for banned in ("eval(", "exec(", "compile(", "sympify(", "parse_expr("):
        assert banned not in code.replace("literal_eval", ""), banned


# -- refused files -----------------------------------------------------------------------

FILE_ERRORS = [
    ("x = [", r"malformed TOML: Invalid value \(at end of document\)"),
    ('name = "a"\nstates = ["x" "y"]\n', r"malformed TOML: .*\(at line 2, column \d+\)"),
    (BASE.replace('name = "unicycle"\n', ""), r"missing required key\(s\): name"),
    (BASE.replace("[outputs]", "[outputz]"), r"unknown key\(s\) outputz"),
    (BASE.replace('name = "unicycle"', "name = 3"), r"name: expected a string, got integer"),
    (BASE.replace('states = ["x_r", "y_r", "psi"]', 'states = "x_r"'),
     r"states: expected an array, got string"),
    (BASE.replace('states = ["x_r", "y_r", "psi"]', "states = []"),
     r"states: at least one state"),
    (BASE.replace('"y_r", "psi"]', '"y_r", 7]'), r"states\[2\]: names must be strings"),
    (BASE.replace('"y_r", "psi"]', '"y_r", "2psi"]'), r"states\[2\]: '2psi' is not a valid"),
    (BASE.replace('"y_r", "psi"]', '"y_r", "lambda"]'), r"states\[2\]: 'lambda' is not a valid"),
    (BASE.replace('"y_r", "psi"]', '"y_r", "sin"]'), r"states\[2\]: 'sin' is reserved"),
    (BASE.replace('["u1", "u2"]', '["u1", "u1"]'), r"inputs: 'u1' is declared twice"),
    (BASE.replace("v_yta = 0.0", "v_yta = 0.0\npsi = 1.0"),
     r"'psi' is declared both as state and as parameter"),
    (BASE.replace('["u1", "u2"]', '["u1", "psi"]'),
     r"'psi' is declared both as state and as input"),
    (BASE.replace("v_xta = 0.0", 'v_xta = "fast"'),
     r"parameters\.v_xta: expected a number, got string 'fast'"),
    (BASE.replace("v_xta = 0.0", "v_xta = true"), r"parameters\.v_xta: expected a number"),
    (BASE.replace("v_xta = 0.0", "v_xta = nan"), r"parameters\.v_xta: nan is not a finite"),
    (BASE.replace('psi = "u2"', 'psi = "u2"\nz = "1"'),
     r"dynamics\.z: 'z' is not a declared state"),
    (BASE.replace('psi = "u2"', 'psi = "u2"\nu1 = "1"'),
     r"dynamics\.u1: 'u1' is a declared input, not a state"),
    (BASE.replace('psi = "u2"\n', ""), r"dynamics: no entry for state\(s\) psi"),
    (BASE.replace('psi = "u2"', "psi = [1, 2]"),
     r"dynamics\.psi: expected an expression string, got array"),
    (BASE.replace('psi = "u2"', 'psi = ""'), r"dynamics\.psi: empty expression"),
    (BASE.replace('range_sq = "(x_r**2 + y_r**2)/2"\nheading = "psi"\n', ""),
     r"outputs: at least one output"),
    ('order = "3"\n' + BASE, r"order: expected an integer, got string"),
    (BASE.replace('name = "unicycle"', 'name = "unicycle"\norder = -1'),
     r"order: must be between 0 and 1000, got -1"),
    (BASE.replace('name = "unicycle"', 'name = "unicycle"\nposition = ["x_r", "u1"]'),
     r"position: expected two state names"),
    (BASE.replace('name = "unicycle"', 'name = "unicycle"\nrange_output = "rng"'),
     r"range_output: 'rng' is not an output"),
    (BASE + '[units]\nzeta = "m"\n', r"units\.zeta: 'zeta' is not a declared symbol or output"),
    (BASE + "[latex]\npsi = 1\n", r"latex\.psi: expected a string, got integer"),
    (BASE + "[input_limits]\nu1 = [1.0]\n", r"input_limits\.u1: expected \[lower, upper\]"),
    (BASE + "[input_limits]\nu1 = [1.0, 0.0]\n", r"input_limits\.u1: lower limit 1\.0 is above"),
    (BASE + "[input_rate_limits]\npsi = [0, 1]\n",
     r"input_rate_limits\.psi: 'psi' is not a declared input"),
]


@pytest.mark.parametrize(("text", "pattern"), FILE_ERRORS)
def test_bad_file_one_line_message(tmp_path, text, pattern):
    path = write(tmp_path, text)
    with pytest.raises(ModelError, match=pattern) as info:
        load_toml(path)
    msg = str(info.value)
    assert msg.startswith(f"{path}: ")
    assert "\n" not in msg


def test_model_validation_errors_are_prefixed_with_the_file(tmp_path):
    # Model's own check: name must not be blank is caught first here; use a whitespace name
    path = write(tmp_path, BASE.replace('name = "unicycle"', 'name = "  "'))
    with pytest.raises(ModelError, match=r"model\.toml: name: must not be empty"):
        load_toml(path)


def test_missing_file(tmp_path):
    with pytest.raises(ModelError, match=r"model file not found: .*nothere\.toml"):
        load_toml(tmp_path / "nothere.toml")


def test_directory_is_not_a_file(tmp_path):
    d = tmp_path / "dir.toml"
    d.mkdir()
    with pytest.raises(ModelError, match=r"model file is a directory: .*dir\.toml"):
        load_toml(d)


def test_not_utf8(tmp_path):
    path = tmp_path / "bin.toml"
    path.write_bytes(b"name = \"\xff\xfe\"\n")
    with pytest.raises(ModelError, match=r"bin\.toml: not UTF-8"):
        load_toml(path)


def test_model_error_is_input_error():
    assert issubclass(ModelError, InputError)


# -- through the command line ------------------------------------------------------------

try:
    import obsanalysis.symbolic.derivation  # noqa: F401 - written concurrently; skip the CLI tests until then

    HAVE_DERIVE = True
except Exception:  # noqa: BLE001 - any import failure means "not ready yet"
    HAVE_DERIVE = False

needs_derive = pytest.mark.skipif(not HAVE_DERIVE,
                                  reason="obsanalysis.symbolic.derivation cannot be imported")


@needs_derive
@pytest.mark.parametrize("text", [with_x_r("psi.real"), "x = [", BASE.replace('psi = "u2"\n', "")])
def test_cli_bad_file_exit_2_and_no_output(tmp_path, capsys, text):
    from obsanalysis.cli import main

    path = write(tmp_path, text, "bad.toml")
    out = tmp_path / "out.json"
    code = main(["derive", str(path), "--format", "json", "--out", str(out)])
    assert code == 2
    assert not out.exists()
    err = capsys.readouterr().err.strip()
    assert err.startswith("error: ") and "bad.toml" in err
    assert len(err.splitlines()) == 1
    assert "Traceback" not in err


@needs_derive
def test_cli_missing_file_exit_2(tmp_path, capsys):
    from obsanalysis.cli import main

    out = tmp_path / "out.json"
    code = main(["derive", str(tmp_path / "gone.toml"), "--format", "json", "--out", str(out)])
    assert code == 2
    assert not out.exists()
    assert "gone.toml" in capsys.readouterr().err


@needs_derive
def test_cli_good_file_writes_json(tmp_path):
    from obsanalysis.cli import main

    out = tmp_path / "out.json"
    code = main(["derive", str(ROOT / "examples" / "unicycle.toml"), "--format", "json",
                 "--out", str(out)])
    assert code == 0
    data = json.loads(out.read_text(encoding="utf-8"))
    assert data["states"] == ["x_r", "y_r", "psi"]
    assert data["inputs"] == ["u1", "u2"]


# -- order, unknown inputs, names -------------------------------------------------------------

def test_order_absent_or_auto_means_chosen_by_derive(tmp_path):
    m = load_toml(write(tmp_path, BASE))
    assert m.order_auto and m.default_order == 1
    m = load_toml(write(tmp_path, BASE.replace('name = "unicycle"',
                                               'name = "unicycle"\norder = "auto"')))
    assert m.order_auto
    m = load_toml(write(tmp_path, BASE.replace('name = "unicycle"',
                                               'name = "unicycle"\norder = 50')))
    assert not m.order_auto and m.default_order == 50


def test_unknown_inputs_are_inputs_marked_unknown(tmp_path):
    text = BASE.replace('inputs = ["u1", "u2"]', 'inputs = ["u1", "u2"]\nunknown_inputs = ["w"]')
    text = text.replace('psi = "u2"', 'psi = "u2 + w"')
    m = load_toml(write(tmp_path, text))
    assert m.unknown_inputs == ("w",) and [u.name for u in m.inputs] == ["u1", "u2", "w"]
    with pytest.raises(ModelError, match="unknown_inputs: a name is declared twice"):
        load_toml(write(tmp_path, text.replace('["w"]', '["w", "w"]')))
    with pytest.raises(ModelError, match="'psi' is declared both as state and as unknown"):
        load_toml(write(tmp_path, text.replace('["w"]', '["psi"]')))


@pytest.mark.parametrize("name", ["../x", "/abs/path", "a.b", "", " ", "for", "x\u00e9"])
def test_model_name_is_an_identifier(tmp_path, name):
    with pytest.raises(ModelError, match="name:"):
        load_toml(write(tmp_path, BASE.replace('name = "unicycle"', f'name = "{name}"')))


def test_models_are_built_once_and_a_file_again_when_its_bytes_change(tmp_path):
    assert load_model("unicycle") is load_model("unicycle")
    assert load_model("unicycle", range_output="range") is not load_model("unicycle")
    f = tmp_path / "m.toml"
    f.write_text(BASE, encoding="utf-8")
    m = load_model(str(f))
    assert load_model(str(f)) is m
    # an edit of the same size, within the same clock tick: its bytes tell
    f.write_text(BASE.replace('psi = "u2"', 'psi = "u1"'), encoding="utf-8")
    m2 = load_model(str(f))
    assert m2 is not m and m2.f[2] == sp.Symbol("u1", real=True)
    with pytest.raises(InputError, match="not an option"):
        load_model("unicycle", colour=1)
