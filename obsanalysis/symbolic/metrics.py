"""The position block O_p and its closed-form observability metrics, eqs. (10)-(16), (21).

With ``O_p = [[x_r, y_r], [v_xr, v_yr]]`` (rows ``grad_p L^0 h`` and ``grad_p L^1 h`` of
the range output ``h = ||X_r||^2 / 2``), write ``X = (x_r, y_r)``, ``V = (v_xr, v_yr)``:

* ``det(O_p) = x_r v_yr - y_r v_xr``                                     (13)
* ``det(O_p) = ||V|| ||X|| sin(theta)``, theta the angle from X to V      (15)
* ``C^-1 = 2 |det| / (||X||^2 + ||V||^2 + Gamma)``                       (16)
  with ``Gamma^2 = ||X||^4 + 2 ||X||^2 ||V||^2 cos(2 theta) + ||V||^4``
  ``= (||X||^2 - ||V||^2)^2 + 4 (X . V)^2`` (a sum of squares, so no round-off
  can make it negative in generated code)
* ``C^-1`` in the ratio ``gamma = ||X|| / ||V||``                          (12)
* ``C^-1 = sigma_min / sigma_max`` of O_p (definition)
* ``O1 = -C^-1``, ``O2 = -det(O_p)^2``                                    (14)
"""

from __future__ import annotations

from dataclasses import dataclass
from fractions import Fraction
from functools import lru_cache

import sympy as sp

from ..errors import ModelError
from ..model import Model
from .lie import lie_derivatives
from .precision import DPS


def position_block(model: Model) -> sp.Matrix:
    """O_p of eq. (10) (eq. 21 for the fish), derived from the model, not typed in.

    Rows are ``grad L^0 h_r`` and ``grad L^1 h_r`` of the range output ``h_r`` restricted
    to the two position columns. The metrics below assume ``h_r = ||X_r||^2/2``
    (plus terms in measured states, e.g. ``z_r^2/2`` for the fish), as the paper does.
    """
    if model.position is None or model.range_output is None:
        raise ModelError(f"model {model.name!r} declares no position states and range output")
    lie = lie_derivatives(model, 1)
    r, (i, j) = model.range_output, model.position
    return sp.Matrix([[g[r, i], g[r, j]] for g in lie.gradients])


def _entries(Op: sp.Matrix):
    return Op[0, 0], Op[0, 1], Op[1, 0], Op[1, 1]


def det_Op(Op: sp.Matrix) -> sp.Expr:
    """``det(O_p) = x_r v_yr - y_r v_xr`` (eq. 13)."""
    x, y, vx, vy = _entries(Op)
    return sp.expand(x * vy - y * vx)


def gamma_sq(Op: sp.Matrix) -> sp.Expr:
    """``Gamma^2 = (||X||^2 - ||V||^2)^2 + 4 (X.V)^2``, the radicand of eq. (16)."""
    x, y, vx, vy = _entries(Op)
    return (x**2 + y**2 - vx**2 - vy**2) ** 2 + 4 * (x * vx + y * vy) ** 2


def inv_cond(Op: sp.Matrix) -> sp.Expr:
    """Inverse condition number ``C^-1`` of O_p in the Cartesian form of eq. (16)."""
    x, y, vx, vy = _entries(Op)
    return 2 * sp.Abs(det_Op(Op)) / (x**2 + y**2 + vx**2 + vy**2 + sp.sqrt(gamma_sq(Op)))


def inv_cond_eq12(Op: sp.Matrix) -> sp.Expr:
    """``C^-1`` as the paper writes it in eq. (12), via gamma = ||X||/||V|| and theta."""
    x, y, vx, vy = _entries(Op)
    g = sp.sqrt(x**2 + y**2) / sp.sqrt(vx**2 + vy**2)
    th = theta(Op)
    return 2 * g * sp.Abs(sp.sin(th)) / (g**2 + 1 + sp.sqrt(g**4 + 2 * g**2 * sp.cos(2 * th) + 1))


def inv_cond_eq16(Op: sp.Matrix) -> sp.Expr:
    """``C^-1`` in the polar form of eq. (16), via ||X||, ||V|| and theta."""
    x, y, vx, vy = _entries(Op)
    X, V, th = sp.sqrt(x**2 + y**2), sp.sqrt(vx**2 + vy**2), theta(Op)
    G = sp.sqrt(X**4 + 2 * (V * X) ** 2 * sp.cos(2 * th) + V**4)
    return 2 * V * X * sp.Abs(sp.sin(th)) / (X**2 + V**2 + G)


def theta(Op: sp.Matrix) -> sp.Expr:
    """The angle from X_r to V_r, ``atan2(v_yr, v_xr) - atan2(y_r, x_r)``.

    The paper (after eq. 11) writes ``theta = beta - alpha`` with ``x_r = ||X|| sin(alpha)``;
    that angle is the negative of this one, which flips the sign of eq. (15) and leaves
    ``|sin(theta)|`` in (12), (16) and ``sin^2`` in O2 unchanged.
    """
    x, y, vx, vy = _entries(Op)
    return sp.atan2(vy, vx) - sp.atan2(y, x)


def det_eq15(Op: sp.Matrix) -> sp.Expr:
    """``||V|| ||X|| sin(theta)`` (eq. 15), theta from :func:`theta`."""
    x, y, vx, vy = _entries(Op)
    return sp.sqrt(x**2 + y**2) * sp.sqrt(vx**2 + vy**2) * sp.sin(theta(Op))


def cost_metrics(Op: sp.Matrix) -> dict[str, sp.Expr]:
    """The NMPC costs of eq. (14) that come from O_p: ``O1 = -C^-1`` and ``O2 = -det^2``."""
    return {"O1": -inv_cond(Op), "O2": -det_Op(Op) ** 2}


def metric_set(Op: sp.Matrix) -> dict[str, sp.Expr]:
    """``det(O_p)`` (13), ``C^-1`` (16) and the costs of :func:`cost_metrics`, each built
    once: ``{"det", "inv_cond", "O1", "O2"}`` (what ``derive`` reports)."""
    det, inv = det_Op(Op), inv_cond(Op)
    return {"det": det, "inv_cond": inv, "O1": -inv, "O2": -det**2}


def position_block_from_lie(model: Model, lie) -> sp.Matrix:
    """O_p (eq. 10 / 21) from an already computed :class:`~obsanalysis.symbolic.lie.LieResult`."""
    if model.position is None or model.range_output is None:
        raise ModelError(f"model {model.name!r} declares no position states and range output")
    r, (i, j) = model.range_output, model.position
    return sp.Matrix([[g[r, i], g[r, j]] for g in lie.gradients[:2]])


# -- verification of the identities (12) = (16) = sigma_min/sigma_max and (15) ----------

IDENTITY_TOL = 1e-35    # a discrepancy below this (relative to 1) counts as equal


@dataclass(frozen=True)
class IdentityCheck:
    """One identity: its name, the equations it links, how it was checked and the result.

    ``method`` is ``"symbolic"`` when SymPy proved it on a generic O_p (entries four free
    real symbols) and ``"numeric"`` otherwise; ``max_discrepancy`` is always the largest
    absolute difference found at ``points`` random points of the given O_p at
    :data:`.precision.DPS` digits.
    """

    name: str
    equation: str
    method: str
    max_discrepancy: float
    points: int
    holds: bool


@dataclass(frozen=True)
class IdentityReport:
    """The checks of :func:`verify_identities`; ``holds`` is True when every one holds."""

    checks: tuple

    @property
    def holds(self) -> bool:
        return all(c.holds for c in self.checks)

    def as_dict(self) -> dict:
        return {c.name: {"equation": c.equation, "method": c.method,
                         "max_discrepancy": c.max_discrepancy, "points": c.points,
                         "holds": c.holds} for c in self.checks}


def _generic_Op():
    x, y, vx, vy = sp.symbols("x_r y_r v_xr v_yr", real=True)
    return sp.Matrix([[x, y], [vx, vy]])


def _polar_symbols(Op):
    """Replace ||X||, ||V|| (and their squares) by positive symbols, the angle by ``th``."""
    x, y, vx, vy = _entries(Op)
    Xs, Vs = sp.symbols("Xn Vn", positive=True)
    th = sp.Symbol("theta", real=True)
    rep = {sp.sqrt(x**2 + y**2): Xs, sp.sqrt(vx**2 + vy**2): Vs,
           x**2 + y**2: Xs**2, vx**2 + vy**2: Vs**2,
           sp.atan2(vy, vx): th + sp.atan2(y, x)}
    pairs = ((x**2, y**2, Xs**2), (vx**2, vy**2, Vs**2))

    def fold(a):  # x^2 + y^2 -> ||X||^2 inside larger sums too (cheaper than subs)
        for p, q, r in pairs:
            if p in a.args and q in a.args:
                a = a - p - q + r
        return a

    def to_polar(e):
        return e.xreplace(rep).replace(lambda a: a.is_Add, fold)

    return to_polar, Xs, Vs, th


@lru_cache(maxsize=1)
def symbolic_proofs() -> dict[str, bool]:
    """:func:`prove_identities`, kept in the user cache (``proofs/``) by a hash of this
    module's source and the SymPy version: the proofs are about a generic O_p, the same for
    every model, and would be a visible part of every ``derive`` otherwise. An entry that is damaged
    or not a verdict for every identity is recomputed."""
    import sys

    from ..diskcache import DiskCache, digest, source_hash, user_cache_root

    store = DiskCache(user_cache_root() / "proofs")
    key = digest("symbolic_proofs", source_hash(sys.modules[__name__]), sp.__version__)
    hit = store.get_json("identities", key)
    names = {name for name, _ in IDENTITIES}
    if isinstance(hit, dict) and set(hit) == names and all(type(v) is bool
                                                           for v in hit.values()):
        return hit
    out = prove_identities()
    store.put_json("identities", key, out)
    return out


def prove_identities() -> dict[str, bool]:
    """Cheap symbolic proofs on a generic O_p (no blanket simplify; a few ms each).

    * ``eq15``: ``expand_trig`` of ``||X|| ||V|| sin(atan2(v_yr,v_xr) - atan2(y_r,x_r))``
      is exactly ``x_r v_yr - y_r v_xr`` (13).
    * ``eq12_eq16``: with ``||X|| = gamma ||V||`` and ``||V|| > 0``, (12) and the polar (16)
      have the same ``factor_terms`` normal form (the factor ``||V||^2`` cancels).
    * ``cartesian_eq16``: the polar (16) equals the Cartesian form used in code, because
      ``||X|| ||V|| |sin theta| = |det|`` (eq15) and ``cos 2theta = 1 - 2 sin^2 theta`` turn its
      radicand into ``(||X||^2 + ||V||^2)^2 - 4 det^2``, which equals ``gamma_sq`` (Lagrange's
      identity, checked by expansion).
    * ``eq16_svd``: the characteristic polynomial of ``O_p^T O_p`` is
      ``lambda^2 - s lambda + det^2`` with ``s = ||X||^2 + ||V||^2``, so
      ``sigma_min/sigma_max = sqrt(lambda_-/lambda_+) = 2|det| / (s + sqrt(s^2 - 4 det^2))``,
      which is the Cartesian form once ``s^2 - 4 det^2 = gamma_sq``.
    """
    Op = _generic_Op()
    d, s = det_Op(Op), sum(e**2 for e in Op)
    to_polar, Xs, Vs, th = _polar_symbols(Op)
    out = {}
    out["eq15"] = sp.expand(sp.expand_trig(det_eq15(Op)) - d) == 0
    a = to_polar(inv_cond_eq12(Op))
    b = to_polar(inv_cond_eq16(Op))
    g = sp.Symbol("gamma", positive=True)  # gamma = ||X|| / ||V||, so ||X|| = gamma ||V||
    ag, bg = (sp.factor_terms(sp.expand(e.xreplace({Xs: g * Vs}))) for e in (a, b))
    out["eq12_eq16"] = a.free_symbols <= {Xs, Vs, th} and sp.expand(ag - bg) == 0
    D = sp.Symbol("D", real=True)
    b2 = b.xreplace({sp.cos(2 * th): 1 - 2 * sp.sin(th) ** 2}).xreplace(
        {sp.Abs(sp.sin(th)): sp.Abs(D) / (Xs * Vs), sp.sin(th): D / (Xs * Vs)})
    cart = 2 * sp.Abs(D) / (Xs**2 + Vs**2 + sp.sqrt(sp.expand((Xs**2 + Vs**2) ** 2 - 4 * D**2)))
    lagrange = sp.expand(gamma_sq(Op) - (s**2 - 4 * d**2)) == 0
    form = sp.expand(inv_cond(Op) - 2 * sp.Abs(d) / (s + sp.sqrt(gamma_sq(Op)))) == 0
    polar_ok = sp.factor_terms(b2.replace(
        lambda e: e.is_Pow and e.exp == sp.S.Half, lambda e: sp.sqrt(sp.expand(e.base)))) == cart
    out["cartesian_eq16"] = bool(out["eq15"] and lagrange and form and polar_ok)
    lam = sp.Symbol("lambda")
    charpoly = (Op.T * Op).charpoly(lam).as_expr()
    out["eq16_svd"] = bool(lagrange and form
                           and sp.expand(charpoly - (lam**2 - s * lam + d**2)) == 0)
    return out


IDENTITIES = (
    ("eq12_eq16", "C^-1 (12) = C^-1 (16)"),
    ("eq16_svd", "C^-1 (16) = sigma_min / sigma_max of O_p"),
    ("cartesian_eq16", "C^-1 Cartesian (code) = C^-1 polar (16)"),
    ("eq15", "det(O_p) (13) = ||V_r|| ||X_r|| sin(theta) (15)"),
)


def _paper_forms():
    """The entries of the generic O_p and the paper's forms (12), (16) polar and (15) on it:
    a model's forms are these with its entries substituted."""
    Op = _generic_Op()
    return tuple(Op), (inv_cond_eq12(Op), inv_cond_eq16(Op), det_eq15(Op))


def _numeric_discrepancies(Op: sp.Matrix, n_points: int, seed: int, fixed=None,
                           forms=None) -> dict[str, float]:
    """Largest differences between the forms at random points, :data:`.precision.DPS` digits.

    The model's own expressions (O_p's entries, the Cartesian ``C^-1`` and the expanded
    ``det(O_p)`` that ``derive`` shows and code generation compiles) are evaluated at each
    point, node by node at 50 digits (:class:`obsanalysis.symbolic.taylor.Evaluator`, no code
    printing); the paper's forms (12), polar (16) and (15) are functions of the four
    entries only, so they are evaluated on the generic O_p at the entries' values (the
    same numbers as building them from the model's entries, without the cost of SymPy
    re-simplifying atan2 and sqrt of those entries). ``fixed`` (symbol -> exact value, e.g.
    the parameters) are not drawn; ``forms`` are the model's ``C^-1`` and ``det(O_p)`` if
    already built (:func:`metric_set`).
    """
    import mpmath
    import numpy as np

    from .taylor import Ctx, Evaluator, Real, Resample

    fixed = dict(fixed or {})
    syms = sorted(Op.free_symbols - set(fixed), key=lambda s: s.name)
    own = [*Op, *(forms if forms is not None else (inv_cond(Op), det_Op(Op)))]
    entries, paper = _paper_forms()
    field = Real()
    rng = np.random.default_rng(seed)
    worst = {name: 0.0 for name, _ in IDENTITIES}
    done = tries = 0
    with mpmath.workdps(DPS):
        known = {s: field.const(Fraction(int(sp.Rational(v).p), int(sp.Rational(v).q)))
                 for s, v in fixed.items()}
        while done < n_points and tries < 20 * n_points:
            tries += 1
            vals = {s: mpmath.mpf(float(rng.uniform(-2, 2))) for s in syms}
            vals.update(known)
            try:
                ev = Evaluator(Ctx(field, 0), vals)
                x, y, vx, vy, c16, d13 = (ev(e) for e in own)
                if min(mpmath.hypot(x, y), mpmath.hypot(vx, vy)) < mpmath.mpf("1e-6"):
                    continue  # (12) needs ||V|| > 0 and theta needs ||X|| > 0
                at = Evaluator(Ctx(field, 0), dict(zip(entries, (x, y, vx, vy))))
                c12, c16p, d15 = (at(e) for e in paper)
            except (Resample, ZeroDivisionError, ValueError):
                continue
            s = mpmath.svd_r(mpmath.matrix([[x, y], [vx, vy]]), compute_uv=False)
            ratio = min(s[0], s[1]) / max(s[0], s[1])
            for k, diff in (("eq12_eq16", c12 - c16p), ("eq16_svd", c16p - ratio),
                            ("cartesian_eq16", c16 - c16p), ("eq15", d13 - d15)):
                worst[k] = max(worst[k], float(abs(diff)))
            done += 1
    if done == 0:
        raise ModelError("O_p vanishes at every random point: the identities cannot be checked")
    return worst, done


def verify_identities(Op: sp.Matrix | None = None, n_points: int = 100, seed: int = 0,
                      symbolic: bool = True, *, fixed=None, forms=None) -> IdentityReport:
    """Check (12) = (16) = sigma_min/sigma_max of O_p and det(O_p) = ||V|| ||X|| sin(theta) (15).

    Parameters
    ----------
    Op : sympy.Matrix, optional
        The position block of a model (eq. 10 / 21), parameters substituted or not; the
        generic ``[[x_r, y_r], [v_xr, v_yr]]`` if omitted.
    n_points : int
        Random points (uniform in [-2, 2] for each free symbol) of the numeric check, at
        :data:`.precision.DPS` digits. Points with ``||X||`` or ``||V||`` below 1e-6 are skipped.
    seed : int
        Seed of the ``numpy.random.Generator`` drawing the points.
    symbolic : bool
        Also run :func:`symbolic_proofs` (cached; valid for every O_p because it proves
        the identities for arbitrary entries).
    fixed : Mapping[Symbol, number], optional
        Exact values of symbols of ``Op`` that are not drawn at random (a model's
        parameters, so that its displayed expressions are the ones checked).
    forms : tuple, optional
        ``(C^-1, det(O_p))`` of ``Op`` if already built (:func:`metric_set`); built here
        otherwise.

    Returns
    -------
    IdentityReport
        One :class:`IdentityCheck` per identity; with the sign convention of :func:`theta`,
        (15) holds with its sign, (12) and (16) with ``|sin theta|``.
    """
    Op = _generic_Op() if Op is None else sp.Matrix(Op)
    if Op.shape != (2, 2):
        raise ModelError(f"O_p must be 2 x 2, not {Op.shape[0]} x {Op.shape[1]}")
    proofs = symbolic_proofs() if symbolic else {}
    worst, done = _numeric_discrepancies(Op, n_points, seed, fixed, forms)
    checks = []
    for name, equation in IDENTITIES:
        proved = proofs.get(name, False)
        checks.append(IdentityCheck(
            name=name, equation=equation, method="symbolic" if proved else "numeric",
            max_discrepancy=worst[name], points=done,
            holds=bool(worst[name] < IDENTITY_TOL)))
    return IdentityReport(tuple(checks))
