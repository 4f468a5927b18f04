"""Studies and sweeps in lockstep batches against one run per task, in one benchmark run.

``python -m benchmarks.bench_lockstep [--what study,sweep] [--seeds 48] [--repeats 1]
[--baseline DIR] [--json FILE]``

Each workload is run with the compiled libraries in the cache and an empty run cache (a
new output directory each time), on the local pool (both cores):

* ``study``: the default report's runs (``obsanalysis study --tables I-VIII``: 193 runs,
  8 seeds; the fish's runs are not batched, see :mod:`obsanalysis.study.batches`);
* ``sweep``: a unicycle alpha sweep, ``--alphas 0:1:21 --seeds S --duration 60`` (static,
  O1: ``21 S`` runs; ``--seeds 480`` is the 10,080-run sweep).

Paths, interleaved repeat by repeat: ``batched`` (today's executor: runs of one build in
lockstep, a batch a task), ``one-by-one`` (the same code with a batch of one run: one run
per task) and, with ``--baseline DIR``, the package of another checkout (a ``git
worktree`` of an earlier commit: its loop and its executor) in a child process. Per path:
wall time (median over the repeats; the command's own, from its start to
``study.json``/``sweep.json`` written), its ratio to the baseline (else to one-by-one), and
whether the numbers of every run are identical to the batched path's
(:mod:`benchmarks.same_study`). No timing is asserted anywhere: this is a measurement.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from .checkout import ROOT, checkout_env


def _command(what: str, out: Path, seeds: int) -> list[str]:
    if what == "study":
        return ["study", "--tables", "I-VIII", "--out", str(out)]
    return ["sweep", "--model", "unicycle", "--target", "static", "--metric", "O1",
            "--alphas", "0:1:21", "--seeds", str(seeds), "--duration", "60",
            "--out", str(out)]


CHILD = r'''
import sys
from obsanalysis.study import batches
if sys.argv[1] == "0":
    batches.BATCH_MAX = 1  # one run per task
from obsanalysis.cli import main
sys.exit(main(sys.argv[2:]))
'''


def _timed(args: list[str], root: Path | None, batched: bool) -> float:
    code = CHILD if root is None else \
        "import sys\nfrom obsanalysis.cli import main\nsys.exit(main(sys.argv[2:]))\n"
    env, cwd = checkout_env(root)
    t0 = time.perf_counter()
    subprocess.run([sys.executable, "-c", code, "1" if batched else "0", *args], env=env,
                   cwd=cwd, check=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    return time.perf_counter() - t0


def _same(a: Path, b: Path) -> bool | None:
    out = subprocess.run([sys.executable, "-m", "benchmarks.same_study", str(a), str(b)],
                         cwd=str(ROOT), capture_output=True, text=True)
    return None if out.returncode not in (0, 1) else out.returncode == 0


def main(argv=None) -> int:
    import numpy as np

    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--what", default="study,sweep")
    ap.add_argument("--seeds", type=int, default=48, help="sweep seeds (480: 10,080 runs)")
    ap.add_argument("--repeats", type=int, default=1)
    ap.add_argument("--baseline", type=Path, help="another checkout's root (git worktree)")
    ap.add_argument("--json")
    a = ap.parse_args(argv)
    paths = ["batched", "one-by-one"] + (["baseline"] if a.baseline else [])
    result = {"load_before": os.getloadavg(), "cores": os.cpu_count(), "workloads": {}}
    with tempfile.TemporaryDirectory() as tmp:
        for what in a.what.split(","):
            times = {p: [] for p in paths}
            dirs = {}
            for rep in range(a.repeats):
                for p in paths:
                    out = Path(tmp) / f"{what}-{p}-{rep}"
                    root = a.baseline.resolve() if p == "baseline" else None
                    times[p].append(_timed(_command(what, out, a.seeds), root,
                                           p == "batched"))
                    dirs[p] = out
                    print(f"{what} {p}: {times[p][-1]:.1f} s", flush=True)
            ref = "baseline" if a.baseline else "one-by-one"
            ref_t = float(np.median(times[ref]))
            rec = {}
            for p in paths:
                t = float(np.median(times[p]))
                rec[p] = {"wall_s_median": t, "wall_s": times[p], f"speedup_vs_{ref}": ref_t / t,
                          "identical_to_batched": None if p == "batched"
                          else _same(dirs["batched"], dirs[p])}
                print(f"{what:6s} {p:11s} {t:7.1f} s  {ref_t / t:5.2f}x {ref}  identical: "
                      f"{rec[p]['identical_to_batched']}", flush=True)
            result["workloads"][what] = rec
    result["load_after"] = os.getloadavg()
    if a.json:
        Path(a.json).write_text(json.dumps(result, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
