"""benchmarks/bench_fish.py pieces that need no closed loop (fast tier)."""

from __future__ import annotations

import json

import pytest


def test_bench_fish_reuses_a_recorded_reference_only_if_seed_0_reproduces(tmp_path,
                                                                          monkeypatch):
    """``bench_fish --reference``: the recorded IPOPT ensemble is taken when a fresh seed 0
    reproduces its statistics (its timing replaces the recorded one); a different seed 0
    or other settings are refused. The fresh run is faked here (a real one takes 100 s)."""
    from benchmarks import bench_fish
    from obsanalysis.settings import make_settings

    c = make_settings(**{"model": "fish", "target": "static", "metric": "O1",
                         "alpha": 0.6, "solver": "sqp-stages", "duration": 300.0})
    quality = {"tracking_error_final": 0.84, "tracking_error_mean": 2.0}
    runs = [{"seed": s, "quality": dict(quality, tracking_error_mean=2.0 + s)}
            for s in range(3)]
    settings = {"dt": c.simulation.dt, "horizon": c.nmpc.horizon, "N": c.N,
                "predict_substeps": c.ekf.predict_substeps,
                "plant_substeps": c.simulation.plant_substeps, "duration_s": 300.0,
                "ipopt_tol": bench_fish.REF_TOL}
    path = tmp_path / "old.json"
    path.write_text(json.dumps({"settings": settings, "O1": {"ipopt": {
        "runs": runs, "median_ms": 999.0, "p95_ms": 999.0, "mean_ms": 999.0, "n": 1,
        "wall_s": 1.0}}}))
    fresh = {"median_ms": 300.0, "p95_ms": 400.0, "mean_ms": 310.0, "n": 300,
             "runs": [{"seed": 0, "quality": dict(runs[0]["quality"])}]}
    asked = []

    def fake(config, seeds, jobs=1):
        asked.append((config.nmpc.solver, config.nmpc.tol, config.scenario.seed, seeds))
        return fresh

    monkeypatch.setattr(bench_fish, "_ensemble", fake)
    ref = bench_fish.recorded_reference(str(path), "O1", c, 3)
    assert asked == [("ipopt", bench_fish.REF_TOL, 0, 1)]
    assert ref["runs"] == runs and ref["median_ms"] == 300.0 and "wall_s" not in ref
    fresh["runs"][0]["quality"]["tracking_error_final"] += 1e-6
    with pytest.raises(ValueError, match="no longer reproduces tracking_error_final"):
        bench_fish.recorded_reference(str(path), "O1", c, 3)
    with pytest.raises(ValueError, match="lacks seeds"):
        bench_fish.recorded_reference(str(path), "O1", c, 4)
    with pytest.raises(ValueError, match="settings differ"):
        bench_fish.recorded_reference(str(path), "O1", c.replace(duration=60.0), 3)


@pytest.mark.slow
def test_kept_hessian_diagnosis_replays_the_recorded_solves(tmp_path):
    """``benchmarks.fish_kept_hessian`` on a 60 s run (in the first 20 s every kept
    Hessian is redone with a fresh one): every solve is recorded, and a
    replayed kept-Hessian solve ends where the run's own solve ended (the compiled loop,
    given the recorded inputs and kept Hessian, is deterministic), so its diagnosis is
    about the solve the run made, and the step-by-step replay takes the same steps. With
    ``--gap -1`` every accepted kept-Hessian plan is replayed."""
    import numpy as np

    from benchmarks import fish_kept_hessian as K

    recs, sq, ipopt = K.record("O1", 0.6, 0, 60.0)
    assert len(recs) >= 60 and any(r["kept"] for r in recs)
    r = next(r for r in recs if r["kept"] and r["ok"] and not r["redone"])
    x, *_ = K._evaluate(sq, r, r["kw"]["x0"], False, r["iters"])
    assert np.array_equal(x, r["x"])
    # step by step, the replay is accepted after as many steps as the run's solve took
    d = K.replay(sq, ipopt, r)
    assert len(d["kept_steps"]) == r["iters"]
    assert d["kept_steps"][-1]["rel"] <= sq.decrease_tol
    assert all(s["rel"] > sq.decrease_tol for s in d["kept_steps"][:-1])
    out = tmp_path / "k.json"
    assert K.main(["--duration", "60", "--gap", "-1", "--json", str(out)]) == 0
    rep = json.loads(out.read_text())
    assert rep["solves"] == len(recs) and rep["kept"] >= 1 and rep["worse"]
