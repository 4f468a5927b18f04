"""A fresh machine's first ``obsanalysis report``: empty compile and run caches.

``python -m benchmarks.bench_first_report [--repeats 1] [--baseline DIR] [--json FILE]``

The README's main command, ``obsanalysis report --out DIR``, run as a new user's first
run: a new, empty compile cache (``OBSANALYSIS_CACHE``) and a new output directory (so an
empty run cache), in a fresh process. Paths, interleaved repeat by repeat: ``today`` (this
checkout) and, with ``--baseline DIR``, the package of another checkout (a ``git
worktree`` of an earlier commit). Per path: wall time, the process tree's CPU time (user +
sys, steadier on a shared machine), the libraries compiled, the load average before and
after, when each phase's last progress line came (:func:`timeline`), and the ratio to
the baseline. No timing is asserted anywhere: this is a
measurement.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from .checkout import checkout_env


def _run(root: Path | None, tmp: Path, tag: str) -> dict:
    cache, out = tmp / f"cache-{tag}", tmp / f"report-{tag}"
    env, cwd = checkout_env(root, OBSANALYSIS_CACHE=str(cache))
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    load = os.getloadavg()[0]
    t0 = time.perf_counter()
    p = subprocess.Popen([sys.executable, "-m", "obsanalysis", "report", "--out", str(out)],
                         env=env, cwd=cwd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                         text=True)
    lines = [(time.perf_counter() - t0, line.rstrip()) for line in p.stderr]
    rc = p.wait()
    wall = time.perf_counter() - t0
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    if rc != 0:
        raise SystemExit(f"{tag}: exit {rc}: {[x for _, x in lines][-1:]}")
    libs = sorted(x.name for x in (cache / "nmpc").glob("*.so")) if (cache / "nmpc").is_dir() \
        else []
    return {"wall_s": wall, "cpu_s": (after.ru_utime - before.ru_utime)
            + (after.ru_stime - before.ru_stime), "libraries": libs,
            "load_before": load, "load_after": os.getloadavg()[0],
            "timeline_s": timeline(lines)}


PHASES = (("builds", "built "), ("unicycle runs", "unicycle "), ("fish runs", "fish "),
          ("figures", "figure"), ("PDF", "PDF"))
"""Phases of the report's progress lines (``[i/N] text``): the last line of each, by its
text's start (a build's line starts ``built``; a run's with its model)."""


def timeline(lines) -> dict:
    """When (s from the start) the last progress line of each of :data:`PHASES` came,
    from the report's own stderr lines ``[(t, line)]``."""
    out = {}
    for t, line in lines:
        text = line.split("] ", 1)[1] if line.startswith("[") and "] " in line else line
        for name, start in PHASES:
            if text.startswith(start):
                out[name] = round(t, 1)
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--repeats", type=int, default=1)
    ap.add_argument("--baseline", type=Path, help="another checkout's root (git worktree)")
    ap.add_argument("--json")
    a = ap.parse_args(argv)
    paths = ["today"] + (["baseline"] if a.baseline else [])
    runs = {p: [] for p in paths}
    with tempfile.TemporaryDirectory() as tmp:
        for rep in range(a.repeats):
            for p in paths:
                r = _run(a.baseline.resolve() if p == "baseline" else None, Path(tmp),
                         f"{p}-{rep}")
                runs[p].append(r)
                print(f"{p}: {r['wall_s']:.0f} s wall, {r['cpu_s']:.0f} s CPU, "
                      f"{len(r['libraries'])} libraries, load {r['load_before']:.1f} -> "
                      f"{r['load_after']:.1f}; last line of each phase at "
                      f"{r['timeline_s']} s", flush=True)
    out = {"cores": os.cpu_count(), "runs": runs}
    if a.baseline:
        import statistics

        w = {p: statistics.median(r["wall_s"] for r in rs) for p, rs in runs.items()}
        c = {p: statistics.median(r["cpu_s"] for r in rs) for p, rs in runs.items()}
        out["wall_ratio_baseline_over_today"] = w["baseline"] / w["today"]
        out["cpu_ratio_baseline_over_today"] = c["baseline"] / c["today"]
        print(f"today {w['today']:.0f} s against the baseline's {w['baseline']:.0f} s "
              f"({out['wall_ratio_baseline_over_today']:.2f}x); CPU "
              f"{c['today']:.0f} against {c['baseline']:.0f} s")
    if a.json:
        Path(a.json).write_text(json.dumps(out, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
