"""Speed measurements of obsanalysis, side by side with baselines measured in the same run.

``python -m benchmarks [--quick] [--json FILE]`` runs every case in one process, each
several times after a warm-up, and prints medians, 95th percentiles and ratios against
the baseline measured in the same run (this machine is shared and noisy: ratios within
one run are the figures that count). Cases:

1. derivation (:mod:`benchmarks.bench_derive`, against a naive SymPy ``simplify``);
2. code generation: building every CasADi function and the NLPs per model and metric
   (:mod:`benchmarks.bench_codegen`);
3. NMPC per-step solve over real closed-loop runs, unicycle O1/O2/O3 and fish O1/O2,
   against (a) the plain CasADi ``nlpsol``/IPOPT transcription a new user writes first
   (:mod:`benchmarks.naive`) and (b) do-mpc (:mod:`benchmarks.dompc`), with a
   closed-loop quality check: per run on the unicycle, over an 8-seed ensemble
   (non-inferiority of the paired differences) on the fish, whose closed loop separates
   under tiny solver differences (:mod:`benchmarks.bench_nmpc`,
   :mod:`benchmarks.bench_fish`, :func:`benchmarks.common.ensemble_quality_check`);
4. a whole closed-loop run and the full default study (:mod:`benchmarks.bench_runs`).

Nothing here is a test: timings are never asserted (``tests/test_benchmarks.py`` checks
the structure of a ``--quick`` run only).
"""
