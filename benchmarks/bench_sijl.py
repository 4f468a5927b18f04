"""StructuralIdentifiability.jl's benchmark suite: our analysis and symident's in one run.

``python -m benchmarks.bench_sijl [--quick] [--only A,B] [--timeout S]`` runs every model of
``benchmarks/sijl/`` (converted by :mod:`benchmarks.sijl_convert`; the models our format
cannot express are listed in ``benchmarks/sijl/SOURCE.md`` with the reason) as SI.jl poses
it: every parameter identified (``--identify all``), inputs time-varying
(``--input-derivatives``), ``--order auto``, ``--method auto``. Each model runs in a child
process of its own, first ours (``derive``, the complete analysis: verdicts, directions,
rank-loss conditions where symbolic), then the peer's (``symident.detect``, without
reconstruction of closed forms: rank, certified Lie order, which coordinates the
non-identifiable directions move), both timed inside the child after the imports, and the
answers are compared (:func:`obsanalysis.symbolic.peer.compare`: generic rank, per-variable
verdicts, number of directions).

The scale case: the cyclic chain ``x_i' = x_{i+1} - x_i^2/10``, ``y = x_0`` with 300 states
(rank 300 needs order 299) by ``--order auto --method numeric``.

Writes ``benchmarks/results_sijl.json`` and the table between the markers of its section in
``benchmarks/README.md`` (``--quick`` writes ``results_sijl_quick.json`` and leaves the
README alone). ``--quick`` is the CI subset (:data:`QUICK`), a few minutes.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
MODELS = HERE / "sijl"
README = HERE / "README.md"
START, END = "<!-- sijl-table:start -->", "<!-- sijl-table:end -->"
QUICK = ("LV", "SIWR_orig", "Pharm", "Goodwin", "HIV", "SIRC_forced", "LLW", "Lincomp1",
         "MAPK_5out", "NFkB", "HDNL")
CHAIN_N = 300


def chain_model(n: int):
    """The cyclic chain of the module docstring with ``n`` states."""
    import sympy as sp

    from obsanalysis.model import Model

    x = sp.symbols(f"x0:{n}", real=True)
    f = [x[(i + 1) % n] - x[i] ** 2 / 10 for i in range(n)]
    return Model(name=f"chain{n}", states=tuple(x), inputs=(), parameters={},
                 f=sp.Matrix(f), h=sp.Matrix([x[0]]), output_names=("y",))


def one(path: str, timeout: float, peer_on: bool = True) -> dict:
    """The child's work for one model file (or ``chain:N``): both answers and times."""
    from obsanalysis.models import load_model
    from obsanalysis.symbolic import peer
    from obsanalysis.symbolic.derivation import derive

    if path.startswith("chain:"):
        model = chain_model(int(path.split(":")[1]))
        kw = dict(order="auto", method="numeric", max_order=int(path.split(":")[1]))
    else:
        model = load_model(path)
        kw = dict(order="auto", identify="all" if model.parameters else None,
                  input_derivatives=bool(model.inputs))
    out = {"model": Path(path).stem if not path.startswith("chain:") else model.name,
           "states": len(model.states), "parameters": len(model.parameters),
           "inputs": len(model.inputs), "outputs": len(model.h)}
    t0 = time.perf_counter()
    try:
        d = derive(model, timeout=timeout, **kw)
    except Exception as e:   # noqa: BLE001 - a refusal or time-out is a row of the table
        out.update(ours_s=time.perf_counter() - t0, ours_error=f"{type(e).__name__}: {e}")
        return out
    st = d.structure
    out.update(ours_s=time.perf_counter() - t0, rank=st.rank, n=st.n, order=st.order,
               method=st.method, stopping=st.stopping,
               not_observable=sorted(k for k, v in st.observable.items() if not v))
    if not peer_on:
        return out
    aug = d.augmented
    ans = peer.run_peer(aug.original, aug.identified, d.input_derivatives, reconstruct=False)
    out.update(peer_s=ans.seconds, peer_rank=ans.rank, peer_dim=ans.dim,
               peer_status=ans.status, peer_lie_order=ans.lie_order,
               peer_certified=ans.lie_certified, peer_error=ans.error,
               peer_not_identifiable=sorted(ans.nonidentifiable))
    if not ans.error:
        cmp = peer.compare(d, ans)
        out.update(agree=cmp.agree, verdict=cmp.verdict,
                   rows=[[a, str(b), str(c), s] for a, b, c, s in cmp.rows])
    return out


def _child(arg: str, timeout: float, peer_on: bool = True) -> dict:
    cmd = [sys.executable, "-m", "benchmarks.bench_sijl", "--one", arg, "--timeout",
           str(timeout)] + ([] if peer_on else ["--no-peer"])
    env = dict(os.environ, PYTHONPATH=str(HERE.parent))
    t0 = time.perf_counter()
    try:
        p = subprocess.run(cmd, capture_output=True, text=True, timeout=2 * timeout + 60,
                           env=env, cwd=HERE.parent)
    except subprocess.TimeoutExpired:
        return {"model": Path(arg).stem, "error": f"no answer within {2 * timeout + 60:g} s"}
    try:
        return json.loads(p.stdout.strip().splitlines()[-1])
    except (json.JSONDecodeError, IndexError):
        return {"model": Path(arg).stem, "error": (p.stderr.strip().splitlines() or ["?"])[-1],
                "wall_s": time.perf_counter() - t0}


def _t(v):
    return "-" if v is None else f"{v:.2f}"


def table(rows: list[dict]) -> str:
    head = ("| model | states + parameters | outputs | inputs | our rank / order / method "
            "| our time (s) | symident rank / Lie order | symident time (s) | agreement |\n"
            "|---|---|---|---|---|---|---|---|---|")
    lines = [head]
    for r in rows:
        if "error" in r and "ours_s" not in r:
            lines.append(f"| {r['model']} | | | | | | | | error: {r['error']} |")
            continue
        ours = (f"{r['rank']}/{r['n']}, {r['order']}, {r['method']}" if "rank" in r
                else f"error: {r.get('ours_error', '?')}")
        if r.get("peer_error"):
            peer_txt, agree = f"error: {r['peer_error'][:80]}", "not compared"
        elif "peer_rank" in r:
            cert = "certified" if r.get("peer_certified") else "not certified"
            peer_txt = (f"{r['peer_rank']}/{r['peer_dim']} ({r['peer_status']}), "
                        f"{r['peer_lie_order']} ({cert})")
            agree = "yes" if r.get("agree") is True else r.get("verdict", "?")
        else:
            peer_txt, agree = "not run", "-"
        lines.append(f"| {r['model']} | {r['states']} + {r['parameters']} | {r['outputs']} | "
                     f"{r['inputs']} | {ours} | {_t(r.get('ours_s'))} | {peer_txt} | "
                     f"{_t(r.get('peer_s'))} | {agree} |")
    return "\n".join(lines)


SECTION = """## StructuralIdentifiability.jl suite, cross-checked with symident

`python -m benchmarks.bench_sijl` (`benchmarks/bench_sijl.py`): every model of
StructuralIdentifiability.jl's `benchmarking/benchmarks.jl` that our model format can
express (63 of 65; `benchmarks/sijl/SOURCE.md` has the source, the licence note and the two
it cannot, with the reason), as SI.jl poses it (`--identify all`, inputs time-varying,
`--order auto`), our `derive` and `symident.detect` in the same run, each timed inside its
own child process after the imports. Agreement: the same generic rank, the same verdict for
every state and parameter, the same number of non-identifiable directions.

{START}
{END}
"""


def write_readme(text: str, note: str) -> None:
    body = README.read_text() if README.exists() else "# Benchmarks\n"
    if START not in body:
        body = body.rstrip("\n") + "\n\n" + SECTION.format(START=START, END=END)
    a, rest = body.split(START, 1)
    _, b = rest.split(END, 1)
    README.write_text(a + START + "\n" + note + "\n\n" + text + "\n" + END + b)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--only", default=None)
    ap.add_argument("--timeout", type=float, default=300.0)
    ap.add_argument("--one", default=None, help=argparse.SUPPRESS)
    ap.add_argument("--no-peer", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--no-chain", action="store_true", help="leave out the 300-state chain")
    a = ap.parse_args(argv)
    if a.one:
        print(json.dumps(one(a.one, a.timeout, not a.no_peer), default=str))
        return 0
    files = sorted(MODELS.glob("*.toml"), key=lambda p: p.stem.lower())
    if a.only:
        keep = set(a.only.split(","))
        files = [f for f in files if f.stem in keep]
    elif a.quick:
        files = [f for f in files if f.stem in QUICK]
    t0 = time.perf_counter()
    rows = []
    for f in files:
        r = _child(str(f), a.timeout)
        rows.append(r)
        print(f"{r['model']:22s} ours {_t(r.get('ours_s')):>7s} s  peer {_t(r.get('peer_s')):>7s}"
              f" s  {r.get('verdict', r.get('error', r.get('ours_error', '')))}", flush=True)
    chain = None
    if not a.no_chain and not a.only:
        chain = _child(f"chain:{CHAIN_N}", 600.0, peer_on=False)
        print(f"chain{CHAIN_N}: rank {chain.get('rank')} of {chain.get('n')} at order "
              f"{chain.get('order')} in {_t(chain.get('ours_s'))} s", flush=True)
    from benchmarks.common import machine

    res = {"machine": machine(), "quick": a.quick, "models": rows, "chain": chain,
           "total_wall_s": time.perf_counter() - t0}
    out = HERE / ("results_sijl_quick.json" if a.quick or a.only else "results_sijl.json")
    out.write_text(json.dumps(res, indent=1, default=str) + "\n")
    both = [r for r in rows if "peer_rank" in r and not r.get("peer_error") and "rank" in r]
    agree = sum(1 for r in both if r.get("agree") is True)
    print(f"agreement on {agree} of {len(both)} models both tools handle; "
          f"{time.perf_counter() - t0:.0f} s")
    if not (a.quick or a.only):
        note = (f"Run {time.strftime('%Y-%m-%d')}, 2 shared cores: agreement on {agree} of "
                f"{len(both)} models both tools handle.")
        if chain and "rank" in chain:
            note += (f" Scale: the {CHAIN_N}-state cyclic chain (`x_i' = x_(i+1) - x_i^2/10`, "
                     f"`y = x_0`) by `--order auto --method numeric`: rank {chain['rank']} of "
                     f"{chain['n']} at order {chain['order']} in {chain['ours_s']:.1f} s.")
        write_readme(table(rows), note)
    if a.quick:   # CI: every model of the subset answered by both, and alike
        return 0 if all(r.get("agree") is True for r in rows) else 1
    return 0 if agree == len(both) else 1


if __name__ == "__main__":
    raise SystemExit(main())
