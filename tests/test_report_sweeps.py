"""A report of sweeps of a user's model file: ``obsanalysis sweep --model
FILE.toml`` then ``obsanalysis report --sweeps DIR``, end to end, with the model's own
names, its fronts and its divergence map, and no study run."""

from __future__ import annotations

import json
import re
from pathlib import Path

import pytest

from obsanalysis.cli import main

EXAMPLE = str(Path(__file__).resolve().parent.parent / "examples" / "auv_dvl.toml")


def _sweep(out: Path, metric: str, *more: str) -> Path:
    assert main(["sweep", "--model", EXAMPLE, "--target", "static", "--metric", metric,
                 "--alphas", "0.5,1", "--ranges", "3,6", "--duration", "4", "--jobs", "1",
                 *more, "--out", str(out)]) == 0
    return out


@pytest.fixture(scope="module")
def sweeps(tmp_path_factory):
    root = tmp_path_factory.mktemp("sweeps")
    return [_sweep(root / m, m) for m in ("O1", "O4")]


def _report(out: Path, sweeps, fmt: str) -> str:
    rc = main(["report", "--sweeps", ",".join(map(str, sweeps)), "--format", fmt,
               "--out", str(out)])
    assert rc == 0
    return (out / "report.html").read_text(encoding="utf-8")


def test_sweep_records_the_models_own_names(tmp_path):
    # one sweep on interpreted IPOPT: the model's facts need no compiled library (the
    # module's `sweeps`, with the default solver, are the slow tier's report tests')
    cfg = tmp_path / "ipopt.toml"
    cfg.write_text('[nmpc]\nsolver = "ipopt"\n')
    sweep = _sweep(tmp_path / "O1", "O1", "--config", str(cfg))
    facts = json.loads((sweep / "sweep.json").read_text())["model_facts"]
    assert facts["name"] == "auv_dvl"
    assert facts["states"] == ["x_r", "y_r", "v_x", "v_y"]
    assert facts["inputs"] == ["a_x", "a_y"] and facts["outputs"] == ["range", "dvl_x", "dvl_y"]
    assert facts["input_labels"] == ["a_x (m/s^2)", "a_y (m/s^2)"]
    assert facts["departures"] == [] and facts["notes_key"] is None


@pytest.mark.slow  # end to end (a compile, a sweep, a render): the fast tier's time
def test_report_of_a_file_models_sweeps(tmp_path, sweeps, capsys):
    html = _report(tmp_path / "rep", sweeps, "html")
    assert "html:" in capsys.readouterr().out
    models = html[html.index('id="models"'):html.index('id="derivations"')]
    for name in ("auv_dvl", "x_r", "v_x", "v_y", "a_x", "a_y", "dvl_x", "dvl_y", "m/s^2"):
        assert name in models
    for sec in ("fronts", "divergence", "derivations"):
        assert f'id="{sec}"' in html
    fronts = html[html.index('id="fronts"'):html.index('id="divergence"')]
    assert "auv_dvl, static target" in fronts and "O1" in fronts and "O4" in fronts
    assert "examples/auv_dvl.toml, static" not in html  # the model's name, not its path
    # no study was run, and the paper's tables are not pretended
    assert not (tmp_path / "rep" / "study").exists()
    assert not re.search(r'id="table-[IVX]+"', html) and 'id="summary"' not in html
    # one front figure per grid cell (initial range 3 m, 6 m; both metrics in each), one
    # divergence map per sweep, a path and an estimates figure per sweep
    assert len(re.findall(r"<figcaption>Figure", html)) == 2 + 2 + 4
    titles = re.findall(r'<h3 id="front-\d+">([^<]*)</h3>', fronts)
    assert [("initial range 3 m" in t, "initial range 6 m" in t) for t in titles] == [
        (True, False), (False, True)]


@pytest.mark.slow  # WeasyPrint lays out the whole report: half a minute
def test_report_of_sweeps_as_pdf(tmp_path, sweeps):
    pytest.importorskip("weasyprint")
    _report(tmp_path / "rep", sweeps[:1], "html,pdf")
    assert (tmp_path / "rep" / "report.pdf").read_bytes()[:5] == b"%PDF-"


@pytest.mark.parametrize("args, what", [
    (["--sweeps", "/nonexistent/sweep"], "no sweep.json in"), (["--sweeps", "a,,b"], "--sweeps"),
    (["--sweeps", ""], "--sweeps"), (["--tables", "none"], "nothing to report")])
def test_report_refuses_bad_sweeps_in_one_line(tmp_path, capsys, args, what):
    assert main(["report", *args, "--out", str(tmp_path / "r")]) == 2
    err = capsys.readouterr().err
    assert what in err and err.count("\n") == 1 and "Traceback" not in err
    assert not (tmp_path / "r").exists()
