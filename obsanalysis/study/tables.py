"""The paper's Tables I-VIII as run lists, compared with the paper and judged.

:func:`table_configs` turns a table into run configurations (one per alpha and seed,
nothing tuned per table); :func:`summarise_table` reduces its finished runs to our
statistics beside the paper's, with each of the paper's claims judged; and
:func:`format_tables` prints them. Running them (the run cache, the executors, writing
``study.json``) is :func:`obsanalysis.study.pipeline.run_study`.
"""

from __future__ import annotations

import json
import platform
from importlib import resources
from pathlib import Path

import numpy as np

from .._version import __version__
from ..errors import InputError
from ..models.plants import plant
from ..results import read_trajectory
from ..settings import Settings, flat_values, make_settings
from ..stats import split_divergence
from .claims import ROWS, holds_on_numbers, judge, path_deviation

MAX_SEEDS = 10_000  # realisations per cell: past it a study is refused, not started


def check_seeds(seeds) -> None:
    """Refuse a ``seeds`` that is not an integer in [1, :data:`MAX_SEEDS`]."""
    if isinstance(seeds, bool) or not isinstance(seeds, int) or not 1 <= seeds <= MAX_SEEDS:
        raise InputError(f"seeds must be a positive integer of at most {MAX_SEEDS}, "
                         f"not {seeds!r}", param="seeds")


ENSEMBLE_INTERVAL = ("95 % modified-Cox interval (t-interval on the log) of the runs whose "
                     "EKF did not diverge; the divergence fraction apart, with its 95 % "
                     "Wilson interval")
TABLE_IDS = ("I", "II", "III", "IV", "V", "VI", "VII", "VIII")
DEFAULT_SEEDS = 8  # paper_tables.json "judging": at least 8 paired seeds per claim


def paper() -> dict:
    """The paper's tables, claims and setup (``obsanalysis/data/paper_tables.json``)."""
    text = (resources.files("obsanalysis") / "data" / "paper_tables.json").read_text("utf-8")
    return json.loads(text)


def table_models(ids) -> list[str]:
    """The models of the paper's tables ``ids`` (each once, in order)."""
    by_id = {t["id"]: t["model"] for t in paper()["tables"]}
    return list(dict.fromkeys(by_id[t] for t in ids))


def table_configs(table: dict, seeds: int, quick: bool, base: dict) -> list[Settings]:
    """One configuration per (alpha, seed) of a paper table."""
    out = []
    seed0 = int(flat_values(base).get("seed", 0))
    quick_s = plant(table["model"]).quick_duration if quick else None
    for alpha in table["alphas"]:
        for s in range(seeds):
            c = make_settings(base, model=table["model"], target=table["target"],
                              metric=table["metric"], alpha=float(alpha), seed=seed0 + s)
            if quick:
                c = c.replace(duration=min(c.simulation.duration, quick_s))
            out.append(c)
    return out


def plan_first(plan: dict, model: str):
    """The first planned run of ``model`` (its settings stand for the model's runs)."""
    return next(c for cs in plan.values() for c in cs if c.scenario.model == model)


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


def _solver_stats(summaries: list[dict]) -> dict:
    sv = [s["solver"] for s in summaries]
    return {"median_ms": float(np.median([s["median_ms"] for s in sv])),
            "p95_ms": float(np.max([s["p95_ms"] for s in sv])),
            "failures": int(sum(s["failures"] for s in sv)),
            # older summaries may lack the retry counts
            "retries": int(sum(s.get("retries", 0) for s in sv)),
            "killed": int(sum(s.get("killed", 0) for s in sv)),
            "mean_iterations": float(np.mean([s["mean_iterations"] for s in sv]))}


def _per_seed(table: dict, configs, ex: dict) -> tuple[list, dict]:
    """Records ``recs[i][s]`` (None when missing) and ``data[row][i][s]`` for the claims."""
    key_of = {id(c): c.key(__version__) for c in configs}
    recs = [[ex["records"].get(key_of[id(c)]) for c in configs if c.nmpc.alpha == float(a)]
            for a in table["alphas"]]
    data = {r: [] for r in (*ROWS, "path_deviation", "diverged")}
    for row in recs:
        vals = {r: [] for r in data}
        for rec in row:
            if rec is None:
                for r in data:
                    vals[r].append(None)
                continue
            for r, v in _row_values([rec["summary"]]).items():
                vals[r].append(v[0])
            for r, v in _run_facts(rec).items():
                vals[r].append(v)
        for r in data:
            data[r].append(vals[r])
    return recs, data


def judge_claims(table: dict, data: dict) -> list[dict]:
    """The paper's claims about ``table`` judged on its per-seed ``data`` (claims.judge)."""
    out = []
    for cl in paper()["claims"]:
        if cl["table"] != table["id"]:
            continue
        entry = {**cl, **judge(cl["id"], table["alphas"], data)}
        entry["holds"] = {"holds": True, "does not hold": False}.get(entry["verdict"])
        entry["holds_in_paper_numbers"] = holds_on_numbers(
            cl["id"], table["alphas"], {r: table[r] for r in ROWS})
        out.append(entry)
    return out


ENSEMBLE_KEYS = ("mean", "ci95", "mean_all", "basis", "divergence")


def _ensemble(data: dict) -> dict:
    """Per cell of ``data[row][alpha][seed]``: the mean and 95 % interval of the runs whose
    EKF did not diverge (:func:`obsanalysis.stats.split_divergence`), the mean over every
    run, the interval's basis, the divergence count with its Wilson interval, and the
    divergence fraction."""
    mean, ci = {r: [] for r in ROWS}, {r: [] for r in ROWS}
    mean_all, basis, divergence = {r: [] for r in ROWS}, [], []
    for r in ROWS:
        for i, vals in enumerate(data[r]):
            sp = split_divergence(vals, data["diverged"][i])
            ok = sp["used"] > 0
            mean[r].append(sp["mean"] if ok else None)
            ci[r].append(sp["ci95"] if ok else None)
            mean_all[r].append(sp["mean_all"])
            if r == ROWS[0]:
                basis.append(sp["basis"] if ok else None)
                divergence.append({k: sp[k] for k in ("runs", "diverged", "fraction",
                                                      "wilson95")})
    frac = [float(np.mean(f)) if (f := [x for x in flags if x is not None]) else None
            for flags in data["diverged"]]
    return {"mean": mean, "ci95": ci, "mean_all": mean_all, "basis": basis,
            "divergence": divergence, "divergence_fraction": frac}


def summarise_table(table: dict, configs, ex: dict, out_dir: Path, seeds: int) -> dict:
    """One table: our first seed beside the paper, the ensemble, and the claims judged.

    ``ours`` holds the first seed's numbers (one realisation, comparable with the
    paper's single runs); ``ensemble`` the per-seed values and, per cell, the mean and
    95 % interval of the runs whose EKF did not diverge
    (:func:`obsanalysis.stats.split_divergence`: the error norms are positive, so are the
    intervals), with the divergence fraction and its Wilson interval apart
    (``divergence``) and the mean over every run (``mean_all``); the claims are judged
    on the paired seeds (:func:`obsanalysis.study.claims.judge`).
    """
    recs, data = _per_seed(table, configs, ex)
    first = {r: [v[0] for v in data[r]] for r in ROWS}
    ens = _ensemble(data)
    solver = []
    for row in recs:
        ok = [rec["summary"] for rec in row if rec is not None]
        solver.append(_solver_stats(ok) if ok else None)
    complete = all(rec is not None for row in recs for rec in row)
    claims = judge_claims(table, data)
    return {
        "id": table["id"], "model": table["model"], "target": table["target"],
        "metric": table["metric"], "alphas": table["alphas"], "figure": table.get("figure"),
        "ours": first, "ours_seed": int(configs[0].scenario.seed) if configs else None,
        "ensemble": {"seeds": seeds, "seed_list": sorted({int(c.scenario.seed) for c in configs}),
                     "per_seed": data, **{k: ens[k] for k in ENSEMBLE_KEYS},
                     "interval": ENSEMBLE_INTERVAL},
        "paper": {r: table[r] for r in ROWS},
        "runs": [[_rel(rec["dir"], out_dir) if rec else None for rec in row] for row in recs],
        "divergence_fraction": ens["divergence_fraction"], "solver": solver, "claims": claims,
        "complete": complete,
    }


def _run_dir(study_dir: Path, ref) -> Path | None:
    """A run reference of study.json (as :func:`obsanalysis.report.load` resolves it)."""
    if not isinstance(ref, str) or not ref:
        return None
    p = Path(ref)
    if p.is_absolute():
        return p
    return next((c for c in (study_dir / p, study_dir / "runs" / p) if c.is_dir()),
                study_dir / p)


def recheck(study: dict, study_dir) -> dict:
    """``study`` (a parsed study.json) with each paper table's first-seed numbers,
    ensemble means and intervals, divergence fractions and claims recomputed from the
    runs it lists (verified by their hashes; a missing or damaged one counts as missing),
    as :func:`summarise_table` computes them: a verdict or an interval edited in
    study.json is not what the report shows. The hashes detect damage and accidental
    edits, not a forger who recomputes them (README, docs/CONTRACTS.md)."""
    import copy

    from ..results import CorruptResult, read_run

    study_dir = Path(study_dir)
    by_id = {t["id"]: t for t in paper()["tables"]}
    out = copy.deepcopy(study)
    for t in out.get("tables") or []:
        ref = by_id.get(t.get("id"))
        runs = t.get("runs")
        if ref is None or [float(a) for a in t.get("alphas") or []] != \
                [float(a) for a in ref["alphas"]] or not isinstance(runs, list) \
                or len(runs) != len(ref["alphas"]) or not all(isinstance(r, list) for r in runs):
            continue  # not a table this package wrote: left as it is
        data = {r: [] for r in (*ROWS, "path_deviation", "diverged")}
        for row in runs:
            vals = {r: [] for r in data}
            for ref_run in row:
                d = _run_dir(study_dir, ref_run)
                try:  # verified: summary hash and schema, trajectory hash
                    s, _ = read_run(d) if d is not None else (None, None)
                    facts = None if s is None else {
                        **{k: v[0] for k, v in _row_values([s]).items()},
                        **_run_facts({"summary": s, "dir": d})}
                except CorruptResult:
                    facts = None
                for r in data:
                    vals[r].append(None if facts is None else facts[r])
            for r in data:
                data[r].append(vals[r])
        t["ours"] = {r: [v[0] if v else None for v in data[r]] for r in ROWS}
        ens = _ensemble(data)
        old = t.get("ensemble") if isinstance(t.get("ensemble"), dict) else {}
        t["ensemble"] = {**old, "per_seed": data, **{k: ens[k] for k in ENSEMBLE_KEYS}}
        t["divergence_fraction"] = ens["divergence_fraction"]
        t["claims"] = judge_claims(ref, data)
    return out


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


def resolve_seeds(seeds) -> int:
    """``seeds``: None means :data:`DEFAULT_SEEDS`; anything but a positive int is an error."""
    if seeds is None:
        return DEFAULT_SEEDS
    check_seeds(seeds)
    return seeds


def format_tables(study: dict) -> str:
    """Our tables beside the paper's, the ensemble means and the claims, as plain text."""
    lines = []
    for t in study["tables"]:
        ens = t.get("ensemble") or {}
        n = ens.get("seeds", 1)
        lines.append(f"Table {t['id']}: {t['model']}, {t['target']} target, {t['metric']} "
                     f"(ours: seed {t.get('ours_seed')}, one realisation"
                     + (f"; ensemble: mean [95 % interval] over {n} seeds)" if n > 1 else ")"))
        head = "".join(f"  alpha={a:<6g} ours / paper   " for a in t["alphas"])
        lines.append(f"{'':24}{head}")
        for r in ROWS:
            cells = []
            for i in range(len(t["alphas"])):
                o = t["ours"][r][i]
                ours = "  missing" if o is None else f"{o:9.4f}"
                cells.append(f"{ours} / {t['paper'][r][i]:<9.4f}")
            lines.append(f"{r:24}" + "   ".join(cells))
            if n > 1:
                cells = []
                for m, ci in zip(ens["mean"][r], ens["ci95"][r]):
                    cells.append("      missing" if m is None else
                                 f"{m:9.4f} [{ci[0]:.4f}, {ci[1]:.4f}]")
                lines.append(f"{'  ensemble':24}" + "   ".join(cells))
        if n > 1 and any(d.get("diverged") for d in ens.get("divergence") or []):
            cells = [f"{d['diverged']} of {d['runs']} [{d['wilson95'][0]:.0%}, "
                     f"{d['wilson95'][1]:.0%}]" if d.get("runs") else "missing"
                     for d in ens["divergence"]]
            lines.append(f"{'  EKF diverged':24}" + "   ".join(f"{c:>22}" for c in cells)
                         + "   (ensemble rows: the converged runs)")
        for c in t["claims"]:
            rob = c.get("robustness")
            rob = "" if rob is None else (
                f" (holds in {len(c['held_in'])} of {c['seeds']} seeds; seed "
                f"{t.get('ours_seed')} alone: {c['first_seed']})")
            power = "" if c.get("power") is None else (
                f" [power at the observed effect {c['power']:.0%}; seeds needed: "
                f"{c.get('seeds_needed_words')}]")
            lines.append(f"  {c['id']}: {c.get('label', c['verdict'])}{rob}{power}: "
                         f"{c['evidence']}")
        lines.append("")
    if study["failed"]:
        lines.append(f"{len(study['failed'])} run(s) failed: "
                     + "; ".join(f"{f['run']}: {f['error']}" for f in study["failed"]))
    return "\n".join(lines)
