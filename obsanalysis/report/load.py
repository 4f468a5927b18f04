"""Reading a study directory (docs/CONTRACTS.md) into small objects the report sections use.

Nothing here computes results: it reads ``study.json``, each run's ``summary.json`` and,
on demand, its ``trajectory.npz``; and the ``sweep.json`` files of alpha sweeps
(:func:`obsanalysis.study.pipeline.run_sweep`).
A run listed in ``study.json`` whose files are absent
or unreadable is kept, with ``status`` ``"missing"`` or ``"corrupt"``, so the report can
say so instead of silently dropping it.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .._version import SCHEMA_VERSION
from ..errors import InputError
from ..results import CorruptResult, read_summary, read_trajectory
from ..settings import flatten
from . import schema

ROW_KEYS = ("estimation_error_max", "estimation_error_mean",
            "tracking_error_min", "tracking_error_mean")


@dataclass
class Run:
    """One closed-loop run of a table cell.

    ``status`` is ``"ok"``, ``"missing"`` (no summary.json) or ``"corrupt"`` (unreadable).
    """

    key: str
    path: Path
    alpha: float | None
    seed: int | None
    status: str
    summary: dict | None = None
    problem: str = ""
    _trajectory: dict | None = field(default=None, repr=False)

    @property
    def ok(self) -> bool:
        return self.status == "ok"

    def trajectory(self) -> dict | None:
        """The run's arrays (``trajectory.npz``), or None if absent or unreadable."""
        if self._trajectory is None and self.ok:
            try:
                self._trajectory = read_trajectory(self.path, self.summary)
            except CorruptResult as exc:
                self.problem = f"trajectory.npz unusable: {exc}"
                return None
        return self._trajectory


@dataclass
class Table:
    """One paper table: its scenario, alphas, our rows, the paper's rows and its runs."""

    id: str
    model: str
    target: str
    metric: str
    alphas: list
    ours: dict
    paper: dict
    runs: list
    figure: int | None = None
    raw: dict = field(default_factory=dict, repr=False)

    @property
    def ensemble(self) -> dict | None:
        """``{"seeds", "mean", "ci95", "per_seed", ...}`` of a multi-seed study, else None."""
        ens = self.raw.get("ensemble")
        return ens if isinstance(ens, dict) and int(ens.get("seeds") or 1) > 1 else None

    @property
    def seed(self):
        """The seed of the single realisation in ``ours`` (the first seed)."""
        return self.raw.get("ours_seed", 0)

    def run_for(self, alpha) -> Run | None:
        """The first usable run (lowest seed) of ``alpha``, else None."""
        cands = [r for r in self.runs if r.ok and r.alpha is not None
                 and abs(r.alpha - alpha) < 1e-12]
        return min(cands, key=lambda r: r.seed or 0) if cands else None


@dataclass
class Study:
    """A loaded study directory."""

    path: Path
    raw: dict
    tables: list
    claims: list
    config: dict
    versions: dict


def _read_json(path: Path) -> dict:
    with open(path, encoding="utf-8") as fh:
        try:
            return json.load(fh)
        except RecursionError:  # arrays nested thousands deep
            raise ValueError("arrays or objects nest too deeply") from None


def _run_path(study_dir: Path, key: str) -> Path:
    """A run reference as written in study.json: absolute, relative to the study, or a bare key."""
    p = Path(key)
    if p.is_absolute():
        return p
    return next((c for c in (study_dir / p, study_dir / "runs" / p) if c.is_dir()), study_dir / p)


def _load_run(study_dir: Path, ref, alpha, seed=None) -> Run:
    if isinstance(ref, dict):
        key = str(ref.get("key") or ref.get("dir") or ref.get("name") or "")
        alpha = ref.get("alpha", alpha)
        seed = ref.get("seed", seed)
    else:
        key = "" if ref is None else str(ref)
    path = _run_path(study_dir, key)
    if not key or not (path / "summary.json").is_file():
        return Run(key, path, alpha, seed, "missing", problem="no summary.json")
    try:
        summary = read_summary(path)  # verified: hash and schema
        cfg = flatten(summary["config"])
    except CorruptResult as exc:
        return Run(key, path, alpha, seed, "corrupt", problem=f"summary.json unusable: {exc}")
    alpha = cfg.get("alpha", alpha)
    seed = cfg.get("seed", seed)
    return Run(key, path, None if alpha is None else float(alpha), seed, "ok", summary)


def load_run(study_dir, ref, alpha=None) -> Run:
    """One run referenced in ``study.json`` (a path relative to the study, absolute, or a
    bare key), with ``status`` "missing" or "corrupt" when it cannot be read."""
    return _load_run(Path(study_dir), ref, alpha)


def _rows_from_runs(runs: list, alphas: list) -> dict:
    rows = {}
    for key in ROW_KEYS:
        block, stat = key.rsplit("_", 1)
        vals = []
        for a in alphas:
            got = [r.summary[block][stat] for r in runs if r.ok and r.alpha is not None
                   and abs(r.alpha - a) < 1e-12 and block in r.summary]
            vals.append(float(np.mean(got)) if got else None)
        rows[key] = vals
    return rows


def _runs(study_dir: Path, refs: list, alphas: list) -> list:
    """Runs of a table; ``refs`` is one entry per alpha (a run, or a list of runs per seed),
    or a flat list of runs whose alphas are read from their summaries."""
    aligned = len(refs) == len(alphas)
    runs = []
    for i, ref in enumerate(refs):
        alpha = alphas[i] if aligned else None
        if isinstance(ref, list):
            runs += [_load_run(study_dir, r, alpha, seed=j) for j, r in enumerate(ref)]
        else:
            runs.append(_load_run(study_dir, ref, alpha))
    return runs


def _table(raw: dict, study_dir: Path) -> Table:
    for name in ("id", "model", "target", "metric", "alphas"):
        if name not in raw:
            raise InputError(f"study.json: a table has no {name!r} field")
    alphas = [float(a) for a in raw["alphas"]]
    runs = _runs(study_dir, list(raw.get("runs") or []), alphas)
    ours = dict(raw.get("ours") or {})
    from_runs = _rows_from_runs(runs, alphas)
    for key in ROW_KEYS:
        ours.setdefault(key, from_runs[key])
    return Table(id=str(raw["id"]), model=str(raw["model"]), target=str(raw["target"]),
                 metric=str(raw["metric"]), alphas=alphas, ours=ours,
                 paper=dict(raw.get("paper") or {}), runs=runs, figure=raw.get("figure"),
                 raw=raw)


def empty_study() -> Study:
    """A study with no tables: a report of sweeps alone."""
    return Study(path=Path("."), raw={}, tables=[], claims=[], config={}, versions={})


def read_study(study_dir) -> dict:
    """``study_dir/study.json`` parsed and checked (:mod:`.schema`); InputError else."""
    path = Path(study_dir)
    file = path / "study.json"
    if not file.is_file():
        raise InputError(f"no study.json in {path}")
    try:
        raw = _read_json(file)
    except (OSError, ValueError) as exc:
        raise InputError(f"{file}: unreadable study file ({exc})") from exc
    if not isinstance(raw, dict) or raw.get("schema_version") != SCHEMA_VERSION:
        got = raw.get("schema_version") if isinstance(raw, dict) else None
        raise InputError(f"{file}: schema_version {got!r}, this report reads "
                         f"{SCHEMA_VERSION}")
    schema.check(raw, schema.STUDY, file)  # every field read below, before any is used
    return raw


def load_study(study_dir, raw: dict | None = None) -> Study:
    """Read ``study_dir/study.json`` (or take ``raw``, its tables recomputed from the
    runs, :func:`obsanalysis.study.tables.recheck`) and the summaries of its runs.

    Raises
    ------
    InputError
        No study.json, unreadable JSON, another schema version or a malformed table.
    """
    path = Path(study_dir)
    if raw is None:
        raw = read_study(path)
    else:
        schema.check(raw, schema.STUDY, path / "study.json")
    tables = [_table(t, path) for t in raw.get("tables", [])]
    claims = list(raw.get("claims") or [])
    for t in raw.get("tables", []):  # claims may also sit with their table
        claims += [dict(c, table=c.get("table", t["id"])) for c in t.get("claims") or []]
    config = raw.get("config")
    if config is None:  # everything but the per-table results is configuration
        config = {k: v for k, v in raw.items() if k not in ("tables", "claims", "versions")}
    return Study(path=path, raw=raw, tables=tables, claims=claims, config=dict(config),
                 versions=dict(raw.get("versions") or {}))


@dataclass
class Sweep:
    """One alpha sweep (``sweep.json``): a scenario and metric, its front and divergence map."""

    path: Path
    model: str
    target: str
    metric: str
    seeds: int
    alphas: list
    ranges: list | None
    noises: list | None
    points: list
    best: dict | None
    weights: dict
    divergence_map: list
    raw: dict = field(default_factory=dict, repr=False)

    @property
    def facts(self) -> dict:
        """What ``sweep.json`` records about the model (``model_facts``: names of its
        states, inputs and outputs, units, ...); empty for an older sweep."""
        f = self.raw.get("model_facts")
        return f if isinstance(f, dict) else {}

    @property
    def label(self) -> str:
        """The model's own name (a model file's ``name``), else what the sweep was given."""
        return str(self.facts.get("name") or self.model)

    @property
    def runs(self) -> int:
        """Runs that finished, over the whole grid."""
        return int(sum(c.get("runs") or 0 for c in self.divergence_map))

    @property
    def has_grid(self) -> bool:
        """True when the sweep varied the initial range or the range noise."""
        return bool(self.ranges) or bool(self.noises)


def load_sweep(path) -> Sweep:
    """Read a sweep directory's ``sweep.json`` (or that file itself).

    Raises
    ------
    InputError
        No such file, unreadable JSON, another schema version or a missing field.
    """
    p = Path(path)
    file = p / "sweep.json" if p.is_dir() else p
    try:
        raw = _read_json(file)
    except (OSError, ValueError) as exc:
        raise InputError(f"{file}: unreadable sweep file ({exc})") from exc
    if not isinstance(raw, dict) or raw.get("schema_version") != SCHEMA_VERSION:
        raise InputError(f"{file}: not a sweep file of schema_version {SCHEMA_VERSION}")
    schema.check(raw, schema.SWEEP, file)  # every field read below, before any is used
    return Sweep(path=file.parent, model=str(raw["model"]), target=str(raw["target"]),
                 metric=str(raw["metric"]), seeds=int(raw.get("seeds") or 1),
                 alphas=[float(a) for a in raw.get("alphas") or []],
                 ranges=raw.get("ranges"), noises=raw.get("noises"),
                 points=list(raw["points"]), best=raw.get("best"),
                 weights=dict(raw.get("weights") or {"tracking": 1.0, "estimation": 1.0}),
                 divergence_map=list(raw.get("divergence_map") or []), raw=raw)


def load_sweeps(paths) -> list:
    """:func:`load_sweep` of each path, in order."""
    return [load_sweep(p) for p in paths]
