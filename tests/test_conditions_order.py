"""Rank-loss conditions at the order that decides them, not at the first full-rank truncation.

A pendulum measured by its angle, the gravity parameter identified: the rank is full at
order 2, where every maximal minor carries ``sin(theta)``; at order 3 the rank is full at
theta = 0 too (singular values about 9.9, 9.9, 0.1 at omega = 1). ``--order auto`` reports
no condition there and full rank at the point.
"""

from __future__ import annotations

import sympy as sp

from obsanalysis.cli import main
from obsanalysis.models.modelfile import load_toml
from obsanalysis.symbolic.derivation import derive

PENDULUM = """name = "pendulum"
states = ["theta", "omega"]
[parameters]
g = 9.81
[dynamics]
theta = "omega"
omega = "-g*sin(theta)"
[outputs]
y = "theta"
"""


def _pendulum(tmp_path):
    f = tmp_path / "pendulum.toml"
    f.write_text(PENDULUM)
    return f


def test_the_pendulum_has_no_condition_at_theta_zero(tmp_path):
    d = derive(load_toml(_pendulum(tmp_path)), order="auto", identify="all",
               at="theta=0,omega=1,g=9.81")
    theta = sp.Symbol("theta", real=True)
    assert d.structure.order == 2 and d.full_rank
    assert d.order == 3
    assert all(not c.has(theta) for c in d.loss.conditions), d.loss.conditions
    assert d.at.rank.rank == 3
    assert any("decided at order 3" in e and "sin(theta)" in e for e in d.explained)


def test_a_fixed_order_keeps_its_own_conditions(tmp_path):
    d = derive(load_toml(_pendulum(tmp_path)), order=2, identify="all")
    assert [str(c) for c in d.loss.conditions] == ["sin(theta)"]


def test_the_cli_prints_the_deciding_order(tmp_path, capsys):
    assert main(["derive", str(_pendulum(tmp_path)), "--identify", "all",
                 "--at", "theta=0,omega=1,g=9.81"]) == 0
    out = capsys.readouterr().out
    assert "sin(theta) = 0:" not in out
    assert "rank 3 of 3" in out


def test_an_input_condition_is_certified(tmp_path):
    """The unicycle's u1 = 0 (no forward speed) stays, certified: with u1 = 0 the rank of
    the restricted (autonomous) system stops growing below the generic rank."""
    from pathlib import Path

    root = Path(__file__).resolve().parents[1]
    d = derive(load_toml(root / "examples/unicycle.toml"), order="auto")
    assert [str(c) for c in d.loss.conditions] == ["u1"]
    assert any("u1 = 0: certified" in e for e in d.explained)
