"""Runs in lockstep batches (obsanalysis.study.batches): how runs are grouped, and that a
sweep run batch by batch writes exactly what it writes run by run."""

from __future__ import annotations

import sys
from pathlib import Path

import pytest

from obsanalysis.settings import make_settings
from obsanalysis.study import batches
from obsanalysis.study.pipeline import run_sweep

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from benchmarks.same_study import compare  # noqa: E402


def _cfg(**kw):
    return make_settings(**{"model": "unicycle", "duration": 4.0, **kw})


def test_runs_of_one_build_go_together_and_the_rest_alone():
    cs = ([_cfg(alpha=a, seed=s) for a in (0.1, 0.5) for s in range(3)]  # one build
          + [_cfg(metric="O3", seed=s) for s in range(2)]  # another build
          + [_cfg(seed=9, duration=6.0)]  # other steps: a batch of its own
          + [make_settings(model="fish", duration=2.0)]  # a plant hook: alone
          + [_cfg(seed=1, **{"kind": "ukf"})])  # another estimator: alone
    got = batches.batches(cs, jobs=1)
    assert sorted(i for g in got for i in g) == list(range(len(cs)))
    assert [0, 1, 2, 3, 4, 5] in got and [6, 7] in got and [8] in got
    assert [9] in got and [10] in got
    assert not batches.batchable(cs[9]) and not batches.batchable(cs[10])


def test_batches_are_cut_evenly_for_the_workers():
    cs = [_cfg(seed=s) for s in range(25)]
    got = batches.batches(cs, jobs=2)  # 25 runs, 2 workers x 4 tasks: at most 4 a batch
    sizes = sorted(len(g) for g in got)
    assert sum(sizes) == 25 and max(sizes) - min(sizes) <= 1 and max(sizes) <= 4
    assert batches.batches(cs, jobs=1000) == [[i] for i in range(25)]  # one run a task


@pytest.mark.parametrize("jobs", [1, 2])
def test_a_sweep_in_batches_writes_what_it_writes_run_by_run(tmp_path, monkeypatch, jobs):
    kw = dict(seeds=2, jobs=jobs, duration=6.0, progress=False)
    a = run_sweep("unicycle", "static", "O1", "0:1:3", tmp_path / "batched", **kw)
    monkeypatch.setattr(batches, "BATCH_MAX", 1)
    b = run_sweep("unicycle", "static", "O1", "0:1:3", tmp_path / "alone", **kw)
    assert compare(a.parent, b.parent) == []
