"""The line between the library and the command line.

The library names its parameters (``jobs must be at least 1``) and never ends the process;
the command line alone spells them as flags (``--jobs``, one table:
``obsanalysis.commands.options.FLAGS``), and its commands reach the library through
``obsanalysis.api``, one front door. ``oa.report`` is that door for ``obsanalysis report``.
"""

from __future__ import annotations

import ast
import re
import sys
from pathlib import Path

import pytest

import obsanalysis as oa
from obsanalysis.cli import build_parser, main
from obsanalysis.commands.options import FLAGS, flag_message
from obsanalysis.diskcache import imports_of
from obsanalysis.errors import BudgetExceeded, InputError

sys.path.insert(0, str(Path(__file__).parent))

from report_fixture import make_sweeps  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent
PACKAGE = ROOT / "obsanalysis"
CLI = {PACKAGE / "cli.py", *(PACKAGE / "commands").glob("*.py")}
FLAG = re.compile(r"(?<![\w-])--[a-z][a-z-]*")


# -- errors name parameters; the command line names flags -----------------------------------

def test_a_library_error_names_the_parameter_and_the_cli_the_flag(tmp_path, capsys):
    out = tmp_path / "study"
    with pytest.raises(InputError, match=r"^jobs must be at least 1, not 0$") as e:
        oa.run_study("I", out, jobs=0)
    assert e.value.param == "jobs" and "--jobs" not in str(e.value)
    assert main(["study", "--tables", "I", "--jobs", "0", "--out", str(out)]) == 2
    assert capsys.readouterr().err == "error: --jobs must be at least 1, not 0\n"
    assert not out.exists()


def test_a_hint_names_its_parameter_too(tmp_path, capsys):
    with pytest.raises(InputError) as e:
        oa.run_study("I", tmp_path / "s", jobs=100_000)
    assert e.value.params == ("jobs", "scheduler")
    assert "(use scheduler for a cluster)" in str(e.value)
    assert main(["study", "--tables", "I", "--jobs", "100000", "--out",
                 str(tmp_path / "s")]) == 2
    assert "--jobs must be at most 256 local processes, not 100000 (use --scheduler for a " \
           "cluster)" in capsys.readouterr().err


@pytest.mark.parametrize("kw, api, flags", [
    ({"method": "numeric", "when": "u2=0"},
     "when needs the symbolic method (rank-loss conditions), not method='numeric'",
     ["--method", "numeric", "--when", "u2=0"]),
    ({"max_order": 5000}, "max_order must be an integer between 0 and 1000",
     ["--max-order", "5000"]),
    ({"max_order": 5}, "max_order bounds order='auto' only, not a fixed order (3)",
     ["--max-order", "5"]),
    ({"at": "x_r"}, "at: 'x_r' is not of the form name=value", ["--at", "x_r"]),
    ({"identify": "bogus"}, "identify: unknown parameter(s) bogus", ["--identify", "bogus"]),
])
def test_derive_errors_name_parameters_and_the_cli_flags(kw, api, flags, capsys):
    with pytest.raises(InputError) as e:
        oa.derive("unicycle", **kw)
    assert str(e.value).startswith(api) and not FLAG.search(str(e.value))
    assert main(["derive", "unicycle", *flags]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: --") and err.count("\n") == 1
    assert flag_message(e.value) in err
    for name in e.value.params:
        assert FLAGS[name] in err


def test_order_auto_names_three_parameters(capsys):
    with pytest.raises(InputError) as e:
        oa.derive("unicycle", order="auto", max_order=0)
    assert e.value.params == ("order", "max_order", "order")
    assert str(e.value).startswith("order='auto': the rank is still growing at order 0")
    assert str(e.value).endswith("give a larger max_order or a fixed order")
    assert main(["derive", "unicycle", "--order", "auto", "--max-order", "0"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: --order auto: the rank is still growing at order 0")
    assert err.endswith("give a larger --max-order or a fixed --order\n")


def test_flag_message_rewrites_each_named_parameter_once_in_order():
    def msg(text, param):
        return flag_message(InputError(text, param=param))

    assert msg("at: x=1e13 out of range (|value| at most 1e12)", "at") == \
        "--at: x=1e13 out of range (|value| at most 1e12)"
    assert msg("noises: -0.1 is outside [1e-09, inf]", "noises") == \
        "--noise: -0.1 is outside [1e-09, inf]"
    assert msg("when needs the symbolic method, not method='numeric'",
               ("when", "method")) == "--when needs the symbolic method, not --method numeric"
    assert msg("checks 'q*x_r': unknown name 'q'", "checks") == \
        "--check 'q*x_r': unknown name 'q'"
    assert msg("settings or config_path, not both", ("settings", "config_path")) == \
        "settings or --config, not both"
    assert msg("jobs must be at least 1", None) == "jobs must be at least 1"
    assert msg("max_jobs is not jobs", "jobs") == "max_jobs is not --jobs"  # whole words
    assert flag_message(ValueError("plain")) == "plain"
    assert flag_message(BudgetExceeded("gave up after 1 s (timeout 1 s)", param="timeout")) \
        == "gave up after 1 s (--timeout 1 s)"


def test_every_flag_of_the_table_is_a_flag_of_the_parser():
    parser = build_parser()
    sub = next(a for a in parser._actions if a.dest == "command")
    options = {o for p in sub.choices.values() for a in p._actions for o in a.option_strings}
    assert set(FLAGS.values()) <= options, sorted(set(FLAGS.values()) - options)


def _library_sources():
    return sorted(p for p in PACKAGE.rglob("*.py") if p not in CLI)


def _error_texts(path: Path):
    """``line: text`` of the string parts of every ``raise X(...)`` in ``path``."""
    tree = ast.parse(path.read_text(encoding="utf-8"))
    for node in ast.walk(tree):
        if isinstance(node, ast.Raise) and isinstance(node.exc, ast.Call):
            for arg in node.exc.args:
                for c in ast.walk(arg):
                    if isinstance(c, ast.Constant) and isinstance(c.value, str):
                        yield f"{node.lineno}: {c.value}"


def test_no_library_error_spells_a_flag():
    found = [f"{p.relative_to(ROOT)}:{t}" for p in _library_sources()
             for t in _error_texts(p) if FLAG.search(t)]
    assert not found, "library errors that spell flags:\n" + "\n".join(found)


def test_only_the_command_line_ends_the_process():
    """No library module ends the caller's process (derive's watchdog is the command
    line's); the executor's pool workers end themselves when orphaned, which is theirs,
    and the compiler's guard is a script of its own process (never imported)."""
    workers = {PACKAGE / "study" / "executor.py", PACKAGE / "nmpc" / "ccguard.py"}
    bad = []
    for p in _library_sources():
        if p in workers:
            continue
        src = p.read_text(encoding="utf-8")
        if re.search(r"\bos\._exit\(|\bsys\.exit\(", src):
            bad.append(str(p.relative_to(ROOT)))
    assert not bad, bad
    assert "os._exit(3)" in (PACKAGE / "commands" / "derive.py").read_text(encoding="utf-8")


def test_commands_go_through_the_api():
    runners = ("obsanalysis.study.pipeline", "obsanalysis.runtime.closed_loop",
               "obsanalysis.symbolic.derivation.derive")
    for p in sorted((PACKAGE / "commands").glob("*.py")):
        src = p.read_text(encoding="utf-8")
        got = imports_of(p)
        assert not [m for m in got if m.startswith(runners[:2])], p.name
        assert "import derive\n" not in src.replace("from ..api import derive\n", ""), p.name
    for verb in ("derive", "simulate", "study", "sweep", "report"):
        assert "obsanalysis.api" in imports_of(PACKAGE / "commands" / f"{verb}.py"), verb


def test_one_writability_probe():
    hits = [str(p.relative_to(ROOT)) for p in PACKAGE.rglob("*.py")
            if "mkstemp(dir=" in p.read_text(encoding="utf-8")
            and "obsanalysis-probe" in p.read_text(encoding="utf-8")]
    assert hits == ["obsanalysis/results.py"], hits
    src = (PACKAGE / "results.py").read_text(encoding="utf-8")
    assert src.count("obsanalysis-probe") == 1


def test_derive_out_and_emit_are_probed_by_the_results_module(tmp_path, capsys):
    f = tmp_path / "afile"
    f.write_text("x")
    assert main(["derive", "unicycle", "--emit", str(f)]) == 2
    assert "error: --emit directory" in capsys.readouterr().err
    assert main(["derive", "unicycle", "--out", str(tmp_path)]) == 2
    assert f"error: --out: {tmp_path} is a directory" in capsys.readouterr().err
    assert main(["derive", "unicycle", "--out", ""]) == 2
    assert "error: --out must not be empty" in capsys.readouterr().err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["afile"]


# -- oa.report --------------------------------------------------------------------------------

def test_report_with_typed_arguments(tmp_path, monkeypatch):
    import obsanalysis.symbolic.latex as latex

    monkeypatch.setattr(latex, "derivations_for", lambda models, cache: {})
    sweeps = make_sweeps(tmp_path / "sweeps", (("unicycle", "static"),), seeds=2)
    rep = oa.report("none", tmp_path / "rep", formats=("html",), sweeps=sweeps, jobs=1)
    assert isinstance(rep, oa.ReportResult) and rep.pdf is None
    assert rep.html == tmp_path / "rep" / "report.html" and rep.html.is_file()
    html = rep.html.read_text(encoding="utf-8")
    assert 'id="fronts"' in html and 'id="divergence"' in html
    assert not (tmp_path / "rep" / "study").exists()  # no study: the sweeps alone
    rep.html.unlink()  # the same directory again: its figure cache spares the drawing
    again = oa.report(out_dir=tmp_path / "rep", formats="html", sweeps=",".join(map(str, sweeps)),
                      jobs=1)  # the command line's strings work too; tables default to none
    assert again.html == rep.html and again.html.is_file()
    assert 'id="fronts"' in again.html.read_text(encoding="utf-8")


def test_report_refuses_bad_typed_arguments_before_anything(tmp_path):
    out = tmp_path / "rep"
    with pytest.raises(InputError, match=r"^tables='none' leaves nothing to report") as e:
        oa.report("none", out)
    assert e.value.params == ("tables", "sweeps")
    assert flag_message(e.value).startswith("--tables none leaves nothing to report: give "
                                            "--sweeps")
    for kw, param in (({"formats": ("html", "docx")}, "formats"), ({"jobs": 0}, "jobs"),
                      ({"seeds": 0}, "seeds"), ({"fronts": True, "alphas": "0:2:3"}, "alphas"),
                      ({"fronts": True, "weights": "speed=1"}, "weights"),
                      ({"sweeps": [tmp_path / "nowhere"]}, "sweeps")):
        with pytest.raises(InputError) as e:
            oa.report("I", out, **kw)
        assert e.value.param == param or e.value.params[0] == param, kw
    assert not out.exists()


def test_oa_report_is_callable_though_the_subpackage_has_its_name(tmp_path):
    """The root names the subpackage ``obsanalysis.report`` and the API's ``report`` alike:
    once the subpackage is imported (any render does) the name is bound to it, which
    answers the call as the API does; its modules import as ever."""
    import obsanalysis.report.render as R
    from obsanalysis.report import render

    assert "report" in oa.__all__ and "report" in oa.api.__all__
    assert callable(oa.report) and oa.report.render is R is render
    with pytest.raises(InputError, match="^tables='none' leaves nothing to report"):
        oa.report("none", tmp_path / "rep")
    code = ("import obsanalysis as oa, sys; f = oa.report; "
            "print(callable(f), 'obsanalysis.api' in sys.modules)")
    import subprocess

    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         cwd=ROOT, timeout=120)
    assert out.stdout.split() == ["True", "False"], out.stderr[-2000:]
