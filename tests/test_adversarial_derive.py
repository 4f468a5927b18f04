"""Hostile and careless input to ``obsanalysis derive``.

Each case asserts the exit code, a one-line message, that nothing was written where it
should not be, and that the command ends within seconds (``timeout`` of the subprocess
or a wall-clock bound). Cases that could block or run away run in a subprocess.
"""

import os
import subprocess
import sys
import time
from pathlib import Path

import pytest
from model_files import EXAMPLES, example

from obsanalysis.cli import main
from obsanalysis.errors import InputError

ROOT = Path(__file__).resolve().parent.parent
BOUND_S = 60          # "within seconds" on a loaded 2-core machine (start-up included)

GOOD = """
name = "{name}"
states = ["x_r", "y_r", "psi"]
inputs = ["u1", "u2"]
[dynamics]
x_r = "u1*cos(psi)"
y_r = "u1*sin(psi)"
psi = "u2"
[outputs]
range_sq = "(x_r**2 + y_r**2)/2"
heading = "psi"
"""


def run(args, timeout=BOUND_S):
    """``python -m obsanalysis derive ARGS`` from the repository root; (code, stderr, s)."""
    t0 = time.monotonic()
    res = subprocess.run([sys.executable, "-m", "obsanalysis", "derive", *args], cwd=ROOT,
                         capture_output=True, text=True, timeout=timeout)
    return res.returncode, res.stderr, time.monotonic() - t0


def one_line(err: str) -> bool:
    return err.count("\n") == 1 and err.startswith("error: ") and "Traceback" not in err


def call(capsys, args):
    code = main(["derive", *args])
    return code, capsys.readouterr().err


@pytest.mark.parametrize("name", ["../../../../tmp/x/escaped", "/tmp/abs", "a/b", "..",
                                  "x y", "", "class", "ünï"])
def test_model_name_must_be_an_identifier(tmp_path, capsys, name):
    path = tmp_path / "m.toml"
    path.write_text(GOOD.format(name=name))
    emit = tmp_path / "emit"
    code, err = call(capsys, [str(path), "--emit", str(emit)])
    assert code == 2 and one_line(err) and "name:" in err
    assert not emit.exists() and not Path("/tmp/x/escaped_f.casadi").exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["m.toml"]


def test_bad_out_is_refused_before_emit_writes(tmp_path, capsys):
    emit = tmp_path / "emit"
    code, err = call(capsys, ["unicycle", "--emit", str(emit), "--out",
                              str(tmp_path / "no" / "such" / "o.txt")])
    assert code == 2 and one_line(err) and "--out: directory" in err
    assert not emit.exists() and sorted(p.name for p in tmp_path.iterdir()) == []


def test_out_that_is_a_directory_or_unwritable(tmp_path, capsys):
    emit = tmp_path / "emit"
    code, err = call(capsys, ["unicycle", "--emit", str(emit), "--out", str(tmp_path)])
    assert code == 2 and one_line(err) and "is a directory" in err and not emit.exists()
    code, err = call(capsys, ["unicycle", "--out", "/proc/obsanalysis-nope.txt"])
    assert code == 2 and one_line(err) and "--out" in err


def test_emit_into_a_file_is_refused_before_out_is_written(tmp_path, capsys):
    f = tmp_path / "afile"
    f.write_text("x")
    out = tmp_path / "o.txt"
    code, err = call(capsys, ["unicycle", "--emit", str(f), "--out", str(out)])
    assert code == 2 and one_line(err) and "not a directory" in err
    assert not out.exists() and f.read_text() == "x"


def test_huge_power_ends_quickly(tmp_path):
    path = tmp_path / "pow.toml"
    path.write_text('name = "pow"\nstates = ["x", "y"]\n[dynamics]\nx = "(x+1)**1000"\n'
                    'y = "x"\n[outputs]\nh = "y"\n')
    code, err, secs = run([str(path), "--timeout", "20"])
    assert code in (0, 3) and secs < BOUND_S
    if code == 3:
        assert one_line(err) and "gave up at order" in err


def test_large_model_at_high_order_gives_up_with_exit_3(tmp_path):
    n = 200
    lines = ['name = "big"', "states = [" + ", ".join(f'"x{i}"' for i in range(n)) + "]",
             "[dynamics]"]
    lines += [f'x{i} = "x{(i + 1) % n}*x{(i + 2) % n} - x{i}"' for i in range(n)]
    lines += ["[outputs]", 'y = "x0"']
    path = tmp_path / "big.toml"
    path.write_text("\n".join(lines) + "\n")
    out = tmp_path / "o.json"
    code, err, secs = run([str(path), "--order", "12", "--timeout", "3", "--out", str(out)])
    assert code == 3 and one_line(err) and "gave up at order" in err and "after" in err
    assert not out.exists() and secs < BOUND_S


@pytest.mark.parametrize("args, message", [
    (["--at", "x_r=1e300,y_r=0,psi=0,u1=0.2,u2=0"], "--at: x_r=1e+300 out of range"),
    (["--at", "x_r=inf,y_r=0,psi=0,u1=0.2,u2=0"], "must be finite"),
    (["--at", "x_r=nan,y_r=0,psi=0,u1=0.2,u2=0"], "must be finite"),
    (["--when", "psi=1e308"], "--when: psi=1e+308 out of range"),
    (["--when", "psi=-1e13"], "out of range"),
    (["--timeout", "-1"], "--timeout must be a positive number"),
    (["--timeout", "nan"], "not finite"),
    (["--max-order", "1001"], "--max-order must be an integer between 0 and 1000"),
    (["--order", "13", "--method", "symbolic"], "order must be between 0 and 12 (symbolic"),
    (["--order", "1001"], "order must be between 0 and 1000"),
    (["--order", "auto", "--max-order", "0"], "--order auto: the rank is still growing"),
    (["--identify", "nope"], "--identify: unknown parameter(s) nope"),
    (["--check", "__import__('os').system('true')"], "attribute access is not allowed"),
    (["--check", "__import__('os')"], "call of undeclared function '__import__'"),
    (["--check", "psi.real"], "attribute access is not allowed"),
    (["--check", "q + 1"], "unknown name 'q'"),
    (["--check", "u1*psi"], "not of the input(s) u1"),
    (["--check", "x_r if psi else y_r"], "conditional expressions are not allowed"),
    (["--method", "magic"], "invalid choice: 'magic'"),
])
def test_bad_options(tmp_path, capsys, args, message):
    out = tmp_path / "o.json"
    code, err = call(capsys, ["unicycle", *args, "--out", str(out)])
    assert code == 2 and one_line(err) and message in err, err
    assert list(tmp_path.iterdir()) == []


@pytest.mark.skipif(not hasattr(os, "mkfifo"), reason="needs FIFOs")
def test_fifo_model_file_is_refused_without_blocking(tmp_path):
    fifo = tmp_path / "m.toml"
    os.mkfifo(fifo)
    code, err, secs = run([str(fifo)], timeout=BOUND_S)
    assert code == 2 and one_line(err) and "FIFO" in err and secs < BOUND_S


@pytest.mark.parametrize("path, what", [("/dev/null", "a device"),
                                        ("/dev/zero", "a device")])
def test_device_model_file_is_refused(capsys, path, what):
    if not Path(path).exists():
        pytest.skip(f"no {path}")
    code, err = call(capsys, [path])
    assert code in (2,) and one_line(err)


def test_directory_model_file_is_refused(tmp_path, capsys):
    d = tmp_path / "d.toml"
    d.mkdir()
    code, err = call(capsys, [str(d)])
    assert code == 2 and one_line(err) and "directory" in err


def test_file_order_above_the_symbolic_limit_goes_numeric(tmp_path, capsys):
    path = tmp_path / "m.toml"
    path.write_text(GOOD.format(name="hi").replace('name = "hi"', 'name = "hi"\norder = 13'))
    code = main(["derive", str(path), "--format", "json", "--out", str(tmp_path / "o.json")])
    assert code == 0
    import json

    d = json.loads((tmp_path / "o.json").read_text())
    assert d["order"] == 13 and d["method"] == "numeric" and "above the symbolic" in \
        d["method_note"]


def test_unknown_inputs_clash(tmp_path, capsys):
    path = tmp_path / "m.toml"
    path.write_text(GOOD.format(name="ui").replace('inputs = ["u1", "u2"]',
                                                   'inputs = ["u1", "u2"]\n'
                                                   'unknown_inputs = ["u2"]'))
    out = tmp_path / "o.json"
    code, err = call(capsys, [str(path), "--out", str(out)])
    assert code == 2 and one_line(err) and "unknown_inputs: 'u2' is also declared" in err
    assert not out.exists()


@pytest.mark.parametrize("method", ["symbolic", "numeric"])
@pytest.mark.parametrize("output", ["abs(x)", "max(x, y)", "sign(x)*y", "min(x, y) + abs(y)*x"])
def test_piecewise_outputs_are_analysed(tmp_path, capsys, method, output):
    path = tmp_path / "p.toml"
    path.write_text(f'name = "p"\nstates = ["x", "y"]\n[dynamics]\nx = "y"\ny = "-x"\n'
                    f'[outputs]\nh = "{output}"\n')
    code, err = call(capsys, [str(path), "--method", method])
    assert code == 0, err


def test_model_undefined_everywhere_is_bad_input(tmp_path, capsys):
    path = tmp_path / "u.toml"
    path.write_text('name = "u"\nstates = ["x", "y"]\n[dynamics]\nx = "y"\ny = "-x"\n'
                    '[outputs]\nh = "log(-x**2 - 1)"\n')
    out = tmp_path / "o.json"
    code, err = call(capsys, [str(path), "--method", "numeric", "--out", str(out)])
    assert code == 2 and one_line(err) and "undefined" in err and not out.exists()


# -- hostile input, second round ------------------------------------------------------



ZERO_OP = [
    [('range_output = "range"', 'range_output = "compass"')],
    [('range = "sqrt(x_r**2 + y_r**2)"', 'range = "1"')],
    [('range = "sqrt(x_r**2 + y_r**2)"', 'range = "2*(x_r - x_r)"')],
    [('range = "sqrt(x_r**2 + y_r**2)"', 'range = "sin(x_r)**2 + cos(x_r)**2"')],
    [('range = "sqrt(x_r**2 + y_r**2)"', 'range = "theta + wheel_radius"')],
]


@pytest.mark.parametrize("edits", ZERO_OP, ids=["compass", "one", "x-x", "trig", "theta"])
def test_range_output_with_zero_position_block_is_refused(tmp_path, capsys, edits):
    path = example(tmp_path, edits=edits)
    out = tmp_path / "o.json"
    code, err = call(capsys, [str(path), "--out", str(out)])
    assert code == 2 and one_line(err), err
    assert "range_output" in err and "does not depend on the position" in err, err
    run_dir = tmp_path / "run"
    code = main(["simulate", "--model", str(path), "--target", "static", "--metric", "O1",
                 "--alpha", "0.5", "--out", str(run_dir)])
    err = capsys.readouterr().err
    assert code == 2 and one_line(err) and "does not depend on the position" in err, err
    assert not out.exists() and not run_dir.exists()


AUTONOMOUS = [("inputs = [\"w_l\", \"w_r\"]\n", ""),
              ("w_l = [-2.0, 6.0]\nw_r = [-2.0, 6.0]\n", ""),
              ("w_l = [-3.0, 3.0]\nw_r = [-3.0, 3.0]\n", ""),
              ("wheel_radius*(w_l + w_r)/2*cos(theta)", "0.1*cos(theta)"),
              ("wheel_radius*(w_l + w_r)/2*sin(theta)", "0.1*sin(theta)"),
              ("wheel_radius*(w_r - w_l)/track", "0.05"),
              ('w_l = "rad/s"\nw_r = "rad/s"\n', "")]


def test_autonomous_model_derives_and_simulate_refuses_it(tmp_path, capsys):
    """No inputs: derive analyses it; simulate refuses it in one line (nothing to control);
    unknown inputs alone are refused the same way, not sent to [input_limits]."""
    path = example(tmp_path, edits=AUTONOMOUS)
    code, err = call(capsys, [str(path)])
    assert code == 0, err
    run_dir = tmp_path / "run"
    sim = ["simulate", "--model", str(path), "--target", "static", "--metric", "O1",
           "--alpha", "0.5", "--duration", "1", "--out", str(run_dir)]
    code = main(sim)
    err = capsys.readouterr().err
    assert code == 2 and one_line(err) and "no inputs" in err, err
    assert not run_dir.exists()
    ui = example(tmp_path, edits=[
        ('inputs = ["w_l", "w_r"]', 'inputs = ["w_l", "w_r"]\nunknown_inputs = ["c1"]'),
        ("- v_xta", "- v_xta + c1")], file="ui.toml")
    sim[2] = str(ui)
    code = main(sim)
    err = capsys.readouterr().err
    assert code == 2 and one_line(err) and "unknown_inputs (c1)" in err, err
    assert not run_dir.exists()
    from obsanalysis import api

    with pytest.raises(InputError, match="no inputs"):
        api.simulate(model=str(path), target="static", metric="O1", alpha=0.5,
                     duration=1.0)
    assert not run_dir.exists()


def _strict_json(text: str):
    import json

    def refuse(token):
        raise ValueError(f"non-strict JSON token {token}")

    return json.loads(text, parse_constant=refuse)


@pytest.mark.parametrize("method", ["symbolic", "numeric"])
@pytest.mark.parametrize("model", ["unicycle", "fileunicycle"])
def test_derive_json_is_strict_at_a_singular_point(tmp_path, capsys, method, model):
    spec = str(EXAMPLES / "unicycle.toml") if model == "fileunicycle" else model
    out = tmp_path / "d.json"
    code, err = call(capsys, [spec, "--format", "json", "--method", method, "--at",
                              "x_r=0,y_r=0,psi=0,u1=0,u2=0", "--out", str(out)])
    assert code == 0, err
    d = _strict_json(out.read_text())
    code = main(["derive", spec, "--format", "json", "--method", method, "--at",
                 "x_r=0,y_r=0,psi=0,u1=0,u2=0"])
    again = _strict_json(capsys.readouterr().out)
    assert code == 0 and {k for k in again if again[k] != d[k]} <= {"timing_s", "timing_detail_s"}
    if method == "symbolic":
        assert d["at"]["metrics"]["inv_cond"] is None and d["at"]["metrics"]["O1"] is None


@pytest.mark.parametrize("text", ["sqrt(-1)", "x_r + sqrt(-4)", "log(-1)*x_r", "(-1)**0.5",
                                  "asin(2)", "acos(3)*psi", "x_r*(-8)**(1/3)"])
def test_complex_constants_are_refused_like_1j(tmp_path, capsys, text):
    out = tmp_path / "o.json"
    code, err = call(capsys, ["unicycle", "--check", text, "--out", str(out)])
    assert code == 2 and one_line(err) and "complex numbers are not allowed" in err, err
    path = tmp_path / "m.toml"
    path.write_text(GOOD.format(name="c").replace('heading = "psi"',
                                                  f'heading = "psi + {text}"'))
    code, err = call(capsys, [str(path), "--out", str(out)])
    assert code == 2 and one_line(err) and "outputs.heading: complex numbers" in err, err
    assert not out.exists()


@pytest.mark.parametrize("method", ["symbolic", "numeric"])
def test_nested_exponentials_end_in_one_line(tmp_path, capsys, method):
    for text in ("exp(exp(exp(exp(exp(x_r)))))", "exp(exp(exp(exp(exp(x_r**2 + 3)))))"):
        code, err = call(capsys, ["unicycle", "--method", method, "--check", text])
        assert code in (0, 2) and "internal error" not in err and "MemoryError" not in err
        if code == 2:
            assert one_line(err) and "too large to evaluate" in err, err
    path = tmp_path / "e.toml"
    path.write_text('name = "e"\nstates = ["x", "y"]\n[dynamics]\nx = "y"\ny = "-x"\n'
                    '[outputs]\nh = "exp(exp(exp(exp(exp(x**2 + 3)))))"\n')
    code, err = call(capsys, [str(path), "--method", method])
    assert code == 2 and one_line(err) and "too large to evaluate" in err, err


def test_long_check_is_not_echoed_whole(capsys):
    for text in ["x_r+" * 2500 + "1", "x_r+" * 2000 + "q", "(" * 5000 + "x_r" + ")" * 5000]:
        code, err = call(capsys, ["unicycle", "--check", text])
        assert code == 2 and one_line(err) and len(err) < 400, err[:500]


@pytest.mark.parametrize("layout", ["same", "emit_inside_out"])
def test_emit_and_out_on_the_same_path_write_nothing(tmp_path, capsys, layout):
    d = tmp_path / "D"
    emit = d if layout == "same" else d / "sub"
    code, err = call(capsys, ["unicycle", "--emit", str(emit), "--out", str(d)])
    assert code == 2 and one_line(err) and "--out" in err and "--emit" in err, err
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize("spec", ["unicycle", "file"])
def test_max_order_with_a_fixed_order_is_refused(tmp_path, capsys, spec):
    model = "unicycle" if spec == "unicycle" else str(EXAMPLES / "unicycle.toml")
    out = tmp_path / "o.json"
    for args in (["--order", "3", "--max-order", "1"], ["--max-order", "1"],
                 ["--order", "1", "--max-order", "5"]):
        code, err = call(capsys, [model, *args, "--out", str(out)])
        assert code == 2 and one_line(err) and "--max-order bounds --order auto only" in err
    assert not out.exists()
    code, err = call(capsys, [model, "--order", "auto", "--max-order", "3"])
    assert code == 0, err


LONG = "a" * 300


@pytest.mark.parametrize("args", [["--out", f"{{tmp}}/{LONG}"], ["--emit", f"{{tmp}}/{LONG}"],
                                  ["--emit", f"{{tmp}}/{LONG}/x"], ["--identify", "b" * 5000],
                                  ["--at", "x_r=" + "1" * 5000], ["--when", "c" * 5000 + "=1"]])
def test_long_paths_and_values_give_one_short_line(tmp_path, capsys, args):
    args = [a.replace("{tmp}", str(tmp_path)) for a in args]
    code, err = call(capsys, ["unicycle", *args])
    assert code == 2 and one_line(err) and len(err) < 400, err[:500]
    assert list(tmp_path.iterdir()) == []


PARTIAL = [("wheel_radius*(w_r - w_l)/track", "wheel_radius*(w_r - w_l)/track + "
                                              "0.01*sqrt(theta - 5)")]


@pytest.mark.parametrize("method", ["auto", "symbolic", "numeric"])
@pytest.mark.parametrize("output", [None, "atan(sqrt(x - 50)) + log(y - 40)"])
def test_model_defined_on_part_of_the_space_is_derived(tmp_path, capsys, method, output):
    if output is None:
        path = example(tmp_path, edits=PARTIAL)
    else:
        path = tmp_path / "d.toml"
        path.write_text('name = "d"\nstates = ["x", "y"]\n[dynamics]\nx = "y"\ny = "-x"\n'
                        f'[outputs]\nh = "{output}"\n')
    code, err = call(capsys, [str(path), "--method", method])
    assert code == 0, err


def test_initial_state_outside_the_domain_is_refused_before_the_run(tmp_path, capsys):
    from obsanalysis import api

    path = example(tmp_path, edits=PARTIAL)
    out = tmp_path / "run"
    sim = ["simulate", "--model", str(path), "--target", "static", "--metric", "O1",
           "--alpha", "0.5", "--duration", "2", "--out", str(out)]
    code = main(sim)
    err = capsys.readouterr().err
    assert code == 2 and one_line(err) and "outside the model's domain: dynamics.theta" in err
    assert not out.exists()
    with pytest.raises(InputError, match="outside the model's domain"):
        api.simulate(str(path), duration=2.0)
    inside = example(tmp_path, edits=[*PARTIAL, ("theta = 0.5", "theta = 6.0")], file="i.toml")
    sim[2] = str(inside)
    cfg = tmp_path / "ipopt.toml"  # interpreted IPOPT: this edited model's SQP library
    cfg.write_text('[nmpc]\nsolver = "ipopt"\n')  # would be compiled for this run alone
    assert main([*sim, "--config", str(cfg)]) == 0, capsys.readouterr().err
