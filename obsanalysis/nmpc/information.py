"""The planner's information about the position from every fused sensor (``metric_form =
"information"``), and its reduction to the paper's metrics.

The paper builds O_p (eq. 10) from the Lie derivatives of one range output and takes
every other state as measured exactly. A vehicle of one's own fuses more sensors (a
second beacon, depth, a compass) and leaves some states unmeasured (a speed). Here the
planner sees what the filter sees:

* every fused output ``y_j`` (noise std ``sigma_j``) contributes the rows
  ``grad L^0 y_j / sigma_j`` and ``grad L^1 y_j / sigma_j`` (``L^1 y = (dy/dx) f``) of a
  noise-weighted observability matrix ``G`` (the same two Lie orders as eq. 10);
* ``J = G^T G`` is the information over the states the filter estimates (the others are
  measured exactly, hence known), and the information about the position *given
  everything else that is unknown* is the Schur complement of the other states' block,

      I_p = J_pp - J_pr J_rr^-1 J_rp,

  which is the inverse of the position block of ``J^-1`` (the marginal covariance): an
  unmeasured speed that the position rows also depend on takes its share, where the raw
  block ``J_pp`` would count it as known;
* ``O1 = -sqrt(lambda_min / lambda_max)`` and ``O2 = -det`` of ``I_p`` (2 x 2).

For one half-squared range output ``h = ||X_r||^2 / 2`` with noise ``sigma`` and every
other state known, ``G`` is ``O_p / sigma``, ``I_p = O_p^T O_p / sigma^2``, so
``O1 = -C^-1`` (eq. 16: ``sqrt(lambda_min/lambda_max) = sigma_min/sigma_max`` of O_p) and
``O2 = -det(O_p)^2 / sigma^4`` (eq. 14 up to the constant noise factor):
``tests/test_information.py`` checks both.

In optimal-design terms (Salaris et al., ICRA 2017): O2 is D-optimal (the determinant of
the information), O3 A-optimal (the trace of the covariance), O4 E-optimal (the smallest
eigenvalue of the information along the plan), O1 the inverse condition number.
"""

from __future__ import annotations

import casadi as ca
import numpy as np

SCHUR_EPS = 1e-9
"""Tikhonov term of ``J_rr`` (relative to its mean diagonal, plus an absolute 1e-12): a
state no sensor informs at this order leaves ``J_rr`` singular; it then takes no
information from the position instead of making the inverse blow up."""

EIG_EPS = 1e-12
"""Added under the square roots of the 2 x 2 eigenvalue formulas (smooth where the two
eigenvalues are equal, e.g. at rest where I_p = 0)."""


def weighted_rows(f, h, nx: int, nu: int, np_: int, std, order: int = 1) -> ca.Function:
    """``G(x, u, p)``: the noise-weighted Lie rows ``[grad L^0 y; ...; grad L^order y] /
    sigma`` of the fused outputs ``y = h(x, p)`` (``std``: their noise standard
    deviations; inputs held constant, as in eq. 7)."""
    x, u, p = ca.SX.sym("x", nx), ca.SX.sym("u", nu), ca.SX.sym("p", np_)
    y = h(x, p)
    std = np.asarray(std, float).ravel()
    if y.numel() != std.size:
        raise ValueError(f"std needs {y.numel()} entries, one per fused output")
    L, rows = y, [y]
    for _ in range(order):
        L = ca.jtimes(L, x, f(x, u, p))  # L^{k+1} y = (d L^k y / dx) f, forward mode
        rows.append(L)
    w = ca.DM(np.tile(1 / std, order + 1))
    G = ca.jacobian(ca.vertcat(*rows), x) * ca.repmat(w, 1, nx)
    return ca.Function("G", [x, u, p], [G], ["x", "u", "p"], ["G"])


MAX_ORDER = 4
"""Highest Lie order the planner's information goes to (:func:`information_order`)."""


def information_order(f, h, nx: int, nu: int, np_: int, std, position, unknown, p0,
                      rng=None, points: int = 4) -> tuple[int, int]:
    """``(order, rank)``: the smallest Lie order (1 to :data:`MAX_ORDER`) at which the
    noise-weighted rows over the ``unknown`` states reach their generic rank, and that rank
    (evaluated at random states and inputs; ``p0`` the parameter values).

    The paper's two orders suffice when the position is the only unknown; with unmeasured
    states (a speed, a heading) the position given them needs more: at order 1 a range and
    a compass inform three of the vessel's four unknowns, and the position information
    given the speed is then singular. When even :data:`MAX_ORDER` does not give full rank,
    the position is not locally observable from these sensors (``derive`` names the
    direction), and the metric sees what the rows do see.
    """
    rng = np.random.default_rng(0) if rng is None else rng
    unknown = sorted(set(unknown) | set(position[:2]))
    best = (1, 0)
    for order in range(1, MAX_ORDER + 1):
        G = weighted_rows(f, h, nx, nu, np_, std, order)
        rank = 0
        for _ in range(points):
            x, u = rng.uniform(-5, 5, nx), rng.uniform(-1, 1, nu)
            g = np.asarray(G(x, u, p0), float)[:, unknown]
            if np.all(np.isfinite(g)):
                rank = max(rank, int(np.linalg.matrix_rank(g, tol=1e-9 * max(1.0, np.abs(
                    g).max()))))
        if rank > best[1]:
            best = (order, rank)
        if rank >= len(unknown):
            break
    return best


def schur(J, keep, rest):
    """``J_kk - J_kr (J_rr + eps I)^-1 J_rk``: the information about ``keep`` given the
    states ``rest`` (index lists into the square SX/DM ``J``).

    Computed by eliminating the ``rest`` states one at a time (symmetric Gaussian
    elimination: ``M <- M - m m^T / (M_kk + eps)``), which needs divisions only: a QR or
    Cholesky solve takes square roots, whose derivatives are infinite where a column
    vanishes (at rest, say), and a Newton-type solver then stalls.
    """
    keep, rest = list(keep), list(rest)
    M = J[keep + rest, keep + rest]
    if not rest:
        return M
    eps = SCHUR_EPS * (ca.trace(J[rest, rest]) / len(rest)) + 1e-12
    for k in range(len(keep) + len(rest) - 1, len(keep) - 1, -1):
        m = M[:k, k]
        M = M[:k, :k] - (m @ m.T) / (M[k, k] + eps)
    return M


def eig_2x2(I):
    """``(lambda_min, lambda_max)`` of a symmetric 2 x 2 matrix, in closed form."""
    a, b, c = I[0, 0], I[0, 1], I[1, 1]
    half_tr = (a + c) / 2
    r = ca.sqrt(((a - c) / 2) ** 2 + b**2 + EIG_EPS)
    return half_tr - r, half_tr + r


def position_information(G, position, unknown):
    """``I_p`` of the module docstring from the weighted rows ``G`` (SX, rows x nx):
    ``J = G^T G`` restricted to the ``unknown`` states (those the filter estimates), then
    the Schur complement onto the two planar ``position`` states."""
    unknown = sorted(set(unknown) | set(position[:2]))
    J = (G.T @ G)[unknown, unknown]
    where = {s: i for i, s in enumerate(unknown)}
    keep = [where[s] for s in position[:2]]
    rest = [where[s] for s in unknown if s not in position[:2]]
    return schur(J, keep, rest)


def information_metrics(f, h, nx: int, nu: int, np_: int, std, position, unknown,
                        order: int = 1) -> ca.Function:
    """``info(x, u, p) -> [O1, O2, lambda_min, lambda_max]`` of the position information
    ``I_p`` from every fused output (module docstring).

    ``O1 = -2 sqrt(det) / (tr + sqrt((a - c)^2 + 4 b^2))``, which is
    ``-sqrt(lambda_min / lambda_max)`` for a positive semidefinite I_p, with ``det`` and
    the discriminant smoothed by :data:`EIG_EPS` (finite and differentiable at I_p = 0).
    """
    G = weighted_rows(f, h, nx, nu, np_, std, order)
    x, u, p = ca.SX.sym("x", nx), ca.SX.sym("u", nu), ca.SX.sym("p", np_)
    I = position_information(G(x, u, p), tuple(position), unknown)
    a, b, c = I[0, 0], I[0, 1], I[1, 1]
    det = a * c - b**2
    disc = ca.sqrt((a - c) ** 2 + 4 * b**2 + EIG_EPS)
    O1 = -2 * ca.sqrt(ca.fmax(det, 0) + EIG_EPS) / (a + c + disc + EIG_EPS)
    lmin, lmax = eig_2x2(I)
    return ca.Function("info", [x, u, p], [ca.vertcat(O1, -det, lmin, lmax)],
                       ["x", "u", "p"], ["O1_O2_lmin_lmax"])


def prior_information(P: np.ndarray) -> np.ndarray:
    """The filter's information over its estimated states, ``P^-1`` (a symmetric
    pseudo-inverse: a singular covariance carries no information along its null space
    rather than infinite)."""
    P = np.asarray(P, float)
    P = (P + P.T) / 2
    return np.linalg.pinv(P, rcond=1e-12, hermitian=True)
