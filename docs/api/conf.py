"""Sphinx configuration of the API reference (built from the docstrings).

Build: ``python -m sphinx -W --keep-going -b html docs/api OUT`` from the repository root
(``.ci/run`` does, warnings as errors). Needs the ``docs`` extra:
``python -m pip install -e ".[docs]"``.
"""

import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT))  # document this checkout, not an installed copy

from obsanalysis import __version__  # noqa: E402

project = "obsanalysis"
author = "the obsanalysis authors"
copyright = "2026, the obsanalysis authors"
release = __version__
version = ".".join(__version__.split(".")[:2])

extensions = ["sphinx.ext.autodoc", "sphinx.ext.napoleon", "sphinx.ext.viewcode"]

napoleon_google_docstring = False
napoleon_numpy_docstring = True
napoleon_use_rtype = False

autodoc_default_options = {"members": True, "member-order": "bysource"}
autodoc_typehints = "description"
autodoc_typehints_format = "short"
autodoc_class_signature = "separated"
autodoc_preserve_defaults = True
add_module_names = False

default_role = "code"  # `x` in a docstring is inline code, as ``x`` is
exclude_patterns = ["_build"]
html_theme = "alabaster"
html_theme_options = {"description": "observability-aware NMPC and EKF, range-only tracking",
                      "fixed_sidebar": True}
html_static_path = []
