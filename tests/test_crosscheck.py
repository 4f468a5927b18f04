"""The peer in the loop: symident on every published and example model (``--crosscheck``).

CI installs the ``crosscheck`` extra; without symident these tests skip. Each model runs with
``--order auto`` (a fixed order may legitimately stop below the rank the peer certifies),
parameters known and inputs held constant; and, for the models with parameters, with every
parameter identified, and with time-varying inputs where the model has inputs.
"""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from obsanalysis.cli import main
from obsanalysis.models import load_model
from obsanalysis.symbolic import peer
from obsanalysis.symbolic.derivation import derive

ROOT = Path(__file__).resolve().parents[1]
MODELS = sorted([*ROOT.glob("tests/models_published/*.toml"), *ROOT.glob("examples/*.toml")])

pytestmark = pytest.mark.skipif(not peer.available(), reason=peer.INSTALL_HINT)


# The variants that take 2-15 s each (both derivations: ours and the peer's): the slow
# tier's. Every model keeps a cheaper variant in the fast tier, and so does every kind of
# variant (parameters identified, inputs varying).
SLOW_VARIANTS = {
    "models_published/three_compartment-identify-all",
    "models_published/llw1987-identify-all",
    "models_published/two_compartment-identify-all",
    "examples/unknown_current-input-derivatives",
    "examples/beacon_bearing_auv-identify-all",
    "examples/unknown_disturbance-identify-all",
    "examples/vehicle_3d_depth-identify-all",
    "examples/survey_auv_two_transponders-identify-all",
    "examples/vessel-input-derivatives",
    # 1-2 s each, with a cheaper variant of the same model, and of the same kind, in the
    # fast tier (which is to stay under 150 s)
    "examples/range_only_unicycle-input-derivatives",
    "models_published/range_only_unicycle-input-derivatives",
    "models_published/sir-identify-all",
    "models_published/lotka_volterra-identify-all",
    "models_published/goodwin",
    "models_published/range_current",
}


def _variants():
    def param(*values, id):
        return pytest.param(*values, id=id,
                            marks=[pytest.mark.slow] if id in SLOW_VARIANTS else [])

    for path in MODELS:
        m = load_model(str(path))
        name = f"{path.parent.name}/{path.stem}"
        yield param(path, None, False, id=name)
        if m.parameters:
            yield param(path, "all", False, id=f"{name}-identify-all")
        known = [u for u in m.inputs if u.name not in getattr(m, "unknown_inputs", ())]
        if known:
            yield param(path, None, True, id=f"{name}-input-derivatives")


def test_every_slow_variant_exists():
    assert SLOW_VARIANTS <= {p.id for p in _variants()}


@pytest.mark.parametrize("path, identify, varying", list(_variants()))
def test_the_peer_agrees(path, identify, varying):
    d = derive(load_model(str(path)), order="auto", identify=identify,
               input_derivatives=varying, timeout=300)
    cmp = peer.crosscheck(d)
    if cmp.peer.error is not None and "anything else is not rational" in cmp.peer.error:
        # the peer's engine takes rational systems only (fractional powers of arguments
        # it cannot prove positive are refused): nothing to compare, not a disagreement
        pytest.skip(f"symident cannot express this system: {cmp.peer.error[:80]}")
    assert cmp.peer.error is None, cmp.peer.error
    assert cmp.agree is True, peer.render(cmp)
    assert not cmp.inconclusive, peer.render(cmp)


def test_the_cli_prints_both_answers_side_by_side(capsys):
    code = main(["derive", str(ROOT / "examples/range_only_unicycle.toml"), "--crosscheck"])
    out = capsys.readouterr().out
    assert code == 0
    assert "cross-check with symident" in out
    for item in ("generic rank", "x_r", "y_r", "psi", "directions (1 / 1)", "verdict: agree"):
        assert item in out


def test_the_json_carries_the_comparison(capsys):
    code = main(["derive", str(ROOT / "tests/models_published/goodwin.toml"), "--crosscheck",
                 "--format", "json"])
    data = json.loads(capsys.readouterr().out)
    assert code == 0
    assert data["crosscheck"]["agree"] is True
    assert {r["item"] for r in data["crosscheck"]["rows"]} >= {"generic rank"}


def test_a_disagreement_exits_nonzero(tmp_path, capsys):
    """A fixed order too low for the rank: our truncated answer differs from the peer's
    certified one, and the command says so with exit code 4."""
    f = tmp_path / "chain.toml"
    f.write_text('name = "chain"\nstates = ["a", "b", "c"]\n[dynamics]\na = "b"\nb = "c"\n'
                 'c = "-a"\n[outputs]\ny = "a"\n')
    code = main(["derive", str(f), "--order", "1", "--crosscheck"])
    out = capsys.readouterr().out
    assert code == 4
    assert "DISAGREE" in out and "generic rank" in out


def test_names_reach_the_peer_neutralised():
    """Model names the peer's own parser would read otherwise (I, E, S: SymPy's imaginary
    unit, Euler's number, a singleton registry) are handed over as v0, v1, ..."""
    import sympy as sp

    from obsanalysis.model import Model

    I, S, E = sp.symbols("I S E", real=True)
    m = Model(name="names", states=(I, S), inputs=(), parameters={E: 2},
              f=sp.Matrix([-E * I * S, E * I * S - S]), h=sp.Matrix([I]), output_names=("y",))
    pm = peer.peer_model(m, identified=(E,))
    assert set(pm.odes) == {"v0", "v1"}
    assert "I" not in " ".join(pm.odes.values())
    d = derive(m, order="auto", identify="all")
    assert peer.crosscheck(d).agree is True
