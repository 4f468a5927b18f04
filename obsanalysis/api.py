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
    """A :class:`~obsanalysis.model.Model`: a catalogue name or a ``.toml`` model file."""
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
             alpha: float = 0.5, seed: int = 0, duration: float | None = None,
             settings=None) -> SimulationResult:
    """One closed-loop NMPC + EKF run (the ``simulate`` command).

    Parameters
    ----------
    model : str
        A catalogue model with a plant spec (``unicycle``, ``fish``).
    target, metric, alpha, seed, duration
        As on the command line (``duration`` None: the model's default).
    settings : Settings or dict, optional
        Further settings: a :class:`~obsanalysis.settings.Settings`, the tables of a
        ``--config`` file (``{"nmpc": {"horizon": 2.0}}``) or a resolved configuration
        (``summary["config"]`` of an earlier run); the arguments above override it.
    """
    from .runtime.closed_loop import simulate as _simulate
    from .settings import Settings, make_settings, tables_of

    tables = tables_of(settings.to_dict() if isinstance(settings, Settings) else settings or {})
    if not isinstance(model, str):
        model = getattr(model, "name", model)
    from numbers import Integral, Real

    def number(v, kind):  # numpy scalars welcome; a str, bool or 1.7 seed is refused below
        return (float(v) if kind is Real else int(v)) if isinstance(v, kind) \
            and not isinstance(v, bool) else v

    flags = {"model": model, "target": target, "metric": metric,
             "alpha": number(alpha, Real), "seed": number(seed, Integral)}
    if duration is not None:
        flags["duration"] = number(duration, Real)
    summary, arrays = _simulate(make_settings(tables, **flags))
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
           "derive", "simulate", "run_study", "run_sweep", "render_report"]
