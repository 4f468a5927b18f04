"""The two EKF layouts (obsanalysis.runtime.sensors): the full filter against the paper's position
filter on the unicycle, and an exact identity between them."""

import numpy as np
import pytest

import obsanalysis as oa
from obsanalysis.runtime.closed_loop import resolve
from obsanalysis.settings import make_settings


def _run(filt, **tables):
    # interpreted IPOPT: the full filter's compiled O3 solver takes about a minute to build
    # on an empty cache, and these tests are about the filters, not the solver
    tables = {"nmpc": {"solver": "ipopt"}, **tables}
    return oa.simulate("unicycle", target="moving", metric="O3", alpha=0.5, seed=1,
                       duration=20.0, settings={"ekf": {"filter": filt}, **tables})


def test_auto_is_the_plants_filter_and_is_recorded():
    c = resolve(make_settings(model="unicycle")).settings
    assert c.ekf.filter == "position"
    r = _run("auto")
    assert r.summary["config"]["ekf"]["filter"] == "position"
    assert r.summary["ekf"]["states"] == ["x_r", "y_r"]


def test_full_filter_with_an_exact_heading_is_the_position_filter():
    """With the heading measured exactly, the full filter estimates the position alone from
    the range: the same filter, the same noise, so the same run to the last bit."""
    exact = {"scenario": {"state_std": {"psi": 0.0}}}
    a, b = _run("position", **exact), _run("full", **exact)
    assert b.summary["ekf"]["states"] == ["x_r", "y_r"] and b.summary["ekf"]["fused"] == ["range"]
    for k in ("x_true", "pos_est", "P_pos", "u", "nees", "y", "innovations"):
        np.testing.assert_array_equal(a.trajectory[k], b.trajectory[k])


def test_full_filter_fuses_the_heading():
    """With heading noise, the full filter estimates (x_r, y_r, psi) and fuses the heading:
    the planar estimate stays as good as the position filter's."""
    a, b = _run("position"), _run("full")
    assert b.summary["ekf"]["states"] == ["x_r", "y_r", "psi"]
    assert b.summary["ekf"]["fused"] == ["range", "psi"]
    ea, eb = a.summary["estimation_error"]["mean"], b.summary["estimation_error"]["mean"]
    assert eb == pytest.approx(ea, rel=0.1, abs=0.02)
    assert not b.summary["ekf"]["diverged"]
    # same noise streams: the same true start, the same range noise
    np.testing.assert_array_equal(a.trajectory["x_true"][0], b.trajectory["x_true"][0])


def test_the_filter_layout_follows_each_run_in_one_process():
    """Built functions are reused across runs; the initial covariance must not be."""
    p = [oa.simulate("unicycle", metric="O1", duration=0.4,
                     settings={"scenario": {"est_init_std": s}}).trajectory["P_pos"][0]
         for s in (0.3, 1.0, 0.3)]
    assert p[1][0, 0] > 2 * p[0][0, 0]
    np.testing.assert_array_equal(p[0], p[2])
