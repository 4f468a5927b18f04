"""The notebooks run top to bottom (their cells assert what they show: the paper's
results, and a user's own model through the API)."""

import importlib.util
from pathlib import Path

import pytest

nbformat = pytest.importorskip("nbformat")
nbclient = pytest.importorskip("nbclient")

NOTEBOOKS = Path(__file__).resolve().parent.parent / "notebooks"


def _has_fish() -> bool:
    try:
        return importlib.util.find_spec("obsanalysis.models.fish") is not None
    except ModuleNotFoundError:
        return False


# one notebook in the fast tier (a user's own model, start to end), the others in the slow
# one (each starts a kernel: 3-7 s)
@pytest.mark.parametrize("name", [pytest.param("unicycle_derivation", marks=pytest.mark.slow),
                                  pytest.param("fish_derivation", marks=pytest.mark.slow),
                                  pytest.param("metric_identities", marks=pytest.mark.slow),
                                  "your_own_model"])
def test_notebook_runs(name):
    if name == "fish_derivation" and not _has_fish():
        pytest.skip("obsanalysis.models.fish is not available")
    path = NOTEBOOKS / f"{name}.ipynb"
    nb = nbformat.read(path, as_version=4)
    client = nbclient.NotebookClient(nb, kernel_name="python3", timeout=300,
                                     resources={"metadata": {"path": str(NOTEBOOKS)}})
    client.execute()
    errors = [o for c in nb.cells if c.cell_type == "code" for o in c.get("outputs", [])
              if o.get("output_type") == "error"]
    assert not errors
    if name == "your_own_model":  # it shows the run's and the sweep's figures and a table
        shown = [o for c in nb.cells if c.cell_type == "code" for o in c.get("outputs", [])
                 if o.get("output_type") in ("display_data", "execute_result")]
        assert sum("image/png" in o.get("data", {}) for o in shown) >= 2
        assert any("alpha" in str(o.get("data", {}).get("text/plain", "")) for o in shown)
