"""Identities of the closed-form metrics: (12) = (16) = sigma_min/sigma_max, and eq. (15)."""

import mpmath
import pytest
import sympy as sp

from obsanalysis.errors import ModelError
from obsanalysis.models import load_model
from obsanalysis.symbolic import metrics as M
from obsanalysis.symbolic.lie import lie_derivatives

ALL_PROVED = {"eq15": True, "eq12_eq16": True, "cartesian_eq16": True, "eq16_svd": True}


def test_symbolic_proofs_all_succeed():
    assert M.prove_identities() == ALL_PROVED


def test_proofs_are_kept_in_the_user_cache_and_a_damaged_entry_is_recomputed(
        tmp_path, monkeypatch):
    monkeypatch.setenv("OBSANALYSIS_CACHE", str(tmp_path))
    calls = []
    real = M.prove_identities
    monkeypatch.setattr(M, "prove_identities", lambda: calls.append(1) or real())
    M.symbolic_proofs.cache_clear()
    try:
        assert M.symbolic_proofs() == ALL_PROVED and len(calls) == 1
        M.symbolic_proofs.cache_clear()
        assert M.symbolic_proofs() == ALL_PROVED and len(calls) == 1   # from the disk
        (entry,) = (tmp_path / "proofs" / "identities").glob("*.json")
        head, body = entry.read_text().split("\n", 1)
        for damaged in (head + "\n" + body.replace("true", "false", 1),   # edited
                        body[:5], "",                                        # cut short
                        ):
            entry.write_text(damaged)
            M.symbolic_proofs.cache_clear()
            assert M.symbolic_proofs() == ALL_PROVED
        from obsanalysis.diskcache import DiskCache

        DiskCache(tmp_path / "proofs").put_json("identities", entry.stem, {"eq15": "yes"})
        M.symbolic_proofs.cache_clear()
        assert M.symbolic_proofs() == ALL_PROVED   # intact but not a verdict for each
        assert len(calls) == 5
    finally:
        M.symbolic_proofs.cache_clear()


def test_generic_identities_hold_symbolically_and_numerically():
    rep = M.verify_identities(n_points=200, seed=3)
    assert rep.holds
    assert [c.name for c in rep.checks] == ["eq12_eq16", "eq16_svd", "cartesian_eq16", "eq15"]
    for c in rep.checks:
        assert c.method == "symbolic" and c.points == 200
        assert c.max_discrepancy < 1e-40


@pytest.mark.parametrize("name", ["unicycle", "relative"])
def test_identities_on_catalogue_position_blocks(name):
    m = load_model(name)
    rep = M.verify_identities(M.position_block(m), n_points=100, seed=1)
    assert rep.holds
    assert set(rep.as_dict()) == {"eq12_eq16", "eq16_svd", "cartesian_eq16", "eq15"}


def test_identities_on_fish_eq21():
    fish = pytest.importorskip("obsanalysis.models.fish")
    rep = M.verify_identities(M.position_block(fish.fish()), n_points=50, seed=2)
    assert rep.holds


def test_a_wrong_formula_is_caught(tmp_path, monkeypatch):
    def wrong_eq12(Op):  # cos(theta) instead of cos(2 theta)
        x, y, vx, vy = M._entries(Op)
        g = sp.sqrt(x**2 + y**2) / sp.sqrt(vx**2 + vy**2)
        th = M.theta(Op)
        return 2 * g * sp.Abs(sp.sin(th)) / (g**2 + 1 + sp.sqrt(g**4 + 2 * g**2 * sp.cos(th) + 1))

    monkeypatch.setattr(M, "inv_cond_eq12", wrong_eq12)
    monkeypatch.setenv("OBSANALYSIS_CACHE", str(tmp_path))   # no proof of the right one
    M.symbolic_proofs.cache_clear()
    try:
        rep = M.verify_identities(n_points=30)
        check = {c.name: c for c in rep.checks}["eq12_eq16"]
        assert not rep.holds and not check.holds
        assert check.method == "numeric" and check.max_discrepancy > 1e-3
    finally:
        M.symbolic_proofs.cache_clear()


def test_sign_convention_of_eq15():
    # X = (1, 0), V = (0, 1): theta = +pi/2 from X to V, det = +1
    Op = sp.Matrix([[1, 0], [0, 1]])
    assert M.det_Op(Op) == 1
    assert M.theta(Op) == sp.pi / 2
    assert M.det_eq15(Op) == 1


def test_inv_cond_matches_svd_at_a_point():
    Op = sp.Matrix([[sp.Rational(3), sp.Rational(1)], [sp.Rational(-1, 2), sp.Rational(2)]])
    with mpmath.workdps(50):
        s = mpmath.svd_r(mpmath.matrix([[3, 1], [-0.5, 2]]), compute_uv=False)
        ratio = min(s) / max(s)
        assert abs(sp.N(M.inv_cond(Op), 50) - sp.Float(str(ratio), 50)) < 1e-45


def test_position_block_from_lie_equals_position_block():
    m = load_model("unicycle")
    assert M.position_block_from_lie(m, lie_derivatives(m, 3)) == M.position_block(m)


def test_bad_shapes_are_refused():
    with pytest.raises(ModelError, match="O_p must be 2 x 2, not 3 x 2"):
        M.verify_identities(sp.zeros(3, 2))
    with pytest.raises(ModelError, match="declares no position states"):
        from obsanalysis.model import Model

        x = sp.Symbol("x")
        m = Model(name="scalar", states=(x,), inputs=(), parameters={}, f=sp.Matrix([-x]),
                  h=sp.Matrix([x]), output_names=("y",))
        M.position_block_from_lie(m, lie_derivatives(m, 1))


def test_displayed_forms_with_fixed_parameters_are_what_is_checked():
    """derive checks the C^-1 and det it displays (parameters symbolic, their values fixed):
    the right ones hold, a wrong displayed C^-1 (the radical Gamma dropped from (16)) fails."""
    m = load_model("unicycle")
    Op = M.position_block(m)
    fixed = {p: sp.Rational(3, 10) for p in m.parameters}   # a moving target
    assert Op.free_symbols & set(fixed)
    good = M.metric_set(Op)
    rep = M.verify_identities(Op, n_points=30, fixed=fixed, forms=(good["inv_cond"],
                                                                   good["det"]))
    assert rep.holds and rep.checks[0].points == 30
    x, y, vx, vy = M._entries(Op)
    wrong = 2 * sp.Abs(good["det"]) / (x**2 + y**2 + vx**2 + vy**2)
    rep = M.verify_identities(Op, n_points=30, fixed=fixed, forms=(wrong, good["det"]))
    by = {c.name: c for c in rep.checks}
    assert not by["cartesian_eq16"].holds and by["eq12_eq16"].holds
    # and substituting the parameters first agrees
    sub = M.verify_identities(Op.xreplace(fixed), n_points=30)
    assert [c.max_discrepancy < 1e-40 for c in sub.checks] == [True] * 4
