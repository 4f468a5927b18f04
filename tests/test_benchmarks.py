"""Smoke test of the benchmark harness: ``python -m benchmarks --quick`` runs and reports.

Only the structure of the output is checked; timings are never asserted.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
# the harness compiles every solver library and runs each case several times (8 minutes
# with an empty compile cache): slow tier only
pytestmark = [pytest.mark.slow, pytest.mark.bench]


@pytest.fixture(scope="module")
def quick_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("bench") / "bench.json"
    proc = subprocess.run([sys.executable, "-m", "benchmarks", "--quick", "--json", str(out)],
                          cwd=ROOT, capture_output=True, text=True, timeout=900)
    assert proc.returncode == 0, proc.stderr[-2000:]
    return proc.stdout, json.loads(out.read_text())


def test_quick_run_prints_a_table(quick_run):
    stdout, _ = quick_run
    assert "| case" in stdout and "median" in stdout and "p95" in stdout
    assert "NMPC unicycle O1" in stdout and "quality check:" in stdout
    assert "machine:" in stdout


def test_quick_run_json_has_every_case(quick_run):
    _, res = quick_run
    assert res["quick"] is True
    assert set(res) >= {"machine", "derive", "codegen", "nmpc", "closed_loop", "study"}
    assert res["study"] == {"skipped": "--quick"}
    for metric in ("O1", "O2", "O3"):
        row = res["nmpc"]["unicycle"][metric]
        for key in ("default", "ipopt", "naive_ipopt"):
            r = row[key]
            assert {"median_ms", "p95_ms", "mean_iterations", "failures"} <= set(r)
            assert r["n"] > 0
        assert "passes" in row["default"]["quality_check"]
        assert row["ratio_vs_naive"] is not None
    assert "do_mpc" in res["nmpc"]["unicycle"]["O1"]  # measured, or skipped with a reason
    for metric in ("O1", "O2"):
        assert "median_ms" in res["nmpc"]["fish"][metric]["default"]
    assert res["codegen"]["build"]
