"""Figures a reviewer reads: units, the p-hat label, far paper points, labels apart."""

from __future__ import annotations

import xml.etree.ElementTree as ET

import numpy as np

from obsanalysis.report import figures as F

OURS = {"O1": [(0.02, 0.10, 2.0), (0.05, 0.11, 1.9), (0.5, 0.09, 1.0)],
        "O3": [(0.02, 0.10, 2.5), (0.05, 0.10, 1.8), (0.5, 0.10, 1.7)]}
PAPER = {"O1": [(0.02, 0.64, 5.4), (0.05, 0.23, 2.5), (0.5, 0.16, 0.95)],
         "O3": [(0.02, 0.16, 2.6), (0.05, 0.13, 1.8), (0.5, 16.49, 11.22)]}  # Table VI


def _trace(n=51):
    t = np.linspace(0, 10, n)
    return {"t": t, "tracker": np.c_[np.cos(t), np.sin(t)], "target": np.zeros((n, 2)),
            "est_error": 0.1 + 0 * t, "track_error": 1 + 0 * t,
            "P": np.tile(np.eye(2) * 0.01, (n, 1, 1)), "O1": -0.5 + 0 * t, "O2": -1 + 0 * t,
            "sigma_min": 0.5 + 0 * t, "u": np.ones((n - 1, 2)), "u_lo": np.zeros(2),
            "u_hi": np.full(2, 2.0)}


def test_every_axis_has_a_unit():
    traces = [("α = 0.5", _trace())]
    figs = [F.paths_figure(traces), F.errors_figure(traces), F.observability_figure(traces),
            F.inputs_figure(traces, ["u₁ speed (m/s)", "u₂ turn rate (rad/s)"]),
            F.tradeoff_figure(OURS, PAPER)]
    for fig in figs:
        for ax in fig.axes:
            for label in (ax.get_xlabel(), ax.get_ylabel()):
                if label:
                    assert label.rstrip().endswith(")") and "(" in label, label
            if ax.get_ylabel() == "" and ax.lines:  # every panel with data has a y label
                raise AssertionError(f"panel {ax.get_title()!r} has no y label")


def test_estimation_error_label_has_no_combining_accent_and_is_outlined():
    svg = F.render_svg("errors_figure", ([("α = 0.5", _trace())],))
    assert "\u0302" not in svg  # the combining circumflex WeasyPrint cannot place
    root = ET.fromstring(svg)
    assert not [el for el in root.iter() if el.tag.endswith("}text")]  # glyphs as outlines
    plain = F.render_svg("paths_figure", ([("α = 0.5", _trace())],))
    assert "<text" in plain  # the other figures keep selectable text


def test_a_far_paper_point_goes_to_a_full_extent_panel():
    fig = F.tradeoff_figure(OURS, PAPER)
    main, full = fig.axes
    assert main.get_xlim()[1] < 16.49 and main.get_ylim()[1] < 11.22
    assert main.get_xlim()[1] >= 0.64 and main.get_ylim()[1] >= 5.4  # near points stay
    assert full.get_xlim()[1] > 16.49 and full.get_ylim()[1] > 11.22
    assert len(F.tradeoff_figure(OURS, {k: v[:2] for k, v in PAPER.items()}).axes) == 1


def _boxes(fig, ax):
    fig.canvas.draw()  # Agg: real text extents
    r = fig.canvas.get_renderer()
    return [t.get_window_extent(r) for t in ax.texts]


def test_alpha_labels_do_not_collide():
    from matplotlib.backends.backend_agg import FigureCanvasAgg

    crowded = {"O1": [(a, 0.1 + 0.001 * i, 2.0 + 0.01 * i)
                      for i, a in enumerate((0.02, 0.05, 0.1, 0.3, 0.5))]}
    fig = F.tradeoff_figure(crowded)
    FigureCanvasAgg(fig)
    boxes = _boxes(fig, fig.axes[0])
    assert len(boxes) == 5
    for i, a in enumerate(boxes):
        for b in boxes[i + 1:]:
            assert not a.overlaps(b), (a, b)
