"""The house rules that a test can enforce (docs/design.md, "Rules a test checks"):

* the package root is a leaf of the import graph: nothing inside the package imports it,
  and importing a module (``obsanalysis.results``) does not load the API;
* the import graph of the package, counting imports inside functions, has no cycle;
* at most 15 modules at the top of the package; the derive engine lives in ``symbolic/``,
  which imports no CasADi; the runtime (``runtime/``, ``nmpc/``) and ``report/`` import no
  SymPy; ``codegen`` is the only module that imports both;

* the report reads results files and configuration only: ``obsanalysis/report/`` imports
  neither SymPy, CasADi nor the modules that run things (closed loop, study, sweep,
  executor, NMPC, pipeline), checked on its source and on ``sys.modules`` after a
  render;
* no model-name switch outside ``obsanalysis/models/``: no module compares a model name
  with a catalogue name, asks ``startswith``/``endswith`` of one, or keys a table by one;
* the executor (``study/executor.py``) is given its worker: it imports nothing that runs
  (neither ``runtime/`` nor ``nmpc/``, nor CasADi or SymPy).
"""

from __future__ import annotations

import ast
import json
import subprocess
import sys
from pathlib import Path

import pytest

from obsanalysis.diskcache import imports_of as package_imports

ROOT = Path(__file__).resolve().parent.parent
PACKAGE = ROOT / "obsanalysis"
FORBIDDEN = ("sympy", "symengine", "casadi", "obsanalysis.runtime", "obsanalysis.study",
             "obsanalysis.nmpc", "obsanalysis.symbolic", "obsanalysis.codegen",
             "obsanalysis.api")
CATALOGUE = ("unicycle", "fish", "relative")


def _module_name(path: Path) -> str:
    rel = path.relative_to(ROOT).with_suffix("")
    parts = list(rel.parts)
    if parts[-1] == "__init__":
        parts = parts[:-1]
    return ".".join(parts)


def imports_of(path: Path) -> set[str]:
    """Every module ``path`` imports, anywhere in it (function-level imports too),
    relative imports resolved against its package: third-party top-level names and the
    package's own modules."""
    tree = ast.parse(path.read_text(encoding="utf-8"))
    out = {a.name.split(".")[0] for node in ast.walk(tree) if isinstance(node, ast.Import)
           for a in node.names}
    out |= {node.module.split(".")[0] for node in ast.walk(tree)
            if isinstance(node, ast.ImportFrom) and not node.level and node.module}
    return out | package_imports(path)


def graph() -> dict[str, set[str]]:
    return {_module_name(p): package_imports(p) for p in PACKAGE.rglob("*.py")}


def test_the_import_graph_has_no_cycle():
    g = graph()
    state: dict[str, int] = {}

    def visit(m, stack):
        state[m] = 1
        for n in sorted(g.get(m, ())):
            if state.get(n) == 1:
                raise AssertionError("import cycle: " + " -> ".join([*stack, m, n]))
            if not state.get(n):
                visit(n, [*stack, m])
        state[m] = 2

    for m in sorted(g):
        if not state.get(m):
            visit(m, [])


def test_nothing_in_the_package_imports_its_root():
    bad = sorted(m for m, deps in graph().items() if "obsanalysis" in deps)
    assert not bad, f"these import the package root: {bad}"


def test_importing_a_module_does_not_load_the_api():
    code = ("import sys, obsanalysis.results, obsanalysis.settings; "
            "print('obsanalysis.api' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         cwd=ROOT, timeout=120)
    assert out.stdout.strip() == "False", out.stderr[-2000:]


def test_the_top_of_the_package_is_small():
    top = sorted(p.name for p in PACKAGE.glob("*.py"))
    assert len(top) <= 15, top


def _sources(sub: str):
    return sorted((PACKAGE / sub).rglob("*.py"))


@pytest.mark.parametrize("path", _sources("symbolic"), ids=lambda p: p.name)
def test_the_symbolic_engine_imports_no_casadi(path):
    bad = sorted(m for m in imports_of(path) if m == "casadi"
                 or m in ("obsanalysis.codegen", "obsanalysis.nmpc", "obsanalysis.runtime")
                 or m.startswith(("obsanalysis.nmpc.", "obsanalysis.runtime.")))
    assert not bad, f"{path.relative_to(ROOT)} imports {bad}"


@pytest.mark.parametrize("path", [*_sources("runtime"), *_sources("nmpc"), *_sources("report")],
                         ids=lambda p: str(p.relative_to(PACKAGE)))
def test_the_runtime_and_the_report_import_no_sympy(path):
    bad = sorted(m for m in imports_of(path) if m in ("sympy", "symengine")
                 or m.startswith("obsanalysis.symbolic"))
    assert not bad, f"{path.relative_to(ROOT)} imports {bad}"


def test_codegen_is_the_only_bridge():
    both = sorted(_module_name(p) for p in PACKAGE.rglob("*.py")
                  if {"sympy", "casadi"} <= imports_of(p))
    assert both == ["obsanalysis.codegen"], both


def test_the_package_import_resolver_sees_function_level_and_relative_imports():
    got = package_imports(PACKAGE / "api.py")
    assert "obsanalysis.runtime.closed_loop" in got and "obsanalysis.settings" in got
    assert "obsanalysis" not in got


def test_the_executor_is_given_its_worker():
    bad = sorted(m for m in imports_of(PACKAGE / "study" / "executor.py")
                 if m in ("casadi", "sympy", "symengine")
                 or m.startswith(("obsanalysis.runtime", "obsanalysis.nmpc",
                                  "obsanalysis.codegen")))
    assert not bad, f"study/executor.py imports {bad}"


def _forbidden(name: str) -> bool:
    return any(name == f or name.startswith(f + ".") for f in FORBIDDEN)


def test_imports_of_resolves_relative_imports(tmp_path):
    got = imports_of(PACKAGE / "report" / "render.py")
    assert "obsanalysis.results" in got and "obsanalysis.report.load" in got
    assert "jinja2" in got


@pytest.mark.parametrize("path", _sources("report"),
                         ids=lambda p: str(p.relative_to(PACKAGE / "report")))
def test_report_imports_no_solver_and_no_runner(path):
    bad = sorted(m for m in imports_of(path) if _forbidden(m))
    assert not bad, f"{path.relative_to(ROOT)} imports {', '.join(bad)}"


RENDER = r"""
import json, sys
sys.path.insert(0, {tests!r})
from report_fixture import make_study, make_sweeps
from obsanalysis.report.render import render_report
study = make_study({root!r} + "/study", tables=("I", "VII"), k=12, seeds=2, missing=())
sweeps = make_sweeps({root!r} + "/sweeps", (("unicycle", "static"),), seeds=2)
render_report({root!r} + "/study", {root!r} + "/out", formats=("html",), sweeps=sweeps,
              jobs=1, exports=False)
print(json.dumps(sorted(m for m in sys.modules)))
"""


def test_rendering_a_report_loads_no_solver_and_no_runner(tmp_path):
    code = RENDER.format(tests=str(ROOT / "tests"), root=str(tmp_path))
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                          cwd=ROOT, timeout=600)
    assert proc.returncode == 0, proc.stderr[-2000:]
    loaded = json.loads(proc.stdout.strip().splitlines()[-1])
    assert (tmp_path / "out" / "report.html").is_file()
    assert "obsanalysis.report.render" in loaded  # the check looks at the right process
    assert not [m for m in loaded if _forbidden(m)]


def _is_name(node) -> bool:
    return isinstance(node, ast.Constant) and node.value in CATALOGUE


def _names_in(node) -> bool:
    if isinstance(node, (ast.Tuple, ast.List, ast.Set)):
        return any(_is_name(e) for e in node.elts)
    return _is_name(node)


def name_switches(path: Path) -> list[str]:
    """``line: code`` of every model-name switch in ``path``: a comparison (``==``,
    ``!=``, ``in``, ``not in``, ``match``) with a catalogue name, ``startswith`` /
    ``endswith`` of one, or a dict literal keyed by one. Strings elsewhere (messages,
    docstrings, a parameter's default value) are not switches."""
    src = path.read_text(encoding="utf-8")
    out = []
    for node in ast.walk(ast.parse(src)):
        hit = False
        if isinstance(node, ast.Compare):
            hit = any(_names_in(n) for n in (node.left, *node.comparators))
        elif isinstance(node, ast.Call) and isinstance(node.func, ast.Attribute):
            hit = node.func.attr in ("startswith", "endswith") and any(
                _names_in(a) for a in node.args)
        elif isinstance(node, ast.Dict):
            hit = any(k is not None and _is_name(k) for k in node.keys)
        elif isinstance(node, ast.match_case):
            hit = any(_is_name(n.value) for n in ast.walk(node.pattern)
                      if isinstance(n, ast.MatchValue))
        if hit:
            where = node.pattern if isinstance(node, ast.match_case) else node
            out.append(f"{where.lineno}: {ast.get_source_segment(src, where) or ''}"[:120])
    return out


def test_name_switches_finds_what_it_should(tmp_path):
    f = tmp_path / "m.py"
    f.write_text('def g(t, model: str = "unicycle"):\n'
                 '    """Not for the fish."""\n'
                 '    print(f"no {model!r} here")\n'
                 '    a = t.model == "fish"\n'
                 '    b = t.model.startswith("unicycle")\n'
                 '    c = {"fish": 1}\n'
                 '    d = t in ("relative", "x")\n'
                 '    match t:\n'
                 '        case "fish":\n'
                 '            pass\n')
    assert [s.split(":")[0] for s in name_switches(f)] == ["4", "5", "6", "7", "9"]


def test_no_model_name_switch_outside_the_catalogue():
    found = []
    for path in sorted(PACKAGE.rglob("*.py")):
        if (PACKAGE / "models") in path.parents:
            continue
        found += [f"{path.relative_to(ROOT)}:{s}" for s in name_switches(path)]
    assert not found, "model-name switches outside obsanalysis/models/:\n" + "\n".join(found)
