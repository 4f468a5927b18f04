"""Speed of ``obsanalysis report``: a cold render and a re-render from the cache.

Target: re-rendering from the cache, i.e. ``obsanalysis report`` a second time
with every run cached, in under 10 s. Each command runs as a fresh subprocess (start-up
and imports included, as a user sees it); wall time and the child's CPU time (user +
sys, steadier on a busy machine) are reported.

1. ``first``: the report as a user runs it first (runs computed unless already in the
   run cache, which is kept between benchmark runs in ``reports/bench-report/``).
2. ``cold_render``: every run cached, the report cache (``<study>/report-cache``:
   figure SVGs, typeset equations, derivations) removed, so all of it is redone.
3. ``cached``: the same command again: the re-render of the target (median of ``repeats``).

Then, in this process, where the cached render's time goes (``phases_s``: study from
the run cache, derivations, HTML, PDF). Run: ``python benchmarks/bench_report.py [--full]``.
"""

from __future__ import annotations

import argparse
import json
import resource
import shutil
import statistics
import subprocess
import sys
import time
from pathlib import Path

TARGET_CACHED_S = 10.0
DEFAULT_OUT = Path(__file__).resolve().parent.parent / "reports" / "bench-report"


def _child_cpu() -> float:
    r = resource.getrusage(resource.RUSAGE_CHILDREN)
    return r.ru_utime + r.ru_stime


def _timed(cmd: list) -> dict:
    """Wall and CPU seconds of one subprocess; raises with its stderr if it fails."""
    c0, t0 = _child_cpu(), time.perf_counter()
    proc = subprocess.run(cmd, capture_output=True, text=True)
    wall, cpu = time.perf_counter() - t0, _child_cpu() - c0
    if proc.returncode != 0:
        raise RuntimeError(f"{' '.join(cmd)} failed ({proc.returncode}): {proc.stderr[-2000:]}")
    return {"wall_s": round(wall, 3), "cpu_s": round(cpu, 3)}


def _phases(study_dir: Path) -> dict:
    """Seconds of each stage of a render from a warm cache, in this process."""
    from obsanalysis.report import render as R
    from obsanalysis.report.cache import DiskCache
    from obsanalysis.study.pipeline import report_models
    from obsanalysis.symbolic.latex import derivations_for

    out = {}
    t = time.perf_counter()
    derivations = derivations_for(report_models(study_dir, []), DiskCache.for_study(study_dir))
    out["derivations"] = time.perf_counter() - t
    t = time.perf_counter()
    html = R.render_html(study_dir, derivations)
    out["html"] = time.perf_counter() - t
    tmp = study_dir.parent / ".bench-phases"
    tmp.mkdir(exist_ok=True)
    try:
        (tmp / "r.html").write_text(html, encoding="utf-8")
        t = time.perf_counter()
        R._write_pdf(tmp / "r.html", tmp / "r.pdf")
        out["pdf"] = time.perf_counter() - t
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return {k: round(v, 3) for k, v in out.items()}


def run(quick: bool = True, out_dir=None, tables: str = "all", repeats: int = 3) -> dict:
    """Benchmark the report's first, cold and cached renders.

    Parameters
    ----------
    quick : bool
        ``--quick`` durations (runs take a minute or two the first time instead of ~3).
    out_dir : path-like, optional
        Report directory (default ``reports/bench-report[-full]/`` in the repository,
        whose run cache is reused by the next benchmark run).
    tables : str
        ``--tables`` of the report.
    repeats : int
        Cached renders timed; the median is reported.

    Returns
    -------
    dict
        ``first``, ``cold_render``, ``cached`` (``wall_s``, ``cpu_s``; ``cached`` also
        ``all_wall_s``), ``runs_computed`` (by the first command), ``phases_s``,
        ``target_cached_s``, ``meets_target`` and the command.
    """
    out = Path(out_dir) if out_dir else DEFAULT_OUT.with_name(
        DEFAULT_OUT.name + ("" if quick else "-full"))
    cmd = [sys.executable, "-m", "obsanalysis", "report", "--tables", tables, "--out", str(out),
           "--format", "html,pdf"] + (["--quick"] if quick else [])
    first = _timed(cmd)
    study = json.loads((out / "study" / "study.json").read_text(encoding="utf-8"))
    shutil.rmtree(out / "study" / "report-cache", ignore_errors=True)
    cold = _timed(cmd)
    cached = [_timed(cmd) for _ in range(max(1, repeats))]
    walls = [c["wall_s"] for c in cached]
    med = {"wall_s": statistics.median(walls),
           "cpu_s": statistics.median(c["cpu_s"] for c in cached), "all_wall_s": walls}
    return {
        "command": " ".join(["obsanalysis", *cmd[3:]]),
        "first": first, "runs_computed": study["cache"]["computed"],
        "cold_render": cold, "cached": med,
        "phases_s": _phases(out / "study"),
        "target_cached_s": TARGET_CACHED_S, "meets_target": med["wall_s"] < TARGET_CACHED_S,
    }


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--full", action="store_true", help="full durations instead of --quick")
    ap.add_argument("--tables", default="all")
    ap.add_argument("--repeats", type=int, default=3)
    a = ap.parse_args()
    res = run(quick=not a.full, tables=a.tables, repeats=a.repeats)
    print(json.dumps(res, indent=1))
