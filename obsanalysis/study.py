"""The paper's Tables I-VIII as run lists, executed, cached, compared and judged.

``run_study`` turns table ids into run configurations (one per alpha and seed, nothing
tuned per table), executes the ones not already in the cache (keyed by a hash of the
resolved configuration and the package version), and writes ``study.json``: our
statistics beside the paper's, and each of the paper's claims evaluated.
"""

from __future__ import annotations

import json
import math
import platform
import sys
import time
from importlib import resources
from pathlib import Path

import numpy as np

from . import SCHEMA_VERSION, __version__
from .claims import ROWS, check, path_deviation
from .config import ASSUMPTIONS, RunConfig, load_config_file, make_config
from .errors import InputError
from .executor import execute, prepare
from .models.plants import plant
from .results import (
    CorruptResult,
    atomic_write_text,
    check_writable,
    dumps,
    read_run,
    read_trajectory,
    write_run,
)
from .stats import mean_ci

MAX_SEEDS = 10_000  # realisations per cell: past it a study is refused, not started


def check_seeds(seeds) -> None:
    """Refuse a ``--seeds`` that is not an integer in [1, :data:`MAX_SEEDS`]."""
    if isinstance(seeds, bool) or not isinstance(seeds, int) or not 1 <= seeds <= MAX_SEEDS:
        raise InputError(f"--seeds must be a positive integer of at most {MAX_SEEDS}, "
                         f"not {seeds!r}")


TABLE_IDS = ("I", "II", "III", "IV", "V", "VI", "VII", "VIII")


def paper() -> dict:
    """The paper's tables, claims and setup (``obsanalysis/data/paper_tables.json``)."""
    text = (resources.files("obsanalysis") / "data" / "paper_tables.json").read_text("utf-8")
    return json.loads(text)


def parse_tables(spec: str) -> list[str]:
    """``all``, a range ``I-VI``, or a list ``I,III,VII`` -> table ids in paper order."""
    if not isinstance(spec, str) or not spec.strip():
        raise InputError("--tables needs a value such as all, I-VI or I,III")
    chosen: set[str] = set()
    for part in spec.replace(" ", "").split(","):
        if part.lower() == "all":
            chosen.update(TABLE_IDS)
            continue
        ends = part.split("-")
        bad = [e for e in ends if e.upper() not in TABLE_IDS]
        if len(ends) > 2 or bad or not part:
            raise InputError(f"unknown table {part!r}: tables are {', '.join(TABLE_IDS)} "
                             "(e.g. all, I-VI, I,III)")
        lo, hi = TABLE_IDS.index(ends[0].upper()), TABLE_IDS.index(ends[-1].upper())
        if lo > hi:
            raise InputError(f"table range {part!r} runs backwards")
        chosen.update(TABLE_IDS[lo:hi + 1])
    return [t for t in TABLE_IDS if t in chosen]


def table_configs(table: dict, seeds: int, quick: bool, base: dict) -> list[RunConfig]:
    """One configuration per (alpha, seed) of a paper table."""
    out = []
    for alpha in table["alphas"]:
        for s in range(seeds):
            values = {**base, "model": table["model"], "target": table["target"],
                      "metric": table["metric"], "alpha": float(alpha)}
            values["seed"] = int(base.get("seed", 0)) + s
            c = make_config(values)
            if quick:
                c = c.replace(duration=min(c.duration, plant(c.model).quick_duration))
            out.append(c)
    return out


def check_runs(configs) -> None:
    """The model-dependent checks of every distinct run (model options, state and input
    sizes, bounds, supervisor settings), before anything is created: a bad value is one
    error, not a study in which every run fails."""
    from .closed_loop import resolve

    seen = set()
    for c in configs:
        k = (c.model, repr(sorted(c.model_options.items())), c.x0, c.u0, c.u_min, c.u_max,
             c.du_max, repr(sorted(c.state_std.items())), repr(sorted(c.supervisor.items())),
             c.initial_range)
        if k not in seen:
            seen.add(k)
            resolve(c)


def _cached(run_dir: Path, key: str):
    """The cached run at ``run_dir`` if complete, untampered (hashes), of the summary
    schema and matching ``key``; else :class:`CorruptResult`."""
    return read_run(run_dir, key)[0]


class _Progress:
    """A tqdm bar on a terminal, one plain log line per finished run otherwise."""

    def __init__(self, total: int, enabled: bool):
        self.total, self.done, self.enabled = total, 0, enabled
        self.bar = None
        if enabled and sys.stderr.isatty():
            from tqdm import tqdm

            self.bar = tqdm(total=total, unit="run", file=sys.stderr)

    def step(self, text: str):
        self.done += 1
        if self.bar is not None:
            self.bar.update(1)
            self.bar.set_postfix_str(text[:60])
        elif self.enabled:
            print(f"[{self.done}/{self.total}] {text}", file=sys.stderr, flush=True)

    def close(self):
        if self.bar is not None:
            self.bar.close()


def _describe(c: RunConfig) -> str:
    return f"{c.model} {c.target} {c.metric} alpha={c.alpha:g} seed={c.seed}"


def execute_cached(configs: list[RunConfig], cache_dir: Path, jobs=None, scheduler=None,
                   client=None, progress=True) -> dict:
    """Run what the cache lacks; returns per-config records and cache bookkeeping."""
    keys = [c.key(__version__) for c in configs]
    records, todo, corrupt = {}, [], []
    for c, k in zip(configs, keys):
        if k in records:
            continue
        d = cache_dir / k
        if d.exists():
            try:
                records[k] = {"summary": _cached(d, k), "dir": d, "cached": True}
                continue
            except CorruptResult as e:
                corrupt.append({"key": k, "problem": str(e)})
                print(f"warning: corrupted cache entry {k} ({e}); recomputing",
                      file=sys.stderr)
        todo.append((c, k))
    bar = _Progress(len(todo), progress)
    failed = []
    t0 = time.perf_counter()
    try:
        for i, result, err in execute([c for c, _ in todo], jobs=jobs, scheduler=scheduler,
                                      client=client):
            c, k = todo[i]
            if err is not None:
                failed.append({"key": k, "run": _describe(c), "error": err})
                bar.step(f"{_describe(c)}: FAILED {err}")
                continue
            summary, arrays = result
            summary = write_run(cache_dir / k, summary, arrays, replace_damaged=True)
            records[k] = {"summary": summary, "dir": cache_dir / k, "cached": False}
            e, tr = summary["estimation_error"], summary["tracking_error"]
            bar.step(f"{_describe(c)}: est mean {e['mean']:.3f} m, track mean "
                     f"{tr['mean']:.3f} m ({summary['wall_time_s']:.1f} s)")
    finally:
        bar.close()
    return {"records": records, "keys": keys, "failed": failed, "corrupt": corrupt,
            "computed": len(todo) - len(failed), "hits": len(configs) - len(todo),
            "elapsed_s": time.perf_counter() - t0}


def _row_values(summaries: list[dict]) -> dict:
    return {
        "estimation_error_max": [s["estimation_error"]["max"] for s in summaries],
        "estimation_error_mean": [s["estimation_error"]["mean"] for s in summaries],
        "tracking_error_min": [s["tracking_error"]["min"] for s in summaries],
        "tracking_error_mean": [s["tracking_error"]["mean"] for s in summaries],
    }


def _run_facts(rec) -> dict:
    z = read_trajectory(rec["dir"], rec["summary"])
    return {"diverged": bool(rec["summary"]["ekf"]["diverged"]),
            "path_deviation": path_deviation(z["tracker"], z["target"])}


def summarise_table(table: dict, configs, ex: dict, out_dir: Path, seeds: int) -> dict:
    """Our numbers for one table (mean over seeds, 95 % CI), the paper's, claim inputs."""
    alphas = table["alphas"]
    key_of = dict(zip([id(c) for c in configs], [c.key(__version__) for c in configs]))
    per_alpha = [[c for c in configs if c.alpha == float(a)] for a in alphas]
    ours = {r: [] for r in ROWS}
    ci = {r: [] for r in ROWS}
    runs, facts, div_frac, solver = [], [], [], []
    seed_rows = [{r: [] for r in ROWS} for _ in range(seeds)]
    seed_facts = [[] for _ in range(seeds)]
    for cs in per_alpha:
        recs = [ex["records"].get(key_of[id(c)]) for c in cs]
        ok = [r for r in recs if r is not None]
        runs.append([_rel(r["dir"], out_dir) if r else None for r in recs])
        if not ok:
            for r in ROWS:
                ours[r].append(None)
                ci[r].append(None)
            facts.append(None)
            div_frac.append(None)
            solver.append(None)
            continue
        vals = _row_values([r["summary"] for r in ok])
        for r in ROWS:
            m, lo, hi = mean_ci(vals[r])
            ours[r].append(m)
            ci[r].append([lo, hi])
        f = [_run_facts(r) for r in ok]
        facts.append({"diverged": bool(np.mean([x["diverged"] for x in f]) > 0.5),
                      "path_deviation": float(np.mean([x["path_deviation"] for x in f]))})
        div_frac.append(float(np.mean([x["diverged"] for x in f])))
        sv = [r["summary"]["solver"] for r in ok]
        solver.append({"median_ms": float(np.median([s["median_ms"] for s in sv])),
                       "p95_ms": float(np.max([s["p95_ms"] for s in sv])),
                       "failures": int(sum(s["failures"] for s in sv)),
                       # summaries cached before 0.3 lack the retry counts
                       "retries": int(sum(s.get("retries", 0) for s in sv)),
                       "killed": int(sum(s.get("killed", 0) for s in sv)),
                       "mean_iterations": float(np.mean([s["mean_iterations"] for s in sv]))})
        if len(recs) == seeds and all(r is not None for r in recs):
            for s in range(seeds):
                for r in ROWS:
                    seed_rows[s][r].append(vals[r][s])
                seed_facts[s].append(f[s])
    complete = all(v is not None for v in ours[ROWS[0]])
    claims = []
    for cl in paper()["claims"]:
        if cl["table"] != table["id"]:
            continue
        entry = {**cl, "holds": None, "evidence": "missing runs", "robustness": None}
        if complete:
            holds, ev = check(cl["id"], alphas, ours, facts)
            entry.update(holds=holds, evidence=ev)
            full = [s for s in range(seeds) if len(seed_facts[s]) == len(alphas)]
            if full:
                verdicts = [check(cl["id"], alphas, seed_rows[s], seed_facts[s])[0]
                            for s in full]
                entry["robustness"] = float(np.mean([bool(v) for v in verdicts]))
        holds_paper, ev_paper = (check(cl["id"], alphas, {r: table[r] for r in ROWS},
                                       [{"diverged": None, "path_deviation": math.nan}] * 3)
                                 if cl["id"] not in ("C4", "C6", "C7") else (None, ""))
        entry["holds_in_paper_numbers"] = holds_paper
        claims.append(entry)
    return {
        "id": table["id"], "model": table["model"], "target": table["target"],
        "metric": table["metric"], "alphas": alphas, "figure": table.get("figure"),
        "ours": ours, "ours_ci95": ci if seeds > 1 else None,
        "paper": {r: table[r] for r in ROWS}, "runs": runs, "divergence_fraction": div_frac,
        "solver": solver, "claims": claims, "complete": complete,
    }


def _rel(path: Path, base: Path) -> str:
    try:
        return str(Path(path).resolve().relative_to(base.resolve()))
    except ValueError:
        return str(Path(path).resolve())


def versions() -> dict:
    """Versions of Python and the packages the results depend on."""
    from importlib.metadata import PackageNotFoundError, version

    out = {"python": platform.python_version(), "obsanalysis": __version__,
           "platform": platform.platform()}
    for name in ("numpy", "casadi", "sympy", "symengine", "matplotlib", "jinja2",
                 "weasyprint", "ziamath", "dask", "distributed"):
        try:
            out[name] = version(name)
        except PackageNotFoundError:
            out[name] = None
    return out


def run_study(tables, out_dir, quick=False, jobs=None, scheduler=None, seeds=1,
              config_path=None, cache_dir=None, progress=True, client=None) -> Path:
    """Run the chosen paper tables and write ``out_dir/study.json``; returns its path."""
    ids = parse_tables(tables) if isinstance(tables, str) else list(tables)
    check_seeds(seeds)
    base = load_config_file(config_path) if config_path else {}
    for k in ("model", "target", "metric", "alpha"):
        if k in base:
            raise InputError(f"a study config cannot set {k!r}: the tables define it")
    out = check_writable(out_dir)
    data = paper()
    by_id = {t["id"]: t for t in data["tables"]}
    plan = {t: table_configs(by_id[t], seeds, quick, base) for t in ids}
    cache = check_writable(Path(cache_dir) if cache_dir else out / "runs")
    configs = [c for t in ids for c in plan[t]]
    check_runs(configs)
    client = prepare(jobs, scheduler, client)  # all input checked: now create things
    out.mkdir(parents=True, exist_ok=True)
    ex = execute_cached(configs, cache, jobs=jobs, client=client, progress=progress)
    result = {
        "schema_version": SCHEMA_VERSION, "package_version": __version__,
        "created": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        "quick": bool(quick), "seeds": seeds, "base_config": base,
        "default_configs": {m: make_config({"model": m}).to_dict()
                            for m in sorted({by_id[t]["model"] for t in ids})},
        "tables": [summarise_table(by_id[t], plan[t], ex, out, seeds) for t in ids],
        "assumptions": ASSUMPTIONS, "not_given": data["setup_from_paper"]["not_given"],
        "paper_setup": data["setup_from_paper"], "paper_notes": data["notes"],
        "executor": {"scheduler": scheduler, "jobs": jobs},
        "cache": {"dir": str(cache), "hits": ex["hits"], "computed": ex["computed"],
                  "corrupt": ex["corrupt"]},
        "failed": ex["failed"], "elapsed_s": ex["elapsed_s"], "versions": versions(),
    }
    for m in dict.fromkeys(by_id[t]["model"] for t in ids):
        notes = plant(m).notes
        if notes is not None:  # e.g. "fish_assumptions": the fish's assumed parameters
            result[f"{m}_assumptions"] = notes()
    path = out / "study.json"
    atomic_write_text(path, dumps(result))
    return path


def format_tables(study: dict) -> str:
    """Our tables beside the paper's, as plain text."""
    lines = []
    for t in study["tables"]:
        lines.append(f"Table {t['id']}: {t['model']}, {t['target']} target, {t['metric']}")
        head = "".join(f"  alpha={a:<6g} ours / paper   " for a in t["alphas"])
        lines.append(f"{'':24}{head}")
        for r in ROWS:
            cells = []
            ci = (t.get("ours_ci95") or {}).get(r)
            for i in range(len(t["alphas"])):
                o = t["ours"][r][i]
                ours = "  missing" if o is None else f"{o:9.4f}"
                if ci and ci[i] and o is not None:  # seeds > 1: mean +- 95 % half-width
                    ours += f" +-{(ci[i][1] - ci[i][0]) / 2:.4f}"
                cells.append(f"{ours} / {t['paper'][r][i]:<9.4f}")
            lines.append(f"{r:24}" + "   ".join(cells))
        for c in t["claims"]:
            verdict = {True: "holds", False: "does not hold", None: "not evaluated"}[c["holds"]]
            rob = c.get("robustness")
            rob = "" if rob is None or study.get("seeds", 1) < 2 else (
                f" [holds in {rob:.0%} of {study['seeds']} realisations]")
            lines.append(f"  {c['id']}: {verdict}{rob}: {c['evidence']}")
        lines.append("")
    if study["failed"]:
        lines.append(f"{len(study['failed'])} run(s) failed: "
                     + "; ".join(f"{f['run']}: {f['error']}" for f in study["failed"]))
    return "\n".join(lines)


def run_cli(args) -> int:
    """``obsanalysis study``."""
    path = run_study(args.tables, args.out, quick=args.quick, jobs=args.jobs,
                     scheduler=args.scheduler, seeds=args.seeds, config_path=args.config,
                     cache_dir=args.cache)
    study = json.loads(path.read_text("utf-8"))
    print(format_tables(study))
    print(f"wrote {path} ({study['cache']['computed']} runs computed, "
          f"{study['cache']['hits']} from the cache)")
    return 1 if study["failed"] else 0
