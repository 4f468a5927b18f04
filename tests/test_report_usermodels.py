"""The report of models nobody here wrote: ``obsanalysis sweep`` then
``obsanalysis report --sweeps`` on model files with and without ``order``, of 2, 5 and 7
states, with extra sensors; each model's own analysis (verdicts, unobservable
directions, the block that decides the rank), its paths and per-state estimates, one
front per grid cell never compared with an ordinary sweep, provisional labels, alphas
that stay apart, and the model copy a sweep keeps."""

from __future__ import annotations

import json
import re
import shutil
from pathlib import Path
from types import SimpleNamespace

import pytest

from obsanalysis import SCHEMA_VERSION
from obsanalysis.cli import main
from obsanalysis.errors import InputError
from obsanalysis.report.format import alpha, measure
from obsanalysis.report.sections.sweeps import provisional_words
from obsanalysis.study.pipeline import MODEL_COPY, sweep_model

USER = Path(__file__).resolve().parent / "models_user"


# -- fast: the pieces --------------------------------------------------------------------------

def test_alphas_and_small_numbers_stay_apart():
    assert alpha(1e-4) == "0.0001" and alpha(1e-5) == "1e-05" and alpha(0.5) == "0.5"
    assert len({alpha(a) for a in (0.1, 0.15, 0.125, 0.1251)}) == 4
    assert measure(0.0002) == "0.000200" and measure(93.21) == "93.210"
    assert measure(0.0002) != measure(0.0003) and measure(None) == "–"
    # the ensembles' intervals: 4 decimals as the paper prints, significant digits below 1e-3
    assert measure(0.4536, 4, 0.001) == "0.4536" and measure(0.0536, 4, 0.001) == "0.0536"
    assert measure(0.0002, 4, 0.001) == "0.0002000" and measure(2e-5, 4, 0.001) == "2.000e-05"


def test_fewer_than_eight_seeds_are_provisional():
    assert provisional_words(2) == "provisional: 2 seeds, fewer than 8"
    assert provisional_words([8, 2]) == "provisional: 2 seeds, fewer than 8"
    assert provisional_words(8) == "" and provisional_words([8, 12]) == ""


def test_a_sweeps_model_is_its_copy(tmp_path):
    d = tmp_path / "sweep"
    d.mkdir()
    text = (USER / "point2d.toml").read_text()
    (d / MODEL_COPY).write_text(text)
    import hashlib

    digest = hashlib.sha256(text.encode()).hexdigest()
    sw = SimpleNamespace(path=d, model="point2d.toml", raw={
        "model_file": {"copy": MODEL_COPY, "sha256": digest, "source": "/gone/point2d.toml"}})
    assert sweep_model(sw) == (str(d / MODEL_COPY), digest)
    (d / MODEL_COPY).write_text(text + "\n# edited\n")
    with pytest.raises(InputError, match="model copy .* has changed since the sweep ran"):
        sweep_model(sw)
    (d / MODEL_COPY).unlink()
    with pytest.raises(InputError, match="model copy .* is missing"):
        sweep_model(sw)
    old = SimpleNamespace(path=d, model="sub/vessel.toml", raw={})
    with pytest.raises(InputError, match="recorded by a relative path and without a copy"):
        sweep_model(old)
    assert sweep_model(SimpleNamespace(path=d, model="unicycle", raw={})) == ("unicycle",) * 2


@pytest.mark.parametrize("field, value, what", [
    ("cells", "x", "cells"),
    ("cells", [{"points": []}], "cells[0].points: expected an array (not empty)"),
    ("runs", [{"alpha": 0.5}], "runs[0]"),
    ("model_file", {"copy": 5, "sha256": "ab"}, "model_file.copy: expected a string"),
    ("model_facts", {"position": 3}, "model_facts.position: expected an array")])
def test_a_malformed_sweep_file_is_refused_by_field(tmp_path, field, value, what):
    from obsanalysis.report.load import load_sweep

    raw = {"schema_version": SCHEMA_VERSION, "model": "unicycle", "target": "static",
           "metric": "O1", "points": [{"alpha": 0.5}], field: value}
    (tmp_path / "sweep.json").write_text(json.dumps(raw))
    with pytest.raises(InputError, match=re.escape(what)):
        load_sweep(tmp_path)


def test_a_grid_sweep_keeps_one_front_per_cell():
    """Each (initial range, noise) cell's front is over that cell's runs alone; the
    pooled points average all cells and say so (pooled)."""
    from obsanalysis import __version__
    from obsanalysis.study.sweep import front, sweep_configs

    configs = sweep_configs("unicycle", "static", "O1", [0.2, 0.8], 1, {}, ranges=[3.0, 9.0])
    records = {c.key(__version__): {"summary": {
        "tracking_error": {"mean": c.scenario.initial_range + c.nmpc.alpha},
        "estimation_error": {"mean": 0.1 * c.scenario.initial_range},
        "ekf": {"diverged": False}}} for c in configs}
    got = front(configs, records, {"tracking": 1.0, "estimation": 1.0})
    assert got["pooled"] is True
    by = {c["initial_range"]: c for c in got["cells"]}
    assert set(by) == {3.0, 9.0}
    assert [p["tracking_mean"] for p in by[3.0]["points"]] == pytest.approx([3.2, 3.8])
    assert [p["tracking_mean"] for p in by[9.0]["points"]] == pytest.approx([9.2, 9.8])
    assert by[3.0]["best"]["alpha"] == 0.2 and by[9.0]["best"]["alpha"] == 0.2
    assert got["points"][0]["runs"] == 2  # the pooled point: both cells at alpha 0.2
    plain = front(configs[:1], records, {"tracking": 1.0, "estimation": 1.0})
    assert plain["pooled"] is False and plain["cells"][0]["points"] == plain["points"]


def _trace(n: int, K: int = 20):
    import numpy as np

    t = np.linspace(0, 2, K + 1)
    X = np.stack([np.cos(t + j) * (j + 1) for j in range(n)], axis=1)
    P = np.repeat((0.01 * np.eye(n))[None], K + 1, axis=0)
    return {"t": t, "x_true": X, "x_est": X + 0.05, "P": P, "tracker": X[:, :2],
            "target": np.zeros((K + 1, 2))}


def test_estimates_and_paths_figures_draw_every_state():
    import numpy as np
    from matplotlib.collections import PolyCollection

    from obsanalysis.report import figures as F

    traces = [("α = 0.5", _trace(3)), ("α = 1", _trace(3))]
    fig = F.estimates_figure(traces, ["x_r", "y_r", "z"], {"x_r": "m"})
    axes = [a for a in fig.axes if a.get_visible()]
    assert len(axes) == 3 * 2 and axes[0].get_ylabel() == "x_r (m)"
    bands = [c for a in axes for c in a.collections if isinstance(c, PolyCollection)
             and any(len(p.vertices) for p in c.get_paths())]  # not the legend's empty one
    assert len(bands) == 6  # one 2-sigma band per state and alpha
    truth = axes[0].lines[0]
    np.testing.assert_allclose(truth.get_ydata(), traces[0][1]["x_true"][:, 0])
    assert truth.get_color() == F.TRUTH_COLOUR
    assert all(F.TRUTH_COLOUR != F.style(i)["color"] for i in range(5))
    lay = F.estimate_layout(traces[0][1])
    assert lay["columns"] == [0, 1, 2] and lay["P"].shape == (21, 3, 3)
    fig = F.trajectory_figure(traces, depth=2, depth_label="z (m)")
    assert len(fig.axes) == 2 and fig.axes[1].yaxis_inverted()
    assert fig.axes[1].get_ylabel() == "z (m)"
    assert len(F.trajectory_figure(traces[:1]).axes) == 1  # no depth: the plane only


# -- slow: end to end ---------------------------------------------------------------------------

def _sweep(out: Path, model: str, metric: str, *extra) -> Path:
    assert main(["sweep", "--model", model, "--target", "static", "--metric", metric,
                 "--alphas", "0.0001,0.00001,1", "--duration", "2", "--jobs", "1",
                 *extra, "--out", str(out)]) == 0
    return out


@pytest.fixture(scope="module")
def user_sweeps(tmp_path_factory):
    """Sweeps of copies of the user's files in a directory the report never sees."""
    root = tmp_path_factory.mktemp("user")
    src = root / "theirs"
    src.mkdir()
    for f in ("point2d.toml", "airboat.toml", "auv3d.toml"):
        shutil.copy(USER / f, src / f)
    out = {
        "point2d": _sweep(root / "point2d", str(src / "point2d.toml"), "O1"),
        "airboat": _sweep(root / "airboat", str(src / "airboat.toml"), "O2"),
        "airboat_grid": _sweep(root / "airboat_grid", str(src / "airboat.toml"), "O2",
                               "--ranges", "4,8"),
        "auv3d": _sweep(root / "auv3d", str(src / "auv3d.toml"), "O4"),
    }
    shutil.rmtree(src)  # the report must use the copies the sweeps keep
    return out


@pytest.fixture(scope="module")
def user_report(user_sweeps, tmp_path_factory):
    out = tmp_path_factory.mktemp("report")
    rc = main(["report", "--sweeps", ",".join(str(p) for p in user_sweeps.values()),
               "--format", "html", "--out", str(out)])
    assert rc == 0
    return (out / "report.html").read_text(encoding="utf-8")


def _text(html: str) -> str:
    t = re.sub(r"<svg.*?</svg>", " ", html, flags=re.S)
    t = re.sub(r"<style.*?</style>", " ", t, flags=re.S)
    return re.sub(r"\s+", " ", re.sub(r"<[^>]+>", " ", t))


def _model_part(html: str, name: str) -> str:
    d = html[html.index('id="derivations"'):html.index('id="fronts"')]
    i = d.index(f"Model: {name}<")
    j = d.find("<h3>Model: ", i + 1)
    return d[i:j if j > 0 else None]


@pytest.mark.slow
def test_sweeps_keep_the_model_and_one_front_per_cell(user_sweeps):
    grid = json.loads((user_sweeps["airboat_grid"] / "sweep.json").read_text())
    plain = json.loads((user_sweeps["airboat"] / "sweep.json").read_text())
    assert grid["pooled"] and not plain["pooled"]
    assert [c["initial_range"] for c in grid["cells"]] == [4.0, 8.0]
    assert all(len(c["points"]) == 3 for c in grid["cells"])
    assert (user_sweeps["airboat"] / MODEL_COPY).read_text() == (
        USER / "airboat.toml").read_text()
    assert plain["model_file"]["copy"] == MODEL_COPY
    assert len(plain["runs"]) == 3 and all(not Path(r["dir"]).is_absolute()
                                           for r in plain["runs"])


@pytest.mark.slow
def test_each_model_has_its_own_analysis(user_report):
    html = user_report
    assert "derivation failed" not in html and "Traceback" not in html
    assert html.count('id="verdicts') == 3 and 'id="verdicts"' in html
    # the airboat (no order in its file): heading unseen, a rotation about the beacon
    air = _text(_model_part(html, "airboat"))
    assert "chosen" in air or "auto" in air
    assert re.search(r"psi state rad (not observable|unobservable)", air)
    assert "Unobservable direction" in air and "rotation" in air
    # the 3-D AUV: the deciding block holds the unmeasured surge speed, not eq. 21
    auv = _text(_model_part(html, "auv3d"))
    assert "the block over x_r, y_r, u decides the rest" in auv
    assert "not the position block alone" in auv
    assert "eq. 21" not in _text(html[html.index('id="derivations"'):])
    # two states, range only
    pt = _text(_model_part(html, "point2d"))
    assert "x_r state m observable" in pt and "y_r state m observable" in pt
    # headings name the metrics run, not "the three metrics"
    head = re.search(r"<h3>The cost and the metrics run here: ([^<]*)</h3>", html).group(1)
    assert head == "O1, O2, O4"


@pytest.mark.slow
def test_fronts_per_cell_never_compared_with_an_ordinary_sweep(user_report):
    fronts = user_report[user_report.index('id="fronts"'):user_report.index('id="trajectories"')]
    titles = re.findall(r'<h3 id="front-\d+">([^<]*)</h3>', fronts)
    air = [t for t in titles if t.startswith("airboat")]
    assert len(air) == 3  # the ordinary sweep, and each cell of the grid on its own
    assert sum("initial range 4 m" in t for t in air) == 1
    assert sum("initial range 8 m" in t for t in air) == 1
    for block in fronts.split('<h3 id="front-')[1:]:
        rec = re.search(r'class="recommendation">(.*?)</p>', block, flags=re.S)
        if rec:
            assert "The best of another metric" not in rec.group(1)  # one metric per setting
    text = _text(fronts)
    assert "Provisional: 1 seed, fewer than 8 per point" in text
    assert "α = 1e-05" in text and "α = 0.0001" in text and "0.000 " not in text


@pytest.mark.slow
def test_paths_and_per_state_estimates(user_report):
    tr = user_report[user_report.index('id="trajectories"'):]
    text = _text(tr)
    for name in ("point2d", "airboat", "auv3d"):
        assert f"{name}, static target" in text
    assert "every state is drawn (x_r, y_r, z, psi, u, r, w)" in text
    assert "every state is drawn (x_r, y_r, psi, v, omega)" in text
    assert "depth-like state z over time" in text
    assert len(re.findall(r"Figure \d+: Estimates against the truth", text)) == 4
    assert len(re.findall(r"Figure \d+: Paths", text)) == 4


@pytest.mark.slow
def test_a_failing_section_fails_the_command(user_sweeps, tmp_path, monkeypatch, capsys):
    import dataclasses

    from obsanalysis.report import render

    out = tmp_path / "rep"
    out.mkdir()
    (out / "report.html").write_text("an older report")

    def broken(ctx):
        raise ValueError("a section that cannot be built")

    monkeypatch.setattr(render, "SECTIONS", [
        dataclasses.replace(s, build=broken) if s.id == "trajectories" else s
        for s in render.SECTIONS])
    rc = main(["report", "--sweeps", str(user_sweeps["point2d"]), "--format", "html",
               "--out", str(out)])
    err = capsys.readouterr().err
    errors = [line for line in err.splitlines() if line.startswith("error:")]
    assert rc == 1 and len(errors) == 1 and "Traceback" not in err
    assert errors[0] == ("error: report section 'trajectories' failed: ValueError: a "
                         "section that cannot be built")
    assert not (out / "report.html").exists()  # no older report passes for this one


def test_each_rank_loss_condition_is_listed_once_with_all_its_explanations():
    from obsanalysis.report.sections.models import _conditions

    words = ["the generic rank is 2", "a = 0: a factor of det(O_p)",
             "a = 0: conditions of the truncated matrix up to order 4", "b = 0: the speed"]
    got = _conditions(words, ["a", "b"], ["A", None], lambda t: f"<{t}>")
    assert got == [
        {"words": "the generic rank is 2", "formula": None, "text": ""},
        {"words": "a factor of det(O_p); conditions of the truncated matrix up to order 4",
         "formula": "<A>", "text": "a"},
        {"words": "b = 0: the speed", "formula": None, "text": "b"}]


def test_the_sweep_command_prints_each_cell_with_alphas_apart(capsys):
    from obsanalysis.commands.sweep import print_front

    pt = {"runs": 2, "tracking_ci95": [6.6, 7.2], "estimation_ci95": [0.0034, 1.05],
          "tracking_mean": 6.9, "estimation_mean": 0.0586, "divergence_fraction": 0.0,
          "pareto": True}
    cell = {"initial_range": 4.0, "range_std": 0.1, "best": dict(pt, alpha=1e-5, objective=7.0),
            "points": [dict(pt, alpha=1e-5), dict(pt, alpha=1e-4),
                       {"alpha": 0.5, "runs": 0}]}
    print_front(cell, {"ranges": [4.0, 8.0], "noises": None})
    out = capsys.readouterr().out.splitlines()
    assert out[0] == "-- initial range 4 m: best alpha 1e-05 (objective 7.0000)"
    rows = out[2:]
    assert [r.split()[0] for r in rows] == ["1e-05", "0.0001", "0.5"]
    assert "0.003400" in rows[0] and rows[2].split()[1] == "missing"
