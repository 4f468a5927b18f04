"""The solver in a child process (obsanalysis.nmpc.isolated): same answers as in process, a
solve past its time limit is killed and reported, and the solver recovers."""

from __future__ import annotations

import os
import signal

import casadi as ca
import numpy as np
import pytest

from obsanalysis.nmpc import compiled_nlp
from obsanalysis.nmpc.isolated import IsolatedSolver, SolverDied, SolverTimeout

ARGS = {"x0": [-1.2, 1.0], "p": 100.0, "lbg": -np.inf, "ubg": 1.5}
OPTS = {"print_time": False, "ipopt": {"print_level": 0, "sb": "yes"}}


@pytest.fixture(scope="module")
def rosenbrock():
    """A parametric Rosenbrock NLP with a constraint, compiled (skipped without gcc)."""
    x, p = ca.SX.sym("x", 2), ca.SX.sym("p")
    nlp = {"x": x, "p": p, "f": (1 - x[0]) ** 2 + p * (x[1] - x[0] ** 2) ** 2,
           "g": x[0] + x[1]}
    local = ca.nlpsol("rosen", "ipopt", nlp, OPTS)
    so = compiled_nlp(local)
    if so is None:
        pytest.skip("no C compiler")
    return local, so, np.asarray(local(**ARGS)["x"]).ravel()



@pytest.fixture
def iso(rosenbrock):
    """A fresh child-process solver of the Rosenbrock NLP, stopped after the test."""
    solver = IsolatedSolver("rosen", "ipopt", rosenbrock[1], OPTS, timeout=30)
    yield solver
    solver.close()


def test_isolated_solve_equals_the_in_process_solve(rosenbrock, iso):
    local = rosenbrock[0]
    ref = local(**ARGS)
    for _ in range(2):  # the child keeps its solver between calls
        out = iso(**ARGS)
        for k in ("x", "f", "g", "lam_g", "lam_x"):
            np.testing.assert_allclose(out[k], np.asarray(ref[k]).ravel(), rtol=1e-12,
                                       atol=1e-14)
        st = iso.stats()
        assert st["success"] and st["iter_count"] == local.stats()["iter_count"]


def test_a_solve_past_its_time_limit_is_killed_and_the_solver_recovers(rosenbrock, iso):
    x_opt = rosenbrock[2]
    assert iso(**ARGS)["x"] == pytest.approx(x_opt, abs=1e-9)
    pid = iso._proc.pid
    iso.timeout = 0.0  # every solve is now too slow
    with pytest.raises(SolverTimeout, match="killed"):
        iso(**ARGS)
    assert iso.restarts == 1 and iso._proc.pid != pid
    assert not iso.stats()["success"]
    iso.timeout = 30.0
    assert iso(**ARGS)["x"] == pytest.approx(x_opt, abs=1e-9)
    # a child that dies is noticed and replaced too
    os.kill(iso._proc.pid, signal.SIGKILL)
    with pytest.raises(SolverDied, match="died"):
        iso(**ARGS)
    assert iso.restarts == 2
    assert iso(**ARGS)["x"] == pytest.approx(x_opt, abs=1e-9)


def test_evaluation_errors_come_back_as_runtime_errors(rosenbrock, iso):
    with pytest.raises(RuntimeError, match="exception"):
        iso(**{**ARGS, "x0": [1.0, 2.0, 3.0]})  # wrong size: CasADi refuses
    assert iso(**ARGS)["x"] == pytest.approx(rosenbrock[2], abs=1e-9)
    assert iso.restarts == 0
