"""The report's figures: data in, :class:`matplotlib.figure.Figure` out.

Every function takes plain arrays (the ``trajectory.npz`` fields of docs/CONTRACTS.md)
and returns a new Figure; nothing touches pyplot or its global state, so figures can be
made in any thread or process. :func:`to_svg` serialises a Figure to standalone SVG text
(vector, with labels as SVG text) and :func:`svg_data_uri` wraps
it for an ``<img>`` that works offline in a browser and in WeasyPrint alike.

A *trace* is a pair ``(label, arrays)`` where ``arrays`` maps the contract's names
(``t``, ``tracker``, ``target``, ``est_error``, ``P``, ...) to numpy arrays.
"""

from __future__ import annotations

import base64
import io
from collections.abc import Mapping, Sequence

import matplotlib
import numpy as np
from matplotlib.figure import Figure

# smallest alpha first: blue dashed, red dash-dot, black solid, as in the paper's figures
STYLES = [
    {"color": "#1f4e9c", "linestyle": "--"},
    {"color": "#c0392b", "linestyle": "-."},
    {"color": "#111111", "linestyle": "-"},
    {"color": "#2e8b57", "linestyle": ":"},
    {"color": "#8e44ad", "linestyle": (0, (5, 1, 1, 1, 1, 1))},
]
METRIC_COLOURS = {"O1": "#1f4e9c", "O2": "#c0392b", "O3": "#2e8b57"}
TARGET_COLOUR = "#e67e22"

Trace = tuple[str, Mapping[str, np.ndarray]]


def style(i: int) -> dict:
    """Line colour and dash of the i-th trace (cycled)."""
    return dict(STYLES[i % len(STYLES)])


def _figure(width: float, height: float, **margins) -> Figure:
    """A Figure with fixed margins (constrained layout would double the drawing time)."""
    fig = Figure(figsize=(width, height), dpi=100)
    adjust = {"left": 0.11, "right": 0.97, "bottom": 0.1, "top": 0.93, "hspace": 0.3,
              "wspace": 0.28}
    fig.subplots_adjust(**(adjust | margins))
    return fig


def paths_figure(traces: Sequence[Trace], title: str | None = None) -> Figure:
    """Planar paths of the tracker per alpha and the target's path (the paper's Figs. 1-8).

    Start of each path is a circle, end a square; a static target is a star, a moving
    target a thick orange line from a hollow to a filled star. Axes are equal.
    """
    fig = _figure(6.4, 5.0, left=0.1, bottom=0.1, top=0.95)
    ax = fig.add_subplot()
    target_drawn = False
    for i, (label, tr) in enumerate(traces):
        p = np.asarray(tr["tracker"])
        st = style(i)
        ax.plot(p[:, 0], p[:, 1], lw=1.6, label=label, **st)
        ax.plot(*p[0], "o", color=st["color"], ms=6, mfc="white")
        ax.plot(*p[-1], "s", color=st["color"], ms=6)
        if not target_drawn and "target" in tr:
            g = np.asarray(tr["target"])
            if np.ptp(g, axis=0).max() > 1e-9:
                ax.plot(g[:, 0], g[:, 1], color=TARGET_COLOUR, lw=3.5, alpha=0.55, label="target")
                ax.plot(*g[0], "*", color=TARGET_COLOUR, ms=13, mfc="white")
                ax.plot(*g[-1], "*", color=TARGET_COLOUR, ms=13)
            else:
                ax.plot(*g[0], "*", color=TARGET_COLOUR, ms=15, label="target (static)")
            target_drawn = True
    ax.plot([], [], "o", color="0.3", mfc="white", label="start")
    ax.plot([], [], "s", color="0.3", label="end")
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8, loc="best", framealpha=0.85)
    if title:
        ax.set_title(title, fontsize=10)
    return fig


def two_sigma(P: np.ndarray) -> np.ndarray:
    """``2 sqrt(trace P)``: twice the RMS of the position-error norm the EKF believes in."""
    P = np.asarray(P)
    return 2.0 * np.sqrt(np.clip(np.trace(P, axis1=-2, axis2=-1), 0.0, None))


def errors_figure(traces: Sequence[Trace]) -> Figure:
    """Estimation error with the EKF's bound ``2 sqrt(tr P)`` (top) and tracking error (bottom)."""
    fig = _figure(6.4, 4.6, top=0.94, bottom=0.11, hspace=0.28)
    top, bottom = fig.subplots(2, 1, sharex=True)
    for i, (label, tr) in enumerate(traces):
        st = style(i)
        t = np.asarray(tr["t"])
        top.plot(t, tr["est_error"], lw=1.3, label=label, **st)
        if "P" in tr:
            top.fill_between(t, 0, two_sigma(tr["P"]), color=st["color"], alpha=0.10, lw=0)
            top.plot(t, two_sigma(tr["P"]), color=st["color"], lw=0.8, alpha=0.7)
        bottom.plot(t, tr["track_error"], lw=1.3, label=label, **st)
    top.set_ylabel("‖p − p̂‖ (m)")
    top.set_title("estimation error; shaded: EKF bound 2√tr P", fontsize=9)
    bottom.set_ylabel("‖τₑ‖ (m)")
    bottom.set_title("tracking error", fontsize=9)
    bottom.set_xlabel("t (s)")
    for ax in (top, bottom):
        ax.grid(alpha=0.3)
        ax.set_ylim(bottom=0)
    top.legend(fontsize=8, loc="upper right")
    return fig


def _positive(a) -> np.ndarray:
    a = np.asarray(a, dtype=float)
    return np.where(a > 0, a, np.nan)


def observability_figure(traces: Sequence[Trace]) -> Figure:
    """The three metrics along the path and the rank margin sigma_min(O_p).

    Panels: ``C^-1 = -O1``, ``det(O_p)^2 = -O2`` (log), ``tr P`` (the O3 cost, log) and
    ``sigma_min(O_p)`` at the true state (log; zero means O_p lost rank).
    """
    fig = _figure(6.4, 5.0, left=0.1, top=0.94, hspace=0.25, wspace=0.3)
    axes = fig.subplots(2, 2, sharex=True).ravel()
    panels = [("C⁻¹ = −O₁", lambda tr: -np.asarray(tr["O1"]), False),
              ("det(Oₚ)² = −O₂", lambda tr: _positive(-np.asarray(tr["O2"])), True),
              ("tr P  (O₃)", lambda tr: _positive(np.trace(tr["P"], axis1=1, axis2=2)), True),
              ("σ_min(Oₚ)", lambda tr: _positive(tr["sigma_min"]), True)]
    needed = {0: "O1", 1: "O2", 2: "P", 3: "sigma_min"}
    for k, (ax, (name, get, log)) in enumerate(zip(axes, panels)):
        for i, (label, tr) in enumerate(traces):
            if needed[k] in tr:
                ax.plot(tr["t"], get(tr), lw=1.2, label=label, **style(i))
        ax.set_title(name, fontsize=9)
        if log and ax.lines:
            ax.set_yscale("log")
        ax.grid(alpha=0.3)
    for ax in axes[2:]:
        ax.set_xlabel("t (s)")
    axes[0].legend(fontsize=7, loc="best")
    return fig


def inputs_figure(traces: Sequence[Trace], input_names: Sequence[str] | None = None) -> Figure:
    """Applied inputs (held over each step) against their bounds ``u_lo``, ``u_hi`` (grey)."""
    m = max(np.asarray(tr["u"]).shape[1] for _, tr in traces)
    names = list(input_names or []) + [f"u{j + 1}" for j in range(m)]
    height = 1.0 + 1.4 * m
    fig = _figure(6.4, height, top=1 - 0.35 / height, bottom=0.5 / height, left=0.12)
    axes = np.atleast_1d(fig.subplots(m, 1, sharex=True))
    for i, (label, tr) in enumerate(traces):
        u = np.asarray(tr["u"])
        t = np.asarray(tr["t"])[: u.shape[0] + 1]
        for j in range(u.shape[1]):
            axes[j].stairs(u[:, j], t[: u.shape[0] + 1], lw=1.2, label=label, baseline=None,
                           **style(i))
    first = traces[0][1]
    for j, ax in enumerate(axes):
        for key in ("u_lo", "u_hi"):
            if key in first and j < len(first[key]) and np.isfinite(first[key][j]):
                ax.axhline(first[key][j], color="0.45", lw=1.0, ls=(0, (4, 2)))
        ax.set_ylabel(names[j])
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=7, loc="best")
    axes[-1].set_xlabel("t (s)")
    axes[0].set_title("inputs; grey dashed: bounds", fontsize=9)
    return fig


def tradeoff_figure(ours: Mapping[str, Sequence[tuple]],
                    paper: Mapping[str, Sequence[tuple]] | None = None,
                    title: str | None = None) -> Figure:
    """Mean tracking error against mean estimation error: one point per alpha, one curve per metric.

    Parameters
    ----------
    ours, paper : mapping metric -> sequence of (alpha, mean estimation error, mean tracking error)
        Points with a ``None`` coordinate are skipped. The paper's points are hollow
        markers joined by a thin dotted line, ours filled markers on a solid line.
    """
    fig = _figure(6.0, 4.4, left=0.12, bottom=0.12)
    ax = fig.add_subplot()
    for source, filled, ls in ((paper or {}, False, ":"), (ours, True, "-")):
        for metric, pts in source.items():
            pts = sorted((a, e, t) for a, e, t in pts if e is not None and t is not None)
            if not pts:
                continue
            colour = METRIC_COLOURS.get(metric, "0.3")
            a, e, t = (np.array(v, dtype=float) for v in zip(*pts))
            who = "ours" if filled else "paper"
            ax.plot(e, t, ls=ls, marker="o", color=colour, mfc=colour if filled else "white",
                    lw=1.4 if filled else 0.9, label=f"{metric} ({who})")
            for ai, ei, ti in zip(a, e, t):
                ax.annotate(f"α={ai:g}", (ei, ti), textcoords="offset points", xytext=(4, 4),
                            fontsize=7, color=colour)
    ax.set_xlabel("mean estimation error (m)")
    ax.set_ylabel("mean tracking error (m)")
    ax.grid(alpha=0.3)
    if ax.lines:
        ax.legend(fontsize=8, loc="best")
    if title:
        ax.set_title(title, fontsize=10)
    return fig


def to_svg(fig: Figure, salt: str) -> str:
    """Standalone SVG text of ``fig``; ``salt`` makes its internal ids reproducible and unique.

    Text stays ``<text>`` (``svg.fonttype = "none"``, DejaVu Sans first): smaller files,
    selectable labels, and both browsers and WeasyPrint draw it with the system font.
    """
    buf = io.StringIO()
    with matplotlib.rc_context({"svg.hashsalt": salt, "svg.fonttype": "none",
                                "font.family": ["DejaVu Sans", "sans-serif"]}):
        fig.savefig(buf, format="svg", metadata={"Date": None})
    return buf.getvalue()


def svg_data_uri(svg: str) -> str:
    """``data:image/svg+xml;base64,...``: an image source that needs no file and no network."""
    return "data:image/svg+xml;base64," + base64.b64encode(svg.encode("utf-8")).decode("ascii")
