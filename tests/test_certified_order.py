"""``--order auto`` certifies its order with time-varying and unknown inputs too.

One order without growth is final in every case (module docstring of
``obsanalysis.symbolic.identifiability``): for time-varying known inputs because the input
derivatives are free symbols of the coefficient field; for unknown inputs because the
increments of the observable dimension are nonincreasing (Di Benedetto, Grizzle & Moog
1989). The tests check the statement and that nothing changes at higher orders.
"""

from __future__ import annotations

from pathlib import Path

import mpmath
import numpy as np
import pytest

from obsanalysis.models import load_model
from obsanalysis.symbolic import identifiability as I
from obsanalysis.symbolic import taylor as T
from obsanalysis.symbolic.derivation import derive

ROOT = Path(__file__).resolve().parents[1]
CASES = [("examples/unknown_current.toml", None, False),
         ("examples/unknown_disturbance.toml", "all", False),
         ("tests/models_published/range_current.toml", None, False),
         # 9 s: the slow tier's; unicycle below is the same case (all identified, inputs
         # varying) in 1 s
         pytest.param("tests/models_published/llw1987.toml", "all", True,
                      marks=pytest.mark.slow),
         ("examples/unicycle.toml", "all", True)]


def _measures(path, identify, varying, K):
    m = load_model(str(ROOT / path))
    aug = I.augment(m, identify, K)
    src = I.NumericSource(aug, varying, I.Budget(None))
    with mpmath.workdps(T.DPS):
        ev = I._evaluate_points(src, aug, T.ModP(), K, [], 0, 2)
        return [I._measure(ev, aug, len(aug.variables), True, k) for k in range(K + 1)]


@pytest.mark.parametrize("path, identify, varying", CASES)
def test_the_order_is_certified_and_later_orders_add_nothing(path, identify, varying):
    d = derive(load_model(str(ROOT / path)), order="auto", identify=identify,
               input_derivatives=varying)
    st = d.structure
    assert st.stopping.startswith("rank full") or "certified" in st.stopping or \
        "exact criterion" in st.stopping, st.stopping
    assert "heuristic" not in st.stopping
    seq = _measures(path, identify, varying, st.order + 6)
    assert seq[st.order:] == [seq[st.order]] * 7, seq
    # the property behind the certificate: increments never grow
    inc = np.diff(seq)
    assert all(a >= b for a, b in zip(inc, inc[1:])), seq


def test_the_output_says_certified_for_time_varying_inputs(tmp_path):
    from obsanalysis.cli import main

    f = tmp_path / "m.toml"
    f.write_text('name = "m"\nstates = ["x1", "x2"]\ninputs = ["u"]\n[dynamics]\n'
                 'x1 = "u*x2"\nx2 = "-x2"\n[outputs]\ny = "x1"\n')
    import contextlib
    import io

    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        assert main(["derive", str(f), "--order", "auto", "--input-derivatives"]) == 0
    assert "rank full at order 1" in buf.getvalue() or "certified" in buf.getvalue()
