"""A peer in the loop: the same model through ``symident`` and both answers side by side.

``symident`` (S. Beyer, MIT licence; ``pip install -e ".[crosscheck]"``) computes the
rank of the observability-identifiability matrix over finite fields, certifies its Lie
order and reconstructs the non-identifiable directions (Lie symmetries). This module
hands it the very system :func:`obsanalysis.symbolic.derivation.derive` analysed and
compares

* the **generic rank** (not with unknown inputs, whose derivative chains make our matrix
  wider than the peer's),
* the **per-variable verdicts** (the peer's: a coordinate is identifiable iff no
  non-identifiable direction moves it; a coordinate the peer drops because it appears
  nowhere is not identifiable),
* the **symmetry directions**: their number and, where both give closed forms, their
  span at a random rational point.

The system handed over: the states; the identified parameters as the peer's unknown
parameters; the other parameters at their values (exact rationals, substituted, so both
tools see the same numbers); inputs held constant as the peer's ``fixed`` (known)
symbols, time-varying inputs (``--input-derivatives``) as its ``known_inputs``; unknown
inputs as its ``unknown_inputs``; ``atan2(a, b)`` as ``atan(a/b)`` (equal up to a locally
constant multiple of pi, so with the same derivatives). The peer runs with its default
``positive=True`` (coordinates taken positive, an open set, which leaves generic ranks
alone; it lets the peer take square roots such as a range). Every name is replaced by a
neutral one (``v0, v1, ...``) on the way in and mapped back on the way out, so no name of
a model can mean something else to the peer.

Our answer and the peer's disagree when a compared item differs; where the peer says its
rank is only a lower bound and ours is larger, the items that follow from the rank are
inconclusive, not a disagreement.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import sympy as sp

from ..errors import InputError

INSTALL_HINT = 'the cross-check needs symident: pip install -e ".[crosscheck]"'
PEER_TIMEOUT_S = 120.0     # the peer's reconstruction time limit (its own control setting)


def available() -> bool:
    try:
        import symident  # noqa: F401
    except ImportError:
        return False
    return True


def peer_version() -> str:
    import symident

    return getattr(symident, "__version__", "?")


# -- the model handed over ----------------------------------------------------------------

@dataclass(frozen=True)
class PeerModel:
    odes: dict
    observables: dict
    kwargs: dict
    names: dict          # peer name -> our name
    symbols: dict        # peer name -> our Symbol
    described: str


def _peer_str(e) -> str:
    return sp.sstr(e, order="none")


def peer_model(model, identified=(), input_derivatives: bool = False) -> PeerModel:
    """The peer's form of ``model`` (see the module docstring)."""
    identified = {p.name if hasattr(p, "name") else str(p) for p in identified}
    unknown = set(getattr(model, "unknown_inputs", ()))
    known_inputs = [u for u in model.inputs if u.name not in unknown]
    unknown_inputs = [u for u in model.inputs if u.name in unknown]
    ident = [p for p in model.parameters if p.name in identified]
    sub = {p: sp.Rational(v) if not isinstance(v, sp.Basic) else v
           for p, v in model.parameter_substitution().items() if p.name not in identified}
    ours = [*model.states, *ident, *known_inputs, *unknown_inputs]
    rename = {s: sp.Symbol(f"v{i}", real=True) for i, s in enumerate(ours)}
    names = {rename[s].name: s.name for s in ours}
    symbols = {rename[s].name: s for s in ours}

    def conv(e):
        e = sp.sympify(e).xreplace(sub).xreplace(rename)
        # atan2(a, b) = atan(a/b) + a locally constant multiple of pi: the same derivatives
        # (the peer's rational engine takes atan, not atan2)
        e = e.replace(lambda a: isinstance(a, sp.atan2), lambda a: sp.atan(a.args[0] / a.args[1]))
        return _peer_str(e)

    odes = {rename[x].name: conv(fx) for x, fx in zip(model.states, model.f)}
    obs = {f"y{j}": conv(h) for j, h in enumerate(model.h)}
    kw = {}
    if known_inputs:
        key = "known_inputs" if input_derivatives else "fixed"
        kw[key] = [rename[u].name for u in known_inputs]
    if unknown_inputs:
        kw["unknown_inputs"] = [rename[u].name for u in unknown_inputs]
    how = ("time-varying known inputs" if input_derivatives else "inputs held constant") \
        if known_inputs else "no known inputs"
    described = (f"{len(model.states)} states, {len(ident)} identified parameter(s), {how}"
                 + (f", {len(unknown_inputs)} unknown input(s)" if unknown_inputs else ""))
    return PeerModel(odes, obs, kw, names, symbols, described)


# -- the peer's answer ----------------------------------------------------------------------

@dataclass(frozen=True)
class PeerAnswer:
    rank: int | None
    dim: int | None
    status: str                      # "proven", "verified", "lower bound", ...
    why: str
    coordinates: tuple               # our names
    nonidentifiable: frozenset       # our names moved by some direction
    directions: tuple                # per direction: {our name: our expression} or None
    supports: tuple                  # per direction: our names
    lie_order: int | None
    lie_certified: bool | None
    seconds: float
    version: str
    error: str | None = None


def run_peer(model, identified=(), input_derivatives: bool = False, *, reconstruct=True,
             timeout: float = PEER_TIMEOUT_S) -> PeerAnswer:
    """Run ``symident.detect`` on ``model`` (as :func:`peer_model` hands it over)."""
    if not available():
        raise InputError(INSTALL_HINT)
    import symident as si

    pm = peer_model(model, identified, input_derivatives)
    t0 = time.perf_counter()
    try:
        m = si.Model(pm.odes, pm.observables, **pm.kwargs)
        res = si.detect(m, reconstruct=reconstruct, positive=True,
                        control=si.reconst_control(timeout=timeout))
    except Exception as e:   # noqa: BLE001 - the peer's own refusal is an answer to report
        return PeerAnswer(None, None, "error", "", (), frozenset(), (), (), None, None,
                          time.perf_counter() - t0, peer_version(),
                          f"{type(e).__name__}: {str(e).splitlines()[0] if str(e) else ''}")
    secs = time.perf_counter() - t0
    info = res.info or {}
    back = pm.names
    coords = tuple(back.get(c, c) for c in info.get("coordinates", ()))
    supports, dirs, moved = [], [], set()
    for s in res.symmetries:
        sup = tuple(back.get(c, c) for c in (s.get("support") or ()))
        supports.append(sup)
        moved.update(sup)
        gen = s.get("generator")
        dirs.append(None if gen is None else {back.get(k, k): _rename_text(v, pm)
                                              for k, v in gen.items()})
    rs = info.get("rank_status") or {}
    return PeerAnswer(res.rank, res.dim, rs.get("status") or "?", rs.get("why") or "",
                      coords, frozenset(moved), tuple(dirs), tuple(supports),
                      info.get("lie_order_used"), info.get("lie_certified"), secs,
                      peer_version())


def _rename_text(text, pm: PeerModel):
    """A generator component (peer names) as an expression in our symbols, through the
    model file's whitelisted parser (never eval); None if it does not parse."""
    from ..models.modelfile import parse_expression

    try:
        return parse_expression(str(text).replace("^", "**"), pm.symbols, "peer generator")
    except InputError:
        return None


# -- the comparison ----------------------------------------------------------------------------

@dataclass
class Comparison:
    rows: list = field(default_factory=list)   # (item, ours, peer, status)
    ours_s: float | None = None
    peer: PeerAnswer | None = None
    described: str = ""
    notes: list = field(default_factory=list)

    @property
    def disagreements(self) -> list:
        return [r for r in self.rows if r[3] == "DISAGREE"]

    @property
    def inconclusive(self) -> list:
        return [r for r in self.rows if r[3] == "inconclusive"]

    @property
    def agree(self) -> bool | None:
        """True: every compared item agrees; False: some item differs; None: the peer
        failed or everything it said is inconclusive."""
        if self.peer is None or self.peer.error:
            return None
        if self.disagreements:
            return False
        return True if any(r[3] == "agree" for r in self.rows) else None

    @property
    def verdict(self) -> str:
        if self.peer is not None and self.peer.error:
            return f"not compared: the peer failed ({self.peer.error})"
        if self.agree is False:
            return f"DISAGREE on {', '.join(r[0] for r in self.disagreements)}"
        if self.inconclusive:
            return ("agree on every item compared; inconclusive: "
                    + ", ".join(r[0] for r in self.inconclusive))
        return "agree"


def _our_vectors(st, names):
    from ..models.modelfile import parse_expression

    out = []
    syms = {n: sp.Symbol(n, real=True) for n in names}
    for d in st.directions:
        try:
            out.append({k: parse_expression(v, syms, "direction") for k, v in d.vector.items()})
        except InputError:
            return None
    return out


def _span_equal(ours, theirs, coords, rng_seed=0):
    """Whether the two lists of vector fields span the same space at a random rational
    point (exact arithmetic)."""
    import random

    rnd = random.Random(rng_seed)
    free = set()
    for v in [*ours, *theirs]:
        for e in v.values():
            free |= {s.name for s in sp.sympify(e).free_symbols}
    point = {sp.Symbol(n, real=True): sp.Rational(rnd.randint(-10**6, 10**6),
                                                  rnd.randint(1, 997)) for n in free}

    def mat(vs):
        return sp.Matrix([[sp.sympify(v.get(c, 0)).xreplace(point) for c in coords]
                          for v in vs]) if vs else sp.zeros(0, len(coords))

    A, B = mat(ours), mat(theirs)
    if any(not e.is_Rational for e in [*A, *B]):
        return None
    ra, rb = A.rank(), B.rank()
    return ra == rb == (A.col_join(B).rank() if ra else 0)


def compare(d, peer: PeerAnswer) -> Comparison:
    """Our :class:`Derivation` ``d`` against the peer's answer (module docstring)."""
    st, aug = d.structure, d.augmented
    cmp = Comparison(peer=peer, ours_s=d.timing.get("total_s"))
    if peer.error:
        return cmp
    unknown = bool(aug.unknown)
    lower = peer.status == "lower bound"
    ours_rank = f"{st.rank} of {st.n}"
    if unknown:
        cmp.rows.append(("generic rank", ours_rank + " (with unknown-input derivatives)",
                         f"{peer.rank} of {peer.dim}", "not compared"))
        rank_status = "not compared"
    else:
        if peer.rank == st.rank and peer.dim == st.n:
            rank_status = "agree"
        elif lower and peer.dim == st.n and peer.rank is not None and peer.rank < st.rank:
            rank_status = "inconclusive"
        else:
            rank_status = "DISAGREE"
        cmp.rows.append(("generic rank", ours_rank, f"{peer.rank} of {peer.dim} "
                         f"({peer.status})", rank_status))
    how = "auto" if st.auto else "given"
    cert = {True: "certified", False: "not certified", None: "?"}[peer.lie_certified]
    cmp.rows.append(("order", f"{st.order} ({how})", f"Lie order {peer.lie_order} ({cert})",
                     "info"))
    if not st.auto and rank_status == "DISAGREE" and peer.rank is not None and \
            peer.rank > st.rank:
        cmp.notes.append(f"our order {st.order} was given, not chosen: a larger --order (or "
                         "--order auto) may raise our rank")
    coords = set(peer.coordinates)
    chain = {s.name for ch in aug.chains for s in ch}
    for name, ok in st.observable.items():
        word = "observable" if ok else "not observable"
        if name in chain and not any(name == ch[0].name for ch in aug.chains):
            continue
        if any(name == ch[0].name for ch in aug.chains):
            cmp.rows.append((name, word, "(unknown input: no verdict)", "not compared"))
            continue
        if name in coords:
            p_ok = name not in peer.nonidentifiable
            pw = "identifiable" if p_ok else "not identifiable"
        else:
            p_ok, pw = False, "not identifiable (absent from its coordinates)"
        if p_ok == ok:
            status = "agree"
        elif lower and ok and not p_ok:
            status = "inconclusive"
        else:
            status = "DISAGREE"
        cmp.rows.append((name, word, pw, status))
    n_ours, n_peer = st.kernel_dim, len(peer.directions)
    dstat = "not compared" if unknown else rank_status
    ours_dirs = _our_vectors(st, [s.name for s in aug.variables])
    theirs = [v for v in peer.directions if v is not None]
    ok_forms = (ours_dirs is not None and st.directions_complete and len(theirs) == n_peer
                and all(e is not None for v in theirs for e in v.values()))
    text_ours = "; ".join(_fmt_vec(v) for v in st.directions)
    if n_ours > len(st.directions):
        text_ours += ("; " if text_ours else "") + \
            f"{n_ours - len(st.directions)} without closed form"
    text_ours = text_ours or "none"
    text_peer = "; ".join(_fmt_peer(v, s) for v, s in zip(peer.directions, peer.supports)) \
        or "none"
    if dstat == "agree" and n_ours == n_peer and n_ours and ok_forms:
        coord_order = [s.name for s in aug.variables if s.name in coords or True]
        eq = _span_equal(ours_dirs, theirs, coord_order)
        dstat = "agree" if eq else ("DISAGREE" if eq is False else "not compared")
    elif dstat == "agree" and n_ours and not ok_forms:
        dstat = "agree (count; no closed form on one side)"
    cmp.rows.append((f"directions ({n_ours} / {n_peer})", text_ours, text_peer,
                     "agree" if dstat.startswith("agree") else dstat))
    return cmp


def _fmt_vec(direction) -> str:
    parts = [f"{k}: {v}" for k, v in direction.vector.items() if v not in ("0", 0)]
    return "{" + ", ".join(parts) + "}"


def _fmt_peer(vec, support) -> str:
    if vec is None:
        return "support " + ", ".join(support)
    return "{" + ", ".join(f"{k}: {v}" for k, v in vec.items() if v != 0) + "}"


def crosscheck(d, *, reconstruct: bool = True, timeout: float = PEER_TIMEOUT_S) -> Comparison:
    """Run the peer on the system of the derivation ``d`` and compare (module docstring)."""
    aug = d.augmented
    original = aug.original
    peer = run_peer(original, aug.identified, d.input_derivatives, reconstruct=reconstruct,
                    timeout=timeout)
    cmp = compare(d, peer)
    cmp.described = peer_model(original, aug.identified, d.input_derivatives).described
    return cmp


def render(cmp: Comparison) -> str:
    """The side-by-side text of a comparison."""
    p = cmp.peer
    lines = [f"cross-check with symident {p.version if p else '?'} (same system: "
             f"{cmp.described})"]
    if p is not None and p.error:
        lines.append(f"  the peer failed: {p.error}")
        lines.append(f"verdict: {cmp.verdict}")
        return "\n".join(lines) + "\n"
    w0 = max([len(r[0]) for r in cmp.rows] + [4])
    w1 = max([len(str(r[1])) for r in cmp.rows] + [11])
    w1 = min(w1, 48)
    w2 = min(max([len(str(r[2])) for r in cmp.rows] + [8]), 48)
    lines.append(f"  {'':{w0}}  {'obsanalysis':{w1}}  {'symident':{w2}}  ")
    for item, ours, theirs, status in cmp.rows:
        lines.append(f"  {item:{w0}}  {str(ours):{w1}}  {str(theirs):{w2}}  {status}")
    ours_t = f"{cmp.ours_s:.2f} s" if cmp.ours_s is not None else "?"
    lines.append(f"  {'time':{w0}}  {ours_t:{w1}}  {p.seconds:.2f} s")
    lines += [f"  note: {n}" for n in cmp.notes]
    lines.append(f"verdict: {cmp.verdict}")
    return "\n".join(lines) + "\n"


def to_dict(cmp: Comparison) -> dict:
    p = cmp.peer
    return {"peer": "symident", "version": p.version if p else None,
            "system": cmp.described, "agree": cmp.agree, "verdict": cmp.verdict,
            "rows": [{"item": a, "obsanalysis": str(b), "symident": str(c), "status": s}
                     for a, b, c, s in cmp.rows],
            "seconds": {"obsanalysis": cmp.ours_s, "symident": p.seconds if p else None},
            "notes": list(cmp.notes), "peer_error": p.error if p else None}


__all__ = ["Comparison", "PeerAnswer", "available", "compare", "crosscheck", "peer_model",
           "render", "run_peer", "to_dict"]
