"""The report's readable form of C^-1 (obsanalysis.symbolic.latex): eq. (16) over the rows
X_r, V_r of O_p, whose pieces must give back the closed form the NMPC optimises."""

from pathlib import Path

import numpy as np
import pytest
import sympy as sp

from obsanalysis.models import load_model
from obsanalysis.symbolic.latex import _inv_cond_parts
from obsanalysis.symbolic.metrics import inv_cond, position_block

EXAMPLES = Path(__file__).resolve().parent.parent / "examples"


@pytest.mark.parametrize("name", ["unicycle", str(EXAMPLES / "vessel.toml"),
                                  str(EXAMPLES / "vehicle_3d_depth.toml")])
def test_eq16_over_the_parts_is_the_closed_form(name):
    m = load_model(name)
    Op = position_block(m)
    parts = _inv_cond_parts(Op, lambda e: e)
    X2, V2, XV = parts["X2"], parts["V2"], parts["XV"]
    det = Op[0, 0] * Op[1, 1] - Op[0, 1] * Op[1, 0]
    eq16 = 2 * sp.Abs(det) / (X2 + V2 + sp.sqrt((X2 - V2) ** 2 + 4 * XV ** 2))
    closed = inv_cond(Op)
    syms = sorted(closed.free_symbols | eq16.free_symbols, key=str)
    rng = np.random.default_rng(0)
    for _ in range(5):
        at = {s: sp.Float(rng.uniform(0.3, 2.0)) for s in syms}
        assert float(eq16.xreplace(at)) == pytest.approx(float(closed.xreplace(at)), rel=1e-10)


def test_parts_of_a_range_output_fold_to_short_forms():
    """x_r / sqrt(x_r^2 + y_r^2) rows: ||X_r||^2 is 1, and nothing is left unfolded."""
    Op = position_block(load_model(str(EXAMPLES / "auv_dvl.toml")))
    parts = _inv_cond_parts(Op, lambda e: e)
    assert parts["X2"] == 1 and parts["XV"] == 0
    assert sp.count_ops(parts["V2"]) < sp.count_ops(Op.row(1).dot(Op.row(1)))
