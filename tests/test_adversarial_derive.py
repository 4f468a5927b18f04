"""Hostile and careless input to ``obsanalysis derive`` (issue 16, derive items).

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

from obsanalysis.cli import main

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
