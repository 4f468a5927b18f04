"""The Python API: functions returning result objects (as python-control does).

Everything the command line does is reachable from a notebook::

    import obsanalysis as oa
    m = oa.load_model("examples/auv_dvl.toml")   # a Model; it remembers its file
    d = oa.derive(m)                     # d.generic_rank, d.to_dict()
    r = oa.simulate(m, target="moving", metric="O2", alpha=0.4, duration=20)
    r.tracking_error.mean, r.trajectory["x_true"]; r.plot(); r.save("run/")
    r.settings.nmpc.horizon              # the resolved, nested settings
    again = oa.simulate(settings=r.settings)          # the same run, bit for bit
    r2 = oa.simulate("unicycle", settings={"nmpc": {"horizon": 2.0}})
    s = oa.run_study("I", "study/", quick=True)   # s.tables, s.claims, s.table("I")
    w = oa.run_sweep(m, "static", "O2", "0:1:5", "sweep/")  # w.points, w.cells, w.plot()
    rep = oa.render_report(s, "report/", formats=("html",))   # rep.html
    rep = oa.report("I,VII", "report/", quick=True, fronts=True)   # study + fronts + render

A model is given as a :class:`~obsanalysis.model.Model` (read from a file or the
catalogue's), a catalogue name, or a model file path (``str`` or :class:`~pathlib.Path`,
resolved against the working directory at the call). Errors name the keyword arguments
(``jobs must be at least 1``); a study or sweep whose runs all fail raises
:class:`~obsanalysis.errors.RunsFailed`, one whose runs partly fail says which
and why in ``failures``.

Heavy modules (SymPy, CasADi) are imported when a function is called, not on
``import obsanalysis``.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path

from .errors import InputError

# -- results you can look at -----------------------------------------------------------------


@dataclass(frozen=True)
class Stats:
    """Statistics of an error norm over a run (m): what ``summary.json`` records of it
    (``tracking_error`` has ``min``, ``mean``, ``final``; ``estimation_error`` ``max``,
    ``mean``, ``final``); a field not recorded is None."""

    mean: float | None = None
    min: float | None = None
    max: float | None = None
    final: float | None = None

    @classmethod
    def of(cls, d) -> Stats:
        """The statistics of a ``summary.json`` block (a dict; anything else: all None)."""
        d = d if isinstance(d, dict) else {}
        return cls(**{k: (None if d.get(k) is None else float(d[k]))
                      for k in ("mean", "min", "max", "final")})


def table_object(rows: list, columns: list | None = None):
    """``rows`` (dicts) as a :class:`pandas.DataFrame` when pandas is installed, else the
    list itself (plain rows)."""
    try:
        import pandas as pd
    except ImportError:
        return rows
    return pd.DataFrame(rows, columns=columns)


@dataclass(frozen=True)
class SimulationResult:
    """One closed-loop run.

    Attributes
    ----------
    summary : dict
        What ``summary.json`` holds (docs/CONTRACTS.md).
    trajectory : dict of numpy arrays
        What ``trajectory.npz`` holds.
    """

    summary: dict
    trajectory: dict = field(repr=False)

    @property
    def settings(self):
        """The resolved :class:`~obsanalysis.settings.Settings` the run used (rebuilt from
        ``summary["config"]``): ``simulate(settings=r.settings)`` repeats the run exactly."""
        from .settings import from_dict

        return from_dict(self.summary["config"])

    @property
    def tracking_error(self) -> Stats:
        """Distance to the target (m): ``.min``, ``.mean``, ``.final``."""
        return Stats.of(self.summary.get("tracking_error"))

    @property
    def estimation_error(self) -> Stats:
        """Position estimation error (m): ``.max``, ``.mean``, ``.final``."""
        return Stats.of(self.summary.get("estimation_error"))

    @property
    def diverged(self) -> bool:
        """Whether the EKF diverged (its NEES above the bound while the error is large)."""
        return bool((self.summary.get("ekf") or {}).get("diverged"))

    @property
    def solver(self) -> str:
        """The NLP solver that ran (``summary["solver"]["name"]``)."""
        return str((self.summary.get("solver") or {}).get("name"))

    @property
    def failures(self) -> int:
        """Steps whose NMPC solve failed."""
        return int((self.summary.get("solver") or {}).get("failures") or 0)

    @property
    def key(self) -> str:
        """The run's cache key (of the request it ran, ``summary["key"]``)."""
        return str(self.summary.get("key"))

    @property
    def states(self) -> list:
        """The model's state names, in the order of ``trajectory["x_true"]``'s columns."""
        return list(self.summary.get("config", {}).get("state_names") or [])

    def plot(self, what=("path", "errors", "inputs")):
        """A :class:`matplotlib.figure.Figure` of the run: the path of the vehicle and the
        target (``"path"``), estimation error with the EKF's 2σ bound and tracking error
        (``"errors"``), the inputs against their bounds (``"inputs"``)."""
        from .plots import plot_run

        return plot_run(self, (what,) if isinstance(what, str) else tuple(what))

    def save(self, directory) -> Path:
        """Write ``summary.json`` and ``trajectory.npz`` into ``directory`` (atomically,
        with their hashes); returns the directory, absolute."""
        from .results import check_run_dir, write_run

        d = check_run_dir(_absolute(directory))
        write_run(d, self.summary, self.trajectory)
        return d


@dataclass(frozen=True)
class _Written:
    """A results file written to ``path`` (beside its runs), with its parsed ``data``."""

    path: Path
    data: dict = field(repr=False)

    @property
    def directory(self) -> Path:
        return self.path.parent

    @property
    def failed(self) -> list:
        """The runs that failed (each with its error), recorded rather than hidden."""
        return self.data.get("failed", [])

    @property
    def failures(self) -> list:
        """``[{"run", "error", "key"}]`` of the runs that failed, and why (empty if none)."""
        return [{"run": f.get("run"), "error": f.get("error"), "key": f.get("key")}
                for f in self.failed]

    @classmethod
    def read(cls, path):
        import json

        return cls(Path(path), json.loads(Path(path).read_text("utf-8")))


@dataclass(frozen=True)
class StudyResult(_Written):
    """A study written to ``path`` (``study.json`` and its runs)."""

    @property
    def tables(self) -> list:
        return self.data["tables"]

    @property
    def claims(self) -> list:
        return [c for t in self.data["tables"] for c in t.get("claims", [])]

    @property
    def estimators(self) -> dict | None:
        """``estimators.json`` beside the study (``run_study(estimators="ekf,ukf,mhe")``,
        :mod:`obsanalysis.study.estimators`), or None when it was not run."""
        import json

        p = self.path.parent / "estimators.json"
        return json.loads(p.read_text("utf-8")) if p.is_file() else None

    def table(self, name: str):
        """Table ``name`` (``"I"``) per alpha: ours (first seed), the ensemble's mean and
        the paper's value of each row, and the EKF divergence fraction; a
        :class:`pandas.DataFrame` when pandas is installed, else a list of dicts."""
        t = next((t for t in self.tables if str(t.get("id")) == str(name)), None)
        if t is None:
            raise InputError(f"no table {name!r} in {self.path} (tables: "
                             f"{', '.join(str(t.get('id')) for t in self.tables)})",
                             param="name")
        ours, paper = t.get("ours") or {}, t.get("paper") or {}
        mean = (t.get("ensemble") or {}).get("mean") or {}
        div = t.get("divergence_fraction") or []
        rows = []
        for i, a in enumerate(t.get("alphas") or []):
            row = {"table": t.get("id"), "metric": t.get("metric"), "alpha": float(a)}
            for k in ours:
                row[k] = _at(ours.get(k), i)
                row[f"{k}_paper"] = _at(paper.get(k), i)
                row[f"{k}_mean"] = _at(mean.get(k), i)
            row["divergence_fraction"] = _at(div, i)
            rows.append(row)
        return table_object(rows)


def _at(values, i):
    return values[i] if isinstance(values, list) and i < len(values) else None


@dataclass(frozen=True)
class SweepResult(_Written):
    """A dense alpha sweep written to ``path`` (``sweep.json`` and its runs)."""

    @property
    def points(self) -> list:
        """Per alpha: ``alpha``, ``runs``, ``tracking_mean``, ``estimation_mean`` (with
        their 95 % intervals), ``divergence_fraction``, ``pareto``, ``objective`` (None for
        a point without finished runs). With ``ranges``/``noises`` these pool the grid's
        cells (``pooled``); :attr:`cells` has one front per cell."""
        return self.data["points"]

    @property
    def cells(self) -> list:
        """One front per (initial range, range noise) cell: ``[{initial_range,
        range_std, points, best}]`` (one cell, equal to :attr:`points`, without a grid)."""
        return self.data.get("cells") or [{"initial_range": None, "range_std": None,
                                            "points": self.points, "best": self.best}]

    @property
    def pooled(self) -> bool:
        """True when :attr:`points` pool several grid cells (a sweep over ranges or noise
        levels): compare :attr:`cells`, never these, with another sweep."""
        return bool(self.data.get("pooled"))

    @property
    def best(self) -> dict | None:
        """The point of smallest weighted objective (``weights``)."""
        return self.data.get("best")

    def table(self):
        """The fronts, one row per (cell, alpha): a DataFrame if pandas is present."""
        rows = []
        for c in self.cells:
            for p in c.get("points") or []:
                t, e = p.get("tracking_ci95") or [None, None], \
                    p.get("estimation_ci95") or [None, None]
                rows.append({"initial_range": c.get("initial_range"),
                             "range_std": c.get("range_std"), "alpha": p.get("alpha"),
                             "runs": p.get("runs"), "tracking_mean": p.get("tracking_mean"),
                             "tracking_lo": t[0], "tracking_hi": t[1],
                             "estimation_mean": p.get("estimation_mean"),
                             "estimation_lo": e[0], "estimation_hi": e[1],
                             "divergence_fraction": p.get("divergence_fraction"),
                             "pareto": p.get("pareto")})
        return table_object(rows)

    def plot(self):
        """A :class:`matplotlib.figure.Figure` of the front: mean tracking against mean
        estimation error per alpha (95 % bars), one panel per grid cell."""
        from .plots import plot_sweep

        return plot_sweep(self)


@dataclass(frozen=True)
class ReportResult:
    """The files of a rendered report, by format."""

    paths: dict

    @property
    def html(self) -> Path | None:
        return Path(self.paths["html"]) if "html" in self.paths else None

    @property
    def pdf(self) -> Path | None:
        return Path(self.paths["pdf"]) if "pdf" in self.paths else None


def _absolute(path):
    """``path`` made absolute against the working directory now (a later change of it, or
    another thread's, cannot move the output); an empty or non-path value is returned as
    it is, for the checks downstream to refuse by name."""
    if isinstance(path, (str, os.PathLike)) and str(os.fspath(path)).strip():
        return Path(os.fspath(path)).absolute()
    return path


# -- models as arguments ---------------------------------------------------------------------

def load_model(name_or_path, **options):
    """A :class:`~obsanalysis.model.Model`: a catalogue name or a ``.toml`` model file
    (``str`` or path-like, relative to the working directory).

    ``options`` are the catalogue model's (``range_output="half_squared"``, ...); a model
    file takes ``range_output`` alone (``"half_squared"`` or ``"range"``, overriding its
    ``range_form``). A model file's Model remembers the file, its text and the options, so
    that passing it to :func:`simulate` or :func:`run_sweep` runs exactly that model.
    """
    from .models import load_model as _load

    return _load(os.fspath(name_or_path) if isinstance(name_or_path, os.PathLike)
                 else str(name_or_path), **options)


def model_argument(model, param: str = "model") -> str:
    """What runs record as their model: a catalogue name, or a model file's absolute path.

    ``model`` is a :class:`~obsanalysis.model.Model` (read from a file: that file, or
    when the file has changed since, a copy of the text it was read from; a catalogue
    model with its default options: its name), a catalogue name, or a path (``str`` or
    path-like, resolved against the working directory now).
    """
    from .model import Model
    from .study.pipeline import model_argument as _argument

    if isinstance(model, Model):
        return _model_object(model, param)
    if isinstance(model, os.PathLike):
        return str(Path(os.fspath(model)).expanduser().resolve())
    if isinstance(model, str) and model.strip():
        return _argument(model)
    raise InputError(f"{param} must be a Model, a catalogue name or a model file path, not "
                     f"{type(model).__name__} {model!r}", param=param)


def model_options(model) -> dict:
    """The load options a model file's :class:`~obsanalysis.model.Model` was read with
    (``{"range_output": ...}``, else empty): a run of it sets them as
    ``scenario.model_options``."""
    return dict(getattr(model, "source_options", None) or {})


def _with_model_options(model, options: dict) -> dict:
    """``options`` (of :func:`run_study`/:func:`run_sweep`) with ``model``'s load options
    (:func:`model_options`) added to their ``settings``."""
    extra = model_options(model)
    if not extra:
        return options
    if options.get("config_path") is not None:
        raise InputError("model was read with options "
                         f"({', '.join(f'{k}={v!r}' for k, v in extra.items())}); give them "
                         "in settings={'scenario': {'model_options': ...}} with the path, not "
                         "with config_path", param=("model", "config_path"))
    from .settings import Settings, tables_of

    given = options.get("settings")
    tables = tables_of(given.to_dict() if isinstance(given, Settings) else given or {})
    scenario = dict(tables.get("scenario") or {})
    scenario["model_options"] = {**dict(scenario.get("model_options") or {}), **extra}
    return {**options, "settings": {**tables, "scenario": scenario}}


def _model_object(model, param: str) -> str:
    import hashlib

    from .model import model_hash
    from .models import REGISTRY
    from .models import load_model as _load

    source, text = getattr(model, "source", None), getattr(model, "source_text", None)
    if source and text is not None:
        from .models.modelfile import loads_toml

        if model_hash(loads_toml(text, source, **model_options(model))) != model_hash(model):
            raise InputError(f"{param}: this Model was changed after it was read from "
                             f"{source}; write the changed model to a model file and pass "
                             "that", param=param)
        path = Path(source)
        try:
            same = path.is_file() and path.read_text(encoding="utf-8") == text
        except OSError:
            same = False
        if same:
            return str(path)
        from .diskcache import user_cache_root  # the file changed or went: the text as loaded

        digest = hashlib.sha256(text.encode()).hexdigest()[:20]
        copy = user_cache_root() / "models" / digest / path.name
        if not copy.is_file():
            from .results import atomic_write_text

            copy.parent.mkdir(parents=True, exist_ok=True)
            atomic_write_text(copy, text)
        return str(copy)
    name = getattr(model, "name", None)
    if name in REGISTRY and model_hash(_load(name)) == model_hash(model):
        return name
    raise InputError(f"{param}: this Model was built in Python, not read from a model file "
                     "or the catalogue with its defaults; write it as a TOML model file "
                     "(examples/README.md) or pass a catalogue name with "
                     "settings={'scenario': {'model_options': ...}}", param=param)


def derive(model, order=None, **options):
    """The observability analysis (the ``derive`` command) of a
    :class:`~obsanalysis.model.Model`, a catalogue name or a model file path.

    Returns a :class:`~obsanalysis.symbolic.derivation.Derivation` (``.generic_rank``,
    ``.to_dict()``); ``options`` as :func:`obsanalysis.symbolic.derivation.derive` (``at``,
    ``when``, ``input_derivatives``, ...).
    """
    from .model import Model
    from .symbolic.derivation import derive as _derive

    m = model if isinstance(model, Model) else load_model(model)
    return _derive(m, order=order, **options)


# -- running -----------------------------------------------------------------------------------

def simulate(model=None, target: str | None = None, metric: str | None = None,
             alpha: float | None = None, seed: int | None = None,
             duration: float | None = None, settings=None, *, config_path=None,
             out_dir=None) -> SimulationResult:
    """One closed-loop NMPC + EKF run (the ``simulate`` command).

    Parameters
    ----------
    model : Model, str or path-like, optional
        A catalogue model with a plant spec (``unicycle``, ``fish``), a model file path
        or a :class:`~obsanalysis.model.Model` (:func:`model_argument`). Default: the
        settings' model, else ``unicycle``.
    target, metric, alpha : optional
        As on the command line; default the settings' own (``static``, ``O1``, 0.5 when
        no settings say otherwise).
    seed : int, optional
        The noise seed (None: the settings' own, 0 unless they set one).
    duration : float, optional
        Simulated seconds (None: the settings' own, else the model's default).
    settings : Settings or dict, optional
        A :class:`~obsanalysis.settings.Settings` (``r.settings`` of an earlier run:
        ``simulate(settings=r.settings)`` repeats it bit for bit), the tables of a
        ``config_path`` file (``{"nmpc": {"horizon": 2.0}}``) or a resolved configuration
        (``summary["config"]``); the arguments given above override it.
    config_path : path-like, optional
        A TOML file of settings instead of ``settings``.
    out_dir : path-like, optional
        Also write ``summary.json`` and ``trajectory.npz`` there; the directory is checked,
        with every setting, before the run starts.
    """
    from .results import check_run_dir, write_run
    from .runtime.closed_loop import resolve
    from .runtime.closed_loop import simulate as _simulate

    config = run_settings(model, target, metric, alpha, seed, duration, settings,
                          config_path=config_path)
    run = resolve(config)  # model-dependent checks first
    if out_dir is not None:
        out_dir = _absolute(out_dir)  # where the caller meant, whatever happens next
        check_run_dir(out_dir)
    summary, arrays = _simulate(run)
    if out_dir is not None:
        summary = write_run(out_dir, summary, arrays)
    return SimulationResult(summary, arrays)


def run_settings(model=None, target=None, metric=None, alpha=None, seed=None, duration=None,
                 settings=None, *, config_path=None):
    """The :class:`~obsanalysis.settings.Settings` :func:`simulate` runs: ``settings`` (or
    the ``config_path`` file), then every argument given (not None) on top."""
    from .settings import Settings, load_config_file, make_settings, tables_of

    if settings is not None and config_path is not None:
        raise InputError("give settings or config_path, not both",
                         param=("settings", "config_path"))
    if config_path is not None:
        tables = load_config_file(config_path)
    elif settings is None or isinstance(settings, (Settings, dict)):
        tables = tables_of(settings.to_dict() if isinstance(settings, Settings)
                           else settings or {})
    else:
        raise InputError(f"settings must be a Settings or a dict, not "
                         f"{type(settings).__name__}", param="settings")
    flags = {}
    if model is not None:
        flags["model"] = model_argument(model)
        if model_options(model):
            flags["model_options"] = {**dict((tables.get("scenario") or {}).get(
                "model_options") or {}), **model_options(model)}
    else:
        given = (tables.get("scenario") or {}).get("model")
        if isinstance(given, str):
            flags["model"] = model_argument(given)
    for k, v in (("target", target), ("metric", metric)):
        if v is not None:
            flags[k] = v
    from numbers import Integral, Real

    def number(v, kind):  # numpy scalars welcome; a str, bool or 1.7 seed is refused below
        return (float(v) if kind is Real else int(v)) if isinstance(v, kind) \
            and not isinstance(v, bool) else v

    for k, v, kind in (("alpha", alpha, Real), ("seed", seed, Integral),
                       ("duration", duration, Real)):
        if v is not None:
            flags[k] = number(v, kind)
    return make_settings(tables, **flags)


def run_study(tables="all", out_dir="study", **options) -> StudyResult:
    """The paper's tables as runs (the ``study`` command); options as
    :func:`obsanalysis.study.pipeline.run_study`
    (``quick``, ``seeds``, ``jobs``, ``config_path``...), and ``settings`` (a
    :class:`~obsanalysis.settings.Settings` or tables, as for :func:`simulate`) instead of
    a ``config_path``.

    Raises :class:`~obsanalysis.errors.RunsFailed` when every run failed; when
    some did, :attr:`StudyResult.failures` says which and why.
    """
    from .study.pipeline import run_study as _run

    with _settings_file(options) as opts:
        path = _run(tables, _absolute(out_dir),
                    progress=opts.pop("progress", False), **opts)
    return StudyResult.read(path)


def run_sweep(model, target: str = "static", metric: str = "O1", alphas="0:1:11",
              out_dir="sweep", **options) -> SweepResult:
    """A dense alpha sweep (the ``sweep`` command) of ``model`` (a Model, a catalogue
    name or a model file path, :func:`model_argument`): ``alphas`` as
    ``start:stop:count`` or a list; options as :func:`obsanalysis.study.pipeline.run_sweep`
    (``seeds``, ``duration``, ``ranges``, ``noises``, ``weights``, ``jobs``,
    ``config_path``...) and ``settings`` instead of ``config_path``.

    The sweep directory keeps a copy of the model file (``model.toml``); a report of it
    derives that copy. Raises :class:`~obsanalysis.errors.RunsFailed` when every
    run failed; when some did, :attr:`SweepResult.failures` says which and why.
    """
    from .study.pipeline import run_sweep as _run

    spec = model_argument(model)
    with _settings_file(_with_model_options(model, options)) as opts:
        path = _run(spec, target, metric, alphas, _absolute(out_dir),
                    progress=opts.pop("progress", False), **opts)
    return SweepResult.read(path)


class _settings_file:
    """``options`` with ``settings`` (Settings or tables) written to a temporary TOML
    ``config_path`` for the pipeline, which reads configurations from files."""

    def __init__(self, options: dict):
        self.options, self.tmp = dict(options), None

    def __enter__(self) -> dict:
        settings = self.options.pop("settings", None)
        if settings is None:
            return self.options
        if self.options.get("config_path") is not None:
            raise InputError("give settings or config_path, not both",
                             param=("settings", "config_path"))
        import tempfile

        from .settings import Settings, tables_of

        tables = tables_of(settings.to_dict() if isinstance(settings, Settings) else settings)
        fd, self.tmp = tempfile.mkstemp(prefix="obsanalysis-settings-", suffix=".toml")
        with os.fdopen(fd, "w", encoding="utf-8") as fh:
            fh.write(_toml(tables))
        self.options["config_path"] = self.tmp
        return self.options

    def __exit__(self, *exc):
        if self.tmp is not None:
            os.unlink(self.tmp)
        return False


def _toml(tables: dict) -> str:
    """Tables of settings as TOML (strings, numbers, booleans, lists and sub-tables)."""
    import json

    def value(v):
        if isinstance(v, bool):
            return "true" if v else "false"
        if isinstance(v, (int, float)):
            return repr(float(v)) if isinstance(v, float) else str(v)
        if isinstance(v, str):
            return json.dumps(v)
        if isinstance(v, (list, tuple)):
            return "[" + ", ".join(value(x) for x in v) + "]"
        if isinstance(v, dict):
            return "{" + ", ".join(f"{json.dumps(str(k))} = {value(x)}"
                                   for k, x in v.items()) + "}"
        raise InputError(f"settings: {v!r} cannot be written as a setting", param="settings")

    lines = []
    for name, table in tables.items():
        if not isinstance(table, dict):
            raise InputError(f"settings: {name!r} is not a table", param="settings")
        lines.append(f"[{name}]")
        lines += [f"{json.dumps(str(k))} = {value(v)}" for k, v in table.items()
                  if v is not None]
    return "\n".join(lines) + "\n"


def report(tables=None, out_dir="reports", *, formats=("html", "pdf"), quick: bool = False,
           seeds: int | None = None, jobs: int | None = None, scheduler: str | None = None,
           cache_dir=None, config_path=None, fronts: bool = False, alphas=None,
           ranges=None, noise=None, weights=None, sweeps=None,
           progress: bool = False, estimators=None) -> ReportResult:
    """Run (or resume) the study, then render it (the ``report`` command).

    Parameters
    ----------
    tables : str or sequence of str, optional
        ``"all"``, ``"I-VI"``, ``"I,III"``, a list of table ids, or ``"none"`` (no study:
        a report of ``sweeps`` alone). Default: all, or none when ``sweeps`` are given.
    out_dir : path-like
        The report's directory; the study goes to ``out_dir/study``.
    formats : str or sequence of str
        ``"html"``, ``"pdf"``, or both.
    quick, seeds, jobs, scheduler, cache_dir, config_path
        As :func:`run_study`.
    fronts : bool
        Add an alpha sweep per scenario and metric: trade-off fronts, recommendations and
        divergence maps, shaped by ``alphas``, ``ranges``, ``noise`` (grids such as
        ``"0:1:11"`` or ``"3,7,12"``) and ``weights`` (``"tracking=1,estimation=2"`` or a
        dict).
    sweeps : str or sequence of path-like or SweepResult, optional
        Sweep directories written by :func:`run_sweep` to render too.
    progress : bool
        A progress bar (or log lines) on stderr.
    estimators : str, optional
        ``"ekf,ukf,mhe"``: the estimator section (:mod:`obsanalysis.study.estimators`).

    Notes
    -----
    Every input is checked before anything runs or is created
    (:func:`obsanalysis.study.pipeline.run_report`).
    """
    from .study.pipeline import run_report

    return ReportResult(run_report(
        tables, out_dir, quick=quick, jobs=jobs, scheduler=scheduler, seeds=seeds,
        cache_dir=cache_dir, config_path=config_path, formats=formats, fronts=fronts,
        alphas=alphas, ranges=ranges, noise=noise, weights=weights,
        sweeps=_sweep_dirs(sweeps), progress=progress, estimators=estimators))


def _sweep_dirs(sweeps):
    if sweeps is None or isinstance(sweeps, str):
        return sweeps
    if isinstance(sweeps, (SweepResult, os.PathLike)):
        sweeps = [sweeps]
    return [str(s.directory) if isinstance(s, SweepResult) else os.fspath(s) for s in sweeps]


def render_report(study=None, out_dir="reports", formats=("html", "pdf"), *, sweeps=None,
                  derivations=True, models=(), **options) -> ReportResult:
    """Render a study (a :class:`StudyResult` or its directory; None for a report of
    ``sweeps`` alone) and sweeps (:class:`SweepResult` objects or their directories) as
    HTML and/or PDF.

    ``derivations``: True (default) derives every model of the study and the sweeps as
    ``obsanalysis report`` does (a sweep's from the model copy it keeps), False leaves the
    observability section out, or a dict ``{model: derivation}`` to use. ``models``: more
    models whose analysis the section shows (each a Model, a catalogue name or a model
    file path, as :func:`model_argument` takes them). A derivation or
    section that fails raises, and no report is left behind. Other ``options`` as
    :func:`obsanalysis.report.render.render_report` (``jobs``, ``cache``, ...).
    """
    from .report.render import render_report as _render
    from .textvalues import parse_sweep_dirs

    directory = (study.directory if isinstance(study, StudyResult)
                 else None if study is None else Path(study))
    dirs = _sweep_dirs(sweeps)
    dirs = parse_sweep_dirs(dirs) if isinstance(dirs, str) else dirs
    from .report.load import load_sweeps, read_study

    raw = read_study(directory) if directory is not None else None  # malformed: refused
    load_sweeps(dirs or [])  # before anything is derived or written
    if derivations is True:
        from .diskcache import DiskCache
        from .report.render import remove_reports
        from .study.pipeline import report_models
        from .symbolic.latex import derivations_for

        try:
            derivations = derivations_for(
                report_models(directory, dirs or []) + [
                    model_argument(m, "models") for m in
                    ([] if models is None else models if isinstance(models, (list, tuple))
                     else [models])],
                DiskCache.for_study(directory or Path(out_dir)))
        except InputError:  # bad input: nothing already written is lost
            raise
        except Exception:  # a failed analysis: no older report passes for this one
            remove_reports(out_dir, tuple(formats))
            raise
    elif derivations is False:
        derivations = None
    if directory is not None and "study_raw" not in options:
        from .study.tables import recheck

        # the claims and intervals the report shows are recomputed from the runs
        options["study_raw"] = recheck(raw, directory)
    return ReportResult(_render(directory, out_dir, formats=tuple(formats),
                                derivations=derivations, sweeps=dirs or None, **options))


__all__ = ["SimulationResult", "StudyResult", "SweepResult", "ReportResult", "Stats",
           "load_model", "model_argument", "derive", "simulate", "run_settings", "run_study",
           "run_sweep", "report", "render_report"]
