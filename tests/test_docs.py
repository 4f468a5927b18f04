"""The documentation stays in step with the package.

* every module of the package (but the private ``_version``, ``_aliases`` and
  ``__main__``) has an ``automodule`` entry in the API reference (``docs/api/``), so a new
  module cannot be left out of it;
* the README's set-up block is what ``.ci/run`` runs, and it stays short;
* no document points to an issue tracker the repository does not contain;
* the API reference builds with warnings as errors (slow tier; ``.ci/run`` builds it
  before the tests), when Sphinx is installed (the ``docs`` extra).
"""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
PACKAGE = ROOT / "obsanalysis"
API = ROOT / "docs" / "api"
PRIVATE = {"obsanalysis._version", "obsanalysis._aliases", "obsanalysis.__main__"}


def _modules() -> set[str]:
    out = set()
    for p in PACKAGE.rglob("*.py"):
        parts = list(p.relative_to(ROOT).with_suffix("").parts)
        if parts[-1] == "__init__":
            parts = parts[:-1]
        out.add(".".join(parts))
    return out - PRIVATE


def _documented() -> set[str]:
    return {m for page in API.glob("*.rst")
            for m in re.findall(r"^\.\. automodule:: (\S+)$", page.read_text(encoding="utf-8"),
                                re.M)}


def test_every_module_is_in_the_api_reference():
    missing = sorted(_modules() - _documented())
    assert not missing, f"add these to a page of docs/api/: {missing}"


def test_the_api_reference_names_no_module_that_is_gone():
    gone = sorted(_documented() - _modules())
    assert not gone, f"docs/api/ documents modules that do not exist: {gone}"


def test_the_readme_set_up_is_what_ci_runs():
    readme = (ROOT / "README.md").read_text(encoding="utf-8")
    ci = (ROOT / ".ci" / "run").read_text(encoding="utf-8")
    block = readme.split("## Set-up", 1)[1].split("```bash", 1)[1].split("```", 1)[0]
    commands = [line.split("#")[0].strip() for line in block.strip().splitlines()]
    assert commands[0].startswith('python -m pip install -e ".[test]" && obsanalysis report')
    assert commands[1] == "python -m pytest"
    assert re.search(r"^python -m pytest$", ci, re.M)
    assert len(readme.splitlines()) <= 320


TRACKER = re.compile(r"issue ?#?[0-9]+", re.I)


def test_no_reference_to_an_issue_tracker():
    files = [ROOT / "README.md", *ROOT.glob("*.md"), *(ROOT / "docs").rglob("*.md"),
             *(ROOT / "docs").rglob("*.rst"), *(ROOT / "benchmarks").glob("*.md"),
             *(ROOT / "examples").glob("*.md"), *PACKAGE.rglob("*.py"),
             *(ROOT / "benchmarks").glob("*.py"), *(ROOT / "tests").glob("*.py"),
             *(ROOT / "templates").glob("*")]
    hits = [f"{p.relative_to(ROOT)}:{i}" for p in sorted(set(files)) if p.is_file()
            for i, line in enumerate(p.read_text(encoding="utf-8").splitlines(), 1)
            if TRACKER.search(line)]
    assert not hits, hits


@pytest.mark.slow
def test_the_api_reference_builds_without_warnings(tmp_path):
    pytest.importorskip("sphinx")
    proc = subprocess.run([sys.executable, "-m", "sphinx", "-W", "--keep-going", "-q",
                           "-b", "html", str(API), str(tmp_path / "html")],
                          capture_output=True, text=True, cwd=ROOT, timeout=600)
    assert proc.returncode == 0, proc.stderr[-4000:]
    assert (tmp_path / "html" / "api.html").is_file()
