"""The Python API: functions returning result objects (as python-control does).

Everything the command line does is reachable from a notebook::

    import obsanalysis as oa
    m = oa.load_model("unicycle")
    d = oa.derive(m, order=3)            # d.generic_rank, d.to_dict()
    r = oa.simulate("unicycle", target="moving", metric="O2", alpha=0.4, duration=20)
    r.summary["tracking_error"]["mean"], r.trajectory["x_true"]; r.save("run/")
    r.settings.nmpc.horizon              # the resolved, nested settings
    r2 = oa.simulate("unicycle", settings={"nmpc": {"horizon": 2.0}})
    s = oa.run_study("I", "study/", quick=True)   # s.tables, s.claims, s.path
    w = oa.run_sweep("examples/auv_dvl.toml", "static", "O2", "0:1:5", "sweep/")  # w.points
    rep = oa.render_report(s, "report/", formats=("html",))   # rep.html
    rep = oa.report("I,VII", "report/", quick=True, fronts=True)   # study + fronts + render

Heavy modules (SymPy, CasADi) are imported when a function is called, not on
``import obsanalysis``.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path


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
        ``summary["config"]``; pass it as ``settings=`` to repeat the run)."""
        from .settings import from_dict

        return from_dict(self.summary["config"])

    def save(self, directory) -> Path:
        """Write ``summary.json`` and ``trajectory.npz`` into ``directory`` (atomically,
        with their hashes); returns the directory."""
        from .results import check_run_dir, write_run

        d = check_run_dir(directory)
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


@dataclass(frozen=True)
class SweepResult(_Written):
    """A dense alpha sweep written to ``path`` (``sweep.json`` and its runs)."""

    @property
    def points(self) -> list:
        """Per alpha: ``alpha``, ``runs``, ``tracking_mean``, ``estimation_mean`` (with
        their 95 % intervals), ``divergence_fraction``, ``pareto``, ``objective``."""
        return self.data["points"]

    @property
    def best(self) -> dict | None:
        """The point of smallest weighted objective (``weights``)."""
        return self.data.get("best")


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


def load_model(name_or_path, **options):
    """A :class:`~obsanalysis.model.Model`: a catalogue name or a ``.toml`` model file.

    ``options`` are the catalogue model's (``range_output="half_squared"``, ...); a model
    file takes ``range_output`` alone (``"half_squared"`` or ``"range"``, overriding its
    ``range_form``).
    """
    from .models import load_model as _load

    return _load(str(name_or_path), **options)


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


def simulate(model="unicycle", target: str = "static", metric: str = "O1",
             alpha: float = 0.5, seed: int | None = None, duration: float | None = None,
             settings=None, *, config_path=None, out_dir=None) -> SimulationResult:
    """One closed-loop NMPC + EKF run (the ``simulate`` command).

    Parameters
    ----------
    model : str
        A catalogue model with a plant spec (``unicycle``, ``fish``) or a model file.
    target, metric, alpha
        As on the command line.
    seed : int, optional
        The noise seed (None: the settings' own, 0 unless they set one).
    duration : float, optional
        Simulated seconds (None: the settings' own, else the model's default).
    settings : Settings or dict, optional
        Further settings: a :class:`~obsanalysis.settings.Settings`, the tables of a
        ``--config`` file (``{"nmpc": {"horizon": 2.0}}``) or a resolved configuration
        (``summary["config"]`` of an earlier run); the arguments above override it.
    config_path : path-like, optional
        A TOML file of settings instead of ``settings`` (the ``--config`` file).
    out_dir : path-like, optional
        Also write ``summary.json`` and ``trajectory.npz`` there; the directory is checked,
        with every setting, before the run starts.
    """
    from .errors import InputError
    from .results import check_run_dir, write_run
    from .runtime.closed_loop import resolve
    from .runtime.closed_loop import simulate as _simulate
    from .settings import Settings, load_config_file, make_settings, tables_of

    if settings is not None and config_path is not None:
        raise InputError("give settings or config_path, not both",
                         param=("settings", "config_path"))
    if config_path is not None:
        tables = load_config_file(config_path)
    else:
        tables = tables_of(settings.to_dict() if isinstance(settings, Settings)
                           else settings or {})
    if not isinstance(model, str):
        model = getattr(model, "name", model)
    from numbers import Integral, Real

    def number(v, kind):  # numpy scalars welcome; a str, bool or 1.7 seed is refused below
        return (float(v) if kind is Real else int(v)) if isinstance(v, kind) \
            and not isinstance(v, bool) else v

    flags = {"model": model, "target": target, "metric": metric, "alpha": number(alpha, Real)}
    if seed is not None:
        flags["seed"] = number(seed, Integral)
    if duration is not None:
        flags["duration"] = number(duration, Real)
    run = resolve(make_settings(tables, **flags))  # model-dependent checks first
    if out_dir is not None:
        check_run_dir(out_dir)
    summary, arrays = _simulate(run)
    if out_dir is not None:
        summary = write_run(out_dir, summary, arrays)
    return SimulationResult(summary, arrays)


def run_study(tables="all", out_dir="study", **options) -> StudyResult:
    """The paper's tables as runs (the ``study`` command); options as
    :func:`obsanalysis.study.pipeline.run_study`
    (``quick``, ``seeds``, ``jobs``, ``config_path``...).
    """

    from .study.pipeline import run_study as _run

    path = _run(tables, out_dir, progress=options.pop("progress", False), **options)
    return StudyResult.read(path)


def run_sweep(model, target: str = "static", metric: str = "O1", alphas="0:1:11",
              out_dir="sweep", **options) -> SweepResult:
    """A dense alpha sweep (the ``sweep`` command): ``alphas`` as ``start:stop:count`` or
    a list; options as :func:`obsanalysis.study.pipeline.run_sweep` (``seeds``, ``duration``,
    ``ranges``, ``noises``, ``weights``, ``jobs``, ``config_path``...)."""

    from .study.pipeline import run_sweep as _run

    if not isinstance(model, str):
        model = getattr(model, "name", model)
    path = _run(model, target, metric, alphas, out_dir,
                progress=options.pop("progress", False), **options)
    return SweepResult.read(path)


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
    sweeps : str or sequence of path-like, optional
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
        alphas=alphas, ranges=ranges, noise=noise, weights=weights, sweeps=sweeps,
        progress=progress, estimators=estimators))


def render_report(study, out_dir="reports", formats=("html", "pdf"), **options
                  ) -> ReportResult:
    """Render a study (a :class:`StudyResult` or its directory; None for a report of
    ``sweeps=[...]`` alone) as HTML and/or PDF; options as
    :func:`obsanalysis.report.render.render_report` (``sweeps``, ``derivations``, ...)."""
    from .report.load import read_study
    from .report.render import render_report as _render
    from .study.tables import recheck

    directory = (study.directory if isinstance(study, StudyResult)
                 else None if study is None else Path(study))
    if directory is not None and "study_raw" not in options:
        # the claims and intervals the report shows are recomputed from the runs
        options["study_raw"] = recheck(read_study(directory), directory)
    return ReportResult(_render(directory, out_dir, formats=tuple(formats), **options))


__all__ = ["SimulationResult", "StudyResult", "SweepResult", "ReportResult", "load_model",
           "derive", "simulate", "run_study", "run_sweep", "report", "render_report"]
