"""StructuralIdentifiability.jl's benchmark models (``@ODEmodel`` text) to our model files.

``python -m benchmarks.sijl_convert PATH/benchmarking/benchmarks.jl [--commit SHA]`` reads
the Julia file of SciML/StructuralIdentifiability.jl (MIT licence; the file itself is not
kept here) and writes one TOML model file per benchmark into ``benchmarks/sijl/``, plus
``benchmarks/sijl/SOURCE.md`` with the source, the commit, the licence note and the list of
models our format cannot express, each with the reason.

The conversion is textual and checked: every equation ``x'(t) = rhs`` becomes a state and
its dynamics, every ``y(t) = rhs`` an output; a name written ``u(t)`` that is no state is
an input (SI.jl's inputs are known functions of time, so the benchmark runs them with
``--input-derivatives``); every other name is a parameter (SI.jl assesses all of them, so
the benchmark runs ``--identify all``). ``name(t)`` becomes ``name``, ``^`` becomes
``**``, Julia's rational ``a // b`` becomes ``a / b``, SI.jl's
``linear_compartment_model(...)`` is expanded by the rule of its ``src/lincomp.jl``,
comments are dropped. Values that the Julia file fixes with ``set_parameter_values``
(``QQ(a, b)``) are substituted as exact numbers. Parameters get default values
(``0.5 + k/10``), unused under ``--identify all``. A name our format reserves (a Python
keyword, a function name, ``pi``, or one ending like a generated input derivative
``_d<digits>``) is renamed with a trailing ``_x`` and the renaming recorded in the file's
description. Each expression is parsed by our model-file reader before the file is
written; a model whose text it refuses, or that uses a name both as a function of time
and as a constant, is listed as not convertible.
"""

from __future__ import annotations

import argparse
import keyword
import re
from pathlib import Path

OUT = Path(__file__).resolve().parent / "sijl"
REPO = "SciML/StructuralIdentifiability.jl"
SOURCE_PATH = "benchmarking/benchmarks.jl"
LICENCE = ("MIT licence, Copyright (c) 2020, R. Dong, C. Goodbrake, H. Harrington, "
           "G. Pogudin (LICENSE.md of that repository)")


def _balanced(text: str, start: int) -> int:
    """Index just past the parenthesis that closes the one at ``start``."""
    depth = 0
    i = start
    while i < len(text):
        c = text[i]
        if c == "#":
            i = text.index("\n", i) if "\n" in text[i:] else len(text)
            continue
        if c == "(":
            depth += 1
        elif c == ")":
            depth -= 1
            if depth == 0:
                return i + 1
        i += 1
    raise ValueError("unbalanced parentheses")


def _strip_comments(text: str) -> str:
    return "\n".join(line.split("#", 1)[0] for line in text.splitlines())


def _split_top(text: str, sep: str = ",") -> list[str]:
    out, depth, cur = [], 0, []
    for c in text:
        if c in "([{":
            depth += 1
        elif c in ")]}":
            depth -= 1
        if c == sep and depth == 0:
            out.append("".join(cur))
            cur = []
        else:
            cur.append(c)
    out.append("".join(cur))
    return [s.strip() for s in out if s.strip()]


def _qq(text: str) -> str:
    """``QQ(a, b)`` / ``QQ(a)`` with ``10^(7)`` inside, as a Python expression string."""
    m = re.fullmatch(r"QQ\((.*)\)", text.strip(), re.S)
    if not m:
        raise ValueError(f"not a QQ value: {text}")
    parts = [p.replace("^", "**") for p in _split_top(m.group(1))]
    return parts[0] if len(parts) == 1 else f"({parts[0]})/({parts[1]})"


def _linear_compartment(args: str) -> str:
    """The ``@ODEmodel`` text of SI.jl's ``linear_compartment_model(graph; inputs, outputs,
    leaks)`` (its src/lincomp.jl): compartment i flows to each j of ``graph[i]`` at rate
    ``a_j_i``, leaks at ``a_0_i``, receives input ``u_i``; output ``y_i = x_i``."""
    import ast

    parts = _split_top(args)
    graph = ast.literal_eval(parts[0])
    kw = {k.strip(): ast.literal_eval(v.strip()) for k, v in (p.split("=", 1) for p in parts[1:])}
    n = len(graph)
    rhs = {i: [] for i in range(1, n + 1)}
    for i in range(1, n + 1):
        for j in graph[i - 1]:
            rhs[j].append(f"a_{j}_{i} * x{i}(t)")
            rhs[i].append(f"-a_{j}_{i} * x{i}(t)")
        if i in kw.get("leaks", []):
            rhs[i].append(f"-a_0_{i} * x{i}(t)")
        if i in kw.get("inputs", []):
            rhs[i].append(f"u{i}(t)")
    eqs = [f"x{i}'(t) = " + (" + ".join(rhs[i]) or "0") for i in range(1, n + 1)]
    eqs += [f"y{i}(t) = x{i}(t)" for i in kw.get("outputs", [])]
    return ",\n".join(eqs)


def entries(src: str) -> list[dict]:
    """``[{key, name, ode (the text inside @ODEmodel(...)), values}]`` in file order."""
    out = []
    for m in re.finditer(r":(\w+)\s*=>\s*Dict\(", src):
        end = _balanced(src, m.end() - 1)
        body = src[m.end():end - 1]
        nm = re.search(r':name\s*=>\s*"([^"]*)"', body)
        od = re.search(r":ode\s*=>\s*@ODEmodel\(", body)
        if nm is None:
            continue
        ode = None
        lc = re.search(r":ode\s*=>\s*linear_compartment_model\(", body)
        if od is not None:
            oend = _balanced(body, od.end() - 1)
            ode = body[od.end():oend - 1]
        elif lc is not None:
            ode = _linear_compartment(body[lc.end():_balanced(body, lc.end() - 1) - 1])
        out.append({"key": m.group(1), "name": nm.group(1), "ode": ode, "values": {},
                    "pos": m.start()})
    # models built outside the Dict (NFkB): `ode = @ODEmodel(...)`, then
    # `set_parameter_values(ode, Dict(p => QQ(..), ...))`, then `benchmarks[:KEY] = Dict(`
    for m in re.finditer(r"benchmarks\[:(\w+)\]\s*=\s*Dict\(", src):
        end = _balanced(src, m.end() - 1)
        body = src[m.end():end - 1]
        nm = re.search(r':name\s*=>\s*"([^"]*)"', body)
        before = src[:m.start()]
        od = list(re.finditer(r"\node\s*=\s*@ODEmodel\(", before))
        if nm is None or not od:
            continue
        o = od[-1]
        oend = _balanced(src, o.end() - 1)
        ode = src[o.end():oend - 1]
        values = {}
        spv = re.search(r"set_parameter_values\(\s*ode\s*,\s*Dict\(", src[oend:m.start()])
        if spv is not None:
            s0 = oend + spv.end() - 1
            dbody = src[s0 + 1:_balanced(src, s0) - 1]
            for item in _split_top(_strip_comments(dbody)):
                k, v = (t.strip() for t in item.split("=>"))
                values[k] = _qq(v)
        out.append({"key": m.group(1), "name": nm.group(1), "ode": ode, "values": values,
                    "pos": m.start()})
    return sorted(out, key=lambda e: e["pos"])


def _reserved(name: str) -> bool:
    from obsanalysis.models.modelfile import RESERVED

    return keyword.iskeyword(name) or name in RESERVED or \
        re.search(r"_d\d+$", name) is not None or name.startswith("__")


def convert(entry: dict) -> tuple[str | None, str | None]:
    """``(TOML text, None)`` or ``(None, why not)``."""
    import sympy as sp

    from obsanalysis.models.modelfile import parse_expression

    if entry["ode"] is None:
        return None, "no @ODEmodel text in its entry"
    eqs = _split_top(_strip_comments(entry["ode"]))
    states, dyn, outs = [], {}, {}
    for eq in eqs:
        if "=" not in eq:
            return None, f"not an equation: {eq[:60]!r}"
        lhs, rhs = (t.strip() for t in eq.split("=", 1))
        ms = re.fullmatch(r"(\w+)'\(t\)", lhs)
        mo = re.fullmatch(r"(\w+)\(t\)", lhs)
        if ms:
            states.append(ms.group(1))
            dyn[ms.group(1)] = rhs
        elif mo:
            outs[mo.group(1)] = rhs
        else:
            return None, f"left-hand side {lhs!r} is neither x'(t) nor y(t)"
    timed = set(re.findall(r"\b(\w+)\(t\)", " ".join([*dyn.values(), *outs.values()])))
    inputs = sorted(timed - set(states), key=lambda s: (len(s), s))
    bare = set()
    for rhs in [*dyn.values(), *outs.values()]:
        plain = re.sub(r"\b\w+\(t\)", " ", rhs)
        bare |= set(re.findall(r"\b([A-Za-z_]\w*)\b(?!\s*\()", plain))
    both = sorted(bare & (set(states) | set(inputs)))
    if both:
        return None, (f"{', '.join(both)} is used both as a function of time and as a "
                      "constant (our names are declared once)")
    params = sorted(bare - set(states) - set(inputs) - set(entry["values"]) - {"t"},
                    key=str.lower)
    if "t" in bare:
        return None, "the time t appears explicitly (our models are autonomous in t)"
    ren = {n: n + "_x" for n in [*states, *inputs, *params, *outs] if _reserved(n)}

    def py(text: str) -> str:
        # Julia's a // b is the exact rational a/b
        e = re.sub(r"\b(\w+)\(t\)", r"\1", text).replace("^", "**").replace("//", "/")
        for k, v in entry["values"].items():
            e = re.sub(rf"\b{re.escape(k)}\b", f"({v})", e)
        for k, v in ren.items():
            e = re.sub(rf"\b{re.escape(k)}\b", v, e)
        return " ".join(e.split())

    names = {ren.get(n, n): sp.Symbol(ren.get(n, n), real=True)
             for n in [*states, *inputs, *params]}
    exprs = {}
    for kind, table in (("dynamics", dyn), ("outputs", outs)):
        for k, rhs in table.items():
            text = py(rhs)
            try:
                parse_expression(text, names, f"{kind}.{k}")
            except Exception as e:  # noqa: BLE001 - the reader's refusal is the reason
                return None, f"our reader refuses {kind}.{k}: {e}"
            exprs[(kind, k)] = text
    R = lambda n: ren.get(n, n)  # noqa: E731
    key = re.sub(r"\W", "_", entry["key"])
    desc = (f"{entry['name']}: StructuralIdentifiability.jl {SOURCE_PATH} (:{entry['key']}), "
            f"MIT licence; converted by benchmarks/sijl_convert.py.")
    if entry["values"]:
        desc += " Values fixed there substituted: " + ", ".join(
            f"{k} = {v}" for k, v in entry["values"].items()) + "."
    if ren:
        desc += " Renamed (reserved here): " + ", ".join(f"{k} -> {v}" for k, v in ren.items()) \
            + "."
    lines = [f'name = "{key}"', f"description = {_toml_str(desc)}",
             "states = [" + ", ".join(f'"{R(s)}"' for s in states) + "]"]
    if inputs:
        lines.append("inputs = [" + ", ".join(f'"{R(u)}"' for u in inputs) + "]")
    if params:
        lines += ["", "[parameters]"]
        lines += [f"{R(p)} = {0.5 + (i % 10) / 10 + (i // 10) / 100:g}"
                  for i, p in enumerate(params)]
    lines += ["", "[dynamics]"]
    lines += [f"{R(s)} = {_toml_str(exprs[('dynamics', s)])}" for s in states]
    lines += ["", "[outputs]"]
    lines += [f"{R(y)} = {_toml_str(exprs[('outputs', y)])}" for y in outs]
    return "\n".join(lines) + "\n", None


def _toml_str(s: str) -> str:
    return '"' + s.replace("\\", "\\\\").replace('"', '\\"') + '"'


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("source", help="path of benchmarking/benchmarks.jl")
    ap.add_argument("--commit", default="unknown", help="the commit it was read at")
    ap.add_argument("--out", default=str(OUT))
    a = ap.parse_args(argv)
    src = Path(a.source).read_text()
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    done, refused = [], []
    for e in entries(src):
        text, why = convert(e)
        key = re.sub(r"\W", "_", e["key"])
        if text is None:
            refused.append((e["key"], e["name"], why))
            continue
        (out / f"{key}.toml").write_text(text)
        done.append((key, e["name"]))
    notes = [
        "# StructuralIdentifiability.jl benchmark models, converted",
        "",
        f"Source: `{SOURCE_PATH}` of github.com/{REPO} at commit `{a.commit}`; {LICENCE}.",
        "The Julia file is not copied here; `python -m benchmarks.sijl_convert "
        "PATH/benchmarks.jl --commit SHA` regenerates these files from it.",
        "",
        f"Converted: {len(done)} of {len(done) + len(refused)} models.",
        "",
        "| file | SI.jl name |",
        "|---|---|",
        *[f"| `{k}.toml` | {n} |" for k, n in done],
        "",
        "## Not convertible",
        "",
        "| key | SI.jl name | why |",
        "|---|---|---|",
        *[f"| `{k}` | {n} | {w} |" for k, n, w in refused],
        "",
    ]
    (out / "SOURCE.md").write_text("\n".join(notes))
    print(f"{len(done)} converted, {len(refused)} not: " +
          "; ".join(f"{k}: {w}" for k, _, w in refused))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
