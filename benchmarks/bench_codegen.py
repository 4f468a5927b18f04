"""Code generation: time to build every CasADi function and the NLPs, per model and metric."""

from __future__ import annotations

import os
import tempfile
import time

import numpy as np

from obsanalysis.codegen import model_functions
from obsanalysis.models import load_model
from obsanalysis.runtime.closed_loop import build, resolve

from .common import config, stats_ms

CASES = (("unicycle", "O1"), ("unicycle", "O2"), ("unicycle", "O3"), ("fish", "O1"),
         ("fish", "O2"))


def _build_once(model: str, metric: str, solver: str, compile_cache=None) -> float:
    from obsanalysis.runtime import closed_loop

    run = resolve(config(model=model, metric=metric, solver=solver))
    closed_loop._BUILT.clear()  # time a cold build, not the in-process cache
    saved = os.environ.get("OBSANALYSIS_CACHE")
    if compile_cache is not None:
        os.environ["OBSANALYSIS_CACHE"] = str(compile_cache)
    try:
        t0 = time.perf_counter()
        build(run)
        return (time.perf_counter() - t0) * 1e3
    finally:
        if compile_cache is not None:
            if saved is None:
                os.environ.pop("OBSANALYSIS_CACHE", None)
            else:
                os.environ["OBSANALYSIS_CACHE"] = saved


def run(repeats: int = 3, quick: bool = False) -> dict:
    """``{"model_functions": {model: stats}, "build": {"model metric solver": stats}}``.

    ``build`` is everything :func:`obsanalysis.runtime.closed_loop.build` makes: model functions,
    RK4 steps, EKF functions and the NMPC (for the fast solver, both NLPs: FATROP's and
    the IPOPT one it falls back on). ``auto`` loads the compiled NLP from the cache;
    ``auto, cold C cache`` includes generating the C source and compiling it.
    """
    from obsanalysis.runtime import closed_loop

    saved = dict(closed_loop._BUILT)
    out: dict = {"model_functions": {}, "build": {}}
    cases = CASES[:1] + CASES[3:4] if quick else CASES
    try:
        for name in sorted({m for m, _ in cases}):
            model = load_model(name)
            model_functions(model)  # warm-up
            times = []
            for _ in range(repeats):
                t0 = time.perf_counter()
                model_functions(model)
                times.append((time.perf_counter() - t0) * 1e3)
            out["model_functions"][name] = stats_ms(times)
        for model, metric in cases:
            for solver in ("auto", "fatrop", "ipopt"):
                _build_once(model, metric, solver)  # warm-up (imports; fills the C cache)
                times = [_build_once(model, metric, solver) for _ in range(repeats)]
                out["build"][f"{model} {metric} {solver}"] = stats_ms(np.asarray(times))
            if model == "unicycle":  # "auto" with an empty compile cache: C generated + gcc
                with tempfile.TemporaryDirectory() as tmp:
                    t = _build_once(model, metric, "auto", compile_cache=tmp)
                out["build"][f"{model} {metric} auto, cold C cache"] = stats_ms([t])
    finally:
        closed_loop._BUILT.clear()
        closed_loop._BUILT.update(saved)
    return out
