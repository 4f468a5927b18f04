"""The pipeline: runs, the run cache, and the executors of a study, a sweep and a report.

:mod:`obsanalysis.study.tables` and :mod:`obsanalysis.study.sweep` say *what* to run (the paper's
tables, an alpha grid) and how to reduce finished runs (statistics, claims, fronts);
this module runs them: it checks every planned configuration before anything is created
(:func:`check_runs`), executes what the run cache lacks (:func:`execute_cached`, on the
executors of :mod:`obsanalysis.study.executor`), and writes ``study.json`` (:func:`run_study`)
or ``sweep.json`` (:func:`run_sweep`). :func:`run_report` is ``obsanalysis report``:
the study, the ``fronts`` sweeps (:func:`front_plan`, :func:`run_fronts`), the
derivations, then :func:`obsanalysis.report.render.render_report`, which reads only the
files written here.

Data flows one way: study/sweep definitions -> pipeline -> results files -> report.
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

from .._version import SCHEMA_VERSION, __version__
from ..errors import InputError, ObsError, RunsFailed
from ..models.plants import plant
from ..results import (
    CorruptResult,
    OlderSchema,
    atomic_write_text,
    check_writable,
    dumps,
    read_run,
    write_run,
)
from ..settings import ASSUMPTIONS, Settings, flat_values, flatten, load_config_file, make_settings
from ..textvalues import (
    check_grid,
    parse_formats,
    parse_grid,
    parse_sweep_dirs,
    parse_tables,
    parse_weights,
)
from . import batches as batches_
from . import builds as builds_
from .executor import default_jobs, execute, prepare


class Progress:
    """One tqdm bar on a terminal (a plain log line per step otherwise) for a whole command.

    The total can grow as work is discovered (:meth:`add`): ``report`` counts the runs
    the cache lacks, then the figures to draw, the PDF and the exports, on the same bar.
    """

    def __init__(self, total: int = 0, enabled: bool = True, unit: str = "step"):
        self.total, self.done, self.enabled = total, 0, enabled
        self.bar = None
        if enabled and sys.stderr.isatty():
            from tqdm import tqdm

            # no monitor thread: the report forks its figure workers only from a
            # single-threaded process (report/context.Started), and with tqdm's monitor
            # alive a report run in a terminal drew every figure serially
            tqdm.monitor_interval = 0
            self.bar = tqdm(total=total, unit=unit, file=sys.stderr)

    def add(self, n: int) -> None:
        """``n`` more steps to come."""
        self.total += n
        if self.bar is not None:
            self.bar.total = self.total
            self.bar.refresh()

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
            self.bar = None


# -- runs and the run cache -----------------------------------------------------------------

def check_runs(configs) -> None:
    """The model-dependent checks of every distinct run (model options, state and input
    sizes, bounds, supervisor settings), before anything is created: a bad value is one
    error, not a study in which every run fails."""
    from ..runtime.closed_loop import resolve

    seen = set()
    for c in configs:
        s, n = c.scenario, c.nmpc
        k = (s.model, repr(sorted(s.model_options.items())), s.x0, s.u0, n.u_min, n.u_max,
             n.du_max, repr(sorted(s.state_std.items())), repr(sorted(c.supervisor.items())),
             s.initial_range)
        if k not in seen:
            seen.add(k)
            resolve(c)


def compile_notice(configs) -> str | None:
    """The line to print before runs that will compile the solver libraries, else None.

    The NMPC's C libraries live in one cache directory (``$OBSANALYSIS_CACHE/nmpc``);
    when it holds none, the first runs compile them, which takes a minute or two. Each compile
    of a library the cache lacks is also announced by the run that makes it, in the same
    words (:func:`obsanalysis.nmpc.cache.notice`), naming its model, metric and solver.
    """
    from ..nmpc import cache_dir
    from ..nmpc.cache import notice

    d = cache_dir()
    if any(d.glob("*.so")) if d.is_dir() else False:
        return None  # each compile still announces itself (nmpc.cache.compiling)
    models = dict.fromkeys(c.scenario.model for c in configs)
    slow = sorted(m for m in models if plant(m).slow_build)
    # measured on 2 cores: the fish's libraries 15-30 s a build, the unicycle's 1-3 s
    how = (f"a minute or two, mostly the {', '.join(slow)} models" if slow
           else "seconds to a minute")
    return notice("the NMPC solver libraries", f"empty cache {d}", how)


def execute_cached(configs: list[Settings], cache_dir: Path, jobs=None, scheduler=None,
                   client=None, progress=True, meanwhile=None) -> dict:
    """Run what the cache lacks; returns per-config records and cache bookkeeping.

    Before the runs, on the local executors, the distinct solver builds that the compile
    cache lacks are built once each, costliest first, as the first tasks of the same
    workers (:mod:`.builds`; one progress step each, recorded under ``builds``).

    A cached run is used when complete, untampered (hashes), of the summary schema and
    of the same key (:func:`obsanalysis.results.read_run`); otherwise it is recomputed.
    ``progress``: True for a bar of its own, False for none, or a :class:`Progress`
    shared with the rest of a command. ``meanwhile``: a function called once in this
    process while the runs execute (when the second task finished, every task handed to
    the workers; their results wait), e.g. the report's derivations: work that would
    otherwise wait for the runs, with one core idle. Not called for fewer than two tasks.
    """
    keys = [c.key(__version__) for c in configs]
    records, todo, corrupt = {}, [], []
    for c, k in zip(configs, keys):
        if k in records:
            continue
        d = cache_dir / k
        if d.exists():
            try:
                records[k] = {"summary": read_run(d, k)[0], "dir": d, "cached": True}
                continue
            except CorruptResult as e:
                corrupt.append({"key": k, "problem": str(e)})
                what = "older-schema" if isinstance(e, OlderSchema) else "corrupted"
                print(f"warning: {what} cache entry {k} ({e}); recomputing",
                      file=sys.stderr)
        todo.append((c, k))
    own = not isinstance(progress, Progress)
    bar = Progress(len(todo), bool(progress), unit="run") if own else progress
    if not own:
        bar.add(len(todo))
    notice = compile_notice([c for c, _ in todo]) if todo and progress else None
    if notice:
        print(notice, file=sys.stderr, flush=True)
    from ..runtime.closed_loop import run_task  # the worker, shipped by reference

    failed, builds = [], []
    local = client is None and not scheduler
    workers = (len(client.nthreads()) if client is not None else 4) if not local else \
        (default_jobs() if jobs is None else jobs)
    # one run builds what it needs itself (in this process): no phase of its own
    plan = builds_.build_plan([c for c, _ in todo]) if len(todo) > 1 and local else []
    if plan:  # each distinct build once, first; the runs queued behind them
        builds_.announce(plan, workers, bar)
    # runs of one build in lockstep, a batch a task (study/batches.py)
    groups = batches_.batches([c for c, _ in todo], workers)
    order = builds_.schedule(plan, [[todo[i][0] for i in g] for g in groups])
    tasks = [("build", plan[i]) if kind == "build" else
             ("run", todo[groups[i][0]][0]) if len(groups[i]) == 1 else
             ("batch", [todo[j][0] for j in groups[i]]) for kind, i in order]
    t0 = time.perf_counter()

    def finished(j, result, err):
        c, k = todo[j]
        if err is not None:
            failed.append({"key": k, "run": c.label, "error": err})
            bar.step(f"{c.label}: FAILED {err}")
            return
        summary, arrays = result
        summary = write_run(cache_dir / k, summary, arrays, replace_damaged=True)
        records[k] = {"summary": summary, "dir": cache_dir / k, "cached": False}
        e, tr = summary["estimation_error"], summary["tracking_error"]
        bar.step(f"{c.label}: est mean {e['mean']:.3f} m, track mean "
                 f"{tr['mean']:.3f} m ({summary['wall_time_s']:.1f} s)")

    try:
        for seen, (i, result, err) in enumerate(execute(tasks, worker=run_task, jobs=jobs,
                                                        scheduler=scheduler, client=client)):
            if seen == 1 and meanwhile is not None:  # the first task's result shown first
                meanwhile()
            kind, n = order[i]
            if kind == "build":
                builds.append(builds_.record(plan[n], result, err, bar))
                continue
            g = groups[n]
            if len(g) == 1:
                finished(g[0], result, err)
                continue
            for j, res in zip(g, result if err is None else [err] * len(g)):
                finished(j, None if isinstance(res, str) else res,
                         res if isinstance(res, str) else None)
    finally:
        if own:
            bar.close()
    return {"records": records, "keys": keys, "failed": failed, "corrupt": corrupt,
            "computed": len(todo) - len(failed), "hits": len(configs) - len(todo),
            "builds": builds, "elapsed_s": time.perf_counter() - t0}


def _cache_record(cache: Path, ex: dict) -> dict:
    return {"dir": str(cache), "hits": ex["hits"], "computed": ex["computed"],
            "corrupt": ex["corrupt"]}


def _now() -> str:
    return time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())


# -- study and sweep ------------------------------------------------------------------------

def run_study(tables, out_dir, quick=False, jobs=None, scheduler=None, seeds=None,
              config_path=None, cache_dir=None, progress=True, client=None,
              estimators=None, meanwhile=None) -> Path:
    """Run the chosen paper tables and write ``out_dir/study.json``; returns its path.

    ``seeds`` noise realisations per table cell (default
    :data:`obsanalysis.study.tables.DEFAULT_SEEDS`): the claims are judged on these paired seeds
    (``paper_tables.json`` ``judging``). ``estimators`` (``"ekf,ukf,mhe"``): also run the
    divergence cells with each estimator, closed loop and replayed on the EKF's
    measurements, into ``out_dir/estimators.json`` (:mod:`obsanalysis.study.estimators`).
    """
    from . import tables as S

    ids = parse_tables(tables, S.TABLE_IDS) if isinstance(tables, str) else list(tables)
    seeds = S.resolve_seeds(seeds)
    base = load_config_file(config_path) if config_path else {}
    for k in ("model", "target", "metric", "alpha"):
        if k in flat_values(base):
            raise InputError(f"a study config cannot set {k!r}: the tables define it")
    if estimators is not None:
        from .estimators import parse_estimators

        estimators = parse_estimators(estimators)  # refused before anything runs
    out = check_writable(out_dir)
    data = S.paper()
    by_id = {t["id"]: t for t in data["tables"]}
    plan = {t: S.table_configs(by_id[t], seeds, quick, base) for t in ids}
    cache = check_writable(Path(cache_dir) if cache_dir else out / "runs")
    beside = paper_setting_plan(ids, plan, by_id)
    configs = [c for t in ids for c in plan[t]] + [b["config"] for b in beside]
    check_runs(configs)
    client = prepare(jobs, scheduler, client)  # all input checked: now create things
    out.mkdir(parents=True, exist_ok=True)
    ex = execute_cached(configs, cache, jobs=jobs, client=client, progress=progress,
                        meanwhile=meanwhile)
    models = S.table_models(ids)
    result = {
        "schema_version": SCHEMA_VERSION, "package_version": __version__, "created": _now(),
        "quick": bool(quick), "seeds": seeds, "base_config": base,
        "default_configs": {m: make_settings(model=m).to_dict() for m in sorted(models)},
        "tables": [S.summarise_table(by_id[t], plan[t], ex, out, seeds) for t in ids],
        "assumptions": ASSUMPTIONS, "not_given": data["setup_from_paper"]["not_given"],
        "paper_setup": data["setup_from_paper"], "paper_notes": data["notes"],
        "executor": {"scheduler": scheduler, "jobs": jobs},
        "cache": _cache_record(cache, ex),
        "failed": ex["failed"], "elapsed_s": ex["elapsed_s"], "versions": S.versions(),
    }
    result["paper_setting"] = [_beside_record(b, ex, out) for b in beside]
    first = {m: S.plan_first(plan, m) for m in models}
    result["models"] = {m: model_facts(first[m], data["setup_from_paper"]) for m in models}
    for m in models:
        notes = plant(m).notes
        if notes is not None:  # e.g. "fish_assumptions": assumed parameters and values
            result[result["models"][m]["notes_key"]] = notes(flatten(first[m].to_dict()))
    path = out / "study.json"
    atomic_write_text(path, dumps(result))
    if estimators is not None:
        run_estimator_study(out, kinds=estimators, seeds=seeds, base=base, cache_dir=cache,
                            jobs=jobs, quick=quick, progress=progress)
    _refuse_if_nothing_ran(ex, path, "study")
    return path


def run_estimator_study(out_dir, cells=None, kinds=("ekf", "ukf", "mhe"), seeds: int = 8,
                        base: dict | None = None, cache_dir=None, jobs=None, quick=False,
                        progress=True) -> dict:
    """The divergence cells (:data:`obsanalysis.study.estimators.CELLS`) with each
    estimator: (a) closed loops, run or taken from the cache, (b) every EKF-driven run's
    measurements replayed through the other estimators
    (:func:`obsanalysis.runtime.replay.replay`). Writes ``out_dir/estimators.json``
    (:mod:`obsanalysis.study.estimators`) and returns it."""
    from ..runtime.closed_loop import resolve
    from ..runtime.replay import replay
    from . import estimators as E

    kinds = E.parse_estimators(kinds)
    cells = E.CELLS if cells is None else tuple(cells)
    out = Path(out_dir)
    cache = Path(cache_dir) if cache_dir else out / "runs"
    plan = E.cell_configs(cells, seeds, kinds, base or {}, quick)
    ex = execute_cached([c for cs in plan.values() for c in cs], cache, jobs=jobs,
                        progress=progress)

    def summary(c):
        rec = ex["records"].get(c.key(__version__))
        return None if rec is None else rec["summary"]

    out_cells = []
    for tid, alpha in cells:
        closed = {k: [summary(c) for c in plan[(tid, float(alpha), k)]] for k in kinds}
        rows = []
        for s, c in enumerate(plan[(tid, float(alpha), "ekf")]):
            rec = ex["records"].get(c.key(__version__))
            if rec is None:
                continue
            arrays = read_run(rec["dir"], c.key(__version__))[1]
            run = resolve(c)
            reps = {k: replay(run, arrays, run.settings.replace(kind=k).estimator)["summary"]
                    for k in kinds if k != "ekf"}
            rows.append(E.seed_row(s, rec["summary"], reps, {k: closed[k][s] for k in kinds}))
        out_cells.append(E.cell_record(tid, float(alpha), kinds, closed, rows))
    result = E.study_record(out_cells, kinds, seeds, quick, ex["failed"])
    out.mkdir(parents=True, exist_ok=True)
    atomic_write_text(out / E.ESTIMATORS_FILE, dumps(result))
    return result


def paper_setting_plan(ids, plan: dict, by_id: dict) -> list[dict]:
    """One run in the paper's own setting per model whose defaults depart from it (its
    plant spec's ``paper_setting``, e.g. the fish's 0.2 s step and 1 s horizon): the
    first seed of the last alpha of the model's first table, with only those settings
    changed, so that the report can show it beside ours. Costs one run per such model."""
    out, seen = [], set()
    for t in ids:
        model = by_id[t]["model"]
        changes = plant(model).paper_setting
        if model in seen or not changes or not plan[t]:
            continue
        seen.add(model)
        alpha = float(by_id[t]["alphas"][-1])
        ours = min((c for c in plan[t] if c.nmpc.alpha == alpha),
                   key=lambda c: c.scenario.seed)
        out.append({"model": model, "table": t, "ours": ours,
                    "config": ours.replace(**changes), "changes": dict(changes)})
    return out


def _beside_record(b: dict, ex: dict, out: Path) -> dict:
    """study.json's record of a run in the paper's setting and its counterpart of ours."""
    from .tables import _rel

    def ref(c):
        rec = ex["records"].get(c.key(__version__))
        return _rel(rec["dir"], out) if rec else None

    def setting(c):
        return {"dt": c.simulation.dt, "horizon": c.nmpc.horizon}
    c, ours = b["config"], b["ours"]
    return {"model": b["model"], "table": b["table"], "alpha": c.nmpc.alpha,
            "seed": c.scenario.seed, "changes": b["changes"], "paper_run": ref(c),
            "ours_run": ref(ours), "paper_setting": setting(c), "our_setting": setting(ours)}


def run_sweep(model, target, metric, alphas, out_dir, seeds=1, ranges=None, noises=None,
              weights=None, jobs=None, scheduler=None, client=None, config_path=None,
              cache_dir=None, duration=None, progress=True) -> Path:
    """Run (or resume from the cache) a sweep and write ``out_dir/sweep.json``."""
    from .sweep import front, sweep_configs

    model = model_argument(model)
    alphas = parse_grid(alphas, "alphas", 0.0, 1.0) if isinstance(alphas, str) else \
        check_grid(alphas, "alphas", 0.0, 1.0)
    ranges = parse_grid(ranges, "ranges", 1e-9) if isinstance(ranges, str) else \
        None if ranges is None else check_grid(ranges, "ranges", 1e-9, empty=True)
    noises = parse_grid(noises, "noises", 1e-9) if isinstance(noises, str) else \
        None if noises is None else check_grid(noises, "noises", 1e-9, empty=True)
    w = parse_weights(weights) if (weights is None or isinstance(weights, str)) else weights
    base = load_config_file(config_path) if config_path else {}
    configs = sweep_configs(model, target, metric, alphas, seeds, base, ranges, noises,
                            duration)
    out = check_writable(out_dir)
    cache = check_writable(Path(cache_dir) if cache_dir else out / "runs")
    check_runs(configs)
    client = prepare(jobs, scheduler, client)  # all input checked: now create things
    out.mkdir(parents=True, exist_ok=True)
    model_file = _model_copy(model, out)  # the model as it ran, beside its results
    ex = execute_cached(configs, cache, jobs=jobs, client=client, progress=progress)
    result = {"schema_version": SCHEMA_VERSION, "package_version": __version__,
              "created": _now(), "model": model, "target": target, "metric": metric,
              "seeds": seeds, "alphas": alphas, "ranges": ranges, "noises": noises,
              "model_file": model_file,
              **front(configs, ex["records"], w),
              "runs": _run_refs(configs, ex, out),
              "cache": _cache_record(cache, ex),
              "failed": ex["failed"], "elapsed_s": ex["elapsed_s"],
              "base_config": configs[0].to_dict() if configs else {},
              "model_facts": model_facts(configs[0]) if configs else None}
    path = out / "sweep.json"
    atomic_write_text(path, dumps(result))
    _refuse_if_nothing_ran(ex, path, "sweep")
    return path


MODEL_COPY = "model.toml"
"""The copy of a sweep's model file beside its ``sweep.json`` (``model_file`` records it)."""


def _refuse_if_nothing_ran(ex: dict, path: Path, what: str) -> None:
    """Raise :class:`RunsFailed` when runs failed and none finished: a results file of
    failures only is no result (which runs failed and why are in ``path``)."""
    if ex["failed"] and not ex["records"]:
        first = ex["failed"][0]
        raise RunsFailed(f"all {len(ex['failed'])} runs of the {what} failed (listed under "
                         f"'failed' in {path}); the first, {first['run']}: {first['error']}",
                         path=path, failed=ex["failed"])


def model_argument(model) -> str:
    """A model argument as runs record it: a catalogue name as it is, a model file as its
    absolute path, resolved against the working directory now (a later run elsewhere, or
    a report, must not find another file of the same name)."""
    from ..models import REGISTRY

    text = str(model)
    if text in REGISTRY:
        return text
    p = Path(text).expanduser()
    if text.endswith(".toml") or p.is_file():
        return str(p.resolve())
    return text


def _model_copy(model: str, out: Path) -> dict | None:
    """Write the model file's text beside the results (:data:`MODEL_COPY`) and return
    ``{copy, sha256, source}``; None for a catalogue model (its name is its definition)."""
    import hashlib

    from ..results import read_input_file

    spec = plant(model)
    if not spec.source:  # a catalogue model
        return None
    text = read_input_file(model, "model file")
    digest = hashlib.sha256(text.encode()).hexdigest()
    if digest != spec.source:
        raise InputError(f"model file {model} changed while the sweep was being set up",
                         param="model")
    atomic_write_text(out / MODEL_COPY, text)
    return {"copy": MODEL_COPY, "sha256": digest, "source": model}


def _run_refs(configs, ex: dict, out: Path) -> list:
    """Where each finished run of a sweep lies (relative to the sweep directory), with its
    alpha, cell and seed: what the report draws paths and estimates from."""
    import os

    refs = []
    for c, k in zip(configs, ex["keys"]):
        rec = ex["records"].get(k)
        if rec is None:
            continue
        refs.append({"alpha": c.nmpc.alpha, "initial_range": c.scenario.initial_range,
                     "range_std": c.scenario.range_std, "seed": c.scenario.seed, "key": k,
                     "dir": os.path.relpath(Path(rec["dir"]).resolve(), out.resolve())})
    return refs


def model_facts(config: Settings, setup: dict | None = None) -> dict:
    """What a report says about a run's model, recorded in ``study.json`` (``models``)
    and ``sweep.json`` (``model_facts``), so that the report needs no model-specific code.

    ``name`` (the catalogue name, or a model file's own ``name``), ``description``,
    ``position`` (the relative position's states: two, or three with a depth-like one),
    ``states``, ``inputs``, ``outputs``, ``units``, ``input_labels`` (axis labels with
    units), ``notes_key`` (the study.json key of the plant's parameter notes, or None),
    ``departures`` (how ``config``'s runs depart from the paper's ``setup``, default
    ``setup_from_paper``; empty: they follow it) and ``not_given`` (the paper's open
    items that concern this model alone), all from the model and its plant spec.
    """
    from ..models import load_model
    from .tables import paper

    s = config.scenario
    spec = plant(s.model)
    m = load_model(s.model, **s.model_options)
    units = {str(k): str(v) for k, v in dict(m.units).items()}
    labels = list(spec.input_labels) or [
        f"{u} ({units[u]})" if units.get(u) else u for u in m.input_names]
    setup = paper()["setup_from_paper"] if setup is None else setup
    departures = spec.departures(flatten(config.to_dict()), setup) if spec.departures else []
    position = list((getattr(m, "closed_loop", None) or {}).get("position") or ()) or (
        [m.state_names[i] for i in m.position] if m.position is not None else [])
    return {"name": m.name, "description": m.description or "",
            "position": position,
            "states": list(m.state_names), "inputs": list(m.input_names),
            "outputs": list(m.output_names), "units": units, "input_labels": labels,
            "notes_key": f"{s.model}_assumptions" if spec.notes is not None else None,
            "departures": departures, "not_given": list(spec.not_given)}


# -- the report -----------------------------------------------------------------------------

FRONT_DEFAULTS = {"alphas": "0:1:11", "ranges": "3,7,12", "noise": "0.1"}
FRONT_QUICK = {"alphas": "0:1:5", "ranges": "3,7", "noise": "0.1"}


def front_metrics(model: str) -> tuple:
    """The metrics whose fronts ``report --fronts`` sweeps for ``model`` (its plant spec)."""
    return plant(model).front_metrics


def front_plan(tables, *, fronts: bool = True, quick: bool = False, alphas=None,
               ranges=None, noise=None, weights=None) -> dict | None:
    """What ``fronts`` sweeps: grids (validated) and the scenarios of the chosen ``tables``.

    Returns None without ``fronts``. Bad grids or weights raise InputError here, before
    any run starts. The alpha grid, the divergence map's ranges and noise default to
    :data:`FRONT_DEFAULTS` (:data:`FRONT_QUICK` with ``quick``).
    """
    if not fronts:
        return None
    from .tables import paper

    dflt = FRONT_QUICK if quick else FRONT_DEFAULTS
    given = {"alphas": alphas, "ranges": ranges, "noise": noise}
    grid = {k: given[k] or v for k, v in dflt.items()}
    parse_grid(grid["alphas"], "alphas", 0.0, 1.0)
    parse_grid(grid["ranges"], "ranges", 1e-9)
    parse_grid(grid["noise"], "noise", 1e-9)
    weights = parse_weights(weights) if weights is None or isinstance(weights, str) \
        else weights
    by_id = {t["id"]: t for t in paper()["tables"]}
    scenarios = list(dict.fromkeys((by_id[t]["model"], by_id[t]["target"]) for t in tables))
    return {**grid, "weights": weights, "scenarios": scenarios}


def run_fronts(plan: dict, study_dir: Path, cache_dir: Path, seeds: int, *,
               quick: bool = False, jobs=None, scheduler=None, config_path=None,
               progress=True) -> list:
    """Run (or resume) one sweep per scenario and metric of ``plan``
    (:func:`front_plan`); returns the sweep directories."""
    out = []
    for model, target in plan["scenarios"]:
        for metric in front_metrics(model):
            d = study_dir / "sweeps" / f"{model}_{target}_{metric}"
            run_sweep(model, target, metric, plan["alphas"], d, seeds=seeds,
                      ranges=plan["ranges"], noises=plan["noise"], weights=plan["weights"],
                      jobs=jobs, scheduler=scheduler, config_path=config_path,
                      cache_dir=cache_dir,
                      duration=plant(model).quick_duration if quick else None,
                      progress=progress)
            out.append(d)
    return out


def report_models(study_dir: Path | None, sweeps) -> list[str]:
    """The models a report derives: its study's tables' and its sweeps' (in order, each
    once). A sweep's model is the copy recorded beside it (:func:`sweep_model`), never a
    path looked up again from wherever the report runs."""
    import json

    from ..report.load import load_sweeps

    names = []
    if study_dir is not None:
        study = json.loads((Path(study_dir) / "study.json").read_text(encoding="utf-8"))
        names += [str(t.get("model")) for t in study.get("tables", [])]
    seen, out = set(), []
    for name, ident in [(n, n) for n in names] + [sweep_model(sw) for sw in
                                                  load_sweeps(sweeps or [])]:
        if ident not in seen:
            seen.add(ident)
            out.append(name)
    return out


def sweep_model(sw) -> tuple[str, str]:
    """``(model, identity)`` of a loaded sweep: the model file copy beside its
    ``sweep.json`` (checked against the recorded SHA-256) or its catalogue name; the
    identity (the hash, or the name) tells two sweeps of the same model.

    Raises
    ------
    InputError
        The copy is missing or changed, or an older sweep names a model file by a
        relative path (it would be looked up from the report's working directory).
    """
    import hashlib

    from ..models import REGISTRY

    rec = sw.raw.get("model_file")
    where = sw.path / "sweep.json"
    if isinstance(rec, dict) and rec.get("copy"):
        copy = sw.path / str(rec["copy"])
        try:
            digest = hashlib.sha256(copy.read_bytes()).hexdigest()
        except OSError:
            raise InputError(f"{where}: its model copy {copy} is missing") from None
        if digest != rec.get("sha256"):
            raise InputError(f"{where}: its model copy {copy} has changed since the sweep "
                             "ran (SHA-256 differs)")
        return str(copy), digest
    if sw.model in REGISTRY:
        return sw.model, sw.model
    p = Path(sw.model)
    if not p.is_absolute():
        raise InputError(f"{where}: the model file {sw.model!r} is recorded by a relative "
                         "path and without a copy (an older sweep); run the sweep again")
    return str(p), str(p)


def run_report(tables=None, out_dir="reports", *, quick: bool = False, jobs=None,
               scheduler=None, seeds=None, cache_dir=None, config_path=None,
               formats=None, fronts: bool = False, alphas=None, ranges=None,
               noise=None, weights=None, sweeps=None, progress=True,
               estimators=None) -> dict:
    """``obsanalysis report``: the study (unless only ``sweeps`` are rendered), the
    ``fronts`` sweeps, the derivations, then HTML and/or PDF.

    Parameters
    ----------
    tables : str or sequence of str, optional
        ``"all"``, ``"I-VI"``, ``"I,III"``, a list of table ids, or ``"none"`` for no
        study (default: all, or none when ``sweeps`` are given).
    out_dir : path-like
        The report's directory (the study goes to ``out_dir/study``).
    quick, jobs, scheduler, seeds, cache_dir, config_path
        As :func:`run_study`.
    formats : str or sequence of str, optional
        ``"html"``, ``"pdf"``, ``"html,pdf"`` or a sequence of those (default both).
    fronts : bool
        Add one alpha sweep per scenario and metric (trade-off fronts, recommendations,
        divergence maps); ``alphas``, ``ranges``, ``noise`` (grids, as :func:`run_sweep`)
        and ``weights`` (``"tracking=1,estimation=2"`` or a dict) shape them.
    sweeps : str or sequence of path-like, optional
        Existing sweep directories (``"DIR,DIR"`` or a list) to render too.
    estimators : str, optional
        ``"ekf,ukf,mhe"``: also run the divergence cells with these estimators (closed
        loop and replayed, :func:`run_estimator_study`) for the report's ``estimators``
        section. Not by default: 120 more runs than the default report's.
    progress : bool or Progress
        One progress bar over the whole command (True), none (False), or a shared one.

    Returns
    -------
    dict
        :func:`obsanalysis.report.render.render_report`'s ``{format: path}``. Every
        input is checked before anything runs or is created.
    """
    from ..report.render import FORMATS
    from .executor import check_jobs
    from .tables import TABLE_IDS, resolve_seeds

    formats = FORMATS if formats is None else parse_formats(
        formats if isinstance(formats, str) else ",".join(formats), FORMATS)
    sweeps = parse_sweep_dirs(sweeps)
    from ..report.load import load_sweeps

    load_sweeps(sweeps)  # a malformed sweep.json is refused before anything runs
    spec = tables if tables is not None else ("none" if sweeps else "all")
    if isinstance(spec, str):
        ids = [] if spec.strip().lower() == "none" else parse_tables(spec, TABLE_IDS)
    else:
        ids = parse_tables(",".join(spec), TABLE_IDS) if spec else []
    if not ids and not sweeps:
        raise InputError("tables='none' leaves nothing to report: give sweeps DIR[,DIR...]",
                         param=("tables", "sweeps"))
    seeds = resolve_seeds(seeds)
    if estimators is not None:
        from .estimators import parse_estimators

        estimators = parse_estimators(estimators)
        if not ids:
            raise InputError("estimators needs a study: give tables", param="estimators")
    plan = front_plan(ids, fronts=fronts, quick=quick, alphas=alphas, ranges=ranges,
                      noise=noise, weights=weights)
    check_jobs(jobs)
    check_writable(out_dir)  # the study checks the rest before creating anything
    own = not isinstance(progress, Progress)
    bar = Progress(0, bool(progress), unit="step") if own else progress
    try:
        return _report(Path(out_dir), ids, seeds, plan, sweeps, formats, bar, quick=quick,
                       jobs=jobs, scheduler=scheduler, cache_dir=cache_dir,
                       config_path=config_path, estimators=estimators)
    finally:
        if own:
            bar.close()


def _report(out: Path, tables, seeds, plan, sweeps, formats, bar, *, quick, jobs,
            scheduler, cache_dir, config_path, estimators=None) -> dict:
    """:func:`run_report` after its input is checked."""
    from ..diskcache import DiskCache
    from ..report.render import render_report
    from ..symbolic.latex import derivations_for

    shown = bar if bar.enabled else False
    study_dir = None
    if tables:
        from .tables import table_models

        def derive_meanwhile():
            """The tables' derivations while their runs execute, into the study's report
            cache, where :func:`derivations_for` below finds them; a failure is left to
            that call, which says it."""
            try:
                derivations_for(table_models(tables), DiskCache.for_study(out / "study"))
            except ObsError:
                pass

        study_json = run_study(tables, out / "study", quick=bool(quick), jobs=jobs,
                               scheduler=scheduler, seeds=seeds, config_path=config_path,
                               cache_dir=cache_dir, progress=shown, estimators=estimators,
                               meanwhile=derive_meanwhile)
        study_dir = Path(study_json).parent
    sweeps = list(sweeps)
    if plan is not None and study_dir is not None:
        runs = Path(cache_dir) if cache_dir else study_dir / "runs"
        sweeps += run_fronts(plan, study_dir, runs, seeds, quick=bool(quick), jobs=jobs,
                             scheduler=scheduler, config_path=config_path,
                             progress=bar.enabled)
    bar.add(1)
    store = DiskCache.for_study(study_dir if study_dir is not None else out)
    derivations = derivations_for(report_models(study_dir, sweeps), store)
    bar.step("derivations")
    return render_report(study_dir, out, formats, derivations=derivations,
                         sweeps=sweeps or None, jobs=jobs, progress=bar)
