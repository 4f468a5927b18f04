"""The planner's information form (obsanalysis.nmpc.information) against closed forms:
its reduction to the paper's metrics, the Schur complement by hand, the prior."""

from __future__ import annotations

import casadi as ca
import numpy as np
import pytest

from obsanalysis.codegen import model_functions
from obsanalysis.models import load_model
from obsanalysis.nmpc import information as inf


def _range_only(mf, model, std):
    x, p = ca.SX.sym("x", mf.nx), ca.SX.sym("p", mf.np)
    h = ca.Function("h", [x, p], [mf.h(x, p)[model.range_output]])
    return inf.information_metrics(mf.f, h, mf.nx, mf.nu, mf.np, [std], model.position,
                                   unknown=model.position)


@pytest.mark.parametrize("sigma", [1.0, 0.1, 0.03])
def test_information_reduces_to_the_paper_for_one_half_squared_range(sigma):
    """h = ||X||^2/2, other states known: O1 = -C^-1 exactly, O2 = -det(O_p)^2 / sigma^4."""
    model = load_model("unicycle")
    mf = model_functions(model)
    info = _range_only(mf, model, sigma)
    rng = np.random.default_rng(3)
    for _ in range(50):
        x = rng.uniform(-8, 8, 3)
        u = [rng.uniform(0.05, 0.3), rng.uniform(-0.7, 0.7)]
        p = rng.uniform(-0.2, 0.2, 2)
        O1, O2, lmin, lmax = np.asarray(info(x, u, p)).ravel()
        paper_O1, paper_O2 = float(mf.O1(x, u, p)), float(mf.O2(x, u, p))
        assert O1 == pytest.approx(paper_O1, rel=1e-6, abs=1e-9)
        assert O2 == pytest.approx(paper_O2 / sigma**4, rel=1e-9)
        # the eigenvalues are the squared singular values of O_p / sigma
        s = np.linalg.svd(np.asarray(mf.Op(x, u, p)), compute_uv=False) / sigma
        assert lmin == pytest.approx(s[-1] ** 2, rel=1e-5, abs=1e-9)
        assert lmax == pytest.approx(s[0] ** 2, rel=1e-9)


def test_schur_complement_on_a_three_state_model_by_hand():
    """x = (a, b, v): y1 = a + v, y2 = b, y3 = v (no dynamics). By hand, with unit noise,
    J = G^T G for the rows (grad y) = [[1,0,1],[0,1,0],[0,0,1]]:
    J = [[1,0,1],[0,1,0],[1,0,2]], and the information about (a, b) given v is
    [[1 - 1/2, 0], [0, 1]] = diag(1/2, 1); the raw block would say diag(1, 1)."""
    x, u, p = ca.SX.sym("x", 3), ca.SX.sym("u", 1), ca.SX.sym("p", 0)
    f = ca.Function("f", [x, u, p], [ca.DM.zeros(3)])
    h = ca.Function("h", [x, p], [ca.vertcat(x[0] + x[2], x[1], x[2])])
    G = inf.weighted_rows(f, h, 3, 1, 0, [1.0, 1.0, 1.0])(x, u, p)
    Ip = ca.Function("I", [x], [inf.position_information(G, (0, 1), (0, 1, 2))])
    got = np.asarray(Ip([0.3, -1.0, 2.0]))
    np.testing.assert_allclose(got, [[0.5, 0.0], [0.0, 1.0]], atol=1e-8)
    # known v: the raw block
    known = ca.Function("I", [x], [inf.position_information(G, (0, 1), (0, 1))])
    np.testing.assert_allclose(np.asarray(known([0.3, -1.0, 2.0])), np.eye(2), atol=1e-12)
    # noise weights: sigma of y1 = 2 -> rows / 2; J_aa = 1/4, J_av = 1/4, J_vv = 1/4 + 1
    G2 = inf.weighted_rows(f, h, 3, 1, 0, [2.0, 1.0, 1.0])(x, u, p)
    I2 = ca.Function("I", [x], [inf.position_information(G2, (0, 1), (0, 1, 2))])
    np.testing.assert_allclose(np.asarray(I2([0, 0, 0]))[0, 0], 0.25 - 0.25**2 / 1.25,
                               rtol=1e-8)


def test_schur_equals_the_inverse_of_the_marginal_covariance():
    rng = np.random.default_rng(0)
    A = rng.normal(size=(5, 5))
    J = A @ A.T + 0.1 * np.eye(5)
    got = np.asarray(ca.evalf(inf.schur(ca.DM(J), [0, 1], [2, 3, 4])))
    want = np.linalg.inv(np.linalg.inv(J)[:2, :2])
    np.testing.assert_allclose(got, want, rtol=1e-7)


def test_an_uninformed_state_leaves_the_position_information_finite():
    """A state that no output and no Lie derivative sees (J_rr = 0): the Schur complement
    stays finite and equals the raw block (that state is coupled to nothing)."""
    x, u, p = ca.SX.sym("x", 3), ca.SX.sym("u", 1), ca.SX.sym("p", 0)
    f = ca.Function("f", [x, u, p], [ca.vertcat(u[0], 0, 0)])
    h = ca.Function("h", [x, p], [ca.vertcat(x[0], x[1])])
    G = inf.weighted_rows(f, h, 3, 1, 0, [1.0, 1.0])(x, u, p)
    Ip = ca.Function("I", [x, u], [inf.position_information(G, (0, 1), (0, 1, 2))])
    np.testing.assert_allclose(np.asarray(Ip([1, 2, 3], [0.5])), np.eye(2), atol=1e-9)


def test_std_must_match_the_outputs():
    x, u, p = ca.SX.sym("x", 2), ca.SX.sym("u", 1), ca.SX.sym("p", 0)
    f = ca.Function("f", [x, u, p], [ca.vertcat(u[0], 0)])
    h = ca.Function("h", [x, p], [ca.vertcat(x[0], x[1])])
    with pytest.raises(ValueError, match="std needs 2 entries"):
        inf.weighted_rows(f, h, 2, 1, 0, [1.0])


def test_prior_information_is_the_inverse_and_a_pseudo_inverse_when_singular():
    P = np.array([[2.0, 0.5], [0.5, 1.0]])
    np.testing.assert_allclose(inf.prior_information(P) @ P, np.eye(2), atol=1e-12)
    S = np.array([[1.0, 0.0], [0.0, 0.0]])
    np.testing.assert_allclose(inf.prior_information(S), S, atol=1e-12)


# -- O4: the Gramian against its closed form, and with memory ------------------------------

def _circle_gramian(rho, v, dt, N, sigma, radial=False):
    """Range with known velocity (Euler steps of the position by the velocity inputs) along
    a circle of radius ``rho`` at speed ``v`` (or radially outwards): the Gramian of the
    initial position after N stages, by :func:`gramian_step` through the plan."""
    from obsanalysis.nmpc.problem import gramian_step

    x0 = ca.SX.sym("x0", 2)
    xs, u = ca.SX.sym("x", 2), ca.SX.sym("u", 2)
    F = ca.Function("F", [xs, u], [xs + dt * u])
    p = ca.SX.sym("p", 0)
    h = ca.Function("h", [xs, p], [ca.sqrt(ca.sumsqr(xs))])
    theta = v * dt / rho
    pts = ([[rho + v * dt * k, 0.0] for k in range(N + 1)] if radial else
           [[rho * np.cos(k * theta), rho * np.sin(k * theta)] for k in range(N + 1)])
    W, x = ca.SX.zeros(2, 2), x0
    for k in range(N):
        uk = (np.array(pts[k + 1]) - np.array(pts[k])) / dt  # the known velocity
        x = F(x, uk)
        W = gramian_step(W, h, x, p, x0, (0, 1), sigma**2)
    return np.asarray(ca.Function("W", [x0], [W])(pts[0]))


@pytest.mark.parametrize("N,v,dt,rho,sigma", [(5, 0.3, 0.2, 10.0, 0.1), (20, 1.0, 0.5, 4.0, 0.5),
                                              (50, 0.5, 0.2, 2.0, 1.0)])
def test_o4_gramian_on_a_circle_has_the_closed_form_lambda_min(N, v, dt, rho, sigma):
    """lambda_min(W_N) = (N/2 - |sin N theta| / (2 |sin theta|)) / sigma^2, theta = v dt/rho
    (the unit vectors to the beacon turn by theta a stage)."""
    W = _circle_gramian(rho, v, dt, N, sigma)
    theta = v * dt / rho
    want = (N / 2 - abs(np.sin(N * theta)) / (2 * abs(np.sin(theta)))) / sigma**2
    assert np.linalg.eigvalsh(W)[0] == pytest.approx(want, rel=1e-9, abs=1e-12)


def test_o4_gramian_on_a_radial_path_is_singular():
    W = _circle_gramian(5.0, 0.4, 0.2, 10, 0.1, radial=True)
    assert np.linalg.eigvalsh(W)[0] == pytest.approx(0.0, abs=1e-9)
    assert np.linalg.eigvalsh(W)[1] == pytest.approx(10 / 0.1**2, rel=1e-9)


def _nmpc(metric="O4", form="paper", prior="filter", normalise="none", alpha=0.5):
    from obsanalysis.runtime.closed_loop import build, resolve
    from obsanalysis.settings import make_settings

    cfg = make_settings({"nmpc": {"metric_form": form, "gramian_prior": prior,
                                  "normalise": normalise, "solver": "ipopt"}},
                        model="unicycle", target="static", metric=metric, alpha=alpha,
                        duration=2.0)
    return build(resolve(cfg)).nmpc


def test_o4_with_memory_adds_the_filter_information_to_the_plan():
    """J0 is the inverse of the filter's position covariance: a filter that already knows
    the position well raises the objective's information by exactly that amount."""
    nm = _nmpc()
    assert nm.layout.nj == 2 and nm.problem.prior == "filter"
    P = np.diag([0.04, 0.09, 0.0])
    J0 = nm._prior(P[:2, :2] if nm.problem.ekf.est == (0, 1) else P)
    np.testing.assert_allclose(J0, np.diag([25.0, 1 / 0.09]), rtol=1e-12)
    none = _nmpc(prior="none")
    assert none.layout.nj == 0


def test_normalisation_scales_are_the_spread_of_the_terms_over_the_probes():
    nm = _nmpc(metric="O2", normalise="first_plan")
    assert nm.layout.na == 2
    x0, u0 = np.array([8.0, -6.0, 0.3]), np.array([0.0, 0.0])
    ps = np.zeros((2, nm.N))
    sT, sO = nm.normalisation(x0, u0, ps)
    # by hand: the bare single-shooting objective at each probe with the weights (1, 0)
    # and (0, 1); the controller's one rollout of both terms gives the same bits
    import dataclasses

    import casadi as ca

    from obsanalysis.nmpc.transcriptions import single_shooting

    nlp = single_shooting(dataclasses.replace(nm.problem, costs=None))
    f = ca.Function("f", [nlp["x"], nlp["p"]], [nlp["f"]])
    lo, hi = nm.u_lo, nm.u_hi
    probes = [u0, (lo + hi) / 2] + [np.array([(lo, hi)[a][0], (lo, hi)[b][1]])
                                    for a in (0, 1) for b in (0, 1)]
    T = [float(f(nm._tile(u), nm.layout.pack(x0, u0, (1, 0), ps))) for u in probes]
    O = [float(f(nm._tile(u), nm.layout.pack(x0, u0, (0, 1), ps))) for u in probes]
    assert (sT, sO) == (max(T) - min(T), max(O) - min(O))
    assert sT > 0 and sO > 0


def test_raw_cost_keeps_the_papers_layout():
    nm = _nmpc(metric="O1", prior="none")
    assert nm.layout.na == 1 and nm.layout.nj == 0 and nm._terms is None
