"""The closed loop (plant, noise, EKF, NMPC): reproducibility, scenarios, the results contract."""

from __future__ import annotations

import json

import numpy as np
import pytest

from obsanalysis import SCHEMA_VERSION
from obsanalysis.runtime.closed_loop import resolve, simulate
from obsanalysis.runtime.scenarios import Target
from obsanalysis.settings import from_dict, make_settings

TIMING = {"solve_ms", "estimator_ms"}  # wall-clock arrays: the only ones that may differ


def cfg(**kw):
    values = {"model": "unicycle", "target": "static", "metric": "O1", "alpha": 0.5,
              "duration": 10.0}
    values.update(kw)
    return make_settings(**values)


def _strip_timing(summary):
    s = json.loads(json.dumps(summary))
    s.pop("wall_time_s")
    for k in ("median_ms", "p95_ms"):
        s["solver"].pop(k)
    for k in ("median_ms", "p95_ms", "mean_ms"):  # the estimator's wall-clock cost
        s["estimator"].pop(k)
    return s


# O3 compiles the unicycle's SQP library for O3 (8-10 s with an empty cache): slow tier
@pytest.mark.parametrize("metric", ["O1", pytest.param("O3", marks=pytest.mark.slow)])
def test_same_seed_gives_identical_results(metric):
    config = cfg(metric=metric, seed=4, duration=10.0)
    s1, a1 = simulate(config)
    s2, a2 = simulate(config)
    assert set(a1) == set(a2)
    for k in set(a1) - TIMING:
        np.testing.assert_array_equal(a1[k], a2[k], err_msg=k)
    assert _strip_timing(s1) == _strip_timing(s2)
    assert s1["key"] == s2["key"]


def test_a_run_in_between_does_not_change_a_run():
    """The solver is shared between runs; its warm start must not leak across runs."""
    config = cfg(seed=2, duration=6.0)
    _, a1 = simulate(config)
    simulate(cfg(seed=9, alpha=0.05, duration=6.0))
    _, a2 = simulate(config)
    for k in set(a1) - TIMING:
        np.testing.assert_array_equal(a1[k], a2[k], err_msg=k)


def test_different_seeds_differ():
    s1, a1 = simulate(cfg(seed=1))
    s2, a2 = simulate(cfg(seed=2))
    assert not np.allclose(a1["x_est"], a2["x_est"])
    assert not np.allclose(a1["innovation"], a2["innovation"])
    assert s1["key"] != s2["key"]
    # the true initial state is the configured one whatever the seed
    np.testing.assert_array_equal(a1["x_true"][0], a2["x_true"][0])


def test_noise_depends_on_the_seed_only():
    """Same seed: the first measurement update sees the same noise for any alpha, metric."""
    _, a = simulate(cfg(seed=5, alpha=0.02, metric="O1", duration=2.0))
    _, b = simulate(cfg(seed=5, alpha=0.9, metric="O2", duration=2.0))
    np.testing.assert_array_equal(a["x_est"][0], b["x_est"][0])
    np.testing.assert_array_equal(a["P"][0], b["P"][0])
    np.testing.assert_array_equal(a["innovation"][0], b["innovation"][0])


@pytest.mark.parametrize("target", ["static", "moving"])
@pytest.mark.parametrize("metric", ["O1", "O2", "O3"])
def test_every_metric_and_target_runs(metric, target):
    config = cfg(metric=metric, target=target, alpha=0.3, duration=10.0)
    run = resolve(config)
    c = run.settings
    summary, arrays = simulate(config)
    K = c.steps
    assert K == 50
    shapes = {"t": (K + 1,), "x_true": (K + 1, 3), "x_est": (K + 1, 3), "P": (K + 1, 3, 3),
              "pos_est": (K + 1, 2), "P_pos": (K + 1, 2, 2), "y": (K + 1, 1),
              "y_pred": (K + 1, 1), "innovations": (K + 1, 1), "nees_full": (K + 1,),
              "u": (K, 2), "target": (K + 1, 2), "tracker": (K + 1, 2), "est_error": (K + 1,),
              "track_error": (K + 1,), "O1": (K + 1,), "O2": (K + 1,), "sigma_min": (K + 1,),
              "nees": (K + 1,), "u_lo": (2,), "u_hi": (2,), "solve_ms": (K,),
              "solver_ok": (K,)}
    for k, shape in shapes.items():
        assert arrays[k].shape == shape, k
        assert np.all(np.isfinite(arrays[k])), k
    assert summary["solver"]["failures"] == 0
    rec = summary["config"]
    assert rec["nmpc"]["metric"] == metric and rec["scenario"]["target"] == target
    assert not summary["ekf"]["diverged"]
    # the summary's numbers are the arrays' numbers
    e = arrays["est_error"]
    np.testing.assert_allclose(e, np.linalg.norm(arrays["x_true"][:, :2] - arrays["pos_est"],
                                                 axis=1))
    assert summary["estimation_error"]["max"] == pytest.approx(e.max())
    assert summary["estimation_error"]["mean"] == pytest.approx(e.mean())
    assert summary["estimation_error"]["mean"] < 0.5
    tr = np.linalg.norm(arrays["x_true"][:, :2], axis=1)
    np.testing.assert_allclose(arrays["track_error"], tr)
    assert summary["tracking_error"]["mean"] == pytest.approx(tr.mean())
    # covariance stays symmetric positive definite along the run
    P = arrays["P_pos"]
    np.testing.assert_array_equal(P, np.swapaxes(P, 1, 2))
    assert np.all(np.linalg.eigvalsh(P) > 0)
    # the full estimate: the position filter's estimate and covariance, and psi as measured
    # (std 0.01) with no variance
    np.testing.assert_array_equal(arrays["x_est"][:, :2], arrays["pos_est"])
    np.testing.assert_array_equal(arrays["P"][:, :2, :2], P)
    assert np.all(arrays["P"][:, 2, :] == 0) and np.all(arrays["P"][:, :, 2] == 0)
    d = arrays["x_est"][:, 2] - arrays["x_true"][:, 2]
    assert 0.005 < d.std() < 0.02
    # the innovation is the measurement minus its prediction; the range's is the old record
    np.testing.assert_allclose(arrays["innovations"], arrays["y"] - arrays["y_pred"],
                               atol=1e-12)
    np.testing.assert_array_equal(arrays["innovations"][:, 0], arrays["innovation"])
    assert set(summary["estimation_error_by_state"]) == {"x_r", "y_r"}
    assert summary["estimation_error_by_state"]["x_r"]["max"] <= e.max() + 1e-12


def test_metric_changes_the_behaviour():
    runs = {m: simulate(cfg(metric=m, alpha=0.05, duration=10.0))[1] for m in ("O1", "O2", "O3")}
    assert not np.allclose(runs["O1"]["u"], runs["O2"]["u"], atol=1e-3)
    assert not np.allclose(runs["O1"]["u"], runs["O3"]["u"], atol=1e-3)


def test_moving_target_follows_the_scenario():
    config = cfg(target="moving", alpha=0.8, duration=20.0, target_speed=0.12,
                 target_radius=8.0)
    summary, arrays = simulate(config)
    ref = Target("moving", 0.12, 8.0)
    t = arrays["t"]
    np.testing.assert_allclose(t, np.arange(101) * 0.2, atol=1e-12)
    np.testing.assert_allclose(arrays["target"], ref.position(t), rtol=0, atol=1e-12)
    # the circle: radius 8, centre (0, 8), target speed 0.12
    d = np.linalg.norm(arrays["target"] - [0.0, 8.0], axis=1)
    np.testing.assert_allclose(d, 8.0, atol=1e-12)
    np.testing.assert_allclose(arrays["target"][0], [0.0, 0.0], atol=1e-15)
    np.testing.assert_allclose(arrays["tracker"], arrays["x_true"][:, :2] + arrays["target"],
                               atol=1e-12)
    tt = summary["config"]["target_trajectory"]
    assert tt["kind"] == "moving" and tt["speed"] == 0.12 and tt["radius"] == 8.0


def test_static_target_stays_at_the_origin():
    _, arrays = simulate(cfg(duration=4.0))
    np.testing.assert_array_equal(arrays["target"], np.zeros_like(arrays["target"]))


@pytest.mark.parametrize("target", ["static", "moving"])
def test_plant_is_the_unicycle_in_absolute_coordinates(target):
    """The absolute tracker moves by the exact unicycle solution for the applied inputs."""
    _, a = simulate(cfg(target=target, alpha=0.7, duration=10.0))
    X, U, pos, dt = a["x_true"], a["u"], a["tracker"], 0.2
    for k in range(len(U)):
        psi, (v, w) = X[k, 2], U[k]
        if abs(w) > 1e-9:
            dx = v / w * (np.sin(psi + w * dt) - np.sin(psi))
            dy = -v / w * (np.cos(psi + w * dt) - np.cos(psi))
        else:
            dx, dy = v * dt * np.cos(psi), v * dt * np.sin(psi)
        np.testing.assert_allclose(pos[k + 1] - pos[k], [dx, dy], atol=1e-9)
        assert X[k + 1, 2] == pytest.approx(psi + w * dt, abs=1e-12)


def test_summary_follows_the_contract():
    config = cfg(duration=4.0)
    summary, _ = simulate(config)
    assert summary["schema_version"] == SCHEMA_VERSION
    for key in ("package_version", "key", "config", "estimation_error", "tracking_error",
                "solver", "ekf", "wall_time_s"):
        assert key in summary, key
    conf = summary["config"]
    for table, keys in (("scenario", ("model", "target", "seed", "x0")),
                        ("simulation", ("duration", "dt")),
                        ("nmpc", ("metric", "alpha", "horizon", "u_min", "u_max", "du_max")),
                        ("ekf", ("filter", "process_std")), ("divergence", ("window",))):
        assert set(keys) <= set(conf[table]), table
    assert {"assumptions", "target_trajectory"} <= set(conf)
    # the recorded settings are the resolved ones: they rebuild the run's settings
    resolved = resolve(config).settings
    assert from_dict(conf) == resolved
    assert set(summary["estimation_error"]) >= {"max", "mean", "final"}
    assert set(summary["tracking_error"]) >= {"min", "mean", "final"}
    assert set(summary["solver"]) >= {"median_ms", "p95_ms", "failures", "mean_iterations",
                                      "n_solves", "name"}
    assert set(summary["ekf"]) >= {"diverged", "divergence_time", "nees_mean", "nees_max"}
    assert isinstance(summary["ekf"]["diverged"], bool)
    json.dumps(summary)  # plain JSON


def test_a_run_resolves_its_model_and_plant_once(monkeypatch):
    """``resolve`` looks the plant spec up once and loads the model (and the model the
    filter measures with) once; the build, the loop, the supervisor and the summary's key
    take them from the :class:`Run`, looking nothing up again by name."""
    from obsanalysis import settings as settings_mod
    from obsanalysis.models import plants
    from obsanalysis.runtime import closed_loop

    plant_calls, model_calls = [], []
    real_plant, real_load = plants.plant, closed_loop.load_model

    def counting_plant(name):
        plant_calls.append(name)
        return real_plant(name)

    def counting_load(name, **options):
        model_calls.append(name)
        return real_load(name, **options)

    config = cfg(duration=1.0)
    monkeypatch.setattr(closed_loop, "plant", counting_plant)
    monkeypatch.setattr(settings_mod, "plant", counting_plant)
    monkeypatch.setattr(closed_loop, "load_model", counting_load)
    run = resolve(config)
    assert plant_calls == ["unicycle"] and model_calls == ["unicycle", "unicycle"]
    assert run.plant is real_plant("unicycle") and run.requested is config
    assert run.settings.ekf.filter == run.plant.filter  # "auto", resolved
    summary, _ = simulate(run)
    assert plant_calls == ["unicycle"] and len(model_calls) == 2
    assert summary["key"] == config.key(summary["package_version"]) == run.key


def test_a_resolved_run_keeps_its_model():
    run = resolve(cfg(duration=1.0))
    other = run.replace(alpha=0.9, seed=3)
    assert other.model is run.model and other.plant is run.plant
    assert other.settings.nmpc.alpha == 0.9 and other.requested.scenario.seed == 3
    assert other.settings.nmpc.u_min == run.settings.nmpc.u_min  # still resolved
    with pytest.raises(ValueError, match="keeps the model"):
        run.replace(model="fish")
