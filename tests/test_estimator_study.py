"""The estimator study: verdicts from closed-loop and replayed runs, its file,
the report's ``estimators`` section and the command line."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from report_fixture import make_study, section_html

from obsanalysis.cli import main
from obsanalysis.errors import InputError
from obsanalysis.report.sections import SECTIONS
from obsanalysis.stats import wilson
from obsanalysis.study.estimators import format_estimators, parse_estimators, verdict
from obsanalysis.study.pipeline import run_estimator_study

KINDS = ("ekf", "ukf", "mhe")


def _facts(div, inc=None, err=0.1):
    return {"diverged": div, "inconsistent": div if inc is None else inc,
            "divergence_time": 50.0 if div else None, "nees_mean": 2.0,
            "error_mean": err, "error_max": 10 * err}


def _closed(k_per_kind, n=8):
    return {k: {"wilson95": list(wilson(v, n)), "diverged": v, "runs": n}
            for k, v in k_per_kind.items()}


def _seeds(rows):
    """rows: per seed (ekf diverged, ukf diverged, mhe diverged)."""
    return [{"seed": s, "ekf": _facts(e), "ukf": _facts(u), "mhe": _facts(m)}
            for s, (e, u, m) in enumerate(rows)]


def test_verdict_path_when_every_estimator_diverges_on_the_ekfs_measurements():
    v = verdict(_closed({"ekf": 2, "ukf": 2, "mhe": 2}),
                _seeds([(True, True, True), (False, False, False), (True, True, True)]), KINDS)
    assert v["verdict"] == "path" and v["diverged_seeds"] == [0, 2]
    assert v["seed_verdicts"] == {0: "path", 2: "path"}


def test_verdict_ekf_when_another_estimator_stays_consistent():
    v = verdict(_closed({"ekf": 3, "ukf": 0, "mhe": 0}),
                _seeds([(True, False, True), (True, True, False), (True, False, False)]),
                KINDS)
    assert v["verdict"] == "EKF" and v["seed_verdicts"] == {0: "EKF", 1: "EKF", 2: "EKF"}


def test_an_undiverged_but_inconsistent_replay_does_not_acquit_the_ekf():
    rows = [{"seed": 0, "ekf": _facts(True), "ukf": _facts(False, inc=True),
             "mhe": _facts(True)}]
    v = verdict(_closed({"ekf": 1, "ukf": 0, "mhe": 1}), rows, KINDS)
    assert v["seed_verdicts"] == {0: "unclear"} and v["verdict"] == "within noise"


def test_verdict_within_noise_when_the_seeds_disagree_or_one_seed_decides_nothing():
    v = verdict(_closed({"ekf": 2, "ukf": 1, "mhe": 1}),
                _seeds([(True, True, True), (True, False, False)]), KINDS)
    assert v["verdict"] == "within noise" and "disagree" in v["why"]
    # one EKF-diverged seed, rescued by the UKF, but 1/8 against 0/8 overlaps
    v = verdict(_closed({"ekf": 1, "ukf": 0, "mhe": 0}),
                _seeds([(True, False, False)] + [(False, False, False)] * 7), KINDS)
    assert v["verdict"] == "within noise" and v["intervals_overlap"]
    assert v["seed_verdicts"] == {0: "EKF"}


def test_verdict_no_divergence():
    v = verdict(_closed({"ekf": 0, "ukf": 0, "mhe": 0}), _seeds([(False, False, False)]),
                KINDS)
    assert v["verdict"] == "no divergence" and v["diverged_seeds"] == []


def test_parse_estimators_keeps_the_ekf_first_and_refuses_unknown_kinds():
    assert parse_estimators("ukf,mhe") == ("ekf", "ukf", "mhe")
    assert parse_estimators("mhe,ekf") == ("ekf", "mhe")
    with pytest.raises(InputError, match="estimators: unknown estimator.*pf"):
        parse_estimators("ukf,pf")


def test_study_refuses_an_unknown_estimator_before_running(tmp_path, capsys):
    code = main(["study", "--tables", "VI", "--quick", "--seeds", "1", "--estimators",
                 "ukf,particle", "--out", str(tmp_path / "s")])
    err = capsys.readouterr().err
    assert code == 2 and "--estimators" in err and "particle" in err
    assert len(err.strip().splitlines()) == 1
    assert not (tmp_path / "s" / "study.json").exists()
    code = main(["report", "--tables", "VI", "--quick", "--seeds", "1", "--estimators",
                 "pf", "--format", "html", "--out", str(tmp_path / "r")])
    assert code == 2 and "--estimators" in capsys.readouterr().err
    assert not (tmp_path / "r").exists()


def test_a_small_estimator_study_runs_and_replays(tmp_path):
    """One cell, two quick seeds: the file's shape, the replays of the EKF's runs (the EKF's
    own replay is its run), and the text form."""
    r = run_estimator_study(tmp_path, cells=(("VI", 0.5),), seeds=2, quick=True,
                            progress=False, cache_dir=tmp_path / "runs")
    assert json.loads((tmp_path / "estimators.json").read_text()) == json.loads(
        json.dumps(r))
    (c,) = r["cells"]
    assert set(c["closed_loop"]) == set(KINDS) == set(c["replay"])
    assert c["closed_loop"]["ekf"]["runs"] == 2 and len(c["seeds"]) == 2
    for s in c["seeds"]:
        assert s["ekf"] == s["closed"]["ekf"]  # the EKF's replay is its own run
        assert s["ukf"]["error_mean"] != s["closed"]["ukf"]["error_mean"]
    assert c["verdict"] in ("path", "EKF", "within noise", "no divergence")
    assert c["closed_loop"]["mhe"]["fallbacks"] is not None
    assert "Table VI alpha=0.5" in format_estimators(r)


def _section(tmp_path, estimators: dict | None):
    from obsanalysis.report import render as R

    study = make_study(tmp_path / "study", tables=("VI",), k=40, missing=())
    if estimators is not None:
        (study.parent / "estimators.json").write_text(json.dumps(estimators))
    secs = [s for s in SECTIONS if s.id == "estimators"]
    paths = R.render_report(study.parent, tmp_path / "out", formats=("html",), sections=secs,
                            jobs=1, exports=False)
    return Path(paths["html"]).read_text(encoding="utf-8")


def test_the_report_section_gives_the_verdict_and_its_evidence(tmp_path):
    closed = {k: {"runs": 8, "diverged": d, "fraction": d / 8, "wilson95": list(wilson(d, 8)),
                  "inconsistent": d, "error_mean_median": 0.07, "error_mean_max": 3.0,
                  "error_max_max": 14.0, "nees_mean_median": 1.9, "median_ms": 0.05,
                  "fallbacks": 3 if k == "mhe" else None}
              for k, d in (("ekf", 2), ("ukf", 0), ("mhe", 0))}
    seeds = [{"seed": 5, "ekf": _facts(True), "ukf": _facts(False), "mhe": _facts(False),
              "closed": {}}]
    est = {"kinds": list(KINDS), "seeds": 8, "quick": False, "method": "",
           "cells": [{"table": "VI", "alpha": 0.5, "closed_loop": closed, "replay": closed,
                      "seeds": seeds, "verdict": "EKF", "why": "UKF or MHE stays consistent",
                      "diverged_seeds": [5], "seed_verdicts": {"5": "EKF"}}]}
    html = _section(tmp_path, est)
    sec = section_html(html, "estimators")
    assert "Table VI, α = 0.5: the EKF" in sec and "another estimator stays consistent" in sec
    assert "2 of 8" in sec and "0 of 8" in sec and "seed 5 (EKF: EKF diverged" in sec
    assert "UKF consistent" in sec
    assert f"{wilson(2, 8)[0]:.2f}" in sec


def test_without_an_estimator_study_the_section_is_left_out(tmp_path):
    html = _section(tmp_path, None)
    assert 'id="estimators"' not in html
