"""Derivative assembly of problem (4) from per-stage functions.

CasADi's own second derivatives of a rollout of the 18-state fish are too large to
compile; these assemble the same (exact) derivatives from small stage functions, each
generated once and called ``N`` times:

:func:`gauss_newton`
    Gradient and Hessian of the single-shooting cost (the generalized Gauss-Newton
    Hessian, or with ``exact`` the exact one through second-order adjoints).
:func:`staged_nlp_library`
    The functions ``nlpsol`` loads for the stage-ordered NLP
    (:class:`~.transcriptions.MultipleShooting`), with a block-diagonal Lagrangian
    Hessian, compiled and cached.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import casadi as ca
import numpy as np

from .cache import compile_cached, compiled_functions
from .problem import Layout


def _fold(fn: ca.Function, i: int, values) -> ca.Function:
    """``fn`` with the entries of its input ``i`` that are not NaN in ``values`` replaced by
    those constants (the input keeps its size; SX folds the arithmetic on constants), and
    common subexpressions merged."""
    args = [ca.SX.sym(fn.name_in(j), fn.sparsity_in(j)) for j in range(fn.n_in())]
    v = np.asarray(values, float)
    args_c = list(args)
    args_c[i] = ca.vertcat(*[args[i][j] if np.isnan(v[j]) else ca.SX(float(v[j]))
                             for j in range(v.size)])
    return ca.Function(fn.name(), args, [ca.cse(o) for o in fn.call(args_c)],
                       fn.name_in(), fn.name_out())


DERIVATIVE_BOUND = 1e12
"""Magnitude at which :func:`staged_nlp_library` clips derivative entries (see _finite)."""


def _finite(e: ca.SX) -> ca.SX:
    """``e`` with NaN and infinite entries replaced by 0 and the rest clipped to
    +-:data:`DERIVATIVE_BOUND`. FATROP 1.1.8 raises its inertia regularisation without
    limit while a KKT matrix holds a NaN (or overflows to one in its Riccati recursion)
    and never returns; with finite entries its line search rejects the step instead."""
    B = DERIVATIVE_BOUND
    # comparisons with NaN are false; written out because SX simplifies x - x to 0
    return ca.if_else(ca.fabs(e) <= B, e,
                      ca.if_else(e > 0, B, ca.if_else(e < 0, -B, 0)))


STAGED_FLAGS = (("-O2", "-march=native"), ("-O1",))
"""Compiler flags for :func:`staged_nlp_library`, tried in order. On the fish
``-O2 -march=native`` solves markedly faster than ``-O1`` (the stage Hessian most of all),
while plain ``-O2`` and ``-O3`` gain little. ``-O1`` is the fallback for compilers without
``-march=native``."""


def staged_nlp_library(phi: ca.Function, stage_cost: ca.Function, N: int, nx: int,
                       nu: int, npar: int, flags=None) -> Path | None:
    """The stage-ordered NLP (:class:`~.transcriptions.MultipleShooting`) as a library.

    CasADi's own second derivatives of an NLP that calls ``phi`` ``N`` times are, on the
    18-state fish, too large to compile (gcc does not finish in any useful time) and slow
    interpreted, and FATROP takes no ``hess_lag`` option. So the
    functions ``nlpsol`` loads from a library (``nlp_f``, ``nlp_g``, ``nlp_grad_f``,
    ``nlp_jac_g``, ``nlp_hess_l``, ``nlp_grad``, ``nlp``, with CasADi 3.8's signatures)
    are written here: first derivatives by CasADi on the MX graph, and the Hessian of the
    Lagrangian ``lam_f f + lam_g^T g`` assembled from two per-stage SX functions as the
    block diagonal over ``(s_k, u_k)``:

        B_k = lam_f (Hess_s L(s_k) (+) 0_u) - Hess_(s,u) (lambda_k^T phi)(s_k, u_k, p_k)

    (``g_k = (s_{k+1} - phi(s_k, u_k, p_k), u_k - u_{k-1})`` with multipliers
    ``(lambda_k, mu_k)``; the rate constraints are linear, the cost has no ``L(s_0)``
    term, and ``B_N = lam_f Hess_s L(s_N)``). Each stage function is emitted once and
    called ``N`` times. Returns the cached library's path, or ``None`` without a C
    compiler.
    """
    ns = phi.size1_out(0)
    na = stage_cost.size1_in(2)  # 1: alpha; 2: the weights of a normalised cost
    s, u, p, a = (ca.SX.sym("s", ns), ca.SX.sym("u", nu), ca.SX.sym("p", npar),
                  ca.SX.sym("a", na))
    lam = ca.SX.sym("lam", ns)
    su = ca.vertcat(s, u)
    hess_phi = ca.Function("stage_hess_phi", [s, u, p, lam], [_finite(
        ca.jacobian(ca.gradient(ca.dot(lam, phi(s, u, p)), su), su))])
    hess_cost = ca.Function("stage_hess_cost", [s, p, a],
                            [_finite(ca.hessian(stage_cost(s, p, a), s)[0])])
    sn = phi(s, u, p)
    jac_phi = ca.Function("stage_jac_phi", [s, u, p],
                          [_finite(ca.jacobian(sn, s)), _finite(ca.jacobian(sn, u))])
    st = ns + nu
    nw = (N + 1) * ns + N * nu
    n_packed = ns - nx - nu  # the covariance's upper triangle, ne (ne + 1) / 2
    ne = int(round((np.sqrt(8 * n_packed + 1) - 1) / 2)) if n_packed else 2
    layout = Layout(nx, nu, npar, N, n_packed > 0, ne, na=na)
    W, P = ca.MX.sym("x", nw), ca.MX.sym("p", layout.size)
    lam_f, lam_g = ca.MX.sym("lam_f"), ca.MX.sym("lam_g", N * st)
    v = layout.unpack(P)
    alpha, pm = v["alpha"], v["p_stage"]
    S = [W[k * st:k * st + ns] for k in range(N + 1)]
    U = [W[k * st + ns:(k + 1) * st] for k in range(N)]
    f, g, blocks, jac = 0, [], [], []
    zero_u = ca.MX(nu, nu)
    I_s, I_u = ca.MX(ca.DM.eye(ns)), ca.MX(ca.DM.eye(nu))
    for k in range(N):
        A, B = jac_phi(S[k], U[k], pm[:, k])
        g += [S[k + 1] - phi(S[k], U[k], pm[:, k]), U[k] - S[k][nx:nx + nu]]
        # d g_k / d w, written by blocks: CasADi's MX Jacobian of g sweeps all stages
        left, right = k * st, nw - (k + 1) * st - ns
        jac += [ca.horzcat(ca.MX(ns, left), -A, -B, I_s, ca.MX(ns, right)),
                ca.horzcat(ca.MX(nu, left + nx), -I_u, ca.MX(nu, ns - nx - nu), I_u,
                           ca.MX(nu, right + ns))]
        f = f + stage_cost(S[k + 1], pm[:, k], alpha)
        B = -hess_phi(S[k], U[k], pm[:, k], lam_g[k * st:k * st + ns])
        if k > 0:
            B = B + ca.diagcat(lam_f * hess_cost(S[k], pm[:, k - 1], alpha), zero_u)
        blocks.append(B)
    blocks.append(lam_f * hess_cost(S[N], pm[:, N - 1], alpha))
    g, jac = ca.vertcat(*g), ca.vertcat(*jac)
    lag = lam_f * f + ca.dot(lam_g, g)
    xp, lp = ["x", "p"], ["x", "p", "lam_f", "lam_g"]
    fns = [
        ca.Function("nlp", [W, P], [f, g], xp, ["f", "g"]),
        ca.Function("nlp_f", [W, P], [f], xp, ["f"]),
        ca.Function("nlp_g", [W, P], [g], xp, ["g"]),
        ca.Function("nlp_grad_f", [W, P], [ca.gradient(f, W)], xp, ["grad_f_x"]),
        ca.Function("nlp_jac_g", [W, P], [g, jac], xp, ["g", "jac_g_x"]),
        ca.Function("nlp_hess_l", [W, P, lam_f, lam_g],
                    [ca.gradient(lag, W), ca.diagcat(*blocks)], lp,
                    ["grad_gamma_x", "hess_gamma_x_x"]),
        ca.Function("nlp_grad", [W, P, lam_f, lam_g],
                    [f, g, ca.gradient(lag, W), ca.gradient(lag, P)], lp,
                    ["f", "g", "grad_gamma_x", "grad_gamma_p"]),
    ]

    def generate(filename):
        cg = ca.CodeGenerator(filename)
        for fn in fns:
            cg.add(fn)
        cg.generate()

    for fl in STAGED_FLAGS if flags is None else (flags,):
        libs = compile_cached([("nlp_staged", generate)], fl)
        if libs is not None:
            return libs["nlp_staged"]
    return None



@dataclass
class GaussNewton:
    """The oracles of :func:`gauss_newton`; ``hessian(x, p)`` is the full (symmetric) H and
    ``oracle(x, p) -> (f, grad, H)`` all three from one graph (what the SQP takes)."""

    grad_f: ca.Function
    hess_lag: ca.Function
    hessian: ca.Function
    compiled: bool
    oracle: ca.Function | None = None


def stage_hessian(F: ca.Function, name: str = "gn_stage_hess") -> ca.Function:
    """``(x, u, p, lam) ->`` the Hessian of ``lam^T F(x, u, p)`` in ``(x, u)`` (SX, forward
    over adjoint): the second-order term of :func:`gauss_newton` with ``exact``."""
    nx, nu, npar = F.size1_in(0), F.size1_in(1), F.size1_in(2)
    x, u, p = ca.SX.sym("x", nx), ca.SX.sym("u", nu), ca.SX.sym("p", npar)
    lam, z = ca.SX.sym("lam", nx), ca.vertcat(x, u)
    return ca.Function(name, [x, u, p, lam],
                       [ca.jacobian(ca.gradient(ca.dot(lam, F(x, u, p)), z), z)])


def gauss_newton(F: ca.Function, stage_cost: ca.Function, N: int,
                 compile_stages: bool = False, exact: bool = False,
                 hess_dyn: ca.Function | None = None) -> GaussNewton:
    """Exact gradient and a stage-wise Hessian of the single-shooting cost.

    The cost of the IPOPT formulation is ``sum_k l(x_{k+1}, u_k, p_k, alpha)`` with
    ``x_{k+1} = F(x_k, u_k, p_k)`` and the decision vector ``U = (u_0, ..., u_{N-1})``;
    the parameter vector is the :class:`~.problem.Layout` one.
    With the rollout sensitivities ``J_k = d x_{k+1} / d U`` (forward recursion
    ``J_k = A_k J_{k-1} + B_k E_k`` on the stage Jacobians ``A_k = dF/dx``,
    ``B_k = dF/du``), ``G_k = [J_k; E_k]`` (``E_k`` selects ``u_k``) and
    ``S_k = [J_{k-1}; E_k]`` (``J_{-1} = 0``)::

        grad = sum_k G_k^T grad_z l_k                                  (exact)
        H    = sum_k G_k^T Hess_z l_k G_k                              (GGN)
             [ + sum_k S_k^T Hess_(x_k,u_k) (lambda_{k+1}^T F_k) S_k ]  (exact=True)

    ``z = (x_{k+1}, u_k)``; ``lambda`` are the costates of the backward recursion
    ``lambda_N = grad_x l_{N-1}``, ``lambda_{k+1} = grad_x l_k + A_{k+1}^T lambda_{k+2}``.
    The generalized Gauss-Newton H (``exact=False``) drops the second derivatives of the
    dynamics; for a linear ``F`` it is the exact Hessian of the cost. With ``exact`` the
    bracketed term adds them back (second-order adjoints), giving the exact Hessian
    from per-stage functions. The constraints of problem (4) are linear in U, so H is
    also the Hessian of the Lagrangian. ``Hess_z l_k`` is not projected: the metrics are
    non-convex, and IPOPT's inertia correction (which the exact-Hessian formulation
    relies on as well) regularises an indefinite H.

    The stage functions (``F`` with its Jacobians; ``l`` with its gradient and Hessian;
    with ``exact``, the Hessian of ``lambda^T F`` as the Jacobian of its gradient: on the
    fish about 127 000 operations; CasADi's symmetric ``hessian`` needs a little fewer and
    runs a little faster, but gcc takes several times as long to compile it) are SX, and the sums
    above are assembled in an MX graph calling each of them ``N`` times. With
    ``compile_stages`` that graph is generated as C, the stage functions once each, and
    compiled and cached (:func:`compiled_functions`): no interpreted MX operation remains
    between them. ``hess_dyn``: :func:`stage_hessian` of ``F`` as given (e.g. compiled on
    its own, see :func:`obsanalysis.nmpc.solvers.sqp.make_stages`).
    Returns a :class:`GaussNewton` whose ``grad_f`` and ``hess_lag`` have the signatures
    ``nlpsol`` (CasADi 3.8) expects for its options of those names, those of the
    ``nlp_grad_f`` and ``nlp_hess_l`` it would generate: ``(x, p) -> (f, grad_f_x)`` and
    ``(x, p, lam_f, lam_g) -> triu_hess_gamma_x_x`` (the upper triangle, scaled by the
    objective factor ``lam_f``).
    """
    nx, nu, npar = F.size1_in(0), F.size1_in(1), F.size1_in(2)
    na = stage_cost.size1_in(3)  # 1: alpha; 2: the weights of a normalised cost
    x, u, p = ca.SX.sym("x", nx), ca.SX.sym("u", nu), ca.SX.sym("p", npar)
    a = ca.SX.sym("alpha", na)
    xn = F(x, u, p)
    stage = ca.Function("gn_stage", [x, u, p],
                        [xn, ca.jacobian(xn, x), ca.jacobian(xn, u)])
    z = ca.vertcat(x, u)
    lz = stage_cost(x, u, p, a)
    hz, gz = ca.hessian(lz, z)
    cost = ca.Function("gn_cost", [x, u, p, a], [lz, gz, hz])
    if exact and hess_dyn is None:  # Hessian of lambda^T F in (x, u)
        hess_dyn = stage_hessian(F)

    Uv = ca.MX.sym("x", nu * N)
    layout = Layout(nx, nu, npar, N, False, na=na)
    P = ca.MX.sym("p", layout.size)
    lam_f, lam_g = ca.MX.sym("lam_f"), ca.MX.sym("lam_g", nu * N)
    v = layout.unpack(P)
    xk, alpha, pm = v["x0"], v["alpha"], v["p_stage"]
    n = nu * N

    def select(k, width):
        """``E_k``: the rows of ``u_k`` among the first ``width`` entries of U."""
        return ca.DM(ca.Sparsity.triplet(nu, width, list(range(nu)),
                                         list(range(k * nu, (k + 1) * nu))), 1.0)

    f, grad = 0, ca.MX(n, 1)
    xs, As, Js, gs, hs = [], [], [], [], []  # J_k = d x_{k+1} / d (u_0 .. u_k), dense
    for k in range(N):
        uk = Uv[k * nu:(k + 1) * nu]
        xs.append(xk)
        xk, A, B = stage(xk, uk, pm[:, k])
        As.append(A)
        Js.append(B if k == 0 else ca.horzcat(ca.mtimes(A, Js[-1]), B))
        lk, g, h = cost(xk, uk, pm[:, k], alpha)
        f = f + lk
        w = nu * (k + 1)
        G = ca.vertcat(Js[k], select(k, w))
        grad = grad + ca.vertcat(ca.mtimes(G.T, g), ca.MX(n - w, 1))
        gs.append(g)
        hs.append(h)
    zero = ca.MX(nx + nu, nx + nu)
    dyn = [zero] * N  # Hess_(x_k, u_k) (lambda_{k+1}^T F_k)
    if exact:
        lam_next = ca.MX(nx, 1)
        for k in reversed(range(N)):
            # lambda_{k+1} = grad_x l_k + A_{k+1}^T lambda_{k+2}
            lam_k1 = gs[k][:nx] + (ca.mtimes(As[k + 1].T, lam_next) if k + 1 < N else 0)
            dyn[k] = hess_dyn(xs[k], Uv[k * nu:(k + 1) * nu], pm[:, k], lam_k1)
            lam_next = lam_k1
    # H by nodes: node k holds x_k, u_{k-1}, u_k, with the cost term of stage k - 1 on
    # (x_k, u_{k-1}) and the dynamics term of stage k on (x_k, u_k) merged in one 24 x 24
    # (fish) matrix Q_k and one product T_k^T Q_k T_k, T_k = d(x_k, u_{k-1}, u_k)/dU over
    # the u_0 .. u_k it depends on: half the multiplications of the two products apart
    H = ca.MX(n, n)
    Z = ca.MX(nu, nu)
    for k in range(N + 1):
        w = nu * min(k + 1, N)
        if k == 0:  # x_0 is fixed
            T, Q = select(0, w), dyn[0][nx:, nx:]
        else:
            J = ca.horzcat(Js[k - 1], ca.MX(nx, w - nu * k))
            h = hs[k - 1]
            d = dyn[k] if k < N else zero
            Q = ca.blockcat([[h[:nx, :nx] + d[:nx, :nx], h[:nx, nx:], d[:nx, nx:]],
                             [h[nx:, :nx], h[nx:, nx:], Z],
                             [d[nx:, :nx], Z, d[nx:, nx:]]])
            T = ca.vertcat(J, select(k - 1, w), select(k, w) if k < N else ca.DM(nu, w))
        H = H + ca.diagcat(ca.mtimes(T.T, ca.mtimes(Q, T)), ca.MX(n - w, n - w))
    grad_f = ca.Function("gn_grad_f", [Uv, P], [f, grad], ["x", "p"], ["f", "grad_f_x"])
    hess = ca.Function("gn_hess_lag", [Uv, P, lam_f, lam_g], [ca.triu(lam_f * H)],
                       ["x", "p", "lam_f", "lam_g"], ["triu_hess_gamma_x_x"])
    full = ca.Function("gn_hessian", [Uv, P], [H], ["x", "p"], ["hess_f_x_x"])
    oracle = ca.Function("gn_oracle", [Uv, P], [f, grad, H], ["x", "p"], ["f", "grad", "H"])
    compiled = False
    if compile_stages:
        ext = compiled_functions([grad_f, hess])
        if ext is not None:
            grad_f, hess, compiled = ext["gn_grad_f"], ext["gn_hess_lag"], True
    return GaussNewton(grad_f, hess, full, compiled, oracle)


def rollout_gradient(F: ca.Function, stage_cost: ca.Function, N: int) -> ca.Function:
    """``(x, p) -> (f, grad)``: the single-shooting cost of :func:`gauss_newton` and its
    gradient by reverse mode (adjoints) over the rollout.

    An MX graph calling ``F`` and ``l`` ``N`` times each; CasADi's reverse derivative
    calls their adjoint functions (each generated once) backwards along it. On the fish
    about five evaluations of the cost, against the stage Jacobians (18 + 3 directions a
    stage) that the forward sensitivities of :func:`gauss_newton` need: what an SQP step
    that keeps its Hessian costs.
    """
    nx, nu, npar = F.size1_in(0), F.size1_in(1), F.size1_in(2)
    layout = Layout(nx, nu, npar, N, False, na=stage_cost.size1_in(3))
    Uv, P = ca.MX.sym("x", nu * N), ca.MX.sym("p", layout.size)
    v = layout.unpack(P)
    xk, alpha, pm = v["x0"], v["alpha"], v["p_stage"]
    f = 0
    for k in range(N):
        uk = Uv[k * nu:(k + 1) * nu]
        xk = F(xk, uk, pm[:, k])
        f = f + stage_cost(xk, uk, pm[:, k], alpha)
    return ca.Function("rollout_gradient", [Uv, P], [f, ca.gradient(f, Uv)], ["x", "p"],
                       ["f", "grad"])




CONVEX_DELTA = 1e-8
"""Smallest pivot of :func:`convexified`, relative to the largest diagonal entry."""


def convexified(H: ca.SX, delta: float = CONVEX_DELTA, scaled: bool = False) -> ca.SX:
    """A positive definite modification of the symmetric (dense) ``H``: ``L D L^T`` from the
    modified Cholesky factorisation of Gill, Murray and Wright (1981; Nocedal and Wright,
    *Numerical Optimization*, 2nd ed., Algorithm 3.4 without pivoting).

    Each pivot is ``d_j = max(|c_jj|, theta_j^2 / beta^2, delta)`` with ``theta_j`` the
    largest entry below it and ``beta^2 = max(gamma, xi / sqrt(n^2 - 1), eps)`` (``gamma``,
    ``xi``: largest diagonal and off-diagonal magnitudes), so the factor's entries stay
    bounded. Where ``H`` is positive definite enough the result is ``H`` itself; where
    the metric terms make it indefinite (O1, O2 are concave in places) the negative
    curvature is flipped instead of kept, so a QP step is a descent step. Written out in
    SX (``n^3 / 6`` operations): no iteration, no failure flag, compiled with the rest of
    an SQP step. Its eigen-decomposition alternative (eigen-clip by Jacobi sweeps) costs
    several times as much per Hessian.

    With ``scaled`` the factorisation is of the Jacobi-scaled ``S H S``,
    ``S = diag(|H_ii|)^(-1/2)`` (unit diagonal magnitudes), and the result scaled back.
    The factorisation is not scale invariant: on the fish, whose Hessian diagonal spans
    0.07 to 4000 (the inputs have different units), the unscaled one modifies the stiff
    directions so much that the SQP stops 1e-4 (relative) short of IPOPT's objective;
    scaled, it converges in 3-5 steps to within 1e-7, like an eigenvalue flip.
    """
    if scaled:
        n = H.shape[0]
        dg = ca.fabs(ca.diag(H))
        floor = 1e-12 * ca.mmax(dg)
        sc = ca.if_else(floor > 0, 1 / ca.sqrt(ca.fmax(dg, floor)), 1)  # H = 0: unscaled
        M = convexified(H * ca.mtimes(sc, sc.T), delta)
        return M * ca.mtimes(1 / sc, (1 / sc).T)
    n = H.shape[0]
    A = [[H[i, j] for j in range(n)] for i in range(n)]
    gamma = ca.fabs(A[0][0])
    for i in range(1, n):
        gamma = ca.fmax(gamma, ca.fabs(A[i][i]))
    xi = ca.SX(0)
    for i in range(n):
        for j in range(i):
            xi = ca.fmax(xi, ca.fabs(A[i][j]))
    beta2 = ca.fmax(ca.fmax(gamma, xi / np.sqrt(max(n * n - 1.0, 1.0))), 1e-12)
    dmin = delta * ca.fmax(gamma, 1e-12)
    L = [[ca.SX(0)] * n for _ in range(n)]
    d = [None] * n
    for j in range(n):
        cjj = A[j][j]
        for s in range(j):
            cjj = cjj - d[s] * L[j][s] ** 2
        col = []
        for i in range(j + 1, n):
            cij = A[i][j]
            for s in range(j):
                cij = cij - d[s] * L[i][s] * L[j][s]
            col.append(cij)
        theta = ca.SX(0)
        for cij in col:
            theta = ca.fmax(theta, ca.fabs(cij))
        d[j] = ca.fmax(ca.fmax(ca.fabs(cjj), theta**2 / beta2), dmin)
        for k, i in enumerate(range(j + 1, n)):
            L[i][j] = col[k] / d[j]
        L[j][j] = ca.SX(1)
    Lm = ca.SX(n, n)
    for i in range(n):
        for j in range(i + 1):
            Lm[i, j] = L[i][j]
    return ca.mtimes([Lm, ca.diag(ca.vertcat(*d)), Lm.T])
