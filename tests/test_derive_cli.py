"""``obsanalysis derive``: the JSON contract, the formats, --out/--emit and every error path."""

import json
import subprocess
import sys
import types
from pathlib import Path

import pytest

from obsanalysis import SCHEMA_VERSION
from obsanalysis.cli import main
from obsanalysis.models import load_model
from obsanalysis.symbolic.derivation import derive, render

CONTRACT_KEYS = {
    "schema_version", "model", "states", "inputs", "parameters", "outputs", "output_names",
    "order", "input_derivatives", "observability_matrix", "generic_rank", "full_rank",
    "rank_method", "rank_loss_conditions", "rank_loss_explained", "position_block",
    "metrics", "identities", "timing_s",
}

UNICYCLE_TOML = """
name = "unicycle_file"
states = ["x_r", "y_r", "psi"]
inputs = ["u1", "u2"]
[parameters]
v_xta = 0.0
v_yta = 0.0
[dynamics]
x_r = "u1*cos(psi) - v_xta"
y_r = "u1*sin(psi) - v_yta"
psi = "u2"
[outputs]
range_sq = "(x_r**2 + y_r**2)/2"
heading = "psi"
"""


def run_json(tmp_path, *args):
    out = tmp_path / "derivation.json"
    assert main(["derive", *args, "--format", "json", "--out", str(out)]) == 0
    return json.loads(out.read_text())


def test_json_contract_unicycle(tmp_path):
    data = run_json(tmp_path, "unicycle", "--order", "3")
    assert CONTRACT_KEYS <= set(data)
    assert data["schema_version"] == SCHEMA_VERSION
    assert (data["model"], data["order"]) == ("unicycle", 3)
    assert data["states"] == ["x_r", "y_r", "psi"] and data["inputs"] == ["u1", "u2"]
    assert data["parameters"] == {"v_xta": 0.0, "v_yta": 0.0}
    assert (data["generic_rank"], data["full_rank"], data["rank_method"]) == (3, True, "exact")
    assert data["rank_loss_conditions"] == ["u1"]
    assert set(data["metrics"]) >= {"det", "inv_cond", "O1", "O2"}
    assert all(v["holds"] for v in data["identities"].values())
    assert data["input_derivatives"] is False
    assert isinstance(data["timing_s"], float) and data["timing_s"] > 0
    assert "at" not in data and "when" not in data
    # every expression string is SymPy's str() of the derived expression
    d = derive(load_model("unicycle"), order=3)
    assert data["observability_matrix"] == [[str(e) for e in d.O.row(i)] for i in range(8)]
    assert data["position_block"] == [["x_r", "y_r"],
                                      ["u1*cos(psi) - v_xta", "u1*sin(psi) - v_yta"]]
    assert data["metrics"]["det"] == str(d.metrics["det"])
    assert data["outputs"] == [str(e) for e in d.model.h]


def test_json_at_and_when(tmp_path):
    data = run_json(tmp_path, "unicycle", "--at", "x_r=1,y_r=0,psi=0,u1=0.2,u2=0",
                    "--when", "u2=0")
    at = data["at"]
    assert (at["rank"], at["full_rank"], at["method"]) == (2, False, "exact")
    assert len(at["singular_values"]) == 3 and at["singular_values"][-1] == 0.0
    assert at["values"]["u1"] == 0.2
    when = data["when"]
    assert when["values"] == {"u2": 0.0}
    assert sorted(when["rank_loss_conditions"]) == ["u1", "x_r*sin(psi) - y_r*cos(psi)"]
    assert when["rank_lost_exactly_when_det_zero"] is True
    assert when["det"] == "u1*x_r*sin(psi) - u1*y_r*cos(psi)"


def test_json_input_derivatives(tmp_path):
    data = run_json(tmp_path, "unicycle", "--order", "2", "--input-derivatives")
    assert data["input_derivatives"] is True
    assert data["input_derivative_symbols"] == ["u1_d1", "u1_d2", "u2_d1", "u2_d2"]
    assert any("u1_d1" in e for row in data["observability_matrix"] for e in row)


def test_json_toml_model_matches_catalogue(tmp_path):
    path = tmp_path / "uni.toml"
    path.write_text(UNICYCLE_TOML)
    data = run_json(tmp_path, str(path), "--order", "3")
    assert data["model"] == "unicycle_file"
    assert data["generic_rank"] == 3 and data["rank_loss_conditions"] == ["u1"]


@pytest.mark.parametrize("fmt, marker", [("text", "generic rank 3 of 3"),
                                         ("latex", r"\begin{equation}"),
                                         ("markdown", "| generic rank | 3 of 3 |")])
def test_human_formats_on_stdout(capsys, fmt, marker):
    assert main(["derive", "unicycle", "--format", fmt, "--when", "u2=0"]) == 0
    out = capsys.readouterr().out
    assert marker in out
    if fmt == "text":
        assert "u1 = 0: the input u1" in out
        assert "exactly when det(O_p) = 0" in out


def test_markdown_escapes_pipes_in_tables():
    text = render(derive(load_model("relative")), "markdown")
    assert "\\|\\|V_r\\|\\|" in text


def test_range_output_option(tmp_path):
    data = run_json(tmp_path, "unicycle", "--range-output", "range")
    assert data["outputs"][0] == "sqrt(x_r**2 + y_r**2)"
    assert data["generic_rank"] == 3 and data["rank_method"] == "numeric"


def test_emit_calls_codegen_lazily(tmp_path, monkeypatch):
    calls = []
    fake = types.ModuleType("obsanalysis.codegen")
    fake.emit = lambda model, directory: calls.append((model.name, directory))
    monkeypatch.setitem(sys.modules, "obsanalysis.codegen", fake)
    out = tmp_path / "d.txt"
    assert main(["derive", "relative", "--emit", str(tmp_path / "gen"), "--out", str(out)]) == 0
    assert calls == [("relative", str(tmp_path / "gen"))]
    assert out.exists()


def test_failed_emit_leaves_no_output(tmp_path, monkeypatch, capsys):
    from obsanalysis.errors import InputError

    def boom(model, directory):
        raise InputError(f"cannot write {directory}")

    fake = types.ModuleType("obsanalysis.codegen")
    fake.emit = boom
    monkeypatch.setitem(sys.modules, "obsanalysis.codegen", fake)
    out = tmp_path / "d.json"
    assert main(["derive", "relative", "--emit", "/nonexistent/x", "--out", str(out)]) == 2
    assert "cannot write /nonexistent/x" in capsys.readouterr().err
    assert not out.exists() and list(tmp_path.iterdir()) == []


HEAVY = ("casadi", "matplotlib", "jinja2", "scipy", "dask", "weasyprint")


def _modules_after(code: str) -> dict:
    """Run ``code`` in a fresh interpreter; which of :data:`HEAVY` (and SymPy) it loaded."""
    probe = (code + "\nimport json, sys\n"
             f"print(json.dumps({{m: m in sys.modules for m in {HEAVY + ('sympy',)!r}}}))\n")
    res = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True,
                         timeout=300)
    assert res.returncode == 0, res.stderr
    return json.loads(res.stdout.strip().splitlines()[-1])


def test_cli_import_loads_nothing_heavy():
    loaded = _modules_after("import obsanalysis.cli")
    assert not any(loaded.values()), loaded


def test_derive_path_does_not_import_casadi(tmp_path):
    """The import rule of derive: no CasADi (nor plotting, templating, SciPy, Dask) on any
    derive path but ``--emit``, whichever method; checked, not timed."""
    lv = Path(__file__).parent / "models_published" / "lotka_volterra.toml"
    runs = [["derive", "unicycle", "--order", "3"], ["derive", "unicycle", "--format", "json"],
            ["derive", "fish"],
            ["derive", str(lv), "--identify", "all", "--check", "b*x2", "--method", "numeric"],
            # one parameter: the symbolic path's imports are the same, its rank-loss
            # conditions of all four (6 states) take 8 s (test_identifiability's)
            ["derive", str(lv), "--identify", "c", "--method", "symbolic",
             "--format", "markdown"]]
    code = ("import io, contextlib\n"
            "from obsanalysis.cli import main\n"
            f"for argv in {runs!r}:\n"
            "    with contextlib.redirect_stdout(io.StringIO()):\n"
            "        assert main(argv) == 0, argv\n")
    loaded = _modules_after(code)
    assert loaded.pop("sympy")      # it did derive something
    assert not any(loaded.values()), loaded


def test_emit_is_the_derive_path_that_imports_casadi(tmp_path):
    code = ("import io, contextlib\n"
            "from obsanalysis.cli import main\n"
            "with contextlib.redirect_stdout(io.StringIO()):\n"
            f"    assert main(['derive', 'relative', '--emit', {str(tmp_path / 'e')!r}]) == 0\n")
    assert _modules_after(code)["casadi"]


ERRORS = [
    (["nosuchmodel"], "unknown model 'nosuchmodel'"),
    (["unicycle", "--order", "-1"], "order must be between 0 and 1000, not -1"),
    (["unicycle", "--order", "1001"], "order must be between 0 and 1000, not 1001"),
    (["unicycle", "--order", "two"], "invalid order 'two'"),
    (["unicycle", "--at", "x_r=1;y_r=0"], "value '1;y_r=0' of x_r is not a number"),
    (["unicycle", "--at", "x_r"], "--at: 'x_r' is not of the form name=value"),
    (["unicycle", "--at", "x_r=1,y_r=0,u1=0.2"], "--at: missing value(s) for psi, u2"),
    (["unicycle", "--at", "x_r=1,y_r=0,psi=0,u1=0,u2=0,q=1"], "--at: unknown symbol(s) q"),
    (["unicycle", "--when", "u2==0"], "value '=0' of u2 is not a number"),
    (["unicycle", "--when", "u3=0"], "--when: unknown symbol(s) u3"),
    (["unicycle", "--when", "os.system=1"], "'os.system' is not a valid symbol name"),
    (["unicycle", "--when", "u2=inf"], "--when: value of u2 must be finite"),
    (["relative", "--range-output", "range"], "--range-output applies to the catalogue"),
    (["unicycle", "--format", "pdf"], "invalid choice: 'pdf'"),
    (["missing_file.toml"], "missing_file.toml"),
]


@pytest.mark.parametrize("args, message", ERRORS, ids=[" ".join(a) for a, _ in ERRORS])
def test_error_paths(tmp_path, capsys, args, message):
    out = tmp_path / "out.json"
    code = main(["derive", *args, "--out", str(out)])
    err = capsys.readouterr().err
    assert code == 2
    assert err.startswith("error: ") and message in err
    assert err.count("\n") == 1 and "Traceback" not in err
    assert not out.exists() and list(tmp_path.iterdir()) == []


def test_out_in_missing_directory(tmp_path, capsys):
    target = tmp_path / "no" / "such" / "d.json"
    assert main(["derive", "relative", "--out", str(target)]) == 2
    assert "--out: directory" in capsys.readouterr().err
    assert not target.parent.exists()


def test_bad_toml_is_an_input_error(tmp_path, capsys):
    path = tmp_path / "bad.toml"
    path.write_text(UNICYCLE_TOML.replace('psi = "u2"', 'psi = "__import__(1)"'))
    out = tmp_path / "o.json"
    assert main(["derive", str(path), "--out", str(out)]) == 2
    assert "__import__" in capsys.readouterr().err
    assert not out.exists()


def test_derive_api_rejects_non_models():
    from obsanalysis.errors import InputError

    with pytest.raises(InputError, match="derive needs a Model, not str"):
        derive("unicycle")
    with pytest.raises(InputError, match="^at: expected") as e:  # the parameter, not --at
        derive(load_model("relative"), at=42)
    assert e.value.param == "at"


# -- per-variable analysis -------------------------------------------------------------------

STRUCTURE_KEYS = {"method", "method_note", "order_choice", "identify", "unknown_inputs",
                  "observable", "variable_kinds", "checks", "kernel_dimension",
                  "unobservable_directions", "unobservable_directions_explained",
                  "unobservable_directions_complete", "analysis"}


def test_json_per_variable_keys(tmp_path):
    d = run_json(tmp_path, "unicycle", "--order", "3", "--identify", "v_xta",
                 "--check", "x_r**2 + y_r**2", "--check", "v_yta")
    assert STRUCTURE_KEYS <= set(d)
    assert d["observable"] == {"x_r": True, "y_r": True, "psi": True, "v_xta": True}
    assert d["variable_kinds"]["v_xta"] == "parameter"
    assert d["checks"] == {"x_r**2 + y_r**2": True, "v_yta": True}
    assert d["order_choice"] == {"auto": False, "order": 3, "ranks": [2, 3, 4, 4],
                                 "stopping": "order 3 given"}
    assert d["states"] == ["x_r", "y_r", "psi", "v_xta"]


def test_json_numeric_method_has_no_matrix(tmp_path):
    d = run_json(tmp_path, "unicycle", "--order", "2", "--method", "numeric")
    assert d["method"] == "numeric" and d["observability_matrix"] is None
    assert d["generic_rank"] == 3 and d["rank_loss_conditions"] == []


@pytest.mark.parametrize("fmt, marker", [("text", "per-variable verdicts"),
                                         ("markdown", "| `x_r` | state | observable |"),
                                         ("latex", r"\begin{tabular}{ll}")])
def test_formats_show_the_verdict_table(capsys, fmt, marker):
    assert main(["derive", "unicycle", "--format", fmt]) == 0
    assert marker in capsys.readouterr().out


@pytest.mark.parametrize("limit", [0, 40, 300, 6000, 10**6])
def test_printable_decides_as_printing_everything(limit):
    from obsanalysis.symbolic import formats as fmt

    for name, order in (("unicycle", 3), ("relative", 2)):
        d = derive(load_model(name), order=order)
        for Mx in (d.O, d.position_block):
            assert fmt._printable(Mx, limit) == (sum(len(str(e)) for e in Mx) <= limit)
            assert all(fmt._printed_lower_bound(e) <= len(str(e)) for e in Mx)
